//! Scene files: one JSON object per run, parsed strictly (unknown keys are errors) and validated
//! before anything is written, so a bad scene leaves earlier results untouched.

use serde::{Deserialize, Serialize};
use std::path::Path;

/// A scene that failed to load; the message names the file and the field.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {message}")]
pub struct SceneError {
    pub file: String,
    pub message: String,
}

impl SceneError {
    pub fn field(file: &str, field: &str, msg: impl std::fmt::Display) -> Self {
        SceneError {
            file: file.to_string(),
            message: format!("field `{field}`: {msg}"),
        }
    }
}

/// Read and parse a JSON scene of type `T`, then run its validation.
pub fn load<T: for<'de> Deserialize<'de> + Validate>(path: &Path) -> Result<T, SceneError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| SceneError {
        file: file.clone(),
        message: format!("cannot read scene: {e}"),
    })?;
    let scene: T = serde_json::from_str(&text).map_err(|e| SceneError {
        file: file.clone(),
        message: format!("invalid scene: {e}"),
    })?;
    scene.validate(&file)?;
    Ok(scene)
}

pub trait Validate {
    fn validate(&self, file: &str) -> Result<(), SceneError>;
}

/// Time-stepping scheme of stage one.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Scheme {
    /// The paper's scheme: f'(ρ) linearised by one Taylor step, all linear terms implicit; one
    /// LU refactorisation (symbolic phase reused) of the 3n×3n (ρ, μ, ν) system per step.
    Linearized,
    /// Linear stabilisation: ρ³ explicit plus S(ρ − ρ_prev) implicit; the eliminated n×n matrix is
    /// constant and SPD, so it is factorised once (Cholesky) and each step is two triangular solves.
    Stabilized,
}

/// Which neighbour count defines a defect.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum DefectRule {
    /// Coordination in the Delaunay triangulation of the particles (convex hull on the sphere).
    Delaunay,
    /// The paper's rule: #{j : |p_i − p_j| < 1.5a}.
    Euclidean,
}

/// Initial density.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Init {
    /// ρ = ρ̄ + U(−amplitude, amplitude), seeded; shifted so that its mean is exactly ρ̄.
    Random {
        #[serde(default = "default_noise")]
        amplitude: f64,
    },
    /// Gaussian bumps at the 10T + 2 points of a geodesic icosahedron of frequency √T, plus seeded
    /// noise of `noise` amplitude; shifted so that its mean is exactly ρ̄.
    Icosahedral {
        frequency: usize,
        #[serde(default = "default_bump")]
        amplitude: f64,
        #[serde(default)]
        noise: f64,
    },
    /// The Caspar–Klug T = 3 arrangement (32 particles: the 12 icosahedron vertices, 5-fold, and
    /// the 20 face centres, 6-fold), bumps as for `icosahedral`.
    T3 {
        #[serde(default = "default_bump")]
        amplitude: f64,
        #[serde(default)]
        noise: f64,
    },
}

fn default_noise() -> f64 {
    0.1
}
fn default_bump() -> f64 {
    0.8
}
fn default_epsilon() -> f64 {
    0.4
}
fn default_rho_mean() -> f64 {
    -0.3
}
fn default_scheme() -> Scheme {
    Scheme::Stabilized
}
fn default_stabilization() -> f64 {
    1.0
}
fn default_tau() -> f64 {
    2.0
}
fn default_t_max() -> f64 {
    5000.0
}
fn default_tolerance() -> f64 {
    1e-7
}
fn default_check_interval() -> usize {
    10
}
fn default_defect_rule() -> DefectRule {
    DefectRule::Delaunay
}

/// Area per particle used to choose R for a requested particle count N: R = √(N A_p / 4π) with
/// A_p = (√3/2) a², the cell of the flat hexagonal PFC lattice (a = 4π/√3), ≈ 45.58.
/// Measured (README, "choosing R"): icosahedral starts with N = 42, 162, 362 keep N for A_p from
/// 44 to 46 and lose 12 particles at 42 (N = 362); random starts at equal R end with fewer.
pub const AREA_PER_PARTICLE: f64 = 45.584_728_029_072_68;

/// Stage one scene: PFC on a sphere.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PfcScene {
    pub name: String,
    /// Sphere radius; give either `radius` or `particles`.
    #[serde(default)]
    pub radius: Option<f64>,
    /// Requested particle count N; R = √(N · AREA_PER_PARTICLE / 4π) when `radius` is absent.
    #[serde(default)]
    pub particles: Option<usize>,
    /// Target mean edge length of the surface mesh (0 < h < R).
    pub h: f64,
    #[serde(default = "default_epsilon")]
    pub epsilon: f64,
    #[serde(default = "default_rho_mean")]
    pub rho_mean: f64,
    pub init: Init,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "default_scheme")]
    pub scheme: Scheme,
    /// Stabilisation constant S of the stabilised scheme (S ≥ ε keeps the matrix SPD).
    #[serde(default = "default_stabilization")]
    pub stabilization: f64,
    /// Time step τ.
    #[serde(default = "default_tau")]
    pub tau: f64,
    /// Simulated time after which the run stops even if not steady (then `converged` is false).
    #[serde(default = "default_t_max")]
    pub t_max: f64,
    /// Steady state: |ΔF| / (|F| Δt) < tolerance between two checks, and the particle set unchanged.
    #[serde(default = "default_tolerance")]
    pub tolerance: f64,
    /// Steps between two steady-state checks (energy and particle set).
    #[serde(default = "default_check_interval")]
    pub check_interval: usize,
    #[serde(default = "default_defect_rule")]
    pub defect_rule: DefectRule,
    /// A particle is a vertex maximum of ρ with ρ > threshold.
    #[serde(default)]
    pub threshold: f64,
    /// Minimum simulated time before steady state may be declared.
    #[serde(default)]
    pub t_min: f64,
}

impl PfcScene {
    /// The radius and the rule that chose it.
    pub fn resolved_radius(&self) -> (f64, String) {
        match (self.radius, self.particles) {
            (Some(r), _) => (r, "given".to_string()),
            (None, Some(n)) => (
                (n as f64 * AREA_PER_PARTICLE / (4.0 * std::f64::consts::PI)).sqrt(),
                format!("R = sqrt(N * {AREA_PER_PARTICLE} / (4 pi)) with N = {n}"),
            ),
            (None, None) => unreachable!("validated"),
        }
    }
}

/// Icosahedral start: at most this many bumps per particle the sphere holds (4πR² / A_p).
pub const MAX_BUMPS_PER_PARTICLE: f64 = 2.0;
/// Icosahedral start: at most this many bumps whatever R.
pub const MAX_BUMPS: f64 = 20_000.0;

/// `field` must be finite and > 0.
pub fn positive(file: &str, field: &str, v: f64) -> Result<(), SceneError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(SceneError::field(
            file,
            field,
            format!("must be > 0 (got {v})"),
        ))
    }
}

impl Validate for PfcScene {
    fn validate(&self, file: &str) -> Result<(), SceneError> {
        if self.name.is_empty() {
            return Err(SceneError::field(file, "name", "must not be empty"));
        }
        if self.radius.is_none() && self.particles.is_none() {
            return Err(SceneError::field(
                file,
                "radius",
                "give `radius` or `particles`",
            ));
        }
        if let (Some(r), Some(n)) = (self.radius, self.particles) {
            return Err(SceneError::field(
                file,
                "radius",
                format!(
                    "give `radius` or `particles`, not both (got radius {r} and particles {n})"
                ),
            ));
        }
        if let Some(r) = self.radius {
            positive(file, "radius", r)?;
        }
        if let Some(n) = self.particles {
            if n < 2 {
                return Err(SceneError::field(
                    file,
                    "particles",
                    format!("must be ≥ 2 (got {n})"),
                ));
            }
        }
        let (r, _) = self.resolved_radius();
        positive(file, "h", self.h)?;
        if self.h >= r {
            return Err(SceneError::field(
                file,
                "h",
                format!("must be < R = {r} (got {})", self.h),
            ));
        }
        let nv_estimate = 4.0 * std::f64::consts::PI * r * r / (0.433 * self.h * self.h) / 2.0;
        if nv_estimate > 2.0e6 {
            return Err(SceneError::field(
                file,
                "h",
                format!("gives about {nv_estimate:.0} vertices; more than 2e6 is refused"),
            ));
        }
        if !self.epsilon.is_finite() {
            return Err(SceneError::field(file, "epsilon", "must be finite"));
        }
        if !self.rho_mean.is_finite() {
            return Err(SceneError::field(file, "rho_mean", "must be finite"));
        }
        positive(file, "tau", self.tau)?;
        positive(file, "t_max", self.t_max)?;
        positive(file, "tolerance", self.tolerance)?;
        // The run ends at the step nearest t_max; a τ above t_max could not end there.
        if self.tau > self.t_max {
            return Err(SceneError::field(
                file,
                "tau",
                format!(
                    "must be ≤ t_max = {} (got {}): the run stops at the step nearest t_max",
                    self.t_max, self.tau
                ),
            ));
        }
        if self.check_interval == 0 {
            return Err(SceneError::field(file, "check_interval", "must be ≥ 1"));
        }
        if self.t_min < 0.0 || !self.t_min.is_finite() {
            return Err(SceneError::field(file, "t_min", "must be ≥ 0"));
        }
        if self.scheme == Scheme::Stabilized && self.stabilization < self.epsilon {
            return Err(SceneError::field(
                file,
                "stabilization",
                format!(
                    "must be ≥ epsilon = {} so that the matrix is SPD (got {})",
                    self.epsilon, self.stabilization
                ),
            ));
        }
        match &self.init {
            Init::Random { amplitude } => {
                if !(amplitude.is_finite() && *amplitude >= 0.0) {
                    return Err(SceneError::field(file, "init.amplitude", "must be ≥ 0"));
                }
            }
            Init::Icosahedral {
                frequency,
                amplitude,
                noise,
            } => {
                if *frequency == 0 {
                    return Err(SceneError::field(file, "init.frequency", "must be ≥ 1"));
                }
                // 10 f² + 2 bumps; more than the sphere holds at the lattice spacing is no start
                // for a crystal (and the bumps' relaxation costs O(bumps²)).
                let held = 4.0 * std::f64::consts::PI * r * r / AREA_PER_PARTICLE;
                let limit = (MAX_BUMPS_PER_PARTICLE * held).min(MAX_BUMPS);
                let bumps = 10.0 * (*frequency as f64).powi(2) + 2.0;
                if bumps > limit {
                    return Err(SceneError::field(
                        file,
                        "init.frequency",
                        format!(
                            "gives {bumps:.0} bumps (10 f² + 2 with f = {frequency}); the sphere R = {r} holds about {held:.0} particles, more than {limit:.0} bumps are refused"
                        ),
                    ));
                }
                if !amplitude.is_finite() || !noise.is_finite() || *noise < 0.0 {
                    return Err(SceneError::field(
                        file,
                        "init.amplitude",
                        "amplitude and noise must be finite, noise ≥ 0",
                    ));
                }
            }
            Init::T3 { amplitude, noise } => {
                if !amplitude.is_finite() || !noise.is_finite() || *noise < 0.0 {
                    return Err(SceneError::field(
                        file,
                        "init.amplitude",
                        "amplitude and noise must be finite, noise ≥ 0",
                    ));
                }
            }
        }
        Ok(())
    }
}
