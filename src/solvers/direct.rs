//! Sparse direct solvers (faer): a Cholesky factor of a fixed SPD matrix, and an LU factorisation
//! whose symbolic phase (ordering, elimination tree, fill pattern) is computed once for a fixed
//! sparsity pattern and reused for every new set of values.

use faer::prelude::*;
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
