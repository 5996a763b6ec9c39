//! Runs of the measurements: steady and transient stage-one runs, the stability bisection and its
//! probes, the neighbour-rule and VBS sweeps, and the fits of their errors.

use super::*;

// ---------------------------------------------------------------------------------------------
// Scenes and runs
// ---------------------------------------------------------------------------------------------

pub(super) fn scheme_name(s: Scheme) -> &'static str {
    match s {
        Scheme::Linearized => "linearized",
        Scheme::Stabilized => "stabilized",
    }
}

/// A scene from JSON, validated like a scene file (so a bad plan is an error, not a panic).
pub(super) fn make_scene(v: Value) -> Result<PfcScene> {
    let sc: PfcScene = serde_json::from_value(v)?;
    sc.validate("chart scene")?;
    Ok(sc)
}

/// The deterministic start of parts 1 and 2: Gaussian bumps at the 42 points of the relaxed
/// frequency-2 geodesic icosahedron, R from N = 42 (12.34), no noise.
pub fn ico42_scene(
    h: f64,
    tau: f64,
    scheme: Scheme,
    stabilization: f64,
    check_interval: usize,
    tolerance: f64,
) -> Result<PfcScene> {
    make_scene(json!({
        "name": format!("chart_ico42_{}_h{h}_tau{tau}", scheme_name(scheme)),
        "particles": 42,
        "h": h,
        "init": {"kind": "icosahedral", "frequency": 2},
        "tau": tau,
        "scheme": scheme_name(scheme),
        "stabilization": stabilization,
        "check_interval": check_interval,
        "tolerance": tolerance,
        "t_max": f64::max(5000.0, tau),
    }))
}

/// A probe scene of the stability map: the icosahedral start, or a random one (amplitude 0.1)
/// at the same R; the energy is checked every step.
pub(super) fn stability_scene(
    h: f64,
    tau: f64,
    scheme: Scheme,
    stabilization: f64,
    random_seed: Option<u64>,
) -> Result<PfcScene> {
    match random_seed {
        None => ico42_scene(h, tau, scheme, stabilization, 1, 1e-7),
        Some(seed) => make_scene(json!({
            "name": format!("chart_random42_{}_h{h}_tau{tau}", scheme_name(scheme)),
            "particles": 42,
            "h": h,
            "init": {"kind": "random", "amplitude": 0.1},
            "seed": seed,
            "tau": tau,
            "scheme": scheme_name(scheme),
            "stabilization": stabilization,
            "check_interval": 1,
            "t_max": f64::max(5000.0, tau),
        })),
    }
}

pub(super) fn quiet() -> RunOptions {
    RunOptions {
        progress: false,
        ..RunOptions::default()
    }
}

/// One steady-state run of part 1.
#[derive(Clone, Debug, Serialize)]
pub struct SteadyPoint {
    pub scheme: Scheme,
    pub stabilization: f64,
    /// Requested h and the mesh's mean edge length.
    pub h: f64,
    pub h_mean: f64,
    pub vertices: usize,
    pub tau: f64,
    pub steps: usize,
    pub simulated_time: f64,
    /// Wall time to the steady state (setup included), as the driver measures it.
    pub wall_time_s: f64,
    pub converged: bool,
    pub stop_reason: String,
    pub n_particles: usize,
    pub pentamers: usize,
    pub hexamers: usize,
    pub energy: f64,
    /// Area of the flat mesh (Σ of the lumped masses), the domain of the discrete energy.
    pub area: f64,
    /// [`QUANTITIES`]: F / area, mean e and g over pentamers and over hexamers.
    pub values: [f64; 5],
    /// (t, F) at the first check with t ≥ 100 (when most runs are already steady), to show a
    /// late drift.
    pub energy_t100: Option<(f64, f64)>,
}

/// Measure a stage-one artifact.
pub(super) fn steady_point(scene: &PfcScene, art: &DefectsArtifact) -> SteadyPoint {
    let area = SphereMesh::geodesic(art.mesh.frequency, art.resolved.radius).area();
    let s = &art.summary;
    let v = |x: Option<f64>| x.unwrap_or(f64::NAN);
    SteadyPoint {
        scheme: scene.scheme,
        stabilization: scene.stabilization,
        h: scene.h,
        h_mean: art.mesh.edge_length_mean,
        vertices: art.mesh.vertices,
        tau: scene.tau,
        steps: art.run.steps,
        simulated_time: art.run.simulated_time,
        wall_time_s: art.run.wall_time_s,
        converged: art.run.converged,
        stop_reason: art.run.stop_reason.clone(),
        n_particles: s.n_particles,
        pentamers: s.pentamers.count,
        hexamers: s.hexamers.count,
        energy: art.run.final_energy,
        area,
        values: [
            art.run.final_energy / area,
            v(s.pentamers.mean_energy_density),
            v(s.hexamers.mean_energy_density),
            v(s.pentamers.mean_g),
            v(s.hexamers.mean_g),
        ],
        energy_t100: art
            .run
            .energy_history
            .iter()
            .find(|(t, _)| *t >= 100.0)
            .copied(),
    }
}

/// Run a scene to its steady state in `dir` and measure it; the run directory is removed after a
/// success unless `keep` (a failure keeps the driver's checkpoint there).
pub fn steady_run(scene: &PfcScene, dir: &Path, keep: bool) -> Result<SteadyPoint, Stage1Error> {
    let _ = std::fs::remove_dir_all(dir);
    let art = stage1::run(scene, dir, &quiet())?;
    if !keep {
        let _ = std::fs::remove_dir_all(dir);
    }
    Ok(steady_point(scene, &art))
}

/// F at a fixed simulated time (part 1, transient).
#[derive(Clone, Debug, Serialize)]
pub struct TransientPoint {
    pub scheme: Scheme,
    pub stabilization: f64,
    pub h: f64,
    pub tau: f64,
    pub t: f64,
    pub steps: usize,
    pub wall_time_s: f64,
    pub energy: f64,
    pub energy_per_area: f64,
}

/// Step a scene to simulated time `t` (τ must divide t) and return F(t); an energy rise beyond
/// [`ENERGY_RISE_TOL`] or a non-finite state is an error, as in the stage-one driver.
pub fn transient_run(scene: &PfcScene, t: f64) -> Result<TransientPoint> {
    let n = (t / scene.tau).round();
    if !(n >= 1.0 && (n * scene.tau - t).abs() <= 1e-9 * t) {
        bail!("τ = {} does not divide t = {t}", scene.tau);
    }
    let start = Instant::now();
    let mut sim = Simulation::from_scene(scene)?;
    let mut e_prev = sim.energy();
    for _ in 0..n as usize {
        sim.step()?;
        let e = sim.energy();
        if !e.is_finite() || e - e_prev > ENERGY_RISE_TOL * e_prev.abs() {
            bail!(
                "{} scheme, τ = {}: energy {e_prev} -> {e} at t = {}: unstable",
                scheme_name(scene.scheme),
                scene.tau,
                sim.time
            );
        }
        e_prev = e;
    }
    let area: f64 = sim.fem.mass_lumped.iter().sum();
    Ok(TransientPoint {
        scheme: scene.scheme,
        stabilization: scene.stabilization,
        h: scene.h,
        tau: scene.tau,
        t: sim.time,
        steps: sim.steps,
        wall_time_s: start.elapsed().as_secs_f64(),
        energy: e_prev,
        energy_per_area: e_prev / area,
    })
}

// ---------------------------------------------------------------------------------------------
// Stability: bisection and probes
// ---------------------------------------------------------------------------------------------

/// Outcome of [`largest_stable`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum StabilityLimit {
    /// Stable at `stable`, unstable at `unstable`, with `unstable / stable ≤ ratio`.
    Bracketed { stable: f64, unstable: f64 },
    /// Stable at the top of the search range: no failure found up to `tau`.
    AtLeast { tau: f64 },
    /// Unstable already at the bottom of the search range.
    Below { tau: f64 },
}

impl StabilityLimit {
    /// The largest τ seen stable (the search cap for `AtLeast`), `None` for `Below`.
    pub fn largest_stable(&self) -> Option<f64> {
        match *self {
            StabilityLimit::Bracketed { stable, .. } => Some(stable),
            StabilityLimit::AtLeast { tau } => Some(tau),
            StabilityLimit::Below { .. } => None,
        }
    }
}

#[derive(Debug, PartialEq, thiserror::Error)]
pub enum BisectError {
    #[error("stability search range [{lo}, {hi}]: need 0 < lo < hi, both finite")]
    Range { lo: f64, hi: f64 },
    #[error("stability search ratio {0}: need a finite ratio > 1")]
    Ratio(f64),
}

/// Largest τ in [lo, hi] with `stable(τ)`, by bisection in log τ to a bracket `unstable/stable ≤
/// ratio`, assuming stability is monotone in τ. Probes `hi` first (one probe if it is stable),
/// then the geometric midpoints, and `lo` only if no midpoint was stable: for the paper's scheme a
/// small-τ probe is the expensive one. Returns the limit and every probe (τ, stable) in order.
pub fn largest_stable(
    lo: f64,
    hi: f64,
    ratio: f64,
    mut stable: impl FnMut(f64) -> bool,
) -> Result<(StabilityLimit, Vec<(f64, bool)>), BisectError> {
    if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi > lo) {
        return Err(BisectError::Range { lo, hi });
    }
    if !(ratio.is_finite() && ratio > 1.0) {
        return Err(BisectError::Ratio(ratio));
    }
    let mut probes = Vec::new();
    let mut probe = |t: f64, probes: &mut Vec<(f64, bool)>| {
        let s = stable(t);
        probes.push((t, s));
        s
    };
    if probe(hi, &mut probes) {
        return Ok((StabilityLimit::AtLeast { tau: hi }, probes));
    }
    let (mut a, mut b) = (lo, hi);
    let mut seen_stable = false;
    // b/a shrinks as a square root per probe, so this ends after ~log2(ln(hi/lo)/ln(ratio)).
    while b / a > ratio {
        let m = (a * b).sqrt();
        if probe(m, &mut probes) {
            a = m;
            seen_stable = true;
        } else {
            b = m;
        }
    }
    if !seen_stable && !probe(lo, &mut probes) {
        return Ok((StabilityLimit::Below { tau: lo }, probes));
    }
    Ok((
        StabilityLimit::Bracketed {
            stable: a,
            unstable: b,
        },
        probes,
    ))
}

/// One stability probe: a stage-one run with the energy checked every step.
#[derive(Clone, Debug, Serialize)]
pub struct Probe {
    pub tau: f64,
    pub stable: bool,
    /// `steady`, `t_max`, `energy_rise`, `blow_up`, `solver`, `particles` or `other`.
    pub kind: String,
    /// The driver's stop reason, or its error message.
    pub message: String,
    /// The checkpoint the driver left for a failed run (the last state that passed a check).
    pub checkpoint: Option<String>,
    pub wall_time_s: f64,
    pub n_particles: Option<usize>,
}

/// Run `scene` in `dir` and classify the outcome. A success removes `dir`; a failure keeps the
/// driver's `checkpoint.json` and names it.
pub fn probe(scene: &PfcScene, dir: &Path) -> Probe {
    let _ = std::fs::remove_dir_all(dir);
    let start = Instant::now();
    let res = stage1::run(scene, dir, &quiet());
    let wall = start.elapsed().as_secs_f64();
    match res {
        Ok(art) => {
            let _ = std::fs::remove_dir_all(dir);
            Probe {
                tau: scene.tau,
                stable: true,
                kind: if art.run.converged { "steady" } else { "t_max" }.into(),
                message: art.run.stop_reason,
                checkpoint: None,
                wall_time_s: wall,
                n_particles: Some(art.summary.n_particles),
            }
        }
        Err(e) => {
            let kind = match &e {
                Stage1Error::EnergyRise { .. } => "energy_rise",
                Stage1Error::Pfc(PfcError::BlowUp { .. }) => "blow_up",
                Stage1Error::Pfc(PfcError::Solver(_)) => "solver",
                Stage1Error::Particles(_) => "particles",
                _ => "other",
            };
            let ck = dir.join("checkpoint.json");
            Probe {
                tau: scene.tau,
                stable: false,
                kind: kind.into(),
                message: e.to_string(),
                checkpoint: ck.exists().then(|| ck.display().to_string()),
                wall_time_s: wall,
                n_particles: None,
            }
        }
    }
}

/// The stability map row of one scheme, S and h.
#[derive(Clone, Debug, Serialize)]
pub struct StabilityRow {
    pub scheme: Scheme,
    pub stabilization: f64,
    /// `icosahedral` or `random seed <k>`.
    pub start: String,
    pub h: f64,
    pub h_mean: f64,
    pub limit: StabilityLimit,
    pub probes: Vec<Probe>,
}

// ---------------------------------------------------------------------------------------------
// Where methods fail: neighbour counts and VBS
// ---------------------------------------------------------------------------------------------

/// Euclidean against Delaunay neighbour counts of one random-start run.
#[derive(Clone, Debug, Serialize)]
pub struct NeighbourPoint {
    pub radius: f64,
    pub seed: u64,
    pub converged: bool,
    pub wall_time_s: f64,
    pub n_particles: usize,
    pub delaunay_counts: BTreeMap<String, usize>,
    pub euclid_counts: BTreeMap<String, usize>,
    /// Fraction of particles whose Euclidean count differs from the Delaunay one.
    pub mismatch_fraction: f64,
    /// Fraction whose defect status (n ≠ 6) differs between the rules.
    pub defect_mismatch_fraction: f64,
    pub delaunay_charge: i64,
    pub euclid_charge: i64,
    /// Mean nearest-neighbour distance over a: the rule counts second neighbours once their
    /// distance (√3 times this on a flat lattice) falls below 1.5a, i.e. below ≈ 0.87a.
    pub nn_distance_over_a: f64,
}

pub(super) fn neighbour_point(radius: f64, seed: u64, art: &DefectsArtifact) -> NeighbourPoint {
    let p = &art.particles;
    let n = p.len().max(1) as f64;
    let diff = p
        .iter()
        .filter(|q| q.coordination != q.coordination_euclid)
        .count();
    let ddiff = p
        .iter()
        .filter(|q| (q.coordination != 6) != (q.coordination_euclid != 6))
        .count();
    NeighbourPoint {
        radius,
        seed,
        converged: art.run.converged,
        wall_time_s: art.run.wall_time_s,
        n_particles: p.len(),
        delaunay_counts: art.summary.coordination_counts.clone(),
        euclid_counts: art.summary.coordination_counts_euclid.clone(),
        mismatch_fraction: diff as f64 / n,
        defect_mismatch_fraction: ddiff as f64 / n,
        delaunay_charge: p.iter().map(|q| 6 - q.coordination as i64).sum(),
        euclid_charge: p.iter().map(|q| 6 - q.coordination_euclid as i64).sum(),
        nn_distance_over_a: mean_nn_distance(&p.iter().map(|q| q.position).collect::<Vec<_>>())
            / lattice_spacing(),
    }
}

/// Mean over the points of the distance to the nearest other point (NaN for fewer than two).
pub(super) fn mean_nn_distance(points: &[[f64; 3]]) -> f64 {
    if points.len() < 2 {
        return f64::NAN;
    }
    let sum: f64 = points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            points
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, q)| norm(crate::mesh::sub(*p, *q)))
                .fold(f64::INFINITY, f64::min)
        })
        .sum();
    sum / points.len() as f64
}

/// Unique edges (i < j) of the convex hull of points on a sphere: the particles' Delaunay edges.
pub fn hull_edges(points: &[[f64; 3]]) -> Result<Vec<(usize, usize)>, crate::mesh::HullError> {
    let mut edges = BTreeSet::new();
    for t in crate::mesh::hull_triangles(points)? {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            edges.insert((a.min(b), a.max(b)));
        }
    }
    Ok(edges.into_iter().collect())
}

/// The VBS measurements at one β.
#[derive(Clone, Debug, Serialize)]
pub struct VbsPoint {
    pub beta: f64,
    /// `Vbs::new` accepted the particle set.
    pub accepted: bool,
    /// 2-norm condition number of the interpolation matrix (also when refused).
    pub condition: f64,
    /// The typed error when refused.
    pub error: Option<String>,
    /// max |g̃ − g_ref| / range(g_ref) at the Delaunay edge midpoints, smooth reference g_ref.
    pub midpoint_error_smooth: Option<f64>,
    /// Leave-one-out max |g̃₋ᵢ(pᵢ) − g_ref(pᵢ)| / range(g_ref), smooth reference.
    pub loo_error_smooth: Option<f64>,
    /// Leave-one-out max |g̃₋ᵢ(pᵢ) − gᵢ| / range(g) for the artifact's own g.
    pub loo_error_g: Option<f64>,
}

pub(super) fn vbs(points: &[[f64; 3]], g: &[f64], beta: f64) -> Result<Vbs, StiffnessError> {
    Vbs::new(points.to_vec(), g.to_vec(), beta, 1.0, 1e-4, &[])
}

pub(super) fn range_of(v: &[f64]) -> f64 {
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    (hi - lo).max(f64::MIN_POSITIVE)
}

/// A smooth reference with the structure of the measured g: the hexamer mean plus a Gaussian
/// dip of the pentamer−hexamer difference and width σ = a/2 at each pentamer,
/// g_ref(x) = ḡ_h + (ḡ_p − ḡ_h) Σ_k exp(−|x − P_k|² / (2σ²)). (σ = a makes the 12 dips overlap
/// into a near-constant at N = 42; σ = a/2 leaves a dip of 0.27 of the difference at the
/// hexamers next to a pentamer, smooth on the particle scale.)
pub(super) fn pentamer_reference(art: &DefectsArtifact) -> impl Fn(&[f64; 3]) -> f64 {
    let gp = art.summary.pentamers.mean_g.unwrap_or(0.0);
    let gh = art.summary.hexamers.mean_g.unwrap_or(gp);
    let pent: Vec<[f64; 3]> = art
        .particles
        .iter()
        .filter(|p| p.coordination == 5)
        .map(|p| p.position)
        .collect();
    let s2 = (0.5 * lattice_spacing()).powi(2);
    move |x: &[f64; 3]| {
        gh + (gp - gh)
            * pent
                .iter()
                .map(|p| (-norm(crate::mesh::sub(*x, *p)).powi(2) / (2.0 * s2)).exp())
                .sum::<f64>()
    }
}

/// Leave-one-out max error over the points, relative to the range of `g`; `None` if any
/// reduced system is refused.
pub(super) fn loo_error(points: &[[f64; 3]], g: &[f64], truth: &[f64], beta: f64) -> Option<f64> {
    let mut worst = 0.0f64;
    for i in 0..points.len() {
        let pts: Vec<[f64; 3]> = (0..points.len())
            .filter(|&j| j != i)
            .map(|j| points[j])
            .collect();
        let vals: Vec<f64> = (0..g.len()).filter(|&j| j != i).map(|j| g[j]).collect();
        let v = vbs(&pts, &vals, beta).ok()?;
        worst = worst.max((v.g_tilde(points[i]) - truth[i]).abs());
    }
    Some(worst / range_of(truth))
}

/// Condition number, typed error and interpolation errors of the VBS over `betas`, for the
/// particles `points` with values `g` on a sphere of radius `radius`; `g_ref` is the smooth
/// reference whose samples at the particles are interpolated and compared at the Delaunay edge
/// midpoints (projected onto the sphere).
pub fn vbs_sweep(
    points: &[[f64; 3]],
    g: &[f64],
    radius: f64,
    betas: &[f64],
    g_ref: &dyn Fn(&[f64; 3]) -> f64,
) -> Result<Vec<VbsPoint>, String> {
    if points.len() != g.len() || points.is_empty() {
        return Err(format!("{} points, {} values", points.len(), g.len()));
    }
    let edges = hull_edges(points).map_err(|e| e.to_string())?;
    let mids: Vec<[f64; 3]> = edges
        .iter()
        .map(|&(i, j)| {
            let m = scale(crate::mesh::add(points[i], points[j]), 0.5);
            scale(m, radius / norm(m).max(f64::MIN_POSITIVE))
        })
        .collect();
    let ref_pts: Vec<f64> = points.iter().map(g_ref).collect();
    let ref_mid: Vec<f64> = mids.iter().map(g_ref).collect();
    let ref_range = range_of(&[ref_pts.clone(), ref_mid.clone()].concat());
    Ok(betas
        .iter()
        .map(|&beta| {
            let smooth = vbs(points, &ref_pts, beta);
            let own = vbs(points, g, beta);
            let (accepted, condition, error) = match &own {
                Ok(v) => (true, v.condition, None),
                Err(e) => {
                    let c = match e {
                        StiffnessError::IllConditioned { condition, .. }
                        | StiffnessError::SolveFailed { condition, .. } => *condition,
                        _ => f64::NAN,
                    };
                    (false, c, Some(e.to_string()))
                }
            };
            let midpoint_error_smooth = smooth.as_ref().ok().map(|v| {
                mids.iter()
                    .zip(&ref_mid)
                    .map(|(m, r)| (v.g_tilde(*m) - r).abs())
                    .fold(0.0, f64::max)
                    / ref_range
            });
            VbsPoint {
                beta,
                accepted,
                condition,
                error,
                midpoint_error_smooth,
                loo_error_smooth: smooth
                    .is_ok()
                    .then(|| loo_error(points, &ref_pts, &ref_pts, beta))
                    .flatten(),
                loo_error_g: own.is_ok().then(|| loo_error(points, g, g, beta)).flatten(),
            }
        })
        .collect())
}

// ---------------------------------------------------------------------------------------------
// Fits and charts
// ---------------------------------------------------------------------------------------------

/// Least-squares slope of log y against log x over the points with positive finite x and y;
/// `None` with fewer than two such points or no spread in x.
pub fn log_slope(points: &[(f64, f64)]) -> Option<f64> {
    let p: Vec<(f64, f64)> = points
        .iter()
        .filter(|(x, y)| x.is_finite() && y.is_finite() && *x > 0.0 && *y > 0.0)
        .map(|(x, y)| (x.ln(), y.ln()))
        .collect();
    if p.len() < 2 {
        return None;
    }
    let n = p.len() as f64;
    let mx = p.iter().map(|q| q.0).sum::<f64>() / n;
    let my = p.iter().map(|q| q.1).sum::<f64>() / n;
    let sxx: f64 = p.iter().map(|q| (q.0 - mx).powi(2)).sum();
    let sxy: f64 = p.iter().map(|q| (q.0 - mx) * (q.1 - my)).sum();
    (sxx > 1e-12).then(|| sxy / sxx)
}

pub(super) fn rel_err(q: f64, reference: f64) -> f64 {
    (q - reference).abs() / reference.abs().max(f64::MIN_POSITIVE)
}
