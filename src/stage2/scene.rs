//! The stage-two scene: its fields, their defaults, and their validation.

use super::adaptive::Adaptive;
use super::steady::Steady;
use crate::diffuse::evolution::{
    layer_width, DensityPreconditioner, PhiGuess, PhiPreconditioner, PhiQCycle, PhiSolver,
    TensionScheme,
};
use crate::scene::{positive as pos, SceneError, Validate};
use serde::{Deserialize, Serialize};

/// Bending-stiffness model.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum StiffnessModel {
    /// κ_N = M_N min{min over defects |x − p_i|, a} + δκ_N.
    Ddl {
        m_n: f64,
        #[serde(default = "default_delta")]
        delta: f64,
    },
    /// κ_N = M_N (g̃ − min g̃) + δκ_N, g̃ the Gaussian RBF interpolant of g at the particles.
    Vbs {
        m_n: f64,
        beta: f64,
        #[serde(default = "default_delta")]
        delta: f64,
    },
}

fn default_delta() -> f64 {
    crate::stiffness::DEFAULT_DELTA
}
fn d_kappa() -> f64 {
    0.6
}
fn d_one() -> f64 {
    1.0
}
fn d_box() -> f64 {
    15.0 / 11.5
}
fn d_band() -> f64 {
    1e-3
}
fn d_xi() -> f64 {
    1e-6
}
fn d_tol() -> f64 {
    1e-8
}
fn d_iters() -> usize {
    1000
}
fn d_restart() -> usize {
    100
}
fn d_record() -> usize {
    10
}
fn d_true() -> bool {
    true
}
fn d_phi_band_tol() -> f64 {
    crate::diffuse::evolution::DEFAULT_PHI_BAND_TOL
}
/// The VBS default of `relax_time` and `relax_tau`: one density step of τ = 0.01 before κ_N is
/// built, so that the particles' g are read off a relaxed density and not off the stage-one P1
/// field extended into the box, whose kinks a fine grid's derivatives pick up (test
/// `vbs_g_on_a_fine_grid_needs_the_density_relaxed`, docs/study.md).
pub const VBS_RELAX: f64 = 0.01;
/// The DDL default of `relax_tau` (DDL does not relax unless `relax_time` is given).
pub const RELAX_TAU: f64 = 1.0;

/// Stage two scene.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MorphScene {
    pub name: String,
    pub stiffness: StiffnessModel,
    /// Interface width parameter κ.
    #[serde(default = "d_kappa")]
    pub kappa: f64,
    #[serde(default = "d_one")]
    pub gamma: f64,
    pub m_a: f64,
    #[serde(default)]
    pub m_v: f64,
    pub tau: f64,
    pub t_end: f64,
    /// Grid spacing; the layer 0.05 < φ < 0.95 (4.16κ wide) must span ≥ 4 cells.
    pub h: f64,
    /// Box half-width over R (used when `box_half_width` is absent).
    #[serde(default = "d_box")]
    pub box_scale: f64,
    /// Box half-width L (overrides `box_scale`). The margin L − R must hold the layer.
    #[serde(default)]
    pub box_half_width: Option<f64>,
    /// Times at which isosurfaces are written (0 ≤ t ≤ t_end).
    pub output_times: Vec<f64>,
    /// Steps between time-series rows (with `adaptive`, rows are then uneven in time).
    #[serde(default = "d_record")]
    pub record_every: usize,
    /// Steps between κ_N rebuilds from re-detected particles (0: never). Default: 50 for DDL,
    /// 0 for VBS (rebuilt VBS κ_N made F_Helfrich jump 5–12×; README). With `adaptive` a period
    /// in time, `rebuild_every`·`tau`, on whose multiples the steps land.
    #[serde(default)]
    pub rebuild_every: Option<usize>,
    #[serde(default = "d_true")]
    pub couple_density: bool,
    #[serde(default = "d_band")]
    pub band_cut: f64,
    #[serde(default = "d_xi")]
    pub xi: f64,
    #[serde(default = "d_one")]
    pub stabilization: f64,
    #[serde(default = "d_tol")]
    pub solver_tol: f64,
    #[serde(default = "d_iters")]
    pub max_iters: usize,
    /// GMRES restart length (Krylov vectors kept) of the φ solve.
    #[serde(default = "d_restart")]
    pub gmres_restart: usize,
    /// Time discretisation of the tension term: "split" (default, σ⁻ explicit) or "implicit".
    #[serde(default)]
    pub tension: TensionScheme,
    /// Where the φ step solves: "band" (default: the cells of the interface) or "full" (the
    /// whole grid, the reference).
    #[serde(default)]
    pub phi_solver: PhiSolver,
    /// The band core holds the cells with min(|φ|, |1 − φ|) > tol (plus a pad); the others are held.
    #[serde(default = "d_phi_band_tol")]
    pub phi_band_tol: f64,
    /// The cycle of the band solve's inner Q solves: "red_black" (default), "three_level" (the
    /// cycle of numerics version 3) or "two_level" (the default up to version 2; see
    /// `PhiQCycle`).
    #[serde(default)]
    pub phi_q_cycle: PhiQCycle,
    /// Where the band solve's FGMRES starts: "last_step" (default: the last step's increment,
    /// scaled by τ/τ_last) or "zero" (numerics version 4 and before; see `PhiGuess`).
    #[serde(default)]
    pub phi_guess: PhiGuess,
    /// Preconditioner of the full-grid φ solve: "scaled" (default) or "mean".
    #[serde(default)]
    pub phi_preconditioner: PhiPreconditioner,
    /// Preconditioner of the density CG: "auto" (default: "factored" where τ/h⁶ ≥ 0.1, as
    /// `DensityPreconditioner::by_stiffness` says, else Jacobi, spectral if Jacobi stalls),
    /// "jacobi", "spectral", "factored" (multigrid on the band) or "factored_cubic" (its
    /// cycles combined as up to numerics version 5, the reference). "factored" is the cheaper
    /// where τ/h⁶ ≥ 0.1 (Fig 7.1 at κ = h ≤ 0.42, Figs 7.3–7.6), Jacobi below (Fig 7.1 at
    /// κ = h = 0.6).
    #[serde(default)]
    pub density_preconditioner: DensityPreconditioner,
    /// Diffuse PFC alone (φ fixed) for this long before the coupled run (0: none). Absent:
    /// [`VBS_RELAX`] for VBS, 0 for DDL ([`MorphScene::relaxation`]).
    #[serde(default)]
    pub relax_time: Option<f64>,
    /// Its time step. Absent: [`VBS_RELAX`] for VBS, [`RELAX_TAU`] for DDL.
    #[serde(default)]
    pub relax_tau: Option<f64>,
    /// Particle count the scene is meant for (checked against the artifact when given).
    #[serde(default)]
    pub particles: Option<usize>,
    /// Stop at a steady state ([`Steady`]); absent: run to `t_end`. With it `t_end` is a limit.
    #[serde(default)]
    pub steady: Option<Steady>,
    /// Adaptive time step ([`Adaptive`]): `tau` is then the first step. Absent: every step is
    /// `tau` (and the key stays out of the scene the summary and checkpoint carry, so that runs
    /// and checkpoints of fixed-step scenes made before the field existed still match).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adaptive: Option<Adaptive>,
}

impl MorphScene {
    /// The density relaxation before the coupled run, as (τ, steps); `None` for none. The
    /// defaults of `relax_time` and `relax_tau` depend on the stiffness model (see the fields).
    pub fn relaxation(&self) -> Option<(f64, usize)> {
        let d = self.with_defaults();
        let (time, tau) = (
            d.relax_time.unwrap_or(0.0),
            d.relax_tau.unwrap_or(RELAX_TAU),
        );
        (time > 0.0).then(|| (tau, (time / tau).ceil() as usize))
    }

    /// The scene with `relax_time` and `relax_tau` set to the values the run uses, for the
    /// summary and the checkpoint (a VBS scene written before the default changed does not
    /// resume from a checkpoint made without it).
    pub fn with_defaults(&self) -> MorphScene {
        let (time, tau) = match self.stiffness {
            StiffnessModel::Vbs { .. } => (VBS_RELAX, VBS_RELAX),
            StiffnessModel::Ddl { .. } => (0.0, RELAX_TAU),
        };
        let mut s = self.clone();
        s.relax_time = Some(self.relax_time.unwrap_or(time));
        s.relax_tau = Some(self.relax_tau.unwrap_or(tau));
        if let Some(a) = &mut s.adaptive {
            a.tau_min = Some(a.tau_min(self.tau, self.t_end));
        }
        s
    }

    /// The longest step the run may take: `adaptive.tau_max`, else `tau`.
    pub fn longest_step(&self) -> f64 {
        self.adaptive.as_ref().map_or(self.tau, |a| a.tau_max)
    }
}

impl Validate for MorphScene {
    fn validate(&self, file: &str) -> Result<(), SceneError> {
        if self.name.is_empty() {
            return Err(SceneError::field(file, "name", "must not be empty"));
        }
        pos(file, "kappa", self.kappa)?;
        pos(file, "gamma", self.gamma)?;
        pos(file, "tau", self.tau)?;
        pos(file, "t_end", self.t_end)?;
        if self.tau >= self.t_end {
            return Err(SceneError::field(
                file,
                "tau",
                format!("must be < t_end = {} (got {})", self.t_end, self.tau),
            ));
        }
        pos(file, "h", self.h)?;
        pos(file, "band_cut", self.band_cut)?;
        pos(file, "xi", self.xi)?;
        pos(file, "solver_tol", self.solver_tol)?;
        if !(self.phi_band_tol > 0.0 && self.phi_band_tol < 0.5) {
            return Err(SceneError::field(
                file,
                "phi_band_tol",
                format!("must lie in (0, 0.5) (got {})", self.phi_band_tol),
            ));
        }
        if let Some(l) = self.box_half_width {
            pos(file, "box_half_width", l)?;
        }
        if self.box_scale <= 1.0 || !self.box_scale.is_finite() {
            return Err(SceneError::field(
                file,
                "box_scale",
                format!("must be > 1 (got {})", self.box_scale),
            ));
        }
        if !(self.m_a >= 0.0 && self.m_v >= 0.0) {
            return Err(SceneError::field(file, "m_a", "m_a and m_v must be ≥ 0"));
        }
        let cells = layer_width(self.kappa) / self.h;
        if cells < 4.0 {
            return Err(SceneError::field(
                file,
                "h",
                format!(
                    "grid too coarse for kappa = {}: the layer (width {:.3}) spans {cells:.2} cells, at least 4 are needed (h ≤ {:.4})",
                    self.kappa,
                    layer_width(self.kappa),
                    layer_width(self.kappa) / 4.0
                ),
            ));
        }
        if self.stabilization <= 0.0 {
            return Err(SceneError::field(file, "stabilization", "must be > 0"));
        }
        if self.gmres_restart == 0 || self.max_iters == 0 {
            return Err(SceneError::field(
                file,
                "gmres_restart",
                "gmres_restart and max_iters must be ≥ 1",
            ));
        }
        if self.record_every == 0 {
            return Err(SceneError::field(file, "record_every", "must be ≥ 1"));
        }
        if self
            .output_times
            .iter()
            .any(|t| !(0.0..=self.t_end * (1.0 + 1e-12)).contains(t))
        {
            return Err(SceneError::field(
                file,
                "output_times",
                format!("must lie in [0, t_end = {}]", self.t_end),
            ));
        }
        if let Some(st) = &self.steady {
            pos(file, "steady.window", st.window)?;
            pos(file, "steady.asphericity_rate", st.asphericity_rate)?;
            pos(file, "steady.energy_rate", st.energy_rate)?;
            pos(file, "steady.asphericity_floor", st.asphericity_floor)?;
            let row = self.record_every as f64 * self.longest_step();
            // The slack of `steady_rates`' window, so that exactly three rows are allowed.
            if st.measure == super::steady::Measure::Trend && st.window < 3.0 * row * (1.0 - 1e-9) {
                return Err(SceneError::field(
                    file,
                    "steady.window",
                    format!(
                        "with `measure` \"trend\" must be at least 3 · record_every · tau = {} (tau_max with `adaptive`) so that the slope is fitted to four rows or more (got {})",
                        3.0 * row,
                        st.window
                    ),
                ));
            }
            if st.window < row || st.window >= self.t_end {
                return Err(SceneError::field(
                    file,
                    "steady.window",
                    format!(
                        "must lie in [record_every · tau = {row} (tau_max with `adaptive`), t_end = {}) so that it holds two rows of the time series and can end before t_end (got {})",
                        self.t_end, st.window
                    ),
                ));
            }
        }
        if let Some(a) = &self.adaptive {
            pos(file, "adaptive.tol", a.tol)?;
            pos(file, "adaptive.tau_max", a.tau_max)?;
            if a.tau_max < self.tau || a.tau_max >= self.t_end {
                return Err(SceneError::field(
                    file,
                    "adaptive.tau_max",
                    format!(
                        "must lie in [tau = {}, t_end = {}) (got {})",
                        self.tau, self.t_end, a.tau_max
                    ),
                ));
            }
            let tmin = a.tau_min(self.tau, self.t_end);
            // Steps land on output times to 1e-9·t_end: a step must be far longer than that.
            if !(tmin >= 1e-6 * self.t_end && tmin <= self.tau) {
                // Without a given tau_min the default is tau itself here: tau is what is wrong.
                let field = match a.tau_min {
                    Some(_) => "adaptive.tau_min",
                    None => "tau",
                };
                return Err(SceneError::field(
                    file,
                    field,
                    format!(
                        "adaptive.tau_min must lie in [1e-6 · t_end = {}, tau = {}] (got {tmin}{})",
                        1e-6 * self.t_end,
                        self.tau,
                        if a.tau_min.is_some() {
                            ""
                        } else {
                            ", the default"
                        }
                    ),
                ));
            }
        }
        if let Some(t) = self.relax_time {
            if !(t >= 0.0 && t.is_finite()) {
                return Err(SceneError::field(
                    file,
                    "relax_time",
                    format!("must be finite and ≥ 0 (got {t})"),
                ));
            }
        }
        if let Some(t) = self.relax_tau {
            pos(file, "relax_tau", t)?;
        }
        match self.stiffness {
            StiffnessModel::Ddl { m_n, delta } => {
                if !(m_n >= 0.0 && delta > 0.0) {
                    return Err(SceneError::field(
                        file,
                        "stiffness.m_n",
                        "m_n ≥ 0 and delta > 0 required",
                    ));
                }
            }
            StiffnessModel::Vbs { m_n, beta, delta } => {
                if !(m_n >= 0.0 && delta > 0.0) {
                    return Err(SceneError::field(
                        file,
                        "stiffness.m_n",
                        "m_n ≥ 0 and delta > 0 required",
                    ));
                }
                pos(file, "stiffness.beta", beta)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(stiffness: serde_json::Value, extra: serde_json::Value) -> MorphScene {
        let mut v = serde_json::json!({
            "name": "s", "stiffness": stiffness, "m_a": 1.0, "tau": 0.1, "t_end": 1.0, "h": 0.6,
            "output_times": []
        });
        for (k, x) in extra.as_object().unwrap() {
            v[k] = x.clone();
        }
        serde_json::from_value(v).unwrap()
    }

    /// VBS relaxes the density one step of τ = 0.01 unless told otherwise, DDL not at all; given
    /// values win; the summary's scene states what ran.
    #[test]
    fn relaxation_defaults_follow_the_stiffness_model() {
        let vbs = serde_json::json!({"kind": "vbs", "m_n": 3.0, "beta": 0.06});
        let ddl = serde_json::json!({"kind": "ddl", "m_n": 120.0});
        let none = serde_json::json!({});
        assert_eq!(
            scene(vbs.clone(), none.clone()).relaxation(),
            Some((VBS_RELAX, 1))
        );
        assert_eq!(scene(ddl.clone(), none.clone()).relaxation(), None);
        let off = serde_json::json!({"relax_time": 0.0});
        assert_eq!(scene(vbs.clone(), off).relaxation(), None);
        let long = serde_json::json!({"relax_time": 2.5});
        assert_eq!(
            scene(ddl.clone(), long.clone()).relaxation(),
            Some((1.0, 3))
        );
        assert_eq!(
            scene(vbs.clone(), long).relaxation(),
            Some((VBS_RELAX, 250))
        );
        let tau = serde_json::json!({"relax_tau": 0.005});
        assert_eq!(
            scene(vbs.clone(), tau.clone()).relaxation(),
            Some((0.005, 2))
        );
        assert_eq!(scene(ddl.clone(), tau).relaxation(), None);
        let d = scene(vbs, none.clone()).with_defaults();
        assert_eq!(
            (d.relax_time, d.relax_tau),
            (Some(VBS_RELAX), Some(VBS_RELAX))
        );
        let d = scene(ddl.clone(), none).with_defaults();
        assert_eq!((d.relax_time, d.relax_tau), (Some(0.0), Some(RELAX_TAU)));
        // A given relax_tau is kept where there is no relaxation.
        let d = scene(ddl, serde_json::json!({"relax_tau": 0.5})).with_defaults();
        assert_eq!((d.relax_time, d.relax_tau), (Some(0.0), Some(0.5)));
    }

    #[test]
    fn bad_adaptive_fields_are_refused_by_name() {
        let ddl = serde_json::json!({"kind": "ddl", "m_n": 120.0});
        let ok = serde_json::json!({"adaptive": {"tol": 1e-3, "tau_max": 0.5}});
        let s = scene(ddl.clone(), ok);
        s.validate("x.json").unwrap();
        assert_eq!(s.with_defaults().adaptive.unwrap().tau_min, Some(1e-4));
        // A fixed-step scene carries no `adaptive` key (its runs match those of older builds).
        // The default tau_min is valid for a long run too (tau/1000 would be < 1e-6 · t_end).
        let long = serde_json::json!({"t_end": 200.0, "adaptive": {"tol": 1e-3, "tau_max": 0.5}});
        let s = scene(ddl.clone(), long);
        s.validate("x.json").unwrap();
        assert_eq!(
            s.with_defaults().adaptive.unwrap().tau_min,
            Some(1e-6 * 200.0)
        );
        let fixed = serde_json::to_value(scene(ddl.clone(), serde_json::json!({})).with_defaults());
        assert!(fixed.unwrap().get("adaptive").is_none());
        for (field, a) in [
            (
                "adaptive.tol",
                serde_json::json!({"tol": 0.0, "tau_max": 0.5}),
            ),
            (
                "adaptive.tau_max",
                serde_json::json!({"tol": 1e-3, "tau_max": 0.05}),
            ),
            (
                "adaptive.tau_max",
                serde_json::json!({"tol": 1e-3, "tau_max": 1.0}),
            ),
            (
                "adaptive.tau_min",
                serde_json::json!({"tol": 1e-3, "tau_max": 0.5, "tau_min": 0.2}),
            ),
            (
                "adaptive.tau_min",
                serde_json::json!({"tol": 1e-3, "tau_max": 0.5, "tau_min": -1.0}),
            ),
            (
                "adaptive.tau_min",
                serde_json::json!({"tol": 1e-3, "tau_max": 0.5, "tau_min": 1e-7}),
            ),
        ] {
            let err = scene(ddl.clone(), serde_json::json!({ "adaptive": a }))
                .validate("x.json")
                .unwrap_err();
            assert!(err.to_string().contains(field), "{err}");
            assert!(err.to_string().contains("x.json"), "{err}");
        }
        // A tau below 1e-6 · t_end leaves no valid default tau_min: the error names `tau`.
        let tiny = serde_json::json!({"tau": 1e-7, "adaptive": {"tol": 1e-3, "tau_max": 0.5}});
        let err = scene(ddl.clone(), tiny).validate("x.json").unwrap_err();
        assert!(err.to_string().contains("field `tau`"), "{err}");
        // The steady window must hold two rows at the longest step.
        let st = serde_json::json!({
            "adaptive": {"tol": 1e-3, "tau_max": 0.5},
            "steady": {"window": 0.3, "asphericity_rate": 1e-3, "energy_rate": 1e-3}
        });
        let err = scene(ddl.clone(), st).validate("x.json").unwrap_err();
        assert!(err.to_string().contains("steady.window"), "{err}");
        // The trend measure needs four rows in the window.
        let st = serde_json::json!({
            "tau": 0.01, "record_every": 10, "t_end": 2.0,
            "steady": {"window": 0.25, "asphericity_rate": 1e-3, "energy_rate": 1e-3,
                       "measure": "trend"}
        });
        let err = scene(ddl.clone(), st.clone())
            .validate("x.json")
            .unwrap_err();
        assert!(err.to_string().contains("steady.window"), "{err}");
        assert!(err.to_string().contains("four rows"), "{err}");
        // Exactly three row intervals (0.3, which 3 · 0.1 misses by an ulp) are allowed.
        let mut ok = st;
        ok["steady"]["window"] = serde_json::json!(0.3);
        scene(ddl, ok).validate("x.json").unwrap();
    }

    #[test]
    fn bad_relaxation_fields_are_refused_by_name() {
        let ddl = serde_json::json!({"kind": "ddl", "m_n": 120.0});
        for (field, v) in [
            ("relax_time", -1.0),
            ("relax_tau", 0.0),
            ("relax_tau", -0.1),
        ] {
            let mut extra = serde_json::json!({});
            extra[field] = serde_json::json!(v);
            let err = scene(ddl.clone(), extra).validate("x.json").unwrap_err();
            assert!(err.to_string().contains(field), "{err}");
            assert!(err.to_string().contains("x.json"), "{err}");
        }
    }
}
