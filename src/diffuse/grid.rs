//! Uniform cell-centred grid over a box and its finite-volume operators.
//!
//! # Unknowns and layout
//! The box `[origin, origin + n·h]` (per axis) is cut into `n[0]·n[1]·n[2]` cubic cells of side
//! `h`. A field is one value per cell, stored at the cell centre
//! `origin + (i + ½, j + ½, k + ½)·h`, in a flat slice with **x fastest**:
//! `index = i + n[0]·(j + n[1]·k)`. A z-slab (fixed `k`) is therefore contiguous, which is the unit
//! of parallel work (rayon) in every operator.
//!
//! # Boundary condition
//! Zero flux on the whole box boundary, imposed by mirrored ghost cells (`u_ghost = u_inside`): the
//! discrete normal gradient on a wall face is exactly zero. The operators are the conservative
//! finite-volume scheme `(∇·(a∇u))_P = h⁻² Σ_faces a_f (u_Q − u_P)` over the (up to six) interior
//! faces of cell P; for constant `a` this is the standard 7-point Laplacian with Neumann walls.
//! Each face flux is computed bitwise identically (with opposite sign) by both of its cells, so
//! `Σ_P (∇·(a∇u))_P = 0` up to the round-off of the final summation, and the matrix is symmetric
//! (negative semi-definite for `a ≥ 0`): mass is conserved by any scheme built on it.
//!
//! # Face coefficient
//! The face coefficient is the **harmonic mean** `a_f = 2 a_P a_Q / (a_P + a_Q)` by default
//! ([`FaceMean::Harmonic`]): it is the exact effective coefficient of two half cells in series
//! (flux continuity across the face), it is second-order accurate for smooth `a` like the arithmetic
//! mean, and it vanishes when either side vanishes, so a degenerate coefficient such as the
//! interface density `e_κ + ξ` (≈ 10⁻⁶ away from the layer) does not leak flux out of the layer
//! through a face next to a large value. [`FaceMean::Arithmetic`] is available for comparison.
//! Coefficients are expected to be `≥ 0`; a face with `a_P + a_Q ≤ 0` gets `a_f = 0`.

use rayon::prelude::*;
use std::fmt;

/// Errors of grid construction and grid operators; each names the offending field or axis.
#[derive(Clone, Debug, PartialEq)]
pub enum GridError {
    /// A parameter (`"h"`, `"origin"`, `"lo"`, `"hi"`) is NaN or infinite.
    NonFinite { field: &'static str },
    /// A parameter (`"h"`) is zero or negative.
    NonPositive { field: &'static str },
    /// `hi ≤ lo` on `axis`.
    EmptyBox { axis: usize },
    /// A cell count (`"n"`) is zero on `axis`.
    ZeroCells { axis: usize },
    /// The box length on `axis` is not an integer multiple of `h` (relative tolerance 1e-9).
    Incommensurate { axis: usize, length: f64, h: f64 },
    /// The total number of cells overflows `usize` (or the per-axis count would).
    TooLarge,
    /// A field slice has the wrong length.
    LengthMismatch {
        field: &'static str,
        expected: usize,
        got: usize,
    },
}

impl fmt::Display for GridError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GridError::NonFinite { field } => write!(f, "grid parameter `{field}` is not finite"),
            GridError::NonPositive { field } => write!(f, "grid parameter `{field}` must be > 0"),
            GridError::EmptyBox { axis } => write!(f, "box is empty along axis {axis} (hi ≤ lo)"),
            GridError::ZeroCells { axis } => write!(f, "grid parameter `n` is 0 on axis {axis}"),
            GridError::Incommensurate { axis, length, h } => write!(
                f,
                "box length {length} on axis {axis} is not a multiple of the spacing h = {h}"
            ),
            GridError::TooLarge => write!(f, "grid has too many cells"),
            GridError::LengthMismatch {
                field,
                expected,
                got,
            } => write!(
                f,
                "field `{field}` has length {got}, the grid has {expected} cells"
            ),
        }
    }
}

impl std::error::Error for GridError {}

/// How the coefficient of [`Grid::div_a_grad_with`] is averaged onto a face.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum FaceMean {
    /// `2 a_P a_Q / (a_P + a_Q)` (default; see the module doc).
    #[default]
    Harmonic,
    /// `(a_P + a_Q) / 2`.
    Arithmetic,
}

impl FaceMean {
    #[inline(always)]
    pub(crate) fn eval(self, ap: f64, aq: f64) -> f64 {
        // Both formulas are symmetric in (ap, aq) bitwise (IEEE + and × commute), which the
        // exact antisymmetry of face fluxes relies on.
        match self {
            FaceMean::Harmonic => {
                let s = ap + aq;
                if s > 0.0 {
                    2.0 * ap * aq / s
                } else {
                    0.0
                }
            }
            FaceMean::Arithmetic => 0.5 * (ap + aq),
        }
    }
}

/// The chunk of [`Grid::integrate`]'s fixed summation order.
const INTEGRATE_CHUNK: usize = 4096;

/// Uniform cell-centred grid: `n` cells per axis of side `h`, lower box corner `origin`.
/// See the module doc for the layout (x fastest) and the boundary condition.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub n: [usize; 3],
    pub h: f64,
    pub origin: [f64; 3],
}

impl Grid {
    /// A validated grid of `n` cells of side `h` with lower corner `origin`.
    pub fn new(n: [usize; 3], h: f64, origin: [f64; 3]) -> Result<Self, GridError> {
        let g = Grid { n, h, origin };
        g.validate()?;
        Ok(g)
    }

    /// The grid of spacing `h` covering the box `[lo, hi]` exactly; every box length must be an
    /// integer multiple of `h` (to a relative 1e-9), so that the walls are cell faces.
    pub fn from_box(lo: [f64; 3], hi: [f64; 3], h: f64) -> Result<Self, GridError> {
        if !h.is_finite() {
            return Err(GridError::NonFinite { field: "h" });
        }
        if h <= 0.0 {
            return Err(GridError::NonPositive { field: "h" });
        }
        let mut n = [0usize; 3];
        for axis in 0..3 {
            if !lo[axis].is_finite() {
                return Err(GridError::NonFinite { field: "lo" });
            }
            if !hi[axis].is_finite() {
                return Err(GridError::NonFinite { field: "hi" });
            }
            let length = hi[axis] - lo[axis];
            if length <= 0.0 {
                return Err(GridError::EmptyBox { axis });
            }
            let cells = (length / h).round();
            if !(cells.is_finite() && cells < 1e15) {
                return Err(GridError::TooLarge);
            }
            if cells < 1.0 || (cells * h - length).abs() > 1e-9 * length {
                return Err(GridError::Incommensurate { axis, length, h });
            }
            n[axis] = cells as usize;
        }
        Grid::new(n, h, lo)
    }

    /// Checks the invariants (`h` finite and > 0, `origin` finite, `n` non-zero, no overflow).
    /// Every operator calls it, since the fields are public.
    pub fn validate(&self) -> Result<(), GridError> {
        if !self.h.is_finite() {
            return Err(GridError::NonFinite { field: "h" });
        }
        if self.h <= 0.0 {
            return Err(GridError::NonPositive { field: "h" });
        }
        if self.origin.iter().any(|v| !v.is_finite()) {
            return Err(GridError::NonFinite { field: "origin" });
        }
        for axis in 0..3 {
            if self.n[axis] == 0 {
                return Err(GridError::ZeroCells { axis });
            }
            let top = self.origin[axis] + self.n[axis] as f64 * self.h;
            if !top.is_finite() {
                return Err(GridError::NonFinite { field: "origin" });
            }
        }
        // Room for the padded lattice of the isosurface extractor as well: (n + 2)³ < usize::MAX.
        let mut total: usize = 1;
        for &m in &self.n {
            total = total
                .checked_mul(m.checked_add(2).ok_or(GridError::TooLarge)?)
                .ok_or(GridError::TooLarge)?;
        }
        Ok(())
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        // Saturating so that an unvalidated grid cannot panic here; operators validate first.
        self.n[0]
            .saturating_mul(self.n[1])
            .saturating_mul(self.n[2])
    }

    /// True if the grid has no cell (only possible for an unvalidated grid).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Flat index of cell `(i, j, k)` (x fastest). No bounds check beyond debug assertions.
    #[inline]
    pub fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        debug_assert!(i < self.n[0] && j < self.n[1] && k < self.n[2]);
        i + self.n[0] * (j + self.n[1] * k)
    }

    /// Cell `(i, j, k)` of a flat index.
    #[inline]
    pub fn ijk(&self, idx: usize) -> [usize; 3] {
        let i = idx % self.n[0];
        let r = idx / self.n[0];
        [i, r % self.n[1], r / self.n[1]]
    }

    /// The face neighbours of cell `p` in the face order of [`div_a_grad_with`](Self::div_a_grad_with)
    /// (−x, +x, −y, +y, −z, +z), `None` at a box wall.
    pub fn face_neighbours(&self, p: usize) -> [Option<usize>; 6] {
        let [i, j, k] = self.ijk(p);
        let f = self.faces(p, i, j, k);
        let mut out = [None; 6];
        for a in 0..3 {
            out[2 * a] = f.lo[a].then(|| p - f.stride[a]);
            out[2 * a + 1] = f.hi[a].then(|| p + f.stride[a]);
        }
        out
    }

    /// `Δu` at cell `p` alone: bitwise the value of [`laplacian`](Self::laplacian) there
    /// (same faces, same order). `u` must have the grid's length.
    #[inline]
    pub fn laplacian_at(&self, u: &[f64], p: usize) -> f64 {
        let [i, j, k] = self.ijk(p);
        let up = u[p];
        let mut s = 0.0;
        self.faces(p, i, j, k).each(|q| s += u[q] - up);
        s * (1.0 / (self.h * self.h))
    }

    /// `|∇u|²` at cell `p` alone: bitwise the value of [`grad_norm_sq`](Self::grad_norm_sq) there.
    #[inline]
    pub fn grad_norm_sq_at(&self, u: &[f64], p: usize) -> f64 {
        let [i, j, k] = self.ijk(p);
        let up = u[p];
        let mut s = 0.0;
        self.faces(p, i, j, k).each(|q| {
            let d = u[q] - up;
            s += d * d;
        });
        s * (0.5 / (self.h * self.h))
    }

    /// `∇·(a∇u)` at cell `p` alone: bitwise the value of
    /// [`div_a_grad_with`](Self::div_a_grad_with) there.
    #[inline]
    pub fn div_a_grad_at(&self, mean: FaceMean, a: &[f64], u: &[f64], p: usize) -> f64 {
        let [i, j, k] = self.ijk(p);
        let (up, ap) = (u[p], a[p]);
        let mut s = 0.0;
        self.faces(p, i, j, k)
            .each(|q| s += mean.eval(ap, a[q]) * (u[q] - up));
        s * (1.0 / (self.h * self.h))
    }

    /// The faces of cell `p = (i, j, k)`.
    #[inline(always)]
    fn faces(&self, p: usize, i: usize, j: usize, k: usize) -> Faces {
        let [nx, ny, nz] = self.n;
        Faces {
            p,
            lo: [i > 0, j > 0, k > 0],
            hi: [i + 1 < nx, j + 1 < ny, k + 1 < nz],
            stride: [1, nx, nx * ny],
        }
    }

    /// `out[p] = cell(faces of p)` for every cell, in parallel over z-slabs: the one loop of the
    /// 7-point operators below.
    fn map_cells(&self, out: &mut [f64], cell: impl Fn(Faces) -> f64 + Sync) {
        let [nx, ny, _] = self.n;
        let sy = nx * ny;
        out.par_chunks_mut(sy).enumerate().for_each(|(k, slab)| {
            for j in 0..ny {
                for i in 0..nx {
                    let p = i + nx * j + sy * k;
                    slab[i + nx * j] = cell(self.faces(p, i, j, k));
                }
            }
        });
    }

    /// Centre of cell `(i, j, k)`.
    #[inline]
    pub fn centre(&self, i: usize, j: usize, k: usize) -> [f64; 3] {
        [
            self.origin[0] + (i as f64 + 0.5) * self.h,
            self.origin[1] + (j as f64 + 0.5) * self.h,
            self.origin[2] + (k as f64 + 0.5) * self.h,
        ]
    }

    /// Lower box corner (= `origin`).
    pub fn box_lo(&self) -> [f64; 3] {
        self.origin
    }

    /// Upper box corner.
    pub fn box_hi(&self) -> [f64; 3] {
        [0, 1, 2].map(|a| self.origin[a] + self.n[a] as f64 * self.h)
    }

    /// Cell volume `h³`.
    pub fn cell_volume(&self) -> f64 {
        self.h * self.h * self.h
    }

    /// `f` evaluated at every cell centre, in layout order.
    pub fn sample<F: Fn([f64; 3]) -> f64 + Sync>(&self, f: F) -> Vec<f64> {
        let [nx, ny, _] = self.n;
        let mut out = vec![0.0; self.len()];
        if nx * ny == 0 {
            return out;
        }
        out.par_chunks_mut(nx * ny)
            .enumerate()
            .for_each(|(k, slab)| {
                for j in 0..ny {
                    for i in 0..nx {
                        slab[i + nx * j] = f(self.centre(i, j, k));
                    }
                }
            });
        out
    }

    /// Midpoint-rule integral `h³ Σ u`, summed over fixed chunks in a fixed order (bitwise
    /// reproducible whatever the number of threads: mass checks compare such sums over time).
    pub fn integrate(&self, u: &[f64]) -> Result<f64, GridError> {
        self.check("u", u)?;
        let partials: Vec<f64> = u
            .par_chunks(INTEGRATE_CHUNK)
            .map(|c| c.iter().sum::<f64>())
            .collect();
        Ok(self.cell_volume() * partials.iter().sum::<f64>())
    }

    /// [`integrate`](Self::integrate) of the grid vector u_p = `f(p)`, bitwise, without it.
    pub fn integrate_with(&self, f: impl Fn(usize) -> f64 + Sync) -> f64 {
        let n = self.len();
        let partials: Vec<f64> = (0..n.div_ceil(INTEGRATE_CHUNK))
            .into_par_iter()
            .map(|c| {
                let lo = c * INTEGRATE_CHUNK;
                (lo..n.min(lo + INTEGRATE_CHUNK)).map(&f).sum::<f64>()
            })
            .collect();
        self.cell_volume() * partials.iter().sum::<f64>()
    }

    /// [`integrate`](Self::integrate) of the grid vector equal to `values` on the ascending
    /// `cells` and 0 elsewhere, bitwise (the zeros are added where the whole-grid sum adds them,
    /// which can matter only to the sign of a zero), without that vector.
    pub fn integrate_cells(&self, cells: &[usize], values: &[f64]) -> f64 {
        assert_eq!(
            cells.len(),
            values.len(),
            "integrate_cells: one value per cell"
        );
        let n = self.len();
        let start = std::iter::empty::<f64>().sum::<f64>();
        let zero_chunk = std::iter::repeat_n(0.0, INTEGRATE_CHUNK).sum::<f64>();
        let mut partials = Vec::with_capacity(n.div_ceil(INTEGRATE_CHUNK));
        let mut j = 0;
        for c in 0..n.div_ceil(INTEGRATE_CHUNK) {
            let (lo, hi) = (c * INTEGRATE_CHUNK, n.min((c + 1) * INTEGRATE_CHUNK));
            if j == cells.len() || cells[j] >= hi {
                partials.push(if hi - lo == INTEGRATE_CHUNK {
                    zero_chunk
                } else {
                    std::iter::repeat_n(0.0, hi - lo).sum::<f64>()
                });
                continue;
            }
            let mut acc = start;
            let mut next = lo;
            while j < cells.len() && cells[j] < hi {
                debug_assert!(cells[j] >= next, "integrate_cells: cells ascending");
                if cells[j] > next {
                    acc += 0.0;
                }
                acc += values[j];
                next = cells[j] + 1;
                j += 1;
            }
            if next < hi {
                acc += 0.0;
            }
            partials.push(acc);
        }
        self.cell_volume() * partials.iter().sum::<f64>()
    }

    /// Validates the grid and the length of a field named `field`.
    pub fn check(&self, field: &'static str, u: &[f64]) -> Result<(), GridError> {
        self.validate()?;
        if u.len() != self.len() {
            return Err(GridError::LengthMismatch {
                field,
                expected: self.len(),
                got: u.len(),
            });
        }
        Ok(())
    }

    /// `out = ∇·(a∇u)` with harmonic-mean face coefficients and zero flux on the walls.
    pub fn div_a_grad(&self, a: &[f64], u: &[f64], out: &mut [f64]) -> Result<(), GridError> {
        self.div_a_grad_with(FaceMean::Harmonic, a, u, out)
    }

    /// `out = ∇·(a∇u) = h⁻² Σ_faces a_f (u_Q − u_P)` with the chosen face mean, zero flux on the
    /// walls. Sums to zero over the grid and is symmetric (see the module doc).
    pub fn div_a_grad_with(
        &self,
        mean: FaceMean,
        a: &[f64],
        u: &[f64],
        out: &mut [f64],
    ) -> Result<(), GridError> {
        self.check("a", a)?;
        self.check("u", u)?;
        self.check("out", out)?;
        let inv_h2 = 1.0 / (self.h * self.h);
        self.map_cells(out, |f| {
            let (up, ap) = (u[f.p], a[f.p]);
            let mut s = 0.0;
            f.each(|q| s += mean.eval(ap, a[q]) * (u[q] - up));
            s * inv_h2
        });
        Ok(())
    }

    /// Diagonal of the matrix of [`div_a_grad_with`](Self::div_a_grad_with):
    /// `out_P = −h⁻² Σ_faces a_f` (for Jacobi preconditioning of implicit steps).
    pub fn div_a_grad_diagonal(
        &self,
        mean: FaceMean,
        a: &[f64],
        out: &mut [f64],
    ) -> Result<(), GridError> {
        self.check("a", a)?;
        self.check("out", out)?;
        let inv_h2 = 1.0 / (self.h * self.h);
        self.map_cells(out, |f| {
            let ap = a[f.p];
            let mut s = 0.0;
            f.each(|q| s += mean.eval(ap, a[q]));
            -s * inv_h2
        });
        Ok(())
    }

    /// `out = Δu`, the 7-point Laplacian with zero-flux walls (`div_a_grad` with `a = 1`).
    pub fn laplacian(&self, u: &[f64], out: &mut [f64]) -> Result<(), GridError> {
        self.check("u", u)?;
        self.check("out", out)?;
        let inv_h2 = 1.0 / (self.h * self.h);
        self.map_cells(out, |f| {
            let up = u[f.p];
            let mut s = 0.0;
            f.each(|q| s += u[q] - up);
            s * inv_h2
        });
        Ok(())
    }

    /// Cell-centred gradient `[∂x u, ∂y u, ∂z u]`: central differences `(u₊ − u₋)/(2h)` in the
    /// interior. Equivalently the mean of the two face gradients of the cell; on a wall face the
    /// gradient is zero (zero flux), so a wall cell gets `(u₁ − u₀)/(2h)`, and an axis with one
    /// cell gets 0. Second-order accurate for fields satisfying the zero-flux condition.
    pub fn gradient(&self, u: &[f64]) -> Result<[Vec<f64>; 3], GridError> {
        self.check("u", u)?;
        let [nx, ny, _] = self.n;
        let strides = [1, nx, nx * ny];
        let inv_2h = 0.5 / self.h;
        let mut out = [
            vec![0.0; self.len()],
            vec![0.0; self.len()],
            vec![0.0; self.len()],
        ];
        for (axis, g) in out.iter_mut().enumerate() {
            let st = strides[axis];
            let m = self.n[axis];
            g.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slab)| {
                for j in 0..ny {
                    for i in 0..nx {
                        let c = [i, j, k][axis];
                        let p = i + nx * j + nx * ny * k;
                        let hi = if c + 1 < m { u[p + st] } else { u[p] };
                        let lo = if c > 0 { u[p - st] } else { u[p] };
                        slab[i + nx * j] = (hi - lo) * inv_2h;
                    }
                }
            });
        }
        Ok(out)
    }

    /// Cell-centred `|∇u|²` as the mean over each axis of the squared face gradients,
    /// `Σ_axes ½((D₊u)² + (D₋u)²)`, wall faces contributing 0.
    ///
    /// Why not `|gradient(u)|²`: central differences do not see the checkerboard mode, and this
    /// form is the exact cell share of the discrete Dirichlet energy of the Laplacian,
    /// `h³ Σ_P |∇u|²_P = −h³ ⟨u, Δ_h u⟩`, so the discrete interface energy
    /// `∫ κ/2 |∇φ|² + κ⁻¹G(φ)` has the discrete operator `−κΔ_h φ + κ⁻¹G'(φ)` as its gradient.
    /// Second-order accurate like the central form.
    pub fn grad_norm_sq(&self, u: &[f64]) -> Result<Vec<f64>, GridError> {
        self.check("u", u)?;
        let half_inv_h2 = 0.5 / (self.h * self.h);
        let mut out = vec![0.0; self.len()];
        self.map_cells(&mut out, |f| {
            let up = u[f.p];
            let mut s = 0.0;
            f.each(|q| {
                let d = u[q] - up;
                s += d * d;
            });
            s * half_inv_h2
        });
        Ok(out)
    }
}

/// The face neighbours of one cell: `p`, whether each axis has a neighbour below (`lo`) and
/// above (`hi`), and the index strides.
#[derive(Clone, Copy)]
struct Faces {
    p: usize,
    lo: [bool; 3],
    hi: [bool; 3],
    stride: [usize; 3],
}

impl Faces {
    /// `f(q)` for each neighbour q inside the box, in the order −x, +x, −y, +y, −z, +z (a wall
    /// face has none: zero flux). The order fixes the summation order, so results are bitwise
    /// reproducible.
    #[inline(always)]
    fn each(self, mut f: impl FnMut(usize)) {
        for a in 0..3 {
            if self.lo[a] {
                f(self.p - self.stride[a]);
            }
            if self.hi[a] {
                f(self.p + self.stride[a]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    use crate::rng::SplitMix64;

    /// Box [0, 2] × [−0.5, 1] × [0.25, 1.25]: unequal lengths and cell counts, non-zero origin.
    const LO: [f64; 3] = [0.0, -0.5, 0.25];
    const L: [f64; 3] = [2.0, 1.5, 1.0];
    const K: [f64; 3] = [PI / L[0], 2.0 * PI / L[1], PI / L[2]];

    fn grid(m: usize) -> Grid {
        let hi = [0, 1, 2].map(|a| LO[a] + L[a]);
        Grid::from_box(LO, hi, 1.0 / m as f64).unwrap()
    }

    /// The fused sums are `integrate` of the vector they do not form, bit for bit: over random
    /// values, and over sparse cells whose values include −0 (the sign of a zero sum depends on
    /// where the zeros are added), on a grid whose length is not a multiple of the chunk.
    #[test]
    fn fused_integrals_equal_integrate_bitwise() {
        let g = grid(20);
        let n = g.len();
        assert_ne!(n % INTEGRATE_CHUNK, 0);
        let mut rng = SplitMix64::new(7);
        let u: Vec<f64> = (0..n).map(|_| rng.uniform() - 0.5).collect();
        let full = g.integrate(&u).unwrap();
        assert_eq!(g.integrate_with(|p| u[p]).to_bits(), full.to_bits());
        for (every, neg_zero) in [(1, false), (3, false), (4097, false), (5, true), (n, true)] {
            let cells: Vec<usize> = (0..n).step_by(every).collect();
            let values: Vec<f64> = cells
                .iter()
                .map(|&c| if neg_zero && c % 2 == 0 { -0.0 } else { u[c] })
                .collect();
            let mut scattered = vec![0.0; n];
            for (&c, &v) in cells.iter().zip(&values) {
                scattered[c] = v;
            }
            let want = g.integrate(&scattered).unwrap();
            let got = g.integrate_cells(&cells, &values);
            assert_eq!(
                got.to_bits(),
                want.to_bits(),
                "every {every}, −0 {neg_zero}"
            );
        }
        // Only −0 values: the whole-grid sum is +0, and so is the sparse one.
        let cells: Vec<usize> = vec![0, 1, 4096];
        let got = g.integrate_cells(&cells, &[-0.0; 3]);
        let mut scattered = vec![0.0; n];
        for &c in &cells {
            scattered[c] = -0.0;
        }
        assert_eq!(got.to_bits(), g.integrate(&scattered).unwrap().to_bits());
        assert_eq!(
            g.integrate_cells(&[], &[]).to_bits(),
            g.integrate(&vec![0.0; n]).unwrap().to_bits()
        );
        // Every cell −0 but one, in front, in the middle or at the end of a chunk: the sum is −0
        // only where no zero is added, so each of the three zero additions is seen.
        for gap in [0, 5, n - 1] {
            let cells: Vec<usize> = (0..n).filter(|&c| c != gap).collect();
            let values = vec![-0.0; cells.len()];
            let mut scattered = vec![-0.0; n];
            scattered[gap] = 0.0;
            let want = g.integrate(&scattered).unwrap();
            assert_eq!(
                want.to_bits(),
                0.0f64.to_bits(),
                "gap {gap}: a zero makes it +0"
            );
            let got = g.integrate_cells(&cells, &values);
            assert_eq!(got.to_bits(), want.to_bits(), "gap {gap}");
        }
        let all: Vec<usize> = (0..n).collect();
        let got = g.integrate_cells(&all, &vec![-0.0; n]);
        assert_eq!(got.to_bits(), (-0.0f64).to_bits(), "no zero added: −0");
    }

    fn local(x: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|a| K[a] * (x[a] - LO[a]))
    }

    /// u = cos(πx/Lx) cos(2πy/Ly) cos(πz/Lz): zero normal derivative on every wall.
    fn u_exact(x: [f64; 3]) -> f64 {
        let t = local(x);
        t[0].cos() * t[1].cos() * t[2].cos()
    }

    fn grad_u(x: [f64; 3]) -> [f64; 3] {
        let t = local(x);
        let (c, s) = (t.map(f64::cos), t.map(f64::sin));
        [
            -K[0] * s[0] * c[1] * c[2],
            -K[1] * c[0] * s[1] * c[2],
            -K[2] * c[0] * c[1] * s[2],
        ]
    }

    /// a = 1 + ½ sin(t₀ + 0.3) cos(t₁ + 0.5) sin(t₂ + 0.7), in [½, 3/2], no symmetry.
    fn a_exact(x: [f64; 3]) -> f64 {
        let t = local(x);
        1.0 + 0.5 * (t[0] + 0.3).sin() * (t[1] + 0.5).cos() * (t[2] + 0.7).sin()
    }

    fn grad_a(x: [f64; 3]) -> [f64; 3] {
        let t = local(x);
        let (a0, b0, c0) = ((t[0] + 0.3).sin(), (t[1] + 0.5).cos(), (t[2] + 0.7).sin());
        [
            0.5 * K[0] * (t[0] + 0.3).cos() * b0 * c0,
            -0.5 * K[1] * a0 * (t[1] + 0.5).sin() * c0,
            0.5 * K[2] * a0 * b0 * (t[2] + 0.7).cos(),
        ]
    }

    /// ∇·(a∇u) = ∇a·∇u + a Δu.
    fn f_exact(x: [f64; 3]) -> f64 {
        let (ga, gu) = (grad_a(x), grad_u(x));
        let k2 = K[0] * K[0] + K[1] * K[1] + K[2] * K[2];
        ga[0] * gu[0] + ga[1] * gu[1] + ga[2] * gu[2] - a_exact(x) * k2 * u_exact(x)
    }

    /// (max, L2) norms of the difference.
    fn norms(g: &Grid, num: &[f64], exact: &[f64]) -> (f64, f64) {
        let mut mx = 0.0f64;
        let mut l2 = 0.0;
        for (p, q) in num.iter().zip(exact) {
            mx = mx.max((p - q).abs());
            l2 += (p - q) * (p - q);
        }
        (mx, (l2 * g.cell_volume()).sqrt())
    }

    fn orders(errs: &[(f64, f64)]) -> Vec<(f64, f64)> {
        errs.windows(2)
            .map(|w| ((w[0].0 / w[1].0).log2(), (w[0].1 / w[1].1).log2()))
            .collect()
    }

    #[test]
    fn div_a_grad_manufactured_solution_is_second_order() {
        for mean in [FaceMean::Harmonic, FaceMean::Arithmetic] {
            let mut errs = Vec::new();
            for m in [8, 16, 32, 64] {
                let g = grid(m);
                let (u, a, f) = (g.sample(u_exact), g.sample(a_exact), g.sample(f_exact));
                let mut out = vec![0.0; g.len()];
                g.div_a_grad_with(mean, &a, &u, &mut out).unwrap();
                errs.push(norms(&g, &out, &f));
            }
            let ord = orders(&errs);
            eprintln!("div_a_grad {mean:?}: errors {errs:?}, orders {ord:?}");
            for (omax, ol2) in ord {
                assert!(omax > 1.8 && omax < 2.3, "{mean:?}: max-norm order {omax}");
                assert!(ol2 > 1.8 && ol2 < 2.3, "{mean:?}: L2 order {ol2}");
            }
        }
    }

    #[test]
    fn solving_with_div_a_grad_converges_at_second_order() {
        // (I − ∇·(a∇)) u = u − f, solved with BiCGStab + Jacobi: the discrete solution converges
        // to the exact u at second order (stability + consistency, not only truncation error).
        use crate::solvers::krylov::{bicgstab, FnOperator, JacobiPrecond, KrylovParams};
        let mut errs = Vec::new();
        for m in [8, 16, 32] {
            let g = grid(m);
            let (u, a, f) = (g.sample(u_exact), g.sample(a_exact), g.sample(f_exact));
            let rhs: Vec<f64> = u.iter().zip(&f).map(|(p, q)| p - q).collect();
            let op = FnOperator::new(g.len(), |x: &[f64], y: &mut [f64]| {
                g.div_a_grad(&a, x, y).unwrap();
                y.iter_mut().zip(x).for_each(|(yi, xi)| *yi = xi - *yi);
            });
            let mut diag = vec![0.0; g.len()];
            g.div_a_grad_diagonal(FaceMean::Harmonic, &a, &mut diag)
                .unwrap();
            diag.iter_mut().for_each(|d| *d = 1.0 - *d);
            let jac = JacobiPrecond::new(&diag).unwrap();
            let mut x = vec![0.0; g.len()];
            let params = KrylovParams {
                rel_tol: 1e-10,
                ..Default::default()
            };
            bicgstab(&op, &jac, &rhs, &mut x, &params).unwrap();
            errs.push(norms(&g, &x, &u));
        }
        let ord = orders(&errs);
        eprintln!("solve: errors {errs:?}, orders {ord:?}");
        for (omax, ol2) in ord {
            assert!(omax > 1.8 && ol2 > 1.8, "orders {omax}, {ol2}");
        }
    }

    #[test]
    fn diagonal_matches_the_operator() {
        let g = Grid::new([5, 4, 3], 0.3, [0.0; 3]).unwrap();
        let mut rng = SplitMix64::new(5);
        let a: Vec<f64> = (0..g.len()).map(|_| rng.range(0.1, 3.0)).collect();
        let mut diag = vec![0.0; g.len()];
        g.div_a_grad_diagonal(FaceMean::Harmonic, &a, &mut diag)
            .unwrap();
        let mut e = vec![0.0; g.len()];
        let mut col = vec![0.0; g.len()];
        for p in 0..g.len() {
            e[p] = 1.0;
            g.div_a_grad(&a, &e, &mut col).unwrap();
            assert!((col[p] - diag[p]).abs() <= 1e-12 * diag[p].abs());
            e[p] = 0.0;
        }
    }

    fn random_fields(g: &Grid, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut rng = SplitMix64::new(seed);
        // Coefficients over five decades, like e_κ + ξ across an interface.
        let a = (0..g.len())
            .map(|_| 10f64.powf(rng.range(-5.0, 1.0)))
            .collect();
        let u = (0..g.len()).map(|_| rng.range(-1.0, 1.0)).collect();
        let v = (0..g.len()).map(|_| rng.range(-3.0, 3.0)).collect();
        (a, u, v)
    }

    #[test]
    fn div_a_grad_conserves_mass() {
        for (seed, n) in [
            (1u64, [9, 7, 6]),
            (2, [1, 1, 17]),
            (3, [16, 1, 5]),
            (4, [24, 20, 18]),
        ] {
            let g = Grid::new(n, 0.37, [-1.0, 2.0, 0.5]).unwrap();
            let (a, u, _) = random_fields(&g, seed);
            for mean in [FaceMean::Harmonic, FaceMean::Arithmetic] {
                let mut out = vec![0.0; g.len()];
                g.div_a_grad_with(mean, &a, &u, &mut out).unwrap();
                let sum: f64 = out.iter().sum();
                let scale: f64 = out.iter().map(|v| v.abs()).sum();
                assert!(scale > 0.0);
                assert!(
                    sum.abs() <= 1e-14 * scale,
                    "{n:?} {mean:?}: Σ = {sum}, Σ|·| = {scale}"
                );
            }
            let mut lap = vec![0.0; g.len()];
            g.laplacian(&u, &mut lap).unwrap();
            let sum: f64 = lap.iter().sum();
            let scale: f64 = lap.iter().map(|v| v.abs()).sum();
            assert!(sum.abs() <= 1e-14 * scale);
        }
    }

    #[test]
    fn div_a_grad_is_symmetric_and_nonpositive() {
        let dot = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(p, q)| p * q).sum::<f64>();
        for (seed, n) in [(7u64, [8, 9, 10]), (8, [3, 1, 12])] {
            let g = Grid::new(n, 0.1, [0.0; 3]).unwrap();
            let (a, u, v) = random_fields(&g, seed);
            for mean in [FaceMean::Harmonic, FaceMean::Arithmetic] {
                let (mut lu, mut lv) = (vec![0.0; g.len()], vec![0.0; g.len()]);
                g.div_a_grad_with(mean, &a, &u, &mut lu).unwrap();
                g.div_a_grad_with(mean, &a, &v, &mut lv).unwrap();
                let (vlu, ulv) = (dot(&v, &lu), dot(&u, &lv));
                let scale = dot(&v, &v).sqrt() * dot(&lu, &lu).sqrt();
                assert!((vlu - ulv).abs() <= 1e-13 * scale, "{vlu} vs {ulv}");
                assert!(dot(&u, &lu) < 0.0);
            }
        }
    }

    #[test]
    fn per_cell_operators_match_the_whole_grid_bitwise() {
        let g = Grid::new([6, 5, 7], 0.3, [1.0, 0.0, -1.0]).unwrap();
        let (a, u, _) = random_fields(&g, 17);
        let mut lap = vec![0.0; g.len()];
        g.laplacian(&u, &mut lap).unwrap();
        let gn = g.grad_norm_sq(&u).unwrap();
        let mut div = [vec![0.0; g.len()], vec![0.0; g.len()]];
        let means = [FaceMean::Harmonic, FaceMean::Arithmetic];
        for (m, d) in means.iter().zip(&mut div) {
            g.div_a_grad_with(*m, &a, &u, d).unwrap();
        }
        for p in 0..g.len() {
            for (m, d) in means.iter().zip(&div) {
                assert_eq!(
                    g.div_a_grad_at(*m, &a, &u, p).to_bits(),
                    d[p].to_bits(),
                    "cell {p}"
                );
            }
            assert_eq!(
                g.laplacian_at(&u, p).to_bits(),
                lap[p].to_bits(),
                "cell {p}"
            );
            assert_eq!(
                g.grad_norm_sq_at(&u, p).to_bits(),
                gn[p].to_bits(),
                "cell {p}"
            );
        }
    }

    #[test]
    fn laplacian_is_div_grad_with_unit_coefficient() {
        let g = Grid::new([6, 5, 7], 0.2, [1.0, 0.0, -1.0]).unwrap();
        let (_, u, _) = random_fields(&g, 11);
        let ones = vec![1.0; g.len()];
        let (mut l1, mut l2) = (vec![0.0; g.len()], vec![0.0; g.len()]);
        g.laplacian(&u, &mut l1).unwrap();
        g.div_a_grad(&ones, &u, &mut l2).unwrap();
        assert_eq!(l1, l2);
        // Constant fields are in the kernel (zero flux).
        g.laplacian(&ones, &mut l1).unwrap();
        assert!(l1.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn gradient_and_grad_norm_sq_are_second_order() {
        let mut errs_g = Vec::new();
        let mut errs_n = Vec::new();
        for m in [8, 16, 32, 64] {
            let g = grid(m);
            let u = g.sample(u_exact);
            let grad = g.gradient(&u).unwrap();
            let mut e = (0.0f64, 0.0f64);
            for (axis, ga) in grad.iter().enumerate() {
                let ex = g.sample(|x| grad_u(x)[axis]);
                let (mx, l2) = norms(&g, ga, &ex);
                e = (e.0.max(mx), e.1 + l2 * l2);
            }
            errs_g.push((e.0, e.1.sqrt()));
            let gn = g.grad_norm_sq(&u).unwrap();
            let ex = g.sample(|x| grad_u(x).iter().map(|v| v * v).sum());
            errs_n.push(norms(&g, &gn, &ex));
        }
        let (og, on) = (orders(&errs_g), orders(&errs_n));
        eprintln!("gradient orders {og:?}; grad_norm_sq orders {on:?}");
        // The coarsest pair (8 cells per unit, 6 per half wavelength in y) is pre-asymptotic.
        for ord in [og, on] {
            for &(omax, ol2) in &ord {
                assert!(omax > 1.7 && ol2 > 1.8, "orders {omax}, {ol2}");
            }
            let (omax, ol2) = ord[ord.len() - 1];
            assert!(omax > 1.9 && ol2 > 1.9, "finest orders {omax}, {ol2}");
        }
    }

    #[test]
    fn grad_norm_sq_is_the_dirichlet_energy_of_the_laplacian() {
        let g = Grid::new([7, 6, 5], 0.25, [0.0; 3]).unwrap();
        let (_, u, _) = random_fields(&g, 13);
        let e: f64 = g.grad_norm_sq(&u).unwrap().iter().sum();
        let mut lap = vec![0.0; g.len()];
        g.laplacian(&u, &mut lap).unwrap();
        let ulu: f64 = u.iter().zip(&lap).map(|(p, q)| p * q).sum();
        assert!((e + ulu).abs() <= 1e-12 * e, "{e} vs {}", -ulu);
    }

    #[test]
    fn gradient_at_walls_and_on_single_cell_axes() {
        let g = Grid::new([4, 1, 3], 0.5, [0.0; 3]).unwrap();
        let u = g.sample(|x| x[0] * x[0] + 3.0 * x[2]);
        let [gx, gy, gz] = g.gradient(&u).unwrap();
        assert!(gy.iter().all(|&v| v == 0.0));
        // Wall cell i = 0: (u₁ − u₀)/(2h); interior: central.
        let (u0, u1, u2) = (u[g.idx(0, 0, 1)], u[g.idx(1, 0, 1)], u[g.idx(2, 0, 1)]);
        assert!((gx[g.idx(0, 0, 1)] - (u1 - u0) / 1.0).abs() < 1e-14);
        assert!((gx[g.idx(1, 0, 1)] - (u2 - u0) / 1.0).abs() < 1e-14);
        assert!((gz[g.idx(2, 0, 1)] - 3.0).abs() < 1e-14);
        assert!((gz[g.idx(2, 0, 0)] - 1.5).abs() < 1e-14);
    }

    #[test]
    fn layout_is_x_fastest_and_indices_round_trip() {
        let g = Grid::new([3, 4, 5], 0.5, [1.0, 2.0, 3.0]).unwrap();
        assert_eq!(g.idx(1, 0, 0), 1);
        assert_eq!(g.idx(0, 1, 0), 3);
        assert_eq!(g.idx(0, 0, 1), 12);
        for p in 0..g.len() {
            let [i, j, k] = g.ijk(p);
            assert_eq!(g.idx(i, j, k), p);
        }
        let xs = g.sample(|x| x[0] + 10.0 * x[1] + 100.0 * x[2]);
        let c = g.centre(2, 1, 3);
        assert_eq!(c, [2.25, 2.75, 4.75]);
        assert_eq!(xs[g.idx(2, 1, 3)], c[0] + 10.0 * c[1] + 100.0 * c[2]);
        assert_eq!(g.box_hi(), [2.5, 4.0, 5.5]);
        let ones = vec![1.0; g.len()];
        assert!((g.integrate(&ones).unwrap() - 1.5 * 2.0 * 2.5).abs() < 1e-12);
    }

    #[test]
    fn construction_errors_name_the_field() {
        let hi = [1.0, 1.0, 1.0];
        assert_eq!(
            Grid::from_box([0.0; 3], hi, 0.0),
            Err(GridError::NonPositive { field: "h" })
        );
        assert_eq!(
            Grid::from_box([0.0; 3], hi, f64::NAN),
            Err(GridError::NonFinite { field: "h" })
        );
        assert_eq!(
            Grid::from_box([0.0, f64::INFINITY, 0.0], hi, 0.1),
            Err(GridError::NonFinite { field: "lo" })
        );
        assert_eq!(
            Grid::from_box([0.0; 3], [1.0, 1.0, -2.0], 0.1),
            Err(GridError::EmptyBox { axis: 2 })
        );
        assert!(matches!(
            Grid::from_box([0.0; 3], [1.0, 1.05, 1.0], 0.1),
            Err(GridError::Incommensurate { axis: 1, .. })
        ));
        assert!(matches!(
            Grid::from_box([0.0; 3], hi, 5.0),
            Err(GridError::Incommensurate { axis: 0, .. })
        ));
        assert_eq!(
            Grid::from_box([0.0; 3], hi, 1e-300),
            Err(GridError::TooLarge)
        );
        assert_eq!(
            Grid::new([2, 0, 2], 1.0, [0.0; 3]),
            Err(GridError::ZeroCells { axis: 1 })
        );
        assert_eq!(
            Grid::new([usize::MAX / 2, 4, 4], 1.0, [0.0; 3]),
            Err(GridError::TooLarge)
        );
        let g = Grid::from_box([-15.0; 3], [15.0; 3], 0.25).unwrap();
        assert_eq!(g.n, [120; 3]);
        // Operators reject wrong lengths and unvalidated grids instead of panicking.
        let g = Grid::new([2, 2, 2], 1.0, [0.0; 3]).unwrap();
        let (a, u, mut out) = (vec![1.0; 8], vec![1.0; 7], vec![0.0; 8]);
        assert_eq!(
            g.div_a_grad(&a, &u, &mut out),
            Err(GridError::LengthMismatch {
                field: "u",
                expected: 8,
                got: 7
            })
        );
        let bad = Grid {
            n: [2, 2, 2],
            h: -1.0,
            origin: [0.0; 3],
        };
        assert_eq!(
            bad.laplacian(&a, &mut out),
            Err(GridError::NonPositive { field: "h" })
        );
        let huge = Grid {
            n: [usize::MAX; 3],
            h: 1.0,
            origin: [0.0; 3],
        };
        assert_eq!(huge.gradient(&a).unwrap_err(), GridError::TooLarge);
        assert!(!GridError::TooLarge.to_string().is_empty());
    }
}
