//! `capsid fig7` on partial data: Fig 7.3 with its scar list when its run is there, the other
//! figures and a "skipped Fig 7.3" line when it is not. The run is a tiny stand-in (12 particles,
//! 4 steps), not the real scene.

use capsid::scene::{Init, PfcScene};
use capsid::stage1::{self, RunOptions};
use capsid::stage2::{self, MorphScene, Outcome, Stage2Options};
use std::path::{Path, PathBuf};
use std::process::Command;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("capsid-fig7-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Stage one (12 particles, all five-fold) and four stage-two steps written to `out`.
fn tiny_run(work: &Path, out: &Path) {
    let sc: PfcScene = serde_json::from_value(serde_json::json!({
        "name": "t12", "radius": 6.3, "h": 0.7, "init": Init::Random { amplitude: 0.1 },
        "seed": 1, "t_min": 500, "t_max": 40000
    }))
    .unwrap();
    let s1 = work.join("s1");
    let quiet1 = RunOptions {
        progress: false,
        ..RunOptions::default()
    };
    stage1::run(&sc, &s1, &quiet1).unwrap();
    let ms: MorphScene = serde_json::from_value(serde_json::json!({
        "name": "tiny", "stiffness": {"kind": "ddl", "m_n": 120.0}, "m_a": 15.0,
        "tau": 0.001, "t_end": 0.004, "h": 0.6, "box_scale": 1.45,
        "output_times": [0.0, 0.004], "record_every": 1
    }))
    .unwrap();
    let quiet2 = Stage2Options {
        progress: false,
        ..Stage2Options::default()
    };
    match stage2::run(&ms, &s1.join("defects.json"), out, &quiet2).unwrap() {
        Outcome::Finished(_) => {}
        Outcome::Stopped { step } => panic!("stopped at step {step}"),
    }
}

fn fig7(data: &Path) -> (bool, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_capsid"))
        .args(["fig7", "--data"])
        .arg(data)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).to_string(),
    )
}

#[test]
fn fig7_draws_fig7_3_when_its_run_exists_and_skips_it_otherwise() {
    let work = tmpdir("work");
    let with = tmpdir("with73");
    tiny_run(&work, &with.join("fig7_3"));

    let (ok, err) = fig7(&with);
    assert!(ok, "{err}");
    assert!(err.contains("skipped Fig 7.1"), "{err}");
    assert!(!err.contains("skipped Fig 7.3"), "{err}");
    for f in [
        "fig7_3.png",
        "fig7_3.svg",
        "fig7_3.csv",
        "fig7_3_particles.csv",
    ] {
        assert!(with.join(f).exists(), "{f} not written");
    }
    // The scar list agrees with the run's particles: every defect in one scar, charge 12.
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(with.join("fig7_3_scars.json")).unwrap())
            .unwrap();
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(with.join("fig7_3/summary.json")).unwrap())
            .unwrap();
    let coord: Vec<i64> = summary["final_particles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["coordination"].as_i64().unwrap())
        .collect();
    let scars = rep["scars"].as_array().unwrap();
    let in_scars: usize = scars
        .iter()
        .map(|s| s["particles"].as_array().unwrap().len())
        .sum();
    assert_eq!(in_scars, coord.iter().filter(|&&c| c != 6).count());
    let charge: i64 = scars.iter().map(|s| s["charge"].as_i64().unwrap()).sum();
    assert_eq!(charge, 12);
    assert_eq!(rep["total_charge"], 12);
    // Six panels of 600 × 560 under a title; the five-fold markers (#d62728) are drawn.
    let img =
        resvg::tiny_skia::Pixmap::decode_png(&std::fs::read(with.join("fig7_3.png")).unwrap())
            .unwrap();
    assert_eq!((img.width(), img.height()), (1800, 1154));
    let red = img
        .pixels()
        .iter()
        .filter(|p| (p.red(), p.green(), p.blue()) == (0xd6, 0x27, 0x28))
        .count();
    assert!(red > 100, "{red} marker pixels");

    // Without the Fig 7.3 run: the other figures are drawn and the skip is said.
    let without = tmpdir("without73");
    std::fs::rename(with.join("fig7_3"), without.join("fig7_4")).unwrap();
    let (ok, err) = fig7(&without);
    assert!(ok, "{err}");
    assert!(err.contains("skipped Fig 7.3"), "{err}");
    assert!(without.join("fig7_4.png").exists());
    assert!(!without.join("fig7_3.png").exists());
    assert!(!without.join("fig7_3_scars.json").exists());
    for d in [work, with, without] {
        let _ = std::fs::remove_dir_all(d);
    }
}

fn copy_run(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }
}

fn edit_summary(run: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = run.join("summary.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn fig7_degrades_on_broken_runs_and_lists_what_it_skipped() {
    let work = tmpdir("work-broken");
    let base = tmpdir("base");
    tiny_run(&work, &base.join("run"));
    let run = base.join("run");

    // A run without surfaces is skipped with its summary named, not a panic.
    let d = tmpdir("nosurf");
    copy_run(&run, &d.join("fig7_4"));
    copy_run(&run, &d.join("fig7_3"));
    edit_summary(&d.join("fig7_4"), |v| v["surfaces"] = serde_json::json!([]));
    let (ok, err) = fig7(&d);
    assert!(ok, "{err}");
    assert!(
        err.contains("skipped Figs 7.4 and 7.5") && err.contains("recorded no surfaces"),
        "{err}"
    );
    assert!(d.join("fig7_3.png").exists());

    // A missing Fig 7.3 surface: the other figures are drawn, Fig 7.3 skipped naming the file.
    let d = tmpdir("novtu");
    copy_run(&run, &d.join("fig7_4"));
    copy_run(&run, &d.join("fig7_3"));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
    let surfaces = summary["surfaces"].as_array().unwrap();
    let vtu = surfaces.last().unwrap()["file"].as_str().unwrap();
    std::fs::remove_file(d.join("fig7_3").join(vtu)).unwrap();
    let (ok, err) = fig7(&d);
    assert!(ok, "{err}");
    assert!(d.join("fig7_4.png").exists());
    assert!(!d.join("fig7_3.png").exists());
    let skip = err
        .lines()
        .find(|l| l.contains("skipped Fig 7.3"))
        .unwrap_or_else(|| panic!("{err}"));
    assert!(skip.contains(vtu), "{err}");
    assert!(err.contains("skipped Fig 7.1"), "{err}");

    // A run whose triangulation failed (all coordinations 0): `capsid scars` says so naming the
    // summary; Fig 7.3 is drawn without links and without the scar list.
    let d = tmpdir("nocoord");
    copy_run(&run, &d.join("fig7_3"));
    std::fs::write(d.join("fig7_3_scars.json"), "stale").unwrap();
    edit_summary(&d.join("fig7_3"), |v| {
        for p in v["final_particles"].as_array_mut().unwrap() {
            p["coordination"] = 0.into();
        }
    });
    let o = Command::new(env!("CARGO_BIN_EXE_capsid"))
        .arg("scars")
        .arg(d.join("fig7_3/summary.json"))
        .output()
        .unwrap();
    let serr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        serr.contains("recorded no coordination") && serr.contains("fig7_3/summary.json"),
        "{serr}"
    );
    let (ok, err) = fig7(&d);
    assert!(ok, "{err}");
    assert!(err.contains("final scars not joined"), "{err}");
    assert!(d.join("fig7_3.png").exists());
    assert!(!d.join("fig7_3_scars.json").exists());
    assert!(!d.join("fig7_3_particles.csv").exists());

    // Stage one gone (b807a9f): the initial panels are drawn unmarked, with a warning.
    let d = tmpdir("nos1");
    copy_run(&run, &d.join("fig7_3"));
    let from = PathBuf::from(summary["from"].as_str().unwrap());
    std::fs::remove_dir_all(from.parent().unwrap()).unwrap();
    let (ok, err) = fig7(&d);
    assert!(ok, "{err}");
    assert!(
        err.contains("initial panels without stage-one defects"),
        "{err}"
    );
    assert!(d.join("fig7_3.png").exists());
    assert!(d.join("fig7_3_scars.json").exists());
    for p in [work, base] {
        let _ = std::fs::remove_dir_all(p);
    }
    for n in ["nosurf", "novtu", "nocoord", "nos1"] {
        let _ = std::fs::remove_dir_all(
            std::env::temp_dir().join(format!("capsid-fig7-{}-{n}", std::process::id())),
        );
    }
}
