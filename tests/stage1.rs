//! Stage one: invariants of the PFC runs, particle structures, artifact contract, bad input.

use capsid::artifact::DefectsArtifact;
use capsid::pfc::Simulation;
use capsid::scene::{DefectRule, Init, PfcScene, Scheme};
use capsid::stage1::{self, RunOptions};
use std::path::PathBuf;

fn scene(radius: f64, h: f64, init: Init, seed: u64) -> PfcScene {
    serde_json::from_value(serde_json::json!({
        "name": "test", "radius": radius, "h": h, "init": init, "seed": seed
    }))
    .unwrap()
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("capsid-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn quiet() -> RunOptions {
    RunOptions {
        progress: false,
        ..RunOptions::default()
    }
}

#[test]
fn mass_conserved_and_energy_non_increasing_at_default_step() {
    for scheme in [Scheme::Stabilized, Scheme::Linearized] {
        let mut sc = scene(6.0, 0.8, Init::Random { amplitude: 0.1 }, 11);
        sc.scheme = scheme;
        let mut sim = Simulation::from_scene(&sc).unwrap();
        let m0 = sim.mass();
        let mut e_prev = sim.energy();
        let steps = if scheme == Scheme::Stabilized {
            400
        } else {
            60
        };
        for _ in 0..steps {
            sim.step().unwrap();
            let e = sim.energy();
            assert!(
                e <= e_prev + 1e-12 * e_prev.abs(),
                "{scheme:?}: energy rose {e_prev} -> {e} at t = {}",
                sim.time
            );
            e_prev = e;
        }
        let drift = ((sim.mass() - m0) / m0).abs();
        println!("{scheme:?}: relative mass drift {drift:.2e} after {steps} steps");
        assert!(drift < 1e-12, "{scheme:?}: drift {drift}");
    }
}

#[test]
fn both_schemes_reach_the_same_steady_state() {
    let init = Init::Icosahedral {
        frequency: 1,
        amplitude: 0.8,
        noise: 0.05,
    };
    let mut sc = scene(6.3, 0.8, init, 5);
    let run = |sc: &PfcScene| {
        let mut sim = Simulation::from_scene(sc).unwrap();
        while sim.time < 300.0 {
            sim.step().unwrap();
        }
        sim.energy()
    };
    sc.tau = 1.0;
    let e_stab = run(&sc);
    sc.scheme = Scheme::Linearized;
    let e_lin = run(&sc);
    assert!(
        (e_stab - e_lin).abs() < 1e-6 * e_lin.abs(),
        "{e_stab} vs {e_lin}"
    );
}

fn structure(radius: f64, seed: u64) -> std::collections::BTreeMap<String, usize> {
    let dir = tmpdir(&format!("r{radius}-{seed}"));
    let mut sc = scene(radius, 0.7, Init::Random { amplitude: 0.1 }, seed);
    sc.t_min = 500.0;
    sc.t_max = 40000.0;
    let art = stage1::run(&sc, &dir, &quiet()).unwrap();
    assert!(art.run.converged, "{}", art.run.stop_reason);
    assert_eq!(art.summary.topological_charge, 12);
    std::fs::remove_dir_all(dir).unwrap();
    art.summary.coordination_counts
}

#[test]
fn twelve_particles_are_all_fivefold() {
    let c = structure(6.3, 1);
    assert_eq!(c.get("5"), Some(&12), "{c:?}");
    assert_eq!(c.len(), 1, "{c:?}");
}

#[test]
fn nine_particles_give_the_thomson_structure() {
    let c = structure(5.6, 1);
    assert_eq!(
        (c.get("4"), c.get("5"), c.len()),
        (Some(&3), Some(&6), 2),
        "{c:?}"
    );
}

#[test]
fn sixteen_particles_give_the_thomson_structure() {
    let c = structure(7.3, 1);
    assert_eq!(
        (c.get("5"), c.get("6"), c.len()),
        (Some(&12), Some(&4), 2),
        "{c:?}"
    );
}

#[test]
fn icosahedral_starts_keep_42_and_92_with_12_pentamers() {
    for (k, n) in [(2usize, 42usize), (3, 92)] {
        let dir = tmpdir(&format!("ico{n}"));
        let sc: PfcScene = serde_json::from_value(serde_json::json!({
            "name": "ico", "particles": n, "h": 0.9, "init": {"kind": "icosahedral", "frequency": k}, "t_min": 100
        }))
        .unwrap();
        let art = stage1::run(&sc, &dir, &quiet()).unwrap();
        assert!(art.run.converged);
        assert_eq!(art.summary.n_particles, n);
        assert_eq!(art.summary.pentamers.count, 12);
        assert_eq!(art.summary.hexamers.count, n - 12);
        assert_eq!(art.summary.n_defects, 12);
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn artifact_round_trips_and_detects_tampering() {
    let dir = tmpdir("artifact");
    let mut sc = scene(6.3, 0.8, Init::Random { amplitude: 0.1 }, 2);
    sc.defect_rule = DefectRule::Euclidean;
    let art = stage1::run(&sc, &dir, &quiet()).unwrap();
    let json = dir.join("defects.json");
    let (back, mesh_path) = DefectsArtifact::load(&json).unwrap();
    assert_eq!(back, art);
    let mesh = back.load_mesh(&json, &mesh_path).unwrap();
    assert_eq!(mesh.points.len(), art.mesh.vertices);
    assert_eq!(back.scene["seed"], 2);
    // A changed mesh byte is caught by the checksum, naming the field.
    let mut bytes = std::fs::read(&mesh_path).unwrap();
    let k = bytes.len() / 2;
    bytes[k] = if bytes[k] == b'1' { b'2' } else { b'1' };
    std::fs::write(&mesh_path, bytes).unwrap();
    let err = DefectsArtifact::load(&json).unwrap_err().to_string();
    assert!(err.contains("mesh.sha256"), "{err}");
    // An unknown schema version is named as such.
    let text = std::fs::read_to_string(&json)
        .unwrap()
        .replace("\"schema_version\": 1", "\"schema_version\": 99");
    std::fs::write(&json, text).unwrap();
    let err = DefectsArtifact::load(&json).unwrap_err().to_string();
    assert!(
        err.contains("schema_version") && err.contains("99"),
        "{err}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn same_scene_gives_the_same_bytes() {
    let sc = scene(5.6, 0.9, Init::Random { amplitude: 0.1 }, 9);
    let (d1, d2) = (tmpdir("rep1"), tmpdir("rep2"));
    stage1::run(&sc, &d1, &quiet()).unwrap();
    stage1::run(&sc, &d2, &quiet()).unwrap();
    assert_eq!(
        std::fs::read(d1.join("mesh.vtu")).unwrap(),
        std::fs::read(d2.join("mesh.vtu")).unwrap()
    );
    let strip = |p: PathBuf| {
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
        v["run"]["wall_time_s"] = 0.into();
        v
    };
    assert_eq!(
        strip(d1.join("defects.json")),
        strip(d2.join("defects.json"))
    );
    std::fs::remove_dir_all(d1).unwrap();
    std::fs::remove_dir_all(d2).unwrap();
}

#[test]
fn unstable_time_step_is_a_clear_error_with_checkpoint() {
    let dir = tmpdir("unstable");
    let mut sc = scene(6.3, 0.8, Init::Random { amplitude: 0.1 }, 1);
    sc.scheme = Scheme::Linearized;
    sc.tau = 200.0;
    sc.check_interval = 1;
    let err = stage1::run(&sc, &dir, &quiet()).unwrap_err().to_string();
    println!("{err}");
    assert!(
        err.contains("energy rose") || err.contains("blow-up"),
        "{err}"
    );
    assert!(dir.join("checkpoint.json").exists());
    assert!(!dir.join("defects.json").exists());
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn failed_particle_analysis_keeps_the_final_state() {
    // A huge τ damps a random start to the uniform state in a few steps; the steady-state rule is
    // met and the analysis finds no particles (measured by `capsid chart`: τ > ~350 at R = 12).
    let dir = tmpdir("noparticles");
    let mut sc = scene(6.3, 0.8, Init::Random { amplitude: 0.1 }, 1);
    sc.tau = 5000.0;
    let err = stage1::run(&sc, &dir, &quiet()).unwrap_err().to_string();
    assert!(err.contains("particles"), "{err}");
    assert!(dir.join("checkpoint.json").exists());
    assert!(!dir.join("defects.json").exists());
    std::fs::remove_dir_all(dir).unwrap();
}

/// The artifact with the wall-clock fields cleared: what must not depend on how the run was cut.
fn without_wall_time(mut a: DefectsArtifact) -> DefectsArtifact {
    a.run.wall_time_s = 0.0;
    a
}

#[test]
fn stopped_and_resumed_run_equals_the_straight_run() {
    // The straight run writes a checkpoint at every check (checkpoint_seconds = 0); a copy of one
    // taken mid-run is the state of a run stopped there. Resumed from it, in a fresh directory, the
    // run must end exactly (bitwise, every particle and the whole energy history) where the
    // straight run ended. Both schemes: each keeps state across steps only in ρ and the driver's
    // history, which the checkpoint must carry completely.
    for (scheme, t_max) in [(Scheme::Stabilized, 5000.0), (Scheme::Linearized, 160.0)] {
        let mut sc = scene(6.0, 0.8, Init::Random { amplitude: 0.1 }, 11);
        sc.scheme = scheme;
        sc.t_max = t_max;
        let tag = format!("{scheme:?}");
        let straight_dir = tmpdir(&format!("straight-{tag}"));
        let copy = tmpdir(&format!("copy-{tag}.json"));
        let opts = RunOptions {
            checkpoint_seconds: 0.0,
            ..quiet()
        };
        let ckpt = straight_dir.join("checkpoint.json");
        let (straight, mid_steps) = std::thread::scope(|s| {
            let run = s.spawn(|| stage1::run(&sc, &straight_dir, &opts).unwrap());
            // Every checkpoint seen (written atomically, so each read is whole), by step.
            let mut seen = std::collections::BTreeMap::new();
            while !run.is_finished() {
                if let Ok(text) = std::fs::read_to_string(&ckpt) {
                    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
                    seen.insert(v["content"]["steps"].as_u64().unwrap() as usize, text);
                }
                std::thread::sleep(std::time::Duration::from_micros(200));
            }
            // Stop in the middle of the checkpoints seen.
            let (&steps, text) = seen
                .iter()
                .nth(seen.len() / 2)
                .unwrap_or_else(|| panic!("{tag}: no checkpoint seen during the run"));
            std::fs::write(&copy, text).unwrap();
            (run.join().unwrap(), steps)
        });
        assert!(
            mid_steps > 0 && mid_steps < straight.run.steps,
            "{tag}: checkpoint at step {mid_steps} of {}",
            straight.run.steps
        );
        assert!(
            !ckpt.exists(),
            "{tag}: a finished run removes its checkpoint"
        );

        let resumed_dir = tmpdir(&format!("resumed-{tag}"));
        std::fs::create_dir_all(&resumed_dir).unwrap();
        std::fs::copy(&copy, resumed_dir.join("checkpoint.json")).unwrap();
        let resume = RunOptions {
            resume: true,
            ..quiet()
        };
        let resumed = stage1::run(&sc, &resumed_dir, &resume).unwrap();
        println!(
            "{tag}: stopped at step {mid_steps}, resumed to step {}",
            resumed.run.steps
        );
        let (a, b) = (without_wall_time(straight), without_wall_time(resumed));
        assert_eq!(a.run, b.run, "{tag}: run statistics differ");
        assert_eq!(a.particles, b.particles, "{tag}: particles differ");
        assert_eq!(a.summary, b.summary, "{tag}");
        assert_eq!(
            std::fs::read(straight_dir.join("mesh.vtu")).unwrap(),
            std::fs::read(resumed_dir.join("mesh.vtu")).unwrap(),
            "{tag}: mesh.vtu (ρ and Δρ) differs"
        );

        // The resumed run really starts from the checkpoint: a perturbed ρ in it changes the end.
        if scheme == Scheme::Stabilized {
            let mut v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&copy).unwrap()).unwrap();
            let r0 = v["content"]["rho"][0].as_f64().unwrap();
            v["content"]["rho"][0] = serde_json::json!(r0 + 1e-3);
            let dir = tmpdir(&format!("perturbed-{tag}"));
            std::fs::create_dir_all(&dir).unwrap();
            // Written as a valid checkpoint (schema, version, checksum of the new content).
            capsid::io::write_checked_json(
                &dir.join("checkpoint.json"),
                stage1::CHECKPOINT_SCHEMA,
                stage1::CHECKPOINT_VERSION,
                &v["content"],
            )
            .unwrap();
            let p = stage1::run(&sc, &dir, &resume).unwrap();
            assert_ne!(
                p.run.final_energy, a.run.final_energy,
                "the checkpoint's ρ is not used"
            );
            let _ = std::fs::remove_dir_all(&dir);
        }
        for d in [&straight_dir, &resumed_dir] {
            let _ = std::fs::remove_dir_all(d);
        }
        let _ = std::fs::remove_file(&copy);
    }
}

/// F(t) of a scene stepped with step τ (τ divides t).
fn energy_at(sc: &PfcScene, tau: f64, t: f64) -> f64 {
    let mut sc = sc.clone();
    sc.tau = tau;
    let mut sim = Simulation::from_scene(&sc).unwrap();
    let n = (t / tau).round() as usize;
    assert!((n as f64 * tau - t).abs() < 1e-12 * t);
    for _ in 0..n {
        sim.step().unwrap();
    }
    sim.energy()
}

#[test]
fn both_schemes_are_first_order_in_tau() {
    // Observed order of the transient F(t = 4) from three step sizes, without a reference:
    // p = log2((F(τ) − F(τ/2)) / (F(τ/2) − F(τ/4))). Both schemes are backward-Euler-like, so p ≈ 1
    // (the chart's fit over finer τ on a larger sphere gives 1.17 and 1.07, docs/results.md).
    let init = Init::Icosahedral {
        frequency: 1,
        amplitude: 0.8,
        noise: 0.05,
    };
    let mut sc = scene(6.3, 0.9, init, 5);
    for scheme in [Scheme::Stabilized, Scheme::Linearized] {
        sc.scheme = scheme;
        let t = 4.0;
        let f: Vec<f64> = [0.125, 0.0625, 0.03125]
            .iter()
            .map(|&tau| energy_at(&sc, tau, t))
            .collect();
        let (d1, d2) = (f[0] - f[1], f[1] - f[2]);
        let p = (d1 / d2).log2();
        println!("{scheme:?}: F(t = {t}) = {f:?}, observed order in τ {p:.3}");
        assert!(
            d1.abs() > 1e-10 * f[2].abs(),
            "{scheme:?}: no τ dependence seen"
        );
        assert!((0.8..1.3).contains(&p), "{scheme:?}: order {p}");
    }
}
