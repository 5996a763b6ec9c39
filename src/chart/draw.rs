//! The charts: each an SVG with a JSON of every plotted point ([`write_chart`]), drawn from the
//! [`Summary`] of a chart run.

use super::*;

/// A guide line of slope `p` through the point of `pts` with the largest x, spanning their x.
pub(super) fn guide(pts: &[(f64, f64)], p: f64, label: &str) -> Option<Series> {
    let ok: Vec<&(f64, f64)> = pts.iter().filter(|q| q.0 > 0.0 && q.1 > 0.0).collect();
    let top = ok.iter().copied().max_by(|a, b| a.0.total_cmp(&b.0))?;
    let xmin = ok.iter().map(|q| q.0).fold(f64::INFINITY, f64::min);
    let mut s = Series::new(
        label,
        vec![*top, (xmin, top.1 * (xmin / top.0).powf(p))],
        Style::Line,
    );
    s.color = Some("#7f7f7f".into());
    Some(s)
}

/// Write `<name>.svg` and `<name>.json` (every plotted point, the command, and `data`).
pub(crate) fn write_chart(
    out: &Path,
    name: &str,
    plot: &LinePlot,
    command: &str,
    data: Value,
    files: &mut Vec<PathBuf>,
) -> Result<()> {
    let svg = out.join(format!("{name}.svg"));
    write_atomic(&svg, line_plot_svg(plot).as_bytes())?;
    let series: Vec<Value> = plot
        .series
        .iter()
        .map(|s| {
            json!({
                "label": s.label,
                "style": format!("{:?}", s.style),
                "points": s.points.iter().map(|&(x, y)| json!([x, y])).collect::<Vec<_>>(),
            })
        })
        .collect();
    let js = out.join(format!("{name}.json"));
    write_json(
        &js,
        &json!({
            "command": command,
            "image": format!("{name}.svg"),
            "title": plot.title,
            "x_label": plot.x_label,
            "y_label": plot.y_label,
            "log_x": plot.log_x,
            "log_y": plot.log_y,
            "series": series,
            "data": data,
        }),
    )?;
    files.push(svg);
    files.push(js);
    Ok(())
}

pub(super) fn log_plot(title: &str, x_label: &str, y_label: &str, series: Vec<Series>) -> LinePlot {
    LinePlot {
        title: title.into(),
        x_label: x_label.into(),
        y_label: y_label.into(),
        series,
        log_x: true,
        log_y: true,
        width: 860.0,
        height: 500.0,
        ..LinePlot::default()
    }
}

pub(super) fn scheme_label(s: Scheme) -> &'static str {
    match s {
        Scheme::Linearized => "linearized (paper)",
        Scheme::Stabilized => "stabilized",
    }
}

pub(super) fn draw_charts(
    out: &Path,
    cmd: &str,
    s: &Summary,
    files: &mut Vec<PathBuf>,
) -> Result<()> {
    let plan = &s.plan;
    let schemes = [Scheme::Stabilized, Scheme::Linearized];
    // 1a. error against wall time, one chart per quantity.
    for (k, q) in QUANTITIES.iter().enumerate() {
        let mut series = Vec::new();
        // (wall time, error) of one scheme's runs of a series, and the swept parameter.
        let wall_errors = |series: &[SteadyPoint],
                           r: &SteadyPoint,
                           sch: Scheme,
                           swept: fn(&SteadyPoint) -> f64| {
            let runs: Vec<&SteadyPoint> = series.iter().filter(|p| p.scheme == sch).collect();
            let pts: Vec<(f64, f64)> = runs
                .iter()
                .map(|p| (p.wall_time_s, rel_err(p.values[k], r.values[k])))
                .collect();
            let swept: Vec<f64> = runs.iter().map(|p| swept(p)).collect();
            (pts, span(&swept))
        };
        if let Some(r) = &s.reference_h {
            for sch in schemes {
                let (pts, hs) = wall_errors(&s.h_series, r, sch, |p| p.h);
                series.push(Series::new(
                    format!("{}: h = {hs}, τ = {}", scheme_name(sch), plan.tau_h),
                    pts,
                    Style::LineMarkers,
                ));
            }
        }
        if let Some(r) = &s.reference_tau {
            for sch in schemes {
                let (pts, ts) = wall_errors(&s.tau_series, r, sch, |p| p.tau);
                series.push(Series::new(
                    format!("{}: τ = {ts}, h = {}", scheme_name(sch), plan.h_tau),
                    pts,
                    Style::Markers,
                ));
            }
        }
        let plot = log_plot(
            &format!(
                "Steady {q} (N = 42) vs wall time; references h = {}, τ = {}",
                plan.h_ref, plan.tau_steady_ref
            ),
            "wall time to steady state [s]",
            &format!("relative error of {q} [dimensionless]"),
            series,
        );
        write_chart(
            out,
            &format!("error_vs_wall_{}", QUANTITY_FILES[k]),
            &plot,
            cmd,
            json!({
                "quantity": q,
                "reference_h": s.reference_h,
                "reference_tau": s.reference_tau,
                "h_series": s.h_series,
                "tau_series": s.tau_series,
                "note": "error = |q - q_ref| / |q_ref|; reference points (error 0) are not drawn",
            }),
            files,
        )?;
    }

    // 1b. order in h.
    if let Some(r) = &s.reference_h {
        let mut series = Vec::new();
        let mut first = Vec::new();
        for (k, q) in QUANTITIES.iter().enumerate() {
            let pts = stabilized_h_errors(&s.h_series, k, r);
            if k == 0 {
                first = pts.clone();
            }
            let ord = s
                .order_h
                .get(*q)
                .and_then(|m| m.get(scheme_name(Scheme::Stabilized)).copied())
                .flatten();
            series.push(Series::new(
                format!(
                    "{q}, stabilized (order {})",
                    ord.map_or("-".into(), |o| format!("{o:.2}"))
                ),
                pts,
                Style::LineMarkers,
            ));
        }
        let lin: Vec<(f64, f64)> = s
            .h_series
            .iter()
            .filter(|p| p.scheme == Scheme::Linearized)
            .map(|p| (p.h_mean, rel_err(p.values[0], r.values[0])))
            .collect();
        series.push(Series::new("F per area, linearized", lin, Style::Markers));
        let coarse: Vec<(f64, f64)> = s
            .h_coarse
            .iter()
            .map(|p| (p.h_mean, rel_err(p.values[0], r.values[0])))
            .collect();
        if !coarse.is_empty() {
            series.push(Series::new(
                "F per area, stabilized, h ≥ 1.2 (not fitted)",
                coarse,
                Style::Markers,
            ));
        }
        series.extend(guide(&first, 2.0, "slope 2 (guide)"));
        let plot = log_plot(
            &format!(
                "Stage one, N = 42: steady-state error against mesh size (τ = {}, reference h = {})",
                plan.tau_h, plan.h_ref
            ),
            &format!("mean edge length h [{LENGTH_UNIT}]"),
            "relative error [dimensionless]",
            series,
        );
        write_chart(
            out,
            "order_h",
            &plot,
            cmd,
            json!({
                "reference": r,
                "h_series": s.h_series,
                "h_coarse": s.h_coarse,
                "order_h": s.order_h,
                "fit": "least-squares slope of log error against log h over the points with h >= 2 h_ref",
            }),
            files,
        )?;
    }

    // 1c. order in τ: transient F(t = 20), and the steady F.
    {
        let mut series = Vec::new();
        let mut first = Vec::new();
        if let Some(r) = &s.reference_transient {
            for sch in schemes {
                let pts: Vec<(f64, f64)> = s
                    .transient
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| (p.tau, rel_err(p.energy_per_area, r.energy_per_area)))
                    .collect();
                if first.is_empty() {
                    first = pts.clone();
                }
                let ord = s
                    .order_tau_transient
                    .get(scheme_name(sch))
                    .copied()
                    .flatten();
                series.push(Series::new(
                    format!(
                        "{}: F(t = {}) (order {})",
                        scheme_name(sch),
                        plan.t_transient,
                        ord.map_or("-".into(), |o| format!("{o:.2}"))
                    ),
                    pts,
                    Style::LineMarkers,
                ));
            }
        }
        if let Some(r) = &s.reference_tau {
            for sch in schemes {
                let pts: Vec<(f64, f64)> = s
                    .tau_series
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| (p.tau, rel_err(p.values[0], r.values[0])))
                    .collect();
                series.push(Series::new(
                    format!("{}: steady F", scheme_name(sch)),
                    pts,
                    Style::Markers,
                ));
            }
        }
        series.extend(guide(&first, 1.0, "slope 1 (guide)"));
        let plot = log_plot(
            &format!(
                "Stage one, N = 42, h = {}: energy error against time step",
                plan.h_tau
            ),
            &format!("time step τ [{TIME_UNIT}]"),
            "relative error of F per area [dimensionless]",
            series,
        );
        write_chart(
            out,
            "order_tau",
            &plot,
            cmd,
            json!({
                "reference_transient": s.reference_transient,
                "reference_steady": s.reference_tau,
                "transient": s.transient,
                "tau_series": s.tau_series,
                "order_tau_transient": s.order_tau_transient,
                "note": "transient: F at t = t_transient against the stabilized run at tau_tr_ref (both schemes discretise the same semi-discrete flow); steady: against the stabilized steady state at tau_steady_ref",
            }),
            files,
        )?;
        // The transient against wall time.
        let mut series = Vec::new();
        if let Some(r) = &s.reference_transient {
            for sch in schemes {
                let pts: Vec<(f64, f64)> = s
                    .transient
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| (p.wall_time_s, rel_err(p.energy_per_area, r.energy_per_area)))
                    .collect();
                let ts: Vec<f64> = s
                    .transient
                    .iter()
                    .filter(|p| p.scheme == sch)
                    .map(|p| p.tau)
                    .collect();
                series.push(Series::new(
                    format!("{}: τ = {}", scheme_name(sch), fmt_list(&ts)),
                    pts,
                    Style::LineMarkers,
                ));
            }
        }
        let plot = log_plot(
            &format!(
                "Stage one, N = 42, h = {}: F(t = {}), error against wall time",
                plan.h_tau, plan.t_transient
            ),
            &format!("wall time to t = {} [s]", plan.t_transient),
            &format!(
                "relative error of F(t = {}) per area [dimensionless]",
                plan.t_transient
            ),
            series,
        );
        write_chart(
            out,
            "transient_error_vs_wall",
            &plot,
            cmd,
            json!({"reference": s.reference_transient, "transient": s.transient}),
            files,
        )?;
    }

    // 2. stability map.
    {
        let mut series = Vec::new();
        let mut configs: Vec<(Scheme, f64, String)> = Vec::new();
        for r in &s.stability {
            let k = (r.scheme, r.stabilization, r.start.clone());
            if !configs.contains(&k) {
                configs.push(k);
            }
        }
        for (sch, st, start) in configs {
            let rows: Vec<&StabilityRow> = s
                .stability
                .iter()
                .filter(|r| r.scheme == sch && r.stabilization == st && r.start == start)
                .collect();
            let pts: Vec<(f64, f64)> = rows
                .iter()
                .filter_map(|r| r.limit.largest_stable().map(|t| (r.h_mean, t)))
                .collect();
            let capped = rows
                .iter()
                .all(|r| matches!(r.limit, StabilityLimit::AtLeast { .. }));
            let name = match sch {
                Scheme::Linearized => format!("linearized, {start}"),
                Scheme::Stabilized => format!("stabilized, S = {st}, {start}"),
            };
            series.push(Series::new(
                if capped {
                    format!("{name}: stable at the cap τ = {}", plan.tau_search.1)
                } else {
                    format!("{name}: largest stable τ")
                },
                pts,
                Style::LineMarkers,
            ));
        }
        let hs: Vec<f64> = s.stability.iter().map(|r| r.h_mean).collect();
        let (hmin, hmax) = hs
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &h| (a.min(h), b.max(h)));
        if hmax > 0.0 {
            let mut cap = Series::new(
                format!("search range top τ = {}", plan.tau_search.1),
                vec![(hmin, plan.tau_search.1), (hmax, plan.tau_search.1)],
                Style::Line,
            );
            cap.color = Some("#7f7f7f".into());
            series.push(cap);
        }
        let mut plot = log_plot(
            "Stage one, R = 12.34 (N = 42): stability map (energy checked every step)",
            &format!("mean edge length h [{LENGTH_UNIT}]"),
            &format!("largest stable time step τ [{TIME_UNIT}]"),
            series,
        );
        // Room above the cap line, legend where no h is measured.
        plot.y_range = Some((0.1, 10.0 * plan.tau_search.1));
        plot.legend = crate::plot::LegendPos::BottomRight;
        write_chart(
            out,
            "stability_map",
            &plot,
            cmd,
            json!({
                "rows": s.stability,
                "search": {"range": plan.tau_search, "ratio": plan.tau_ratio},
                "stable_means": "stage1::run returns an artifact: no non-finite value, no energy rise > ENERGY_RISE_TOL between checks (check_interval 1), the particle analysis succeeds",
            }),
            files,
        )?;
    }

    // 3a. neighbour counts.
    {
        let mut mis = Vec::new();
        let mut charge = Vec::new();
        for &seed in &plan.seeds {
            let p: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.seed == seed).collect();
            mis.push(Series::new(
                format!("seed {seed}: count differs"),
                p.iter().map(|q| (q.radius, q.mismatch_fraction)).collect(),
                Style::LineMarkers,
            ));
            charge.push(Series::new(
                format!("Euclidean 1.5a, seed {seed}"),
                p.iter()
                    .map(|q| (q.radius, q.euclid_charge as f64))
                    .collect(),
                Style::LineMarkers,
            ));
        }
        let defect_mis: Vec<(f64, f64)> = plan
            .radii
            .iter()
            .filter_map(|&r| {
                let v: Vec<f64> = s
                    .neighbours
                    .iter()
                    .filter(|p| p.radius == r)
                    .map(|p| p.defect_mismatch_fraction)
                    .collect();
                (!v.is_empty()).then(|| (r, v.iter().sum::<f64>() / v.len() as f64))
            })
            .collect();
        mis.push(Series::new(
            "defect status (n ≠ 6) differs, mean over seeds",
            defect_mis,
            Style::Line,
        ));
        let mut dl = Series::new(
            "Delaunay (every run)",
            s.neighbours
                .iter()
                .map(|q| (q.radius, q.delaunay_charge as f64))
                .collect(),
            Style::Markers,
        );
        dl.color = Some("#000000".into());
        charge.push(dl);
        let lin = |title: &str, y: &str, series: Vec<Series>| LinePlot {
            title: title.into(),
            x_label: format!("sphere radius R [{LENGTH_UNIT}]"),
            y_label: y.into(),
            series,
            width: 760.0,
            height: 480.0,
            ..LinePlot::default()
        };
        let data = json!({
            "runs": s.neighbours,
            "failures": s.neighbour_failures,
            "rule": "Euclidean: n_i = #{j : |p_i - p_j| < 1.5 a}; Delaunay: degree in the convex hull of the particles",
        });
        write_chart(
            out,
            "neighbours_misclassified",
            &lin(
                "Random starts: particles whose Euclidean 1.5a count differs from Delaunay",
                "fraction of particles [dimensionless]",
                mis,
            ),
            cmd,
            data.clone(),
            files,
        )?;
        write_chart(
            out,
            "neighbours_charge",
            &lin(
                "Random starts: topological charge Σ(6 − n) of the two neighbour counts (12 expected)",
                "Σ(6 − n) [dimensionless]",
                charge,
            ),
            cmd,
            data.clone(),
            files,
        )?;
        let pts: Vec<(f64, f64)> = s
            .neighbours
            .iter()
            .map(|p| (p.nn_distance_over_a, p.mismatch_fraction))
            .collect();
        let th = 1.5 / 3f64.sqrt();
        let mut thl = Series::new(
            "d = 1.5a/√3 ≈ 0.87a (flat-lattice threshold)",
            vec![(th, 0.0), (th, 1.0)],
            Style::Line,
        );
        thl.color = Some("#7f7f7f".into());
        let plot = LinePlot {
            title: "Random starts: Euclidean misclassification against particle spacing".into(),
            x_label: "mean nearest-neighbour distance d / a [dimensionless]".into(),
            y_label: "fraction of particles whose count differs [dimensionless]".into(),
            series: vec![
                Series::new("runs (R = 4 … 12, all seeds)", pts, Style::Markers),
                thl,
            ],
            width: 760.0,
            height: 480.0,
            legend: crate::plot::LegendPos::BottomLeft,
            ..LinePlot::default()
        };
        write_chart(out, "neighbours_vs_spacing", &plot, cmd, data, files)?;
    }

    // 3b. VBS.
    {
        let acc: Vec<(f64, f64)> = s
            .vbs
            .iter()
            .filter(|p| p.accepted)
            .map(|p| (p.beta, p.condition))
            .collect();
        let rej: Vec<(f64, f64)> = s
            .vbs
            .iter()
            .filter(|p| !p.accepted)
            .map(|p| (p.beta, p.condition))
            .collect();
        let betas: Vec<f64> = s.vbs.iter().map(|p| p.beta).collect();
        let (bmin, bmax) = betas
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &x| (a.min(x), b.max(x)));
        let mut series = vec![
            Series::new("accepted by Vbs::new", acc, Style::LineMarkers),
            Series::new(
                "refused: StiffnessError::IllConditioned",
                rej,
                Style::Markers,
            ),
        ];
        if bmax > 0.0 {
            let mut lim = Series::new(
                format!("VBS_MAX_CONDITION = {VBS_MAX_CONDITION:e}"),
                vec![(bmin, VBS_MAX_CONDITION), (bmax, VBS_MAX_CONDITION)],
                Style::Line,
            );
            lim.color = Some("#7f7f7f".into());
            series.push(lim);
        }
        let data = json!({"source": s.vbs_source, "points": s.vbs,
            "smooth_reference": "g_ref(x) = mean_hex(g) + (mean_pent(g) - mean_hex(g)) * sum_k exp(-|x - P_k|^2 / (2 sigma^2)), sigma = a/2, P_k the pentamers",
            "midpoints": "midpoints of the Delaunay (convex hull) edges of the particles, projected onto the sphere"});
        write_chart(
            out,
            "vbs_condition",
            &log_plot(
                "VBS Gaussian RBF on the N = 42 particles: condition number of exp(−β|p_i − p_j|²)",
                "shape parameter β [1 / (PFC length)²]",
                "2-norm condition number [dimensionless]",
                series,
            ),
            cmd,
            data.clone(),
            files,
        )?;
        let pick = |f: &dyn Fn(&VbsPoint) -> Option<f64>| -> Vec<(f64, f64)> {
            s.vbs
                .iter()
                .filter_map(|p| f(p).map(|e| (p.beta, e)))
                .collect()
        };
        let series = vec![
            Series::new(
                "smooth g_ref at edge midpoints",
                pick(&|p| p.midpoint_error_smooth),
                Style::LineMarkers,
            ),
            Series::new(
                "smooth g_ref, leave-one-out",
                pick(&|p| p.loo_error_smooth),
                Style::LineMarkers,
            ),
            Series::new(
                "stage-one g, leave-one-out",
                pick(&|p| p.loo_error_g),
                Style::LineMarkers,
            ),
        ];
        write_chart(
            out,
            "vbs_error",
            &log_plot(
                "VBS Gaussian RBF on the N = 42 particles: interpolation error against β",
                "shape parameter β [1 / (PFC length)²]",
                "max |g̃ − g| / range(g) [dimensionless]",
                series,
            ),
            cmd,
            data,
            files,
        )?;
    }
    Ok(())
}
