//! Adaptive time step of stage two (scene field `adaptive`; absent: the fixed `tau`).
//!
//! The linearised step is first order in τ, so its local error is ≈ (τ²/2)|x_tt|. The estimate
//! takes x_tt from the last two increments of x = φ at every cell:
//!
//!   d_n = (x_{n+1} − x_n)/τ_n,   err_n = τ_n² max |d_n − d_{n−1}| / (τ_n + τ_{n−1}),
//!
//! exact for a quadratic in t on uneven steps (test `estimate_is_exact_for_a_quadratic`). ρ is
//! left out: its estimate shrinks only like τ, not τ² (cells entering the density band start to
//! move at once), so it would hold τ near the fixed step (docs/model.md). With ρ frozen a step
//! that raises F_H + P_A + P_V is taken again like a failed one. A step
//! with err_n > `tol` is taken again from x_n with a shorter τ; the next τ is
//! τ_n · clamp(0.9 √(tol/err_n), 0.2, 2), held in [`Adaptive::tau_min`, `tau_max`]. A step that
//! fails (φ out of bounds, a solver that does not converge, a non-finite field) is taken again
//! with τ/4 while τ > `tau_min`. The first step, and the first after a κ_N rebuild (whose jump
//! in the right-hand side is not a local error of the time step), have no estimate: they are
//! accepted at the proposed τ, which after a rebuild is at most half the rebuild period, so that
//! the step that lands on the next rebuild is checked. Steps are shortened to land on the output
//! times, the rebuilds and `t_end` (never lengthened: a remainder below 2τ is split in two); such
//! a shortened step keeps the proposal it replaced unless its own estimate predicts it too long.
//! A step at `tau_min` is accepted whatever its estimate (counted in `at_floor`; the run goes on,
//! possibly with many short steps).

use serde::{Deserialize, Serialize};

/// The growth and shrink limits and safety factor of the step proposal.
const GROW: f64 = 2.0;
const SHRINK: f64 = 0.2;
const SAFETY: f64 = 0.9;
/// The step after a failed attempt.
pub const RETRY_FACTOR: f64 = 0.25;

/// The scene's `adaptive` field.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Adaptive {
    /// Tolerance of the estimated local error of one step in φ (max over cells; φ runs from 0 to
    /// 1 across the interface).
    pub tol: f64,
    /// Largest step; the scene's `tau` is the first one.
    pub tau_max: f64,
    /// Smallest step: a step this short is accepted whatever its estimate, and a failure at it
    /// ends the run. Absent: `tau`/1000, but at least 1e-6 · `t_end` (and at most `tau`).
    #[serde(default)]
    pub tau_min: Option<f64>,
}

impl Adaptive {
    pub fn tau_min(&self, tau: f64, t_end: f64) -> f64 {
        self.tau_min
            .unwrap_or_else(|| (tau / 1000.0).max(1e-6 * t_end).min(tau))
    }
}

/// The controller's state between steps (in the checkpoint, so that a resumed run takes the same
/// steps as a straight one).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct StepControl {
    /// The τ the next attempt takes before it is shortened to land on an output time or t_end.
    pub tau_next: f64,
    /// The last accepted step; 0 where there is no history (first step, after a κ_N rebuild).
    pub tau_last: f64,
    /// The last accepted step, kept across rebuilds (the time series' `tau`).
    pub tau_taken: f64,
    /// Steps accepted, taken again for their estimate, taken again after a failure, and accepted
    /// at `tau_min` with an estimate above `tol`.
    pub accepted: usize,
    pub rejected: usize,
    pub retried: usize,
    pub at_floor: usize,
    /// Steps accepted without an estimate (the first, and the first after each κ_N rebuild).
    pub unchecked: usize,
    /// The shortest (0: none yet) and longest accepted steps, and the largest accepted estimate.
    pub tau_shortest: f64,
    pub tau_longest: f64,
    pub max_error: f64,
}

/// φ before the last accepted step (x_{n−1} of the estimate); an array of the checkpoint, not
/// part of its JSON header.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct History {
    /// Shared with the copy of the record kept each step.
    pub phi: std::sync::Arc<Vec<f64>>,
}

/// The estimate err_n of the module doc over one field.
pub fn local_error(prev: &[f64], cur: &[f64], next: &[f64], tau_prev: f64, tau: f64) -> f64 {
    let w = tau * tau / (tau + tau_prev);
    prev.iter()
        .zip(cur)
        .zip(next)
        .map(|((&a, &b), &c)| ((c - b) / tau - (b - a) / tau_prev).abs())
        .fold(0.0, f64::max)
        * w
}

/// What to do with a step of length `tau` whose estimate is `err` (`None`: no history).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Verdict {
    pub accept: bool,
    /// The τ of the next attempt (the retry of this step if not accepted).
    pub next: f64,
}

impl StepControl {
    pub fn new(tau: f64) -> Self {
        StepControl {
            tau_next: tau,
            ..StepControl::default()
        }
    }

    /// The verdict on a step of `tau` (shortened to land on a target if `landed`) with estimate
    /// `err`, and the bookkeeping of an accepted step.
    pub fn judge(
        &mut self,
        a: &Adaptive,
        tau_min: f64,
        tau: f64,
        landed: bool,
        err: Option<f64>,
    ) -> Verdict {
        let Some(err) = err else {
            self.unchecked += 1;
            self.note_accepted(tau, 0.0);
            return Verdict {
                accept: true,
                next: self.tau_next,
            };
        };
        let factor = if err > 0.0 {
            (SAFETY * (a.tol / err).sqrt()).clamp(SHRINK, GROW)
        } else {
            GROW
        };
        let next = (tau * factor).clamp(tau_min, a.tau_max);
        if err <= a.tol || tau <= tau_min * (1.0 + 1e-12) {
            if err > a.tol {
                self.at_floor += 1;
            }
            self.note_accepted(tau, err);
            // A step shortened to land on a target keeps the proposal it replaced, unless its
            // own estimate predicts that proposal too long (err ∝ τ²).
            let next = if landed {
                let predicted = match err > 0.0 {
                    true => tau * SAFETY * (a.tol / err).sqrt(),
                    false => f64::INFINITY,
                };
                self.tau_next.min(predicted).clamp(tau_min, a.tau_max)
            } else {
                next
            };
            self.tau_next = next;
            Verdict { accept: true, next }
        } else {
            self.rejected += 1;
            self.tau_next = next;
            Verdict {
                accept: false,
                next,
            }
        }
    }

    fn note_accepted(&mut self, tau: f64, err: f64) {
        self.accepted += 1;
        self.tau_last = tau;
        self.tau_taken = tau;
        if self.tau_shortest == 0.0 || tau < self.tau_shortest {
            self.tau_shortest = tau;
        }
        self.tau_longest = self.tau_longest.max(tau);
        self.max_error = self.max_error.max(err);
    }

    /// After a failed attempt of `tau`: the retry's τ, or `None` at the floor.
    pub fn retry(&mut self, tau: f64, tau_min: f64) -> Option<f64> {
        if tau <= tau_min * (1.0 + 1e-12) {
            return None;
        }
        self.retried += 1;
        self.tau_next = (tau * RETRY_FACTOR).max(tau_min);
        Some(self.tau_next)
    }
}

/// The step from `t` toward `target` for a proposal `tau`: the whole remainder where it is at
/// most `tau`, half of it where it is less than 2·`tau` (no sliver left), else `tau`; and whether
/// the step lands on the target.
pub fn clip(tau: f64, t: f64, target: f64) -> (f64, bool) {
    let left = target - t;
    if left <= tau * (1.0 + 1e-9) {
        (left, true)
    } else if left < 2.0 * tau {
        (0.5 * left, false)
    } else {
        (tau, false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// tol 10⁻³, tau_max 0.1, the default tau_min.
    fn tol_1e3() -> Adaptive {
        Adaptive {
            tol: 1e-3,
            tau_max: 0.1,
            tau_min: None,
        }
    }

    #[test]
    fn estimate_is_exact_for_a_quadratic() {
        // x(t) = a t² + b t + c per entry, uneven steps: err = (τ_n²/2)·x_tt = a τ_n².
        let (t0, t1, t2) = (0.3, 0.45, 0.52);
        let coef = [(1.5, -0.2, 0.7), (-4.0, 1.0, 0.0), (0.25, 3.0, -1.0)];
        let x =
            |t: f64| -> Vec<f64> { coef.iter().map(|(a, b, c)| a * t * t + b * t + c).collect() };
        let err = local_error(&x(t0), &x(t1), &x(t2), t1 - t0, t2 - t1);
        let want = 4.0 * (t2 - t1) * (t2 - t1);
        assert!((err - want).abs() < 1e-12 * want, "{err} vs {want}");
        // Linear in t: no error.
        let y = |t: f64| vec![2.0 * t - 1.0, 0.5 * t];
        assert!(local_error(&y(t0), &y(t1), &y(t2), t1 - t0, t2 - t1) < 1e-13);
    }

    #[test]
    fn the_proposal_follows_the_square_root_rule_within_its_limits() {
        let a = tol_1e3();
        let tmin = a.tau_min(0.01, 1.0);
        assert_eq!(tmin, 1e-5);
        let mut c = StepControl::new(0.01);
        // No history: accepted at the proposal.
        let v = c.judge(&a, tmin, 0.01, false, None);
        assert!(v.accept && v.next == 0.01);
        // err = tol/4: grows by 0.9·2 = 1.8.
        let v = c.judge(&a, tmin, 0.01, false, Some(2.5e-4));
        assert!(v.accept && (v.next - 0.018).abs() < 1e-15, "{v:?}");
        // Tiny error: at most 2×, and never above tau_max.
        let v = c.judge(&a, tmin, 0.08, false, Some(1e-12));
        assert!(v.accept && v.next == 0.1, "{v:?}");
        // err = 4·tol: rejected, retried at 0.45 τ.
        let v = c.judge(&a, tmin, 0.02, false, Some(4e-3));
        assert!(!v.accept && (v.next - 0.009).abs() < 1e-15, "{v:?}");
        // A huge error shrinks by at most 5×.
        let v = c.judge(&a, tmin, 0.02, false, Some(1.0));
        assert!(!v.accept && (v.next - 0.004).abs() < 1e-15, "{v:?}");
        // At the floor the step is accepted and counted.
        let v = c.judge(&a, tmin, tmin, false, Some(1.0));
        assert!(v.accept && v.next == tmin && c.at_floor == 1, "{v:?}");
        assert_eq!((c.accepted, c.rejected), (4, 2));
        assert_eq!(c.retry(tmin, tmin), None);
        assert_eq!(c.retry(0.04, tmin), Some(0.01));
    }

    /// The controller goes through the checkpoint's JSON header before any step and after some.
    #[test]
    fn controller_round_trips_through_json() {
        let a = tol_1e3();
        let mut c = StepControl::new(0.01);
        let back: StepControl = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        c.judge(&a, 1e-5, 0.01, false, None);
        c.judge(&a, 1e-5, 0.01, true, Some(2.5e-4));
        let back: StepControl = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        assert_eq!((c.unchecked, c.accepted, c.tau_shortest), (1, 2, 0.01));
    }

    /// A landing step keeps the proposal unless its own estimate predicts it too long.
    #[test]
    fn a_landing_step_keeps_the_proposal_it_can_support() {
        let a = tol_1e3();
        let mut c = StepControl::new(0.05);
        // Landing step of 0.001 with err = tol/100: predicts 0.009 < 0.05.
        let v = c.judge(&a, 1e-5, 0.001, true, Some(1e-5));
        assert!(v.accept && (v.next - 0.009).abs() < 1e-12, "{v:?}");
        // A tiny error keeps the proposal.
        c.tau_next = 0.05;
        let v = c.judge(&a, 1e-5, 0.001, true, Some(1e-12));
        assert!(v.accept && v.next == 0.05, "{v:?}");
    }

    #[test]
    fn clipping_lands_on_the_target_without_slivers() {
        assert_eq!(clip(0.1, 0.0, 1.0), (0.1, false));
        let (s, l) = clip(0.1, 0.85, 1.0);
        assert!((s - 0.075).abs() < 1e-15 && !l);
        let (s, l) = clip(0.1, 0.925, 1.0);
        assert!((s - 0.075).abs() < 1e-15 && l);
        assert!(clip(0.1, 0.9, 1.0).1);
    }
}
