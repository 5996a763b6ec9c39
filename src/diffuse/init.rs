//! The protein density ρ of stage two, extended off the stage-one surface mesh onto a [`Grid`].
//! (The initial phase field is `evolution::profile` of the signed distance to the sphere.)
//!
//! # Density extension
//! [`DensityExtension`]: `ρ(x) = Σ_k λ_k ρ(v_k)`, the P1 (barycentric) interpolation of the
//! mesh's vertex field at the closest mesh point to `y = R_out x/|x|`, the radial projection of
//! `x` onto the sphere through the mesh's outermost vertex, `λ_k` the barycentric coordinates of
//! that point in its triangle `(v_0, v_1, v_2)`. Stage one centres its sphere at the origin, so
//! this is ρ constant along the sphere's normal lines, the natural extension of a surface field
//! into the interface band; against the exact normal extension it errs by the P1 error and the
//! facets' sagitta, O(h²) (test `extension_is_constant_along_the_normal`). It is continuous in
//! `x` away from the origin: `y` lies on or outside the (convex) mesh, where the closest point is
//! unique and moves continuously. The closest point to `x` itself, used before, is not: inside a
//! convex polyhedron it jumps between the two facets of an edge on the plane that bisects their
//! angle, so ρ was discontinuous there, and cell centres on such a plane (the coordinate planes
//! of the icosahedral mesh, in boxes of odd cell counts) took whichever facet the last bits of
//! their coordinates chose (test `extension_is_continuous_across_mirror_planes`). A ray cast from
//! the origin would give the exact radial crossing, but parry's misses rays through edges and
//! vertices. The closest-point query is parry3d-f64's BVH point projection.
//! Points outside an optional band mask get a fill value, by default the area-weighted mean
//! `ρ̄ = ∫_Γ ρ / |Γ|` of the P1 field on the mesh (the value far from the layer does not enter the
//! dynamics, which is weighted by e_κ, but keeps the field bounded and smooth).

use super::grid::{Grid, GridError};
use crate::io::TriMeshData;
use parry3d_f64::math::Vector;
use parry3d_f64::query::PointQueryWithLocation;
use parry3d_f64::shape::TriMesh;
use rayon::prelude::*;

/// Errors of the initial-field builders; each names the offending input.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum InitError {
    #[error(transparent)]
    Grid(#[from] GridError),
    #[error("init parameter `{name}` = {value}: {requirement}")]
    BadParameter {
        name: &'static str,
        value: f64,
        requirement: &'static str,
    },
    #[error("mesh has no {what}")]
    EmptyMesh { what: &'static str },
    #[error("mesh has no point field `{name}` (fields: {available:?})")]
    MissingField {
        name: String,
        available: Vec<String>,
    },
    #[error("mesh field `{name}` has {got} values, the mesh has {expected} points")]
    FieldLength {
        name: String,
        expected: usize,
        got: usize,
    },
    #[error("mesh field `{name}` is not finite at point {index}")]
    NonFiniteField { name: String, index: usize },
    #[error("mesh point {index} is not finite (after scaling)")]
    NonFinitePoint { index: usize },
    #[error("mesh triangle {triangle} refers to point {vertex}, the mesh has {points} points")]
    BadTriangle {
        triangle: usize,
        vertex: usize,
        points: usize,
    },
    #[error("mesh too large for 32-bit triangle indices")]
    TooLarge,
    #[error("mesh has zero total area")]
    ZeroArea,
}

/// ρ extended off a triangle mesh by P1 interpolation on the radial projection (see the module
/// doc).
pub struct DensityExtension {
    mesh: TriMesh,
    triangles: Vec<[usize; 3]>,
    values: Vec<f64>,
    mean: f64,
    fill: f64,
    /// Largest distance of a (scaled) mesh point from the origin.
    r_out: f64,
}

impl std::fmt::Debug for DensityExtension {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DensityExtension")
            .field("points", &self.values.len())
            .field("triangles", &self.triangles.len())
            .field("mean", &self.mean)
            .field("fill", &self.fill)
            .finish()
    }
}

impl DensityExtension {
    /// From the stage-one mesh and its field `"rho"`, mesh points multiplied by `scale` about the
    /// origin (stage one centres its sphere there; pass `R₂/R₁` if the stage-two radius differs,
    /// 1 otherwise). The fill value is the mesh mean.
    pub fn new(mesh: &TriMeshData, scale: f64) -> Result<Self, InitError> {
        Self::from_field(mesh, "rho", scale)
    }

    /// As [`new`](Self::new) with any point field of the mesh.
    pub fn from_field(mesh: &TriMeshData, field: &str, scale: f64) -> Result<Self, InitError> {
        if !(scale.is_finite() && scale > 0.0) {
            return Err(InitError::BadParameter {
                name: "scale",
                value: scale,
                requirement: "must be finite and > 0",
            });
        }
        if mesh.points.is_empty() {
            return Err(InitError::EmptyMesh { what: "points" });
        }
        if mesh.triangles.is_empty() {
            return Err(InitError::EmptyMesh { what: "triangles" });
        }
        let values = mesh.field(field).ok_or_else(|| InitError::MissingField {
            name: field.to_string(),
            available: mesh.point_data.iter().map(|(n, _)| n.clone()).collect(),
        })?;
        let np = mesh.points.len();
        if values.len() != np {
            return Err(InitError::FieldLength {
                name: field.to_string(),
                expected: np,
                got: values.len(),
            });
        }
        if let Some(index) = values.iter().position(|v| !v.is_finite()) {
            return Err(InitError::NonFiniteField {
                name: field.to_string(),
                index,
            });
        }
        if np > u32::MAX as usize || mesh.triangles.len() > u32::MAX as usize {
            return Err(InitError::TooLarge);
        }
        let points: Vec<[f64; 3]> = mesh.points.iter().map(|p| p.map(|v| v * scale)).collect();
        if let Some(index) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(InitError::NonFinitePoint { index });
        }
        // parry does not bounds-check indices (it would panic building the BVH): check here.
        for (t, tri) in mesh.triangles.iter().enumerate() {
            if let Some(&v) = tri.iter().find(|&&v| v >= np) {
                return Err(InitError::BadTriangle {
                    triangle: t,
                    vertex: v,
                    points: np,
                });
            }
        }

        // Area-weighted mean of the P1 field: Σ_T |T| (ρ_a + ρ_b + ρ_c)/3 / Σ_T |T|.
        let (mut area, mut integral) = (0.0, 0.0);
        for tri in &mesh.triangles {
            let [a, b, c] = tri.map(|i| points[i]);
            let t = crate::mesh::triangle_area(a, b, c);
            area += t;
            integral += t * (values[tri[0]] + values[tri[1]] + values[tri[2]]) / 3.0;
        }
        if !(area > 0.0 && area.is_finite()) {
            return Err(InitError::ZeroArea);
        }
        let mean = integral / area;

        let vertices: Vec<Vector> = points
            .iter()
            .map(|p| Vector::new(p[0], p[1], p[2]))
            .collect();
        let indices: Vec<[u32; 3]> = mesh.triangles.iter().map(|t| t.map(|i| i as u32)).collect();
        // `new` keeps vertex and index order (no flags), so parry's triangle ids are ours.
        let tri_mesh = TriMesh::new(vertices, indices)
            .map_err(|_| InitError::EmptyMesh { what: "triangles" })?;
        let r_out = points
            .iter()
            .map(|&p| crate::mesh::norm(p))
            .fold(0.0, f64::max);
        Ok(DensityExtension {
            mesh: tri_mesh,
            triangles: mesh.triangles.clone(),
            values: values.to_vec(),
            mean,
            fill: mean,
            r_out,
        })
    }

    /// Replace the fill value outside the band (e.g. the prescribed mean density ρ̄).
    pub fn with_fill(mut self, fill: f64) -> Result<Self, InitError> {
        if !fill.is_finite() {
            return Err(InitError::BadParameter {
                name: "fill",
                value: fill,
                requirement: "must be finite",
            });
        }
        self.fill = fill;
        Ok(self)
    }

    /// Area-weighted mean `∫_Γ ρ / |Γ|` of the P1 field on the (scaled) mesh.
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// The value given to cells outside the band.
    pub fn fill(&self) -> f64 {
        self.fill
    }

    /// ρ at `x`: P1 interpolation at the closest mesh point to the radial projection of `x` onto
    /// the sphere through the outermost vertex (at the closest mesh point to `x` itself at the
    /// origin; NaN for a non-finite `x`).
    pub fn value_at(&self, x: [f64; 3]) -> f64 {
        if x.iter().any(|v| !v.is_finite()) {
            return f64::NAN;
        }
        let q = Vector::new(x[0], x[1], x[2]);
        let len = q.length();
        let y = if len > 0.0 && len.is_finite() {
            q * (self.r_out / len)
        } else {
            q
        };
        self.closest_point_value(y)
    }

    /// P1 value at the closest mesh point to `q`.
    fn closest_point_value(&self, q: Vector) -> f64 {
        let (proj, (tri, loc)) = self.mesh.project_local_point_and_get_location(q, false);
        let Some(t) = self.triangles.get(tri as usize) else {
            return self.fill;
        };
        let [r0, r1, r2] = t.map(|i| self.values[i]);
        if let Some(b) = loc.barycentric_coordinates() {
            let v = b[0] * r0 + b[1] * r1 + b[2] * r2;
            if v.is_finite() {
                return v;
            }
        }
        // Degenerate triangle (no usable barycentric coordinates): nearest of its vertices.
        let verts = self.mesh.vertices();
        let mut best = (f64::INFINITY, r0);
        for (k, &i) in t.iter().enumerate() {
            let d = (verts[i] - proj.point).length_squared();
            if d < best.0 {
                best = (d, [r0, r1, r2][k]);
            }
        }
        best.1
    }

    /// ρ at every cell centre of `grid` (layout of [`Grid`], parallel over z-slabs). With
    /// `band = Some((mask, threshold))` only cells with `mask > threshold` are projected; the
    /// others get [`fill`](Self::fill) (the mesh mean unless replaced by
    /// [`with_fill`](Self::with_fill)). `mask` has one value per cell (e.g. e_κ(φ) or φ(1 − φ)).
    pub fn extend(&self, grid: &Grid, band: Option<(&[f64], f64)>) -> Result<Vec<f64>, InitError> {
        grid.validate()?;
        if let Some((mask, threshold)) = band {
            grid.check("band", mask)?;
            if threshold.is_nan() {
                return Err(InitError::BadParameter {
                    name: "threshold",
                    value: threshold,
                    requirement: "must not be NaN",
                });
            }
        }
        let [nx, ny, _] = grid.n;
        let slab = nx * ny;
        let mut out = vec![self.fill; grid.len()];
        out.par_chunks_mut(slab).enumerate().for_each(|(k, s)| {
            for j in 0..ny {
                for i in 0..nx {
                    let local = i + nx * j;
                    let inside = match band {
                        Some((mask, threshold)) => mask[local + slab * k] > threshold,
                        None => true,
                    };
                    if inside {
                        s[local] = self.value_at(grid.centre(i, j, k));
                    }
                }
            }
        });
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::SphereMesh;

    fn sphere_data(n: usize, r: f64, f: impl Fn([f64; 3]) -> f64) -> TriMeshData {
        let m = SphereMesh::geodesic(n, r);
        let rho = m.vertices.iter().map(|&p| f(p)).collect();
        TriMeshData {
            points: m.vertices,
            triangles: m.triangles,
            point_data: vec![("rho".to_string(), rho)],
        }
    }

    #[test]
    fn extension_is_constant_along_the_normal() {
        let r = 6.0;
        let errors: Vec<f64> = [8usize, 16, 32]
            .iter()
            .map(|&n| {
                let data = sphere_data(n, r, |p| p[2] / r);
                let ext = DensityExtension::new(&data, 1.0).unwrap();
                let mut err = 0.0f64;
                for i in 0..200 {
                    // Directions spread over the sphere, radii in and out of the surface.
                    let z = 1.0 - 2.0 * (i as f64 + 0.5) / 200.0;
                    let s = (1.0 - z * z).sqrt();
                    let t = 2.399_963 * i as f64;
                    let u = [s * t.cos(), s * t.sin(), z];
                    for rr in [0.85 * r, r, 1.15 * r] {
                        let x = u.map(|v| v * rr);
                        let exact = x[2] / (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
                        err = err.max((ext.value_at(x) - exact).abs());
                    }
                }
                err
            })
            .collect();
        println!(
            "max error against the normal extension, n = 8, 16, 32: {:.2e}, {:.2e}, {:.2e}",
            errors[0], errors[1], errors[2]
        );
        // P1 interpolates z exactly, so the error comes from the interpolation point lying below
        // the sphere by up to the facets' sagitta, O(h²). (The closest point to x itself made it
        // O(h) at a fixed distance off the surface: distance × facet tilt.)
        assert!(errors[1] < 1e-2, "{errors:?}");
        assert!(errors[2] < 0.3 * errors[1], "{errors:?}");
        assert!(errors[1] < 0.3 * errors[0], "{errors:?}");
        // Mean of z/R over the sphere is 0 by symmetry.
        let data = sphere_data(16, r, |p| p[2] / r);
        assert!(DensityExtension::new(&data, 1.0).unwrap().mean().abs() < 1e-12);
    }

    /// Inside the mesh, on a coordinate plane (a mirror plane of the icosahedral mesh with mesh
    /// edges in it), the closest point is a tie between two mirror facets and jumps across the
    /// plane; the extension through the radial projection does not.
    #[test]
    fn extension_is_continuous_across_mirror_planes() {
        let r = 6.0;
        let data = sphere_data(16, r, |p| p[0] / r + 0.3 * p[1] / r);
        let ext = DensityExtension::new(&data, 1.0).unwrap();
        let eps = 1e-9 * r;
        let (mut radial, mut closest) = (0.0f64, 0.0f64);
        for i in 0..64 {
            let t = std::f64::consts::TAU * (i as f64 + 0.5) / 64.0;
            for rr in [0.8 * r, 0.95 * r] {
                let (y, z) = (rr * t.cos(), rr * t.sin());
                let (a, b) = ([-eps, y, z], [eps, y, z]);
                radial = radial.max((ext.value_at(a) - ext.value_at(b)).abs());
                let at = |x: [f64; 3]| ext.closest_point_value(Vector::new(x[0], x[1], x[2]));
                closest = closest.max((at(a) - at(b)).abs());
            }
        }
        println!("jump across x = 0: radial {radial:.2e}, closest point {closest:.2e}");
        // ∂ρ/∂x = 1/R: across 2ε the jump of a continuous extension is ≈ 2ε/R.
        assert!(radial < 1e-8, "radial jump {radial:e}");
        assert!(closest > 1e-3, "closest-point jump {closest:e}");
    }

    #[test]
    fn extension_of_a_constant_is_exact_and_scaling_works() {
        // Mesh of radius 1 scaled to radius 5; constant field.
        let data = sphere_data(6, 1.0, |_| 0.37);
        let ext = DensityExtension::new(&data, 5.0).unwrap();
        assert!((ext.mean() - 0.37).abs() < 1e-14);
        let grid = Grid::from_box([-7.0; 3], [7.0; 3], 1.0).unwrap();
        let rho = ext.extend(&grid, None).unwrap();
        assert!(rho.iter().all(|&v| (v - 0.37).abs() < 1e-14));
        // Field z on the radius-1 mesh scaled to radius 5: outside the (convex) mesh on the ray
        // through a vertex, the closest point is that vertex, so the value is the vertex value.
        let data = sphere_data(6, 1.0, |p| p[2]);
        let ext = DensityExtension::new(&data, 5.0).unwrap();
        for v in data.points.iter().step_by(17) {
            let x = v.map(|c| 6.0 * c);
            assert!((ext.value_at(x) - v[2]).abs() < 1e-12, "{v:?}");
        }
        assert!(ext.value_at([f64::NAN, 0.0, 0.0]).is_nan());
    }

    #[test]
    fn band_mask_and_fill() {
        let r = 3.0;
        let data = sphere_data(12, r, |p| 1.0 + p[0] / r);
        let grid = Grid::from_box([-4.0; 3], [4.0; 3], 0.5).unwrap();
        let d = |x: [f64; 3]| r - crate::mesh::norm(x);
        let mask = grid.sample(|x| if d(x).abs() < 0.6 { 1.0 } else { 0.0 });
        let ext = DensityExtension::new(&data, 1.0).unwrap();
        assert!((ext.mean() - 1.0).abs() < 1e-12);
        let full = ext.extend(&grid, None).unwrap();
        let banded = ext.extend(&grid, Some((&mask, 0.5))).unwrap();
        let filled = ext
            .with_fill(-2.0)
            .unwrap()
            .extend(&grid, Some((&mask, 0.5)))
            .unwrap();
        let mut n_in = 0;
        for p in 0..grid.len() {
            if mask[p] > 0.5 {
                n_in += 1;
                assert_eq!(banded[p], full[p]);
                assert_eq!(filled[p], full[p]);
            } else {
                assert!((banded[p] - 1.0).abs() < 1e-12);
                assert_eq!(filled[p], -2.0);
            }
        }
        assert!(n_in > 0 && n_in < grid.len());
        // Wrong mask length: typed error naming the band.
        let ext = DensityExtension::new(&data, 1.0).unwrap();
        assert!(matches!(
            ext.extend(&grid, Some((&mask[1..], 0.5))),
            Err(InitError::Grid(GridError::LengthMismatch {
                field: "band",
                ..
            }))
        ));
    }

    #[test]
    fn mesh_errors_are_typed() {
        let good = sphere_data(2, 1.0, |p| p[0]);
        assert!(matches!(
            DensityExtension::new(&TriMeshData::default(), 1.0),
            Err(InitError::EmptyMesh { what: "points" })
        ));
        let mut no_tri = good.clone();
        no_tri.triangles.clear();
        assert!(matches!(
            DensityExtension::new(&no_tri, 1.0),
            Err(InitError::EmptyMesh { what: "triangles" })
        ));
        match DensityExtension::from_field(&good, "psi", 1.0) {
            Err(InitError::MissingField { name, available }) => {
                assert_eq!(name, "psi");
                assert_eq!(available, vec!["rho".to_string()]);
            }
            other => panic!("{other:?}"),
        }
        let mut short = good.clone();
        short.point_data[0].1.pop();
        assert!(matches!(
            DensityExtension::new(&short, 1.0),
            Err(InitError::FieldLength { .. })
        ));
        let mut nan = good.clone();
        nan.point_data[0].1[3] = f64::NAN;
        assert!(matches!(
            DensityExtension::new(&nan, 1.0),
            Err(InitError::NonFiniteField { index: 3, .. })
        ));
        let mut out_of_range = good.clone();
        out_of_range.triangles[5][1] = 10_000;
        assert!(matches!(
            DensityExtension::new(&out_of_range, 1.0),
            Err(InitError::BadTriangle {
                triangle: 5,
                vertex: 10_000,
                ..
            })
        ));
        assert!(matches!(
            DensityExtension::new(&good, 0.0),
            Err(InitError::BadParameter { name: "scale", .. })
        ));
        let mut flat = good.clone();
        flat.points.iter_mut().for_each(|p| *p = [0.0; 3]);
        assert!(matches!(
            DensityExtension::new(&flat, 1.0),
            Err(InitError::ZeroArea)
        ));
        assert!(matches!(
            DensityExtension::new(&good, 1.0)
                .unwrap()
                .with_fill(f64::NAN),
            Err(InitError::BadParameter { name: "fill", .. })
        ));
    }
}
