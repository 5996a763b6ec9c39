//! Fast solves with constant-coefficient operators on the cell-centred grid.
//!
//! With zero-flux walls the 7-point Laplacian of [`super::grid`] is diagonalised by the DCT-II
//! along each axis: eigenvectors cos(πk(i + ½)/n), eigenvalues of −Δ_h
//! λ_k = (2 − 2cos(πk/n))/h². So any polynomial p(−Δ_h) is inverted exactly by transform →
//! divide by p(λ) → inverse transform. The transforms are FFT-based (rustdct, O(log n) per
//! point and axis); the dense O(n) per point transform they replaced is kept in the tests as
//! the oracle.

use super::grid::Grid;
use rayon::prelude::*;
use rustdct::{DctPlanner, TransformType2And3};
use std::sync::Arc;

pub struct NeumannSpectral {
    n: [usize; 3],
    /// One plan per axis does both DCT-II and DCT-III.
    plans: [Arc<dyn TransformType2And3<f64>>; 3],
    /// Eigenvalues of −Δ_h per axis.
    eig: [Vec<f64>; 3],
}

impl NeumannSpectral {
    pub fn new(grid: &Grid) -> Self {
        let h2 = grid.h * grid.h;
        let eig = |n: usize| -> Vec<f64> {
            (0..n)
                .map(|k| (2.0 - 2.0 * (std::f64::consts::PI * k as f64 / n as f64).cos()) / h2)
                .collect()
        };
        let mut planner = DctPlanner::new();
        let [nx, ny, nz] = grid.n;
        NeumannSpectral {
            n: grid.n,
            plans: [nx, ny, nz].map(|n| planner.plan_dct2(n)),
            eig: [eig(nx), eig(ny), eig(nz)],
        }
    }

    /// Unnormalised DCT-II (forward) or DCT-III (inverse) of every line along `axis`, in place;
    /// x fastest layout. DCT-III ∘ DCT-II = n/2 per axis. Lines along y and z are gathered into
    /// `tmp` (one line contiguous), transformed there and scattered back, all in parallel.
    fn transform(&self, u: &mut [f64], tmp: &mut [f64], axis: usize, inverse: bool) {
        let [nx, ny, nz] = self.n;
        let n = self.n[axis];
        let plan = &self.plans[axis];
        let scratch_len = plan.get_scratch_len();
        let run = |line: &mut [f64], scratch: &mut Vec<f64>| {
            if inverse {
                plan.process_dct3_with_scratch(line, scratch)
            } else {
                plan.process_dct2_with_scratch(line, scratch)
            }
        };
        let init = || vec![0.0; scratch_len];
        match axis {
            0 => u
                .par_chunks_mut(nx)
                .for_each_init(init, |scr, line| run(line, scr)),
            1 => {
                // Line q = i + nx·k holds u[i + nx·j + nx·ny·k] over j.
                let src: &[f64] = u;
                tmp.par_chunks_mut(n)
                    .enumerate()
                    .for_each_init(init, |scr, (q, line)| {
                        let (i, k) = (q % nx, q / nx);
                        for (j, v) in line.iter_mut().enumerate() {
                            *v = src[i + nx * j + nx * ny * k];
                        }
                        run(line, scr);
                    });
                let t: &[f64] = tmp;
                u.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slab)| {
                    for j in 0..ny {
                        for i in 0..nx {
                            slab[i + nx * j] = t[(i + nx * k) * ny + j];
                        }
                    }
                });
            }
            _ => {
                // Line p = i + nx·j holds u[p + nx·ny·k] over k.
                let src: &[f64] = u;
                let s = nx * ny;
                tmp.par_chunks_mut(n)
                    .enumerate()
                    .for_each_init(init, |scr, (p, line)| {
                        for (k, v) in line.iter_mut().enumerate() {
                            *v = src[p + s * k];
                        }
                        run(line, scr);
                    });
                let t: &[f64] = tmp;
                u.par_chunks_mut(s).enumerate().for_each(|(k, slab)| {
                    for (p, v) in slab.iter_mut().enumerate() {
                        *v = t[p * nz + k];
                    }
                });
            }
        }
    }

    /// z = p(−Δ_h)⁻¹ r for a symbol p(λ) > 0.
    pub fn solve(&self, symbol: &(dyn Fn(f64) -> f64 + Sync), r: &[f64], z: &mut [f64]) {
        z.copy_from_slice(r);
        let mut tmp = vec![0.0; z.len()];
        for axis in 0..3 {
            self.transform(z, &mut tmp, axis, false);
        }
        let [nx, ny, nz] = self.n;
        // The round trip multiplies by (nx/2)(ny/2)(nz/2).
        let norm = 8.0 / (nx * ny * nz) as f64;
        z.par_iter_mut().enumerate().for_each(|(p, v)| {
            let (i, j, k) = (p % nx, (p / nx) % ny, p / (nx * ny));
            let lam = self.eig[0][i] + self.eig[1][j] + self.eig[2][k];
            *v *= norm / symbol(lam);
        });
        for axis in 0..3 {
            self.transform(z, &mut tmp, axis, true);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Orthonormal DCT-II matrix, row k = mode k (the dense transform, the oracle).
    fn dct_matrix(n: usize) -> Vec<f64> {
        let mut c = vec![0.0; n * n];
        for k in 0..n {
            let s = if k == 0 {
                1.0 / n as f64
            } else {
                2.0 / n as f64
            }
            .sqrt();
            for i in 0..n {
                c[k * n + i] =
                    s * (std::f64::consts::PI * k as f64 * (i as f64 + 0.5) / n as f64).cos();
            }
        }
        c
    }

    /// The FFT solve equals the dense one, Cᵀ diag(1/p(λ)) C per axis, on sizes that are prime,
    /// odd, even and 1 (a flat direction).
    #[test]
    fn fft_solve_matches_the_dense_transform() {
        for n in [[7, 5, 4], [13, 6, 1], [2, 9, 11]] {
            let grid = Grid::new(n, 0.4, [0.0; 3]).unwrap();
            let sp = NeumannSpectral::new(&grid);
            let len = grid.len();
            let r: Vec<f64> = (0..len)
                .map(|i| ((i * 7919) % 17) as f64 / 17.0 - 0.5)
                .collect();
            let symbol = |l: f64| 0.3 + l * (1.0 + l);
            let mut z = vec![0.0; len];
            sp.solve(&symbol, &r, &mut z);
            // Dense: û[k] = Σ_i C_x C_y C_z r, divide, transform back.
            let c: Vec<Vec<f64>> = n.iter().map(|&m| dct_matrix(m)).collect();
            let h2 = 0.16;
            let eig = |m: usize, k: usize| {
                (2.0 - 2.0 * (std::f64::consts::PI * k as f64 / m as f64).cos()) / h2
            };
            let idx = |i: usize, j: usize, k: usize| i + n[0] * (j + n[1] * k);
            let mut hat = vec![0.0; len];
            for (a, b, cc) in itertools3(n) {
                let mut s = 0.0;
                for (i, j, k) in itertools3(n) {
                    s += c[0][a * n[0] + i]
                        * c[1][b * n[1] + j]
                        * c[2][cc * n[2] + k]
                        * r[idx(i, j, k)];
                }
                hat[idx(a, b, cc)] = s / symbol(eig(n[0], a) + eig(n[1], b) + eig(n[2], cc));
            }
            for (i, j, k) in itertools3(n) {
                let mut s = 0.0;
                for (a, b, cc) in itertools3(n) {
                    s += c[0][a * n[0] + i]
                        * c[1][b * n[1] + j]
                        * c[2][cc * n[2] + k]
                        * hat[idx(a, b, cc)];
                }
                let got = z[idx(i, j, k)];
                assert!(
                    (got - s).abs() < 1e-12,
                    "n = {n:?} at {:?}: {got} vs {s}",
                    (i, j, k)
                );
            }
        }
    }

    fn itertools3(n: [usize; 3]) -> impl Iterator<Item = (usize, usize, usize)> {
        (0..n[2]).flat_map(move |k| (0..n[1]).flat_map(move |j| (0..n[0]).map(move |i| (i, j, k))))
    }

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
