//! R*(N): the sphere radius at the preferred lattice spacing of an icosahedral N-particle state.
//!
//! Today's rule R(N) = √(N A_p / 4π) fixes the area per particle, so the lattice is strained by a
//! different amount at each N. R* is the radius that minimises the stage-one energy per area
//! e(R) = F(R) / (4πR²) among the radii whose steady state keeps the N-particle icosahedral state
//! (N particles, 12 five-fold, the others six-fold, Delaunay coordination).
//!
//! Search ([`golden_section`]): golden section on [R₀(1 − w), R₀(1 + w)] around R₀ = R(N) (or
//! the scene's `radius`), each point an independent stage-one run ([`crate::stage1::run`]) of
//! the scene with `radius` set, same seed and start. A point that loses the state (or does not
//! reach a steady state) is excluded and cuts the bracket on its side of the best point so far;
//! the golden section then restarts on the smaller bracket. The search ends when the bracket is
//! narrower than `rel_tol`·R₀; R* is the sampled radius with the lowest e.
//!
//! Tolerance: with e unimodal on the valid interval, the true minimiser lies in the final
//! bracket, so |R* − R_min| < `rel_tol`·R₀ (default 2e-3). The energy of a steady state is
//! converged to ≈ 3e-8 relative (N = 42: F = 37.510892 at stage-one tolerance 1e-7 and 37.510891
//! at 1e-10), far below the change of e over the final bracket at the default tolerance.
//!
//! Mesh: the mesh spacing scales with R (h_i = h R_i / R₀), so every point has the geodesic mesh
//! of the same frequency, and e(R) is smooth: with a fixed h the frequency would jump inside the
//! bracket and e with it (each point records its frequency).

use crate::artifact::DefectsArtifact;
use crate::io::IoError;
use crate::scene::{Init, PfcScene, SceneError, Validate};
use crate::stage1::{self, RunOptions, Stage1Error};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum RstarError {
    #[error("option `{field}`: {msg}")]
    Option { field: String, msg: String },
    #[error("{file}: field `particles`/`init`: the target N is not known (give `particles`, or an icosahedral or t3 start)")]
    NoTarget { file: String },
    #[error("{file}: field `particles`: an icosahedral state needs N ≥ 12 (got {n})")]
    TooFew { file: String, n: usize },
    #[error("the start radius R0 = {radius} does not keep the {n}-particle icosahedral state (found {found} particles, coordination {counts:?}, converged {converged}); no bracket to search")]
    StartLosesState {
        radius: f64,
        n: usize,
        found: usize,
        counts: BTreeMap<String, usize>,
        converged: bool,
    },
    #[error("point R = {radius}: {source}")]
    Scene { radius: f64, source: SceneError },
    #[error("stage one at R = {radius}: {source}")]
    Stage1 { radius: f64, source: Stage1Error },
    #[error(transparent)]
    Io(#[from] IoError),
}

/// A found minimum of [`golden_section`].
#[derive(Clone, Debug, PartialEq)]
pub struct Minimum {
    pub x: f64,
    pub fx: f64,
    /// The final bracket.
    pub bracket: (f64, f64),
    /// The bracket became narrower than the tolerance (else `max_evals` ended it).
    pub converged: bool,
    /// Which ends of the final bracket are excluded points (R* then sits at that edge).
    pub excluded_ends: (bool, bool),
}

/// Golden-section search for the minimum of `f` on [a, b]. `f(x) = Ok(None)` marks an excluded
/// point (outside the valid interval, which must contain `x0`, evaluated first): it moves the
/// bracket end on its side of the best valid point to x, and the search restarts on the new
/// bracket. Ends when b − a < `tol` or after `max_evals` evaluations (counting `x0`). Returns
/// `Ok(None)` when `x0` itself is excluded.
pub fn golden_section<E>(
    mut a: f64,
    mut b: f64,
    x0: f64,
    tol: f64,
    max_evals: usize,
    mut f: impl FnMut(f64) -> Result<Option<f64>, E>,
) -> Result<Option<Minimum>, E> {
    const R: f64 = 0.618_033_988_749_894_9; // (√5 − 1)/2
    let Some(f0) = f(x0)? else {
        return Ok(None);
    };
    let mut best = (x0, f0);
    let mut evals = 1usize;
    let mut excluded = (false, false);
    // Interior points, None when to be (re)computed from the bracket.
    let mut inner: Option<((f64, f64), (f64, f64))> = None;
    // A restart can land on a point already sampled: it is looked up, not evaluated again.
    let mut seen: Vec<(f64, Option<f64>)> = vec![(x0, Some(f0))];
    let mut eval = |x: f64, best: &mut (f64, f64), evals: &mut usize| -> Result<Option<f64>, E> {
        if let Some(&(_, v)) = seen.iter().find(|(s, _)| (s - x).abs() <= 1e-12 * x.abs()) {
            return Ok(v);
        }
        *evals += 1;
        let v = f(x)?;
        seen.push((x, v));
        if let Some(y) = v {
            if y < best.1 {
                *best = (x, y);
            }
        }
        Ok(v)
    };
    let mut guard = 0usize; // cached look-ups cost no evaluation: bound the loop as well
    while b - a >= tol && evals < max_evals && guard < 100 * max_evals {
        guard += 1;
        let ((c, fc), (d, fd)) = match inner {
            Some(p) => p,
            None => {
                let c = b - R * (b - a);
                let d = a + R * (b - a);
                let fc = eval(c, &mut best, &mut evals)?;
                if fc.is_none() {
                    cut(c, best.0, &mut a, &mut b, &mut excluded);
                    continue;
                }
                if evals >= max_evals {
                    break;
                }
                let fd = eval(d, &mut best, &mut evals)?;
                if fd.is_none() {
                    cut(d, best.0, &mut a, &mut b, &mut excluded);
                    continue;
                }
                ((c, fc.unwrap()), (d, fd.unwrap()))
            }
        };
        if fc <= fd {
            b = d;
            excluded.1 = false;
            let c2 = b - R * (b - a);
            inner = None;
            if evals >= max_evals || b - a < tol {
                break;
            }
            match eval(c2, &mut best, &mut evals)? {
                Some(v) => inner = Some(((c2, v), (c, fc))),
                None => cut(c2, best.0, &mut a, &mut b, &mut excluded),
            }
        } else {
            a = c;
            excluded.0 = false;
            let d2 = a + R * (b - a);
            inner = None;
            if evals >= max_evals || b - a < tol {
                break;
            }
            match eval(d2, &mut best, &mut evals)? {
                Some(v) => inner = Some(((d, fd), (d2, v))),
                None => cut(d2, best.0, &mut a, &mut b, &mut excluded),
            }
        }
    }
    Ok(Some(Minimum {
        x: best.0,
        fx: best.1,
        bracket: (a, b),
        converged: b - a < tol,
        excluded_ends: excluded,
    }))
}

/// An excluded point x cuts the bracket on its side of the best valid point; the flag of that
/// side says the end is now an excluded point (a later valid end clears it).
fn cut(x: f64, best: f64, a: &mut f64, b: &mut f64, excluded: &mut (bool, bool)) {
    if x < best {
        if x > *a {
            *a = x;
            excluded.0 = true;
        }
    } else if x < *b {
        *b = x;
        excluded.1 = true;
    }
}

/// Options of the search.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SearchOptions {
    /// Bracket half-width w relative to R₀.
    pub rel_width: f64,
    /// Final bracket width relative to R₀.
    pub rel_tol: f64,
    /// Most stage-one runs.
    pub max_evals: usize,
}

impl Default for SearchOptions {
    fn default() -> Self {
        SearchOptions {
            rel_width: 0.06,
            rel_tol: 2e-3,
            max_evals: 40,
        }
    }
}

/// One sampled radius.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RstarPoint {
    pub radius: f64,
    pub energy_per_area: f64,
    pub final_energy: f64,
    pub n_particles: usize,
    /// Delaunay coordination counts ("5" → 12).
    pub coordination_counts: BTreeMap<String, usize>,
    pub n_defects: usize,
    pub converged: bool,
    /// N particles, 12 five-fold, the others six-fold, steady: the point counts.
    pub keeps_state: bool,
    pub e_pentamer: Option<f64>,
    pub e_hexamer: Option<f64>,
    pub g_pentamer: Option<f64>,
    pub g_hexamer: Option<f64>,
    pub mesh_frequency: usize,
    pub mesh_h: f64,
    pub simulated_time: f64,
    pub wall_time_s: f64,
    /// The point's stage-one artifact, relative to the output directory.
    pub defects: String,
}

/// The search result (`rstar.json`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RstarResult {
    pub schema: String,
    pub schema_version: u32,
    pub scene_name: String,
    pub scene: serde_json::Value,
    pub particles: usize,
    pub seed: u64,
    /// R₀ and the rule that gave it.
    pub radius_rule: f64,
    pub radius_rule_text: String,
    pub options: SearchOptions,
    pub initial_bracket: [f64; 2],
    pub final_bracket: [f64; 2],
    /// Final bracket narrower than the tolerance.
    pub converged: bool,
    /// Which final bracket ends come from points that lost the state: R* at such an end is at
    /// the edge of the state's range, not an interior minimum.
    pub excluded_lower: bool,
    pub excluded_upper: bool,
    pub r_star: f64,
    pub energy_per_area_star: f64,
    /// The point at R* and the one at R₀.
    pub at_r_star: RstarPoint,
    pub at_rule: RstarPoint,
    /// Every sampled point, in the order of evaluation.
    pub points: Vec<RstarPoint>,
    pub wall_time_s: f64,
}

pub const RSTAR_SCHEMA: &str = "capsid-rstar";
pub const RSTAR_SCHEMA_VERSION: u32 = 1;

/// The particle count an icosahedral scene is meant for.
pub fn target_particles(scene: &PfcScene) -> Option<usize> {
    scene.particles.or(match scene.init {
        Init::Icosahedral { frequency, .. } => Some(10 * frequency * frequency + 2),
        Init::T3 { .. } => Some(32),
        Init::Random { .. } => None,
    })
}

/// N particles, 12 five-fold and N − 12 six-fold (Delaunay).
pub fn keeps_state(art: &DefectsArtifact, n: usize) -> bool {
    let c = &art.summary.coordination_counts;
    let six = c.get("6").copied().unwrap_or(0);
    art.summary.n_particles == n
        && c.get("5") == Some(&12)
        && six == n - 12
        && c.len() == if n > 12 { 2 } else { 1 }
}

/// Stage one of `base` at radius `r` (mesh spacing h·r/R₀) into `dir`.
pub fn point(
    base: &PfcScene,
    r0: f64,
    r: f64,
    n: usize,
    dir: &Path,
    out: &Path,
) -> Result<RstarPoint, RstarError> {
    let mut sc = base.clone();
    sc.radius = Some(r);
    sc.particles = None;
    sc.h = base.h * r / r0;
    sc.validate(&format!("scene at R = {r}"))
        .map_err(|source| RstarError::Scene { radius: r, source })?;
    let opts = RunOptions {
        progress: false,
        ..RunOptions::default()
    };
    let art =
        stage1::run(&sc, dir, &opts).map_err(|source| RstarError::Stage1 { radius: r, source })?;
    let s = &art.summary;
    Ok(RstarPoint {
        radius: r,
        energy_per_area: art.run.final_energy / (4.0 * std::f64::consts::PI * r * r),
        final_energy: art.run.final_energy,
        n_particles: s.n_particles,
        coordination_counts: s.coordination_counts.clone(),
        n_defects: s.n_defects,
        converged: art.run.converged,
        keeps_state: art.run.converged && keeps_state(&art, n),
        e_pentamer: s.pentamers.mean_energy_density,
        e_hexamer: s.hexamers.mean_energy_density,
        g_pentamer: s.pentamers.mean_g,
        g_hexamer: s.hexamers.mean_g,
        mesh_frequency: art.mesh.frequency,
        mesh_h: sc.h,
        simulated_time: art.run.simulated_time,
        wall_time_s: art.run.wall_time_s,
        defects: dir
            .strip_prefix(out)
            .unwrap_or(dir)
            .join("defects.json")
            .display()
            .to_string(),
    })
}

/// Search R* for `scene` (file name `file` for messages); writes each point's artifact under
/// `<out>/points/` and the result to `<out>/rstar.json` (atomically, at the end; a failed search
/// leaves an earlier `rstar.json` as it was).
pub fn search(
    scene: &PfcScene,
    file: &str,
    out: &Path,
    opts: &SearchOptions,
) -> Result<RstarResult, RstarError> {
    let bad = |field: &str, msg: String| RstarError::Option {
        field: field.into(),
        msg,
    };
    if !(opts.rel_width > 0.0 && opts.rel_width < 0.5) {
        return Err(bad(
            "rel_width",
            format!("must lie in (0, 0.5) (got {})", opts.rel_width),
        ));
    }
    if !(opts.rel_tol > 0.0 && opts.rel_tol < opts.rel_width) {
        return Err(bad(
            "rel_tol",
            format!(
                "must lie in (0, rel_width = {}) (got {})",
                opts.rel_width, opts.rel_tol
            ),
        ));
    }
    if opts.max_evals < 3 {
        return Err(bad(
            "max_evals",
            format!("must be ≥ 3 (got {})", opts.max_evals),
        ));
    }
    let n = target_particles(scene).ok_or_else(|| RstarError::NoTarget { file: file.into() })?;
    // An icosahedral state has 12 five-fold particles and N − 12 six-fold ones.
    if n < 12 {
        return Err(RstarError::TooFew {
            file: file.into(),
            n,
        });
    }
    // One search at a time per directory (each point's run locks its own subdirectory).
    let _lock = crate::io::DirLock::acquire(out)?;
    let start = std::time::Instant::now();
    let (r0, rule) = scene.resolved_radius();
    let (lo, hi) = (r0 * (1.0 - opts.rel_width), r0 * (1.0 + opts.rel_width));
    let mut points: Vec<RstarPoint> = Vec::new();
    let found = golden_section(lo, hi, r0, opts.rel_tol * r0, opts.max_evals, |r| {
        let dir: PathBuf = out
            .join("points")
            .join(format!("r{:03}_{r:.6}", points.len()));
        let p = point(scene, r0, r, n, &dir, out)?;
        let v = p.keeps_state.then_some(p.energy_per_area);
        points.push(p);
        Ok::<_, RstarError>(v)
    })?;
    let Some(m) = found else {
        let p = &points[0];
        return Err(RstarError::StartLosesState {
            radius: r0,
            n,
            found: p.n_particles,
            counts: p.coordination_counts.clone(),
            converged: p.converged,
        });
    };
    let at = |x: f64| {
        points
            .iter()
            .find(|p| p.radius == x)
            .cloned()
            .expect("sampled")
    };
    let result = RstarResult {
        schema: RSTAR_SCHEMA.into(),
        schema_version: RSTAR_SCHEMA_VERSION,
        scene_name: scene.name.clone(),
        scene: serde_json::to_value(scene).expect("scene serialises"),
        particles: n,
        seed: scene.seed,
        radius_rule: r0,
        radius_rule_text: rule,
        options: opts.clone(),
        initial_bracket: [lo, hi],
        final_bracket: [m.bracket.0, m.bracket.1],
        converged: m.converged,
        excluded_lower: m.excluded_ends.0,
        excluded_upper: m.excluded_ends.1,
        r_star: m.x,
        energy_per_area_star: m.fx,
        at_r_star: at(m.x),
        at_rule: at(r0),
        points: points.clone(),
        wall_time_s: start.elapsed().as_secs_f64(),
    };
    crate::io::write_json(&out.join("rstar.json"), &result)?;
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A convex function with its minimum at 1.3: found within the tolerance, in about
    /// log(width/tol)/log(1.618) + 2 evaluations.
    #[test]
    fn golden_section_finds_an_analytic_minimum() {
        let mut calls = 0;
        let m = golden_section(0.0, 3.0, 1.0, 1e-6, 100, |x| {
            calls += 1;
            Ok::<_, ()>(Some((x - 1.3f64).powi(2) + 0.1 * (x - 1.3f64).powi(4)))
        })
        .unwrap()
        .unwrap();
        assert!(m.converged);
        assert!((m.x - 1.3).abs() < 1e-6, "{m:?}");
        assert!(m.bracket.0 <= 1.3 && 1.3 <= m.bracket.1, "{m:?}");
        let expected = (3.0f64 / 1e-6).ln() / 1.618_033_988_7f64.ln() + 3.0;
        assert!((calls as f64) <= expected + 1.0, "{calls} calls");
    }

    /// Points below 1.0 are excluded and the function falls toward them: the minimum is the edge
    /// of the valid range, found from above within the tolerance, and the lower end is flagged.
    #[test]
    fn excluded_points_shrink_the_bracket_to_the_valid_edge() {
        let m = golden_section(0.5, 2.0, 1.5, 1e-4, 200, |x| {
            Ok::<_, ()>((x >= 1.0).then_some(x * x))
        })
        .unwrap()
        .unwrap();
        assert!(m.x >= 1.0 && m.x - 1.0 < 2e-4, "{m:?}");
        assert!(m.excluded_ends.0 && !m.excluded_ends.1, "{m:?}");
        assert!(m.converged);
        // An interior minimum inside a valid range narrower than the bracket; no point is
        // evaluated twice across the restarts.
        let mut xs = Vec::new();
        let m = golden_section(0.0, 4.0, 2.0, 1e-5, 200, |x| {
            xs.push(x);
            Ok::<_, ()>((0.9..3.5).contains(&x).then_some((x - 2.6f64).powi(2)))
        })
        .unwrap()
        .unwrap();
        assert!((m.x - 2.6).abs() < 1e-5, "{m:?}");
        assert_eq!(m.excluded_ends, (false, false), "{m:?}");
        xs.sort_by(f64::total_cmp);
        assert!(xs.windows(2).all(|w| w[1] - w[0] > 1e-12), "{xs:?}");
        // Excluded start: no minimum.
        let none = golden_section(0.0, 1.0, 0.5, 1e-3, 10, |_| Ok::<_, ()>(None)).unwrap();
        assert!(none.is_none());
    }

    /// A point excluded early cuts the lower end, but the minimum (1.02) lies well inside the
    /// valid range: the final bracket is interior and no end is flagged.
    #[test]
    fn an_early_exclusion_does_not_flag_an_interior_minimum() {
        let m = golden_section(0.94, 1.06, 1.0, 1e-4, 200, |x| {
            Ok::<_, ()>((x >= 0.99).then_some((x - 1.02f64).powi(2)))
        })
        .unwrap()
        .unwrap();
        assert!((m.x - 1.02).abs() < 1e-4, "{m:?}");
        assert!(m.bracket.0 > 1.0, "{m:?}");
        assert_eq!(m.excluded_ends, (false, false), "{m:?}");
    }

    /// The evaluation budget ends the search, flagged as not converged.
    #[test]
    fn budget_ends_the_search_unconverged() {
        let mut calls = 0;
        let m = golden_section(0.0, 1.0, 0.5, 1e-9, 6, |x| {
            calls += 1;
            Ok::<_, ()>(Some((x - 0.2f64).abs()))
        })
        .unwrap()
        .unwrap();
        assert_eq!(calls, 6);
        assert!(!m.converged);
    }
}
