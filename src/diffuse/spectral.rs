//! Fast solves with constant-coefficient operators on the cell-centred grid.
//!
//! With zero-flux walls the 7-point Laplacian of [`super::grid`] is diagonalised by the
//! orthonormal DCT-II along each axis: eigenvectors cos(πk(i + ½)/n), eigenvalues of −Δ_h
//! λ_k = (2 − 2cos(πk/n))/h². So any polynomial p(−Δ_h) is inverted exactly by transform →
//! divide by p(λ) → inverse transform. The transforms here are dense per line (O(n) per point),
//! ample for the n ≤ ~200 cells per axis of these scenes.

use super::grid::Grid;
use nalgebra::{DMatrix, DMatrixView};
use rayon::prelude::*;

pub struct NeumannSpectral {
    n: [usize; 3],
    /// Orthonormal DCT-II matrices, row k = mode k.
    mats: [Vec<f64>; 3],
    /// Eigenvalues of −Δ_h per axis.
    eig: [Vec<f64>; 3],
}

fn dct_matrix(n: usize) -> Vec<f64> {
    let mut c = vec![0.0; n * n];
    for k in 0..n {
        let s = if k == 0 {
            (1.0 / n as f64).sqrt()
        } else {
            (2.0 / n as f64).sqrt()
        };
        for i in 0..n {
            c[k * n + i] =
                s * (std::f64::consts::PI * k as f64 * (i as f64 + 0.5) / n as f64).cos();
        }
    }
    c
}

impl NeumannSpectral {
    pub fn new(grid: &Grid) -> Self {
        let h2 = grid.h * grid.h;
        let eig = |n: usize| -> Vec<f64> {
            (0..n)
                .map(|k| (2.0 - 2.0 * (std::f64::consts::PI * k as f64 / n as f64).cos()) / h2)
                .collect()
        };
        NeumannSpectral {
            n: grid.n,
            mats: [
                dct_matrix(grid.n[0]),
                dct_matrix(grid.n[1]),
                dct_matrix(grid.n[2]),
            ],
            eig: [eig(grid.n[0]), eig(grid.n[1]), eig(grid.n[2])],
        }
    }

    /// Apply C (forward) or Cᵀ (inverse) along `axis` in place; x fastest layout. Each axis is
    /// one dense matrix product on a column-major view of the array (no transposes needed).
    fn transform(&self, u: &mut [f64], axis: usize, inverse: bool) {
        let [nx, ny, nz] = self.n;
        let n = self.n[axis];
        let c = DMatrix::from_row_slice(n, n, &self.mats[axis]);
        // m applied from the left: C (forward) or Cᵀ (inverse); from the right its transpose.
        let left = if inverse { c.transpose() } else { c };
        match axis {
            0 => {
                let v = DMatrixView::from_slice(u, nx, ny * nz);
                let out = &left * v;
                u.copy_from_slice(out.as_slice());
            }
            1 => {
                let right = left.transpose();
                u.par_chunks_mut(nx * ny).for_each(|slab| {
                    let v = DMatrixView::from_slice(slab, nx, ny);
                    let out = v * &right;
                    slab.copy_from_slice(out.as_slice());
                });
            }
            _ => {
                let right = left.transpose();
                let v = DMatrixView::from_slice(u, nx * ny, nz);
                let out = v * &right;
                u.copy_from_slice(out.as_slice());
            }
        }
    }

    /// z = p(−Δ_h)⁻¹ r for a symbol p(λ) > 0.
    pub fn solve(&self, symbol: &(dyn Fn(f64) -> f64 + Sync), r: &[f64], z: &mut [f64]) {
        z.copy_from_slice(r);
        self.solve_in_place(symbol, z);
    }

    /// [`solve`](Self::solve) with the right-hand side in `z`, overwritten by the solution.
    pub fn solve_in_place(&self, symbol: &(dyn Fn(f64) -> f64 + Sync), z: &mut [f64]) {
        for axis in 0..3 {
            self.transform(z, axis, false);
        }
        let [nx, ny, _] = self.n;
        z.par_iter_mut().enumerate().for_each(|(p, v)| {
            let (i, j, k) = (p % nx, (p / nx) % ny, p / (nx * ny));
            let lam = self.eig[0][i] + self.eig[1][j] + self.eig[2][k];
            *v /= symbol(lam);
        });
        for axis in 0..3 {
            self.transform(z, axis, true);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverts_the_shifted_laplacian_exactly() {
        let grid = Grid::new([6, 5, 4], 0.3, [0.0; 3]).unwrap();
        let sp = NeumannSpectral::new(&grid);
        let u: Vec<f64> = (0..grid.len())
            .map(|i| ((i * 7919) % 13) as f64 / 13.0 - 0.4)
            .collect();
        // r = (2 − Δ)u, then solve with symbol 2 + λ.
        let mut lap = vec![0.0; u.len()];
        grid.laplacian(&u, &mut lap).unwrap();
        let r: Vec<f64> = u.iter().zip(&lap).map(|(a, l)| 2.0 * a - l).collect();
        let mut z = vec![0.0; u.len()];
        sp.solve(&|l| 2.0 + l, &r, &mut z);
        for (a, b) in z.iter().zip(&u) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }
}
