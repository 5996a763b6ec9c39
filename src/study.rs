//! The stage-one size study (`capsid study`): reads the R* searches (`rstar.json`, written by
//! [`crate::rstar::search`]) under a directory and draws, against N,
//!
//! - Δe = ē(pentamers) − ē(hexamers) at R* and at today's rule R(N) = √(N A_p / 4π), with the
//!   least-squares fits Δ = a + b ln N and Δ = a + b N and their R² (`study_de.svg`);
//! - the same for g (`study_dg.svg`);
//! - R*/R(N), marking the R* that sit at an excluded end of the bracket (`study_rstar.svg`);
//!
//! each as SVG and PNG, and `study.json` with every plotted point, the per-N table and the fits.
//!
//! The value at R(N) is the search's point at that radius (the search starts at the scene's R₀,
//! which is R(N) for a scene with `particles`). A search whose scene gives another radius (N = 812,
//! whose R(N) loses the state) has no such point: it is reported as missing, never interpolated.
//!
//! The interface-width limit of stage two (`<data>/kappa/`, `study_kappa.*`) is [`kappa`]; the
//! asphericity against N of both stiffness models (`<data>/shape/`, `study_shape*.*`) is [`shape`].

pub mod kappa;
pub mod shape;

use crate::figures::svg_to_png;
use crate::io::{write_atomic, write_json, IoError};
use crate::plot::{line_plot_svg, LegendPos, LinePlot, Series, Style};
use crate::rstar::{RstarPoint, RstarResult, RSTAR_SCHEMA, RSTAR_SCHEMA_VERSION};
use crate::scene::AREA_PER_PARTICLE;
use serde::Serialize;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    #[error("{dir}: no rstar.json in it or in its subdirectories (run `capsid rstar --out {dir}/<name>` first)")]
    NoRuns { dir: String },
    #[error("reading {path}: {err}")]
    Read { path: String, err: std::io::Error },
    #[error("{path}: not a valid rstar.json: {err}")]
    Parse {
        path: String,
        err: serde_json::Error,
    },
    #[error("{path}: not a valid stage-two summary.json: {err}")]
    ParseSummary {
        path: String,
        err: serde_json::Error,
    },
    #[error("{path}: {msg}")]
    Invalid { path: String, msg: String },
    #[error("{dir}: no finished stage-two run in its subdirectories ({unfinished} unfinished; run `make study-kappa`)")]
    NoKappaRuns { dir: String, unfinished: usize },
    #[error("{dir}: no finished stage-two run that kept its particles in its subdirectories ({skipped} skipped, {lost} lost particles; run `make study-shape`)")]
    NoShapeRuns {
        dir: String,
        skipped: usize,
        lost: usize,
    },
    #[error("{dir}: nothing to study: no rstar.json in it or its subdirectories, and no finished runs in {dir}/kappa or {dir}/shape")]
    Nothing { dir: String },
    #[error("two R* searches for N = {n}: {first} and {second}")]
    Duplicate {
        n: usize,
        first: String,
        second: String,
    },
    #[error(transparent)]
    Io(#[from] IoError),
    #[error(transparent)]
    Figure(#[from] crate::figures::FigureError),
}

type Result<T, E = StudyError> = std::result::Result<T, E>;

/// Ordinary least squares y ≈ a + b x.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct LinearFit {
    pub a: f64,
    pub b: f64,
    /// 1 − SS_res / SS_tot (1 for a perfect fit; 1 when y is constant and fitted exactly).
    pub r2: f64,
    /// √(SS_res / n).
    pub rms: f64,
    pub n: usize,
}

/// Least squares of y on x; `None` with fewer than two points or all x equal.
pub fn least_squares(x: &[f64], y: &[f64]) -> Option<LinearFit> {
    let n = x.len();
    if n < 2 || y.len() != n {
        return None;
    }
    let nf = n as f64;
    let mx = x.iter().sum::<f64>() / nf;
    let my = y.iter().sum::<f64>() / nf;
    let sxx: f64 = x.iter().map(|v| (v - mx).powi(2)).sum();
    let sxy: f64 = x.iter().zip(y).map(|(u, v)| (u - mx) * (v - my)).sum();
    if sxx <= 0.0 {
        return None;
    }
    let b = sxy / sxx;
    let a = my - b * mx;
    let ss_res: f64 = x.iter().zip(y).map(|(u, v)| (v - a - b * u).powi(2)).sum();
    let ss_tot: f64 = y.iter().map(|v| (v - my).powi(2)).sum();
    let r2 = if ss_tot > 0.0 {
        1.0 - ss_res / ss_tot
    } else if ss_res == 0.0 {
        1.0
    } else {
        0.0
    };
    Some(LinearFit {
        a,
        b,
        r2,
        rms: (ss_res / nf).sqrt(),
        n,
    })
}

/// Today's rule R(N) = √(N A_p / 4π).
pub fn rule_radius(n: usize) -> f64 {
    (n as f64 * AREA_PER_PARTICLE / (4.0 * std::f64::consts::PI)).sqrt()
}

/// Δe and Δg of one steady state.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Differences {
    pub radius: f64,
    pub energy_per_area: f64,
    pub e_pentamer: f64,
    pub e_hexamer: f64,
    pub g_pentamer: f64,
    pub g_hexamer: f64,
    pub delta_e: f64,
    pub delta_g: f64,
}

fn differences(p: &RstarPoint) -> Option<Differences> {
    let (ep, eh) = (p.e_pentamer?, p.e_hexamer?);
    let (gp, gh) = (p.g_pentamer?, p.g_hexamer?);
    Some(Differences {
        radius: p.radius,
        energy_per_area: p.energy_per_area,
        e_pentamer: ep,
        e_hexamer: eh,
        g_pentamer: gp,
        g_hexamer: gh,
        delta_e: ep - eh,
        delta_g: gp - gh,
    })
}

/// One N of the study.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct StudyRow {
    pub n: usize,
    /// The rstar.json it comes from.
    pub file: String,
    /// The scene's start (`init.kind`): "icosahedral" (geodesic, N = 10f² + 2), "t3", ….
    pub start: String,
    pub r_rule: f64,
    pub r_star: f64,
    pub r_star_over_r_rule: f64,
    pub final_bracket: [f64; 2],
    pub excluded_lower: bool,
    pub excluded_upper: bool,
    pub at_r_star: Differences,
    /// The steady state at R(N), `None` when missing ([`StudyRow::at_rule_missing`] says why).
    pub at_rule: Option<Differences>,
    pub at_rule_missing: Option<String>,
}

pub(crate) fn read_err(path: &Path, err: std::io::Error) -> StudyError {
    StudyError::Read {
        path: path.display().to_string(),
        err,
    }
}

/// Whether `dir` holds any run directory (so that the κ or shape section is drawn).
pub fn has_runs(dir: &Path) -> bool {
    std::fs::read_dir(dir).is_ok_and(|rd| rd.flatten().any(|e| e.path().is_dir()))
}

/// The subdirectories of `dir` (the run directories of a κ or shape study), by name.
pub(crate) fn run_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| read_err(dir, e))?
        .map(|e| e.map(|e| e.path()).map_err(|e| read_err(dir, e)))
        .collect::<Result<Vec<_>>>()?;
    dirs.retain(|d| d.is_dir());
    dirs.sort();
    Ok(dirs)
}

/// An rstar.json, read, parsed and its schema checked (errors name the file).
pub(crate) fn read_rstar(path: &Path) -> Result<RstarResult> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| read_err(path, e))?;
    let r: RstarResult = serde_json::from_str(&text).map_err(|err| StudyError::Parse {
        path: shown.clone(),
        err,
    })?;
    if r.schema != RSTAR_SCHEMA || r.schema_version != RSTAR_SCHEMA_VERSION {
        return Err(StudyError::Invalid {
            path: shown,
            msg: format!(
                "schema {} version {} (expected {RSTAR_SCHEMA} version {RSTAR_SCHEMA_VERSION})",
                r.schema, r.schema_version
            ),
        });
    }
    Ok(r)
}

/// A stage-two summary.json, read, parsed and its schema checked (errors name the file).
pub fn read_morph_summary(path: &Path) -> Result<crate::stage2::MorphSummary> {
    let shown = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| read_err(path, e))?;
    let s: crate::stage2::MorphSummary =
        serde_json::from_str(&text).map_err(|err| StudyError::ParseSummary {
            path: shown.clone(),
            err,
        })?;
    if s.schema != "capsid-morph" {
        return Err(StudyError::Invalid {
            path: shown,
            msg: format!("schema {} (expected capsid-morph)", s.schema),
        });
    }
    Ok(s)
}

/// Reads and checks one rstar.json into a row.
pub fn load_row(path: &Path) -> Result<StudyRow> {
    let shown = path.display().to_string();
    let r = read_rstar(path)?;
    let invalid = |msg: String| StudyError::Invalid {
        path: shown.clone(),
        msg,
    };
    if r.particles < 12 || !(r.r_star.is_finite() && r.r_star > 0.0) {
        return Err(invalid(format!(
            "particles = {}, r_star = {}: not a search result",
            r.particles, r.r_star
        )));
    }
    if !r.at_r_star.keeps_state {
        return Err(invalid(format!(
            "the point at R* = {} does not keep the {}-particle state",
            r.r_star, r.particles
        )));
    }
    let at_r_star = differences(&r.at_r_star).ok_or_else(|| {
        invalid(format!(
            "the point at R* = {} lacks the pentamer or hexamer means",
            r.r_star
        ))
    })?;
    let finite = [
        at_r_star.delta_e,
        at_r_star.delta_g,
        at_r_star.energy_per_area,
    ];
    if finite.iter().any(|v| !v.is_finite()) {
        return Err(invalid(format!("non-finite values at R*: {at_r_star:?}")));
    }
    let r_rule = rule_radius(r.particles);
    let near = |x: f64| (x - r_rule).abs() <= 1e-9 * r_rule;
    let (at_rule, at_rule_missing) = match r.points.iter().find(|p| near(p.radius)) {
        Some(p) if p.keeps_state => match differences(p) {
            Some(d) => (Some(d), None),
            None => (None, Some("no pentamer or hexamer means at R(N)".into())),
        },
        Some(p) => (
            None,
            Some(format!(
                "the state at R(N) = {r_rule:.4} is lost ({} particles, coordination {:?}, converged {})",
                p.n_particles, p.coordination_counts, p.converged
            )),
        ),
        None => (
            None,
            Some(format!(
                "not sampled: the search starts at the scene's R0 = {:.4} ({}), not R(N) = {r_rule:.4}",
                r.radius_rule, r.radius_rule_text
            )),
        ),
    };
    let start = r.scene["init"]["kind"]
        .as_str()
        .unwrap_or("unknown")
        .to_string();
    Ok(StudyRow {
        n: r.particles,
        file: shown,
        start,
        r_rule,
        r_star: r.r_star,
        r_star_over_r_rule: r.r_star / r_rule,
        final_bracket: r.final_bracket,
        excluded_lower: r.excluded_lower,
        excluded_upper: r.excluded_upper,
        at_r_star,
        at_rule,
        at_rule_missing,
    })
}

/// The rows of every `rstar.json` in `dir` and its direct subdirectories, sorted by N. A search
/// of N = 12 (all twelve particles pentamers, made for the shape study's stage-one state) has no
/// hexamers, so no Δe or Δg: it is left out.
pub fn load_rows(dir: &Path) -> Result<Vec<StudyRow>> {
    let mut files = Vec::new();
    if dir.join("rstar.json").is_file() {
        files.push(dir.join("rstar.json"));
    }
    for d in run_dirs(dir)? {
        let f = d.join("rstar.json");
        if f.is_file() {
            files.push(f);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(StudyError::NoRuns {
            dir: dir.display().to_string(),
        });
    }
    let no_hexamers = |f: &Path| {
        std::fs::read_to_string(f)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .and_then(|v| v["particles"].as_u64())
            == Some(12)
    };
    files.retain(|f| !no_hexamers(f));
    if files.is_empty() {
        return Err(StudyError::NoRuns {
            dir: dir.display().to_string(),
        });
    }
    let mut rows: Vec<StudyRow> = Vec::new();
    for f in &files {
        let row = load_row(f)?;
        if let Some(o) = rows.iter().find(|o| o.n == row.n) {
            return Err(StudyError::Duplicate {
                n: row.n,
                first: o.file.clone(),
                second: row.file,
            });
        }
        rows.push(row);
    }
    rows.sort_by_key(|r| r.n);
    Ok(rows)
}

/// The fits of one quantity at one radius choice.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct FitPair {
    /// The N fitted.
    pub ns: Vec<usize>,
    /// Δ = a + b ln N.
    pub ln_n: Option<LinearFit>,
    /// Δ = a + b N.
    pub n: Option<LinearFit>,
}

fn fit_pair(pts: &[(usize, f64)]) -> FitPair {
    let y: Vec<f64> = pts.iter().map(|p| p.1).collect();
    let ln: Vec<f64> = pts.iter().map(|p| (p.0 as f64).ln()).collect();
    let lin: Vec<f64> = pts.iter().map(|p| p.0 as f64).collect();
    FitPair {
        ns: pts.iter().map(|p| p.0).collect(),
        ln_n: least_squares(&ln, &y),
        n: least_squares(&lin, &y),
    }
}

/// What [`study`] wrote and found.
#[derive(Clone, Debug)]
pub struct StudyReport {
    pub rows: Vec<StudyRow>,
    /// "drawn" (the geodesic rows, the lines of the figures), "all_rows", "interior_r_star" →
    /// "delta_e"/"delta_g" → "r_star"/"rule" → [`FitPair`].
    pub fits: Value,
    pub files: Vec<PathBuf>,
}

const C_STAR: &str = "#1f77b4";
const C_RULE: &str = "#ff7f0e";

fn coloured(mut s: Series, c: &str) -> Series {
    s.color = Some(c.into());
    s
}

/// A fit drawn as a line over [n_min, n_max] (dense in N so the ln N fit is a curve).
fn fit_line(f: &LinearFit, ln: bool, n_min: f64, n_max: f64, label: String, c: &str) -> Series {
    let k = 60;
    let pts = (0..=k)
        .map(|i| {
            let n = n_min + (n_max - n_min) * i as f64 / k as f64;
            (n, f.a + f.b * if ln { n.ln() } else { n })
        })
        .collect();
    coloured(Series::new(label, pts, Style::Line), c)
}

fn fit_text(f: &LinearFit, ln: bool) -> String {
    format!(
        "{:.4} {} {:.3e} {}, R² = {:.3}",
        f.a,
        if f.b < 0.0 { "−" } else { "+" },
        f.b.abs(),
        if ln { "ln N" } else { "N" },
        f.r2
    )
}

/// The start whose rows the drawn fits use: the geodesic icosahedral starts (N = 10f² + 2, the
/// (h, 0) Caspar–Klug class of Figs 5.1–5.4); other starts (T = 3) are drawn but not fitted.
pub const FITTED_START: &str = "icosahedral";

/// Plot of one difference (Δe or Δg) against N at R* and at R(N), with the four fits.
fn delta_plot(rows: &[StudyRow], which: &str, symbol: &str, fits: &(FitPair, FitPair)) -> LinePlot {
    let get = |d: &Differences| if which == "e" { d.delta_e } else { d.delta_g };
    let pick = |star: bool, fitted: bool| -> Vec<(f64, f64)> {
        rows.iter()
            .filter(|r| (r.start == FITTED_START) == fitted)
            .filter_map(|r| {
                let d = if star {
                    Some(&r.at_r_star)
                } else {
                    r.at_rule.as_ref()
                }?;
                Some((r.n as f64, get(d)))
            })
            .collect()
    };
    let others: Vec<String> = rows
        .iter()
        .filter(|r| r.start != FITTED_START)
        .map(|r| format!("{} ({})", r.n, r.start))
        .collect();
    let others = others.join(", ");
    let mut series = vec![
        coloured(
            Series::new(format!("{symbol} at R*"), pick(true, true), Style::Markers),
            C_STAR,
        ),
        coloured(
            Series::new(
                format!("{symbol} at today's R(N)"),
                pick(false, true),
                Style::Markers,
            ),
            C_RULE,
        ),
        coloured(
            Series::new(
                format!("{symbol} at R*, N = {others}: not fitted"),
                pick(true, false),
                Style::Markers,
            ),
            C_STAR,
        ),
        coloured(
            Series::new(
                format!("{symbol} at R(N), N = {others}: not fitted"),
                pick(false, false),
                Style::Markers,
            ),
            C_RULE,
        ),
    ];
    let shades = [
        ("#1f77b4", "#9ecae1"), // R*: ln N, N
        ("#d95f02", "#fdbf6f"), // R(N): ln N, N
    ];
    for (k, (fp, tag)) in [(&fits.0, "R*"), (&fits.1, "R(N)")].into_iter().enumerate() {
        if fp.ns.len() < 3 {
            continue; // two points fit any line exactly
        }
        let (lo, hi) = (fp.ns[0] as f64, fp.ns[fp.ns.len() - 1] as f64);
        let range = format!("N = {lo}–{hi}");
        for (fit, log, shade) in [(&fp.ln_n, true, shades[k].0), (&fp.n, false, shades[k].1)] {
            if let Some(f) = fit {
                series.push(fit_line(
                    f,
                    log,
                    lo,
                    hi,
                    format!("fit at {tag}, {range}: {}", fit_text(f, log)),
                    shade,
                ));
            }
        }
    }
    // N without a value at R(N): a grey vertical line over the data range, not a value.
    let ys: Vec<f64> = rows
        .iter()
        .flat_map(|r| std::iter::once(&r.at_r_star).chain(r.at_rule.as_ref()))
        .map(get)
        .collect();
    let (ylo, yhi) = (
        ys.iter().cloned().fold(f64::INFINITY, f64::min),
        ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
    );
    for r in rows.iter().filter(|r| r.at_rule.is_none()) {
        series.push(coloured(
            Series::new(
                format!("N = {}: no value at R(N) (study.json says why)", r.n),
                vec![(r.n as f64, ylo), (r.n as f64, yhi)],
                Style::Line,
            ),
            "#999999",
        ));
    }
    series.retain(|s| !s.points.is_empty());
    LinePlot {
        title: format!(
            "Stage one: {symbol} = mean {which}(pentamers) − mean {which}(hexamers) against N"
        ),
        x_label: "number of particles N".into(),
        y_label: format!("{symbol} (dimensionless)"),
        series,
        width: 1120.0,
        height: 480.0,
        legend: LegendPos::Outside,
        ..LinePlot::default()
    }
}

fn ratio_plot(rows: &[StudyRow]) -> LinePlot {
    let pick = |f: &dyn Fn(&StudyRow) -> bool| -> Vec<(f64, f64)> {
        rows.iter()
            .filter(|r| f(r))
            .map(|r| (r.n as f64, r.r_star_over_r_rule))
            .collect()
    };
    let interior = pick(&|r| !r.excluded_lower && !r.excluded_upper);
    let lower = pick(&|r| r.excluded_lower);
    let upper = pick(&|r| r.excluded_upper);
    let n_min = rows.first().map_or(1.0, |r| r.n as f64);
    let n_max = rows.last().map_or(1.0, |r| r.n as f64);
    let mut series = vec![
        coloured(
            Series::new("R* at an interior minimum", interior, Style::Markers),
            C_STAR,
        ),
        coloured(
            Series::new(
                "R* at the lower end (a smaller R lost the state or was unsteady)",
                lower,
                Style::Markers,
            ),
            "#d62728",
        ),
        coloured(
            Series::new(
                "R* at the upper end (a larger R lost the state or was unsteady)",
                upper,
                Style::Markers,
            ),
            "#2ca02c",
        ),
        coloured(
            Series::new(
                "today's rule R(N) = √(N A_p / 4π)",
                vec![(n_min, 1.0), (n_max, 1.0)],
                Style::Line,
            ),
            "#7f7f7f",
        ),
    ];
    series.retain(|s| !s.points.is_empty());
    LinePlot {
        title: "Stage one: R*, the radius of least energy per area that keeps the state, over R(N)"
            .into(),
        x_label: "number of particles N".into(),
        y_label: "R*/R(N) (dimensionless)".into(),
        series,
        width: 1000.0,
        height: 460.0,
        legend: LegendPos::Outside,
        ..LinePlot::default()
    }
}

fn plot_json(name: &str, p: &LinePlot) -> Value {
    json!({
        "image": format!("{name}.svg"),
        "title": p.title,
        "x_label": p.x_label,
        "y_label": p.y_label,
        "series": p.series.iter().map(|s| json!({
            "label": s.label,
            "style": format!("{:?}", s.style),
            "points": s.points.iter().map(|&(x, y)| json!([x, y])).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    })
}

/// Reads the searches under `data`, writes `study_{de,dg,rstar}.{svg,png}` and `study.json` there.
pub fn study(data: &Path) -> Result<StudyReport> {
    let rows = load_rows(data)?;
    // Fits over a subset of rows, at R* or at R(N), of Δe or Δg.
    let fits_of = |keep: &dyn Fn(&StudyRow) -> bool, star: bool, e: bool| -> FitPair {
        let pts: Vec<(usize, f64)> = rows
            .iter()
            .filter(|r| keep(r))
            .filter_map(|r| {
                let d = if star {
                    Some(&r.at_r_star)
                } else {
                    r.at_rule.as_ref()
                }?;
                Some((r.n, if e { d.delta_e } else { d.delta_g }))
            })
            .collect();
        fit_pair(&pts)
    };
    let drawn = |r: &StudyRow| r.start == FITTED_START;
    let fe = (fits_of(&drawn, true, true), fits_of(&drawn, false, true));
    let fg = (fits_of(&drawn, true, false), fits_of(&drawn, false, false));
    // Sensitivity: every row; and only the N whose R* is an interior minimum (not at an edge).
    let all = |_: &StudyRow| true;
    let interior = |r: &StudyRow| drawn(r) && !r.excluded_lower && !r.excluded_upper;
    let subset = |keep: &dyn Fn(&StudyRow) -> bool| {
        json!({
            "delta_e": {"r_star": fits_of(keep, true, true), "rule": fits_of(keep, false, true)},
            "delta_g": {"r_star": fits_of(keep, true, false), "rule": fits_of(keep, false, false)},
        })
    };
    let plots = [
        ("study_de", delta_plot(&rows, "e", "Δe", &fe)),
        ("study_dg", delta_plot(&rows, "g", "Δg", &fg)),
        ("study_rstar", ratio_plot(&rows)),
    ];
    let mut files = Vec::new();
    let mut figures = Vec::new();
    for (name, p) in &plots {
        let svg = line_plot_svg(p);
        let f = data.join(format!("{name}.svg"));
        write_atomic(&f, svg.as_bytes())?;
        files.push(f);
        let f = data.join(format!("{name}.png"));
        write_atomic(&f, &svg_to_png(&svg)?)?;
        files.push(f);
        figures.push(plot_json(name, p));
    }
    let fits = json!({
        "drawn": {
            "rows": format!("scene start `{FITTED_START}` (geodesic, N = 10f² + 2)"),
            "delta_e": {"r_star": fe.0, "rule": fe.1},
            "delta_g": {"r_star": fg.0, "rule": fg.1},
        },
        "all_rows": subset(&all),
        "interior_r_star": subset(&interior),
    });
    let f = data.join("study.json");
    write_json(
        &f,
        &json!({
            "command": format!("capsid study --data {}", data.display()),
            "rule": format!("R(N) = sqrt(N * {AREA_PER_PARTICLE} / (4 pi))"),
            "rows": rows,
            "fits": fits,
            "figures": figures,
        }),
    )?;
    files.push(f);
    Ok(StudyReport { rows, fits, files })
}

/// What [`study_all`] drew: the size study, the κ study, the shape study, any of them.
#[derive(Clone, Debug)]
pub struct StudyAll {
    pub size: Option<StudyReport>,
    pub kappa: Option<kappa::KappaReport>,
    /// Why the κ study was not drawn beside a study that was (a broken κ run must not fail
    /// `make study`, which does not make those runs).
    pub kappa_skipped: Option<String>,
    pub shape: Option<shape::ShapeReport>,
    /// Why the shape study was not drawn beside a study that was (as for the κ study).
    pub shape_skipped: Option<String>,
}

/// Which studies `capsid study` draws.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Only {
    /// The size study, and the κ and shape studies where their directories hold runs.
    #[default]
    All,
    /// `--kappa`: the κ study alone.
    Kappa,
    /// `--shape`: the shape study alone.
    Shape,
}

/// `capsid study --data <data> [--kappa]`: [`study_only`] with [`Only::All`] or [`Only::Kappa`].
pub fn study_all(data: &Path, kappa_only: bool) -> Result<StudyAll> {
    study_only(data, if kappa_only { Only::Kappa } else { Only::All })
}

/// `capsid study --data <data> [--kappa | --shape]`. With [`Only::All`]: the size study (skipped,
/// when `<data>/kappa` or `<data>/shape` has runs, if there is no rstar.json), the κ study when
/// `<data>/kappa` has run directories and the shape study when `<data>/shape` has. A κ or shape
/// study that fails beside a study that was drawn is reported and skipped; when none is drawn,
/// the first real error is returned (or [`StudyError::Nothing`] when there are only unfinished
/// runs).
pub fn study_only(data: &Path, only: Only) -> Result<StudyAll> {
    let (kdir, sdir) = (data.join("kappa"), data.join("shape"));
    let command = format!(
        "capsid study --data {}{}",
        data.display(),
        match only {
            Only::All => "",
            Only::Kappa => " --kappa",
            Only::Shape => " --shape",
        }
    );
    let mut all = StudyAll {
        size: None,
        kappa: None,
        kappa_skipped: None,
        shape: None,
        shape_skipped: None,
    };
    match only {
        Only::Kappa => {
            all.kappa = Some(kappa::kappa_study(&kdir, data, &command)?);
            return Ok(all);
        }
        Only::Shape => {
            all.shape = Some(shape::shape_study(&sdir, data, &command)?);
            return Ok(all);
        }
        Only::All => {}
    }
    let (has_kappa, has_shape) = (has_runs(&kdir), has_runs(&sdir));
    all.size = match study(data) {
        Ok(r) => Some(r),
        Err(StudyError::NoRuns { .. }) if has_kappa || has_shape => None,
        Err(e) => return Err(e),
    };
    let k = has_kappa.then(|| kappa::kappa_study(&kdir, data, &command));
    let s = has_shape.then(|| shape::shape_study(&sdir, data, &command));
    let drawn = all.size.is_some() || matches!(k, Some(Ok(_))) || matches!(s, Some(Ok(_)));
    if !drawn {
        // Only unfinished runs are "nothing"; a broken run is the error.
        let errors = [k.and_then(|r| r.err()), s.and_then(|r| r.err())];
        for e in errors.into_iter().flatten() {
            if !matches!(
                e,
                StudyError::NoKappaRuns { .. } | StudyError::NoShapeRuns { .. }
            ) {
                return Err(e);
            }
        }
        return Err(StudyError::Nothing {
            dir: data.display().to_string(),
        });
    }
    match k {
        Some(Ok(r)) => all.kappa = Some(r),
        Some(Err(e)) => all.kappa_skipped = Some(e.to_string()),
        None => {}
    }
    match s {
        Some(Ok(r)) => all.shape = Some(r),
        Some(Err(e)) => all.shape_skipped = Some(e.to_string()),
        None => {}
    }
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact line: the coefficients come back, R² = 1, rms = 0.
    #[test]
    fn least_squares_recovers_an_exact_line() {
        let x = [1.0, 2.5, 4.0, 7.0];
        let y: Vec<f64> = x.iter().map(|v| 0.3 - 0.02 * v).collect();
        let f = least_squares(&x, &y).unwrap();
        assert!((f.a - 0.3).abs() < 1e-14, "{f:?}");
        assert!((f.b + 0.02).abs() < 1e-14, "{f:?}");
        assert!((f.r2 - 1.0).abs() < 1e-12 && f.rms < 1e-14, "{f:?}");
        assert_eq!(f.n, 4);
    }

    /// Three points off a line, worked by hand: b = 0.5, a = 0.5, SS_res = 1.5, SS_tot = 2.
    #[test]
    fn least_squares_matches_a_hand_computed_fit() {
        let f = least_squares(&[0.0, 1.0, 2.0], &[0.0, 2.0, 1.0]).unwrap();
        assert!(
            (f.b - 0.5).abs() < 1e-15 && (f.a - 0.5).abs() < 1e-15,
            "{f:?}"
        );
        assert!((f.r2 - 0.25).abs() < 1e-15, "{f:?}");
        assert!((f.rms - 0.5f64.sqrt()).abs() < 1e-15, "{f:?}");
        assert!(least_squares(&[1.0], &[2.0]).is_none());
        assert!(least_squares(&[1.0, 1.0], &[2.0, 3.0]).is_none());
    }

    /// A fit in ln N recovers a + b ln N exactly, and the fit in N of the same data is worse.
    #[test]
    fn fit_pair_tells_ln_n_from_n() {
        let pts: Vec<(usize, f64)> = [32usize, 42, 92, 162, 252, 362, 812]
            .iter()
            .map(|&n| (n, 0.6 - 0.1 * (n as f64).ln()))
            .collect();
        let fp = fit_pair(&pts);
        let ln = fp.ln_n.unwrap();
        assert!(
            (ln.a - 0.6).abs() < 1e-12 && (ln.b + 0.1).abs() < 1e-12,
            "{ln:?}"
        );
        assert!(fp.n.unwrap().r2 < 0.95);
    }

    #[test]
    fn rule_radius_is_the_scene_rule() {
        let sc: crate::scene::PfcScene = serde_json::from_value(serde_json::json!({
            "name": "x", "particles": 362, "h": 0.9,
            "init": {"kind": "icosahedral", "frequency": 6}
        }))
        .unwrap();
        assert_eq!(rule_radius(362), sc.resolved_radius().0);
    }
}
