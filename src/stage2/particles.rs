//! Particles in 3-D: the maxima of the diffuse density on the grid, their g and coordination.

use crate::diffuse::evolution::{Morph, MorphError};
use crate::mesh::{norm, normalize, sub};
use crate::particles::{coordination_delaunay, neighbours_delaunay, ParticleError};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;

/// A particle detected in 3-D.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Particle3 {
    pub position: [f64; 3],
    pub coordination: usize,
    pub g: f64,
}

/// Maxima of ρ̃ = e_κρ > 0 over the 26-neighbourhood, sub-cell by a parabola per axis, with their
/// g = f(ρ) − |∇ρ|² − ½(Δ_κρ)² and Delaunay coordination of their directions from the centroid.
pub fn particles_3d(m: &Morph) -> Result<Vec<Particle3>, MorphError> {
    let g = &m.grid;
    let s = &m.state;
    g.check("rho", &s.rho)?;
    // The maxima lie on the band (E > 0); ρ̃ is evaluated where it is read, so that no
    // grid-sized vector is formed.
    let band = m.state_band()?;
    let rt = |q: usize| m.e_kappa_at(&s.phi, q) * s.rho[q];
    let rho_b = band.gather(&s.rho);
    let lap = band.lap_e(&rho_b);
    let [nx, ny, nz] = g.n;
    let strides = [1usize, nx, nx * ny];
    let mut found: Vec<(Particle3, f64)> = (0..band.len())
        .into_par_iter()
        .filter_map(|l| {
            let c = band.cells[l];
            let [i, j, k] = g.ijk(c);
            if i == 0 || j == 0 || k == 0 || i + 1 >= nx || j + 1 >= ny || k + 1 >= nz {
                return None;
            }
            let rc = rt(c);
            if rc <= 0.0 {
                return None;
            }
            for dk in -1i64..=1 {
                for dj in -1i64..=1 {
                    for di in -1i64..=1 {
                        if di == 0 && dj == 0 && dk == 0 {
                            continue;
                        }
                        let q = g.idx(
                            (i as i64 + di) as usize,
                            (j as i64 + dj) as usize,
                            (k as i64 + dk) as usize,
                        );
                        // Ties broken by index so a plateau gives one maximum.
                        let rq = rt(q);
                        if rq > rc || (rq == rc && q < c) {
                            return None;
                        }
                    }
                }
            }
            let mut x = g.centre(i, j, k);
            for (ax, st) in strides.iter().enumerate() {
                let (a, b0, cc) = (rt(c - st), rc, rt(c + st));
                let den = a - 2.0 * b0 + cc;
                if den < 0.0 {
                    x[ax] += g.h * (0.5 * (a - cc) / den).clamp(-0.5, 0.5);
                }
            }
            let lk = lap[l];
            let f = crate::potential::f_pot(rho_b[l], m.p.epsilon);
            Some((
                Particle3 {
                    position: x,
                    coordination: 0,
                    g: f - g.grad_norm_sq_at(&s.rho, c) - 0.5 * lk * lk,
                },
                rc,
            ))
        })
        .collect();
    // Maxima closer than half the lattice spacing are one particle (the layer is several cells
    // thick, so a particle can show two maxima); keep the higher ρ̃. Without this, VBS sees two
    // nearly coincident interpolation points and its weights explode.
    found.sort_by(|a, b| b.1.total_cmp(&a.1));
    let min_sep = 0.5 * crate::potential::LATTICE_SPACING;
    let mut kept: Vec<(Particle3, f64)> = Vec::new();
    for f in found {
        if kept
            .iter()
            .all(|k| norm(sub(k.0.position, f.0.position)) >= min_sep)
        {
            kept.push(f);
        }
    }
    let mut found: Vec<Particle3> = kept.into_iter().map(|k| k.0).collect();
    if found.len() >= 4 {
        let dirs = directions(&found);
        if let Ok(c) = coordination_delaunay(&dirs) {
            for (p, ci) in found.iter_mut().zip(c) {
                p.coordination = ci;
            }
        }
    }
    Ok(found)
}

/// Mean of points (origin for none).
pub fn centroid(points: impl Iterator<Item = [f64; 3]>) -> [f64; 3] {
    let (mut c, mut n) = ([0.0; 3], 0usize);
    for p in points {
        c = crate::mesh::add(c, p);
        n += 1;
    }
    crate::mesh::scale(c, 1.0 / n.max(1) as f64)
}

/// Unit directions of the particles from their centroid: the points whose convex hull gives the
/// coordination.
fn directions(particles: &[Particle3]) -> Vec<[f64; 3]> {
    let cen = centroid(particles.iter().map(|p| p.position));
    particles
        .iter()
        .map(|p| normalize(sub(p.position, cen)))
        .collect()
}

/// A grain-boundary scar: a connected set of defects (coordination ≠ 6) in the neighbour graph.
/// An isolated five-fold particle is a scar of one.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub struct Scar {
    /// Indices into the particle list, ascending.
    pub particles: Vec<usize>,
    pub five_fold: usize,
    pub seven_fold: usize,
    /// Defects of any other coordination (4, 8, …).
    pub other: usize,
    /// Topological charge Σ(6 − n) over the scar.
    pub charge: i64,
    /// Neighbour pairs within the scar (i < j, ascending): the shape of the chain.
    pub links: Vec<[usize; 2]>,
}

/// Groups the vertices of degree ≠ 6 of a neighbour graph into connected components (edges
/// between two defects only). Longest first, then by smallest index.
pub fn scars_of_graph(neighbours: &[BTreeSet<usize>]) -> Vec<Scar> {
    let deg: Vec<usize> = neighbours.iter().map(|s| s.len()).collect();
    let defect = |i: usize| deg[i] != 6;
    let mut seen = vec![false; deg.len()];
    let mut out = Vec::new();
    for start in 0..deg.len() {
        if seen[start] || !defect(start) {
            continue;
        }
        seen[start] = true;
        let (mut stack, mut comp) = (vec![start], Vec::new());
        while let Some(k) = stack.pop() {
            comp.push(k);
            for &j in &neighbours[k] {
                if defect(j) && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        comp.sort_unstable();
        let count = |n: usize| comp.iter().filter(|&&i| deg[i] == n).count();
        let (five_fold, seven_fold) = (count(5), count(7));
        let links = comp
            .iter()
            .flat_map(|&i| neighbours[i].range(i + 1..).map(move |&j| [i, j]))
            .filter(|[_, j]| defect(*j))
            .collect();
        out.push(Scar {
            links,
            other: comp.len() - five_fold - seven_fold,
            charge: comp.iter().map(|&i| 6 - deg[i] as i64).sum(),
            particles: comp,
            five_fold,
            seven_fold,
        });
    }
    out.sort_by(|a, b| {
        b.particles
            .len()
            .cmp(&a.particles.len())
            .then(a.particles[0].cmp(&b.particles[0]))
    });
    out
}

/// Why the scars of a set of particles could not be found.
#[derive(Debug, thiserror::Error)]
pub enum ScarError {
    #[error(transparent)]
    Triangulation(#[from] ParticleError),
    #[error("particle {index}: recorded coordination {recorded}, but the Delaunay triangulation of the directions gives {found}")]
    Coordination {
        index: usize,
        recorded: usize,
        found: usize,
    },
    #[error("the run recorded no coordination (all {particles} particles have coordination 0: its triangulation of them failed)")]
    NoCoordination { particles: usize },
}

/// The scars of 3-D particles along the triangulation their coordination is counted on (the
/// convex hull of the directions from the centroid, as in `particles_3d`). Errors when a recorded
/// coordination differs from that triangulation's degree, or none was recorded (all 0).
pub fn scars(particles: &[Particle3]) -> Result<Vec<Scar>, ScarError> {
    if !particles.is_empty() && particles.iter().all(|p| p.coordination == 0) {
        return Err(ScarError::NoCoordination {
            particles: particles.len(),
        });
    }
    let nb = neighbours_delaunay(&directions(particles))?;
    for (index, (p, s)) in particles.iter().zip(&nb).enumerate() {
        if p.coordination != s.len() {
            return Err(ScarError::Coordination {
                index,
                recorded: p.coordination,
                found: s.len(),
            });
        }
    }
    Ok(scars_of_graph(&nb))
}

/// The scar list of a stage-two run as written beside its figure (`capsid fig7`) or by
/// `capsid scars`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ScarReport {
    pub schema: String,
    pub schema_version: u32,
    /// The summary.json the particles come from.
    pub from: String,
    pub particles: usize,
    pub defects: usize,
    /// Σ(6 − n) over all particles: 12 for a triangulated sphere.
    pub total_charge: i64,
    pub scars: Vec<Scar>,
}

pub const SCARS_SCHEMA: &str = "capsid-scars";
pub const SCARS_VERSION: u32 = 1;

impl ScarReport {
    /// The scars of a run's final particles; `from` names the summary they were read from.
    pub fn new(particles: &[Particle3], from: &str) -> Result<ScarReport, ScarError> {
        let scars = scars(particles)?;
        Ok(ScarReport {
            schema: SCARS_SCHEMA.into(),
            schema_version: SCARS_VERSION,
            from: from.into(),
            particles: particles.len(),
            defects: particles.iter().filter(|p| p.coordination != 6).count(),
            total_charge: particles.iter().map(|p| 6 - p.coordination as i64).sum(),
            scars,
        })
    }

    /// The count and lengths, e.g. "16 scars, lengths 5 (×4), 4, 3 (×5), 2 (×3), 1 (×3)".
    pub fn lengths_text(&self) -> String {
        let mut parts: Vec<String> = Vec::new();
        let mut i = 0;
        while i < self.scars.len() {
            let len = self.scars[i].particles.len();
            let same = self.scars[i..]
                .iter()
                .take_while(|s| s.particles.len() == len)
                .count();
            parts.push(if same == 1 {
                format!("{len}")
            } else {
                format!("{len} (×{same})")
            });
            i += same;
        }
        match self.scars.len() {
            0 => "no scars".into(),
            1 => format!("1 scar, length {}", parts[0]),
            n => format!("{n} scars, lengths {}", parts.join(", ")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{geodesic_points, icosahedron, scale};

    fn with_coordination(points: &[[f64; 3]]) -> Vec<Particle3> {
        let c = coordination_delaunay(points).unwrap();
        points
            .iter()
            .zip(c)
            .map(|(p, coordination)| Particle3 {
                position: *p,
                coordination,
                g: 0.0,
            })
            .collect()
    }

    /// Flips the edge a–b of a triangulation to the other diagonal c–d of its two triangles.
    fn flip(nb: &mut [BTreeSet<usize>], a: usize, b: usize) -> (usize, usize) {
        let common: Vec<usize> = nb[a].intersection(&nb[b]).copied().collect();
        assert_eq!(common.len(), 2, "a–b is not an edge between two triangles");
        let (c, d) = (common[0], common[1]);
        assert!(!nb[c].contains(&d));
        nb[a].remove(&b);
        nb[b].remove(&a);
        nb[c].insert(d);
        nb[d].insert(c);
        (c, d)
    }

    fn total_charge(s: &[Scar]) -> i64 {
        s.iter().map(|x| x.charge).sum()
    }

    #[test]
    fn icosahedron_is_one_scar_of_twelve() {
        // Every particle is five-fold and each neighbours five others: one component, its links
        // the icosahedron's 30 edges.
        let (v, _) = icosahedron();
        // Off the origin: the analysis takes directions from the centroid.
        let v: Vec<[f64; 3]> = v
            .iter()
            .map(|p| crate::mesh::add(scale(*p, 3.0), [1.0, -2.0, 0.5]))
            .collect();
        let s = scars(&with_coordination(&v)).unwrap();
        assert_eq!(s.len(), 1);
        assert_eq!(s[0].particles, (0..12).collect::<Vec<_>>());
        assert_eq!((s[0].five_fold, s[0].seven_fold, s[0].other), (12, 0, 0));
        assert_eq!((s[0].charge, s[0].links.len()), (12, 30));
    }

    #[test]
    fn geodesic_sphere_has_twelve_isolated_pentamers() {
        for k in [2, 4] {
            let p = geodesic_points(k, 10.0);
            let s = scars(&with_coordination(&p)).unwrap();
            assert_eq!(s.len(), 12);
            assert!(s
                .iter()
                .all(|x| x.particles.len() == 1 && x.charge == 1 && x.links.is_empty()));
        }
    }

    #[test]
    fn flip_next_to_a_pentamer_makes_a_five_seven_five_chain() {
        // Flipping the edge a–b opposite a pentamer p (p, a, b a triangle) moves p's charge onto
        // a 5–7–5 chain: a and b lose an edge (5), p gains one (6), the far vertex d gains one (7).
        let mut nb = neighbours_delaunay(&geodesic_points(4, 1.0)).unwrap();
        let p = (0..nb.len()).find(|&i| nb[i].len() == 5).unwrap();
        let a = *nb[p].iter().next().unwrap();
        let b = *nb[p].iter().find(|&&j| nb[a].contains(&j)).unwrap();
        let (c, d) = flip(&mut nb, a, b);
        let d = if c == p { d } else { c };
        let s = scars_of_graph(&nb);
        assert_eq!(s.len(), 12);
        let mut chain = vec![a, b, d];
        chain.sort_unstable();
        assert_eq!(s[0].particles, chain);
        assert_eq!((s[0].five_fold, s[0].seven_fold, s[0].charge), (2, 1, 1));
        // A chain a–d–b: the 7-fold particle in the middle, a–b no longer an edge.
        let mut want = vec![[a.min(d), a.max(d)], [b.min(d), b.max(d)]];
        want.sort_unstable();
        assert_eq!(s[0].links, want);
        assert!(s[1..]
            .iter()
            .all(|x| x.particles.len() == 1 && x.charge == 1));
        assert!(s.iter().all(|x| !x.particles.contains(&p)));
        assert_eq!(total_charge(&s), 12);
    }

    #[test]
    fn flip_among_hexamers_makes_a_neutral_dislocation_pair() {
        let mut nb = neighbours_delaunay(&geodesic_points(6, 1.0)).unwrap();
        // An edge whose ends and both opposite vertices are two edges or more from every pentamer.
        let near_pent = |i: usize| nb[i].len() == 5 || nb[i].iter().any(|&j| nb[j].len() == 5);
        let (a, b) = (0..nb.len())
            .flat_map(|a| nb[a].iter().map(move |&b| (a, b)))
            .find(|&(a, b)| {
                let common: Vec<usize> = nb[a].intersection(&nb[b]).copied().collect();
                !near_pent(a) && !near_pent(b) && common.iter().all(|&c| !near_pent(c))
            })
            .unwrap();
        let (c, d) = flip(&mut nb, a, b);
        let s = scars_of_graph(&nb);
        assert_eq!(s.len(), 13);
        let mut quad = vec![a, b, c, d];
        quad.sort_unstable();
        assert_eq!(s[0].particles, quad);
        assert_eq!((s[0].five_fold, s[0].seven_fold, s[0].charge), (2, 2, 0));
        // Four triangle sides and the new diagonal c–d.
        assert_eq!(s[0].links.len(), 5);
        assert_eq!(total_charge(&s), 12);
    }

    #[test]
    fn random_spheres_partition_their_defects_with_total_charge_twelve() {
        let mut rng = crate::rng::SplitMix64::new(11);
        for n in [20, 100, 300] {
            let pts: Vec<[f64; 3]> = (0..n)
                .map(|_| {
                    let z = rng.range(-1.0, 1.0);
                    let t = rng.range(0.0, std::f64::consts::TAU);
                    let r = (1.0 - z * z).sqrt();
                    [r * t.cos(), r * t.sin(), z]
                })
                .collect();
            let parts = with_coordination(&pts);
            let s = scars(&parts).unwrap();
            assert_eq!(total_charge(&s), 12, "n = {n}");
            // Every defect in exactly one scar, no six-fold particle in any.
            let mut owner = vec![None; n];
            for (k, x) in s.iter().enumerate() {
                for &i in &x.particles {
                    assert!(owner[i].is_none());
                    owner[i] = Some(k);
                }
            }
            let nb = neighbours_delaunay(&pts).unwrap();
            for i in 0..n {
                assert_eq!(
                    owner[i].is_some(),
                    parts[i].coordination != 6,
                    "n = {n}, {i}"
                );
                // Adjacent defects share a scar (components are maximal).
                for &j in &nb[i] {
                    if owner[i].is_some() && owner[j].is_some() {
                        assert_eq!(owner[i], owner[j]);
                    }
                }
            }
            assert!(s
                .windows(2)
                .all(|w| w[0].particles.len() >= w[1].particles.len()));
        }
    }

    #[test]
    fn recorded_coordination_that_differs_is_an_error() {
        let (v, _) = icosahedron();
        let mut p = with_coordination(&v);
        p[3].coordination = 6;
        let e = scars(&p).unwrap_err();
        assert!(
            matches!(
                e,
                ScarError::Coordination {
                    index: 3,
                    recorded: 6,
                    found: 5
                }
            ),
            "{e}"
        );
    }

    #[test]
    fn all_coordinations_zero_is_a_run_without_coordination() {
        let (v, _) = icosahedron();
        let mut p = with_coordination(&v);
        for q in &mut p {
            q.coordination = 0;
        }
        let e = scars(&p).unwrap_err();
        assert!(
            matches!(e, ScarError::NoCoordination { particles: 12 }),
            "{e}"
        );
        assert!(e.to_string().contains("recorded no coordination"), "{e}");
        // One zero among recorded coordinations is still a mismatch.
        let mut p = with_coordination(&v);
        p[0].coordination = 0;
        assert!(matches!(
            scars(&p).unwrap_err(),
            ScarError::Coordination { index: 0, .. }
        ));
    }

    #[test]
    fn report_states_count_and_lengths() {
        let r = ScarReport::new(
            &with_coordination(&geodesic_points(2, 1.0)),
            "x/summary.json",
        )
        .unwrap();
        assert_eq!((r.particles, r.defects, r.total_charge), (42, 12, 12));
        assert_eq!(r.lengths_text(), "12 scars, lengths 1 (×12)");
        let (v, _) = icosahedron();
        let one = ScarReport::new(&with_coordination(&v), "").unwrap();
        assert_eq!(one.lengths_text(), "1 scar, length 12");
        let back: ScarReport = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(back, r);
    }
}
