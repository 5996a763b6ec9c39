//! Matrix-free Krylov solvers for `A x = b` on plain `f64` slices: restarted GMRES(m) and BiCGStab.
//!
//! The operator is anything implementing [`LinearOperator`] (only `y = A x` is needed, so finite
//! difference stencils never have to be assembled) and the preconditioner anything implementing
//! [`Preconditioner`] (`z ≈ A⁻¹ r`). Both solvers precondition from the *right*, `A M⁻¹ u = b`,
//! `x = M⁻¹ u`, so the residual they monitor is the true residual `b − A x` and not a
//! preconditioned one: the stopping test means what it says whatever the preconditioner.
//!
//! Contract on success: the returned `x` satisfies `‖b − A x‖₂ ≤ max(rel_tol ‖b‖₂, abs_tol)`,
//! checked on a residual recomputed from `A` (never only on the recurrence's estimate).
//! Failure is a [`KrylovError`], never a panic: no convergence within `max_iters`, a breakdown of
//! the recurrence, or a non-finite value.
//!
//! `x` is in/out: on entry it is the initial guess, on exit the last iterate (also on error, so a
//! caller may inspect or continue from it).
//!
//! Reductions (dot products, norms) are computed over fixed chunks whose partial sums are added in
//! a fixed order, in parallel (rayon) for long vectors: results are bitwise reproducible and
//! independent of the number of threads.

use rayon::prelude::*;
use std::fmt;

/// A square linear operator `y = A x` of dimension [`dim`](LinearOperator::dim).
pub trait LinearOperator {
    /// Number of rows (= columns).
    fn dim(&self) -> usize;
    /// Overwrites `y` with `A x`. Both slices have length `dim()`.
    fn apply(&self, x: &[f64], y: &mut [f64]);
}

/// An approximate inverse `z = M⁻¹ r`.
pub trait Preconditioner {
    /// Overwrites `z` with `M⁻¹ r`.
    fn apply(&self, r: &[f64], z: &mut [f64]);
    /// Dimension if the preconditioner has a fixed one; the solvers check it against the
    /// operator. `None` (the default) means "any dimension".
    fn dim(&self) -> Option<usize> {
        None
    }
}

/// A [`LinearOperator`] from a closure `|x, y| y = A x`.
pub struct FnOperator<F: Fn(&[f64], &mut [f64])> {
    dim: usize,
    f: F,
}

impl<F: Fn(&[f64], &mut [f64])> FnOperator<F> {
    pub fn new(dim: usize, f: F) -> Self {
        FnOperator { dim, f }
    }
}

impl<F: Fn(&[f64], &mut [f64])> LinearOperator for FnOperator<F> {
    fn dim(&self) -> usize {
        self.dim
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        (self.f)(x, y)
    }
}

/// A [`Preconditioner`] from a closure `|r, z| z = M⁻¹ r`.
pub struct FnPrecond<F: Fn(&[f64], &mut [f64])>(pub F);

impl<F: Fn(&[f64], &mut [f64])> Preconditioner for FnPrecond<F> {
    fn apply(&self, r: &[f64], z: &mut [f64]) {
        (self.0)(r, z)
    }
}

/// No preconditioning, `M = I`.
#[derive(Clone, Copy, Debug, Default)]
pub struct IdentityPrecond;

impl Preconditioner for IdentityPrecond {
    fn apply(&self, r: &[f64], z: &mut [f64]) {
        z.copy_from_slice(r);
    }
}

/// Diagonal (Jacobi) preconditioning, `M = diag(A)`.
#[derive(Clone, Debug)]
pub struct JacobiPrecond {
    inv_diag: Vec<f64>,
}

impl JacobiPrecond {
    /// From the diagonal of `A`. Every entry must be finite and non-zero
    /// ([`KrylovError::SingularDiagonal`] names the first offending index otherwise).
    pub fn new(diag: &[f64]) -> Result<Self, KrylovError> {
        let mut inv_diag = Vec::with_capacity(diag.len());
        for (index, &d) in diag.iter().enumerate() {
            let inv = 1.0 / d;
            if d == 0.0 || !d.is_finite() || !inv.is_finite() {
                return Err(KrylovError::SingularDiagonal { index });
            }
            inv_diag.push(inv);
        }
        Ok(JacobiPrecond { inv_diag })
    }

    /// The stored inverse diagonal.
    pub fn inv_diag(&self) -> &[f64] {
        &self.inv_diag
    }
}

impl Preconditioner for JacobiPrecond {
    fn apply(&self, r: &[f64], z: &mut [f64]) {
        if r.len() >= PAR_MIN {
            z.par_iter_mut()
                .zip(r.par_iter())
                .zip(self.inv_diag.par_iter())
                .for_each(|((zi, &ri), &di)| *zi = ri * di);
        } else {
            for ((zi, &ri), &di) in z.iter_mut().zip(r).zip(&self.inv_diag) {
                *zi = ri * di;
            }
        }
    }
    fn dim(&self) -> Option<usize> {
        Some(self.inv_diag.len())
    }
}

/// Stopping and restart parameters, shared by both solvers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KrylovParams {
    /// Stop when `‖b − A x‖ ≤ rel_tol ‖b‖` …
    pub rel_tol: f64,
    /// … or when `‖b − A x‖ ≤ abs_tol`.
    pub abs_tol: f64,
    /// Maximal number of iterations (GMRES: Arnoldi steps over all cycles; BiCGStab: full
    /// steps, two operator applications each).
    pub max_iters: usize,
    /// GMRES restart length m (Krylov basis size, m + 1 vectors of `dim` are stored); ignored
    /// by BiCGStab.
    pub restart: usize,
}

impl Default for KrylovParams {
    fn default() -> Self {
        KrylovParams {
            rel_tol: 1e-10,
            abs_tol: 0.0,
            max_iters: 1000,
            restart: 30,
        }
    }
}

/// What a successful solve reports.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KrylovInfo {
    /// Iterations used (see [`KrylovParams::max_iters`] for what counts as one).
    pub iterations: usize,
    /// `‖b − A x‖ / ‖b‖` of the returned `x`, from a recomputed residual (0 when `b = 0`).
    pub rel_residual: f64,
}

/// Why a solve failed.
#[derive(Clone, Debug, PartialEq)]
pub enum KrylovError {
    /// `max_iters` reached; `rel_residual` is that of the last iterate (left in `x`).
    NoConvergence {
        iterations: usize,
        rel_residual: f64,
    },
    /// The recurrence cannot continue (a zero denominator that a restart does not cure, e.g.
    /// BiCGStab on a skew-symmetric operator, or a singular operator in GMRES).
    Breakdown {
        iterations: usize,
        rel_residual: f64,
        reason: &'static str,
    },
    /// A NaN or infinity in the input or during the iteration.
    NonFinite,
    /// A vector or preconditioner does not match the operator's dimension.
    DimensionMismatch {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    /// A parameter is out of range (negative or non-finite tolerance, zero restart length).
    InvalidParameter { field: &'static str },
    /// [`JacobiPrecond::new`]: a diagonal entry is zero or non-finite.
    SingularDiagonal { index: usize },
}

impl fmt::Display for KrylovError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KrylovError::NoConvergence {
                iterations,
                rel_residual,
            } => write!(
                f,
                "Krylov solver did not converge in {iterations} iterations \
                 (relative residual {rel_residual:.3e})"
            ),
            KrylovError::Breakdown {
                iterations,
                rel_residual,
                reason,
            } => write!(
                f,
                "Krylov solver broke down after {iterations} iterations ({reason}; \
                 relative residual {rel_residual:.3e})"
            ),
            KrylovError::NonFinite => write!(f, "non-finite value in a Krylov solve"),
            KrylovError::DimensionMismatch {
                what,
                expected,
                got,
            } => write!(
                f,
                "{what} has length {got}, the operator dimension is {expected}"
            ),
            KrylovError::InvalidParameter { field } => {
                write!(f, "invalid Krylov parameter `{field}`")
            }
            KrylovError::SingularDiagonal { index } => {
                write!(
                    f,
                    "Jacobi preconditioner: diagonal entry {index} is zero or non-finite"
                )
            }
        }
    }
}

impl std::error::Error for KrylovError {}

impl KrylovError {
    /// Iterations done before a stall or a breakdown (0 for the other failures).
    pub fn iterations(&self) -> usize {
        match self {
            KrylovError::NoConvergence { iterations, .. }
            | KrylovError::Breakdown { iterations, .. } => *iterations,
            _ => 0,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Vector kernels. Reductions use fixed chunks so the result does not depend on the thread count.

/// Vectors at least this long use rayon.
const PAR_MIN: usize = 1 << 15;
/// Chunk length of the reproducible reductions.
const CHUNK: usize = 4096;

fn dot(x: &[f64], y: &[f64]) -> f64 {
    let part = |(a, b): (&[f64], &[f64])| a.iter().zip(b).map(|(p, q)| p * q).sum::<f64>();
    let partials: Vec<f64> = if x.len() >= PAR_MIN {
        x.par_chunks(CHUNK)
            .zip(y.par_chunks(CHUNK))
            .map(part)
            .collect()
    } else {
        x.chunks(CHUNK).zip(y.chunks(CHUNK)).map(part).collect()
    };
    partials.iter().sum()
}

fn norm(x: &[f64]) -> f64 {
    dot(x, x).sqrt()
}

/// `y += alpha x`
fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    if y.len() >= PAR_MIN {
        y.par_iter_mut()
            .zip(x.par_iter())
            .for_each(|(yi, &xi)| *yi += alpha * xi);
    } else {
        for (yi, &xi) in y.iter_mut().zip(x) {
            *yi += alpha * xi;
        }
    }
}

/// `y = alpha x`
fn scale_into(alpha: f64, x: &[f64], y: &mut [f64]) {
    if y.len() >= PAR_MIN {
        y.par_iter_mut()
            .zip(x.par_iter())
            .for_each(|(yi, &xi)| *yi = alpha * xi);
    } else {
        for (yi, &xi) in y.iter_mut().zip(x) {
            *yi = alpha * xi;
        }
    }
}

/// `r = b − A x`, returns `‖r‖`.
fn residual<A: LinearOperator + ?Sized>(a: &A, b: &[f64], x: &[f64], r: &mut [f64]) -> f64 {
    a.apply(x, r);
    if r.len() >= PAR_MIN {
        r.par_iter_mut()
            .zip(b.par_iter())
            .for_each(|(ri, &bi)| *ri = bi - *ri);
    } else {
        for (ri, &bi) in r.iter_mut().zip(b) {
            *ri = bi - *ri;
        }
    }
    norm(r)
}

fn all_finite(x: &[f64]) -> bool {
    if x.len() >= PAR_MIN {
        x.par_iter().all(|v| v.is_finite())
    } else {
        x.iter().all(|v| v.is_finite())
    }
}

/// Common input checks; returns `(‖b‖, target residual)` or `None` for `b = 0` (then `x = 0`).
fn setup<A: LinearOperator + ?Sized, P: Preconditioner + ?Sized>(
    a: &A,
    m: &P,
    b: &[f64],
    x: &mut [f64],
    params: &KrylovParams,
) -> Result<Option<(f64, f64)>, KrylovError> {
    let n = a.dim();
    if b.len() != n {
        return Err(KrylovError::DimensionMismatch {
            what: "right-hand side b",
            expected: n,
            got: b.len(),
        });
    }
    if x.len() != n {
        return Err(KrylovError::DimensionMismatch {
            what: "solution x",
            expected: n,
            got: x.len(),
        });
    }
    if let Some(pd) = m.dim() {
        if pd != n {
            return Err(KrylovError::DimensionMismatch {
                what: "preconditioner",
                expected: n,
                got: pd,
            });
        }
    }
    if !(params.rel_tol.is_finite() && params.rel_tol >= 0.0) {
        return Err(KrylovError::InvalidParameter { field: "rel_tol" });
    }
    if !(params.abs_tol.is_finite() && params.abs_tol >= 0.0) {
        return Err(KrylovError::InvalidParameter { field: "abs_tol" });
    }
    if !all_finite(b) || !all_finite(x) {
        return Err(KrylovError::NonFinite);
    }
    let bnorm = norm(b);
    if !bnorm.is_finite() {
        return Err(KrylovError::NonFinite);
    }
    if bnorm == 0.0 {
        x.iter_mut().for_each(|v| *v = 0.0);
        return Ok(None);
    }
    Ok(Some((bnorm, (params.rel_tol * bnorm).max(params.abs_tol))))
}

const ZERO_INFO: KrylovInfo = KrylovInfo {
    iterations: 0,
    rel_residual: 0.0,
};

/// Restarted GMRES(m), right-preconditioned, modified Gram–Schmidt Arnoldi, Givens rotations.
///
/// Minimises `‖b − A x‖` over `x₀ + M⁻¹ K_m(A M⁻¹, r₀)` in each cycle of `params.restart`
/// steps. At the end of every cycle (and whenever the rotated residual estimate reaches the
/// target) the true residual is recomputed; only that one decides convergence.
/// Stores `restart + 1` basis vectors of length `dim`.
pub fn gmres<A: LinearOperator + ?Sized, P: Preconditioner + ?Sized>(
    a: &A,
    m: &P,
    b: &[f64],
    x: &mut [f64],
    params: &KrylovParams,
) -> Result<KrylovInfo, KrylovError> {
    gmres_cycles(a, m, b, x, params, false)
}

/// Flexible GMRES(m) (Saad 1993): as [`gmres`], but the preconditioner may change from one
/// application to the next (an inner iterative solve stopped at a loose tolerance), because the
/// preconditioned vectors z_j = M_j⁻¹ v_j are kept and the update is x += Σ y_j z_j. Stores
/// `2 restart + 1` vectors of `dim`. With a fixed linear preconditioner it gives the iterates of
/// [`gmres`] up to round-off.
pub fn fgmres<A: LinearOperator + ?Sized, P: Preconditioner + ?Sized>(
    a: &A,
    m: &P,
    b: &[f64],
    x: &mut [f64],
    params: &KrylovParams,
) -> Result<KrylovInfo, KrylovError> {
    gmres_cycles(a, m, b, x, params, true)
}

fn gmres_cycles<A: LinearOperator + ?Sized, P: Preconditioner + ?Sized>(
    a: &A,
    m: &P,
    b: &[f64],
    x: &mut [f64],
    params: &KrylovParams,
    flexible: bool,
) -> Result<KrylovInfo, KrylovError> {
    if params.restart == 0 {
        return Err(KrylovError::InvalidParameter { field: "restart" });
    }
    let Some((bnorm, target)) = setup(a, m, b, x, params)? else {
        return Ok(ZERO_INFO);
    };
    let n = a.dim();
    let mr = params.restart.min(n.max(1));
    let mut r = vec![0.0; n];
    let mut z = vec![0.0; n];
    let mut w = vec![0.0; n];
    let mut beta = residual(a, b, x, &mut r);
    if !beta.is_finite() {
        return Err(KrylovError::NonFinite);
    }
    if beta <= target {
        return Ok(KrylovInfo {
            iterations: 0,
            rel_residual: beta / bnorm,
        });
    }
    let mut basis: Vec<Vec<f64>> = Vec::with_capacity(mr + 1);
    // Flexible only: z_j = M_j⁻¹ v_j of the current cycle.
    let mut zs: Vec<Vec<f64>> = Vec::new();
    // Column j of the Hessenberg matrix, rotated into upper-triangular form as it is built.
    let mut hcols: Vec<Vec<f64>> = Vec::with_capacity(mr);
    let mut cs = vec![0.0; mr];
    let mut sn = vec![0.0; mr];
    let mut g = vec![0.0; mr + 1];
    let mut iters = 0usize;

    loop {
        if iters >= params.max_iters {
            return Err(KrylovError::NoConvergence {
                iterations: iters,
                rel_residual: beta / bnorm,
            });
        }
        // New cycle: v₀ = r / β.
        if basis.is_empty() {
            basis.push(vec![0.0; n]);
        }
        scale_into(1.0 / beta, &r, &mut basis[0]);
        hcols.clear();
        g.iter_mut().for_each(|v| *v = 0.0);
        g[0] = beta;
        let mut k = 0; // columns usable in the least-squares solve
        for j in 0..mr {
            if flexible {
                if zs.len() < j + 1 {
                    zs.push(vec![0.0; n]);
                }
                m.apply(&basis[j], &mut zs[j]);
                a.apply(&zs[j], &mut w);
            } else {
                m.apply(&basis[j], &mut z);
                a.apply(&z, &mut w);
            }
            let wnorm0 = norm(&w);
            let mut h = vec![0.0; j + 2];
            for (i, hi) in h.iter_mut().enumerate().take(j + 1) {
                *hi = dot(&w, &basis[i]);
                axpy(-*hi, &basis[i], &mut w);
            }
            let hnext = norm(&w);
            if !hnext.is_finite() || !wnorm0.is_finite() {
                return Err(KrylovError::NonFinite);
            }
            h[j + 1] = hnext;
            for i in 0..j {
                let t = cs[i] * h[i] + sn[i] * h[i + 1];
                h[i + 1] = -sn[i] * h[i] + cs[i] * h[i + 1];
                h[i] = t;
            }
            let rho = h[j].hypot(h[j + 1]);
            iters += 1;
            if rho == 0.0 {
                // A M⁻¹ v_j lies in span(v₀..v_{j−1}) with no component left: the operator is
                // singular on this Krylov space; use the columns built so far.
                break;
            }
            cs[j] = h[j] / rho;
            sn[j] = h[j + 1] / rho;
            h[j] = rho;
            h[j + 1] = 0.0;
            g[j + 1] = -sn[j] * g[j];
            g[j] *= cs[j];
            hcols.push(h);
            k = j + 1;
            // Lucky breakdown: the Krylov space is invariant, the cycle's solution is exact.
            let lucky = hnext <= 1e-14 * wnorm0;
            if g[j + 1].abs() <= target || lucky || iters >= params.max_iters {
                break;
            }
            if basis.len() < j + 2 {
                basis.push(vec![0.0; n]);
            }
            scale_into(1.0 / hnext, &w, &mut basis[j + 1]);
        }
        if k == 0 {
            return Err(KrylovError::Breakdown {
                iterations: iters,
                rel_residual: beta / bnorm,
                reason: "GMRES: A M⁻¹ annihilates the residual (singular operator)",
            });
        }
        // Back substitution R y = g.
        let mut y = vec![0.0; k];
        for i in (0..k).rev() {
            let mut s = g[i];
            for (l, yl) in y.iter().enumerate().take(k).skip(i + 1) {
                s -= hcols[l][i] * yl;
            }
            y[i] = s / hcols[i][i];
        }
        if flexible {
            // x += Z y
            for (i, &yi) in y.iter().enumerate() {
                axpy(yi, &zs[i], x);
            }
        } else {
            // x += M⁻¹ (V y)
            w.iter_mut().for_each(|v| *v = 0.0);
            for (i, &yi) in y.iter().enumerate() {
                axpy(yi, &basis[i], &mut w);
            }
            m.apply(&w, &mut z);
            axpy(1.0, &z, x);
        }
        let beta_new = residual(a, b, x, &mut r);
        if !beta_new.is_finite() {
            return Err(KrylovError::NonFinite);
        }
        beta = beta_new;
        if beta <= target {
            return Ok(KrylovInfo {
                iterations: iters,
                rel_residual: beta / bnorm,
            });
        }
    }
}

/// BiCGStab (van der Vorst 1992), right-preconditioned.
///
/// When the recurrence's residual reaches the target, the true residual is recomputed; if it
/// disagrees (round-off drift), the method restarts from the true residual. A zero denominator
/// restarts once with a fresh shadow residual; a second one in a row is a
/// [`KrylovError::Breakdown`].
pub fn bicgstab<A: LinearOperator + ?Sized, P: Preconditioner + ?Sized>(
    a: &A,
    m: &P,
    b: &[f64],
    x: &mut [f64],
    params: &KrylovParams,
) -> Result<KrylovInfo, KrylovError> {
    let Some((bnorm, target)) = setup(a, m, b, x, params)? else {
        return Ok(ZERO_INFO);
    };
    let n = a.dim();
    let mut r = vec![0.0; n];
    let mut rnorm = residual(a, b, x, &mut r);
    if !rnorm.is_finite() {
        return Err(KrylovError::NonFinite);
    }
    if rnorm <= target {
        return Ok(KrylovInfo {
            iterations: 0,
            rel_residual: rnorm / bnorm,
        });
    }
    let mut r_hat = r.clone();
    let mut p = vec![0.0; n];
    let mut v = vec![0.0; n];
    let mut p_hat = vec![0.0; n];
    let mut s_hat = vec![0.0; n];
    let mut t = vec![0.0; n];
    let (mut rho, mut alpha, mut omega) = (1.0f64, 1.0f64, 1.0f64);
    let mut fresh = true; // just (re)started: p = v = 0
    let mut restarted_without_progress = false;
    let mut iters = 0usize;

    // Restart from the true residual: new shadow vector, search directions reset.
    macro_rules! restart {
        ($reason:expr) => {{
            if restarted_without_progress {
                return Err(KrylovError::Breakdown {
                    iterations: iters,
                    rel_residual: rnorm / bnorm,
                    reason: $reason,
                });
            }
            restarted_without_progress = true;
            rnorm = residual(a, b, x, &mut r);
            if !rnorm.is_finite() {
                return Err(KrylovError::NonFinite);
            }
            if rnorm <= target {
                return Ok(KrylovInfo {
                    iterations: iters,
                    rel_residual: rnorm / bnorm,
                });
            }
            r_hat.copy_from_slice(&r);
            rho = 1.0;
            alpha = 1.0;
            omega = 1.0;
            fresh = true;
            continue;
        }};
    }

    loop {
        if iters >= params.max_iters {
            return Err(KrylovError::NoConvergence {
                iterations: iters,
                rel_residual: rnorm / bnorm,
            });
        }
        let rho_new = dot(&r_hat, &r);
        if !rho_new.is_finite() {
            return Err(KrylovError::NonFinite);
        }
        if rho_new.abs() <= f64::EPSILON * f64::EPSILON * norm(&r_hat) * rnorm {
            restart!("BiCGStab: (r̂, r) = 0");
        }
        if fresh {
            p.copy_from_slice(&r);
            fresh = false;
        } else {
            let beta = (rho_new / rho) * (alpha / omega);
            let upd = |(pi, (&ri, &vi)): (&mut f64, (&f64, &f64))| {
                *pi = ri + beta * (*pi - omega * vi);
            };
            if n >= PAR_MIN {
                p.par_iter_mut()
                    .zip(r.par_iter().zip(v.par_iter()))
                    .for_each(upd);
            } else {
                p.iter_mut().zip(r.iter().zip(v.iter())).for_each(upd);
            }
        }
        rho = rho_new;
        m.apply(&p, &mut p_hat);
        a.apply(&p_hat, &mut v);
        let denom = dot(&r_hat, &v);
        if !denom.is_finite() {
            return Err(KrylovError::NonFinite);
        }
        if denom.abs() <= f64::EPSILON * f64::EPSILON * norm(&r_hat) * norm(&v) || denom == 0.0 {
            restart!("BiCGStab: (r̂, A M⁻¹ p) = 0");
        }
        alpha = rho / denom;
        // s = r − α v, kept in r.
        axpy(-alpha, &v, &mut r);
        iters += 1;
        let snorm = norm(&r);
        if !snorm.is_finite() {
            return Err(KrylovError::NonFinite);
        }
        if snorm <= target {
            axpy(alpha, &p_hat, x);
            rnorm = residual(a, b, x, &mut r);
            if !rnorm.is_finite() {
                return Err(KrylovError::NonFinite);
            }
            if rnorm <= target {
                return Ok(KrylovInfo {
                    iterations: iters,
                    rel_residual: rnorm / bnorm,
                });
            }
            restarted_without_progress = false;
            restart!("BiCGStab: recurrence drifted from the true residual");
        }
        m.apply(&r, &mut s_hat);
        a.apply(&s_hat, &mut t);
        let tt = dot(&t, &t);
        if !tt.is_finite() {
            return Err(KrylovError::NonFinite);
        }
        if tt == 0.0 {
            // A M⁻¹ s = 0 with s ≠ 0: singular operator. Take the half step and restart.
            axpy(alpha, &p_hat, x);
            rnorm = snorm;
            restart!("BiCGStab: A M⁻¹ s = 0");
        }
        omega = dot(&t, &r) / tt;
        axpy(alpha, &p_hat, x);
        axpy(omega, &s_hat, x);
        axpy(-omega, &t, &mut r);
        rnorm = norm(&r);
        if !rnorm.is_finite() {
            return Err(KrylovError::NonFinite);
        }
        restarted_without_progress = false;
        if rnorm <= target {
            // Confirm on the true residual.
            rnorm = residual(a, b, x, &mut r);
            if !rnorm.is_finite() {
                return Err(KrylovError::NonFinite);
            }
            if rnorm <= target {
                return Ok(KrylovInfo {
                    iterations: iters,
                    rel_residual: rnorm / bnorm,
                });
            }
            restart!("BiCGStab: recurrence drifted from the true residual");
        }
        if omega == 0.0 {
            restart!("BiCGStab: ω = 0");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::rng::SplitMix64;

    /// Compressed sparse rows, the test operator.
    struct Csr {
        n: usize,
        ptr: Vec<usize>,
        col: Vec<usize>,
        val: Vec<f64>,
    }

    impl LinearOperator for Csr {
        fn dim(&self) -> usize {
            self.n
        }
        fn apply(&self, x: &[f64], y: &mut [f64]) {
            for (i, yi) in y.iter_mut().enumerate() {
                *yi = (self.ptr[i]..self.ptr[i + 1])
                    .map(|k| self.val[k] * x[self.col[k]])
                    .sum();
            }
        }
    }

    impl Csr {
        fn diag(&self) -> Vec<f64> {
            (0..self.n)
                .map(|i| {
                    (self.ptr[i]..self.ptr[i + 1])
                        .find(|&k| self.col[k] == i)
                        .map_or(0.0, |k| self.val[k])
                })
                .collect()
        }
    }

    /// Nonsymmetric, strictly row-diagonally dominant, `nnz_row` random off-diagonals per row,
    /// rows scaled by a log-uniform factor in [1, row_scale] (so that Jacobi matters).
    fn random_dd(n: usize, nnz_row: usize, row_scale: f64, seed: u64) -> Csr {
        let mut rng = SplitMix64::new(seed);
        let (mut ptr, mut col, mut val) = (vec![0], Vec::new(), Vec::new());
        for i in 0..n {
            let scale = row_scale.powf(rng.uniform());
            let mut off = 0.0;
            let mut cols: Vec<usize> = Vec::new();
            for _ in 0..nnz_row {
                let j = rng.below(n);
                if j != i && !cols.contains(&j) {
                    cols.push(j);
                }
            }
            for &j in &cols {
                let v = rng.range(-1.0, 1.0);
                off += v.abs();
                col.push(j);
                val.push(v * scale);
            }
            col.push(i);
            val.push((off * rng.range(1.05, 2.0) + 0.1) * scale);
            ptr.push(col.len());
        }
        Csr { n, ptr, col, val }
    }

    fn true_rel_residual(a: &Csr, b: &[f64], x: &[f64]) -> f64 {
        let mut ax = vec![0.0; a.n];
        a.apply(x, &mut ax);
        let r: f64 = ax.iter().zip(b).map(|(p, q)| (p - q) * (p - q)).sum();
        let bn: f64 = b.iter().map(|v| v * v).sum();
        (r / bn).sqrt()
    }

    type Solver = fn(
        &Csr,
        &dyn Preconditioner,
        &[f64],
        &mut [f64],
        &KrylovParams,
    ) -> Result<KrylovInfo, KrylovError>;

    fn gm(
        a: &Csr,
        m: &dyn Preconditioner,
        b: &[f64],
        x: &mut [f64],
        p: &KrylovParams,
    ) -> Result<KrylovInfo, KrylovError> {
        gmres(a, m, b, x, p)
    }
    fn bi(
        a: &Csr,
        m: &dyn Preconditioner,
        b: &[f64],
        x: &mut [f64],
        p: &KrylovParams,
    ) -> Result<KrylovInfo, KrylovError> {
        bicgstab(a, m, b, x, p)
    }
    fn fgm(
        a: &Csr,
        m: &dyn Preconditioner,
        b: &[f64],
        x: &mut [f64],
        p: &KrylovParams,
    ) -> Result<KrylovInfo, KrylovError> {
        fgmres(a, m, b, x, p)
    }
    const SOLVERS: [(&str, Solver); 3] = [("gmres", gm), ("fgmres", fgm), ("bicgstab", bi)];

    #[test]
    fn random_systems_meet_the_residual_contract() {
        for (name, solve) in SOLVERS {
            for seed in 1..=4u64 {
                for &(n, scale) in &[(60usize, 1.0), (500, 1e3)] {
                    let a = random_dd(n, 7, scale, seed);
                    let mut rng = SplitMix64::new(seed ^ 0xABCD);
                    let x_true: Vec<f64> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
                    let mut b = vec![0.0; n];
                    a.apply(&x_true, &mut b);
                    let jac = JacobiPrecond::new(&a.diag()).unwrap();
                    let precs: [&dyn Preconditioner; 2] = [&IdentityPrecond, &jac];
                    for prec in precs {
                        let params = KrylovParams {
                            rel_tol: 1e-10,
                            restart: 20,
                            max_iters: 5000,
                            ..Default::default()
                        };
                        let mut x = vec![0.0; n];
                        let info = solve(&a, prec, &b, &mut x, &params)
                            .unwrap_or_else(|e| panic!("{name} seed {seed} n {n}: {e}"));
                        let rel = true_rel_residual(&a, &b, &x);
                        assert!(rel <= 1e-10, "{name}: recomputed residual {rel}");
                        assert!(
                            (rel - info.rel_residual).abs() <= 1e-12,
                            "{name}: reported {info:?}, true {rel}"
                        );
                        assert!(info.iterations > 0);
                        let err = x
                            .iter()
                            .zip(&x_true)
                            .map(|(p, q)| (p - q).abs())
                            .fold(0.0, f64::max);
                        assert!(err < 1e-6, "{name}: solution error {err}");
                    }
                }
            }
        }
    }

    #[test]
    fn jacobi_helps_on_badly_scaled_rows() {
        let n = 400;
        let a = random_dd(n, 7, 1e4, 11);
        let b: Vec<f64> = (0..n).map(|i| 1.0 + (i % 7) as f64).collect();
        let jac = JacobiPrecond::new(&a.diag()).unwrap();
        let params = KrylovParams {
            restart: 30,
            max_iters: 20_000,
            ..Default::default()
        };
        for (name, solve) in SOLVERS {
            let mut x0 = vec![0.0; n];
            let plain = solve(&a, &IdentityPrecond, &b, &mut x0, &params).unwrap();
            let mut x1 = vec![0.0; n];
            let pre = solve(&a, &jac, &b, &mut x1, &params).unwrap();
            assert!(
                pre.iterations * 2 < plain.iterations,
                "{name}: jacobi {pre:?}, plain {plain:?}"
            );
        }
    }

    /// Rotation by 90° in each 2×2 block: skew-symmetric, (r, A r) = 0 for every r.
    struct Rot(usize);
    impl LinearOperator for Rot {
        fn dim(&self) -> usize {
            2 * self.0
        }
        fn apply(&self, x: &[f64], y: &mut [f64]) {
            for k in 0..self.0 {
                y[2 * k] = x[2 * k + 1];
                y[2 * k + 1] = -x[2 * k];
            }
        }
    }

    #[test]
    fn no_convergence_is_an_error_with_the_last_residual() {
        // GMRES(1) stagnates completely on a skew-symmetric operator.
        let a = Rot(3);
        let b = vec![1.0, 0.0, 0.5, -2.0, 0.0, 1.0];
        let mut x = vec![0.0; 6];
        let params = KrylovParams {
            restart: 1,
            max_iters: 50,
            ..Default::default()
        };
        match gmres(&a, &IdentityPrecond, &b, &mut x, &params) {
            Err(KrylovError::NoConvergence {
                iterations,
                rel_residual,
            }) => {
                assert_eq!(iterations, 50);
                assert!((rel_residual - 1.0).abs() < 1e-12, "{rel_residual}");
            }
            other => panic!("expected NoConvergence, got {other:?}"),
        }
        // Too few iterations on a well-posed system: the reported residual is that of x.
        let a = random_dd(300, 7, 1e3, 5);
        let b = vec![1.0; 300];
        for (name, solve) in SOLVERS {
            let mut x = vec![0.0; 300];
            let params = KrylovParams {
                rel_tol: 1e-14,
                max_iters: 3,
                restart: 2,
                ..Default::default()
            };
            match solve(&a, &IdentityPrecond, &b, &mut x, &params) {
                Err(KrylovError::NoConvergence {
                    iterations,
                    rel_residual,
                }) => {
                    assert_eq!(iterations, 3, "{name}");
                    let rel = true_rel_residual(&a, &b, &x);
                    assert!(
                        (rel - rel_residual).abs() < 1e-12 && rel > 1e-14,
                        "{name}: {rel} vs {rel_residual}"
                    );
                }
                other => panic!("{name}: expected NoConvergence, got {other:?}"),
            }
        }
    }

    #[test]
    fn bicgstab_breaks_down_on_skew_operator_and_gmres_does_not() {
        let a = Rot(2);
        let b = vec![1.0, 0.0, 0.0, 3.0];
        let mut x = vec![0.0; 4];
        let err = bicgstab(&a, &IdentityPrecond, &b, &mut x, &KrylovParams::default()).unwrap_err();
        assert!(matches!(err, KrylovError::Breakdown { .. }), "{err:?}");
        assert!(!err.to_string().is_empty());
        let mut x = vec![0.0; 4];
        let info = gmres(&a, &IdentityPrecond, &b, &mut x, &KrylovParams::default()).unwrap();
        assert!(info.iterations <= 4);
        let mut ax = vec![0.0; 4];
        a.apply(&x, &mut ax);
        assert!(ax.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-12));
    }

    #[test]
    fn gmres_on_singular_operator_reports_breakdown() {
        // A = 0: nothing can reduce the residual.
        let a = FnOperator::new(3, |_x: &[f64], y: &mut [f64]| {
            y.iter_mut().for_each(|v| *v = 0.0)
        });
        let mut x = vec![0.0; 3];
        let err = gmres(
            &a,
            &IdentityPrecond,
            &[1.0, 2.0, 3.0],
            &mut x,
            &KrylovParams::default(),
        )
        .unwrap_err();
        assert!(matches!(err, KrylovError::Breakdown { .. }), "{err:?}");
    }

    #[test]
    fn non_finite_input_or_operator_gives_nonfinite() {
        let a = random_dd(40, 5, 1.0, 3);
        let mut b = vec![1.0; 40];
        b[17] = f64::NAN;
        for (name, solve) in SOLVERS {
            let mut x = vec![0.0; 40];
            assert_eq!(
                solve(&a, &IdentityPrecond, &b, &mut x, &KrylovParams::default()),
                Err(KrylovError::NonFinite),
                "{name}"
            );
            let mut x = vec![0.0; 40];
            x[3] = f64::INFINITY;
            assert_eq!(
                solve(
                    &a,
                    &IdentityPrecond,
                    &[1.0; 40],
                    &mut x,
                    &KrylovParams::default()
                ),
                Err(KrylovError::NonFinite),
                "{name}"
            );
        }
        let bad = FnOperator::new(5, |x: &[f64], y: &mut [f64]| {
            y.copy_from_slice(x);
            y[2] = f64::NAN;
        });
        let mut x = vec![0.0; 5];
        assert_eq!(
            gmres(
                &bad,
                &IdentityPrecond,
                &[1.0; 5],
                &mut x,
                &KrylovParams::default()
            ),
            Err(KrylovError::NonFinite)
        );
        let mut x = vec![0.0; 5];
        assert_eq!(
            bicgstab(
                &bad,
                &IdentityPrecond,
                &[1.0; 5],
                &mut x,
                &KrylovParams::default()
            ),
            Err(KrylovError::NonFinite)
        );
    }

    #[test]
    fn input_validation_and_trivial_cases() {
        let a = random_dd(10, 3, 1.0, 9);
        let mut x = vec![0.0; 9];
        assert!(matches!(
            gmres(
                &a,
                &IdentityPrecond,
                &[1.0; 10],
                &mut x,
                &KrylovParams::default()
            ),
            Err(KrylovError::DimensionMismatch {
                what: "solution x",
                expected: 10,
                got: 9
            })
        ));
        let mut x = vec![0.0; 10];
        assert!(matches!(
            bicgstab(
                &a,
                &IdentityPrecond,
                &[1.0; 11],
                &mut x,
                &KrylovParams::default()
            ),
            Err(KrylovError::DimensionMismatch {
                what: "right-hand side b",
                ..
            })
        ));
        let jac = JacobiPrecond::new(&[1.0; 4]).unwrap();
        assert!(matches!(
            gmres(&a, &jac, &[1.0; 10], &mut x, &KrylovParams::default()),
            Err(KrylovError::DimensionMismatch {
                what: "preconditioner",
                ..
            })
        ));
        for (params, field) in [
            (
                KrylovParams {
                    restart: 0,
                    ..Default::default()
                },
                "restart",
            ),
            (
                KrylovParams {
                    rel_tol: -1.0,
                    ..Default::default()
                },
                "rel_tol",
            ),
            (
                KrylovParams {
                    abs_tol: f64::NAN,
                    ..Default::default()
                },
                "abs_tol",
            ),
        ] {
            assert_eq!(
                gmres(&a, &IdentityPrecond, &[1.0; 10], &mut x, &params),
                Err(KrylovError::InvalidParameter { field })
            );
        }
        assert_eq!(
            JacobiPrecond::new(&[1.0, 0.0]).unwrap_err(),
            KrylovError::SingularDiagonal { index: 1 }
        );
        assert_eq!(
            JacobiPrecond::new(&[1.0, 2.0, f64::NAN]).unwrap_err(),
            KrylovError::SingularDiagonal { index: 2 }
        );
        // b = 0 gives x = 0 whatever the initial guess.
        for (_, solve) in SOLVERS {
            let mut x = vec![3.0; 10];
            let info = solve(
                &a,
                &IdentityPrecond,
                &[0.0; 10],
                &mut x,
                &KrylovParams::default(),
            )
            .unwrap();
            assert_eq!(
                info,
                KrylovInfo {
                    iterations: 0,
                    rel_residual: 0.0
                }
            );
            assert!(x.iter().all(|&v| v == 0.0));
        }
        // An exact initial guess takes no iteration.
        let x_true = vec![0.5; 10];
        let mut b = vec![0.0; 10];
        a.apply(&x_true, &mut b);
        let mut x = x_true.clone();
        assert_eq!(
            gmres(&a, &IdentityPrecond, &b, &mut x, &KrylovParams::default())
                .unwrap()
                .iterations,
            0
        );
    }

    #[test]
    fn abs_tol_stops_early() {
        let a = random_dd(200, 6, 10.0, 21);
        let b = vec![1.0; 200];
        let bnorm = (200f64).sqrt();
        for (name, solve) in SOLVERS {
            let params = KrylovParams {
                rel_tol: 0.0,
                abs_tol: 1e-3 * bnorm,
                ..Default::default()
            };
            let mut x = vec![0.0; 200];
            let info = solve(&a, &IdentityPrecond, &b, &mut x, &params).unwrap();
            let rel = true_rel_residual(&a, &b, &x);
            assert!(rel <= 1e-3 && rel > 1e-9, "{name}: {rel}");
            assert!((info.rel_residual - rel).abs() < 1e-12);
        }
    }

    #[test]
    fn long_vectors_take_the_parallel_path() {
        // 1-D reaction–diffusion with drift, n ≥ PAR_MIN: nonsymmetric tridiagonal.
        let n = PAR_MIN + 1234;
        let a = FnOperator::new(n, move |x: &[f64], y: &mut [f64]| {
            for i in 0..n {
                let l = if i > 0 { x[i - 1] } else { 0.0 };
                let r = if i + 1 < n { x[i + 1] } else { 0.0 };
                y[i] = 4.0 * x[i] - 1.3 * l - 0.7 * r;
            }
        });
        let b: Vec<f64> = (0..n).map(|i| ((i as f64) * 0.01).sin()).collect();
        let jac = JacobiPrecond::new(&vec![4.0; n]).unwrap();
        let precs: [&dyn Preconditioner; 2] = [&IdentityPrecond, &jac];
        for prec in precs {
            let mut x1 = vec![0.0; n];
            gmres(&a, prec, &b, &mut x1, &KrylovParams::default()).unwrap();
            let mut x2 = vec![0.0; n];
            bicgstab(&a, prec, &b, &mut x2, &KrylovParams::default()).unwrap();
            let mut ax = vec![0.0; n];
            for x in [&x1, &x2] {
                a.apply(x, &mut ax);
                let r = norm(&ax.iter().zip(&b).map(|(p, q)| p - q).collect::<Vec<_>>());
                assert!(r <= 1e-10 * norm(&b));
            }
        }
        // The chunked parallel reduction is the serial sum of the same chunk partials in order.
        let serial: f64 = b
            .chunks(CHUNK)
            .map(|c| c.iter().map(|v| v * v).sum::<f64>())
            .fold(0.0, |acc, p| acc + p);
        assert_eq!(dot(&b, &b).to_bits(), serial.to_bits());
        // ... and it is run on the rayon pool: the same value inside a one-thread pool.
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        assert_eq!(one.install(|| dot(&b, &b)).to_bits(), serial.to_bits());
    }

    #[test]
    fn fgmres_accepts_a_preconditioner_that_changes() {
        // A preconditioner that is a different (inexact) Jacobi sweep at every call: plain GMRES
        // assumes a fixed M and its update x += M⁻¹Vy is then inconsistent; FGMRES keeps z_j.
        use std::cell::Cell;
        struct Drifting<'a> {
            diag: &'a [f64],
            calls: Cell<usize>,
        }
        impl Preconditioner for Drifting<'_> {
            fn apply(&self, r: &[f64], z: &mut [f64]) {
                let c = self.calls.get();
                self.calls.set(c + 1);
                let f = 1.0 + 0.5 * ((c % 7) as f64 / 7.0);
                for ((zi, ri), di) in z.iter_mut().zip(r).zip(self.diag) {
                    *zi = f * ri / di;
                }
            }
        }
        let a = random_dd(300, 7, 10.0, 5);
        let b = vec![1.0; 300];
        let d = a.diag();
        let params = KrylovParams {
            rel_tol: 1e-10,
            restart: 10,
            ..Default::default()
        };
        let mut x = vec![0.0; 300];
        let pre = Drifting {
            diag: &d,
            calls: Cell::new(0),
        };
        let info = fgmres(&a, &pre, &b, &mut x, &params).unwrap();
        assert!(true_rel_residual(&a, &b, &x) <= 1e-10, "{info:?}");
    }

    #[test]
    fn error_is_std_error() {
        let e: Box<dyn std::error::Error> = Box::new(KrylovError::NoConvergence {
            iterations: 7,
            rel_residual: 0.5,
        });
        assert_eq!(
            e.to_string(),
            "Krylov solver did not converge in 7 iterations (relative residual 5.000e-1)"
        );
        assert!(e.source().is_none());
    }
}
