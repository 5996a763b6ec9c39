//! Isosurface `φ = iso` of a cell-centred grid field as a closed, oriented triangle mesh.
//!
//! # Method: marching tetrahedra
//! The lattice of cell centres (see [`Grid`]) is cut into cubes between eight neighbouring
//! centres, and every cube into the six tetrahedra of the Freudenthal (Kuhn) triangulation, which
//! all share the cube's main diagonal `(0,0,0)–(1,1,1)`. Every cube is split the same way, so two
//! neighbouring cubes split their common face along the same diagonal: the tetrahedra form one
//! conforming triangulation of the lattice, the level set of the piecewise-linear interpolant is a
//! closed 2-manifold, and unlike marching cubes there are no ambiguous cases.
//! A tetrahedron with one or three nodes inside gives one triangle, with two a quad (two
//! triangles). Surface vertices lie on lattice edges, placed by linear interpolation of φ and
//! shared between triangles through a hash map keyed by the edge (its lower node and direction),
//! so the mesh is indexed, not a triangle soup.
//!
//! # Inside, outside, orientation
//! A node is *inside* if `φ > iso`. Triangles are oriented counter-clockwise seen from outside, so
//! that their normals `(p₁ − p₀) × (p₂ − p₀)` point toward decreasing φ (from the `φ > iso`
//! region, e.g. the capsid with φ ≈ 1, into the `φ < iso` region). Consequently
//! [`SurfaceMesh::volume`] is positive and equals the enclosed volume.
//!
//! # Box boundary
//! The lattice is padded conceptually with one layer of ghost nodes, half a cell outside the box,
//! that count as φ = −∞ (always outside), so a shape touching the box is still closed. The vertex
//! on an edge between a real and a ghost node is put at the edge midpoint, which lies on the box
//! wall (as if φ_ghost = 2·iso − φ_real): the closing cap lies on the box surface (chamfered by
//! less than half a cell along the box edges) rather than collapsing onto the boundary nodes,
//! which the literal −∞ would do, producing zero-area triangles. Point data there take the value
//! of the real node (the mirrored ghost of the zero-flux boundary condition).
//!
//! # Degenerate triangles
//! A node with `φ = iso` exactly would put several surface vertices onto that node and create
//! zero-area triangles. Before interpolation, the nodal values `d = φ − iso` are therefore nudged
//! away from zero deterministically: `0 < d < η ↦ η`, `−η < d ≤ 0 ↦ −η` with
//! `η = 10⁻⁹ max|φ − iso|`. Nodes exactly at the iso value count as outside. Every vertex then
//! lies strictly inside its edge (at relative distance ≥ ~η / max|d| from the nodes), all
//! triangles have positive area, and positions move by at most ~10⁻⁹ h.

use super::grid::{Grid, GridError};
use crate::mesh::{cross, dot, norm, sub};
use rayon::prelude::*;
use std::collections::HashMap;

/// Errors of [`extract_isosurface`].
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum IsoError {
    /// The grid is invalid.
    #[error("isosurface: {0}")]
    Grid(#[from] GridError),
    /// A field (`"phi"` or a point-data name) does not have one value per cell.
    #[error("isosurface: field `{field}` has length {got}, the grid has {expected} cells")]
    LengthMismatch {
        field: String,
        expected: usize,
        got: usize,
    },
    /// `φ` (`field = "phi"`) or the iso value (`field = "iso"`) is NaN or infinite.
    #[error("isosurface: `{field}` contains a non-finite value")]
    NonFinite { field: String },
}

/// An indexed triangle mesh with per-vertex data.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SurfaceMesh {
    pub vertices: Vec<[f64; 3]>,
    /// Counter-clockwise seen from outside (normals toward decreasing φ).
    pub triangles: Vec<[usize; 3]>,
    /// `(name, one value per vertex)`, in the order requested.
    pub point_data: Vec<(String, Vec<f64>)>,
}

impl SurfaceMesh {
    /// The values of the point-data field `name`, if present.
    pub fn point_field(&self, name: &str) -> Option<&[f64]> {
        self.point_data
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }

    fn tri(&self, t: &[usize; 3]) -> [[f64; 3]; 3] {
        [
            self.vertices[t[0]],
            self.vertices[t[1]],
            self.vertices[t[2]],
        ]
    }

    /// `(p₁ − p₀) × (p₂ − p₀)`: twice the area times the unit normal (outward).
    pub fn triangle_normal(&self, t: usize) -> [f64; 3] {
        let [p0, p1, p2] = self.tri(&self.triangles[t]);
        cross(sub(p1, p0), sub(p2, p0))
    }

    /// Total area.
    pub fn area(&self) -> f64 {
        (0..self.triangles.len())
            .map(|t| 0.5 * norm(self.triangle_normal(t)))
            .sum()
    }

    /// Enclosed volume by the divergence theorem, `⅓ ∮ x·n dA = Σ_T p₀·(p₁ × p₂)/6`, about the
    /// bounding-box centre (less round-off). Positive for the outward orientation produced here;
    /// meaningful for closed meshes only.
    pub fn volume(&self) -> f64 {
        if self.vertices.is_empty() {
            return 0.0;
        }
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for v in &self.vertices {
            for a in 0..3 {
                lo[a] = lo[a].min(v[a]);
                hi[a] = hi[a].max(v[a]);
            }
        }
        let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
        self.triangles
            .iter()
            .map(|t| {
                let [p0, p1, p2] = self.tri(t).map(|p| sub(p, c));
                dot(p0, cross(p1, p2)) / 6.0
            })
            .sum()
    }

    /// Area-weighted unit vertex normals (outward); zero for a vertex in no triangle.
    pub fn vertex_normals(&self) -> Vec<[f64; 3]> {
        let mut n = vec![[0.0; 3]; self.vertices.len()];
        for (t, tri) in self.triangles.iter().enumerate() {
            let tn = self.triangle_normal(t);
            for &v in tri {
                for a in 0..3 {
                    n[v][a] += tn[a];
                }
            }
        }
        for v in &mut n {
            let l = norm(*v);
            if l > 0.0 {
                *v = v.map(|c| c / l);
            }
        }
        n
    }

    /// True if every directed edge `(a, b)` of a triangle occurs exactly once and its reverse
    /// `(b, a)` exactly once: the mesh is closed (no boundary), edge-manifold, and consistently
    /// oriented. Triangles with a repeated or out-of-range index make it false; an empty mesh is
    /// (vacuously) closed.
    pub fn is_closed_and_oriented(&self) -> bool {
        let nv = self.vertices.len();
        let mut count: HashMap<(usize, usize), u32> =
            HashMap::with_capacity(3 * self.triangles.len());
        for t in &self.triangles {
            if t.iter().any(|&v| v >= nv) || t[0] == t[1] || t[1] == t[2] || t[2] == t[0] {
                return false;
            }
            for e in 0..3 {
                *count.entry((t[e], t[(e + 1) % 3])).or_insert(0) += 1;
            }
        }
        count
            .iter()
            .all(|(&(a, b), &c)| c == 1 && count.get(&(b, a)) == Some(&1))
    }

    /// Number of edge-connected components (vertices in no triangle are ignored).
    pub fn connected_components(&self) -> usize {
        self.component_labels().0
    }

    /// `(number of components, component label of each triangle)`, labels `0..count` in order
    /// of first appearance. Triangles are connected through shared vertices. A triangle with an
    /// out-of-range vertex index gets the label `usize::MAX` and joins no component.
    pub fn component_labels(&self) -> (usize, Vec<usize>) {
        let nv = self.vertices.len();
        let mut parent: Vec<usize> = (0..nv).collect();
        fn find(parent: &mut [usize], mut x: usize) -> usize {
            while parent[x] != x {
                parent[x] = parent[parent[x]];
                x = parent[x];
            }
            x
        }
        for t in &self.triangles {
            if t.iter().any(|&v| v >= nv) {
                continue;
            }
            let r0 = find(&mut parent, t[0]);
            for &v in &t[1..] {
                let r = find(&mut parent, v);
                if r != r0 {
                    parent[r] = r0;
                }
            }
        }
        let mut label_of_root: HashMap<usize, usize> = HashMap::new();
        let mut labels = Vec::with_capacity(self.triangles.len());
        for t in &self.triangles {
            if t.iter().any(|&v| v >= nv) {
                labels.push(usize::MAX);
                continue;
            }
            let r = find(&mut parent, t[0]);
            let next = label_of_root.len();
            labels.push(*label_of_root.entry(r).or_insert(next));
        }
        (label_of_root.len(), labels)
    }

    /// Euler characteristic `V − E + F` over the vertices used by triangles (2 for a sphere,
    /// 0 for a torus, 2 − 2g per closed component of genus g).
    pub fn euler_characteristic(&self) -> i64 {
        let mut used = vec![false; self.vertices.len()];
        let mut edges: HashMap<(usize, usize), ()> =
            HashMap::with_capacity(3 * self.triangles.len());
        for t in &self.triangles {
            for e in 0..3 {
                let (a, b) = (t[e], t[(e + 1) % 3]);
                if let Some(u) = used.get_mut(a) {
                    *u = true;
                }
                edges.insert((a.min(b), a.max(b)), ());
            }
        }
        let v = used.iter().filter(|&&u| u).count() as i64;
        v - edges.len() as i64 + self.triangles.len() as i64
    }
}

/// One tetrahedron of the cube split: four cube-corner indices (corner `c` is at offset
/// `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`), positively oriented.
type Tet = [u8; 4];

/// Triangles of one tetrahedron for each of the 16 inside masks, as pairs of local vertex indices
/// (the edges carrying the triangle's vertices), oriented with normals toward the outside nodes.
type CaseTable = [Vec<[(u8, u8); 3]>; 16];

fn corner_pos(c: u8) -> [f64; 3] {
    [(c & 1) as f64, ((c >> 1) & 1) as f64, ((c >> 2) & 1) as f64]
}

/// The six Freudenthal tetrahedra `0 → e_σ₀ → e_σ₀ + e_σ₁ → 7`, each reordered to positive volume.
fn freudenthal_tets() -> [Tet; 6] {
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    perms.map(|s| {
        let c1 = 1u8 << s[0];
        let c2 = c1 | (1u8 << s[1]);
        let mut t = [0u8, c1, c2, 7];
        let p = t.map(corner_pos);
        if dot(sub(p[1], p[0]), cross(sub(p[2], p[0]), sub(p[3], p[0]))) < 0.0 {
            t.swap(2, 3);
        }
        t
    })
}

/// Parity of a permutation of 0..4 (true = even).
fn is_even(p: &[u8; 4]) -> bool {
    let mut inv = 0;
    for i in 0..4 {
        for j in i + 1..4 {
            if p[i] > p[j] {
                inv += 1;
            }
        }
    }
    inv % 2 == 0
}

/// An even permutation of (0, 1, 2, 3) whose first `first.len()` entries are `first` in order.
fn even_perm_starting_with(first: &[u8]) -> [u8; 4] {
    let rest: Vec<u8> = (0..4u8).filter(|v| !first.contains(v)).collect();
    let mut p = [0u8; 4];
    p[..first.len()].copy_from_slice(first);
    p[first.len()..].copy_from_slice(&rest);
    if !is_even(&p) {
        // Swapping the last two entries flips the parity and keeps the prefix (prefix ≤ 2).
        p.swap(2, 3);
    }
    p
}

/// Case table for a positively oriented tetrahedron (v₀, v₁, v₂, v₃).
///
/// For a positive tetrahedron (a, b, c, d) with only `a` inside, the triangle (ab, ac, ad) has its
/// normal pointing away from `a`; the other cases follow by even permutations (which keep the
/// orientation) and, for three inside, by reversing the one-outside triangle.
fn case_table() -> CaseTable {
    std::array::from_fn(|mask| {
        let inside: Vec<u8> = (0..4u8).filter(|&v| mask >> v & 1 == 1).collect();
        let outside: Vec<u8> = (0..4u8).filter(|&v| mask >> v & 1 == 0).collect();
        match inside.len() {
            1 => {
                let [a, b, c, d] = even_perm_starting_with(&inside);
                vec![[(a, b), (a, c), (a, d)]]
            }
            3 => {
                let [o, p, q, r] = even_perm_starting_with(&outside);
                vec![[(o, p), (o, r), (o, q)]]
            }
            2 => {
                let [a, b, c, d] = even_perm_starting_with(&inside);
                vec![[(a, c), (a, d), (b, d)], [(a, c), (b, d), (b, c)]]
            }
            _ => Vec::new(),
        }
    })
}

/// Extracts the surface `φ = iso` of the cell-centred field `phi` on `grid` as a closed mesh
/// oriented toward decreasing φ, with `point_fields` (name, one value per cell) interpolated
/// linearly onto the vertices. See the module doc for the method, the box-boundary treatment and
/// the nudge against degenerate triangles. Non-finite point data propagate (they are not
/// checked); a non-finite `phi` or `iso` is an error. Parallel over z-slabs; the output (vertex
/// and triangle order) is deterministic.
pub fn extract_isosurface(
    grid: &Grid,
    phi: &[f64],
    iso: f64,
    point_fields: &[(&str, &[f64])],
) -> Result<SurfaceMesh, IsoError> {
    grid.validate()?;
    let len = grid.len();
    let mismatch = |field: &str, got: usize| IsoError::LengthMismatch {
        field: field.to_string(),
        expected: len,
        got,
    };
    if phi.len() != len {
        return Err(mismatch("phi", phi.len()));
    }
    for (name, f) in point_fields {
        if f.len() != len {
            return Err(mismatch(name, f.len()));
        }
    }
    if !iso.is_finite() {
        return Err(IsoError::NonFinite {
            field: "iso".into(),
        });
    }
    if phi.par_iter().any(|v| !v.is_finite()) {
        return Err(IsoError::NonFinite {
            field: "phi".into(),
        });
    }

    // Nudged nodal values d = φ − iso, never 0 (see the module doc).
    let dmax = phi
        .par_iter()
        .map(|&v| (v - iso).abs())
        .reduce(|| 0.0, f64::max);
    let eta = if dmax.is_finite() && dmax > 0.0 {
        (1e-9 * dmax).max(f64::MIN_POSITIVE)
    } else {
        1.0
    };
    // Evaluated where read, so that no grid-sized vector is formed.
    let d = |p: usize| {
        let x = phi[p] - iso;
        if x > 0.0 {
            x.max(eta)
        } else {
            x.min(-eta)
        }
    };

    let [nx, ny, nz] = grid.n;
    // Padded lattice: node (I, J, K), I ∈ 0..=nx+1, is cell I−1; I = 0 and I = nx+1 are ghosts.
    let (px, py) = (nx + 2, ny + 2);
    let node_d = |i: usize, j: usize, k: usize| -> Option<f64> {
        if i == 0 || j == 0 || k == 0 || i > nx || j > ny || k > nz {
            None
        } else {
            Some(d((i - 1) + nx * ((j - 1) + ny * (k - 1))))
        }
    };
    let tets = freudenthal_tets();
    let table = case_table();

    // Pass 1 (parallel over cube layers): triangles as triples of edge keys
    // key = 8·(lower node index in the padded lattice) + (corner-offset bits of the edge).
    let slabs: Vec<Vec<[u64; 3]>> = (0..=nz)
        .into_par_iter()
        .map(|k| {
            let mut tris = Vec::new();
            for j in 0..=ny {
                for i in 0..=nx {
                    let mut mask = 0u8;
                    for c in 0..8u8 {
                        let (di, dj, dk) = (
                            (c & 1) as usize,
                            (c >> 1 & 1) as usize,
                            (c >> 2 & 1) as usize,
                        );
                        if node_d(i + di, j + dj, k + dk).is_some_and(|v| v > 0.0) {
                            mask |= 1 << c;
                        }
                    }
                    if mask == 0 || mask == 0xFF {
                        continue;
                    }
                    let base = (i + px * (j + py * k)) as u64;
                    let offset = |c: u8| {
                        (c & 1) as u64
                            + px as u64 * ((c >> 1 & 1) as u64 + py as u64 * (c >> 2 & 1) as u64)
                    };
                    for tet in &tets {
                        let tmask =
                            (0..4).fold(0usize, |m, l| m | (((mask >> tet[l]) & 1) as usize) << l);
                        for tri in &table[tmask] {
                            tris.push(tri.map(|(la, lb)| {
                                let (ca, cb) = (tet[la as usize], tet[lb as usize]);
                                // Freudenthal edges join a corner to a superset corner.
                                let (lo, hi) = if ca & cb == ca { (ca, cb) } else { (cb, ca) };
                                debug_assert_eq!(lo & hi, lo);
                                8 * (base + offset(lo)) + (hi ^ lo) as u64
                            }));
                        }
                    }
                }
            }
            tris
        })
        .collect();

    // Pass 2 (serial, deterministic): vertex ids in order of first appearance.
    let mut id_of: HashMap<u64, usize> = HashMap::new();
    let mut keys: Vec<u64> = Vec::new();
    let mut triangles = Vec::with_capacity(slabs.iter().map(Vec::len).sum());
    for slab in &slabs {
        for tri in slab {
            triangles.push(tri.map(|key| {
                *id_of.entry(key).or_insert_with(|| {
                    keys.push(key);
                    keys.len() - 1
                })
            }));
        }
    }
    drop(slabs);

    // Pass 3 (parallel): positions and interpolation weights of every vertex.
    // For each vertex: (cell index a, cell index b, t) with value = (1 − t)·f_a + t·f_b.
    let h = grid.h;
    let o = grid.origin;
    let decode = |node: u64| -> [usize; 3] {
        let node = node as usize;
        [node % px, (node / px) % py, node / (px * py)]
    };
    let cell = |n: [usize; 3]| (n[0] - 1) + nx * ((n[1] - 1) + ny * (n[2] - 1));
    let is_real = |n: [usize; 3]| {
        n[0] >= 1 && n[1] >= 1 && n[2] >= 1 && n[0] <= nx && n[1] <= ny && n[2] <= nz
    };
    let interp: Vec<([f64; 3], usize, usize, f64)> = keys
        .par_iter()
        .map(|&key| {
            let lo = decode(key / 8);
            let bits = (key % 8) as usize;
            let hi = [
                lo[0] + (bits & 1),
                lo[1] + (bits >> 1 & 1),
                lo[2] + (bits >> 2 & 1),
            ];
            // Node position: cell centre, valid for ghosts too (half a cell outside the box).
            let pos = |n: [usize; 3]| [0, 1, 2].map(|a| o[a] + (n[a] as f64 - 0.5) * h);
            let (plo, phi_) = (pos(lo), pos(hi));
            let (a, b, t) = match (is_real(lo), is_real(hi)) {
                (true, true) => {
                    let (da, db) = (d(cell(lo)), d(cell(hi)));
                    (cell(lo), cell(hi), da / (da - db))
                }
                (true, false) => (cell(lo), cell(lo), 0.5),
                (false, true) => (cell(hi), cell(hi), 0.5),
                // Unreachable: a crossing edge has an inside node, and ghosts are outside.
                (false, false) => (0, 0, 0.5),
            };
            let p = [0, 1, 2].map(|ax| plo[ax] + t * (phi_[ax] - plo[ax]));
            (p, a, b, t)
        })
        .collect();

    let vertices = interp.iter().map(|v| v.0).collect();
    let point_data = point_fields
        .iter()
        .map(|(name, f)| {
            let vals = interp
                .par_iter()
                .map(|&(_, a, b, t)| {
                    if a == b {
                        f[a]
                    } else {
                        (1.0 - t) * f[a] + t * f[b]
                    }
                })
                .collect();
            (name.to_string(), vals)
        })
        .collect();
    Ok(SurfaceMesh {
        vertices,
        triangles,
        point_data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    use crate::rng::SplitMix64;

    fn tanh_profile(dist: f64, w: f64) -> f64 {
        0.5 * (1.0 + (dist / w).tanh())
    }

    const C: [f64; 3] = [0.013, -0.021, 0.017];

    fn sphere_mesh(n: usize, r: f64, w: f64) -> (Grid, SurfaceMesh) {
        let g = Grid::from_box([-1.5; 3], [1.5; 3], 3.0 / n as f64).unwrap();
        let phi = g.sample(|x| tanh_profile(r - norm(sub(x, C)), w));
        let m = extract_isosurface(&g, &phi, 0.5, &[]).unwrap();
        (g, m)
    }

    fn rate(h: &[f64], e: &[f64]) -> Vec<f64> {
        (1..h.len())
            .map(|i| (e[i - 1] / e[i]).ln() / (h[i - 1] / h[i]).ln())
            .collect()
    }

    /// Least-squares slope of ln e against ln h.
    fn fitted_order(h: &[f64], e: &[f64]) -> f64 {
        let x: Vec<f64> = h.iter().map(|v| v.ln()).collect();
        let y: Vec<f64> = e.iter().map(|v| v.ln()).collect();
        let (mx, my) = (
            x.iter().sum::<f64>() / x.len() as f64,
            y.iter().sum::<f64>() / y.len() as f64,
        );
        let sxy: f64 = x.iter().zip(&y).map(|(a, b)| (a - mx) * (b - my)).sum();
        let sxx: f64 = x.iter().map(|a| (a - mx) * (a - mx)).sum();
        sxy / sxx
    }

    #[test]
    fn case_table_orients_normals_toward_decreasing_phi() {
        let tets = freudenthal_tets();
        let table = case_table();
        let mut rng = SplitMix64::new(42);
        let mut checked = [0usize; 16];
        for _ in 0..4000 {
            let vals: [f64; 8] = std::array::from_fn(|_| rng.range(-1.0, 1.0));
            for tet in &tets {
                let p = tet.map(corner_pos);
                let v = tet.map(|c| vals[c as usize]);
                let vol = dot(sub(p[1], p[0]), cross(sub(p[2], p[0]), sub(p[3], p[0])));
                assert!(vol > 0.0);
                // Gradient of the linear interpolant: solve J g = Δv with J rows p_l − p_0.
                let (e1, e2, e3) = (sub(p[1], p[0]), sub(p[2], p[0]), sub(p[3], p[0]));
                let dv = [v[1] - v[0], v[2] - v[0], v[3] - v[0]];
                let (c23, c31, c12) = (cross(e2, e3), cross(e3, e1), cross(e1, e2));
                let grad =
                    [0, 1, 2].map(|a| (dv[0] * c23[a] + dv[1] * c31[a] + dv[2] * c12[a]) / vol);
                let mask = (0..4).fold(0, |m, l| m | (usize::from(v[l] > 0.0) << l));
                checked[mask] += 1;
                for tri in &table[mask] {
                    let q = tri.map(|(a, b)| {
                        let (a, b) = (a as usize, b as usize);
                        let t = v[a] / (v[a] - v[b]);
                        [0, 1, 2].map(|x| p[a][x] + t * (p[b][x] - p[a][x]))
                    });
                    let nrm = cross(sub(q[1], q[0]), sub(q[2], q[0]));
                    assert!(
                        dot(nrm, grad) < 0.0,
                        "mask {mask}: normal {nrm:?}, grad {grad:?}"
                    );
                }
            }
        }
        assert!(checked.iter().all(|&c| c > 0), "{checked:?}");
        assert!(table[0].is_empty() && table[15].is_empty());
        assert!((1..15).all(|m| table[m].len() == if (m as u32).count_ones() == 2 { 2 } else { 1 }));
    }

    #[test]
    fn sphere_is_closed_outward_and_converges_at_second_order() {
        let (r, w) = (1.0, 0.2);
        let (a_ex, v_ex) = (4.0 * PI * r * r, 4.0 / 3.0 * PI * r * r * r);
        let mut hs = Vec::new();
        let (mut ea, mut ev) = (Vec::new(), Vec::new());
        // w = 0.2 fixed, so h ≤ w/2 (n ≥ 32) for the asymptotic regime: at n = 16 (h ≈ w) the
        // area error is still dominated by a term of opposite sign and the local rate is ≈ 1.2.
        for n in [32, 48, 64, 96, 128] {
            let (g, m) = sphere_mesh(n, r, w);
            assert!(m.is_closed_and_oriented(), "n = {n}");
            assert_eq!(m.connected_components(), 1);
            assert_eq!(m.euler_characteristic(), 2);
            let (a, v) = (m.area(), m.volume());
            assert!(v > 0.0);
            // Outward: the normals point away from the centre.
            let outward = (0..m.triangles.len())
                .filter(|&t| dot(m.triangle_normal(t), sub(m.vertices[m.triangles[t][0]], C)) > 0.0)
                .count();
            assert_eq!(outward, m.triangles.len(), "n = {n}");
            let rmax = m
                .vertices
                .iter()
                .map(|p| (norm(sub(*p, C)) - r).abs())
                .fold(0.0, f64::max);
            assert!(
                rmax < 0.8 * g.h * g.h,
                "n = {n}: vertex off the sphere by {rmax}"
            );
            hs.push(g.h);
            ea.push((a - a_ex).abs() / a_ex);
            ev.push((v - v_ex).abs() / v_ex);
        }
        let (ra, rv) = (rate(&hs, &ea), rate(&hs, &ev));
        let (fa, fv) = (fitted_order(&hs, &ea), fitted_order(&hs, &ev));
        eprintln!("sphere: rel. area errors {ea:?} rates {ra:?} fit {fa}");
        eprintln!("sphere: rel. volume errors {ev:?} rates {rv:?} fit {fv}");
        assert!((1.8..2.3).contains(&fa), "area order {fa}");
        assert!(
            ra[ra.len() - 1] > 1.85 && rv[rv.len() - 1] > 1.85,
            "{ra:?} {rv:?}"
        );
        assert!((1.8..2.3).contains(&fv), "volume order {fv}");
        assert!(ea[ea.len() - 1] < 5e-4 && ev[ev.len() - 1] < 5e-4);
    }

    #[test]
    fn torus_has_euler_characteristic_zero() {
        let (rmaj, rmin, w) = (1.0, 0.4, 0.1);
        let g = Grid::from_box([-1.6, -1.6, -0.7], [1.6, 1.6, 0.7], 0.05).unwrap();
        let phi = g.sample(|x| {
            let rho = (x[0] * x[0] + x[1] * x[1]).sqrt();
            tanh_profile(rmin - ((rho - rmaj).powi(2) + x[2] * x[2]).sqrt(), w)
        });
        let m = extract_isosurface(&g, &phi, 0.5, &[]).unwrap();
        assert!(m.is_closed_and_oriented());
        assert_eq!(m.connected_components(), 1);
        assert_eq!(m.euler_characteristic(), 0);
        let v_ex = 2.0 * PI * PI * rmaj * rmin * rmin;
        assert!(
            (m.volume() - v_ex).abs() < 5e-3 * v_ex,
            "{} vs {v_ex}",
            m.volume()
        );
        let a_ex = 4.0 * PI * PI * rmaj * rmin;
        assert!(
            (m.area() - a_ex).abs() < 5e-3 * a_ex,
            "{} vs {a_ex}",
            m.area()
        );
    }

    #[test]
    fn two_balls_give_two_components() {
        let (r, w) = (0.5, 0.08);
        let g = Grid::from_box([-1.5, -1.0, -1.0], [1.5, 1.0, 1.0], 0.05).unwrap();
        let phi = g.sample(|x| {
            let d1 = norm(sub(x, [-0.7, 0.0, 0.0]));
            let d2 = norm(sub(x, [0.7, 0.1, 0.0]));
            tanh_profile(r - d1.min(d2), w)
        });
        let m = extract_isosurface(&g, &phi, 0.5, &[]).unwrap();
        assert!(m.is_closed_and_oriented());
        let (count, labels) = m.component_labels();
        assert_eq!(count, 2);
        assert_eq!(m.connected_components(), 2);
        assert_eq!(m.euler_characteristic(), 4);
        // Each component is a closed ball of the right size, centred where it should be.
        for c in 0..2 {
            let sub_mesh = SurfaceMesh {
                vertices: m.vertices.clone(),
                triangles: m
                    .triangles
                    .iter()
                    .zip(&labels)
                    .filter(|(_, &l)| l == c)
                    .map(|(t, _)| *t)
                    .collect(),
                point_data: Vec::new(),
            };
            assert!(sub_mesh.is_closed_and_oriented());
            let v_ex = 4.0 / 3.0 * PI * r * r * r;
            assert!((sub_mesh.volume() - v_ex).abs() < 1e-2 * v_ex);
        }
        // A single ball is one component; nothing at all is zero.
        let one = g.sample(|x| tanh_profile(r - norm(x), w));
        assert_eq!(
            extract_isosurface(&g, &one, 0.5, &[])
                .unwrap()
                .connected_components(),
            1
        );
        let none = extract_isosurface(&g, &vec![0.0; g.len()], 0.5, &[]).unwrap();
        assert!(none.triangles.is_empty() && none.vertices.is_empty());
        assert_eq!(none.connected_components(), 0);
        assert!(none.is_closed_and_oriented());
        assert_eq!(none.volume(), 0.0);
    }

    #[test]
    fn iso_values_hitting_nodes_exactly_give_no_degenerate_triangle() {
        // Integer-valued field: −|index − 6|², iso = −9 hits many nodes exactly ((3,0,0),
        // (2,2,1), …); and a field φ = −z at the height of a node layer.
        let g = Grid::new([13, 13, 13], 0.25, [0.0; 3]).unwrap();
        let phi: Vec<f64> = (0..g.len())
            .map(|p| {
                let [i, j, k] = g.ijk(p).map(|c| c as f64 - 6.0);
                -(i * i + j * j + k * k)
            })
            .collect();
        let hits = phi.iter().filter(|&&v| v == -9.0).count();
        assert!(hits > 20, "{hits}");
        let g2 = Grid::new([6, 5, 8], 0.5, [0.0; 3]).unwrap();
        let plane = g2.sample(|x| -x[2]);
        for (g, phi, iso) in [(g, phi, -9.0), (g2, plane, -g2.centre(0, 0, 3)[2])] {
            let m = extract_isosurface(&g, &phi, iso, &[]).unwrap();
            assert!(m.is_closed_and_oriented());
            assert_eq!(m.connected_components(), 1);
            assert_eq!(m.euler_characteristic(), 2);
            let amin = (0..m.triangles.len())
                .map(|t| 0.5 * norm(m.triangle_normal(t)))
                .fold(f64::INFINITY, f64::min);
            assert!(amin > 0.0, "degenerate triangle");
            assert!(m.volume() > 0.0);
        }
    }

    #[test]
    fn shapes_touching_the_box_are_capped_on_the_wall() {
        // Everything inside: the surface is the box itself (chamfered along its edges).
        let g = Grid::from_box([0.0, 0.0, 0.0], [1.0, 0.75, 0.5], 0.05).unwrap();
        let m = extract_isosurface(&g, &vec![1.0; g.len()], 0.5, &[]).unwrap();
        assert!(m.is_closed_and_oriented());
        assert_eq!(m.euler_characteristic(), 2);
        let (lo, hi) = (g.box_lo(), g.box_hi());
        let on_wall = |p: &[f64; 3]| {
            (0..3).any(|a| (p[a] - lo[a]).abs() < 1e-12 || (p[a] - hi[a]).abs() < 1e-12)
        };
        assert!(m.vertices.iter().all(on_wall));
        let (vbox, abox) = (0.375, 2.0 * (0.75 + 0.375 + 0.5));
        // Chamfers along the 12 box edges: cross-section at most (h/2)²/2, width at most h/2.
        let edges = 4.0 * (1.0 + 0.75 + 0.5);
        assert!(m.volume() < vbox && vbox - m.volume() < edges * g.h * g.h / 8.0 + 1e-12);
        assert!(m.area() < abox && abox - m.area() < edges * g.h);
        // A ball centred on the wall x = 0: a closed half ball.
        let (r, w) = (0.6, 0.05);
        let g = Grid::from_box([0.0, -1.0, -1.0], [1.0, 1.0, 1.0], 0.025).unwrap();
        let phi = g.sample(|x| tanh_profile(r - norm(x), w));
        let m = extract_isosurface(&g, &phi, 0.5, &[]).unwrap();
        assert!(m.is_closed_and_oriented());
        assert_eq!(m.connected_components(), 1);
        let v_ex = 2.0 / 3.0 * PI * r * r * r;
        assert!(
            (m.volume() - v_ex).abs() < 5e-3 * v_ex,
            "{} vs {v_ex}",
            m.volume()
        );
        let a_ex = 3.0 * PI * r * r;
        assert!(
            (m.area() - a_ex).abs() < 5e-3 * a_ex,
            "{} vs {a_ex}",
            m.area()
        );
    }

    #[test]
    fn point_data_are_interpolated_linearly() {
        let g = Grid::from_box([-1.0; 3], [1.0; 3], 0.1).unwrap();
        let phi = g.sample(|x| tanh_profile(0.95 - norm(sub(x, [0.3, 0.0, 0.0])), 0.1));
        let lin = |x: [f64; 3]| 2.0 * x[0] + 3.0 * x[1] - x[2] + 1.0;
        let f1 = g.sample(lin);
        let f2 = g.sample(|x| x[0] * x[0]);
        let m = extract_isosurface(&g, &phi, 0.5, &[("lin", &f1), ("sq", &f2)]).unwrap();
        assert_eq!(m.point_data.len(), 2);
        assert_eq!(m.point_data[0].0, "lin");
        let (lo, hi) = (g.box_lo(), g.box_hi());
        let lin_vals = m.point_field("lin").unwrap();
        let sq = m.point_field("sq").unwrap();
        assert!(m.point_field("missing").is_none());
        let mut walls = 0;
        for (p, (&fl, &fs)) in m.vertices.iter().zip(lin_vals.iter().zip(sq)) {
            if (0..3).any(|a| (p[a] - lo[a]).abs() < 1e-12 || (p[a] - hi[a]).abs() < 1e-12) {
                // On the wall the value is that of the real node, half a cell inside.
                walls += 1;
                assert!((fl - lin(*p)).abs() <= 0.5 * g.h * 6.0 + 1e-12);
            } else {
                // Linear interpolation reproduces linear data exactly (to round-off).
                assert!((fl - lin(*p)).abs() < 1e-12, "{fl} vs {}", lin(*p));
                assert!((fs - p[0] * p[0]).abs() <= g.h * g.h / 4.0 + 1e-12);
            }
        }
        assert!(walls > 0, "the ball should touch the wall x = 1");
        assert!(m.is_closed_and_oriented());
    }

    #[test]
    fn extraction_is_deterministic() {
        let (_, a) = sphere_mesh(40, 0.9, 0.15);
        let (_, b) = sphere_mesh(40, 0.9, 0.15);
        assert_eq!(a, b);
    }

    #[test]
    fn input_errors_are_typed() {
        let g = Grid::new([4, 4, 4], 0.5, [0.0; 3]).unwrap();
        let phi = vec![0.0; 64];
        assert_eq!(
            extract_isosurface(&g, &phi[..63], 0.5, &[]),
            Err(IsoError::LengthMismatch {
                field: "phi".into(),
                expected: 64,
                got: 63
            })
        );
        let short = vec![0.0; 10];
        assert_eq!(
            extract_isosurface(&g, &phi, 0.5, &[("rho", &short)]),
            Err(IsoError::LengthMismatch {
                field: "rho".into(),
                expected: 64,
                got: 10
            })
        );
        let mut nan = phi.clone();
        nan[5] = f64::NAN;
        assert_eq!(
            extract_isosurface(&g, &nan, 0.5, &[]),
            Err(IsoError::NonFinite {
                field: "phi".into()
            })
        );
        assert_eq!(
            extract_isosurface(&g, &phi, f64::INFINITY, &[]),
            Err(IsoError::NonFinite {
                field: "iso".into()
            })
        );
        let bad = Grid {
            n: [4, 4, 4],
            h: 0.0,
            origin: [0.0; 3],
        };
        assert_eq!(
            extract_isosurface(&bad, &phi, 0.5, &[]),
            Err(IsoError::Grid(GridError::NonPositive { field: "h" }))
        );
        let e: Box<dyn std::error::Error> = Box::new(IsoError::Grid(GridError::TooLarge));
        assert!(e.source().is_some() && !e.to_string().is_empty());
    }

    #[test]
    fn mesh_checks_detect_open_flipped_and_separate_pieces() {
        // A tetrahedron with outward orientation.
        let tet = SurfaceMesh {
            vertices: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
            ],
            triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
            point_data: Vec::new(),
        };
        assert!(tet.is_closed_and_oriented());
        assert!((tet.volume() - 1.0 / 6.0).abs() < 1e-15);
        assert_eq!(tet.euler_characteristic(), 2);
        let mut open = tet.clone();
        open.triangles.pop();
        assert!(!open.is_closed_and_oriented());
        let mut flipped = tet.clone();
        flipped.triangles[3] = [1, 3, 2];
        assert!(!flipped.is_closed_and_oriented());
        let mut degenerate = tet.clone();
        degenerate.triangles[0] = [0, 0, 1];
        assert!(!degenerate.is_closed_and_oriented());
        let mut out_of_range = tet.clone();
        out_of_range.triangles[0] = [0, 2, 9];
        assert!(!out_of_range.is_closed_and_oriented());
        // Two disjoint copies.
        let mut two = tet.clone();
        two.vertices
            .extend(tet.vertices.iter().map(|p| [p[0] + 5.0, p[1], p[2]]));
        two.triangles
            .extend(tet.triangles.iter().map(|t| t.map(|v| v + 4)));
        assert!(two.is_closed_and_oriented());
        assert_eq!(two.connected_components(), 2);
        assert_eq!(two.component_labels().1, vec![0, 0, 0, 0, 1, 1, 1, 1]);
        assert!((two.volume() - 2.0 / 6.0).abs() < 1e-14);
        let n = tet.vertex_normals();
        assert!(n[0].iter().all(|&c| c < 0.0) && (norm(n[1]) - 1.0).abs() < 1e-15);
    }
}
