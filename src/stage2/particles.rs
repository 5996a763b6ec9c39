//! Particles in 3-D: the maxima of the diffuse density on the grid, their g and coordination.

use crate::diffuse::evolution::{Morph, MorphError};
use crate::mesh::{norm, normalize, sub};
use crate::particles::coordination_delaunay;
use serde::{Deserialize, Serialize};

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
    let e = m.e_kappa(&s.phi)?;
    let band = m.band(&e);
    let rt: Vec<f64> = e.iter().zip(&s.rho).map(|(a, b)| a * b).collect();
    let [nx, ny, nz] = g.n;
    let mut found = Vec::new();
    let grad2 = g.grad_norm_sq(&s.rho)?;
    let mut div = vec![0.0; g.len()];
    g.div_a_grad(&band, &s.rho, &mut div)?;
    for k in 1..nz.saturating_sub(1) {
        for j in 1..ny.saturating_sub(1) {
            for i in 1..nx.saturating_sub(1) {
                let c = g.idx(i, j, k);
                if rt[c] <= 0.0 || band[c] <= 0.0 {
                    continue;
                }
                let mut is_max = true;
                'nb: for dk in -1i64..=1 {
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
                            if rt[q] > rt[c] || (rt[q] == rt[c] && q < c) {
                                is_max = false;
                                break 'nb;
                            }
                        }
                    }
                }
                if !is_max {
                    continue;
                }
                let mut x = g.centre(i, j, k);
                let strides = [1usize, nx, nx * ny];
                for (ax, st) in strides.iter().enumerate() {
                    let (a, b0, cc) = (rt[c - st], rt[c], rt[c + st]);
                    let den = a - 2.0 * b0 + cc;
                    if den < 0.0 {
                        x[ax] += g.h * (0.5 * (a - cc) / den).clamp(-0.5, 0.5);
                    }
                }
                let r = s.rho[c];
                let lk = div[c] / band[c];
                let f = crate::potential::f_pot(r, m.p.epsilon);
                found.push((
                    Particle3 {
                        position: x,
                        coordination: 0,
                        g: f - grad2[c] - 0.5 * lk * lk,
                    },
                    rt[c],
                ));
            }
        }
    }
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
        let cen = centroid(found.iter().map(|p| p.position));
        let dirs: Vec<[f64; 3]> = found
            .iter()
            .map(|p| normalize(sub(p.position, cen)))
            .collect();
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
