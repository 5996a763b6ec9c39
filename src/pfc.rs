//! Phase-field-crystal (PFC) density on a fixed sphere: stage one.
//!
//! Energy (paper eq. 1.1):  F(ρ) = ∫_Γ f(ρ) − |∇_Γ ρ|² + ½ (Δ_Γ ρ)²,  f(ρ) = ½(1 − ε)ρ² + ¼ρ⁴.
//! Conserved H⁻¹ gradient flow (eqs. 6.3–6.5 with D_t φ = 0):
//!     ∂_t ρ = Δ_Γ μ,   μ = f'(ρ) + 2ν + Δ_Γ ν,   ν = Δ_Γ ρ.
//! Space: P1 surface finite elements with lumped mass m_i, so Δ_Γ ≈ −L with L = M⁻¹K.
//! Discrete energy F_h(ρ) = Σ m_i f(ρ_i) − ρᵀKρ + ½ Σ m_i ν_i², ν = −M⁻¹Kρ; its M-gradient is
//! exactly μ above, so the semi-discrete flow M ρ' = −K μ decreases F_h and conserves Σ m_i ρ_i.
//!
//! Time (see [`Scheme`]): "linearized" is the paper's scheme, ρ³ ≈ 3ρ_m²ρ − 2ρ_m³, solved as the
//! 3n×3n block system in (ρ, μ, ν); "stabilized" treats ρ³ explicitly with S(ρ − ρ_m) implicit,
//! which makes the eliminated matrix M + τ(sK − 2KM⁻¹K + KM⁻¹KM⁻¹K), s = 1 − ε + S, constant and SPD.
//! Both conserve Σ m_i ρ_i because 1ᵀK = 0, and both have the same fixed points (steady states).

use crate::assembly::SurfaceFem;
use crate::mesh::{
    add, icosahedron, norm, normalize, relaxed_geodesic_points, scale, sub, SphereMesh,
};
use crate::particles::vertex_maxima;
use crate::rng::SplitMix64;
use crate::scene::{Init, PfcScene, Scheme};
use crate::solvers::direct::{Cholesky, DirectError, PatternLu};

/// f(ρ) and a are defined in [`crate::potential`]; re-exported for the stage-one callers.
pub use crate::potential::{f_pot, lattice_spacing};

#[derive(Debug, thiserror::Error)]
pub enum PfcError {
    #[error("linear solver: {0}")]
    Solver(#[from] DirectError),
    #[error("blow-up at step {step} (t = {time}): {what}")]
    BlowUp {
        step: usize,
        time: f64,
        what: String,
    },
}

#[allow(clippy::large_enum_variant)] // one per simulation
enum Stepper {
    Linearized {
        lu: PatternLu,
        /// Values in pattern order; only the (μ-row, ρ-col) diagonal changes per step.
        values: Vec<f64>,
        diag_positions: Vec<usize>,
    },
    Stabilized {
        chol: Cholesky,
        s: f64,
    },
}

/// A PFC run on one mesh.
pub struct Simulation {
    pub mesh: SphereMesh,
    pub fem: SurfaceFem,
    pub rho: Vec<f64>,
    pub epsilon: f64,
    pub tau: f64,
    pub time: f64,
    pub steps: usize,
    stepper: Stepper,
}

/// Gaussian bumps of width a/4 (one density peak) at `pts`, plus seeded noise.
fn bumps(
    mesh: &SphereMesh,
    pts: &[[f64; 3]],
    amplitude: f64,
    noise: f64,
    rng: &mut SplitMix64,
) -> Vec<f64> {
    let sigma = lattice_spacing() / 4.0;
    let cut = 4.0 * sigma;
    mesh.vertices
        .iter()
        .map(|x| {
            let mut v = 0.0;
            for p in pts {
                let d = norm(sub(*x, *p));
                if d < cut {
                    v += amplitude * (-d * d / (2.0 * sigma * sigma)).exp();
                }
            }
            v + rng.range(-noise, noise.max(0.0))
        })
        .collect()
}

/// Initial density for a scene on a mesh; the mean is shifted to ρ̄ exactly (lumped-mass mean).
pub fn initial_density(scene: &PfcScene, mesh: &SphereMesh, fem: &SurfaceFem) -> Vec<f64> {
    let mut rng = SplitMix64::new(scene.seed);
    let nv = mesh.n_vertices();
    let mut rho: Vec<f64> = match &scene.init {
        Init::Random { amplitude } => (0..nv).map(|_| rng.range(-amplitude, *amplitude)).collect(),
        Init::Icosahedral {
            frequency,
            amplitude,
            noise,
        } => bumps(
            mesh,
            &relaxed_geodesic_points(*frequency, mesh.radius, 200),
            *amplitude,
            *noise,
            &mut rng,
        ),
        Init::T3 { amplitude, noise } => {
            let (v, f) = icosahedron();
            let mut pts: Vec<[f64; 3]> = v.iter().map(|p| scale(*p, mesh.radius)).collect();
            for t in &f {
                let c = add(add(v[t[0]], v[t[1]]), v[t[2]]);
                pts.push(scale(normalize(c), mesh.radius));
            }
            bumps(mesh, &pts, *amplitude, *noise, &mut rng)
        }
    };
    let mean = fem.integral(&rho) / fem.mass_lumped.iter().sum::<f64>();
    for r in &mut rho {
        *r += scene.rho_mean - mean;
    }
    rho
}

impl Simulation {
    pub fn new(
        mesh: SphereMesh,
        rho: Vec<f64>,
        epsilon: f64,
        tau: f64,
        scheme: Scheme,
        stabilization: f64,
    ) -> Result<Self, PfcError> {
        let fem = SurfaceFem::from_mesh(&mesh);
        let n = mesh.n_vertices();
        let m = &fem.mass_lumped;
        let k = &fem.stiffness;
        let stepper = match scheme {
            Scheme::Stabilized => {
                let s = 1.0 - epsilon + stabilization;
                let minv: Vec<f64> = m.iter().map(|x| 1.0 / x).collect();
                let kmk = k.mul_diag_mul(&minv, k);
                let k3 = kmk.mul_diag_mul(&minv, k);
                // τ(K3 − 2 KMK + sK) + M on the pattern of K3 (which contains the others).
                let mut a = k3.axpby_into_pattern(tau, &kmk, -2.0 * tau);
                a = a.axpby_into_pattern(1.0, k, s * tau);
                a.add_diagonal(m);
                Stepper::Stabilized {
                    chol: Cholesky::new(&a)?,
                    s: stabilization,
                }
            }
            Scheme::Linearized => {
                let mut pattern = Vec::new();
                let mut values = Vec::new();
                let mut diag_positions = vec![0; n];
                let mut push = |r: usize, c: usize, v: f64, pattern: &mut Vec<(usize, usize)>| {
                    pattern.push((r, c));
                    values.push(v);
                };
                for (i, j, kij) in k.triplets() {
                    push(i, n + j, tau * kij, &mut pattern); // ρ-row: τ K μ
                    push(n + i, 2 * n + j, kij, &mut pattern); // μ-row: K ν
                    push(2 * n + i, j, kij, &mut pattern); // ν-row: K ρ
                }
                for i in 0..n {
                    push(i, i, m[i], &mut pattern);
                    diag_positions[i] = pattern.len();
                    push(n + i, i, 0.0, &mut pattern); // −m a ρ, set per step
                    push(n + i, n + i, m[i], &mut pattern);
                    push(n + i, 2 * n + i, -2.0 * m[i], &mut pattern);
                    push(2 * n + i, 2 * n + i, m[i], &mut pattern);
                }
                Stepper::Linearized {
                    lu: PatternLu::new(3 * n, &pattern)?,
                    values,
                    diag_positions,
                }
            }
        };
        Ok(Simulation {
            mesh,
            fem,
            rho,
            epsilon,
            tau,
            time: 0.0,
            steps: 0,
            stepper,
        })
    }

    /// Build mesh, matrices and initial density of a scene.
    pub fn from_scene(scene: &PfcScene) -> Result<Self, PfcError> {
        let (radius, _) = scene.resolved_radius();
        let mesh = SphereMesh::with_edge_length(radius, scene.h);
        let fem = SurfaceFem::from_mesh(&mesh);
        let rho = initial_density(scene, &mesh, &fem);
        Simulation::new(
            mesh,
            rho,
            scene.epsilon,
            scene.tau,
            scene.scheme,
            scene.stabilization,
        )
    }

    /// ν = Δρ (lumped).
    pub fn laplace_rho(&self) -> Vec<f64> {
        self.fem.laplacian(&self.rho)
    }

    /// Discrete energy F_h(ρ).
    pub fn energy(&self) -> f64 {
        energy(&self.fem, &self.rho, self.epsilon)
    }

    /// ∫ρ.
    pub fn mass(&self) -> f64 {
        self.fem.integral(&self.rho)
    }

    /// One time step.
    pub fn step(&mut self) -> Result<(), PfcError> {
        let n = self.rho.len();
        let m = &self.fem.mass_lumped;
        let k = &self.fem.stiffness;
        let tau = self.tau;
        match &mut self.stepper {
            Stepper::Stabilized { chol, s } => {
                // rhs = M ρ_m − τ K (ρ_m³ − S ρ_m)
                let g: Vec<f64> = self.rho.iter().map(|r| r * r * r - *s * r).collect();
                let kg = k.apply(&g);
                let mut rhs: Vec<f64> = (0..n).map(|i| m[i] * self.rho[i] - tau * kg[i]).collect();
                chol.solve_in_place(&mut rhs)?;
                // μ of the new level, then ρ = ρ_m − τ M⁻¹Kμ: the update is a discrete divergence,
                // so Σ m_i ρ_i is conserved to round-off whatever the solver's residual.
                let nu = self.fem.laplacian(&rhs);
                let lap_nu = self.fem.laplacian(&nu);
                let mu: Vec<f64> = (0..n)
                    .map(|i| {
                        (1.0 - self.epsilon) * rhs[i]
                            + *s * (rhs[i] - self.rho[i])
                            + self.rho[i].powi(3)
                            + 2.0 * nu[i]
                            + lap_nu[i]
                    })
                    .collect();
                self.rho = conservative_update(&self.fem, &self.rho, &mu, tau);
            }
            Stepper::Linearized {
                lu,
                values,
                diag_positions,
            } => {
                for i in 0..n {
                    let a = 1.0 - self.epsilon + 3.0 * self.rho[i] * self.rho[i];
                    values[diag_positions[i]] = -m[i] * a;
                }
                lu.factor(values)?;
                let mut rhs = vec![0.0; 3 * n];
                for i in 0..n {
                    rhs[i] = m[i] * self.rho[i];
                    rhs[n + i] = -m[i] * 2.0 * self.rho[i].powi(3);
                }
                lu.solve_in_place(&mut rhs)?;
                self.rho = conservative_update(&self.fem, &self.rho, &rhs[n..2 * n], tau);
            }
        }
        self.time += tau;
        self.steps += 1;
        if self.rho.iter().any(|v| !v.is_finite()) {
            return Err(PfcError::BlowUp {
                step: self.steps,
                time: self.time,
                what: "non-finite density".into(),
            });
        }
        Ok(())
    }

    /// Vertex indices of the maxima of ρ above `threshold`.
    pub fn maxima(&self, threshold: f64) -> Vec<usize> {
        vertex_maxima(&self.mesh.neighbours, &self.rho, threshold)
    }
}

/// ρ_m − τ M⁻¹ K μ.
fn conservative_update(fem: &SurfaceFem, rho: &[f64], mu: &[f64], tau: f64) -> Vec<f64> {
    let kmu = fem.stiffness.apply(mu);
    rho.iter()
        .zip(kmu.iter().zip(&fem.mass_lumped))
        .map(|(r, (k, m))| r - tau * k / m)
        .collect()
}

/// F_h(ρ) = Σ m_i f(ρ_i) − ρᵀKρ + ½ Σ m_i ν_i², ν = −M⁻¹Kρ.
pub fn energy(fem: &SurfaceFem, rho: &[f64], eps: f64) -> f64 {
    let kr = fem.stiffness.apply(rho);
    let mut e = 0.0;
    for i in 0..rho.len() {
        let m = fem.mass_lumped[i];
        let nu = -kr[i] / m;
        e += m * f_pot(rho[i], eps) - rho[i] * kr[i] + 0.5 * m * nu * nu;
    }
    e
}
