//! Particles (density maxima), neighbour counts and defects on a sphere (paper section 5.1).
//!
//! A particle is a vertex whose ρ exceeds a threshold and every 1-ring neighbour; its position is
//! refined by a least-squares quadratic fit of ρ over the vertex and its ring in the tangent plane,
//! moved to the fit's stationary point (when that is a maximum within one ring), and projected back
//! onto the sphere. Two neighbour counts are computed:
//! - Delaunay: the vertex degree in the convex hull of the particles (the spherical Delaunay
//!   triangulation). For any triangulation of the sphere Σ(6 − n_i) = 12 (Euler), checked.
//! - Euclidean (the paper): n_i = #{j ≠ i : |p_i − p_j| < 1.5a}. It fails at high curvature: on a
//!   sphere of diameter < 1.5a every particle neighbours all others.

use crate::mesh::{add, cross, dot, norm, normalize, scale, sub, SphereMesh};
use crate::potential::f_pot;
use nalgebra::{DMatrix, DVector};
use parry3d_f64::math::Vector;
use std::collections::{BTreeSet, HashMap};

#[derive(Debug, thiserror::Error)]
pub enum ParticleError {
    #[error("convex hull of {n} particles failed: {msg}")]
    Hull { n: usize, msg: String },
    #[error("the Delaunay triangulation of the particles violates Euler's formula: sum(6 - n) = {charge}, expected 12 ({missing} particles not on the hull)")]
    Euler { charge: i64, missing: usize },
    #[error("fewer than 4 particles ({0}): no triangulation of the sphere")]
    TooFew(usize),
}

/// Vertex maxima of ρ above `threshold`, each exactly once, in increasing index order.
///
/// A vertex strictly above all its 1-ring neighbours is a maximum. A plateau (a connected set of
/// vertices with bitwise-equal ρ, connected through mesh edges) whose outer neighbours are all
/// strictly lower is one maximum too, represented by its smallest vertex index; a plateau with a
/// higher neighbour is none.
pub fn vertex_maxima(neighbours: &[Vec<usize>], rho: &[f64], threshold: f64) -> Vec<usize> {
    (0..rho.len())
        .filter(|&i| {
            let above = rho[i] > threshold;
            if !above || neighbours[i].iter().any(|&j| rho[j] > rho[i]) {
                return false;
            }
            if neighbours[i].iter().all(|&j| rho[j] < rho[i]) {
                return true;
            }
            plateau_maximum(neighbours, rho, i)
        })
        .collect()
}

/// Whether vertex `i` is the smallest index of a plateau (vertices of ρ equal to ρ_i, connected
/// through edges) that no neighbour exceeds.
fn plateau_maximum(neighbours: &[Vec<usize>], rho: &[f64], i: usize) -> bool {
    let level = rho[i];
    let mut seen = std::collections::BTreeSet::from([i]);
    let mut stack = vec![i];
    while let Some(v) = stack.pop() {
        for &j in &neighbours[v] {
            if rho[j] > level {
                return false;
            }
            if rho[j] == level && seen.insert(j) {
                if j < i {
                    return false;
                }
                stack.push(j);
            }
        }
    }
    true
}

/// A located particle with its local fields.
#[derive(Clone, Debug)]
pub struct Located {
    pub vertex: usize,
    pub position: [f64; 3],
    pub rho: f64,
    pub grad_sq: f64,
    pub laplace_rho: f64,
}

/// Orthonormal tangent frame at a point of the sphere.
fn tangent_frame(x: [f64; 3]) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let n = normalize(x);
    let helper = if n[0].abs() < 0.9 {
        [1.0, 0.0, 0.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    let t1 = normalize(cross(n, helper));
    let t2 = cross(n, t1);
    (n, t1, t2)
}

/// Locate each vertex maximum to sub-vertex accuracy; ρ, |∇ρ|² and Δρ are taken from quadratic
/// least-squares fits of ρ and of the nodal Δρ over the vertex and its 1- and 2-rings.
pub fn locate(
    mesh: &SphereMesh,
    rho: &[f64],
    laplace_rho: &[f64],
    maxima: &[usize],
) -> Vec<Located> {
    maxima
        .iter()
        .map(|&i| {
            let xi = mesh.vertices[i];
            let (_, t1, t2) = tangent_frame(xi);
            // 1- and 2-ring: enough points (≥ 16) for a well-conditioned six-term fit.
            let mut ring: BTreeSet<usize> = BTreeSet::new();
            ring.insert(i);
            for &j in &mesh.neighbours[i] {
                ring.insert(j);
                for &k in &mesh.neighbours[j] {
                    ring.insert(k);
                }
            }
            let pts: Vec<usize> = ring.into_iter().collect();
            let a = DMatrix::from_fn(pts.len(), 6, |r, c| {
                let d = sub(mesh.vertices[pts[r]], xi);
                let (u, v) = (dot(d, t1), dot(d, t2));
                [1.0, u, v, u * u, u * v, v * v][c]
            });
            let svd = a.clone().svd(true, true);
            let fit = |vals: &[f64]| -> [f64; 6] {
                let b = DVector::from_iterator(pts.len(), pts.iter().map(|&p| vals[p]));
                let c = svd.solve(&b, 1e-12).unwrap_or_else(|_| DVector::zeros(6));
                [c[0], c[1], c[2], c[3], c[4], c[5]]
            };
            let c = fit(rho);
            let cn = fit(laplace_rho);
            let h_edge = mesh.neighbours[i]
                .iter()
                .map(|&j| norm(sub(mesh.vertices[j], xi)))
                .fold(0.0, f64::max);
            // Stationary point of the quadratic: H (u, v) = −g.
            let (h11, h12, h22) = (2.0 * c[3], c[4], 2.0 * c[5]);
            let det = h11 * h22 - h12 * h12;
            let (mut u, mut v) = (0.0, 0.0);
            if det > 0.0 && h11 < 0.0 {
                let su = (-c[1] * h22 + c[2] * h12) / det;
                let sv = (-c[2] * h11 + c[1] * h12) / det;
                if (su * su + sv * sv).sqrt() <= h_edge {
                    u = su;
                    v = sv;
                }
            }
            let eval = |c: &[f64; 6]| {
                c[0] + c[1] * u + c[2] * v + c[3] * u * u + c[4] * u * v + c[5] * v * v
            };
            let gu = c[1] + 2.0 * c[3] * u + c[4] * v;
            let gv = c[2] + c[4] * u + 2.0 * c[5] * v;
            let p = add(xi, add(scale(t1, u), scale(t2, v)));
            Located {
                vertex: i,
                position: scale(normalize(p), mesh.radius),
                rho: eval(&c),
                grad_sq: gu * gu + gv * gv,
                laplace_rho: eval(&cn),
            }
        })
        .collect()
}

/// Energy density e = f(ρ) − |∇ρ|² + ½(Δρ)² at a particle.
pub fn energy_density(p: &Located, eps: f64) -> f64 {
    f_pot(p.rho, eps) - p.grad_sq + 0.5 * p.laplace_rho * p.laplace_rho
}

/// g = f(ρ) − |∇ρ|² − ½(Δρ)² at a particle (section 5.2).
pub fn g_value(p: &Located, eps: f64) -> f64 {
    f_pot(p.rho, eps) - p.grad_sq - 0.5 * p.laplace_rho * p.laplace_rho
}

/// Neighbours in the Delaunay triangulation of points on a sphere: the edges of their convex hull,
/// one sorted set per point (empty for a point not on the hull).
pub fn neighbours_delaunay(points: &[[f64; 3]]) -> Result<Vec<BTreeSet<usize>>, ParticleError> {
    let n = points.len();
    if n < 4 {
        return Err(ParticleError::TooFew(n));
    }
    let pts: Vec<Vector> = points
        .iter()
        .map(|p| Vector::new(p[0], p[1], p[2]))
        .collect();
    let (hv, tris) =
        parry3d_f64::transformation::try_convex_hull(&pts).map_err(|e| ParticleError::Hull {
            n,
            msg: format!("{e:?}"),
        })?;
    // The hull returns its own vertex list (a subset of the input); map back by exact coordinates.
    let key = |v: &Vector| (v.x.to_bits(), v.y.to_bits(), v.z.to_bits());
    let index: HashMap<_, usize> = pts.iter().enumerate().map(|(i, v)| (key(v), i)).collect();
    let map: Vec<Option<usize>> = hv.iter().map(|v| index.get(&key(v)).copied()).collect();
    let mut nb: Vec<BTreeSet<usize>> = vec![BTreeSet::new(); n];
    for t in &tris {
        let ids: Vec<Option<usize>> = t.iter().map(|&k| map[k as usize]).collect();
        if ids.iter().any(|x| x.is_none()) {
            return Err(ParticleError::Hull {
                n,
                msg: "hull vertex not among the input points".into(),
            });
        }
        let ids: Vec<usize> = ids.into_iter().flatten().collect();
        for a in 0..3 {
            for b in 0..3 {
                if a != b {
                    nb[ids[a]].insert(ids[b]);
                }
            }
        }
    }
    Ok(nb)
}

/// Delaunay coordination: vertex degrees of the convex hull of the points. Errors when the hull
/// misses a point or Σ(6 − n) ≠ 12.
pub fn coordination_delaunay(points: &[[f64; 3]]) -> Result<Vec<usize>, ParticleError> {
    let coord: Vec<usize> = neighbours_delaunay(points)?
        .iter()
        .map(|s| s.len())
        .collect();
    let missing = coord.iter().filter(|&&c| c == 0).count();
    let charge: i64 = coord.iter().map(|&c| 6 - c as i64).sum();
    if missing > 0 || charge != 12 {
        return Err(ParticleError::Euler { charge, missing });
    }
    Ok(coord)
}

/// Euclidean count of the paper: #{j ≠ i : |p_i − p_j| < cutoff}.
pub fn coordination_euclid(points: &[[f64; 3]], cutoff: f64) -> Vec<usize> {
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            points
                .iter()
                .enumerate()
                .filter(|(j, q)| *j != i && norm(sub(*p, **q)) < cutoff)
                .count()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{geodesic_points, icosahedron};

    #[test]
    fn icosahedron_is_all_fivefold() {
        let (v, _) = icosahedron();
        let c = coordination_delaunay(&v).unwrap();
        assert!(c.iter().all(|&n| n == 5));
    }

    #[test]
    fn geodesic_arrangement_has_twelve_pentamers() {
        for k in [2, 3, 4] {
            let p = geodesic_points(k, 10.0);
            let c = coordination_delaunay(&p).unwrap();
            assert_eq!(c.iter().filter(|&&n| n == 5).count(), 12);
            assert_eq!(c.iter().filter(|&&n| n == 6).count(), p.len() - 12);
        }
    }

    #[test]
    fn euclidean_rule_saturates_on_small_spheres() {
        let (v, _) = icosahedron();
        let small: Vec<[f64; 3]> = v.iter().map(|p| scale(*p, 4.0)).collect();
        let c = coordination_euclid(&small, 1.5 * crate::potential::LATTICE_SPACING);
        assert!(c.iter().all(|&n| n == 11), "{c:?}");
    }

    #[test]
    fn maxima_above_lower_neighbours() {
        let nb = vec![vec![1], vec![0, 2], vec![1]];
        assert_eq!(vertex_maxima(&nb, &[1.0, 0.0, 2.0], 0.5), vec![0, 2]);
        assert_eq!(vertex_maxima(&nb, &[0.2, 0.0, 2.0], 0.5), vec![2]);
    }

    /// A maximum on two (or more) vertices of bitwise-equal ρ is one particle, at the smallest
    /// index of the plateau; a plateau with a higher neighbour is none. On a geodesic mesh: one
    /// Gaussian bump whose top vertex and one neighbour are set to the same value, and a second
    /// bump whose top is a three-vertex plateau (a triangle).
    #[test]
    fn plateau_maxima_are_found_exactly_once() {
        let nb = vec![vec![1], vec![0, 2], vec![1, 3], vec![2]];
        assert_eq!(vertex_maxima(&nb, &[1.0, 1.0, 0.0, 0.0], 0.5), vec![0]);
        assert_eq!(vertex_maxima(&nb, &[0.0, 1.0, 1.0, 0.0], 0.5), vec![1]);
        // Plateau with a higher neighbour: not a maximum; the higher vertex is.
        assert_eq!(vertex_maxima(&nb, &[1.0, 1.0, 2.0, 0.0], 0.5), vec![2]);
        // Below the threshold: nothing.
        assert_eq!(
            vertex_maxima(&nb, &[0.4, 0.4, 0.0, 0.0], 0.5),
            Vec::<usize>::new()
        );

        let m = SphereMesh::geodesic(8, 10.0);
        let bump = |c: [f64; 3]| {
            let c = scale(normalize(c), 10.0);
            move |x: [f64; 3]| (-dot(sub(x, c), sub(x, c)) / 4.0).exp()
        };
        let (b1, b2) = (bump([0.0, 0.0, 1.0]), bump([0.0, 0.0, -1.0]));
        let mut rho: Vec<f64> = m.vertices.iter().map(|&x| b1(x) + b2(x)).collect();
        let strict = vertex_maxima(&m.neighbours, &rho, 0.1);
        assert_eq!(strict.len(), 2, "{strict:?}");
        // Bump 1: its top vertex and a neighbour bitwise equal.
        let top1 = strict[0];
        let other = m.neighbours[top1][0];
        rho[other] = rho[top1];
        // Bump 2: a triangle of three vertices at one value above everything around them.
        let top2 = strict[1];
        let tri = m
            .triangles
            .iter()
            .find(|t| t.contains(&top2))
            .copied()
            .unwrap();
        for &v in &tri {
            rho[v] = rho[top2];
        }
        let found = vertex_maxima(&m.neighbours, &rho, 0.1);
        let mut want = vec![top1.min(other), *tri.iter().min().unwrap()];
        want.sort();
        assert_eq!(
            found, want,
            "one maximum per plateau, at its smallest index"
        );
    }

    #[test]
    fn subvertex_fit_recovers_an_offset_peak() {
        let m = SphereMesh::geodesic(12, 10.0);
        let target = scale(normalize([0.3, 0.2, 1.0]), 10.0);
        let rho: Vec<f64> = m
            .vertices
            .iter()
            .map(|x| (-dot(sub(*x, target), sub(*x, target)) / 4.0).exp())
            .collect();
        let lap = vec![0.0; rho.len()];
        let maxima = vertex_maxima(&m.neighbours, &rho, 0.1);
        assert_eq!(maxima.len(), 1);
        let loc = &locate(&m, &rho, &lap, &maxima)[0];
        let err_vertex = norm(sub(m.vertices[maxima[0]], target));
        let err_fit = norm(sub(loc.position, target));
        assert!(
            err_fit < 0.25 * err_vertex.max(1e-3),
            "fit {err_fit} vertex {err_vertex}"
        );
    }
}
