//! Stage-two speed against accuracy (`capsid chart --stage2`): the DDL 32-particle test scene
//! (R = 9.5, T = 0.1) on several grid spacings against the finest, and the saving from modelling
//! only what the scene needs (the ρ band, the box margin) against bigger models.
//!
//! Error measures: the symmetric Hausdorff distance between final isosurfaces (over the vertices
//! of each to the triangles of the other, parry3d point projection) and the asphericity error.

use crate::chart::write_chart;
use crate::plot::{LinePlot, Series, Style};
use crate::scene::PfcScene;
use crate::stage1::{self, RunOptions};
use crate::stage2::{self, MorphScene, Outcome, Stage2Options};
use anyhow::{Context, Result};
use parry3d_f64::math::Vector;
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::TriMesh;
use serde_json::json;
use std::path::{Path, PathBuf};

fn to_parry(m: &crate::io::TriMeshData) -> Result<TriMesh> {
    let v: Vec<Vector> = m
        .points
        .iter()
        .map(|p| Vector::new(p[0], p[1], p[2]))
        .collect();
    let t: Vec<[u32; 3]> = m
        .triangles
        .iter()
        .map(|t| [t[0] as u32, t[1] as u32, t[2] as u32])
        .collect();
    TriMesh::new(v, t).map_err(|e| anyhow::anyhow!("isosurface: {e:?}"))
}

/// Symmetric Hausdorff distance over the vertices of each mesh to the other mesh.
pub fn hausdorff(a: &crate::io::TriMeshData, b: &crate::io::TriMeshData) -> Result<f64> {
    let (ta, tb) = (to_parry(a)?, to_parry(b)?);
    let one = |pts: &[[f64; 3]], m: &TriMesh| {
        pts.iter()
            .map(|p| m.distance_to_local_point(Vector::new(p[0], p[1], p[2]), false))
            .fold(0.0, f64::max)
    };
    Ok(one(&a.points, &tb).max(one(&b.points, &ta)))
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
    let mut v = serde_json::to_value(base)?;
    for (k, x) in extra.as_object().expect("object") {
        v[k] = x.clone();
    }
    let sc: MorphScene = serde_json::from_value(v)?;
    let opts = Stage2Options {
        progress: false,
        ..Default::default()
    };
    let t0 = std::time::Instant::now();
    match stage2::run(&sc, from, dir, &opts) {
        Ok(Outcome::Finished(s)) => {
            let last = s.surfaces.last().context("no surface")?;
            Ok(Run {
                label: label.into(),
                wall: t0.elapsed().as_secs_f64(),
                asphericity: s.asphericity,
                surface: crate::io::read_vtu(&dir.join(&last.file))?,
                cells: s.grid_cells.iter().product(),
                error: None,
            })
        }
        Ok(Outcome::Stopped { .. }) => anyhow::bail!("unexpected stop"),
        Err(e) => Ok(Run {
            label: label.into(),
            wall: t0.elapsed().as_secs_f64(),
            asphericity: f64::NAN,
            surface: Default::default(),
            cells: 0,
            error: Some(e.to_string()),
        }),
    }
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
    anyhow::ensure!(
        reference.error.is_none(),
        "reference run failed: {:?}",
        reference.error
    );
    let mut rows = Vec::new();
    let mut pts_h = Vec::new();
    let mut pts_a = Vec::new();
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
    }
    // Modelling only what the scene needs, at h = 0.5: the default band and box against a band
    // covering (nearly) the whole box and a box with twice the margin.
    let mut model_rows = Vec::new();
    let default = run_one(
        "default (band 1e-3, L = 12.4)",
        &base,
        json!({"h": 0.5}),
        &from,
        &work.join("m_default"),
    )?;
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
            title: format!("Stage two, DDL 32 (R = 9.5, T = 0.1), reference h = {h_ref}"),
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
    Ok(files)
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
    fn hausdorff_of_concentric_spheres_is_the_radius_gap() {
        let d = hausdorff(&sphere(1.0), &sphere(1.1)).unwrap();
        // Vertices lie on the spheres and the flat triangles sit at most ~1 % inside them.
        assert!((d - 0.1).abs() < 0.012, "{d}");
        assert!(hausdorff(&sphere(1.0), &sphere(1.0)).unwrap() < 1e-12);
    }
}
