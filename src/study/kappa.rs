//! The interface-width limit (issue 11 part 4): stage-two runs of one scene at several κ (with
//! h = κ), read from `<kappa dir>/<family>_k<κ>/`, compared shape to shape.
//!
//! For each family (the scene name before `_k<κ>`), sorted by κ from large to small:
//!
//! - the final asphericity ⟨ΔR²⟩/R̄² of each run (its `summary.json`);
//! - between successive κ, the symmetric Hausdorff distance H of the final isosurfaces (the last
//!   surface of the run, which is the state at its end), absolute and over the stage-one radius R,
//!   and the relative asphericity change (a(κ_fine) − a(κ_coarse)) / a(κ_fine);
//! - the distance of the coarsest κ from the finest, and each asphericity relative to the finest;
//! - with three κ or more, the observed rate p of the last three: the p for which
//!   H₀₁ / H₁₂ = (κ₀ᵖ − κ₁ᵖ) / (κ₁ᵖ − κ₂ᵖ), the model H_ij = C |κ_iᵖ − κ_jᵖ| of a shape error
//!   C κᵖ (for a constant κ ratio r this is ln(H₀₁/H₁₂) / ln r). It is what the data show, not a
//!   proven order; with it, C κ₀ᵖ estimates the distance of the coarsest shape from the κ → 0
//!   limit.
//!
//! A directory without `summary.json` is an unfinished run when it holds a checkpoint or a run
//! lock (listed, not used) and an error otherwise.

use super::{plot_json, Result, StudyError};
use crate::figures::svg_to_png;
use crate::io::{read_vtu, write_atomic, write_json, TriMeshData, LOCK_FILE};
use crate::mesh::{norm, sub};
use crate::plot::{grid_svg, line_plot_svg, palette, LegendPos, LinePlot, Series, Style};
use crate::stage2::{centroid, MorphSummary, CHECKPOINT_FILE};
use serde::Serialize;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// One finished run of a κ sequence.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct KappaRun {
    pub family: String,
    pub scene_name: String,
    /// Its summary.json.
    pub summary: String,
    /// `scene.kappa` (interface width) and `grid_spacing` (h).
    pub kappa: f64,
    pub h: f64,
    /// Stage-one radius R.
    pub radius: f64,
    /// `scene.stiffness.kind` ("ddl", "vbs").
    pub model: String,
    pub grid_cells: [usize; 3],
    pub steps: usize,
    pub simulated_time: f64,
    pub wall_time_s: f64,
    /// "steady" or "t_end" (absent in older summaries).
    pub stop_reason: Option<String>,
    pub asphericity: f64,
    pub final_energies: crate::diffuse::evolution::Energies,
    pub particles_stage1: usize,
    pub particles_final: usize,
    pub defects_initial: usize,
    pub defects_final: usize,
    /// The final isosurface: file (in the run directory), time, vertices, vertex centroid.
    pub surface: String,
    pub surface_time: f64,
    pub surface_vertices: usize,
    pub surface_centroid: [f64; 3],
    #[serde(skip)]
    pub mesh: TriMeshData,
    #[serde(skip)]
    from_sha256: String,
}

/// Two successive κ of a family.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct KappaStep {
    pub kappa_coarse: f64,
    pub kappa_fine: f64,
    /// Symmetric Hausdorff distance of the final isosurfaces (grid units of the scene), and over R.
    pub hausdorff: f64,
    pub hausdorff_over_r: f64,
    /// Distance between the two surfaces' vertex centroids (a drift, part of `hausdorff`).
    pub centroid_offset: f64,
    pub asphericity_coarse: f64,
    pub asphericity_fine: f64,
    /// (a_fine − a_coarse) / a_fine.
    pub asphericity_rel_change: f64,
}

/// The observed rate of the last three κ of a family.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ObservedRate {
    /// The three κ, large to small.
    pub kappas: [f64; 3],
    /// p with H₀₁/H₁₂ = (κ₀ᵖ − κ₁ᵖ)/(κ₁ᵖ − κ₂ᵖ); `None` when no p in (0, 20] fits (the distances
    /// do not shrink as κ does).
    pub order: Option<f64>,
    /// C κ₀ᵖ: the distance of the κ₀ shape from the κ → 0 limit under that rate, and over R.
    pub extrapolated_error: Option<f64>,
    pub extrapolated_error_over_r: Option<f64>,
    pub note: String,
}

/// One κ sequence.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct KappaFamily {
    pub family: String,
    pub model: String,
    pub particles: usize,
    pub radius: f64,
    /// κ from large to small.
    pub runs: Vec<KappaRun>,
    pub steps: Vec<KappaStep>,
    /// The coarsest κ against the finest (the κ-error of the coarsest, as measured); `None` with
    /// one run.
    pub coarsest_to_finest: Option<KappaStep>,
    pub observed_rate: Option<ObservedRate>,
}

/// What [`kappa_study`] read and wrote.
#[derive(Clone, Debug)]
pub struct KappaReport {
    pub families: Vec<KappaFamily>,
    /// Run directories without summary.json but with a checkpoint or lock: not used.
    pub unfinished: Vec<String>,
    pub files: Vec<PathBuf>,
}

/// `name` = `<family>_k<κ>`: the family and κ; `None` without such a suffix.
pub fn split_name(name: &str) -> Option<(&str, f64)> {
    let i = name.rfind("_k")?;
    let k: f64 = name[i + 2..].parse().ok()?;
    (i > 0 && k.is_finite() && k > 0.0).then_some((&name[..i], k))
}

/// Reads one run directory's summary.json and final surface.
pub fn load_run(dir: &Path) -> Result<KappaRun> {
    let path = dir.join("summary.json");
    let shown = path.display().to_string();
    let s: MorphSummary = super::read_morph_summary(&path)?;
    let invalid = |msg: String| StudyError::Invalid {
        path: shown.clone(),
        msg,
    };
    if s.numerics_version != crate::stage2::NUMERICS_VERSION {
        return Err(invalid(format!(
            "made by numerics version {} (field `numerics_version`), this build is {}: rerun it (make study-kappa does)",
            s.numerics_version,
            crate::stage2::NUMERICS_VERSION
        )));
    }
    let (family, name_kappa) = split_name(&s.scene_name).ok_or_else(|| {
        invalid(format!(
            "scene_name {:?} does not end in _k<κ> (a κ-sequence scene is named <family>_k<κ>)",
            s.scene_name
        ))
    })?;
    let kappa = s.scene["kappa"]
        .as_f64()
        .ok_or_else(|| invalid("no number scene.kappa".into()))?;
    if (kappa - name_kappa).abs() > 1e-9 * kappa {
        return Err(invalid(format!(
            "scene.kappa = {kappa} but the name {:?} says κ = {name_kappa}",
            s.scene_name
        )));
    }
    let values = [s.grid_spacing, s.radius, s.asphericity];
    if !kappa.is_finite() || kappa <= 0.0 || values.iter().any(|v| !v.is_finite()) {
        return Err(invalid(format!(
            "non-finite or non-positive κ = {kappa}, grid_spacing = {}, radius = {}, asphericity = {}",
            s.grid_spacing, s.radius, s.asphericity
        )));
    }
    if (s.grid_spacing - kappa).abs() > 1e-9 * kappa {
        return Err(invalid(format!(
            "grid_spacing = {} but κ = {kappa}: the κ sequence keeps h = κ",
            s.grid_spacing
        )));
    }
    let last = s
        .surfaces
        .last()
        .ok_or_else(|| invalid("no surfaces: no final shape".into()))?;
    if (last.time - s.simulated_time).abs() > 1e-9 * s.simulated_time.abs().max(1.0) {
        return Err(invalid(format!(
            "the last surface ({}) is at t = {}, the run ended at t = {}: no final shape",
            last.file, last.time, s.simulated_time
        )));
    }
    let mesh = read_vtu(&dir.join(&last.file))?;
    if mesh.triangles.is_empty() {
        return Err(invalid(format!("the final surface {} is empty", last.file)));
    }
    Ok(KappaRun {
        family: family.to_string(),
        scene_name: s.scene_name.clone(),
        summary: shown,
        kappa,
        h: s.grid_spacing,
        radius: s.radius,
        model: s.scene["stiffness"]["kind"]
            .as_str()
            .unwrap_or("unknown")
            .to_string(),
        grid_cells: s.grid_cells,
        steps: s.steps,
        simulated_time: s.simulated_time,
        wall_time_s: s.wall_time_s,
        stop_reason: s.stop.as_ref().map(|st| st.reason.clone()),
        asphericity: s.asphericity,
        final_energies: s.final_energies,
        particles_stage1: s.particles_stage1,
        particles_final: s.particles_final,
        defects_initial: s.defects_initial,
        defects_final: s.defects_final,
        surface: last.file.clone(),
        surface_time: last.time,
        surface_vertices: mesh.points.len(),
        surface_centroid: centroid(mesh.points.iter().copied()),
        mesh,
        from_sha256: s.from_sha256,
    })
}

/// The finished runs under `dir` (its subdirectories) and the unfinished ones, by name.
pub fn load_runs(dir: &Path) -> Result<(Vec<KappaRun>, Vec<String>)> {
    let dirs = super::run_dirs(dir)?;
    let (mut runs, mut unfinished) = (Vec::new(), Vec::new());
    for d in &dirs {
        let unfinished_run = !d.join("summary.json").exists()
            && (d.join(CHECKPOINT_FILE).exists() || d.join(LOCK_FILE).exists());
        if unfinished_run {
            unfinished.push(d.display().to_string());
        } else {
            runs.push(load_run(d)?);
        }
    }
    Ok((runs, unfinished))
}

fn compare(a: &KappaRun, b: &KappaRun) -> Result<KappaStep> {
    let d =
        crate::stage2::outputs::hausdorff(&a.mesh, &b.mesh).map_err(|msg| StudyError::Invalid {
            path: format!("{} against {}", a.summary, b.summary),
            msg,
        })?;
    Ok(KappaStep {
        kappa_coarse: a.kappa,
        kappa_fine: b.kappa,
        hausdorff: d,
        hausdorff_over_r: d / a.radius,
        centroid_offset: norm(sub(a.surface_centroid, b.surface_centroid)),
        asphericity_coarse: a.asphericity,
        asphericity_fine: b.asphericity,
        asphericity_rel_change: (b.asphericity - a.asphericity) / b.asphericity,
    })
}

/// p in (0, 20] with (k0ᵖ − k1ᵖ)/(k1ᵖ − k2ᵖ) = ratio (k0 > k1 > k2 > 0), by bisection; the left
/// side rises with p (from ln(k0/k1)/ln(k1/k2) at p → 0), so the root is unique where it exists.
pub fn observed_order(k: [f64; 3], ratio: f64) -> Option<f64> {
    let f = |p: f64| (k[0].powf(p) - k[1].powf(p)) / (k[1].powf(p) - k[2].powf(p)) - ratio;
    let (mut lo, mut hi) = (1e-6, 20.0);
    if !(ratio.is_finite() && f(lo) < 0.0 && f(hi) > 0.0) {
        return None;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(0.5 * (lo + hi))
}

fn rate(runs: &[KappaRun], steps: &[KappaStep]) -> Option<ObservedRate> {
    let n = runs.len();
    if n < 3 {
        return None;
    }
    let k = [runs[n - 3].kappa, runs[n - 2].kappa, runs[n - 1].kappa];
    let (h01, h12) = (steps[n - 3].hausdorff, steps[n - 2].hausdorff);
    let order = observed_order(k, h01 / h12);
    let c = order.map(|p| h01 / (k[0].powf(p) - k[1].powf(p)));
    let err = order.zip(c).map(|(p, c)| c * k[0].powf(p));
    Some(ObservedRate {
        kappas: k,
        order,
        extrapolated_error: err,
        extrapolated_error_over_r: err.map(|e| e / runs[0].radius),
        note: match order {
            Some(_) => "observed from three κ under H_ij = C |κ_i^p − κ_j^p|; not a proven order"
                .into(),
            None => format!(
                "H = {h01:.4e} then {h12:.4e}: no p in (0, 20] fits (the distance does not shrink with κ as a power)"
            ),
        },
    })
}

/// Groups runs into families (sorted by name; runs by κ descending) and compares them.
pub fn families(runs: Vec<KappaRun>) -> Result<Vec<KappaFamily>> {
    let mut names: Vec<String> = runs.iter().map(|r| r.family.clone()).collect();
    names.sort();
    names.dedup();
    let mut out = Vec::new();
    for name in names {
        let mut rs: Vec<KappaRun> = runs.iter().filter(|r| r.family == name).cloned().collect();
        rs.sort_by(|a, b| b.kappa.total_cmp(&a.kappa));
        for w in rs.windows(2) {
            let same = |what: &str, ok: bool| {
                if ok {
                    Ok(())
                } else {
                    Err(StudyError::Invalid {
                        path: w[1].summary.clone(),
                        msg: format!("{what} differs from {} (same family {name})", w[0].summary),
                    })
                }
            };
            if (w[0].kappa - w[1].kappa).abs() <= 1e-12 * w[0].kappa {
                return Err(StudyError::Invalid {
                    path: w[1].summary.clone(),
                    msg: format!(
                        "κ = {} repeats {} (same family {name})",
                        w[1].kappa, w[0].summary
                    ),
                });
            }
            same(
                "the stage-one artifact (from_sha256)",
                w[0].from_sha256 == w[1].from_sha256,
            )?;
            same("the stiffness model", w[0].model == w[1].model)?;
        }
        let steps = rs
            .windows(2)
            .map(|w| compare(&w[0], &w[1]))
            .collect::<Result<Vec<_>>>()?;
        let coarsest_to_finest = match rs.len() {
            0 | 1 => None,
            2 => Some(steps[0].clone()),
            n => Some(compare(&rs[0], &rs[n - 1])?),
        };
        let observed_rate = rate(&rs, &steps);
        out.push(KappaFamily {
            family: name,
            model: rs[0].model.clone(),
            particles: rs[0].particles_stage1,
            radius: rs[0].radius,
            runs: rs,
            steps,
            coarsest_to_finest,
            observed_rate,
        });
    }
    Ok(out)
}

fn family_label(f: &KappaFamily) -> String {
    format!(
        "{} ({}, N = {}, R = {:.3})",
        f.family,
        f.model.to_uppercase(),
        f.particles,
        f.radius
    )
}

const X_LABEL: &str = "interface width κ (= h), dimensionless";

fn plots(fams: &[KappaFamily]) -> [LinePlot; 3] {
    let coloured = |mut s: Series, i: usize| {
        s.color = Some(palette(i).into());
        s
    };
    let mut asph = Vec::new();
    let mut haus = Vec::new();
    let mut rel = Vec::new();
    for (i, f) in fams.iter().enumerate() {
        let pts = f.runs.iter().map(|r| (r.kappa, r.asphericity)).collect();
        asph.push(coloured(
            Series::new(family_label(f), pts, Style::LineMarkers),
            i,
        ));
        let a_min = f.runs.last().map_or(f64::NAN, |r| r.asphericity);
        let pts = f
            .runs
            .iter()
            .map(|r| (r.kappa, (r.asphericity - a_min) / a_min))
            .collect();
        rel.push(coloured(
            Series::new(
                format!(
                    "{}: relative to κ = {}",
                    f.family,
                    f.runs[f.runs.len() - 1].kappa
                ),
                pts,
                Style::LineMarkers,
            ),
            i,
        ));
        let pts = f
            .steps
            .iter()
            .map(|s| (s.kappa_coarse, s.hausdorff_over_r))
            .collect();
        haus.push(coloured(
            Series::new(
                format!("{}: H(κ, next smaller κ)/R", f.family),
                pts,
                Style::LineMarkers,
            ),
            i,
        ));
        if f.runs.len() > 2 {
            let c = f.coarsest_to_finest.as_ref().expect("more than one run");
            haus.push(coloured(
                Series::new(
                    format!(
                        "{}: H(κ = {}, smallest κ = {})/R",
                        f.family, c.kappa_coarse, c.kappa_fine
                    ),
                    vec![(c.kappa_coarse, c.hausdorff_over_r)],
                    Style::Markers,
                ),
                i,
            ));
        }
    }
    haus.retain(|s| !s.points.is_empty());
    // One κ range for both panels, so that the points line up.
    let ks = fams.iter().flat_map(|f| f.runs.iter().map(|r| r.kappa));
    let (lo, hi) = ks.fold((f64::INFINITY, 0.0f64), |(lo, hi), k| {
        (lo.min(k), hi.max(k))
    });
    let x_range = Some((
        (lo * 0.85 * 20.0).floor() / 20.0,
        (hi * 1.08 * 20.0).ceil() / 20.0,
    ));
    let haus_title = if haus.is_empty() {
        "Hausdorff distance between successive κ: no family has two finished κ yet"
    } else {
        "Final shapes: Hausdorff distance between successive κ"
    };
    // One panel of the figure: κ on x, the layout shared.
    let panel = |title: &str, y_label: &str, series, log_y| LinePlot {
        title: title.into(),
        x_label: X_LABEL.into(),
        y_label: y_label.into(),
        series,
        log_y,
        x_range,
        width: 980.0,
        height: 420.0,
        legend: LegendPos::Outside,
        ..LinePlot::default()
    };
    [
        panel(
            "Final asphericity against the interface width",
            "asphericity ⟨ΔR²⟩/R̄² (dimensionless)",
            asph,
            true,
        ),
        panel(
            haus_title,
            "Hausdorff distance / stage-one radius R (dimensionless)",
            haus,
            true,
        ),
        panel(
            "Final asphericity relative to the smallest κ of each family",
            "(a(κ) − a(κ_min)) / a(κ_min), a = ⟨ΔR²⟩/R̄² (dimensionless)",
            rel,
            false,
        ),
    ]
}

/// Reads the runs under `kappa_dir`, writes `study_kappa.{svg,png,json}` into `out`.
pub fn kappa_study(kappa_dir: &Path, out: &Path, command: &str) -> Result<KappaReport> {
    let (runs, unfinished) = load_runs(kappa_dir)?;
    if runs.is_empty() {
        return Err(StudyError::NoKappaRuns {
            dir: kappa_dir.display().to_string(),
            unfinished: unfinished.len(),
        });
    }
    let fams = families(runs)?;
    let [pa, ph, pr] = plots(&fams);
    let svg = grid_svg(
        &[line_plot_svg(&pa), line_plot_svg(&ph), line_plot_svg(&pr)],
        1,
        pa.width,
        pa.height,
        "Stage two: the interface-width limit (final shapes at κ = h)",
    );
    let mut files = Vec::new();
    let f = out.join("study_kappa.svg");
    write_atomic(&f, svg.as_bytes())?;
    files.push(f);
    let f = out.join("study_kappa.png");
    write_atomic(&f, &svg_to_png(&svg)?)?;
    files.push(f);
    let figures: Vec<Value> = vec![
        plot_json("study_kappa", &pa),
        plot_json("study_kappa", &ph),
        plot_json("study_kappa", &pr),
    ];
    let f = out.join("study_kappa.json");
    write_json(
        &f,
        &json!({
            "command": command,
            "data": kappa_dir.display().to_string(),
            "hausdorff": "symmetric, over the vertices of each final isosurface to the triangles of the other; absolute in the scene's length unit, and over the stage-one radius R",
            "asphericity_rel_change": "(a(κ_fine) − a(κ_coarse)) / a(κ_fine)",
            "observed_rate": "p with H01/H12 = (κ0^p − κ1^p)/(κ1^p − κ2^p) over the last three κ; an observed rate, not a proven order",
            "families": fams,
            "unfinished": unfinished,
            "figures": figures,
        }),
    )?;
    files.push(f);
    Ok(KappaReport {
        families: fams,
        unfinished,
        files,
    })
}
