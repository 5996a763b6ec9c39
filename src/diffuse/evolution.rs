//! The coupled semi-implicit evolution of stage two, eqs. (6.1)–(6.5) with the signs derived in
//! the module doc of [`crate::diffuse`], on the cell-centred grid of [`super::grid`].
//!
//! Double well: G(r) = r²(1 − r)² (**deviation**, see below), e_κ = κ/2|∇φ|² + κ⁻¹G(φ).
//!
//! One time step from (φ_m, ρ_m, μ_m):
//! 1. φ–ω: with w = ω/κ_N = κΔφ − κ⁻¹G'(φ), G' linearised at φ_m, eliminate w and solve
//!    γκ/τ φ + Δ(κ_N w(φ)) − b w(φ) + M_V h³Σφ = γκ/τ φ_m + M_V V₀   (+ affine parts of w),
//!    b = κ⁻²G''(φ_m) κ_N + σ, σ = M_A (A_m − A₀) − ρ_m μ_m, by right-preconditioned GMRES
//!    (DCT preconditioner); the negative part of σ is explicit by default ([`TensionScheme`]).
//!    Writing the coupling terms with w instead of ω/κ_N avoids dividing by κ_N ≈ δκ_N.
//! 2. ρ–μ–ν on the band B = {e_κ(φ_m) > band_cut · max e_κ}: cells outside carry no unknowns, and
//!    faces to them carry no flux (zero-flux boundary of the band), E = e_κ(φ_m) + ξ on B.
//!    Linear stabilisation as in stage one (ρ³ explicit, S(ρ − ρ_m) implicit) gives the SPD system
//!    E ρ + τK(sρ − 2Λρ + Λ²ρ) = E ρ_m + τ src − τK(ρ_m³ − Sρ_m), K = −∇·(E∇), Λ = E⁻¹K,
//!    src = (κ∇·(ρ_m∇φ_m) − κ⁻¹G'(φ_m)ρ_m) D_tφ, solved by preconditioned CG; then ρ is updated
//!    in flux form ρ = ρ_m + τE⁻¹(src − Kμ), so Σ E ρ changes only by the source term.
//!
//! **Double well and profile.** The paper prints G = 36r²(1 − r)² but starts from
//! φ = ½(1 + tanh(d/(√2κ))), the stationary profile of G = r²(1 − r)²; with the printed G the layer
//! is six times thinner and needs 216× more cells on a uniform grid. We take the pair
//! G = r²(1 − r)², φ = ½(1 + tanh(d/(√2κ))): the profile is stationary (test
//! `tanh_profile_is_stationary`), and with κ = 0.6 the layer 0.05 < φ < 0.95 is 4.16κ = 2.5 wide.
//! Then A_κ = (√2/6)·area for a sharp layer; A₀ = A_κ(φ(0)) absorbs the factor in P_A.

use super::band::Band;
use super::density_mg::{Design, Factored};
use super::grid::{Grid, GridError};
use super::phi_band::{CoarseSpace as PhiCoarse, FourthOrder, LowerCycle, PhiBand, PhiBandMaps};
use super::spectral::NeumannSpectral;
use crate::solvers::krylov::{
    fgmres, gmres, FnOperator, FnPrecond, KrylovError, KrylovParams, LinearOperator, Preconditioner,
};
use rayon::prelude::*;
use std::cell::{Cell, OnceCell};
use std::sync::Mutex;

/// G(r) = r²(1 − r)².
pub fn g_dw(r: f64) -> f64 {
    r * r * (1.0 - r) * (1.0 - r)
}
/// G'(r) = 2r(1 − r)(1 − 2r).
pub fn dg_dw(r: f64) -> f64 {
    2.0 * r * (1.0 - r) * (1.0 - 2.0 * r)
}
/// G''(r) = 2 − 12r + 12r².
pub fn ddg_dw(r: f64) -> f64 {
    2.0 - 12.0 * r + 12.0 * r * r
}

/// Width of the layer 0.05 < φ < 0.95 of the stationary profile: 2√2 κ atanh(0.9).
pub fn layer_width(kappa: f64) -> f64 {
    2.0 * 2f64.sqrt() * kappa * 0.9f64.atanh()
}

/// The stationary profile φ(d) = ½(1 + tanh(d/(√2κ))), d the signed distance (> 0 inside).
pub fn profile(d: f64, kappa: f64) -> f64 {
    0.5 * (1.0 + (d / (2f64.sqrt() * kappa)).tanh())
}

/// A step that leaves these bounds is a blow-up (φ ∈ [0, 1] and |ρ| ≲ 1 in a sound run).
pub const PHI_BOUNDS: (f64, f64) = (-1.0, 2.0);
pub const RHO_BOUND: f64 = 10.0;

#[derive(Clone, Debug)]
pub struct MorphParams {
    pub kappa: f64,
    pub gamma: f64,
    pub m_a: f64,
    pub m_v: f64,
    pub tau: f64,
    pub epsilon: f64,
    /// ξ added to e_κ in (6.3)–(6.5).
    pub xi: f64,
    /// Band B = {e_κ > band_cut · max e_κ} for the density unknowns.
    pub band_cut: f64,
    /// Stabilisation S of the density step (S ≥ ε).
    pub stabilization: f64,
    /// Evolve ρ and couple it into the φ equation (false: pure Helfrich flow, ρ frozen).
    pub couple_density: bool,
    /// Relative residual of the linear solves.
    pub solver_tol: f64,
    pub max_iters: usize,
    /// GMRES restart length of the φ solve.
    pub restart: usize,
    /// How the tension σ = M_A(A − A₀) − ρμ (the coefficient of −w) enters the φ step.
    pub tension: TensionScheme,
    /// Where the φ step solves: on the band of the interface (default) or on the whole grid.
    pub phi_solver: PhiSolver,
    /// The φ band's core is {min(|φ_m|, |1 − φ_m|) > tol} (dilated by [`PHI_BAND_PAD`] cells).
    pub phi_band_tol: f64,
    /// The cycle of the band solve's inner Q solves.
    pub phi_q_cycle: PhiQCycle,
    /// Where the band solve's FGMRES starts.
    pub phi_guess: PhiGuess,
    /// Preconditioner of the whole-grid φ solve (`phi_solver` = full).
    pub preconditioner: PhiPreconditioner,
    /// Preconditioner of the density CG.
    pub density_preconditioner: DensityPreconditioner,
    /// Use the signs as printed in (4.18)/(6.1): −κ⁻²G''ω and +M_V(V − V₀). Only for the test
    /// that shows they break energy decay; the derived signs are the default.
    pub printed_signs: bool,
}

/// Time discretisation of the tension term −σw, σ = M_A(A_m − A₀) − ρ_mμ_m.
///
/// σ acts as a local surface tension: where σ < 0 the term is backward diffusion of φ, held in
/// check only by the bending term Δ(κ_N w), which is weak where κ_N ≈ δκ_N. Implicit, the
/// frozen-coefficient symbol of the φ operator is γκ/τ − |σ|κλ + κ_Nκλ², negative for some λ
/// once τσ² > 4γκ_N (and |σ|/(2κ_N) ≤ λ_max = 12/h²): the operator is indefinite and GMRES
/// stalls. `Split` keeps σ⁺ = max(σ, 0) implicit and moves σ⁻ = min(σ, 0) to the right-hand side
/// at φ_m, so that term no longer enters the operator. This is a heuristic in the spirit of a
/// convex–concave split, not an energy guarantee (A is not convex in φ). Both schemes carry the
/// rank-one area term. Test: `split_tension_converges_where_implicit_stalls`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TensionScheme {
    /// σ implicit (linearised at φ_m), the paper's (6.1) treatment of σ.
    Implicit,
    /// σ⁺ implicit, σ⁻ explicit (default).
    #[default]
    Split,
}

/// The start of the band φ solve's FGMRES for the correction δ = φ − φ_m on the core.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhiGuess {
    /// The last band step's increment φ_m − φ_{m−1}, scaled by τ/τ_last (0 off its core): for a
    /// smoothly moving interface its residual is O(τ²) against O(τ) from 0. Used only if its
    /// residual norm is below that of 0 (default since numerics version 5).
    #[default]
    LastStep,
    /// δ = 0 (numerics version 4 and before).
    Zero,
}

/// The last band step's increment φ − φ_m on its core cells (sorted) and its τ: the start of the
/// next band solve ([`PhiGuess::LastStep`]).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct PhiIncrement {
    pub tau: f64,
    pub cells: Vec<usize>,
    pub values: Vec<f64>,
}

impl PhiIncrement {
    /// The increment scaled by τ/τ_last on the sorted cells `core` (0 where it has none).
    fn on(&self, core: &[usize], tau: f64) -> Vec<f64> {
        let scale = tau / self.tau;
        let mut out = vec![0.0; core.len()];
        let mut j = 0;
        for (o, &c) in out.iter_mut().zip(core) {
            while j < self.cells.len() && self.cells[j] < c {
                j += 1;
            }
            if j < self.cells.len() && self.cells[j] == c {
                *o = scale * self.values[j];
            }
        }
        out
    }
}

/// Face layers added around the φ band's core {min(|φ_m|, |1 − φ_m|) > tol}: the interface moves less
/// than a cell per step in every scene, and the pad keeps the cells it reaches inside the core.
pub const PHI_BAND_PAD: usize = 2;

/// Default band tolerance: the held cells are within 10⁻⁵ of bulk, the band's half-width at
/// κ = 0.6 is κ ln(10⁵)/√2 ≈ 4.9 plus the pad. The band's error falls like tol² (test
/// `band_phi_solver_matches_the_full_grid` asserts ≥ 30× per decade from 10⁻³ to 10⁻⁵); at 10⁻⁵
/// it is below the solver's at the default `solver_tol` (docs/performance.md, numerics version 5).
pub const DEFAULT_PHI_BAND_TOL: f64 = 1e-5;

/// Relative residual at which each inner CG solve with Q of the band preconditioner stops, and
/// its iteration limit: the outer FGMRES accepts an inexact, varying preconditioner, and two
/// CG iterations per solve gave the least work per step of the limits tried with the two-level
/// cycle for Q (docs/performance.md).
const PHI_INNER_TOL: f64 = 1e-2;
const PHI_INNER_MAX: usize = 2;
/// Floor of the mass term of Q (the band preconditioner's square root of A), as a shift θ/κ of
/// L = −κΔ + κ⁻¹G'': Q = κ^{-½}L + max(√c₀K^{-½}, θκ^{-3/2}). Without it Q is indefinite where κ_N
/// is large (Fig 7.3: κ_N up to 8.7·10³, √(c₀/κ_N) = 0.08), since the discrete L of the sampled
/// profile has eigenvalues below 0, and the inner CG breaks down. Chosen by measurement
/// (docs/performance.md); a step whose inner CG proves Q indefinite and whose FGMRES fails retries
/// with the floor doubled, up to [`PHI_Q_FLOOR_TRIES`] times.
const PHI_Q_FLOOR: f64 = 0.12;
const PHI_Q_FLOOR_TRIES: usize = 3;
/// FGMRES iterations after which the band solve gives way to the whole-grid solve of that step.
const PHI_BAND_MAX_ITERS: usize = 300;
/// Coarse blocks (grid cells per side) of the outer coarse correction PᵀAP and of the two-level
/// cycle for Q, and the Jacobi weight of the cycles for Q.
const PHI_COARSE_BLOCK: usize = 4;
const PHI_SMOOTHER_WEIGHT: f64 = 0.7;
/// Blocks of the three-level cycles for Q (grid cells per side) and the Jacobi sweeps on their
/// coarse level ([`PhiQCycle::RedBlack`], [`PhiQCycle::ThreeLevel`]).
const PHI_Q_BLOCK: usize = 2;
const PHI_Q_LOWER_SWEEPS: usize = 2;
/// Scale of the couplings between groups in the coarsest matrix of the red–black cycle for Q
/// ([`PhiQCycle::RedBlack`]): piecewise-constant groups (2³ blocks, about 2 × 2 along the
/// interface) overestimate the stiffness of smooth modes about twofold; 0.25–0.5 gave the same
/// FGMRES counts, fewer than 0.7 and 1, and 0.5 is the mildest of them (docs/performance.md).
const PHI_Q_LOWER_STIFFNESS: f64 = 0.5;

/// Where and how the φ–w system of a step is solved.
///
/// `Full` (the reference): the unknowns are all grid cells, GMRES preconditioned by the DCT
/// inverse of a constant-coefficient operator ([`PhiPreconditioner`]). `Band` (default): the
/// unknowns are the correction φ − φ_m on the band of the interface ([`PhiBand`]), every other
/// cell held at its value, solved by flexible GMRES with the factorised preconditioner
/// P = QKQ, Q = κ^{-½}L + √c₀ K^{-½}, L = −κΔ + κ⁻¹G''(φ_m), K = diag(κ_N): the operator is
/// A = c₀ + κ⁻¹LKL (+ σ⁺L and the rank-one penalties), and P − A = √(c₀/κ)(LK^½ + K^½L), so
/// for constant κ_N the eigenvalues of P⁻¹A lie in [½, 1] whatever τ, κ_N and h. Unlike the
/// DCT preconditioner, P sees the layer (G'' ≠ 2). The slow shape modes φ_m'·f are taken out
/// first by a coarse correction with the Galerkin matrix PᵀAP ([`PhiCoarse::fourth_order`]);
/// Q⁻¹ is applied by [`PHI_INNER_MAX`] CG iterations preconditioned by a cycle for Q
/// ([`PhiQCycle`]).
/// A step whose FGMRES fails is solved on the whole grid.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PhiSolver {
    Full,
    #[default]
    Band,
}

/// The cycle that preconditions the inner CG on Q of the band φ solve (`phi_solver` = band).
/// `RedBlack` (default): one red–black Gauss–Seidel sweep, a coarse correction on blocks of 2³
/// cells whose Galerkin matrix P₁ᵀQP₁ is solved by one two-level cycle of its own on 2³ groups
/// of blocks, the couplings between groups scaled by [`PHI_Q_LOWER_STIFFNESS`]
/// ([`PhiCoarse::three_level`]), one sweep back (black, red). `ThreeLevel` (the cycle of
/// numerics version 3; the density solve of version 4 makes a run differ from version 3 at the
/// solver tolerance): the same with damped Jacobi and the Galerkin coarsest matrix; both counts
/// grow by about 10 % when κ = h is halved, the red–black one's from fewer
/// (docs/performance.md). `TwoLevel` (the default up to numerics version 2): damped Jacobi and
/// PᵀQP on blocks of 4³ cells, factorised; its count grows as h falls.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PhiQCycle {
    TwoLevel,
    ThreeLevel,
    #[default]
    RedBlack,
}

/// Preconditioner of the φ–ω GMRES solve: the DCT inverse of the constant-coefficient operator
/// c₀ + κ̄κ(λ + 2/κ²)² (+ the volume term), κ̄ the mean of κ_N, used as it is (`Mean`) or
/// scaled by D^{-½} on both sides, D = κ_N/κ̄ (`Scaled`, default). Measured GMRES iterations per
/// step, mean → scaled: DDL 32 M_N = 120 46.6 → 34.3; VBS 9 M_N = 3 36.8 → 28.0; VBS 9 M_N = 300
/// 149 → 103; DDL 32 M_N = 1200 144 → 79 (README; test `scaled_preconditioner_needs_fewer_iterations`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PhiPreconditioner {
    Mean,
    #[default]
    Scaled,
}

/// Preconditioner of the density CG, B = E(I + τΛp(Λ)), p(λ) = s − 2λ + λ², Λ = E⁻¹K on the
/// band (the density step of [`Morph::step`]).
///
/// `Jacobi`: the diagonal estimate E(1 + τ(6s/h² + 216/h⁶)). Cheap (band cells only), but its
/// iteration count grows like (τλ_max³)^½, λ_max = 12/h²: at τ = 1 it does not reach 1e-8 in 1000
/// iterations. `Spectral`: B = E^½(I + τÂp(Â))E^½ with Â = E^{-½}KE^{-½} = −Δ + (Δ√E)/√E, a
/// Laplacian plus a bounded potential across the layer, so P = E^½ F(−Δ_h) E^½,
/// F(λ) = 1 + τλp(λ), inverted by DCT on the whole grid (the band vector zero-extended), matches B
/// at high wave numbers, where the τλ³ stiffness lives: 7× fewer iterations, but each costs a
/// whole-grid DCT. `Auto` (default): `Factored` where [`DensityPreconditioner::by_stiffness`]
/// says so (τ/h⁶ ≥ [`FACTORED_STIFFNESS`]); below, Jacobi, then the spectral CG from Jacobi's
/// last iterate when Jacobi does not converge, and the spectral CG alone for later steps at that
/// τ or above ([`MorphState::density_spectral_tau`]). Tests
/// `spectral_density_preconditioner_converges_where_jacobi_stalls`,
/// `auto_density_preconditioner_follows_the_stiffness_rule`.
///
/// `Factored` ([`super::density_mg`]): P⁻¹ = c₀C + c₁CEC + CECEC, C one V-cycle on the band
/// for E + aK (aggregation multigrid with red–black Gauss–Seidel), a, c₀, c₁ designed for the
/// spectrum of the grid (numerics version 6): its cost follows the band and its count grows far
/// slower than Jacobi's (one density step on a sphere, tests/density.rs: 9 → 15 → 22 iterations
/// when κ = h is halved twice, Jacobi 35 → 323 at the first halving). `FactoredCubic`: the same
/// cycles as P⁻¹ = C E C E C with a ≈ τ^⅓, P⁻¹B = q(Λ)/(1 + aΛ)³ for exact C (the default up
/// to numerics version 5, kept as the reference: 12 → 18 → 23). `Auto` runs `Factored` where
/// [`DensityPreconditioner::by_stiffness`] says it wins (not on Fig 7.1 at κ = h = 0.6, where
/// Jacobi is cheaper).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DensityPreconditioner {
    Jacobi,
    Spectral,
    Factored,
    #[serde(rename = "factored_cubic")]
    FactoredCubic,
    #[default]
    Auto,
}

/// The factored density CG is the cheaper one where the stiffness τ/h⁶ of the density matrix
/// (Jacobi's count grows like (τλ_max³)^½, λ_max = 12/h²) reaches this, Jacobi below: chosen
/// from the measurements in docs/performance.md.
pub const FACTORED_STIFFNESS: f64 = 0.1;

impl DensityPreconditioner {
    /// The rule of [`FACTORED_STIFFNESS`]: `Factored` where τ/h⁶ reaches it, else `Jacobi`
    /// (what `Auto` starts with).
    pub fn by_stiffness(tau: f64, h: f64) -> DensityPreconditioner {
        if tau / h.powi(6) >= FACTORED_STIFFNESS {
            DensityPreconditioner::Factored
        } else {
            DensityPreconditioner::Jacobi
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum MorphError {
    #[error(transparent)]
    Grid(#[from] GridError),
    #[error("{system} solve at step {step}: {err:?}")]
    Solver {
        system: &'static str,
        step: usize,
        err: KrylovError,
    },
    #[error("blow-up at step {step} (t = {time}): {what}")]
    BlowUp {
        step: usize,
        time: f64,
        what: String,
    },
    /// φ left [`PHI_BOUNDS`]: the interface profile was lost; `margin` is the step's
    /// [`profile_margin`], the usual culprit when it is below 1.
    #[error("blow-up at step {step} (t = {time}): {}", phi_bounds_message(*lo, *hi, *margin))]
    PhiBounds {
        step: usize,
        time: f64,
        lo: f64,
        hi: f64,
        margin: f64,
    },
    #[error("parameter `{field}`: {why}")]
    Parameter { field: &'static str, why: String },
}

/// Wall seconds in the two halves of the steps (see [`Morph::phase_seconds`]).
#[derive(Clone, Copy, Debug, Default, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct PhaseSeconds {
    /// The φ step: coefficients, band build, solve, fallback.
    pub phi: f64,
    /// The density step: band, source, preconditioner set-up, solve, ρ and μ.
    pub density: f64,
}

/// Per-step solver statistics.
#[derive(Clone, Copy, Debug, Default, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct StepStats {
    pub phi_iterations: usize,
    /// CG iterations of the band preconditioner's inner solves (0 for the full solver).
    #[serde(default)]
    pub phi_inner_iterations: usize,
    /// Unknowns of the φ solve (band core cells, or all cells).
    #[serde(default)]
    pub phi_cells: usize,
    pub rho_iterations: usize,
    pub band_cells: usize,
    /// min over the layer of κ_N / ((2/3)κ²|σ⁻|) at φ_m (∞ without negative tension). Below 1
    /// the interface profile itself is unstable there, see [`profile_margin`].
    pub profile_margin: f64,
}

/// The blow-up message when φ leaves [`PHI_BOUNDS`]; quotes the step's profile margin.
pub fn phi_bounds_message(lo: f64, hi: f64, margin: f64) -> String {
    format!(
        "phase field left [{}, {}] (min {lo:.3e}, max {hi:.3e}); profile margin \
         min κ_N/((2/3)κ²|σ⁻|) = {margin:.3e} (below 1 the interface profile is unstable: raise \
         stiffness.delta)",
        PHI_BOUNDS.0, PHI_BOUNDS.1
    )
}

/// Stability margin of the interface profile under negative tension.
///
/// For the planar profile the second variation of F_H + σA along a normal mode u with
/// Hu = ηu, H = −κ∂² + κ⁻¹G''(φ), is κ_N η²/κ + ση. H has the eigenvalues 0 (translation: the
/// shape moves), 3/(2κ) (the profile's own bound state; Pöschl–Teller with ℓ = 2) and the
/// continuum from 2/κ. So for a flat profile with constant σ < 0 and κ_N the profile mode is
/// unstable iff κ_N < (2/3)κ²|σ|; there φ runs out of [0, 1] (measured: VBS M_N = 300,
/// δκ_N = 10⁻⁴, σ ≈ −2). With varying σ and κ_N the margin min κ_N / ((2/3)κ²|σ|) over the cells
/// with e > cut is a frozen-coefficient indicator, not a sharp threshold (margins 0.1–0.3
/// survived T = 1 in the chart's δκ_N sweep), and margin > 1 does not exclude buckling: the
/// translation branch is unstable for every σ < 0 at wavenumbers k² < |σ|/κ_N.
pub fn profile_margin(kappa: f64, kappa_n: &[f64], sigma: &[f64], e: &[f64], cut: f64) -> f64 {
    (0..kappa_n.len())
        .filter(|&i| e[i] > cut && sigma[i] < 0.0)
        .map(|i| kappa_n[i] / (2.0 / 3.0 * kappa * kappa * -sigma[i]))
        .fold(f64::INFINITY, f64::min)
}

/// Fields of the diffuse evolution.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct MorphState {
    pub phi: Vec<f64>,
    pub rho: Vec<f64>,
    pub mu: Vec<f64>,
    pub time: f64,
    pub step: usize,
    /// The smallest τ at which the `auto` density CG had to fall back to the spectral
    /// preconditioner: later steps at that τ or above (and below the factored rule's τ, where
    /// `auto` runs the factored CG) start with it instead of first spending `max_iters` Jacobi
    /// iterations (Jacobi's condition number grows with τ, so it stalls again). Part of the state
    /// so that a resumed run repeats the straight one.
    #[serde(default)]
    pub density_spectral_tau: Option<f64>,
    /// The last band step's increment, the next band solve's start ([`PhiGuess::LastStep`]);
    /// `None` at the start, after a whole-grid step and with [`PhiGuess::Zero`]. Part of the
    /// state so that a resumed run repeats the straight one.
    #[serde(default)]
    pub phi_increment: Option<PhiIncrement>,
}

/// Per-cell coefficients of the linearised φ step ([`Morph::phi_coefs`]): G''(φ_m), the affine
/// part r2 of w, b = κ⁻²G''κ_N + σ_imp, the explicit tension σ_exp and the whole tension σ.
struct PhiCoefs {
    ddg: Vec<f64>,
    r2: Vec<f64>,
    b: Vec<f64>,
    sigma_exp: Vec<f64>,
    sigma_all: Vec<f64>,
}

/// The constants of the linearised φ step (both φ solvers) and its right-hand side per cell,
/// rhs = c₀φ_m + M_V V₀ − Δ(κ_N r2) + b r2 + σ_exp w_m + M_A h³⟨w_m, φ_m⟩ w_m.
struct PhiRhs {
    /// c₀ = γκ/τ.
    c0: f64,
    /// The sign of the volume terms (−1 with the paper's printed signs).
    vol_sign: f64,
    /// M_A h³, the weight of the implicit area penalty's rank-one term.
    area_rank_one: f64,
    vol: f64,
    area: f64,
}

impl PhiRhs {
    fn new(m: &Morph, wm_phim: f64) -> Self {
        let p = &m.p;
        let vol_sign = if p.printed_signs { -1.0 } else { 1.0 };
        let area_rank_one = p.m_a * m.grid.cell_volume();
        PhiRhs {
            c0: p.gamma * p.kappa / p.tau,
            vol_sign,
            area_rank_one,
            vol: vol_sign * p.m_v * m.v0,
            area: area_rank_one * wm_phim,
        }
    }

    /// At one cell: φ_m, Δ(κ_N r2), b, r2, σ_exp and w_m there.
    fn at(&self, f: f64, lap_knr2: f64, b: f64, r2: f64, sigma_exp: f64, w_m: f64) -> f64 {
        self.c0 * f + self.vol - lap_knr2 + b * r2 + sigma_exp * w_m + self.area * w_m
    }
}

/// e_κ(φ_m) as the density step needs it: where it builds its band from.
enum DensitySource {
    /// ρ is frozen: no density step.
    Frozen,
    /// On the whole grid.
    Grid(Vec<f64>),
    /// The band itself: its cells {e > band_cut · max e} (ascending) and e there, when the band
    /// lies inside the φ band's C ∪ G (where e_κ was computed).
    Cells { cells: Vec<usize>, e: Vec<f64> },
}

/// Result of the band φ step.
struct BandStep {
    stats: StepStats,
    e_m: DensitySource,
    update: PhiUpdate,
}

/// The new φ of a step.
enum PhiUpdate {
    /// φ = φ_m + δ on the core cells `cells` (ascending), φ_m elsewhere.
    Core { cells: Vec<usize>, delta: Vec<f64> },
    /// The whole grid (the whole-grid solve).
    Grid(Vec<f64>),
}

impl PhiUpdate {
    /// `f(φ)` for each cell the step changed (φ_m + δ on the core: the sum `add_core` forms).
    fn each_changed(&self, phi_m: &[f64], mut f: impl FnMut(f64)) {
        match self {
            PhiUpdate::Core { cells, delta } => {
                cells.iter().zip(delta).for_each(|(&c, &d)| f(phi_m[c] + d))
            }
            PhiUpdate::Grid(phi) => phi.iter().for_each(|&v| f(v)),
        }
    }

    /// φ − φ_m on the ascending cells `band`.
    fn difference_on(&self, phi_m: &[f64], band: &[usize]) -> Vec<f64> {
        match self {
            PhiUpdate::Grid(phi) => band.iter().map(|&c| phi[c] - phi_m[c]).collect(),
            PhiUpdate::Core { cells, delta } => {
                let mut j = 0;
                band.iter()
                    .map(|&c| {
                        while j < cells.len() && cells[j] < c {
                            j += 1;
                        }
                        let phi = if j < cells.len() && cells[j] == c {
                            phi_m[c] + delta[j]
                        } else {
                            phi_m[c]
                        };
                        phi - phi_m[c]
                    })
                    .collect()
            }
        }
    }
}

/// What one step changed, to take it back exactly ([`Morph::undo_step`]): the old values on the
/// cells the step wrote, so that a run need not keep a copy of the whole state.
struct StepUndo {
    time: f64,
    step: usize,
    density_spectral_tau: Option<f64>,
    phi_increment: Option<PhiIncrement>,
    /// φ_m on the core cells, or the whole old φ after a whole-grid step.
    phi: PhiUpdate,
    /// The density band of the step and ρ_m there.
    rho_cells: Vec<usize>,
    rho: Vec<f64>,
    /// μ_m where it was not +0 (every other cell held +0).
    mu_cells: Vec<usize>,
    mu: Vec<f64>,
}

/// Result of one density step: ρ and μ on the band (off it ρ keeps its value and μ = 0).
struct DensityUpdate {
    /// The band's cells (ascending), the unknowns.
    cells: Vec<usize>,
    rho: Vec<f64>,
    mu: Vec<f64>,
    iterations: usize,
    /// `auto` ran the spectral CG (a fallback, or sticky from an earlier one).
    used_spectral: bool,
}

/// Energies of a state.
#[derive(Clone, Copy, Debug, Default, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct Energies {
    pub a_kappa: f64,
    pub v_kappa: f64,
    pub helfrich: f64,
    pub penalty_area: f64,
    pub penalty_volume: f64,
    pub pfc: f64,
    /// Σ e_κ ρ h³ (conserved by the continuous model).
    pub rho_mass: f64,
}

struct SpectralPrecond<'a> {
    sp: &'a NeumannSpectral,
    symbol: &'a (dyn Fn(f64) -> f64 + Sync),
    /// Optional diagonal scaling s: z = s ⊙ p(−Δ)⁻¹(s ⊙ r).
    scale: Option<&'a [f64]>,
}

impl Preconditioner for SpectralPrecond<'_> {
    fn apply(&self, r: &[f64], z: &mut [f64]) {
        match self.scale {
            None => self.sp.solve(self.symbol, r, z),
            Some(sc) => {
                // In place: no grid-sized vector per application.
                z.iter_mut()
                    .zip(r.iter().zip(sc))
                    .for_each(|(z, (a, b))| *z = a * b);
                self.sp.solve_in_place(self.symbol, z);
                z.iter_mut().zip(sc).for_each(|(a, b)| *a *= b);
            }
        }
    }
}

pub struct Morph {
    pub grid: Grid,
    spectral: NeumannSpectral,
    pub p: MorphParams,
    pub kappa_n: Vec<f64>,
    pub a0: f64,
    pub v0: f64,
    pub state: MorphState,
    /// [`profile_margin`] of the last step attempted (also of one that failed).
    pub last_profile_margin: f64,
    /// Wall seconds spent in the φ and in the density half of the steps this value ran, failed
    /// ones (an adaptive step taken again) included: where a run's time goes. The density
    /// relaxation of a fresh start ([`Morph::relax_density`]) is not counted.
    pub phase_seconds: PhaseSeconds,
    /// Scratch vectors of the solves, kept across steps.
    pool: Pool,
    /// Grid maps of the φ band and the density band builds, kept across steps.
    phi_maps: Mutex<PhiBandMaps>,
    band_local: Mutex<Vec<u32>>,
    /// What the last step changed, while it can be taken back ([`Morph::undo_step`]).
    undo: Option<StepUndo>,
}

impl Morph {
    /// A₀ and V₀ are taken from the initial φ (paper §7).
    pub fn new(
        grid: Grid,
        p: MorphParams,
        kappa_n: Vec<f64>,
        phi: Vec<f64>,
        rho: Vec<f64>,
    ) -> Result<Self, MorphError> {
        grid.check("kappa_n", &kappa_n)?;
        grid.check("phi", &phi)?;
        grid.check("rho", &rho)?;
        // S ≥ ε keeps p(λ) = (λ − 1)² + S − ε ≥ 0: the density matrix SPD for CG and the spectral
        // symbol 1 + τλp(λ) ≥ 1 (stage2::run checks the scene field with its file name first).
        if p.couple_density && p.stabilization < p.epsilon {
            return Err(MorphError::Parameter {
                field: "stabilization",
                why: format!(
                    "must be ≥ epsilon = {} (got {})",
                    p.epsilon, p.stabilization
                ),
            });
        }
        // ξ ≥ 0 keeps E = e_κ + ξ > 0 on every cell e_κ > cut selects (the band's definition).
        if !(p.xi.is_finite() && p.xi >= 0.0) {
            return Err(MorphError::Parameter {
                field: "xi",
                why: format!("must be finite and ≥ 0 (got {})", p.xi),
            });
        }
        let n = grid.len();
        let mut m = Morph {
            spectral: NeumannSpectral::new(&grid),
            grid,
            p,
            kappa_n,
            a0: 0.0,
            v0: 0.0,
            state: MorphState {
                phi,
                rho,
                mu: vec![0.0; n],
                time: 0.0,
                step: 0,
                density_spectral_tau: None,
                phi_increment: None,
            },
            last_profile_margin: f64::INFINITY,
            phase_seconds: PhaseSeconds::default(),
            pool: Pool::default(),
            phi_maps: Mutex::default(),
            band_local: Mutex::default(),
            undo: None,
        };
        let phi = &m.state.phi;
        m.a0 = m.grid.integrate_with(|p| m.e_kappa_at(phi, p));
        m.v0 = m.grid.integrate(&m.state.phi)?;
        if m.p.couple_density {
            m.refresh_mu()?;
        }
        Ok(m)
    }

    /// e_κ(φ) = κ/2 |∇φ|² + κ⁻¹ G(φ).
    pub fn e_kappa(&self, phi: &[f64]) -> Result<Vec<f64>, MorphError> {
        let g2 = self.grid.grad_norm_sq(phi)?;
        let k = self.p.kappa;
        Ok(g2
            .par_iter()
            .zip(phi.par_iter())
            .map(|(g, f)| 0.5 * k * g + g_dw(*f) / k)
            .collect())
    }

    /// E = e_κ + ξ on the band, 0 outside.
    pub fn band(&self, e: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; e.len()];
        self.band_into(e, &mut out);
        out
    }

    fn band_into(&self, e: &[f64], out: &mut [f64]) {
        let cut = self.band_cut_of(e);
        for (o, &v) in out.iter_mut().zip(e) {
            *o = if v > cut { v + self.p.xi } else { 0.0 };
        }
    }

    /// The band's threshold `band_cut · max e` (max over `e` and 0).
    fn band_cut_of(&self, e: &[f64]) -> f64 {
        self.p.band_cut * e.iter().cloned().fold(0.0, f64::max)
    }

    /// The band of `e` as a compact cell set with its face coefficients.
    pub fn band_set(&self, e: &[f64]) -> Band {
        let cut = self.band_cut_of(e);
        let cells: Vec<usize> = (0..e.len()).filter(|&c| e[c] > cut).collect();
        let e_band = cells.iter().map(|&c| e[c]).collect();
        self.band_of_cells(cells, e_band)
    }

    /// The band on `cells` (ascending, each with e > cut) with e there, E = e + ξ.
    fn band_of_cells(&self, cells: Vec<usize>, e: Vec<f64>) -> Band {
        let e_band = e.into_iter().map(|v| v + self.p.xi).collect();
        Band::of_cells(
            &self.grid,
            cells,
            e_band,
            &mut self.band_local.lock().expect("lock"),
        )
    }

    /// μ = (1 − ε)ρ + S(ρ − ρ_prev) + ρ_prev³ + 2ν + Δ_κν, ν = Δ_κρ, on band vectors.
    fn chemical_potential(&self, rho: &[f64], rho_prev: &[f64], band: &Band) -> Vec<f64> {
        let nu = band.lap_e(rho);
        let lnu = band.lap_e(&nu);
        let (eps, s) = (self.p.epsilon, self.p.stabilization);
        (0..rho.len())
            .map(|i| {
                (1.0 - eps) * rho[i]
                    + s * (rho[i] - rho_prev[i])
                    + rho_prev[i].powi(3)
                    + 2.0 * nu[i]
                    + lnu[i]
            })
            .collect()
    }

    /// w = κΔφ − κ⁻¹G'(φ).
    fn w_of(&self, phi: &[f64]) -> Result<Vec<f64>, MorphError> {
        let mut lap = vec![0.0; phi.len()];
        self.grid.laplacian(phi, &mut lap)?;
        let k = self.p.kappa;
        Ok(lap
            .iter()
            .zip(phi)
            .map(|(l, f)| k * l - dg_dw(*f) / k)
            .collect())
    }

    /// The density band of the state's φ: bitwise `band_set(&e_kappa(φ))`, without the grid
    /// vector e_κ (e_κ is evaluated twice per cell instead).
    pub fn state_band(&self) -> Result<Band, MorphError> {
        let (grid, phi) = (&self.grid, &self.state.phi);
        grid.check("phi", phi)?;
        let e_at = |p: usize| self.e_kappa_at(phi, p);
        let emax = (0..grid.len())
            .into_par_iter()
            .map(e_at)
            .reduce(|| 0.0, f64::max);
        let cut = self.p.band_cut * emax;
        let (cells, e): (Vec<usize>, Vec<f64>) = (0..grid.len())
            .into_par_iter()
            .filter_map(|p| Some((p, e_at(p))).filter(|&(_, v)| v > cut))
            .unzip();
        Ok(self.band_of_cells(cells, e))
    }

    /// e_κ(φ) at cell `p`: bitwise [`Morph::e_kappa`] there.
    #[inline]
    pub fn e_kappa_at(&self, phi: &[f64], p: usize) -> f64 {
        let k = self.p.kappa;
        0.5 * k * self.grid.grad_norm_sq_at(phi, p) + g_dw(phi[p]) / k
    }

    /// The energies of the state, bitwise those of the whole-grid vectors e_κ, w, the Helfrich
    /// density and the band's PFC density, without forming any of them.
    pub fn energies(&self) -> Result<Energies, MorphError> {
        let s = &self.state;
        let grid = &self.grid;
        grid.check("phi", &s.phi)?;
        grid.check("rho", &s.rho)?;
        grid.check("kappa_n", &self.kappa_n)?;
        let (phi, k) = (&s.phi, self.p.kappa);
        let a = grid.integrate_with(|p| self.e_kappa_at(phi, p));
        let v = grid.integrate(phi)?;
        let helfrich = grid.integrate_with(|p| {
            let w = k * grid.laplacian_at(phi, p) - dg_dw(phi[p]) / k;
            0.5 * self.kappa_n[p] * w * w / k
        });
        let band = self.state_band()?;
        let rho_b = band.gather(&s.rho);
        let lk = band.lap_e(&rho_b);
        let pfc: Vec<f64> = (0..band.len())
            .map(|l| {
                let c = band.cells[l];
                (crate::potential::f_pot(rho_b[l], self.p.epsilon)
                    - grid.grad_norm_sq_at(&s.rho, c)
                    + 0.5 * lk[l] * lk[l])
                    * band.e[l]
            })
            .collect();
        let mass: Vec<f64> = rho_b.iter().zip(&band.e).map(|(r, e)| r * e).collect();
        Ok(Energies {
            a_kappa: a,
            v_kappa: v,
            helfrich,
            penalty_area: 0.5 * self.p.m_a * (a - self.a0).powi(2),
            penalty_volume: 0.5 * self.p.m_v * (v - self.v0).powi(2),
            pfc: if self.p.couple_density {
                grid.integrate_cells(&band.cells, &pfc)
            } else {
                0.0
            },
            rho_mass: grid.integrate_cells(&band.cells, &mass),
        })
    }

    /// μ of the current state (on the band of the current φ).
    pub fn refresh_mu(&mut self) -> Result<(), MorphError> {
        self.undo = None;
        let band = self.state_band()?;
        let rho = band.gather(&self.state.rho);
        self.state.mu = band.scatter_zero(&self.chemical_potential(&rho, &rho, &band));
        Ok(())
    }

    /// The paper's first step: the diffuse PFC alone (φ fixed, D_tφ = 0) for `steps` steps of
    /// `tau`; returns the CG iterations of each step.
    pub fn relax_density(&mut self, tau: f64, steps: usize) -> Result<Vec<usize>, MorphError> {
        self.undo = None;
        let saved = self.p.tau;
        self.p.tau = tau;
        let phi = self.state.phi.clone();
        let band = self.state_band()?;
        // φ − φ_m of a step that changes no cell (0, or NaN where φ is not finite).
        let unchanged = PhiUpdate::Core {
            cells: Vec::new(),
            delta: Vec::new(),
        };
        let dphi = unchanged.difference_on(&phi, &band.cells);
        let mut iterations = Vec::with_capacity(steps);
        for _ in 0..steps {
            let res = self.density_step(&phi, &dphi, band.clone());
            let d = match res {
                Ok(v) => v,
                Err(err) => {
                    self.p.tau = saved;
                    return Err(err);
                }
            };
            self.install_density(&d);
            if d.used_spectral {
                self.note_spectral_fallback();
            }
            iterations.push(d.iterations);
        }
        self.p.tau = saved;
        Ok(iterations)
    }

    /// How many scratch vectors the step keeps between steps (constant once the run is under
    /// way: a test checks that the pool does not grow).
    pub fn pooled_vectors(&self) -> usize {
        self.pool.len()
    }

    /// One time step; returns the solver statistics.
    pub fn step(&mut self) -> Result<StepStats, MorphError> {
        let mut margin = f64::INFINITY;
        let res = self.step_inner(&mut margin);
        self.last_profile_margin = margin;
        res
    }

    fn step_inner(&mut self, margin_out: &mut f64) -> Result<StepStats, MorphError> {
        if let Some(StepUndo {
            phi: PhiUpdate::Grid(old),
            ..
        }) = self.undo.take()
        {
            self.pool.put(old);
        }
        let tau = self.p.tau;
        let clock = std::time::Instant::now();
        let phi_m = &self.state.phi;
        let solved = match self.p.phi_solver {
            PhiSolver::Full => {
                let mut phi = self.pool.copy(phi_m);
                self.phi_step_full(phi_m, &mut phi, margin_out)
                    .map(|(stats, e_m)| (stats, DensitySource::Grid(e_m), PhiUpdate::Grid(phi)))
            }
            PhiSolver::Band => self
                .phi_step_band(phi_m, margin_out)
                .map(|b| (b.stats, b.e_m, b.update)),
        };
        self.phase_seconds.phi += clock.elapsed().as_secs_f64();
        let (stats, e_m, update) = solved?;
        let margin = *margin_out;
        let mut stats = stats;
        // Only the changed cells need checking: the others kept φ_m, checked at its own step.
        let mut finite = true;
        update.each_changed(phi_m, |v| finite &= v.is_finite());
        if !finite {
            return Err(MorphError::BlowUp {
                step: self.state.step + 1,
                time: self.state.time + tau,
                what: "non-finite phase field".into(),
            });
        }
        // The double well holds φ in [0, 1] up to small overshoots; far outside, the step has
        // lost the profile (seen at M_N = 300, τ = 0.1: the energy grew 10³⁰× before any NaN).
        let (mut lo, mut hi) = (f64::MAX, f64::MIN);
        update.each_changed(phi_m, |v| {
            lo = lo.min(v);
            hi = hi.max(v);
        });
        if lo < PHI_BOUNDS.0 || hi > PHI_BOUNDS.1 {
            return Err(MorphError::PhiBounds {
                step: self.state.step + 1,
                time: self.state.time + tau,
                lo,
                hi,
                margin,
            });
        }
        let density = if self.p.couple_density {
            let clock = std::time::Instant::now();
            let band = match e_m {
                DensitySource::Grid(e) => self.band_set(&e),
                DensitySource::Cells { cells, e } => self.band_of_cells(cells, e),
                DensitySource::Frozen => unreachable!("a density step with ρ coupled"),
            };
            let dphi = update.difference_on(phi_m, &band.cells);
            let d = self.density_step(phi_m, &dphi, band);
            self.phase_seconds.density += clock.elapsed().as_secs_f64();
            Some(d?)
        } else {
            None
        };
        // Nothing fails from here on: the state takes the step, and the undo its old values.
        let s = &mut self.state;
        let (mu_cells, mu): (Vec<usize>, Vec<f64>) = match &density {
            Some(_) => {
                s.mu.iter()
                    .enumerate()
                    .filter(|(_, v)| v.to_bits() != 0)
                    .map(|(c, &v)| (c, v))
                    .unzip()
            }
            None => (Vec::new(), Vec::new()),
        };
        let (rho_cells, rho) = match &density {
            Some(d) => (d.cells.clone(), d.cells.iter().map(|&c| s.rho[c]).collect()),
            None => (Vec::new(), Vec::new()),
        };
        let mut undo = StepUndo {
            time: s.time,
            step: s.step,
            density_spectral_tau: s.density_spectral_tau,
            phi_increment: None,
            phi: PhiUpdate::Grid(Vec::new()),
            rho_cells,
            rho,
            mu_cells,
            mu,
        };
        if let Some(d) = &density {
            self.install_density(d);
            if d.used_spectral {
                self.note_spectral_fallback();
            }
            stats.rho_iterations = d.iterations;
            stats.band_cells = d.cells.len();
        }
        let s = &mut self.state;
        let increment = match update {
            PhiUpdate::Core { cells, delta } => {
                let old: Vec<f64> = cells.iter().map(|&c| s.phi[c]).collect();
                for (&c, &d) in cells.iter().zip(&delta) {
                    s.phi[c] += d;
                }
                // Kept for the next step's start only (not with the zero start).
                let inc = (self.p.phi_guess == PhiGuess::LastStep).then(|| PhiIncrement {
                    tau,
                    cells: cells.clone(),
                    values: delta,
                });
                undo.phi = PhiUpdate::Core { cells, delta: old };
                inc
            }
            PhiUpdate::Grid(phi) => {
                undo.phi = PhiUpdate::Grid(std::mem::replace(&mut s.phi, phi));
                None
            }
        };
        undo.phi_increment = std::mem::replace(&mut s.phi_increment, increment);
        s.time += tau;
        s.step += 1;
        self.undo = Some(undo);
        Ok(stats)
    }

    /// Takes back the last step, exactly (the state is bitwise what it was before it); false if
    /// there is none to take back (no step yet, or the last one failed and changed nothing).
    /// It holds for the state the step left: a caller that replaces `state` after a step must
    /// not undo it (only the step number is checked).
    pub fn undo_step(&mut self) -> bool {
        // Only onto the state the step left (a state replaced since is not this step's).
        let Some(u) = self.undo.take().filter(|u| self.state.step == u.step + 1) else {
            return false;
        };
        let s = &mut self.state;
        match u.phi {
            PhiUpdate::Core { cells, delta } => {
                for (&c, &v) in cells.iter().zip(&delta) {
                    s.phi[c] = v;
                }
            }
            PhiUpdate::Grid(phi) => {
                let new = std::mem::replace(&mut s.phi, phi);
                self.pool.put(new);
            }
        }
        for (&c, &v) in u.rho_cells.iter().zip(&u.rho) {
            s.rho[c] = v;
            s.mu[c] = 0.0;
        }
        for (&c, &v) in u.mu_cells.iter().zip(&u.mu) {
            s.mu[c] = v;
        }
        s.time = u.time;
        s.step = u.step;
        s.density_spectral_tau = u.density_spectral_tau;
        s.phi_increment = u.phi_increment;
        true
    }

    /// The per-cell coefficients of the linearised φ step (both φ solvers) at the cells
    /// `cell(l)` with φ_m = `f[l]`, κ_N = `kn[l]`, at the area `a_m`.
    fn phi_coefs(
        &self,
        a_m: f64,
        f: &[f64],
        kn: &[f64],
        cell: impl Fn(usize) -> usize,
    ) -> PhiCoefs {
        let p = &self.p;
        let k = p.kappa;
        let sg = if p.printed_signs { -1.0 } else { 1.0 };
        let n = f.len();
        let mut c = PhiCoefs {
            ddg: vec![0.0; n],
            r2: vec![0.0; n],
            b: vec![0.0; n],
            sigma_exp: vec![0.0; n],
            sigma_all: vec![0.0; n],
        };
        for l in 0..n {
            let (fl, i) = (f[l], cell(l));
            let ddg = ddg_dw(fl);
            c.ddg[l] = ddg;
            // Affine part of the linearised w: w(φ) = κΔφ − κ⁻¹G''_m φ + r2.
            c.r2[l] = -(dg_dw(fl) - ddg * fl) / k;
            // b = κ⁻²G''κ_N + σ (implicit part), σ_exp the explicit part of the tension.
            let coupling = if p.couple_density {
                self.state.rho[i] * self.state.mu[i]
            } else {
                0.0
            };
            let mut sigma = p.m_a * (a_m - self.a0) - coupling;
            c.sigma_all[l] = sigma;
            if p.tension == TensionScheme::Split && sigma < 0.0 {
                c.sigma_exp[l] = sigma;
                sigma = 0.0;
            }
            c.b[l] = sg * ddg * kn[l] / (k * k) + sigma;
        }
        c
    }

    /// The whole-grid φ step (`PhiSolver::Full`, and the fallback of the band solve): every
    /// quantity on every cell, GMRES preconditioned by DCT. Writes φ; returns the step's
    /// statistics and e_κ(φ_m) on the grid.
    fn phi_step_full(
        &self,
        phi_m: &[f64],
        phi: &mut [f64],
        margin_out: &mut f64,
    ) -> Result<(StepStats, Vec<f64>), MorphError> {
        let grid = &self.grid;
        let n = grid.len();
        let p = &self.p;
        let k = p.kappa;
        let e_m = self.e_kappa(phi_m)?;
        let a_m = grid.integrate(&e_m)?;
        let PhiCoefs {
            ddg,
            r2,
            b,
            sigma_exp,
            sigma_all,
        } = self.phi_coefs(a_m, phi_m, &self.kappa_n, |i| i);
        let w_m = self.w_of(phi_m)?;
        // Implicit area penalty: A(φ) ≈ A_m − h³⟨w_m, φ − φ_m⟩ (δA/δφ = −w) in M_A(A − A₀)w adds
        // the symmetric rank-one term M_A h³ w_m⟨w_m, φ⟩. With A lagged alone, A oscillated with
        // growing amplitude once τ M_A h³Σw_m²/(γκ) > 2 (VBS M_N = 300, τ = 0.1).
        let wm_phim: f64 = w_m.iter().zip(phi_m).map(|(a, b)| a * b).sum();
        let rhs_at = PhiRhs::new(self, wm_phim);
        let (c0, vol_sign, area_rank_one) = (rhs_at.c0, rhs_at.vol_sign, rhs_at.area_rank_one);
        let kn = &self.kappa_n;
        // The operator's vectors come from the pool: fresh grid-sized ones would be mapped (and
        // page-faulted) anew at every application.
        let pool = &self.pool;
        let op = FnOperator::new(n, |x: &[f64], y: &mut [f64]| {
            let mut w = pool.scratch(n);
            grid.laplacian(x, &mut w).expect("sizes checked");
            for i in 0..n {
                w[i] = k * w[i] - ddg[i] * x[i] / k;
            }
            let mut knw = pool.scratch(n);
            for i in 0..n {
                knw[i] = w[i] * kn[i];
            }
            grid.laplacian(&knw, y).expect("sizes checked");
            // Implicit volume penalty: the rank-one term M_V h³ Σφ (explicit, it is unstable once
            // τ M_V |Ω| / (γκ) > 2, |Ω| the whole box).
            let vol = vol_sign * p.m_v * grid.cell_volume() * x.iter().sum::<f64>();
            let area = area_rank_one * w_m.iter().zip(x).map(|(a, b)| a * b).sum::<f64>();
            for i in 0..n {
                y[i] += c0 * x[i] - b[i] * w[i] + vol + area * w_m[i];
            }
        });
        // rhs = c0 φ_m + M_V V0 − Δ(κ_N r2) + b r2 + σ_exp w(φ_m) + M_A h³⟨w_m, φ_m⟩ w_m
        let knr2: Vec<f64> = r2.iter().zip(kn).map(|(a, b)| a * b).collect();
        let mut lap_knr2 = vec![0.0; n];
        grid.laplacian(&knr2, &mut lap_knr2)?;
        let rhs: Vec<f64> = (0..n)
            .map(|i| rhs_at.at(phi_m[i], lap_knr2[i], b[i], r2[i], sigma_exp[i], w_m[i]))
            .collect();
        // Preconditioner: the constant-coefficient operator c0 + κ̄κ(λ + 2/κ²)², λ the eigenvalues
        // of −Δ_h, inverted exactly by DCT; κ̄ = mean of κ_N. It is the bulk (G'' = 2) part of the
        // operator, so iteration counts stay flat in h and τ where κ_N is smooth.
        let kbar = kn.iter().sum::<f64>() / n as f64;
        let shift = 2.0 / (k * k);
        // λ = 0 is exactly the constant mode, which alone feels the rank-one volume term.
        let box_volume = grid.cell_volume() * n as f64;
        let m_v = p.m_v.max(0.0);
        let symbol = move |lam: f64| {
            c0 + kbar * k * (lam + shift) * (lam + shift)
                + if lam == 0.0 { m_v * box_volume } else { 0.0 }
        };
        // Scaled: P = D^½ P̄ D^½, D = κ_N/κ̄, which carries the variation of κ_N in the bending
        // part Δκ_NΔ ≈ D^½ κ̄Δ² D^½ (exact for constant κ_N, where it is P̄ itself).
        let scale: Option<Vec<f64>> = match p.preconditioner {
            PhiPreconditioner::Scaled => Some(kn.iter().map(|v| (kbar / v).sqrt()).collect()),
            PhiPreconditioner::Mean => None,
        };
        let pre = SpectralPrecond {
            sp: &self.spectral,
            symbol: &symbol,
            scale: scale.as_deref(),
        };
        let params = KrylovParams {
            rel_tol: p.solver_tol,
            abs_tol: 0.0,
            max_iters: p.max_iters,
            restart: p.restart,
        };
        let emax = e_m.iter().cloned().fold(0.0, f64::max);
        let margin = profile_margin(k, kn, &sigma_all, &e_m, p.band_cut * emax);
        *margin_out = margin;
        phi.copy_from_slice(phi_m);
        let info = gmres(&op, &pre, &rhs, phi, &params).map_err(|err| MorphError::Solver {
            system: "phi",
            step: self.state.step + 1,
            err,
        })?;
        let stats = StepStats {
            phi_iterations: info.iterations,
            phi_cells: n,
            profile_margin: margin,
            ..Default::default()
        };
        Ok((stats, e_m))
    }

    /// The φ step on the band ([`PhiBand`], `PhiSolver::Band`): everything it evaluates lives on
    /// the core C and its ghost ring G, read from φ_m through the grid stencils, each value
    /// bitwise the whole-grid one at that cell. Off C ∪ G, |φ_m − bulk| ≤ tol by the band's
    /// definition, so what the whole-grid step would take from there is bounded by tol²:
    /// e_κ ≤ e_out = 6κ tol²/h² + tol²(1 + tol)²/κ per cell (its neighbours are off C too, at the
    /// same bulk value for a layer the grid resolves: face differences ≤ 2 tol), which enters
    /// A_m (a relative ≤ N e_out h³/A_κ, 4·10⁻⁹ at Fig 7.3) and is below the density band's cut
    /// (checked each step; else e_m and the profile margin are taken from the whole grid); the
    /// residual is exact up to that truncation of A_m (the area terms cancel, and the volume Σφ_m
    /// is the whole-grid sum when M_V ≠ 0); the stopping norm ‖rhs‖ is approximate: over the core,
    /// with ⟨w_m, φ_m⟩ over C ∪ G only. Falls back to [`Morph::phi_step_full`]
    /// when the band solve fails.
    fn phi_step_band(&self, phi_m: &[f64], margin_out: &mut f64) -> Result<BandStep, MorphError> {
        let grid = &self.grid;
        let n = grid.len();
        let p = &self.p;
        let k = p.kappa;
        let kn = &self.kappa_n;
        let h3 = grid.cell_volume();
        let mut band = PhiBand::new_in(
            grid,
            phi_m,
            p.phi_band_tol,
            PHI_BAND_PAD,
            &mut self.phi_maps.lock().expect("lock"),
        );
        let (nc, ne) = (band.n_core, band.len());
        let cells = &band.cells;
        let f_e = band.gather(phi_m);
        let e_e: Vec<f64> = cells
            .par_iter()
            .zip(&f_e)
            .map(|(&c, &f)| 0.5 * k * grid.grad_norm_sq_at(phi_m, c) + g_dw(f) / k)
            .collect();
        let w_e: Vec<f64> = cells
            .par_iter()
            .zip(&f_e)
            .map(|(&c, &f)| k * grid.laplacian_at(phi_m, c) - dg_dw(f) / k)
            .collect();
        let kn_e = band.gather(kn);
        let a_m = h3 * e_e.iter().sum::<f64>();
        let PhiCoefs {
            ddg: ddg_e,
            r2: r2_e,
            b: b_e,
            sigma_exp: sigma_exp_e,
            sigma_all: sigma_all_e,
        } = self.phi_coefs(a_m, &f_e, &kn_e, |l| cells[l]);
        let emax = e_e.iter().cloned().fold(0.0, f64::max);
        let cut = p.band_cut * emax;
        let tol = p.phi_band_tol;
        let e_out = 6.0 * k * tol * tol / (grid.h * grid.h) + (tol * (1.0 + tol)).powi(2) / k;
        // The density band {e > cut} inside C ∪ G: e_m off C ∪ G is then 0 to the density step.
        let (e_m, margin) = if !p.couple_density {
            (
                DensitySource::Frozen,
                profile_margin(k, &kn_e, &sigma_all_e, &e_e, cut),
            )
        } else if e_out < cut {
            // The cells of C and of G are ascending each: merged, the band in grid order.
            let (core, ghost) = cells.split_at(nc);
            let (e_core, e_ghost) = e_e.split_at(nc);
            let (mut i, mut j) = (0, 0);
            let (mut cells, mut e) = (Vec::new(), Vec::new());
            while i < nc || j < ghost.len() {
                let (c, v) = if j == ghost.len() || (i < nc && core[i] < ghost[j]) {
                    i += 1;
                    (core[i - 1], e_core[i - 1])
                } else {
                    j += 1;
                    (ghost[j - 1], e_ghost[j - 1])
                };
                if v > cut {
                    cells.push(c);
                    e.push(v);
                }
            }
            (
                DensitySource::Cells { cells, e },
                profile_margin(k, &kn_e, &sigma_all_e, &e_e, cut),
            )
        } else {
            // The density band may reach off C ∪ G: the margin over the whole grid too (σ with
            // the band's A_m, as in the solve).
            let e = self.e_kappa(phi_m)?;
            let sigma: Vec<f64> = (0..n)
                .map(|c| p.m_a * (a_m - self.a0) - self.state.rho[c] * self.state.mu[c])
                .collect();
            let cut = p.band_cut * e.iter().cloned().fold(0.0, f64::max);
            let margin = profile_margin(k, kn, &sigma, &e, cut);
            (DensitySource::Grid(e), margin)
        };
        *margin_out = margin;
        let wm_phim: f64 = w_e.iter().zip(&f_e).map(|(a, b)| a * b).sum();
        let rhs_at = PhiRhs::new(self, wm_phim);
        let (c0, vol_sign, area_rank_one) = (rhs_at.c0, rhs_at.vol_sign, rhs_at.area_rank_one);
        let laplacian_core = |v: Vec<f64>| {
            let mut ext = v;
            ext.push(0.0);
            let mut out = vec![0.0; nc];
            band.laplacian(&ext, &mut out);
            out
        };
        // The correction δ = φ − φ_m on the core solves A_C δ = (rhs − Aφ_m)|_C, and
        // rhs − Aφ_m = −Δ(κ_N w_m) + (b + σ_exp) w_m + M_V(V₀ − V_m) (w(φ_m) + r2 = w_m).
        let lap_knw = laplacian_core((0..ne).map(|l| w_e[l] * kn_e[l]).collect());
        let v_m = if p.m_v != 0.0 {
            grid.integrate(phi_m)?
        } else {
            self.v0
        };
        let vol_res = vol_sign * p.m_v * (self.v0 - v_m);
        let res: Vec<f64> = (0..nc)
            .map(|l| -lap_knw[l] + (b_e[l] + sigma_exp_e[l]) * w_e[l] + vol_res)
            .collect();
        // ‖rhs − Aφ‖ ≤ tol‖rhs‖ with both norms over the core and ⟨w_m, φ_m⟩ over C ∪ G: an
        // approximation of the whole-grid criterion.
        let lap_knr2 = laplacian_core((0..ne).map(|l| r2_e[l] * kn_e[l]).collect());
        let rhs_core = (0..nc)
            .map(|l| {
                let r = rhs_at.at(f_e[l], lap_knr2[l], b_e[l], r2_e[l], sigma_exp_e[l], w_e[l]);
                r * r
            })
            .sum::<f64>()
            .sqrt();
        let wm_c = &w_e[..nc];
        let pool = &self.pool;
        let op_band = FnOperator::new(nc, |x: &[f64], y: &mut [f64]| {
            let mut xe = pool.scratch(ne + 1);
            band.extend_core(x, &mut xe);
            // w = κΔx − κ⁻¹G''x on core ∪ ghost of the zero-extended x.
            let mut w = pool.scratch(ne);
            band.laplacian(&xe, &mut w);
            for l in 0..ne {
                w[l] = k * w[l] - ddg_e[l] * xe[l] / k;
            }
            // κ_N w, zero-extended.
            let mut knw = pool.scratch(ne + 1);
            for l in 0..ne {
                knw[l] = kn_e[l] * w[l];
            }
            band.laplacian(&knw, y);
            let vol = vol_sign * p.m_v * h3 * x.iter().sum::<f64>();
            let area = area_rank_one * wm_c.iter().zip(x).map(|(a, b)| a * b).sum::<f64>();
            for l in 0..nc {
                y[l] += c0 * x[l] - b_e[l] * w[l] + vol + area * wm_c[l];
            }
        });
        // Two levels for A: the shape modes exactly in the coarse space (PᵀAP factorised),
        // then QKQ on the remaining residual.
        let near_null: Vec<f64> = f_e[..nc].iter().map(|f| f * (1.0 - f)).collect();
        let coarse_a = PhiCoarse::fourth_order(
            &band,
            grid,
            PHI_COARSE_BLOCK,
            &near_null,
            FourthOrder {
                c0,
                kappa: k,
                ddg: &ddg_e,
                kn: &kn_e,
            },
        );
        let band_params = KrylovParams {
            rel_tol: 0.0,
            abs_tol: p.solver_tol * rhs_core,
            max_iters: p.max_iters.min(PHI_BAND_MAX_ITERS),
            restart: p.restart,
        };
        let (sk, sc0) = (k.sqrt(), c0.sqrt());
        let inv_h2 = 1.0 / (grid.h * grid.h);
        // The last step's increment if its residual norm is below that of δ = 0 (one operator
        // application; after a jump of κ_N it can be worse).
        let guess = match (&p.phi_guess, &self.state.phi_increment) {
            (PhiGuess::LastStep, Some(inc)) => {
                let d = inc.on(&cells[..nc], p.tau);
                let mut ad = pool.scratch(nc);
                op_band.apply(&d, &mut ad);
                let r_guess: f64 = res
                    .iter()
                    .zip(ad.iter())
                    .map(|(r, a)| (r - a) * (r - a))
                    .sum();
                let r_zero: f64 = res.iter().map(|r| r * r).sum();
                (r_guess < r_zero).then_some(d)
            }
            _ => None,
        };
        let mut delta_out = Vec::new();
        let inner = Cell::new(0usize);
        let mut outer = 0usize;
        let mut floor = PHI_Q_FLOOR / (k * sk);
        let mut solved = false;
        for _ in 0..PHI_Q_FLOOR_TRIES {
            // Q = κ^{-½}(−κΔ + κ⁻¹G'') + max(√c₀ K^{-½}, μ) on the core (zero outside).
            let q_mass: Vec<f64> = (0..nc)
                .map(|l| ddg_e[l] / (k * sk) + (sc0 / kn_e[l].sqrt()).max(floor))
                .collect();
            let q_inv_diag: Vec<f64> = (0..nc)
                .map(|l| 1.0 / (sk * band.faces(l) * inv_h2 + q_mass[l]))
                .collect();
            let q_apply = |x: &[f64], y: &mut [f64]| band.second_order(-sk, &q_mass, x, y);
            let q_residual = |x: &[f64], r: &[f64], out: &mut [f64]| {
                band.second_order_residual(-sk, &q_mass, x, r, out)
            };
            let coarse = match p.phi_q_cycle {
                PhiQCycle::TwoLevel => PhiCoarse::new(
                    &band,
                    grid,
                    PHI_COARSE_BLOCK,
                    &near_null,
                    &q_mass,
                    sk * inv_h2,
                ),
                PhiQCycle::ThreeLevel | PhiQCycle::RedBlack => PhiCoarse::three_level(
                    &band,
                    grid,
                    PHI_Q_BLOCK,
                    &near_null,
                    &q_mass,
                    sk * inv_h2,
                    LowerCycle {
                        omega: PHI_SMOOTHER_WEIGHT,
                        sweeps: PHI_Q_LOWER_SWEEPS,
                        stiffness: if p.phi_q_cycle == PhiQCycle::RedBlack {
                            PHI_Q_LOWER_STIFFNESS
                        } else {
                            1.0
                        },
                    },
                ),
            };
            // CG preconditioner for Q: the two- or three-level cycle, Jacobi without a coarse
            // space.
            let q_precond = |r: &[f64], z: &mut [f64]| match &coarse {
                Some(cs) if p.phi_q_cycle == PhiQCycle::RedBlack => {
                    cs.cycle_red_black(&band, sk * inv_h2, &q_residual, &q_inv_diag, r, z)
                }
                Some(cs) => cs.cycle(&q_residual, &q_inv_diag, PHI_SMOOTHER_WEIGHT, r, z),
                None => {
                    for l in 0..nc {
                        z[l] = r[l] * q_inv_diag[l];
                    }
                }
            };
            // A direction with pᵀQp ≤ 0 proves Q indefinite.
            let indefinite = Cell::new(false);
            // Q⁻¹r by CG from 0, stopped at PHI_INNER_TOL; its last iterate on a stall or a
            // breakdown (FGMRES takes any preconditioner; only the true residual decides).
            let q_solve = |r: &[f64], z: &mut [f64]| {
                let its = conjugate_gradient(
                    &q_apply,
                    &q_precond,
                    r,
                    z,
                    true,
                    CgStop {
                        tol: PHI_INNER_TOL,
                        max_iters: PHI_INNER_MAX,
                    },
                    pool,
                )
                .unwrap_or_else(|e| {
                    if matches!(e, KrylovError::Breakdown { .. }) {
                        indefinite.set(true);
                    }
                    e.iterations()
                });
                inner.set(inner.get() + its);
            };
            let pre_band = FnPrecond(|r: &[f64], z: &mut [f64]| {
                z.iter_mut().for_each(|v| *v = 0.0);
                let mut r1 = pool.scratch_copy(r);
                if let Some(ca) = &coarse_a {
                    ca.correct(r, z);
                    let mut az = pool.scratch(nc);
                    op_band.apply(z, &mut az);
                    r1.iter_mut().zip(az.iter()).for_each(|(a, b)| *a -= b);
                }
                let mut t = pool.scratch(nc);
                q_solve(&r1, &mut t);
                for l in 0..nc {
                    t[l] /= kn_e[l];
                }
                let mut z2 = pool.scratch(nc);
                q_solve(&t, &mut z2);
                z.iter_mut().zip(z2.iter()).for_each(|(a, b)| *a += b);
            });
            let mut delta = guess.clone().unwrap_or_else(|| vec![0.0; nc]);
            match fgmres(&op_band, &pre_band, &res, &mut delta, &band_params) {
                Ok(info) => {
                    delta_out = delta;
                    outer += info.iterations;
                    solved = true;
                    break;
                }
                Err(e) => {
                    outer += e.iterations();
                    // Q proved indefinite: the floor was too low for this L, raise it.
                    if !indefinite.get() {
                        break;
                    }
                    floor *= 2.0;
                }
            }
        }
        let inner = inner.get();
        if !solved {
            // The band preconditioner failed (FGMRES did not converge in PHI_BAND_MAX_ITERS):
            // this step is solved on the whole grid instead (`phi_cells` = all cells says so).
            let mut phi = self.pool.copy(phi_m);
            let (mut stats, e_m) = self.phi_step_full(phi_m, &mut phi, margin_out)?;
            stats.phi_iterations += outer;
            stats.phi_inner_iterations = inner;
            return Ok(BandStep {
                stats,
                e_m: DensitySource::Grid(e_m),
                update: PhiUpdate::Grid(phi),
            });
        }
        band.cells.truncate(nc);
        Ok(BandStep {
            stats: StepStats {
                phi_iterations: outer,
                phi_inner_iterations: inner,
                phi_cells: nc,
                profile_margin: margin,
                ..Default::default()
            },
            e_m,
            update: PhiUpdate::Core {
                cells: band.cells,
                delta: delta_out,
            },
        })
    }

    /// ρ and μ of a density step into the state, in place: ρ on the band, μ on the band and 0
    /// off it.
    fn install_density(&mut self, d: &DensityUpdate) {
        let s = &mut self.state;
        s.mu.iter_mut().for_each(|v| *v = 0.0);
        for (l, &c) in d.cells.iter().enumerate() {
            s.rho[c] = d.rho[l];
            s.mu[c] = d.mu[l];
        }
    }

    fn note_spectral_fallback(&mut self) {
        let tau = self.p.tau;
        let t = self.state.density_spectral_tau.map_or(tau, |t| t.min(tau));
        self.state.density_spectral_tau = Some(t);
    }

    /// Density step on the band of e_κ(φ_m). The unknowns are the band cells only ([`Band`]);
    /// off the band ρ keeps its value and μ = 0.
    fn density_step(
        &self,
        phi_m: &[f64],
        dphi: &[f64],
        band: Band,
    ) -> Result<DensityUpdate, MorphError> {
        let grid = &self.grid;
        let n = grid.len();
        let p = &self.p;
        let (k, tau) = (p.kappa, p.tau);
        let nb = band.len();
        let e = &band.e;
        let rho_full = &self.state.rho;
        let rho_m = band.gather(rho_full);
        // src = (κ∇·(ρ_m∇φ_m) − κ⁻¹G'(φ_m)ρ_m) D_tφ on the band.
        grid.check("rho", rho_full)?;
        grid.check("phi", phi_m)?;
        let arith = super::grid::FaceMean::Arithmetic;
        let src: Vec<f64> = band
            .cells
            .par_iter()
            .zip(&rho_m)
            .zip(dphi)
            .map(|((&c, &r), &dp)| {
                let div = grid.div_a_grad_at(arith, rho_full, phi_m, c);
                (k * div - dg_dw(phi_m[c]) * r / k) * dp / tau
            })
            .collect();
        let s = 1.0 - p.epsilon + p.stabilization;
        // B ρ = Eρ + τK(sρ − 2Λρ + Λ²ρ), K u = −∇·(E∇u), Λ = E⁻¹K.
        let pool = &self.pool;
        let apply_b = |x: &[f64], y: &mut [f64]| {
            let mut lx = pool.scratch(nb);
            band.lambda_into(x, &mut lx);
            let mut llx = pool.scratch(nb);
            band.lambda_into(&lx, &mut llx);
            let mut q = pool.scratch(nb);
            for i in 0..nb {
                q[i] = s * x[i] - 2.0 * lx[i] + llx[i];
            }
            band.k_apply(&q, y);
            for i in 0..nb {
                y[i] = e[i] * x[i] + tau * y[i];
            }
        };
        let g: Vec<f64> = rho_m
            .iter()
            .map(|r| r.powi(3) - p.stabilization * r)
            .collect();
        let kg = band.k(&g);
        let rhs: Vec<f64> = (0..nb)
            .map(|i| e[i] * rho_m[i] + tau * src[i] - tau * kg[i])
            .collect();
        let h2 = grid.h * grid.h;
        // E(1 + τ(6s/h² + 216/h⁶)) approximates the diagonal of B.
        let diag: Vec<f64> = e
            .iter()
            .map(|b| b * (1.0 + tau * (6.0 * s / h2 + 216.0 / (h2 * h2 * h2))))
            .collect();
        let jacobi = |r: &[f64], z: &mut [f64]| {
            z.iter_mut()
                .zip(r.iter().zip(&diag))
                .for_each(|(z, (r, d))| *z = r / d);
        };
        // E^{-½}F(−Δ_h)⁻¹E^{-½} on the zero-extended band vector (the scale is 0 off the band),
        // its grid-sized scale made only when the spectral CG runs.
        let isq = OnceCell::new();
        let symbol = |l: f64| 1.0 + tau * l * (s - 2.0 * l + l * l);
        let spectral = |r: &[f64], z: &mut [f64]| {
            let scale = isq.get_or_init(|| {
                band.scatter_zero(&e.iter().map(|v| 1.0 / v.sqrt()).collect::<Vec<f64>>())
            });
            let spectral_full = SpectralPrecond {
                sp: &self.spectral,
                symbol: &symbol,
                scale: Some(scale),
            };
            let mut out = vec![0.0; n];
            spectral_full.apply(&band.scatter_zero(r), &mut out);
            z.copy_from_slice(&band.gather(&out));
        };
        let mut x = rho_m.clone();
        let cg = |pre: &dyn Fn(&[f64], &mut [f64]), x: &mut [f64]| {
            conjugate_gradient(
                &apply_b,
                pre,
                &rhs,
                x,
                false,
                CgStop {
                    tol: p.solver_tol,
                    max_iters: p.max_iters,
                },
                &self.pool,
            )
        };
        // The designed combination, or with `cubic` the version-5 C E C E C.
        let factored_cg = |cubic: bool, x: &mut [f64]| {
            let f = if cubic {
                Factored::with_design(grid, &band, Design::cubic(tau, s))
            } else {
                Factored::new(grid, &band, tau, s)
            };
            cg(&|r: &[f64], z: &mut [f64]| f.apply(r, z), x)
        };
        let mut used_spectral = false;
        let solved = match p.density_preconditioner {
            DensityPreconditioner::Jacobi => cg(&jacobi, &mut x),
            DensityPreconditioner::Spectral => cg(&spectral, &mut x),
            DensityPreconditioner::Factored => factored_cg(false, &mut x),
            DensityPreconditioner::FactoredCubic => factored_cg(true, &mut x),
            DensityPreconditioner::Auto
                if DensityPreconditioner::by_stiffness(tau, grid.h)
                    == DensityPreconditioner::Factored =>
            {
                factored_cg(false, &mut x)
            }
            DensityPreconditioner::Auto
                if self.state.density_spectral_tau.is_some_and(|t| tau >= t) =>
            {
                used_spectral = true;
                cg(&spectral, &mut x)
            }
            // Jacobi's last iterate is the spectral CG's start.
            DensityPreconditioner::Auto => match cg(&jacobi, &mut x) {
                Err(KrylovError::NoConvergence { iterations, .. }) => {
                    used_spectral = true;
                    cg(&spectral, &mut x).map(|more| iterations + more)
                }
                other => other,
            },
        };
        let iters = solved.map_err(|err| MorphError::Solver {
            system: "rho",
            step: self.state.step + 1,
            err,
        })?;
        // Flux form: ρ = ρ_m + τE⁻¹(src − Kμ).
        let mu = self.chemical_potential(&x, &rho_m, &band);
        let kmu = band.k(&mu);
        let rho_b: Vec<f64> = (0..nb)
            .map(|i| rho_m[i] + tau * (src[i] - kmu[i]) / e[i])
            .collect();
        let rmax = rho_b.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        if !rmax.is_finite() || rmax > RHO_BOUND {
            return Err(MorphError::BlowUp {
                step: self.state.step + 1,
                time: self.state.time + tau,
                what: format!("density left [−{RHO_BOUND}, {RHO_BOUND}] (max |ρ| = {rmax:.3e})"),
            });
        }
        Ok(DensityUpdate {
            cells: band.cells,
            rho: rho_b,
            mu,
            iterations: iters,
            used_spectral,
        })
    }
}

/// Scratch vectors kept across applications and steps, so that the solves do not map (and
/// page-fault) fresh memory each time: [`Pool::zeros`] hands out a zeroed vector, [`Pool::put`]
/// returns it. Only allocation changes; the arithmetic is the same.
#[derive(Default)]
pub(crate) struct Pool(Mutex<Vec<Vec<f64>>>);

/// The most vectors [`Pool`] keeps.
const POOL_MAX: usize = 64;

impl Pool {
    fn len(&self) -> usize {
        self.0.lock().expect("pool lock").len()
    }

    /// A vector of `n` zeros: the pooled one of least capacity ≥ n, else the largest.
    pub(crate) fn zeros(&self, n: usize) -> Vec<f64> {
        let mut v = self.take(n);
        v.resize(n, 0.0);
        v
    }

    /// A pooled copy of `src`.
    pub(crate) fn copy(&self, src: &[f64]) -> Vec<f64> {
        let mut v = self.take(src.len());
        v.extend_from_slice(src);
        v
    }

    fn take(&self, n: usize) -> Vec<f64> {
        let mut pool = self.0.lock().expect("pool lock");
        let pick = pool
            .iter()
            .enumerate()
            .filter(|(_, v)| v.capacity() >= n)
            .min_by_key(|(_, v)| v.capacity())
            .or_else(|| pool.iter().enumerate().max_by_key(|(_, v)| v.capacity()))
            .map(|(i, _)| i);
        let mut v = pick.map(|i| pool.swap_remove(i)).unwrap_or_default();
        v.clear();
        v
    }

    /// A zeroed scratch vector of length `n` that goes back into the pool when dropped.
    pub(crate) fn scratch(&self, n: usize) -> Scratch<'_> {
        Scratch {
            pool: self,
            v: self.zeros(n),
        }
    }

    /// A scratch copy of `src` that goes back into the pool when dropped.
    pub(crate) fn scratch_copy(&self, src: &[f64]) -> Scratch<'_> {
        Scratch {
            pool: self,
            v: self.copy(src),
        }
    }

    /// Back into the pool; an unallocated vector is dropped, and so is any vector once the pool
    /// holds [`POOL_MAX`] (a bound, so that an unbalanced take/put cannot grow it without limit).
    pub(crate) fn put(&self, v: Vec<f64>) {
        if v.capacity() == 0 {
            return;
        }
        let mut pool = self.0.lock().expect("pool lock");
        if pool.len() < POOL_MAX {
            pool.push(v);
        }
    }
}

/// A pooled vector local to one computation: back into its [`Pool`] on every exit path.
pub(crate) struct Scratch<'a> {
    pool: &'a Pool,
    v: Vec<f64>,
}

impl std::ops::Deref for Scratch<'_> {
    type Target = Vec<f64>;
    fn deref(&self) -> &Vec<f64> {
        &self.v
    }
}

impl std::ops::DerefMut for Scratch<'_> {
    fn deref_mut(&mut self) -> &mut Vec<f64> {
        &mut self.v
    }
}

impl Drop for Scratch<'_> {
    fn drop(&mut self) {
        self.pool.put(std::mem::take(&mut self.v));
    }
}

/// y_i = f(y_i, x_i) for every i, in parallel chunks for long vectors (bitwise the serial loop).
fn elementwise(y: &mut [f64], x: &[f64], f: impl Fn(&mut f64, f64) + Sync) {
    assert_eq!(y.len(), x.len());
    super::par::for_each_indexed(y, |i, y| f(y, x[i]));
}

/// When [`conjugate_gradient`] stops: relative residual `tol`, or `max_iters` iterations.
#[derive(Clone, Copy, Debug)]
struct CgStop {
    tol: f64,
    max_iters: usize,
}

/// Preconditioned conjugate gradients for an SPD system (`precond` applies M⁻¹, SPD); its
/// vectors come from `pool`. With `from_zero` the start is x = 0 (x is zeroed and its product,
/// which is 0, is not formed: r = b). The preconditioner is not applied after the last allowed
/// iteration, whose direction would go unused; iterates and results are those of the textbook
/// loop, bitwise (test `cg_skips_only_unused_products`).
fn conjugate_gradient(
    a: &dyn Fn(&[f64], &mut [f64]),
    precond: &dyn Fn(&[f64], &mut [f64]),
    b: &[f64],
    x: &mut [f64],
    from_zero: bool,
    stop: CgStop,
    pool: &Pool,
) -> Result<usize, KrylovError> {
    let CgStop { tol, max_iters } = stop;
    let n = b.len();
    let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
    let bnorm = dot(b, b).sqrt();
    if bnorm == 0.0 {
        x.iter_mut().for_each(|v| *v = 0.0);
        return Ok(0);
    }
    let mut r = pool.scratch(n);
    let mut z = pool.scratch(n);
    let mut pvec = pool.scratch(n);
    let mut ap = pool.scratch(n);
    if from_zero {
        x.iter_mut().for_each(|v| *v = 0.0);
        r.copy_from_slice(b);
    } else {
        a(x, &mut ap);
        for i in 0..n {
            r[i] = b[i] - ap[i];
        }
    }
    precond(&r, &mut z);
    pvec.copy_from_slice(&z);
    let mut rz = dot(&r, &z);
    let mut rn = dot(&r, &r).sqrt();
    if max_iters == 0 {
        return Err(KrylovError::NoConvergence {
            iterations: 0,
            rel_residual: rn / bnorm,
        });
    }
    if !rn.is_finite() {
        return Err(KrylovError::NonFinite);
    }
    if rn <= tol * bnorm {
        return Ok(0);
    }
    for it in 0..max_iters {
        a(&pvec, &mut ap);
        let pap = dot(&pvec, &ap);
        if pap <= 0.0 {
            return Err(KrylovError::Breakdown {
                iterations: it,
                rel_residual: rn / bnorm,
                reason: "operator not positive definite",
            });
        }
        let alpha = rz / pap;
        elementwise(x, &pvec, |x, p| *x += alpha * p);
        elementwise(&mut r, &ap, |r, q| *r -= alpha * q);
        rn = dot(&r, &r).sqrt();
        if it + 1 == max_iters {
            break;
        }
        if !rn.is_finite() {
            return Err(KrylovError::NonFinite);
        }
        if rn <= tol * bnorm {
            return Ok(it + 1);
        }
        precond(&r, &mut z);
        let rz_new = dot(&r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        elementwise(&mut pvec, &z, |p, z| *p = z + beta * *p);
    }
    Err(KrylovError::NoConvergence {
        iterations: max_iters,
        rel_residual: rn / bnorm,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// max |κΔφ − κ⁻¹G'(φ)| / max |κ⁻¹G'(φ)| for the planar profile φ(x) on a grid of spacing h.
    fn residual(h: f64, kappa: f64) -> f64 {
        let l = 6.0;
        let n = (2.0 * l / h).round() as usize;
        let grid = Grid::new([n, 2, 2], h, [-l, 0.0, 0.0]).unwrap();
        let phi = grid.sample(|x| profile(x[0], kappa));
        let mut lap = vec![0.0; phi.len()];
        grid.laplacian(&phi, &mut lap).unwrap();
        // Interior cells only: the walls (6κ away) see the tail of the profile.
        let (mut r, mut s) = (0.0f64, 0.0f64);
        for (i, (&f, &lp)) in phi.iter().zip(&lap).enumerate() {
            let [ix, _, _] = grid.ijk(i);
            if ix > 2 && ix + 3 < n {
                r = r.max((kappa * lp - dg_dw(f) / kappa).abs());
                s = s.max((dg_dw(f) / kappa).abs());
            }
        }
        r / s
    }

    /// The constant of [`profile_margin`]: the linearised profile operator H = −κ∂² + κ⁻¹G''(φ)
    /// of the planar tanh profile has eigenvalues 0 (translation) and 3/(2κ) below its continuum
    /// 2/κ. Checked on a fine 1-D grid (Dirichlet ends 8κ away, where φ'' is ~1e-4 of its peak),
    /// and the bound state on the scenes' grid h = 0.6 ≈ κ: measured 1.33/κ there, so on that grid
    /// the threshold is ≈ 12 % above the continuum (2/3)κ²|σ| (margin 1 reads as ≈ 0.89).
    #[test]
    fn profile_operator_has_the_poschl_teller_spectrum() {
        let kappa = 0.6;
        let (fine, fine_next) = profile_spectrum(kappa, 0.016);
        println!(
            "h = 0.016: κ × lowest eigenvalues {:.3e}, {:.5}; next {fine_next:.4}",
            fine[0], fine[1]
        );
        assert!(fine[0].abs() < 1e-3, "{}", fine[0]);
        assert!((fine[1] - 1.5).abs() < 1e-2, "{}", fine[1]);
        assert!(fine_next > 1.9, "{fine_next}");
        let (coarse, _) = profile_spectrum(kappa, 0.6);
        println!(
            "h = 0.6: κ × lowest eigenvalues {:.3e}, {:.5}",
            coarse[0], coarse[1]
        );
        assert!((coarse[1] - 1.5).abs() < 0.2, "{}", coarse[1]);
    }

    /// (κ × the two lowest eigenvalues, κ × the third) of H on [−8κ, 8κ], cell-centred grid of
    /// spacing ≈ h, Dirichlet ends.
    fn profile_spectrum(kappa: f64, h: f64) -> ([f64; 2], f64) {
        let l = 8.0 * kappa;
        let n = (2.0 * l / h).round() as usize;
        let h = 2.0 * l / n as f64;
        let mut a = nalgebra::DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            let x = -l + (i as f64 + 0.5) * h;
            a[(i, i)] = 2.0 * kappa / (h * h) + ddg_dw(profile(x, kappa)) / kappa;
            if i + 1 < n {
                a[(i, i + 1)] = -kappa / (h * h);
                a[(i + 1, i)] = -kappa / (h * h);
            }
        }
        let mut ev: Vec<f64> = a.symmetric_eigen().eigenvalues.iter().cloned().collect();
        ev.sort_by(|a, b| a.partial_cmp(b).unwrap());
        ([ev[0] * kappa, ev[1] * kappa], ev[2] * kappa)
    }

    /// The pair G = r²(1 − r)², φ = ½(1 + tanh(d/(√2κ))) is stationary for the area functional:
    /// w = κΔφ − κ⁻¹G'(φ) vanishes up to the O(h²) discretisation error.
    #[test]
    fn tanh_profile_is_stationary() {
        let kappa = 0.6;
        let (r1, r2) = (residual(0.2, kappa), residual(0.1, kappa));
        println!("relative residual {r1:.3e} (h = 0.2), {r2:.3e} (h = 0.1)");
        assert!(r1 < 0.05, "{r1}");
        let order = (r1 / r2).log2();
        assert!(order > 1.8, "order {order}");
        // The printed G = 36 r²(1 − r)² with this profile is far from stationary.
        let grid = Grid::new([60, 2, 2], 0.2, [-6.0, 0.0, 0.0]).unwrap();
        let phi = grid.sample(|x| profile(x[0], kappa));
        let mut lap = vec![0.0; phi.len()];
        grid.laplacian(&phi, &mut lap).unwrap();
        let w36 = phi
            .iter()
            .zip(&lap)
            .map(|(f, l)| (kappa * l - 36.0 * dg_dw(*f) / kappa).abs())
            .fold(0.0, f64::max);
        let g36 = phi
            .iter()
            .map(|f| (36.0 * dg_dw(*f) / kappa).abs())
            .fold(0.0, f64::max);
        assert!(w36 / g36 > 0.5, "{}", w36 / g36);
    }

    /// The textbook loop [`conjugate_gradient`] replaced: it forms A x₀ even for x₀ = 0 and
    /// applies the preconditioner after the last allowed iteration.
    fn textbook_cg(
        a: &dyn Fn(&[f64], &mut [f64]),
        precond: &dyn Fn(&[f64], &mut [f64]),
        b: &[f64],
        x: &mut [f64],
        tol: f64,
        max_iters: usize,
    ) -> Result<usize, KrylovError> {
        let n = b.len();
        let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
        let bnorm = dot(b, b).sqrt();
        let (mut ax, mut r, mut z, mut p, mut ap) = (
            vec![0.0; n],
            vec![0.0; n],
            vec![0.0; n],
            vec![0.0; n],
            vec![0.0; n],
        );
        a(x, &mut ax);
        for i in 0..n {
            r[i] = b[i] - ax[i];
        }
        precond(&r, &mut z);
        p.copy_from_slice(&z);
        let mut rz = dot(&r, &z);
        for it in 0..max_iters {
            let rn = dot(&r, &r).sqrt();
            if rn <= tol * bnorm {
                return Ok(it);
            }
            a(&p, &mut ap);
            let alpha = rz / dot(&p, &ap);
            for i in 0..n {
                x[i] += alpha * p[i];
                r[i] -= alpha * ap[i];
            }
            precond(&r, &mut z);
            let rz_new = dot(&r, &z);
            let beta = rz_new / rz;
            rz = rz_new;
            for i in 0..n {
                p[i] = z[i] + beta * p[i];
            }
        }
        Err(KrylovError::NoConvergence {
            iterations: max_iters,
            rel_residual: dot(&r, &r).sqrt() / bnorm,
        })
    }

    #[test]
    fn cg_skips_only_unused_products() {
        // A 1-D operator with a varying mass (SPD), Jacobi preconditioner, a rough right-hand side.
        let n = 200;
        let mass: Vec<f64> = (0..n).map(|i| 0.01 + (i % 7) as f64 * 0.3).collect();
        let (na, np) = (Cell::new(0usize), Cell::new(0usize));
        let a = |x: &[f64], y: &mut [f64]| {
            na.set(na.get() + 1);
            for i in 0..n {
                let l = if i > 0 { x[i - 1] } else { 0.0 };
                let r = if i + 1 < n { x[i + 1] } else { 0.0 };
                y[i] = (2.0 + mass[i]) * x[i] - l - r;
            }
        };
        let pre = |r: &[f64], z: &mut [f64]| {
            np.set(np.get() + 1);
            for i in 0..n {
                z[i] = r[i] / (2.0 + mass[i]);
            }
        };
        let b: Vec<f64> = (0..n).map(|i| ((i * 37 % 11) as f64 - 5.0) / 3.0).collect();
        let x0: Vec<f64> = (0..n).map(|i| (i as f64 * 0.1).sin()).collect();
        let pool = Pool::default();
        for (tol, max) in [
            (1e-2, 2),
            (1e-2, 4),
            (1e-10, 3),
            (1e-10, 500),
            (0.9, 5),
            (1e-3, 1),
        ] {
            for from_zero in [true, false] {
                let start = if from_zero { vec![0.0; n] } else { x0.clone() };
                let (mut x_ref, mut x) = (start.clone(), vec![7.0; n]);
                if !from_zero {
                    x.copy_from_slice(&start);
                }
                na.set(0);
                np.set(0);
                let want = textbook_cg(&a, &pre, &b, &mut x_ref, tol, max);
                let (na_ref, np_ref) = (na.get(), np.get());
                na.set(0);
                np.set(0);
                let got = conjugate_gradient(
                    &a,
                    &pre,
                    &b,
                    &mut x,
                    from_zero,
                    CgStop {
                        tol,
                        max_iters: max,
                    },
                    &pool,
                );
                let case = format!("tol {tol}, max {max}, from zero {from_zero}");
                assert_eq!(x, x_ref, "{case}");
                match (&want, &got) {
                    (Ok(i), Ok(j)) => assert_eq!(i, j, "{case}"),
                    (
                        Err(KrylovError::NoConvergence {
                            iterations: i,
                            rel_residual: u,
                        }),
                        Err(KrylovError::NoConvergence {
                            iterations: j,
                            rel_residual: v,
                        }),
                    ) => assert!(i == j && u.to_bits() == v.to_bits(), "{case}"),
                    _ => panic!("{case}: {want:?} against {got:?}"),
                }
                // One product fewer from zero; one preconditioner application fewer once an
                // iteration has run (its last residual is not preconditioned).
                let ran = match &want {
                    Ok(i) => *i > 0,
                    Err(e) => e.iterations() > 0,
                };
                assert_eq!(na.get() + usize::from(from_zero), na_ref, "{case}");
                assert_eq!(np.get() + usize::from(ran), np_ref, "{case}");
            }
        }
    }
}
