//! Stage one driver: scene → equilibrated PFC density on the sphere → particles and defects →
//! defects artifact (`defects.json` + `mesh.vtu`), with checkpoints and resume.
//!
//! Steady state: every `check_interval` steps the energy F and the set of vertex maxima are
//! computed; the run is steady when t ≥ t_min, |F − F_prev| / (|F| Δt) < tolerance, and the
//! maxima are the same vertices as at the previous check. A run that reaches t_max first is
//! written with `converged: false`. A non-finite density or an energy rise beyond round-off
//! (relative 1e-9 between checks) stops the run with an error, and the state of the last check
//! that passed is written to `checkpoint.json`, for inspection — unless the directory holds the
//! artifact of an earlier run, which is kept as it was, with no checkpoint of the failed run beside
//! it. `--resume` continues an interrupted run from `<out>/checkpoint.json` (written every
//! `checkpoint_seconds` of wall time); the checkpoint must belong to the same scene (a changed τ is
//! refused) and carries its schema version and a SHA-256 of its content (an edited or damaged one
//! is refused).
//!
//! The run stops at the first step within half a step of `t_max` (a check is made there), not at
//! the next regular check; a scene with τ > `t_max` is refused.
//!
//! Output: one run at a time per directory (`<out>/.capsid.lock`, see [`crate::io::DirLock`]);
//! `mesh.vtu` and `defects.json` are written into `<out>/.run-<pid>` and swapped in together
//! ([`crate::io::Staging`]), so a failed run leaves the earlier artifact set as it was.

use crate::artifact::*;
use crate::io::{read_checked_json, write_checked_json, DirLock, IoError, Staging, TriMeshData};
use crate::particles::{
    coordination_delaunay, coordination_euclid, energy_density, g_value, locate, ParticleError,
};
use crate::pfc::{lattice_spacing, PfcError, Simulation};
use crate::scene::{DefectRule, PfcScene};
use serde::{Deserialize, Serialize};
use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

/// Relative energy rise between two checks that counts as instability (well above round-off of
/// a sum of ~1e4 terms, well below any physical change).
pub const ENERGY_RISE_TOL: f64 = 1e-9;

#[derive(Debug, thiserror::Error)]
pub enum Stage1Error {
    #[error(transparent)]
    Pfc(#[from] PfcError),
    #[error("particles: {0}")]
    Particles(#[from] ParticleError),
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("{path}: checkpoint does not belong to this scene (field `scene`); remove it or run without --resume")]
    CheckpointMismatch { path: String },
    #[error("{path}: checkpoint field `{field}`: {msg}; remove it or run without --resume")]
    CheckpointLength {
        path: String,
        field: String,
        msg: String,
    },
    #[error("unreadable checkpoint: {0}; remove it or run without --resume")]
    CheckpointRead(IoError),
    #[error("energy rose from {before} to {after} between t = {t0} and t = {t1} (relative {rel:.3e} > {ENERGY_RISE_TOL:e}); the time step is too large for this scheme. {kept}")]
    EnergyRise {
        before: f64,
        after: f64,
        t0: f64,
        t1: f64,
        rel: f64,
        /// Where the last good state went ("Last checkpoint kept in …").
        kept: String,
    },
    #[error("option `checkpoint_seconds`: must be a finite number ≥ 0 (got {0})")]
    CheckpointSeconds(f64),
}

/// Schema of the stage-one checkpoint ([`crate::io::write_checked_json`]).
pub const CHECKPOINT_SCHEMA: &str = "capsid-pfc-checkpoint";
pub const CHECKPOINT_VERSION: u32 = 2;

/// Options of a run that are not part of the physics.
#[derive(Clone, Debug)]
pub struct RunOptions {
    pub resume: bool,
    /// Wall-clock seconds between checkpoints.
    pub checkpoint_seconds: f64,
    /// Progress on stderr (only when it is a terminal and CI is unset).
    pub progress: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            resume: false,
            checkpoint_seconds: 60.0,
            progress: std::io::stderr().is_terminal() && std::env::var_os("CI").is_none(),
        }
    }
}

#[derive(Serialize, Deserialize)]
struct Checkpoint {
    scene: serde_json::Value,
    steps: usize,
    time: f64,
    rho: Vec<f64>,
    energy_history: Vec<(f64, f64)>,
    prev_maxima: Vec<usize>,
    mass_initial: f64,
    wall_time_s: f64,
}

/// Run a stage-one scene and write its artifact into `out_dir`.
pub fn run(
    scene: &PfcScene,
    out_dir: &Path,
    opts: &RunOptions,
) -> Result<DefectsArtifact, Stage1Error> {
    if !(opts.checkpoint_seconds.is_finite() && opts.checkpoint_seconds >= 0.0) {
        return Err(Stage1Error::CheckpointSeconds(opts.checkpoint_seconds));
    }
    let start = Instant::now();
    let scene_json = serde_json::to_value(scene).expect("scene serialises");
    let mut sim = Simulation::from_scene(scene)?;
    let _lock = DirLock::acquire(out_dir)?;
    crate::io::remove_leftovers(out_dir);
    let ckpt_path = out_dir.join("checkpoint.json");
    // An earlier artifact here is kept when this run fails, with no checkpoint beside it.
    let earlier = out_dir.join("defects.json").exists();
    let mut history: Vec<(f64, f64)> = Vec::new();
    let mut prev_maxima: Vec<usize> = Vec::new();
    let mut mass_initial = sim.mass();
    let mut wall_before = 0.0;
    if opts.resume && ckpt_path.exists() {
        let c: Checkpoint = read_checked_json(&ckpt_path, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION)
            .map_err(Stage1Error::CheckpointRead)?;
        if c.scene != scene_json {
            return Err(Stage1Error::CheckpointMismatch {
                path: ckpt_path.display().to_string(),
            });
        }
        let nv = sim.rho.len();
        let length = |field: &str, msg: String| Stage1Error::CheckpointLength {
            path: ckpt_path.display().to_string(),
            field: field.into(),
            msg,
        };
        if c.rho.len() != nv {
            return Err(length(
                "rho",
                format!("{} values, the mesh has {nv} vertices", c.rho.len()),
            ));
        }
        if let Some(v) = c.prev_maxima.iter().find(|&&v| v >= nv) {
            return Err(length(
                "prev_maxima",
                format!("vertex {v} out of range (the mesh has {nv} vertices)"),
            ));
        }
        if c.energy_history.is_empty() {
            return Err(length("energy_history", "empty".into()));
        }
        sim.rho = c.rho;
        sim.time = c.time;
        sim.steps = c.steps;
        history = c.energy_history;
        prev_maxima = c.prev_maxima;
        mass_initial = c.mass_initial;
        wall_before = c.wall_time_s;
    }
    if history.is_empty() {
        history.push((sim.time, sim.energy()));
    }
    let mut last_ckpt = Instant::now();
    // State at the last check that passed, written as the checkpoint when a step fails.
    let snapshot = |sim: &Simulation, history_len: usize, prev_maxima: &[usize]| {
        (
            sim.rho.clone(),
            sim.time,
            sim.steps,
            history_len,
            prev_maxima.to_vec(),
        )
    };
    let mut good = snapshot(&sim, history.len(), &prev_maxima);
    let save =
        |good: &(Vec<f64>, f64, usize, usize, Vec<usize>), history: &[(f64, f64)], wall: f64| {
            let c = Checkpoint {
                scene: scene_json.clone(),
                steps: good.2,
                time: good.1,
                rho: good.0.clone(),
                energy_history: history[..good.3].to_vec(),
                prev_maxima: good.4.clone(),
                mass_initial,
                wall_time_s: wall,
            };
            write_checked_json(&ckpt_path, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION, &c)
        };
    // After a failure: the last good state goes to the checkpoint, unless an earlier artifact is
    // kept here (then no checkpoint of this run stays beside it). Returns the sentence saying so.
    let keep = |good: &(Vec<f64>, f64, usize, usize, Vec<usize>),
                history: &[(f64, f64)],
                wall: f64| {
        if earlier {
            let _ = std::fs::remove_file(&ckpt_path);
            return format!(
                "The earlier artifact in {} is kept; no checkpoint of this run is written beside it",
                out_dir.display()
            );
        }
        match save(good, history, wall) {
            Ok(()) => format!("Last checkpoint kept in {}", out_dir.display()),
            Err(e) => format!("No checkpoint: {e}"),
        }
    };
    // The run ends at the first step within half a step of t_max (the step nearest it).
    let at_t_max = |t: f64| t >= scene.t_max - 0.5 * scene.tau;
    let (converged, stop_reason) = loop {
        let mut failure: Option<Stage1Error> = None;
        for _ in 0..scene.check_interval {
            if let Err(e) = sim.step() {
                failure = Some(e.into());
                break;
            }
            if at_t_max(sim.time) {
                break;
            }
        }
        if let Some(err) = failure {
            // The error keeps its own type (the chart classifies it); the checkpoint is as above.
            keep(&good, &history, wall_before + start.elapsed().as_secs_f64());
            return Err(err);
        }
        let e = sim.energy();
        let (t_prev, e_prev) = *history.last().expect("history has the initial energy");
        let maxima = sim.maxima(scene.threshold);
        history.push((sim.time, e));
        if !e.is_finite() {
            keep(&good, &history, wall_before + start.elapsed().as_secs_f64());
            return Err(PfcError::BlowUp {
                step: sim.steps,
                time: sim.time,
                what: "non-finite energy".into(),
            }
            .into());
        }
        let rise = (e - e_prev) / e_prev.abs().max(1e-300);
        if rise > ENERGY_RISE_TOL {
            let kept = keep(&good, &history, wall_before + start.elapsed().as_secs_f64());
            return Err(Stage1Error::EnergyRise {
                before: e_prev,
                after: e,
                t0: t_prev,
                t1: sim.time,
                rel: rise,
                kept,
            });
        }
        let rate = (e - e_prev).abs() / (e.abs().max(1e-300) * (sim.time - t_prev));
        if opts.progress {
            eprint!(
                "\r{}: t = {:.1}  F = {:.6}  |dF/dt|/|F| = {:.2e}  N = {}   ",
                scene.name,
                sim.time,
                e,
                rate,
                maxima.len()
            );
        }
        let same = maxima == prev_maxima;
        prev_maxima = maxima;
        if sim.time >= scene.t_min && rate < scene.tolerance && same {
            break (
                true,
                format!(
                    "steady: |dF/dt|/|F| = {rate:.3e} < {:e}, particle set unchanged",
                    scene.tolerance
                ),
            );
        }
        if at_t_max(sim.time) {
            break (
                false,
                format!(
                    "t_max = {} reached (t = {}) with |dF/dt|/|F| = {rate:.3e}",
                    scene.t_max, sim.time
                ),
            );
        }
        good = snapshot(&sim, history.len(), &prev_maxima);
        if last_ckpt.elapsed().as_secs_f64() >= opts.checkpoint_seconds {
            if let Err(e) = save(&good, &history, wall_before + start.elapsed().as_secs_f64()) {
                if earlier {
                    let _ = std::fs::remove_file(&ckpt_path);
                }
                return Err(e.into());
            }
            last_ckpt = Instant::now();
        }
    };
    if opts.progress {
        eprintln!();
    }
    let wall = wall_before + start.elapsed().as_secs_f64();
    let built = build_artifact(
        scene,
        scene_json.clone(),
        &sim,
        history.clone(),
        converged,
        stop_reason,
        mass_initial,
        wall,
        out_dir,
    );
    // A failed analysis (e.g. no particles left) keeps the final state for inspection; a failed
    // write keeps the earlier artifact set whole.
    let art = match built {
        Ok(a) => a,
        Err(e) => {
            good = snapshot(&sim, history.len(), &prev_maxima);
            keep(&good, &history, wall);
            return Err(e);
        }
    };
    if ckpt_path.exists() {
        let _ = std::fs::remove_file(&ckpt_path);
    }
    Ok(art)
}

/// Particles, defects and the artifact of an equilibrated simulation; writes mesh then JSON.
#[allow(clippy::too_many_arguments)]
fn build_artifact(
    scene: &PfcScene,
    scene_json: serde_json::Value,
    sim: &Simulation,
    history: Vec<(f64, f64)>,
    converged: bool,
    stop_reason: String,
    mass_initial: f64,
    wall: f64,
    out_dir: &Path,
) -> Result<DefectsArtifact, Stage1Error> {
    let a = lattice_spacing();
    let nu = sim.laplace_rho();
    let maxima = sim.maxima(scene.threshold);
    let located = locate(&sim.mesh, &sim.rho, &nu, &maxima);
    let pts: Vec<[f64; 3]> = located.iter().map(|l| l.position).collect();
    let coord = coordination_delaunay(&pts)?;
    let coord_e = coordination_euclid(&pts, 1.5 * a);
    let particles: Vec<Particle> = located
        .iter()
        .enumerate()
        .map(|(i, l)| Particle {
            position: l.position,
            coordination: coord[i],
            coordination_euclid: coord_e[i],
            defect: match scene.defect_rule {
                DefectRule::Delaunay => coord[i] != 6,
                DefectRule::Euclidean => coord_e[i] != 6,
            },
            rho: l.rho,
            energy_density: energy_density(l, sim.epsilon),
            g: g_value(l, sim.epsilon),
            vertex: l.vertex,
        })
        .collect();
    let mesh_data = TriMeshData {
        points: sim.mesh.vertices.clone(),
        triangles: sim.mesh.triangles.clone(),
        point_data: vec![("rho".into(), sim.rho.clone()), ("laplace_rho".into(), nu)],
    };
    let vtu = crate::io::vtu_string(&mesh_data);
    let stats = sim.mesh.edge_stats();
    let (radius, radius_rule) = scene.resolved_radius();
    let art = DefectsArtifact {
        schema: DEFECTS_SCHEMA.into(),
        schema_version: DEFECTS_SCHEMA_VERSION,
        scene: scene_json,
        resolved: Resolved {
            radius,
            radius_rule,
            lattice_spacing: a,
            threshold: scene.threshold,
            defect_rule: scene.defect_rule,
            seed: scene.seed,
            scheme: scene.scheme,
            tau: scene.tau,
        },
        mesh: MeshRef {
            file: "mesh.vtu".into(),
            sha256: crate::io::sha256_hex(vtu.as_bytes()),
            vertices: sim.mesh.n_vertices(),
            triangles: sim.mesh.triangles.len(),
            frequency: sim.mesh.frequency,
            edge_length_mean: stats.mean,
            edge_length_max: stats.max,
        },
        run: RunStats {
            steps: sim.steps,
            simulated_time: sim.time,
            wall_time_s: wall,
            final_energy: sim.energy(),
            converged,
            stop_reason,
            mass_initial,
            mass_final: sim.mass(),
            energy_history: history,
        },
        summary: summarize(&particles),
        particles,
    };
    // Both files staged, then swapped in together: the artifact set is replaced whole or not at all.
    let json = serde_json::to_string_pretty(&art).expect("artifact serialises") + "\n";
    let mut staging = Staging::new(out_dir)?;
    staging.write("mesh.vtu", vtu.as_bytes())?;
    staging.write("defects.json", json.as_bytes())?;
    staging.commit("defects.json", |_| false)?;
    Ok(art)
}

/// A readable summary of an artifact (`capsid inspect`).
pub fn describe(art: &DefectsArtifact) -> String {
    let s = &art.summary;
    let fmt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.6}"));
    let counts: Vec<String> = s
        .coordination_counts
        .iter()
        .map(|(k, v)| format!("{k}-fold: {v}"))
        .collect();
    let counts_e: Vec<String> = s
        .coordination_counts_euclid
        .iter()
        .map(|(k, v)| format!("{k}: {v}"))
        .collect();
    format!(
        "scene {name}: R = {r:.4} ({rule}), mesh {nv} vertices (h_mean = {h:.3})\n\
         run: {steps} steps to t = {t}, converged = {conv} ({why}), F = {f:.6}, wall {w:.2} s\n\
         particles N = {n}; Delaunay coordination: {counts}; topological charge {q}\n\
         Euclidean 1.5a counts: {counts_e}\n\
         defects ({rule_d:?} rule): {nd}\n\
         pentamers: {np}, mean e = {ep}, mean g = {gp}\n\
         hexamers:  {nh}, mean e = {eh}, mean g = {gh}",
        name = art
            .scene
            .get("name")
            .and_then(|v| v.as_str())
            .unwrap_or("?"),
        r = art.resolved.radius,
        rule = art.resolved.radius_rule,
        nv = art.mesh.vertices,
        h = art.mesh.edge_length_mean,
        steps = art.run.steps,
        t = art.run.simulated_time,
        conv = art.run.converged,
        why = art.run.stop_reason,
        f = art.run.final_energy,
        w = art.run.wall_time_s,
        n = s.n_particles,
        counts = counts.join(", "),
        q = s.topological_charge,
        counts_e = counts_e.join(", "),
        rule_d = art.resolved.defect_rule,
        nd = s.n_defects,
        np = s.pentamers.count,
        ep = fmt(s.pentamers.mean_energy_density),
        gp = fmt(s.pentamers.mean_g),
        nh = s.hexamers.count,
        eh = fmt(s.hexamers.mean_energy_density),
        gh = fmt(s.hexamers.mean_g),
    )
}
