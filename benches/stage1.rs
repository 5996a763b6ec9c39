//! `make bench`: stage-one timings. Prints time per step of both schemes at R = 11.5 with ~2.5k
//! vertices and for the N = 362 sphere, the time to steady state, and the ratio to the reference
//! SciPy figure of the notes (0.14 s per step at 2562 vertices, sparse direct solve refactorised
//! every step). Ratios are taken within this run; absolute times on shared machines are noisy.

use capsid::pfc::Simulation;
use capsid::scene::{PfcScene, Scheme};
use capsid::stage1::{self, RunOptions};
use std::time::Instant;

const SCIPY_SECONDS_PER_STEP: f64 = 0.14;

fn scene(json: serde_json::Value) -> PfcScene {
    serde_json::from_value(json).unwrap()
}

fn per_step(sc: &PfcScene, steps: usize) -> (usize, f64, f64) {
    let t0 = Instant::now();
    let mut sim = Simulation::from_scene(sc).unwrap();
    let setup = t0.elapsed().as_secs_f64();
    sim.step().unwrap(); // warm-up
    let t1 = Instant::now();
    for _ in 0..steps {
        sim.step().unwrap();
    }
    (
        sim.mesh.n_vertices(),
        setup,
        t1.elapsed().as_secs_f64() / steps as f64,
    )
}

fn main() {
    let quiet = RunOptions {
        progress: false,
        ..RunOptions::default()
    };
    println!("| scene | scheme | vertices | setup [s] | per step [ms] | speed-up vs SciPy 0.14 s/step (2562 vertices) |");
    println!("|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    for (name, base, steps) in [
        (
            "R = 11.5, random",
            serde_json::json!({"name": "b", "radius": 11.5, "h": 0.9, "init": {"kind": "random"}, "seed": 1}),
            200,
        ),
        (
            "N = 362, icosahedral",
            serde_json::json!({"name": "b", "particles": 362, "h": 0.9, "init": {"kind": "icosahedral", "frequency": 6}}),
            50,
        ),
    ] {
        for scheme in [Scheme::Stabilized, Scheme::Linearized] {
            let mut sc = scene(base.clone());
            sc.scheme = scheme;
            let n = if scheme == Scheme::Linearized {
                steps / 10
            } else {
                steps
            };
            let (nv, setup, dt) = per_step(&sc, n);
            // The SciPy reference was measured at 2562 vertices only.
            let ratio = if nv == 2562 {
                format!("{:.0}x", SCIPY_SECONDS_PER_STEP / dt)
            } else {
                "-".into()
            };
            println!(
                "| {name} | {scheme:?} | {nv} | {setup:.3} | {:.3} | {ratio} |",
                dt * 1e3
            );
            rows.push((name, scheme, dt));
        }
    }
    println!();
    println!("| scene | scheme | steps | simulated time | wall to steady [s] | N | converged |");
    println!("|---|---|---|---|---|---|---|");
    for (name, json) in [
        (
            "R = 11.5, random",
            serde_json::json!({"name": "b", "radius": 11.5, "h": 0.9, "init": {"kind": "random"}, "seed": 1, "t_max": 20000}),
        ),
        (
            "N = 362, icosahedral",
            serde_json::json!({"name": "b", "particles": 362, "h": 0.9, "init": {"kind": "icosahedral", "frequency": 6}, "t_min": 100}),
        ),
    ] {
        let sc = scene(json);
        let dir = std::env::temp_dir().join(format!("capsid-bench-{}", std::process::id()));
        let t0 = Instant::now();
        let art = stage1::run(&sc, &dir, &quiet).unwrap();
        println!(
            "| {name} | {:?} | {} | {} | {:.2} | {} | {} |",
            sc.scheme,
            art.run.steps,
            art.run.simulated_time,
            t0.elapsed().as_secs_f64(),
            art.summary.n_particles,
            art.run.converged
        );
        let _ = std::fs::remove_dir_all(dir);
    }
}
