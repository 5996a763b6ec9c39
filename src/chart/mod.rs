//! Speed-versus-accuracy charts of stage one and the places where its methods fail
//! (`capsid chart --out data/chart [--quick]`).
//!
//! The parts: [`experiments`] runs what is measured, `draw` turns the [`Summary`] into charts,
//! `report` fills the template `report.md` with the measured values and tables (its `README.md`,
//! copied to `docs/chart.md` by `make chart`), this file holds the plan and the driver
//! [`chart`]; [`stage2`] is the stage-two chart (`capsid chart --stage2`).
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
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Why a chart run stopped; failures the charts measure (an unstable τ, a refused β) are data,
/// not errors.
#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error("creating {path}: {err}")]
    CreateDir { path: PathBuf, err: std::io::Error },
    #[error("chart scene: {0}")]
    Scene(#[from] serde_json::Error),
    #[error(transparent)]
    SceneInvalid(#[from] crate::scene::SceneError),
    #[error(transparent)]
    Stage1(#[from] Stage1Error),
    #[error(transparent)]
    Pfc(#[from] PfcError),
    #[error(transparent)]
    Stage2(#[from] crate::stage2::Stage2Error),
    #[error(transparent)]
    Bisect(#[from] BisectError),
    #[error("{0}")]
    Failed(String),
}

type Result<T, E = ChartError> = std::result::Result<T, E>;

/// `return Err(ChartError::Failed(format!(…)))`.
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err(ChartError::Failed(format!($($arg)*)))
    };
}

mod draw;
pub mod experiments;
mod report;
pub mod stage2;

use draw::*;
pub use experiments::*;
use report::*;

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

/// (mean edge, relative error of quantity `k` against `r`) along the stabilised h-series.
fn stabilized_h_errors(series: &[SteadyPoint], k: usize, r: &SteadyPoint) -> Vec<(f64, f64)> {
    series
        .iter()
        .filter(|p| p.scheme == Scheme::Stabilized)
        .map(|p| (p.h_mean, rel_err(p.values[k], r.values[k])))
        .collect()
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
    std::fs::create_dir_all(out).map_err(|err| ChartError::CreateDir {
        path: out.to_path_buf(),
        err,
    })?;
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
