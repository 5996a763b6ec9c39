//! The stage-two checkpoint, `<out>/checkpoint.bin` ([`crate::io::write_checked_binary`]): the
//! fields φ, ρ, μ and κ_N as raw f64 (and `adaptive.phi_prev`, φ before the last accepted step,
//! where an adaptive step has a history; `state.phi_increment.cells`/`.values`, the last band
//! step's increment, where the state has one), everything else (scene, artifact checksum, step, the
//! run's record so far, the adaptive step's controller) as JSON in its header. Schema version and SHA-256 are checked on reading, and
//! the arrays against the grid.

use super::adaptive::{History, StepControl};
use super::outputs::{SurfaceRef, TimeSeries};
use super::Stage2Error;
use crate::diffuse::evolution::{Morph, MorphState, PhiIncrement, StepStats};
use crate::io::{read_checked_binary, write_checked_binary, IoError};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// File name of the checkpoint in the output directory.
pub const CHECKPOINT_FILE: &str = "checkpoint.bin";
/// The JSON checkpoint of capsid before the binary form: refused with a message, not ignored.
pub const OLD_CHECKPOINT_FILE: &str = "checkpoint.json";
/// Schema of the stage-two checkpoint.
pub const CHECKPOINT_SCHEMA: &str = "capsid-morph-checkpoint";
/// 5: the band step's increment (`state.phi_increment`, the next solve's start); 4: κ_N with the
/// neighbour-ratio floor and the band core {min(|φ|, |1 − φ|) > tol}; older binary forms are
/// refused, 2 was checked JSON.
pub const CHECKPOINT_VERSION: u32 = 5;

/// [`StepStats`] in a checkpoint (the profile margin is ∞ without negative tension, which JSON
/// cannot hold: `None` there).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq)]
pub(super) struct LastStats {
    pub phi_iterations: usize,
    pub rho_iterations: usize,
    pub band_cells: usize,
    #[serde(default)]
    pub phi_inner_iterations: usize,
    #[serde(default)]
    pub phi_cells: usize,
    pub profile_margin: Option<f64>,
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

/// A run's record besides the fields: what a resumed run needs to repeat the straight one.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub(super) struct Record {
    pub series: TimeSeries,
    pub surfaces: Vec<SurfaceRef>,
    /// The VTU text of each surface in `surfaces`, written to `<out>` when the run ends
    /// (shared, so that the copy of the record kept each step does not copy the text).
    pub surface_vtu: Vec<std::sync::Arc<String>>,
    pub next_output: usize,
    /// Sums of the φ and ρ iterations over the steps taken.
    pub iter_sums: (usize, usize),
    /// Sums of the φ and ρ unknowns (φ band core or grid, density band) over the steps taken.
    #[serde(default)]
    pub cell_sums: (usize, usize),
    /// Solver statistics of the last step (they go into the next time-series entry).
    pub last_stats: LastStats,
    /// F_H + P_A + P_V at the last recording (the decay check with ρ frozen).
    pub last_total: Option<f64>,
    pub particles_initial: usize,
    pub defects_initial: usize,
    /// The adaptive step's controller (scenes with `adaptive`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub control: Option<StepControl>,
    /// Its fields before the last accepted step: arrays of the checkpoint, not header JSON.
    #[serde(skip)]
    pub history: Option<History>,
}

/// The array of [`History`] (present where the adaptive step has a history).
const HISTORY_ARRAY: &str = "adaptive.phi_prev";

/// The scalar part of [`MorphState`]; its fields travel as arrays.
#[derive(Serialize, Deserialize)]
struct StateMeta {
    time: f64,
    step: usize,
    density_spectral_tau: Option<f64>,
    /// τ of `state.phi_increment` (absent: no increment; its cells and values are arrays).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    phi_increment_tau: Option<f64>,
}

/// The arrays of [`crate::diffuse::evolution::PhiIncrement`]: its cells (as f64, exact below
/// 2⁵³) and values.
const INCREMENT_CELLS: &str = "state.phi_increment.cells";
const INCREMENT_VALUES: &str = "state.phi_increment.values";

fn numerics_v1() -> u32 {
    1
}

/// The JSON header of a checkpoint; written with `R = &Record` (no copy of the record), read
/// with `R = Record`.
#[derive(Serialize, Deserialize)]
struct Meta<R> {
    /// [`super::outputs::NUMERICS_VERSION`] of the build that wrote it (absent: 1).
    #[serde(default = "numerics_v1")]
    numerics_version: u32,
    scene: serde_json::Value,
    from_sha256: String,
    state: StateMeta,
    a0: f64,
    v0: f64,
    wall_s: f64,
    #[serde(flatten)]
    record: R,
}

/// What a checkpoint restores.
pub(super) struct Resumed {
    pub state: MorphState,
    pub kappa_n: Vec<f64>,
    pub a0: f64,
    pub v0: f64,
    pub wall_s: f64,
    pub record: Record,
}

/// Writes and reads the checkpoint of one run (scene and artifact fixed).
pub(super) struct Checkpointer {
    pub path: PathBuf,
    scene: serde_json::Value,
    from_sha256: String,
    /// Where the time series is also written at each checkpoint, for inspecting a stopped run;
    /// `None` when the directory holds an earlier run's results, which are never touched.
    timeseries: Option<PathBuf>,
}

impl Checkpointer {
    pub fn new(
        out_dir: &Path,
        scene: serde_json::Value,
        from_sha256: String,
        earlier_results: bool,
    ) -> Checkpointer {
        Checkpointer {
            path: out_dir.join(CHECKPOINT_FILE),
            scene,
            from_sha256,
            timeseries: (!earlier_results).then(|| out_dir.join("timeseries.json")),
        }
    }

    pub fn save(&self, m: &Morph, record: &Record, wall_s: f64) -> Result<(), IoError> {
        let meta = Meta {
            numerics_version: super::outputs::NUMERICS_VERSION,
            scene: self.scene.clone(),
            from_sha256: self.from_sha256.clone(),
            state: StateMeta {
                time: m.state.time,
                step: m.state.step,
                density_spectral_tau: m.state.density_spectral_tau,
                phi_increment_tau: m.state.phi_increment.as_ref().map(|i| i.tau),
            },
            a0: m.a0,
            v0: m.v0,
            wall_s,
            record,
        };
        let mut arrays: Vec<(&str, &[f64])> = vec![
            ("state.phi", m.state.phi.as_slice()),
            ("state.rho", &m.state.rho),
            ("state.mu", &m.state.mu),
            ("kappa_n", &m.kappa_n),
        ];
        if let Some(h) = &record.history {
            arrays.push((HISTORY_ARRAY, &h.phi));
        }
        let increment_cells: Vec<f64>;
        if let Some(inc) = &m.state.phi_increment {
            increment_cells = inc.cells.iter().map(|&c| c as f64).collect();
            arrays.push((INCREMENT_CELLS, &increment_cells));
            arrays.push((INCREMENT_VALUES, &inc.values));
        }
        write_checked_binary(
            &self.path,
            CHECKPOINT_SCHEMA,
            CHECKPOINT_VERSION,
            &meta,
            &arrays,
        )?;
        if let Some(p) = &self.timeseries {
            let text = serde_json::to_string_pretty(&record.series).expect("serialises") + "\n";
            crate::io::write_atomic(p, text.as_bytes())?;
        }
        Ok(())
    }

    /// The checkpoint as an error names it: its path, or why it could not be written.
    pub fn name(&self, saved: Result<(), IoError>) -> String {
        match saved {
            Ok(()) => self.path.display().to_string(),
            Err(e) => format!("(none: {e})"),
        }
    }

    /// Read the checkpoint of this scene and artifact for a grid of `cells` cells and a scene
    /// with `n_outputs` output times; refused, saying which field, when it does not fit.
    pub fn load(&self, cells: usize, n_outputs: usize) -> Result<Resumed, Stage2Error> {
        let refuse = |msg: String| Stage2Error::Checkpoint {
            path: self.path.display().to_string(),
            msg,
        };
        let (meta, arrays): (Meta<Record>, _) =
            read_checked_binary(&self.path, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION)
                .map_err(Stage2Error::CheckpointRead)?;
        if meta.numerics_version != super::outputs::NUMERICS_VERSION {
            return Err(refuse(format!(
                "made by numerics version {} (field `numerics_version`), this build is {}: its run would not end where a straight run of this build does; remove it or run without --resume",
                meta.numerics_version,
                super::outputs::NUMERICS_VERSION
            )));
        }
        if meta.scene != self.scene || meta.from_sha256 != self.from_sha256 {
            return Err(refuse(
                "belongs to another scene or artifact (field `scene`); remove it or run without --resume".into(),
            ));
        }
        let mut arrays = arrays;
        // The array `want`, taken out of `arrays`, of one value per cell; `why` says why it must
        // be there.
        let mut take = |want: &str, why: &str| -> Result<Vec<f64>, Stage2Error> {
            let a = take_named(&mut arrays, want, why).map_err(refuse)?;
            if a.len() != cells {
                return Err(refuse(format!(
                    "array `{want}` has {} entries, {cells} expected (the grid has {cells} cells); remove it or run without --resume",
                    a.len()
                )));
            }
            Ok(a)
        };
        let phi = take("state.phi", "")?;
        let rho = take("state.rho", "")?;
        let mu = take("state.mu", "")?;
        let kappa_n = take("kappa_n", "")?;
        let mut record = meta.record;
        if record.control.as_ref().is_some_and(|c| c.tau_last > 0.0) {
            let why = " (field `control` says the adaptive step has a history)";
            record.history = Some(History {
                phi: take(HISTORY_ARRAY, why)?.into(),
            });
        }
        let phi_increment = match meta.state.phi_increment_tau {
            None => None,
            Some(tau) => Some(take_increment(&mut arrays, tau, cells).map_err(refuse)?),
        };
        let rec = &record;
        let rows = rec.series.time.len();
        if rec.surface_vtu.len() != rec.surfaces.len() {
            return Err(refuse(format!(
                "array `surface_vtu` has {} entries, {} expected (one per surface); remove it or run without --resume",
                rec.surface_vtu.len(),
                rec.surfaces.len()
            )));
        }
        if rec.next_output > n_outputs
            || rec.surfaces.len() > n_outputs + 1
            || rec.series.wall_s.len() != rows
            || rec.series.phi_iterations.len() != rows
            || rec.series.profile_margin.len() != rows
            || (rec.control.is_some() && rec.series.tau.len() != rows)
        {
            return Err(refuse(
                "fields `next_output`, `surfaces` or `series` do not fit the scene's output times; remove it or run without --resume".into(),
            ));
        }
        Ok(Resumed {
            state: MorphState {
                phi,
                rho,
                mu,
                time: meta.state.time,
                step: meta.state.step,
                density_spectral_tau: meta.state.density_spectral_tau,
                phi_increment,
            },
            kappa_n,
            a0: meta.a0,
            v0: meta.v0,
            wall_s: meta.wall_s,
            record,
        })
    }
}

/// The array `want`, taken out of `arrays`; where it is missing, the refusal says so and `why`
/// it must be there.
fn take_named(
    arrays: &mut Vec<(String, Vec<f64>)>,
    want: &str,
    why: &str,
) -> Result<Vec<f64>, String> {
    match arrays.iter().position(|(name, _)| name == want) {
        Some(i) => Ok(arrays.swap_remove(i).1),
        None => Err(format!(
            "array `{want}` is missing{why}; remove it or run without --resume"
        )),
    }
}

/// The band step's increment from the checkpoint's arrays: cells increasing and inside the grid
/// of `n` cells, one finite value per cell.
fn take_increment(
    arrays: &mut Vec<(String, Vec<f64>)>,
    tau: f64,
    n: usize,
) -> Result<PhiIncrement, String> {
    let why = " (field `state.phi_increment_tau` says there is an increment)";
    let cells = take_named(arrays, INCREMENT_CELLS, why)?;
    let values = take_named(arrays, INCREMENT_VALUES, why)?;
    if values.len() != cells.len() {
        return Err(format!(
            "array `{INCREMENT_VALUES}` has {} entries, {} expected (one per cell of `{INCREMENT_CELLS}`); remove it or run without --resume",
            values.len(),
            cells.len()
        ));
    }
    let ok = |c: f64| c >= 0.0 && c < n as f64 && c.fract() == 0.0;
    let valid = tau > 0.0
        && tau.is_finite()
        && cells.iter().all(|&c| ok(c))
        && cells.windows(2).all(|w| w[0] < w[1])
        && values.iter().all(|v| v.is_finite());
    if !valid {
        return Err(format!(
            "array `{INCREMENT_CELLS}`, `{INCREMENT_VALUES}` or field `state.phi_increment_tau` is not an increment of this grid ({n} cells, increasing, finite values, τ > 0); remove it or run without --resume"
        ));
    }
    Ok(PhiIncrement {
        tau,
        cells: cells.into_iter().map(|c| c as usize).collect(),
        values,
    })
}

/// A checkpoint's header and fields, for inspection (tests, scripts): the JSON header and the
/// arrays by name.
#[allow(clippy::type_complexity)]
pub fn read_checkpoint(
    path: &Path,
) -> Result<(serde_json::Value, Vec<(String, Vec<f64>)>), IoError> {
    read_checked_binary(path, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION)
}
