//! Stage two driver: defects artifact → diffuse initial state → coupled evolution → isosurfaces,
//! time series, summary, with checkpoints and `--resume`.
//!
//! - Shape: a sphere of the stage-one radius R in the box [−L, L]³, L = `box_half_width`, or
//!   `box_scale`·R (the paper's Fig 7.1 margin is 15/11.5); L − R must exceed the layer width.
//!   φ = ½(1 + tanh(d/(√2κ))), d = R − |x|.
//! - ρ: the stage-one density extended constant along the normal (closest point on the stage-one
//!   mesh, barycentric interpolation), on the band where e_κ > band_cut · max e_κ.
//! - Optional first step of the paper ([`MorphScene::relaxation`]; by default one step for VBS,
//!   none for DDL): the diffuse PFC alone, φ fixed.
//! - Particles in 3-D: cells where ρ̃ = e_κρ > 0 is a maximum over its 26 neighbours, refined by a
//!   parabola per axis; coordination from the convex hull of their directions from the centroid.
//! - κ_N (DDL or VBS) is built from the 3-D particles at the start and rebuilt every
//!   `rebuild_every` steps (default 50 for DDL, 0 = never for VBS), so it follows the particles;
//!   with an adaptive step ([`adaptive`]) every `rebuild_every`·`tau` in time.
//!
//! Output directory: one run at a time (`<out>/.capsid.lock`, [`crate::io::DirLock`]; a second run
//! is refused naming the first one's pid, a crashed run's lock is taken over). The results
//! (`summary.json`, `timeseries.json`, `surfaces.pvd`, `surface_*.vtu`) are kept in memory during
//! the run, written into `<out>/.run-<pid>` at the end and swapped in as a whole
//! ([`crate::io::Staging`]); a failed or killed run leaves an earlier run's results as they were.
//! Its checkpoint is `<out>/checkpoint.bin` ([`checkpoint`]; every `checkpoint_seconds`, on
//! failure, and on a failed final write), which `--resume` continues; it holds the fields as raw
//! f64, the surfaces written so far and the time series, carries a schema version and a SHA-256
//! of its content, and is refused when either does not match. Where `<out>` holds no earlier result set (no `summary.json`), each checkpoint
//! also writes the time series so far to `<out>/timeseries.json`, so that a stopped or failed run
//! can be inspected (`capsid chart --stage2` reads it); an earlier result set is never touched.

//!
//! The pieces: [`scene`] (fields and validation), [`particles`] (maxima in 3-D), [`kappa`] (κ_N
//! from them), [`steady`] (the stopping criterion), [`outputs`] (time series, surfaces, summary),
//! [`checkpoint`]; this file is the driver [`run`]: set-up, start or resume, the time loop (record,
//! step, rebuild κ_N, checkpoint), and the final write. The numerics are in [`crate::diffuse`].

pub mod adaptive;
pub mod checkpoint;
mod kappa;
pub mod outputs;
pub mod particles;
pub mod scene;
pub mod steady;

pub use checkpoint::{read_checkpoint, CHECKPOINT_FILE, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION};
pub use kappa::vbs_kappa;
pub use outputs::{
    asphericity, peak_memory_mb, MorphSummary, SurfaceRef, TimeSeries, NUMERICS_VERSION,
};
pub use particles::{centroid, particles_3d, Particle3};
pub use scene::{MorphScene, StiffnessModel};
pub use steady::{steady_rates, Measure, Steady, StopInfo};

use crate::artifact::DefectsArtifact;
use crate::diffuse::evolution::{layer_width, profile, Morph, MorphError, MorphParams};
use crate::diffuse::grid::Grid;
use crate::diffuse::init::DensityExtension;
use crate::io::{sha256_file, vtu_string, DirLock, IoError, Staging, TriMeshData};
use crate::mesh::{norm, normalize, sub};
use adaptive::{Adaptive, History, StepControl};
use checkpoint::{Checkpointer, Record, OLD_CHECKPOINT_FILE};
use outputs::{is_result_file, pvd_string, surface_of};
use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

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

/// What a run derives from its scene and artifact before the first step.
struct Setup {
    art: DefectsArtifact,
    from_sha256: String,
    scene_json: serde_json::Value,
    /// Box half-width, a whole number of cells.
    half: f64,
    rebuild_every: usize,
    /// The stage-one density, to be extended into the box.
    extension: DensityExtension,
}

/// The largest grid a run may allocate.
const MAX_CELLS: usize = 50_000_000;

impl Setup {
    /// Read and check the artifact, size the box and grid, and build the evolution with φ the
    /// sphere of radius R (ρ is set by the fresh start or the checkpoint).
    fn new(scene: &MorphScene, from: &Path) -> Result<(Setup, Morph), Stage2Error> {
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
        let from_sha256 = sha256_file(from)?;
        let scene_json = serde_json::to_value(scene.with_defaults()).expect("scene serialises");
        let r = art.resolved.radius;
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
        let cells = (ncell as usize).checked_pow(3).unwrap_or(usize::MAX);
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
            phi_q_cycle: scene.phi_q_cycle,
            phi_guess: scene.phi_guess,
            preconditioner: scene.phi_preconditioner,
            density_preconditioner: scene.density_preconditioner,
            printed_signs: false,
        };
        let extension = DensityExtension::new(&mesh, 1.0)?.with_fill(rho_mean)?;
        let n = grid.len();
        let morph =
            Morph::new(grid, params, vec![1.0; n], phi, vec![rho_mean; n]).map_err(|err| {
                Stage2Error::Evolution {
                    err,
                    checkpoint: "(none)".into(),
                }
            })?;
        let setup = Setup {
            art,
            from_sha256,
            scene_json,
            half,
            rebuild_every,
            extension,
        };
        Ok((setup, morph))
    }
}

/// A fresh start: ρ extended from stage one into the layer, the optional diffuse-PFC relaxation,
/// the 3-D particles and κ_N from them; also the cells the κ_N floor raised.
fn fresh_start(
    scene: &MorphScene,
    s: &Setup,
    m: &mut Morph,
    evo: impl Fn(MorphError) -> Stage2Error,
) -> Result<(Record, usize), Stage2Error> {
    let none = |err| Stage2Error::Evolution {
        err,
        checkpoint: "(none)".into(),
    };
    let e0 = m.e_kappa(&m.state.phi).map_err(none)?;
    let band0 = m.band(&e0);
    m.state.rho = s.extension.extend(&m.grid, Some((&band0, 0.0)))?;
    if scene.couple_density {
        m.refresh_mu().map_err(&evo)?;
    }
    if let Some((tau, steps)) = scene.relaxation() {
        m.relax_density(tau, steps).map_err(&evo)?;
    }
    let parts = particles_3d(m).map_err(&evo)?;
    if parts.len() < 4 || parts.iter().any(|p| p.coordination == 0) {
        return Err(Stage2Error::Particles { found: parts.len() });
    }
    let record = Record {
        particles_initial: parts.len(),
        defects_initial: parts.iter().filter(|p| p.coordination != 6).count(),
        control: scene.adaptive.as_ref().map(|_| StepControl::new(scene.tau)),
        ..Record::default()
    };
    let (kn, floored) = kappa::build_kappa(scene, m, &parts, s.art.resolved.lattice_spacing)?;
    m.kappa_n = kn;
    Ok((record, floored))
}

/// The state after the last step that passed: restored into the checkpoint on a failure. The
/// run's state is at most one step past it, and that step is taken back by
/// [`Morph::undo_step`], so the fields are not copied (but for φ where the adaptive step needs
/// it).
struct Good {
    /// `state.step` of the good state.
    step: usize,
    /// Its φ (adaptive runs: the local error estimate reads it).
    phi: Option<Vec<f64>>,
    /// κ_N of the good state once a rebuild has replaced the run's (`None`: the run's is it), so
    /// that κ_N, which changes only at rebuilds, is not copied every step.
    kappa_n: Option<Vec<f64>>,
    record: Record,
}

impl Good {
    fn of(m: &Morph, record: &Record, keep_phi: bool) -> Good {
        Good {
            step: m.state.step,
            phi: keep_phi.then(|| m.state.phi.clone()),
            kappa_n: None,
            record: record.clone(),
        }
    }

    /// `Good::of(m, record, …)` into the vectors already held.
    fn refresh(&mut self, m: &Morph, record: &Record) {
        self.step = m.state.step;
        if let Some(phi) = &mut self.phi {
            phi.clone_from(&m.state.phi);
        }
        self.kappa_n = None;
        self.record.clone_from(record);
    }

    /// The good state's φ (adaptive runs only).
    fn phi(&self) -> &[f64] {
        self.phi.as_deref().expect("adaptive runs keep the good φ")
    }

    /// The good state back into `m`: the step taken since, if any, undone.
    fn restore(&self, m: &mut Morph) {
        if m.state.step != self.step {
            let undone = m.undo_step();
            assert!(undone, "the run is one step past its good state");
        }
        assert_eq!(m.state.step, self.step, "the good state restored");
    }

    /// κ_N of the run replaced by `kn` (a rebuild after the good state).
    fn replace_kappa(&mut self, m: &mut Morph, kn: Vec<f64>) {
        let old = std::mem::replace(&mut m.kappa_n, kn);
        self.kappa_n.get_or_insert(old);
    }

    /// Restore into `m` and write it as the checkpoint; the checkpoint's name for the error.
    fn save(&self, m: &mut Morph, ck: &Checkpointer, wall_s: f64) -> String {
        self.restore(m);
        if let Some(kn) = &self.kappa_n {
            m.kappa_n.clone_from(kn);
        }
        ck.name(ck.save(m, &self.record, wall_s))
    }
}

/// A recorded row that ends the run with an error (the caller writes the good checkpoint).
enum RowFailure {
    NonFiniteEnergy {
        step: usize,
        time: f64,
    },
    EnergyRise {
        before: f64,
        after: f64,
        rel: f64,
        time: f64,
    },
}

impl RowFailure {
    fn into_error(self, checkpoint: String) -> Stage2Error {
        match self {
            RowFailure::NonFiniteEnergy { step, time } => Stage2Error::Evolution {
                err: MorphError::BlowUp {
                    step,
                    time,
                    what: "non-finite energy".into(),
                },
                checkpoint,
            },
            RowFailure::EnergyRise {
                before,
                after,
                rel,
                time,
            } => Stage2Error::EnergyRise {
                before,
                after,
                rel,
                time,
                checkpoint,
            },
        }
    }
}

/// A surface for the result set: its VTU text and reference (written when the run ends).
fn push_surface(record: &mut Record, surf: &crate::diffuse::isosurface::SurfaceMesh, time: f64) {
    let file = format!("surface_{:04}.vtu", record.next_output);
    let data = TriMeshData {
        points: surf.vertices.clone(),
        triangles: surf.triangles.clone(),
        point_data: surf.point_data.clone(),
    };
    record.surface_vtu.push(vtu_string(&data).into());
    record.surfaces.push(SurfaceRef { file, time });
}

/// Whether the steady criterion holds at the last row of the series.
fn is_steady(scene: &MorphScene, series: &TimeSeries) -> bool {
    scene.steady.as_ref().is_some_and(|st| {
        steady_rates(series, st, scene.couple_density)
            .is_some_and(|(ra, re)| ra < st.asphericity_rate && re < st.energy_rate)
    })
}

/// One time-series row at the current state: energies, isosurface, particles, the last step's
/// solver statistics; the surface where the row is an output time, the steady stop or the last
/// step; the energy checks.
#[allow(clippy::too_many_arguments)]
fn record_row(
    scene: &MorphScene,
    m: &Morph,
    rec: &mut Record,
    outputs: &[f64],
    is_output: bool,
    is_last: bool,
    wall_s: f64,
    t_eps: f64,
    evo: impl Fn(MorphError) -> Stage2Error,
) -> Result<Option<RowFailure>, Stage2Error> {
    let t = m.state.time;
    let en = m.energies().map_err(&evo)?;
    let surf = surface_of(m)?;
    let parts = if scene.couple_density {
        particles_3d(m).map_err(&evo)?.len()
    } else {
        0
    };
    let s = &mut rec.series;
    s.time.push(t);
    s.f_pfc.push(en.pfc);
    s.f_helfrich.push(en.helfrich);
    s.penalty_area.push(en.penalty_area);
    s.penalty_volume.push(en.penalty_volume);
    s.a_kappa.push(en.a_kappa);
    s.v_kappa.push(en.v_kappa);
    s.rho_mass.push(en.rho_mass);
    s.area.push(surf.area());
    s.volume.push(surf.volume());
    s.asphericity.push(asphericity(&surf));
    s.particles.push(parts);
    s.phi_iterations.push(rec.last_stats.phi_iterations);
    s.rho_iterations.push(rec.last_stats.rho_iterations);
    s.profile_margin
        .push(rec.last_stats.profile_margin.filter(|v| *v > 0.0));
    s.wall_s.push(wall_s);
    if let Some(c) = &rec.control {
        s.tau.push(c.tau_taken);
    }
    let total = en.helfrich + en.penalty_area + en.penalty_volume;
    if !total.is_finite() {
        return Ok(Some(RowFailure::NonFiniteEnergy {
            step: m.state.step,
            time: t,
        }));
    }
    // With ρ frozen the scheme is a discrete gradient flow of F_H + P_A + P_V.
    if !scene.couple_density {
        if let Some(prev) = rec.last_total {
            let rel = (total - prev) / prev.abs().max(1e-300);
            if rel > 1e-9 {
                return Ok(Some(RowFailure::EnergyRise {
                    before: prev,
                    after: total,
                    rel,
                    time: t,
                }));
            }
        }
        rec.last_total = Some(total);
    }
    // A steady stop and the step at t_end write their surface as the last one, output time or
    // not, so that every finished run has its final shape.
    if is_output || is_last || is_steady(scene, &rec.series) {
        push_surface(rec, &surf, t);
    }
    if is_output {
        rec.next_output += 1;
        while rec.next_output < outputs.len() && outputs[rec.next_output] <= t + t_eps {
            rec.next_output += 1;
        }
    }
    Ok(None)
}

/// One accepted step of the adaptive scheme ([`adaptive`]) from the state `good`, toward
/// `target` (the next output time or t_end): attempts are taken again from `good` with a shorter
/// τ while the estimate exceeds the tolerance or the step fails.
fn adaptive_step(
    m: &mut Morph,
    rec: &mut Record,
    good: &Good,
    a: &Adaptive,
    tau_min: f64,
    target: f64,
    rebuild_period: Option<f64>,
) -> Result<crate::diffuse::evolution::StepStats, MorphError> {
    let ctl = rec
        .control
        .as_mut()
        .expect("adaptive runs have a controller");
    // With ρ frozen the step is a gradient step of F_H + P_A + P_V: one that raises it was too
    // long for the linearised double well, and is taken again like a failed one.
    let shape =
        |e: crate::diffuse::evolution::Energies| e.helfrich + e.penalty_area + e.penalty_volume;
    let before = match m.p.couple_density {
        true => None,
        false => Some(shape(m.energies()?)),
    };
    loop {
        let t = m.state.time;
        // A step without an estimate is at most half the rebuild period, so that the step which
        // lands on the next rebuild has one.
        let proposal = match rebuild_period {
            Some(p) if ctl.tau_last == 0.0 => ctl.tau_next.min(0.5 * p),
            _ => ctl.tau_next,
        };
        let (tau, landed) = adaptive::clip(proposal, t, target);
        m.p.tau = tau;
        let rose = |m: &Morph| -> Result<bool, MorphError> {
            Ok(match before {
                Some(e0) => (shape(m.energies()?) - e0) / e0.abs().max(1e-300) > 1e-9,
                None => false,
            })
        };
        let st = match m.step() {
            Ok(_) if rose(m)? && ctl.retry(tau, tau_min).is_some() => {
                good.restore(m);
                continue;
            }
            Ok(st) => st,
            Err(err) => {
                let retryable = matches!(
                    err,
                    MorphError::PhiBounds { .. }
                        | MorphError::BlowUp { .. }
                        | MorphError::Solver { .. }
                );
                if retryable && ctl.retry(tau, tau_min).is_some() {
                    good.restore(m);
                    continue;
                }
                return Err(err);
            }
        };
        if landed {
            m.state.time = target;
        }
        // The estimate is of φ alone: ρ's does not shrink like τ² (cells entering the density
        // band start to move at once), and would hold the step near the fixed one.
        let err = rec
            .history
            .as_ref()
            .filter(|_| ctl.tau_last > 0.0)
            .map(|h| adaptive::local_error(&h.phi, good.phi(), &m.state.phi, ctl.tau_last, tau));
        if ctl.judge(a, tau_min, tau, landed, err).accept {
            rec.history = Some(History {
                phi: good.phi().to_vec().into(),
            });
            return Ok(st);
        }
        good.restore(m);
    }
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
    let (setup, mut m) = Setup::new(scene, from)?;
    let mut outputs: Vec<f64> = scene.output_times.clone();
    outputs.sort_by(f64::total_cmp);
    // One run at a time in `out_dir`; what a killed run left there (staging, temporaries) goes.
    let _lock = DirLock::acquire(out_dir)?;
    crate::io::remove_leftovers(out_dir);
    // An earlier run's results are kept whole until this run's replace them.
    let earlier = out_dir.join("summary.json").exists();
    let ck = Checkpointer::new(
        out_dir,
        setup.scene_json.clone(),
        setup.from_sha256.clone(),
        earlier,
    );
    // An evolution error outside a step: before the first step there is nothing to keep; later
    // the last good state is written as the checkpoint the message names (`saved`).
    let none = |err: MorphError| Stage2Error::Evolution {
        err,
        checkpoint: "(none)".into(),
    };
    let unsaved = |err: MorphError| Stage2Error::Evolution {
        err,
        checkpoint: String::new(),
    };
    let saved = |e: Stage2Error, m: &mut Morph, good: &Good, wall_s: f64| match e {
        Stage2Error::Evolution { err, checkpoint } if checkpoint.is_empty() => {
            Stage2Error::Evolution {
                err,
                checkpoint: good.save(m, &ck, wall_s),
            }
        }
        other => other,
    };
    // Cells the VBS floor raised in the κ_N last built; unknown after a resume until a rebuild.
    let mut floor_cells = None;
    let (mut rec, wall_before) = if opts.resume && ck.path.exists() {
        let r = ck.load(m.grid.len(), outputs.len())?;
        m.state = r.state;
        m.kappa_n = r.kappa_n;
        m.a0 = r.a0;
        m.v0 = r.v0;
        (r.record, r.wall_s)
    } else if opts.resume && out_dir.join(OLD_CHECKPOINT_FILE).exists() {
        return Err(Stage2Error::Checkpoint {
            path: out_dir.join(OLD_CHECKPOINT_FILE).display().to_string(),
            msg: "a checkpoint of an older capsid (JSON, before the binary checkpoint.bin): this build cannot resume it; remove it or run without --resume".into(),
        });
    } else {
        let (rec, floored) = fresh_start(scene, &setup, &mut m, none)?;
        floor_cells = Some(floored);
        (rec, 0.0)
    };
    let wall = |start: &Instant| wall_before + start.elapsed().as_secs_f64();
    // Fixed τ: the run is `steps_total` steps and times within τ/2 count as equal. Adaptive: the
    // steps land on the output times and t_end, equal to round-off.
    let steps_total = (scene.t_end / scene.tau).round() as usize;
    let t_eps = if scene.adaptive.is_some() {
        1e-9 * scene.t_end
    } else {
        0.5 * scene.tau
    };
    let at_end = |m: &Morph| match scene.adaptive {
        Some(_) => m.state.time >= scene.t_end - t_eps,
        None => m.state.step >= steps_total,
    };
    // With an adaptive step κ_N is rebuilt in time, every `rebuild_every` · `tau`, as the fixed
    // step does.
    let rebuild_period = scene
        .adaptive
        .as_ref()
        .filter(|_| setup.rebuild_every > 0)
        .map(|_| setup.rebuild_every as f64 * scene.tau);
    let mut last_ckpt = Instant::now();
    let mut steps_here = 0usize;
    let mut steady_stop = false;
    let mut good = Good::of(&m, &rec, scene.adaptive.is_some());
    loop {
        let t = m.state.time;
        let is_output = rec.next_output < outputs.len() && t >= outputs[rec.next_output] - t_eps;
        let due = m.state.step % scene.record_every == 0 || is_output || at_end(&m);
        let already = rec
            .series
            .time
            .last()
            .is_some_and(|&lt| (lt - t).abs() < 1e-12);
        if due && !already {
            match record_row(
                scene,
                &m,
                &mut rec,
                &outputs,
                is_output,
                at_end(&m),
                wall(&start),
                t_eps,
                unsaved,
            ) {
                Ok(None) => {}
                Ok(Some(f)) => {
                    let checkpoint = good.save(&mut m, &ck, wall(&start));
                    return Err(f.into_error(checkpoint));
                }
                Err(e) => return Err(saved(e, &mut m, &good, wall(&start))),
            }
        }
        // From the series alone (so a run resumed from the final state stops here too).
        let recorded = rec
            .series
            .time
            .last()
            .is_some_and(|&lt| (lt - t).abs() < 1e-12);
        if recorded && is_steady(scene, &rec.series) {
            steady_stop = true;
            break;
        }
        if at_end(&m) {
            break;
        }
        good.refresh(&m, &rec);
        let stepped = match &scene.adaptive {
            None => m.step(),
            Some(a) => {
                let t = m.state.time;
                let mut target = outputs
                    .iter()
                    .copied()
                    .find(|&o| o > t + t_eps)
                    .unwrap_or(scene.t_end)
                    .min(scene.t_end);
                if let Some(p) = rebuild_period {
                    target = target.min(((t + t_eps) / p).floor() * p + p);
                }
                adaptive_step(
                    &mut m,
                    &mut rec,
                    &good,
                    a,
                    a.tau_min(scene.tau, scene.t_end),
                    target,
                    rebuild_period,
                )
            }
        };
        match stepped {
            Ok(st) => {
                rec.last_stats = st.into();
                rec.iter_sums.0 += st.phi_iterations;
                rec.iter_sums.1 += st.rho_iterations;
                rec.cell_sums.0 += st.phi_cells;
                rec.cell_sums.1 += st.band_cells;
            }
            Err(err) => {
                let checkpoint = good.save(&mut m, &ck, wall(&start));
                return Err(Stage2Error::Evolution { err, checkpoint });
            }
        }
        steps_here += 1;
        let rebuild = match rebuild_period {
            // The adaptive steps land on the multiples of the period.
            Some(p) => {
                let t = m.state.time;
                ((t / p).round() * p - t).abs() < t_eps
            }
            None => setup.rebuild_every > 0 && m.state.step % setup.rebuild_every == 0,
        };
        if rebuild {
            let parts = match particles_3d(&m) {
                Ok(p) => p,
                Err(err) => return Err(saved(unsaved(err), &mut m, &good, wall(&start))),
            };
            // Keep the previous κ_N when the particles cannot be triangulated (coordination 0).
            if parts.len() >= 4 && parts.iter().all(|p| p.coordination > 0) {
                let (kn, floored) =
                    kappa::build_kappa(scene, &m, &parts, setup.art.resolved.lattice_spacing)?;
                good.replace_kappa(&mut m, kn);
                floor_cells = Some(floored);
                // κ_N changed without a gradient step: the energy reference starts anew, and so
                // does the adaptive step's history (the jump is not a local error of the step).
                rec.last_total = None;
                if let Some(c) = &mut rec.control {
                    c.tau_last = 0.0;
                    rec.history = None;
                }
            }
        }
        if opts.progress {
            let of = match scene.adaptive {
                Some(_) => format!(" τ = {:.3e}", m.p.tau),
                None => format!("/{steps_total}"),
            };
            eprint!(
                "\r{}: step {}{of} t = {:.4}  iterations phi {} rho {}   ",
                scene.name,
                m.state.step,
                m.state.time,
                rec.last_stats.phi_iterations,
                rec.last_stats.rho_iterations
            );
        }
        let stop = opts.stop_after.is_some_and(|s| steps_here >= s);
        if stop || last_ckpt.elapsed().as_secs_f64() >= opts.checkpoint_seconds {
            ck.save(&m, &rec, wall(&start))?;
            last_ckpt = Instant::now();
        }
        if stop {
            return Ok(Outcome::Stopped { step: m.state.step });
        }
    }
    if opts.progress {
        eprintln!();
    }
    let summary = match summarise(
        scene,
        from,
        &setup,
        &m,
        &rec,
        steady_stop,
        floor_cells,
        wall(&start),
        unsaved,
    ) {
        Ok(s) => s,
        Err(e) => {
            let end = Good::of(&m, &rec, false);
            return Err(saved(e, &mut m, &end, wall(&start)));
        }
    };
    finish(out_dir, &ck, &m, &rec, summary, wall(&start))
}

/// The summary of a finished run.
#[allow(clippy::too_many_arguments)]
fn summarise(
    scene: &MorphScene,
    from: &Path,
    setup: &Setup,
    m: &Morph,
    rec: &Record,
    steady_stop: bool,
    kappa_floor_cells: Option<usize>,
    wall: f64,
    evo: impl Fn(MorphError) -> Stage2Error,
) -> Result<MorphSummary, Stage2Error> {
    let parts = particles_3d(m).map_err(&evo)?;
    let cen = centroid(parts.iter().map(|p| p.position));
    let defect_directions: Vec<[f64; 3]> = parts
        .iter()
        .filter(|p| p.coordination != 6)
        .map(|p| normalize(sub(p.position, cen)))
        .collect();
    let steps = m.state.step.max(1) as f64;
    let rates = scene
        .steady
        .as_ref()
        .and_then(|st| steady_rates(&rec.series, st, scene.couple_density));
    Ok(MorphSummary {
        schema: "capsid-morph".into(),
        schema_version: 1,
        numerics_version: outputs::NUMERICS_VERSION,
        scene_name: scene.name.clone(),
        scene: setup.scene_json.clone(),
        from: from.display().to_string(),
        from_sha256: setup.from_sha256.clone(),
        radius: setup.art.resolved.radius,
        grid_spacing: scene.h,
        grid_cells: m.grid.n,
        box_half_width: setup.half,
        area_penalty: scene.m_a > 0.0,
        particles_stage1: setup.art.summary.n_particles,
        particles_initial: rec.particles_initial,
        particles_final: parts.len(),
        defects_initial: rec.defects_initial,
        defects_final: defect_directions.len(),
        defect_directions,
        asphericity: *rec.series.asphericity.last().unwrap_or(&0.0),
        surfaces: rec.surfaces.clone(),
        steps: m.state.step,
        simulated_time: m.state.time,
        wall_time_s: wall,
        mean_phi_iterations: rec.iter_sums.0 as f64 / steps,
        mean_rho_iterations: rec.iter_sums.1 as f64 / steps,
        mean_phi_cells: Some(rec.cell_sums.0 as f64 / steps),
        mean_rho_cells: Some(rec.cell_sums.1 as f64 / steps),
        seconds_per_step: wall / steps,
        phase_seconds: Some(m.phase_seconds),
        peak_memory_mb: peak_memory_mb(),
        final_energies: m.energies().map_err(&evo)?,
        final_particles: parts,
        kappa_floor_cells,
        stop: Some(StopInfo {
            reason: if steady_stop { "steady" } else { "t_end" }.into(),
            time: m.state.time,
            asphericity_rate: rates.map(|r| r.0),
            energy_rate: rates.map(|r| r.1),
        }),
        step_control: rec.control.clone(),
    })
}

/// Write the result set (staged, then swapped in as a whole) and remove the checkpoint; on a
/// failed write the final state goes into the checkpoint, so that `--resume` writes the results.
fn finish(
    out_dir: &Path,
    ck: &Checkpointer,
    m: &Morph,
    rec: &Record,
    summary: MorphSummary,
    wall: f64,
) -> Result<Outcome, Stage2Error> {
    let written = (|| {
        let mut staging = Staging::new(out_dir)?;
        for (r, vtu) in rec.surfaces.iter().zip(&rec.surface_vtu) {
            staging.write(&r.file, vtu.as_bytes())?;
        }
        staging.write("surfaces.pvd", pvd_string(&rec.surfaces).as_bytes())?;
        let series_json = serde_json::to_string_pretty(&rec.series).expect("serialises") + "\n";
        staging.write("timeseries.json", series_json.as_bytes())?;
        let summary_json = serde_json::to_string_pretty(&summary).expect("serialises") + "\n";
        staging.write("summary.json", summary_json.as_bytes())?;
        staging.commit("summary.json", is_result_file)
    })();
    if let Err(err) = written {
        let saved: Result<(), IoError> = ck.save(m, rec, wall);
        return Err(Stage2Error::Write {
            err,
            out: out_dir.display().to_string(),
            checkpoint: match saved {
                Ok(()) => format!(
                    "the final state is in {}: --resume writes the results",
                    ck.path.display()
                ),
                Err(e) => format!("no checkpoint either ({e})"),
            },
        });
    }
    for stale in [ck.path.clone(), out_dir.join(OLD_CHECKPOINT_FILE)] {
        if stale.exists() {
            let _ = std::fs::remove_file(stale);
        }
    }
    Ok(Outcome::Finished(Box::new(summary)))
}
