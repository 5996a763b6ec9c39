//! VBS κ_N at small δκ_N: why the paper's δκ_N = 1e-4 fails (issue 11, part 3).
//!
//! The clamp point of κ_N = M_N max(g̃ − g̃_min, 0) + δκ_N is one grid cell with κ_N = δκ_N whose
//! face neighbours are ~10⁴× stiffer. The double well enters F_H only through w at that cell,
//! weighted by its κ_N, so φ there follows the neighbours' bending instead of its profile and
//! leaves [0, 1], with or without tension. [`limit_neighbour_ratio`] removes it.
//!
//! On 12 particles the floor is not enough: g̃ falls toward the shell's centre below g̃_min, so
//! the whole core is soft, and the area penalty's negative tension drives φ off the wells there
//! (`soft_core_lets_the_shell_shrink_at_the_papers_delta`).
//! The `#[ignore]` probes produced the numbers in docs/study.md.

use capsid::artifact::DefectsArtifact;
use capsid::diffuse::evolution::{
    ddg_dw, profile, Morph, MorphParams, PhiSolver, TensionScheme, DEFAULT_PHI_BAND_TOL,
};
use capsid::diffuse::grid::Grid;
use capsid::diffuse::init::DensityExtension;
use capsid::scene::PfcScene;
use capsid::stage1::{self, RunOptions};
use capsid::stage2::{self, particles_3d, vbs_kappa, MorphScene, Stage2Options};
use capsid::stiffness::{
    limit_neighbour_ratio, limit_neighbour_ratio_passes, Vbs, NEIGHBOUR_RATIO,
};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Stage one of `stages/test/<name>.json` into the target's tmp dir; asserts its particle count.
fn stage_one_test(name: &str, particles: usize) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("capsid-vbs-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("stages/test/{name}.json")),
    )
    .unwrap();
    let sc: PfcScene = serde_json::from_str(&text).unwrap();
    let opts = RunOptions {
        progress: false,
        ..RunOptions::default()
    };
    let art = stage1::run(&sc, &dir, &opts).unwrap();
    assert_eq!(art.summary.n_particles, particles);
    dir.join("defects.json")
}

/// Stage one of `stages/test/t9.json` (the Fig 7.6 9-particle scene, 0.6 s), once per process.
fn stage_one_n9() -> &'static Path {
    static ART: OnceLock<PathBuf> = OnceLock::new();
    ART.get_or_init(|| stage_one_test("t9", 9))
}

/// Stage one of `stages/test/t12.json` (12 five-fold particles on R = 6.3, 0.3 s), once per
/// process.
fn stage_one_n12() -> &'static Path {
    static ART: OnceLock<PathBuf> = OnceLock::new();
    ART.get_or_init(|| stage_one_test("t12", 12))
}

fn norm(x: [f64; 3]) -> f64 {
    (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
}

fn centres(g: &Grid) -> Vec<[f64; 3]> {
    (0..g.len())
        .map(|p| {
            let [i, j, k] = g.ijk(p);
            g.centre(i, j, k)
        })
        .collect()
}

struct Probe {
    kappa: f64,
    h: f64,
    tau: f64,
    delta: f64,
    tension: TensionScheme,
    solver: PhiSolver,
    half_width: f64,
}

/// What [`setup`] returns: the morph carries the floored κ_N of `stage2::vbs_kappa`.
struct Setup {
    m: Morph,
    vbs: Vbs,
    pos: Vec<[f64; 3]>,
    /// κ_N before the floor.
    raw: Vec<f64>,
    /// Cells the floor raised, as `vbs_kappa` reports.
    raised: usize,
}

/// The driver's fresh start (stage2::run) for a VBS scene on an artifact: sphere φ, ρ extended,
/// 3-D particles, VBS κ_N (M_N = 300, β = 0.03 as Fig 7.6) from `stage2::vbs_kappa`, the
/// driver's own κ_N path.
fn setup(json: &Path, pr: &Probe) -> Setup {
    let m = fresh(json, pr);
    vbs_setup(m, pr)
}

/// The driver's fresh start up to the density: sphere φ and ρ extended from the artifact.
fn fresh(json: &Path, pr: &Probe) -> Morph {
    let (art, mesh) = DefectsArtifact::load_checked(json).unwrap();
    let r = art.resolved.radius;
    let ncell = (2.0 * pr.half_width / pr.h).ceil();
    let half = 0.5 * ncell * pr.h;
    let grid = Grid::from_box([-half; 3], [half; 3], pr.h).unwrap();
    let pfc = capsid::potential::PfcParams::from_scene(&art.scene).unwrap();
    let p = MorphParams {
        kappa: pr.kappa,
        gamma: 1.0,
        m_a: env("VBS_MA", 1.0),
        m_v: 0.0,
        tau: pr.tau,
        epsilon: pfc.epsilon,
        xi: 1e-6,
        band_cut: 1e-3,
        stabilization: 1.0,
        couple_density: env("VBS_COUPLE", 1.0) > 0.0,
        solver_tol: 1e-8,
        max_iters: 1000,
        restart: 100,
        tension: pr.tension,
        phi_solver: pr.solver,
        phi_band_tol: DEFAULT_PHI_BAND_TOL,
        phi_q_cycle: Default::default(),
        phi_guess: Default::default(),
        preconditioner: Default::default(),
        density_preconditioner: Default::default(),
        printed_signs: false,
    };
    let k = pr.kappa;
    let phi = grid.sample(|x| profile(r - norm(x), k));
    let n = grid.len();
    let mut m = Morph::new(grid, p, vec![1.0; n], phi, vec![pfc.rho_mean; n]).unwrap();
    let e0 = m.e_kappa(&m.state.phi).unwrap();
    let band0 = m.band(&e0);
    let ext = DensityExtension::new(&mesh, 1.0)
        .unwrap()
        .with_fill(pfc.rho_mean)
        .unwrap();
    m.state.rho = ext.extend(&m.grid, Some((&band0, 0.0))).unwrap();
    if m.p.couple_density {
        m.refresh_mu().unwrap();
    }
    m
}

/// 3-D particles and the VBS κ_N of `stage2::vbs_kappa` on a fresh start.
fn vbs_setup(mut m: Morph, pr: &Probe) -> Setup {
    let parts = particles_3d(&m).unwrap();
    let pos: Vec<[f64; 3]> = parts.iter().map(|p| p.position).collect();
    let (vbs, kn, raised) = vbs_kappa(&m, &parts, 300.0, 0.03, pr.delta).unwrap();
    let raw = vbs.kappa_many(&centres(&m.grid));
    m.kappa_n = kn;
    Setup {
        m,
        vbs,
        pos,
        raw,
        raised,
    }
}

/// Per-cell σ = M_A(A − A₀) − ρμ at the current state.
fn sigma(m: &Morph) -> Vec<f64> {
    let e = m.e_kappa(&m.state.phi).unwrap();
    let a = m.grid.integrate(&e).unwrap();
    (0..m.grid.len())
        .map(|i| m.p.m_a * (a - m.a0) - m.state.rho[i] * m.state.mu[i])
        .collect()
}

fn env(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Measurements on the 9-particle Fig 7.6 scene (`make fig7` writes data/fig7/s1_n9). Parameters
/// from the environment: VBS_H, VBS_KAPPA, VBS_TAU, VBS_DELTA, VBS_STEPS, VBS_TENSION (0 split,
/// 1 implicit), VBS_FULL (1: whole-grid solve).
#[test]
#[ignore]
fn probe_fig7_6_n9() {
    let json = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/fig7/s1_n9/defects.json");
    let json = if let Ok(a) = std::env::var("VBS_ART") {
        PathBuf::from(a)
    } else if json.exists() {
        json
    } else {
        stage_one_n9().to_path_buf()
    };
    let pr = Probe {
        kappa: env("VBS_KAPPA", 0.6),
        h: env("VBS_H", 0.6),
        tau: env("VBS_TAU", 0.1),
        delta: env("VBS_DELTA", 1e-4),
        tension: if env("VBS_TENSION", 0.0) > 0.0 {
            TensionScheme::Implicit
        } else {
            TensionScheme::Split
        },
        solver: if env("VBS_FULL", 0.0) > 0.0 {
            PhiSolver::Full
        } else {
            PhiSolver::Band
        },
        half_width: env("VBS_L", 15.0),
    };
    let steps = env("VBS_STEPS", 10.0) as usize;
    let Setup {
        mut m,
        vbs,
        pos,
        raw,
        raised,
    } = setup(&json, &pr);
    let cs = centres(&m.grid);
    match std::env::var("VBS_REMEDY").as_deref() {
        Ok("avg") => {
            // κ_N as the mean over 3³ points of the cell.
            let h = pr.h;
            m.kappa_n = cs
                .iter()
                .map(|c| {
                    let mut s = 0.0;
                    for a in [-1.0, 0.0, 1.0] {
                        for b in [-1.0, 0.0, 1.0] {
                            for d in [-1.0, 0.0, 1.0] {
                                s += vbs.kappa([
                                    c[0] + a * h / 3.0,
                                    c[1] + b * h / 3.0,
                                    c[2] + d * h / 3.0,
                                ]);
                            }
                        }
                    }
                    s / 27.0
                })
                .collect();
        }
        Ok("limit") => {
            let before = &raw;
            let passes = limit_neighbour_ratio_passes(&m.grid, &mut raw.clone(), NEIGHBOUR_RATIO).1;
            println!("limit_neighbour_ratio raised {raised} cells in {passes} sweeps");
            for i in (0..before.len()).filter(|&i| before[i] != m.kappa_n[i]) {
                println!(
                    "  cell r={:.2} phi {:.3}: {:.4e} -> {:.4e}",
                    norm(cs[i]),
                    m.state.phi[i],
                    before[i],
                    m.kappa_n[i]
                );
            }
        }
        _ => m.kappa_n = raw.clone(),
    }
    let k = pr.kappa;
    let e = m.e_kappa(&m.state.phi).unwrap();
    let emax = e.iter().cloned().fold(0.0, f64::max);
    let cut = 1e-3 * emax;
    let kn = &m.kappa_n;
    let min_over = |f: &dyn Fn(usize) -> bool| {
        (0..kn.len())
            .filter(|&i| f(i))
            .map(|i| kn[i])
            .fold(f64::INFINITY, f64::min)
    };
    let phi0 = m.state.phi.clone();
    println!(
        "cells {} g_min {:.4} kN min grid {:.3e} band(e>cut) {:.3e} core(1e-6<phi<1-1e-6) {:.3e} max {:.3e}",
        m.grid.len(),
        vbs.g_min,
        min_over(&|_| true),
        min_over(&|i| e[i] > cut),
        min_over(&|i| phi0[i] > 1e-6 && phi0[i] < 1.0 - 1e-6),
        kn.iter().cloned().fold(0.0, f64::max)
    );
    let gvals: Vec<f64> = pos.iter().map(|&p| vbs.g_tilde(p)).collect();
    let soft = (0..pos.len())
        .min_by(|&a, &b| gvals[a].total_cmp(&gvals[b]))
        .unwrap();
    println!(
        "softest particle {soft} at {:?}, g {:.4}",
        pos[soft], gvals[soft]
    );
    let soft_cell = (0..kn.len())
        .filter(|&i| e[i] > cut)
        .min_by(|&a, &b| kn[a].total_cmp(&kn[b]))
        .unwrap();
    println!(
        "min-kN band cell r={:.2} x {:?} phi {:.3}; cells with kN < 1 in core: {}",
        norm(cs[soft_cell]),
        cs[soft_cell],
        phi0[soft_cell],
        (0..kn.len())
            .filter(|&i| phi0[i] > 1e-6 && phi0[i] < 1.0 - 1e-6 && kn[i] < 1.0)
            .count()
    );
    let c0 = k / pr.tau;
    for s in 1..=steps {
        let sg = sigma(&m);
        let e = m.e_kappa(&m.state.phi).unwrap();
        let emax = e.iter().cloned().fold(0.0, f64::max);
        let cut = 1e-3 * emax;
        let phim = m.state.phi.clone();
        // Worst frozen-coefficient amplification of the grid mode over the core.
        let core = |i: usize| phim[i] > 1e-6 && phim[i] < 1.0 - 1e-6;
        let mut worst = (1.0f64, 0usize);
        for i in (0..sg.len()).filter(|&i| core(i)) {
            let sm = (-sg[i]).max(0.0);
            let eta = 12.0 * k / (pr.h * pr.h) + ddg_dw(phim[i]) / k;
            let g = (c0 + sm * eta) / (c0 + m.kappa_n[i] * eta * eta / k);
            if g > worst.0 {
                worst = (g, i);
            }
        }
        let smin = (0..sg.len())
            .filter(|&i| e[i] > cut)
            .map(|i| sg[i])
            .fold(f64::INFINITY, f64::min);
        let res = m.step();
        let w = worst.1;
        let dphi = |phi: &[f64]| {
            (0..phi.len())
                .map(|i| ((phi[i] - phim[i]).abs(), i))
                .fold((0.0, 0), |a, b| if b.0 > a.0 { b } else { a })
        };
        match res {
            Ok(st) => {
                let (d, i) = dphi(&m.state.phi);
                let (lo, hi) = m
                    .state
                    .phi
                    .iter()
                    .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
                println!(
                    "step {s}: phi in [{lo:.3}, {hi:.3}], at min-kN cell {:.3} -> {:.3} (sigma {:.2})",
                    phim[soft_cell], m.state.phi[soft_cell], sg[soft_cell]
                );
                println!(
                    "step {s}: margin {:.3e} sigma_min {smin:.3} worst g {:.2} at r={:.2} kN={:.2e} sigma={:.2} e/emax={:.1e} | max|dphi| {d:.3e} at r={:.2} kN={:.2e} sigma={:.2} phi_m={:.3} | it {} cells {}",
                    st.profile_margin,
                    worst.0,
                    norm(cs[w]),
                    m.kappa_n[w],
                    sg[w],
                    e[w] / emax,
                    norm(cs[i]),
                    m.kappa_n[i],
                    sg[i],
                    phim[i],
                    st.phi_iterations,
                    st.phi_cells
                );
            }
            Err(err) => {
                println!(
                    "step {s}: {err}; worst g {:.2} at r={:.2} kN={:.2e} sigma={:.2}",
                    worst.0,
                    norm(cs[w]),
                    m.kappa_n[w],
                    sg[w]
                );
                break;
            }
        }
    }
}

/// A diffuse sphere (R = 5, h = κ = 0.6, box 8) with κ_N = 1 except `hole` at the layer cell
/// nearest to `r_hole`; σ ≡ 0 (M_A = 0, ρ frozen). Returns the morph and the hole's index.
fn holed_sphere(hole: f64, r_hole: f64, tau: f64) -> (Morph, usize) {
    let (r, h, k) = (5.0, 0.6, 0.6);
    let grid = Grid::from_box([-8.1; 3], [8.1; 3], h).unwrap();
    let cs = centres(&grid);
    let phi = grid.sample(|x| profile(r - norm(x), k));
    let target = [r_hole / 3f64.sqrt(); 3];
    let s = (0..cs.len())
        .min_by(|&a, &b| {
            let d = |c: [f64; 3]| norm([c[0] - target[0], c[1] - target[1], c[2] - target[2]]);
            d(cs[a]).total_cmp(&d(cs[b]))
        })
        .unwrap();
    let mut kn = vec![1.0; cs.len()];
    kn[s] = hole;
    let p = MorphParams {
        kappa: k,
        gamma: 1.0,
        m_a: 0.0,
        m_v: 0.0,
        tau,
        epsilon: 0.4,
        xi: 1e-6,
        band_cut: 1e-3,
        stabilization: 1.0,
        couple_density: false,
        solver_tol: 1e-8,
        max_iters: 1000,
        restart: 100,
        tension: TensionScheme::Split,
        phi_solver: PhiSolver::Band,
        phi_band_tol: DEFAULT_PHI_BAND_TOL,
        phi_q_cycle: Default::default(),
        phi_guess: Default::default(),
        preconditioner: Default::default(),
        density_preconditioner: Default::default(),
        printed_signs: false,
    };
    let n = grid.len();
    (Morph::new(grid, p, kn, phi, vec![-0.3; n]).unwrap(), s)
}

#[test]
#[ignore]
fn probe_hole() {
    let r_hole = env("HOLE_R", 4.0);
    for hole in [1e-4, 1e-2, 0.1, 0.25, 0.5, 1.0] {
        let (mut m, s) = holed_sphere(hole, r_hole, env("HOLE_TAU", 0.1));
        let p0 = m.state.phi[s];
        let mut line = format!("hole {hole:.0e}: phi {p0:.3}");
        for st in 1..=40 {
            match m.step() {
                Ok(_) => {
                    if st % 5 == 0 {
                        line += &format!(" {:.3}", m.state.phi[s]);
                    }
                }
                Err(e) => {
                    line += &format!(" | step {st}: {}", &e.to_string()[..60]);
                    break;
                }
            }
        }
        println!("{line}");
    }
}

/// Steps until `steps` or the first error; the error text and the steps done.
fn run(m: &mut Morph, steps: usize) -> (usize, Option<String>) {
    for s in 0..steps {
        if let Err(e) = m.step() {
            return (s, Some(e.to_string()));
        }
    }
    (steps, None)
}

fn phi_range(phi: &[f64]) -> (f64, f64) {
    phi.iter()
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)))
}

/// The mechanism without VBS and without tension: one cell of κ_N = 1e-4 in a uniform κ_N = 1,
/// M_A = 0 and ρ frozen (σ ≡ 0, so neither the explicit σ⁻ nor the profile margin is involved).
/// φ at that cell drifts out of [−1, 2] (measured: step 20 for the cell at r ≈ 4, inside the
/// layer, step 37 at r ≈ 5), while the same cell raised by [`limit_neighbour_ratio`] to
/// 1/NEIGHBOUR_RATIO keeps φ within the double well's [−0.05, 1.05] (measured 0.905, 0.483 at
/// step 40; 0.884, 0.400 with no soft cell).
#[test]
fn one_soft_cell_loses_its_profile_without_tension() {
    for r_hole in [4.0, 5.0] {
        let (mut soft, s) = holed_sphere(1e-4, r_hole, 0.1);
        let (done, err) = run(&mut soft, 40);
        println!("soft cell at r = {r_hole}: {done} steps, {err:?}");
        let err = err.unwrap_or_else(|| panic!("r = {r_hole}: the soft cell kept its profile"));
        assert!(err.contains("phase field left"), "{err}");

        let (mut floored, s2) = holed_sphere(1e-4, r_hole, 0.1);
        assert_eq!(s, s2);
        let raised = limit_neighbour_ratio(&floored.grid, &mut floored.kappa_n, NEIGHBOUR_RATIO);
        assert_eq!(raised, 1);
        assert_eq!(floored.kappa_n[s], 1.0 / NEIGHBOUR_RATIO);
        let (done, err) = run(&mut floored, 40);
        assert_eq!((done, err.as_deref()), (40, None));
        let (lo, hi) = phi_range(&floored.state.phi);
        println!(
            "floored: phi at the cell {:.3}, phi in [{lo:.4}, {hi:.4}]",
            floored.state.phi[s]
        );
        assert!(lo > -0.05 && hi < 1.05, "[{lo}, {hi}]");
    }
}

/// The 9-particle Fig 7.6 scene at the paper's δκ_N = 1e-4 (h = κ = 0.6, τ = 0.1): φ leaves
/// [−1, 2] within a few steps (measured: step 3), and at the last good step φ is largest at the
/// clamp cell, the band cell of least κ_N (= δκ_N), whose stiffest face neighbour has
/// κ_N > 10³ δκ_N (measured 2.3, i.e. 2.3·10⁴×). With the grid floor the same scene runs 30
/// steps (T = 3) with φ in [−0.05, 1.05] (measured max 1.031).
#[test]
fn paper_delta_fails_at_the_clamp_cell_and_runs_with_the_floor() {
    let pr = Probe {
        kappa: 0.6,
        h: 0.6,
        tau: 0.1,
        delta: 1e-4,
        tension: TensionScheme::Split,
        solver: PhiSolver::Band,
        half_width: 15.0,
    };
    let Setup {
        mut m, raw, raised, ..
    } = setup(stage_one_n9(), &pr);
    let floored = std::mem::replace(&mut m.kappa_n, raw);
    let e = m.e_kappa(&m.state.phi).unwrap();
    let cut = 1e-3 * e.iter().cloned().fold(0.0, f64::max);
    let kn = m.kappa_n.clone();
    let clamp = (0..kn.len())
        .filter(|&i| e[i] > cut)
        .min_by(|&a, &b| kn[a].total_cmp(&kn[b]))
        .unwrap();
    assert_eq!(kn[clamp], 1e-4);
    let stiffest = m
        .grid
        .face_neighbours(clamp)
        .iter()
        .flatten()
        .map(|&j| kn[j])
        .fold(0.0, f64::max);
    println!(
        "clamp cell: kN {:.1e}, stiffest neighbour {stiffest:.3}",
        kn[clamp]
    );
    assert!(stiffest > 1e3 * kn[clamp], "{stiffest}");
    let mut last_good = m.state.phi.clone();
    let mut failed = None;
    for s in 1..=5 {
        match m.step() {
            Ok(_) => last_good = m.state.phi.clone(),
            Err(e) => {
                failed = Some((s, e.to_string()));
                break;
            }
        }
    }
    let (s, err) = failed.expect("the paper's δκ_N ran 5 steps");
    println!("raw kN: step {s}: {err}");
    assert!(err.contains("phase field left"), "{err}");
    let top = (0..last_good.len())
        .max_by(|&a, &b| last_good[a].total_cmp(&last_good[b]))
        .unwrap();
    assert_eq!(
        top, clamp,
        "largest phi {} not at the clamp cell",
        last_good[top]
    );

    // The driver's κ_N (stage2::vbs_kappa) is the raw field under the floor, clamp cell raised.
    let mut want = kn.clone();
    let n = limit_neighbour_ratio(&m.grid, &mut want, NEIGHBOUR_RATIO);
    println!(
        "floor raised {raised} cells, clamp cell to {:.3}",
        floored[clamp]
    );
    assert!(raised >= 1);
    assert_eq!(raised, n);
    assert!(want
        .iter()
        .zip(&floored)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    assert!(
        floored[clamp] >= stiffest / NEIGHBOUR_RATIO,
        "{}",
        floored[clamp]
    );

    let Setup { mut m, .. } = setup(stage_one_n9(), &pr);
    let (done, err) = run(&mut m, 30);
    let (lo, hi) = phi_range(&m.state.phi);
    println!("floored: {done} steps, {err:?}, phi in [{lo:.4}, {hi:.4}]");
    assert_eq!((done, err.as_deref()), (30, None));
    assert!(lo > -0.05 && hi < 1.05, "[{lo}, {hi}]");
}

/// At δκ_N = 1 the floor changes no cell of the 9-particle Fig 7.6 κ_N, so that run stands
/// bitwise (at N = 93 it raises 2 cells: docs/study.md).
#[test]
fn floor_is_a_no_op_at_delta_one() {
    let pr = Probe {
        kappa: 0.6,
        h: 0.6,
        tau: 0.1,
        delta: 1.0,
        tension: TensionScheme::Split,
        solver: PhiSolver::Band,
        half_width: 15.0,
    };
    let Setup { m, raw, raised, .. } = setup(stage_one_n9(), &pr);
    assert_eq!(raised, 0);
    assert!(raw
        .iter()
        .zip(&m.kappa_n)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
}

/// `capsid morph` itself: one step of the 9-particle scene at δκ_N = 1e-4 runs, and summary.json
/// records the cells the floor raised (as many as `vbs_kappa` reports on the same start: the
/// unrelaxed one, so the scene turns the VBS default relaxation off).
#[test]
fn stage2_run_floors_vbs_and_records_the_cells() {
    let sc: MorphScene = serde_json::from_value(serde_json::json!({
        "name": "vbs_floor", "particles": 9,
        "stiffness": {"kind": "vbs", "m_n": 300.0, "beta": 0.03, "delta": 1e-4},
        "kappa": 0.6, "m_a": 1.0, "m_v": 0.0, "tau": 0.1, "t_end": 0.1, "h": 0.6,
        "output_times": [0.1], "record_every": 1, "rebuild_every": 0, "box_half_width": 15.0,
        "relax_time": 0.0
    }))
    .unwrap();
    let out = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("capsid-vbs-{}-run", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let opts = Stage2Options {
        progress: false,
        ..Stage2Options::default()
    };
    let o = stage2::run(&sc, stage_one_n9(), &out, &opts).unwrap();
    assert!(matches!(o, stage2::Outcome::Finished(_)));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let pr = Probe {
        kappa: 0.6,
        h: 0.6,
        tau: 0.1,
        delta: 1e-4,
        tension: TensionScheme::Split,
        solver: PhiSolver::Band,
        half_width: 15.0,
    };
    let raised = setup(stage_one_n9(), &pr).raised;
    println!(
        "summary kappa_floor_cells {}, vbs_kappa {raised}",
        v["kappa_floor_cells"]
    );
    assert!(raised >= 1);
    assert_eq!(v["kappa_floor_cells"].as_u64(), Some(raised as u64));
    let _ = std::fs::remove_dir_all(&out);
}

/// The spread max g − min g of the 3-D particles' g on a fresh start of the 9-particle scene at
/// κ = h, after `relax` steps of the diffuse density alone (τ = 0.01, φ fixed).
fn initial_g_spread(kappa: f64, relax: usize) -> (usize, f64) {
    let pr = Probe {
        kappa,
        h: kappa,
        tau: 0.01,
        delta: 1.0,
        tension: TensionScheme::Split,
        solver: PhiSolver::Band,
        half_width: 10.0,
    };
    let mut m = fresh(stage_one_n9(), &pr);
    if relax > 0 {
        m.relax_density(0.01, relax).unwrap();
    }
    let g: Vec<f64> = particles_3d(&m).unwrap().iter().map(|p| p.g).collect();
    let (lo, hi) = g
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
            (l.min(x), h.max(x))
        });
    (g.len(), hi - lo)
}

/// The density extended from the stage-one mesh is rough on a fine grid, and the particles' g
/// (f − |∇ρ|² − ½(Δρ)² at the maxima) that VBS interpolates inherits it: at κ = h = 0.3 their
/// spread is several times that at κ = h = 0.6, which made the VBS κ_N (and F_H at t = 0) grow
/// as h shrinks. One step of density relaxation (the scene's `relax_time`) removes it: the
/// spreads then agree. The VBS κ-sequence scenes relax for this reason (docs/study.md).
#[test]
fn vbs_g_on_a_fine_grid_needs_the_density_relaxed() {
    let (n6, raw6) = initial_g_spread(0.6, 0);
    let (n3, raw3) = initial_g_spread(0.3, 0);
    let (m6, rel6) = initial_g_spread(0.6, 1);
    let (m3, rel3) = initial_g_spread(0.3, 1);
    assert_eq!([n6, n3, m6, m3], [9; 4]);
    eprintln!("g spread: raw {raw6:.4} (h 0.6) {raw3:.4} (h 0.3); relaxed {rel6:.4} {rel3:.4}");
    assert!(
        raw3 > 3.0 * raw6,
        "raw spreads {raw6} (h 0.6), {raw3} (h 0.3)"
    );
    assert!(
        rel3 < 1.5 * rel6 && rel6 < 1.5 * rel3,
        "relaxed spreads {rel6} (h 0.6), {rel3} (h 0.3)"
    );
}

/// Quantiles of `v` at `qs` (sorted copy).
fn quantiles(v: &[f64], qs: &[f64]) -> Vec<f64> {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    qs.iter()
        .map(|q| s[((s.len() - 1) as f64 * q).round() as usize])
        .collect()
}

/// Measurements on the 12-particle shape-study scene (`stages/study/shape/vbs_n12_d1e-4.json`)
/// through the driver's path (one density relaxation step of τ = 0.01, VBS κ_N with the floor).
/// VBS_ART: the stage-one defects.json at R* (`capsid study --artifact-of data/study/rstar_n12`);
/// VBS_DELTA, VBS_TAU, VBS_STEPS, VBS_MA, VBS_COUPLE as in [`probe_fig7_6_n9`].
#[test]
#[ignore]
fn probe_n12() {
    let json = PathBuf::from(std::env::var("VBS_ART").expect("VBS_ART"));
    let pr = Probe {
        kappa: 0.6,
        h: 0.6,
        tau: env("VBS_TAU", 0.1),
        delta: env("VBS_DELTA", 1e-4),
        tension: TensionScheme::Split,
        solver: PhiSolver::Band,
        half_width: 15.0,
    };
    let steps = env("VBS_STEPS", 40.0) as usize;
    let every = env("VBS_EVERY", 1.0) as usize;
    let mut m = fresh(&json, &pr);
    m.relax_density(0.01, 1).unwrap();
    let Setup {
        mut m,
        vbs,
        raw,
        raised,
        ..
    } = vbs_setup(m, &pr);
    let cs = centres(&m.grid);
    if std::env::var("VBS_GMIN").as_deref() == Ok("all") {
        // g̃_min over every cell centre (the literal min over Ω), then the grid floor.
        let parts = particles_3d(&m).unwrap();
        let all = Vbs::new(
            parts.iter().map(|p| p.position).collect(),
            parts.iter().map(|p| p.g).collect(),
            0.03,
            300.0,
            pr.delta,
            &cs,
        )
        .unwrap();
        let mut kn = all.kappa_many(&cs);
        let n = limit_neighbour_ratio(&m.grid, &mut kn, NEIGHBOUR_RATIO);
        println!("g_min over the grid {:.5}: floor raised {n}", all.g_min);
        m.kappa_n = kn;
    }
    let floor = env("VBS_FLOOR", 0.0);
    if floor > 0.0 {
        let n = m.kappa_n.iter().filter(|&&k| k < floor).count();
        m.kappa_n.iter_mut().for_each(|k| *k = k.max(floor));
        println!("absolute floor {floor}: raised {n} cells");
    }
    let r: Vec<f64> = cs.iter().map(|&c| norm(c)).collect();
    let kn = m.kappa_n.clone();
    let phi0 = m.state.phi.clone();
    let qs = [0.0, 0.01, 0.1, 0.5, 0.9, 1.0];
    let layer: Vec<usize> = (0..kn.len())
        .filter(|&i| phi0[i] > 0.05 && phi0[i] < 0.95)
        .collect();
    let kl: Vec<f64> = layer.iter().map(|&i| kn[i]).collect();
    println!(
        "g_min {:.5} floor raised {raised}; layer cells {}: kN quantiles {:?}",
        vbs.g_min,
        layer.len(),
        quantiles(&kl, &qs)
    );
    for (lo, hi) in [
        (0.0, 1.0),
        (1.0, 2.0),
        (2.0, 3.0),
        (3.0, 4.0),
        (4.0, 5.0),
        (5.0, 5.6),
        (5.6, 6.2),
        (6.2, 6.8),
        (6.8, 7.4),
        (7.4, 8.0),
        (8.0, 10.0),
        (10.0, 14.0),
    ] {
        let sel: Vec<usize> = (0..kn.len()).filter(|&i| r[i] >= lo && r[i] < hi).collect();
        let k: Vec<f64> = sel.iter().map(|&i| kn[i]).collect();
        let kr: Vec<f64> = sel.iter().map(|&i| raw[i]).collect();
        let q = quantiles(&k, &[0.0, 0.5, 1.0]);
        let qr = quantiles(&kr, &[0.0, 0.5, 1.0]);
        let gt: Vec<f64> = sel.iter().map(|&i| vbs.g_tilde(cs[i])).collect();
        let qg = quantiles(&gt, &[0.0, 1.0]);
        println!(
            "r in [{lo}, {hi}): {} cells, phi~{:.3}, kN min/med/max {:.3e} {:.3e} {:.3e} (raw {:.3e} {:.3e} {:.3e}) g~ {:.4}..{:.4}",
            sel.len(),
            sel.iter().map(|&i| phi0[i]).sum::<f64>() / sel.len() as f64,
            q[0], q[1], q[2], qr[0], qr[1], qr[2], qg[0], qg[1]
        );
    }
    let centre = (0..r.len()).min_by(|&a, &b| r[a].total_cmp(&r[b])).unwrap();
    println!(
        "centre cell r {:.3}: kN {:.3e}, 1 - phi {:.3e}",
        r[centre],
        kn[centre],
        1.0 - phi0[centre]
    );
    for s in 1..=steps {
        let sg = sigma(&m);
        let phim = m.state.phi.clone();
        let res = m.step();
        let phi = &m.state.phi;
        let imax = (0..phi.len())
            .max_by(|&a, &b| phi[a].total_cmp(&phi[b]))
            .unwrap();
        let v = m.grid.integrate(phi).unwrap();
        let en = m.energies().unwrap();
        let line = format!(
            "step {s}: phi max {:.4} at r {:.2} (kN {:.3e}, sigma {:.3}, phi_m {:.4}), centre 1-phi {:.3e}, R_V {:.3}, F_H {:.3}, A-A0 {:.4}",
            phi[imax],
            r[imax],
            m.kappa_n[imax],
            sg[imax],
            phim[imax],
            1.0 - phi[centre],
            (3.0 * v / (4.0 * std::f64::consts::PI)).cbrt(),
            en.helfrich,
            en.a_kappa - m.a0
        );
        match res {
            Ok(st) => {
                if s % every == 0 {
                    println!(
                        "{line}; margin {:.3e} phi_cells {} it {}",
                        st.profile_margin, st.phi_cells, st.phi_iterations
                    );
                }
            }
            Err(e) => {
                println!("{line}; step {s}: {e}");
                break;
            }
        }
    }
}

/// The driver's fresh start of a VBS scene (h = κ = 0.6, τ = 0.1, box 15, M_N = 300, β = 0.03):
/// one density relaxation step of τ = 0.01 (the VBS default) before κ_N is built.
fn relaxed_setup(json: &Path, delta: f64) -> Setup {
    let pr = Probe {
        kappa: 0.6,
        h: 0.6,
        tau: 0.1,
        delta,
        tension: TensionScheme::Split,
        solver: PhiSolver::Band,
        half_width: 15.0,
    };
    let mut m = fresh(json, &pr);
    m.relax_density(0.01, 1).unwrap();
    vbs_setup(m, &pr)
}

/// Radius of the ball with the volume ∫φ.
fn volume_radius(m: &Morph) -> f64 {
    let v = m.grid.integrate(&m.state.phi).unwrap();
    (3.0 * v / (4.0 * std::f64::consts::PI)).cbrt()
}

/// What [`shell_run`] saw: the volume radius before and after, the largest φ and its cell
/// over the run, and the first step's bulk-instability check.
struct ShellRun {
    r0: f64,
    /// R_V after 10 steps, past the start's settling.
    r10: f64,
    r1: f64,
    steps: usize,
    err: Option<String>,
    phi_max: f64,
    at: usize,
    /// (κ_N, κ²|σ|/2) at the first cell whose φ passed 1.05, with σ at its φ_m.
    first_out: Option<(f64, f64)>,
    /// A_κ − A₀ after the run.
    da: f64,
}

fn shell_run(m: &mut Morph, steps: usize) -> ShellRun {
    let k = m.p.kappa;
    let r0 = volume_radius(m);
    let (mut phi_max, mut at, mut first_out) = (f64::MIN, 0, None);
    let mut done = 0;
    let mut err = None;
    let mut r10 = f64::NAN;
    for _ in 0..steps {
        let sg = sigma(m);
        if let Err(e) = m.step() {
            err = Some(e.to_string());
            break;
        }
        done += 1;
        if done == 10 {
            r10 = volume_radius(m);
        }
        let phi = &m.state.phi;
        let i = (0..phi.len())
            .max_by(|&a, &b| phi[a].total_cmp(&phi[b]))
            .unwrap();
        if phi[i] > 1.05 && first_out.is_none() {
            first_out = Some((m.kappa_n[i], 0.5 * k * k * sg[i].abs()));
        }
        if phi[i] > phi_max {
            (phi_max, at) = (phi[i], i);
        }
    }
    let da = m.energies().unwrap().a_kappa - m.a0;
    ShellRun {
        r0,
        r10,
        r1: volume_radius(m),
        steps: done,
        err,
        phi_max,
        at,
        first_out,
        da,
    }
}

/// Why VBS fails at the paper's δκ_N = 1e-4 on 12 particles (`stages/study/shape/vbs_n12_d1e-4`:
/// blow-up at step 37; here the t12 artifact, R = 6.3, through the driver's κ_N path): a soft
/// core, neither one soft cell nor a soft layer. Measured values in brackets.
///
/// 1. g̃ falls toward the shell's centre (−0.495) below g̃_min (−0.460, taken over the band), so
///    every interior cell has the clamp κ_N = δκ_N; the ratio-4 floor lifts the core only by
///    4^−d from the layer (5.3e-3 at the centre), while the layer 0.05 < φ < 0.95 stays stiff
///    (min 9.0).
/// 2. The layer's κ_N rises outward, so F_H falls as the shell shrinks: without the area penalty
///    (M_A = 0, ρ frozen) δκ_N = 1 shrinks too (R_V 5.85 at step 10 → 4.37 at step 30). With it
///    the shell is held at A_κ < A₀, i.e. under a negative tension σ = M_A(A − A₀) (−2.3) and
///    stands still (δκ_N = 1: R_V 6.326 → 6.323, max φ 1.013).
/// 3. Negative tension makes bulk φ unstable where κ_N < κ²|σ|/2 (second variation
///    κ_N λ²/κ + σλ at the bulk's lowest λ = 2/κ of L, the continuum edge of the spectrum whose
///    bound state gives the profile margin's (2/3)κ²|σ|). The soft core is below it (the first
///    cell past φ = 1.05: κ_N 0.076 against 0.26): φ rises past 1 there, that e_κ refills A_κ, so
///    the area penalty stops holding the shell, which shrinks into its core (R_V 6.16 → 5.05)
///    while φ at the centre climbs toward 2 (1.69 at step 30).
///
/// With κ_N raised to 1 on the cells below 1 (the core; the layer keeps κ_N of δκ_N = 1e-4) the
/// same start holds as δκ_N = 1 does (R_V 6.326 → 6.323, max φ 1.014). 28 s in release.
#[test]
fn soft_core_lets_the_shell_shrink_at_the_papers_delta() {
    let k = 0.6;
    let Setup {
        mut m,
        vbs,
        raw,
        raised,
        ..
    } = relaxed_setup(stage_one_n12(), 1e-4);
    let cs = centres(&m.grid);
    let r: Vec<f64> = cs.iter().map(|&c| norm(c)).collect();
    let phi0 = m.state.phi.clone();
    let kn = m.kappa_n.clone();
    let centre = (0..r.len()).min_by(|&a, &b| r[a].total_cmp(&r[b])).unwrap();
    let layer_min = (0..kn.len())
        .filter(|&i| phi0[i] > 0.05 && phi0[i] < 0.95)
        .map(|i| kn[i])
        .fold(f64::INFINITY, f64::min);
    let core: Vec<usize> = (0..r.len()).filter(|&i| r[i] < 2.0).collect();
    let clamped = core.iter().filter(|&&i| raw[i] == 1e-4).count();
    println!(
        "g~ centre {:.4} < g_min {:.4}; raw kN = delta on {clamped} of {} cells r < 2; floor raised \
         {raised}; kN centre {:.2e}, layer min {layer_min:.3}",
        vbs.g_tilde(cs[centre]),
        vbs.g_min,
        core.len(),
        kn[centre]
    );
    assert!(vbs.g_tilde(cs[centre]) < vbs.g_min);
    assert_eq!(clamped, core.len(), "the clamp is the whole core");
    assert!(kn[centre] < 0.01, "{}", kn[centre]);
    assert!(layer_min > 1.0, "not a soft layer: {layer_min}");

    // The paper's δκ_N: the core gives way and the shell shrinks into it.
    let soft = shell_run(&mut m, 30);
    let (kn_out, limit) = soft.first_out.expect("phi stayed below 1.05");
    println!(
        "delta 1e-4: {} steps {:?}, R_V {:.3} -> {:.3} (step 10) -> {:.3}, max phi {:.3} at r {:.2} (kN {:.2e}); \
         first past 1.05: kN {kn_out:.3e} < k^2|sigma|/2 = {limit:.3}",
        soft.steps, soft.err, soft.r0, soft.r10, soft.r1, soft.phi_max, r[soft.at], m.kappa_n[soft.at]
    );
    assert!(kn_out < limit, "{kn_out} vs {limit}");
    assert!(soft.r1 < 0.9 * soft.r10, "{} -> {}", soft.r10, soft.r1);
    assert!(soft.phi_max > 1.5 && m.kappa_n[soft.at] < 0.01);

    // δκ_N = 1: the area penalty holds the shell under negative tension.
    let mut stiff = relaxed_setup(stage_one_n12(), 1.0).m;
    let held = shell_run(&mut stiff, 30);
    println!(
        "delta 1: {} steps, R_V {:.4} -> {:.4} (step 10) -> {:.4}, max phi {:.4}, A - A0 {:.3}",
        held.steps, held.r0, held.r10, held.r1, held.phi_max, held.da
    );
    assert_eq!((held.steps, held.err.as_deref()), (30, None));
    assert!((held.r1 / held.r10 - 1.0).abs() < 1e-3);
    assert!(held.phi_max < 1.05 && held.da < -1.0);
    let core_kn = stiff.kappa_n[centre];
    assert!(
        core_kn > 0.5 * k * k * (stiff.p.m_a * held.da).abs(),
        "{core_kn}"
    );

    // ... and only it: without it the same shell shrinks at δκ_N = 1 too.
    let mut free = relaxed_setup(stage_one_n12(), 1.0).m;
    free.p.m_a = 0.0;
    free.p.couple_density = false;
    let gone = shell_run(&mut free, 30);
    println!(
        "delta 1, M_A = 0, rho frozen: R_V {:.3} -> {:.3} (step 10) -> {:.3}",
        gone.r0, gone.r10, gone.r1
    );
    assert!(gone.err.is_none() && gone.r1 < 0.9 * gone.r10);

    // The paper's δκ_N on the layer with the core raised to κ_N ≥ 1 holds like δκ_N = 1.
    let mut floored = relaxed_setup(stage_one_n12(), 1e-4).m;
    floored.kappa_n.iter_mut().for_each(|v| *v = v.max(1.0));
    let fixed = shell_run(&mut floored, 30);
    println!(
        "delta 1e-4, kN >= 1: R_V {:.4} -> {:.4} (step 10) -> {:.4}, max phi {:.4}",
        fixed.r0, fixed.r10, fixed.r1, fixed.phi_max
    );
    assert_eq!((fixed.steps, fixed.err.as_deref()), (30, None));
    assert!((fixed.r1 / fixed.r10 - 1.0).abs() < 1e-3 && fixed.phi_max < 1.05);
}
