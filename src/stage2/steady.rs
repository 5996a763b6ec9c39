//! When a run may stop before `t_end`: the steady-state criterion over a window of the time
//! series.

use super::outputs::TimeSeries;
use serde::{Deserialize, Serialize};

fn d_asph_floor() -> f64 {
    1e-3
}

/// The steady-state criterion of stage two, checked at every time-series row: over the window
/// [t − window, t] (from the last row at or before t − window to the row at t),
///
/// - asphericity: (max A − min A) / (window · max(Ā, asphericity_floor)) < asphericity_rate,
///   A = ⟨ΔR²⟩/R̄², Ā its mean over the window;
/// - energy: (max E − min E) / (window · S) < energy_rate, E = F_H + P_A + P_V (+ F_PFC when the
///   density is coupled), S the sum of the absolute values of those terms at t.
///
/// Both must hold; the run then ends at t (its surface is written as the last one). The rates are
/// a function of the time series alone, which the checkpoint carries, so a resumed run stops at
/// the same step as a straight one.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Steady {
    /// Simulated time over which both rates must stay below their tolerances.
    pub window: f64,
    /// Tolerance of the relative change of the asphericity per unit time.
    pub asphericity_rate: f64,
    /// Tolerance of the relative change of the total energy per unit time.
    pub energy_rate: f64,
    /// Asphericities below this count as round: the scale of the relative change, so that a
    /// shape changes by less than `asphericity_rate · max(A, floor)` per unit time (default 1e-3,
    /// about half the regular icosahedron's 2.3e-3; a sphere on these grids reads ≈ 2e-6 and
    /// wanders by ≈ 2e-7 per unit time as its radius drifts).
    #[serde(default = "d_asph_floor")]
    pub asphericity_floor: f64,
}

/// The two rates of [`Steady`] over the window ending at the last row of `series`; `None` while
/// the series does not cover a whole window.
pub fn steady_rates(series: &TimeSeries, st: &Steady, couple_density: bool) -> Option<(f64, f64)> {
    let i = series.time.len().checked_sub(1)?;
    let t = series.time[i];
    let from = t - st.window * (1.0 - 1e-9);
    let j = series.time.iter().rposition(|&s| s <= from)?;
    let energy = |k: usize| {
        let pfc = if couple_density { series.f_pfc[k] } else { 0.0 };
        let terms = [
            series.f_helfrich[k],
            series.penalty_area[k],
            series.penalty_volume[k],
            pfc,
        ];
        (
            terms.iter().sum::<f64>(),
            terms.iter().map(|x| x.abs()).sum::<f64>(),
        )
    };
    let range = |v: &mut dyn Iterator<Item = f64>| {
        v.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        })
    };
    let (alo, ahi) = range(&mut series.asphericity[j..=i].iter().copied());
    let amean = series.asphericity[j..=i].iter().sum::<f64>() / (i - j + 1) as f64;
    let (elo, ehi) = range(&mut (j..=i).map(|k| energy(k).0));
    let scale = energy(i).1.max(1e-300);
    Some((
        (ahi - alo) / (st.window * amean.abs().max(st.asphericity_floor)),
        (ehi - elo) / (st.window * scale),
    ))
}

/// How a finished run ended.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct StopInfo {
    /// "steady" (the `steady` criterion held) or "t_end".
    pub reason: String,
    /// Simulated time of the stop.
    pub time: f64,
    /// The rates of [`Steady`] at the stop (absent without `steady` or before a whole window).
    pub asphericity_rate: Option<f64>,
    pub energy_rate: Option<f64>,
}
