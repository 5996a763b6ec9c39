//! P1 surface finite elements on a triangulated surface.
//!
//! For the Laplace–Beltrami operator the weak form is ∫ ∇_Γ u · ∇_Γ ψ = −∫ Δ_Γ u ψ, so with
//! nodal basis functions ψ_i the stiffness matrix K_ij = ∫ ∇ψ_i · ∇ψ_j is symmetric positive
//! semi-definite with zero row sums (constants are in its kernel), and −Δ_Γ ≈ M⁻¹K.
//! Mass: consistent M_ij = ∫ ψ_i ψ_j (A/12 · (1 + δ_ij) per triangle) or lumped m_i = Σ A_T / 3.
//!
//! Assembly follows two steps: the sparsity pattern (vertex adjacency plus diagonal) is built once,
//! element kernels write into a small local buffer, and global assembly only adds values.

use crate::mesh::{cross, dot, norm, sub};

/// Compressed sparse row matrix with sorted column indices.
#[derive(Clone, Debug)]
pub struct Csr {
    pub n: usize,
    pub row_ptr: Vec<usize>,
    pub col_idx: Vec<usize>,
    pub val: Vec<f64>,
}

impl Csr {
    /// Empty matrix (zero values) on the pattern "i ~ j or i = j" of an adjacency list.
    pub fn from_adjacency(neighbours: &[Vec<usize>]) -> Csr {
        let n = neighbours.len();
        let mut row_ptr = Vec::with_capacity(n + 1);
        let mut col_idx = Vec::new();
        row_ptr.push(0);
        for (i, nb) in neighbours.iter().enumerate() {
            let mut row: Vec<usize> = nb.iter().copied().chain(std::iter::once(i)).collect();
            row.sort_unstable();
            row.dedup();
            col_idx.extend(row);
            row_ptr.push(col_idx.len());
        }
        let nnz = col_idx.len();
        Csr {
            n,
            row_ptr,
            col_idx,
            val: vec![0.0; nnz],
        }
    }

    /// Position of entry (i, j) in `val`, if it is in the pattern.
    pub fn position(&self, i: usize, j: usize) -> Option<usize> {
        let r = &self.col_idx[self.row_ptr[i]..self.row_ptr[i + 1]];
        r.binary_search(&j).ok().map(|k| self.row_ptr[i] + k)
    }

    pub fn nnz(&self) -> usize {
        self.col_idx.len()
    }

    /// y = A x.
    pub fn mul_vec(&self, x: &[f64], y: &mut [f64]) {
        for (i, yi) in y.iter_mut().enumerate().take(self.n) {
            let mut s = 0.0;
            for k in self.row_ptr[i]..self.row_ptr[i + 1] {
                s += self.val[k] * x[self.col_idx[k]];
            }
            *yi = s;
        }
    }

    pub fn apply(&self, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; self.n];
        self.mul_vec(x, &mut y);
        y
    }

    /// xᵀ A y.
    pub fn bilinear(&self, x: &[f64], y: &[f64]) -> f64 {
        let mut s = 0.0;
        for (i, xi) in x.iter().enumerate().take(self.n) {
            let mut r = 0.0;
            for k in self.row_ptr[i]..self.row_ptr[i + 1] {
                r += self.val[k] * y[self.col_idx[k]];
            }
            s += xi * r;
        }
        s
    }

    /// A · diag(d) · B (Gustavson's row-by-row product), for the eliminated higher-order operators.
    pub fn mul_diag_mul(&self, d: &[f64], b: &Csr) -> Csr {
        let n = self.n;
        let mut row_ptr = vec![0usize; n + 1];
        let mut col_idx = Vec::new();
        let mut val = Vec::new();
        let mut acc = vec![0.0f64; b.n];
        let mut mark = vec![usize::MAX; b.n];
        let mut cols: Vec<usize> = Vec::new();
        for i in 0..n {
            cols.clear();
            for ka in self.row_ptr[i]..self.row_ptr[i + 1] {
                let k = self.col_idx[ka];
                let a = self.val[ka] * d[k];
                for kb in b.row_ptr[k]..b.row_ptr[k + 1] {
                    let j = b.col_idx[kb];
                    if mark[j] != i {
                        mark[j] = i;
                        acc[j] = 0.0;
                        cols.push(j);
                    }
                    acc[j] += a * b.val[kb];
                }
            }
            cols.sort_unstable();
            for &j in &cols {
                col_idx.push(j);
                val.push(acc[j]);
            }
            row_ptr[i + 1] = col_idx.len();
        }
        Csr {
            n,
            row_ptr,
            col_idx,
            val,
        }
    }

    /// α A + β B for matrices whose pattern of B is contained in A's pattern.
    pub fn axpby_into_pattern(&self, alpha: f64, b: &Csr, beta: f64) -> Csr {
        let mut out = self.clone();
        for v in &mut out.val {
            *v *= alpha;
        }
        for i in 0..b.n {
            for k in b.row_ptr[i]..b.row_ptr[i + 1] {
                let p = out
                    .position(i, b.col_idx[k])
                    .expect("pattern of B must be inside pattern of A");
                out.val[p] += beta * b.val[k];
            }
        }
        out
    }

    /// Add `s` to the diagonal entry of every row (entry must exist).
    pub fn add_diagonal(&mut self, d: &[f64]) {
        for (i, di) in d.iter().enumerate() {
            let p = self.position(i, i).expect("diagonal in pattern");
            self.val[p] += di;
        }
    }

    /// Triplets (row, col, value) of the stored entries.
    pub fn triplets(&self) -> impl Iterator<Item = (usize, usize, f64)> + '_ {
        (0..self.n).flat_map(move |i| {
            (self.row_ptr[i]..self.row_ptr[i + 1]).map(move |k| (i, self.col_idx[k], self.val[k]))
        })
    }
}

/// The P1 matrices of one surface mesh.
#[derive(Clone, Debug)]
pub struct SurfaceFem {
    /// K_ij = ∫ ∇ψ_i · ∇ψ_j.
    pub stiffness: Csr,
    /// M_ij = ∫ ψ_i ψ_j.
    pub mass: Csr,
    /// Row sums of M.
    pub mass_lumped: Vec<f64>,
}

/// Local P1 stiffness of a flat triangle: K_ij = (e_i · e_j) / (4A), e_i the edge opposite i.
pub fn local_stiffness_into(p: [[f64; 3]; 3], out: &mut [[f64; 3]; 3]) -> f64 {
    let e = [sub(p[2], p[1]), sub(p[0], p[2]), sub(p[1], p[0])];
    let area = 0.5 * norm(cross(e[2], sub(p[2], p[0])));
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = dot(e[i], e[j]) / (4.0 * area);
        }
    }
    area
}

impl SurfaceFem {
    pub fn assemble(
        vertices: &[[f64; 3]],
        triangles: &[[usize; 3]],
        neighbours: &[Vec<usize>],
    ) -> Self {
        let mut stiffness = Csr::from_adjacency(neighbours);
        let mut mass = stiffness.clone();
        let mut mass_lumped = vec![0.0; vertices.len()];
        let mut ke = [[0.0; 3]; 3];
        for t in triangles {
            let p = [vertices[t[0]], vertices[t[1]], vertices[t[2]]];
            let area = local_stiffness_into(p, &mut ke);
            for a in 0..3 {
                mass_lumped[t[a]] += area / 3.0;
                for b in 0..3 {
                    let pos = stiffness.position(t[a], t[b]).expect("edge in pattern");
                    stiffness.val[pos] += ke[a][b];
                    mass.val[pos] += if a == b { area / 6.0 } else { area / 12.0 };
                }
            }
        }
        SurfaceFem {
            stiffness,
            mass,
            mass_lumped,
        }
    }

    pub fn from_mesh(mesh: &crate::mesh::SphereMesh) -> Self {
        Self::assemble(&mesh.vertices, &mesh.triangles, &mesh.neighbours)
    }

    /// Discrete Laplacian with lumped mass: Δu ≈ −M_L⁻¹ K u.
    pub fn laplacian(&self, u: &[f64]) -> Vec<f64> {
        let mut y = self.stiffness.apply(u);
        for (yi, m) in y.iter_mut().zip(&self.mass_lumped) {
            *yi = -*yi / m;
        }
        y
    }

    /// ∫ u with lumped mass (equal to ∫ u with consistent mass for P1 functions).
    pub fn integral(&self, u: &[f64]) -> f64 {
        u.iter().zip(&self.mass_lumped).map(|(a, m)| a * m).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::SphereMesh;

    #[test]
    fn stiffness_rows_sum_to_zero_and_mass_to_area() {
        let m = SphereMesh::geodesic(5, 2.0);
        let fem = SurfaceFem::from_mesh(&m);
        let ones = vec![1.0; m.n_vertices()];
        let k1 = fem.stiffness.apply(&ones);
        assert!(k1.iter().all(|v| v.abs() < 1e-12));
        let area: f64 = fem.mass.apply(&ones).iter().sum();
        assert!((area - m.area()).abs() < 1e-10 * area);
        assert!((fem.integral(&ones) - m.area()).abs() < 1e-10 * area);
    }

    #[test]
    fn triple_product_matches_dense() {
        let m = SphereMesh::geodesic(2, 1.0);
        let fem = SurfaceFem::from_mesh(&m);
        let k = &fem.stiffness;
        let d: Vec<f64> = fem.mass_lumped.iter().map(|x| 1.0 / x).collect();
        let p = k.mul_diag_mul(&d, k);
        let x: Vec<f64> = (0..k.n).map(|i| ((i * 37) % 11) as f64 - 5.0).collect();
        let kx = k.apply(&x);
        let dkx: Vec<f64> = kx.iter().zip(&d).map(|(a, b)| a * b).collect();
        let want = k.apply(&dkx);
        let got = p.apply(&x);
        for (a, b) in want.iter().zip(&got) {
            assert!((a - b).abs() < 1e-12 * (1.0 + a.abs()));
        }
    }
}
