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

/// The N = 12 search the shape study makes (twelve pentamers, no hexamer, so no Δe or Δg) sits
/// beside the size study's searches without breaking it, and gives it no row.
#[test]
fn a_twelve_particle_search_is_left_out_of_the_size_study() {
    let dir = tmpdir("twelve");
    for n in [42usize, 162, 362] {
        write(
            &dir,
            &format!("rstar_n{n}"),
            &result(n, 0.99, (0.1, -0.1), Some((0.1, -0.1)), false),
        );
    }
    let mut twelve = result(12, 0.99, (0.1, -0.1), Some((0.1, -0.1)), false);
    for p in [&mut twelve.at_r_star, &mut twelve.at_rule] {
        p.e_hexamer = None;
        p.g_hexamer = None;
    }
    write(&dir, "rstar_n12", &twelve);
    let rep = study::study(&dir).unwrap();
    let ns: Vec<usize> = rep.rows.iter().map(|r| r.n).collect();
    assert_eq!(ns, [42, 162, 362]);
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

// ---------------------------------------------------------------------------------------------
// The interface-width limit (`capsid study --kappa`): fake run directories whose final surfaces
// are one geodesic mesh scaled to known radii. For two such meshes the outer vertices sit on the
// radial normals of the inner ones, so the Hausdorff distance is exactly the radius gap.

use capsid::stage2::{MorphSummary, StopInfo, SurfaceRef};
use capsid::study::kappa;

fn sphere_mesh(r: f64) -> capsid::io::TriMeshData {
    let m = capsid::mesh::SphereMesh::geodesic(6, r);
    capsid::io::TriMeshData {
        points: m.vertices,
        triangles: m.triangles,
        point_data: vec![],
    }
}

fn summary(name: &str, k: f64, asph: f64, sha: &str) -> MorphSummary {
    MorphSummary {
        schema: "capsid-morph".into(),
        schema_version: 1,
        numerics_version: capsid::stage2::NUMERICS_VERSION,
        scene_name: name.into(),
        scene: serde_json::json!({"name": name, "kappa": k, "h": k, "stiffness": {"kind": "vbs"}}),
        from: "data/fig7/s1_n9/defects.json".into(),
        from_sha256: sha.into(),
        radius: 5.6,
        grid_spacing: k,
        grid_cells: [50, 50, 50],
        box_half_width: 15.0,
        area_penalty: true,
        particles_stage1: 9,
        particles_initial: 9,
        particles_final: 9,
        defects_initial: 9,
        defects_final: 9,
        defect_directions: vec![],
        asphericity: asph,
        surfaces: vec![
            SurfaceRef {
                file: "surface_0000.vtu".into(),
                time: 0.0,
            },
            SurfaceRef {
                file: "surface_0001.vtu".into(),
                time: 30.0,
            },
        ],
        steps: 300,
        simulated_time: 30.0,
        wall_time_s: 60.0,
        mean_phi_iterations: 10.0,
        mean_rho_iterations: 20.0,
        mean_phi_cells: None,
        mean_rho_cells: None,
        seconds_per_step: 0.2,
        phase_seconds: None,
        peak_memory_mb: 40.0,
        final_energies: Default::default(),
        final_particles: vec![],
        kappa_floor_cells: Some(0),
        stop: Some(StopInfo {
            reason: "t_end".into(),
            time: 30.0,
            asphericity_rate: None,
            energy_rate: None,
        }),
        step_control: None,
    }
}

/// A finished run `<kdir>/<name>` whose final surface is a sphere of radius r (the first one,
/// at t = 0, a sphere of radius 1 that must not be used).
fn fake_run(kdir: &Path, name: &str, k: f64, r: f64, asph: f64) {
    let d = kdir.join(name);
    std::fs::create_dir_all(&d).unwrap();
    for (f, radius) in [("surface_0000.vtu", 1.0), ("surface_0001.vtu", r)] {
        let vtu = capsid::io::vtu_string(&sphere_mesh(radius));
        std::fs::write(d.join(f), vtu).unwrap();
    }
    capsid::io::write_json(&d.join("summary.json"), &summary(name, k, asph, "abc")).unwrap();
}

#[test]
fn kappa_study_measures_the_radius_gaps_and_writes_every_point() {
    let data = tmpdir("kappa-ok");
    let kdir = data.join("kappa");
    // Family "vbs9": R(κ) = 5 + κ², so H between successive κ is κ_i² − κ_j² and the observed
    // rate is 2; the κ = 0.6 shape is 0.36 from the κ → 0 one.
    let ks = [0.6, 0.42, 0.3];
    let asph = [0.012, 0.010, 0.009];
    for (&k, &a) in ks.iter().zip(&asph) {
        fake_run(&kdir, &format!("vbs9_k{k}"), k, 5.0 + k * k, a);
    }
    // Family "ddl": two κ only.
    fake_run(&kdir, "ddl_k0.6", 0.6, 3.0, 0.02);
    fake_run(&kdir, "ddl_k0.3", 0.3, 3.5, 0.01);
    // An unfinished run (checkpoint only) is listed, not used; files beside the runs are ignored.
    std::fs::create_dir_all(kdir.join("vbs9_k0.2")).unwrap();
    std::fs::write(kdir.join("vbs9_k0.2/checkpoint.bin"), b"x").unwrap();
    std::fs::write(kdir.join("vbs9_k0.6.log"), b"log").unwrap();

    let all = study::study_all(&data, false).unwrap();
    assert!(all.size.is_none(), "no rstar.json: no size study");
    let rep = all.kappa.unwrap();
    assert_eq!(rep.unfinished.len(), 1);
    assert!(
        rep.unfinished[0].ends_with("vbs9_k0.2"),
        "{:?}",
        rep.unfinished
    );
    for f in ["study_kappa.svg", "study_kappa.png", "study_kappa.json"] {
        assert!(std::fs::metadata(data.join(f)).unwrap().len() > 500, "{f}");
    }
    let svg = std::fs::read_to_string(data.join("study_kappa.svg")).unwrap();
    for label in [
        "interface width κ (= h), dimensionless",
        "asphericity ⟨ΔR²⟩/R̄² (dimensionless)",
        "Hausdorff distance / stage-one radius R (dimensionless)",
        "vbs9 (VBS, N = 9, R = 5.600)",
    ] {
        assert!(svg.contains(label), "{label}");
    }

    let js: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("study_kappa.json")).unwrap())
            .unwrap();
    assert_eq!(
        js["command"],
        "capsid study --data ".to_string() + &data.display().to_string()
    );
    let fams = js["families"].as_array().unwrap();
    assert_eq!(fams.len(), 2);
    assert_eq!(fams[0]["family"], "ddl");
    let v = &fams[1];
    assert_eq!(v["family"], "vbs9");
    assert_eq!(v["model"], "vbs");
    let kappas: Vec<f64> = v["runs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["kappa"].as_f64().unwrap())
        .collect();
    assert_eq!(kappas, ks);
    let steps = v["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 2);
    for (s, w) in steps.iter().zip(ks.windows(2)) {
        let gap = w[0] * w[0] - w[1] * w[1];
        let h = s["hausdorff"].as_f64().unwrap();
        assert!((h - gap).abs() < 1e-9, "{s}: gap {gap}");
        assert!((s["hausdorff_over_r"].as_f64().unwrap() - gap / 5.6).abs() < 1e-9);
        assert!(s["centroid_offset"].as_f64().unwrap() < 1e-9, "{s}");
    }
    let rel = steps[0]["asphericity_rel_change"].as_f64().unwrap();
    assert!((rel - (0.010 - 0.012) / 0.010).abs() < 1e-12, "{rel}");
    let c = &v["coarsest_to_finest"];
    assert!(
        (c["hausdorff"].as_f64().unwrap() - (0.36 - 0.09)).abs() < 1e-9,
        "{c}"
    );
    let o = &v["observed_rate"];
    assert!((o["order"].as_f64().unwrap() - 2.0).abs() < 1e-6, "{o}");
    assert!(
        (o["extrapolated_error"].as_f64().unwrap() - 0.36).abs() < 1e-6,
        "{o}"
    );
    // Two κ: no rate; the one step is also the coarsest-to-finest distance.
    let d = &fams[0];
    assert!(d["observed_rate"].is_null());
    assert!((d["steps"][0]["hausdorff"].as_f64().unwrap() - 0.5).abs() < 1e-9);
    assert_eq!(d["coarsest_to_finest"], d["steps"][0]);

    // Every plotted point is in the JSON: asphericity (2 + 3 points), then the Hausdorff panel
    // (ddl: 1 step; vbs9: 2 steps and the coarsest-to-finest point).
    let figs = js["figures"].as_array().unwrap();
    let lens = |f: &serde_json::Value| -> Vec<usize> {
        f["series"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["points"].as_array().unwrap().len())
            .collect()
    };
    assert_eq!(lens(&figs[0]), [2, 3]);
    assert_eq!(lens(&figs[1]), [1, 2, 1]);
    // Asphericity relative to the smallest κ: (0.012 − 0.009)/0.009 at κ = 0.6, 0 at κ = 0.3.
    assert_eq!(lens(&figs[2]), [2, 3]);
    let p = &figs[2]["series"][1]["points"];
    assert!((p[0][1].as_f64().unwrap() - 1.0 / 3.0).abs() < 1e-12, "{p}");
    assert_eq!(p[2][1].as_f64().unwrap(), 0.0);
    assert_eq!(
        figs[0]["series"][1]["points"][2],
        serde_json::json!([0.3, 0.009])
    );
    assert_eq!(figs[0]["x_label"], "interface width κ (= h), dimensionless");
    let _ = std::fs::remove_dir_all(&data);
}

#[test]
fn kappa_study_names_missing_or_malformed_summaries() {
    let data = tmpdir("kappa-bad");
    let kdir = data.join("kappa");
    // Nothing at all: the size study's error; only an unfinished run: nothing to study.
    let e = study::study_all(&data, false).unwrap_err().to_string();
    assert!(e.contains("no rstar.json"), "{e}");
    std::fs::create_dir_all(kdir.join("a_k0.6")).unwrap();
    std::fs::write(kdir.join("a_k0.6/.capsid.lock"), b"1").unwrap();
    let e = study::study_all(&data, false).unwrap_err().to_string();
    assert!(e.contains("nothing to study"), "{e}");
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(
        e.contains("no finished stage-two run") && e.contains("1 unfinished"),
        "{e}"
    );

    // A run directory without summary.json (and no checkpoint): the file is named.
    std::fs::create_dir_all(kdir.join("a_k0.42")).unwrap();
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(e.contains("a_k0.42/summary.json"), "{e}");

    // A summary.json lacking a field: the file and the field are named.
    let mut v = serde_json::to_value(summary("a_k0.42", 0.42, 0.01, "abc")).unwrap();
    v.as_object_mut().unwrap().remove("asphericity");
    capsid::io::write_json(&kdir.join("a_k0.42/summary.json"), &v).unwrap();
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(
        e.contains("a_k0.42/summary.json") && e.contains("asphericity"),
        "{e}"
    );
    std::fs::write(kdir.join("a_k0.42/summary.json"), "{\"schema\":").unwrap();
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(
        e.contains("a_k0.42/summary.json") && e.contains("not a valid stage-two summary.json"),
        "{e}"
    );

    // A name without _k<κ>, or one that disagrees with scene.kappa.
    let _ = std::fs::remove_dir_all(kdir.join("a_k0.42"));
    fake_run(&kdir, "a_k0.42", 0.42, 5.0, 0.01);
    let mut s = summary("plain", 0.42, 0.01, "abc");
    let p = kdir.join("a_k0.42/summary.json");
    capsid::io::write_json(&p, &s).unwrap();
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(
        e.contains("a_k0.42/summary.json") && e.contains("_k<κ>"),
        "{e}"
    );
    s.scene_name = "a_k0.3".into();
    capsid::io::write_json(&p, &s).unwrap();
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(e.contains("scene.kappa = 0.42") && e.contains("0.3"), "{e}");

    // A run of older numerics is refused, naming the field.
    let mut old = summary("a_k0.42", 0.42, 0.01, "abc");
    old.numerics_version = capsid::stage2::NUMERICS_VERSION - 1;
    capsid::io::write_json(&p, &old).unwrap();
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(
        e.contains("a_k0.42/summary.json") && e.contains("numerics_version"),
        "{e}"
    );

    // A missing final surface file is named; so are runs of one family from two artifacts.
    capsid::io::write_json(&p, &summary("a_k0.42", 0.42, 0.01, "abc")).unwrap();
    std::fs::remove_file(kdir.join("a_k0.42/surface_0001.vtu")).unwrap();
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(e.contains("a_k0.42/surface_0001.vtu"), "{e}");
    fake_run(&kdir, "a_k0.42", 0.42, 5.0, 0.01);
    fake_run(&kdir, "a_k0.3", 0.3, 5.1, 0.01);
    capsid::io::write_json(
        &kdir.join("a_k0.3/summary.json"),
        &summary("a_k0.3", 0.3, 0.01, "other"),
    )
    .unwrap();
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(
        e.contains("a_k0.3/summary.json") && e.contains("from_sha256"),
        "{e}"
    );
    // Fixed, the two finished runs are used and the locked one is listed as unfinished.
    fake_run(&kdir, "a_k0.3", 0.3, 5.1, 0.01);
    let k = study::study_all(&data, true).unwrap().kappa.unwrap();
    assert_eq!(k.families[0].runs.len(), 2);
    assert_eq!(k.unfinished.len(), 1);
    let _ = std::fs::remove_dir_all(&data);
}

#[test]
fn kappa_names_and_observed_order() {
    assert_eq!(
        kappa::split_name("fig7_6_n9_k0.42"),
        Some(("fig7_6_n9", 0.42))
    );
    assert_eq!(kappa::split_name("fig7_1_k0.3"), Some(("fig7_1", 0.3)));
    assert_eq!(kappa::split_name("fig7_1"), None);
    assert_eq!(kappa::split_name("_k0.3"), None);
    assert_eq!(kappa::split_name("a_kx"), None);
    // A constant κ ratio r: p = ln(H01/H12) / ln r.
    let p = kappa::observed_order([0.8, 0.4, 0.2], 2f64.powf(1.5)).unwrap();
    assert!((p - 1.5).abs() < 1e-9, "{p}");
    // Distances that grow as κ shrinks fit no positive rate.
    assert!(kappa::observed_order([0.6, 0.42, 0.3], 0.5).is_none());
}

/// `make study` runs `capsid study` without `--kappa`: a broken κ run beside a good size study
/// is reported and skipped, not an error; with `--kappa` it is the error.
#[test]
fn a_broken_kappa_run_does_not_fail_the_size_study() {
    let data = tmpdir("kappa-beside-size");
    for (i, n) in [42usize, 162, 362].into_iter().enumerate() {
        let x = n as f64;
        let r = result(
            n,
            0.98 + 0.004 * i as f64,
            (0.5 - 0.05 * x.ln(), -0.2 + 1e-4 * x),
            None,
            false,
        );
        write(&data, &format!("rstar_n{n}"), &r);
    }
    let bad = data.join("kappa/a_k0.6");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("summary.json"), "{").unwrap();
    let all = study::study_all(&data, false).unwrap();
    assert!(all.size.is_some() && all.kappa.is_none());
    let why = all.kappa_skipped.expect("the skipped κ study is reported");
    assert!(why.contains("a_k0.6/summary.json"), "{why}");
    let e = study::study_all(&data, true).unwrap_err().to_string();
    assert!(e.contains("a_k0.6/summary.json"), "{e}");
    let _ = std::fs::remove_dir_all(&data);
}

// ---------------------------------------------------------------------------------------------
// Asphericity against N (`capsid study --shape`): fake run directories under <data>/shape whose
// summaries carry chosen asphericities; the final surfaces are small spheres (only drawn).

use capsid::study::shape;

/// A finished shape run `<data>/shape/<name>` of `model` (δκ_N for VBS) at τ with N particles
/// (`lost` of them gone by the end), final asphericity `asph`, stopped steady or at t_end.
#[allow(clippy::too_many_arguments)]
fn shape_run(
    data: &Path,
    name: &str,
    model: &str,
    delta: f64,
    tau: f64,
    n: usize,
    lost: usize,
    asph: f64,
    steady: bool,
) -> PathBuf {
    let d = data.join("shape").join(name);
    std::fs::create_dir_all(&d).unwrap();
    let mut s = summary(name, 0.6, asph, "abc");
    let stiffness = match model {
        "vbs" => serde_json::json!({"kind": "vbs", "m_n": 300.0, "beta": 0.03, "delta": delta}),
        _ => serde_json::json!({"kind": model, "m_n": 1.0, "delta": 1e-4}),
    };
    s.scene = serde_json::json!({
        "name": name, "kappa": 0.6, "h": 0.6, "tau": tau, "t_end": 30.0,
        "stiffness": stiffness,
        "steady": {"window": 5.0, "asphericity_rate": 1e-3, "energy_rate": 1e-3},
    });
    // DDL's criterion measures the trend, as in stages/study/shape; VBS the default range.
    if model == "ddl" {
        s.scene["steady"]["measure"] = serde_json::json!("trend");
    }
    s.particles_stage1 = n;
    s.particles_initial = n;
    s.particles_final = n - lost;
    let t = if steady { 17.5 } else { 30.0 };
    s.simulated_time = t;
    s.surfaces[1].time = t;
    s.stop = Some(StopInfo {
        reason: if steady { "steady" } else { "t_end" }.into(),
        time: t,
        asphericity_rate: Some(1e-4),
        energy_rate: Some(1e-4),
    });
    for (f, radius) in [("surface_0000.vtu", 1.0), ("surface_0001.vtu", 4.0)] {
        let m = capsid::mesh::SphereMesh::geodesic(3, radius);
        let m = capsid::io::TriMeshData {
            points: m.vertices,
            triangles: m.triangles,
            point_data: vec![],
        };
        std::fs::write(d.join(f), capsid::io::vtu_string(&m)).unwrap();
    }
    capsid::io::write_json(&d.join("summary.json"), &s).unwrap();
    d.join("summary.json")
}

fn read_json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn shape_study_recovers_each_series_and_the_power_law() {
    let data = tmpdir("shape-ok");
    // DDL at τ = 0.1: a = 1e-3 (N/12)^0.5 exactly, all steady; the fit must give slope 0.5.
    let ddl_ns = [12usize, 32, 72, 122];
    let power = |n: usize| 1e-3 * (n as f64 / 12.0).sqrt();
    for &n in &ddl_ns {
        shape_run(
            &data,
            &format!("ddl_n{n}"),
            "ddl",
            0.0,
            0.1,
            n,
            0,
            power(n),
            true,
        );
    }
    // A τ check run at N = 32: its own series, and DDL labels then name τ.
    shape_run(
        &data,
        "ddl_n32_tau0.001",
        "ddl",
        0.0,
        0.001,
        32,
        0,
        0.0021,
        true,
    );
    // VBS δκ_N = 0.1 at N = 12, 32 (two points: no fit), and a sweep at N = 32 over δ = 1,
    // 0.1, 0.01; δ = 1 reached t_end without a steady state.
    shape_run(&data, "vbs_n12_d0.1", "vbs", 0.1, 0.1, 12, 0, 4e-3, true);
    shape_run(&data, "vbs_n32_d0.1", "vbs", 0.1, 0.1, 32, 0, 5e-3, true);
    shape_run(&data, "vbs_n32_d1", "vbs", 1.0, 0.1, 32, 0, 2e-3, false);
    shape_run(&data, "vbs_n32_d0.01", "vbs", 0.01, 0.1, 32, 0, 8e-3, true);
    // Lost particles: listed, not plotted (and not fitted: the DDL slope stays exact).
    shape_run(&data, "ddl_n200", "ddl", 0.0, 0.1, 200, 3, 0.5, true);
    // Stage two found another particle count than stage one: listed, not plotted.
    let p = shape_run(&data, "ddl_n150", "ddl", 0.0, 0.1, 150, 0, 0.5, true);
    let mut v = read_json(&p);
    v["particles_stage1"] = serde_json::json!(151);
    capsid::io::write_json(&p, &v).unwrap();
    // A t_end run whose only surface is the t = 0 one (a build that wrote none at t_end): no
    // final shape, skipped with the reason.
    let p = shape_run(&data, "vbs_n42_d0.1", "vbs", 0.1, 0.1, 42, 0, 6e-3, false);
    let mut v = read_json(&p);
    v["surfaces"].as_array_mut().unwrap().truncate(1);
    capsid::io::write_json(&p, &v).unwrap();
    // Made by an older build's numerics: skipped, to be rerun.
    let p = shape_run(&data, "vbs_n52_d0.1", "vbs", 0.1, 0.1, 52, 0, 6e-3, true);
    let mut v = read_json(&p);
    v["numerics_version"] = serde_json::json!(1);
    capsid::io::write_json(&p, &v).unwrap();
    // Unfinished (checkpoint only) and never run (empty): skipped with the reason.
    std::fs::create_dir_all(data.join("shape/vbs_n72_d0.1")).unwrap();
    std::fs::write(data.join("shape/vbs_n72_d0.1/checkpoint.bin"), b"x").unwrap();
    std::fs::create_dir_all(data.join("shape/ddl_n252")).unwrap();
    std::fs::write(data.join("shape/ddl_n12.log"), b"log").unwrap();
    // Failed (its log, where `make study-shape` writes it, has the error): the error is the reason.
    std::fs::create_dir_all(data.join("shape/vbs_n80_d0.1")).unwrap();
    std::fs::write(data.join("shape/vbs_n80_d0.1/checkpoint.bin"), b"x").unwrap();
    std::fs::write(
        data.join("shape/vbs_n80_d0.1.log"),
        "error: running scene s.json: blow-up at step 37 (t = 3.7)\n\tExit status: 1\n",
    )
    .unwrap();

    let all = study::study_all(&data, false).unwrap();
    assert!(all.size.is_none() && all.kappa.is_none());
    let rep = all
        .shape
        .expect("the shape study is drawn beside no size study");
    let labels: Vec<&str> = rep.series.iter().map(|s| s.label.as_str()).collect();
    assert_eq!(
        labels,
        [
            "DDL, τ = 0.001",
            "DDL, τ = 0.1",
            "VBS δκ_N = 1",
            "VBS δκ_N = 0.1",
            "VBS δκ_N = 0.01"
        ]
    );
    let ddl = &rep.series[1];
    let ns: Vec<usize> = ddl.points.iter().map(|p| p.n).collect();
    assert_eq!(ns, ddl_ns);
    for p in &ddl.points {
        assert_eq!(p.asphericity, power(p.n));
    }
    let f = ddl.fit.as_ref().expect("four steady points are fitted");
    assert!((f.slope - 0.5).abs() < 1e-12, "{f:?}");
    assert!((f.intercept - (1e-3f64.ln() - 0.5 * 12f64.ln())).abs() < 1e-12);
    assert!((f.r2 - 1.0).abs() < 1e-12 && f.points == 4, "{f:?}");
    assert_eq!((f.n_min, f.n_max), (12, 122));
    assert!(rep.series[0].fit.is_none() && rep.series[3].fit.is_none());
    assert_eq!(rep.series[3].points.len(), 2);
    assert!(!rep.series[2].points[0].steady);
    assert!(
        rep.skipped[0].dir.ends_with("ddl_n252"),
        "{:?}",
        rep.skipped
    );
    assert!(rep.skipped[0].reason.contains("no summary.json"));
    assert!(rep.skipped[1].dir.ends_with("vbs_n42_d0.1"));
    assert!(rep.skipped[1].reason.contains("no final shape"));
    assert!(rep.skipped[2].dir.ends_with("vbs_n52_d0.1"));
    assert!(rep.skipped[2].reason.contains("numerics version 1"));
    assert!(rep.skipped[3].reason.contains("checkpoint.bin"));
    assert_eq!(rep.skipped.len(), 5);
    assert!(
        rep.skipped[4].reason.contains("failed")
            && rep.skipped[4].reason.contains("blow-up at step 37"),
        "{:?}",
        rep.skipped[4]
    );

    for f in [
        "study_shape.svg",
        "study_shape.png",
        "study_shape_delta.svg",
        "study_shape_delta.png",
        "study_shapes.svg",
        "study_shapes.png",
        "study_shape.json",
    ] {
        assert!(std::fs::metadata(data.join(f)).unwrap().len() > 500, "{f}");
    }
    let svg = std::fs::read_to_string(data.join("study_shape.svg")).unwrap();
    for label in [
        "particles N",
        "asphericity ⟨ΔR²⟩/R̄² (dimensionless)",
        "regular icosahedron",
        "DDL, τ = 0.1: slope 0.500",
        "open marker: reached t_end without a steady state",
        "stroke-dasharray",
    ] {
        assert!(svg.contains(label), "{label}");
    }
    let svg = std::fs::read_to_string(data.join("study_shapes.svg")).unwrap();
    assert!(
        svg.contains("DDL, τ = 0.1, N = 72, asphericity"),
        "panel title"
    );

    let js = read_json(&data.join("study_shape.json"));
    let ico = js["icosahedron"]["asphericity"].as_f64().unwrap();
    assert_eq!(ico, shape::icosahedron_asphericity());
    assert!((ico - 2.3e-3).abs() < 1e-4, "{ico}");
    let runs = js["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 11);
    let run = |name: &str| runs.iter().find(|r| r["name"] == name).unwrap().clone();
    let d1 = run("vbs_n32_d1");
    assert_eq!(d1["steady"], false);
    assert_eq!(d1["stop_reason"], "t_end");
    assert_eq!(d1["delta"], 1.0);
    assert_eq!(d1["surface"], "surface_0001.vtu");
    assert_eq!(run("ddl_n32")["delta"], serde_json::Value::Null);
    assert_eq!(run("ddl_n32")["steady"], true);
    assert_eq!(run("ddl_n32")["steady_measure"], "trend");
    assert_eq!(d1["steady_measure"], "range");
    assert_eq!(run("ddl_n200")["lost_particles"], true);
    let lost = js["lost_particles"].as_array().unwrap();
    assert_eq!(lost.len(), 2);
    assert_eq!(lost[0]["run"], "ddl_n150");
    assert_eq!(lost[0]["particles_stage1"], 151);
    assert_eq!(lost[1]["run"], "ddl_n200");
    assert_eq!(lost[1]["particles_final"], 197);
    assert_eq!(js["skipped"].as_array().unwrap().len(), 5);
    // Every plotted point: the N figure has each series (line) then its hollow overlay.
    let fig = &js["figures"][0];
    assert_eq!(fig["image"], "study_shape.svg");
    assert_eq!(fig["series"][2]["points"].as_array().unwrap().len(), 4);
    assert_eq!(
        fig["series"][2]["points"][3],
        serde_json::json!([122.0, power(122)])
    );
    assert_eq!(
        fig["series"][5]["points"],
        serde_json::json!([[32.0, 2e-3]]),
        "the unsteady point, hollow"
    );
    // The δκ_N sweep at N = 32: δ increasing.
    let sw = js["delta_sweeps"].as_array().unwrap();
    assert_eq!(sw.len(), 1);
    assert_eq!(sw[0]["n"], 32);
    assert_eq!(
        sw[0]["points"],
        serde_json::json!([[0.01, 8e-3, true], [0.1, 5e-3, true], [1.0, 2e-3, false]])
    );
    assert_eq!(js["figures"][1]["image"], "study_shape_delta.svg");

    // Without a sweep the stale sweep figure goes.
    std::fs::remove_dir_all(data.join("shape/vbs_n32_d1")).unwrap();
    std::fs::remove_dir_all(data.join("shape/vbs_n32_d0.01")).unwrap();
    let rep = study::study_only(&data, study::Only::Shape)
        .unwrap()
        .shape
        .unwrap();
    assert!(!data.join("study_shape_delta.svg").exists());
    assert_eq!(rep.series.len(), 3);
    let _ = std::fs::remove_dir_all(&data);
}

#[test]
fn shape_study_refuses_duplicates_and_malformed_summaries() {
    let data = tmpdir("shape-bad");
    shape_run(&data, "ddl_n32", "ddl", 0.0, 0.1, 32, 0, 1e-3, true);
    let first = data.join("shape/ddl_n32/summary.json");
    let second = shape_run(&data, "ddl_n32_again", "ddl", 0.0, 0.1, 32, 0, 2e-3, true);
    let e = study::study_only(&data, study::Only::Shape)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&first.display().to_string()) && e.contains(&second.display().to_string()),
        "{e}"
    );
    assert!(e.contains("a second run of DDL, τ = 0.1, N = 32"), "{e}");
    // Same N at another τ, or another δκ_N of VBS, is not a duplicate.
    shape_run(&data, "ddl_n32_again", "ddl", 0.0, 0.01, 32, 0, 2e-3, true);
    assert!(study::study_only(&data, study::Only::Shape).is_ok());

    // Malformed JSON, a missing field, a bad model: the file (and field) are named.
    std::fs::write(&second, "{\"schema\":").unwrap();
    let e = study::study_only(&data, study::Only::Shape)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ddl_n32_again/summary.json") && e.contains("not a valid stage-two summary"),
        "{e}"
    );
    shape_run(&data, "ddl_n32_again", "ddl", 0.0, 0.01, 32, 0, 2e-3, true);
    let mut v = read_json(&second);
    v.as_object_mut().unwrap().remove("particles_final");
    capsid::io::write_json(&second, &v).unwrap();
    let e = study::study_only(&data, study::Only::Shape)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ddl_n32_again/summary.json") && e.contains("particles_final"),
        "{e}"
    );
    let mut v = read_json(&first);
    v["scene"]["stiffness"]["kind"] = "xyz".into();
    shape_run(&data, "ddl_n32_again", "ddl", 0.0, 0.01, 32, 0, 2e-3, true);
    capsid::io::write_json(&first, &v).unwrap();
    let e = study::study_only(&data, study::Only::Shape)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ddl_n32/summary.json") && e.contains("scene.stiffness.kind"),
        "{e}"
    );
    v["scene"]["stiffness"] = serde_json::json!({"kind": "vbs", "m_n": 300.0, "beta": 0.03});
    capsid::io::write_json(&first, &v).unwrap();
    let e = study::study_only(&data, study::Only::Shape)
        .unwrap_err()
        .to_string();
    assert!(e.contains("scene.stiffness.delta"), "{e}");
    // A summary without a stop record is skipped, not used; with nothing else left to draw the
    // study says so.
    v["scene"]["stiffness"]["delta"] = 0.1.into();
    v.as_object_mut().unwrap().remove("stop");
    capsid::io::write_json(&first, &v).unwrap();
    let rep = study::study_only(&data, study::Only::Shape)
        .unwrap()
        .shape
        .unwrap();
    assert_eq!(rep.skipped.len(), 1);
    assert!(rep.skipped[0].reason.contains("stop"), "{:?}", rep.skipped);
    std::fs::remove_dir_all(data.join("shape/ddl_n32_again")).unwrap();
    let e = study::study_only(&data, study::Only::Shape)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no finished stage-two run") && e.contains("1 skipped"),
        "{e}"
    );
    let e = study::study_all(&data, false).unwrap_err().to_string();
    assert!(e.contains("nothing to study"), "{e}");
    let _ = std::fs::remove_dir_all(&data);
}

/// `make study` draws the shape study beside the size study; a broken shape run is reported
/// and skipped there, and is the error of `--shape`.
#[test]
fn a_broken_shape_run_does_not_fail_the_size_study() {
    let data = tmpdir("shape-beside-size");
    for (i, n) in [42usize, 162, 362].into_iter().enumerate() {
        let r = result(n, 0.98 + 0.004 * i as f64, (0.1, 0.1), None, false);
        write(&data, &format!("rstar_n{n}"), &r);
    }
    let p = shape_run(&data, "ddl_n42", "ddl", 0.0, 0.1, 42, 0, 1e-3, true);
    let all = study::study_all(&data, false).unwrap();
    assert!(all.size.is_some() && all.shape.is_some() && all.shape_skipped.is_none());
    std::fs::write(&p, "{").unwrap();
    let all = study::study_all(&data, false).unwrap();
    assert!(all.size.is_some() && all.shape.is_none());
    let why = all
        .shape_skipped
        .expect("the skipped shape study is reported");
    assert!(why.contains("ddl_n42/summary.json"), "{why}");
    let e = study::study_only(&data, study::Only::Shape)
        .unwrap_err()
        .to_string();
    assert!(e.contains("ddl_n42/summary.json"), "{e}");
    let _ = std::fs::remove_dir_all(&data);
}

#[test]
fn artifact_of_names_the_r_star_artifact() {
    let data = tmpdir("artifact-of");
    let dir = data.join("rstar_n42");
    let mut r = result(42, 0.99, (0.1, -0.1), Some((0.2, -0.1)), false);
    r.at_r_star.defects = "points/r003_5.9/defects.json".into();
    write(&data, "rstar_n42", &r);
    // The named artifact must exist.
    let e = shape::artifact_of(&dir).unwrap_err().to_string();
    assert!(
        e.contains("points/r003_5.9/defects.json") && e.contains("does not exist"),
        "{e}"
    );
    std::fs::create_dir_all(dir.join("points/r003_5.9")).unwrap();
    std::fs::write(dir.join("points/r003_5.9/defects.json"), "{}").unwrap();
    let want = dir.join("points/r003_5.9/defects.json");
    assert_eq!(shape::artifact_of(&dir).unwrap(), want);
    assert_eq!(shape::artifact_of(&dir.join("rstar.json")).unwrap(), want);
    // The command line prints it, and fails with the reason where there is no R*.
    let bin = env!("CARGO_BIN_EXE_capsid");
    let out = std::process::Command::new(bin)
        .args(["study", "--artifact-of"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    assert_eq!(
        String::from_utf8(out.stdout).unwrap().trim(),
        want.display().to_string()
    );
    r.at_r_star.keeps_state = false;
    write(&data, "rstar_n42", &r);
    let e = shape::artifact_of(&dir).unwrap_err().to_string();
    assert!(
        e.contains("rstar_n42/rstar.json") && e.contains("no R* that keeps"),
        "{e}"
    );
    let out = std::process::Command::new(bin)
        .args(["study", "--artifact-of"])
        .arg(data.join("rstar_n92"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("rstar_n92/rstar.json") && err.contains("no such file"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&data);
}
