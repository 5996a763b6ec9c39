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
/// - asphericity: Δ(A) / max(Ā, asphericity_floor) < asphericity_rate, A = ⟨ΔR²⟩/R̄², Ā its mean
///   over the window;
/// - energy: Δ(E) / S < energy_rate, E = F_H + P_A + P_V (+ F_PFC when the density is coupled),
///   S the sum of the absolute values of those terms at t;
///
/// where Δ is the change per unit time that `measure` names: (max − min) / window by default, or
/// the |least-squares slope| over the window's rows.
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
    /// How the change over the window is measured (default `range`; absent from the JSON then,
    /// so older scenes and their checkpoints read the same).
    #[serde(default, skip_serializing_if = "Measure::is_range")]
    pub measure: Measure,
}

/// The change per unit time of a quantity over the steady window.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Measure {
    /// (max − min) / window: every change counts, a jitter between rows included.
    #[default]
    Range,
    /// |least-squares slope| of the rows in the window: the drift. A jitter that averages out
    /// over the window (DDL's κ_N rebuilt from moving defects) is left out; a steady drift reads
    /// the same as with `range`. Needs at least four rows in the window (checked on load).
    Trend,
}

impl Measure {
    fn is_range(&self) -> bool {
        *self == Measure::Range
    }
}

/// The least-squares slope of y against t (at least two distinct t).
fn slope(t: &[f64], y: &[f64]) -> f64 {
    let n = t.len() as f64;
    let tm = t.iter().sum::<f64>() / n;
    let ym = y.iter().sum::<f64>() / n;
    let (mut sty, mut stt) = (0.0, 0.0);
    for (&a, &b) in t.iter().zip(y) {
        sty += (a - tm) * (b - ym);
        stt += (a - tm) * (a - tm);
    }
    sty / stt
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
    let times = &series.time[j..=i];
    let asph = &series.asphericity[j..=i];
    let en: Vec<f64> = (j..=i).map(|k| energy(k).0).collect();
    // The change per unit time over `scale`; the range as (max − min) / (window · scale), the
    // expression of the builds before `measure`, so that their stops are reproduced bitwise.
    let rate = |y: &[f64], scale: f64| match st.measure {
        Measure::Range => {
            let (lo, hi) = y
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
                    (lo.min(x), hi.max(x))
                });
            (hi - lo) / (st.window * scale)
        }
        Measure::Trend => slope(times, y).abs() / scale,
    };
    let amean = asph.iter().sum::<f64>() / asph.len() as f64;
    let scale = energy(i).1.max(1e-300);
    Some((
        rate(asph, amean.abs().max(st.asphericity_floor)),
        rate(&en, scale),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A series of rows every 0.1 in time with the given asphericity and F_H (the other energy
    /// terms zero).
    fn series(asph: &[f64], fh: &[f64]) -> TimeSeries {
        let n = asph.len();
        let z = vec![0.0; n];
        TimeSeries {
            time: (0..n).map(|k| 0.1 * k as f64).collect(),
            f_pfc: z.clone(),
            f_helfrich: fh.to_vec(),
            penalty_area: z.clone(),
            penalty_volume: z.clone(),
            a_kappa: z.clone(),
            v_kappa: z.clone(),
            rho_mass: z.clone(),
            area: z.clone(),
            volume: z.clone(),
            asphericity: asph.to_vec(),
            particles: vec![0; n],
            phi_iterations: vec![0; n],
            rho_iterations: vec![0; n],
            profile_margin: vec![None; n],
            wall_s: z,
            tau: vec![],
        }
    }

    fn steady(measure: Measure) -> Steady {
        Steady {
            window: 1.0,
            asphericity_rate: 5e-3,
            energy_rate: 2e-3,
            asphericity_floor: 1e-3,
            measure,
        }
    }

    /// A linear drift reads the same with both measures (the rows span the window exactly).
    #[test]
    fn both_measures_read_a_linear_drift_alike() {
        let asph: Vec<f64> = (0..21).map(|k| 1e-3 * (1.0 + 0.01 * k as f64)).collect();
        let fh: Vec<f64> = (0..21).map(|k| 100.0 - 0.05 * k as f64).collect();
        let s = series(&asph, &fh);
        let (ra, re) = steady_rates(&s, &steady(Measure::Range), false).unwrap();
        let (ta, te) = steady_rates(&s, &steady(Measure::Trend), false).unwrap();
        // Window [1, 2]: 11 rows, slope of A 1e-4 per unit time over its mean 1.15e-3.
        assert!((ra - 1e-4 / 1.15e-3).abs() < 1e-12, "{ra}");
        assert!(
            (ta - ra).abs() < 1e-12 && (te - re).abs() < 1e-12,
            "{ta} {te} {ra} {re}"
        );
        assert!((re - 0.5 / 99.0).abs() < 1e-12, "{re}");
    }

    /// An alternating jitter of ±0.45 % on a flat energy fails the range test and passes the
    /// trend test; the same jitter on a drift of 1 % per unit time fails both.
    #[test]
    fn trend_leaves_out_a_jitter_but_not_a_drift() {
        let jit = |k: usize| if k.is_multiple_of(2) { 1.0045 } else { 0.9955 };
        let asph = vec![1e-3; 21];
        let flat: Vec<f64> = (0..21).map(|k| 100.0 * jit(k)).collect();
        let s = series(&asph, &flat);
        let (_, re) = steady_rates(&s, &steady(Measure::Range), false).unwrap();
        let (_, te) = steady_rates(&s, &steady(Measure::Trend), false).unwrap();
        assert!(re > 2e-3, "{re}");
        assert!(te < 2e-3, "{te}");
        let drift: Vec<f64> = (0..21)
            .map(|k| 100.0 * (1.0 - 0.01 * 0.1 * k as f64) * jit(k))
            .collect();
        let (_, td) = steady_rates(&series(&asph, &drift), &steady(Measure::Trend), false).unwrap();
        assert!(td > 2e-3 && (td - 0.01).abs() < 0.004, "{td}");
    }

    /// `range` is the default and is not written, so a scene without the field reads and writes
    /// as before; `trend` round-trips.
    #[test]
    fn measure_defaults_to_range_and_is_written_only_when_trend() {
        let st: Steady = serde_json::from_value(serde_json::json!(
            {"window": 0.5, "asphericity_rate": 5e-3, "energy_rate": 2e-3}
        ))
        .unwrap();
        assert_eq!(st.measure, Measure::Range);
        assert!(serde_json::to_value(&st).unwrap().get("measure").is_none());
        let tr = Steady {
            measure: Measure::Trend,
            ..st
        };
        let v = serde_json::to_value(&tr).unwrap();
        assert_eq!(v["measure"], "trend");
        assert_eq!(serde_json::from_value::<Steady>(v).unwrap(), tr);
        let bad = serde_json::from_value::<Steady>(serde_json::json!(
            {"window": 0.5, "asphericity_rate": 5e-3, "energy_rate": 2e-3, "measure": "slope"}
        ));
        assert!(bad.is_err());
    }
}
