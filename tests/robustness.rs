//! The `capsid` binary used as an adversarial user would (issue 12): failed, killed, concurrent and
//! disk-full reruns into one `--out`, edited checkpoints and artifacts, scene bounds. Everything
//! through the CLI, on the small stage-one scenes of `stages/test` (well under a second each) and
//! a four-step stage-two scene on the 12-particle artifact (≈ 0.1 s a step).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("capsid-rb-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn capsid() -> Command {
    Command::new(env!("CARGO_BIN_EXE_capsid"))
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// Stage one of `stages/test/<name>.json` into `dir`; panics on failure.
fn pfc(scene: &Path, out: &Path, extra: &[&str]) -> Output {
    capsid()
        .args(["pfc", "--scene"])
        .arg(scene)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// The 12-particle artifact (`stages/test/t12.json`) in `<dir>/s1`; returns its defects.json.
fn artifact(dir: &Path) -> PathBuf {
    let out = dir.join("s1");
    let o = pfc(&repo("stages/test/t12.json"), &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    out.join("defects.json")
}

/// The four-step stage-two scene of tests/stage2.rs with `extra` keys merged in, written to `path`.
fn morph_scene(path: &Path, extra: serde_json::Value) -> PathBuf {
    let mut v = serde_json::json!({
        "name": "tiny", "stiffness": {"kind": "ddl", "m_n": 120.0}, "m_a": 15.0,
        "tau": 0.001, "t_end": 0.004, "h": 0.6, "box_scale": 1.45,
        "output_times": [0.0, 0.002, 0.004], "record_every": 1, "rebuild_every": 2
    });
    for (k, x) in extra.as_object().unwrap() {
        v[k] = x.clone();
    }
    std::fs::write(path, v.to_string()).unwrap();
    path.to_path_buf()
}

fn morph_cmd(scene: &Path, from: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = capsid();
    c.args(["morph", "--scene"])
        .arg(scene)
        .arg("--from")
        .arg(from)
        .arg("--out")
        .arg(out)
        .args(extra);
    c
}

fn morph(scene: &Path, from: &Path, out: &Path, extra: &[&str]) -> Output {
    morph_cmd(scene, from, out, extra).output().unwrap()
}

/// Every entry of a directory (hidden ones included) with its bytes (directories: empty).
fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            let bytes = if e.path().is_file() {
                std::fs::read(e.path()).unwrap()
            } else {
                Vec::new()
            };
            (e.file_name().to_string_lossy().into_owned(), bytes)
        })
        .collect()
}

fn names(dir: &Path) -> Vec<String> {
    snapshot(dir).into_keys().collect()
}

/// Wait (up to 60 s) until `p` exists.
fn wait_for(p: &Path) {
    let t = Instant::now();
    while !p.exists() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "{} never appeared",
            p.display()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The time series without wall times.
fn series(dir: &Path) -> serde_json::Value {
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("timeseries.json")).unwrap())
            .unwrap();
    v.as_object_mut().unwrap().remove("wall_s");
    v
}

// ---------------------------------------------------------------------------------------------
// Data lost
// ---------------------------------------------------------------------------------------------

/// A good run, then the same directory with τ = 1e-300 (the φ solve of step 1 fails): exit 1,
/// and the earlier results are exactly as they were; the failed run's checkpoint is
/// `<out>/checkpoint.bin`, and nothing hidden is left.
#[test]
fn failed_stage_two_rerun_keeps_the_earlier_results() {
    let dir = tmp("failed-rerun");
    let from = artifact(&dir);
    let out = dir.join("out");
    let good = morph_scene(&dir.join("good.json"), serde_json::json!({}));
    let o = morph(&good, &from, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let before = snapshot(&out);
    assert!(before.contains_key("summary.json") && before.contains_key("surface_0002.vtu"));

    // Fewer outputs, so a rerun that wrote into `out` would leave a stale surface_0002.vtu.
    let bad = morph_scene(
        &dir.join("bad.json"),
        serde_json::json!({"tau": 1e-300, "output_times": [0.0, 0.004]}),
    );
    let o = morph(&bad, &from, &out, &[]);
    let err = stderr(&o);
    println!("{err}");
    assert_eq!(o.status.code(), Some(1), "{err}");
    let ck = out.join(capsid::stage2::CHECKPOINT_FILE);
    assert!(err.contains(&ck.display().to_string()), "{err}");
    let mut after = snapshot(&out);
    assert!(after.remove(capsid::stage2::CHECKPOINT_FILE).is_some());
    assert_eq!(
        after.keys().collect::<Vec<_>>(),
        before.keys().collect::<Vec<_>>()
    );
    assert!(after == before, "the earlier results changed");
    std::fs::remove_dir_all(dir).unwrap();
}

/// A long run holds the directory: a second run on it is refused naming the directory and the
/// first run's pid. The first is then killed (-9) part way: the earlier results are untouched, and
/// its stale lock does not block the next run, which replaces the results and leaves nothing
/// hidden behind.
#[test]
fn concurrent_and_killed_runs_leave_the_directory_consistent() {
    let dir = tmp("concurrent");
    let from = artifact(&dir);
    let out = dir.join("out");
    let good = morph_scene(&dir.join("good.json"), serde_json::json!({}));
    let o = morph(&good, &from, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let before = snapshot(&out);

    // 1000 steps (≈ 100 s), another stiffness: its surfaces would differ from the earlier ones.
    let long = morph_scene(
        &dir.join("long.json"),
        serde_json::json!({"t_end": 1.0, "output_times": [0.0, 1.0], "stiffness": {"kind": "ddl", "m_n": 60.0}}),
    );
    let mut first = morph_cmd(&long, &from, &out, &[]).spawn().unwrap();
    let lock = out.join(".capsid.lock");
    wait_for(&lock);
    let o = morph(&good, &from, &out, &[]);
    let err = stderr(&o);
    println!("second run: {err}");
    assert!(!o.status.success(), "the second run was not refused");
    assert!(
        err.contains(&out.display().to_string()) && err.contains(&format!("pid {}", first.id())),
        "{err}"
    );
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        first.try_wait().unwrap().is_none(),
        "the long run ended early"
    );
    first.kill().unwrap();
    first.wait().unwrap();
    let mut after = snapshot(&out);
    assert!(
        after.remove(".capsid.lock").is_some(),
        "the killed run's lock"
    );
    after.retain(|k, _| !k.starts_with(".run-"));
    assert!(
        after == before,
        "the killed run changed the earlier results"
    );

    // The stale lock is taken over; the run replaces the result set.
    let next = morph_scene(
        &dir.join("next.json"),
        serde_json::json!({"output_times": [0.0, 0.004]}),
    );
    let o = morph(&next, &from, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        names(&out),
        [
            "summary.json",
            "surface_0000.vtu",
            "surface_0001.vtu",
            "surfaces.pvd",
            "timeseries.json"
        ]
    );
    std::fs::remove_dir_all(dir).unwrap();
}

/// A run under a file-size limit (`ulimit -f`, SIGXFSZ ignored: writes past 50 KiB fail with
/// EFBIG, as on a full disk). Stage one: mesh.vtu cannot be written; stage two: the first surface
/// cannot. Both exit non-zero naming that file, keep the earlier artifact / results byte for byte
/// and leave no temporary file.
#[cfg(unix)]
#[test]
fn full_disk_keeps_earlier_outputs_and_names_the_failed_write() {
    let limited = |args: &[&std::ffi::OsStr]| {
        Command::new("sh")
            .arg("-c")
            .arg("trap '' XFSZ; ulimit -f 100; exec \"$@\"")
            .arg("sh")
            .arg(env!("CARGO_BIN_EXE_capsid"))
            .args(args)
            .output()
            .unwrap()
    };
    let dir = tmp("fulldisk");
    let from = artifact(&dir);
    let s1 = from.parent().unwrap().to_path_buf();
    let before = snapshot(&s1);
    let scene = repo("stages/test/t12.json");
    let o = limited(&[
        "pfc".as_ref(),
        "--scene".as_ref(),
        scene.as_os_str(),
        "--out".as_ref(),
        s1.as_os_str(),
    ]);
    let err = stderr(&o);
    println!("stage one: {err}");
    assert!(!o.status.success());
    assert!(
        err.contains(&format!("writing {}", s1.join("mesh.vtu").display())),
        "{err}"
    );
    assert!(!err.contains(".tmp"), "{err}");
    assert!(snapshot(&s1) == before, "the artifact set changed");

    let out = dir.join("out");
    let good = morph_scene(&dir.join("good.json"), serde_json::json!({}));
    let o = morph(&good, &from, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let before = snapshot(&out);
    let o = limited(&[
        "morph".as_ref(),
        "--scene".as_ref(),
        good.as_os_str(),
        "--from".as_ref(),
        from.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
    ]);
    let err = stderr(&o);
    println!("stage two: {err}");
    assert!(!o.status.success());
    let first = err.find("writing ").expect("names a write");
    assert!(
        err[first..].starts_with(&format!(
            "writing {}",
            out.join("surface_0000.vtu").display()
        )),
        "{err}"
    );
    assert!(!err.contains(".tmp"), "{err}");
    assert!(snapshot(&out) == before, "the results changed");
    std::fs::remove_dir_all(dir).unwrap();
}

/// Stage one rerun into a directory with a good artifact, at a τ the scheme cannot take: the error
/// says the earlier artifact is kept, and the directory is exactly that artifact (no checkpoint
/// of the failed run beside it).
#[test]
fn failed_stage_one_rerun_leaves_the_artifact_set_alone() {
    let dir = tmp("s1-rerun");
    let from = artifact(&dir);
    let s1 = from.parent().unwrap().to_path_buf();
    let before = snapshot(&s1);
    let unstable = dir.join("unstable.json");
    std::fs::write(
        &unstable,
        r#"{"name": "u", "radius": 6.3, "h": 0.7, "init": {"kind": "random"}, "seed": 1,
            "scheme": "linearized", "tau": 200, "check_interval": 1}"#,
    )
    .unwrap();
    let o = pfc(&unstable, &s1, &["--checkpoint-seconds", "0"]);
    let err = stderr(&o);
    println!("{err}");
    assert!(!o.status.success());
    assert!(
        err.contains("energy rose") && err.contains("earlier artifact"),
        "{err}"
    );
    assert_eq!(names(&s1), ["defects.json", "mesh.vtu"]);
    assert!(snapshot(&s1) == before);

    // Into a fresh directory the same failure keeps its last good state in checkpoint.json, which
    // carries a checksum: edited, `--resume` refuses it.
    let fresh = dir.join("fresh");
    let o = pfc(&unstable, &fresh, &[]);
    assert!(
        stderr(&o).contains("Last checkpoint kept in"),
        "{}",
        stderr(&o)
    );
    let ck = fresh.join("checkpoint.json");
    let text = std::fs::read_to_string(&ck).unwrap();
    assert!(text.starts_with(r#"{"schema":"capsid-pfc-checkpoint","schema_version":2,"sha256":""#));
    let edited = text.replacen("\"steps\":", "\"steps\":1", 1);
    assert_ne!(edited, text);
    std::fs::write(&ck, edited).unwrap();
    let o = pfc(&unstable, &fresh, &["--resume"]);
    let err = stderr(&o);
    println!("{err}");
    assert!(!o.status.success());
    assert!(
        err.contains("checksum") && err.contains(&ck.display().to_string()),
        "{err}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Resume and checkpoints
// ---------------------------------------------------------------------------------------------

/// `record_every` 1 and a checkpoint after every step: a run killed (-9) part way always leaves
/// a checkpoint taken after a step and before that step's time-series entry. Resumed, it repeats
/// the straight run in every output: the time series (solver counts and profile margin included;
/// wall times aside), the surfaces and the summary's energies and particles.
#[test]
fn resume_after_a_kill_at_a_recording_step_repeats_the_straight_run() {
    let dir = tmp("kill-resume");
    let from = artifact(&dir);
    let sc = morph_scene(
        &dir.join("sc.json"),
        serde_json::json!({"t_end": 0.012, "output_times": [0.0, 0.006, 0.012]}),
    );
    let (a, b) = (dir.join("straight"), dir.join("killed"));
    let o = morph(&sc, &from, &a, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut run = morph_cmd(&sc, &from, &b, &["--checkpoint-seconds", "0"])
        .spawn()
        .unwrap();
    wait_for(&b.join(capsid::stage2::CHECKPOINT_FILE));
    std::thread::sleep(Duration::from_millis(250));
    assert!(
        run.try_wait().unwrap().is_none(),
        "the run ended before the kill"
    );
    run.kill().unwrap();
    run.wait().unwrap();
    assert!(!b.join("summary.json").exists());
    let o = morph(&sc, &from, &b, &["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (ta, tb) = (series(&a), series(&b));
    assert_eq!(ta["time"].as_array().unwrap().len(), 13);
    assert!(ta["phi_iterations"].as_array().unwrap()[1..]
        .iter()
        .all(|v| v.as_u64() > Some(0)));
    assert_eq!(ta, tb);
    let summary = |d: &Path| {
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("summary.json")).unwrap())
                .unwrap();
        for k in [
            "wall_time_s",
            "seconds_per_step",
            "phase_seconds",
            "peak_memory_mb",
        ] {
            v.as_object_mut().unwrap().remove(k);
        }
        v
    };
    assert_eq!(summary(&a), summary(&b));
    for f in ["surface_0000.vtu", "surface_0001.vtu", "surface_0002.vtu"] {
        assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap());
    }
    std::fs::remove_dir_all(dir).unwrap();
}

/// A checkpoint whose content was edited, whose schema version is another, whose arrays have the
/// wrong length (with a checksum made to fit), or that is an older capsid's JSON is refused,
/// saying which.
#[test]
fn edited_or_damaged_checkpoints_are_refused() {
    use capsid::stage2::{read_checkpoint, CHECKPOINT_FILE, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION};
    let dir = tmp("checkpoint");
    let from = artifact(&dir);
    let out = dir.join("out");
    let sc = morph_scene(&dir.join("sc.json"), serde_json::json!({}));
    let o = morph(&sc, &from, &out, &["--stop-after", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ck = out.join(CHECKPOINT_FILE);
    let original = std::fs::read(&ck).unwrap();
    let resume_err = |bytes: &[u8]| {
        std::fs::write(&ck, bytes).unwrap();
        let o = morph(&sc, &from, &out, &["--resume"]);
        let err = stderr(&o);
        println!("{err}");
        assert!(!o.status.success(), "accepted");
        assert!(!out.join("summary.json").exists());
        err
    };
    // The first occurrence of `from` in `bytes` replaced by `to`.
    let replaced = |bytes: &[u8], from: &str, to: &str| -> Vec<u8> {
        let (f, t) = (from.as_bytes(), to.as_bytes());
        let i = bytes
            .windows(f.len())
            .position(|w| w == f)
            .unwrap_or_else(|| panic!("{from} not in the checkpoint"));
        [&bytes[..i], t, &bytes[i + f.len()..]].concat()
    };

    // Edited fields (the steps taken, the next output) and one flipped bit of φ.
    for (from_s, to_s) in [
        ("\"step\":2", "\"step\":9"),
        ("\"next_output\":1", "\"next_output\":99"),
    ] {
        let err = resume_err(&replaced(&original, from_s, to_s));
        assert!(err.contains("sha256") && err.contains("checksum"), "{err}");
    }
    let mut flipped = original.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 1;
    let err = resume_err(&flipped);
    assert!(err.contains("sha256") && err.contains("checksum"), "{err}");
    // Another schema version; an older capsid's JSON checkpoint.
    let v = format!("\"schema_version\":{CHECKPOINT_VERSION}");
    let err = resume_err(&replaced(&original, &v, "\"schema_version\":1"));
    assert!(
        err.contains("schema_version") && err.contains("version"),
        "{err}"
    );
    let err = resume_err(br#"{"schema":"capsid-morph-checkpoint","schema_version":2}"#);
    assert!(err.contains("schema"), "{err}");
    // φ one value short, the checksum made to fit.
    let (meta, mut arrays) = read_checkpoint(&{
        std::fs::write(&ck, &original).unwrap();
        ck.clone()
    })
    .unwrap();
    arrays[0].1.pop();
    let named: Vec<(&str, &[f64])> = arrays
        .iter()
        .map(|(n, a)| (n.as_str(), a.as_slice()))
        .collect();
    let short = dir.join("short.bin");
    capsid::io::write_checked_binary(&short, CHECKPOINT_SCHEMA, CHECKPOINT_VERSION, &meta, &named)
        .unwrap();
    let err = resume_err(&std::fs::read(&short).unwrap());
    assert!(
        err.contains("state.phi") && err.contains("entries") && !err.contains("another scene"),
        "{err}"
    );
    // The original resumes.
    std::fs::write(&ck, &original).unwrap();
    let o = morph(&sc, &from, &out, &["--resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    std::fs::remove_dir_all(dir).unwrap();
}

/// A directory holding an older capsid's `checkpoint.json` (and no `checkpoint.bin`): `--resume`
/// says so instead of starting afresh.
#[test]
fn resume_names_an_older_json_checkpoint() {
    let dir = tmp("old-checkpoint");
    let from = artifact(&dir);
    let out = dir.join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("checkpoint.json"), "{}").unwrap();
    let sc = morph_scene(&dir.join("sc.json"), serde_json::json!({}));
    let o = morph(&sc, &from, &out, &["--resume"]);
    let err = stderr(&o);
    println!("{err}");
    assert!(!o.status.success());
    assert!(
        err.contains("checkpoint.json") && err.contains("older capsid"),
        "{err}"
    );
    assert!(!out.join("summary.json").exists());
    std::fs::remove_dir_all(dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Silently wrong: the artifact
// ---------------------------------------------------------------------------------------------

/// Edited copies of a good artifact are refused by `morph` and `inspect`, naming what disagrees:
/// an emptied particle list, a summary count, the resolved radius, a particle moved off the sphere.
#[test]
fn inconsistent_artifacts_are_refused() {
    let dir = tmp("artifact");
    let from = artifact(&dir);
    let sc = morph_scene(&dir.join("sc.json"), serde_json::json!({}));
    let good: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&from).unwrap()).unwrap();
    let o = capsid().arg("inspect").arg(&from).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 4] = [
        (
            "empty",
            |v| v["particles"] = serde_json::json!([]),
            "`particles`",
        ),
        (
            "count",
            |v| v["summary"]["n_particles"] = serde_json::json!(13),
            "`summary.n_particles`",
        ),
        (
            "radius",
            |v| v["resolved"]["radius"] = serde_json::json!(6.4),
            "`resolved.radius`",
        ),
        (
            "offsphere",
            |v| {
                let p = &mut v["particles"][0]["position"];
                for k in 0..3 {
                    p[k] = serde_json::json!(p[k].as_f64().unwrap() * 1.01);
                }
            },
            "`particles[0]`",
        ),
    ];
    for (name, edit, field) in cases {
        let d = dir.join(name);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::copy(from.with_file_name("mesh.vtu"), d.join("mesh.vtu")).unwrap();
        let mut v = good.clone();
        edit(&mut v);
        let json = d.join("defects.json");
        std::fs::write(&json, serde_json::to_string_pretty(&v).unwrap()).unwrap();
        let out = d.join("out");
        let o = morph(&sc, &json, &out, &[]);
        let err = stderr(&o);
        println!("{name}: {err}");
        assert!(!o.status.success(), "{name}: morph accepted it");
        assert!(
            err.contains(field) && err.contains(&json.display().to_string()),
            "{err}"
        );
        assert!(!out.exists(), "{name}: wrote output");
        let o = capsid().arg("inspect").arg(&json).output().unwrap();
        assert!(!o.status.success(), "{name}: inspect accepted it");
        assert!(stderr(&o).contains(field), "{}", stderr(&o));
    }
    std::fs::remove_dir_all(dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Scenes and options
// ---------------------------------------------------------------------------------------------

/// τ ≥ t_end would run no step: refused naming `tau`, nothing written.
#[test]
fn stage_two_without_a_step_is_refused() {
    let dir = tmp("tau-t-end");
    let from = artifact(&dir);
    for (name, tau) in [("above", 0.01), ("equal", 0.004)] {
        let sc = morph_scene(
            &dir.join(format!("{name}.json")),
            serde_json::json!({"tau": tau, "output_times": [0.0]}),
        );
        let out = dir.join(name);
        let o = morph(&sc, &from, &out, &[]);
        let err = stderr(&o);
        println!("{err}");
        assert!(!o.status.success(), "{name}: accepted");
        assert!(err.contains("`tau`") && err.contains("t_end"), "{err}");
        assert!(!out.exists());
    }
    std::fs::remove_dir_all(dir).unwrap();
}

/// t_max = 30 with τ = 2 and a check every 10 steps (t = 20, 40, …): the run stops at t = 30,
/// not at the next check.
#[test]
fn stage_one_stops_at_t_max() {
    let dir = tmp("t-max");
    let sc = dir.join("t32.json");
    std::fs::write(
        &sc,
        r#"{"name": "t", "radius": 9.5, "h": 0.9, "init": {"kind": "t3"}, "t_min": 100, "t_max": 30}"#,
    )
    .unwrap();
    let out = dir.join("out");
    let o = pfc(&sc, &out, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let art: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("defects.json")).unwrap()).unwrap();
    println!("{}", art["run"]["stop_reason"]);
    assert_eq!(art["run"]["simulated_time"], 30.0);
    assert_eq!(art["run"]["steps"], 15);
    assert_eq!(art["run"]["converged"], false);
    // τ = 100 cannot stop at t_max = 3 (the case of the issue ran to t = 1000): refused, naming
    // `tau` and t_max, with nothing written.
    std::fs::write(
        &sc,
        r#"{"name": "t", "radius": 9.5, "h": 0.9, "init": {"kind": "t3"}, "tau": 100, "t_max": 3}"#,
    )
    .unwrap();
    let refused = dir.join("refused");
    let o = pfc(&sc, &refused, &[]);
    let err = stderr(&o);
    println!("{err}");
    assert!(!o.status.success(), "τ > t_max accepted");
    assert!(err.contains("`tau`") && err.contains("t_max"), "{err}");
    assert!(!refused.exists());
    std::fs::remove_dir_all(dir).unwrap();
}

/// `--checkpoint-seconds` must be a finite number ≥ 0.
#[test]
fn checkpoint_seconds_must_be_finite_and_not_negative() {
    let dir = tmp("ckpt-seconds");
    let cases = [
        vec!["--checkpoint-seconds", "-1"],
        vec!["--checkpoint-seconds=-1"],
        vec!["--checkpoint-seconds", "NaN"],
        vec!["--checkpoint-seconds", "inf"],
    ];
    for v in cases {
        let out = dir.join("out");
        let o = pfc(&repo("stages/test/t12.json"), &out, &v);
        let err = stderr(&o);
        println!("{v:?}: {err}");
        assert!(!o.status.success(), "{v:?} accepted");
        assert!(err.contains("finite number ≥ 0"), "{err}");
        assert!(err.contains("checkpoint-seconds"), "{err}");
        assert!(!out.exists());
    }
    std::fs::remove_dir_all(dir).unwrap();
}

/// An error quoting its cause does not repeat it.
#[test]
fn causes_are_said_once() {
    let dir = tmp("once");
    let missing = dir.join("nowhere").join("defects.json");
    let sc = morph_scene(&dir.join("sc.json"), serde_json::json!({}));
    let outs = [
        capsid().arg("inspect").arg(&missing).output().unwrap(),
        morph(&sc, &missing, &dir.join("out"), &[]),
    ];
    for o in outs {
        let err = stderr(&o);
        println!("{err}");
        assert!(!o.status.success());
        assert!(err.contains(&missing.display().to_string()), "{err}");
        assert_eq!(err.matches("(os error 2)").count(), 1, "{err}");
    }
    std::fs::remove_dir_all(dir).unwrap();
}
