//! What a stage-two run writes: the time series, the surfaces, the summary; the asphericity.

use super::particles::Particle3;
use super::steady::StopInfo;
use super::Stage2Error;
use crate::diffuse::evolution::{Energies, Morph};
use crate::diffuse::isosurface::{extract_isosurface, SurfaceMesh};
use crate::io::TriMeshData;
use crate::mesh::{norm, sub};
use parry3d_f64::math::Vector;
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::TriMesh;
use serde::{Deserialize, Serialize};

/// Mean-square asphericity ⟨ΔR²⟩/R̄² of a closed surface, area-weighted over triangle centroids.
pub fn asphericity(s: &SurfaceMesh) -> f64 {
    let mut area = 0.0;
    let mut rc = [0.0; 3];
    let cents: Vec<([f64; 3], f64)> = s
        .triangles
        .iter()
        .map(|t| {
            let (a, b, c) = (s.vertices[t[0]], s.vertices[t[1]], s.vertices[t[2]]);
            let ar = crate::mesh::triangle_area(a, b, c);
            (
                [
                    (a[0] + b[0] + c[0]) / 3.0,
                    (a[1] + b[1] + c[1]) / 3.0,
                    (a[2] + b[2] + c[2]) / 3.0,
                ],
                ar,
            )
        })
        .collect();
    for (c, a) in &cents {
        area += a;
        for k in 0..3 {
            rc[k] += a * c[k];
        }
    }
    if area == 0.0 {
        return 0.0;
    }
    rc = rc.map(|v| v / area);
    let rbar = cents
        .iter()
        .map(|(c, a)| a * norm(sub(*c, rc)))
        .sum::<f64>()
        / area;
    cents
        .iter()
        .map(|(c, a)| a * (norm(sub(*c, rc)) - rbar).powi(2))
        .sum::<f64>()
        / (area * rbar * rbar)
}

fn to_parry(m: &TriMeshData) -> Result<TriMesh, String> {
    if m.triangles.is_empty() {
        return Err("isosurface: no triangles".into());
    }
    let v: Vec<Vector> = m
        .points
        .iter()
        .map(|p| Vector::new(p[0], p[1], p[2]))
        .collect();
    let t: Vec<[u32; 3]> = m
        .triangles
        .iter()
        .map(|t| [t[0] as u32, t[1] as u32, t[2] as u32])
        .collect();
    TriMesh::new(v, t).map_err(|e| format!("isosurface: {e:?}"))
}

/// Symmetric Hausdorff distance between two closed surfaces: the largest distance from a vertex
/// of either to the triangles of the other (parry3d point projection), in the meshes' units.
pub fn hausdorff(a: &TriMeshData, b: &TriMeshData) -> Result<f64, String> {
    let (ta, tb) = (to_parry(a)?, to_parry(b)?);
    let one = |pts: &[[f64; 3]], m: &TriMesh| {
        pts.iter()
            .map(|p| m.distance_to_local_point(Vector::new(p[0], p[1], p[2]), false))
            .fold(0.0, f64::max)
    };
    Ok(one(&a.points, &tb).max(one(&b.points, &ta)))
}

/// One row of the time series.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct TimeSeries {
    pub time: Vec<f64>,
    pub f_pfc: Vec<f64>,
    pub f_helfrich: Vec<f64>,
    pub penalty_area: Vec<f64>,
    pub penalty_volume: Vec<f64>,
    pub a_kappa: Vec<f64>,
    pub v_kappa: Vec<f64>,
    pub rho_mass: Vec<f64>,
    /// Area and volume of the isosurface φ = ½.
    pub area: Vec<f64>,
    pub volume: Vec<f64>,
    pub asphericity: Vec<f64>,
    pub particles: Vec<usize>,
    pub phi_iterations: Vec<usize>,
    pub rho_iterations: Vec<usize>,
    /// Profile stability margin of the last step ([`crate::diffuse::evolution::profile_margin`];
    /// null: no negative tension in the layer, or no step yet).
    #[serde(default)]
    pub profile_margin: Vec<Option<f64>>,
    pub wall_s: Vec<f64>,
    /// The last accepted step's τ (runs with an adaptive step only; 0 at t = 0).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub tau: Vec<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SurfaceRef {
    pub file: String,
    pub time: f64,
}

/// Version of what a stage-two run computes from an unchanged scene and artifact, bumped when a
/// change of the code changes its results beyond the solver tolerance, so that `make` reruns
/// results an older build made (`capsid check-run`). 1: summaries without the field; 2: the VBS
/// density relaxation by default and `auto`'s factored density CG (18 Dec 2026); 3: the
/// three-level cycle for Q by default and the radial ρ extension (22 Dec 2026); 4: the
/// red–black cycle for Q by default and red–black Gauss–Seidel in the factored density CG
/// (22 Dec 2026); 5: the band φ solve starts from the last step's increment and holds the cells
/// within 10⁻⁵ of bulk (was 10⁻⁶) by default (22 Dec 2026); 6: the factored density CG's
/// designed polynomial c₀C + c₁CEC + CECEC (25 Dec 2026).
pub const NUMERICS_VERSION: u32 = 6;

fn numerics_v1() -> u32 {
    1
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct MorphSummary {
    pub schema: String,
    pub schema_version: u32,
    /// [`NUMERICS_VERSION`] of the build that made the run.
    #[serde(default = "numerics_v1")]
    pub numerics_version: u32,
    pub scene_name: String,
    pub scene: serde_json::Value,
    pub from: String,
    pub from_sha256: String,
    pub radius: f64,
    pub grid_spacing: f64,
    pub grid_cells: [usize; 3],
    pub box_half_width: f64,
    pub area_penalty: bool,
    pub particles_stage1: usize,
    pub particles_initial: usize,
    pub particles_final: usize,
    pub defects_initial: usize,
    pub defects_final: usize,
    /// Unit vectors from the centroid to the final defects.
    pub defect_directions: Vec<[f64; 3]>,
    pub asphericity: f64,
    pub surfaces: Vec<SurfaceRef>,
    pub steps: usize,
    pub simulated_time: f64,
    pub wall_time_s: f64,
    pub mean_phi_iterations: f64,
    pub mean_rho_iterations: f64,
    /// Mean unknowns per step of the φ solve (band core cells, or every cell) and of the
    /// density solve (its band); absent in summaries of older builds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_phi_cells: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_rho_cells: Option<f64>,
    pub seconds_per_step: f64,
    /// Wall seconds of the φ and the density halves of the steps run by this process, failed
    /// ones included (a resumed run counts its own steps only, unlike `wall_time_s`; absent in
    /// summaries of older builds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phase_seconds: Option<crate::diffuse::evolution::PhaseSeconds>,
    pub peak_memory_mb: f64,
    pub final_energies: Energies,
    pub final_particles: Vec<Particle3>,
    /// Cells the VBS κ_N floor raised in the κ_N last built (0 for DDL; absent after a resume
    /// with no rebuild since, and in summaries of older builds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kappa_floor_cells: Option<usize>,
    /// Steady state or t_end, and when (absent in summaries of older builds).
    #[serde(default)]
    pub stop: Option<StopInfo>,
    /// The adaptive step's counts and extremes (scenes with `adaptive`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_control: Option<super::adaptive::StepControl>,
}

/// Files of a stage-two result set in an output directory.
pub(super) fn is_result_file(name: &str) -> bool {
    matches!(name, "summary.json" | "timeseries.json" | "surfaces.pvd")
        || (name.starts_with("surface_") && name.ends_with(".vtu"))
}

/// Peak resident memory (VmHWM) in MiB, where /proc is available.
pub fn peak_memory_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// The isosurface φ = ½ with κ_N and ρ on its vertices.
pub(super) fn surface_of(m: &Morph) -> Result<SurfaceMesh, Stage2Error> {
    Ok(extract_isosurface(
        &m.grid,
        &m.state.phi,
        0.5,
        &[("kappa_n", &m.kappa_n), ("rho", &m.state.rho)],
    )?)
}

/// The ParaView collection of the surfaces (one time step each).
pub(super) fn pvd_string(surfaces: &[SurfaceRef]) -> String {
    let mut s = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"Collection\" version=\"0.1\">\n<Collection>\n",
    );
    for r in surfaces {
        s.push_str(&format!(
            "<DataSet timestep=\"{:?}\" part=\"0\" file=\"{}\"/>\n",
            r.time, r.file
        ));
    }
    s.push_str("</Collection>\n</VTKFile>\n");
    s
}
