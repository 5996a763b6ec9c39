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
//!
//! The stabilised matrix is a cubic in L: A = M p(L), p(λ) = τλ³ − 2τλ² + sτλ + 1. For s ≥ 1 (the
//! scene requires S ≥ ε) p > 0 on λ ≥ 0 and its local minimum lies at λ > 0, so p has one negative
//! real root r₁ and a complex pair r₂, r̄₂. By partial fractions
//!     A⁻¹ = p(L)⁻¹ M⁻¹ = Σ_i w_i (K − r_i M)⁻¹,   w_i = 1/p'(r_i),
//! so the step solves with K − r₁M (SPD) and K − r₂M (complex symmetric) instead of A: both have
//! K's 1-ring pattern, whose factors are several times smaller than A's 3-ring one
//! ([`ShiftedPairLdl`], both in one pass). Where the sum would amplify round-off (roots close
//! together, see [`PARTIAL_FRACTION_MAX_GAIN`]) the step factorises A itself, as before.

use crate::assembly::SurfaceFem;
use crate::mesh::{
    add, icosahedron, norm, normalize, relaxed_geodesic_points, scale, sub, SphereMesh,
};
use crate::particles::vertex_maxima;
use crate::rng::SplitMix64;
use crate::scene::{Init, PfcScene, Scheme};
use crate::solvers::direct::{Cholesky, DirectError, PatternLu, ShiftedPairLdl};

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
        solve: StabilizedSolve,
        s: f64,
        work: StepWork,
    },
}

/// How the stabilised step applies A⁻¹.
enum StabilizedSolve {
    /// Σ w_i (K − r_i M)⁻¹: the real root's weight and the complex root's.
    PartialFractions {
        ldl: Box<ShiftedPairLdl>,
        w1: f64,
        w2: [f64; 2],
    },
    /// A factorised itself (roots too close for the partial fractions, or p not of that shape).
    Cholesky(Cholesky),
}

/// Largest gain max_λ |p(λ)| Σ_i |w_i / (λ − r_i)| over the spectrum's bound [0, λ_max] that the
/// partial-fraction solve may have: the factor by which it can amplify the round-off of its terms
/// relative to the solution of A. Above it the step factorises A.
pub const PARTIAL_FRACTION_MAX_GAIN: f64 = 1e3;

/// Buffers of the stabilised step, allocated once.
struct StepWork {
    g: Vec<f64>,
    rhs: Vec<f64>,
    x: Vec<f64>,
    nu: Vec<f64>,
    lap_nu: Vec<f64>,
    mu: Vec<f64>,
}

/// Roots and partial-fraction weights of p(λ) = τλ³ − 2τλ² + sτλ + 1, when it has one negative
/// real root r₁ and a complex pair r₂ = a + ib, b > 0: (r₁, w₁, [a, b], w₂) with w_i = 1/p'(r_i).
fn cubic_partial_fractions(tau: f64, s: f64) -> Option<(f64, f64, [f64; 2], [f64; 2])> {
    // Monic: λ³ + c2 λ² + c1 λ + c0.
    let (c2, c1, c0) = (-2.0, s, 1.0 / tau);
    let q = |x: f64| ((x + c2) * x + c1) * x + c0;
    if !(c0.is_finite() && c0 > 0.0 && c1.is_finite()) {
        return None;
    }
    // q(0) > 0 and q → −∞ as λ → −∞: bracket a negative root, bisect to the last bit.
    let mut lo = -1.0;
    while q(lo) > 0.0 {
        lo *= 2.0;
        if !lo.is_finite() {
            return None;
        }
    }
    let mut hi = 0.0;
    loop {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if q(mid) > 0.0 {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    let r1 = if q(lo).abs() < q(hi).abs() { lo } else { hi };
    // q = (λ − r₁)(λ² + βλ + γ).
    let beta = c2 + r1;
    let gamma = c1 + r1 * beta;
    let a = -0.5 * beta;
    let b2 = gamma - a * a;
    if b2.is_nan() || b2 <= 0.0 {
        return None;
    }
    let b = b2.sqrt();
    // p'(z) = τ(3z² − 4z + s).
    let dp = |x: f64, y: f64| {
        (
            tau * (3.0 * (x * x - y * y) - 4.0 * x + s),
            tau * (6.0 * x * y - 4.0 * y),
        )
    };
    let w1 = 1.0 / dp(r1, 0.0).0;
    let (pr, pi) = dp(a, b);
    let den = pr * pr + pi * pi;
    Some((r1, w1, [a, b], [pr / den, -pi / den]))
}

/// max over λ in [0, λ_max] (sampled) of |p(λ)| (|w₁|/|λ − r₁| + 2|w₂|/|λ − r₂|).
fn partial_fraction_gain(
    tau: f64,
    s: f64,
    lambda_max: f64,
    (r1, w1, r2, w2): (f64, f64, [f64; 2], [f64; 2]),
) -> f64 {
    let w2abs = w2[0].hypot(w2[1]);
    let samples = 4096;
    (0..=samples)
        .map(|k| {
            let x = lambda_max * k as f64 / samples as f64;
            let p = ((tau * x - 2.0 * tau) * x + s * tau) * x + 1.0;
            p.abs() * (w1.abs() / (x - r1).abs() + 2.0 * w2abs / (x - r2[0]).hypot(r2[1]))
        })
        .fold(0.0, f64::max)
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
                // Gershgorin bound of the spectrum of M⁻¹K.
                let lambda_max = (0..n)
                    .map(|i| {
                        (k.row_ptr[i]..k.row_ptr[i + 1])
                            .map(|q| k.val[q].abs())
                            .sum::<f64>()
                            / m[i]
                    })
                    .fold(0.0, f64::max);
                let pf = cubic_partial_fractions(tau, s).filter(|&roots| {
                    partial_fraction_gain(tau, s, lambda_max, roots) <= PARTIAL_FRACTION_MAX_GAIN
                });
                // A shifted factorisation that fails (a zero pivot) also falls back to A itself.
                let ldl = pf.and_then(|(r1, w1, r2, w2)| {
                    ShiftedPairLdl::new(k, m, r1, r2)
                        .ok()
                        .map(|ldl| (ldl, w1, w2))
                });
                let solve = match ldl {
                    Some((ldl, w1, w2)) => StabilizedSolve::PartialFractions {
                        ldl: Box::new(ldl),
                        w1,
                        w2,
                    },
                    None => {
                        StabilizedSolve::Cholesky(Cholesky::new(&stabilized_matrix(&fem, tau, s))?)
                    }
                };
                let z = vec![0.0; n];
                Stepper::Stabilized {
                    solve,
                    s: stabilization,
                    work: StepWork {
                        g: z.clone(),
                        rhs: z.clone(),
                        x: z.clone(),
                        nu: z.clone(),
                        lap_nu: z.clone(),
                        mu: z,
                    },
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
            Stepper::Stabilized { solve, s, work } => {
                let s = *s;
                let StepWork {
                    g,
                    rhs,
                    x,
                    nu,
                    lap_nu,
                    mu,
                } = work;
                let rho = &mut self.rho;
                // rhs = M ρ_m − τ K (ρ_m³ − S ρ_m)
                for (gi, r) in g.iter_mut().zip(rho.iter()) {
                    *gi = r * r * r - s * r;
                }
                k.mul_vec(g, rhs);
                for i in 0..n {
                    rhs[i] = m[i] * rho[i] - tau * rhs[i];
                }
                match solve {
                    StabilizedSolve::PartialFractions { ldl, w1, w2 } => {
                        ldl.solve_combination(rhs, *w1, *w2, x)?
                    }
                    StabilizedSolve::Cholesky(chol) => {
                        x.copy_from_slice(rhs);
                        chol.solve_in_place(x)?
                    }
                }
                // μ of the new level, then ρ = ρ_m − τ M⁻¹Kμ: the update is a discrete divergence,
                // so Σ m_i ρ_i is conserved to round-off whatever the solver's residual.
                laplacian_into(k, m, x, nu);
                laplacian_into(k, m, nu, lap_nu);
                for i in 0..n {
                    mu[i] = (1.0 - self.epsilon) * x[i]
                        + s * (x[i] - rho[i])
                        + rho[i].powi(3)
                        + 2.0 * nu[i]
                        + lap_nu[i];
                }
                k.mul_vec(mu, g);
                for i in 0..n {
                    rho[i] -= tau * g[i] / m[i];
                }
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

/// The stabilised scheme's matrix M + τ(K M⁻¹K M⁻¹K − 2 K M⁻¹K + sK), on the pattern of the
/// first term (which contains the others).
pub fn stabilized_matrix(fem: &SurfaceFem, tau: f64, s: f64) -> crate::assembly::Csr {
    let (k, m) = (&fem.stiffness, &fem.mass_lumped);
    let minv: Vec<f64> = m.iter().map(|x| 1.0 / x).collect();
    let kmk = k.mul_diag_mul(&minv, k);
    let k3 = kmk.mul_diag_mul(&minv, k);
    let mut a = k3.axpby_into_pattern(tau, &kmk, -2.0 * tau);
    a = a.axpby_into_pattern(1.0, k, s * tau);
    a.add_diagonal(m);
    a
}

/// y = −M⁻¹K u (the lumped Laplacian, as [`SurfaceFem::laplacian`]) into a buffer.
fn laplacian_into(k: &crate::assembly::Csr, m: &[f64], u: &[f64], y: &mut [f64]) {
    k.mul_vec(u, y);
    for (yi, mi) in y.iter_mut().zip(m) {
        *yi = -*yi / mi;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The stabilised step as it was written before the partial fractions: A factorised itself,
    /// every term a fresh vector.
    fn reference_step(
        fem: &SurfaceFem,
        chol: &Cholesky,
        rho: &[f64],
        eps: f64,
        st: f64,
        tau: f64,
    ) -> Vec<f64> {
        let (k, m) = (&fem.stiffness, &fem.mass_lumped);
        let g: Vec<f64> = rho.iter().map(|r| r * r * r - st * r).collect();
        let kg = k.apply(&g);
        let mut x: Vec<f64> = (0..rho.len())
            .map(|i| m[i] * rho[i] - tau * kg[i])
            .collect();
        chol.solve_in_place(&mut x).unwrap();
        let nu = fem.laplacian(&x);
        let lap_nu = fem.laplacian(&nu);
        let mu: Vec<f64> = (0..rho.len())
            .map(|i| {
                (1.0 - eps) * x[i] + st * (x[i] - rho[i]) + rho[i].powi(3) + 2.0 * nu[i] + lap_nu[i]
            })
            .collect();
        conservative_update(fem, rho, &mu, tau)
    }

    fn max_rel(a: &[f64], b: &[f64]) -> f64 {
        let scale = b.iter().fold(0.0f64, |s, v| s.max(v.abs()));
        a.iter()
            .zip(b)
            .fold(0.0f64, |s, (x, y)| s.max((x - y).abs()))
            / scale
    }

    /// Steps of the simulation against the reference, each from the same state. Returns the
    /// largest relative difference of the solve (A⁻¹ applied to the step's right-hand side) and
    /// of the step, and whether the partial fractions were used.
    fn compare(eps: f64, st: f64, tau: f64, steps: usize) -> (f64, f64, bool) {
        let mesh = SphereMesh::with_edge_length(11.5, 0.9);
        let fem = SurfaceFem::from_mesh(&mesh);
        let n = mesh.n_vertices();
        let mut rng = SplitMix64::new(3);
        let mut rho: Vec<f64> = (0..n).map(|_| -0.3 + rng.range(-0.5, 0.5)).collect();
        let mut sim = Simulation::new(mesh, rho.clone(), eps, tau, Scheme::Stabilized, st).unwrap();
        let chol = Cholesky::new(&stabilized_matrix(&fem, tau, 1.0 - eps + st)).unwrap();
        let (mut worst_solve, mut worst_step, mut pf) = (0.0f64, 0.0f64, false);
        for _ in 0..steps {
            let b: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
            let mut want = b.clone();
            chol.solve_in_place(&mut want).unwrap();
            let mut got = vec![0.0; n];
            match &mut sim.stepper {
                Stepper::Stabilized {
                    solve: StabilizedSolve::PartialFractions { ldl, w1, w2 },
                    ..
                } => {
                    pf = true;
                    ldl.solve_combination(&b, *w1, *w2, &mut got).unwrap();
                }
                Stepper::Stabilized {
                    solve: StabilizedSolve::Cholesky(c),
                    ..
                } => {
                    got.copy_from_slice(&b);
                    c.solve_in_place(&mut got).unwrap();
                }
                Stepper::Linearized { .. } => unreachable!(),
            }
            worst_solve = worst_solve.max(max_rel(&got, &want));
            let want = reference_step(&fem, &chol, &rho, eps, st, tau);
            sim.step().unwrap();
            worst_step = worst_step.max(max_rel(&sim.rho, &want));
            rho = want;
            sim.rho.copy_from_slice(&rho);
        }
        (worst_solve, worst_step, pf)
    }

    #[test]
    fn stabilized_solve_and_step_equal_the_factorised_matrix() {
        // The scene defaults (ε = 0.4, S = 1, τ = 2; every scene in stages/ has τ = 2), a small
        // step, the smallest S the scene allows, and larger steps. The step itself is compared
        // only up to τ = 2: beyond, its explicit update (τ M⁻¹K applied to terms up to M⁻¹K M⁻¹K x)
        // amplifies the solve's round-off, the reference's as much as this one's.
        for (eps, st, tau) in [
            (0.4, 1.0, 2.0),
            (0.4, 1.0, 0.05),
            (0.4, 0.4, 2.0),
            (0.4, 1.0, 20.0),
            (0.1, 2.0, 100.0),
        ] {
            let (solve, step, pf) = compare(eps, st, tau, 5);
            assert!(pf, "partial fractions not used at ε {eps} S {st} τ {tau}");
            assert!(
                solve < 1e-12,
                "ε {eps} S {st} τ {tau}: solve differs by {solve:e}"
            );
            if tau <= 2.0 {
                assert!(
                    step < 1e-12,
                    "ε {eps} S {st} τ {tau}: step differs by {step:e}"
                );
            }
        }
    }

    #[test]
    fn close_roots_fall_back_to_the_factorised_matrix() {
        // s = 1 and a huge τ: the complex pair nearly meets on the real axis near λ = 1.
        let (solve, step, pf) = compare(0.4, 0.4, 1e7, 2);
        assert!(!pf, "the partial fractions should have been refused");
        assert!(
            solve < 1e-12 && step < 1e-12,
            "solve {solve:e}, step {step:e}"
        );
    }

    #[test]
    fn cubic_roots_and_weights_reproduce_one_over_p() {
        for (tau, s) in [(2.0, 1.6), (0.01, 1.0), (1e4, 3.0)] {
            let (r1, w1, r2, w2) = cubic_partial_fractions(tau, s).unwrap();
            assert!(r1 < 0.0 && r2[1] > 0.0);
            for x in [0.0, 0.3, 1.0, 2.5, 17.0] {
                let p = ((tau * x - 2.0 * tau) * x + s * tau) * x + 1.0;
                // w₂/(x − r₂) + conj = 2 Re[w₂ (x − a + ib)] / |x − r₂|²
                let (dx, b) = (x - r2[0], r2[1]);
                let sum = w1 / (x - r1) + 2.0 * (w2[0] * dx - w2[1] * b) / (dx * dx + b * b);
                assert!(
                    (sum * p - 1.0).abs() < 1e-12,
                    "τ {tau} s {s} λ {x}: {}",
                    sum * p
                );
            }
        }
    }
}
