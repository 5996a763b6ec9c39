//! κ_N on the grid from the 3-D particles: DDL from the defects, VBS from every particle's g.

use super::particles::Particle3;
use super::scene::{MorphScene, StiffnessModel};
use super::Stage2Error;
use crate::diffuse::evolution::Morph;
use crate::stiffness::{limit_neighbour_ratio, Ddl, Stiffness, Vbs, NEIGHBOUR_RATIO};
use rayon::prelude::*;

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
            (on_cells(m, &Ddl::new(defects, m_n, a, delta)?), 0)
        }
        StiffnessModel::Vbs { m_n, beta, delta } => {
            let (_, kn, raised) = vbs_kappa(m, parts, m_n, beta, delta)?;
            (kn, raised)
        }
    })
}

/// The centre of cell `p`.
fn centre(m: &Morph, p: usize) -> [f64; 3] {
    let [i, j, k] = m.grid.ijk(p);
    m.grid.centre(i, j, k)
}

/// κ_N at every cell centre: bitwise `kappa_many` of the list of centres, without the list.
fn on_cells(m: &Morph, s: &impl Stiffness) -> Vec<f64> {
    (0..m.grid.len())
        .into_par_iter()
        .map(|p| s.kappa(centre(m, p)))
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
    let band = m.state_band().map_err(|err| Stage2Error::Evolution {
        err,
        checkpoint: "(none)".into(),
    })?;
    let band_pts: Vec<[f64; 3]> = band.cells.iter().map(|&c| centre(m, c)).collect();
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
    let mut kn = on_cells(m, &vbs);
    let raised = limit_neighbour_ratio(&m.grid, &mut kn, NEIGHBOUR_RATIO);
    Ok((vbs, kn, raised))
}
