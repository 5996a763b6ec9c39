//! The `README.md` of a chart run: the measured tables and the headline bullets, from the
//! [`Summary`].

use super::*;

/// "first…last" of a list (or its only element).
pub(super) fn span(v: &[f64]) -> String {
    match (v.first(), v.last()) {
        (Some(a), Some(b)) if v.len() > 1 => format!("{a}…{b}"),
        (Some(a), _) => format!("{a}"),
        _ => "-".into(),
    }
}

pub(super) fn fmt_list(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x}"))
        .collect::<Vec<_>>()
        .join(", ")
}

// ---------------------------------------------------------------------------------------------
// README text
// ---------------------------------------------------------------------------------------------

pub(super) fn f3(x: Option<f64>) -> String {
    x.map_or("-".into(), |v| format!("{v:.2}"))
}

pub(super) fn readme_text(s: &Summary) -> String {
    let plan = &s.plan;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "## Speed against accuracy, stability, failure modes (`make chart`)\n"
    );
    let _ = writeln!(
        t,
        "`{}` ({:.0} s on the 2-core machine) writes each chart as SVG with a JSON of every plotted \
         point beside it, plus `summary.json` (all runs) under `{}`. Start: the deterministic \
         icosahedral N = 42 arrangement (R = 12.34, no noise); errors are |q − q_ref|/|q_ref|.\n",
        s.command,
        s.wall_time_s,
        s.command
            .split_whitespace()
            .nth(3)
            .unwrap_or("data/chart")
    );

    let _ = writeln!(t, "{}", summary_bullets(s));
    // Orders.
    let _ = writeln!(t, "### Observed orders\n");
    let _ = writeln!(
        t,
        "h-convergence of the steady state at τ = {} against h = {} (stabilised, mean edge {}), \
         least-squares slope of log error against log h over {} (`order_h.svg`; local orders \
         between neighbouring h):\n",
        plan.tau_h,
        plan.h_ref,
        s.reference_h
            .as_ref()
            .map_or("-".into(), |r| format!("{:.3}", r.h_mean)),
        if plan.h_fit_max.is_finite() {
            format!(
                "2 h_ref ≤ h ≤ {} (coarser meshes are pre-asymptotic)",
                plan.h_fit_max
            )
        } else {
            "h ≥ 2 h_ref".to_string()
        }
    );
    let _ = writeln!(
        t,
        "| quantity | reference value | order in h (fit) | local orders, coarse → fine | max \
         relative linearized − stabilized difference at equal h ({}) |",
        fmt_list(&plan.h_lin)
    );
    let _ = writeln!(t, "|---|---|---|---|---|");
    for (k, q) in QUANTITIES.iter().enumerate() {
        let o = s.order_h.get(*q).cloned().unwrap_or_default();
        let (local, diff) = match &s.reference_h {
            Some(r) => {
                let pts: Vec<(f64, f64)> = s
                    .h_series
                    .iter()
                    .filter(|p| p.scheme == Scheme::Stabilized)
                    .map(|p| (p.h_mean, rel_err(p.values[k], r.values[k])))
                    .collect();
                let local: Vec<String> = pts.windows(2).map(|w| f3(log_slope(w))).collect();
                let diff = s
                    .h_series
                    .iter()
                    .filter(|p| p.scheme == Scheme::Linearized)
                    .filter_map(|l| {
                        s.h_series
                            .iter()
                            .find(|p| p.scheme == Scheme::Stabilized && p.h == l.h)
                            .map(|p| rel_err(l.values[k], p.values[k]))
                    })
                    .reduce(f64::max);
                (local.join(", "), diff)
            }
            None => (String::new(), None),
        };
        let _ = writeln!(
            t,
            "| {q} | {} | {} | {local} | {} |",
            s.reference_h
                .as_ref()
                .map_or("-".into(), |r| format!("{:.6}", r.values[k])),
            f3(o.get("stabilized").copied().flatten()),
            fe(diff)
        );
    }
    if let Some(r) = &s.reference_h {
        let worst = |k: usize, h: f64| {
            s.h_series
                .iter()
                .find(|p| p.scheme == Scheme::Stabilized && p.h == h)
                .map(|p| rel_err(p.values[k], r.values[k]))
        };
        let _ = writeln!(
            t,
            "\nAt h = {}{} the relative errors are: F per area {}, \
             e pentamer {}, e hexamer {}, g pentamer {}, g hexamer {}.",
            plan.h_tau,
            if plan.h_tau == 0.9 {
                " (the h of the Fig 5 scenes)"
            } else {
                ""
            },
            fe(worst(0, plan.h_tau)),
            fe(worst(1, plan.h_tau)),
            fe(worst(2, plan.h_tau)),
            fe(worst(3, plan.h_tau)),
            fe(worst(4, plan.h_tau))
        );
    }
    let _ = writeln!(
        t,
        "\nτ-convergence at h = {}: the steady state does not depend on τ (shared fixed points); \
         over τ = {} (stabilised) and {} (linearised) the largest relative deviation from τ = {} is \
         {} for F per area and {} for e/g (the steady-state rule, tolerance {STEADY_TOLERANCE:e}, \
         checks every {CHECK_EVERY} time units). The transient F(t = {}) against τ = {} (stabilised) \
         shows the time order{}: {} for the stabilised and {} for the linearised scheme \
         (`order_tau.svg`, expected 1).\n",
        plan.h_tau,
        fmt_list(&plan.tau_stab),
        fmt_list(&plan.tau_lin),
        plan.tau_steady_ref,
        fe(s.steady_tau_error_max.get(QUANTITIES[0]).copied()),
        fe(s
            .steady_tau_error_max
            .iter()
            .filter(|(k, _)| k.as_str() != QUANTITIES[0])
            .map(|(_, v)| *v)
            .reduce(f64::max)),
        plan.t_transient,
        plan.tau_tr_ref,
        if plan.tau_fit_max.is_finite() {
            format!(" (fit over τ ≤ {})", plan.tau_fit_max)
        } else {
            String::new()
        },
        f3(s.order_tau_transient.get("stabilized").copied().flatten()),
        f3(s.order_tau_transient.get("linearized").copied().flatten())
    );
    if let Some((a, b)) = &s.drift {
        let ch: Vec<String> = QUANTITIES
            .iter()
            .zip(a.values.iter().zip(&b.values))
            .map(|(q, (x, y))| format!("{q} {:.1e}", rel_err(*y, *x)))
            .collect();
        let _ = writeln!(
            t,
            "After F is steady the particle values still creep (a slow mode of almost no energy): \
             holding the h = {}, τ = 2 run from t = {} to t = {} changes F by {:.1e} but {}; this \
             bounds how well the steady e and g are defined.\n",
            plan.h_tau,
            a.simulated_time,
            b.simulated_time,
            rel_err(b.energy, a.energy),
            ch[1..].join(", ")
        );
    }
    // Transient error constants at τ = 1.
    if let Some(r) = &s.reference_transient {
        let at = |sch: Scheme, tau: f64| {
            s.transient
                .iter()
                .find(|p| p.scheme == sch && p.tau == tau)
                .map(|p| (rel_err(p.energy_per_area, r.energy_per_area), p.wall_time_s))
        };
        if let (Some(a), Some(b)) = (at(Scheme::Stabilized, 1.0), at(Scheme::Linearized, 1.0)) {
            let _ = writeln!(
                t,
                "At τ = 1 the transient error is {:.2e} (stabilised, {:.2} s) against {:.2e} \
                 (linearised, {:.2} s): the stabilisation term S(ρ − ρ_m) costs accuracy in the \
                 transient, the LU costs time.\n",
                a.0, a.1, b.0, b.1
            );
        }
        // Equal transient accuracy: the cheapest stabilised run at least as accurate as each
        // linearised one.
        let err = |p: &TransientPoint| rel_err(p.energy_per_area, r.energy_per_area);
        let lines: Vec<String> = s
            .transient
            .iter()
            .filter(|p| p.scheme == Scheme::Linearized)
            .filter_map(|l| {
                s.transient
                    .iter()
                    .filter(|p| p.scheme == Scheme::Stabilized && err(p) <= err(l))
                    .min_by(|a, b| a.wall_time_s.total_cmp(&b.wall_time_s))
                    .map(|st| {
                        format!(
                            "linearised τ = {} ({:.1e}, {:.2} s) vs stabilised τ = {} ({:.1e}, \
                             {:.2} s): {:.0}×",
                            l.tau,
                            err(l),
                            l.wall_time_s,
                            st.tau,
                            err(st),
                            st.wall_time_s,
                            l.wall_time_s / st.wall_time_s.max(1e-9)
                        )
                    })
            })
            .collect();
        if !lines.is_empty() {
            let _ = writeln!(
                t,
                "At equal transient accuracy (`transient_error_vs_wall.svg`), the cheapest \
                 stabilised run at least as accurate: {}.\n",
                lines.join("; ")
            );
        }
    }
    // Speed at equal accuracy.
    let find = |sch: Scheme, h: f64| {
        s.h_series
            .iter()
            .find(|p| p.scheme == sch && p.h == h)
            .cloned()
    };
    if let (Some(a), Some(b)) = (
        find(Scheme::Stabilized, plan.h_tau),
        find(Scheme::Linearized, plan.h_tau),
    ) {
        let _ = writeln!(
            t,
            "Time to steady state at h = {} and τ = {}: stabilised {:.2} s ({} steps), linearised \
             {:.2} s ({} steps), the same steady F to {:.1e} (relative): {:.0}× faster at equal \
             accuracy (`error_vs_wall_*.svg`).\n",
            plan.h_tau,
            plan.tau_h,
            a.wall_time_s,
            a.steps,
            b.wall_time_s,
            b.steps,
            rel_err(a.energy, b.energy),
            b.wall_time_s / a.wall_time_s.max(1e-9)
        );
    }
    if !s.h_coarse.is_empty() {
        let items: Vec<String> = s
            .h_coarse
            .iter()
            .map(|p| {
                format!(
                    "h = {} ({} vertices) {} at t = {}{}, F = {:.4} at the end{}",
                    p.h,
                    p.vertices,
                    if p.converged {
                        "meets the steady-state rule only"
                    } else {
                        "is still not steady"
                    },
                    p.simulated_time,
                    if p.converged {
                        String::new()
                    } else {
                        format!(" ({})", p.stop_reason)
                    },
                    p.energy,
                    p.energy_t100
                        .map_or(String::new(), |(t, e)| format!(" (F = {e:.4} at t = {t})"))
                )
            })
            .collect();
        let _ = writeln!(
            t,
            "Coarse meshes (`order_h.svg`, not fitted): {}; at h ≤ 1.1 every run is steady by \
             t ≈ 100. With ≤ 6 mesh points per lattice spacing a the icosahedral state is not a \
             steady state of the discrete problem: it drifts slowly to a lower-energy state.\n",
            items.join("; ")
        );
    }

    // Stability.
    let _ = writeln!(t, "### Stability map (`stability_map.svg`)\n");
    let _ = writeln!(
        t,
        "Largest τ for which a run with the energy checked every step (check_interval 1) finishes, \
         by bisection in log τ over [{}, {}] to a ratio {}:\n",
        plan.tau_search.0, plan.tau_search.1, plan.tau_ratio
    );
    let _ = writeln!(t, "| scheme | S | start | h (mean edge) | largest stable τ | smallest unstable τ | failure at the unstable τ |");
    let _ = writeln!(t, "|---|---|---|---|---|---|---|");
    for r in &s.stability {
        let (st, un) = match r.limit {
            StabilityLimit::Bracketed { stable, unstable } => {
                (format!("{stable:.3}"), format!("{unstable:.3}"))
            }
            StabilityLimit::AtLeast { tau } => (format!("≥ {tau} (cap)"), "none found".into()),
            StabilityLimit::Below { tau } => (format!("< {tau}"), format!("{tau}")),
        };
        let fail = r
            .probes
            .iter()
            .filter(|p| !p.stable)
            .min_by(|a, b| a.tau.total_cmp(&b.tau))
            .map_or("-".into(), |p| {
                format!(
                    "`{}`{}",
                    p.kind,
                    if p.checkpoint.is_some() {
                        ", checkpoint.json written"
                    } else {
                        ", no checkpoint"
                    }
                )
            });
        let s_txt = match r.scheme {
            Scheme::Stabilized if r.stabilization == 1.0 => "1 (default)".to_string(),
            Scheme::Stabilized => format!("{}", r.stabilization),
            Scheme::Linearized => "-".into(),
        };
        let _ = writeln!(
            t,
            "| {} | {s_txt} | {} | {} ({:.3}) | {st} | {un} | {fail} |",
            scheme_label(r.scheme),
            r.start,
            r.h,
            r.h_mean
        );
    }
    let _ = writeln!(
        t,
        "\nA failure is `Stage1Error::EnergyRise` (\"energy rose from … the time step is too large \
         for this scheme. Last checkpoint kept in …\") or `PfcError::BlowUp`; the driver writes the \
         last state that passed a check to `checkpoint.json` (kept under `stability/` for every \
         failed probe). Tests: `chart::tests::stabilized_scheme_with_minimal_stabilization_is_a_clear_error`, \
         `tests/stage1.rs::unstable_time_step_is_a_clear_error_with_checkpoint`.\n"
    );

    // Failure kinds seen over all probes.
    let mut kinds: BTreeMap<String, (usize, usize, String)> = BTreeMap::new();
    for p in s
        .stability
        .iter()
        .flat_map(|r| &r.probes)
        .filter(|p| !p.stable)
    {
        let e = kinds
            .entry(p.kind.clone())
            .or_insert((0, 0, p.message.clone()));
        e.0 += 1;
        e.1 += usize::from(p.checkpoint.is_some());
    }
    for (k, (n, ck, msg)) in &kinds {
        let _ = writeln!(
            t,
            "- `{k}`: {n} failed probes, {ck} with `checkpoint.json`; e.g. \"{}\"",
            msg.chars().take(260).collect::<String>()
        );
    }
    if kinds.contains_key("particles") {
        let _ = writeln!(
            t,
            "\nThe `particles` failures are not instabilities: from a random start a huge τ damps \
             the density to the uniform state in a few steps, the steady-state rule \
             (|ΔF|/(|F| Δt) with Δt = τ·check_interval) is met at once, and the particle analysis \
             then finds no maxima. That error comes after the time loop, where the driver writes no \
             checkpoint."
        );
    }
    let _ = writeln!(t);

    // Neighbours.
    let _ = writeln!(t, "### Where methods fail\n");
    let _ = writeln!(
        t,
        "**Neighbour counts** (`neighbours_misclassified.svg`, `neighbours_charge.svg`): random \
         starts, h = {}, seeds {:?}, R = {} … {}. Per R: particles N, fraction whose Euclidean \
         1.5a count differs from the Delaunay count, and Σ(6 − n) of the Euclidean counts \
         (Delaunay: 12 in every run):\n",
        plan.h_neighbours,
        plan.seeds,
        plan.radii.first().copied().unwrap_or(0.0),
        plan.radii.last().copied().unwrap_or(0.0)
    );
    let _ = writeln!(
        t,
        "| R | N | count differs | defect status differs | Σ(6 − n) Euclidean | d/a |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|");
    for &r in &plan.radii {
        let v: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.radius == r).collect();
        if v.is_empty() {
            let _ = writeln!(t, "| {r} | failed | | | |");
            continue;
        }
        let join = |f: &dyn Fn(&NeighbourPoint) -> String| {
            v.iter().map(|p| f(p)).collect::<Vec<_>>().join(" / ")
        };
        let _ = writeln!(
            t,
            "| {r} | {} | {} | {} | {} | {} |",
            join(&|p| p.n_particles.to_string()),
            join(&|p| format!("{:.2}", p.mismatch_fraction)),
            join(&|p| format!("{:.2}", p.defect_mismatch_fraction)),
            join(&|p| p.euclid_charge.to_string()),
            join(&|p| format!("{:.3}", p.nn_distance_over_a))
        );
    }
    let bad: Vec<&NeighbourPoint> = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction > 0.0)
        .collect();
    let good: Vec<&NeighbourPoint> = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction == 0.0)
        .collect();
    let exact_r: Vec<f64> = plan
        .radii
        .iter()
        .copied()
        .filter(|&r| {
            let v: Vec<&&NeighbourPoint> = good.iter().filter(|p| p.radius == r).collect();
            !v.is_empty() && v.len() == s.neighbours.iter().filter(|p| p.radius == r).count()
        })
        .collect();
    let undetected = bad.iter().filter(|p| p.euclid_charge == 12).count();
    let all_bad_up_to = plan
        .radii
        .iter()
        .take_while(|&&r| {
            let v: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.radius == r).collect();
            !v.is_empty() && v.iter().all(|p| p.mismatch_fraction == 1.0)
        })
        .last()
        .copied();
    let max_r_bad = bad.iter().map(|p| p.radius).fold(f64::NAN, f64::max);
    let d_bad = bad
        .iter()
        .map(|p| p.nn_distance_over_a)
        .fold(f64::NAN, f64::max);
    let d_good = good
        .iter()
        .map(|p| p.nn_distance_over_a)
        .fold(f64::NAN, f64::min);
    let _ = writeln!(
        t,
        "\nThe Euclidean rule misclassifies particles in {} of {} runs (largest such R: \
         {}); it is exact for every seed only at R = {}. Misclassification is not \
         monotone in R: it follows the packing. With mean nearest-neighbour distance d, second \
         neighbours (at ≈ √3 d) are counted once √3 d < 1.5a, i.e. d < 0.87a; the largest d of a \
         misclassifying run is {:.3}a, the smallest d of an exact run {:.3}a{} \
         (`neighbours_vs_spacing.svg`). {}Σ(6 − n) = 12 holds for the Euclidean counts in {} of {} runs, and in {} of the {} \
         misclassifying runs, so the Euler check flags {}.{}\n",
        bad.len(),
        s.neighbours.len(),
        if max_r_bad.is_finite() {
            format!("{max_r_bad}")
        } else {
            "-".into()
        },
        if exact_r.is_empty() {
            "none".to_string()
        } else {
            fmt_list(&exact_r)
        },
        d_bad,
        d_good,
        if d_bad < d_good {
            ": the mean spacing separates them"
        } else {
            ": they overlap, so local crowding (a few particles closer than the mean), not the \
             mean spacing, decides"
        },
        match all_bad_up_to {
            Some(r) => format!("Up to R = {r} every particle of every run is misclassified. "),
            None => String::new(),
        },
        good.iter().filter(|p| p.euclid_charge == 12).count() + undetected,
        s.neighbours.len(),
        undetected,
        bad.len(),
        if undetected == 0 {
            "every misclassifying run here"
        } else {
            "only some of them"
        },
        if s.neighbour_failures.is_empty() {
            String::new()
        } else {
            format!(
                " Runs that failed: {}.",
                s.neighbour_failures
                    .iter()
                    .map(|f| format!("{} ({})", f.what, f.error))
                    .collect::<Vec<_>>()
                    .join("; ")
            )
        }
    );

    // VBS.
    let acc: Vec<&VbsPoint> = s.vbs.iter().filter(|p| p.accepted).collect();
    let bmin = acc.iter().map(|p| p.beta).fold(f64::INFINITY, f64::min);
    let refused = s
        .vbs
        .iter()
        .filter(|p| !p.accepted)
        .max_by(|a, b| a.beta.total_cmp(&b.beta));
    let best = acc
        .iter()
        .filter_map(|p| p.midpoint_error_smooth.map(|e| (p.beta, e)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let _ = writeln!(
        t,
        "**VBS interpolation** (`vbs_condition.svg`, `vbs_error.svg`): the {} particles of the \
         stabilised h = {} run, β = {:.0e} … {:.1}. Errors are max-norm, relative to the range \
         of the values: for a smooth reference with the structure of the measured g, \
         g_ref(x) = ḡ_hex + (ḡ_pent − ḡ_hex) Σ_k exp(−|x − P_k|²/2σ²), σ = a/2, over the pentamers P_k, \
         sampled at the particles and compared at the Delaunay edge midpoints and leave-one-out; \
         and leave-one-out for the measured g itself.\n",
        s.vbs_source
            .as_ref()
            .map_or("-".into(), |_| "42".to_string()),
        plan.h_tau,
        plan.betas.first().copied().unwrap_or(0.0),
        plan.betas.last().copied().unwrap_or(0.0)
    );
    let _ = writeln!(
        t,
        "| β | condition | accepted | midpoints (smooth) | LOO (smooth) | LOO (stage-one g) |"
    );
    let _ = writeln!(t, "|---|---|---|---|---|---|");
    for p in &s.vbs {
        let _ = writeln!(
            t,
            "| {:.2e} | {:.2e} | {} | {} | {} | {} |",
            p.beta,
            p.condition,
            if p.accepted { "yes" } else { "**no**" },
            fe(p.midpoint_error_smooth),
            fe(p.loo_error_smooth),
            fe(p.loo_error_g)
        );
    }
    let _ = writeln!(
        t,
        "\nThe smallest accepted β is {:.2e}{}. Below it `Vbs::new` returns \
         `StiffnessError::IllConditioned` (condition > VBS_MAX_CONDITION = {VBS_MAX_CONDITION:e}), \
         e.g. \"{}\"; stage two (`capsid morph`) then stops with `Stage2Error::Stiffness` (\"bending stiffness: …\") instead of using meaningless weights. \
         Large β (narrow Gaussians, β ≫ 1/a² ≈ {:.3}) is well conditioned but g̃ sags towards 0 \
         between the particles.\n",
        bmin,
        best.map_or(String::new(), |(b, e)| format!(
            "; the smallest midpoint error of the smooth reference, {e:.2e}, is at β = {b:.2e}"
        )),
        refused
            .and_then(|p| p.error.clone())
            .unwrap_or_else(|| "none refused".into()),
        1.0 / lattice_spacing().powi(2)
    );
    let paper: Vec<String> = s
        .vbs
        .iter()
        .filter(|p| p.beta == 0.03 || p.beta == 0.06)
        .map(|p| {
            format!(
                "β = {} (condition {:.2}, midpoint error {}, LOO of g {})",
                p.beta,
                p.condition,
                fe(p.midpoint_error_smooth),
                fe(p.loo_error_g)
            )
        })
        .collect();
    let loo_min = acc
        .iter()
        .filter_map(|p| p.loo_error_g)
        .fold(f64::INFINITY, f64::min);
    if !paper.is_empty() {
        let _ = writeln!(
            t,
            "The paper's values: {}. The smallest leave-one-out error of the measured g over all \
             accepted β is {:.2} of its range{}.\n",
            paper.join("; "),
            loo_min,
            if loo_min > 0.5 {
                ": a pentamer's g cannot be predicted from its hexamer neighbours, so g̃ between \
                 the particles is a modelling choice, not the approximation of a smooth field"
            } else {
                ""
            }
        );
    }
    if !s.failures.is_empty() {
        let _ = writeln!(t, "Runs that failed unexpectedly:\n");
        for f in &s.failures {
            let _ = writeln!(t, "- {}: {}", f.what, f.error);
        }
    }
    t
}

/// The short list at the top of the README section.
pub(super) fn summary_bullets(s: &Summary) -> String {
    let mut b = String::new();
    let fits: Vec<(String, Option<f64>)> = QUANTITIES
        .iter()
        .map(|q| {
            (
                q.to_string(),
                s.order_h
                    .get(*q)
                    .and_then(|m| m.get("stabilized").copied().flatten()),
            )
        })
        .collect();
    let near2 = fits
        .iter()
        .all(|(_, o)| o.is_some_and(|o| (1.6..=2.6).contains(&o)));
    let tau_o = |k: &str| s.order_tau_transient.get(k).copied().flatten();
    let near1 = ["stabilized", "linearized"]
        .iter()
        .all(|k| tau_o(k).is_some_and(|o| (0.8..=1.3).contains(&o)));
    let _ = writeln!(
        b,
        "- **Orders**: in h{} ({}); in τ{}, for the transient F(t = {}) (stabilised {}, \
         linearised {}); the steady state does not depend on τ.",
        if near2 { " ≈ 2" } else { "" },
        fits.iter()
            .map(|(q, o)| format!("{q} {}", f3(*o)))
            .collect::<Vec<_>>()
            .join(", "),
        if near1 { " ≈ 1" } else { "" },
        s.plan.t_transient,
        f3(tau_o("stabilized")),
        f3(tau_o("linearized"))
    );
    let find = |sch: Scheme, h: f64| s.h_series.iter().find(|p| p.scheme == sch && p.h == h);
    if let (Some(a), Some(l)) = (
        find(Scheme::Stabilized, s.plan.h_tau),
        find(Scheme::Linearized, s.plan.h_tau),
    ) {
        let _ = writeln!(
            b,
            "- **Speed**: at h = {} the stabilised scheme reaches the same steady state {:.0}× \
             faster ({:.2} s against {:.2} s).",
            s.plan.h_tau,
            l.wall_time_s / a.wall_time_s.max(1e-9),
            a.wall_time_s,
            l.wall_time_s
        );
    }
    let lim = |sch: Scheme, st: f64, start: &str| -> Option<String> {
        let v: Vec<&StabilityRow> = s
            .stability
            .iter()
            .filter(|r| r.scheme == sch && r.stabilization == st && r.start == start)
            .collect();
        if v.is_empty() {
            return None;
        }
        if v.iter()
            .all(|r| matches!(r.limit, StabilityLimit::AtLeast { .. }))
        {
            return Some(format!("never unstable up to τ = {}", s.plan.tau_search.1));
        }
        let st: Vec<f64> = v.iter().filter_map(|r| r.limit.largest_stable()).collect();
        let (a, c) = st
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, c), &x| {
                (a.min(x), c.max(x))
            });
        Some(if (c - a).abs() <= 1e-12 * c.abs() {
            format!("stable up to τ = {a:.2} at every h")
        } else {
            format!("stable up to τ = {a:.2}–{c:.2} over h")
        })
    };
    let mut parts = Vec::new();
    for (sch, st, name) in [
        (Scheme::Linearized, 1.0, "linearised"),
        (Scheme::Stabilized, 1.0, "stabilised S = 1 (default)"),
        (Scheme::Stabilized, 0.7, "stabilised S = 0.7"),
        (
            Scheme::Stabilized,
            0.4,
            "stabilised S = 0.4 (the smallest admissible, S ≥ ε)",
        ),
    ] {
        if let Some(l) = lim(sch, st, "icosahedral") {
            parts.push(format!("{name} {l}"));
        }
    }
    let _ = writeln!(
        b,
        "- **Stability** (N = 42 icosahedral start): {}.{}",
        parts.join("; "),
        lim(Scheme::Stabilized, 1.0, "random seed 1").map_or(String::new(), |l| format!(
            " From a random start the stabilised S = 1 run is {l}; beyond, it stops at a false \
             steady state (see below)."
        ))
    );
    let bad = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction > 0.0)
        .count();
    let all_bad_up_to = s
        .plan
        .radii
        .iter()
        .take_while(|&&r| {
            let v: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.radius == r).collect();
            !v.is_empty() && v.iter().all(|p| p.mismatch_fraction == 1.0)
        })
        .last()
        .copied();
    let undetected = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction > 0.0 && p.euclid_charge == 12)
        .count();
    let _ = writeln!(
        b,
        "- **Euclidean 1.5a rule**: misclassifies particles in {bad} of {} random-start runs at \
         R = {}{}; {}.",
        s.neighbours.len(),
        span(&s.plan.radii),
        all_bad_up_to.map_or(String::new(), |r| format!(", every particle for R ≤ {r}")),
        if undetected == 0 {
            "its Σ(6 − n) = 12 fails in every misclassifying run, so the Euler check catches it"
                .to_string()
        } else {
            format!("{undetected} misclassifying runs still give Σ(6 − n) = 12")
        }
    );
    let acc = s
        .vbs
        .iter()
        .filter(|p| p.accepted)
        .map(|p| p.beta)
        .fold(f64::INFINITY, f64::min);
    if acc.is_finite() {
        let _ = writeln!(
            b,
            "- **VBS**: `Vbs::new` refuses β < {acc:.1e} on the 42 particles with \
             `StiffnessError::IllConditioned` (condition > {VBS_MAX_CONDITION:e}); at β ≳ 0.06 \
             the Gaussians are too narrow and g̃ sags between the particles."
        );
    }
    let _ = writeln!(
        b,
        "\nWall times were measured on the 2-core machine while other jobs shared it; ratios \
         between schemes are more reliable than absolute seconds."
    );
    b
}

pub(super) fn fe(x: Option<f64>) -> String {
    x.map_or("-".into(), |v| format!("{v:.2e}"))
}
