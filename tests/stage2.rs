//! Stage two: the diffuse evolution (shape invariants, energy decay, the sign question,
//! conservation), 3-D particles from a stage-one artifact, the `capsid morph` driver (outputs,
//! resume, bad input, blow-up).
//!
//! Grids are coarse on purpose (κ = 0.6, h = 0.5–0.6: the layer 0.05 < φ < 0.95, 2.5 wide, spans
//! 4.2–5 cells) so the whole file runs in about 15 s on two cores (release build).

use capsid::artifact::DefectsArtifact;
use capsid::diffuse::evolution::{profile, Energies, Morph, MorphParams, PhiSolver, TensionScheme};
use capsid::diffuse::grid::Grid;
use capsid::diffuse::init::DensityExtension;
use capsid::diffuse::isosurface::extract_isosurface;
use capsid::mesh::icosahedron;
use capsid::potential::LATTICE_SPACING as PFC_LATTICE_SPACING;
use capsid::scene::{self, Init, PfcScene};
use capsid::stage1::{self, RunOptions};
use capsid::stage2::{self, MorphScene, MorphSummary, Outcome, Stage2Error, Stage2Options};
use capsid::stiffness::{Ddl, DEFAULT_DELTA};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------

const KAPPA: f64 = 0.6;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("capsid-s2-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

/// The stage-one artifact of `stages/test/t12.json` (R = 6.3, h = 0.7, random start, seed 1:
/// 12 particles, all 5-fold), computed once per test process; returns its `defects.json`.
/// Tests that tamper with it work on a copy. Shared by the tests, so no test removes it: it lives
/// (176 KiB) under cargo's target/tmp, which `cargo clean` clears.
fn stage_one() -> &'static Path {
    static ART: OnceLock<PathBuf> = OnceLock::new();
    ART.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("capsid-s2-{}-stage1", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let sc: PfcScene = serde_json::from_value(serde_json::json!({
            "name": "t12", "radius": 6.3, "h": 0.7, "init": Init::Random { amplitude: 0.1 },
            "seed": 1, "t_min": 500, "t_max": 40000
        }))
        .unwrap();
        let opts = RunOptions {
            progress: false,
            ..RunOptions::default()
        };
        let art = stage1::run(&sc, &dir, &opts).unwrap();
        assert!(art.run.converged, "{}", art.run.stop_reason);
        assert_eq!(art.summary.n_particles, 12);
        assert_eq!(art.summary.coordination_counts.get("5"), Some(&12));
        dir.join("defects.json")
    })
}

/// Parameters of the diffuse evolution used below (κ = 0.6, γ = 1, ε = 0.4, the driver defaults).
fn params(m_a: f64, m_v: f64, tau: f64, couple_density: bool) -> MorphParams {
    MorphParams {
        kappa: KAPPA,
        gamma: 1.0,
        m_a,
        m_v,
        tau,
        epsilon: 0.4,
        xi: 1e-6,
        band_cut: 1e-3,
        stabilization: 1.0,
        couple_density,
        solver_tol: 1e-8,
        max_iters: 1000,
        restart: 100,
        tension: TensionScheme::default(),
        phi_solver: Default::default(),
        phi_band_tol: capsid::diffuse::evolution::DEFAULT_PHI_BAND_TOL,
        phi_q_cycle: Default::default(),
        phi_guess: Default::default(),
        preconditioner: Default::default(),
        density_preconditioner: Default::default(),
        printed_signs: false,
    }
}

/// The cube [−L, L]³, L = box_scale·r rounded up to whole cells of side h.
fn cube(r: f64, h: f64, box_scale: f64) -> Grid {
    let half = 0.5 * (2.0 * box_scale * r / h).ceil() * h;
    Grid::from_box([-half; 3], [half; 3], h).unwrap()
}

fn cell_centres(g: &Grid) -> Vec<[f64; 3]> {
    (0..g.len())
        .map(|p| {
            let [i, j, k] = g.ijk(p);
            g.centre(i, j, k)
        })
        .collect()
}

/// A diffuse sphere of radius r (the driver's initial φ) with κ_N(x) given pointwise, ρ ≡ −0.3.
fn sphere(r: f64, h: f64, p: MorphParams, kappa_n: impl Fn([f64; 3]) -> f64) -> Morph {
    let g = cube(r, h, 1.4);
    let phi = g.sample(|x| profile(r - norm(x), KAPPA));
    let kn: Vec<f64> = cell_centres(&g).into_iter().map(kappa_n).collect();
    let n = g.len();
    Morph::new(g, p, kn, phi, vec![-0.3; n]).unwrap()
}

fn norm(x: [f64; 3]) -> f64 {
    (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
}

/// DDL κ_N with the 12 vertices of an icosahedron of radius r as defects, a = 4π/√3.
fn ico_ddl(r: f64, m_n: f64) -> Ddl {
    let (v, _) = icosahedron();
    let defects = v.iter().map(|p| p.map(|c| c * r)).collect();
    Ddl::new(defects, m_n, PFC_LATTICE_SPACING, DEFAULT_DELTA).unwrap()
}

/// Radius of the isosurface φ = ½ from its enclosed volume, and its asphericity.
fn iso_radius(m: &Morph) -> (f64, f64) {
    let s = extract_isosurface(&m.grid, &m.state.phi, 0.5, &[]).unwrap();
    assert!(s.is_closed_and_oriented());
    let rv = (3.0 * s.volume() / (4.0 * std::f64::consts::PI)).cbrt();
    (rv, stage2::asphericity(&s))
}

/// F_Helfrich + P_A + P_V, the functional the ρ-frozen scheme is a gradient flow of.
fn shape_energy(e: &Energies) -> f64 {
    e.helfrich + e.penalty_area + e.penalty_volume
}

/// Steps `m` `steps` times; asserts after every step that the shape energy did not rise by more
/// than 1e-9 relative; returns (initial, final) energy.
fn assert_energy_decays(m: &mut Morph, steps: usize, what: &str) -> (f64, f64) {
    let e0 = shape_energy(&m.energies().unwrap());
    let mut prev = e0;
    for s in 1..=steps {
        m.step().unwrap_or_else(|e| panic!("{what}: step {s}: {e}"));
        let e = shape_energy(&m.energies().unwrap());
        let rel = (e - prev) / prev.abs();
        assert!(
            rel <= 1e-9,
            "{what}: energy rose {prev} -> {e} (relative {rel:.3e} > 1e-9) at step {s}"
        );
        prev = e;
    }
    println!(
        "{what}: shape energy {e0:.6} -> {prev:.6} over {steps} steps (relative {:.3e})",
        (prev - e0) / e0
    );
    (e0, prev)
}

/// A Morph on the driver's grid for the stage-one artifact (R = 6.3, box_scale 1.45, h = 0.6)
/// with ρ extended from the artifact's mesh as `stage2::run` does.
fn morph_from_artifact(p: MorphParams, h: f64) -> (Morph, DefectsArtifact) {
    let json = stage_one();
    let (art, mesh_path) = DefectsArtifact::load(json).unwrap();
    let mesh = art.load_mesh(json, &mesh_path).unwrap();
    let r = art.resolved.radius;
    let g = cube(r, h, 1.45);
    let phi = g.sample(|x| profile(r - norm(x), KAPPA));
    let n = g.len();
    let mut m = Morph::new(g, p, vec![1.0; n], phi, vec![-0.3; n]).unwrap();
    let e = m.e_kappa(&m.state.phi).unwrap();
    let band = m.band(&e);
    let ext = DensityExtension::new(&mesh, 1.0)
        .unwrap()
        .with_fill(-0.3)
        .unwrap();
    m.state.rho = ext.extend(&m.grid, Some((&band, 0.0))).unwrap();
    if m.p.couple_density {
        m.refresh_mu().unwrap();
    }
    (m, art)
}

/// A stage-two scene on the artifact (DDL, M_N = 120, M_A = 15) with `extra` keys merged in.
fn morph_scene(extra: serde_json::Value) -> MorphScene {
    let mut v = serde_json::json!({
        "name": "tiny", "stiffness": {"kind": "ddl", "m_n": 120.0}, "m_a": 15.0,
        "tau": 0.001, "t_end": 0.004, "h": 0.6, "box_scale": 1.45,
        "output_times": [0.0, 0.002, 0.004], "record_every": 1, "rebuild_every": 2
    });
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    serde_json::from_value(v).unwrap()
}

fn quiet() -> Stage2Options {
    Stage2Options {
        progress: false,
        ..Stage2Options::default()
    }
}

fn finished(o: Outcome) -> MorphSummary {
    match o {
        Outcome::Finished(s) => *s,
        Outcome::Stopped { step } => panic!("stopped at step {step}"),
    }
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

/// A run's timeseries.json without its wall times (what a resumed run must repeat bitwise).
fn series(d: &Path) -> serde_json::Value {
    let mut v = read_json(&d.join("timeseries.json"));
    v.as_object_mut().unwrap().remove("wall_s");
    v
}

/// One numeric column of a timeseries.json.
fn column(ts: &serde_json::Value, k: &str) -> Vec<f64> {
    ts[k]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect()
}

/// A run's checkpoint: its JSON header and its arrays by name.
fn read_ckpt(dir: &Path) -> (serde_json::Value, Vec<(String, Vec<f64>)>) {
    stage2::read_checkpoint(&dir.join(stage2::CHECKPOINT_FILE)).unwrap()
}

/// Write a run's checkpoint from a header and arrays (as [`read_ckpt`] gives them), checksum
/// intact, stamped with the checkpoint schema `version`.
fn write_ckpt(dir: &Path, version: u32, head: &serde_json::Value, arrays: &[(String, Vec<f64>)]) {
    let named: Vec<(&str, &[f64])> = arrays
        .iter()
        .map(|(n, a)| (n.as_str(), a.as_slice()))
        .collect();
    capsid::io::write_checked_binary(
        &dir.join(stage2::CHECKPOINT_FILE),
        stage2::CHECKPOINT_SCHEMA,
        version,
        head,
        &named,
    )
    .unwrap();
}

/// Run `sc` into `dir` until it stops after `steps` steps, leaving its checkpoint.
fn stopped_after(sc: &MorphScene, dir: &Path, steps: usize) {
    let stop = Stage2Options {
        stop_after: Some(steps),
        ..quiet()
    };
    assert!(matches!(
        stage2::run(sc, stage_one(), dir, &stop).unwrap(),
        Outcome::Stopped { step } if step == steps
    ));
}

/// The error of resuming `sc` from the checkpoint in `dir`, which must be refused.
fn refused_resume(sc: &MorphScene, dir: &Path) -> Stage2Error {
    let resume = Stage2Options {
        resume: true,
        ..quiet()
    };
    stage2::run(sc, stage_one(), dir, &resume)
        .err()
        .expect("the resume must be refused")
}

// ---------------------------------------------------------------------------------------------
// 1. A sphere with uniform κ_N stays a sphere.
// ---------------------------------------------------------------------------------------------

/// With H₀ = 0 and uniform κ_N the sharp Helfrich energy of a sphere, κ_N/2 ∫H² dA = 8πκ_N, does
/// not depend on R, and M_A pins the area, so nothing drives R or a non-spherical mode. What does
/// move is the tanh profile relaxing to the curved one, which shifts the level φ = ½ once and
/// saturates: measured ΔR = 1.71, 2.53, 2.93, 3.14, 3.27 (×10⁻³) after 10…50 steps (R = 5,
/// h = 0.5, τ = 0.001, M_A = 15), increments shrinking geometrically (ratio ≈ 0.5–0.6) toward
/// ≈ 3.4e-3 = 0.007 h. Bounds: |ΔR| < 0.01 h (the saturated shift with a 1.5× margin), the last
/// 10 steps move R by < 2.5e-4 (measured 1.2e-4: stationary, not a slow shrinking), asphericity
/// < 2e-6 (measured 9.4e-7 at t = 0, the marching-tetrahedra error of an exact sphere, and
/// ≤ 1.05e-6 over the run; a growing non-spherical mode would exceed it quickly).
#[test]
fn sphere_with_uniform_stiffness_stays_a_sphere() {
    let (r, h) = (5.0, 0.5);
    let mut m = sphere(r, h, params(15.0, 0.0, 0.001, false), |_| 1.0);
    let (r0, a0) = iso_radius(&m);
    let (mut radii, mut worst_asph) = (vec![r0], a0);
    for _ in 0..5 {
        for _ in 0..10 {
            m.step().unwrap();
        }
        let (rv, asph) = iso_radius(&m);
        radii.push(rv);
        worst_asph = worst_asph.max(asph);
    }
    let drift = radii.iter().map(|x| (x - r0).abs()).fold(0.0, f64::max);
    let last = (radii[5] - radii[4]).abs();
    println!(
        "sphere R = {r}: isosurface radius {r0:.6}, radii every 10 steps {radii:.6?}; \
         max |ΔR| = {drift:.3e} (bound {:.1e}), last 10 steps {last:.3e} (bound 2.5e-4), \
         asphericity t=0 {a0:.3e}, max {worst_asph:.3e} (bound 2e-6)",
        0.01 * h
    );
    assert!(drift < 0.01 * h, "radius drift {drift}");
    assert!(
        last < 2.5e-4,
        "radius still moving: {last} in the last 10 steps"
    );
    assert!(worst_asph < 2e-6, "asphericity {worst_asph}");
}

// ---------------------------------------------------------------------------------------------
// 2. Energy decay with ρ frozen.
// ---------------------------------------------------------------------------------------------

/// With ρ frozen the φ step is a semi-implicit gradient step of F_Helfrich + P_A + P_V, so the sum
/// must not rise beyond solver round-off (relative 1e-9, the driver's own check). Uniform κ_N and
/// the DDL of 12 icosahedral defects (M_N = 120, κ_N from 1e-4 to 870: the hard case for the
/// solver), M_V = 0 and M_V = 0.1 with V₀ 1 % below the initial volume so the volume force acts
/// from the first step. Measured (10 steps, τ = 0.001): uniform 5.936 → 5.778 (M_V = 0), DDL
/// 1442 → 1119; both must also have decreased (the check is not vacuous).
///
/// M_V = 10 is far above the limit M_V < 0.44 (τ M_V |Ω| /(γκ) < 2, |Ω| = 14³) at which the
/// former explicit volume penalty went unstable; the penalty is now implicit (rank-one term).
/// Before that fix: M_V = 0.4 decayed, M_V = 0.5 rose at every step; at M_V = 10 (V₀ = V(0)) the energy rose by
/// 9 % at step 2.
#[test]
fn shape_energy_decays_with_density_frozen() {
    let r = 5.0;
    let ddl = ico_ddl(r, 120.0);
    for m_v in [0.0, 0.1, 10.0] {
        for (name, uniform) in [("uniform", true), ("DDL", false)] {
            let p = params(15.0, m_v, 0.001, false);
            let mut m = if uniform {
                sphere(r, 0.5, p, |_| 1.0)
            } else {
                sphere(r, 0.5, p, |x| ddl.kappa(x))
            };
            if m_v > 0.0 {
                m.v0 *= 0.99;
            }
            let what = format!("{name} kappa_N, M_V = {m_v}");
            let (e0, e1) = assert_energy_decays(&mut m, 10, &what);
            assert!(e1 < e0, "{what}: energy did not decrease: {e0} -> {e1}");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 3. The printed signs of (4.18)/(6.1) break energy decay.
// ---------------------------------------------------------------------------------------------

/// Same setting as test 2 (M_V = 0.1, τ = 0.001, 3 steps). Measured with the printed signs:
/// uniform κ_N: the solves converge but the energy goes 5.9358 → 5.9304 → 5.9432 → 5.9668 (rises
/// from step 2 on, +0.6 % in two steps); DDL κ_N: the φ solve of step 1 does not converge
/// (relative residual 1.2e-3 after 1000 GMRES(100) iterations; about 50 with the derived
/// signs: the flipped κ⁻²G''ω term is anti-diffusive where G'' > 0). With the derived signs
/// both decrease monotonically (uniform 5.9358 → 5.8560, DDL 1442 → 1157).
#[test]
fn printed_signs_break_energy_decay() {
    use capsid::diffuse::evolution::MorphError;
    use capsid::solvers::krylov::KrylovError;
    let r = 5.0;
    let ddl = ico_ddl(r, 120.0);
    let run = |printed: bool, uniform: bool| {
        let mut p = params(15.0, 0.1, 0.001, false);
        p.printed_signs = printed;
        let mut m = if uniform {
            sphere(r, 0.5, p, |_| 1.0)
        } else {
            sphere(r, 0.5, p, |x| ddl.kappa(x))
        };
        let mut e = vec![shape_energy(&m.energies().unwrap())];
        for _ in 0..3 {
            if let Err(err) = m.step() {
                return (e, Some(err));
            }
            e.push(shape_energy(&m.energies().unwrap()));
        }
        (e, None)
    };
    for uniform in [true, false] {
        let (e, err) = run(false, uniform);
        println!("derived signs, uniform = {uniform}: energies {e:?}");
        assert!(err.is_none(), "{err:?}");
        assert!(e.windows(2).all(|w| w[1] < w[0]), "{e:?}");
    }
    // Uniform κ_N: solvable, but the energy rises by more than 1e-3 relative (1e6 × the
    // tolerance of test 2) within three steps.
    let (e, err) = run(true, true);
    println!("printed signs, uniform: energies {e:?}");
    assert!(err.is_none(), "{err:?}");
    let rise = (e[3] - e[1]) / e[1];
    println!("printed signs, uniform: rise from step 1 to step 3 {rise:.3e} (must be > 1e-3)");
    assert!(rise > 1e-3, "{e:?}");
    // DDL κ_N: the φ solve of the first step fails.
    let (e, err) = run(true, false);
    println!("printed signs, DDL: energies {e:?}, error {err:?}");
    assert_eq!(e.len(), 1);
    assert!(
        matches!(
            err,
            Some(MorphError::Solver {
                system: "phi",
                step: 1,
                err: KrylovError::NoConvergence { .. }
            })
        ),
        "{err:?}"
    );
}

// ---------------------------------------------------------------------------------------------
// 4. Conservation of Σ E ρ h³.
// ---------------------------------------------------------------------------------------------

/// Coupled run (ρ from the stage-one artifact, DDL κ_N of 12 icosahedral defects, M_N = 120) to
/// t = 0.004. The density step conserves Σ E_m ρ exactly (flux form); the change of E with φ is
/// compensated by the source term only to first order in δφ, so the drift is a time-discretisation
/// error. Measured: relative drift 1.68e-3 with τ = 0.001 (4 steps) and 7.34e-4 with τ = 2.5e-4
/// (16 steps), while E changing under a fixed ρ alone would move the sum by 6.9e-3 / 6.2e-3 (what
/// a missing or wrong-signed source would leave). Bounds: drift < 2.5e-3 at τ = 0.001 (1.5×) and
/// shrinking with τ: drift(τ/4) < 0.6 drift(τ) (measured ratio 0.44; an inconsistent source term
/// gives a ratio near 1).
///
/// The density step alone (φ fixed, D_tφ = 0) must conserve Σ E ρ to round-off: measured 4e-16
/// relative over 5 steps of τ = 1; bound 1e-12.
#[test]
fn density_mass_is_conserved() {
    let ddl = ico_ddl(6.3, 120.0);
    let drift = |tau: f64, steps: usize| {
        let (mut m, _) = morph_from_artifact(params(15.0, 0.0, tau, true), 0.6);
        m.kappa_n = cell_centres(&m.grid)
            .into_iter()
            .map(|x| ddl.kappa(x))
            .collect();
        let q0 = m.energies().unwrap().rho_mass;
        let mut worst = 0.0f64;
        for _ in 0..steps {
            m.step().unwrap();
            let q = m.energies().unwrap().rho_mass;
            worst = worst.max(((q - q0) / q0).abs());
        }
        println!("coupled, tau = {tau}: Σ E ρ h³ = {q0:.10}, max relative drift over {steps} steps {worst:.3e}");
        worst
    };
    let (d1, d4) = (drift(0.001, 4), drift(0.00025, 16));
    println!(
        "coupled: drift {d1:.3e} (bound 2.5e-3), ratio at τ/4 {:.3} (bound 0.6)",
        d4 / d1
    );
    assert!(d1 < 2.5e-3, "{d1}");
    assert!(d4 < 0.6 * d1, "{d4} vs {d1}");

    let (mut m, _) = morph_from_artifact(params(15.0, 0.0, 0.001, true), 0.6);
    let rho0 = m.state.rho.clone();
    let f0 = m.energies().unwrap().rho_mass;
    m.relax_density(1.0, 5).unwrap();
    let f1 = m.energies().unwrap().rho_mass;
    let rel = ((f1 - f0) / f0).abs();
    let moved = rho0
        .iter()
        .zip(&m.state.rho)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    println!("relax_density: Σ E ρ h³ {f0:.15} -> {f1:.15}, relative {rel:.3e} (bound 1e-12); max |Δρ| {moved:.3e}");
    assert!(moved > 1e-3, "the density did not move: {moved}");
    assert!(rel < 1e-12, "{rel}");
}

// ---------------------------------------------------------------------------------------------
// 5. 3-D particles from a stage-one artifact.
// ---------------------------------------------------------------------------------------------

#[test]
fn particles_3d_recover_the_stage_one_particles() {
    let (m, art) = morph_from_artifact(params(15.0, 0.0, 0.001, false), 0.6);
    let parts = stage2::particles_3d(&m).unwrap();
    let coord: Vec<usize> = parts.iter().map(|p| p.coordination).collect();
    println!(
        "particles_3d: {} particles (artifact {}), coordinations {coord:?}",
        parts.len(),
        art.summary.n_particles
    );
    assert_eq!(parts.len(), art.summary.n_particles);
    assert!(coord.iter().all(|&c| c == 5), "{coord:?}");
    // Each 3-D particle lies near an artifact particle. Measured: at most 0.30 away (the maximum of
    // e_κρ is a cell centre moved by a parabola per axis; the artifact's particle is a vertex of
    // the stage-one mesh, edge 0.7). Bound: one grid cell, h = 0.6.
    let mut worst = 0.0f64;
    for p in &parts {
        let d = art
            .particles
            .iter()
            .map(|q| norm(std::array::from_fn(|k| p.position[k] - q.position[k])))
            .fold(f64::INFINITY, f64::min);
        worst = worst.max(d);
    }
    println!("particles_3d: largest distance to an artifact particle {worst:.3} (bound 0.6)");
    assert!(worst < 0.6, "{worst}");
}

// ---------------------------------------------------------------------------------------------
// 6. A tiny end-to-end scene.
// ---------------------------------------------------------------------------------------------

/// Each directed edge exactly once and its reverse exactly once: closed and consistently oriented.
fn closed(m: &capsid::io::TriMeshData) -> bool {
    let mut count = std::collections::HashMap::new();
    for t in &m.triangles {
        for e in 0..3 {
            *count.entry((t[e], t[(e + 1) % 3])).or_insert(0u32) += 1;
        }
    }
    !count.is_empty()
        && count
            .iter()
            .all(|(&(a, b), &c)| c == 1 && count.get(&(b, a)) == Some(&1))
}

#[test]
fn end_to_end_scene_writes_consistent_outputs() {
    let out = tmpdir("e2e");
    let sc = morph_scene(serde_json::json!({}));
    let s = finished(stage2::run(&sc, stage_one(), &out, &quiet()).unwrap());
    println!(
        "e2e: {} steps, particles {} -> {}, defects {} -> {}, asphericity {:.3e}, {:.3} s/step, \
         GMRES {:.1}, CG {:.1} per step, energies {:?}",
        s.steps,
        s.particles_initial,
        s.particles_final,
        s.defects_initial,
        s.defects_final,
        s.asphericity,
        s.seconds_per_step,
        s.mean_phi_iterations,
        s.mean_rho_iterations,
        s.final_energies
    );
    assert_eq!(s.steps, 4);
    // Both halves of every step are timed, within the run's wall time.
    let ph = s.phase_seconds.expect("phase_seconds");
    assert!(ph.phi > 0.0 && ph.density > 0.0, "{ph:?}");
    assert!(
        ph.phi + ph.density <= s.wall_time_s,
        "{ph:?} vs {}",
        s.wall_time_s
    );
    assert_eq!((s.particles_stage1, s.particles_initial), (12, 12));
    assert_eq!(s.defects_initial, 12);
    // The mean unknowns per step, the φ band core and the density band: both fewer than the
    // grid's cells.
    let cells = s.grid_cells.iter().product::<usize>() as f64;
    let (pc, rc) = (s.mean_phi_cells.unwrap(), s.mean_rho_cells.unwrap());
    assert!(
        pc > 0.0 && pc < cells && rc > 0.0 && rc < cells,
        "{pc} {rc} of {cells}"
    );
    assert!(!out.join(stage2::CHECKPOINT_FILE).exists());
    // summary.json on disk is the returned summary.
    let back: MorphSummary =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(back, s);
    let ts: stage2::TimeSeries =
        serde_json::from_str(&std::fs::read_to_string(out.join("timeseries.json")).unwrap())
            .unwrap();
    assert_eq!(ts.time.len(), 5, "{:?}", ts.time);
    for v in [&ts.f_helfrich, &ts.rho_mass, &ts.area, &ts.asphericity] {
        assert_eq!(v.len(), ts.time.len());
        assert!(v.iter().all(|x| x.is_finite()));
    }
    // Surfaces: three requested, each listed in the PVD, each time in the series.
    assert_eq!(s.surfaces.len(), 3, "{:?}", s.surfaces);
    let pvd = std::fs::read_to_string(out.join("surfaces.pvd")).unwrap();
    let kmax = 120.0 * PFC_LATTICE_SPACING + DEFAULT_DELTA;
    for r in &s.surfaces {
        assert!(
            ts.time.contains(&r.time),
            "surface time {} not in {:?}",
            r.time,
            ts.time
        );
        assert!(pvd.contains(&format!("file=\"{}\"", r.file)), "{pvd}");
        let mesh = capsid::io::read_vtu(&out.join(&r.file)).unwrap();
        assert!(closed(&mesh), "{} is not closed", r.file);
        let kn = mesh.field("kappa_n").expect("kappa_n point data");
        let rho = mesh.field("rho").expect("rho point data");
        assert_eq!(
            (kn.len(), rho.len()),
            (mesh.points.len(), mesh.points.len())
        );
        assert!(kn
            .iter()
            .all(|k| (DEFAULT_DELTA * 0.999..=kmax * 1.001).contains(k)));
        assert!(rho.iter().all(|x| x.is_finite()));
        println!(
            "e2e: {} at t = {}: {} points, {} triangles",
            r.file,
            r.time,
            mesh.points.len(),
            mesh.triangles.len()
        );
    }
    std::fs::remove_dir_all(out).unwrap();
}

// ---------------------------------------------------------------------------------------------
// 7. Resume gives the same run.
// ---------------------------------------------------------------------------------------------

/// Straight 6 steps vs 3 steps + checkpoint + resume; κ_N is rebuilt every 2 steps, so a rebuild
/// falls on each side of the break. Energies and the time series (all but wall times) must be
/// bitwise equal, and so must the last surface file. `stop_after` stops where a periodic
/// checkpoint is written, after step 3 and before its time-series entry (`record_every` 1: every
/// step records), as a run killed right after that checkpoint would: the resumed run writes
/// step 3's entry, whose solver counts and profile margin come from the checkpoint.
/// Runs `sc` straight into `tmpdir(name_straight)`, and into `tmpdir(name_split)` stopped after 3
/// steps (checkpoint kept, no summary), then resumed; `inspect` sees the split directory at the
/// break. Returns both summaries and directories.
fn straight_and_resumed(
    sc: &MorphScene,
    names: (&str, &str),
    inspect: impl FnOnce(&Path),
) -> (MorphSummary, MorphSummary, PathBuf, PathBuf) {
    straight_and_resumed_after(sc, names, 3, inspect)
}

/// [`straight_and_resumed`] with the break after `steps` steps.
fn straight_and_resumed_after(
    sc: &MorphScene,
    names: (&str, &str),
    steps: usize,
    inspect: impl FnOnce(&Path),
) -> (MorphSummary, MorphSummary, PathBuf, PathBuf) {
    let (a, b) = (tmpdir(names.0), tmpdir(names.1));
    let sa = finished(stage2::run(sc, stage_one(), &a, &quiet()).unwrap());
    let stop = Stage2Options {
        stop_after: Some(steps),
        ..quiet()
    };
    match stage2::run(sc, stage_one(), &b, &stop).unwrap() {
        Outcome::Stopped { step } => assert_eq!(step, steps),
        Outcome::Finished(_) => panic!("did not stop"),
    }
    assert!(b.join(stage2::CHECKPOINT_FILE).exists());
    assert!(!b.join("summary.json").exists());
    inspect(&b);
    let resume = Stage2Options {
        resume: true,
        ..quiet()
    };
    let sb = finished(stage2::run(sc, stage_one(), &b, &resume).unwrap());
    (sa, sb, a, b)
}

#[test]
fn resume_reproduces_the_straight_run_bitwise() {
    let sc = morph_scene(serde_json::json!({"t_end": 0.006, "output_times": [0.0, 0.006]}));
    let (sa, sb, a, b) = straight_and_resumed(&sc, ("straight", "split"), |b| {
        let (c, _) = read_ckpt(b);
        assert_eq!(c["state"]["step"], 3);
        // Entries for steps 0, 1, 2: step 3 (a recording step) is the resumed run's to write.
        assert_eq!(
            c["series"]["time"].as_array().unwrap().len(),
            3,
            "{}",
            c["series"]
        );
        assert!(c["last_stats"]["phi_iterations"].as_u64().unwrap() > 0);
    });
    let bits = |e: &Energies| {
        [
            e.a_kappa,
            e.v_kappa,
            e.helfrich,
            e.penalty_area,
            e.penalty_volume,
            e.pfc,
            e.rho_mass,
        ]
        .map(f64::to_bits)
    };
    println!(
        "resume: final energies straight {:?}\n        resumed {:?}",
        sa.final_energies, sb.final_energies
    );
    assert_eq!(bits(&sa.final_energies), bits(&sb.final_energies));
    assert_eq!(sa.steps, 6);
    assert_eq!(sb.steps, 6);
    assert_eq!(sa.final_particles, sb.final_particles);
    assert_eq!(sa.surfaces, sb.surfaces);
    assert_eq!(
        (sa.mean_phi_iterations, sa.mean_rho_iterations),
        (sb.mean_phi_iterations, sb.mean_rho_iterations)
    );
    assert_eq!(
        (sa.mean_phi_cells, sa.mean_rho_cells),
        (sb.mean_phi_cells, sb.mean_rho_cells)
    );
    let (ta, tb) = (series(&a), series(&b));
    assert_eq!(ta["time"].as_array().unwrap().len(), 7);
    for k in ["phi_iterations", "rho_iterations"] {
        assert!(ta[k].as_array().unwrap()[1..]
            .iter()
            .all(|v| v.as_u64() > Some(0)));
    }
    assert_eq!(ta, tb);
    let last = &sa.surfaces.last().unwrap().file;
    assert_eq!(
        std::fs::read(a.join(last)).unwrap(),
        std::fs::read(b.join(last)).unwrap()
    );
    std::fs::remove_dir_all(a).unwrap();
    std::fs::remove_dir_all(b).unwrap();
}

// ---------------------------------------------------------------------------------------------
// 8. Bad input: clear errors, nothing overwritten.
// ---------------------------------------------------------------------------------------------

/// An output directory holding only a sentinel summary.json; the returned closure asserts it is
/// still exactly that.
fn sentinel_dir(out: &Path) -> impl Fn(&str) {
    std::fs::create_dir_all(out).unwrap();
    std::fs::write(out.join("summary.json"), "sentinel").unwrap();
    let out = out.to_path_buf();
    move |what: &str| {
        let names: Vec<String> = std::fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["summary.json"], "{what}: output dir changed");
        assert_eq!(
            std::fs::read_to_string(out.join("summary.json")).unwrap(),
            "sentinel",
            "{what}: summary.json overwritten"
        );
    }
}

fn write_scene(path: &Path, extra: serde_json::Value) {
    let mut v = serde_json::to_value(morph_scene(serde_json::json!({}))).unwrap();
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

#[test]
fn bad_input_is_a_clear_error_and_overwrites_nothing() {
    let dir = tmpdir("bad");
    let out = dir.join("out");
    let untouched = sentinel_dir(&out);
    let sc = morph_scene(serde_json::json!({}));
    let run_err = |from: &Path, sc: &MorphScene| {
        let e = stage2::run(sc, from, &out, &quiet())
            .err()
            .expect("must fail");
        let msg = e.to_string();
        println!("bad input: {msg}");
        (e, msg)
    };
    let art_copy = |name: &str| {
        let d = dir.join(name);
        copy_dir(stage_one().parent().unwrap(), &d);
        d.join("defects.json")
    };

    // A missing artifact.
    let missing = dir.join("nowhere").join("defects.json");
    let (e, msg) = run_err(&missing, &sc);
    assert!(matches!(e, Stage2Error::Artifact(_)), "{e:?}");
    assert!(msg.contains(&missing.display().to_string()), "{msg}");
    untouched("missing artifact");

    // A mesh that no longer matches its checksum.
    let json = art_copy("mesh");
    let mesh = json.with_file_name("mesh.vtu");
    let mut bytes = std::fs::read(&mesh).unwrap();
    let k = bytes.len() / 2;
    bytes[k] = if bytes[k] == b'1' { b'2' } else { b'1' };
    std::fs::write(&mesh, bytes).unwrap();
    let (_, msg) = run_err(&json, &sc);
    assert!(
        msg.contains(&json.display().to_string()) && msg.contains("mesh.sha256"),
        "{msg}"
    );
    untouched("broken mesh");

    // An unknown schema version.
    let json = art_copy("schema");
    let text = std::fs::read_to_string(&json).unwrap();
    let text99 = text.replace("\"schema_version\": 1", "\"schema_version\": 99");
    assert_ne!(text, text99, "schema_version not found in the artifact");
    std::fs::write(&json, text99).unwrap();
    let (_, msg) = run_err(&json, &sc);
    assert!(
        msg.contains(&json.display().to_string())
            && msg.contains("schema_version")
            && msg.contains("99"),
        "{msg}"
    );
    untouched("schema version");

    // A scene for another particle count.
    let (e, msg) = run_err(
        stage_one(),
        &morph_scene(serde_json::json!({"particles": 13})),
    );
    assert!(
        matches!(
            e,
            Stage2Error::ParticleCount {
                want: 13,
                got: 12,
                ..
            }
        ),
        "{e:?}"
    );
    assert!(
        msg.contains("`particles`") && msg.contains(&stage_one().display().to_string()),
        "{msg}"
    );
    untouched("particle count");

    // Scene files: a grid too coarse for κ (layer 2.5 wide, h = 1: 2.5 cells), τ = 0 and τ < 0.
    for (name, extra, field) in [
        ("coarse", serde_json::json!({"h": 1.0}), "`h`"),
        ("tau0", serde_json::json!({"tau": 0.0}), "`tau`"),
        ("tauneg", serde_json::json!({"tau": -0.001}), "`tau`"),
    ] {
        let path = dir.join(format!("{name}.json"));
        write_scene(&path, extra);
        let msg = scene::load::<MorphScene>(&path)
            .expect_err("must fail")
            .to_string();
        println!("bad scene {name}: {msg}");
        assert!(
            msg.contains(&path.display().to_string()) && msg.contains(field),
            "{msg}"
        );
    }
    // The good scene file loads (the failures above are the edited fields).
    let good = dir.join("good.json");
    write_scene(&good, serde_json::json!({}));
    scene::load::<MorphScene>(&good).unwrap();

    // The binary: non-zero exit, message on stderr, nothing written.
    let cli = |scene_file: &Path, from: &Path| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_capsid"))
            .args(["morph", "--scene"])
            .arg(scene_file)
            .arg("--from")
            .arg(from)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        println!("capsid morph: exit {:?}, stderr: {err}", o.status.code());
        assert!(!o.status.success());
        err
    };
    let coarse = dir.join("coarse.json");
    let err = cli(&coarse, stage_one());
    assert!(
        err.contains(&coarse.display().to_string()) && err.contains("`h`"),
        "{err}"
    );
    untouched("capsid morph, coarse grid");
    let p13 = dir.join("p13.json");
    write_scene(&p13, serde_json::json!({"particles": 13}));
    let err = cli(&p13, stage_one());
    assert!(err.contains("`particles`"), "{err}");
    untouched("capsid morph, particle count");
    std::fs::remove_dir_all(dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// 9. Blow-up ends in the documented errors with a checkpoint.
// ---------------------------------------------------------------------------------------------

/// The checkpoint holds the last good state: step 0 here, finite.
fn assert_good_checkpoint(dir: &Path) {
    let (c, arrays) = read_ckpt(dir);
    assert_eq!(c["state"]["step"], 0, "checkpoint step");
    for f in ["state.phi", "state.rho"] {
        let (_, v) = arrays.iter().find(|(n, _)| n == f).unwrap();
        assert!(!v.is_empty() && v.iter().all(|x| x.is_finite()), "{f}");
    }
    assert!(!dir.join("summary.json").exists());
}

#[test]
fn blow_up_is_a_documented_error_with_a_checkpoint() {
    use capsid::diffuse::evolution::MorphError;
    use capsid::solvers::krylov::KrylovError;
    // τ = 10 with 5 GMRES iterations: the φ solve of step 1 cannot converge.
    let out = tmpdir("blowup-solver");
    let sc = morph_scene(
        serde_json::json!({"tau": 10.0, "t_end": 50.0, "max_iters": 5, "output_times": []}),
    );
    let e = stage2::run(&sc, stage_one(), &out, &quiet())
        .err()
        .expect("must fail");
    println!("blow-up, solver: {e}");
    let ck = out.join(stage2::CHECKPOINT_FILE).display().to_string();
    match &e {
        Stage2Error::Evolution {
            err:
                MorphError::Solver {
                    system: "phi",
                    step: 1,
                    err: KrylovError::NoConvergence { .. },
                },
            checkpoint,
        } => assert_eq!(checkpoint, &ck),
        other => panic!("unexpected error {other:?}"),
    }
    assert!(e.to_string().contains(&ck));
    assert_good_checkpoint(&out);
    std::fs::remove_dir_all(out).unwrap();

    // τ = 1 with ρ frozen: the linearised double well is not stable at this step, the energy
    // rises (measured: relative 4e4 at t = 1) and the driver's decay check stops the run.
    let out = tmpdir("blowup-energy");
    let sc = morph_scene(
        serde_json::json!({"tau": 1.0, "t_end": 5.0, "couple_density": false, "output_times": []}),
    );
    let e = stage2::run(&sc, stage_one(), &out, &quiet())
        .err()
        .expect("must fail");
    println!("blow-up, energy: {e}");
    match &e {
        Stage2Error::EnergyRise {
            rel,
            time,
            checkpoint,
            ..
        } => {
            assert!(*rel > 1e-9 && *time == 1.0, "{e}");
            assert_eq!(
                checkpoint,
                &out.join(stage2::CHECKPOINT_FILE).display().to_string()
            );
        }
        other => panic!("unexpected error {other:?}"),
    }
    assert_good_checkpoint(&out);
    std::fs::remove_dir_all(out).unwrap();

    // NaN in κ_N: an error of the φ solve, no panic, the state untouched.
    let (mut m, _) = morph_from_artifact(params(15.0, 0.0, 0.001, true), 0.6);
    let mid = m.grid.len() / 2;
    m.kappa_n[mid] = f64::NAN;
    let phi0 = m.state.phi.clone();
    let e = m.step().expect_err("must fail");
    println!("NaN kappa_N: {e}");
    assert!(
        matches!(
            e,
            MorphError::Solver {
                system: "phi",
                step: 1,
                err: KrylovError::NonFinite
            }
        ),
        "{e:?}"
    );
    assert_eq!(m.state.step, 0);
    assert_eq!(m.state.phi, phi0);
}

/// The bits of every field of a state, for comparisons that tell −0 from +0.
fn state_bits(s: &capsid::diffuse::evolution::MorphState) -> Vec<Vec<u64>> {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<u64>>();
    let inc = s.phi_increment.as_ref();
    vec![
        bits(&s.phi),
        bits(&s.rho),
        bits(&s.mu),
        vec![s.time.to_bits(), s.step as u64],
        s.density_spectral_tau
            .map(f64::to_bits)
            .into_iter()
            .collect(),
        inc.map(|i| i.cells.iter().map(|&c| c as u64).collect())
            .unwrap_or_default(),
        inc.map(|i| bits(&i.values)).unwrap_or_default(),
        inc.map(|i| vec![i.tau.to_bits()]).unwrap_or_default(),
    ]
}

/// `Morph::undo_step` takes the last step back bitwise (the driver relies on it instead of
/// keeping a copy of the state): with the band and the whole-grid φ solve, ρ coupled; the step
/// taken again repeats itself bitwise; only one step can be taken back, and a failed step leaves
/// nothing to take back.
#[test]
fn undo_step_restores_the_state_bitwise() {
    for solver in [PhiSolver::Band, PhiSolver::Full] {
        let mut p = params(15.0, 0.0, 0.001, true);
        p.phi_solver = solver;
        let (mut m, art) = morph_from_artifact(p, 0.6);
        m.kappa_n = ico_ddl(art.resolved.radius, 120.0).kappa_many(&cell_centres(&m.grid));
        assert!(!m.undo_step(), "{solver:?}: no step yet");
        m.step().unwrap();
        let before = state_bits(&m.state);
        m.step().unwrap();
        let after = state_bits(&m.state);
        for (f, name) in [(0, "phi"), (1, "rho"), (2, "mu")] {
            assert_ne!(before[f], after[f], "{solver:?}: the step changes {name}");
        }
        assert!(m.undo_step(), "{solver:?}");
        assert!(state_bits(&m.state) == before, "{solver:?}: undone bitwise");
        assert!(!m.undo_step(), "{solver:?}: one step back only");
        m.step().unwrap();
        assert!(
            state_bits(&m.state) == after,
            "{solver:?}: the step repeats"
        );
        // A step that fails changes nothing and leaves nothing to take back.
        let kept = m.kappa_n[m.grid.len() / 2];
        let mid = m.grid.len() / 2;
        m.kappa_n[mid] = f64::NAN;
        m.step().expect_err("NaN κ_N");
        m.kappa_n[mid] = kept;
        assert!(state_bits(&m.state) == after, "{solver:?}: a failed step");
        assert!(!m.undo_step(), "{solver:?}: nothing to take back");
    }
}

/// Run a scene that must be refused before anything is written; returns the message.
fn refused(name: &str, extra: serde_json::Value) -> String {
    let dir = tmpdir(name);
    let sc = morph_scene(extra);
    let err = stage2::run(&sc, stage_one(), &dir, &quiet())
        .err()
        .expect("must fail")
        .to_string();
    println!("{err}");
    assert!(!dir.exists() || std::fs::read_dir(&dir).unwrap().next().is_none());
    err
}

/// A box whose margin L − R cannot hold the interface layer (2.5 wide at κ = 0.6) is refused,
/// naming the fields, before anything is written.
#[test]
fn box_too_small_for_the_layer_is_refused() {
    let err = refused("smallbox", serde_json::json!({"box_scale": 1.3}));
    assert!(
        err.contains("box_half_width") && err.contains("box_scale"),
        "{err}"
    );
}

/// S < ε would make the density matrix indefinite: refused up front, naming the field.
#[test]
fn stabilization_below_epsilon_is_refused() {
    let err = refused("stab", serde_json::json!({"stabilization": 0.2}));
    assert!(
        err.contains("`stabilization`") && err.contains("0.4"),
        "{err}"
    );
}

// ---------------------------------------------------------------------------------------------
// Tension: split against implicit, and the profile-stability margin.
// ---------------------------------------------------------------------------------------------

/// Steps until `steps` or the first error; returns (steps done, the error, max φ iterations).
fn run_steps(m: &mut Morph, steps: usize) -> (usize, Option<String>, usize) {
    let mut it = 0;
    for s in 0..steps {
        match m.step() {
            Ok(st) => it = it.max(st.phi_iterations),
            Err(e) => return (s, Some(e.to_string()), it),
        }
    }
    (steps, None, it)
}

/// At τ = 0.1 with the density coupled, the tension σ = M_A(A − A₀) − ρμ is negative in parts of
/// the layer (ρμ ≈ 9 at the start) and the bending term with a soft κ_N = 10⁻² cannot hold the
/// backward diffusion −σw: the implicit σ makes the φ operator indefinite and GMRES stalls
/// (measured: relative residual 1.1e-3 after 1000 iterations at step 1; τσ² ≈ 8 ≫ 4γκ_N = 0.04),
/// the split scheme (σ⁻ explicit) converges (measured: ≤ 24 iterations per step). This is the
/// linear solve only: at this κ_N the margin is ≪ 1, and 3 steps are too few for the profile to
/// go (see the next test).
#[test]
fn split_tension_converges_where_implicit_stalls() {
    let mut results = Vec::new();
    for tension in [TensionScheme::Implicit, TensionScheme::Split] {
        let mut p = params(1.0, 0.0, 0.1, true);
        p.tension = tension;
        p.max_iters = 1000;
        let (mut m, _) = morph_from_artifact(p, 0.6);
        m.kappa_n.iter_mut().for_each(|k| *k = 1e-2);
        let res = run_steps(&mut m, 3);
        println!("{tension:?}: {res:?}");
        results.push(res);
    }
    let (imp, split) = (&results[0], &results[1]);
    assert!(
        imp.1.as_deref().is_some_and(|e| e.contains("phi solve")),
        "implicit: {imp:?}"
    );
    assert_eq!(split.0, 3, "split: {split:?}");
    assert!(split.2 < 150, "split: {split:?}");
}

/// The profile margin κ_N/((2/3)κ²|σ⁻|), a frozen-coefficient indicator, separates a soft
/// interface that loses its profile from a stiff one that keeps it: with uniform κ_N = 10⁻³ the
/// split scheme runs φ out of [−1, 2] and the run stops with the documented blow-up, the margin
/// of the failing step below 1 (measured: 3e-4 at step 1 where ρμ ≈ 9, 0.04–0.07 over the next
/// ~50 steps, 3e-5 at the blow-up at step 51); with κ_N = 20 (margin > 1 at every step, measured
/// min 6.0) the same steps keep φ in [−0.1, 1.1]. Margin > 1 does not exclude buckling (the
/// translation branch is unstable for wavenumbers k² < |σ|/κ_N), which keeps φ in [0, 1].
#[test]
fn profile_margin_predicts_the_profile_blow_up() {
    let mut p = params(1.0, 0.0, 0.1, true);
    p.tension = TensionScheme::Split;
    let (mut soft, _) = morph_from_artifact(p.clone(), 0.6);
    soft.kappa_n.iter_mut().for_each(|k| *k = 1e-3);
    let res = run_steps(&mut soft, 100);
    println!("kappa_N = 1e-3: {res:?}");
    let err = res.1.expect("soft interface must blow up");
    assert!(err.contains("phase field left"), "{err}");
    let at_failure = soft.last_profile_margin;
    println!("margin at the failing step {at_failure:.3e}");
    assert!(at_failure < 1.0, "{at_failure}");

    let (mut stiff, _) = morph_from_artifact(p, 0.6);
    stiff.kappa_n.iter_mut().for_each(|k| *k = 20.0);
    let mut min_margin = f64::INFINITY;
    for s in 0..res.0 + 1 {
        let st = stiff
            .step()
            .unwrap_or_else(|e| panic!("stiff step {s}: {e}"));
        min_margin = min_margin.min(st.profile_margin);
    }
    let (lo, hi) = stiff
        .state
        .phi
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    println!("kappa_N = 20: margin {min_margin:.3}, phi in [{lo:.4}, {hi:.4}]");
    assert!(min_margin > 1.0, "{min_margin}");
    assert!(lo > -0.1 && hi < 1.1, "[{lo}, {hi}]");
}

/// The D^{-½}-scaled DCT preconditioner carries the variation of κ_N: on a strongly varying DDL
/// κ_N (M_N = 1200, 12 defects) it needs fewer GMRES iterations than the mean-κ_N one, and both
/// give the same φ to the solver tolerance.
#[test]
fn scaled_preconditioner_needs_fewer_iterations() {
    use capsid::diffuse::evolution::PhiPreconditioner;
    let mut out = Vec::new();
    for pc in [PhiPreconditioner::Mean, PhiPreconditioner::Scaled] {
        let mut p = params(3.0, 0.0, 0.01, true);
        p.phi_solver = capsid::diffuse::evolution::PhiSolver::Full;
        p.preconditioner = pc;
        let (mut m, art) = morph_from_artifact(p, 0.6);
        m.kappa_n = ico_ddl(art.resolved.radius, 1200.0).kappa_many(&cell_centres(&m.grid));
        let st = m.step().unwrap();
        println!("{pc:?}: {} GMRES iterations", st.phi_iterations);
        out.push((st.phi_iterations, m.state.phi));
    }
    let (mean, scaled) = (&out[0], &out[1]);
    assert!(
        (scaled.0 as f64) < 0.8 * mean.0 as f64,
        "scaled {} vs mean {}",
        scaled.0,
        mean.0
    );
    let diff = mean
        .1
        .iter()
        .zip(&scaled.1)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(diff < 1e-5, "max |Δφ| = {diff:e}");
}

/// The spectral density preconditioner E^½F(−Δ_h)E^½ keeps the density CG convergent where the
/// Jacobi one stalls: the diffuse-PFC relaxation step at τ = 2 (at the scene default relax_tau 1
/// Jacobi needs over 4× the spectral count, near its limit).
/// Where both converge (τ = 0.01, solver tolerance 1e-12) they give the same ρ, and the spectral
/// one in fewer iterations.
#[test]
fn spectral_density_preconditioner_converges_where_jacobi_stalls() {
    use capsid::diffuse::evolution::{DensityPreconditioner, MorphError};
    use capsid::solvers::krylov::KrylovError;
    let run = |pc: DensityPreconditioner, tau: f64| {
        let mut p = params(15.0, 0.0, 0.001, true);
        p.density_preconditioner = pc;
        if tau < 1.0 {
            p.solver_tol = 1e-12;
        }
        let (mut m, _) = morph_from_artifact(p, 0.6);
        let res = m.relax_density(tau, 1);
        (res, m.state.rho)
    };
    // τ = 2: Jacobi stalls. At the scene default τ = 1 it needs 953 of the 1000 allowed
    // iterations (it stalled there with the closest-point ρ extension of numerics version ≤ 2),
    // the spectral CG 195.
    let (jac, _) = run(DensityPreconditioner::Jacobi, 2.0);
    let (spec, _) = run(DensityPreconditioner::Spectral, 2.0);
    println!("tau = 2: jacobi {jac:?}, spectral {spec:?}");
    match jac {
        Err(MorphError::Solver {
            system: "rho",
            err: KrylovError::NoConvergence { .. },
            ..
        }) => {}
        other => panic!("Jacobi at τ = 2 was expected to stall: {other:?}"),
    }
    let its = spec.expect("spectral converges at τ = 2 within max_iters = 1000");
    println!("spectral at tau = 2: {} CG iterations", its[0]);
    let (jac, _) = run(DensityPreconditioner::Jacobi, 1.0);
    let (spec, _) = run(DensityPreconditioner::Spectral, 1.0);
    println!("tau = 1: jacobi {jac:?}, spectral {spec:?}");
    let spec = spec.expect("spectral converges at τ = 1")[0];
    if let Ok(j) = jac {
        assert!(4 * spec < j[0], "spectral {spec} vs jacobi {}", j[0]);
    }
    let (j, rho_j) = run(DensityPreconditioner::Jacobi, 0.01);
    let (s, rho_s) = run(DensityPreconditioner::Spectral, 0.01);
    let (j, s) = (j.unwrap()[0], s.unwrap()[0]);
    let diff = rho_j
        .iter()
        .zip(&rho_s)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    println!("tau = 0.01: jacobi {j} iterations, spectral {s}; max |Δρ| = {diff:.2e}");
    assert!(s < j, "spectral {s} vs jacobi {j}");
    assert!(diff < 1e-9, "{diff:e}");
}

/// `Auto` (the default) follows `DensityPreconditioner::by_stiffness`. Where τ/h⁶ reaches
/// `FACTORED_STIFFNESS` (τ = 1 at h = 0.6, the relaxation step where Jacobi stalls) it runs the
/// factored CG: it converges, in as many iterations as `Factored` itself and to the same ρ, and
/// never switches to the spectral CG. Below (τ = 0.004, τ/h⁶ = 0.086) it starts with Jacobi and,
/// when Jacobi stalls (here forced: `max_iters` between the spectral and the Jacobi count),
/// continues with the spectral CG from Jacobi's last iterate and keeps the spectral CG for the
/// next step at that τ.
#[test]
fn auto_density_preconditioner_follows_the_stiffness_rule() {
    use capsid::diffuse::evolution::{DensityPreconditioner, FACTORED_STIFFNESS};
    let h = 0.6;
    let run = |pc: DensityPreconditioner, tau: f64, max_iters: usize, steps: usize| {
        let mut p = params(15.0, 0.0, 0.001, true);
        p.density_preconditioner = pc;
        p.max_iters = max_iters;
        let (mut m, _) = morph_from_artifact(p, h);
        let res = m.relax_density(tau, steps);
        (res, m.state.rho, m.state.density_spectral_tau)
    };
    assert!(1.0 / h.powi(6) >= FACTORED_STIFFNESS);
    let (auto, rho_a, spec_a) = run(DensityPreconditioner::Auto, 1.0, 1000, 2);
    let (fact, rho_f, _) = run(DensityPreconditioner::Factored, 1.0, 1000, 2);
    let (auto, fact) = (
        auto.expect("auto at τ = 1"),
        fact.expect("factored at τ = 1"),
    );
    println!("tau = 1: auto {auto:?}, factored {fact:?} CG iterations");
    assert_eq!(auto, fact);
    assert!(auto.iter().all(|&i| i < 1000), "{auto:?}");
    assert_eq!(spec_a, None);
    assert_eq!(rho_a, rho_f);

    let tau = 0.004;
    assert!(tau / h.powi(6) < FACTORED_STIFFNESS);
    let (j, _, _) = run(DensityPreconditioner::Jacobi, tau, 1000, 1);
    let (s, _, _) = run(DensityPreconditioner::Spectral, tau, 1000, 1);
    let (j, s) = (j.unwrap()[0], s.unwrap()[0]);
    println!("tau = {tau}: jacobi {j}, spectral {s} CG iterations");
    assert!(s < j, "spectral {s} vs jacobi {j}");
    let cap = (s + j) / 2;
    let (auto, _, spec) = run(DensityPreconditioner::Auto, tau, cap, 2);
    let auto = auto.expect("auto converges with the spectral fallback");
    println!("tau = {tau}, max_iters {cap}: auto {auto:?}");
    assert!(auto[0] > cap && auto[1] <= cap, "{auto:?}");
    assert_eq!(spec, Some(tau));
}

/// Iteration counts as h and τ shrink. One φ step (GMRES, DCT preconditioner, uniform κ_N, ρ
/// frozen) and one density step (CG, φ fixed) on the same sphere at h = 0.6, 0.4, 0.3 and
/// τ = 0.1, 0.01. Measured: the φ solve is flat (16, 12, 12 and 9, 8, 7 iterations), asserted as
/// within 2× of h = 0.6 while the cell count grows 8×. The spectral density CG is not flat: it
/// grows like h^-1.4 (56, 98, 151 and 20, 34, 55), against the h^-3 that the τh⁻⁶ condition
/// number of Jacobi gives (Jacobi: 383 then no convergence in 1000 at τ = 0.1; 125, 462, none at
/// τ = 0.01); asserted as an order below 2. Smaller τ never needs more iterations.
#[test]
fn preconditioned_iteration_counts_as_h_and_tau_shrink() {
    use capsid::diffuse::evolution::DensityPreconditioner;
    let mut rows = Vec::new();
    for tau in [0.1, 0.01] {
        for h in [0.6, 0.4, 0.3] {
            let (mut m, _) = morph_from_artifact(params(15.0, 0.0, tau, false), h);
            let phi_its = m.step().unwrap().phi_iterations;
            let mut dens = Vec::new();
            for pc in [
                DensityPreconditioner::Spectral,
                DensityPreconditioner::Jacobi,
            ] {
                let mut p = params(15.0, 0.0, tau, true);
                p.density_preconditioner = pc;
                let (mut m, _) = morph_from_artifact(p, h);
                dens.push(m.relax_density(tau, 1).map(|v| v[0]).ok());
            }
            println!(
                "tau = {tau}, h = {h}: cells {}, GMRES {phi_its}, CG spectral {:?}, CG jacobi {:?}",
                m.grid.len(),
                dens[0],
                dens[1]
            );
            rows.push((tau, h, phi_its, dens[0].expect("spectral CG converges")));
        }
    }
    for tau in [0.1, 0.01] {
        let r: Vec<_> = rows.iter().filter(|r| r.0 == tau).collect();
        let (phi0, cg0) = (r[0].2, r[0].3);
        for row in &r[1..] {
            assert!(
                row.2 <= 2 * phi0,
                "φ GMRES at τ = {tau}, h = {}: {} vs {phi0}",
                row.1,
                row.2
            );
        }
        let order = (r[2].3 as f64 / cg0 as f64).ln() / (r[0].1 / r[2].1).ln();
        println!("tau = {tau}: spectral density CG grows like h^-{order:.2}");
        assert!(order < 2.0, "density CG order in 1/h at τ = {tau}: {order}");
    }
    for i in 0..3 {
        assert!(
            rows[3 + i].2 <= rows[i].2 && rows[3 + i].3 <= rows[i].3,
            "{rows:?}"
        );
    }
}

/// A run in which the `auto` density CG falls back to the spectral preconditioner resumes
/// bitwise: the fallback τ is part of the checkpointed state. τ = 2⁻⁸ keeps `auto` on Jacobi
/// (τ/h⁶ = 0.084 below `FACTORED_STIFFNESS`); `max_iters` 40 makes Jacobi stall (it needs 75–81
/// iterations per step here with `max_iters` 1000, spectral 16–19; the φ solve, which the same cap
/// limits, needs fewer).
#[test]
fn resume_after_a_density_fallback_is_bitwise() {
    use capsid::diffuse::evolution::FACTORED_STIFFNESS;
    let tau = 0.00390625;
    assert!(tau / 0.6f64.powi(6) < FACTORED_STIFFNESS);
    let sc = morph_scene(serde_json::json!({
        "tau": tau, "t_end": 6.0 * tau, "output_times": [0.0, 6.0 * tau], "max_iters": 40,
        "rebuild_every": 0
    }));
    let (sa, sb, _, _) = straight_and_resumed(&sc, ("fallback_straight", "fallback_split"), |b| {
        let (ck, _) = read_ckpt(b);
        let st = &ck["state"];
        println!(
            "checkpoint density_spectral_tau = {}",
            st["density_spectral_tau"]
        );
        assert_eq!(st["density_spectral_tau"].as_f64(), Some(tau));
    });
    println!(
        "fallback run: CG {} per step straight, {} resumed",
        sa.mean_rho_iterations, sb.mean_rho_iterations
    );
    assert_eq!(sa.steps, 6);
    assert_eq!(
        (sa.mean_phi_iterations, sa.mean_rho_iterations),
        (sb.mean_phi_iterations, sb.mean_rho_iterations)
    );
    assert_eq!(
        sa.final_energies.rho_mass.to_bits(),
        sb.final_energies.rho_mass.to_bits()
    );
    assert_eq!(
        sa.final_energies.helfrich.to_bits(),
        sb.final_energies.helfrich.to_bits()
    );
}

/// The library entry point refuses S < ε too (`capsid morph` checks the scene field first, test
/// `stabilization_below_epsilon_is_refused`).
#[test]
fn morph_new_refuses_stabilization_below_epsilon() {
    use capsid::diffuse::evolution::MorphError;
    let g = cube(5.0, 0.6, 1.45);
    let n = g.len();
    let mut p = params(15.0, 0.0, 0.01, true);
    p.stabilization = 0.1;
    let phi = g.sample(|x| profile(5.0 - norm(x), KAPPA));
    match Morph::new(g, p, vec![1.0; n], phi, vec![-0.3; n]) {
        Err(
            e @ MorphError::Parameter {
                field: "stabilization",
                ..
            },
        ) => println!("{e}"),
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("S = 0.1 < ε = 0.4 was accepted"),
    }
}

#[test]
fn morph_new_refuses_a_negative_xi() {
    use capsid::diffuse::evolution::MorphError;
    let g = cube(5.0, 0.6, 1.45);
    let n = g.len();
    for xi in [-1e-6, f64::NAN] {
        let mut p = params(15.0, 0.0, 0.01, true);
        p.xi = xi;
        let phi = g.sample(|x| profile(5.0 - norm(x), KAPPA));
        match Morph::new(g, p, vec![1.0; n], phi, vec![-0.3; n]) {
            Err(e @ MorphError::Parameter { field: "xi", .. }) => println!("{e}"),
            Err(e) => panic!("wrong error: {e}"),
            Ok(_) => panic!("ξ = {xi} was accepted"),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The φ band
// ---------------------------------------------------------------------------------------------

/// max |φ_a − φ_b| over the grid.
fn max_phi_difference(a: &Morph, b: &Morph) -> f64 {
    a.state
        .phi
        .iter()
        .zip(&b.state.phi)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
}

/// Symmetric Hausdorff distance of the isosurfaces φ = ½ of two states on one grid.
fn iso_hausdorff(a: &Morph, b: &Morph) -> f64 {
    let mesh = |m: &Morph| {
        let s = extract_isosurface(&m.grid, &m.state.phi, 0.5, &[]).unwrap();
        capsid::io::TriMeshData {
            points: s.vertices,
            triangles: s.triangles,
            point_data: vec![],
        }
    };
    capsid::chart::stage2::hausdorff(&mesh(a), &mesh(b)).unwrap()
}

/// The band solve is the whole-grid solve up to the band tolerance: on the artifact's scene with
/// ρ coupled (DDL, 12 defects), 8 steps with both, solved to 1e-11, agree to below tol in φ at
/// every cell (the held cells sit within tol = 10⁻⁵ of bulk and move by far less), and the shapes
/// and energies agree to 1e-6. The band's error falls like tol²: the held cells' e_κ and their
/// pull on the core are O(tol²), so from tol = 10⁻³ to 10⁻⁴ to 10⁻⁵ the largest difference from
/// the whole grid in the asphericity and the energies shrinks by ≥ 30× (order ≥ 1.5) per decade.
#[test]
fn band_phi_solver_matches_the_full_grid() {
    use capsid::diffuse::evolution::{PhiSolver, DEFAULT_PHI_BAND_TOL};
    let run = |solver: PhiSolver, tol: f64| {
        let mut p = params(15.0, 0.0, 0.01, true);
        p.phi_solver = solver;
        p.phi_band_tol = tol;
        p.solver_tol = 1e-11;
        let (mut m, art) = morph_from_artifact(p, 0.6);
        m.kappa_n = ico_ddl(art.resolved.radius, 120.0).kappa_many(&cell_centres(&m.grid));
        let mut its = Vec::new();
        let mut cells = 0;
        for _ in 0..8 {
            let st = m.step().unwrap();
            its.push(st.phi_iterations);
            cells = st.phi_cells;
        }
        (m, its, cells)
    };
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(1e-300);
    let (full, its_full, cells_full) = run(PhiSolver::Full, DEFAULT_PHI_BAND_TOL);
    let ef = full.energies().unwrap();
    let af = iso_radius(&full).1;
    // The largest relative difference from the whole grid over asphericity and energies.
    let errors = |band: &Morph| {
        let eb = band.energies().unwrap();
        let ab = iso_radius(band).1;
        let e = [
            rel(af, ab),
            rel(ef.a_kappa, eb.a_kappa),
            rel(ef.v_kappa, eb.v_kappa),
            rel(ef.helfrich, eb.helfrich),
            rel(ef.pfc, eb.pfc),
            rel(ef.rho_mass, eb.rho_mass),
        ];
        e.into_iter().fold(0.0f64, f64::max)
    };
    let (band, its_band, cells_band) = run(PhiSolver::Band, DEFAULT_PHI_BAND_TOL);
    println!("full: {its_full:?} on {cells_full} cells; band: {its_band:?} on {cells_band} cells");
    assert!(cells_band < cells_full);
    let dphi = max_phi_difference(&full, &band);
    let eb = band.energies().unwrap();
    let ab = iso_radius(&band).1;
    let hd = iso_hausdorff(&full, &band);
    println!(
        "max |Δφ| {dphi:.3e}; Hausdorff {hd:.3e}; asphericity {af:.6e} vs {ab:.6e}; \
         A_κ rel {:.2e}, F_H rel {:.2e}, F_PFC rel {:.2e}",
        rel(ef.a_kappa, eb.a_kappa),
        rel(ef.helfrich, eb.helfrich),
        rel(ef.pfc, eb.pfc)
    );
    assert!(dphi < DEFAULT_PHI_BAND_TOL, "{dphi}");
    assert!(hd <= 0.01 * 0.6, "{hd}");
    assert!(rel(af, ab) < 1e-6, "{af} {ab}");
    for (a, b) in [
        (ef.a_kappa, eb.a_kappa),
        (ef.v_kappa, eb.v_kappa),
        (ef.helfrich, eb.helfrich),
        (ef.pfc, eb.pfc),
        (ef.rho_mass, eb.rho_mass),
    ] {
        assert!(rel(a, b) < 1e-6, "{a} vs {b}");
    }
    let err3 = errors(&run(PhiSolver::Band, 1e-3).0);
    let err4 = errors(&run(PhiSolver::Band, 1e-4).0);
    let err5 = errors(&band);
    println!(
        "largest relative difference from the whole grid: tol 1e-3 {err3:.2e}, 1e-4 {err4:.2e}, \
         1e-5 {err5:.2e}"
    );
    assert!(err3 >= 30.0 * err4, "{err3:.3e} vs {err4:.3e}");
    assert!(err4 >= 30.0 * err5, "{err4:.3e} vs {err5:.3e}");
}

/// The band solve's start changes only how it gets there: on the artifact's scene (8 steps,
/// ρ coupled, τ = 10⁻³ as in Fig 7.1), starting each step from the last step's increment ends
/// within 1e-8 of the zero start in φ and 1e-9 in the energies when both are solved to 1e-11, and
/// at the default `solver_tol` 1e-8 it takes at least 15 % fewer FGMRES iterations from the
/// second step on (the first has no increment). The state carries the increment, so a resumed
/// run repeats the straight one (the resume tests run with it).
#[test]
fn phi_guess_saves_iterations_and_ends_where_the_zero_start_does() {
    use capsid::diffuse::evolution::PhiGuess;
    let run = |guess: PhiGuess, solver_tol: f64, steps: usize| {
        let mut p = params(15.0, 0.0, 0.001, true);
        p.phi_guess = guess;
        p.solver_tol = solver_tol;
        let (mut m, art) = morph_from_artifact(p, 0.6);
        m.kappa_n = ico_ddl(art.resolved.radius, 120.0).kappa_many(&cell_centres(&m.grid));
        let its: Vec<usize> = (0..steps)
            .map(|_| m.step().unwrap().phi_iterations)
            .collect();
        assert_eq!(m.state.phi_increment.is_some(), guess == PhiGuess::LastStep);
        (m, its)
    };
    let (zero, its_zero) = run(PhiGuess::Zero, 1e-11, 8);
    let (last, its_last) = run(PhiGuess::LastStep, 1e-11, 8);
    let dphi = max_phi_difference(&zero, &last);
    let (ez, el) = (zero.energies().unwrap(), last.energies().unwrap());
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(1e-300);
    println!(
        "FGMRES per step at 1e-11: zero {its_zero:?}, last step {its_last:?}; max |Δφ| {dphi:.2e}"
    );
    assert!(dphi < 1e-8, "{dphi}");
    for (a, b) in [
        (ez.a_kappa, el.a_kappa),
        (ez.helfrich, el.helfrich),
        (ez.pfc, el.pfc),
        (ez.rho_mass, el.rho_mass),
    ] {
        assert!(rel(a, b) < 1e-9, "{a} vs {b}");
    }
    let (_, its_zero) = run(PhiGuess::Zero, 1e-8, 40);
    let (_, its_last) = run(PhiGuess::LastStep, 1e-8, 40);
    println!("FGMRES per step at 1e-8: zero {its_zero:?}, last step {its_last:?}");
    assert_eq!(its_zero[0], its_last[0]);
    let (sz, sl) = (
        its_zero[1..].iter().sum::<usize>(),
        its_last[1..].iter().sum::<usize>(),
    );
    assert!(sl as f64 <= 0.85 * sz as f64, "{sl} vs {sz}");
}

/// The box changes nothing once the band is off its walls: the artifact's scene (R = 6.3, DDL,
/// ρ coupled, 4 steps, solved to 1e-11 as in `band_phi_solver_matches_the_full_grid`) with the
/// margin L − R = 8.4 (the band reaches 6.7 from the interface at the defaults: core 4.9, pad and
/// ghost 1.8) and with it doubled (cell counts of the same parity, so the cell centres are the
/// same points up to the last bits) ends in the same shape and energies to round-off. The cell
/// counts are odd (49³ → 77³), so some cell centres lie on the stage-one mesh's mirror planes
/// x, y, z = 0. There the closest-point ρ extension used before was a tie between two mirror
/// facets, broken by the last bits of the centre's other coordinates, which differ between the
/// boxes: F_PFC then differed by 1.4e-4 and the ρ mass by 1.3e-5 (at t = 0 already), the
/// asphericity by 9e-6; the radial extension is continuous there (docs/performance.md). At the
/// scene's own margin 3.0 the band and the profile's tail reach the walls (φ ≈ 10⁻³ there) and
/// doubling it changed F_Helfrich by 2e-5.
#[test]
fn doubling_the_box_margin_changes_neither_shape_nor_energies() {
    let run = |extra: serde_json::Value, name: &str| {
        let out = tmpdir(name);
        let s = finished(stage2::run(&morph_scene(extra), stage_one(), &out, &quiet()).unwrap());
        let last = s.surfaces.last().unwrap();
        let mesh = capsid::io::read_vtu(&out.join(&last.file)).unwrap();
        (s, mesh)
    };
    let h = 0.6;
    // 49 cells: L = 14.7.
    let half0 = 0.5 * (49.0 - 1e-6) * h;
    let (s0, m0) = run(
        serde_json::json!({ "solver_tol": 1e-11, "box_half_width": half0 }),
        "margin1",
    );
    let n0 = s0.grid_cells[0];
    let mut n1 = (2.0 * (2.0 * s0.box_half_width - s0.radius) / h).ceil() as usize;
    n1 += (n1 - n0) % 2;
    let half = 0.5 * (n1 as f64 - 1e-6) * h;
    let (s1, m1) = run(
        serde_json::json!({ "solver_tol": 1e-11, "box_half_width": half }),
        "margin2",
    );
    let margin = |s: &MorphSummary| s.box_half_width - s.radius;
    assert_eq!(s1.grid_cells[0], n1);
    assert!(margin(&s0) > 8.0, "{}", margin(&s0));
    assert!(margin(&s1) >= 2.0 * margin(&s0) - 1e-9);
    let hd = capsid::chart::stage2::hausdorff(&m0, &m1).unwrap();
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(1e-300);
    let (e0, e1) = (&s0.final_energies, &s1.final_energies);
    println!(
        "margin {:.2} ({n0}³) -> {:.2} ({n1}³): Hausdorff {hd:.3e}, asphericity {:.6e} vs {:.6e}, \
         A_κ rel {:.2e}, F_H rel {:.2e}, F_PFC rel {:.2e}, ρ mass rel {:.2e}",
        margin(&s0),
        margin(&s1),
        s0.asphericity,
        s1.asphericity,
        rel(e0.a_kappa, e1.a_kappa),
        rel(e0.helfrich, e1.helfrich),
        rel(e0.pfc, e1.pfc),
        rel(e0.rho_mass, e1.rho_mass)
    );
    assert_eq!(s0.steps, s1.steps);
    assert!(hd <= 1e-6 * h, "{hd}");
    // Both sides, φ and ρ, to round-off of the 1e-11 solves.
    for (a, b) in [
        (e0.a_kappa, e1.a_kappa),
        (e0.v_kappa, e1.v_kappa),
        (e0.helfrich, e1.helfrich),
        (e0.pfc, e1.pfc),
        (e0.rho_mass, e1.rho_mass),
        (s0.asphericity, s1.asphericity),
    ] {
        assert!(rel(a, b) < 1e-9, "{a} vs {b}");
    }
}

/// The band preconditioner's iteration count does not grow with 1/h, τ or M_N: from the base
/// case (h = 0.6, τ = 0.01, M_N = 120, ρ frozen) halving h, τ × 10 and M_N × 10 each keep the
/// mean FGMRES count of 3 steps within 2× the base (the whole-grid DCT-preconditioned GMRES is
/// printed beside it for comparison).
#[test]
fn band_phi_iterations_stay_bounded_in_h_tau_and_m_n() {
    use capsid::diffuse::evolution::PhiSolver;
    let mean_its = |h: f64, tau: f64, m_n: f64, solver: PhiSolver| {
        let mut p = params(15.0, 0.0, tau, false);
        p.phi_solver = solver;
        let (mut m, art) = morph_from_artifact(p, h);
        m.kappa_n = ico_ddl(art.resolved.radius, m_n).kappa_many(&cell_centres(&m.grid));
        let its: usize = (0..3).map(|_| m.step().unwrap().phi_iterations).sum();
        its as f64 / 3.0
    };
    let cases = [
        ("base", 0.6, 0.01, 120.0),
        ("h / 2", 0.3, 0.01, 120.0),
        ("tau x 10", 0.6, 0.1, 120.0),
        ("M_N x 10", 0.6, 0.01, 1200.0),
    ];
    let mut band = Vec::new();
    for &(what, h, tau, m_n) in &cases {
        let b = mean_its(h, tau, m_n, PhiSolver::Band);
        let f = if h < 0.5 {
            f64::NAN
        } else {
            mean_its(h, tau, m_n, PhiSolver::Full)
        };
        println!("{what}: band {b:.1}, full {f:.1} iterations per step");
        band.push(b);
    }
    for (i, &(what, ..)) in cases.iter().enumerate().skip(1) {
        assert!(
            band[i] <= 2.0 * band[0],
            "{what}: {} vs base {}",
            band[i],
            band[0]
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Steady state (scene field `steady`): stops a settled sphere, not a faceting shell.
// ---------------------------------------------------------------------------------------------

/// Tolerances of both steady-state tests: over a window of 0.02, asphericity (floor 1e-3) and
/// energy changing by less than 1e-3 of themselves per unit time.
fn steady_fields() -> serde_json::Value {
    serde_json::json!({"window": 0.02, "asphericity_rate": 1e-3, "energy_rate": 1e-3})
}

/// The settled sphere: uniform κ_N (DDL with M_N = 0: κ_N = δκ_N = 1 everywhere), ρ frozen.
/// Measured at τ = 0.002 to t = 1: F_H falls 6.234 → 5.637 (t = 0.05) → 5.5927 (0.2) → 5.5910
/// (1.0) as the tanh profile relaxes and R drifts slowly (V 1042.9 → 1045.7), the relative energy
/// rate falls below 1e-3 near t = 0.22 and is 2.5e-4 at t = 1; A stays 1.4–2.0e-6.
fn settled_sphere() -> MorphScene {
    morph_scene(serde_json::json!({
        "stiffness": {"kind": "ddl", "m_n": 0.0, "delta": 1.0}, "couple_density": false,
        "rebuild_every": 0, "tau": 0.005, "t_end": 1.0, "output_times": [0.0, 1.0],
        "record_every": 2, "steady": steady_fields()
    }))
}

/// The settled sphere must end at a steady state well before the limit t_end.
#[test]
fn steady_criterion_stops_a_settled_sphere() {
    let sc = settled_sphere();
    let dir = tmpdir("steady-sphere");
    let s = finished(stage2::run(&sc, stage_one(), &dir, &quiet()).unwrap());
    let stop = s.stop.clone().unwrap();
    println!(
        "settled sphere: {stop:?}, asphericity {:.3e}",
        s.asphericity
    );
    assert_eq!(stop.reason, "steady", "{stop:?}");
    assert!(stop.time < 0.5 * sc.t_end, "{stop:?}");
    assert!(stop.asphericity_rate.unwrap() < 1e-3 && stop.energy_rate.unwrap() < 1e-3);
    assert_eq!(s.simulated_time, stop.time);
    // The summary says so, and the stop's surface is the last one written.
    let json = read_json(&dir.join("summary.json"));
    assert_eq!(json["stop"]["reason"], "steady");
    let last = s.surfaces.last().unwrap();
    assert_eq!(last.time, stop.time);
    assert!(dir.join(&last.file).exists());
    std::fs::remove_dir_all(dir).unwrap();
}

/// The DDL shell of 12 defects (M_N = 120) is still faceting at t = 0.05: with the same
/// tolerances the run goes on to t_end, and its rates at the end are far above them.
#[test]
fn steady_criterion_does_not_stop_a_faceting_shell() {
    let sc = morph_scene(serde_json::json!({
        "tau": 0.001, "t_end": 0.05, "output_times": [0.0, 0.05], "record_every": 2,
        "rebuild_every": 10, "steady": steady_fields()
    }));
    let dir = tmpdir("steady-facet");
    let s = finished(stage2::run(&sc, stage_one(), &dir, &quiet()).unwrap());
    let stop = s.stop.clone().unwrap();
    println!(
        "faceting shell: {stop:?}, asphericity {:.3e}",
        s.asphericity
    );
    assert_eq!(stop.reason, "t_end", "{stop:?}");
    assert!((stop.time - 0.05).abs() < 1e-9);
    assert!(
        stop.asphericity_rate.unwrap() > 1e-2 || stop.energy_rate.unwrap() > 1e-2,
        "{stop:?}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

/// The trend measure (the least-squares slope over the window's rows) makes the same calls: it
/// stops the settled sphere before its limit and lets the faceting shell run to t_end, its rates
/// there far above the tolerances.
#[test]
fn trend_criterion_stops_a_settled_sphere_and_not_a_faceting_shell() {
    let trend = |window: f64| {
        let mut st = steady_fields();
        st["window"] = serde_json::json!(window);
        st["measure"] = serde_json::json!("trend");
        st
    };
    let mut sphere = settled_sphere();
    // Rows every 0.01: a window of 0.04 holds five.
    sphere.steady = Some(serde_json::from_value(trend(0.04)).unwrap());
    let dir = tmpdir("steady-trend-sphere");
    let s = finished(stage2::run(&sphere, stage_one(), &dir, &quiet()).unwrap());
    let stop = s.stop.clone().unwrap();
    println!("settled sphere, trend: {stop:?}");
    assert_eq!(stop.reason, "steady", "{stop:?}");
    assert!(stop.time < 0.5 * sphere.t_end, "{stop:?}");
    assert!(stop.asphericity_rate.unwrap() < 1e-3 && stop.energy_rate.unwrap() < 1e-3);
    std::fs::remove_dir_all(dir).unwrap();

    let shell = morph_scene(serde_json::json!({
        "tau": 0.001, "t_end": 0.05, "output_times": [0.0, 0.05], "record_every": 2,
        "rebuild_every": 10, "steady": trend(0.02)
    }));
    let dir = tmpdir("steady-trend-facet");
    let s = finished(stage2::run(&shell, stage_one(), &dir, &quiet()).unwrap());
    let stop = s.stop.clone().unwrap();
    println!("faceting shell, trend: {stop:?}");
    assert_eq!(stop.reason, "t_end", "{stop:?}");
    assert!(
        stop.asphericity_rate.unwrap() > 1e-2 || stop.energy_rate.unwrap() > 1e-2,
        "{stop:?}"
    );
    // The rate reported is the slope of the written rows: recompute it from timeseries.json
    // (rows from the last one at or before t − window), over the window mean (above the floor).
    let ts = read_json(&dir.join("timeseries.json"));
    let col = |k: &str| column(&ts, k);
    let (t, a) = (col("time"), col("asphericity"));
    let j = t.iter().rposition(|&x| x <= 0.05 - 0.02 + 1e-12).unwrap();
    let (t, a) = (&t[j..], &a[j..]);
    let n = t.len() as f64;
    let (tm, am) = (t.iter().sum::<f64>() / n, a.iter().sum::<f64>() / n);
    let sty: f64 = t.iter().zip(a).map(|(x, y)| (x - tm) * (y - am)).sum();
    let stt: f64 = t.iter().map(|x| (x - tm) * (x - tm)).sum();
    let rate = (sty / stt).abs() / am.max(1e-3);
    assert!(n >= 10.0, "{n} rows in the window");
    assert!(
        (rate - stop.asphericity_rate.unwrap()).abs() < 1e-9 * rate,
        "recomputed {rate} against {stop:?}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

/// A run that stops at a steady state after a resume stops at the same step, bitwise.
#[test]
fn steady_stop_after_resume_is_bitwise() {
    let sc = settled_sphere();
    let (sa, sb, a, b) = straight_and_resumed(&sc, ("steady-straight", "steady-split"), |_| {});
    assert_eq!(sa.stop, sb.stop);
    assert_eq!(sa.stop.as_ref().unwrap().reason, "steady");
    assert_eq!(sa.steps, sb.steps);
    assert_eq!(
        sa.final_energies.helfrich.to_bits(),
        sb.final_energies.helfrich.to_bits()
    );
    assert_eq!(series(&a), series(&b));
    assert_eq!(sa.surfaces, sb.surfaces);
    std::fs::remove_dir_all(a).unwrap();
    std::fs::remove_dir_all(b).unwrap();
}

/// Bad `steady` fields are refused when the scene loads, naming the field.
#[test]
fn bad_steady_fields_are_refused() {
    let dir = tmpdir("steady-bad");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("scene.json");
    let cases = [
        (
            serde_json::json!({"window": 0.0, "asphericity_rate": 1e-3, "energy_rate": 1e-4}),
            "steady.window",
        ),
        (
            serde_json::json!({"window": 0.01, "asphericity_rate": 1e-3, "energy_rate": 1e-4}),
            "steady.window",
        ),
        (
            serde_json::json!({"window": 0.002, "asphericity_rate": -1.0, "energy_rate": 1e-4}),
            "steady.asphericity_rate",
        ),
        (
            serde_json::json!({"window": 0.002, "asphericity_rate": 1e-3, "energy_rate": 0.0}),
            "steady.energy_rate",
        ),
        (
            serde_json::json!({"window": 0.002, "asphericity_rate": 1e-3, "energy_rate": 1e-4, "floor": 1.0}),
            "floor",
        ),
    ];
    for (steady, field) in cases {
        write_scene(&path, serde_json::json!({ "steady": steady }));
        let err = scene::load::<MorphScene>(&path)
            .expect_err("must fail")
            .to_string();
        println!("{err}");
        assert!(
            err.contains(&path.display().to_string()) && err.contains(field),
            "{err}"
        );
    }
    write_scene(
        &path,
        serde_json::json!({"steady": {"window": 0.002, "asphericity_rate": 1e-3, "energy_rate": 1e-4}}),
    );
    assert!(scene::load::<MorphScene>(&path).is_ok());
    std::fs::remove_dir_all(dir).unwrap();
}

/// Where κ_N is large, √(c₀/κ_N) falls towards and below the lowest eigenvalues of the discrete L
/// of the sampled profile: without the floor on its mass term Q comes close to indefinite (on
/// Fig 7.3 it is, and the inner CG breaks down) and the FGMRES count rises. With the floor every
/// step at κ_N = 10⁴ stays on the band (`phi_cells` is the core, not the grid) within 2× the
/// FGMRES count of κ_N = 10² (counts with and without the floor: docs/performance.md).
#[test]
fn band_phi_solve_stays_on_the_band_where_kappa_n_is_large() {
    use capsid::diffuse::evolution::PhiSolver;
    let mut p = params(15.0, 0.0, 0.01, false);
    p.phi_solver = PhiSolver::Band;
    let mut counts = Vec::new();
    for kn in [1e2, 1e4] {
        let mut m = sphere(8.0, 0.6, p.clone(), |_| kn);
        let n = m.grid.len();
        let mut its = Vec::new();
        for step in 0..3 {
            let s = m.step().unwrap();
            println!(
                "κ_N = {kn:e}, step {step}: {} FGMRES, {} inner CG iterations, {} of {n} cells",
                s.phi_iterations, s.phi_inner_iterations, s.phi_cells
            );
            assert!(s.phi_cells < n, "κ_N = {kn}: step {step} left the band");
            its.push(s.phi_iterations);
        }
        counts.push(its);
    }
    for (step, (lo, hi)) in counts[0].iter().zip(&counts[1]).enumerate() {
        assert!(
            *hi <= 2 * *lo,
            "step {step}: {hi} at κ_N = 1e4 vs {lo} at 1e2"
        );
    }
}

/// Where κ_N is large φ overshoots past bulk within a step or two; the band core
/// {min(|φ|, |1 − φ|) > tol} solves those cells (the old core {tol < φ < 1 − tol} held them at
/// their overshoot). The artifact's scene at Fig 7.3's parameters (DDL M_N = 1200, M_A = 3,
/// τ = 0.01, ρ coupled), 3 steps with both solvers to 1e-11: overshoots beyond tol exist, and
/// A_κ, F_Helfrich and the asphericity agree to 1e-6 relative.
#[test]
fn band_phi_solver_matches_the_full_grid_where_phi_overshoots() {
    use capsid::diffuse::evolution::PhiSolver;
    let tol = capsid::diffuse::evolution::DEFAULT_PHI_BAND_TOL;
    let run = |solver: PhiSolver| {
        let mut p = params(3.0, 0.0, 0.01, true);
        p.phi_solver = solver;
        p.solver_tol = 1e-11;
        let (mut m, art) = morph_from_artifact(p, 0.6);
        m.kappa_n = ico_ddl(art.resolved.radius, 1200.0).kappa_many(&cell_centres(&m.grid));
        let mut over = Vec::new();
        for _ in 0..3 {
            m.step().unwrap();
            let n = m.state.phi.iter().filter(|&&f| f < -tol || f > 1.0 + tol);
            over.push(n.count());
        }
        (m, over)
    };
    let (full, over_full) = run(PhiSolver::Full);
    let (band, over_band) = run(PhiSolver::Band);
    let (ef, eb) = (full.energies().unwrap(), band.energies().unwrap());
    let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(1e-300);
    let (af, ab) = (iso_radius(&full).1, iso_radius(&band).1);
    println!(
        "cells past bulk by > tol: full {over_full:?}, band {over_band:?}; asphericity \
         {af:.6e} vs {ab:.6e}; A_κ rel {:.2e}, F_H rel {:.2e}",
        rel(ef.a_kappa, eb.a_kappa),
        rel(ef.helfrich, eb.helfrich)
    );
    assert!(over_full[..2].iter().any(|&c| c > 0), "{over_full:?}");
    assert!(rel(ef.a_kappa, eb.a_kappa) < 1e-6);
    assert!(rel(ef.helfrich, eb.helfrich) < 1e-6);
    assert!(rel(af, ab) < 1e-6, "{af} {ab}");
}

/// A checkpoint of version 4 (before the band step's increment, numerics version 5), checksum
/// intact, is refused on resume, naming the version.
#[test]
fn version_4_checkpoint_is_refused() {
    let sc = morph_scene(serde_json::json!({}));
    let out = tmpdir("ckpt-v4");
    stopped_after(&sc, &out, 1);
    let (meta, arrays) = read_ckpt(&out);
    assert_eq!(stage2::CHECKPOINT_VERSION, 5);
    write_ckpt(&out, 4, &meta, &arrays);
    let msg = refused_resume(&sc, &out).to_string();
    println!("{msg}");
    assert!(msg.contains("schema_version") && msg.contains('4'), "{msg}");
    assert!(!out.join("summary.json").exists());
    std::fs::remove_dir_all(out).unwrap();
}

/// The checkpoint carries the band step's increment after a band step; one whose increment
/// arrays are missing, of unequal length, not increasing cells of the grid or not finite
/// (checksum intact) is refused on resume, naming the array.
#[test]
fn checkpoint_with_a_broken_phi_increment_is_refused() {
    let sc = morph_scene(serde_json::json!({}));
    let out = tmpdir("ckpt-increment");
    stopped_after(&sc, &out, 2);
    let (meta, arrays) = read_ckpt(&out);
    assert!(meta["state"]["phi_increment_tau"].as_f64().unwrap() > 0.0);
    let (cells, values) = ("state.phi_increment.cells", "state.phi_increment.values");
    let n_inc = arrays.iter().find(|(n, _)| n == cells).unwrap().1.len();
    assert!(n_inc > 1);
    for (what, named) in [
        ("missing", values),
        ("short", values),
        ("unsorted", cells),
        ("non-finite", values),
    ] {
        let mut arrays = arrays.clone();
        match what {
            "missing" => arrays.retain(|(n, _)| n != values),
            "short" => arrays
                .iter_mut()
                .find(|(n, _)| n == values)
                .unwrap()
                .1
                .truncate(n_inc - 1),
            "unsorted" => arrays
                .iter_mut()
                .find(|(n, _)| n == cells)
                .unwrap()
                .1
                .swap(0, 1),
            _ => arrays.iter_mut().find(|(n, _)| n == values).unwrap().1[0] = f64::NAN,
        }
        write_ckpt(&out, stage2::CHECKPOINT_VERSION, &meta, &arrays);
        let msg = refused_resume(&sc, &out).to_string();
        println!("{what}: {msg}");
        assert!(msg.contains(named), "{what}: {msg}");
        assert!(!out.join("summary.json").exists());
    }
    std::fs::remove_dir_all(out).unwrap();
}

/// The scratch pool of the step stays the same size from step to step, with either φ solver and
/// with ρ coupled or frozen: every vector it hands out comes back, and no path adds one (a fresh
/// e_κ put back each step grew it by a grid vector per step).
#[test]
fn scratch_pool_does_not_grow_from_step_to_step() {
    for (solver, couple) in [
        (PhiSolver::Band, true),
        (PhiSolver::Band, false),
        (PhiSolver::Full, true),
    ] {
        let mut p = params(15.0, 0.0, 0.01, couple);
        p.phi_solver = solver;
        let (mut m, _) = morph_from_artifact(p, 0.6);
        let mut sizes = Vec::new();
        for _ in 0..6 {
            m.step().unwrap();
            sizes.push(m.pooled_vectors());
        }
        assert!(
            sizes[2..].iter().all(|&s| s == sizes[2]),
            "{solver:?}, coupled {couple}: pool sizes {sizes:?}"
        );
    }
}

/// A run's summary carries this build's numerics version, and `capsid check-run` accepts it; a
/// summary of an older build (the field lower, or absent: version 1) is refused, naming the field,
/// so that `make` reruns it.
#[test]
fn check_run_refuses_results_of_older_numerics() {
    use capsid::stage2::NUMERICS_VERSION;
    let sc = morph_scene(serde_json::json!({}));
    let d = tmpdir("numerics");
    let s = finished(stage2::run(&sc, stage_one(), &d, &quiet()).unwrap());
    assert_eq!(s.numerics_version, NUMERICS_VERSION);
    let check = |p: &Path| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_capsid"))
            .args(["check-run", p.to_str().unwrap()])
            .output()
            .unwrap();
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stderr).to_string(),
        )
    };
    let f = d.join("summary.json");
    assert!(check(&f).0);
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&f).unwrap()).unwrap();
    v["numerics_version"] = serde_json::json!(NUMERICS_VERSION - 1);
    let old = d.join("older.json");
    std::fs::write(&old, serde_json::to_string(&v).unwrap()).unwrap();
    let (ok, err) = check(&old);
    assert!(
        !ok && err.contains("numerics_version") && err.contains("older.json"),
        "{err}"
    );
    v.as_object_mut().unwrap().remove("numerics_version");
    std::fs::write(&old, serde_json::to_string(&v).unwrap()).unwrap();
    let (ok, err) = check(&old);
    assert!(!ok && err.contains("version 1"), "{err}");
    // A checkpoint of this build is current too.
    let c = tmpdir("numerics_ckpt");
    stopped_after(&sc, &c, 2);
    let ck = c.join(stage2::CHECKPOINT_FILE);
    assert!(check(&ck).0);
    let (ok, err) = check(&c.join("no_such_checkpoint.bin"));
    assert!(!ok && err.contains("no_such_checkpoint.bin"), "{err}");
    // The same checkpoint stamped with an older numerics version: check-run says so, and a
    // resume is refused naming the field, with the checkpoint left as it was.
    let (mut head, arrays) = read_ckpt(&c);
    head["numerics_version"] = serde_json::json!(NUMERICS_VERSION - 1);
    write_ckpt(&c, stage2::CHECKPOINT_VERSION, &head, &arrays);
    let before = std::fs::read(&ck).unwrap();
    let (ok, err) = check(&ck);
    assert!(!ok && err.contains("numerics_version"), "{err}");
    let e = refused_resume(&sc, &c);
    assert!(
        matches!(e, Stage2Error::Checkpoint { .. }) && e.to_string().contains("numerics_version"),
        "{e}"
    );
    assert_eq!(std::fs::read(&ck).unwrap(), before);
    let _ = std::fs::remove_dir_all(&d);
    let _ = std::fs::remove_dir_all(&c);
}

// ---------------------------------------------------------------------------------------------
// Adaptive time step (scene field `adaptive`, src/stage2/adaptive.rs).
// ---------------------------------------------------------------------------------------------

/// The final surface of a finished run in `dir`.
fn final_surface(dir: &Path, s: &MorphSummary) -> capsid::io::TriMeshData {
    capsid::io::read_vtu(&dir.join(&s.surfaces.last().unwrap().file)).unwrap()
}

/// The faceting 12-defect shell (M_N = 120, ρ coupled, κ_N rebuilt every 0.01) to t = 0.05,
/// against a fixed τ = 0.0005 (the reference): the adaptive step at tol = 10⁻³ is at least as
/// close to it as the fixed τ = 0.001 it starts from (measured Hausdorff 1.54e-2 against
/// 1.97e-2, with 73 steps against 50), ≤ 0.05 h, and its distance falls with tol (5.78e-2 at
/// 10⁻², 28 steps). Early in the faceting the steps stay near the fixed one; the adaptive step
/// pays where the shape slows down (Fig 7.1, docs/performance.md).
#[test]
fn adaptive_step_reproduces_the_fixed_step_shape() {
    let base = serde_json::json!({
        "t_end": 0.05, "output_times": [0.0, 0.05], "record_every": 5, "rebuild_every": 10
    });
    let run = |name: &str, extra: serde_json::Value| {
        let mut v = base.clone();
        for (k, x) in extra.as_object().unwrap() {
            v[k] = x.clone();
        }
        let dir = tmpdir(name);
        let s = finished(stage2::run(&morph_scene(v), stage_one(), &dir, &quiet()).unwrap());
        let surf = final_surface(&dir, &s);
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(
            (s.simulated_time - 0.05).abs() < 1e-12,
            "{}",
            s.simulated_time
        );
        (s, surf)
    };
    let hd = |a: &capsid::io::TriMeshData, b: &capsid::io::TriMeshData| {
        capsid::chart::stage2::hausdorff(a, b).unwrap()
    };
    let (_, fine) = run(
        "adapt-fine",
        serde_json::json!({"tau": 0.0005, "rebuild_every": 20}),
    );
    let (fixed, fixed_s) = run("adapt-fixed", serde_json::json!({"tau": 0.001}));
    assert!(fixed.step_control.is_none());
    let d_fixed = hd(&fine, &fixed_s);
    let mut d = Vec::new();
    for tol in [1e-2, 1e-3] {
        let (ad, ad_s) = run(
            &format!("adapt-{tol}"),
            serde_json::json!({"tau": 0.001, "adaptive": {"tol": tol, "tau_max": 0.01}}),
        );
        let c = ad.step_control.clone().unwrap();
        d.push(hd(&fine, &ad_s));
        println!(
            "adaptive tol {tol}: {} steps ({c:?}), Hausdorff to τ = 0.0005 {:.3e} (fixed τ = 0.001, {} steps: {d_fixed:.3e})",
            ad.steps,
            d[d.len() - 1],
            fixed.steps
        );
        assert!(c.max_error <= tol, "{c:?}");
    }
    assert!(d[1] <= d_fixed, "{d:?} against {d_fixed}");
    assert!(d[1] <= 0.05 * 0.6, "{d:?}");
    assert!(d[1] < 0.5 * d[0], "{d:?}");
}

/// With ρ frozen and a first step of τ = 1 (where the fixed step's energy rises and the run
/// stops: `blow_up_is_a_documented_error_with_a_checkpoint`), the adaptive step takes such
/// steps again shorter and runs to t_end with the shape energy falling at every row (measured:
/// 48 steps, 17 taken again, τ from 5.9e-4 to 0.35; F 1893 → 1359).
#[test]
fn adaptive_step_keeps_the_energy_falling_where_the_fixed_step_fails() {
    let sc = morph_scene(serde_json::json!({
        "tau": 1.0, "t_end": 2.0, "couple_density": false, "output_times": [0.0, 2.0],
        "record_every": 1, "rebuild_every": 0,
        "adaptive": {"tol": 1e-2, "tau_max": 1.0, "tau_min": 1e-4}
    }));
    let dir = tmpdir("adapt-energy");
    let s = finished(stage2::run(&sc, stage_one(), &dir, &quiet()).unwrap());
    let ts = read_json(&dir.join("timeseries.json"));
    let col = |k: &str| column(&ts, k);
    let (fh, pa, pv) = (
        col("f_helfrich"),
        col("penalty_area"),
        col("penalty_volume"),
    );
    let e: Vec<f64> = (0..fh.len()).map(|i| fh[i] + pa[i] + pv[i]).collect();
    let c = s.step_control.clone().unwrap();
    println!(
        "adaptive, rho frozen: {} steps, {c:?}; energy {:.6} -> {:.6}",
        s.steps,
        e[0],
        e[e.len() - 1]
    );
    assert_eq!(col("tau").len(), e.len());
    assert!(c.retried > 0 && c.tau_longest > 0.1, "{c:?}");
    assert!(e.windows(2).all(|w| w[1] <= w[0] * (1.0 + 1e-9)), "{e:?}");
    assert!(e[e.len() - 1] < 0.8 * e[0]);
    assert_eq!(s.simulated_time, 2.0);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// An adaptive run stopped and resumed takes the same steps as a straight one, bitwise (the
/// controller and φ before the last step are in the checkpoint): stopped after 3 steps with a
/// history (no κ_N rebuild), and stopped right after a rebuild (period 0.001, tol 0.1: the first
/// step of 0.0005 without an estimate, the second landing on t = 0.001 with one, then the
/// rebuild, which clears the history).
#[test]
fn adaptive_resume_is_bitwise() {
    let cases = [
        (serde_json::json!(0), 1e-3, 3, true),
        (serde_json::json!(1), 1e-1, 2, false),
    ];
    for (rebuild, tol, stop, history) in cases {
        let sc = morph_scene(serde_json::json!({
            "t_end": 0.02, "output_times": [0.0, 0.01, 0.02], "rebuild_every": rebuild,
            "adaptive": {"tol": tol, "tau_max": 0.005}
        }));
        let names = (
            format!("adapt-straight-{stop}"),
            format!("adapt-split-{stop}"),
        );
        let (sa, sb, a, b) = straight_and_resumed_after(&sc, (&names.0, &names.1), stop, |b| {
            let (c, arrays) = read_ckpt(b);
            let has = arrays.iter().any(|(n, _)| n == "adaptive.phi_prev");
            assert_eq!(has, history, "{}", c["control"]);
            assert_eq!(c["control"]["tau_last"].as_f64().unwrap() > 0.0, history);
        });
        let (ta, tb) = (series(&a), series(&b));
        assert_eq!(ta, tb);
        assert!(!ta["tau"].as_array().unwrap().is_empty());
        assert_eq!(sa.step_control, sb.step_control);
        assert_eq!(sa.steps, sb.steps);
        assert_eq!(
            sa.final_energies.helfrich.to_bits(),
            sb.final_energies.helfrich.to_bits()
        );
        assert_eq!(sa.surfaces, sb.surfaces);
        let last = &sa.surfaces.last().unwrap().file;
        assert_eq!(
            std::fs::read(a.join(last)).unwrap(),
            std::fs::read(b.join(last)).unwrap()
        );
        println!(
            "adaptive resume (rebuild_every {rebuild}): {} steps, {:?}",
            sa.steps, sa.step_control
        );
        std::fs::remove_dir_all(a).unwrap();
        std::fs::remove_dir_all(b).unwrap();
    }
}

/// A checkpoint whose arrays do not fit is refused naming the array: the adaptive history
/// missing, or a field of the wrong length; the file is left as it was.
#[test]
fn checkpoint_with_a_missing_or_short_array_is_refused() {
    let sc = morph_scene(serde_json::json!({
        "t_end": 0.02, "output_times": [0.0, 0.02], "rebuild_every": 0,
        "adaptive": {"tol": 1e-3, "tau_max": 0.005}
    }));
    let d = tmpdir("ckpt-arrays");
    stopped_after(&sc, &d, 3);
    let ck = d.join(stage2::CHECKPOINT_FILE);
    let (head, arrays) = read_ckpt(&d);
    let cases: [(&str, &str); 2] = [
        ("adaptive.phi_prev", "is missing"),
        ("state.rho", "entries"),
    ];
    for (name, what) in cases {
        let mut named: Vec<(String, Vec<f64>)> = arrays
            .iter()
            .filter(|(n, _)| what != "is missing" || n != name)
            .cloned()
            .collect();
        if what == "entries" {
            named.iter_mut().find(|(n, _)| n == name).unwrap().1.pop();
        }
        write_ckpt(&d, stage2::CHECKPOINT_VERSION, &head, &named);
        let before = std::fs::read(&ck).unwrap();
        let e = refused_resume(&sc, &d);
        let msg = e.to_string();
        assert!(
            matches!(e, Stage2Error::Checkpoint { .. })
                && msg.contains(&format!("`{name}`"))
                && msg.contains(what),
            "{msg}"
        );
        assert_eq!(std::fs::read(&ck).unwrap(), before);
    }
    std::fs::remove_dir_all(&d).unwrap();
}

// ---------------------------------------------------------------------------------------------
// The cycle of the band solve's inner Q solves (scene field `phi_q_cycle`).
// ---------------------------------------------------------------------------------------------

/// Mean FGMRES iterations of 3 φ steps (ρ frozen, κ_N = 120, τ = 0.001, M_A = 15) of a tanh
/// sphere of radius 7 and width κ = h in the box [−9.6, 9.6]³.
fn thin_sphere_iterations(kappa: f64, cycle: capsid::diffuse::evolution::PhiQCycle) -> f64 {
    let (r, half) = (7.0, 9.6);
    let g = Grid::from_box([-half; 3], [half; 3], kappa).unwrap();
    let phi = g.sample(|x| profile(r - norm(x), kappa));
    let n = g.len();
    let mut p = params(15.0, 0.0, 0.001, false);
    p.kappa = kappa;
    p.phi_q_cycle = cycle;
    let mut m = Morph::new(g, p, vec![120.0; n], phi, vec![-0.3; n]).unwrap();
    let its: usize = (0..3).map(|_| m.step().unwrap().phi_iterations).sum();
    its as f64 / 3.0
}

/// Halving κ = h (the thin-interface limit) leaves the FGMRES count of the three-level cycles
/// (Jacobi and red–black) within 25 % of itself, where the two-level cycle's grows by more; the
/// red–black cycle needs no more iterations than the Jacobi one at κ = h = 0.3.
#[test]
fn three_level_q_cycle_keeps_the_count_when_kappa_and_h_halve() {
    use capsid::diffuse::evolution::PhiQCycle;
    let (mut ratio, mut thin) = (Vec::new(), Vec::new());
    for cycle in [
        PhiQCycle::TwoLevel,
        PhiQCycle::ThreeLevel,
        PhiQCycle::RedBlack,
    ] {
        let (a, b) = (
            thin_sphere_iterations(0.6, cycle),
            thin_sphere_iterations(0.3, cycle),
        );
        println!("{cycle:?}: κ = h = 0.6 {a:.1}, 0.3 {b:.1} FGMRES iterations per step");
        ratio.push(b / a);
        thin.push(b);
    }
    assert!(ratio[1] <= 1.25, "three-level: {}", ratio[1]);
    assert!(ratio[2] <= 1.25, "red–black: {}", ratio[2]);
    assert!(
        ratio[0] > ratio[1],
        "two-level {} against three-level {}",
        ratio[0],
        ratio[1]
    );
    assert!(
        thin[2] <= thin[1],
        "red–black {} against Jacobi {}",
        thin[2],
        thin[1]
    );
}

/// Runs with `"phi_q_cycle": "three_level"` and `"red_black"` (the default) end where the
/// two-level run (the default up to numerics version 2) does, to the solves' tolerance (all at
/// solver_tol 1e-11), with fewer FGMRES iterations.
#[test]
fn three_level_q_cycle_run_matches_the_two_level_run() {
    let run = |cycle: &str| {
        let out = tmpdir(&format!("qcycle-{cycle}"));
        let sc = morph_scene(serde_json::json!({ "solver_tol": 1e-11, "phi_q_cycle": cycle }));
        let s = finished(stage2::run(&sc, stage_one(), &out, &quiet()).unwrap());
        let _ = std::fs::remove_dir_all(out);
        s
    };
    let two = run("two_level");
    for cycle in ["three_level", "red_black"] {
        let other = run(cycle);
        let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(1e-300);
        let (e2, e3) = (&two.final_energies, &other.final_energies);
        println!(
            "{cycle}: FGMRES per step {:.1} -> {:.1}; asphericity {:.3e} rel {:.1e}, F_H rel {:.1e}, F_PFC rel {:.1e}",
            two.mean_phi_iterations,
            other.mean_phi_iterations,
            two.asphericity,
            rel(two.asphericity, other.asphericity),
            rel(e2.helfrich, e3.helfrich),
            rel(e2.pfc, e3.pfc)
        );
        assert_eq!(two.steps, other.steps);
        assert!(other.mean_phi_iterations < two.mean_phi_iterations);
        for (a, b) in [
            (e2.a_kappa, e3.a_kappa),
            (e2.v_kappa, e3.v_kappa),
            (e2.helfrich, e3.helfrich),
            (e2.pfc, e3.pfc),
            (two.asphericity, other.asphericity),
        ] {
            assert!(rel(a, b) < 1e-8, "{cycle}: {a} vs {b}");
        }
    }
}
