//! Triangulated spheres: the geodesic (class I) subdivision of an icosahedron, projected radially.
//!
//! Frequency `n` splits every icosahedral face into n² triangles, giving V = 10n² + 2 vertices,
//! E = 30n², F = 20n². Every vertex lies on the sphere of radius R to round-off (it is normalised and
//! scaled), and all triangles are oriented counter-clockwise seen from outside (outward normals).
//! The same construction yields the points of a geodesic icosahedron with N = 10T + 2, T = n², used
//! for icosahedral initial conditions (Fig 5.1).

use std::collections::HashMap;

/// A closed triangle mesh of a sphere.
#[derive(Clone, Debug)]
pub struct SphereMesh {
    pub radius: f64,
    /// Subdivision frequency of the icosahedron.
    pub frequency: usize,
    pub vertices: Vec<[f64; 3]>,
    /// Counter-clockwise seen from outside.
    pub triangles: Vec<[usize; 3]>,
    /// Sorted 1-ring neighbours of every vertex (without the vertex itself).
    pub neighbours: Vec<Vec<usize>>,
}

/// Edge-length statistics of a mesh.
#[derive(Clone, Copy, Debug)]
pub struct EdgeStats {
    pub min: f64,
    pub mean: f64,
    pub max: f64,
}

/// The 12 vertices and 20 faces of a regular icosahedron on the unit sphere.
pub fn icosahedron() -> (Vec<[f64; 3]>, Vec<[usize; 3]>) {
    let p = (1.0 + 5f64.sqrt()) / 2.0;
    let raw = [
        [-1.0, p, 0.0],
        [1.0, p, 0.0],
        [-1.0, -p, 0.0],
        [1.0, -p, 0.0],
        [0.0, -1.0, p],
        [0.0, 1.0, p],
        [0.0, -1.0, -p],
        [0.0, 1.0, -p],
        [p, 0.0, -1.0],
        [p, 0.0, 1.0],
        [-p, 0.0, -1.0],
        [-p, 0.0, 1.0],
    ];
    let verts = raw.iter().map(|v| normalize(*v)).collect();
    let faces = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    (verts, faces)
}

/// Points of the class-I geodesic icosahedron of frequency `n` on the sphere of radius `radius`
/// (10n² + 2 points: the icosahedral particle arrangement with T = n²).
pub fn geodesic_points(n: usize, radius: f64) -> Vec<[f64; 3]> {
    SphereMesh::geodesic(n, radius).vertices
}

/// Geodesic points relaxed by Coulomb (Thomson) repulsion on the unit sphere, then scaled.
/// The radial projection crowds points near the icosahedron's vertices (spacing varies ~20 % at
/// n = 6); the repulsion evens it out while keeping the topology, the 12 five-fold sites and the
/// symmetry, so a density seeded at these points starts close to an equilibrium lattice.
pub fn relaxed_geodesic_points(n: usize, radius: f64, iterations: usize) -> Vec<[f64; 3]> {
    let mut p: Vec<[f64; 3]> = SphereMesh::geodesic(n, 1.0).vertices;
    let np = p.len();
    // Step ~ a small fraction of the spacing (≈ 1/n on the unit sphere) per unit force scale.
    let spacing = 1.1 / n as f64;
    for _ in 0..iterations {
        let forces: Vec<[f64; 3]> = (0..np)
            .map(|i| {
                let mut f = [0.0; 3];
                for j in 0..np {
                    if i != j {
                        let d = sub(p[i], p[j]);
                        let r2 = dot(d, d);
                        f = add(f, scale(d, 1.0 / (r2 * r2.sqrt())));
                    }
                }
                // tangential part
                sub(f, scale(p[i], dot(f, p[i])))
            })
            .collect();
        let fmax = forces.iter().map(|f| norm(*f)).fold(0.0, f64::max);
        if fmax == 0.0 {
            break;
        }
        let step = 0.05 * spacing / fmax;
        for (x, f) in p.iter_mut().zip(&forces) {
            *x = normalize(add(*x, scale(*f, step)));
        }
    }
    p.into_iter().map(|x| scale(x, radius)).collect()
}

impl SphereMesh {
    /// The geodesic sphere of frequency `n ≥ 1`.
    #[allow(clippy::needless_range_loop)] // (i, j) are lattice coordinates, not just indices
    pub fn geodesic(n: usize, radius: f64) -> SphereMesh {
        assert!(n >= 1, "frequency must be at least 1");
        let (ico_v, ico_f) = icosahedron();
        let mut vertices: Vec<[f64; 3]> = Vec::with_capacity(10 * n * n + 2);
        // Points shared between faces are deduplicated on a quantised key of the unit vector:
        // distinct points are at least ~1/n apart, far above the quantum.
        let mut index: HashMap<[i64; 3], usize> = HashMap::new();
        let mut id_of = |p: [f64; 3], vertices: &mut Vec<[f64; 3]>| -> usize {
            let u = normalize(p);
            let key = [
                (u[0] * 1e9).round() as i64,
                (u[1] * 1e9).round() as i64,
                (u[2] * 1e9).round() as i64,
            ];
            *index.entry(key).or_insert_with(|| {
                vertices.push([u[0] * radius, u[1] * radius, u[2] * radius]);
                vertices.len() - 1
            })
        };
        let mut triangles = Vec::with_capacity(20 * n * n);
        let nf = n as f64;
        for f in &ico_f {
            let (a, b, c) = (ico_v[f[0]], ico_v[f[1]], ico_v[f[2]]);
            // Lattice point (i, j): a + i/n (b - a) + j/n (c - a), i + j ≤ n.
            #[allow(clippy::needless_range_loop)]
            // (i, j) are lattice coordinates, not just indices
            let mut ids = vec![vec![0usize; n + 1]; n + 1];
            for i in 0..=n {
                for j in 0..=(n - i) {
                    let (s, t) = (i as f64 / nf, j as f64 / nf);
                    let p = [
                        a[0] + s * (b[0] - a[0]) + t * (c[0] - a[0]),
                        a[1] + s * (b[1] - a[1]) + t * (c[1] - a[1]),
                        a[2] + s * (b[2] - a[2]) + t * (c[2] - a[2]),
                    ];
                    ids[i][j] = id_of(p, &mut vertices);
                }
            }
            for i in 0..n {
                for j in 0..(n - i) {
                    triangles.push([ids[i][j], ids[i + 1][j], ids[i][j + 1]]);
                    if i + j + 1 < n {
                        triangles.push([ids[i + 1][j], ids[i + 1][j + 1], ids[i][j + 1]]);
                    }
                }
            }
        }
        // Orient every triangle outward (the face list above is already, but do not rely on it).
        for t in &mut triangles {
            let (p, q, r) = (vertices[t[0]], vertices[t[1]], vertices[t[2]]);
            let nrm = cross(sub(q, p), sub(r, p));
            if dot(nrm, p) < 0.0 {
                t.swap(1, 2);
            }
        }
        let neighbours = build_neighbours(vertices.len(), &triangles);
        SphereMesh {
            radius,
            frequency: n,
            vertices,
            triangles,
            neighbours,
        }
    }

    /// The geodesic sphere whose mean edge length is at most `h` (smallest such frequency).
    pub fn with_edge_length(radius: f64, h: f64) -> SphereMesh {
        // Mean geodesic edge ≈ icosahedron edge / n = 1.0515 R / n, stretched ~5 % by projection.
        let mut n = ((1.0515 * radius / h).ceil() as usize).max(1);
        loop {
            let m = SphereMesh::geodesic(n, radius);
            if m.edge_stats().mean <= h || n > 4096 {
                return m;
            }
            n += 1;
        }
    }

    pub fn n_vertices(&self) -> usize {
        self.vertices.len()
    }

    /// Edge-length statistics over the unique edges.
    pub fn edge_stats(&self) -> EdgeStats {
        let (mut min, mut max, mut sum, mut count) = (f64::INFINITY, 0.0f64, 0.0, 0usize);
        for (i, nb) in self.neighbours.iter().enumerate() {
            for &j in nb.iter().filter(|&&j| j > i) {
                let l = norm(sub(self.vertices[i], self.vertices[j]));
                min = min.min(l);
                max = max.max(l);
                sum += l;
                count += 1;
            }
        }
        EdgeStats {
            min,
            mean: sum / count as f64,
            max,
        }
    }

    /// Total area of the flat triangles.
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                triangle_area(
                    self.vertices[t[0]],
                    self.vertices[t[1]],
                    self.vertices[t[2]],
                )
            })
            .sum()
    }
}

fn build_neighbours(nv: usize, triangles: &[[usize; 3]]) -> Vec<Vec<usize>> {
    let mut nb = vec![Vec::with_capacity(6); nv];
    for t in triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            nb[a].push(b);
            nb[b].push(a);
        }
    }
    for l in &mut nb {
        l.sort_unstable();
        l.dedup();
    }
    nb
}

pub fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
pub fn normalize(a: [f64; 3]) -> [f64; 3] {
    scale(a, 1.0 / norm(a))
}
/// `a / |a|`, or `None` for a zero or non-finite `a`.
pub fn try_normalize(a: [f64; 3]) -> Option<[f64; 3]> {
    let n = norm(a);
    (n.is_finite() && n > 1e-300).then(|| [a[0] / n, a[1] / n, a[2] / n])
}
/// Why [`hull_triangles`] found no hull.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum HullError {
    #[error("{0} points: a convex hull needs at least 4")]
    TooFew(usize),
    #[error("convex hull of {n} points failed: {msg}")]
    Failed { n: usize, msg: String },
    #[error("a vertex of the convex hull of {n} points is not among the points")]
    NotAmongPoints { n: usize },
}

/// Triangles of the convex hull of `points`, as indices into `points`: for points on a sphere,
/// the spherical Delaunay triangulation. parry3d returns its own vertex list; it is mapped back
/// to the input by exact coordinates. A point inside the hull appears in no triangle.
pub fn hull_triangles(points: &[[f64; 3]]) -> Result<Vec<[usize; 3]>, HullError> {
    use parry3d_f64::math::Vector;
    use std::collections::HashMap;
    let n = points.len();
    if n < 4 {
        return Err(HullError::TooFew(n));
    }
    let pts: Vec<Vector> = points
        .iter()
        .map(|p| Vector::new(p[0], p[1], p[2]))
        .collect();
    let (hv, tris) =
        parry3d_f64::transformation::try_convex_hull(&pts).map_err(|e| HullError::Failed {
            n,
            msg: format!("{e:?}"),
        })?;
    let key = |v: &Vector| (v.x.to_bits(), v.y.to_bits(), v.z.to_bits());
    let index: HashMap<_, usize> = pts.iter().enumerate().map(|(i, v)| (key(v), i)).collect();
    let map = |k: u32| -> Result<usize, HullError> {
        hv.get(k as usize)
            .and_then(|v| index.get(&key(v)).copied())
            .ok_or(HullError::NotAmongPoints { n })
    };
    tris.iter()
        .map(|t| Ok([map(t[0])?, map(t[1])?, map(t[2])?]))
        .collect()
}

pub fn triangle_area(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> f64 {
    0.5 * norm(cross(sub(b, a), sub(c, a)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_counts_and_radius() {
        for n in [1, 2, 3, 5, 8] {
            let m = SphereMesh::geodesic(n, 3.5);
            assert_eq!(m.vertices.len(), 10 * n * n + 2);
            assert_eq!(m.triangles.len(), 20 * n * n);
            let edges: usize = m.neighbours.iter().map(|l| l.len()).sum::<usize>() / 2;
            assert_eq!(edges, 30 * n * n);
            for v in &m.vertices {
                assert!((norm(*v) - 3.5).abs() <= 1e-12 * 3.5);
            }
            let valence5 = m.neighbours.iter().filter(|l| l.len() == 5).count();
            assert_eq!(valence5, 12);
        }
    }

    #[test]
    fn orientation_is_consistent_and_outward() {
        let m = SphereMesh::geodesic(4, 1.0);
        let mut directed = std::collections::HashSet::new();
        let mut vol = 0.0;
        for t in &m.triangles {
            for k in 0..3 {
                assert!(
                    directed.insert((t[k], t[(k + 1) % 3])),
                    "directed edge twice"
                );
            }
            let (a, b, c) = (m.vertices[t[0]], m.vertices[t[1]], m.vertices[t[2]]);
            vol += dot(a, cross(b, c)) / 6.0;
        }
        for &(a, b) in &directed {
            assert!(
                directed.contains(&(b, a)),
                "edge without its twin: mesh not closed"
            );
        }
        assert!(vol > 0.0);
    }

    #[test]
    fn edge_length_target_is_met() {
        let m = SphereMesh::with_edge_length(11.5, 0.9);
        assert!(m.edge_stats().mean <= 0.9);
        let coarser = SphereMesh::geodesic(m.frequency - 1, 11.5);
        assert!(coarser.edge_stats().mean > 0.9);
    }
}
