//! The defects artifact: the only contract between stage one and stage two.
//! Schema: `schema/defects.schema.json` (version [`DEFECTS_SCHEMA_VERSION`]).

use crate::io::{read_vtu, sha256_file, IoError, TriMeshData};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const DEFECTS_SCHEMA: &str = "capsid-defects";
pub const DEFECTS_SCHEMA_VERSION: u32 = 1;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Resolved {
    pub radius: f64,
    pub radius_rule: String,
    pub lattice_spacing: f64,
    pub threshold: f64,
    pub defect_rule: crate::scene::DefectRule,
    pub seed: u64,
    pub scheme: crate::scene::Scheme,
    pub tau: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MeshRef {
    /// Mesh file, relative to the JSON's directory.
    pub file: String,
    pub sha256: String,
    pub vertices: usize,
    pub triangles: usize,
    pub frequency: usize,
    pub edge_length_mean: f64,
    pub edge_length_max: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunStats {
    pub steps: usize,
    pub simulated_time: f64,
    pub wall_time_s: f64,
    pub final_energy: f64,
    pub converged: bool,
    pub stop_reason: String,
    pub mass_initial: f64,
    pub mass_final: f64,
    /// (t, F) at every steady-state check.
    pub energy_history: Vec<(f64, f64)>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Particle {
    pub position: [f64; 3],
    /// Delaunay coordination.
    pub coordination: usize,
    /// The paper's Euclidean count, |p_i − p_j| < 1.5a.
    pub coordination_euclid: usize,
    /// Coordination ≠ 6 under the scene's defect rule.
    pub defect: bool,
    pub rho: f64,
    pub energy_density: f64,
    pub g: f64,
    /// Mesh vertex of the density maximum.
    pub vertex: usize,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Group {
    pub count: usize,
    pub mean_energy_density: Option<f64>,
    pub mean_g: Option<f64>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Summary {
    pub n_particles: usize,
    pub coordination_counts: BTreeMap<String, usize>,
    pub coordination_counts_euclid: BTreeMap<String, usize>,
    /// Σ(6 − n_i) over the Delaunay coordination (12 on a sphere).
    pub topological_charge: i64,
    pub n_defects: usize,
    /// Delaunay 5-fold particles.
    pub pentamers: Group,
    /// Delaunay 6-fold particles.
    pub hexamers: Group,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DefectsArtifact {
    pub schema: String,
    pub schema_version: u32,
    pub scene: serde_json::Value,
    pub resolved: Resolved,
    pub mesh: MeshRef,
    pub run: RunStats,
    pub particles: Vec<Particle>,
    pub summary: Summary,
}

/// Counts per coordination as a map with string keys ("5" → 12).
pub fn count_map(c: impl Iterator<Item = usize>) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for n in c {
        *m.entry(n.to_string()).or_insert(0) += 1;
    }
    m
}

/// Summary of a particle list.
pub fn summarize(particles: &[Particle]) -> Summary {
    let group = |n: usize| {
        let sel: Vec<&Particle> = particles.iter().filter(|p| p.coordination == n).collect();
        let mean = |f: &dyn Fn(&Particle) -> f64| {
            (!sel.is_empty()).then(|| sel.iter().map(|p| f(p)).sum::<f64>() / sel.len() as f64)
        };
        Group {
            count: sel.len(),
            mean_energy_density: mean(&|p| p.energy_density),
            mean_g: mean(&|p| p.g),
        }
    };
    Summary {
        n_particles: particles.len(),
        coordination_counts: count_map(particles.iter().map(|p| p.coordination)),
        coordination_counts_euclid: count_map(particles.iter().map(|p| p.coordination_euclid)),
        topological_charge: particles.iter().map(|p| 6 - p.coordination as i64).sum(),
        n_defects: particles.iter().filter(|p| p.defect).count(),
        pentamers: group(5),
        hexamers: group(6),
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("{path}: cannot read defects artifact: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: not a defects artifact: {msg}")]
    Parse { path: String, msg: String },
    #[error("{path}: field `schema_version`: version {found} is not supported (this build reads {DEFECTS_SCHEMA_VERSION})")]
    Version { path: String, found: u64 },
    #[error("{path}: field `mesh.sha256`: mesh file {mesh} does not match its checksum (expected {expected}, found {found})")]
    Checksum {
        path: String,
        mesh: String,
        expected: String,
        found: String,
    },
    #[error("{path}: field `{field}`: {msg}")]
    Mismatch {
        path: String,
        field: String,
        msg: String,
    },
    #[error(transparent)]
    Io(#[from] IoError),
}

impl DefectsArtifact {
    /// Load, check schema name and version first (so an unknown version gets that message, not a
    /// field error), then the mesh checksum.
    pub fn load(path: &Path) -> Result<(DefectsArtifact, PathBuf), ArtifactError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| ArtifactError::Read {
            path: p.clone(),
            source,
        })?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| ArtifactError::Parse {
                path: p.clone(),
                msg: e.to_string(),
            })?;
        if value.get("schema").and_then(|s| s.as_str()) != Some(DEFECTS_SCHEMA) {
            return Err(ArtifactError::Parse {
                path: p,
                msg: format!("field `schema` must be \"{DEFECTS_SCHEMA}\""),
            });
        }
        let version = value
            .get("schema_version")
            .and_then(|v| v.as_u64())
            .unwrap_or(0);
        if version != DEFECTS_SCHEMA_VERSION as u64 {
            return Err(ArtifactError::Version {
                path: p,
                found: version,
            });
        }
        let art: DefectsArtifact =
            serde_json::from_value(value).map_err(|e| ArtifactError::Parse {
                path: p.clone(),
                msg: e.to_string(),
            })?;
        let mesh_path = path.parent().unwrap_or(Path::new(".")).join(&art.mesh.file);
        let found = sha256_file(&mesh_path)?;
        if found != art.mesh.sha256 {
            return Err(ArtifactError::Checksum {
                path: p,
                mesh: mesh_path.display().to_string(),
                expected: art.mesh.sha256.clone(),
                found,
            });
        }
        Ok((art, mesh_path))
    }

    /// The density mesh of the artifact, checked against the JSON.
    pub fn load_mesh(
        &self,
        json_path: &Path,
        mesh_path: &Path,
    ) -> Result<TriMeshData, ArtifactError> {
        let mesh = read_vtu(mesh_path)?;
        let p = json_path.display().to_string();
        if mesh.points.len() != self.mesh.vertices || mesh.triangles.len() != self.mesh.triangles {
            return Err(ArtifactError::Mismatch {
                path: p,
                field: "mesh.vertices".into(),
                msg: format!(
                    "mesh has {} vertices / {} triangles, the JSON says {} / {}",
                    mesh.points.len(),
                    mesh.triangles.len(),
                    self.mesh.vertices,
                    self.mesh.triangles
                ),
            });
        }
        if mesh.field("rho").is_none() {
            return Err(ArtifactError::Mismatch {
                path: p,
                field: "mesh.file".into(),
                msg: "mesh carries no `rho` point data".into(),
            });
        }
        Ok(mesh)
    }
}
