//! The `capsid` binary on bad input: non-zero exit, a message naming the field, nothing written.

use std::path::PathBuf;
use std::process::Command;

fn run_scene(name: &str, text: &str) -> (bool, String, PathBuf) {
    let dir = std::env::temp_dir().join(format!("capsid-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let scene = dir.join("scene.json");
    std::fs::write(&scene, text).unwrap();
    let out = dir.join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_capsid"))
        .args(["pfc", "--scene"])
        .arg(&scene)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stderr).to_string(),
        out,
    )
}

#[test]
fn malformed_scenes_fail_naming_the_field_and_write_nothing() {
    let good = r#"{"name": "x", "radius": 5.6, "h": 0.9, "init": {"kind": "random"}}"#;
    let cases = [
        (
            "badjson",
            r#"{"name": "x", "radius": 5.6,"#.to_string(),
            "EOF",
        ),
        (
            "missing",
            r#"{"name": "x", "radius": 5.6, "init": {"kind": "random"}}"#.to_string(),
            "`h`",
        ),
        ("negative_r", good.replace("5.6", "-1"), "`radius`"),
        ("h_too_big", good.replace("0.9", "6.0"), "`h`"),
        (
            "unknown",
            good.replace("\"h\"", "\"colour\": 1, \"h\""),
            "`colour`",
        ),
        (
            "bad_tau",
            good.replace("\"h\"", "\"tau\": 0, \"h\""),
            "`tau`",
        ),
        // Exclusive: `particles` would be ignored without a word.
        (
            "radius_and_particles",
            good.replace("\"h\"", "\"particles\": 12, \"h\""),
            "not both",
        ),
        // 10 f² + 2 = 1e11 bumps: was a 2.4 TB allocation (SIGABRT); 300 ran for minutes.
        (
            "frequency_huge",
            good.replace(
                r#"{"kind": "random"}"#,
                r#"{"kind": "icosahedral", "frequency": 100000}"#,
            ),
            "`init.frequency`",
        ),
        (
            "frequency_300",
            good.replace(
                r#"{"kind": "random"}"#,
                r#"{"kind": "icosahedral", "frequency": 300}"#,
            ),
            "`init.frequency`",
        ),
    ];
    for (name, text, needle) in cases {
        let (ok, err, out) = run_scene(name, &text);
        assert!(!ok, "{name}: should fail");
        assert!(
            err.contains(needle),
            "{name}: message should name {needle}: {err}"
        );
        assert!(
            err.contains("scene.json"),
            "{name}: message should name the file: {err}"
        );
        assert!(!out.exists(), "{name}: wrote output");
    }
    let (ok, err, out) = run_scene("good", good);
    assert!(ok, "{err}");
    assert!(out.join("defects.json").exists());
}

#[test]
fn inspect_reports_a_missing_artifact() {
    let o = Command::new(env!("CARGO_BIN_EXE_capsid"))
        .args(["inspect", "/nonexistent/defects.json"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/defects.json"));
}
