//! `make bench`: stage-one timings. Prints time per step of both schemes at R = 11.5 with ~2.5k
//! vertices and for the N = 362 sphere, and the time to steady state. The steady-state runs are
//! kept under `target/bench-stage1/<run>/` with the stabilised time per step in
//! `target/bench-stage1/capsid.json`, so that `verify/bench_stage1_scipy.py` (run next by
//! `make bench`) times a SciPy step of the same scheme on the same meshes. Ratios are taken within
//! one run; absolute times on shared machines are noisy.

use capsid::pfc::Simulation;
use capsid::scene::{PfcScene, Scheme};
use capsid::stage1::{self, RunOptions};
use std::time::Instant;

/// Where the steady-state runs and the time per step are kept for the SciPy baseline.
const OUT: &str = "target/bench-stage1";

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
    println!("| scene | scheme | vertices | setup [s] | per step [ms] | linearized / stabilized |");
    println!("|---|---|---|---|---|---|");
    let mut rows = Vec::new();
    let mut per_step_json = serde_json::Map::new();
    for (run, name, base, steps) in [
        (
            "r11_random",
            "R = 11.5, random",
            serde_json::json!({"name": "b", "radius": 11.5, "h": 0.9, "init": {"kind": "random"}, "seed": 1}),
            200,
        ),
        (
            "n362",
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
            let ratio = match (scheme, rows.last()) {
                (Scheme::Linearized, Some(&(_, Scheme::Stabilized, stab))) => {
                    format!("{:.0}x", dt / stab)
                }
                _ => "-".into(),
            };
            if scheme == Scheme::Stabilized {
                per_step_json.insert(
                    run.into(),
                    serde_json::json!({"label": name, "vertices": nv, "per_step_s": dt}),
                );
            }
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
    for (run, name, json) in [
        (
            "r11_random",
            "R = 11.5, random",
            serde_json::json!({"name": "b", "radius": 11.5, "h": 0.9, "init": {"kind": "random"}, "seed": 1, "t_max": 20000}),
        ),
        (
            "n362",
            "N = 362, icosahedral",
            serde_json::json!({"name": "b", "particles": 362, "h": 0.9, "init": {"kind": "icosahedral", "frequency": 6}, "t_min": 100}),
        ),
    ] {
        let sc = scene(json);
        let dir = std::path::Path::new(OUT).join(run);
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
    }
    std::fs::write(
        std::path::Path::new(OUT).join("capsid.json"),
        serde_json::to_string_pretty(&per_step_json).unwrap(),
    )
    .unwrap();
}
