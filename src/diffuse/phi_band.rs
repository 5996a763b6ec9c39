//! The φ band: the cells where the phase field is not at its bulk value, as a compact cell list.
//!
//! Away from the interface the tanh profile is 1 − φ ≈ e^{−√2 d/κ} inside and φ ≈ e^{−√2 d/κ}
//! outside, d the distance to the layer. The φ step of [`super::evolution`] solves for the
//! correction φ − φ_m on the **core** C = {min(|φ_m|, |1 − φ_m|) > tol} (off bulk by more than
//! `tol`, overshoots below 0 or above 1 included; non-finite values too), dilated by `pad` face layers, and
//! holds every other cell at its value: a cell outside C sits within `tol` of 0 or 1, and
//! the linearised step changes such a cell by about its own distance from bulk, so holding it
//! costs at most ≈ tol in φ there (tol = 10⁻⁵ by default: half-width d = κ ln(10⁵)/√2 ≈ 4.9
//! at κ = 0.6).
//! C is rebuilt from φ_m at every step, so it follows the interface; the values live in the
//! grid vectors, so a rebuild carries them over exactly.
//!
//! The fourth-order φ operator reaches two cells: on C it needs w = κΔφ − κ⁻¹G''φ on C and
//! on its **ghost** ring G (face neighbours of C outside it). [`PhiBand`] lists C then G, with
//! the face neighbours of each cell as local indices: the cell itself at a box wall (no face:
//! zero flux, as in [`Grid::laplacian`]) and the zero slot `len()` outside C ∪ G (the correction
//! vanishes there). The band Laplacian of a zero-extended vector is then equal to the grid
//! Laplacian on the listed cells, face by face in the same order (test
//! `band_laplacian_matches_the_grid`).

use super::grid::Grid;
use super::par::for_each_indexed;
use rayon::prelude::*;
use std::cell::RefCell;

/// `f(x, r, out)`: out = r − Qx for the operator Q a cycle smooths.
pub type ResidualFn<'a> = dyn Fn(&[f64], &[f64], &mut [f64]) + 'a;

pub struct PhiBand {
    /// Grid index of each cell: the core C (ascending), then the ghost ring G (ascending).
    pub cells: Vec<usize>,
    /// |C|, the number of unknowns.
    pub n_core: usize,
    /// Face neighbours (−x, +x, −y, +y, −z, +z) as local indices; self at a wall, `len()`
    /// outside C ∪ G.
    nbr: Vec<[u32; 6]>,
    /// Number of faces (non-wall neighbours) of each core cell.
    faces: Vec<u8>,
    /// Colour of each core cell for red–black Gauss–Seidel: i + j + k even (face neighbours
    /// have the other colour).
    red: Vec<bool>,
    inv_h2: f64,
    grid_len: usize,
}

/// Whole-grid maps used while building a [`PhiBand`], kept between builds so that a step does
/// not allocate and zero two grid-sized arrays; all zero between builds.
#[derive(Default)]
pub struct PhiBandMaps {
    mark: Vec<u8>,
    local: Vec<u32>,
}

impl PhiBand {
    /// The band of `phi`: C = {min(|φ|, |1 − φ|) > tol} dilated by `pad` face layers, and its
    /// ghost ring.
    pub fn new(grid: &Grid, phi: &[f64], tol: f64, pad: usize) -> Self {
        Self::new_in(grid, phi, tol, pad, &mut PhiBandMaps::default())
    }

    /// As [`PhiBand::new`], with the grid maps of `maps` (left zero again).
    pub fn new_in(grid: &Grid, phi: &[f64], tol: f64, pad: usize, maps: &mut PhiBandMaps) -> Self {
        assert_eq!(phi.len(), grid.len(), "phi band: φ has the grid's length");
        let n = grid.len();
        if maps.mark.len() != n {
            maps.mark = vec![0; n];
            maps.local = vec![0; n];
        }
        let neighbours = |p: usize| grid.face_neighbours(p);
        // One pass over φ for the cells off bulk; the dilation, the ghost ring and the local
        // indices touch only the band and its neighbours (the maps are kept across steps in
        // `PhiBandMaps` and reset on the listed cells only).
        let seeds: Vec<usize> = phi
            .par_iter()
            .enumerate()
            .filter(|(_, &f)| !f.is_finite() || f.abs().min((1.0 - f).abs()) > tol)
            .map(|(p, _)| p)
            .collect();
        // 0: outside, 1: core, 2: ghost.
        let mark = &mut maps.mark;
        for &p in &seeds {
            mark[p] = 1;
        }
        // Breadth-first by face layers: the cells within `pad` faces of a seed.
        let mut core = seeds.clone();
        let mut front = seeds;
        for _ in 0..pad {
            let mut next = Vec::new();
            for &p in &front {
                for q in neighbours(p).into_iter().flatten() {
                    if mark[q] == 0 {
                        mark[q] = 1;
                        next.push(q);
                    }
                }
            }
            core.extend_from_slice(&next);
            front = next;
        }
        core.sort_unstable();
        let mut ghost = Vec::new();
        for &p in &core {
            for q in neighbours(p).into_iter().flatten() {
                if mark[q] == 0 {
                    mark[q] = 2;
                    ghost.push(q);
                }
            }
        }
        ghost.sort_unstable();
        let n_core = core.len();
        let mut cells = core;
        cells.extend(ghost);
        assert!(
            cells.len() < u32::MAX as usize,
            "phi band: too many cells for u32 indices"
        );
        let zero = cells.len() as u32;
        // Local index + 1, 0 off the band.
        let local = &mut maps.local;
        for (l, &c) in cells.iter().enumerate() {
            local[c] = l as u32 + 1;
        }
        let local = &*local;
        let nbr: Vec<[u32; 6]> = cells
            .par_iter()
            .enumerate()
            .map(|(l, &p)| {
                let mut nb = [l as u32; 6];
                for (f, q) in neighbours(p).iter().enumerate() {
                    if let Some(q) = *q {
                        nb[f] = if local[q] == 0 { zero } else { local[q] - 1 };
                    }
                }
                nb
            })
            .collect();
        let faces = (0..n_core)
            .map(|l| nbr[l].iter().filter(|&&q| q as usize != l).count() as u8)
            .collect();
        let red = cells[..n_core]
            .iter()
            .map(|&c| grid.ijk(c).iter().sum::<usize>().is_multiple_of(2))
            .collect();
        // Every cell marked or indexed is listed.
        for &c in &cells {
            maps.mark[c] = 0;
            maps.local[c] = 0;
        }
        PhiBand {
            cells,
            n_core,
            nbr,
            faces,
            red,
            inv_h2: 1.0 / (grid.h * grid.h),
            grid_len: n,
        }
    }

    /// Cells listed (core and ghost).
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// Faces of core cell `l` that are not box walls.
    pub fn faces(&self, l: usize) -> f64 {
        f64::from(self.faces[l])
    }

    /// out[l] = Δu at the first `out.len()` listed cells; `u` has `len() + 1` entries, the last
    /// (the zero slot) 0.
    pub fn laplacian(&self, u: &[f64], out: &mut [f64]) {
        assert_eq!(u.len(), self.len() + 1);
        assert!(out.len() <= self.len());
        for_each_indexed(out, |l, v| {
            let up = u[l];
            let mut s = 0.0;
            for &q in &self.nbr[l] {
                s += u[q as usize] - up;
            }
            *v = s * self.inv_h2;
        });
    }

    /// y = a Δx + m x on the core, x a core vector (zero outside the core).
    pub fn second_order(&self, a: f64, m: &[f64], x: &[f64], y: &mut [f64]) {
        self.second_order_map(a, m, x, y, |_, v| v);
    }

    /// out = r − (a Δx + m x) on the core: the residual of [`PhiBand::second_order`] in one pass,
    /// bitwise r − y for its y.
    pub fn second_order_residual(&self, a: f64, m: &[f64], x: &[f64], r: &[f64], out: &mut [f64]) {
        assert_eq!(r.len(), self.n_core);
        self.second_order_map(a, m, x, out, |l, v| r[l] - v);
    }

    /// out_l = f(l, (a Δx + m x)_l) on the core.
    #[inline]
    fn second_order_map(
        &self,
        a: f64,
        m: &[f64],
        x: &[f64],
        out: &mut [f64],
        f: impl Fn(usize, f64) -> f64 + Sync,
    ) {
        let nc = self.n_core;
        assert!(x.len() == nc && out.len() == nc && m.len() == nc);
        for_each_indexed(out, |l, v| {
            let up = x[l];
            let mut s = 0.0;
            for &q in &self.nbr[l] {
                let q = q as usize;
                s += if q < nc { x[q] } else { 0.0 } - up;
            }
            *v = f(l, a * (s * self.inv_h2) + m[l] * up);
        });
    }

    /// One red–black Gauss–Seidel half-sweep for Qz = r, Q = m + d Σ_faces (z_l − z_q) on the
    /// core (d the face coefficient, `inv_diag` 1/(m + d·faces)): out_l = (r_l + d Σ z_q)·inv_diag_l
    /// on the cells of colour `red`, z_l on the others. Every face neighbour of an updated cell has
    /// the other colour, so this is the in-place sweep, computed in parallel into `out`.
    fn rb_half_sweep(
        &self,
        d: f64,
        inv_diag: &[f64],
        red: bool,
        r: &[f64],
        z: &[f64],
        out: &mut [f64],
    ) {
        let nc = self.n_core;
        assert!(r.len() == nc && z.len() == nc && out.len() == nc && inv_diag.len() == nc);
        for_each_indexed(out, |l, v| {
            if self.red[l] != red {
                *v = z[l];
                return;
            }
            let mut s = 0.0;
            for &q in &self.nbr[l] {
                let q = q as usize;
                if q < nc && q != l {
                    s += z[q];
                }
            }
            *v = (r[l] + d * s) * inv_diag[l];
        });
    }

    /// The listed cells' values of a grid vector.
    pub fn gather(&self, full: &[f64]) -> Vec<f64> {
        assert_eq!(full.len(), self.grid_len);
        self.cells.iter().map(|&c| full[c]).collect()
    }

    /// The core values of a grid vector.
    pub fn gather_core(&self, full: &[f64]) -> Vec<f64> {
        assert_eq!(full.len(), self.grid_len);
        self.cells[..self.n_core].iter().map(|&c| full[c]).collect()
    }

    /// `full` with `core` added on the core cells.
    pub fn add_core(&self, core: &[f64], full: &mut [f64]) {
        assert_eq!(core.len(), self.n_core);
        assert_eq!(full.len(), self.grid_len);
        for (&c, &v) in self.cells.iter().zip(core) {
            full[c] += v;
        }
    }

    /// A core vector extended by zeros to the listed cells and the zero slot.
    pub fn extend_core(&self, core: &[f64], ext: &mut Vec<f64>) {
        assert_eq!(core.len(), self.n_core);
        ext.clear();
        ext.extend_from_slice(core);
        ext.resize(self.len() + 1, 0.0);
    }
}

/// The coefficients of the band operator c₀ + κ⁻¹ L K L, L = −κΔ + κ⁻¹ diag(G''), on the listed
/// cells (core then ghost).
#[derive(Clone, Copy)]
pub struct FourthOrder<'a> {
    pub c0: f64,
    pub kappa: f64,
    pub ddg: &'a [f64],
    pub kn: &'a [f64],
}

/// A coarse space for second-order operators on the band's core whose slow modes are a known
/// profile times a function that varies slowly along the interface (aggregation with a given
/// near-null vector, as in smoothed-aggregation multigrid): the core is cut into blocks of
/// `block`³ grid cells, and coarse function a is the near-null vector n restricted to block a.
/// For the band operator Q = κ^{-½}(−κΔ + κ⁻¹G''(φ_m)) + √c₀K^{-½} these slow modes are the
/// shape modes φ_m'·f: n = φ_m(1 − φ_m), proportional to φ' for the tanh profile. The Galerkin
/// matrix PᵀQP is factorised once per step (sparse Cholesky), so the two-level cycle of
/// [`CoarseSpace::cycle`] removes them exactly in the coarse space whatever their number; or,
/// built by [`CoarseSpace::three_level`], PᵀQP is itself solved by one symmetric two-level cycle
/// ([`Lower`]), so that the fine blocks can be small.
pub struct CoarseSpace {
    /// Block of each core cell, `u32::MAX` where it carries no coarse function.
    agg: Vec<u32>,
    /// n on each core cell.
    basis: Vec<f64>,
    /// The core cells of block a, ascending: `members[member_start[a]..member_start[a + 1]]`.
    /// The restriction sums them in this order, that of a serial pass over the core.
    member_start: Vec<u32>,
    members: Vec<u32>,
    n_coarse: usize,
    coarse: CoarseSolve,
    /// Scratch of [`CoarseSpace::cycle`], [`CoarseSpace::cycle_red_black`] and
    /// [`CoarseSpace::correct`] (residual, coarse vector, sweep vector), kept across applications.
    scratch: RefCell<[Vec<f64>; 3]>,
}

/// The cells of each of the `n` blocks of `agg` (`u32::MAX`: none), ascending, as CSR: block a
/// has `members[start[a]..start[a + 1]]`. Also the red children of the density multigrid.
pub(super) fn block_members(agg: &[u32], n: usize) -> (Vec<u32>, Vec<u32>) {
    let mut start = vec![0u32; n + 1];
    for &a in agg.iter().filter(|&&a| a != u32::MAX) {
        start[a as usize + 1] += 1;
    }
    for a in 0..n {
        start[a + 1] += start[a];
    }
    let mut fill = start.clone();
    let mut members = vec![0u32; start[n] as usize];
    for (l, &a) in agg.iter().enumerate().filter(|(_, &a)| a != u32::MAX) {
        members[fill[a as usize] as usize] = l as u32;
        fill[a as usize] += 1;
    }
    (start, members)
}

/// The CSR matrix of rows given as (column → value) maps, columns ascending.
fn csr_of_rows(rows: &[std::collections::BTreeMap<usize, f64>]) -> crate::assembly::Csr {
    let mut row_ptr = vec![0usize];
    let (mut col_idx, mut val) = (Vec::new(), Vec::new());
    for r in rows {
        for (&c, &v) in r {
            col_idx.push(c);
            val.push(v);
        }
        row_ptr.push(col_idx.len());
    }
    crate::assembly::Csr {
        n: rows.len(),
        row_ptr,
        col_idx,
        val,
    }
}

/// How the coarse problem PᵀQP of a [`CoarseSpace`] is solved.
enum CoarseSolve {
    /// Sparse Cholesky: the two-level cycle.
    Exact(crate::solvers::direct::Cholesky),
    /// One symmetric two-level cycle: the three-level cycle.
    Cycle(Box<Lower>),
}

/// The coarse level of the three-level cycle: A₁ = PᵀQP (CSR, columns ascending), its damped
/// Jacobi smoother, and the exact correction on groups of coarse functions: A₂ = R Ã₁ Rᵀ, R
/// summing each group, Ã₁ = A₁ with its couplings between groups scaled by `stiffness` and the
/// rest of them moved onto the diagonal (row sums kept; Ã₁ = A₁ at `stiffness` = 1, the
/// Galerkin matrix).
pub struct Lower {
    a1: crate::assembly::Csr,
    inv_diag: Vec<f64>,
    /// Group of each coarse function.
    group: Vec<u32>,
    n_groups: usize,
    chol: crate::solvers::direct::Cholesky,
    omega: f64,
    sweeps: usize,
    /// The scale of the couplings between groups in A₂ (1 where the scaled A₂ was not positive
    /// definite); read by the tests.
    #[cfg_attr(not(test), allow(dead_code))]
    stiffness: f64,
    /// Right-hand side, iterate, A₁ times the iterate, group vector; kept across solves.
    scratch: RefCell<[Vec<f64>; 4]>,
}

/// The smoother and coarsest matrix of a [`Lower`] cycle: `sweeps` damped Jacobi sweeps of
/// weight `omega`, the couplings between groups scaled by `stiffness` in A₂.
#[derive(Clone, Copy, Debug)]
pub struct LowerCycle {
    pub omega: f64,
    pub sweeps: usize,
    pub stiffness: f64,
}

impl Lower {
    /// `None` when A₁ has a diagonal entry that is not positive and finite, or A₂ is not
    /// positive definite. A scaled A₂ (`stiffness` < 1) is positive definite where the row sums
    /// of A₁ are not negative; where it is not, the Galerkin A₂ (`stiffness` 1) is used instead.
    /// `sweeps` ≥ 1 (the cycle is symmetric only with as many sweeps after the correction as
    /// before).
    fn new(
        rows: Vec<std::collections::BTreeMap<usize, f64>>,
        group: Vec<u32>,
        n_groups: usize,
        LowerCycle {
            omega,
            sweeps,
            stiffness,
        }: LowerCycle,
    ) -> Option<Self> {
        assert!(sweeps >= 1, "the lower cycle needs at least one sweep");
        let mut inv_diag = vec![0.0; rows.len()];
        for (a, r) in rows.iter().enumerate() {
            inv_diag[a] = 1.0 / r.get(&a).copied().unwrap_or(0.0);
        }
        if inv_diag.iter().any(|d| !(d.is_finite() && *d > 0.0)) {
            return None;
        }
        // A₂ = R Ã₁ Rᵀ: the couplings between groups times `s`, the rest onto the diagonal.
        let coarsest = |s: f64| {
            let mut rows2: Vec<std::collections::BTreeMap<usize, f64>> =
                vec![Default::default(); n_groups];
            for (a, r) in rows.iter().enumerate() {
                for (&b, &v) in r {
                    let (ga, gb) = (group[a] as usize, group[b] as usize);
                    // At s = 1 exactly the Galerkin sums, in the order of version 3.
                    if ga == gb || s == 1.0 {
                        *rows2[ga].entry(gb).or_insert(0.0) += v;
                    } else {
                        *rows2[ga].entry(gb).or_insert(0.0) += s * v;
                        *rows2[ga].entry(ga).or_insert(0.0) += (1.0 - s) * v;
                    }
                }
            }
            crate::solvers::direct::Cholesky::new(&csr_of_rows(&rows2)).ok()
        };
        let (chol, stiffness) = match coarsest(stiffness) {
            Some(c) => (c, stiffness),
            None if stiffness != 1.0 => (coarsest(1.0)?, 1.0),
            None => return None,
        };
        Some(Lower {
            a1: csr_of_rows(&rows),
            inv_diag,
            group,
            n_groups,
            chol,
            omega,
            sweeps,
            stiffness,
            scratch: RefCell::new(Default::default()),
        })
    }

    /// y = A₁x, in parallel chunks of rows on large levels (bitwise the serial product).
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        let a = &self.a1;
        for_each_indexed(y, |i, v| {
            let mut s = 0.0;
            for k in a.row_ptr[i]..a.row_ptr[i + 1] {
                s += a.val[k] * x[a.col_idx[k]];
            }
            *v = s;
        });
    }

    /// rc ← C rc, C one symmetric two-level cycle for A₁ from 0.
    fn solve(&self, rc: &mut [f64]) {
        let n = rc.len();
        let [mut r, mut z, mut t, mut r2] = std::mem::take(&mut *self.scratch.borrow_mut());
        r.clear();
        r.extend_from_slice(rc);
        z.resize(n, 0.0);
        t.resize(n, 0.0);
        let (w, d) = (self.omega, &self.inv_diag);
        for i in 0..n {
            z[i] = w * d[i] * r[i];
        }
        let sweep = |z: &mut [f64], t: &mut [f64]| {
            self.apply(z, t);
            for i in 0..n {
                z[i] += w * d[i] * (r[i] - t[i]);
            }
        };
        for _ in 1..self.sweeps {
            sweep(&mut z, &mut t);
        }
        self.apply(&z, &mut t);
        r2.clear();
        r2.resize(self.n_groups, 0.0);
        for i in 0..n {
            r2[self.group[i] as usize] += r[i] - t[i];
        }
        if self.chol.solve_in_place(&mut r2).is_ok() {
            for i in 0..n {
                z[i] += r2[self.group[i] as usize];
            }
        }
        for _ in 0..self.sweeps {
            sweep(&mut z, &mut t);
        }
        rc.copy_from_slice(&z);
        *self.scratch.borrow_mut() = [r, z, t, r2];
    }
}

impl CoarseSpace {
    /// The Galerkin coarse matrix of the 7-point operator
    /// (Qx)_l = mass_l x_l + diff Σ_faces (x_l − x_q) (x = 0 outside the core, no wall faces):
    /// `diff` is the face coefficient (κ^½/h² for Q). Blocks whose n stays below
    /// 10⁻³ max n are left out. `None` when the coarse matrix is not positive definite.
    /// The blocks of the core (`block`³ grid cells) on which n reaches 10⁻³ max |n|: the
    /// coarse index of each core cell (`u32::MAX` outside them) and their number.
    fn aggregates(
        band: &PhiBand,
        grid: &Grid,
        block: usize,
        near_null: &[f64],
    ) -> (Vec<u32>, usize) {
        let nc = band.n_core;
        let nmax = near_null.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        let bn = grid.n.map(|m| m.div_ceil(block));
        let block_of = |c: usize| {
            let [i, j, k] = grid.ijk(c);
            i / block + bn[0] * (j / block + bn[1] * (k / block))
        };
        let mut active = vec![false; bn[0] * bn[1] * bn[2]];
        for l in 0..nc {
            if nmax > 0.0 && near_null[l].abs() >= 1e-3 * nmax {
                active[block_of(band.cells[l])] = true;
            }
        }
        let mut index = vec![u32::MAX; active.len()];
        let mut n_coarse = 0usize;
        for (b, &a) in active.iter().enumerate() {
            if a {
                index[b] = n_coarse as u32;
                n_coarse += 1;
            }
        }
        (
            (0..nc).map(|l| index[block_of(band.cells[l])]).collect(),
            n_coarse,
        )
    }

    fn from_rows(
        agg: Vec<u32>,
        near_null: &[f64],
        rows: Vec<std::collections::BTreeMap<usize, f64>>,
    ) -> Option<Self> {
        let n_coarse = rows.len();
        if n_coarse == 0 {
            return None;
        }
        let chol = crate::solvers::direct::Cholesky::new(&csr_of_rows(&rows)).ok()?;
        let (member_start, members) = block_members(&agg, n_coarse);
        Some(CoarseSpace {
            agg,
            basis: near_null.to_vec(),
            member_start,
            members,
            n_coarse,
            coarse: CoarseSolve::Exact(chol),
            scratch: RefCell::new(Default::default()),
        })
    }

    /// The Galerkin coarse matrix of the 7-point operator
    /// (Qx)_l = mass_l x_l + diff Σ_faces (x_l − x_q) (x = 0 outside the core, no wall faces):
    /// `diff` is the face coefficient (κ^½/h² for Q). `None` when the coarse matrix is empty or
    /// not positive definite.
    pub fn new(
        band: &PhiBand,
        grid: &Grid,
        block: usize,
        near_null: &[f64],
        mass: &[f64],
        diff: f64,
    ) -> Option<Self> {
        let (agg, rows) = Self::second_order_rows(band, grid, block, near_null, mass, diff);
        Self::from_rows(agg, near_null, rows)
    }

    /// The coarse space of [`CoarseSpace::new`] with its Galerkin matrix A₁ = PᵀQP solved not
    /// exactly but by one symmetric two-level cycle ([`Lower`], parameters `lower`): damped
    /// Jacobi sweeps on A₁, an exact correction on the 2³ groups of blocks (piecewise-constant
    /// transfer, A₂ factorised), as many sweeps back. The cycle of [`CoarseSpace::cycle`] stays
    /// symmetric, and positive definite when the sweeps converge. `None` as for `new`.
    pub fn three_level(
        band: &PhiBand,
        grid: &Grid,
        block: usize,
        near_null: &[f64],
        mass: &[f64],
        diff: f64,
        lower: LowerCycle,
    ) -> Option<Self> {
        let (agg, rows) = Self::second_order_rows(band, grid, block, near_null, mass, diff);
        let n1 = rows.len();
        if n1 == 0 {
            return None;
        }
        // Group of each coarse function: its block's coordinates halved, numbered in grid order.
        let mut group_key = vec![0usize; n1];
        let bn2 = grid.n.map(|m| m.div_ceil(2 * block));
        for (l, &a) in agg.iter().enumerate() {
            if a != u32::MAX {
                let [i, j, k] = grid.ijk(band.cells[l]).map(|v| v / (2 * block));
                group_key[a as usize] = i + bn2[0] * (j + bn2[1] * k);
            }
        }
        let mut keys = group_key.clone();
        keys.sort_unstable();
        keys.dedup();
        let group: Vec<u32> = group_key
            .iter()
            .map(|k| keys.binary_search(k).unwrap() as u32)
            .collect();
        let lower = Lower::new(rows, group, keys.len(), lower)?;
        let (member_start, members) = block_members(&agg, n1);
        Some(CoarseSpace {
            agg,
            basis: near_null.to_vec(),
            member_start,
            members,
            n_coarse: n1,
            coarse: CoarseSolve::Cycle(Box::new(lower)),
            scratch: RefCell::new(Default::default()),
        })
    }

    /// The blocks of [`CoarseSpace::aggregates`] and the rows of PᵀQP for the 7-point operator
    /// of [`CoarseSpace::new`].
    fn second_order_rows(
        band: &PhiBand,
        grid: &Grid,
        block: usize,
        near_null: &[f64],
        mass: &[f64],
        diff: f64,
    ) -> (Vec<u32>, Vec<std::collections::BTreeMap<usize, f64>>) {
        let nc = band.n_core;
        assert_eq!(near_null.len(), nc);
        assert_eq!(mass.len(), nc);
        let (agg, n_coarse) = Self::aggregates(band, grid, block, near_null);
        // Coarse entries (a, b) += n_l Q_lq n_q over the core cells and their core faces.
        let mut rows: Vec<std::collections::BTreeMap<usize, f64>> =
            vec![Default::default(); n_coarse];
        for l in 0..nc {
            let a = agg[l];
            if a == u32::MAX {
                continue;
            }
            let nl = near_null[l];
            let diag = mass[l] + diff * band.faces(l);
            *rows[a as usize].entry(a as usize).or_insert(0.0) += nl * diag * nl;
            for &q in &band.nbr[l] {
                let q = q as usize;
                if q == l || q >= nc || agg[q] == u32::MAX {
                    continue;
                }
                *rows[a as usize].entry(agg[q] as usize).or_insert(0.0) -= nl * diff * near_null[q];
            }
        }
        (agg, rows)
    }

    /// The Galerkin coarse matrix of the fourth-order band operator c₀ + κ⁻¹ L K L,
    /// L = −κΔ + κ⁻¹ diag(G'') on core ∪ ghost with the core vector zero-extended, K = diag(κ_N):
    /// PᵀAP = c₀PᵀP + κ⁻¹(LP)ᵀK(LP), exact because L's rows on the ghost ring see all of LP.
    /// `ddg` and `kn` are given on the listed cells (core then ghost).
    pub fn fourth_order(
        band: &PhiBand,
        grid: &Grid,
        block: usize,
        near_null: &[f64],
        op: FourthOrder<'_>,
    ) -> Option<Self> {
        let FourthOrder { c0, kappa, ddg, kn } = op;
        let (nc, ne) = (band.n_core, band.len());
        assert_eq!(near_null.len(), nc);
        assert_eq!(ddg.len(), ne);
        assert_eq!(kn.len(), ne);
        let (agg, n_coarse) = Self::aggregates(band, grid, block, near_null);
        let diff = kappa / (grid.h * grid.h);
        let mut rows: Vec<std::collections::BTreeMap<usize, f64>> =
            vec![Default::default(); n_coarse];
        let mut lp: Vec<(u32, f64)> = Vec::with_capacity(7);
        for i in 0..ne {
            // Row i of LP: (LP)_{i,a} = −κ/h² (Σ_{faces q in a} n_q − faces_i n_i [i ∈ a]) + κ⁻¹G''_i n_i [i ∈ a].
            lp.clear();
            let mut add = |a: u32, v: f64| {
                if let Some(e) = lp.iter_mut().find(|e| e.0 == a) {
                    e.1 += v;
                } else {
                    lp.push((a, v));
                }
            };
            let mut faces = 0.0;
            for &q in &band.nbr[i] {
                let q = q as usize;
                if q == i {
                    continue;
                }
                faces += 1.0;
                if q < nc && agg[q] != u32::MAX {
                    add(agg[q], -diff * near_null[q]);
                }
            }
            if i < nc && agg[i] != u32::MAX {
                add(
                    agg[i],
                    diff * faces * near_null[i] + ddg[i] * near_null[i] / kappa,
                );
                // c₀ PᵀP: diagonal, Σ n² over the block.
                *rows[agg[i] as usize].entry(agg[i] as usize).or_insert(0.0) +=
                    c0 * near_null[i] * near_null[i];
            }
            let w = kn[i] / kappa;
            for &(a, va) in &lp {
                for &(b, vb) in &lp {
                    *rows[a as usize].entry(b as usize).or_insert(0.0) += w * va * vb;
                }
            }
        }
        Self::from_rows(agg, near_null, rows)
    }

    pub fn len(&self) -> usize {
        self.n_coarse
    }

    pub fn is_empty(&self) -> bool {
        self.n_coarse == 0
    }

    /// z += P (PᵀQP)⁻¹ Pᵀ r.
    pub fn correct(&self, r: &[f64], z: &mut [f64]) {
        let mut rc = std::mem::take(&mut self.scratch.borrow_mut()[1]);
        self.correct_with(r, z, &mut rc);
        self.scratch.borrow_mut()[1] = rc;
    }

    fn correct_with(&self, r: &[f64], z: &mut [f64], rc: &mut Vec<f64>) {
        rc.clear();
        rc.resize(self.n_coarse, 0.0);
        let (start, members, basis, agg) =
            (&self.member_start, &self.members, &self.basis, &self.agg);
        for_each_indexed(rc, |a, v| {
            let mut s = 0.0;
            for &l in &members[start[a] as usize..start[a + 1] as usize] {
                s += basis[l as usize] * r[l as usize];
            }
            *v = s;
        });
        match &self.coarse {
            CoarseSolve::Exact(chol) => {
                if chol.solve_in_place(rc).is_err() {
                    return;
                }
            }
            CoarseSolve::Cycle(lower) => lower.solve(rc),
        }
        let rc = &*rc;
        for_each_indexed(&mut z[..agg.len()], |l, v| {
            let a = agg[l];
            if a != u32::MAX {
                *v += basis[l] * rc[a as usize];
            }
        });
    }

    /// One symmetric two-level cycle for Qz = r from z = 0 (`q_residual(x, r, out)`:
    /// out = r − Qx): damped Jacobi (weight ω, inverse diagonal `inv_diag`), coarse correction,
    /// damped Jacobi. Symmetric positive definite for SPD Q when the smoother converges, so it
    /// can precondition CG.
    pub fn cycle(
        &self,
        q_residual: &ResidualFn,
        inv_diag: &[f64],
        omega: f64,
        r: &[f64],
        z: &mut [f64],
    ) {
        let n = r.len();
        for_each_indexed(z, |l, v| *v = omega * inv_diag[l] * r[l]);
        let [mut res, mut rc, b] = std::mem::take(&mut *self.scratch.borrow_mut());
        res.resize(n, 0.0);
        q_residual(z, r, &mut res);
        self.correct_with(&res, z, &mut rc);
        q_residual(z, r, &mut res);
        for_each_indexed(z, |l, v| *v += omega * inv_diag[l] * res[l]);
        *self.scratch.borrow_mut() = [res, rc, b];
    }

    /// As [`CoarseSpace::cycle`] with one red–black Gauss–Seidel sweep for the 7-point Q of
    /// `band` (face coefficient `d`) in place of each Jacobi sweep: red then black before the
    /// coarse correction, black then red after it, so that the cycle stays symmetric.
    pub fn cycle_red_black(
        &self,
        band: &PhiBand,
        d: f64,
        q_residual: &ResidualFn,
        inv_diag: &[f64],
        r: &[f64],
        z: &mut [f64],
    ) {
        let n = r.len();
        let [mut res, mut rc, mut b] = std::mem::take(&mut *self.scratch.borrow_mut());
        res.resize(n, 0.0);
        b.resize(n, 0.0);
        // Red from z = 0 (its neighbours are black and still 0), then black.
        for_each_indexed(&mut b, |l, v| {
            *v = if band.red[l] { r[l] * inv_diag[l] } else { 0.0 }
        });
        band.rb_half_sweep(d, inv_diag, false, r, &b, z);
        q_residual(z, r, &mut res);
        self.correct_with(&res, z, &mut rc);
        band.rb_half_sweep(d, inv_diag, false, r, z, &mut b);
        band.rb_half_sweep(d, inv_diag, true, r, &b, z);
        *self.scratch.borrow_mut() = [res, rc, b];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere(n: usize, h: f64, r: f64) -> (Grid, Vec<f64>) {
        let half = 0.5 * n as f64 * h;
        let g = Grid::from_box([-half; 3], [half; 3], h).unwrap();
        let phi = g.sample(|x| {
            let d = r - (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
            0.5 * (1.0 + (d / (2f64.sqrt() * 0.6)).tanh())
        });
        (g, phi)
    }

    #[test]
    fn band_laplacian_matches_the_grid() {
        // A band that touches the walls (r close to the half-width) and one that does not.
        for r in [3.0, 5.5] {
            let (g, phi) = sphere(20, 0.6, r);
            let b = PhiBand::new(&g, &phi, 1e-3, 1);
            assert!(b.n_core > 0 && b.len() > b.n_core && b.len() < g.len());
            // A field that is nonzero on the core only.
            let core: Vec<f64> = (0..b.n_core)
                .map(|l| ((b.cells[l] * 7919) % 1000) as f64 / 1000.0 - 0.5)
                .collect();
            let mut full = vec![0.0; g.len()];
            b.add_core(&core, &mut full);
            let mut lap_full = vec![0.0; g.len()];
            g.laplacian(&full, &mut lap_full).unwrap();
            let mut ext = Vec::new();
            b.extend_core(&core, &mut ext);
            let mut lap = vec![0.0; b.len()];
            b.laplacian(&ext, &mut lap);
            for (l, &c) in b.cells.iter().enumerate() {
                assert_eq!(lap[l], lap_full[c] + 0.0, "cell {c}");
            }
            // Off the listed cells the grid Laplacian of the zero-extended field vanishes.
            let listed: std::collections::HashSet<usize> = b.cells.iter().copied().collect();
            for (c, v) in lap_full.iter().enumerate() {
                if !listed.contains(&c) {
                    assert_eq!(*v, 0.0);
                }
            }
        }
    }

    /// `second_order` on a core vector equals a Δ of its zero extension plus m x, bitwise.
    #[test]
    fn second_order_matches_the_extended_laplacian() {
        let (g, phi) = sphere(20, 0.6, 5.5);
        let b = PhiBand::new(&g, &phi, 1e-3, 1);
        let nc = b.n_core;
        let x: Vec<f64> = (0..nc)
            .map(|l| ((l * 7919) % 1000) as f64 / 1000.0 - 0.5)
            .collect();
        let m: Vec<f64> = (0..nc).map(|l| 0.1 + (l % 13) as f64).collect();
        let mut ext = Vec::new();
        b.extend_core(&x, &mut ext);
        let mut lap = vec![0.0; nc];
        b.laplacian(&ext, &mut lap);
        let mut y = vec![0.0; nc];
        b.second_order(-0.7, &m, &x, &mut y);
        for l in 0..nc {
            assert_eq!(y[l], -0.7 * lap[l] + m[l] * x[l], "cell {l}");
        }
    }

    /// The three-level cycles for Q = −dΔ + m on the core (damped Jacobi with the Galerkin A₂,
    /// red–black Gauss–Seidel with the scaled A₂) are symmetric and positive definite (so they
    /// can precondition CG), and closer to Q⁻¹ than Jacobi alone: one cycle reduces the error of
    /// Qz = r in the Q-norm by a factor well below 1.
    #[test]
    fn three_level_cycles_are_spd_and_contract() {
        let (g, phi) = sphere(24, 0.6, 5.0);
        let b = PhiBand::new(&g, &phi, 1e-4, 2);
        let nc = b.n_core;
        let f: Vec<f64> = b.cells[..nc].iter().map(|&c| phi[c]).collect();
        let near_null: Vec<f64> = f.iter().map(|f| f * (1.0 - f)).collect();
        let d = 0.8;
        let mass: Vec<f64> = (0..nc).map(|l| 0.05 + 0.02 * (l % 5) as f64).collect();
        let inv_h2 = 1.0 / (0.6 * 0.6);
        let inv_diag: Vec<f64> = (0..nc)
            .map(|l| 1.0 / (d * b.faces(l) * inv_h2 + mass[l]))
            .collect();
        let q = |x: &[f64], y: &mut [f64]| b.second_order(-d, &mass, x, y);
        let qr =
            |x: &[f64], r: &[f64], out: &mut [f64]| b.second_order_residual(-d, &mass, x, r, out);
        let dot = |u: &[f64], v: &[f64]| u.iter().zip(v).map(|(a, b)| a * b).sum::<f64>();
        let mut rng = crate::rng::SplitMix64::new(3);
        let mut vecs: Vec<Vec<f64>> = (0..3)
            .map(|_| (0..nc).map(|_| rng.range(-1.0, 1.0)).collect())
            .collect();
        // A shape mode n·f, f varying slowly along the interface: what Jacobi cannot reduce.
        let shape: Vec<f64> = (0..nc)
            .map(|l| {
                let [i, j, k] = g.ijk(b.cells[l]);
                let x = g.centre(i, j, k);
                near_null[l] * (1.0 + 0.5 * x[0] / 5.0 + 0.3 * x[1] * x[2] / 25.0)
            })
            .collect();
        vecs.push(shape.clone());
        // ‖u − C Q u‖_Q / ‖u‖_Q: the error left by one application of C to Qz = Qu from 0.
        let rate = |c: &dyn Fn(&[f64]) -> Vec<f64>, u: &[f64]| {
            let mut qu = vec![0.0; nc];
            q(u, &mut qu);
            let e: Vec<f64> = u.iter().zip(c(&qu)).map(|(x, z)| x - z).collect();
            let mut qe = vec![0.0; nc];
            q(&e, &mut qe);
            (dot(&e, &qe) / dot(u, &qu)).sqrt()
        };
        for red_black in [false, true] {
            let lower = LowerCycle {
                omega: 0.7,
                sweeps: 2,
                stiffness: if red_black { 0.5 } else { 1.0 },
            };
            let cs =
                CoarseSpace::three_level(&b, &g, 2, &near_null, &mass, d * inv_h2, lower).unwrap();
            assert!(matches!(cs.coarse, CoarseSolve::Cycle(_)));
            let c = |r: &[f64]| {
                let mut z = vec![0.0; nc];
                if red_black {
                    cs.cycle_red_black(&b, d * inv_h2, &qr, &inv_diag, r, &mut z);
                } else {
                    cs.cycle(&qr, &inv_diag, 0.7, r, &mut z);
                }
                z
            };
            for u in &vecs {
                let cu = c(u);
                assert!(dot(u, &cu) > 0.0);
                for v in &vecs {
                    let (a, bb) = (dot(v, &cu), dot(u, &c(v)));
                    assert!(
                        (a - bb).abs() <= 1e-12 * (a.abs() + bb.abs()),
                        "red–black {red_black}: {a} vs {bb}"
                    );
                }
                assert!(rate(&c, u) < 0.3, "red–black {red_black}: {}", rate(&c, u));
            }
        }
        // Two Jacobi sweeps alone leave most of the shape mode (0.78 measured; the cycle 0.12).
        let jacobi = |r: &[f64]| {
            let mut z: Vec<f64> = (0..nc).map(|l| 0.7 * inv_diag[l] * r[l]).collect();
            let mut qz = vec![0.0; nc];
            q(&z, &mut qz);
            for l in 0..nc {
                z[l] += 0.7 * inv_diag[l] * (r[l] - qz[l]);
            }
            z
        };
        assert!(rate(&jacobi, &shape) > 0.6, "{}", rate(&jacobi, &shape));
    }

    /// The scaled coarsest matrix of [`Lower`] is kept where it is positive definite and
    /// replaced by the Galerkin one where a negative row sum of A₁ makes it indefinite: A₁ the
    /// path [[1, −c, 0], [−c, 1, −c], [0, −c, 1]], each function its own group, stiffness 0.1.
    /// At c = 0.6 A₁ is positive definite (smallest eigenvalue 1 − 0.6√2) but its middle row sum
    /// is −0.2, so Ã₁ has −0.2 + 1.2·0.1 < 0 on its diagonal; at c = 0.3 every row sum is positive.
    #[test]
    fn lower_cycle_falls_back_to_galerkin_where_the_scaled_matrix_is_indefinite() {
        let path = |c: f64| {
            let mut rows: Vec<std::collections::BTreeMap<usize, f64>> = vec![Default::default(); 3];
            for (a, row) in rows.iter_mut().enumerate() {
                row.insert(a, 1.0);
                if a > 0 {
                    row.insert(a - 1, -c);
                }
                if a < 2 {
                    row.insert(a + 1, -c);
                }
            }
            rows
        };
        let lower = LowerCycle {
            omega: 0.7,
            sweeps: 1,
            stiffness: 0.1,
        };
        let kept = Lower::new(path(0.3), vec![0, 1, 2], 3, lower).unwrap();
        assert_eq!(kept.stiffness, 0.1);
        let fell_back = Lower::new(path(0.6), vec![0, 1, 2], 3, lower).unwrap();
        assert_eq!(fell_back.stiffness, 1.0);
        // With the Galerkin A₂ = A₁ the cycle solves A₁z = r exactly.
        let mut z = vec![1.0, 2.0, 3.0];
        fell_back.solve(&mut z);
        let r = [
            z[0] - 0.6 * z[1],
            -0.6 * z[0] + z[1] - 0.6 * z[2],
            -0.6 * z[1] + z[2],
        ];
        for (a, b) in r.iter().zip([1.0, 2.0, 3.0]) {
            assert!((a - b).abs() < 1e-12, "{r:?}");
        }
    }

    #[test]
    fn core_holds_every_cell_off_bulk_and_grows_with_pad() {
        let (g, phi) = sphere(24, 0.6, 4.0);
        let tol = 1e-4;
        let b0 = PhiBand::new(&g, &phi, tol, 0);
        let b2 = PhiBand::new(&g, &phi, tol, 2);
        let core0: std::collections::HashSet<usize> =
            b0.cells[..b0.n_core].iter().copied().collect();
        for (c, f) in phi.iter().enumerate() {
            assert_eq!(core0.contains(&c), *f > tol && *f < 1.0 - tol);
        }
        // Overshoots past the bulk values by more than tol are in the core, within tol not.
        let mut shot = phi.clone();
        let (far, near) = (shot.len() - 1, 0);
        shot[far] = 1.0 + 2.0 * tol;
        shot[near] = -0.5 * tol;
        let bs = PhiBand::new(&g, &shot, tol, 0);
        assert!(bs.cells[..bs.n_core].contains(&far));
        assert!(!bs.cells[..bs.n_core].contains(&near));
        assert!(b2.n_core > b0.n_core);
        // Every cell of the pad-0 core is in the pad-2 core.
        let core2: std::collections::HashSet<usize> =
            b2.cells[..b2.n_core].iter().copied().collect();
        assert!(core0.is_subset(&core2));
        // Cells are sorted within core and within ghost ring.
        assert!(b2.cells[..b2.n_core].windows(2).all(|w| w[0] < w[1]));
        assert!(b2.cells[b2.n_core..].windows(2).all(|w| w[0] < w[1]));
        // The core is the cells within 2 faces of an off-bulk cell and the ghost ring those at
        // 3: the face distance in a box is the Manhattan distance of the indices.
        let seeds: Vec<[usize; 3]> = core0.iter().map(|&c| g.ijk(c)).collect();
        let ghost2: std::collections::HashSet<usize> =
            b2.cells[b2.n_core..].iter().copied().collect();
        for c in 0..g.len() {
            let [i, j, k] = g.ijk(c);
            let d = seeds
                .iter()
                .map(|s| s[0].abs_diff(i) + s[1].abs_diff(j) + s[2].abs_diff(k))
                .min()
                .unwrap();
            assert_eq!(core2.contains(&c), d <= 2, "cell {c}");
            assert_eq!(ghost2.contains(&c), d == 3, "cell {c}");
        }
    }
}
