//! The one-mode PFC model's local free energy and the lattice it selects: defined here once, used
//! by stage one ([`crate::pfc`], [`crate::particles`]), by the stiffness models and by stage two.

use serde_json::Value;

/// f(ρ) = ½(1 − ε)ρ² + ¼ρ⁴, the local part of the PFC energy (paper eq. 1.1).
#[inline]
pub fn f_pot(rho: f64, eps: f64) -> f64 {
    0.5 * (1.0 - eps) * rho * rho + 0.25 * rho.powi(4)
}

/// Lattice spacing `a = 4π/√3` of the hexagonal PFC phase (one density peak per cell), the
/// paper's particle distance (§5.1) and the DDL's saturation distance.
pub const LATTICE_SPACING: f64 = 4.0 * std::f64::consts::PI / 1.732_050_807_568_877_2;

/// [`LATTICE_SPACING`], for callers that want a function.
#[inline]
pub fn lattice_spacing() -> f64 {
    LATTICE_SPACING
}

/// A PFC parameter of a stage-one scene (as recorded in the defects artifact) that is missing or
/// not a finite number.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ParamsError {
    #[error("the artifact's scene has no field `{0}` (it records every PFC parameter as run)")]
    Missing(&'static str),
    #[error("the artifact's scene field `{name}` is not a finite number (got {got})")]
    NotFinite { name: &'static str, got: String },
}

/// The PFC parameters ε and ρ̄ of a stage-one run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PfcParams {
    pub epsilon: f64,
    pub rho_mean: f64,
}

impl PfcParams {
    /// Reads `epsilon` and `rho_mean` from the artifact's `scene` (stage one writes the scene with
    /// its defaults filled in, so both are always there): no silent default, an error naming the
    /// field when one is missing or not finite.
    pub fn from_scene(scene: &Value) -> Result<Self, ParamsError> {
        let read = |name: &'static str| -> Result<f64, ParamsError> {
            let v = scene.get(name).ok_or(ParamsError::Missing(name))?;
            match v.as_f64() {
                Some(x) if x.is_finite() => Ok(x),
                _ => Err(ParamsError::NotFinite {
                    name,
                    got: v.to_string(),
                }),
            }
        };
        Ok(PfcParams {
            epsilon: read("epsilon")?,
            rho_mean: read("rho_mean")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lattice_spacing_is_four_pi_over_root_three() {
        assert_eq!(LATTICE_SPACING, 4.0 * std::f64::consts::PI / 3f64.sqrt());
        assert_eq!(lattice_spacing(), LATTICE_SPACING);
    }

    #[test]
    fn f_has_its_minimum_at_zero_for_small_epsilon() {
        // f'(ρ) = (1 − ε)ρ + ρ³: zero only at ρ = 0 for ε < 1, and f(0) = 0.
        assert_eq!(f_pot(0.0, 0.4), 0.0);
        assert!((f_pot(1.0, 0.4) - (0.3 + 0.25)).abs() < 1e-15);
        assert_eq!(f_pot(-0.7, 0.4), f_pot(0.7, 0.4));
    }

    #[test]
    fn params_are_read_typed_and_missing_ones_are_named() {
        let ok = serde_json::json!({"epsilon": 0.4, "rho_mean": -0.3, "name": "x"});
        assert_eq!(
            PfcParams::from_scene(&ok).unwrap(),
            PfcParams {
                epsilon: 0.4,
                rho_mean: -0.3
            }
        );
        let no_rho = serde_json::json!({"epsilon": 0.4});
        assert_eq!(
            PfcParams::from_scene(&no_rho),
            Err(ParamsError::Missing("rho_mean"))
        );
        let text = serde_json::json!({"epsilon": "0.4", "rho_mean": -0.3});
        let e = PfcParams::from_scene(&text).unwrap_err();
        assert!(matches!(
            e,
            ParamsError::NotFinite {
                name: "epsilon",
                ..
            }
        ));
        assert!(e.to_string().contains("`epsilon`"), "{e}");
    }
}
