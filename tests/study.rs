//! `capsid study` on a synthetic directory of three rstar.json files written here: the images and
//! study.json exist, the JSON holds every point and the fits of the data the test chose, a missing
//! value at R(N) stays missing; malformed files and empty directories are refused by name.

use capsid::rstar::{RstarPoint, RstarResult, SearchOptions, RSTAR_SCHEMA, RSTAR_SCHEMA_VERSION};
use capsid::study::{self, rule_radius};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("capsid-study-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A point keeping the N-particle state with the given Δe, Δg (hexamer means fixed).
fn point(n: usize, radius: f64, de: f64, dg: f64, keeps: bool) -> RstarPoint {
    let mut counts = BTreeMap::new();
    counts.insert("5".to_string(), 12);
    counts.insert("6".to_string(), n - 12);
    RstarPoint {
        radius,
        energy_per_area: 0.0195,
        final_energy: 0.0195 * 4.0 * std::f64::consts::PI * radius * radius,
        n_particles: if keeps { n } else { n - 12 },
        coordination_counts: counts,
        n_defects: 12,
        converged: true,
        keeps_state: keeps,
        e_pentamer: Some(0.7 + de),
        e_hexamer: Some(0.7),
        g_pentamer: Some(-0.5 + dg),
        g_hexamer: Some(-0.5),
        mesh_frequency: 10,
        mesh_h: 0.9,
        simulated_time: 100.0,
        wall_time_s: 1.0,
        defects: "points/p/defects.json".into(),
    }
}

/// A search result at R* = ratio·R(N). `rule` = Some((Δe, Δg)) puts a point at R(N); None makes
/// the scene start elsewhere (given radius), so there is no value at R(N).
fn result(
    n: usize,
    ratio: f64,
    star: (f64, f64),
    rule: Option<(f64, f64)>,
    lower: bool,
) -> RstarResult {
    let rr = rule_radius(n);
    let p_star = point(n, ratio * rr, star.0, star.1, true);
    let (r0, text, p0) = match rule {
        Some((de, dg)) => (rr, "R = sqrt(...)".to_string(), point(n, rr, de, dg, true)),
        None => (
            1.03 * rr,
            "given".to_string(),
            point(n, 1.03 * rr, 0.5, 0.5, true),
        ),
    };
    RstarResult {
        schema: RSTAR_SCHEMA.into(),
        schema_version: RSTAR_SCHEMA_VERSION,
        scene_name: format!("n{n}"),
        scene: serde_json::json!({"init": {"kind": if n == 32 { "t3" } else { "icosahedral" }}}),
        particles: n,
        seed: 1,
        radius_rule: r0,
        radius_rule_text: text,
        options: SearchOptions::default(),
        initial_bracket: [0.94 * r0, 1.06 * r0],
        final_bracket: [p_star.radius - 0.01, p_star.radius + 0.01],
        converged: true,
        excluded_lower: lower,
        excluded_upper: false,
        r_star: p_star.radius,
        energy_per_area_star: p_star.energy_per_area,
        at_r_star: p_star.clone(),
        at_rule: p0.clone(),
        // A point that lost the state below, which the study must not use.
        points: vec![p0, p_star, point(n, 0.9 * rr, 9.0, 9.0, false)],
        wall_time_s: 1.0,
    }
}

fn write(dir: &Path, name: &str, r: &RstarResult) {
    let d = dir.join(name);
    std::fs::create_dir_all(&d).unwrap();
    capsid::io::write_json(&d.join("rstar.json"), r).unwrap();
}

#[test]
fn study_writes_images_and_every_point_with_the_fits() {
    let dir = tmpdir("ok");
    // Δe at R* exactly 0.5 − 0.05 ln N; at R(N) exactly 0.2 − 1e-4 N (N = 812 missing).
    let ns = [42usize, 162, 812];
    for (i, &n) in ns.iter().enumerate() {
        let x = n as f64;
        let rule = (n != 812).then_some((0.2 - 1e-4 * x, -0.1 - 0.01 * x.ln()));
        let r = result(
            n,
            0.98 + 0.004 * i as f64,
            (0.5 - 0.05 * x.ln(), -0.2 + 1e-4 * x),
            rule,
            n == 812,
        );
        write(&dir, &format!("rstar_n{n}"), &r);
    }
    // N = 32 (T = 3 start), off both models: drawn, left out of the drawn fits.
    write(
        &dir,
        "rstar_n32",
        &result(32, 0.97, (0.9, 0.9), Some((0.9, 0.9)), false),
    );
    let rep = study::study(&dir).unwrap();
    for f in ["study_de", "study_dg", "study_rstar"] {
        for ext in ["svg", "png"] {
            let p = dir.join(format!("{f}.{ext}"));
            assert!(
                std::fs::metadata(&p).unwrap().len() > 500,
                "{}",
                p.display()
            );
        }
        let svg = std::fs::read_to_string(dir.join(format!("{f}.svg"))).unwrap();
        assert!(svg.contains("number of particles N") && svg.contains("dimensionless"));
    }
    assert!(rep.files.iter().any(|f| f.ends_with("study.json")));
    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("study.json")).unwrap()).unwrap();
    let rows = js["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 4);
    assert_eq!(rows[0]["n"], 32);
    assert_eq!(rows[0]["start"], "t3");
    let rows = &rows[1..];
    for (row, &n) in rows.iter().zip(&ns) {
        assert_eq!(row["n"], n);
        let de = row["at_r_star"]["delta_e"].as_f64().unwrap();
        assert!((de - (0.5 - 0.05 * (n as f64).ln())).abs() < 1e-12, "{row}");
    }
    // N = 812: no value at R(N), and the reason names it; the lost point at 0.9 R(N) is unused.
    assert!(rows[2]["at_rule"].is_null());
    assert!(rows[2]["at_rule_missing"]
        .as_str()
        .unwrap()
        .contains("not sampled"));
    assert_eq!(rows[2]["excluded_lower"], true);
    assert!((rows[0]["r_star_over_r_rule"].as_f64().unwrap() - 0.98).abs() < 1e-12);
    // Fits: the exact model is recovered with R² = 1.
    let f = &js["fits"]["drawn"]["delta_e"]["r_star"]["ln_n"];
    assert!((f["a"].as_f64().unwrap() - 0.5).abs() < 1e-9, "{f}");
    assert!((f["b"].as_f64().unwrap() + 0.05).abs() < 1e-9, "{f}");
    assert!((f["r2"].as_f64().unwrap() - 1.0).abs() < 1e-9, "{f}");
    assert!(
        js["fits"]["drawn"]["delta_e"]["r_star"]["n"]["r2"]
            .as_f64()
            .unwrap()
            < 0.999
    );
    let f = &js["fits"]["drawn"]["delta_g"]["r_star"]["n"];
    assert!((f["b"].as_f64().unwrap() - 1e-4).abs() < 1e-12, "{f}");
    let f = &js["fits"]["drawn"]["delta_e"]["rule"]["n"];
    assert_eq!(
        js["fits"]["drawn"]["delta_e"]["rule"]["ns"],
        serde_json::json!([42, 162])
    );
    assert!((f["b"].as_f64().unwrap() + 1e-4).abs() < 1e-12, "{f}");
    let all = &js["fits"]["all_rows"]["delta_e"]["r_star"];
    assert_eq!(all["ns"], serde_json::json!([32, 42, 162, 812]));
    assert!(all["ln_n"]["r2"].as_f64().unwrap() < 0.9, "{all}");
    // Every plotted point is in the JSON: the Δe figure holds the three fitted R* values, two at
    // R(N), and N = 32 at both apart.
    let fig = &js["figures"][0];
    assert_eq!(fig["image"], "study_de.svg");
    let len = |i: usize| fig["series"][i]["points"].as_array().unwrap().len();
    assert_eq!((len(0), len(1), len(2), len(3)), (3, 2, 1, 1));
    assert!((fig["series"][2]["points"][0][1].as_f64().unwrap() - 0.9).abs() < 1e-12);
    assert!(js["command"]
        .as_str()
        .unwrap()
        .starts_with("capsid study --data"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn malformed_or_missing_rstar_json_is_named() {
    let dir = tmpdir("bad");
    let e = study::study(&dir).unwrap_err().to_string();
    assert!(
        e.contains("no rstar.json") && e.contains(&dir.display().to_string()),
        "{e}"
    );
    write(
        &dir,
        "good",
        &result(42, 0.99, (0.1, -0.1), Some((0.2, -0.1)), false),
    );
    std::fs::create_dir_all(dir.join("broken")).unwrap();
    std::fs::write(
        dir.join("broken/rstar.json"),
        "{\"schema\": \"capsid-rstar\"",
    )
    .unwrap();
    let e = study::study(&dir).unwrap_err().to_string();
    assert!(
        e.contains("broken/rstar.json") && e.contains("not a valid rstar.json"),
        "{e}"
    );
    // A wrong schema, and a second search for the same N, are named too.
    let mut r = result(92, 0.99, (0.1, -0.1), None, false);
    r.schema = "capsid-defects".into();
    write(&dir, "broken", &r);
    let e = study::study(&dir).unwrap_err().to_string();
    assert!(
        e.contains("broken/rstar.json") && e.contains("schema capsid-defects"),
        "{e}"
    );
    write(&dir, "broken", &result(42, 0.98, (0.1, -0.1), None, false));
    let e = study::study(&dir).unwrap_err().to_string();
    assert!(e.contains("N = 42") && e.contains("good/rstar.json"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
