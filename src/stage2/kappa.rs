//! κ_N on the grid from the 3-D particles: DDL from the defects, VBS from every particle's g.

use super::particles::Particle3;
use super::scene::{MorphScene, StiffnessModel};
use super::Stage2Error;
use crate::diffuse::evolution::Morph;
use crate::stiffness::{limit_neighbour_ratio, Ddl, Vbs, NEIGHBOUR_RATIO};

/// κ_N at every cell centre for the scene's stiffness model, and the number of cells the VBS
/// grid floor raised (0 for DDL).
pub(super) fn build_kappa(
    scene: &MorphScene,
    m: &Morph,
    parts: &[Particle3],
    a: f64,
) -> Result<(Vec<f64>, usize), Stage2Error> {
    Ok(match scene.stiffness {
        StiffnessModel::Ddl { m_n, delta } => {
            let defects: Vec<[f64; 3]> = parts
                .iter()
                .filter(|p| p.coordination != 6)
                .map(|p| p.position)
                .collect();
            (Ddl::new(defects, m_n, a, delta)?.kappa_many(&centres(m)), 0)
        }
        StiffnessModel::Vbs { m_n, beta, delta } => {
            let (_, kn, raised) = vbs_kappa(m, parts, m_n, beta, delta)?;
            (kn, raised)
        }
    })
}

fn centres(m: &Morph) -> Vec<[f64; 3]> {
    let g = &m.grid;
    (0..g.len())
        .map(|p| {
            let [i, j, k] = g.ijk(p);
            g.centre(i, j, k)
        })
        .collect()
}

/// The VBS κ_N of [`build_kappa`]: the fitted VBS, κ_N at every cell centre after the grid floor
/// [`limit_neighbour_ratio`], and the number of cells the floor raised.
pub fn vbs_kappa(
    m: &Morph,
    parts: &[Particle3],
    m_n: f64,
    beta: f64,
    delta: f64,
) -> Result<(Vbs, Vec<f64>, usize), Stage2Error> {
    let centres = centres(m);
    let e = m
        .e_kappa(&m.state.phi)
        .map_err(|err| Stage2Error::Evolution {
            err,
            checkpoint: "(none)".into(),
        })?;
    let band = m.band(&e);
    let band_pts: Vec<[f64; 3]> = centres
        .iter()
        .zip(&band)
        .filter(|(_, b)| **b > 0.0)
        .map(|(c, _)| *c)
        .collect();
    let vbs = Vbs::new(
        parts.iter().map(|p| p.position).collect(),
        parts.iter().map(|p| p.g).collect(),
        beta,
        m_n,
        delta,
        &band_pts,
    )?;
    // The clamp point g̃ = g̃_min is one cell with κ_N = δκ_N among neighbours ~10⁴× stiffer at
    // δκ_N = 1e-4; the floor keeps its profile. On Fig 7.6 at δκ_N = 1 it raises 0 cells at
    // N = 9 but 2 at N = 93 (docs/study.md).
    let mut kn = vbs.kappa_many(&centres);
    let raised = limit_neighbour_ratio(&m.grid, &mut kn, NEIGHBOUR_RATIO);
    Ok((vbs, kn, raised))
}
