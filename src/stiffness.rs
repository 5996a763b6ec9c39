//! Normal bending stiffness κ_N(x) of stage two from the particles of stage one (paper §5).
//!
//! Two constructions, both evaluated pointwise on the stage-two grid:
//!
//! - **DDL**, discrete defect localisation (§5.1), [`Ddl`]:
//!   `κ_N(x) = M_N · min{ min_{i: n_i ≠ 6} |x − p_i|, a } + δκ_N`.
//!   κ_N = δκ_N at a defect, grows linearly with the distance to the nearest defect and saturates at
//!   `M_N a + δκ_N` one lattice spacing `a` away (the paper's `a = 4π/√3`,
//!   [`crate::potential::LATTICE_SPACING`]). Without defects κ_N ≡ `M_N a + δκ_N`.
//! - **VBS**, variational bending stiffness (§5.2), [`Vbs`]: the Gaussian RBF interpolant
//!   `g̃(x) = Σ_i w_i exp(−β |x − p_i|²)` of the particle values `g_i = g(p_i)`
//!   (`g = f(ρ) − |∇ρ|² − ½(Δρ)²`), with `g̃(p_i) = g_i`, i.e. `A w = g`,
//!   `A_ij = exp(−β |p_i − p_j|²)`, and (5.2)
//!   `κ_N(x) = M_N (g̃(x) − g̃_min) + δκ_N`, `g̃_min = min_Ω g̃`.
//!
//! δκ_N (default [`DEFAULT_DELTA`] = 10⁻⁴, as in the paper) keeps κ_N > 0: stage two divides by κ_N
//! (the `ω/κ_N` terms of (4.18)), so `delta > 0` is required.
//!
//! On the grid, VBS κ_N gets a floor, [`limit_neighbour_ratio`]: without it the clamp point of
//! `max(g̃ − g̃_min, 0)` is one cell with κ_N = δκ_N that loses its profile (tests/vbs.rs).
//!
//! Both types implement [`Stiffness`] (`kappa`, `kappa_many`); `kappa_many` is parallel (rayon).
//! A non-finite query point gives NaN (no panic). Positions are in the units of stage two.

use nalgebra::{DMatrix, DVector, SymmetricEigen};
use rayon::prelude::*;

/// δκ_N of the paper (§5.1): the floor added to κ_N so that the problem does not degenerate.
pub const DEFAULT_DELTA: f64 = 1e-4;

/// Largest accepted 2-norm condition number of the VBS interpolation matrix. Above it the weights
/// carry fewer than ~4 significant digits (relative error ≲ cond · 2⁻⁵²) and g̃ oscillates
/// wildly between the particles, which would make κ_N meaningless.
pub const VBS_MAX_CONDITION: f64 = 1e12;

/// Errors of the stiffness constructors; each names the offending parameter or input.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum StiffnessError {
    #[error("stiffness parameter `{name}` = {value}: {requirement}")]
    BadParameter {
        name: &'static str,
        value: f64,
        requirement: &'static str,
    },
    #[error("`{what}`: no points given")]
    Empty { what: &'static str },
    #[error("point {index} of `{what}` is not finite")]
    NonFinitePoint { what: &'static str, index: usize },
    #[error("value {index} of `g` is not finite")]
    NonFiniteValue { index: usize },
    #[error("`g` has {got} values but there are {expected} points")]
    LengthMismatch { expected: usize, got: usize },
    #[error(
        "VBS interpolation matrix is ill-conditioned for beta = {beta}: condition number {condition:e} \
         exceeds {limit:e} (particles too close for Gaussians this wide, or duplicate particles); \
         increase `beta`"
    )]
    IllConditioned {
        beta: f64,
        condition: f64,
        limit: f64,
    },
    #[error("VBS weights for beta = {beta} (condition number {condition:e}): {reason}")]
    SolveFailed {
        beta: f64,
        condition: f64,
        reason: &'static str,
    },
}

/// A pointwise bending stiffness κ_N(x).
pub trait Stiffness: Sync {
    /// κ_N at `x` (NaN for a non-finite `x`).
    fn kappa(&self, x: [f64; 3]) -> f64;

    /// κ_N at every point, in order, in parallel.
    fn kappa_many(&self, xs: &[[f64; 3]]) -> Vec<f64> {
        xs.par_iter().map(|&x| self.kappa(x)).collect()
    }
}

fn check_param(
    name: &'static str,
    value: f64,
    ok: bool,
    requirement: &'static str,
) -> Result<(), StiffnessError> {
    if value.is_finite() && ok {
        Ok(())
    } else {
        Err(StiffnessError::BadParameter {
            name,
            value,
            requirement,
        })
    }
}

fn check_points(what: &'static str, pts: &[[f64; 3]]) -> Result<(), StiffnessError> {
    match pts.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        Some(index) => Err(StiffnessError::NonFinitePoint { what, index }),
        None => Ok(()),
    }
}

#[inline]
fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

#[inline]
fn is_finite3(x: [f64; 3]) -> bool {
    x.iter().all(|v| v.is_finite())
}

// ---------------------------------------------------------------------------------------------
// DDL
// ---------------------------------------------------------------------------------------------

/// Discrete defect localisation: `κ_N(x) = M_N · min{ min_i |x − p_i|, a } + δκ_N` over the
/// defect positions `p_i`.
#[derive(Clone, Debug)]
pub struct Ddl {
    defects: Vec<[f64; 3]>,
    m_n: f64,
    a: f64,
    delta: f64,
    bins: Bins,
}

/// Uniform bins of side `side ≥ a` over the defects' bounding box, stored densely (CSR): since
/// κ_N saturates at distance `a`, only the defects in the 27 bins around a query point can
/// matter, which makes a query O(defects per bin) with no hashing. The side is `a` unless the
/// box would hold more than [`Bins::MAX`] bins; a larger side only adds candidates, each checked
/// by its true distance.
#[derive(Clone, Debug)]
struct Bins {
    side: f64,
    /// Bin coordinates of the box's first bin, and the box's size in bins.
    lo: [i64; 3],
    dims: [i64; 3],
    /// Defects of local bin b (x fastest): `ids[start[b]..start[b + 1]]`, ascending.
    start: Vec<u32>,
    ids: Vec<u32>,
}

impl Bins {
    const MAX: i64 = 1 << 21;

    #[inline]
    fn bin(p: [f64; 3], side: f64) -> [i64; 3] {
        // `as` saturates for huge quotients, and neighbouring bins use saturating arithmetic.
        p.map(|v| (v / side).floor() as i64)
    }

    fn new(points: &[[f64; 3]], a: f64) -> Self {
        let mut side = a;
        let (lo, dims) = loop {
            let keys = points.iter().map(|&p| Self::bin(p, side));
            let (lo, hi) = keys.fold(([i64::MAX; 3], [i64::MIN; 3]), |(lo, hi), c| {
                (
                    [0, 1, 2].map(|k| lo[k].min(c[k])),
                    [0, 1, 2].map(|k| hi[k].max(c[k])),
                )
            });
            if points.is_empty() {
                break ([0; 3], [0; 3]);
            }
            let dims = [0, 1, 2].map(|k| hi[k].saturating_sub(lo[k]).saturating_add(1));
            if dims
                .iter()
                .try_fold(1i64, |n, &d| n.checked_mul(d))
                .is_some_and(|n| n <= Self::MAX)
            {
                break (lo, dims);
            }
            side *= 2.0;
        };
        let nbins = (dims[0] * dims[1] * dims[2]) as usize;
        let local = |p: [f64; 3]| {
            let c = Self::bin(p, side);
            (((c[2] - lo[2]) * dims[1] + (c[1] - lo[1])) * dims[0] + (c[0] - lo[0])) as usize
        };
        let mut start = vec![0u32; nbins + 1];
        for &p in points {
            start[local(p) + 1] += 1;
        }
        for b in 0..nbins {
            start[b + 1] += start[b];
        }
        let mut next = start.clone();
        let mut ids = vec![0u32; points.len()];
        for (i, &p) in points.iter().enumerate() {
            let b = local(p);
            ids[next[b] as usize] = i as u32;
            next[b] += 1;
        }
        Bins {
            side,
            lo,
            dims,
            start,
            ids,
        }
    }

    /// Calls `f` with every point id in the 27 bins around `x` (finite).
    #[inline]
    fn for_each_near(&self, x: [f64; 3], mut f: impl FnMut(u32)) {
        let c = Self::bin(x, self.side);
        // Local coordinates of x's bin; a bin more than one away from the box sees nothing.
        let l = [0, 1, 2].map(|k| c[k].saturating_sub(self.lo[k]));
        if (0..3).any(|k| l[k] < -1 || l[k] > self.dims[k]) {
            return;
        }
        for dz in -1i64..=1 {
            let z = l[2] + dz;
            if z < 0 || z >= self.dims[2] {
                continue;
            }
            for dy in -1i64..=1 {
                let y = l[1] + dy;
                if y < 0 || y >= self.dims[1] {
                    continue;
                }
                let row = (z * self.dims[1] + y) * self.dims[0];
                let (x0, x1) = ((l[0] - 1).max(0), (l[0] + 1).min(self.dims[0] - 1));
                if x0 > x1 {
                    continue;
                }
                // Bins x0..=x1 of a row are contiguous in the CSR.
                let (s, e) = (
                    self.start[(row + x0) as usize] as usize,
                    self.start[(row + x1) as usize + 1] as usize,
                );
                self.ids[s..e].iter().for_each(|&i| f(i));
            }
        }
    }
}

impl Ddl {
    /// `defects`: positions of the defect particles (may be empty); `m_n ≥ 0`; `a > 0`;
    /// `delta > 0` (usually [`DEFAULT_DELTA`]).
    pub fn new(
        defects: Vec<[f64; 3]>,
        m_n: f64,
        a: f64,
        delta: f64,
    ) -> Result<Self, StiffnessError> {
        check_param("m_n", m_n, m_n >= 0.0, "must be finite and ≥ 0")?;
        check_param("a", a, a > 0.0, "must be finite and > 0")?;
        check_param("delta", delta, delta > 0.0, "must be finite and > 0")?;
        check_points("defects", &defects)?;
        if defects.len() > u32::MAX as usize {
            return Err(StiffnessError::BadParameter {
                name: "defects",
                value: defects.len() as f64,
                requirement: "too many defects",
            });
        }
        let bins = Bins::new(&defects, a);
        Ok(Ddl {
            defects,
            m_n,
            a,
            delta,
            bins,
        })
    }

    /// Distance from `x` to the nearest defect, capped at `a`.
    pub fn capped_distance(&self, x: [f64; 3]) -> f64 {
        if !is_finite3(x) {
            return f64::NAN;
        }
        let mut best2 = self.a * self.a;
        self.bins.for_each_near(x, |i| {
            best2 = best2.min(dist2(x, self.defects[i as usize]));
        });
        best2.sqrt().min(self.a)
    }

    /// `κ_N(x) = M_N · min{ min_i |x − p_i|, a } + δκ_N`.
    pub fn kappa(&self, x: [f64; 3]) -> f64 {
        self.m_n * self.capped_distance(x) + self.delta
    }

    /// κ_N at every point (parallel).
    pub fn kappa_many(&self, xs: &[[f64; 3]]) -> Vec<f64> {
        Stiffness::kappa_many(self, xs)
    }

    pub fn defects(&self) -> &[[f64; 3]] {
        &self.defects
    }
    pub fn m_n(&self) -> f64 {
        self.m_n
    }
    pub fn a(&self) -> f64 {
        self.a
    }
    pub fn delta(&self) -> f64 {
        self.delta
    }
    /// Largest value, `M_N a + δκ_N` (reached at distance ≥ a from every defect).
    pub fn kappa_max(&self) -> f64 {
        self.m_n * self.a + self.delta
    }
}

impl Stiffness for Ddl {
    fn kappa(&self, x: [f64; 3]) -> f64 {
        Ddl::kappa(self, x)
    }
}

// ---------------------------------------------------------------------------------------------
// VBS
// ---------------------------------------------------------------------------------------------

/// Variational bending stiffness: the Gaussian RBF interpolant g̃ of the particles' `g` and
/// `κ_N(x) = max{M_N (g̃(x) − g̃_min), 0} + δκ_N`.
///
/// `g̃_min` stands for the paper's `min_Ω g̃`: it is the minimum of g̃ over the sample points the
/// caller supplies (the grid cell centres of the interface band, where κ_N matters) together with
/// the particles themselves. A query point where g̃ falls below that sampled minimum gets
/// κ_N = δκ_N (the clamp), never less.
#[derive(Clone, Debug)]
pub struct Vbs {
    points: Vec<[f64; 3]>,
    weights: Vec<f64>,
    /// Gaussian shape parameter β (> 0).
    pub beta: f64,
    pub m_n: f64,
    pub delta: f64,
    /// `g̃_min` (see the type doc).
    pub g_min: f64,
    /// 2-norm condition number `λ_max / λ_min` of the interpolation matrix `A` (symmetric);
    /// `∞` if `λ_min ≤ 0` numerically.
    pub condition: f64,
    /// `max_i |g̃(p_i) − g_i| / max_i |g_i|` (absolute if all `g_i = 0`) after the solve.
    pub residual: f64,
    /// True if the Cholesky factorisation failed and the weights come from LU.
    pub used_lu: bool,
}

impl Vbs {
    /// Interpolant through `(points[i], g[i])` with Gaussians `exp(−β r²)`, and
    /// `κ_N = M_N (g̃ − g̃_min) + δκ_N` with `g̃_min` the minimum of g̃ over `g_min_over` and the
    /// particles (pass the cell centres of the interface band: the paper's min over Ω).
    ///
    /// Errors: empty or non-finite input, `beta ≤ 0`, `m_n < 0`, `delta ≤ 0`, a condition number
    /// above [`VBS_MAX_CONDITION`] ([`StiffnessError::IllConditioned`], naming `beta`), or a
    /// failed / non-finite solve ([`StiffnessError::SolveFailed`]).
    pub fn new(
        points: Vec<[f64; 3]>,
        g: Vec<f64>,
        beta: f64,
        m_n: f64,
        delta: f64,
        g_min_over: &[[f64; 3]],
    ) -> Result<Self, StiffnessError> {
        check_param("beta", beta, beta > 0.0, "must be finite and > 0")?;
        check_param("m_n", m_n, m_n >= 0.0, "must be finite and ≥ 0")?;
        check_param("delta", delta, delta > 0.0, "must be finite and > 0")?;
        if points.is_empty() {
            return Err(StiffnessError::Empty { what: "points" });
        }
        if g.len() != points.len() {
            return Err(StiffnessError::LengthMismatch {
                expected: points.len(),
                got: g.len(),
            });
        }
        check_points("points", &points)?;
        check_points("g_min_over", g_min_over)?;
        if let Some(index) = g.iter().position(|v| !v.is_finite()) {
            return Err(StiffnessError::NonFiniteValue { index });
        }

        let n = points.len();
        let a = DMatrix::from_fn(n, n, |i, j| {
            if i == j {
                1.0
            } else {
                (-beta * dist2(points[i], points[j])).exp()
            }
        });

        // Condition number from the spectrum of the symmetric matrix (exact 2-norm condition).
        let condition = match SymmetricEigen::try_new(a.clone(), f64::EPSILON, 1000 + 100 * n) {
            Some(eig) => {
                let lmax = eig.eigenvalues.max();
                let lmin = eig.eigenvalues.min();
                if lmin > 0.0 && lmax.is_finite() {
                    lmax / lmin
                } else {
                    f64::INFINITY
                }
            }
            None => {
                return Err(StiffnessError::SolveFailed {
                    beta,
                    condition: f64::NAN,
                    reason: "the eigenvalue iteration for the condition number did not converge",
                })
            }
        };
        if condition > VBS_MAX_CONDITION {
            return Err(StiffnessError::IllConditioned {
                beta,
                condition,
                limit: VBS_MAX_CONDITION,
            });
        }

        let rhs = DVector::from_vec(g.clone());
        let finite = |w: &DVector<f64>| w.iter().all(|v| v.is_finite());
        // SPD for distinct points: Cholesky first; LU with partial pivoting if round-off breaks
        // positive definiteness.
        let (w, used_lu) = match a.clone().cholesky().map(|c| c.solve(&rhs)) {
            Some(w) if finite(&w) => (w, false),
            _ => match a.clone().lu().solve(&rhs) {
                Some(w) if finite(&w) => (w, true),
                Some(_) => {
                    return Err(StiffnessError::SolveFailed {
                        beta,
                        condition,
                        reason: "the weights are not finite",
                    })
                }
                None => {
                    return Err(StiffnessError::SolveFailed {
                        beta,
                        condition,
                        reason: "Cholesky and LU factorisations both failed (singular matrix)",
                    })
                }
            },
        };
        let weights: Vec<f64> = w.iter().copied().collect();

        let mut vbs = Vbs {
            points,
            weights,
            beta,
            m_n,
            delta,
            g_min: f64::INFINITY,
            condition,
            residual: 0.0,
            used_lu,
        };

        let at_particles: Vec<f64> = vbs.points.par_iter().map(|&p| vbs.g_tilde(p)).collect();
        let scale = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let max_err = at_particles
            .iter()
            .zip(&g)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        vbs.residual = if scale > 0.0 {
            max_err / scale
        } else {
            max_err
        };

        let sampled = g_min_over
            .par_iter()
            .map(|&x| vbs.g_tilde(x))
            .reduce(|| f64::INFINITY, f64::min);
        let g_min = at_particles.iter().copied().fold(sampled, f64::min);
        if !g_min.is_finite() {
            return Err(StiffnessError::SolveFailed {
                beta,
                condition,
                reason: "g̃ is not finite at the sample points",
            });
        }
        vbs.g_min = g_min;
        Ok(vbs)
    }

    /// The interpolant `g̃(x) = Σ_i w_i exp(−β |x − p_i|²)` (NaN for a non-finite `x`).
    pub fn g_tilde(&self, x: [f64; 3]) -> f64 {
        if !is_finite3(x) {
            return f64::NAN;
        }
        // Exact sum over all particles (no cut-off): the weights of a moderately conditioned
        // system can be large, so truncating small Gaussians is not safe without a bound on |w|.
        self.points
            .iter()
            .zip(&self.weights)
            .map(|(&p, &w)| w * (-self.beta * dist2(x, p)).exp())
            .sum()
    }

    /// `κ_N(x) = max{M_N (g̃(x) − g̃_min), 0} + δκ_N`.
    pub fn kappa(&self, x: [f64; 3]) -> f64 {
        let g = self.g_tilde(x);
        if g.is_nan() {
            return f64::NAN;
        }
        self.m_n * (g - self.g_min).max(0.0) + self.delta
    }

    /// κ_N at every point (parallel).
    pub fn kappa_many(&self, xs: &[[f64; 3]]) -> Vec<f64> {
        Stiffness::kappa_many(self, xs)
    }

    pub fn points(&self) -> &[[f64; 3]] {
        &self.points
    }
    /// The RBF weights `w = A⁻¹ g`.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
}

impl Stiffness for Vbs {
    fn kappa(&self, x: [f64; 3]) -> f64 {
        Vbs::kappa(self, x)
    }
}

// ---------------------------------------------------------------------------------------------
// Grid floor
// ---------------------------------------------------------------------------------------------

/// Largest ratio between κ_N of a face neighbour and κ_N of a cell that [`limit_neighbour_ratio`]
/// leaves. At cell s the double well enters the discrete F_H = Σ κ_N w²/(2κ) only through w_s,
/// weighted by κ_N(s)ℓ_s², ℓ_s = 6κ/h² + G''/κ ≥ 5κ/h² for h ≤ κ (G'' ≥ −1), while the
/// neighbours' w pull on φ_s with (κ/h²)² Σ_nb κ_N(nb) ≤ 6κ² max_nb κ_N/h⁴. The cell's
/// own weight is the larger when κ_N(s) ≥ (6/25) max_nb κ_N, i.e. a ratio ≤ 25/6; below it
/// φ_s follows its neighbours instead of its profile and can leave [0, 1] even with σ ≡ 0
/// (docs/model.md, profile stability and δκ_N).
pub const NEIGHBOUR_RATIO: f64 = 4.0;

/// Raises κ_N on the grid until no cell is below 1/`ratio` of a face neighbour: the smallest
/// field ≥ `kn` with that property, κ_N(i) = max_j κ_N(j) ratio^(−d(i, j)), d the face-step
/// distance. Returns the number of cells raised. Cells already within the ratio keep their value
/// bitwise. `ratio` ≥ 1.
pub fn limit_neighbour_ratio(
    grid: &crate::diffuse::grid::Grid,
    kn: &mut [f64],
    ratio: f64,
) -> usize {
    limit_neighbour_ratio_passes(grid, kn, ratio).0
}

/// Raises κ_N at cell i to 1/ratio of its stiffest face neighbour if it is below; true if raised.
fn raise_to_neighbours(
    grid: &crate::diffuse::grid::Grid,
    kn: &mut [f64],
    i: usize,
    ratio: f64,
) -> bool {
    let mx = grid
        .face_neighbours(i)
        .iter()
        .flatten()
        .map(|&j| kn[j])
        .fold(f64::NEG_INFINITY, f64::max);
    if kn[i] * ratio < mx {
        kn[i] = mx / ratio;
        true
    } else {
        false
    }
}

/// [`limit_neighbour_ratio`] and the number of sweeps it took. Sweeps alternate forward and
/// backward, so a value travels either way in one pass; the fixed point (the least one, each
/// raised value mx/ratio from the final field) is the same as with one-way sweeps.
pub fn limit_neighbour_ratio_passes(
    grid: &crate::diffuse::grid::Grid,
    kn: &mut [f64],
    ratio: f64,
) -> (usize, usize) {
    assert!(ratio >= 1.0 && kn.len() == grid.len());
    let mut raised = vec![false; kn.len()];
    let n = kn.len();
    for pass in 0.. {
        let mut changed = false;
        for t in 0..n {
            let i = if pass % 2 == 0 { t } else { n - 1 - t };
            if raise_to_neighbours(grid, kn, i, ratio) {
                raised[i] = true;
                changed = true;
            }
        }
        if !changed {
            return (raised.iter().filter(|&&r| r).count(), pass + 1);
        }
    }
    unreachable!()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * (1.0 + b.abs())
    }

    #[test]
    fn lattice_spacing_is_4pi_over_sqrt3() {
        assert!(close(
            crate::potential::LATTICE_SPACING,
            4.0 * std::f64::consts::PI / 3f64.sqrt(),
            1e-15
        ));
    }

    #[test]
    fn ddl_hand_values() {
        let (m_n, a, delta) = (120.0, 7.0, 1e-4);
        let ddl = Ddl::new(vec![[1.0, 2.0, 3.0], [30.0, 0.0, 0.0]], m_n, a, delta).unwrap();
        // At a defect: δ.
        assert!(close(ddl.kappa([1.0, 2.0, 3.0]), delta, 1e-15));
        assert!(close(ddl.kappa([30.0, 0.0, 0.0]), delta, 1e-15));
        // At distance d < a: M_N d + δ (d = 2.5 along an arbitrary direction).
        let u = [2.0 / 3.0, -1.0 / 3.0, 2.0 / 3.0];
        let x = [1.0 + 2.5 * u[0], 2.0 + 2.5 * u[1], 3.0 + 2.5 * u[2]];
        assert!(close(ddl.kappa(x), m_n * 2.5 + delta, 1e-13));
        // Far from every defect: M_N a + δ.
        assert!(close(ddl.kappa([15.0, -20.0, 0.0]), m_n * a + delta, 1e-15));
        assert!(close(ddl.kappa([1e9, 0.0, 0.0]), ddl.kappa_max(), 1e-15));
        // No defects: constant M_N a + δ.
        let none = Ddl::new(vec![], m_n, a, delta).unwrap();
        assert_eq!(none.kappa([0.0; 3]), m_n * a + delta);
        // Non-finite query: NaN, no panic.
        assert!(ddl.kappa([f64::NAN, 0.0, 0.0]).is_nan());
        assert!(ddl.kappa([f64::INFINITY, 0.0, 0.0]).is_nan());
    }

    #[test]
    fn ddl_bins_agree_with_brute_force() {
        let mut rng = SplitMix64::new(7);
        let defects: Vec<[f64; 3]> = (0..300)
            .map(|_| [0; 3].map(|_| rng.range(-20.0, 20.0)))
            .collect();
        let ddl = Ddl::new(
            defects.clone(),
            3.0,
            crate::potential::LATTICE_SPACING,
            DEFAULT_DELTA,
        )
        .unwrap();
        let xs: Vec<[f64; 3]> = (0..2000)
            .map(|_| [0; 3].map(|_| rng.range(-25.0, 25.0)))
            .collect();
        let fast = ddl.kappa_many(&xs);
        for (x, k) in xs.iter().zip(&fast) {
            let d = defects
                .iter()
                .map(|&p| dist2(*x, p).sqrt())
                .fold(f64::INFINITY, f64::min)
                .min(crate::potential::LATTICE_SPACING);
            assert!(close(*k, 3.0 * d + DEFAULT_DELTA, 1e-14), "{k} vs {d}");
        }
    }

    #[test]
    fn ddl_bins_widen_for_spread_defects() {
        // Defect clusters far apart (the bins of side a would number more than Bins::MAX) and at
        // huge coordinates: the wider bins still give the brute-force distance.
        let mut rng = SplitMix64::new(11);
        let a = 0.5;
        for far in [1e6, 1e300] {
            let centres = [[-far, 0.0, 0.0], [far, 0.0, 3.0], [0.0, far, -far]];
            let defects: Vec<[f64; 3]> = (0..90)
                .map(|i| {
                    let c = centres[i % 3];
                    [0, 1, 2].map(|k| c[k] + rng.range(-2.0, 2.0))
                })
                .collect();
            let ddl = Ddl::new(defects.clone(), 1.0, a, DEFAULT_DELTA).unwrap();
            assert!(ddl.bins.side > a, "{far}: side {}", ddl.bins.side);
            for i in 0..600 {
                let c = centres[i % 3];
                let x = [0, 1, 2].map(|k| c[k] + rng.range(-3.0, 3.0));
                let d = defects
                    .iter()
                    .map(|&p| dist2(x, p).sqrt())
                    .fold(f64::INFINITY, f64::min)
                    .min(a);
                assert_eq!(ddl.capped_distance(x), d, "{far}: {x:?}");
            }
            assert_eq!(ddl.capped_distance([0.0; 3]), a);
        }
    }

    #[test]
    fn ddl_rejects_bad_parameters() {
        let bad = |r: Result<Ddl, StiffnessError>, name: &str| match r {
            Err(StiffnessError::BadParameter { name: n, .. }) => assert_eq!(n, name),
            other => panic!("expected BadParameter({name}), got {other:?}"),
        };
        bad(Ddl::new(vec![], 1.0, 0.0, 1e-4), "a");
        bad(Ddl::new(vec![], -1.0, 1.0, 1e-4), "m_n");
        bad(Ddl::new(vec![], 1.0, 1.0, 0.0), "delta");
        bad(Ddl::new(vec![], 1.0, f64::NAN, 1e-4), "a");
        assert_eq!(
            Ddl::new(vec![[0.0; 3], [f64::NAN, 0.0, 0.0]], 1.0, 1.0, 1e-4).unwrap_err(),
            StiffnessError::NonFinitePoint {
                what: "defects",
                index: 1
            }
        );
    }

    fn sphere_points(n: usize, r: f64) -> Vec<[f64; 3]> {
        // Fibonacci sphere: distinct, roughly uniform.
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let s = (1.0 - z * z).sqrt();
                let t = golden * i as f64;
                [r * s * t.cos(), r * s * t.sin(), r * z]
            })
            .collect()
    }

    #[test]
    fn vbs_interpolates_at_particles() {
        // Paper-like setting (Fig 7.6: β = 0.03, 32 particles on R = 11.5).
        let pts = sphere_points(32, 11.5);
        let g: Vec<f64> = pts
            .iter()
            .map(|p| 0.3 * p[2] / 11.5 - 0.1 * (p[0] / 11.5).powi(2))
            .collect();
        let samples = sphere_points(500, 11.5);
        let vbs = Vbs::new(pts.clone(), g.clone(), 0.03, 300.0, 1e-4, &samples).unwrap();
        assert!(vbs.condition.is_finite() && vbs.condition >= 1.0);
        assert!(vbs.residual <= 1e-10, "residual {}", vbs.residual);
        let gmax = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (p, gi) in pts.iter().zip(&g) {
            assert!((vbs.g_tilde(*p) - gi).abs() <= 1e-10 * gmax);
        }
        // κ_N ≥ δ everywhere sampled, = δ at the minimiser, = M_N (g_i − g̃_min) + δ at particles.
        let ks = vbs.kappa_many(&samples);
        let kp = vbs.kappa_many(&pts);
        assert!(ks.iter().chain(&kp).all(|&k| k >= 1e-4));
        let kmin = ks.iter().chain(&kp).copied().fold(f64::INFINITY, f64::min);
        assert!(close(kmin, 1e-4, 1e-9), "{kmin}");
        for (p, gi) in pts.iter().zip(&g) {
            assert!(close(vbs.kappa(*p), 300.0 * (gi - vbs.g_min) + 1e-4, 1e-8));
        }
        // Clamp: a point outside the sampled set where g̃ is below g̃_min still gets δ.
        // Clamp: with g̃_min raised above every g_i, every particle falls below it and gets δ.
        let shifted = Vbs {
            g_min: gmax + 1.0,
            ..vbs.clone()
        };
        assert!(pts.iter().all(|&p| shifted.kappa(p) == 1e-4));
        assert!(vbs.kappa([f64::NAN; 3]).is_nan());
    }

    #[test]
    fn vbs_two_points_hand_computed() {
        let (beta, d) = (0.06_f64, 3.0_f64);
        let e = (-beta * d * d).exp();
        let (g1, g2) = (0.7, -0.2);
        let vbs = Vbs::new(
            vec![[0.0; 3], [d, 0.0, 0.0]],
            vec![g1, g2],
            beta,
            3.0,
            1e-4,
            &[],
        )
        .unwrap();
        // w = A⁻¹ g with A = [[1, e], [e, 1]], A⁻¹ = [[1, −e], [−e, 1]] / (1 − e²).
        let w1 = (g1 - e * g2) / (1.0 - e * e);
        let w2 = (g2 - e * g1) / (1.0 - e * e);
        assert!(close(vbs.weights()[0], w1, 1e-13));
        assert!(close(vbs.weights()[1], w2, 1e-13));
        // Eigenvalues 1 ± e.
        assert!(close(vbs.condition, (1.0 + e) / (1.0 - e), 1e-12));
        assert!(!vbs.used_lu);
        // No samples: g̃_min is the smaller particle value.
        assert!(close(vbs.g_min, g2, 1e-13));
        assert!(close(vbs.kappa([d, 0.0, 0.0]), 1e-4, 1e-9));
        // Midpoint value by hand.
        let mid = (w1 + w2) * (-beta * d * d / 4.0).exp();
        assert!(close(vbs.g_tilde([d / 2.0, 0.0, 0.0]), mid, 1e-13));
    }

    #[test]
    fn vbs_tiny_beta_is_a_typed_error() {
        // e = exp(−β d²) ≈ 1 − 1e-14: condition ≈ 2e14 > limit.
        for beta in [1e-14, 1e-20, 1e-300] {
            let r = Vbs::new(
                vec![[0.0; 3], [1.0, 0.0, 0.0]],
                vec![1.0, 2.0],
                beta,
                1.0,
                1e-4,
                &[],
            );
            match r {
                Err(StiffnessError::IllConditioned {
                    beta: b, condition, ..
                }) => {
                    assert_eq!(b, beta);
                    assert!(condition > VBS_MAX_CONDITION);
                    let msg = r.unwrap_err().to_string();
                    assert!(msg.contains("beta"), "{msg}");
                }
                other => panic!("beta {beta}: expected IllConditioned, got {other:?}"),
            }
        }
        // Duplicate particles: singular, typed error too.
        let r = Vbs::new(
            vec![[1.0; 3], [1.0; 3]],
            vec![1.0, 2.0],
            0.06,
            1.0,
            1e-4,
            &[],
        );
        assert!(matches!(r, Err(StiffnessError::IllConditioned { .. })));
    }

    #[test]
    fn neighbour_floor_hand_values() {
        let line = |v: &[f64]| {
            let g = crate::diffuse::grid::Grid::new([v.len(), 1, 1], 1.0, [0.0; 3]).unwrap();
            let mut k = v.to_vec();
            let n = limit_neighbour_ratio(&g, &mut k, 4.0);
            (k, n)
        };
        // One soft cell: raised to 1/4 of its stiffest neighbour, the others bitwise as they were.
        let (k, n) = line(&[1.0, 1e-4, 2.0, 1.0]);
        assert_eq!((k, n), (vec![1.0, 0.5, 2.0, 1.0], 1));
        // A soft run: the fixed point max_j κ_j 4^(−d), not one pass.
        let (k, n) = line(&[16.0, 1e-9, 1e-9, 1e-9, 1e-9]);
        assert_eq!((k, n), (vec![16.0, 4.0, 1.0, 0.25, 0.0625], 4));
        // Within the ratio: nothing changes.
        let (k, n) = line(&[1.0, 0.25, 1.0]);
        assert_eq!((k, n), (vec![1.0, 0.25, 1.0], 0));
        // 3-D: the neighbours along y and z count too.
        let g = crate::diffuse::grid::Grid::new([3, 3, 3], 1.0, [0.0; 3]).unwrap();
        let mut k = vec![1.0; 27];
        let c = g.idx(1, 1, 1);
        k[c] = 1e-4;
        k[g.idx(1, 1, 2)] = 8.0;
        // The soft centre and the four in-plane neighbours of the stiff cell (1 < 8/4) rise to 2.
        assert_eq!(limit_neighbour_ratio(&g, &mut k, 4.0), 5);
        assert_eq!(k[c], 2.0);
        for (i, j) in [(0, 1), (2, 1), (1, 0), (1, 2)] {
            assert_eq!(k[g.idx(i, j, 2)], 2.0);
        }
    }

    /// The pre-fix floor: forward sweeps only (values move one cell per pass to lower indices).
    fn one_way_floor(g: &crate::diffuse::grid::Grid, kn: &mut [f64], ratio: f64) -> (usize, usize) {
        let mut raised = vec![false; kn.len()];
        for pass in 1.. {
            let mut changed = false;
            for (i, r) in raised.iter_mut().enumerate() {
                if super::raise_to_neighbours(g, kn, i, ratio) {
                    *r = true;
                    changed = true;
                }
            }
            if !changed {
                return (raised.iter().filter(|&&r| r).count(), pass);
            }
        }
        unreachable!()
    }

    #[test]
    fn alternating_floor_is_bitwise_the_one_way_floor_in_fewer_passes() {
        let g = crate::diffuse::grid::Grid::new([23, 17, 11], 1.0, [0.0; 3]).unwrap();
        let mut rng = SplitMix64::new(11);
        for _ in 0..3 {
            // Log-uniform over 8 decades: most cells get raised, over long runs.
            let k0: Vec<f64> = (0..g.len())
                .map(|_| 10f64.powf(rng.range(-8.0, 0.0)))
                .collect();
            let (mut a, mut b) = (k0.clone(), k0.clone());
            let (na, pa) = one_way_floor(&g, &mut a, NEIGHBOUR_RATIO);
            let (nb, pb) = limit_neighbour_ratio_passes(&g, &mut b, NEIGHBOUR_RATIO);
            assert_eq!(na, nb);
            assert!(na > g.len() / 2, "{na}");
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
            assert!(pb <= pa, "{pb} > {pa}");
        }
        // A soft run below a stiff last cell: one-way needs a pass per cell, alternating three.
        let line = crate::diffuse::grid::Grid::new([40, 1, 1], 1.0, [0.0; 3]).unwrap();
        let mut k0 = vec![1e-300; 40];
        k0[39] = 1.0;
        let (mut a, mut b) = (k0.clone(), k0);
        assert_eq!(one_way_floor(&line, &mut a, 4.0), (39, 40));
        assert_eq!(limit_neighbour_ratio_passes(&line, &mut b, 4.0), (39, 3));
        assert_eq!(a, b);
    }

    #[test]
    fn vbs_rejects_bad_input() {
        let p = vec![[0.0; 3], [1.0, 0.0, 0.0]];
        assert!(matches!(
            Vbs::new(p.clone(), vec![1.0], 0.1, 1.0, 1e-4, &[]),
            Err(StiffnessError::LengthMismatch {
                expected: 2,
                got: 1
            })
        ));
        assert!(matches!(
            Vbs::new(vec![], vec![], 0.1, 1.0, 1e-4, &[]),
            Err(StiffnessError::Empty { .. })
        ));
        assert!(matches!(
            Vbs::new(p.clone(), vec![1.0, f64::NAN], 0.1, 1.0, 1e-4, &[]),
            Err(StiffnessError::NonFiniteValue { index: 1 })
        ));
        assert!(matches!(
            Vbs::new(p.clone(), vec![1.0, 1.0], 0.0, 1.0, 1e-4, &[]),
            Err(StiffnessError::BadParameter { name: "beta", .. })
        ));
        assert!(matches!(
            Vbs::new(p, vec![1.0, 1.0], 0.1, 1.0, 1e-4, &[[f64::INFINITY; 3]]),
            Err(StiffnessError::NonFinitePoint {
                what: "g_min_over",
                index: 0
            })
        ));
    }
}
