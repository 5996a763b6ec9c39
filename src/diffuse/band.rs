//! The density band as a compact set of cells.
//!
//! ρ, μ and ν live only where E = e_κ + ξ > 0, the band: a shell a few κ thick, 16 % of the
//! 78³ box of the 93-particle scene. With harmonic face means the coefficient of a face to a
//! cell outside the band is 0, so the band operator K = −∇·(E∇) decouples exactly from the rest
//! of the grid. [`Band`] stores the band cells and their face coefficients once per step, and
//! applies K on band vectors only: the density solve then sweeps 1/6 of the memory it swept on
//! the whole grid and evaluates no face means in its Krylov loop. The result is bitwise the one
//! of [`Grid::div_a_grad`] restricted to the band (test `matches_the_full_grid_operator`).

use super::grid::{FaceMean, Grid};
use super::par::for_each_indexed;
use rayon::prelude::*;

#[derive(Clone)]
pub struct Band {
    /// Grid index of each band cell, ascending.
    pub cells: Vec<usize>,
    /// E on each band cell (> 0).
    pub e: Vec<f64>,
    /// Band-local index of the six neighbours in the face order of [`Grid::div_a_grad_with`]
    /// (−x, +x, −y, +y, −z, +z); the cell itself where there is no face (wall or outside the
    /// band), whose coefficient is then 0.
    nbr: Vec<[u32; 6]>,
    /// Harmonic face mean of E per face (0 where there is none).
    coef: Vec<[f64; 6]>,
    inv_h2: f64,
    grid_len: usize,
}

impl Band {
    /// The band of `e_full` (E on the grid, 0 outside the band).
    pub fn new(grid: &Grid, e_full: &[f64]) -> Self {
        Self::new_in(grid, e_full, &mut Vec::new())
    }

    /// As [`Band::new`], with the grid-sized index map `local` kept by the caller between
    /// builds (all `u32::MAX` between them, or empty).
    pub fn new_in(grid: &Grid, e_full: &[f64], local: &mut Vec<u32>) -> Self {
        assert_eq!(e_full.len(), grid.len(), "band: E has the grid's length");
        let cells: Vec<usize> = (0..e_full.len()).filter(|&i| e_full[i] > 0.0).collect();
        let e = cells.iter().map(|&c| e_full[c]).collect();
        Self::of_cells(grid, cells, e, local)
    }

    /// The band of the cells `cells` (ascending) with E = `e` (> 0) on them: bitwise the band
    /// [`Band::new_in`] builds from the grid vector of these values (0 elsewhere), without that
    /// vector.
    pub fn of_cells(grid: &Grid, cells: Vec<usize>, e: Vec<f64>, local: &mut Vec<u32>) -> Self {
        assert!(
            cells.len() < u32::MAX as usize,
            "band: too many cells for u32 indices"
        );
        assert_eq!(cells.len(), e.len(), "band: one E per cell");
        debug_assert!(
            cells.windows(2).all(|w| w[0] < w[1]),
            "band: cells ascending"
        );
        let n = grid.len();
        if local.len() != n {
            *local = vec![u32::MAX; n];
        }
        for (l, &c) in cells.iter().enumerate() {
            local[c] = l as u32;
        }
        let local_map = &*local;
        let (nbr, coef): (Vec<[u32; 6]>, Vec<[f64; 6]>) = cells
            .par_iter()
            .enumerate()
            .map(|(l, &p)| {
                let candidates = grid.face_neighbours(p);
                let mut nb = [l as u32; 6];
                let mut cf = [0.0; 6];
                for (f, q) in candidates.iter().enumerate() {
                    if let Some(q) = *q {
                        if local_map[q] != u32::MAX {
                            nb[f] = local_map[q];
                            cf[f] = FaceMean::Harmonic.eval(e[l], e[local_map[q] as usize]);
                        }
                    }
                }
                (nb, cf)
            })
            .unzip();
        for &c in &cells {
            local[c] = u32::MAX;
        }
        Band {
            cells,
            e,
            nbr,
            coef,
            inv_h2: 1.0 / (grid.h * grid.h),
            grid_len: n,
        }
    }

    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The neighbours (band-local, the cell itself where there is no face) and harmonic face
    /// coefficients (0 there) of band cell `l`: (K u)_l = Σ_f coef_f (u_l − u_nbr(f)) / h².
    pub fn faces(&self, l: usize) -> (&[u32; 6], &[f64; 6]) {
        (&self.nbr[l], &self.coef[l])
    }

    /// out = K u = −∇·(E∇u) on the band (zero flux across its edge).
    pub fn k_apply(&self, u: &[f64], out: &mut [f64]) {
        assert_eq!(u.len(), self.len());
        assert_eq!(out.len(), self.len());
        for_each_indexed(out, |l, v| {
            let up = u[l];
            let (nb, cf) = (&self.nbr[l], &self.coef[l]);
            let mut s = 0.0;
            for f in 0..6 {
                s += cf[f] * (u[nb[f] as usize] - up);
            }
            *v = -(s * self.inv_h2);
        });
    }

    /// K u as a new vector.
    pub fn k(&self, u: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.len()];
        self.k_apply(u, &mut out);
        out
    }

    /// Λu = E⁻¹K u on the band.
    pub fn lambda(&self, u: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.len()];
        self.lambda_into(u, &mut out);
        out
    }

    /// out = Λu = E⁻¹Ku into a band vector.
    pub fn lambda_into(&self, u: &[f64], out: &mut [f64]) {
        self.k_apply(u, out);
        out.iter_mut().zip(&self.e).for_each(|(o, e)| *o /= e);
    }

    /// Δ_κ u = E⁻¹∇·(E∇u) = −Λu on the band.
    pub fn lap_e(&self, u: &[f64]) -> Vec<f64> {
        let mut out = self.lambda(u);
        out.iter_mut().for_each(|o| *o = -*o);
        out
    }

    /// The band values of a grid vector.
    pub fn gather(&self, full: &[f64]) -> Vec<f64> {
        assert_eq!(full.len(), self.grid_len);
        self.cells.iter().map(|&c| full[c]).collect()
    }

    /// A grid vector equal to `outside` off the band and to `band` on it.
    pub fn scatter(&self, band: &[f64], outside: &[f64]) -> Vec<f64> {
        assert_eq!(band.len(), self.len());
        let mut full = outside.to_vec();
        for (&c, &v) in self.cells.iter().zip(band) {
            full[c] = v;
        }
        full
    }

    /// A grid vector equal to 0 off the band and to `band` on it.
    pub fn scatter_zero(&self, band: &[f64]) -> Vec<f64> {
        let mut full = vec![0.0; self.grid_len];
        for (&c, &v) in self.cells.iter().zip(band) {
            full[c] = v;
        }
        full
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_full_grid_operator() {
        // A band with holes, walls and isolated cells; E spans 10 orders of magnitude.
        let grid = Grid::new([9, 7, 6], 0.37, [0.0; 3]).unwrap();
        let n = grid.len();
        let e: Vec<f64> = (0..n)
            .map(|i| {
                if (i * 31) % 7 < 2 {
                    0.0
                } else {
                    10f64.powi(-(((i * 13) % 11) as i32))
                }
            })
            .collect();
        let u: Vec<f64> = (0..n)
            .map(|i| ((i * 7919) % 23) as f64 / 23.0 - 0.4)
            .collect();
        let band = Band::new(&grid, &e);
        assert!(band.len() > n / 2 && band.len() < n);
        let mut full = vec![0.0; n];
        grid.div_a_grad(&e, &u, &mut full).unwrap();
        let ku = band.k(&band.gather(&u));
        for (l, &c) in band.cells.iter().enumerate() {
            assert_eq!(ku[l], -full[c], "cell {c}");
        }
        // Symmetric and K1 = 0 (mass conservation) on the band alone.
        let ones = vec![1.0; band.len()];
        assert!(band.k(&ones).iter().all(|v| *v == 0.0));
        let v: Vec<f64> = (0..band.len())
            .map(|l| ((l * 37) % 11) as f64 - 5.0)
            .collect();
        let (uk, vk) = (band.k(&band.gather(&u)), band.k(&v));
        let a: f64 = v.iter().zip(&uk).map(|(x, y)| x * y).sum();
        let b: f64 = band.gather(&u).iter().zip(&vk).map(|(x, y)| x * y).sum();
        assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{a} vs {b}");
    }
}
