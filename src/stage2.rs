//! Stage two driver: defects artifact → diffuse initial state → coupled evolution → isosurfaces,
//! time series, summary, with checkpoints and `--resume`.
//!
//! - Shape: a sphere of the stage-one radius R in the box [−L, L]³, L = `box_half_width`, or
//!   `box_scale`·R (the paper's Fig 7.1 margin is 15/11.5); L − R must exceed the layer width.
//!   φ = ½(1 + tanh(d/(√2κ))), d = R − |x|.
//! - ρ: the stage-one density extended constant along the normal (closest point on the stage-one
//!   mesh, barycentric interpolation), on the band where e_κ > band_cut · max e_κ.
//! - Optional first step of the paper (`relax_time` > 0): the diffuse PFC alone, φ fixed.
//! - Particles in 3-D: cells where ρ̃ = e_κρ > 0 is a maximum over its 26 neighbours, refined by a
//!   parabola per axis; coordination from the convex hull of their directions from the centroid.
//! - κ_N (DDL or VBS) is built from the 3-D particles at the start and rebuilt every
//!   `rebuild_every` steps (default 50 for DDL, 0 = never for VBS), so it follows the particles.
//!
//! Output directory: one run at a time (`<out>/.capsid.lock`, [`crate::io::DirLock`]; a second run
//! is refused naming the first one's pid, a crashed run's lock is taken over). The results
//! (`summary.json`, `timeseries.json`, `surfaces.pvd`, `surface_*.vtu`) are kept in memory during
//! the run, written into `<out>/.run-<pid>` at the end and swapped in as a whole
//! ([`crate::io::Staging`]); a failed or killed run leaves an earlier run's results as they were.
//! Its checkpoint is `<out>/checkpoint.json` (every `checkpoint_seconds`, on failure, and on a
//! failed final write), which `--resume` continues; it holds the surfaces written so far and the
//! time series, carries a schema version and a SHA-256 of its content, and is refused when either
//! does not match. Where `<out>` holds no earlier result set (no `summary.json`), each checkpoint
//! also writes the time series so far to `<out>/timeseries.json`, so that a stopped or failed run
//! can be inspected (`capsid chart --stage2` reads it); an earlier result set is never touched.

use crate::artifact::DefectsArtifact;
use crate::diffuse::evolution::{
    layer_width, profile, DensityPreconditioner, Energies, Morph, MorphError, MorphParams,
    MorphState, PhiPreconditioner, PhiSolver, StepStats, TensionScheme,
};
use crate::diffuse::grid::Grid;
use crate::diffuse::init::DensityExtension;
use crate::diffuse::isosurface::{extract_isosurface, SurfaceMesh};
use crate::io::{
    read_checked_json, sha256_file, vtu_string, write_checked_json, DirLock, IoError, Staging,
    TriMeshData,
};
use crate::mesh::{norm, normalize, sub};
use crate::particles::coordination_delaunay;
use crate::scene::{positive as pos, SceneError, Validate};
use crate::stiffness::{Ddl, Vbs};
use serde::{Deserialize, Serialize};
use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

/// Bending-stiffness model.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum StiffnessModel {
    /// κ_N = M_N min{min over defects |x − p_i|, a} + δκ_N.
    Ddl {
        m_n: f64,
        #[serde(default = "default_delta")]
        delta: f64,
    },
    /// κ_N = M_N (g̃ − min g̃) + δκ_N, g̃ the Gaussian RBF interpolant of g at the particles.
    Vbs {
        m_n: f64,
        beta: f64,
        #[serde(default = "default_delta")]
        delta: f64,
    },
}

fn default_delta() -> f64 {
    crate::stiffness::DEFAULT_DELTA
}
fn d_kappa() -> f64 {
    0.6
}
fn d_one() -> f64 {
    1.0
}
fn d_box() -> f64 {
    15.0 / 11.5
}
fn d_band() -> f64 {
    1e-3
}
fn d_xi() -> f64 {
    1e-6
}
fn d_tol() -> f64 {
    1e-8
}
fn d_iters() -> usize {
    1000
}
fn d_restart() -> usize {
    100
}
fn d_record() -> usize {
    10
}
fn d_true() -> bool {
    true
}
fn d_phi_band_tol() -> f64 {
    crate::diffuse::evolution::DEFAULT_PHI_BAND_TOL
}
fn d_relax_tau() -> f64 {
    1.0
}

/// Stage two scene.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MorphScene {
    pub name: String,
    pub stiffness: StiffnessModel,
    /// Interface width parameter κ.
    #[serde(default = "d_kappa")]
    pub kappa: f64,
    #[serde(default = "d_one")]
    pub gamma: f64,
    pub m_a: f64,
    #[serde(default)]
    pub m_v: f64,
    pub tau: f64,
    pub t_end: f64,
    /// Grid spacing; the layer 0.05 < φ < 0.95 (4.16κ wide) must span ≥ 4 cells.
    pub h: f64,
    /// Box half-width over R (used when `box_half_width` is absent).
    #[serde(default = "d_box")]
    pub box_scale: f64,
    /// Box half-width L (overrides `box_scale`). The margin L − R must hold the layer.
    #[serde(default)]
    pub box_half_width: Option<f64>,
    /// Times at which isosurfaces are written (0 ≤ t ≤ t_end).
    pub output_times: Vec<f64>,
    #[serde(default = "d_record")]
    pub record_every: usize,
    /// Steps between κ_N rebuilds from re-detected particles (0: never). Default: 50 for DDL,
    /// 0 for VBS (rebuilt VBS κ_N made F_Helfrich jump 5–12×; README).
    #[serde(default)]
    pub rebuild_every: Option<usize>,
    #[serde(default = "d_true")]
    pub couple_density: bool,
    #[serde(default = "d_band")]
    pub band_cut: f64,
    #[serde(default = "d_xi")]
    pub xi: f64,
    #[serde(default = "d_one")]
    pub stabilization: f64,
    #[serde(default = "d_tol")]
    pub solver_tol: f64,
    #[serde(default = "d_iters")]
    pub max_iters: usize,
    /// GMRES restart length (Krylov vectors kept) of the φ solve.
    #[serde(default = "d_restart")]
    pub gmres_restart: usize,
    /// Time discretisation of the tension term: "split" (default, σ⁻ explicit) or "implicit".
    #[serde(default)]
    pub tension: TensionScheme,
    /// Where the φ step solves: "band" (default: the cells of the interface) or "full" (the
    /// whole grid, the reference).
    #[serde(default)]
    pub phi_solver: PhiSolver,
    /// The band holds the cells with tol < φ < 1 − tol (plus a pad); the others are held.
    #[serde(default = "d_phi_band_tol")]
    pub phi_band_tol: f64,
    /// Preconditioner of the full-grid φ solve: "scaled" (default) or "mean".
    #[serde(default)]
    pub phi_preconditioner: PhiPreconditioner,
    /// Preconditioner of the density CG: "auto" (default: Jacobi, spectral if Jacobi stalls),
    /// "jacobi" or "spectral".
    #[serde(default)]
    pub density_preconditioner: DensityPreconditioner,
    /// Diffuse PFC alone (φ fixed) for this long before the coupled run.
    #[serde(default)]
    pub relax_time: f64,
    #[serde(default = "d_relax_tau")]
    pub relax_tau: f64,
    /// Particle count the scene is meant for (checked against the artifact when given).
    #[serde(default)]
    pub particles: Option<usize>,
    /// Stop at a steady state ([`Steady`]); absent: run to `t_end`. With it `t_end` is a limit.
    #[serde(default)]
    pub steady: Option<Steady>,
}

fn d_asph_floor() -> f64 {
    1e-3
}

/// The steady-state criterion of stage two, checked at every time-series row: over the window
/// [t − window, t] (from the last row at or before t − window to the row at t),
///
/// - asphericity: (max A − min A) / (window · max(Ā, asphericity_floor)) < asphericity_rate,
///   A = ⟨ΔR²⟩/R̄², Ā its mean over the window;
/// - energy: (max E − min E) / (window · S) < energy_rate, E = F_H + P_A + P_V (+ F_PFC when the
///   density is coupled), S the sum of the absolute values of those terms at t.
///
/// Both must hold; the run then ends at t (its surface is written as the last one). The rates are
/// a function of the time series alone, which the checkpoint carries, so a resumed run stops at
/// the same step as a straight one.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Steady {
    /// Simulated time over which both rates must stay below their tolerances.
    pub window: f64,
    /// Tolerance of the relative change of the asphericity per unit time.
    pub asphericity_rate: f64,
    /// Tolerance of the relative change of the total energy per unit time.
    pub energy_rate: f64,
    /// Asphericities below this count as round: the scale of the relative change, so that a
    /// shape changes by less than `asphericity_rate · max(A, floor)` per unit time (default 1e-3,
    /// about half the regular icosahedron's 2.3e-3; a sphere on these grids reads ≈ 2e-6 and
    /// wanders by ≈ 2e-7 per unit time as its radius drifts).
    #[serde(default = "d_asph_floor")]
    pub asphericity_floor: f64,
}

/// The two rates of [`Steady`] over the window ending at the last row of `series`; `None` while
/// the series does not cover a whole window.
pub fn steady_rates(series: &TimeSeries, st: &Steady, couple_density: bool) -> Option<(f64, f64)> {
    let i = series.time.len().checked_sub(1)?;
    let t = series.time[i];
    let from = t - st.window * (1.0 - 1e-9);
    let j = series.time.iter().rposition(|&s| s <= from)?;
    let energy = |k: usize| {
        let pfc = if couple_density { series.f_pfc[k] } else { 0.0 };
        let terms = [
            series.f_helfrich[k],
            series.penalty_area[k],
            series.penalty_volume[k],
            pfc,
        ];
        (
            terms.iter().sum::<f64>(),
            terms.iter().map(|x| x.abs()).sum::<f64>(),
        )
    };
    let range = |v: &mut dyn Iterator<Item = f64>| {
        v.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        })
    };
    let (alo, ahi) = range(&mut series.asphericity[j..=i].iter().copied());
    let amean = series.asphericity[j..=i].iter().sum::<f64>() / (i - j + 1) as f64;
    let (elo, ehi) = range(&mut (j..=i).map(|k| energy(k).0));
    let scale = energy(i).1.max(1e-300);
    Some((
        (ahi - alo) / (st.window * amean.abs().max(st.asphericity_floor)),
        (ehi - elo) / (st.window * scale),
    ))
}

/// How a finished run ended.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct StopInfo {
    /// "steady" (the `steady` criterion held) or "t_end".
    pub reason: String,
    /// Simulated time of the stop.
    pub time: f64,
    /// The rates of [`Steady`] at the stop (absent without `steady` or before a whole window).
    pub asphericity_rate: Option<f64>,
    pub energy_rate: Option<f64>,
}

impl Validate for MorphScene {
    fn validate(&self, file: &str) -> Result<(), SceneError> {
        if self.name.is_empty() {
            return Err(SceneError::field(file, "name", "must not be empty"));
        }
        pos(file, "kappa", self.kappa)?;
        pos(file, "gamma", self.gamma)?;
        pos(file, "tau", self.tau)?;
        pos(file, "t_end", self.t_end)?;
        if self.tau >= self.t_end {
            return Err(SceneError::field(
                file,
                "tau",
                format!("must be < t_end = {} (got {})", self.t_end, self.tau),
            ));
        }
        pos(file, "h", self.h)?;
        pos(file, "band_cut", self.band_cut)?;
        pos(file, "xi", self.xi)?;
        pos(file, "solver_tol", self.solver_tol)?;
        if !(self.phi_band_tol > 0.0 && self.phi_band_tol < 0.5) {
            return Err(SceneError::field(
                file,
                "phi_band_tol",
                format!("must lie in (0, 0.5) (got {})", self.phi_band_tol),
            ));
        }
        if let Some(l) = self.box_half_width {
            pos(file, "box_half_width", l)?;
        }
        if self.box_scale <= 1.0 || !self.box_scale.is_finite() {
            return Err(SceneError::field(
                file,
                "box_scale",
                format!("must be > 1 (got {})", self.box_scale),
            ));
        }
        if !(self.m_a >= 0.0 && self.m_v >= 0.0) {
            return Err(SceneError::field(file, "m_a", "m_a and m_v must be ≥ 0"));
        }
        let cells = layer_width(self.kappa) / self.h;
        if cells < 4.0 {
            return Err(SceneError::field(
                file,
                "h",
                format!(
                    "grid too coarse for kappa = {}: the layer (width {:.3}) spans {cells:.2} cells, at least 4 are needed (h ≤ {:.4})",
                    self.kappa,
                    layer_width(self.kappa),
                    layer_width(self.kappa) / 4.0
                ),
            ));
        }
        if self.stabilization <= 0.0 {
            return Err(SceneError::field(file, "stabilization", "must be > 0"));
        }
        if self.gmres_restart == 0 || self.max_iters == 0 {
            return Err(SceneError::field(
                file,
                "gmres_restart",
                "gmres_restart and max_iters must be ≥ 1",
            ));
        }
        if self.record_every == 0 {
            return Err(SceneError::field(file, "record_every", "must be ≥ 1"));
        }
        if self
            .output_times
            .iter()
            .any(|t| !(0.0..=self.t_end * (1.0 + 1e-12)).contains(t))
        {
            return Err(SceneError::field(
                file,
                "output_times",
                format!("must lie in [0, t_end = {}]", self.t_end),
            ));
        }
        if let Some(st) = &self.steady {
            pos(file, "steady.window", st.window)?;
            pos(file, "steady.asphericity_rate", st.asphericity_rate)?;
            pos(file, "steady.energy_rate", st.energy_rate)?;
            pos(file, "steady.asphericity_floor", st.asphericity_floor)?;
            let row = self.record_every as f64 * self.tau;
            if st.window < row || st.window >= self.t_end {
                return Err(SceneError::field(
                    file,
                    "steady.window",
                    format!(
                        "must lie in [record_every · tau = {row}, t_end = {}) so that it holds two rows of the time series and can end before t_end (got {})",
                        self.t_end, st.window
                    ),
                ));
            }
        }
        if self.relax_time < 0.0 {
            return Err(SceneError::field(file, "relax_time", "must be ≥ 0"));
        }
        if self.relax_time > 0.0 {
            pos(file, "relax_tau", self.relax_tau)?;
        }
        match self.stiffness {
            StiffnessModel::Ddl { m_n, delta } => {
                if !(m_n >= 0.0 && delta > 0.0) {
                    return Err(SceneError::field(
                        file,
                        "stiffness.m_n",
                        "m_n ≥ 0 and delta > 0 required",
                    ));
                }
            }
            StiffnessModel::Vbs { m_n, beta, delta } => {
                if !(m_n >= 0.0 && delta > 0.0) {
                    return Err(SceneError::field(
                        file,
                        "stiffness.m_n",
                        "m_n ≥ 0 and delta > 0 required",
                    ));
                }
                pos(file, "stiffness.beta", beta)?;
            }
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Stage2Error {
    #[error("artifact: {0}")]
    Params(#[from] crate::potential::ParamsError),
    #[error(transparent)]
    Artifact(#[from] crate::artifact::ArtifactError),
    #[error("field `box_half_width`/`box_scale`: the box half-width {half} leaves a margin {margin:.3} around R = {radius}, less than the interface layer ({layer:.3}); enlarge the box")]
    BoxTooSmall {
        half: f64,
        margin: f64,
        radius: f64,
        layer: f64,
    },
    #[error("initial state: {found} particles detected in 3-D, and they could not be triangulated (need ≥ 4 with Σ(6 − n) = 12); check the artifact and `band_cut`")]
    Particles { found: usize },
    #[error("field `stabilization`: must be ≥ epsilon = {epsilon} of the artifact so that the density matrix is SPD (got {got})")]
    Stabilization { epsilon: f64, got: f64 },
    #[error("field `h`: the grid would have {cells} cells, more than the limit {limit}")]
    GridTooLarge { cells: usize, limit: usize },
    #[error(
        "{path}: field `particles`: the scene is for {want} particles, the artifact has {got}"
    )]
    ParticleCount {
        path: String,
        want: usize,
        got: usize,
    },
    #[error("initial state: {0}")]
    Init(#[from] crate::diffuse::init::InitError),
    #[error("grid: {0}")]
    Grid(#[from] crate::diffuse::grid::GridError),
    #[error("bending stiffness: {0}")]
    Stiffness(#[from] crate::stiffness::StiffnessError),
    #[error("{err}; the last good state is in {checkpoint}")]
    Evolution { err: MorphError, checkpoint: String },
    #[error("isosurface: {0}")]
    Iso(#[from] crate::diffuse::isosurface::IsoError),
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    #[error("{path}: checkpoint: {msg}")]
    Checkpoint { path: String, msg: String },
    #[error("unreadable checkpoint: {0}; remove it or run without --resume")]
    CheckpointRead(IoError),
    #[error("{err}; the results in {out} are as they were; {checkpoint}")]
    Write {
        err: IoError,
        out: String,
        /// Where the final state went ("the final state is in …"), or why nowhere.
        checkpoint: String,
    },
    #[error("option `checkpoint_seconds`: must be a finite number ≥ 0 (got {0})")]
    CheckpointSeconds(f64),
    #[error("energy rose from {before} to {after} (relative {rel:.3e}) at t = {time} with the density frozen; the last good state is in {checkpoint}")]
    EnergyRise {
        before: f64,
        after: f64,
        rel: f64,
        time: f64,
        checkpoint: String,
    },
}

/// A particle detected in 3-D.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Particle3 {
    pub position: [f64; 3],
    pub coordination: usize,
    pub g: f64,
}

/// Maxima of ρ̃ = e_κρ > 0 over the 26-neighbourhood, sub-cell by a parabola per axis, with their
/// g = f(ρ) − |∇ρ|² − ½(Δ_κρ)² and Delaunay coordination of their directions from the centroid.
pub fn particles_3d(m: &Morph) -> Result<Vec<Particle3>, MorphError> {
    let g = &m.grid;
    let s = &m.state;
    let e = m.e_kappa(&s.phi)?;
    let band = m.band(&e);
    let rt: Vec<f64> = e.iter().zip(&s.rho).map(|(a, b)| a * b).collect();
    let [nx, ny, nz] = g.n;
    let mut found = Vec::new();
    let grad2 = g.grad_norm_sq(&s.rho)?;
    let mut div = vec![0.0; g.len()];
    g.div_a_grad(&band, &s.rho, &mut div)?;
    for k in 1..nz.saturating_sub(1) {
        for j in 1..ny.saturating_sub(1) {
            for i in 1..nx.saturating_sub(1) {
                let c = g.idx(i, j, k);
                if rt[c] <= 0.0 || band[c] <= 0.0 {
                    continue;
                }
                let mut is_max = true;
                'nb: for dk in -1i64..=1 {
                    for dj in -1i64..=1 {
                        for di in -1i64..=1 {
                            if di == 0 && dj == 0 && dk == 0 {
                                continue;
                            }
                            let q = g.idx(
                                (i as i64 + di) as usize,
                                (j as i64 + dj) as usize,
                                (k as i64 + dk) as usize,
                            );
                            // Ties broken by index so a plateau gives one maximum.
                            if rt[q] > rt[c] || (rt[q] == rt[c] && q < c) {
                                is_max = false;
                                break 'nb;
                            }
                        }
                    }
                }
                if !is_max {
                    continue;
                }
                let mut x = g.centre(i, j, k);
                let strides = [1usize, nx, nx * ny];
                for (ax, st) in strides.iter().enumerate() {
                    let (a, b0, cc) = (rt[c - st], rt[c], rt[c + st]);
                    let den = a - 2.0 * b0 + cc;
                    if den < 0.0 {
                        x[ax] += g.h * (0.5 * (a - cc) / den).clamp(-0.5, 0.5);
                    }
                }
                let r = s.rho[c];
                let lk = div[c] / band[c];
                let f = crate::potential::f_pot(r, m.p.epsilon);
                found.push((
                    Particle3 {
                        position: x,
                        coordination: 0,
                        g: f - grad2[c] - 0.5 * lk * lk,
                    },
                    rt[c],
                ));
            }
        }
    }
    // Maxima closer than half the lattice spacing are one particle (the layer is several cells
    // thick, so a particle can show two maxima); keep the higher ρ̃. Without this, VBS sees two
    // nearly coincident interpolation points and its weights explode.
    found.sort_by(|a, b| b.1.total_cmp(&a.1));
    let min_sep = 0.5 * crate::potential::LATTICE_SPACING;
    let mut kept: Vec<(Particle3, f64)> = Vec::new();
    for f in found {
        if kept
            .iter()
            .all(|k| norm(sub(k.0.position, f.0.position)) >= min_sep)
        {
            kept.push(f);
        }
    }
    let mut found: Vec<Particle3> = kept.into_iter().map(|k| k.0).collect();
    if found.len() >= 4 {
        let cen = centroid(found.iter().map(|p| p.position));
        let dirs: Vec<[f64; 3]> = found
            .iter()
            .map(|p| normalize(sub(p.position, cen)))
            .collect();
        if let Ok(c) = coordination_delaunay(&dirs) {
            for (p, ci) in found.iter_mut().zip(c) {
                p.coordination = ci;
            }
        }
    }
    Ok(found)
}

/// Mean of points (origin for none).
pub fn centroid(points: impl Iterator<Item = [f64; 3]>) -> [f64; 3] {
    let (mut c, mut n) = ([0.0; 3], 0usize);
    for p in points {
        c = crate::mesh::add(c, p);
        n += 1;
    }
    crate::mesh::scale(c, 1.0 / n.max(1) as f64)
}

fn build_kappa(
    scene: &MorphScene,
    m: &Morph,
    parts: &[Particle3],
    a: f64,
) -> Result<Vec<f64>, Stage2Error> {
    let g = &m.grid;
    let centres: Vec<[f64; 3]> = (0..g.len())
        .map(|p| {
            let [i, j, k] = g.ijk(p);
            g.centre(i, j, k)
        })
        .collect();
    Ok(match scene.stiffness {
        StiffnessModel::Ddl { m_n, delta } => {
            let defects: Vec<[f64; 3]> = parts
                .iter()
                .filter(|p| p.coordination != 6)
                .map(|p| p.position)
                .collect();
            Ddl::new(defects, m_n, a, delta)?.kappa_many(&centres)
        }
        StiffnessModel::Vbs { m_n, beta, delta } => {
            let e = m
                .e_kappa(&m.state.phi)
                .map_err(|err| Stage2Error::Evolution {
                    err,
                    checkpoint: "(none)".into(),
                })?;
            let band = m.band(&e);
            let band_pts: Vec<[f64; 3]> = centres
                .iter()
                .zip(&band)
                .filter(|(_, b)| **b > 0.0)
                .map(|(c, _)| *c)
                .collect();
            let vbs = Vbs::new(
                parts.iter().map(|p| p.position).collect(),
                parts.iter().map(|p| p.g).collect(),
                beta,
                m_n,
                delta,
                &band_pts,
            )?;
            vbs.kappa_many(&centres)
        }
    })
}

/// Mean-square asphericity ⟨ΔR²⟩/R̄² of a closed surface, area-weighted over triangle centroids.
pub fn asphericity(s: &SurfaceMesh) -> f64 {
    let mut area = 0.0;
    let mut rc = [0.0; 3];
    let cents: Vec<([f64; 3], f64)> = s
        .triangles
        .iter()
        .map(|t| {
            let (a, b, c) = (s.vertices[t[0]], s.vertices[t[1]], s.vertices[t[2]]);
            let ar = crate::mesh::triangle_area(a, b, c);
            (
                [
                    (a[0] + b[0] + c[0]) / 3.0,
                    (a[1] + b[1] + c[1]) / 3.0,
                    (a[2] + b[2] + c[2]) / 3.0,
                ],
                ar,
            )
        })
        .collect();
    for (c, a) in &cents {
        area += a;
        for k in 0..3 {
            rc[k] += a * c[k];
        }
    }
    if area == 0.0 {
        return 0.0;
    }
    rc = rc.map(|v| v / area);
    let rbar = cents
        .iter()
        .map(|(c, a)| a * norm(sub(*c, rc)))
        .sum::<f64>()
        / area;
    cents
        .iter()
        .map(|(c, a)| a * (norm(sub(*c, rc)) - rbar).powi(2))
        .sum::<f64>()
        / (area * rbar * rbar)
}

/// One row of the time series.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct TimeSeries {
    pub time: Vec<f64>,
    pub f_pfc: Vec<f64>,
    pub f_helfrich: Vec<f64>,
    pub penalty_area: Vec<f64>,
    pub penalty_volume: Vec<f64>,
    pub a_kappa: Vec<f64>,
    pub v_kappa: Vec<f64>,
    pub rho_mass: Vec<f64>,
    /// Area and volume of the isosurface φ = ½.
    pub area: Vec<f64>,
    pub volume: Vec<f64>,
    pub asphericity: Vec<f64>,
    pub particles: Vec<usize>,
    pub phi_iterations: Vec<usize>,
    pub rho_iterations: Vec<usize>,
    /// Profile stability margin of the last step ([`crate::diffuse::evolution::profile_margin`];
    /// null: no negative tension in the layer, or no step yet).
    #[serde(default)]
    pub profile_margin: Vec<Option<f64>>,
    pub wall_s: Vec<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SurfaceRef {
    pub file: String,
    pub time: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MorphSummary {
    pub schema: String,
    pub schema_version: u32,
    pub scene_name: String,
    pub scene: serde_json::Value,
    pub from: String,
    pub from_sha256: String,
    pub radius: f64,
    pub grid_spacing: f64,
    pub grid_cells: [usize; 3],
    pub box_half_width: f64,
    pub area_penalty: bool,
    pub particles_stage1: usize,
    pub particles_initial: usize,
    pub particles_final: usize,
    pub defects_initial: usize,
    pub defects_final: usize,
    /// Unit vectors from the centroid to the final defects.
    pub defect_directions: Vec<[f64; 3]>,
    pub asphericity: f64,
    pub surfaces: Vec<SurfaceRef>,
    pub steps: usize,
    pub simulated_time: f64,
    pub wall_time_s: f64,
    pub mean_phi_iterations: f64,
    pub mean_rho_iterations: f64,
    pub seconds_per_step: f64,
    pub peak_memory_mb: f64,
    pub final_energies: Energies,
    pub final_particles: Vec<Particle3>,
    /// Steady state or t_end, and when (absent in summaries of older builds).
    #[serde(default)]
    pub stop: Option<StopInfo>,
}

/// Schema of the stage-two checkpoint ([`crate::io::write_checked_json`]).
pub const CHECKPOINT_SCHEMA: &str = "capsid-morph-checkpoint";
pub const CHECKPOINT_VERSION: u32 = 2;

#[derive(Serialize, Deserialize)]
struct Checkpoint {
    scene: serde_json::Value,
    from_sha256: String,
    state: MorphState,
    kappa_n: Vec<f64>,
    a0: f64,
    v0: f64,
    series: TimeSeries,
    surfaces: Vec<SurfaceRef>,
    /// The VTU text of each surface in `surfaces`, written to `<out>` when the run ends.
    surface_vtu: Vec<String>,
    next_output: usize,
    particles_initial: usize,
    defects_initial: usize,
    wall_s: f64,
    iter_sums: (usize, usize),
    /// Solver statistics of the last step (they go into the next time-series entry).
    last_stats: LastStats,
    /// F_H + P_A + P_V at the last recording (the decay check with ρ frozen).
    last_total: Option<f64>,
}

/// [`StepStats`] in a checkpoint (the profile margin is ∞ without negative tension, which JSON
/// cannot hold: `None` there).
#[derive(Clone, Copy, Serialize, Deserialize)]
struct LastStats {
    phi_iterations: usize,
    rho_iterations: usize,
    band_cells: usize,
    #[serde(default)]
    phi_inner_iterations: usize,
    #[serde(default)]
    phi_cells: usize,
    profile_margin: Option<f64>,
}

impl From<StepStats> for LastStats {
    fn from(s: StepStats) -> Self {
        LastStats {
            phi_iterations: s.phi_iterations,
            rho_iterations: s.rho_iterations,
            band_cells: s.band_cells,
            phi_inner_iterations: s.phi_inner_iterations,
            phi_cells: s.phi_cells,
            profile_margin: Some(s.profile_margin).filter(|v| v.is_finite()),
        }
    }
}

impl From<LastStats> for StepStats {
    fn from(s: LastStats) -> Self {
        StepStats {
            phi_iterations: s.phi_iterations,
            rho_iterations: s.rho_iterations,
            band_cells: s.band_cells,
            phi_inner_iterations: s.phi_inner_iterations,
            phi_cells: s.phi_cells,
            profile_margin: s.profile_margin.unwrap_or(f64::INFINITY),
        }
    }
}

/// Files of a stage-two result set in an output directory.
fn is_result_file(name: &str) -> bool {
    matches!(name, "summary.json" | "timeseries.json" | "surfaces.pvd")
        || (name.starts_with("surface_") && name.ends_with(".vtu"))
}

/// Peak resident memory (VmHWM) in MiB, where /proc is available.
pub fn peak_memory_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

pub struct Stage2Options {
    pub resume: bool,
    pub checkpoint_seconds: f64,
    pub progress: bool,
    /// Stop after this many steps of this invocation, at the point where a periodic checkpoint is
    /// written (after the step, before that step's time-series entry and surface): what a run
    /// killed right after a checkpoint leaves. For tests of resume.
    pub stop_after: Option<usize>,
}

impl Default for Stage2Options {
    fn default() -> Self {
        Stage2Options {
            resume: false,
            checkpoint_seconds: 120.0,
            progress: std::io::stderr().is_terminal() && std::env::var_os("CI").is_none(),
            stop_after: None,
        }
    }
}

/// Outcome of a run: finished, or stopped early by `stop_after` (checkpoint written).
pub enum Outcome {
    Finished(Box<MorphSummary>),
    Stopped { step: usize },
}

fn surface_of(m: &Morph) -> Result<SurfaceMesh, Stage2Error> {
    Ok(extract_isosurface(
        &m.grid,
        &m.state.phi,
        0.5,
        &[("kappa_n", &m.kappa_n), ("rho", &m.state.rho)],
    )?)
}

/// Run a stage-two scene from a defects artifact.
pub fn run(
    scene: &MorphScene,
    from: &Path,
    out_dir: &Path,
    opts: &Stage2Options,
) -> Result<Outcome, Stage2Error> {
    if !(opts.checkpoint_seconds.is_finite() && opts.checkpoint_seconds >= 0.0) {
        return Err(Stage2Error::CheckpointSeconds(opts.checkpoint_seconds));
    }
    let start = Instant::now();
    let (art, mesh) = DefectsArtifact::load_checked(from)?;
    if let Some(want) = scene.particles {
        if want != art.summary.n_particles {
            return Err(Stage2Error::ParticleCount {
                path: from.display().to_string(),
                want,
                got: art.summary.n_particles,
            });
        }
    }
    let from_sha = sha256_file(from)?;
    let scene_json = serde_json::to_value(scene).expect("scene serialises");
    let r = art.resolved.radius;
    let a = art.resolved.lattice_spacing;
    let l = scene.box_half_width.unwrap_or(scene.box_scale * r);
    if l - r < layer_width(scene.kappa) {
        return Err(Stage2Error::BoxTooSmall {
            half: l,
            margin: l - r,
            radius: r,
            layer: layer_width(scene.kappa),
        });
    }
    // Whole cells: round the half-width up to a multiple of h.
    let ncell = (2.0 * l / scene.h).ceil();
    let half = 0.5 * ncell * scene.h;
    const MAX_CELLS: usize = 50_000_000;
    let cells = (ncell as usize).pow(3);
    if cells > MAX_CELLS {
        return Err(Stage2Error::GridTooLarge {
            cells,
            limit: MAX_CELLS,
        });
    }
    let crate::potential::PfcParams { epsilon, rho_mean } =
        crate::potential::PfcParams::from_scene(&art.scene)?;
    if scene.couple_density && scene.stabilization < epsilon {
        return Err(Stage2Error::Stabilization {
            epsilon,
            got: scene.stabilization,
        });
    }
    let rebuild_every = scene.rebuild_every.unwrap_or(match scene.stiffness {
        StiffnessModel::Ddl { .. } => 50,
        StiffnessModel::Vbs { .. } => 0,
    });
    let grid = Grid::from_box([-half; 3], [half; 3], scene.h)?;
    let k = scene.kappa;
    let phi = grid.sample(|x| profile(r - norm(x), k));
    let params = MorphParams {
        kappa: k,
        gamma: scene.gamma,
        m_a: scene.m_a,
        m_v: scene.m_v,
        tau: scene.tau,
        epsilon,
        xi: scene.xi,
        band_cut: scene.band_cut,
        stabilization: scene.stabilization,
        couple_density: scene.couple_density,
        solver_tol: scene.solver_tol,
        max_iters: scene.max_iters,
        restart: scene.gmres_restart,
        tension: scene.tension,
        phi_solver: scene.phi_solver,
        phi_band_tol: scene.phi_band_tol,
        preconditioner: scene.phi_preconditioner,
        density_preconditioner: scene.density_preconditioner,
        printed_signs: false,
    };
    let ckpt_path = out_dir.join("checkpoint.json");
    let ext = DensityExtension::new(&mesh, 1.0)?.with_fill(rho_mean)?;
    let n = grid.len();
    let mut m = Morph::new(
        grid,
        params.clone(),
        vec![1.0; n],
        phi.clone(),
        vec![rho_mean; n],
    )
    .map_err(|err| Stage2Error::Evolution {
        err,
        checkpoint: "(none)".into(),
    })?;
    let e0 = m.e_kappa(&phi).map_err(|err| Stage2Error::Evolution {
        err,
        checkpoint: "(none)".into(),
    })?;
    let band0 = m.band(&e0);
    let rho0 = ext.extend(&m.grid, Some((&band0, 0.0)))?;
    let mut series = TimeSeries::default();
    let mut surfaces: Vec<SurfaceRef> = Vec::new();
    let mut next_output = 0usize;
    let mut wall_before = 0.0;
    let mut iter_sums = (0usize, 0usize);
    let (particles_initial, defects_initial);
    let mut outputs: Vec<f64> = scene.output_times.clone();
    outputs.sort_by(f64::total_cmp);
    let evo = |err: MorphError| Stage2Error::Evolution {
        err,
        checkpoint: ckpt_path.display().to_string(),
    };
    // One run at a time in `out_dir`; what a killed run left there (staging, temporaries) goes.
    let _lock = DirLock::acquire(out_dir)?;
    crate::io::remove_leftovers(out_dir);
    // An earlier run's results are kept whole until this run's replace them.
    let earlier = out_dir.join("summary.json").exists();
    let mut surface_vtu: Vec<String> = Vec::new();
    let mut last_stats = StepStats::default();
    let mut last_total: Option<f64> = None;
    if opts.resume && ckpt_path.exists() {
        let c: Checkpoint = read_checked_json(&ckpt_path, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION)
            .map_err(Stage2Error::CheckpointRead)?;
        if c.scene != scene_json || c.from_sha256 != from_sha {
            return Err(Stage2Error::Checkpoint {
                path: ckpt_path.display().to_string(),
                msg: "belongs to another scene or artifact (field `scene`); remove it or run without --resume".into(),
            });
        }
        let lengths = [
            ("state.phi", c.state.phi.len(), n),
            ("state.rho", c.state.rho.len(), n),
            ("state.mu", c.state.mu.len(), n),
            ("kappa_n", c.kappa_n.len(), n),
            ("surface_vtu", c.surface_vtu.len(), c.surfaces.len()),
        ];
        if let Some((field, got, want)) = lengths.iter().find(|(_, got, want)| got != want) {
            return Err(Stage2Error::Checkpoint {
                path: ckpt_path.display().to_string(),
                msg: format!("array `{field}` has {got} entries, {want} expected (the grid has {n} cells); remove it or run without --resume"),
            });
        }
        let rows = c.series.time.len();
        if c.next_output > outputs.len()
            || c.surfaces.len() > outputs.len() + 1
            || c.series.wall_s.len() != rows
            || c.series.phi_iterations.len() != rows
            || c.series.profile_margin.len() != rows
        {
            return Err(Stage2Error::Checkpoint {
                path: ckpt_path.display().to_string(),
                msg: "fields `next_output`, `surfaces` or `series` do not fit the scene's output times; remove it or run without --resume".into(),
            });
        }
        surface_vtu = c.surface_vtu;
        last_stats = c.last_stats.into();
        last_total = c.last_total;
        m.state = c.state;
        m.kappa_n = c.kappa_n;
        m.a0 = c.a0;
        m.v0 = c.v0;
        series = c.series;
        surfaces = c.surfaces;
        next_output = c.next_output;
        particles_initial = c.particles_initial;
        defects_initial = c.defects_initial;
        wall_before = c.wall_s;
        iter_sums = c.iter_sums;
    } else {
        m.state.rho = rho0;
        if scene.couple_density {
            m.refresh_mu().map_err(evo)?;
        }
        if scene.relax_time > 0.0 {
            m.relax_density(
                scene.relax_tau,
                (scene.relax_time / scene.relax_tau).ceil() as usize,
            )
            .map_err(evo)?;
        }
        let parts = particles_3d(&m).map_err(evo)?;
        if parts.len() < 4 || parts.iter().any(|p| p.coordination == 0) {
            return Err(Stage2Error::Particles { found: parts.len() });
        }
        particles_initial = parts.len();
        defects_initial = parts.iter().filter(|p| p.coordination != 6).count();
        m.kappa_n = build_kappa(scene, &m, &parts, a)?;
    }
    #[allow(clippy::too_many_arguments)]
    let save = |m: &Morph,
                series: &TimeSeries,
                surfaces: &[SurfaceRef],
                surface_vtu: &[String],
                next_output: usize,
                iter_sums: (usize, usize),
                last_stats: StepStats,
                last_total: Option<f64>,
                wall: f64| {
        let c = Checkpoint {
            scene: scene_json.clone(),
            from_sha256: from_sha.clone(),
            state: m.state.clone(),
            kappa_n: m.kappa_n.clone(),
            a0: m.a0,
            v0: m.v0,
            series: series.clone(),
            surfaces: surfaces.to_vec(),
            surface_vtu: surface_vtu.to_vec(),
            next_output,
            particles_initial,
            defects_initial,
            wall_s: wall,
            iter_sums,
            last_stats: last_stats.into(),
            last_total,
        };
        write_checked_json(&ckpt_path, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION, &c)?;
        if !earlier {
            let text = serde_json::to_string_pretty(series).expect("serialises") + "\n";
            crate::io::write_atomic(&out_dir.join("timeseries.json"), text.as_bytes())?;
        }
        Ok(())
    };
    // The checkpoint as an error names it: its path, or why it could not be written.
    let ckpt_name = |saved: Result<(), IoError>| match saved {
        Ok(()) => ckpt_path.display().to_string(),
        Err(e) => format!("(none: {e})"),
    };
    let steps_total = (scene.t_end / scene.tau).round() as usize;
    let mut last_ckpt = Instant::now();
    let mut steps_here = 0usize;
    let mut steady_stop = false;
    // The state (and κ_N) after the last step that passed, restored into the checkpoint on failure.
    let mut good = (
        m.state.clone(),
        series.clone(),
        surfaces.clone(),
        next_output,
        iter_sums,
        m.kappa_n.clone(),
        (surface_vtu.clone(), last_stats, last_total),
    );
    // Restore `good` into `m` and write it as the checkpoint; returns the checkpoint's name.
    let save_good = |m: &mut Morph, good: &GoodState, wall: f64| {
        m.state = good.0.clone();
        m.kappa_n = good.5.clone();
        ckpt_name(save(
            m, &good.1, &good.2, &good.6 .0, good.3, good.4, good.6 .1, good.6 .2, wall,
        ))
    };
    loop {
        let t = m.state.time;
        let is_output = next_output < outputs.len() && t >= outputs[next_output] - 0.5 * scene.tau;
        if m.state.step % scene.record_every == 0 || is_output || m.state.step == steps_total {
            let already = series.time.last().is_some_and(|&lt| (lt - t).abs() < 1e-12);
            if !already {
                let en = m.energies().map_err(evo)?;
                let surf = surface_of(&m)?;
                let parts = if scene.couple_density {
                    particles_3d(&m).map_err(evo)?.len()
                } else {
                    0
                };
                series.time.push(t);
                series.f_pfc.push(en.pfc);
                series.f_helfrich.push(en.helfrich);
                series.penalty_area.push(en.penalty_area);
                series.penalty_volume.push(en.penalty_volume);
                series.a_kappa.push(en.a_kappa);
                series.v_kappa.push(en.v_kappa);
                series.rho_mass.push(en.rho_mass);
                series.area.push(surf.area());
                series.volume.push(surf.volume());
                series.asphericity.push(asphericity(&surf));
                series.particles.push(parts);
                series.phi_iterations.push(last_stats.phi_iterations);
                series.rho_iterations.push(last_stats.rho_iterations);
                series
                    .profile_margin
                    .push(Some(last_stats.profile_margin).filter(|v| v.is_finite() && *v > 0.0));
                series
                    .wall_s
                    .push(wall_before + start.elapsed().as_secs_f64());
                let total = en.helfrich + en.penalty_area + en.penalty_volume;
                if !total.is_finite() {
                    let checkpoint =
                        save_good(&mut m, &good, wall_before + start.elapsed().as_secs_f64());
                    return Err(Stage2Error::Evolution {
                        err: MorphError::BlowUp {
                            step: m.state.step,
                            time: t,
                            what: "non-finite energy".into(),
                        },
                        checkpoint,
                    });
                }
                // With ρ frozen the scheme is a discrete gradient flow of F_H + P_A + P_V.
                if !scene.couple_density {
                    if let Some(prev) = last_total {
                        let rel = (total - prev) / prev.abs().max(1e-300);
                        if rel > 1e-9 {
                            let checkpoint = save_good(
                                &mut m,
                                &good,
                                wall_before + start.elapsed().as_secs_f64(),
                            );
                            return Err(Stage2Error::EnergyRise {
                                before: prev,
                                after: total,
                                rel,
                                time: t,
                                checkpoint,
                            });
                        }
                    }
                    last_total = Some(total);
                }
                // A steady stop writes its surface as the last one, output time or not.
                let steady_here = scene.steady.as_ref().is_some_and(|st| {
                    steady_rates(&series, st, scene.couple_density)
                        .is_some_and(|(ra, re)| ra < st.asphericity_rate && re < st.energy_rate)
                });
                if steady_here && !is_output {
                    let file = format!("surface_{next_output:04}.vtu");
                    let data = TriMeshData {
                        points: surf.vertices.clone(),
                        triangles: surf.triangles.clone(),
                        point_data: surf.point_data.clone(),
                    };
                    surface_vtu.push(vtu_string(&data));
                    surfaces.push(SurfaceRef { file, time: t });
                }
                if is_output {
                    let file = format!("surface_{next_output:04}.vtu");
                    let data = TriMeshData {
                        points: surf.vertices.clone(),
                        triangles: surf.triangles.clone(),
                        point_data: surf.point_data.clone(),
                    };
                    surface_vtu.push(vtu_string(&data));
                    surfaces.push(SurfaceRef { file, time: t });
                    next_output += 1;
                    while next_output < outputs.len() && outputs[next_output] <= t + 0.5 * scene.tau
                    {
                        next_output += 1;
                    }
                }
            }
        }
        // From the series alone (so a run resumed from the final state stops here too).
        let recorded = series.time.last().is_some_and(|&lt| (lt - t).abs() < 1e-12);
        if let (Some(st), true) = (&scene.steady, recorded) {
            if steady_rates(&series, st, scene.couple_density)
                .is_some_and(|(ra, re)| ra < st.asphericity_rate && re < st.energy_rate)
            {
                steady_stop = true;
                break;
            }
        }
        if m.state.step >= steps_total {
            break;
        }
        good = (
            m.state.clone(),
            series.clone(),
            surfaces.clone(),
            next_output,
            iter_sums,
            m.kappa_n.clone(),
            (surface_vtu.clone(), last_stats, last_total),
        );
        match m.step() {
            Ok(st) => {
                last_stats = st;
                iter_sums.0 += st.phi_iterations;
                iter_sums.1 += st.rho_iterations;
            }
            Err(err) => {
                let checkpoint =
                    save_good(&mut m, &good, wall_before + start.elapsed().as_secs_f64());
                return Err(Stage2Error::Evolution { err, checkpoint });
            }
        }
        steps_here += 1;
        if rebuild_every > 0 && m.state.step % rebuild_every == 0 {
            let parts = particles_3d(&m).map_err(evo)?;
            // Keep the previous κ_N when the particles cannot be triangulated (coordination 0).
            if parts.len() >= 4 && parts.iter().all(|p| p.coordination > 0) {
                m.kappa_n = build_kappa(scene, &m, &parts, a)?;
                // κ_N changed without a gradient step: the energy reference starts anew.
                last_total = None;
            }
        }
        if opts.progress {
            eprint!(
                "\r{}: step {}/{} t = {:.4}  iterations phi {} rho {}   ",
                scene.name,
                m.state.step,
                steps_total,
                m.state.time,
                last_stats.phi_iterations,
                last_stats.rho_iterations
            );
        }
        let stop = opts.stop_after.is_some_and(|s| steps_here >= s);
        if stop || last_ckpt.elapsed().as_secs_f64() >= opts.checkpoint_seconds {
            save(
                &m,
                &series,
                &surfaces,
                &surface_vtu,
                next_output,
                iter_sums,
                last_stats,
                last_total,
                wall_before + start.elapsed().as_secs_f64(),
            )?;
            last_ckpt = Instant::now();
        }
        if stop {
            return Ok(Outcome::Stopped { step: m.state.step });
        }
    }
    if opts.progress {
        eprintln!();
    }
    let parts = particles_3d(&m).map_err(evo)?;
    let cen = centroid(parts.iter().map(|p| p.position));
    let defect_directions: Vec<[f64; 3]> = parts
        .iter()
        .filter(|p| p.coordination != 6)
        .map(|p| normalize(sub(p.position, cen)))
        .collect();
    let steps = m.state.step.max(1) as f64;
    let wall = wall_before + start.elapsed().as_secs_f64();
    let summary = MorphSummary {
        schema: "capsid-morph".into(),
        schema_version: 1,
        scene_name: scene.name.clone(),
        scene: scene_json.clone(),
        from: from.display().to_string(),
        from_sha256: from_sha.clone(),
        radius: r,
        grid_spacing: scene.h,
        grid_cells: m.grid.n,
        box_half_width: half,
        area_penalty: scene.m_a > 0.0,
        particles_stage1: art.summary.n_particles,
        particles_initial,
        particles_final: parts.len(),
        defects_initial,
        defects_final: defect_directions.len(),
        defect_directions,
        asphericity: *series.asphericity.last().unwrap_or(&0.0),
        surfaces: surfaces.clone(),
        steps: m.state.step,
        simulated_time: m.state.time,
        wall_time_s: wall,
        mean_phi_iterations: iter_sums.0 as f64 / steps,
        mean_rho_iterations: iter_sums.1 as f64 / steps,
        seconds_per_step: wall / steps,
        peak_memory_mb: peak_memory_mb(),
        final_energies: m.energies().map_err(evo)?,
        final_particles: parts,
        stop: Some({
            let rates = scene
                .steady
                .as_ref()
                .and_then(|st| steady_rates(&series, st, scene.couple_density));
            StopInfo {
                reason: if steady_stop { "steady" } else { "t_end" }.into(),
                time: m.state.time,
                asphericity_rate: rates.map(|r| r.0),
                energy_rate: rates.map(|r| r.1),
            }
        }),
    };
    // The result set: staged, then swapped in as a whole.
    let written = (|| {
        let mut staging = Staging::new(out_dir)?;
        for (r, vtu) in surfaces.iter().zip(&surface_vtu) {
            staging.write(&r.file, vtu.as_bytes())?;
        }
        staging.write("surfaces.pvd", pvd_string(&surfaces).as_bytes())?;
        let series_json = serde_json::to_string_pretty(&series).expect("serialises") + "\n";
        staging.write("timeseries.json", series_json.as_bytes())?;
        let summary_json = serde_json::to_string_pretty(&summary).expect("serialises") + "\n";
        staging.write("summary.json", summary_json.as_bytes())?;
        staging.commit("summary.json", is_result_file)
    })();
    if let Err(err) = written {
        // The final state, so that `--resume` writes the outputs without repeating the run.
        let saved = save(
            &m,
            &series,
            &surfaces,
            &surface_vtu,
            next_output,
            iter_sums,
            last_stats,
            last_total,
            wall,
        );
        return Err(Stage2Error::Write {
            err,
            out: out_dir.display().to_string(),
            checkpoint: match saved {
                Ok(()) => format!(
                    "the final state is in {}: --resume writes the results",
                    ckpt_path.display()
                ),
                Err(e) => format!("no checkpoint either ({e})"),
            },
        });
    }
    if ckpt_path.exists() {
        let _ = std::fs::remove_file(&ckpt_path);
    }
    Ok(Outcome::Finished(Box::new(summary)))
}

/// The state kept for a failure's checkpoint: state, series, surfaces, next output, iteration
/// sums, κ_N, and (surface texts, last step's statistics, last energy total).
type GoodState = (
    MorphState,
    TimeSeries,
    Vec<SurfaceRef>,
    usize,
    (usize, usize),
    Vec<f64>,
    (Vec<String>, StepStats, Option<f64>),
);

fn pvd_string(surfaces: &[SurfaceRef]) -> String {
    let mut s = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\">\n<Collection>\n",
    );
    for r in surfaces {
        s.push_str(&format!(
            "<DataSet timestep=\"{:?}\" part=\"0\" file=\"{}\"/>\n",
            r.time, r.file
        ));
    }
    s.push_str("</Collection>\n</VTKFile>\n");
    s
}
