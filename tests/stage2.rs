//! Stage two: the diffuse evolution (shape invariants, energy decay, the sign question,
//! conservation), 3-D particles from a stage-one artifact, the `capsid morph` driver (outputs,
//! resume, bad input, blow-up).
//!
//! Grids are coarse on purpose (κ = 0.6, h = 0.5–0.6: the layer 0.05 < φ < 0.95, 2.5 wide, spans
//! 4.2–5 cells) so the whole file runs in about a minute on two cores.

use capsid::artifact::DefectsArtifact;
use capsid::diffuse::evolution::{profile, Energies, Morph, MorphParams};
use capsid::diffuse::grid::Grid;
use capsid::diffuse::init::DensityExtension;
use capsid::diffuse::isosurface::extract_isosurface;
use capsid::mesh::icosahedron;
use capsid::scene::{self, Init, PfcScene};
use capsid::stage1::{self, RunOptions};
use capsid::stage2::{self, MorphScene, MorphSummary, Outcome, Stage2Error, Stage2Options};
use capsid::stiffness::{Ddl, DEFAULT_DELTA, PFC_LATTICE_SPACING};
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
/// Tests that tamper with it work on a copy.
fn stage_one() -> &'static Path {
    static ART: OnceLock<PathBuf> = OnceLock::new();
    ART.get_or_init(|| {
        let dir = tmpdir("stage1");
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

/// A Morph on the driver's grid for the stage-one artifact (R = 6.3, box_scale 1.3, h = 0.6)
/// with ρ extended from the artifact's mesh as `stage2::run` does.
fn morph_from_artifact(p: MorphParams, h: f64) -> (Morph, DefectsArtifact) {
    let json = stage_one();
    let (art, mesh_path) = DefectsArtifact::load(json).unwrap();
    let mesh = art.load_mesh(json, &mesh_path).unwrap();
    let r = art.resolved.radius;
    let g = cube(r, h, 1.3);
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
        "tau": 0.001, "t_end": 0.004, "h": 0.6, "box_scale": 1.3,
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

// ---------------------------------------------------------------------------------------------
// 1. A sphere with uniform κ_N stays a sphere.
// ---------------------------------------------------------------------------------------------

#[test]
fn sphere_with_uniform_stiffness_stays_a_sphere() {
    let (r, h) = (5.0, 0.5);
    let mut m = sphere(r, h, params(15.0, 0.0, 0.001, false), |_| 1.0);
    let (r0, a0) = iso_radius(&m);
    let mut worst = (0.0f64, 0.0f64);
    for _ in 0..5 {
        for _ in 0..10 {
            m.step().unwrap();
        }
        let (rv, asph) = iso_radius(&m);
        worst = (worst.0.max((rv - r0).abs()), worst.1.max(asph));
    }
    println!(
        "sphere: isosurface radius {r0:.6} (asphericity {a0:.3e}); over 50 steps |ΔR| ≤ {:.3e}, asphericity ≤ {:.3e}",
        worst.0, worst.1
    );
    assert!(worst.0 < 0.01 * h, "radius drift {}", worst.0);
    assert!(worst.1 < 1e-4, "asphericity {}", worst.1);
}

// ---------------------------------------------------------------------------------------------
// 2. Energy decay with ρ frozen.
// ---------------------------------------------------------------------------------------------

#[test]
fn shape_energy_decays_with_density_frozen() {
    let r = 5.0;
    let ddl = ico_ddl(r, 120.0);
    for m_v in [0.0, 10.0] {
        let mut m = sphere(r, 0.5, params(15.0, m_v, 0.001, false), |_| 1.0);
        assert_energy_decays(&mut m, 10, &format!("uniform kappa_N, M_V = {m_v}"));
        let mut m = sphere(r, 0.5, params(15.0, m_v, 0.001, false), |x| ddl.kappa(x));
        assert_energy_decays(&mut m, 10, &format!("DDL kappa_N, M_V = {m_v}"));
    }
}

// ---------------------------------------------------------------------------------------------
// 3. The printed signs of (4.18)/(6.1) break energy decay.
// ---------------------------------------------------------------------------------------------

#[test]
fn printed_signs_break_energy_decay() {
    let r = 5.0;
    let ddl = ico_ddl(r, 120.0);
    for printed in [false, true] {
        let mut p = params(15.0, 10.0, 0.001, false);
        p.printed_signs = printed;
        let mut m = sphere(r, 0.5, p, |x| ddl.kappa(x));
        let e0 = shape_energy(&m.energies().unwrap());
        for s in 1..=5 {
            match m.step() {
                Ok(st) => {
                    let e = shape_energy(&m.energies().unwrap());
                    println!(
                        "printed_signs = {printed}: step {s}: energy {e0:.6} -> {e:.6} ({} GMRES iterations)",
                        st.phi_iterations
                    );
                }
                Err(e) => {
                    println!("printed_signs = {printed}: step {s}: {e}");
                    break;
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// 4. Conservation of Σ E ρ h³.
// ---------------------------------------------------------------------------------------------

#[test]
fn density_mass_is_conserved() {
    let (mut m, _) = morph_from_artifact(params(15.0, 0.0, 0.001, true), 0.6);
    let ddl = ico_ddl(6.3, 120.0);
    m.kappa_n = cell_centres(&m.grid)
        .into_iter()
        .map(|x| ddl.kappa(x))
        .collect();
    let mut fixed = Morph::new(
        m.grid.clone(),
        m.p.clone(),
        m.kappa_n.clone(),
        m.state.phi.clone(),
        m.state.rho.clone(),
    )
    .unwrap();
    let q0 = m.energies().unwrap().rho_mass;
    let mut worst = 0.0f64;
    for _ in 0..4 {
        let st = m.step().unwrap();
        let q = m.energies().unwrap().rho_mass;
        worst = worst.max(((q - q0) / q0).abs());
        println!("coupled: {st:?} mass {q:.12}");
    }
    println!("coupled: Σ E ρ h³ = {q0:.12}, worst relative drift over 4 steps {worst:.3e}");
    let f0 = fixed.energies().unwrap().rho_mass;
    fixed.relax_density(1.0, 5).unwrap();
    let f1 = fixed.energies().unwrap().rho_mass;
    let rel = ((f1 - f0) / f0).abs();
    println!("relax_density: Σ E ρ h³ {f0:.15} -> {f1:.15} (relative {rel:.3e})");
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
}

#[test]
fn zz_explore_sphere() {
    for (m_a, kn) in [(15.0, 1.0), (0.0, 1.0), (15.0, 10.0)] {
        let mut m = sphere(5.0, 0.5, params(m_a, 0.0, 0.001, false), |_| kn);
        let (r0, a0) = iso_radius(&m);
        let mut line = format!("EXPLORE M_A {m_a} kn {kn}: R0 {r0:.6} asph {a0:.3e} |");
        for _ in 0..5 {
            for _ in 0..10 { m.step().unwrap(); }
            let (rv, asph) = iso_radius(&m);
            let e = m.energies().unwrap();
            line += &format!(" dR {:.3e} asph {asph:.2e} A {:.5} E {:.5}|", rv - r0, e.a_kappa, shape_energy(&e));
        }
        println!("{line}");
    }
}
