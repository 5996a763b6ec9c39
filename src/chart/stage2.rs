//! Stage-two speed against accuracy (`capsid chart --stage2`): the DDL 32-particle test scene
//! (R = 9.5, T = 0.1) on several grid spacings against the finest, and the saving from modelling
//! only what the scene needs (the ρ band, the box margin) against bigger models.
//!
//! Error measures: the symmetric Hausdorff distance between final isosurfaces (over the vertices
//! of each to the triangles of the other, parry3d point projection) and the asphericity error.

use super::draw::write_chart;
use super::{ChartError, Result};
use crate::diffuse::evolution::MorphError;
use crate::plot::{LinePlot, Series, Style};
use crate::scene::PfcScene;
use crate::stage1::{self, RunOptions};
use crate::stage2::{self, MorphScene, Outcome, Stage2Error, Stage2Options};
use serde_json::json;
use std::path::{Path, PathBuf};

/// Symmetric Hausdorff distance between two isosurfaces ([`crate::stage2::outputs::hausdorff`]).
pub fn hausdorff(a: &crate::io::TriMeshData, b: &crate::io::TriMeshData) -> Result<f64> {
    crate::stage2::outputs::hausdorff(a, b).map_err(ChartError::Failed)
}

struct Run {
    label: String,
    wall: f64,
    asphericity: f64,
    surface: crate::io::TriMeshData,
    cells: usize,
    error: Option<String>,
}

fn run_one(
    label: &str,
    base: &MorphScene,
    extra: serde_json::Value,
    from: &Path,
    dir: &Path,
) -> Result<Run> {
    let p = probe2(base, extra, from, dir)?;
    let surface = match (&p.error, p.surface) {
        (None, Some(s)) => s,
        (None, None) => bail!("{label}: no surface"),
        (Some(_), _) => Default::default(),
    };
    Ok(Run {
        label: label.into(),
        wall: p.wall,
        asphericity: p.asphericity,
        surface,
        cells: p.cells,
        error: p.error,
    })
}

/// Run the stage-two chart; returns the files written.
pub fn chart_stage2(out: &Path, quick: bool) -> Result<Vec<PathBuf>> {
    let command = format!(
        "capsid chart --stage2 --out {}{}",
        out.display(),
        if quick { " --quick" } else { "" }
    );
    let work = out.join("stage2_runs");
    let s1: PfcScene = crate::scene::load(Path::new("stages/test/t32.json"))?;
    stage1::run(
        &s1,
        &work.join("s1"),
        &RunOptions {
            progress: false,
            ..Default::default()
        },
    )?;
    let from = work.join("s1/defects.json");
    let mut base: MorphScene = crate::scene::load(Path::new("stages/test2/ddl32.json"))?;
    // τ = 0.005 (the scene's 0.002 would cost 2.5× more; all runs share it, so the grid
    // comparison is at a fixed τ).
    base.tau = 0.005;
    base.t_end = 0.1;
    base.output_times = vec![0.0, 0.1];
    let hs: Vec<f64> = if quick {
        vec![0.6, 0.5]
    } else {
        vec![0.6, 0.5, 0.4]
    };
    let h_ref = if quick { 0.4 } else { 0.3 };
    let reference = run_one(
        "reference",
        &base,
        json!({"h": h_ref}),
        &from,
        &work.join("ref"),
    )?;
    if reference.error.is_some() {
        bail!("reference run failed: {:?}", reference.error);
    }
    let mut rows = Vec::new();
    let mut pts_h = Vec::new();
    let mut pts_a = Vec::new();
    let mut default_h05 = None;
    for &h in &hs {
        let r = run_one(
            &format!("h = {h}"),
            &base,
            json!({"h": h}),
            &from,
            &work.join(format!("h{h}")),
        )?;
        let d = hausdorff(&r.surface, &reference.surface)?;
        let ea = (r.asphericity - reference.asphericity).abs() / reference.asphericity;
        pts_h.push((r.wall, d));
        pts_a.push((r.wall, ea));
        rows.push(json!({"h": h, "cells": r.cells, "wall_s": r.wall, "hausdorff": d, "asphericity": r.asphericity, "asphericity_rel_error": ea}));
        if h == 0.5 {
            default_h05 = Some(r);
        }
    }
    // Modelling only what the scene needs, at h = 0.5: the default band and box against a band
    // covering (nearly) the whole box and a box with twice the margin.
    let mut model_rows = Vec::new();
    let default = match default_h05 {
        Some(mut r) => {
            r.label = "default (band 1e-3, L = 12.4)".into();
            r
        }
        None => run_one(
            "default (band 1e-3, L = 12.4)",
            &base,
            json!({"h": 0.5}),
            &from,
            &work.join("m_default"),
        )?,
    };
    for (label, extra) in [
        (
            "band_cut 1e-6 (thicker band)",
            json!({"h": 0.5, "band_cut": 1e-6}),
        ),
        (
            "box_half_width 16 (twice the margin)",
            json!({"h": 0.5, "box_half_width": 16.0}),
        ),
    ] {
        let r = run_one(
            label,
            &base,
            extra,
            &from,
            &work.join(label.split_whitespace().next().unwrap_or("m")),
        )?;
        let d = if r.error.is_none() {
            hausdorff(&r.surface, &default.surface)?
        } else {
            f64::NAN
        };
        model_rows.push(json!({"model": label, "wall_s": r.wall, "cells": r.cells, "hausdorff_to_default": d, "asphericity": r.asphericity, "error": r.error}));
    }
    model_rows.insert(0, json!({"model": default.label, "wall_s": default.wall, "cells": default.cells, "hausdorff_to_default": 0.0, "asphericity": default.asphericity, "error": default.error}));
    let mut files = Vec::new();
    let data = json!({"reference_h": h_ref, "reference_wall_s": reference.wall, "reference_asphericity": reference.asphericity, "grid_runs": rows, "model_runs": model_rows});
    write_chart(
        out,
        "stage2_error_vs_wall",
        &LinePlot {
            title: format!(
                "Stage two, DDL 32 (R = 9.5, T = 0.1, τ = 0.005), reference h = {h_ref}"
            ),
            x_label: "wall time [s]".into(),
            y_label: "error (length / relative)".into(),
            series: vec![
                Series::new(
                    "Hausdorff distance to the reference shape",
                    pts_h,
                    Style::LineMarkers,
                ),
                Series::new("relative asphericity error", pts_a, Style::LineMarkers),
            ],
            log_x: true,
            log_y: true,
            ..Default::default()
        },
        &command,
        data,
        &mut files,
    )?;
    failure_charts(out, &work, &base, &from, quick, &command, &mut files)?;
    Ok(files)
}

/// A short run for the failure charts: whether it finished, how far it got, and what it cost.
struct Probe2 {
    ok: bool,
    error: Option<String>,
    t_reached: f64,
    min_margin: Option<f64>,
    phi_iterations: f64,
    rho_iterations: f64,
    wall: f64,
    /// A failed run left its checkpoint (the last good state).
    checkpoint: bool,
    surface: Option<crate::io::TriMeshData>,
    asphericity: f64,
    mass_drift: f64,
    /// Grid cells (0 for a failed run).
    cells: usize,
}

impl Probe2 {
    fn json(&self) -> serde_json::Value {
        json!({"ok": self.ok, "error": self.error, "t_reached": self.t_reached,
               "min_profile_margin": self.min_margin, "phi_iterations_per_step": self.phi_iterations,
               "rho_iterations_per_step": self.rho_iterations, "wall_s": self.wall,
               "checkpoint_kept": self.checkpoint, "asphericity": self.asphericity,
               "rho_mass_drift": self.mass_drift})
    }
}

fn probe2(base: &MorphScene, extra: serde_json::Value, from: &Path, dir: &Path) -> Result<Probe2> {
    let sc = merged(base, extra)?;
    let opts = Stage2Options {
        progress: false,
        ..Default::default()
    };
    // A run that fails before its time loop must not leave an older run's files to be read.
    let _ = std::fs::remove_dir_all(dir);
    let t0 = std::time::Instant::now();
    let res = stage2::run(&sc, from, dir, &opts);
    let wall = t0.elapsed().as_secs_f64();
    let ts: stage2::TimeSeries = serde_json::from_str(
        &std::fs::read_to_string(dir.join("timeseries.json")).unwrap_or_else(|_| "{}".into()),
    )
    .unwrap_or_default();
    let mean = |v: &[usize]| {
        let v: Vec<f64> = v.iter().skip(1).map(|&x| x as f64).collect();
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let min_margin = ts.profile_margin.iter().flatten().cloned().reduce(f64::min);
    let mass_drift = match (ts.rho_mass.first(), ts.rho_mass.last()) {
        (Some(a), Some(b)) => (b - a) / a.abs().max(1e-300),
        _ => f64::NAN,
    };
    Ok(match res {
        Ok(Outcome::Finished(s)) => {
            let surface = match s.surfaces.last() {
                Some(l) => Some(crate::io::read_vtu(&dir.join(&l.file))?),
                None => None,
            };
            Probe2 {
                ok: true,
                error: None,
                t_reached: s.simulated_time,
                min_margin,
                phi_iterations: s.mean_phi_iterations,
                rho_iterations: s.mean_rho_iterations,
                wall,
                checkpoint: false,
                surface,
                asphericity: s.asphericity,
                mass_drift,
                cells: s.grid_cells.iter().product(),
            }
        }
        Ok(Outcome::Stopped { .. }) => bail!("unexpected stop"),
        Err(e) => Probe2 {
            ok: false,
            error: Some(e.to_string()),
            t_reached: ts.time.last().cloned().unwrap_or(0.0),
            // The failing step's margin is only in the error (the series ends one step before).
            min_margin: match (min_margin, failing_margin(&e)) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            },
            phi_iterations: mean(&ts.phi_iterations),
            rho_iterations: mean(&ts.rho_iterations),
            wall,
            checkpoint: dir.join(stage2::CHECKPOINT_FILE).exists(),
            surface: None,
            asphericity: f64::NAN,
            mass_drift,
            cells: 0,
        },
    })
}

/// The profile margin of the step that failed, where the failure is φ leaving its bounds.
fn failing_margin(e: &Stage2Error) -> Option<f64> {
    match e {
        Stage2Error::Evolution {
            err: MorphError::PhiBounds { margin, .. },
            ..
        } => Some(*margin),
        _ => None,
    }
}

/// `base` with the top-level keys of `extra` replaced.
fn merged(base: &MorphScene, extra: serde_json::Value) -> Result<MorphScene> {
    let mut v = serde_json::to_value(base)?;
    for (k, x) in extra.as_object().expect("object") {
        v[k] = x.clone();
    }
    Ok(serde_json::from_value(v)?)
}

/// Stage-two stability map (tension scheme × h, largest stable τ by bisection), the δκ_N → 0
/// sweeps (DDL and VBS) and the ξ → 0 / band-cut sweep.
fn failure_charts(
    out: &Path,
    work: &Path,
    ddl32: &MorphScene,
    from32: &Path,
    quick: bool,
    command: &str,
    files: &mut Vec<PathBuf>,
) -> Result<()> {
    use crate::chart::{largest_stable, StabilityLimit};
    // The 9-particle sphere of Figs 7.4–7.6 (R = 5.6) in a box of half-width 9 (margin 3.4 >
    // the layer's 2.5): soft spots of κ_N where the defects are.
    let s1: PfcScene = crate::scene::load(Path::new("stages/fig7_s1_n9.json"))?;
    stage1::run(
        &s1,
        &work.join("s1_n9"),
        &RunOptions {
            progress: false,
            ..Default::default()
        },
    )?;
    let from9 = work.join("s1_n9/defects.json");
    let vbs9: MorphScene = serde_json::from_value(json!({
        "name": "chart_vbs9", "particles": 9,
        "stiffness": {"kind": "vbs", "m_n": 3.0, "beta": 0.06},
        "m_a": 1.0, "tau": 0.1, "t_end": 1.0, "h": 0.6, "box_half_width": 9.0,
        "output_times": [], "record_every": 1,
        // As charted in docs/chart.md: without the VBS default density relaxation.
        "relax_time": 0.0
    }))?;

    // 1. Stability map: 10 steps at τ, stable = the run finishes (solves converge, φ and ρ
    //    stay bounded, no NaN); every failure must leave its checkpoint.
    let hs: Vec<f64> = if quick { vec![0.6] } else { vec![0.6, 0.5] };
    let steps = 10.0;
    let (lo, hi, ratio) = (1e-3, 10.0, 1.5);
    let mut map_rows = Vec::new();
    let mut series = Vec::new();
    for tension in ["implicit", "split"] {
        let mut pts = Vec::new();
        for &h in &hs {
            let mut probes_json = Vec::new();
            let (limit, _) = largest_stable(lo, hi, ratio, |tau| {
                let dir = work.join(format!("stab_{tension}_h{h}_tau{tau:.3e}"));
                let p = probe2(
                    &vbs9,
                    json!({"tension": tension, "h": h, "tau": tau, "t_end": steps * tau}),
                    &from9,
                    &dir,
                );
                let _ = std::fs::remove_dir_all(&dir);
                match p {
                    Ok(p) => {
                        probes_json.push(json!({"tau": tau, "probe": p.json()}));
                        p.ok
                    }
                    Err(e) => {
                        probes_json.push(json!({"tau": tau, "driver_error": e.to_string()}));
                        false
                    }
                }
            })?;
            // The failure that bounds the limit: the probe at the bracket's unstable τ.
            let bound = match limit {
                StabilityLimit::Bracketed { unstable, .. } => Some(unstable),
                StabilityLimit::Below { tau } => Some(tau),
                StabilityLimit::AtLeast { .. } => None,
            };
            let failure_at_limit = bound.and_then(|u| {
                probes_json
                    .iter()
                    .find(|p| p["tau"].as_f64() == Some(u))
                    .map(|p| json!({"tau": u, "error": p["probe"]["error"], "checkpoint_kept": p["probe"]["checkpoint_kept"]}))
            });
            let best = limit.largest_stable();
            if let Some(t) = best {
                pts.push((h, t));
            }
            println!("stability map: tension {tension}, h = {h}: {limit:?}");
            map_rows.push(
                json!({"tension": tension, "h": h, "limit": format!("{limit:?}"),
                "largest_stable_tau": best,
                "at_least": matches!(limit, StabilityLimit::AtLeast { .. }),
                "failure_at_limit": failure_at_limit, "probes": probes_json}),
            );
        }
        series.push(Series::new(
            format!("tension {tension}"),
            pts,
            Style::LineMarkers,
        ));
    }
    write_chart(
        out,
        "stage2_stability_map",
        &LinePlot {
            title: format!(
                "Stage two stability, VBS 9 (M_N = 3, β = 0.06, L = 9), {steps} steps, τ ∈ [{lo}, {hi}]"
            ),
            x_label: "grid spacing h (dimensionless)".into(),
            y_label: "largest τ that survives 10 steps (dimensionless)".into(),
            series,
            log_y: true,
            ..Default::default()
        },
        command,
        json!({"scene": serde_json::to_value(&vbs9)?, "steps": steps, "search": {"lo": lo, "hi": hi, "ratio": ratio},
               "criterion": "run of 10 steps finishes: phi and rho solves converge, no NaN, phi in [-1, 2], |rho| <= 10", "runs": map_rows}),
        files,
    )?;

    // 2. δκ_N → 0: DDL 32 (Fig 7.1 type, τ = 0.005, T = 0.1) and VBS 9 with M_N = 300
    //    (Fig 7.6 type, τ = 0.1, T = 1).
    let deltas_ddl: Vec<f64> = if quick {
        vec![1e-2, 1e-4, 1e-8]
    } else {
        vec![1.0, 1e-2, 1e-4, 1e-6, 1e-8]
    };
    let deltas_vbs: Vec<f64> = if quick {
        vec![1e-4, 1.0]
    } else {
        vec![1e-4, 1e-2, 0.1, 0.3, 1.0, 3.0]
    };
    let mut delta_rows = Vec::new();
    let mut ref_ddl: Option<crate::io::TriMeshData> = None;
    let ddl_base = merged(
        ddl32,
        json!({"t_end": 0.1, "output_times": [0.1], "record_every": 1}),
    )?;
    let mut margin_series = Vec::new();
    let mut reached_series = Vec::new();
    // The last field: whether the model's runs are compared with the DDL reference shape.
    for (label, base, from, deltas, t_end, is_ddl) in [
        (
            "DDL 32, M_N = 120",
            &ddl_base,
            from32,
            &deltas_ddl,
            0.1,
            true,
        ),
        (
            "VBS 9, M_N = 300",
            &merged(
                &vbs9,
                json!({"stiffness": {"kind": "vbs", "m_n": 300.0, "beta": 0.03}}),
            )?,
            from9.as_path(),
            &deltas_vbs,
            1.0,
            false,
        ),
    ] {
        let (mut pm, mut pr) = (Vec::new(), Vec::new());
        for &d in deltas.iter() {
            let mut stiff = serde_json::to_value(&base.stiffness)?;
            stiff["delta"] = json!(d);
            let dir = work.join(format!("delta_{}_{d:e}", base.name));
            let p = probe2(base, json!({"stiffness": stiff}), from, &dir)?;
            let mut row = p.json();
            row["model"] = json!(label);
            row["delta"] = json!(d);
            if is_ddl {
                if d == 1e-4 {
                    ref_ddl = p.surface.clone();
                }
                row["surface"] = json!(p.surface.is_some());
            }
            println!(
                "delta sweep {label}: δ = {d:e}: ok {} t {} margin {:?} GMRES {:.1}",
                p.ok, p.t_reached, p.min_margin, p.phi_iterations
            );
            if let Some(mm) = p.min_margin {
                pm.push((d, mm));
            }
            // Finished: 1; failed: the time of the failing step (never 0, so it shows on log y).
            let reached = if p.ok {
                1.0
            } else {
                (p.t_reached + base.tau) / t_end
            };
            pr.push((d, reached));
            // Only the DDL runs are compared with the DDL reference shape.
            let surface = p.surface.filter(|_| is_ddl);
            delta_rows.push((row, surface));
        }
        margin_series.push(Series::new(
            format!("{label}: min profile margin"),
            pm,
            Style::LineMarkers,
        ));
        reached_series.push(Series::new(
            format!("{label}: time of failure / T (1: finished)"),
            pr,
            Style::LineMarkers,
        ));
    }
    // Shape change against the default δκ_N = 1e-4 (DDL runs that finished).
    let mut rows_json = Vec::new();
    for (mut row, surf) in delta_rows {
        if let (Some(r), Some(s)) = (&ref_ddl, &surf) {
            row["hausdorff_to_delta_1e-4"] = json!(hausdorff(s, r)?);
        }
        rows_json.push(row);
    }
    let mut all = margin_series;
    all.extend(reached_series);
    let dmin = deltas_ddl
        .iter()
        .chain(&deltas_vbs)
        .cloned()
        .fold(f64::MAX, f64::min);
    let dmax = deltas_ddl
        .iter()
        .chain(&deltas_vbs)
        .cloned()
        .fold(0.0, f64::max);
    all.push(Series::new(
        "margin = 1: below, the profile is unstable",
        vec![(dmin, 1.0), (dmax, 1.0)],
        Style::Line,
    ));
    write_chart(
        out,
        "stage2_delta_sweep",
        &LinePlot {
            title: "δκ_N → 0: profile margin min κ_N/((2/3)κ²|σ⁻|) and how far the run gets".into(),
            x_label: "δκ_N (dimensionless)".into(),
            y_label: "margin / fraction of T (dimensionless)".into(),
            series: all,
            log_x: true,
            log_y: true,
            legend: crate::plot::LegendPos::BottomLeft,
            ..Default::default()
        },
        command,
        json!({"runs": rows_json, "margin": "min over the layer and the run of kappa_N / ((2/3) kappa^2 |sigma^-|); below 1 the interface profile is unstable"}),
        files,
    )?;

    // 3. ξ → 0 with the band cut at its default and moved to (nearly) the whole box.
    let combos: Vec<(f64, f64)> = if quick {
        vec![(1e-3, 1e-6), (1e-12, 1e-6)]
    } else {
        let mut v = Vec::new();
        for cut in [1e-3, 1e-12] {
            for xi in [1e-2, 1e-4, 1e-6, 1e-10] {
                v.push((cut, xi));
            }
        }
        v
    };
    let xi_base = merged(
        ddl32,
        json!({"t_end": 0.05, "output_times": [0.05], "record_every": 1}),
    )?;
    let default_dir = work.join("xi_default");
    let reference = probe2(&xi_base, json!({}), from32, &default_dir)?;
    let mut xi_rows = Vec::new();
    let mut by_cut: Vec<(f64, Vec<(f64, f64)>)> = Vec::new();
    for (cut, xi) in combos {
        let dir = work.join(format!("xi_cut{cut:e}_xi{xi:e}"));
        let p = probe2(&xi_base, json!({"band_cut": cut, "xi": xi}), from32, &dir)?;
        let mut row = p.json();
        row["band_cut"] = json!(cut);
        row["xi"] = json!(xi);
        if let (Some(a), Some(b)) = (&p.surface, &reference.surface) {
            row["hausdorff_to_default"] = json!(hausdorff(a, b)?);
        }
        println!(
            "xi sweep: cut {cut:e} xi {xi:e}: ok {} CG {:.1} GMRES {:.1}",
            p.ok, p.rho_iterations, p.phi_iterations
        );
        let pts: Vec<(f64, f64)> = if p.ok {
            vec![(xi, p.rho_iterations)]
        } else {
            vec![]
        };
        match by_cut.iter_mut().find(|(c, _)| *c == cut) {
            Some((_, v)) => v.extend(pts),
            None => by_cut.push((cut, pts)),
        }
        xi_rows.push(row);
    }
    write_chart(
        out,
        "stage2_xi_sweep",
        &LinePlot {
            title:
                "ξ → 0: CG iterations of the density step (DDL 32, h = 0.6, τ = 0.005, T = 0.05)"
                    .into(),
            x_label: "ξ (dimensionless)".into(),
            y_label: "CG iterations per step".into(),
            series: by_cut
                .into_iter()
                .map(|(cut, pts)| Series::new(format!("band cut {cut:e}"), pts, Style::LineMarkers))
                .collect(),
            log_x: true,
            log_y: true,
            ..Default::default()
        },
        command,
        json!({"default": reference.json(), "runs": xi_rows,
               "note": "failed runs have no CG point; see runs[].error"}),
        files,
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere(r: f64) -> crate::io::TriMeshData {
        let m = crate::mesh::SphereMesh::geodesic(8, r);
        crate::io::TriMeshData {
            points: m.vertices,
            triangles: m.triangles,
            point_data: vec![],
        }
    }

    #[test]
    fn margin_is_read_from_the_typed_error() {
        let bounds = Stage2Error::Evolution {
            err: MorphError::PhiBounds {
                step: 3,
                time: 0.3,
                lo: -1.5,
                hi: 2.5,
                margin: 3.25e-4,
            },
            checkpoint: String::new(),
        };
        assert_eq!(failing_margin(&bounds), Some(3.25e-4));
        // The message still quotes the margin for the user.
        assert!(bounds.to_string().contains("3.250e-4"), "{bounds}");
        let other = Stage2Error::Evolution {
            err: MorphError::BlowUp {
                step: 1,
                time: 0.1,
                what: "non-finite phase field".into(),
            },
            checkpoint: String::new(),
        };
        assert_eq!(failing_margin(&other), None);
    }

    #[test]
    fn hausdorff_of_concentric_spheres_is_the_radius_gap() {
        let d = hausdorff(&sphere(1.0), &sphere(1.1)).unwrap();
        // Vertices lie on the spheres and the flat triangles sit at most ~1 % inside them.
        assert!((d - 0.1).abs() < 0.012, "{d}");
        assert!(hausdorff(&sphere(1.0), &sphere(1.0)).unwrap() < 1e-12);
    }
}
