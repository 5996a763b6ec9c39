//! The `README.md` of a chart run: the prose lives in the template `report.md`; this file turns
//! the [`Summary`] into the template's values, flags and tables.
//!
//! Template syntax: `{{name}}` is replaced by a value; `{{?flag}}…{{/flag}}` is kept when the flag
//! is set and dropped otherwise (a tag alone on its line takes its line with it). A name the
//! template uses but the code does not set, or a value the template never names, is an error, so
//! the two cannot drift apart silently.

use super::*;

const TEMPLATE: &str = include_str!("report.md");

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

pub(super) fn f3(x: Option<f64>) -> String {
    x.map_or("-".into(), |v| format!("{v:.2}"))
}

pub(super) fn fe(x: Option<f64>) -> String {
    x.map_or("-".into(), |v| format!("{v:.2e}"))
}

// ---------------------------------------------------------------------------------------------
// Tables and the template
// ---------------------------------------------------------------------------------------------

/// A Markdown table.
pub(super) struct Table {
    head: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    pub(super) fn new(head: &[&str]) -> Table {
        Table {
            head: head.iter().map(|h| h.to_string()).collect(),
            rows: Vec::new(),
        }
    }

    pub(super) fn row(&mut self, cells: Vec<String>) {
        self.rows.push(cells);
    }

    /// Header, rule and rows; a short row is padded with empty cells.
    pub(super) fn markdown(&self) -> String {
        let line = |cells: &[String]| {
            let mut c: Vec<&str> = cells.iter().map(String::as_str).collect();
            c.resize(self.head.len().max(c.len()), "");
            format!("| {} |", c.join(" | "))
        };
        let mut out = vec![
            line(&self.head),
            format!("|{}", "---|".repeat(self.head.len())),
        ];
        out.extend(self.rows.iter().map(|r| line(r)));
        out.join("\n")
    }
}

/// The values and flags of one filling of a template.
#[derive(Default)]
pub(super) struct Vars {
    values: BTreeMap<&'static str, String>,
    flags: BTreeMap<&'static str, bool>,
}

impl Vars {
    pub(super) fn set(&mut self, name: &'static str, v: impl std::fmt::Display) {
        self.values.insert(name, v.to_string());
    }

    pub(super) fn flag(&mut self, name: &'static str, on: bool) {
        self.flags.insert(name, on);
    }
}

/// `text` without the tag at `[a, b)`; a tag alone on its line goes with its line break.
fn cut_tag(text: &str, a: usize, b: usize) -> (String, usize) {
    let line_start = a == 0 || text.as_bytes()[a - 1] == b'\n';
    let b = if line_start && text[b..].starts_with('\n') {
        b + 1
    } else {
        b
    };
    (format!("{}{}", &text[..a], &text[b..]), a)
}

/// Fill `template` from `vars` (syntax in the module doc).
pub(super) fn fill(template: &str, vars: &Vars) -> std::result::Result<String, String> {
    let mut names = BTreeSet::new();
    let mut rest = template;
    while let Some(i) = rest.find("{{") {
        let j = rest[i..]
            .find("}}")
            .ok_or_else(|| format!("unclosed tag at {:?}", &rest[i..(i + 20).min(rest.len())]))?;
        names.insert(
            rest[i + 2..i + j]
                .trim_start_matches(['?', '/'])
                .to_string(),
        );
        rest = &rest[i + j + 2..];
    }
    for name in vars.values.keys().chain(vars.flags.keys()) {
        if !names.contains(*name) {
            return Err(format!("`{name}` is set but the template never uses it"));
        }
    }
    // Blocks, outermost first; a block's inner text is scanned again after its tags are cut.
    let mut text = template.to_string();
    while let Some(a) = text.find("{{?") {
        let e = a + text[a..].find("}}").expect("closed above");
        let name = text[a + 3..e].to_string();
        let on = *vars
            .flags
            .get(name.as_str())
            .ok_or_else(|| format!("flag `{name}` is not set"))?;
        let close = format!("{{{{/{name}}}}}");
        let c = e + text[e..]
            .find(&close)
            .ok_or_else(|| format!("block `{name}` is not closed"))?;
        if on {
            let (t, _) = cut_tag(&text, c, c + close.len());
            let (t, _) = cut_tag(&t, a, e + 2);
            text = t;
        } else {
            let (t, _) = cut_tag(&text, a, c + close.len());
            text = t;
        }
    }
    let mut out = String::with_capacity(text.len());
    let mut rest = text.as_str();
    while let Some(i) = rest.find("{{") {
        let j = rest[i..].find("}}").expect("closed above");
        let name = &rest[i + 2..i + j];
        let v = vars
            .values
            .get(name)
            .ok_or_else(|| format!("value `{name}` is not set"))?;
        out.push_str(&rest[..i]);
        out.push_str(v);
        rest = &rest[i + j + 2..];
    }
    out.push_str(rest);
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// The values of the README
// ---------------------------------------------------------------------------------------------

pub(super) fn readme_text(s: &Summary) -> String {
    let mut v = Vars::default();
    header_and_bullets(s, &mut v);
    orders(s, &mut v);
    stability(s, &mut v);
    neighbours(s, &mut v);
    vbs(s, &mut v);
    v.flag("failures", !s.failures.is_empty());
    v.set(
        "failures",
        s.failures
            .iter()
            .map(|f| format!("- {}: {}", f.what, f.error))
            .collect::<Vec<_>>()
            .join("\n"),
    );
    fill(TEMPLATE, &v).expect("the chart report template and its values agree (tested)")
}

/// Runs at every R whose Euclidean counts are all wrong, from the smallest R up.
fn all_bad_up_to(s: &Summary) -> Option<f64> {
    s.plan
        .radii
        .iter()
        .take_while(|&&r| {
            let v: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.radius == r).collect();
            !v.is_empty() && v.iter().all(|p| p.mismatch_fraction == 1.0)
        })
        .last()
        .copied()
}

fn find_steady(s: &Summary, sch: Scheme, h: f64) -> Option<&SteadyPoint> {
    s.h_series.iter().find(|p| p.scheme == sch && p.h == h)
}

fn header_and_bullets(s: &Summary, v: &mut Vars) {
    let plan = &s.plan;
    v.set("command", &s.command);
    v.set("wall", format!("{:.0}", s.wall_time_s));
    v.set(
        "out",
        s.command.split_whitespace().nth(3).unwrap_or("data/chart"),
    );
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
    v.flag(
        "near2",
        fits.iter()
            .all(|(_, o)| o.is_some_and(|o| (1.6..=2.6).contains(&o))),
    );
    v.set(
        "fits",
        fits.iter()
            .map(|(q, o)| format!("{q} {}", f3(*o)))
            .collect::<Vec<_>>()
            .join(", "),
    );
    let tau_o = |k: &str| s.order_tau_transient.get(k).copied().flatten();
    v.flag(
        "near1",
        ["stabilized", "linearized"]
            .iter()
            .all(|k| tau_o(k).is_some_and(|o| (0.8..=1.3).contains(&o))),
    );
    v.set("t_transient", plan.t_transient);
    v.set("order_tau_stab", f3(tau_o("stabilized")));
    v.set("order_tau_lin", f3(tau_o("linearized")));
    v.set("h_tau", plan.h_tau);
    v.set("tau_h", plan.tau_h);
    let speed = (
        find_steady(s, Scheme::Stabilized, plan.h_tau),
        find_steady(s, Scheme::Linearized, plan.h_tau),
    );
    v.flag("speed", matches!(speed, (Some(_), Some(_))));
    if let (Some(a), Some(l)) = speed {
        v.set(
            "speedup",
            format!("{:.0}", l.wall_time_s / a.wall_time_s.max(1e-9)),
        );
        v.set("speed_stab_wall", format!("{:.2}", a.wall_time_s));
        v.set("speed_lin_wall", format!("{:.2}", l.wall_time_s));
        v.set("speed_stab_steps", a.steps);
        v.set("speed_lin_steps", l.steps);
        v.set("speed_df", format!("{:.1e}", rel_err(a.energy, l.energy)));
    }

    // Stability limits per scheme and S, over h.
    let lim = |sch: Scheme, st: f64, start: &str| -> Option<String> {
        let rows: Vec<&StabilityRow> = s
            .stability
            .iter()
            .filter(|r| r.scheme == sch && r.stabilization == st && r.start == start)
            .collect();
        if rows.is_empty() {
            return None;
        }
        if rows
            .iter()
            .all(|r| matches!(r.limit, StabilityLimit::AtLeast { .. }))
        {
            return Some(format!("never unstable up to τ = {}", plan.tau_search.1));
        }
        let st: Vec<f64> = rows
            .iter()
            .filter_map(|r| r.limit.largest_stable())
            .collect();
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
    let parts: Vec<String> = [
        (Scheme::Linearized, 1.0, "linearised"),
        (Scheme::Stabilized, 1.0, "stabilised S = 1 (default)"),
        (Scheme::Stabilized, 0.7, "stabilised S = 0.7"),
        (
            Scheme::Stabilized,
            0.4,
            "stabilised S = 0.4 (the smallest admissible, S ≥ ε)",
        ),
    ]
    .iter()
    .filter_map(|(sch, st, name)| lim(*sch, *st, "icosahedral").map(|l| format!("{name} {l}")))
    .collect();
    v.set("stability_parts", parts.join("; "));
    let random = lim(Scheme::Stabilized, 1.0, "random seed 1");
    v.flag("stab_random", random.is_some());
    if let Some(l) = random {
        v.set("stab_random", l);
    }

    // Euclidean neighbour rule.
    let bad = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction > 0.0)
        .count();
    let undetected = s
        .neighbours
        .iter()
        .filter(|p| p.mismatch_fraction > 0.0 && p.euclid_charge == 12)
        .count();
    v.set("euclid_bad", bad);
    v.set("neighbour_runs", s.neighbours.len());
    v.set("radii_span", span(&plan.radii));
    let up_to = all_bad_up_to(s);
    v.flag("all_bad_up_to", up_to.is_some());
    if let Some(r) = up_to {
        v.set("all_bad_up_to", r);
    }
    v.flag("euclid_caught", undetected == 0);
    v.flag("euclid_missed", undetected != 0);
    v.set("undetected", undetected);

    let acc = s
        .vbs
        .iter()
        .filter(|p| p.accepted)
        .map(|p| p.beta)
        .fold(f64::INFINITY, f64::min);
    v.flag("vbs_bullet", acc.is_finite());
    v.set("vbs_refuses_below", format!("{acc:.1e}"));
    v.set("vbs_max_condition", format!("{VBS_MAX_CONDITION:e}"));
}

fn orders(s: &Summary, v: &mut Vars) {
    let plan = &s.plan;
    v.set("h_ref", plan.h_ref);
    v.set(
        "h_ref_mean",
        s.reference_h
            .as_ref()
            .map_or("-".into(), |r| format!("{:.3}", r.h_mean)),
    );
    v.flag("h_fit_capped", plan.h_fit_max.is_finite());
    v.flag("h_fit_open", !plan.h_fit_max.is_finite());
    v.set("h_fit_max", plan.h_fit_max);
    let mut table = Table::new(&[
        "quantity",
        "reference value",
        "order in h (fit)",
        "local orders, coarse → fine",
        &format!(
            "max relative linearized − stabilized difference at equal h ({})",
            fmt_list(&plan.h_lin)
        ),
    ]);
    for (k, q) in QUANTITIES.iter().enumerate() {
        let o = s.order_h.get(*q).cloned().unwrap_or_default();
        let (local, diff) = match &s.reference_h {
            Some(r) => {
                let pts = stabilized_h_errors(&s.h_series, k, r);
                let local: Vec<String> = pts.windows(2).map(|w| f3(log_slope(w))).collect();
                let diff = s
                    .h_series
                    .iter()
                    .filter(|p| p.scheme == Scheme::Linearized)
                    .filter_map(|l| {
                        find_steady(s, Scheme::Stabilized, l.h)
                            .map(|p| rel_err(l.values[k], p.values[k]))
                    })
                    .reduce(f64::max);
                (local.join(", "), diff)
            }
            None => (String::new(), None),
        };
        table.row(vec![
            q.to_string(),
            s.reference_h
                .as_ref()
                .map_or("-".into(), |r| format!("{:.6}", r.values[k])),
            f3(o.get("stabilized").copied().flatten()),
            local,
            fe(diff),
        ]);
    }
    v.set("order_h_table", table.markdown());
    v.flag("h_errors", s.reference_h.is_some());
    v.flag("fig5_h", plan.h_tau == 0.9);
    if let Some(r) = &s.reference_h {
        let worst = |k: usize| {
            find_steady(s, Scheme::Stabilized, plan.h_tau)
                .map(|p| rel_err(p.values[k], r.values[k]))
        };
        for (k, name) in [
            "err_f",
            "err_e_pent",
            "err_e_hex",
            "err_g_pent",
            "err_g_hex",
        ]
        .into_iter()
        .enumerate()
        {
            v.set(name, fe(worst(k)));
        }
    }

    v.set("tau_stab", fmt_list(&plan.tau_stab));
    v.set("tau_lin", fmt_list(&plan.tau_lin));
    v.set("tau_steady_ref", plan.tau_steady_ref);
    v.set(
        "tau_err_f",
        fe(s.steady_tau_error_max.get(QUANTITIES[0]).copied()),
    );
    v.set(
        "tau_err_eg",
        fe(s.steady_tau_error_max
            .iter()
            .filter(|(k, _)| k.as_str() != QUANTITIES[0])
            .map(|(_, v)| *v)
            .reduce(f64::max)),
    );
    v.set("steady_tolerance", format!("{STEADY_TOLERANCE:e}"));
    v.set("check_every", CHECK_EVERY);
    v.set("tau_tr_ref", plan.tau_tr_ref);
    v.flag("tau_fit", plan.tau_fit_max.is_finite());
    v.set("tau_fit_max", plan.tau_fit_max);

    v.flag("drift", s.drift.is_some());
    if let Some((a, b)) = &s.drift {
        let ch: Vec<String> = QUANTITIES
            .iter()
            .zip(a.values.iter().zip(&b.values))
            .map(|(q, (x, y))| format!("{q} {:.1e}", rel_err(*y, *x)))
            .collect();
        v.set("drift_t0", a.simulated_time);
        v.set("drift_t1", b.simulated_time);
        v.set("drift_df", format!("{:.1e}", rel_err(b.energy, a.energy)));
        v.set("drift_changes", ch[1..].join(", "));
    }

    // Transient error constants at τ = 1, and equal transient accuracy.
    let mut at_1 = false;
    let mut equal = Vec::new();
    if let Some(r) = &s.reference_transient {
        let err = |p: &TransientPoint| rel_err(p.energy_per_area, r.energy_per_area);
        let at = |sch: Scheme, tau: f64| {
            s.transient
                .iter()
                .find(|p| p.scheme == sch && p.tau == tau)
                .map(|p| (err(p), p.wall_time_s))
        };
        if let (Some(a), Some(b)) = (at(Scheme::Stabilized, 1.0), at(Scheme::Linearized, 1.0)) {
            at_1 = true;
            v.set("tr1_stab_err", format!("{:.2e}", a.0));
            v.set("tr1_stab_wall", format!("{:.2}", a.1));
            v.set("tr1_lin_err", format!("{:.2e}", b.0));
            v.set("tr1_lin_wall", format!("{:.2}", b.1));
        }
        // The cheapest stabilised run at least as accurate as each linearised one.
        equal = s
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
    }
    v.flag("transient_at_1", at_1);
    v.flag("equal_accuracy", !equal.is_empty());
    v.set("equal_accuracy", equal.join("; "));

    let coarse: Vec<String> = s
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
    v.flag("coarse", !coarse.is_empty());
    v.set("coarse", coarse.join("; "));
}

fn stability(s: &Summary, v: &mut Vars) {
    let plan = &s.plan;
    v.set("tau_search_lo", plan.tau_search.0);
    v.set("tau_search_hi", plan.tau_search.1);
    v.set("tau_ratio", plan.tau_ratio);
    let mut table = Table::new(&[
        "scheme",
        "S",
        "start",
        "h (mean edge)",
        "largest stable τ",
        "smallest unstable τ",
        "failure at the unstable τ",
    ]);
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
        table.row(vec![
            scheme_label(r.scheme).into(),
            s_txt,
            r.start.clone(),
            format!("{} ({:.3})", r.h, r.h_mean),
            st,
            un,
            fail,
        ]);
    }
    v.set("stability_table", table.markdown());

    // Failure kinds over all probes: count, with a checkpoint, one message.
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
    v.set(
        "failure_kinds",
        kinds
            .iter()
            .map(|(k, (n, ck, msg))| {
                format!(
                    "- `{k}`: {n} failed probes, {ck} with `checkpoint.json`; e.g. \"{}\"",
                    msg.chars().take(260).collect::<String>()
                )
            })
            .collect::<Vec<_>>()
            .join("\n"),
    );
    v.flag("particles_failures", kinds.contains_key("particles"));
}

fn neighbours(s: &Summary, v: &mut Vars) {
    let plan = &s.plan;
    v.set("h_neighbours", plan.h_neighbours);
    v.set("seeds", format!("{:?}", plan.seeds));
    v.set("r_first", plan.radii.first().copied().unwrap_or(0.0));
    v.set("r_last", plan.radii.last().copied().unwrap_or(0.0));
    let mut table = Table::new(&[
        "R",
        "N",
        "count differs",
        "defect status differs",
        "Σ(6 − n) Euclidean",
        "d/a",
    ]);
    for &r in &plan.radii {
        let pts: Vec<&NeighbourPoint> = s.neighbours.iter().filter(|p| p.radius == r).collect();
        if pts.is_empty() {
            table.row(vec![r.to_string(), "failed".into()]);
            continue;
        }
        let join = |f: &dyn Fn(&NeighbourPoint) -> String| {
            pts.iter().map(|p| f(p)).collect::<Vec<_>>().join(" / ")
        };
        table.row(vec![
            r.to_string(),
            join(&|p| p.n_particles.to_string()),
            join(&|p| format!("{:.2}", p.mismatch_fraction)),
            join(&|p| format!("{:.2}", p.defect_mismatch_fraction)),
            join(&|p| p.euclid_charge.to_string()),
            join(&|p| format!("{:.3}", p.nn_distance_over_a)),
        ]);
    }
    v.set("neighbour_table", table.markdown());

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
            let n_good = good.iter().filter(|p| p.radius == r).count();
            n_good > 0 && n_good == s.neighbours.iter().filter(|p| p.radius == r).count()
        })
        .collect();
    let undetected = bad.iter().filter(|p| p.euclid_charge == 12).count();
    let max_r_bad = bad.iter().map(|p| p.radius).fold(f64::NAN, f64::max);
    let d_bad = bad
        .iter()
        .map(|p| p.nn_distance_over_a)
        .fold(f64::NAN, f64::max);
    let d_good = good
        .iter()
        .map(|p| p.nn_distance_over_a)
        .fold(f64::NAN, f64::min);
    v.set(
        "max_r_bad",
        if max_r_bad.is_finite() {
            format!("{max_r_bad}")
        } else {
            "-".into()
        },
    );
    v.set(
        "exact_r",
        if exact_r.is_empty() {
            "none".to_string()
        } else {
            fmt_list(&exact_r)
        },
    );
    v.set("d_bad", format!("{d_bad:.3}"));
    v.set("d_good", format!("{d_good:.3}"));
    let separates = d_bad < d_good;
    v.flag("d_separates", separates);
    v.flag("d_overlap", !separates);
    v.set(
        "euler_holds",
        good.iter().filter(|p| p.euclid_charge == 12).count() + undetected,
    );
    v.flag("neighbour_failures", !s.neighbour_failures.is_empty());
    v.set(
        "neighbour_failures",
        s.neighbour_failures
            .iter()
            .map(|f| format!("{} ({})", f.what, f.error))
            .collect::<Vec<_>>()
            .join("; "),
    );
}

fn vbs(s: &Summary, v: &mut Vars) {
    let plan = &s.plan;
    v.set("vbs_particles", s.vbs_source.as_ref().map_or("-", |_| "42"));
    v.set(
        "beta_first",
        format!("{:.0e}", plan.betas.first().copied().unwrap_or(0.0)),
    );
    v.set(
        "beta_last",
        format!("{:.1}", plan.betas.last().copied().unwrap_or(0.0)),
    );
    let mut table = Table::new(&[
        "β",
        "condition",
        "accepted",
        "midpoints (smooth)",
        "LOO (smooth)",
        "LOO (stage-one g)",
    ]);
    for p in &s.vbs {
        table.row(vec![
            format!("{:.2e}", p.beta),
            format!("{:.2e}", p.condition),
            if p.accepted { "yes" } else { "**no**" }.into(),
            fe(p.midpoint_error_smooth),
            fe(p.loo_error_smooth),
            fe(p.loo_error_g),
        ]);
    }
    v.set("vbs_table", table.markdown());
    let acc: Vec<&VbsPoint> = s.vbs.iter().filter(|p| p.accepted).collect();
    let bmin = acc.iter().map(|p| p.beta).fold(f64::INFINITY, f64::min);
    v.set("vbs_accepted_min", format!("{bmin:.2e}"));
    let best = acc
        .iter()
        .filter_map(|p| p.midpoint_error_smooth.map(|e| (p.beta, e)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    v.flag("vbs_best", best.is_some());
    if let Some((b, e)) = best {
        v.set("vbs_best_error", format!("{e:.2e}"));
        v.set("vbs_best_beta", format!("{b:.2e}"));
    }
    v.set(
        "vbs_refused",
        s.vbs
            .iter()
            .filter(|p| !p.accepted)
            .max_by(|a, b| a.beta.total_cmp(&b.beta))
            .and_then(|p| p.error.clone())
            .unwrap_or_else(|| "none refused".into()),
    );
    v.set("inv_a2", format!("{:.3}", 1.0 / lattice_spacing().powi(2)));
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
    v.flag("vbs_paper", !paper.is_empty());
    v.set("vbs_paper", paper.join("; "));
    v.set("loo_min", format!("{loo_min:.2}"));
    v.flag("loo_bad", loo_min > 0.5);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vars(values: &[(&'static str, &str)], flags: &[(&'static str, bool)]) -> Vars {
        let mut v = Vars::default();
        for (k, x) in values {
            v.set(k, x);
        }
        for (k, on) in flags {
            v.flag(k, *on);
        }
        v
    }

    #[test]
    fn fill_substitutes_keeps_and_drops_blocks() {
        let t = "a {{x}} b{{?on}} kept {{y}}{{/on}}{{?off}} dropped{{/off}}.\n{{?off}}\nline\n{{/off}}\nend\n";
        let v = vars(&[("x", "1"), ("y", "2")], &[("on", true), ("off", false)]);
        assert_eq!(fill(t, &v).unwrap(), "a 1 b kept 2.\nend\n");
        // A kept whole-line block loses its tag lines only.
        let v = vars(&[("x", "1"), ("y", "2")], &[("on", false), ("off", true)]);
        assert_eq!(fill(t, &v).unwrap(), "a 1 b dropped.\nline\nend\n");
    }

    #[test]
    fn fill_refuses_missing_and_unused_names() {
        let none = vars(&[], &[]);
        assert!(fill("{{x}}", &none).unwrap_err().contains("`x`"));
        assert!(fill("{{?f}}a{{/f}}", &none).unwrap_err().contains("`f`"));
        let unused = vars(&[("z", "1")], &[]);
        assert!(fill("plain", &unused).unwrap_err().contains("`z`"));
        let open = vars(&[], &[("f", true)]);
        assert!(fill("{{?f}}a", &open).unwrap_err().contains("not closed"));
    }

    #[test]
    fn tables_pad_short_rows() {
        let mut t = Table::new(&["a", "b", "c"]);
        t.row(vec!["1".into()]);
        t.row(vec!["1".into(), "2".into(), "3".into()]);
        assert_eq!(
            t.markdown(),
            "| a | b | c |\n|---|---|---|\n| 1 |  |  |\n| 1 | 2 | 3 |"
        );
    }

    /// An empty summary (every list empty, every reference missing) fills the template: every
    /// value a kept block needs is set, whatever the data.
    #[test]
    fn the_template_fills_for_an_empty_summary() {
        let s = Summary {
            command: "capsid chart --out data/chart".into(),
            quick: true,
            plan: Plan::new(true),
            wall_time_s: 1.0,
            reference_h: None,
            reference_tau: None,
            reference_transient: None,
            h_series: vec![],
            h_coarse: vec![],
            tau_series: vec![],
            drift: None,
            transient: vec![],
            order_h: BTreeMap::new(),
            order_tau_transient: BTreeMap::new(),
            steady_tau_error_max: BTreeMap::new(),
            stability: vec![],
            neighbours: vec![],
            neighbour_failures: vec![],
            vbs_source: None,
            vbs: vec![],
            failures: vec![Failure {
                what: "x".into(),
                error: "y".into(),
            }],
        };
        let t = readme_text(&s);
        assert!(!t.contains("{{"), "{t}");
        assert!(
            t.contains("Runs that failed unexpectedly:\n\n- x: y\n"),
            "{t}"
        );
        assert!(t.contains("### Stability map"), "{t}");
    }
}
