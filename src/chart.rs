//! Speed-versus-accuracy charts of stage one and the places where its methods fail
//! (`capsid chart --out data/chart [--quick]`).
//!
//! Every chart is an SVG ([`crate::plot`]) with a JSON beside it holding every plotted point and
//! the command that produced it; `summary.json` and `README.md` collect the measured numbers.
//!
//! 1. **Error against wall time** ([`steady_run`], [`transient_run`]): the deterministic icosahedral
//!    N = 42 start (R = 12.34), measured against a fine reference: F per mesh area and e, g at the
//!    pentamer and hexamer centres (group means). h-convergence at a fixed τ against the finest h;
//!    τ-convergence of the *steady* state at fixed h against the smallest τ (both schemes share
//!    fixed points, so this error is only the steady-state rule's), and of the *transient*, F at
//!    t = 20, which shows the time-discretisation order.
//! 2. **Stability map** ([`largest_stable`], [`probe`]): per scheme and h the largest τ for which
//!    a stage-one run with an energy check every step finishes (no NaN, no energy rise beyond
//!    [`crate::stage1::ENERGY_RISE_TOL`]); a failing probe keeps the driver's `checkpoint.json`.
//! 3. **Where methods fail**: (a) the paper's Euclidean 1.5a neighbour rule against the Delaunay
//!    coordination for random starts at R = 4…12; (b) the VBS Gaussian RBF interpolation
//!    ([`crate::stiffness::Vbs`]): condition number and interpolation error against β down to where
//!    the constructor refuses with [`StiffnessError::IllConditioned`].

use crate::artifact::DefectsArtifact;
use crate::io::{write_atomic, write_json};
use crate::mesh::{norm, scale, SphereMesh};
use crate::pfc::{lattice_spacing, PfcError, Simulation};
use crate::plot::{line_plot_svg, LinePlot, Series, Style};
use crate::scene::{PfcScene, Scheme, Validate};
use crate::stage1::{self, RunOptions, Stage1Error, ENERGY_RISE_TOL};
use crate::stiffness::{StiffnessError, Vbs, VBS_MAX_CONDITION};
use anyhow::{bail, Context, Result};
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Names of the measured steady-state quantities, in the order of [`SteadyPoint::values`].
pub const QUANTITIES: [&str; 5] = [
    "F per area",
    "e pentamer",
    "e hexamer",
    "g pentamer",
    "g hexamer",
];
/// File-name stems of [`QUANTITIES`].
const QUANTITY_FILES: [&str; 5] = [
    "energy_per_area",
    "e_pentamer",
    "e_hexamer",
    "g_pentamer",
    "g_hexamer",
];

/// Steady-state tolerance of the accuracy runs: far below the spatial errors measured (≥ 1e-4),
/// so the h-errors are discretisation errors, not the stopping rule's.
const STEADY_TOLERANCE: f64 = 1e-9;
/// Simulated time between two steady-state checks of the accuracy runs, the same for every τ so
/// that the stopping rule does not depend on τ.
const CHECK_EVERY: f64 = 8.0;
const LENGTH_UNIT: &str = "PFC length units, a = 4π/√3 ≈ 7.26";
const TIME_UNIT: &str = "PFC time units";

/// Options of [`chart`].
#[derive(Clone, Debug, Default)]
pub struct ChartOptions {
    /// Fewer points (about a minute on two cores), for a test of the whole pipeline.
    pub quick: bool,
    /// One line per finished run on stderr.
    pub progress: bool,
}

/// What [`chart`] wrote.
#[derive(Clone, Debug)]
pub struct ChartReport {
    pub files: Vec<PathBuf>,
    /// The text of `README.md` (a README section).
    pub readme: String,
    pub wall_time_s: f64,
}

/// The parameter lists of one chart run.
#[derive(Clone, Debug, Serialize)]
struct Plan {
    /// Stabilised h-series (steady state, τ = `tau_h`); the reference is `h_ref`.
    h_stab: Vec<f64>,
    /// h > 1.1 where the icosahedral state is not steady on the mesh (shown, not fitted).
    h_coarse: Vec<f64>,
    h_lin: Vec<f64>,
    h_ref: f64,
    /// Orders are fitted over 2·h_ref ≤ h ≤ h_fit_max and τ ≤ tau_fit_max (asymptotic range).
    h_fit_max: f64,
    tau_fit_max: f64,
    tau_h: f64,
    /// Steady τ-series at this h; reference: stabilised at `tau_steady_ref`.
    h_tau: f64,
    tau_stab: Vec<f64>,
    tau_lin: Vec<f64>,
    tau_steady_ref: f64,
    /// Transient: F at `t_transient`; reference: stabilised at `tau_tr_ref`.
    t_transient: f64,
    tau_tr_stab: Vec<f64>,
    tau_tr_lin: Vec<f64>,
    tau_tr_ref: f64,
    /// Rows of the stability map.
    stability: Vec<StabilityConfig>,
    tau_search: (f64, f64),
    tau_ratio: f64,
    /// Random starts for the neighbour-count study.
    radii: Vec<f64>,
    seeds: Vec<u64>,
    h_neighbours: f64,
    betas: Vec<f64>,
}

/// One curve of the stability map.
#[derive(Clone, Debug, Serialize)]
struct StabilityConfig {
    scheme: Scheme,
    stabilization: f64,
    /// `None`: the icosahedral N = 42 start; `Some(seed)`: a random start at the same R.
    random_seed: Option<u64>,
    h: Vec<f64>,
}

fn cfg(scheme: Scheme, stabilization: f64, random_seed: Option<u64>, h: &[f64]) -> StabilityConfig {
    StabilityConfig {
        scheme,
        stabilization,
        random_seed,
        h: h.to_vec(),
    }
}

impl Plan {
    fn new(quick: bool) -> Plan {
        let pow2 = |k: i32| 2f64.powi(k);
        if quick {
            Plan {
                h_stab: vec![1.1, 0.9, 0.6],
                h_coarse: vec![],
                h_lin: vec![1.1],
                h_ref: 0.4,
                h_fit_max: f64::INFINITY,
                tau_fit_max: f64::INFINITY,
                tau_h: 1.0,
                h_tau: 1.1,
                tau_stab: vec![4.0, 2.0, 1.0],
                tau_lin: vec![2.0, 1.0],
                tau_steady_ref: 0.5,
                t_transient: 20.0,
                tau_tr_stab: vec![2.0, 1.0, 0.5],
                tau_tr_lin: vec![2.0, 1.0],
                tau_tr_ref: pow2(-5),
                stability: vec![
                    cfg(Scheme::Linearized, 1.0, None, &[1.1]),
                    cfg(Scheme::Stabilized, 1.0, None, &[1.1]),
                    cfg(Scheme::Stabilized, 0.4, None, &[1.1]),
                    cfg(Scheme::Stabilized, 1.0, Some(1), &[1.1]),
                ],
                tau_search: (0.25, 1e4),
                tau_ratio: 1.3,
                radii: vec![4.0, 6.0, 8.0, 10.0, 12.0],
                seeds: vec![1],
                h_neighbours: 0.8,
                betas: with_paper_betas((-10..=1).map(|k| 10f64.powf(k as f64 / 2.0)).collect()),
            }
        } else {
            Plan {
                h_stab: vec![1.1, 0.9, 0.75, 0.6, 0.45, 0.3, 0.2],
                h_coarse: vec![1.5, 1.2],
                h_lin: vec![1.1, 1.0, 0.9],
                h_ref: 0.08,
                h_fit_max: 0.6,
                tau_fit_max: 0.5,
                tau_h: 1.0,
                h_tau: 0.9,
                tau_stab: vec![8.0, 4.0, 2.0, 1.0, 0.5, 0.25],
                tau_lin: vec![2.0, 1.0, 0.5],
                tau_steady_ref: 0.125,
                t_transient: 20.0,
                tau_tr_stab: (-4..=2).rev().map(pow2).collect(),
                tau_tr_lin: (-3..=1).rev().map(pow2).collect(),
                tau_tr_ref: pow2(-9),
                stability: vec![
                    cfg(Scheme::Linearized, 1.0, None, &[1.1, 1.0, 0.9]),
                    cfg(Scheme::Stabilized, 1.0, None, &[1.1, 0.9, 0.6, 0.45, 0.3]),
                    cfg(Scheme::Stabilized, 0.7, None, &[1.1, 0.9, 0.6, 0.45, 0.3]),
                    cfg(Scheme::Stabilized, 0.4, None, &[1.1, 0.9, 0.6, 0.45, 0.3]),
                    cfg(Scheme::Stabilized, 1.0, Some(1), &[1.1, 0.9, 0.6]),
                ],
                tau_search: (0.25, 1e4),
                tau_ratio: 1.05,
                radii: (0..=16).map(|k| 4.0 + 0.5 * k as f64).collect(),
                seeds: vec![1, 2, 3],
                h_neighbours: 0.8,
                betas: with_paper_betas((-20..=2).map(|k| 10f64.powf(k as f64 / 4.0)).collect()),
            }
        }
    }
}

/// The β of the paper's Figs 7.4 and 7.6 (0.06, 0.03) added to a grid, sorted.
fn with_paper_betas(mut b: Vec<f64>) -> Vec<f64> {
    b.extend([0.03, 0.06]);
    b.sort_by(f64::total_cmp);
    b
}

// ---------------------------------------------------------------------------------------------
// Scenes and runs
// ---------------------------------------------------------------------------------------------

fn scheme_name(s: Scheme) -> &'static str {
    match s {
        Scheme::Linearized => "linearized",
        Scheme::Stabilized => "stabilized",
    }
}

/// A scene from JSON, validated like a scene file (so a bad plan is an error, not a panic).
fn make_scene(v: Value) -> Result<PfcScene> {
    let sc: PfcScene = serde_json::from_value(v).context("chart scene")?;
    sc.validate("chart scene")?;
    Ok(sc)
}

/// The deterministic start of parts 1 and 2: Gaussian bumps at the 42 points of the relaxed
/// frequency-2 geodesic icosahedron, R from N = 42 (12.34), no noise.
pub fn ico42_scene(
    h: f64,
    tau: f64,
    scheme: Scheme,
    stabilization: f64,
    check_interval: usize,
    tolerance: f64,
) -> Result<PfcScene> {
    make_scene(json!({
        "name": format!("chart_ico42_{}_h{h}_tau{tau}", scheme_name(scheme)),
        "particles": 42,
        "h": h,
        "init": {"kind": "icosahedral", "frequency": 2},
        "tau": tau,
        "scheme": scheme_name(scheme),
        "stabilization": stabilization,
        "check_interval": check_interval,
        "tolerance": tolerance,
        "t_max": 5000.0,
    }))
}

/// A probe scene of the stability map: the icosahedral start, or a random one (amplitude 0.1)
/// at the same R; the energy is checked every step.
fn stability_scene(
    h: f64,
    tau: f64,
    scheme: Scheme,
    stabilization: f64,
    random_seed: Option<u64>,
) -> Result<PfcScene> {
    match random_seed {
        None => ico42_scene(h, tau, scheme, stabilization, 1, 1e-7),
        Some(seed) => make_scene(json!({
            "name": format!("chart_random42_{}_h{h}_tau{tau}", scheme_name(scheme)),
            "particles": 42,
            "h": h,
            "init": {"kind": "random", "amplitude": 0.1},
            "seed": seed,
            "tau": tau,
            "scheme": scheme_name(scheme),
            "stabilization": stabilization,
            "check_interval": 1,
            "t_max": 5000.0,
        })),
    }
}

fn quiet() -> RunOptions {
    RunOptions {
        progress: false,
        ..RunOptions::default()
    }
}

/// One steady-state run of part 1.
#[derive(Clone, Debug, Serialize)]
pub struct SteadyPoint {
    pub scheme: Scheme,
    pub stabilization: f64,
    /// Requested h and the mesh's mean edge length.
    pub h: f64,
    pub h_mean: f64,
    pub vertices: usize,
    pub tau: f64,
    pub steps: usize,
    pub simulated_time: f64,
    /// Wall time to the steady state (setup included), as the driver measures it.
    pub wall_time_s: f64,
    pub converged: bool,
    pub stop_reason: String,
    pub n_particles: usize,
    pub pentamers: usize,
    pub hexamers: usize,
    pub energy: f64,
    /// Area of the flat mesh (Σ of the lumped masses), the domain of the discrete energy.
    pub area: f64,
    /// [`QUANTITIES`]: F / area, mean e and g over pentamers and over hexamers.
    pub values: [f64; 5],
    /// (t, F) at the first check with t ≥ 100 (when most runs are already steady), to show a
    /// late drift.
    pub energy_t100: Option<(f64, f64)>,
}

/// Measure a stage-one artifact.
fn steady_point(scene: &PfcScene, art: &DefectsArtifact) -> SteadyPoint {
    let area = SphereMesh::geodesic(art.mesh.frequency, art.resolved.radius).area();
    let s = &art.summary;
    let v = |x: Option<f64>| x.unwrap_or(f64::NAN);
    SteadyPoint {
        scheme: scene.scheme,
        stabilization: scene.stabilization,
        h: scene.h,
        h_mean: art.mesh.edge_length_mean,
        vertices: art.mesh.vertices,
        tau: scene.tau,
        steps: art.run.steps,
        simulated_time: art.run.simulated_time,
        wall_time_s: art.run.wall_time_s,
        converged: art.run.converged,
        stop_reason: art.run.stop_reason.clone(),
        n_particles: s.n_particles,
        pentamers: s.pentamers.count,
        hexamers: s.hexamers.count,
        energy: art.run.final_energy,
        area,
        values: [
            art.run.final_energy / area,
            v(s.pentamers.mean_energy_density),
            v(s.hexamers.mean_energy_density),
            v(s.pentamers.mean_g),
            v(s.hexamers.mean_g),
        ],
        energy_t100: art
            .run
            .energy_history
            .iter()
            .find(|(t, _)| *t >= 100.0)
            .copied(),
    }
}

/// Run a scene to its steady state in `dir` and measure it; the run directory is removed after a
/// success unless `keep` (a failure keeps the driver's checkpoint there).
pub fn steady_run(scene: &PfcScene, dir: &Path, keep: bool) -> Result<SteadyPoint, Stage1Error> {
    let _ = std::fs::remove_dir_all(dir);
    let art = stage1::run(scene, dir, &quiet())?;
    if !keep {
        let _ = std::fs::remove_dir_all(dir);
    }
    Ok(steady_point(scene, &art))
}

/// F at a fixed simulated time (part 1, transient).
#[derive(Clone, Debug, Serialize)]
pub struct TransientPoint {
    pub scheme: Scheme,
    pub stabilization: f64,
    pub h: f64,
    pub tau: f64,
    pub t: f64,
    pub steps: usize,
    pub wall_time_s: f64,
    pub energy: f64,
    pub energy_per_area: f64,
}

/// Step a scene to simulated time `t` (τ must divide t) and return F(t); an energy rise beyond
/// [`ENERGY_RISE_TOL`] or a non-finite state is an error, as in the stage-one driver.
pub fn transient_run(scene: &PfcScene, t: f64) -> Result<TransientPoint> {
    let n = (t / scene.tau).round();
    if !(n >= 1.0 && (n * scene.tau - t).abs() <= 1e-9 * t) {
        bail!("τ = {} does not divide t = {t}", scene.tau);
    }
    let start = Instant::now();
    let mut sim = Simulation::from_scene(scene)?;
    let mut e_prev = sim.energy();
    for _ in 0..n as usize {
        sim.step()?;
        let e = sim.energy();
        if !e.is_finite() || e - e_prev > ENERGY_RISE_TOL * e_prev.abs() {
            bail!(
                "{} scheme, τ = {}: energy {e_prev} -> {e} at t = {}: unstable",
                scheme_name(scene.scheme),
                scene.tau,
                sim.time
            );
        }
        e_prev = e;
    }
    let area: f64 = sim.fem.mass_lumped.iter().sum();
    Ok(TransientPoint {
        scheme: scene.scheme,
        stabilization: scene.stabilization,
        h: scene.h,
        tau: scene.tau,
        t: sim.time,
        steps: sim.steps,
        wall_time_s: start.elapsed().as_secs_f64(),
        energy: e_prev,
        energy_per_area: e_prev / area,
    })
}

// ---------------------------------------------------------------------------------------------
// Stability: bisection and probes
// ---------------------------------------------------------------------------------------------

/// Outcome of [`largest_stable`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StabilityLimit {
    /// Stable at `stable`, unstable at `unstable`, with `unstable / stable ≤ ratio`.
    Bracketed { stable: f64, unstable: f64 },
    /// Stable at the top of the search range: no failure found up to `tau`.
    AtLeast { tau: f64 },
    /// Unstable already at the bottom of the search range.
    Below { tau: f64 },
}

impl StabilityLimit {
    /// The largest τ seen stable (the search cap for `AtLeast`), `None` for `Below`.
    pub fn largest_stable(&self) -> Option<f64> {
        match *self {
            StabilityLimit::Bracketed { stable, .. } => Some(stable),
            StabilityLimit::AtLeast { tau } => Some(tau),
            StabilityLimit::Below { .. } => None,
        }
    }
}

#[derive(Debug, PartialEq, thiserror::Error)]
pub enum BisectError {
    #[error("stability search range [{lo}, {hi}]: need 0 < lo < hi, both finite")]
    Range { lo: f64, hi: f64 },
    #[error("stability search ratio {0}: need a finite ratio > 1")]
    Ratio(f64),
}

/// Largest τ in [lo, hi] with `stable(τ)`, by bisection in log τ to a bracket `unstable/stable ≤
/// ratio`, assuming stability is monotone in τ. Probes `hi` first (one probe if it is stable),
/// then the geometric midpoints, and `lo` only if no midpoint was stable: for the paper's scheme a
/// small-τ probe is the expensive one. Returns the limit and every probe (τ, stable) in order.
pub fn largest_stable(
    lo: f64,
    hi: f64,
    ratio: f64,
    mut stable: impl FnMut(f64) -> bool,
) -> Result<(StabilityLimit, Vec<(f64, bool)>), BisectError> {
    if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi > lo) {
        return Err(BisectError::Range { lo, hi });
    }
    if !(ratio.is_finite() && ratio > 1.0) {
        return Err(BisectError::Ratio(ratio));
    }
    let mut probes = Vec::new();
    let mut probe = |t: f64, probes: &mut Vec<(f64, bool)>| {
        let s = stable(t);
        probes.push((t, s));
        s
    };
    if probe(hi, &mut probes) {
        return Ok((StabilityLimit::AtLeast { tau: hi }, probes));
    }
    let (mut a, mut b) = (lo, hi);
    let mut seen_stable = false;
    // b/a shrinks as a square root per probe, so this ends after ~log2(ln(hi/lo)/ln(ratio)).
    while b / a > ratio {
        let m = (a * b).sqrt();
        if probe(m, &mut probes) {
            a = m;
            seen_stable = true;
        } else {
            b = m;
        }
    }
    if !seen_stable && !probe(lo, &mut probes) {
        return Ok((StabilityLimit::Below { tau: lo }, probes));
    }
    Ok((
        StabilityLimit::Bracketed {
            stable: a,
            unstable: b,
        },
        probes,
    ))
}

/// One stability probe: a stage-one run with the energy checked every step.
#[derive(Clone, Debug, Serialize)]
pub struct Probe {
    pub tau: f64,
    pub stable: bool,
    /// `steady`, `t_max`, `energy_rise`, `blow_up`, `solver`, `particles` or `other`.
    pub kind: String,
    /// The driver's stop reason, or its error message.
    pub message: String,
    /// The checkpoint the driver left for a failed run (the last state that passed a check).
    pub checkpoint: Option<String>,
    pub wall_time_s: f64,
    pub n_particles: Option<usize>,
}

/// Run `scene` in `dir` and classify the outcome. A success removes `dir`; a failure keeps the
/// driver's `checkpoint.json` and names it.
pub fn probe(scene: &PfcScene, dir: &Path) -> Probe {
    let _ = std::fs::remove_dir_all(dir);
    let start = Instant::now();
    let res = stage1::run(scene, dir, &quiet());
    let wall = start.elapsed().as_secs_f64();
    match res {
        Ok(art) => {
            let _ = std::fs::remove_dir_all(dir);
            Probe {
                tau: scene.tau,
                stable: true,
                kind: if art.run.converged { "steady" } else { "t_max" }.into(),
                message: art.run.stop_reason,
                checkpoint: None,
                wall_time_s: wall,
                n_particles: Some(art.summary.n_particles),
            }
        }
        Err(e) => {
            let kind = match &e {
                Stage1Error::EnergyRise { .. } => "energy_rise",
                Stage1Error::Pfc(PfcError::BlowUp { .. }) => "blow_up",
                Stage1Error::Pfc(PfcError::Solver(_)) => "solver",
                Stage1Error::Particles(_) => "particles",
                _ => "other",
            };
            let ck = dir.join("checkpoint.json");
            Probe {
                tau: scene.tau,
                stable: false,
                kind: kind.into(),
                message: e.to_string(),
                checkpoint: ck.exists().then(|| ck.display().to_string()),
                wall_time_s: wall,
                n_particles: None,
            }
        }
    }
}

/// The stability map row of one scheme, S and h.
#[derive(Clone, Debug, Serialize)]
pub struct StabilityRow {
    pub scheme: Scheme,
    pub stabilization: f64,
    /// `icosahedral` or `random seed <k>`.
    pub start: String,
    pub h: f64,
    pub h_mean: f64,
    pub limit: StabilityLimit,
    pub probes: Vec<Probe>,
}

// ---------------------------------------------------------------------------------------------
// Where methods fail: neighbour counts and VBS
// ---------------------------------------------------------------------------------------------

/// Euclidean against Delaunay neighbour counts of one random-start run.
#[derive(Clone, Debug, Serialize)]
pub struct NeighbourPoint {
    pub radius: f64,
    pub seed: u64,
    pub converged: bool,
    pub wall_time_s: f64,
    pub n_particles: usize,
    pub delaunay_counts: BTreeMap<String, usize>,
    pub euclid_counts: BTreeMap<String, usize>,
    /// Fraction of particles whose Euclidean count differs from the Delaunay one.
    pub mismatch_fraction: f64,
    /// Fraction whose defect status (n ≠ 6) differs between the rules.
    pub defect_mismatch_fraction: f64,
    pub delaunay_charge: i64,
    pub euclid_charge: i64,
    /// Mean nearest-neighbour distance over a: the rule counts second neighbours once their
    /// distance (√3 times this on a flat lattice) falls below 1.5a, i.e. below ≈ 0.87a.
    pub nn_distance_over_a: f64,
}

fn neighbour_point(radius: f64, seed: u64, art: &DefectsArtifact) -> NeighbourPoint {
    let p = &art.particles;
    let n = p.len().max(1) as f64;
    let diff = p
        .iter()
        .filter(|q| q.coordination != q.coordination_euclid)
        .count();
    let ddiff = p
        .iter()
        .filter(|q| (q.coordination != 6) != (q.coordination_euclid != 6))
        .count();
    NeighbourPoint {
        radius,
        seed,
        converged: art.run.converged,
        wall_time_s: art.run.wall_time_s,
        n_particles: p.len(),
        delaunay_counts: art.summary.coordination_counts.clone(),
        euclid_counts: art.summary.coordination_counts_euclid.clone(),
        mismatch_fraction: diff as f64 / n,
        defect_mismatch_fraction: ddiff as f64 / n,
        delaunay_charge: p.iter().map(|q| 6 - q.coordination as i64).sum(),
        euclid_charge: p.iter().map(|q| 6 - q.coordination_euclid as i64).sum(),
        nn_distance_over_a: mean_nn_distance(&p.iter().map(|q| q.position).collect::<Vec<_>>())
            / lattice_spacing(),
    }
}

/// Mean over the points of the distance to the nearest other point (NaN for fewer than two).
fn mean_nn_distance(points: &[[f64; 3]]) -> f64 {
    if points.len() < 2 {
        return f64::NAN;
    }
    let sum: f64 = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            points
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, q)| norm(crate::mesh::sub(*p, *q)))
                .fold(f64::INFINITY, f64::min)
        })
        .sum();
    sum / points.len() as f64
}

/// Unique edges (i < j) of the convex hull of points on a sphere: the particles' Delaunay edges.
pub fn hull_edges(points: &[[f64; 3]]) -> Result<Vec<(usize, usize)>, crate::mesh::HullError> {
    let mut edges = BTreeSet::new();
    for t in crate::mesh::hull_triangles(points)? {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            edges.insert((a.min(b), a.max(b)));
        }
    }
    Ok(edges.into_iter().collect())
}

/// The VBS measurements at one β.
#[derive(Clone, Debug, Serialize)]
pub struct VbsPoint {
    pub beta: f64,
    /// `Vbs::new` accepted the particle set.
    pub accepted: bool,
    /// 2-norm condition number of the interpolation matrix (also when refused).
    pub condition: f64,
    /// The typed error when refused.
    pub error: Option<String>,
    /// max |g̃ − g_ref| / range(g_ref) at the Delaunay edge midpoints, smooth reference g_ref.
    pub midpoint_error_smooth: Option<f64>,
    /// Leave-one-out max |g̃₋ᵢ(pᵢ) − g_ref(pᵢ)| / range(g_ref), smooth reference.
    pub loo_error_smooth: Option<f64>,
    /// Leave-one-out max |g̃₋ᵢ(pᵢ) − gᵢ| / range(g) for the artifact's own g.
    pub loo_error_g: Option<f64>,
}

fn vbs(points: &[[f64; 3]], g: &[f64], beta: f64) -> Result<Vbs, StiffnessError> {
    Vbs::new(points.to_vec(), g.to_vec(), beta, 1.0, 1e-4, &[])
}

fn range_of(v: &[f64]) -> f64 {
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    (hi - lo).max(f64::MIN_POSITIVE)
}

/// A smooth reference with the structure of the measured g: the hexamer mean plus a Gaussian
/// dip of the pentamer−hexamer difference and width σ = a/2 at each pentamer,
/// g_ref(x) = ḡ_h + (ḡ_p − ḡ_h) Σ_k exp(−|x − P_k|² / (2σ²)). (σ = a makes the 12 dips overlap
/// into a near-constant at N = 42; σ = a/2 leaves a dip of 0.27 of the difference at the
/// hexamers next to a pentamer, smooth on the particle scale.)
fn pentamer_reference(art: &DefectsArtifact) -> impl Fn(&[f64; 3]) -> f64 {
    let gp = art.summary.pentamers.mean_g.unwrap_or(0.0);
    let gh = art.summary.hexamers.mean_g.unwrap_or(gp);
    let pent: Vec<[f64; 3]> = art
        .particles
        .iter()
        .filter(|p| p.coordination == 5)
        .map(|p| p.position)
        .collect();
    let s2 = (0.5 * lattice_spacing()).powi(2);
    move |x: &[f64; 3]| {
        gh + (gp - gh)
            * pent
                .iter()
                .map(|p| (-norm(crate::mesh::sub(*x, *p)).powi(2) / (2.0 * s2)).exp())
                .sum::<f64>()
    }
}

/// Leave-one-out max error over the points, relative to the range of `g`; `None` if any
/// reduced system is refused.
fn loo_error(points: &[[f64; 3]], g: &[f64], truth: &[f64], beta: f64) -> Option<f64> {
    let mut worst = 0.0f64;
    for i in 0..points.len() {
        let pts: Vec<[f64; 3]> = (0..points.len())
            .filter(|&j| j != i)
            .map(|j| points[j])
            .collect();
        let vals: Vec<f64> = (0..g.len()).filter(|&j| j != i).map(|j| g[j]).collect();
        let v = vbs(&pts, &vals, beta).ok()?;
        worst = worst.max((v.g_tilde(points[i]) - truth[i]).abs());
    }
    Some(worst / range_of(truth))
}

/// Condition number, typed error and interpolation errors of the VBS over `betas`, for the
/// particles `points` with values `g` on a sphere of radius `radius`; `g_ref` is the smooth
/// reference whose samples at the particles are interpolated and compared at the Delaunay edge
/// midpoints (projected onto the sphere).
pub fn vbs_sweep(
    points: &[[f64; 3]],
    g: &[f64],
    radius: f64,
    betas: &[f64],
    g_ref: &dyn Fn(&[f64; 3]) -> f64,
) -> Result<Vec<VbsPoint>, String> {
    if points.len() != g.len() || points.is_empty() {
        return Err(format!("{} points, {} values", points.len(), g.len()));
    }
    let edges = hull_edges(points).map_err(|e| e.to_string())?;
    let mids: Vec<[f64; 3]> = edges
        .iter()
        .map(|&(i, j)| {
            let m = scale(crate::mesh::add(points[i], points[j]), 0.5);
            scale(m, radius / norm(m).max(f64::MIN_POSITIVE))
        })
        .collect();
    let ref_pts: Vec<f64> = points.iter().map(g_ref).collect();
    let ref_mid: Vec<f64> = mids.iter().map(g_ref).collect();
    let ref_range = range_of(&[ref_pts.clone(), ref_mid.clone()].concat());
    Ok(betas
        .iter()
        .map(|&beta| {
            let smooth = vbs(points, &ref_pts, beta);
            let own = vbs(points, g, beta);
            let (accepted, condition, error) = match &own {
                Ok(v) => (true, v.condition, None),
                Err(e) => {
                    let c = match e {
                        StiffnessError::IllConditioned { condition, .. }
                        | StiffnessError::SolveFailed { condition, .. } => *condition,
                        _ => f64::NAN,
                    };
                    (false, c, Some(e.to_string()))
                }
            };
            let midpoint_error_smooth = smooth.as_ref().ok().map(|v| {
                mids.iter()
                    .zip(&ref_mid)
                    .map(|(m, r)| (v.g_tilde(*m) - r).abs())
                    .fold(0.0, f64::max)
                    / ref_range
            });
            VbsPoint {
                beta,
                accepted,
                condition,
                error,
                midpoint_error_smooth,
                loo_error_smooth: smooth
                    .is_ok()
                    .then(|| loo_error(points, &ref_pts, &ref_pts, beta))
                    .flatten(),
                loo_error_g: own.is_ok().then(|| loo_error(points, g, g, beta)).flatten(),
            }
        })
        .collect())
}

// ---------------------------------------------------------------------------------------------
// Fits and charts
// ---------------------------------------------------------------------------------------------

/// Least-squares slope of log y against log x over the points with positive finite x and y;
/// `None` with fewer than two such points or no spread in x.
pub fn log_slope(points: &[(f64, f64)]) -> Option<f64> {
    let p: Vec<(f64, f64)> = points
        .iter()
        .filter(|(x, y)| x.is_finite() && y.is_finite() && *x > 0.0 && *y > 0.0)
        .map(|(x, y)| (x.ln(), y.ln()))
        .collect();
    if p.len() < 2 {
        return None;
    }
    let n = p.len() as f64;
    let mx = p.iter().map(|q| q.0).sum::<f64>() / n;
    let my = p.iter().map(|q| q.1).sum::<f64>() / n;
    let sxx: f64 = p.iter().map(|q| (q.0 - mx).powi(2)).sum();
    let sxy: f64 = p.iter().map(|q| (q.0 - mx) * (q.1 - my)).sum();
    (sxx > 1e-12).then(|| sxy / sxx)
}

fn rel_err(q: f64, reference: f64) -> f64 {
    (q - reference).abs() / reference.abs().max(f64::MIN_POSITIVE)
}

/// A guide line of slope `p` through the point of `pts` with the largest x, spanning their x.
fn guide(pts: &[(f64, f64)], p: f64, label: &str) -> Option<Series> {
    let ok: Vec<&(f64, f64)> = pts.iter().filter(|q| q.0 > 0.0 && q.1 > 0.0).collect();
    let top = ok.iter().copied().max_by(|a, b| a.0.total_cmp(&b.0))?;
    let xmin = ok.iter().map(|q| q.0).fold(f64::INFINITY, f64::min);
    let mut s = Series::new(
        label,
        vec![*top, (xmin, top.1 * (xmin / top.0).powf(p))],
        Style::Line,
    );
    s.color = Some("#7f7f7f".into());
    Some(s)
}

/// "first…last" of a list (or its only element).
fn span(v: &[f64]) -> String {
    match (v.first(), v.last()) {
        (Some(a), Some(b)) if v.len() > 1 => format!("{a}…{b}"),
        (Some(a), _) => format!("{a}"),
        _ => "-".into(),
    }
}

fn fmt_list(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Write `<name>.svg` and `<name>.json` (every plotted point, the command, and `data`).
pub(crate) fn write_chart(
    out: &Path,
    name: &str,
    plot: &LinePlot,
    command: &str,
    data: Value,
    files: &mut Vec<PathBuf>,
) -> Result<()> {
    let svg = out.join(format!("{name}.svg"));
    write_atomic(&svg, line_plot_svg(plot).as_bytes())?;
    let series: Vec<Value> = plot
        .series
        .iter()
        .map(|s| {
            json!({
                "label": s.label,
                "style": format!("{:?}", s.style),
                "points": s.points.iter().map(|&(x, y)| json!([x, y])).collect::<Vec<_>>(),
            })
        })
        .collect();
    let js = out.join(format!("{name}.json"));
    write_json(
        &js,
        &json!({
            "command": command,
            "image": format!("{name}.svg"),
            "title": plot.title,
            "x_label": plot.x_label,
            "y_label": plot.y_label,
            "log_x": plot.log_x,
            "log_y": plot.log_y,
            "series": series,
            "data": data,
        }),
    )?;
    files.push(svg);
    files.push(js);
    Ok(())
}

fn log_plot(title: &str, x_label: &str, y_label: &str, series: Vec<Series>) -> LinePlot {
    LinePlot {
        title: title.into(),
        x_label: x_label.into(),
        y_label: y_label.into(),
        series,
        log_x: true,
        log_y: true,
        width: 860.0,
        height: 500.0,
        ..LinePlot::default()
    }
}

// ---------------------------------------------------------------------------------------------
// The driver
// ---------------------------------------------------------------------------------------------

/// A run that failed where it was expected to succeed: recorded, not fatal.
#[derive(Clone, Debug, Serialize)]
struct Failure {
    what: String,
    error: String,
}

struct Ctx<'a> {
    out: &'a Path,
    progress: bool,
    failures: Vec<Failure>,
    cache: HashMap<String, Option<SteadyPoint>>,
}

impl Ctx<'_> {
    fn say(&self, msg: &str) {
        if self.progress {
            eprintln!("chart: {msg}");
        }
    }

    /// A steady run of the icosahedral start, cached by its parameters.
    fn steady(
        &mut self,
        scheme: Scheme,
        h: f64,
        tau: f64,
        keep_as: Option<&str>,
    ) -> Result<Option<SteadyPoint>> {
        let tag = format!("{}_h{h}_tau{tau}", scheme_name(scheme));
        if let Some(p) = self.cache.get(&tag) {
            if keep_as.is_none() {
                return Ok(p.clone());
            }
        }
        let ci = ((CHECK_EVERY / tau).round() as usize).max(1);
        let sc = ico42_scene(h, tau, scheme, 1.0, ci, STEADY_TOLERANCE)?;
        let dir = match keep_as {
            Some(k) => self.out.join("runs").join(k),
            None => self.out.join("runs").join(&tag),
        };
        let res = match steady_run(&sc, &dir, keep_as.is_some()) {
            Ok(p) => {
                self.say(&format!(
                    "{tag}: {} vertices, {} steps, {:.2} s, F = {:.8}, N = {}, converged {}",
                    p.vertices, p.steps, p.wall_time_s, p.energy, p.n_particles, p.converged
                ));
                Some(p)
            }
            Err(e) => {
                self.say(&format!("{tag}: FAILED: {e}"));
                self.failures.push(Failure {
                    what: format!("steady run {tag}"),
                    error: e.to_string(),
                });
                None
            }
        };
        self.cache.insert(tag, res.clone());
        Ok(res)
    }

    fn transient(
        &mut self,
        scheme: Scheme,
        h: f64,
        tau: f64,
        t: f64,
    ) -> Result<Option<TransientPoint>> {
        let sc = ico42_scene(h, tau, scheme, 1.0, 1, STEADY_TOLERANCE)?;
        let tag = format!("transient {} h = {h}, τ = {tau}", scheme_name(scheme));
        Ok(match transient_run(&sc, t) {
            Ok(p) => {
                self.say(&format!(
                    "{tag}: {} steps, {:.2} s, F({t}) = {:.10}",
                    p.steps, p.wall_time_s, p.energy
                ));
                Some(p)
            }
            Err(e) => {
                self.say(&format!("{tag}: FAILED: {e:#}"));
                self.failures.push(Failure {
                    what: tag,
                    error: format!("{e:#}"),
                });
                None
            }
        })
    }
}

/// Everything measured, for `summary.json` and the README.
#[derive(Serialize)]
struct Summary {
    command: String,
    quick: bool,
    plan: Plan,
    wall_time_s: f64,
    reference_h: Option<SteadyPoint>,
    reference_tau: Option<SteadyPoint>,
    reference_transient: Option<TransientPoint>,
    h_series: Vec<SteadyPoint>,
    h_coarse: Vec<SteadyPoint>,
    tau_series: Vec<SteadyPoint>,
    /// The steady point at (h_tau, τ = 2) and the same run held to t_min = `drift_t`.
    drift: Option<(SteadyPoint, SteadyPoint)>,
    transient: Vec<TransientPoint>,
    /// Fitted orders: quantity → scheme → order.
    order_h: BTreeMap<String, BTreeMap<String, Option<f64>>>,
    order_tau_transient: BTreeMap<String, Option<f64>>,
    /// Largest relative τ-error of each steady quantity over the τ-series (both schemes).
    steady_tau_error_max: BTreeMap<String, f64>,
    stability: Vec<StabilityRow>,
    neighbours: Vec<NeighbourPoint>,
    neighbour_failures: Vec<Failure>,
    vbs_source: Option<String>,
    vbs: Vec<VbsPoint>,
    failures: Vec<Failure>,
}

/// Run every measurement and write the charts, `summary.json` and `README.md` under `out`.
pub fn chart(out: &Path, opts: &ChartOptions) -> Result<ChartReport> {
    let start = Instant::now();
    let plan = Plan::new(opts.quick);
    let command = format!(
        "capsid chart --out {}{}",
        out.display(),
        if opts.quick { " --quick" } else { "" }
    );
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut ctx = Ctx {
        out,
        progress: opts.progress,
        failures: Vec::new(),
        cache: HashMap::new(),
    };
    let mut files = Vec::new();

    // ---- 1. steady h-series, steady τ-series, transient ---------------------------------
    let reference_h = ctx.steady(Scheme::Stabilized, plan.h_ref, plan.tau_h, None)?;
    let mut h_series = Vec::new();
    for &h in &plan.h_stab {
        // The stabilised h = h_tau run is kept: its particles feed the VBS study (part 3b).
        let keep = (h == plan.h_tau).then_some("vbs_source");
        h_series.extend(ctx.steady(Scheme::Stabilized, h, plan.tau_h, keep)?);
    }
    for &h in &plan.h_lin {
        h_series.extend(ctx.steady(Scheme::Linearized, h, plan.tau_h, None)?);
    }
    let mut h_coarse = Vec::new();
    for &h in &plan.h_coarse {
        h_coarse.extend(ctx.steady(Scheme::Stabilized, h, plan.tau_h, None)?);
    }
    let reference_tau = ctx.steady(Scheme::Stabilized, plan.h_tau, plan.tau_steady_ref, None)?;
    let mut tau_series = Vec::new();
    for &t in &plan.tau_stab {
        tau_series.extend(ctx.steady(Scheme::Stabilized, plan.h_tau, t, None)?);
    }
    for &t in &plan.tau_lin {
        tau_series.extend(ctx.steady(Scheme::Linearized, plan.h_tau, t, None)?);
    }
    // After F is steady the hexamer values still creep: measure how much by holding the run on.
    let drift_t = if opts.quick { 1000.0 } else { 4000.0 };
    let drift = match ctx.steady(Scheme::Stabilized, plan.h_tau, 2.0, None)? {
        Some(early) => {
            let mut sc = ico42_scene(
                plan.h_tau,
                2.0,
                Scheme::Stabilized,
                1.0,
                4,
                STEADY_TOLERANCE,
            )?;
            sc.t_min = drift_t;
            sc.t_max = 2.0 * drift_t;
            sc.validate("chart drift scene")?;
            match steady_run(&sc, &out.join("runs").join("drift"), false) {
                Ok(late) => Some((early, late)),
                Err(e) => {
                    ctx.failures.push(Failure {
                        what: "drift run".into(),
                        error: e.to_string(),
                    });
                    None
                }
            }
        }
        None => None,
    };
    let reference_transient = ctx.transient(
        Scheme::Stabilized,
        plan.h_tau,
        plan.tau_tr_ref,
        plan.t_transient,
    )?;
    let mut transient = Vec::new();
    for &t in &plan.tau_tr_stab {
        transient.extend(ctx.transient(Scheme::Stabilized, plan.h_tau, t, plan.t_transient)?);
    }
    for &t in &plan.tau_tr_lin {
        transient.extend(ctx.transient(Scheme::Linearized, plan.h_tau, t, plan.t_transient)?);
    }

    // ---- 2. stability map -----------------------------------------------------------------
    let mut stability = Vec::new();
    for c in &plan.stability {
        let (scheme, s) = (&c.scheme, &c.stabilization);
        let start_name = match c.random_seed {
            None => "icosahedral".to_string(),
            Some(k) => format!("random seed {k}"),
        };
        for &h in &c.h {
            let mut probes = Vec::new();
            let tag = format!(
                "{}_S{s}_h{h}{}",
                scheme_name(*scheme),
                c.random_seed
                    .map_or(String::new(), |k| format!("_random{k}"))
            );
            let mut err = None;
            let (limit, _) = largest_stable(
                plan.tau_search.0,
                plan.tau_search.1,
                plan.tau_ratio,
                |tau| match stability_scene(h, tau, *scheme, *s, c.random_seed) {
                    Ok(sc) => {
                        let p = probe(
                            &sc,
                            &out.join("stability")
                                .join(&tag)
                                .join(format!("tau_{tau:.6}")),
                        );
                        let ok = p.stable;
                        probes.push(p);
                        ok
                    }
                    Err(e) => {
                        err = Some(e);
                        false
                    }
                },
            )?;
            if let Some(e) = err {
                return Err(e);
            }
            ctx.say(&format!(
                "stability {tag}: {limit:?} ({} probes)",
                probes.len()
            ));
            let (r, _) = ico42_scene(h, 1.0, *scheme, *s, 1, 1e-7)?.resolved_radius();
            stability.push(StabilityRow {
                scheme: *scheme,
                stabilization: *s,
                start: start_name.clone(),
                h,
                h_mean: SphereMesh::with_edge_length(r, h).edge_stats().mean,
                limit,
                probes,
            });
        }
    }

    // ---- 3a. neighbour counts ---------------------------------------------------------------
    let mut neighbours = Vec::new();
    let mut neighbour_failures = Vec::new();
    for &r in &plan.radii {
        for &seed in &plan.seeds {
            let sc = make_scene(json!({
                "name": format!("chart_random_r{r}_s{seed}"),
                "radius": r,
                "h": plan.h_neighbours,
                "init": {"kind": "random", "amplitude": 0.1},
                "seed": seed,
                "t_min": 500.0,
                "t_max": 20000.0,
            }))?;
            let dir = out.join("runs").join(format!("random_r{r}_s{seed}"));
            let _ = std::fs::remove_dir_all(&dir);
            match stage1::run(&sc, &dir, &quiet()) {
                Ok(art) => {
                    let p = neighbour_point(r, seed, &art);
                    ctx.say(&format!(
                        "neighbours R = {r} seed {seed}: N = {}, mismatch {:.2}, Euclidean charge {}",
                        p.n_particles, p.mismatch_fraction, p.euclid_charge
                    ));
                    neighbours.push(p);
                    let _ = std::fs::remove_dir_all(&dir);
                }
                Err(e) => {
                    ctx.say(&format!("neighbours R = {r} seed {seed}: FAILED: {e}"));
                    neighbour_failures.push(Failure {
                        what: format!("random start R = {r}, seed {seed}"),
                        error: e.to_string(),
                    });
                }
            }
        }
    }

    // ---- 3b. VBS ------------------------------------------------------------------------------
    let src = out.join("runs").join("vbs_source").join("defects.json");
    let (vbs_points, vbs_source) = match DefectsArtifact::load(&src) {
        Ok((art, _)) => {
            let pts: Vec<[f64; 3]> = art.particles.iter().map(|p| p.position).collect();
            let g: Vec<f64> = art.particles.iter().map(|p| p.g).collect();
            let g_ref = pentamer_reference(&art);
            match vbs_sweep(&pts, &g, art.resolved.radius, &plan.betas, &g_ref) {
                Ok(v) => (v, Some(src.display().to_string())),
                Err(e) => {
                    ctx.failures.push(Failure {
                        what: "VBS sweep".into(),
                        error: e,
                    });
                    (Vec::new(), None)
                }
            }
        }
        Err(e) => {
            ctx.failures.push(Failure {
                what: format!("VBS source {}", src.display()),
                error: e.to_string(),
            });
            (Vec::new(), None)
        }
    };
    ctx.say("VBS sweep done");

    // ---- orders --------------------------------------------------------------------------------
    let mut order_h = BTreeMap::new();
    let h_ref_mean = reference_h.as_ref().map_or(f64::NAN, |r| r.h_mean);
    for (k, q) in QUANTITIES.iter().enumerate() {
        let mut m = BTreeMap::new();
        for scheme in [Scheme::Stabilized, Scheme::Linearized] {
            let pts: Vec<(f64, f64)> = match &reference_h {
                Some(r) => h_series
                    .iter()
                    // Points within 2× of the reference carry its error: left out of the fit.
                    .filter(|p| {
                        p.scheme == scheme && p.h_mean >= 2.0 * h_ref_mean && p.h <= plan.h_fit_max
                    })
                    .map(|p| (p.h_mean, rel_err(p.values[k], r.values[k])))
                    .collect(),
                None => Vec::new(),
            };
            m.insert(scheme_name(scheme).to_string(), log_slope(&pts));
        }
        order_h.insert(q.to_string(), m);
    }
    let mut order_tau_transient = BTreeMap::new();
    for scheme in [Scheme::Stabilized, Scheme::Linearized] {
        let pts: Vec<(f64, f64)> = match &reference_transient {
            Some(r) => transient
                .iter()
                .filter(|p| p.scheme == scheme && p.tau <= plan.tau_fit_max)
                .map(|p| (p.tau, rel_err(p.energy_per_area, r.energy_per_area)))
                .collect(),
            None => Vec::new(),
        };
        order_tau_transient.insert(scheme_name(scheme).to_string(), log_slope(&pts));
    }
    let mut steady_tau_error_max = BTreeMap::new();
    if let Some(r) = &reference_tau {
        for (k, q) in QUANTITIES.iter().enumerate() {
            let m = tau_series
                .iter()
                .map(|p| rel_err(p.values[k], r.values[k]))
                .fold(0.0, f64::max);
            steady_tau_error_max.insert(q.to_string(), m);
        }
    }

    let summary = Summary {
        command: command.clone(),
        quick: opts.quick,
        plan: plan.clone(),
        wall_time_s: 0.0,
        reference_h,
        reference_tau,
        reference_transient,
        h_series,
        h_coarse,
        tau_series,
        drift,
        transient,
        order_h,
        order_tau_transient,
        steady_tau_error_max,
        stability,
        neighbours,
        neighbour_failures,
        vbs_source,
        vbs: vbs_points,
        failures: ctx.failures.clone(),
    };

    draw_charts(out, &command, &summary, &mut files)?;
    let wall = start.elapsed().as_secs_f64();
    let summary = Summary {
        wall_time_s: wall,
        ..summary
    };
    let readme = readme_text(&summary);
    let p = out.join("summary.json");
    write_json(&p, &summary)?;
    files.push(p);
    let p = out.join("README.md");
    write_atomic(&p, readme.as_bytes())?;
    files.push(p);
    Ok(ChartReport {
        files,
        readme,
        wall_time_s: wall,
    })
}

fn scheme_label(s: Scheme) -> &'static str {
    match s {
        Scheme::Linearized => "linearized (paper)",
        Scheme::Stabilized => "stabilized",
    }
}

fn draw_charts(out: &Path, cmd: &str, s: &Summary, files: &mut Vec<PathBuf>) -> Result<()> {
    let plan = &s.plan;
    let schemes = [Scheme::Stabilized, Scheme::Linearized];
    // 1a. error against wall time, one chart per quantity.
    for (k, q) in QUANTITIES.iter().enumerate() {
        let mut series = Vec::new();
        if let Some(r) = &s.reference_h {
            for sch in schemes {
                let pts: Vec<(f64, f64)> = s
                    .h_series
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| (p.wall_time_s, rel_err(p.values[k], r.values[k])))
                    .collect();
                let hs: Vec<f64> = s
                    .h_series
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| p.h)
                    .collect();
                series.push(Series::new(
                    format!(
                        "{}: h = {}, τ = {}",
                        scheme_name(sch),
                        span(&hs),
                        plan.tau_h
                    ),
                    pts,
                    Style::LineMarkers,
                ));
            }
        }
        if let Some(r) = &s.reference_tau {
            for sch in schemes {
                let pts: Vec<(f64, f64)> = s
                    .tau_series
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| (p.wall_time_s, rel_err(p.values[k], r.values[k])))
                    .collect();
                let ts: Vec<f64> = s
                    .tau_series
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| p.tau)
                    .collect();
                series.push(Series::new(
                    format!(
                        "{}: τ = {}, h = {}",
                        scheme_name(sch),
                        span(&ts),
                        plan.h_tau
                    ),
                    pts,
                    Style::Markers,
                ));
            }
        }
        let plot = log_plot(
            &format!(
                "Steady {q} (N = 42) vs wall time; references h = {}, τ = {}",
                plan.h_ref, plan.tau_steady_ref
            ),
            "wall time to steady state [s]",
            &format!("relative error of {q} [dimensionless]"),
            series,
        );
        write_chart(
            out,
            &format!("error_vs_wall_{}", QUANTITY_FILES[k]),
            &plot,
            cmd,
            json!({
                "quantity": q,
                "reference_h": s.reference_h,
                "reference_tau": s.reference_tau,
                "h_series": s.h_series,
                "tau_series": s.tau_series,
                "note": "error = |q - q_ref| / |q_ref|; reference points (error 0) are not drawn",
            }),
            files,
        )?;
    }

    // 1b. order in h.
    if let Some(r) = &s.reference_h {
        let mut series = Vec::new();
        let mut first = Vec::new();
        for (k, q) in QUANTITIES.iter().enumerate() {
            let pts: Vec<(f64, f64)> = s
                .h_series
                .iter()
                .filter(|p| p.scheme == Scheme::Stabilized)
                .map(|p| (p.h_mean, rel_err(p.values[k], r.values[k])))
                .collect();
            if k == 0 {
                first = pts.clone();
            }
            let ord = s
                .order_h
                .get(*q)
                .and_then(|m| m.get(scheme_name(Scheme::Stabilized)).copied())
                .flatten();
            series.push(Series::new(
                format!(
                    "{q}, stabilized (order {})",
                    ord.map_or("-".into(), |o| format!("{o:.2}"))
                ),
                pts,
                Style::LineMarkers,
            ));
        }
        let lin: Vec<(f64, f64)> = s
            .h_series
            .iter()
            .filter(|p| p.scheme == Scheme::Linearized)
            .map(|p| (p.h_mean, rel_err(p.values[0], r.values[0])))
            .collect();
        series.push(Series::new("F per area, linearized", lin, Style::Markers));
        let coarse: Vec<(f64, f64)> = s
            .h_coarse
            .iter()
            .map(|p| (p.h_mean, rel_err(p.values[0], r.values[0])))
            .collect();
        if !coarse.is_empty() {
            series.push(Series::new(
                "F per area, stabilized, h ≥ 1.2 (not fitted)",
                coarse,
                Style::Markers,
            ));
        }
        series.extend(guide(&first, 2.0, "slope 2 (guide)"));
        let plot = log_plot(
            &format!(
                "Stage one, N = 42: steady-state error against mesh size (τ = {}, reference h = {})",
                plan.tau_h, plan.h_ref
            ),
            &format!("mean edge length h [{LENGTH_UNIT}]"),
            "relative error [dimensionless]",
            series,
        );
        write_chart(
            out,
            "order_h",
            &plot,
            cmd,
            json!({
                "reference": r,
                "h_series": s.h_series,
                "h_coarse": s.h_coarse,
                "order_h": s.order_h,
                "fit": "least-squares slope of log error against log h over the points with h >= 2 h_ref",
            }),
            files,
        )?;
    }

    // 1c. order in τ: transient F(t = 20), and the steady F.
    {
        let mut series = Vec::new();
        let mut first = Vec::new();
        if let Some(r) = &s.reference_transient {
            for sch in schemes {
                let pts: Vec<(f64, f64)> = s
                    .transient
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| (p.tau, rel_err(p.energy_per_area, r.energy_per_area)))
                    .collect();
                if first.is_empty() {
                    first = pts.clone();
                }
                let ord = s
                    .order_tau_transient
                    .get(scheme_name(sch))
                    .copied()
                    .flatten();
                series.push(Series::new(
                    format!(
                        "{}: F(t = {}) (order {})",
                        scheme_name(sch),
                        plan.t_transient,
                        ord.map_or("-".into(), |o| format!("{o:.2}"))
                    ),
                    pts,
                    Style::LineMarkers,
                ));
            }
        }
        if let Some(r) = &s.reference_tau {
            for sch in schemes {
                let pts: Vec<(f64, f64)> = s
                    .tau_series
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| (p.tau, rel_err(p.values[0], r.values[0])))
                    .collect();
                series.push(Series::new(
                    format!("{}: steady F", scheme_name(sch)),
                    pts,
                    Style::Markers,
                ));
            }
        }
        series.extend(guide(&first, 1.0, "slope 1 (guide)"));
        let plot = log_plot(
            &format!(
                "Stage one, N = 42, h = {}: energy error against time step",
                plan.h_tau
            ),
            &format!("time step τ [{TIME_UNIT}]"),
            "relative error of F per area [dimensionless]",
            series,
        );
        write_chart(
            out,
            "order_tau",
            &plot,
            cmd,
            json!({
                "reference_transient": s.reference_transient,
                "reference_steady": s.reference_tau,
                "transient": s.transient,
                "tau_series": s.tau_series,
                "order_tau_transient": s.order_tau_transient,
                "note": "transient: F at t = t_transient against the stabilized run at tau_tr_ref (both schemes discretise the same semi-discrete flow); steady: against the stabilized steady state at tau_steady_ref",
            }),
            files,
        )?;
        // The transient against wall time.
        let mut series = Vec::new();
        if let Some(r) = &s.reference_transient {
            for sch in schemes {
                let pts: Vec<(f64, f64)> = s
                    .transient
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| (p.wall_time_s, rel_err(p.energy_per_area, r.energy_per_area)))
                    .collect();
                let ts: Vec<f64> = s
                    .transient
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| p.tau)
                    .collect();
                series.push(Series::new(
                    format!("{}: τ = {}", scheme_name(sch), fmt_list(&ts)),
                    pts,
                    Style::LineMarkers,
                ));
            }
        }
        let plot = log_plot(
            &format!(
                "Stage one, N = 42, h = {}: F(t = {}), error against wall time",
                plan.h_tau, plan.t_transient
            ),
            &format!("wall time to t = {} [s]", plan.t_transient),
            &format!(
                "relative error of F(t = {}) per area [dimensionless]",
                plan.t_transient
            ),
            series,
        );
        write_chart(
            out,
            "transient_error_vs_wall",
            &plot,
            cmd,
            json!({"reference": s.reference_transient, "transient": s.transient}),
            files,
        )?;
    }

    // 2. stability map.
    {
        let mut series = Vec::new();
        let mut configs: Vec<(Scheme, f64, String)> = Vec::new();
        for r in &s.stability {
            let k = (r.scheme, r.stabilization, r.start.clone());
            if !configs.contains(&k) {
                configs.push(k);
            }
        }
        for (sch, st, start) in configs {
            let rows: Vec<&StabilityRow> = s
                .stability
                .iter()
                .filter(|r| r.scheme == sch && r.stabilization == st && r.start == start)
                .collect();
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .filter_map(|r| r.limit.largest_stable().map(|t| (r.h_mean, t)))
                .collect();
            let capped = rows
                .iter()
                .all(|r| matches!(r.limit, StabilityLimit::AtLeast { .. }));
            let name = match sch {
                Scheme::Linearized => format!("linearized, {start}"),
                Scheme::Stabilized => format!("stabilized, S = {st}, {start}"),
            };
            series.push(Series::new(
                if capped {
                    format!("{name}: stable at the cap τ = {}", plan.tau_search.1)
                } else {
                    format!("{name}: largest stable τ")
                },
                pts,
                Style::LineMarkers,
            ));
        }
        let hs: Vec<f64> = s.stability.iter().map(|r| r.h_mean).collect();
        let (hmin, hmax) = hs
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &h| (a.min(h), b.max(h)));
        if hmax > 0.0 {
            let mut cap = Series::new(
                format!("search range top τ = {}", plan.tau_search.1),
                vec![(hmin, plan.tau_search.1), (hmax, plan.tau_search.1)],
                Style::Line,
            );
            cap.color = Some("#7f7f7f".into());
            series.push(cap);
        }
        let mut plot = log_plot(
            "Stage one, R = 12.34 (N = 42): stability map (energy checked every step)",
            &format!("mean edge length h [{LENGTH_UNIT}]"),
            &format!("largest stable time step τ [{TIME_UNIT}]"),
            series,
        );
        // Room above the cap line, legend where no h is measured.
        plot.y_range = Some((0.1, 10.0 * plan.tau_search.1));
        plot.legend = crate::plot::LegendPos::BottomRight;
        write_chart(
            out,
            "stability_map",
            &plot,
            cmd,
            json!({
                "rows": s.stability,
                "search": {"range": plan.tau_search, "ratio": plan.tau_ratio},
                "stable_means": "stage1::run returns an artifact: no non-finite value, no energy rise > ENERGY_RISE_TOL between checks (check_interval 1), the particle analysis succeeds",
            }),
            files,
        )?;
    }

    // 3a. neighbour counts.
    {
        let mut mis = Vec::new();
        let mut charge = Vec::new();
        for &seed in &plan.seeds {
            let p: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.seed == seed).collect();
            mis.push(Series::new(
                format!("seed {seed}: count differs"),
                p.iter().map(|q| (q.radius, q.mismatch_fraction)).collect(),
                Style::LineMarkers,
            ));
            charge.push(Series::new(
                format!("Euclidean 1.5a, seed {seed}"),
                p.iter()
                    .map(|q| (q.radius, q.euclid_charge as f64))
                    .collect(),
                Style::LineMarkers,
            ));
        }
        let defect_mis: Vec<(f64, f64)> = plan
            .radii
            .iter()
            .filter_map(|&r| {
                let v: Vec<f64> = s
                    .neighbours
                    .iter()
                    .filter(|p| p.radius == r)
                    .map(|p| p.defect_mismatch_fraction)
                    .collect();
                (!v.is_empty()).then(|| (r, v.iter().sum::<f64>() / v.len() as f64))
            })
            .collect();
        mis.push(Series::new(
            "defect status (n ≠ 6) differs, mean over seeds",
            defect_mis,
            Style::Line,
        ));
        let mut dl = Series::new(
            "Delaunay (every run)",
            s.neighbours
                .iter()
                .map(|q| (q.radius, q.delaunay_charge as f64))
                .collect(),
            Style::Markers,
        );
        dl.color = Some("#000000".into());
        charge.push(dl);
        let lin = |title: &str, y: &str, series: Vec<Series>| LinePlot {
            title: title.into(),
            x_label: format!("sphere radius R [{LENGTH_UNIT}]"),
            y_label: y.into(),
            series,
            width: 760.0,
            height: 480.0,
            ..LinePlot::default()
        };
        let data = json!({
            "runs": s.neighbours,
            "failures": s.neighbour_failures,
            "rule": "Euclidean: n_i = #{j : |p_i - p_j| < 1.5 a}; Delaunay: degree in the convex hull of the particles",
        });
        write_chart(
            out,
            "neighbours_misclassified",
            &lin(
                "Random starts: particles whose Euclidean 1.5a count differs from Delaunay",
                "fraction of particles [dimensionless]",
                mis,
            ),
            cmd,
            data.clone(),
            files,
        )?;
        write_chart(
            out,
            "neighbours_charge",
            &lin(
                "Random starts: topological charge Σ(6 − n) of the two neighbour counts (12 expected)",
                "Σ(6 − n) [dimensionless]",
                charge,
            ),
            cmd,
            data.clone(),
            files,
        )?;
        let pts: Vec<(f64, f64)> = s
            .neighbours
            .iter()
            .map(|p| (p.nn_distance_over_a, p.mismatch_fraction))
            .collect();
        let th = 1.5 / 3f64.sqrt();
        let mut thl = Series::new(
            "d = 1.5a/√3 ≈ 0.87a (flat-lattice threshold)",
            vec![(th, 0.0), (th, 1.0)],
            Style::Line,
        );
        thl.color = Some("#7f7f7f".into());
        let plot = LinePlot {
            title: "Random starts: Euclidean misclassification against particle spacing".into(),
            x_label: "mean nearest-neighbour distance d / a [dimensionless]".into(),
            y_label: "fraction of particles whose count differs [dimensionless]".into(),
            series: vec![
                Series::new("runs (R = 4 … 12, all seeds)", pts, Style::Markers),
                thl,
            ],
            width: 760.0,
            height: 480.0,
            legend: crate::plot::LegendPos::BottomLeft,
            ..LinePlot::default()
        };
        write_chart(out, "neighbours_vs_spacing", &plot, cmd, data, files)?;
    }

    // 3b. VBS.
    {
        let acc: Vec<(f64, f64)> = s
            .vbs
            .iter()
            .filter(|p| p.accepted)
            .map(|p| (p.beta, p.condition))
            .collect();
        let rej: Vec<(f64, f64)> = s
            .vbs
            .iter()
            .filter(|p| !p.accepted)
            .map(|p| (p.beta, p.condition))
            .collect();
        let betas: Vec<f64> = s.vbs.iter().map(|p| p.beta).collect();
        let (bmin, bmax) = betas
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
        let mut series = vec![
            Series::new("accepted by Vbs::new", acc, Style::LineMarkers),
            Series::new(
                "refused: StiffnessError::IllConditioned",
                rej,
                Style::Markers,
            ),
        ];
        if bmax > 0.0 {
            let mut lim = Series::new(
                format!("VBS_MAX_CONDITION = {VBS_MAX_CONDITION:e}"),
                vec![(bmin, VBS_MAX_CONDITION), (bmax, VBS_MAX_CONDITION)],
                Style::Line,
            );
            lim.color = Some("#7f7f7f".into());
            series.push(lim);
        }
        let data = json!({"source": s.vbs_source, "points": s.vbs,
            "smooth_reference": "g_ref(x) = mean_hex(g) + (mean_pent(g) - mean_hex(g)) * sum_k exp(-|x - P_k|^2 / (2 sigma^2)), sigma = a/2, P_k the pentamers",
            "midpoints": "midpoints of the Delaunay (convex hull) edges of the particles, projected onto the sphere"});
        write_chart(
            out,
            "vbs_condition",
            &log_plot(
                "VBS Gaussian RBF on the N = 42 particles: condition number of exp(−β|p_i − p_j|²)",
                "shape parameter β [1 / (PFC length)²]",
                "2-norm condition number [dimensionless]",
                series,
            ),
            cmd,
            data.clone(),
            files,
        )?;
        let pick = |f: &dyn Fn(&VbsPoint) -> Option<f64>| -> Vec<(f64, f64)> {
            s.vbs
                .iter()
                .filter_map(|p| f(p).map(|e| (p.beta, e)))
                .collect()
        };
        let series = vec![
            Series::new(
                "smooth g_ref at edge midpoints",
                pick(&|p| p.midpoint_error_smooth),
                Style::LineMarkers,
            ),
            Series::new(
                "smooth g_ref, leave-one-out",
                pick(&|p| p.loo_error_smooth),
                Style::LineMarkers,
            ),
            Series::new(
                "stage-one g, leave-one-out",
                pick(&|p| p.loo_error_g),
                Style::LineMarkers,
            ),
        ];
        write_chart(
            out,
            "vbs_error",
            &log_plot(
                "VBS Gaussian RBF on the N = 42 particles: interpolation error against β",
                "shape parameter β [1 / (PFC length)²]",
                "max |g̃ − g| / range(g) [dimensionless]",
                series,
            ),
            cmd,
            data,
            files,
        )?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// README text
// ---------------------------------------------------------------------------------------------

fn f3(x: Option<f64>) -> String {
    x.map_or("-".into(), |v| format!("{v:.2}"))
}

fn readme_text(s: &Summary) -> String {
    let plan = &s.plan;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "## Speed against accuracy, stability, failure modes (`make chart`)\n"
    );
    let _ = writeln!(
        t,
        "`{}` ({:.0} s on the 2-core machine) writes each chart as SVG with a JSON of every plotted \
         point beside it, plus `summary.json` (all runs) under `{}`. Start: the deterministic \
         icosahedral N = 42 arrangement (R = 12.34, no noise); errors are |q − q_ref|/|q_ref|.\n",
        s.command,
        s.wall_time_s,
        s.command
            .split_whitespace()
            .nth(3)
            .unwrap_or("data/chart")
    );

    let _ = writeln!(t, "{}", summary_bullets(s));
    // Orders.
    let _ = writeln!(t, "### Observed orders\n");
    let _ = writeln!(
        t,
        "h-convergence of the steady state at τ = {} against h = {} (stabilised, mean edge {}), \
         least-squares slope of log error against log h over {} (`order_h.svg`; local orders \
         between neighbouring h):\n",
        plan.tau_h,
        plan.h_ref,
        s.reference_h
            .as_ref()
            .map_or("-".into(), |r| format!("{:.3}", r.h_mean)),
        if plan.h_fit_max.is_finite() {
            format!(
                "2 h_ref ≤ h ≤ {} (coarser meshes are pre-asymptotic)",
                plan.h_fit_max
            )
        } else {
            "h ≥ 2 h_ref".to_string()
        }
    );
    let _ = writeln!(
        t,
        "| quantity | reference value | order in h (fit) | local orders, coarse → fine | max \
         relative linearized − stabilized difference at equal h ({}) |",
        fmt_list(&plan.h_lin)
    );
    let _ = writeln!(t, "|---|---|---|---|---|");
    for (k, q) in QUANTITIES.iter().enumerate() {
        let o = s.order_h.get(*q).cloned().unwrap_or_default();
        let (local, diff) = match &s.reference_h {
            Some(r) => {
                let pts: Vec<(f64, f64)> = s
                    .h_series
                    .iter()
                    .filter(|p| p.scheme == Scheme::Stabilized)
                    .map(|p| (p.h_mean, rel_err(p.values[k], r.values[k])))
                    .collect();
                let local: Vec<String> = pts.windows(2).map(|w| f3(log_slope(w))).collect();
                let diff = s
                    .h_series
                    .iter()
                    .filter(|p| p.scheme == Scheme::Linearized)
                    .filter_map(|l| {
                        s.h_series
                            .iter()
                            .find(|p| p.scheme == Scheme::Stabilized && p.h == l.h)
                            .map(|p| rel_err(l.values[k], p.values[k]))
                    })
                    .reduce(f64::max);
                (local.join(", "), diff)
            }
            None => (String::new(), None),
        };
        let _ = writeln!(
            t,
            "| {q} | {} | {} | {local} | {} |",
            s.reference_h
                .as_ref()
                .map_or("-".into(), |r| format!("{:.6}", r.values[k])),
            f3(o.get("stabilized").copied().flatten()),
            fe(diff)
        );
    }
    if let Some(r) = &s.reference_h {
        let worst = |k: usize, h: f64| {
            s.h_series
                .iter()
                .find(|p| p.scheme == Scheme::Stabilized && p.h == h)
                .map(|p| rel_err(p.values[k], r.values[k]))
        };
        let _ = writeln!(
            t,
            "\nAt h = {}{} the relative errors are: F per area {}, \
             e pentamer {}, e hexamer {}, g pentamer {}, g hexamer {}.",
            plan.h_tau,
            if plan.h_tau == 0.9 {
                " (the h of the Fig 5 scenes)"
            } else {
                ""
            },
            fe(worst(0, plan.h_tau)),
            fe(worst(1, plan.h_tau)),
            fe(worst(2, plan.h_tau)),
            fe(worst(3, plan.h_tau)),
            fe(worst(4, plan.h_tau))
        );
    }
    let _ = writeln!(
        t,
        "\nτ-convergence at h = {}: the steady state does not depend on τ (shared fixed points); \
         over τ = {} (stabilised) and {} (linearised) the largest relative deviation from τ = {} is \
         {} for F per area and {} for e/g (the steady-state rule, tolerance {STEADY_TOLERANCE:e}, \
         checks every {CHECK_EVERY} time units). The transient F(t = {}) against τ = {} (stabilised) \
         shows the time order{}: {} for the stabilised and {} for the linearised scheme \
         (`order_tau.svg`, expected 1).\n",
        plan.h_tau,
        fmt_list(&plan.tau_stab),
        fmt_list(&plan.tau_lin),
        plan.tau_steady_ref,
        fe(s.steady_tau_error_max.get(QUANTITIES[0]).copied()),
        fe(s
            .steady_tau_error_max
            .iter()
            .filter(|(k, _)| k.as_str() != QUANTITIES[0])
            .map(|(_, v)| *v)
            .reduce(f64::max)),
        plan.t_transient,
        plan.tau_tr_ref,
        if plan.tau_fit_max.is_finite() {
            format!(" (fit over τ ≤ {})", plan.tau_fit_max)
        } else {
            String::new()
        },
        f3(s.order_tau_transient.get("stabilized").copied().flatten()),
        f3(s.order_tau_transient.get("linearized").copied().flatten())
    );
    if let Some((a, b)) = &s.drift {
        let ch: Vec<String> = QUANTITIES
            .iter()
            .zip(a.values.iter().zip(&b.values))
            .map(|(q, (x, y))| format!("{q} {:.1e}", rel_err(*y, *x)))
            .collect();
        let _ = writeln!(
            t,
            "After F is steady the particle values still creep (a slow mode of almost no energy): \
             holding the h = {}, τ = 2 run from t = {} to t = {} changes F by {:.1e} but {}; this \
             bounds how well the steady e and g are defined.\n",
            plan.h_tau,
            a.simulated_time,
            b.simulated_time,
            rel_err(b.energy, a.energy),
            ch[1..].join(", ")
        );
    }
    // Transient error constants at τ = 1.
    if let Some(r) = &s.reference_transient {
        let at = |sch: Scheme, tau: f64| {
            s.transient
                .iter()
                .find(|p| p.scheme == sch && p.tau == tau)
                .map(|p| (rel_err(p.energy_per_area, r.energy_per_area), p.wall_time_s))
        };
        if let (Some(a), Some(b)) = (at(Scheme::Stabilized, 1.0), at(Scheme::Linearized, 1.0)) {
            let _ = writeln!(
                t,
                "At τ = 1 the transient error is {:.2e} (stabilised, {:.2} s) against {:.2e} \
                 (linearised, {:.2} s): the stabilisation term S(ρ − ρ_m) costs accuracy in the \
                 transient, the LU costs time.\n",
                a.0, a.1, b.0, b.1
            );
        }
        // Equal transient accuracy: the cheapest stabilised run at least as accurate as each
        // linearised one.
        let err = |p: &TransientPoint| rel_err(p.energy_per_area, r.energy_per_area);
        let lines: Vec<String> = s
            .transient
            .iter()
            .filter(|p| p.scheme == Scheme::Linearized)
            .filter_map(|l| {
                s.transient
                    .iter()
                    .filter(|p| p.scheme == Scheme::Stabilized && err(p) <= err(l))
                    .min_by(|a, b| a.wall_time_s.total_cmp(&b.wall_time_s))
                    .map(|st| {
                        format!(
                            "linearised τ = {} ({:.1e}, {:.2} s) vs stabilised τ = {} ({:.1e}, \
                             {:.2} s): {:.0}×",
                            l.tau,
                            err(l),
                            l.wall_time_s,
                            st.tau,
                            err(st),
                            st.wall_time_s,
                            l.wall_time_s / st.wall_time_s.max(1e-9)
                        )
                    })
            })
            .collect();
        if !lines.is_empty() {
            let _ = writeln!(
                t,
                "At equal transient accuracy (`transient_error_vs_wall.svg`), the cheapest \
                 stabilised run at least as accurate: {}.\n",
                lines.join("; ")
            );
        }
    }
    // Speed at equal accuracy.
    let find = |sch: Scheme, h: f64| {
        s.h_series
            .iter()
            .find(|p| p.scheme == sch && p.h == h)
            .cloned()
    };
    if let (Some(a), Some(b)) = (
        find(Scheme::Stabilized, plan.h_tau),
        find(Scheme::Linearized, plan.h_tau),
    ) {
        let _ = writeln!(
            t,
            "Time to steady state at h = {} and τ = {}: stabilised {:.2} s ({} steps), linearised \
             {:.2} s ({} steps), the same steady F to {:.1e} (relative): {:.0}× faster at equal \
             accuracy (`error_vs_wall_*.svg`).\n",
            plan.h_tau,
            plan.tau_h,
            a.wall_time_s,
            a.steps,
            b.wall_time_s,
            b.steps,
            rel_err(a.energy, b.energy),
            b.wall_time_s / a.wall_time_s.max(1e-9)
        );
    }
    if !s.h_coarse.is_empty() {
        let items: Vec<String> = s
            .h_coarse
            .iter()
            .map(|p| {
                format!(
                    "h = {} ({} vertices) {} at t = {}{}, F = {:.4} at the end{}",
                    p.h,
                    p.vertices,
                    if p.converged {
                        "meets the steady-state rule only"
                    } else {
                        "is still not steady"
                    },
                    p.simulated_time,
                    if p.converged {
                        String::new()
                    } else {
                        format!(" ({})", p.stop_reason)
                    },
                    p.energy,
                    p.energy_t100
                        .map_or(String::new(), |(t, e)| format!(" (F = {e:.4} at t = {t})"))
                )
            })
            .collect();
        let _ = writeln!(
            t,
            "Coarse meshes (`order_h.svg`, not fitted): {}; at h ≤ 1.1 every run is steady by \
             t ≈ 100. With ≤ 6 mesh points per lattice spacing a the icosahedral state is not a \
             steady state of the discrete problem: it drifts slowly to a lower-energy state.\n",
            items.join("; ")
        );
    }

    // Stability.
    let _ = writeln!(t, "### Stability map (`stability_map.svg`)\n");
    let _ = writeln!(
        t,
        "Largest τ for which a run with the energy checked every step (check_interval 1) finishes, \
         by bisection in log τ over [{}, {}] to a ratio {}:\n",
        plan.tau_search.0, plan.tau_search.1, plan.tau_ratio
    );
    let _ = writeln!(t, "| scheme | S | start | h (mean edge) | largest stable τ | smallest unstable τ | failure at the unstable τ |");
    let _ = writeln!(t, "|---|---|---|---|---|---|---|");
    for r in &s.stability {
        let (st, un) = match r.limit {
            StabilityLimit::Bracketed { stable, unstable } => {
                (format!("{stable:.3}"), format!("{unstable:.3}"))
            }
            StabilityLimit::AtLeast { tau } => (format!("≥ {tau} (cap)"), "none found".into()),
            StabilityLimit::Below { tau } => (format!("< {tau}"), format!("{tau}")),
        };
        let fail = r
            .probes
            .iter()
            .filter(|p| !p.stable)
            .min_by(|a, b| a.tau.total_cmp(&b.tau))
            .map_or("-".into(), |p| {
                format!(
                    "`{}`{}",
                    p.kind,
                    if p.checkpoint.is_some() {
                        ", checkpoint.json written"
                    } else {
                        ", no checkpoint"
                    }
                )
            });
        let s_txt = match r.scheme {
            Scheme::Stabilized if r.stabilization == 1.0 => "1 (default)".to_string(),
            Scheme::Stabilized => format!("{}", r.stabilization),
            Scheme::Linearized => "-".into(),
        };
        let _ = writeln!(
            t,
            "| {} | {s_txt} | {} | {} ({:.3}) | {st} | {un} | {fail} |",
            scheme_label(r.scheme),
            r.start,
            r.h,
            r.h_mean
        );
    }
    let _ = writeln!(
        t,
        "\nA failure is `Stage1Error::EnergyRise` (\"energy rose from … the time step is too large \
         for this scheme. Last checkpoint kept in …\") or `PfcError::BlowUp`; the driver writes the \
         last state that passed a check to `checkpoint.json` (kept under `stability/` for every \
         failed probe). Tests: `chart::tests::stabilized_scheme_with_minimal_stabilization_is_a_clear_error`, \
         `tests/stage1.rs::unstable_time_step_is_a_clear_error_with_checkpoint`.\n"
    );

    // Failure kinds seen over all probes.
    let mut kinds: BTreeMap<String, (usize, usize, String)> = BTreeMap::new();
    for p in s
        .stability
        .iter()
        .flat_map(|r| &r.probes)
        .filter(|p| !p.stable)
    {
        let e = kinds
            .entry(p.kind.clone())
            .or_insert((0, 0, p.message.clone()));
        e.0 += 1;
        e.1 += usize::from(p.checkpoint.is_some());
    }
    for (k, (n, ck, msg)) in &kinds {
        let _ = writeln!(
            t,
            "- `{k}`: {n} failed probes, {ck} with `checkpoint.json`; e.g. \"{}\"",
            msg.chars().take(260).collect::<String>()
        );
    }
    if kinds.contains_key("particles") {
        let _ = writeln!(
            t,
            "\nThe `particles` failures are not instabilities: from a random start a huge τ damps \
             the density to the uniform state in a few steps, the steady-state rule \
             (|ΔF|/(|F| Δt) with Δt = τ·check_interval) is met at once, and the particle analysis \
             then finds no maxima. That error comes after the time loop, where the driver writes no \
             checkpoint."
        );
    }
    let _ = writeln!(t);

    // Neighbours.
    let _ = writeln!(t, "### Where methods fail\n");
    let _ = writeln!(
        t,
        "**Neighbour counts** (`neighbours_misclassified.svg`, `neighbours_charge.svg`): random \
         starts, h = {}, seeds {:?}, R = {} … {}. Per R: particles N, fraction whose Euclidean \
         1.5a count differs from the Delaunay count, and Σ(6 − n) of the Euclidean counts \
         (Delaunay: 12 in every run):\n",
        plan.h_neighbours,
        plan.seeds,
        plan.radii.first().copied().unwrap_or(0.0),
        plan.radii.last().copied().unwrap_or(0.0)
    );
    let _ = writeln!(
        t,
        "| R | N | count differs | defect status differs | Σ(6 − n) Euclidean | d/a |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|");
    for &r in &plan.radii {
        let v: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.radius == r).collect();
        if v.is_empty() {
            let _ = writeln!(t, "| {r} | failed | | | |");
            continue;
        }
        let join = |f: &dyn Fn(&NeighbourPoint) -> String| {
            v.iter().map(|p| f(p)).collect::<Vec<_>>().join(" / ")
        };
        let _ = writeln!(
            t,
            "| {r} | {} | {} | {} | {} | {} |",
            join(&|p| p.n_particles.to_string()),
            join(&|p| format!("{:.2}", p.mismatch_fraction)),
            join(&|p| format!("{:.2}", p.defect_mismatch_fraction)),
            join(&|p| p.euclid_charge.to_string()),
            join(&|p| format!("{:.3}", p.nn_distance_over_a))
        );
    }
    let bad: Vec<&NeighbourPoint> = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction > 0.0)
        .collect();
    let good: Vec<&NeighbourPoint> = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction == 0.0)
        .collect();
    let exact_r: Vec<f64> = plan
        .radii
        .iter()
        .copied()
        .filter(|&r| {
            let v: Vec<&&NeighbourPoint> = good.iter().filter(|p| p.radius == r).collect();
            !v.is_empty() && v.len() == s.neighbours.iter().filter(|p| p.radius == r).count()
        })
        .collect();
    let undetected = bad.iter().filter(|p| p.euclid_charge == 12).count();
    let all_bad_up_to = plan
        .radii
        .iter()
        .take_while(|&&r| {
            let v: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.radius == r).collect();
            !v.is_empty() && v.iter().all(|p| p.mismatch_fraction == 1.0)
        })
        .last()
        .copied();
    let max_r_bad = bad.iter().map(|p| p.radius).fold(f64::NAN, f64::max);
    let d_bad = bad
        .iter()
        .map(|p| p.nn_distance_over_a)
        .fold(f64::NAN, f64::max);
    let d_good = good
        .iter()
        .map(|p| p.nn_distance_over_a)
        .fold(f64::NAN, f64::min);
    let _ = writeln!(
        t,
        "\nThe Euclidean rule misclassifies particles in {} of {} runs (largest such R: \
         {}); it is exact for every seed only at R = {}. Misclassification is not \
         monotone in R: it follows the packing. With mean nearest-neighbour distance d, second \
         neighbours (at ≈ √3 d) are counted once √3 d < 1.5a, i.e. d < 0.87a; the largest d of a \
         misclassifying run is {:.3}a, the smallest d of an exact run {:.3}a{} \
         (`neighbours_vs_spacing.svg`). {}Σ(6 − n) = 12 holds for the Euclidean counts in {} of {} runs, and in {} of the {} \
         misclassifying runs, so the Euler check flags {}.{}\n",
        bad.len(),
        s.neighbours.len(),
        if max_r_bad.is_finite() {
            format!("{max_r_bad}")
        } else {
            "-".into()
        },
        if exact_r.is_empty() {
            "none".to_string()
        } else {
            fmt_list(&exact_r)
        },
        d_bad,
        d_good,
        if d_bad < d_good {
            ": the mean spacing separates them"
        } else {
            ": they overlap, so local crowding (a few particles closer than the mean), not the \
             mean spacing, decides"
        },
        match all_bad_up_to {
            Some(r) => format!("Up to R = {r} every particle of every run is misclassified. "),
            None => String::new(),
        },
        good.iter().filter(|p| p.euclid_charge == 12).count() + undetected,
        s.neighbours.len(),
        undetected,
        bad.len(),
        if undetected == 0 {
            "every misclassifying run here"
        } else {
            "only some of them"
        },
        if s.neighbour_failures.is_empty() {
            String::new()
        } else {
            format!(
                " Runs that failed: {}.",
                s.neighbour_failures
                    .iter()
                    .map(|f| format!("{} ({})", f.what, f.error))
                    .collect::<Vec<_>>()
                    .join("; ")
            )
        }
    );

    // VBS.
    let acc: Vec<&VbsPoint> = s.vbs.iter().filter(|p| p.accepted).collect();
    let bmin = acc.iter().map(|p| p.beta).fold(f64::INFINITY, f64::min);
    let refused = s
        .vbs
        .iter()
        .filter(|p| !p.accepted)
        .max_by(|a, b| a.beta.total_cmp(&b.beta));
    let best = acc
        .iter()
        .filter_map(|p| p.midpoint_error_smooth.map(|e| (p.beta, e)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let _ = writeln!(
        t,
        "**VBS interpolation** (`vbs_condition.svg`, `vbs_error.svg`): the {} particles of the \
         stabilised h = {} run, β = {:.0e} … {:.1}. Errors are max-norm, relative to the range \
         of the values: for a smooth reference with the structure of the measured g, \
         g_ref(x) = ḡ_hex + (ḡ_pent − ḡ_hex) Σ_k exp(−|x − P_k|²/2σ²), σ = a/2, over the pentamers P_k, \
         sampled at the particles and compared at the Delaunay edge midpoints and leave-one-out; \
         and leave-one-out for the measured g itself.\n",
        s.vbs_source
            .as_ref()
            .map_or("-".into(), |_| "42".to_string()),
        plan.h_tau,
        plan.betas.first().copied().unwrap_or(0.0),
        plan.betas.last().copied().unwrap_or(0.0)
    );
    let _ = writeln!(
        t,
        "| β | condition | accepted | midpoints (smooth) | LOO (smooth) | LOO (stage-one g) |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|");
    for p in &s.vbs {
        let _ = writeln!(
            t,
            "| {:.2e} | {:.2e} | {} | {} | {} | {} |",
            p.beta,
            p.condition,
            if p.accepted { "yes" } else { "**no**" },
            fe(p.midpoint_error_smooth),
            fe(p.loo_error_smooth),
            fe(p.loo_error_g)
        );
    }
    let _ = writeln!(
        t,
        "\nThe smallest accepted β is {:.2e}{}. Below it `Vbs::new` returns \
         `StiffnessError::IllConditioned` (condition > VBS_MAX_CONDITION = {VBS_MAX_CONDITION:e}), \
         e.g. \"{}\"; stage two (`capsid morph`) then stops with `Stage2Error::Stiffness` (\"bending stiffness: …\") instead of using meaningless weights. \
         Large β (narrow Gaussians, β ≫ 1/a² ≈ {:.3}) is well conditioned but g̃ sags towards 0 \
         between the particles.\n",
        bmin,
        best.map_or(String::new(), |(b, e)| format!(
            "; the smallest midpoint error of the smooth reference, {e:.2e}, is at β = {b:.2e}"
        )),
        refused
            .and_then(|p| p.error.clone())
            .unwrap_or_else(|| "none refused".into()),
        1.0 / lattice_spacing().powi(2)
    );
    let paper: Vec<String> = s
        .vbs
        .iter()
        .filter(|p| p.beta == 0.03 || p.beta == 0.06)
        .map(|p| {
            format!(
                "β = {} (condition {:.2}, midpoint error {}, LOO of g {})",
                p.beta,
                p.condition,
                fe(p.midpoint_error_smooth),
                fe(p.loo_error_g)
            )
        })
        .collect();
    let loo_min = acc
        .iter()
        .filter_map(|p| p.loo_error_g)
        .fold(f64::INFINITY, f64::min);
    if !paper.is_empty() {
        let _ = writeln!(
            t,
            "The paper's values: {}. The smallest leave-one-out error of the measured g over all \
             accepted β is {:.2} of its range{}.\n",
            paper.join("; "),
            loo_min,
            if loo_min > 0.5 {
                ": a pentamer's g cannot be predicted from its hexamer neighbours, so g̃ between \
                 the particles is a modelling choice, not the approximation of a smooth field"
            } else {
                ""
            }
        );
    }
    if !s.failures.is_empty() {
        let _ = writeln!(t, "Runs that failed unexpectedly:\n");
        for f in &s.failures {
            let _ = writeln!(t, "- {}: {}", f.what, f.error);
        }
    }
    t
}

/// The short list at the top of the README section.
fn summary_bullets(s: &Summary) -> String {
    let mut b = String::new();
    let fits: Vec<(String, Option<f64>)> = QUANTITIES
        .iter()
        .map(|q| {
            (
                q.to_string(),
                s.order_h
                    .get(*q)
                    .and_then(|m| m.get("stabilized").copied().flatten()),
            )
        })
        .collect();
    let near2 = fits
        .iter()
        .all(|(_, o)| o.is_some_and(|o| (1.6..=2.6).contains(&o)));
    let tau_o = |k: &str| s.order_tau_transient.get(k).copied().flatten();
    let near1 = ["stabilized", "linearized"]
        .iter()
        .all(|k| tau_o(k).is_some_and(|o| (0.8..=1.3).contains(&o)));
    let _ = writeln!(
        b,
        "- **Orders**: in h{} ({}); in τ{}, for the transient F(t = {}) (stabilised {}, \
         linearised {}); the steady state does not depend on τ.",
        if near2 { " ≈ 2" } else { "" },
        fits.iter()
            .map(|(q, o)| format!("{q} {}", f3(*o)))
            .collect::<Vec<_>>()
            .join(", "),
        if near1 { " ≈ 1" } else { "" },
        s.plan.t_transient,
        f3(tau_o("stabilized")),
        f3(tau_o("linearized"))
    );
    let find = |sch: Scheme, h: f64| s.h_series.iter().find(|p| p.scheme == sch && p.h == h);
    if let (Some(a), Some(l)) = (
        find(Scheme::Stabilized, s.plan.h_tau),
        find(Scheme::Linearized, s.plan.h_tau),
    ) {
        let _ = writeln!(
            b,
            "- **Speed**: at h = {} the stabilised scheme reaches the same steady state {:.0}× \
             faster ({:.2} s against {:.2} s).",
            s.plan.h_tau,
            l.wall_time_s / a.wall_time_s.max(1e-9),
            a.wall_time_s,
            l.wall_time_s
        );
    }
    let lim = |sch: Scheme, st: f64, start: &str| -> Option<String> {
        let v: Vec<&StabilityRow> = s
            .stability
            .iter()
            .filter(|r| r.scheme == sch && r.stabilization == st && r.start == start)
            .collect();
        if v.is_empty() {
            return None;
        }
        if v.iter()
            .all(|r| matches!(r.limit, StabilityLimit::AtLeast { .. }))
        {
            return Some(format!("never unstable up to τ = {}", s.plan.tau_search.1));
        }
        let st: Vec<f64> = v.iter().filter_map(|r| r.limit.largest_stable()).collect();
        let (a, c) = st
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, c), &x| {
                (a.min(x), c.max(x))
            });
        Some(if (c - a).abs() <= 1e-12 * c.abs() {
            format!("stable up to τ = {a:.2} at every h")
        } else {
            format!("stable up to τ = {a:.2}–{c:.2} over h")
        })
    };
    let mut parts = Vec::new();
    for (sch, st, name) in [
        (Scheme::Linearized, 1.0, "linearised"),
        (Scheme::Stabilized, 1.0, "stabilised S = 1 (default)"),
        (Scheme::Stabilized, 0.7, "stabilised S = 0.7"),
        (
            Scheme::Stabilized,
            0.4,
            "stabilised S = 0.4 (the smallest admissible, S ≥ ε)",
        ),
    ] {
        if let Some(l) = lim(sch, st, "icosahedral") {
            parts.push(format!("{name} {l}"));
        }
    }
    let _ = writeln!(
        b,
        "- **Stability** (N = 42 icosahedral start): {}.{}",
        parts.join("; "),
        lim(Scheme::Stabilized, 1.0, "random seed 1").map_or(String::new(), |l| format!(
            " From a random start the stabilised S = 1 run is {l}; beyond, it stops at a false \
             steady state (see below)."
        ))
    );
    let bad = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction > 0.0)
        .count();
    let all_bad_up_to = s
        .plan
        .radii
        .iter()
        .take_while(|&&r| {
            let v: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.radius == r).collect();
            !v.is_empty() && v.iter().all(|p| p.mismatch_fraction == 1.0)
        })
        .last()
        .copied();
    let undetected = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction > 0.0 && p.euclid_charge == 12)
        .count();
    let _ = writeln!(
        b,
        "- **Euclidean 1.5a rule**: misclassifies particles in {bad} of {} random-start runs at \
         R = {}{}; {}.",
        s.neighbours.len(),
        span(&s.plan.radii),
        all_bad_up_to.map_or(String::new(), |r| format!(", every particle for R ≤ {r}")),
        if undetected == 0 {
            "its Σ(6 − n) = 12 fails in every misclassifying run, so the Euler check catches it"
                .to_string()
        } else {
            format!("{undetected} misclassifying runs still give Σ(6 − n) = 12")
        }
    );
    let acc = s
        .vbs
        .iter()
        .filter(|p| p.accepted)
        .map(|p| p.beta)
        .fold(f64::INFINITY, f64::min);
    if acc.is_finite() {
        let _ = writeln!(
            b,
            "- **VBS**: `Vbs::new` refuses β < {acc:.1e} on the 42 particles with \
             `StiffnessError::IllConditioned` (condition > {VBS_MAX_CONDITION:e}); at β ≳ 0.06 \
             the Gaussians are too narrow and g̃ sags between the particles."
        );
    }
    let _ = writeln!(
        b,
        "\nWall times were measured on the 2-core machine while other jobs shared it; ratios \
         between schemes are more reliable than absolute seconds."
    );
    b
}

fn fe(x: Option<f64>) -> String {
    x.map_or("-".into(), |v| format!("{v:.2e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("capsid-chart-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn bisection_brackets_a_synthetic_threshold() {
        let mut calls = 0;
        let (lim, probes) = largest_stable(0.25, 1e4, 1.05, |t| {
            calls += 1;
            t <= 3.7
        })
        .unwrap();
        match lim {
            StabilityLimit::Bracketed { stable, unstable } => {
                assert!(stable <= 3.7 && unstable > 3.7, "{lim:?}");
                assert!(unstable / stable <= 1.05, "{lim:?}");
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(calls, probes.len());
        // hi first, then ~log2(ln(4e4)/ln(1.05)) ≈ 8 midpoints; lo never needed.
        assert_eq!(probes[0], (1e4, false));
        assert!(probes.len() <= 10, "{probes:?}");
        assert!(!probes.iter().any(|p| p.0 == 0.25));

        let (lim, probes) = largest_stable(0.25, 1e4, 1.05, |_| true).unwrap();
        assert_eq!(lim, StabilityLimit::AtLeast { tau: 1e4 });
        assert_eq!(probes.len(), 1);
        let (lim, probes) = largest_stable(0.25, 1e4, 1.05, |_| false).unwrap();
        assert_eq!(lim, StabilityLimit::Below { tau: 0.25 });
        assert_eq!(probes.last(), Some(&(0.25, false)));
        // Threshold below every midpoint but above lo: bracketed at the bottom.
        let (lim, _) = largest_stable(0.25, 1e4, 1.05, |t| t <= 0.26).unwrap();
        assert!(
            matches!(lim, StabilityLimit::Bracketed { stable, unstable } if stable <= 0.26 && unstable > 0.26),
            "{lim:?}"
        );
        assert_eq!(lim.largest_stable().map(|s| s <= 0.26), Some(true));

        for (lo, hi) in [
            (0.0, 1.0),
            (2.0, 1.0),
            (f64::NAN, 1.0),
            (1.0, f64::INFINITY),
        ] {
            assert!(matches!(
                largest_stable(lo, hi, 1.1, |_| true),
                Err(BisectError::Range { .. })
            ));
        }
        for r in [1.0, 0.5, f64::NAN] {
            assert!(matches!(
                largest_stable(1.0, 2.0, r, |_| true),
                Err(BisectError::Ratio(_))
            ));
        }
    }

    /// The default stabilisation S = 1 never fails from the N = 42 start up to τ = 1e4 (stability
    /// map); at the smallest admissible S = ε = 0.4 a large τ is unstable, and that must be the
    /// documented error with the last good state in checkpoint.json, not a panic.
    #[test]
    fn stabilized_scheme_with_minimal_stabilization_is_a_clear_error() {
        let dir = tmpdir("stab-unstable");
        let sc = make_scene(json!({
            "name": "unstable", "radius": 6.3, "h": 0.9, "seed": 1,
            "init": {"kind": "random", "amplitude": 0.1},
            "scheme": "stabilized", "stabilization": 0.4, "tau": 100.0, "check_interval": 1,
        }))
        .unwrap();
        let err = stage1::run(&sc, &dir, &quiet()).unwrap_err();
        assert!(matches!(err, Stage1Error::EnergyRise { .. }), "{err}");
        let msg = err.to_string();
        assert!(
            msg.contains("energy rose") && msg.contains("too large"),
            "{msg}"
        );
        assert!(dir.join("checkpoint.json").exists());
        assert!(!dir.join("defects.json").exists());
        // The probe reports it the same way and names the checkpoint.
        let p = probe(&sc, &dir);
        assert!(!p.stable);
        assert_eq!(p.kind, "energy_rise");
        assert!(p
            .checkpoint
            .as_deref()
            .is_some_and(|c| c.ends_with("checkpoint.json")));
        std::fs::remove_dir_all(&dir).unwrap();

        // The default S = 1 at the top of the search range: a finished run.
        let sc = ico42_scene(0.9, 1e4, Scheme::Stabilized, 1.0, 1, 1e-7).unwrap();
        let p = probe(&sc, &dir);
        assert!(p.stable, "{p:?}");
        assert_eq!(p.n_particles, Some(42));
        assert!(!dir.exists());
    }

    #[test]
    fn slope_of_a_power_law_and_guards() {
        let pts: Vec<(f64, f64)> = [0.1, 0.2, 0.4, 0.8]
            .iter()
            .map(|&h| (h, 3.0 * h * h))
            .collect();
        assert!((log_slope(&pts).unwrap() - 2.0).abs() < 1e-12);
        assert_eq!(log_slope(&[(1.0, 1.0)]), None);
        assert_eq!(log_slope(&[(1.0, 1.0), (1.0, 2.0)]), None);
        assert_eq!(log_slope(&[(1.0, 0.0), (2.0, -1.0), (f64::NAN, 1.0)]), None);
    }

    #[test]
    fn hull_edges_of_the_icosahedron_and_vbs_sweep_reports_the_typed_error() {
        let (v, _) = crate::mesh::icosahedron();
        let pts: Vec<[f64; 3]> = v.iter().map(|p| scale(*p, 10.0)).collect();
        let e = hull_edges(&pts).unwrap();
        assert_eq!(e.len(), 30);
        assert!(hull_edges(&pts[..3]).is_err());
        let g: Vec<f64> = pts.iter().map(|p| 0.1 * p[2] / 10.0 - 0.3).collect();
        let smooth = |x: &[f64; 3]| 0.1 * x[2] / 10.0 - 0.3;
        let sweep = vbs_sweep(&pts, &g, 10.0, &[1e-12, 0.03, 3.0], &smooth).unwrap();
        assert!(!sweep[0].accepted);
        assert!(sweep[0]
            .error
            .as_deref()
            .unwrap()
            .contains("ill-conditioned"));
        assert!(sweep[0].condition > VBS_MAX_CONDITION);
        assert!(sweep[1].accepted && sweep[2].accepted);
        assert!(sweep[1].condition > sweep[2].condition);
        // Narrow Gaussians sag between the particles: worse than a moderate β.
        assert!(sweep[2].midpoint_error_smooth.unwrap() > sweep[1].midpoint_error_smooth.unwrap());
        assert!(vbs_sweep(&pts, &g[..3], 10.0, &[0.1], &smooth).is_err());
    }

    #[test]
    fn transient_rejects_a_step_that_does_not_divide_t() {
        let sc = ico42_scene(1.1, 0.3, Scheme::Stabilized, 1.0, 1, 1e-7).unwrap();
        assert!(transient_run(&sc, 1.0).is_err());
        assert!(ico42_scene(-1.0, 1.0, Scheme::Stabilized, 1.0, 1, 1e-7).is_err());
    }
}
