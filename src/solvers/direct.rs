//! Sparse direct solvers: a Cholesky factor of a fixed SPD matrix (faer), an LU factorisation
//! whose symbolic phase (ordering, elimination tree, fill pattern) is computed once for a fixed
//! sparsity pattern and reused for every new set of values (faer), and [`ShiftedPairLdl`], the
//! LDLᵀ factors of K − σM for one real and one complex shift on one elimination structure, solved
//! together in one pass (the stabilised stage-one step's resolvents).

use faer::prelude::*;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, SymmetricOrdering,
};
use faer::sparse::linalg::solvers::{Llt, Lu, SymbolicLlt, SymbolicLu};
use faer::sparse::{Argsort, Pair, SparseColMat, SymbolicSparseColMat, Triplet};
use faer::Side;

use crate::assembly::Csr;

/// Errors of the direct solvers.
#[derive(Debug, thiserror::Error)]
pub enum DirectError {
    #[error("sparse matrix construction failed: {0}")]
    Build(String),
    #[error("Cholesky factorisation failed (matrix not positive definite?): {0}")]
    Cholesky(String),
    #[error("LU factorisation failed (singular matrix?): {0}")]
    Lu(String),
    #[error("the solution contains non-finite values")]
    NonFinite,
}

fn to_faer(a: &Csr) -> Result<SparseColMat<usize, f64>, DirectError> {
    let trip: Vec<Triplet<usize, usize, f64>> = a
        .triplets()
        .map(|(i, j, v)| Triplet::new(i, j, v))
        .collect();
    SparseColMat::try_new_from_triplets(a.n, a.n, &trip)
        .map_err(|e| DirectError::Build(format!("{e:?}")))
}

fn check_finite(x: &[f64]) -> Result<(), DirectError> {
    if x.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(DirectError::NonFinite)
    }
}

/// Cholesky factor L Lᵀ of a symmetric positive definite matrix (lower triangle read).
pub struct Cholesky {
    llt: Llt<usize, f64>,
    n: usize,
}

impl Cholesky {
    pub fn new(a: &Csr) -> Result<Self, DirectError> {
        let m = to_faer(a)?;
        let sym = SymbolicLlt::try_new(m.symbolic(), Side::Lower)
            .map_err(|e| DirectError::Cholesky(format!("{e:?}")))?;
        let llt = Llt::try_new_with_symbolic(sym, m.rb(), Side::Lower)
            .map_err(|e| DirectError::Cholesky(format!("{e:?}")))?;
        Ok(Cholesky { llt, n: a.n })
    }

    pub fn solve_in_place(&self, b: &mut [f64]) -> Result<(), DirectError> {
        let mut col = Col::<f64>::from_fn(self.n, |i| b[i]);
        self.llt.solve_in_place(col.as_mat_mut());
        for (i, bi) in b.iter_mut().enumerate() {
            *bi = col[i];
        }
        check_finite(b)
    }
}

/// LDLᵀ factors of K − σ₁M (σ₁ real) and K − σ₂M (σ₂ complex, the factor complex symmetric,
/// not Hermitian) for a symmetric K and a diagonal M, on one elimination structure: both matrices
/// have K's pattern, so one fill-reducing ordering (faer's AMD on that pattern), one elimination
/// tree and one row-index array serve both, and a solve streams the two factors in one pass
/// (per nonzero one index and three values: the real factor's entry and the complex one's).
///
/// The factorisation is Davis' up-looking LDL (no pivoting). It exists for the real factor when
/// K − σ₁M is SPD, and for the complex one when Im σ₂ ≠ 0 and M is positive: then the imaginary
/// part −Im σ₂ M is definite, which every Schur complement inherits, so no pivot vanishes.
///
/// [`ShiftedPairLdl::solve_combination`] returns w₁(K − σ₁M)⁻¹b + 2 Re[w₂(K − σ₂M)⁻¹b] for real b:
/// with σ₂ and its conjugate both among the roots of a real polynomial, this is a partial-fraction
/// solve with p(M⁻¹K)M, see [`crate::pfc`].
pub struct ShiftedPairLdl {
    n: usize,
    /// New index → original index.
    order: Vec<usize>,
    /// Fundamental supernodes (columns with nested patterns), for the solves: supernode t holds
    /// columns `sn_begin[t]..sn_begin[t + 1]`.
    sn_begin: Vec<usize>,
    /// Rows below supernode t (shared by its columns): `below_rows[below_rows_ptr[t]..]`.
    below_rows_ptr: Vec<usize>,
    below_rows: Vec<u32>,
    /// Below-diagonal block of supernode t (width w), starting at `below_val_ptr[t]`: one block
    /// row per entry of `below_rows`, each the real factor's w values, then the complex factor's
    /// w real parts, then its w imaginary parts (contiguous runs for the dot products).
    below_val_ptr: Vec<usize>,
    below_val: Vec<f64>,
    /// Strictly lower triangle of each supernode's diagonal block, column by column, starting at
    /// `tri_ptr[t]`; per nonzero [real factor, complex factor re, complex factor im].
    tri_ptr: Vec<usize>,
    tri_val: Vec<[f64; 3]>,
    /// Per column: [1/d₁, Re 1/d₂, Im 1/d₂].
    dinv: Vec<[f64; 3]>,
    /// Solve workspace, in the new order, and three runs (the parts) of the widest supernode's
    /// width for the block's values.
    work: Vec<[f64; 3]>,
    block: Vec<f64>,
}

/// Σ a_i b_i in four interleaved partial sums (independent chains the compiler can vectorise).
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut s = [0.0f64; 4];
    let (ac, bc) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (x, y) in ac.zip(bc) {
        for k in 0..4 {
            s[k] += x[k] * y[k];
        }
    }
    let mut tail = 0.0;
    for (x, y) in ar.iter().zip(br) {
        tail += x * y;
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

/// s += l z: the real parts as reals, the other two as a complex product.
#[inline(always)]
fn fma3(s: &mut [f64; 3], l: &[f64; 3], z: &[f64; 3]) {
    s[0] += l[0] * z[0];
    s[1] += l[1] * z[1] - l[2] * z[2];
    s[2] += l[1] * z[2] + l[2] * z[1];
}

#[inline(always)]
fn sub3(z: &mut [f64; 3], s: &[f64; 3]) {
    z[0] -= s[0];
    z[1] -= s[1];
    z[2] -= s[2];
}

/// (a + ib)(c + id).
#[inline(always)]
fn cmul(a: f64, b: f64, c: f64, d: f64) -> (f64, f64) {
    (a * c - b * d, a * d + b * c)
}

impl ShiftedPairLdl {
    /// Factor K − σ₁M and K − σ₂M, σ₂ = `sigma2[0]` + i `sigma2[1]`, with M = diag(`m`). K must
    /// be symmetric with its diagonal in the pattern.
    pub fn new(k: &Csr, m: &[f64], sigma1: f64, sigma2: [f64; 2]) -> Result<Self, DirectError> {
        let n = k.n;
        if n >= u32::MAX as usize || m.len() != n {
            return Err(DirectError::Build(format!(
                "{n} unknowns, {} mass entries",
                m.len()
            )));
        }
        // Fill-reducing ordering of K's pattern (faer's AMD, through its symbolic Cholesky).
        let kf = to_faer(k)?;
        let sym = factorize_symbolic_cholesky(
            kf.symbolic(),
            Side::Lower,
            SymmetricOrdering::Amd,
            CholeskySymbolicParams::default(),
        )
        .map_err(|e| DirectError::Cholesky(format!("{e:?}")))?;
        let order: Vec<usize> = match sym.perm() {
            Some(p) => p.arrays().0.to_vec(),
            None => (0..n).collect(),
        };
        let mut inv = vec![0usize; n];
        for (new, &old) in order.iter().enumerate() {
            inv[old] = new;
        }
        // Upper triangle of P K Pᵀ by columns: rows i ≤ k of new column k, with K's values.
        let mut cp = Vec::with_capacity(n + 1);
        let mut ci = Vec::new();
        let mut cx = Vec::new();
        cp.push(0);
        for &old in &order {
            let new = inv[old];
            for q in k.row_ptr[old]..k.row_ptr[old + 1] {
                let i = inv[k.col_idx[q]];
                if i <= new {
                    ci.push(i);
                    cx.push(k.val[q]);
                }
            }
            cp.push(ci.len());
        }
        // Elimination tree and column counts of L.
        const NONE: usize = usize::MAX;
        let mut parent = vec![NONE; n];
        let mut flag = vec![NONE; n];
        let mut lnz = vec![0usize; n];
        for kk in 0..n {
            flag[kk] = kk;
            for &i0 in &ci[cp[kk]..cp[kk + 1]] {
                let mut i = i0;
                while flag[i] != kk {
                    if parent[i] == NONE {
                        parent[i] = kk;
                    }
                    lnz[i] += 1;
                    flag[i] = kk;
                    i = parent[i];
                }
            }
        }
        let mut col_ptr = Vec::with_capacity(n + 1);
        col_ptr.push(0);
        for c in &lnz {
            col_ptr.push(col_ptr.last().unwrap() + c);
        }
        let nnz = col_ptr[n];
        let mut row_idx = vec![0u32; nnz];
        let mut val = vec![[0.0; 3]; nnz];
        let mut dinv = vec![[0.0; 3]; n];
        // Numeric: row kk of L from column kk of the upper triangle (sparse triangular solve
        // along the elimination tree), for both shifts at once.
        let mut y = vec![[0.0f64; 3]; n];
        let mut pattern = vec![0usize; n];
        flag.fill(NONE);
        lnz.fill(0);
        for kk in 0..n {
            let mut top = n;
            flag[kk] = kk;
            for q in cp[kk]..cp[kk + 1] {
                let mut i = ci[q];
                y[i][0] += cx[q];
                y[i][1] += cx[q];
                let mut len = 0;
                while flag[i] != kk {
                    pattern[len] = i;
                    len += 1;
                    flag[i] = kk;
                    i = parent[i];
                }
                while len > 0 {
                    top -= 1;
                    len -= 1;
                    pattern[top] = pattern[len];
                }
            }
            let mk = m[order[kk]];
            let mut d = y[kk];
            d[0] -= sigma1 * mk;
            d[1] -= sigma2[0] * mk;
            d[2] -= sigma2[1] * mk;
            y[kk] = [0.0; 3];
            for &i in &pattern[top..n] {
                let yi = y[i];
                y[i] = [0.0; 3];
                let (p0, p1) = (col_ptr[i], col_ptr[i] + lnz[i]);
                for p in p0..p1 {
                    let r = row_idx[p] as usize;
                    let l = val[p];
                    let (re, im) = cmul(l[1], l[2], yi[1], yi[2]);
                    y[r][0] -= l[0] * yi[0];
                    y[r][1] -= re;
                    y[r][2] -= im;
                }
                let di = dinv[i];
                let l0 = yi[0] * di[0];
                let (l1, l2) = cmul(yi[1], yi[2], di[1], di[2]);
                d[0] -= l0 * yi[0];
                let (re, im) = cmul(l1, l2, yi[1], yi[2]);
                d[1] -= re;
                d[2] -= im;
                row_idx[p1] = kk as u32;
                val[p1] = [l0, l1, l2];
                lnz[i] += 1;
            }
            let abs2 = d[1] * d[1] + d[2] * d[2];
            if !(d[0] > 0.0 && d[0].is_finite() && abs2 > 0.0 && abs2.is_finite()) {
                return Err(DirectError::Cholesky(format!(
                    "shifted LDLᵀ: pivot {kk} is {d:?}"
                )));
            }
            dinv[kk] = [1.0 / d[0], d[1] / abs2, -d[2] / abs2];
        }
        // Supernodal layout for the solves: column j joins j − 1's supernode when its pattern is
        // j − 1's without j (then the supernode's columns share the rows below it).
        let len = |j: usize| col_ptr[j + 1] - col_ptr[j];
        let mut sn_begin = vec![0];
        for j in 1..n {
            let nested = len(j - 1) == len(j) + 1 && row_idx[col_ptr[j - 1]] as usize == j;
            if !nested {
                sn_begin.push(j);
            }
        }
        sn_begin.push(n);
        let n_sn = sn_begin.len() - 1;
        let (mut below_rows_ptr, mut below_val_ptr, mut tri_ptr) = (vec![0], vec![0], vec![0]);
        let (mut below_rows, mut below_val, mut tri_val) = (vec![], vec![], vec![]);
        let mut max_w = 0;
        for t in 0..n_sn {
            let (c0, c1) = (sn_begin[t], sn_begin[t + 1]);
            let w = c1 - c0;
            max_w = max_w.max(w);
            // The last column's rows are the shared pattern below the block.
            let rows = &row_idx[col_ptr[c1 - 1]..col_ptr[c1]];
            below_rows.extend_from_slice(rows);
            for q in 0..rows.len() {
                for part in [0, 1, 2] {
                    for j in c0..c1 {
                        below_val.push(val[col_ptr[j] + (c1 - 1 - j) + q][part]);
                    }
                }
            }
            for j in c0..c1 {
                tri_val.extend_from_slice(&val[col_ptr[j]..col_ptr[j] + (c1 - 1 - j)]);
            }
            below_rows_ptr.push(below_rows.len());
            below_val_ptr.push(below_val.len());
            tri_ptr.push(tri_val.len());
        }
        debug_assert_eq!(below_val.len() / 3 + tri_val.len(), nnz);
        Ok(ShiftedPairLdl {
            n,
            order,
            sn_begin,
            below_rows_ptr,
            below_rows,
            below_val_ptr,
            below_val,
            tri_ptr,
            tri_val,
            dinv,
            work: vec![[0.0; 3]; n],
            block: vec![0.0; 3 * max_w],
        })
    }

    /// Nonzeros of the strictly lower factor (shared by both shifts).
    pub fn nnz_l(&self) -> usize {
        self.below_val.len() / 3 + self.tri_val.len()
    }

    /// x = w₁ (K − σ₁M)⁻¹ b + 2 Re[w₂ (K − σ₂M)⁻¹ b], w₂ = `w2[0]` + i `w2[1]`.
    pub fn solve_combination(
        &mut self,
        b: &[f64],
        w1: f64,
        w2: [f64; 2],
        x: &mut [f64],
    ) -> Result<(), DirectError> {
        let n = self.n;
        assert!(b.len() == n && x.len() == n);
        let z = &mut self.work;
        for (zk, &old) in z.iter_mut().zip(&self.order) {
            *zk = [b[old], b[old], 0.0];
        }
        // L z = b, supernode by supernode: the block's triangle, then each row below it takes
        // the dot product of its block row with the block's solution.
        for t in 0..self.sn_begin.len() - 1 {
            let (c0, c1) = (self.sn_begin[t], self.sn_begin[t + 1]);
            let mut tri = self.tri_val[self.tri_ptr[t]..self.tri_ptr[t + 1]].iter();
            for j in c0..c1 {
                let zj = z[j];
                for zi in &mut z[j + 1..c1] {
                    let mut s = [0.0; 3];
                    fma3(&mut s, tri.next().expect("triangle entry"), &zj);
                    sub3(zi, &s);
                }
            }
            let w = c1 - c0;
            let (top, rest) = z.split_at_mut(c1);
            let (t0, t12) = self.block[..3 * w].split_at_mut(w);
            let (t1, t2) = t12.split_at_mut(w);
            for (j, zj) in top[c0..c1].iter().enumerate() {
                (t0[j], t1[j], t2[j]) = (zj[0], zj[1], zj[2]);
            }
            let rows = &self.below_rows[self.below_rows_ptr[t]..self.below_rows_ptr[t + 1]];
            let vals = &self.below_val[self.below_val_ptr[t]..self.below_val_ptr[t + 1]];
            for (&r, lrow) in rows.iter().zip(vals.chunks_exact(3 * w)) {
                let (lr, lc) = lrow.split_at(w);
                let (cr, ci) = lc.split_at(w);
                let zr = &mut rest[r as usize - c1];
                if w >= 8 {
                    zr[0] -= dot(lr, t0);
                    zr[1] -= dot(cr, t1) - dot(ci, t2);
                    zr[2] -= dot(cr, t2) + dot(ci, t1);
                } else {
                    let mut s = [0.0; 3];
                    for j in 0..w {
                        s[0] += lr[j] * t0[j];
                        s[1] += cr[j] * t1[j] - ci[j] * t2[j];
                        s[2] += cr[j] * t2[j] + ci[j] * t1[j];
                    }
                    sub3(zr, &s);
                }
            }
        }
        // D.
        for (zj, di) in z.iter_mut().zip(&self.dinv) {
            let (re, im) = cmul(zj[1], zj[2], di[1], di[2]);
            *zj = [zj[0] * di[0], re, im];
        }
        // Lᵀ z = D⁻¹(L⁻¹b), supernodes in reverse: the rows below accumulate into one sum per
        // column, then the block's triangle.
        for t in (0..self.sn_begin.len() - 1).rev() {
            let (c0, c1) = (self.sn_begin[t], self.sn_begin[t + 1]);
            let w = c1 - c0;
            let (a0, a12) = self.block[..3 * w].split_at_mut(w);
            let (a1, a2) = a12.split_at_mut(w);
            a0.fill(0.0);
            a1.fill(0.0);
            a2.fill(0.0);
            let rows = &self.below_rows[self.below_rows_ptr[t]..self.below_rows_ptr[t + 1]];
            let vals = &self.below_val[self.below_val_ptr[t]..self.below_val_ptr[t + 1]];
            for (&r, lrow) in rows.iter().zip(vals.chunks_exact(3 * w)) {
                let zr = z[r as usize];
                let (lr, lc) = lrow.split_at(w);
                let (cr, ci) = lc.split_at(w);
                for j in 0..w {
                    a0[j] += lr[j] * zr[0];
                    a1[j] += cr[j] * zr[1] - ci[j] * zr[2];
                    a2[j] += cr[j] * zr[2] + ci[j] * zr[1];
                }
            }
            for (j, zj) in z[c0..c1].iter_mut().enumerate() {
                sub3(zj, &[a0[j], a1[j], a2[j]]);
            }
            let tri = &self.tri_val[self.tri_ptr[t]..self.tri_ptr[t + 1]];
            let mut end = tri.len();
            for j in (c0..c1).rev() {
                let cnt = c1 - 1 - j;
                let col = &tri[end - cnt..end];
                end -= cnt;
                let mut s = [0.0; 3];
                for (l, zi) in col.iter().zip(&z[j + 1..c1]) {
                    fma3(&mut s, l, zi);
                }
                sub3(&mut z[j], &s);
            }
        }
        for (zk, &old) in z.iter().zip(&self.order) {
            x[old] = w1 * zk[0] + 2.0 * (w2[0] * zk[1] - w2[1] * zk[2]);
        }
        check_finite(x)
    }
}

/// LU for a fixed pattern given as a list of (row, col) pairs; values are supplied in the same order
/// (duplicates are summed), and the symbolic factorisation is reused across refactorisations.
pub struct PatternLu {
    n: usize,
    symbolic: SymbolicSparseColMat<usize>,
    argsort: Argsort<usize>,
    symbolic_lu: SymbolicLu<usize>,
    lu: Option<Lu<usize, f64>>,
}

impl PatternLu {
    pub fn new(n: usize, pattern: &[(usize, usize)]) -> Result<Self, DirectError> {
        let pairs: Vec<Pair<usize, usize>> =
            pattern.iter().map(|&(r, c)| Pair::new(r, c)).collect();
        let (symbolic, argsort) = SymbolicSparseColMat::try_new_from_indices(n, n, &pairs)
            .map_err(|e| DirectError::Build(format!("{e:?}")))?;
        let symbolic_lu =
            SymbolicLu::try_new(symbolic.rb()).map_err(|e| DirectError::Lu(format!("{e:?}")))?;
        Ok(PatternLu {
            n,
            symbolic,
            argsort,
            symbolic_lu,
            lu: None,
        })
    }

    /// Numeric factorisation with new values (in the order of the pattern given to `new`).
    pub fn factor(&mut self, values: &[f64]) -> Result<(), DirectError> {
        let m = SparseColMat::new_from_argsort(self.symbolic.clone(), &self.argsort, values)
            .map_err(|e| DirectError::Build(format!("{e:?}")))?;
        let lu = Lu::try_new_with_symbolic(self.symbolic_lu.clone(), m.rb())
            .map_err(|e| DirectError::Lu(format!("{e:?}")))?;
        self.lu = Some(lu);
        Ok(())
    }

    pub fn solve_in_place(&self, b: &mut [f64]) -> Result<(), DirectError> {
        let lu = self
            .lu
            .as_ref()
            .ok_or_else(|| DirectError::Lu("solve before factor".into()))?;
        let mut col = Col::<f64>::from_fn(self.n, |i| b[i]);
        lu.solve_in_place(col.as_mat_mut());
        for (i, bi) in b.iter_mut().enumerate() {
            *bi = col[i];
        }
        check_finite(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tridiag(n: usize, d: f64) -> Csr {
        let nb: Vec<Vec<usize>> = (0..n)
            .map(|i| {
                let mut v = vec![];
                if i > 0 {
                    v.push(i - 1)
                }
                if i + 1 < n {
                    v.push(i + 1)
                }
                v
            })
            .collect();
        let mut a = Csr::from_adjacency(&nb);
        for i in 0..n {
            for k in a.row_ptr[i]..a.row_ptr[i + 1] {
                a.val[k] = if a.col_idx[k] == i { d } else { -1.0 };
            }
        }
        a
    }

    #[test]
    fn cholesky_solves_spd_system() {
        let a = tridiag(50, 2.5);
        let x: Vec<f64> = (0..50).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut b = a.apply(&x);
        Cholesky::new(&a).unwrap().solve_in_place(&mut b).unwrap();
        for (u, v) in b.iter().zip(&x) {
            assert!((u - v).abs() < 1e-12);
        }
    }

    #[test]
    fn shifted_pair_solves_both_shifted_systems() {
        // A 2-D Laplacian-like K (5-point stencil on a 12 × 9 grid) and a varying diagonal M.
        let (nx, ny) = (12, 9);
        let n = nx * ny;
        let nb: Vec<Vec<usize>> = (0..n)
            .map(|v| {
                let (x, y) = (v % nx, v / nx);
                let mut u = vec![];
                if x > 0 {
                    u.push(v - 1)
                }
                if x + 1 < nx {
                    u.push(v + 1)
                }
                if y > 0 {
                    u.push(v - nx)
                }
                if y + 1 < ny {
                    u.push(v + nx)
                }
                u
            })
            .collect();
        let mut k = Csr::from_adjacency(&nb);
        for (i, nbi) in nb.iter().enumerate() {
            for q in k.row_ptr[i]..k.row_ptr[i + 1] {
                k.val[q] = if k.col_idx[q] == i {
                    nbi.len() as f64
                } else {
                    -1.0
                };
            }
        }
        let m: Vec<f64> = (0..n).map(|i| 0.5 + 0.3 * ((i * 7) % 5) as f64).collect();
        let (s1, s2) = (-0.7, [1.3, 0.4]);
        let mut ldl = ShiftedPairLdl::new(&k, &m, s1, s2).unwrap();
        assert!(ldl.nnz_l() >= k.nnz() / 2 - n);
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.61).cos()).collect();
        // w₁ = 1, w₂ = 0: the real system.
        let mut x = vec![0.0; n];
        ldl.solve_combination(&b, 1.0, [0.0, 0.0], &mut x).unwrap();
        let kx = k.apply(&x);
        for i in 0..n {
            assert!((kx[i] - s1 * m[i] * x[i] - b[i]).abs() < 1e-12);
        }
        // w₂ = 1/2 gives Re z, w₂ = −i/2 gives Im z of (K − σ₂M) z = b.
        let (mut re, mut im) = (vec![0.0; n], vec![0.0; n]);
        ldl.solve_combination(&b, 0.0, [0.5, 0.0], &mut re).unwrap();
        ldl.solve_combination(&b, 0.0, [0.0, -0.5], &mut im)
            .unwrap();
        let (kre, kim) = (k.apply(&re), k.apply(&im));
        for i in 0..n {
            // (K − aM − ibM)(u + iv) = (Ku − aMu + bMv) + i(Kv − aMv − bMu)
            let r = kre[i] - s2[0] * m[i] * re[i] + s2[1] * m[i] * im[i] - b[i];
            let j = kim[i] - s2[0] * m[i] * im[i] - s2[1] * m[i] * re[i];
            assert!(r.abs() < 1e-12 && j.abs() < 1e-12, "row {i}: {r:e} {j:e}");
        }
    }

    #[test]
    fn pattern_lu_refactors_with_new_values() {
        let a = tridiag(30, 3.0);
        let pat: Vec<(usize, usize)> = a.triplets().map(|(i, j, _)| (i, j)).collect();
        let mut lu = PatternLu::new(30, &pat).unwrap();
        for shift in [0.0, 1.0, 7.5] {
            // A nonsymmetric variant: scale the strictly lower part.
            let vals: Vec<f64> = a
                .triplets()
                .map(|(i, j, v)| {
                    if i == j {
                        v + shift
                    } else if i > j {
                        0.5 * v
                    } else {
                        v
                    }
                })
                .collect();
            lu.factor(&vals).unwrap();
            let x: Vec<f64> = (0..30).map(|i| i as f64 - 10.0).collect();
            let mut b = vec![0.0; 30];
            for ((i, j, _), v) in a.triplets().zip(&vals) {
                b[i] += v * x[j];
            }
            lu.solve_in_place(&mut b).unwrap();
            for (u, v) in b.iter().zip(&x) {
                assert!((u - v).abs() < 1e-10);
            }
        }
    }
}
