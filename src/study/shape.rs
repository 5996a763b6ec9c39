//! Asphericity against N, both stiffness models (issue 11 part 3): stage-two runs of the DDL and
//! VBS models on stage-one states at R*(N), read from `<shape dir>/<run>/`, to see whether the
//! final shape grows more faceted with N.
//!
//! Each run directory with a `summary.json` is one run: model, δκ_N (VBS), M_N, τ, N, the final
//! asphericity ⟨ΔR²⟩/R̄², how it stopped (a steady state, or `t_end` without one), and its last
//! surface. Runs are grouped into series by (model, δκ_N, τ); τ is named in the label only where
//! a model has runs at more than one τ. A directory without `summary.json`, or whose summary has
//! no stop record or no final surface, is skipped and listed with the reason; a run that lost or
//! gained particles (stage one, the start of stage two and its end do not agree) is listed and
//! left out of the curves. A summary that does
//! not parse, or two runs of one (model, δκ_N, τ, N), is an error naming the files.
//!
//! The reference is the flat regular icosahedron, its faces subdivided flat (not projected), under
//! the same estimator ([`crate::stage2::outputs::asphericity`]) the runs use.
//!
//! Writes `study_shape.{svg,png}` (asphericity against N, log-log), `study_shape_delta.{svg,png}`
//! where one (model, τ, N) has runs at several δκ_N, `study_shapes.{svg,png}` (the final surfaces,
//! one row per series) and `study_shape.json`.

use super::{least_squares, plot_json, Result, StudyError};
use crate::diffuse::isosurface::SurfaceMesh;
use crate::figures::{final_shape_panel, grid_png, SHAPE_PANEL};
use crate::io::{read_vtu, write_atomic, write_json, TriMeshData, LOCK_FILE};
use crate::plot::{grid_svg, line_plot_svg, palette, LegendPos, LinePlot, Series, Style};
use crate::rstar::RstarResult;
use crate::stage2::particles::Particle3;
use crate::stage2::{Measure, MorphSummary, Steady, CHECKPOINT_FILE};
use serde::Serialize;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Subdivision level of the reference icosahedron: each face into 4^k flat triangles. The
/// centroid quadrature of the estimator converges as the square of the triangle size (the change
/// per level falls by 4); at this level the change from the level before is below 1e-6.
pub const ICOSAHEDRON_LEVEL: usize = 8;

/// The regular icosahedron (unit circumradius) with each face cut into 4^`level` flat triangles
/// by repeated midpoint subdivision; `project` moves the vertices onto the unit sphere instead
/// (a geodesic sphere, the round control).
pub fn subdivided_icosahedron(level: usize, project: bool) -> SurfaceMesh {
    let (mut v, mut t) = crate::mesh::icosahedron();
    for _ in 0..level {
        let mut mid = std::collections::HashMap::new();
        let mut next = Vec::with_capacity(4 * t.len());
        let mut half = |a: usize, b: usize, v: &mut Vec<[f64; 3]>| -> usize {
            *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                let (p, q) = (v[a], v[b]);
                v.push([
                    0.5 * (p[0] + q[0]),
                    0.5 * (p[1] + q[1]),
                    0.5 * (p[2] + q[2]),
                ]);
                v.len() - 1
            })
        };
        for &[a, b, c] in &t {
            let (ab, bc, ca) = (half(a, b, &mut v), half(b, c, &mut v), half(c, a, &mut v));
            next.extend([[a, ab, ca], [ab, b, bc], [ca, bc, c], [ab, bc, ca]]);
        }
        t = next;
    }
    if project {
        v = v.into_iter().map(crate::mesh::normalize).collect();
    }
    SurfaceMesh {
        vertices: v,
        triangles: t,
        point_data: vec![],
    }
}

/// ⟨ΔR²⟩/R̄² of the flat regular icosahedron, by the runs' estimator.
pub fn icosahedron_asphericity() -> f64 {
    crate::stage2::outputs::asphericity(&subdivided_icosahedron(ICOSAHEDRON_LEVEL, false))
}

/// One finished run.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ShapeRun {
    /// The run directory's name.
    pub name: String,
    pub summary: String,
    pub scene_name: String,
    /// "ddl" or "vbs".
    pub model: String,
    /// `scene.stiffness.delta` for VBS; `None` for DDL.
    pub delta: Option<f64>,
    pub m_n: f64,
    pub tau: f64,
    /// The series it belongs to ([`ShapeSeries::label`]).
    pub series: String,
    /// particles_final (the N of the curves).
    pub n: usize,
    /// Particles of the stage-one artifact.
    pub particles_stage1: usize,
    pub particles_initial: usize,
    pub particles_final: usize,
    /// particles_stage1, particles_initial and particles_final differ: left out of the curves.
    pub lost_particles: bool,
    pub defects_final: usize,
    pub asphericity: f64,
    /// Stopped at a steady state (else it reached `t_end` without one).
    pub steady: bool,
    /// Whether the scene had a steady-state criterion at all.
    pub steady_criterion: bool,
    /// How its criterion measured the change over the window (absent without a criterion).
    pub steady_measure: Option<Measure>,
    pub stop_reason: String,
    pub simulated_time: f64,
    pub steps: usize,
    pub wall_time_s: f64,
    /// Stage-one radius.
    pub radius: f64,
    /// The stage-one artifact.
    pub from: String,
    /// The last surface (in the run directory) and its time.
    pub surface: String,
    pub surface_time: f64,
    #[serde(skip)]
    pub dir: PathBuf,
    #[serde(skip)]
    pub final_particles: Vec<Particle3>,
}

/// A run directory not used, and why.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Skipped {
    pub dir: String,
    pub reason: String,
}

/// One plotted point.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ShapePoint {
    pub n: usize,
    pub asphericity: f64,
    pub steady: bool,
    pub simulated_time: f64,
    pub run: String,
}

/// ln a = intercept + slope ln N over the steady points of a series.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct PowerFit {
    pub slope: f64,
    /// Natural log.
    pub intercept: f64,
    pub r2: f64,
    pub points: usize,
    pub n_min: usize,
    pub n_max: usize,
}

/// The runs of one (model, δκ_N, τ), by N.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct ShapeSeries {
    pub label: String,
    pub model: String,
    pub delta: Option<f64>,
    pub tau: f64,
    pub points: Vec<ShapePoint>,
    /// With three steady points or more (positive asphericity).
    pub fit: Option<PowerFit>,
}

/// What [`shape_study`] read and wrote.
#[derive(Clone, Debug)]
pub struct ShapeReport {
    pub runs: Vec<ShapeRun>,
    pub series: Vec<ShapeSeries>,
    pub skipped: Vec<Skipped>,
    pub icosahedron: f64,
    pub files: Vec<PathBuf>,
}

/// Why `dir` (with no summary.json) is not a finished run.
fn unfinished_reason(dir: &Path) -> String {
    // `make study-shape` logs a run to <dir>.log: a failed run's error line says why.
    let log = PathBuf::from(format!("{}.log", dir.display()));
    let failed = std::fs::read_to_string(&log).ok().and_then(|t| {
        t.lines()
            .find_map(|l| {
                l.strip_prefix("error:")
                    .or_else(|| l.strip_prefix("Error:"))
            })
            .map(|l| l.trim().to_string())
    });
    if let Some(why) = failed {
        format!("no summary.json; failed ({}): {why}", log.display())
    } else if dir.join(CHECKPOINT_FILE).exists() {
        format!("no summary.json, a {CHECKPOINT_FILE}: unfinished (resume it)")
    } else if dir.join(LOCK_FILE).exists() {
        format!("no summary.json, a lock file {LOCK_FILE}: running, or stopped before its first checkpoint")
    } else {
        "no summary.json: not run, or failed before its first checkpoint (see its log)".into()
    }
}

/// Reads one run directory: `Ok(Err(reason))` when it is to be skipped.
pub fn load_run(dir: &Path) -> Result<std::result::Result<ShapeRun, String>> {
    let path = dir.join("summary.json");
    if !path.exists() {
        return Ok(Err(unfinished_reason(dir)));
    }
    let shown = path.display().to_string();
    let s: MorphSummary = super::read_morph_summary(&path)?;
    let invalid = |msg: String| StudyError::Invalid {
        path: shown.clone(),
        msg,
    };
    if s.numerics_version != crate::stage2::NUMERICS_VERSION {
        return Ok(Err(format!(
            "made by numerics version {} (field `numerics_version`), this build is {}: rerun it",
            s.numerics_version,
            crate::stage2::NUMERICS_VERSION
        )));
    }
    let Some(stop) = &s.stop else {
        return Ok(Err(
            "summary.json has no `stop` record (an older build): steady or t_end is not known"
                .into(),
        ));
    };
    let steady = match stop.reason.as_str() {
        "steady" => true,
        "t_end" => false,
        r => {
            return Err(invalid(format!(
                "field `stop.reason` = {r:?} (expected \"steady\" or \"t_end\")"
            )))
        }
    };
    // The scene's criterion read as stage two reads it (its defaults included).
    let steady_measure = match &s.scene["steady"] {
        Value::Null => None,
        v => Some(
            serde_json::from_value::<Steady>(v.clone())
                .map_err(|e| invalid(format!("field `scene.steady`: {e}")))?
                .measure,
        ),
    };
    let st = &s.scene["stiffness"];
    let model = st["kind"]
        .as_str()
        .filter(|k| matches!(*k, "ddl" | "vbs"))
        .ok_or_else(|| {
            invalid(format!(
                "field `scene.stiffness.kind` = {}: expected \"ddl\" or \"vbs\"",
                st["kind"]
            ))
        })?
        .to_string();
    let num = |v: &Value, field: &str, ok: fn(f64) -> bool| {
        v.as_f64()
            .filter(|x| x.is_finite() && ok(*x))
            .ok_or_else(|| {
                invalid(format!(
                    "field `{field}` = {v}: expected a finite number of the right sign"
                ))
            })
    };
    let delta = match model.as_str() {
        "vbs" => Some(num(&st["delta"], "scene.stiffness.delta", |x| x > 0.0)?),
        _ => None,
    };
    let m_n = num(&st["m_n"], "scene.stiffness.m_n", |x| x >= 0.0)?;
    let tau = num(&s.scene["tau"], "scene.tau", |x| x > 0.0)?;
    num(&json!(s.asphericity), "asphericity", |x| x >= 0.0)?;
    num(&json!(s.radius), "radius", |x| x > 0.0)?;
    // Runs from a build that wrote no surface at t_end (unless it was an output time) have no
    // final shape: skipped, not refused, so that one such run does not stop the study.
    let Some(last) = s.surfaces.last() else {
        return Ok(Err(
            "field `surfaces` is empty: no final shape (rerun it)".into()
        ));
    };
    if (last.time - s.simulated_time).abs() > 1e-9 * s.simulated_time.abs().max(1.0) {
        return Ok(Err(format!(
            "the last surface ({}) is at t = {}, the run ended at t = {}: no final shape (rerun it)",
            last.file, last.time, s.simulated_time
        )));
    }
    let name = dir
        .file_name()
        .map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into());
    Ok(Ok(ShapeRun {
        name,
        summary: shown,
        scene_name: s.scene_name.clone(),
        model,
        delta,
        m_n,
        tau,
        series: String::new(),
        n: s.particles_final,
        particles_initial: s.particles_initial,
        particles_final: s.particles_final,
        lost_particles: s.particles_final != s.particles_initial
            || s.particles_initial != s.particles_stage1,
        particles_stage1: s.particles_stage1,
        defects_final: s.defects_final,
        asphericity: s.asphericity,
        steady,
        steady_criterion: steady_measure.is_some(),
        steady_measure,
        stop_reason: stop.reason.clone(),
        simulated_time: s.simulated_time,
        steps: s.steps,
        wall_time_s: s.wall_time_s,
        radius: s.radius,
        from: s.from.clone(),
        surface: last.file.clone(),
        surface_time: last.time,
        dir: dir.to_path_buf(),
        final_particles: s.final_particles.clone(),
    }))
}

/// The runs under `dir` (its subdirectories, by name) and the skipped directories.
pub fn load_runs(dir: &Path) -> Result<(Vec<ShapeRun>, Vec<Skipped>)> {
    let dirs = super::run_dirs(dir)?;
    let (mut runs, mut skipped) = (Vec::new(), Vec::new());
    for d in &dirs {
        match load_run(d)? {
            Ok(r) => runs.push(r),
            Err(reason) => skipped.push(Skipped {
                dir: d.display().to_string(),
                reason,
            }),
        }
    }
    Ok((runs, skipped))
}

fn same(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-12 * a.abs().max(b.abs())
}

fn same_delta(a: Option<f64>, b: Option<f64>) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => same(a, b),
        (None, None) => true,
        _ => false,
    }
}

/// The series label of (model, δκ_N, τ); τ is named when `name_tau`.
fn label(model: &str, delta: Option<f64>, tau: f64, name_tau: bool) -> String {
    let mut l = match delta {
        Some(d) => format!("{} δκ_N = {d}", model.to_uppercase()),
        None => model.to_uppercase(),
    };
    if name_tau {
        l.push_str(&format!(", τ = {tau}"));
    }
    l
}

/// Refuses two runs of one (model, δκ_N, τ, N) (N: the particles they started with), groups the
/// others into series (DDL first, then VBS by δκ_N from large to small, then τ) and fits them.
/// Sets each run's `series`.
pub fn group(runs: &mut [ShapeRun]) -> Result<Vec<ShapeSeries>> {
    for (i, a) in runs.iter().enumerate() {
        for b in &runs[i + 1..] {
            if a.model == b.model
                && same_delta(a.delta, b.delta)
                && same(a.tau, b.tau)
                && a.particles_initial == b.particles_initial
            {
                return Err(StudyError::Invalid {
                    path: b.summary.clone(),
                    msg: format!(
                        "a second run of {}, N = {}: {} is the first (one run per model, δκ_N, τ and N)",
                        label(&a.model, a.delta, a.tau, true),
                        a.particles_initial,
                        a.summary
                    ),
                });
            }
        }
    }
    let mut keys: Vec<(String, Option<f64>, f64)> = Vec::new();
    for r in runs.iter() {
        if !keys
            .iter()
            .any(|k| k.0 == r.model && same_delta(k.1, r.delta) && same(k.2, r.tau))
        {
            keys.push((r.model.clone(), r.delta, r.tau));
        }
    }
    keys.sort_by(|a, b| {
        a.0.cmp(&b.0)
            .then(
                b.1.unwrap_or(f64::INFINITY)
                    .total_cmp(&a.1.unwrap_or(f64::INFINITY)),
            )
            .then(a.2.total_cmp(&b.2))
    });
    let many_tau = |model: &str| {
        let mut taus: Vec<f64> = keys.iter().filter(|k| k.0 == model).map(|k| k.2).collect();
        taus.sort_by(f64::total_cmp);
        taus.dedup_by(|a, b| same(*a, *b));
        taus.len() > 1
    };
    let mut out = Vec::new();
    for (model, delta, tau) in &keys {
        let l = label(model, *delta, *tau, many_tau(model));
        let mut pts = Vec::new();
        for r in runs.iter_mut() {
            if r.model == *model && same_delta(r.delta, *delta) && same(r.tau, *tau) {
                r.series = l.clone();
                if !r.lost_particles {
                    pts.push(ShapePoint {
                        n: r.n,
                        asphericity: r.asphericity,
                        steady: r.steady,
                        simulated_time: r.simulated_time,
                        run: r.name.clone(),
                    });
                }
            }
        }
        pts.sort_by_key(|p| p.n);
        let fit = power_fit(&pts);
        out.push(ShapeSeries {
            label: l,
            model: model.clone(),
            delta: *delta,
            tau: *tau,
            points: pts,
            fit,
        });
    }
    Ok(out)
}

/// The log-log least-squares line through the steady points with a > 0; three or more.
pub fn power_fit(pts: &[ShapePoint]) -> Option<PowerFit> {
    let use_: Vec<&ShapePoint> = pts
        .iter()
        .filter(|p| p.steady && p.asphericity > 0.0)
        .collect();
    if use_.len() < 3 {
        return None;
    }
    let x: Vec<f64> = use_.iter().map(|p| (p.n as f64).ln()).collect();
    let y: Vec<f64> = use_.iter().map(|p| p.asphericity.ln()).collect();
    let f = least_squares(&x, &y)?;
    Some(PowerFit {
        slope: f.b,
        intercept: f.a,
        r2: f.r2,
        points: f.n,
        n_min: use_.iter().map(|p| p.n).min()?,
        n_max: use_.iter().map(|p| p.n).max()?,
    })
}

const OPEN_LABEL: &str = "open marker: reached t_end without a steady state";
const ICO_LABEL: &str = "regular icosahedron";
const Y_LABEL: &str = "asphericity ⟨ΔR²⟩/R̄² (dimensionless)";

/// A series' line and filled markers through every point, its unsteady points hollow on top.
fn drawn(
    label: String,
    pts: Vec<(f64, f64, bool)>,
    i: usize,
    out: &mut Vec<Series>,
    any_open: &mut bool,
) {
    let colour = Some(palette(i).to_string());
    let open: Vec<(f64, f64)> = pts.iter().filter(|p| !p.2).map(|p| (p.0, p.1)).collect();
    *any_open |= !open.is_empty();
    out.push(Series {
        label,
        points: pts.iter().map(|p| (p.0, p.1)).collect(),
        style: Style::LineMarkers,
        color: colour.clone(),
        shape: Some(i),
        ..Series::default()
    });
    out.push(Series {
        label: String::new(),
        points: open,
        style: Style::Markers,
        color: colour,
        shape: Some(i),
        open: true,
        ..Series::default()
    });
}

fn legend_extras(series: &mut Vec<Series>, any_open: bool, x: (f64, f64), ico: f64) {
    series.push(Series {
        label: format!("{ICO_LABEL} ({ico:.4e})"),
        points: vec![(x.0, ico), (x.1, ico)],
        style: Style::Line,
        color: Some("#555555".into()),
        dashed: true,
        ..Series::default()
    });
    if any_open {
        series.push(Series {
            label: OPEN_LABEL.into(),
            points: vec![],
            style: Style::Markers,
            color: Some("#555555".into()),
            shape: Some(0),
            open: true,
            ..Series::default()
        });
    }
}

/// The x range of a log axis over `xs`, widened by a little so end points are not on the frame.
fn log_span(xs: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = xs.fold((f64::INFINITY, 0.0f64), |(lo, hi), x| {
        (lo.min(x), hi.max(x))
    });
    (lo / 1.25, hi * 1.25)
}

fn n_plot(series: &[ShapeSeries], ico: f64) -> LinePlot {
    let mut out = Vec::new();
    let mut any_open = false;
    for (i, s) in series.iter().enumerate() {
        let label = match &s.fit {
            Some(f) => format!(
                "{}: slope {:.3} (R² = {:.3}, N = {}–{})",
                s.label, f.slope, f.r2, f.n_min, f.n_max
            ),
            None => s.label.clone(),
        };
        let pts = s
            .points
            .iter()
            .map(|p| (p.n as f64, p.asphericity, p.steady))
            .collect();
        drawn(label, pts, i, &mut out, &mut any_open);
    }
    let x = log_span(
        series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.n as f64)),
    );
    legend_extras(&mut out, any_open, x, ico);
    LinePlot {
        title: "Stage two: final asphericity against the particle number N (states at R*(N))"
            .into(),
        x_label: "particles N".into(),
        y_label: Y_LABEL.into(),
        series: out,
        log_x: true,
        log_y: true,
        width: 1060.0,
        height: 480.0,
        legend: LegendPos::Outside,
        ..LinePlot::default()
    }
}

/// A δκ_N sweep: the runs of one (model, τ, N) at two δκ_N or more.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct DeltaSweep {
    pub label: String,
    pub model: String,
    pub tau: f64,
    pub n: usize,
    /// (δκ_N, asphericity, steady), δκ_N increasing.
    pub points: Vec<(f64, f64, bool)>,
}

/// The δκ_N sweeps among the runs that kept their particles.
pub fn delta_sweeps(runs: &[ShapeRun]) -> Vec<DeltaSweep> {
    let mut out: Vec<DeltaSweep> = Vec::new();
    for r in runs.iter().filter(|r| !r.lost_particles) {
        let Some(d) = r.delta else { continue };
        let i = match out
            .iter()
            .position(|s| s.model == r.model && same(s.tau, r.tau) && s.n == r.n)
        {
            Some(i) => i,
            None => {
                out.push(DeltaSweep {
                    label: String::new(),
                    model: r.model.clone(),
                    tau: r.tau,
                    n: r.n,
                    points: vec![],
                });
                out.len() - 1
            }
        };
        out[i].points.push((d, r.asphericity, r.steady));
    }
    out.retain(|s| s.points.len() > 1);
    let many_tau = |model: &str| {
        runs.iter()
            .filter(|r| r.model == model)
            .any(|r| !same(r.tau, runs.iter().find(|q| q.model == model).unwrap().tau))
    };
    for s in &mut out {
        s.points.sort_by(|a, b| a.0.total_cmp(&b.0));
        s.label = format!("{}, N = {}", s.model.to_uppercase(), s.n);
        if many_tau(&s.model) {
            s.label.push_str(&format!(", τ = {}", s.tau));
        }
    }
    out.sort_by(|a, b| a.model.cmp(&b.model).then(a.n.cmp(&b.n)));
    out
}

fn delta_plot(sweeps: &[DeltaSweep], ico: f64) -> LinePlot {
    let mut out = Vec::new();
    let mut any_open = false;
    for (i, s) in sweeps.iter().enumerate() {
        drawn(
            s.label.clone(),
            s.points.clone(),
            i,
            &mut out,
            &mut any_open,
        );
    }
    let x = log_span(sweeps.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
    legend_extras(&mut out, any_open, x, ico);
    LinePlot {
        title: "Stage two: final asphericity against the stiffness floor δκ_N at fixed N".into(),
        x_label: "stiffness floor δκ_N (dimensionless)".into(),
        y_label: Y_LABEL.into(),
        series: out,
        log_x: true,
        log_y: true,
        width: 1000.0,
        height: 460.0,
        legend: LegendPos::Outside,
        ..LinePlot::default()
    }
}

/// The final surfaces: one row per series, one panel per N (increasing), blank cells after a
/// short row so that columns line up.
fn shapes_panels(runs: &[ShapeRun], series: &[ShapeSeries]) -> Result<(Vec<String>, usize)> {
    let cols = series.iter().map(|s| s.points.len()).max().unwrap_or(0);
    let (w, h) = SHAPE_PANEL;
    let blank =
        format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\"></svg>");
    let mut panels = Vec::new();
    for s in series {
        for p in &s.points {
            let r = runs
                .iter()
                .find(|r| r.name == p.run)
                .expect("a plotted point comes from a run");
            let mesh: TriMeshData = read_vtu(&r.dir.join(&r.surface))?;
            if mesh.triangles.is_empty() {
                return Err(StudyError::Invalid {
                    path: r.dir.join(&r.surface).display().to_string(),
                    msg: "the final surface is empty".into(),
                });
            }
            let title = format!(
                "{}, N = {}, asphericity {:.3e}{}",
                s.label,
                p.n,
                p.asphericity,
                if p.steady { "" } else { " (t_end, not steady)" }
            );
            panels.push(final_shape_panel(&mesh, &r.final_particles, &title));
        }
        for _ in s.points.len()..cols {
            panels.push(blank.clone());
        }
    }
    Ok((panels, cols))
}

fn save_plot(out: &Path, name: &str, p: &LinePlot, files: &mut Vec<PathBuf>) -> Result<()> {
    let svg = line_plot_svg(p);
    let f = out.join(format!("{name}.svg"));
    write_atomic(&f, svg.as_bytes())?;
    files.push(f);
    let f = out.join(format!("{name}.png"));
    write_atomic(&f, &crate::figures::svg_to_png(&svg)?)?;
    files.push(f);
    Ok(())
}

/// Reads the runs under `shape_dir`, writes `study_shape*.{svg,png}`, `study_shapes.{svg,png}`
/// and `study_shape.json` into `out`.
pub fn shape_study(shape_dir: &Path, out: &Path, command: &str) -> Result<ShapeReport> {
    let (mut runs, skipped) = load_runs(shape_dir)?;
    let series = group(&mut runs)?;
    if series.iter().all(|s| s.points.is_empty()) {
        return Err(StudyError::NoShapeRuns {
            dir: shape_dir.display().to_string(),
            skipped: skipped.len(),
            lost: runs.iter().filter(|r| r.lost_particles).count(),
        });
    }
    let drawn_series: Vec<ShapeSeries> = series
        .iter()
        .filter(|s| !s.points.is_empty())
        .cloned()
        .collect();
    let ico = icosahedron_asphericity();
    let mut files = Vec::new();
    let pn = n_plot(&drawn_series, ico);
    save_plot(out, "study_shape", &pn, &mut files)?;
    let mut figures = vec![plot_json("study_shape", &pn)];
    let sweeps = delta_sweeps(&runs);
    if sweeps.is_empty() {
        // No stale sweep beside a study that has none.
        for f in ["study_shape_delta.svg", "study_shape_delta.png"] {
            let _ = std::fs::remove_file(out.join(f));
        }
    } else {
        let pd = delta_plot(&sweeps, ico);
        save_plot(out, "study_shape_delta", &pd, &mut files)?;
        figures.push(plot_json("study_shape_delta", &pd));
    }
    let (panels, cols) = shapes_panels(&runs, &drawn_series)?;
    let (w, h) = SHAPE_PANEL;
    let title = "Stage two: final shapes (radius deviation; 5-fold red, 7-fold blue), one row per series, N increasing";
    let f = out.join("study_shapes.svg");
    write_atomic(&f, grid_svg(&panels, cols, w, h, title).as_bytes())?;
    files.push(f);
    // Panel by panel: the whole SVG of large surfaces exceeds the rasteriser's element limit.
    let f = out.join("study_shapes.png");
    write_atomic(&f, &grid_png(&panels, cols, w, h, title)?)?;
    files.push(f);
    let lost: Vec<&ShapeRun> = runs.iter().filter(|r| r.lost_particles).collect();
    let f = out.join("study_shape.json");
    write_json(
        &f,
        &json!({
            "command": command,
            "data": shape_dir.display().to_string(),
            "asphericity": "⟨ΔR²⟩/R̄² of the final isosurface (summary.json), area-weighted over triangle centroids",
            "icosahedron": {
                "asphericity": ico,
                "how": format!("flat regular icosahedron, each face cut into 4^{ICOSAHEDRON_LEVEL} flat triangles, same estimator as the runs"),
            },
            "fit": "ln a = intercept + slope ln N over the steady points of a series (three or more)",
            "runs": runs,
            "series": series,
            "delta_sweeps": sweeps,
            "lost_particles": lost.iter().map(|r| json!({
                "run": r.name,
                "summary": r.summary,
                "particles_stage1": r.particles_stage1,
                "particles_initial": r.particles_initial,
                "particles_final": r.particles_final,
                "reason": format!("particles not kept (stage one {}, start {}, end {}): left out of the curves", r.particles_stage1, r.particles_initial, r.particles_final),
            })).collect::<Vec<_>>(),
            "skipped": skipped,
            "figures": figures,
        }),
    )?;
    files.push(f);
    Ok(ShapeReport {
        runs,
        series,
        skipped,
        icosahedron: ico,
        files,
    })
}

/// The stage-one artifact at R* of the search in `dir` (or of the rstar.json `dir` names): the
/// point's `defects` joined to the search directory, so that it opens from where `dir` does.
pub fn artifact_of(dir: &Path) -> Result<PathBuf> {
    let (base, file) = if dir.is_file() {
        (
            dir.parent().unwrap_or(Path::new("")).to_path_buf(),
            dir.to_path_buf(),
        )
    } else {
        (dir.to_path_buf(), dir.join("rstar.json"))
    };
    let shown = file.display().to_string();
    if !file.is_file() {
        return Err(StudyError::Invalid {
            path: shown,
            msg: "no such file: the R* search has not run there, or found no R* that keeps the state (a search whose start loses it writes no rstar.json; see its log)".into(),
        });
    }
    let r: RstarResult = super::read_rstar(&file)?;
    let invalid = |msg: String| StudyError::Invalid {
        path: shown.clone(),
        msg,
    };
    if !r.at_r_star.keeps_state {
        return Err(invalid(format!(
            "the search found no R* that keeps the {}-particle state (the point at R = {} has {} particles, coordination {:?}, converged {})",
            r.particles,
            r.at_r_star.radius,
            r.at_r_star.n_particles,
            r.at_r_star.coordination_counts,
            r.at_r_star.converged
        )));
    }
    let a = base.join(&r.at_r_star.defects);
    if !a.is_file() {
        return Err(invalid(format!(
            "`at_r_star.defects` names {}, which does not exist",
            a.display()
        )));
    }
    Ok(a)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stage2::outputs::asphericity;

    /// The flat icosahedron's value does not depend on how finely its faces are cut; the same
    /// subdivision projected onto the sphere is round.
    #[test]
    fn icosahedron_reference_is_independent_of_the_subdivision() {
        let a: Vec<f64> = (4..=ICOSAHEDRON_LEVEL)
            .map(|k| asphericity(&subdivided_icosahedron(k, false)))
            .collect();
        let n = a.len();
        assert!((a[n - 1] - a[n - 2]).abs() < 1e-6, "{a:?}");
        // Second order: each level changes the value by about a quarter of the change before.
        for w in a.windows(3) {
            let q = (w[1] - w[0]) / (w[2] - w[1]);
            assert!((3.5..4.5).contains(&q), "{a:?}: ratio {q}");
        }
        let ico = icosahedron_asphericity();
        assert_eq!(ico, a[n - 1]);
        assert!(ico > 1e-3 && ico < 1e-2, "{ico}");
        let round = asphericity(&subdivided_icosahedron(5, true));
        assert!(round < 1e-4, "{round}");
        // The subdivision is a closed surface of 20·4^k triangles.
        let m = subdivided_icosahedron(2, false);
        assert_eq!(m.triangles.len(), 20 * 16);
        assert!(m.is_closed_and_oriented());
    }
}
