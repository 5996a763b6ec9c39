//! R*(N) search: on a small icosahedral state (N = 12, coarse mesh) the golden-section search
//! lands on the minimum of the energy per area that the test samples densely itself, with
//! independent stage-one runs.

use capsid::rstar::{self, SearchOptions};
use capsid::scene::{Init, PfcScene};
use capsid::stage1::{self, RunOptions};
use std::path::PathBuf;

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("capsid-rstar-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn scene() -> PfcScene {
    serde_json::from_value(serde_json::json!({
        "name": "rstar_n12", "particles": 12, "h": 0.8,
        "init": Init::Icosahedral { frequency: 1, amplitude: 0.8, noise: 0.0 },
        "seed": 1, "tau": 2.0, "t_min": 100, "t_max": 5000
    }))
    .unwrap()
}

#[test]
fn search_finds_the_minimum_of_a_densely_sampled_curve() {
    let base = scene();
    let (r0, _) = base.resolved_radius();
    let w = 0.06;
    let k = 24;
    let step = 2.0 * w * r0 / k as f64;
    let dir = tmpdir("dense");
    let quiet = RunOptions {
        progress: false,
        ..RunOptions::default()
    };
    // Dense curve: independent runs, the same mesh frequency (h ∝ R) and start as the search.
    let mut dense = Vec::new();
    for i in 0..=k {
        let r = r0 * (1.0 - w) + step * i as f64;
        let mut sc = base.clone();
        sc.particles = None;
        sc.radius = Some(r);
        sc.h = base.h * r / r0;
        let art = stage1::run(&sc, &dir.join(format!("p{i}")), &quiet).unwrap();
        let ok = art.run.converged && rstar::keeps_state(&art, 12);
        let e = art.run.final_energy / (4.0 * std::f64::consts::PI * r * r);
        dense.push((r, e, ok));
    }
    let valid: Vec<(f64, f64)> = dense.iter().filter(|p| p.2).map(|p| (p.0, p.1)).collect();
    let imin = (0..valid.len())
        .min_by(|&a, &b| valid[a].1.total_cmp(&valid[b].1))
        .unwrap();
    let (r_dense, e_dense) = valid[imin];
    println!("dense e(R): {dense:?}\ndense minimum R = {r_dense:.5}, e = {e_dense:.8}");
    assert!(
        imin > 0 && imin + 1 < valid.len(),
        "the dense minimum is at the end of the valid range: no interior minimum to test"
    );
    // The curve is not flat at the sampling step: the neighbours lie measurably above.
    let rise = (valid[imin - 1].1.min(valid[imin + 1].1) - e_dense) / e_dense;
    assert!(rise > 1e-7, "curve too flat at the minimum ({rise:e})");

    let out = tmpdir("search");
    let opts = SearchOptions {
        rel_width: w,
        rel_tol: 1e-3,
        max_evals: 40,
    };
    let res = rstar::search(&base, "rstar_n12", &out, &opts).unwrap();
    println!(
        "search: R* = {:.5} ({} points, bracket {:?}), e = {:.8}",
        res.r_star,
        res.points.len(),
        res.final_bracket,
        res.energy_per_area_star
    );
    assert!(res.converged);
    assert!(
        (res.r_star - r_dense).abs() <= step,
        "R* = {} is more than the sampling step {step} from the dense minimum {r_dense}",
        res.r_star
    );
    // Nothing sampled below the dense minimum by more than the run-to-run noise, and R* is the
    // least of the search's own valid points.
    assert!(res.energy_per_area_star <= e_dense * (1.0 + 1e-6));
    assert!(res
        .points
        .iter()
        .filter(|p| p.keeps_state)
        .all(|p| p.energy_per_area >= res.energy_per_area_star));
    // The JSON carries every point with its artifact.
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("rstar.json")).unwrap()).unwrap();
    let pts = json["points"].as_array().unwrap();
    assert_eq!(pts.len(), res.points.len());
    for p in pts {
        for key in [
            "radius",
            "energy_per_area",
            "n_particles",
            "n_defects",
            "converged",
        ] {
            assert!(!p[key].is_null(), "{key} missing in {p}");
        }
        assert!(out.join(p["defects"].as_str().unwrap()).exists());
    }
    assert_eq!(json["seed"], 1);
    std::fs::remove_dir_all(dir).unwrap();
    std::fs::remove_dir_all(out).unwrap();
}

/// A start radius that does not keep the state is a clear error, and a bad option too.
#[test]
fn bad_start_and_options_are_errors() {
    let mut sc = scene();
    // N = 42 requested on the 12-particle sphere: the start cannot keep a 42-particle state.
    sc.particles = None;
    sc.radius = Some(9.0);
    sc.init = Init::Icosahedral {
        frequency: 2,
        amplitude: 0.8,
        noise: 0.0,
    };
    let out = tmpdir("bad");
    let err = rstar::search(&sc, "s", &out, &SearchOptions::default()).unwrap_err();
    assert!(
        err.to_string().contains("does not keep the 42-particle"),
        "{err}"
    );
    let opts = SearchOptions {
        rel_tol: 0.5,
        ..SearchOptions::default()
    };
    let err = rstar::search(&scene(), "s", &out, &opts).unwrap_err();
    assert!(err.to_string().contains("option `rel_tol`"), "{err}");
    let _ = std::fs::remove_dir_all(out);
}
