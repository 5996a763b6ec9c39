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

    /// [`DefectsArtifact::load`], [`DefectsArtifact::load_mesh`] and
    /// [`DefectsArtifact::check_consistency`]: what stage two and `capsid inspect` read.
    pub fn load_checked(path: &Path) -> Result<(DefectsArtifact, TriMeshData), ArtifactError> {
        let (art, mesh_path) = DefectsArtifact::load(path)?;
        let mesh = art.load_mesh(path, &mesh_path)?;
        art.check_consistency(path, &mesh)?;
        Ok((art, mesh))
    }

    /// The artifact agrees with itself and with its mesh (`json_path` only names the file in
    /// errors). Refused, naming the field, when
    /// - `resolved` is not what the recorded scene gives (radius and its rule, lattice spacing,
    ///   threshold, defect rule, seed, scheme, τ);
    /// - a mesh vertex is off the sphere of radius `resolved.radius` by more than
    ///   [`SPHERE_TOL`]·R, ρ is not finite, or `mesh.edge_length_*` differ from the mesh's
    ///   (relative 1e-9);
    /// - a particle position is not finite, is off that sphere by more than [`SPHERE_TOL`]·R, or
    ///   lies farther from its vertex than the longest edge at the vertex (the sub-vertex fit moves
    ///   a particle by at most one ring); two particles share a vertex or a position;
    /// - the particle vertices are not exactly the vertex maxima of the mesh's ρ above the
    ///   threshold ([`crate::particles::vertex_maxima`]);
    /// - a particle's coordination (Delaunay, Euclidean 1.5a) or defect flag is not what the
    ///   positions give;
    /// - `summary` is not the summary of the particle list.
    ///
    /// Not recomputed: a particle's ρ, e and g (fits of the density) and the run statistics.
    pub fn check_consistency(
        &self,
        json_path: &Path,
        mesh: &TriMeshData,
    ) -> Result<(), ArtifactError> {
        let bad = |field: &str, msg: String| ArtifactError::Mismatch {
            path: json_path.display().to_string(),
            field: field.into(),
            msg,
        };
        // The scene and what it resolves to.
        let scene: crate::scene::PfcScene = serde_json::from_value(self.scene.clone())
            .map_err(|e| bad("scene", format!("not a stage-one scene: {e}")))?;
        let (radius, radius_rule) = scene.resolved_radius();
        let want = Resolved {
            radius,
            radius_rule,
            lattice_spacing: crate::pfc::lattice_spacing(),
            threshold: scene.threshold,
            defect_rule: scene.defect_rule,
            seed: scene.seed,
            scheme: scene.scheme,
            tau: scene.tau,
        };
        let got = serde_json::to_value(&self.resolved).expect("serialises");
        let want_v = serde_json::to_value(&want).expect("serialises");
        for (k, v) in want_v.as_object().expect("object") {
            if got.get(k) != Some(v) {
                return Err(bad(
                    &format!("resolved.{k}"),
                    format!(
                        "the artifact says {}, its scene gives {v}",
                        got.get(k).unwrap_or(&serde_json::Value::Null)
                    ),
                ));
            }
        }
        let r = self.resolved.radius;
        let off_sphere =
            |x: &[f64; 3]| ((x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt() - r).abs();
        let on_sphere = |x: &[f64; 3]| off_sphere(x) <= SPHERE_TOL * r;
        // The mesh.
        let nv = mesh.points.len();
        if let Some((i, x)) = mesh.points.iter().enumerate().find(|(_, x)| !on_sphere(x)) {
            return Err(bad(
                "resolved.radius",
                format!(
                    "R = {r}, but mesh vertex {i} lies at |x| = {}",
                    (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
                ),
            ));
        }
        let rho = mesh.field("rho").unwrap_or(&[]);
        if rho.len() != nv || rho.iter().any(|v| !v.is_finite()) {
            return Err(bad(
                "mesh.file",
                "`rho` is not finite on every vertex".into(),
            ));
        }
        let mut nb: Vec<std::collections::BTreeSet<usize>> = vec![Default::default(); nv];
        for t in &mesh.triangles {
            for a in 0..3 {
                for b in 0..3 {
                    if t[a] != t[b] {
                        nb[t[a]].insert(t[b]);
                    }
                }
            }
        }
        let neighbours: Vec<Vec<usize>> = nb.into_iter().map(|s| s.into_iter().collect()).collect();
        let dist = |a: [f64; 3], b: [f64; 3]| crate::mesh::norm(crate::mesh::sub(a, b));
        let (mut sum, mut count, mut max) = (0.0, 0usize, 0.0f64);
        for (i, n) in neighbours.iter().enumerate() {
            for &j in n.iter().filter(|&&j| j > i) {
                let l = dist(mesh.points[i], mesh.points[j]);
                sum += l;
                count += 1;
                max = max.max(l);
            }
        }
        let mean = sum / count.max(1) as f64;
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs());
        if !close(mean, self.mesh.edge_length_mean) || !close(max, self.mesh.edge_length_max) {
            return Err(bad(
                "mesh.edge_length_mean",
                format!(
                    "the artifact says mean {} / max {}, the mesh has {mean} / {max}",
                    self.mesh.edge_length_mean, self.mesh.edge_length_max
                ),
            ));
        }
        // The particles against the mesh.
        let ps = &self.particles;
        for (k, p) in ps.iter().enumerate() {
            let field = format!("particles[{k}]");
            if p.position.iter().any(|v| !v.is_finite()) {
                return Err(bad(
                    &field,
                    format!("position {:?} is not finite", p.position),
                ));
            }
            if !on_sphere(&p.position) {
                return Err(bad(
                    &field,
                    format!(
                        "position {:?} is off the mesh's sphere R = {r} by {:.3e}",
                        p.position,
                        off_sphere(&p.position)
                    ),
                ));
            }
            if p.vertex >= nv {
                return Err(bad(
                    &field,
                    format!("vertex {} does not exist (the mesh has {nv})", p.vertex),
                ));
            }
            let ring = neighbours[p.vertex]
                .iter()
                .map(|&j| dist(mesh.points[j], mesh.points[p.vertex]))
                .fold(0.0, f64::max);
            let d = dist(p.position, mesh.points[p.vertex]);
            let within = d <= ring * (1.0 + 1e-9);
            if !within {
                return Err(bad(
                    &field,
                    format!(
                        "position lies {d:.4} from its vertex {}, farther than its ring ({ring:.4})",
                        p.vertex
                    ),
                ));
            }
            if let Some(j) = ps[..k]
                .iter()
                .position(|q| q.vertex == p.vertex || q.position == p.position)
            {
                return Err(bad(
                    &field,
                    format!("same vertex or position as particles[{j}]"),
                ));
            }
        }
        let maxima = crate::particles::vertex_maxima(&neighbours, rho, self.resolved.threshold);
        let mut vertices: Vec<usize> = ps.iter().map(|p| p.vertex).collect();
        vertices.sort_unstable();
        if vertices != maxima {
            let missing: Vec<usize> = maxima
                .iter()
                .filter(|v| !vertices.contains(v))
                .copied()
                .collect();
            let extra: Vec<usize> = vertices
                .iter()
                .filter(|v| !maxima.contains(v))
                .copied()
                .collect();
            return Err(bad(
                "particles",
                format!(
                    "the list has {} particles, the mesh's density has {} maxima above the threshold {} (maxima not listed: vertices {missing:?}; listed but not maxima: vertices {extra:?})",
                    ps.len(),
                    maxima.len(),
                    self.resolved.threshold
                ),
            ));
        }
        // Coordination and defects from the positions.
        let pts: Vec<[f64; 3]> = ps.iter().map(|p| p.position).collect();
        let coord = crate::particles::coordination_delaunay(&pts)
            .map_err(|e| bad("particles", format!("positions: {e}")))?;
        let coord_e =
            crate::particles::coordination_euclid(&pts, 1.5 * self.resolved.lattice_spacing);
        for (k, p) in ps.iter().enumerate() {
            let defect = match self.resolved.defect_rule {
                crate::scene::DefectRule::Delaunay => coord[k] != 6,
                crate::scene::DefectRule::Euclidean => coord_e[k] != 6,
            };
            if (p.coordination, p.coordination_euclid, p.defect) != (coord[k], coord_e[k], defect) {
                return Err(bad(
                    &format!("particles[{k}].coordination"),
                    format!(
                        "the artifact says coordination {} / Euclidean {} / defect {}, the positions give {} / {} / {defect}",
                        p.coordination, p.coordination_euclid, p.defect, coord[k], coord_e[k]
                    ),
                ));
            }
        }
        // The summary of the list.
        let got = serde_json::to_value(&self.summary).expect("serialises");
        let want = serde_json::to_value(summarize(ps)).expect("serialises");
        for (k, v) in want.as_object().expect("object") {
            if got.get(k) != Some(v) {
                return Err(bad(
                    &format!("summary.{k}"),
                    format!(
                        "the artifact says {}, its particle list gives {v}",
                        got.get(k).unwrap_or(&serde_json::Value::Null)
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Relative distance from the sphere of radius `resolved.radius` within which mesh vertices and
/// particle positions count as on it (they are projected onto it, so round-off only).
pub const SPHERE_TOL: f64 = 1e-9;
