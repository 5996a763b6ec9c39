//! Figures of the paper as SVG, each with the data behind it (CSV) in the same directory.
//!
//! Fig 5: reads the stage-one runs `data/fig5/n42 … n362` (icosahedral) and `data/fig5/n73`.

use crate::artifact::ArtifactError;
use crate::artifact::{DefectsArtifact, Particle};
use crate::io::IoError;
use crate::io::{write_atomic, TriMeshData};
use crate::mesh::{dot, norm, normalize, sub};
use crate::plot::*;
use crate::stage2::SurfaceRef;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Why a figure could not be drawn; each names the file or figure concerned.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    #[error(transparent)]
    Artifact(#[from] ArtifactError),
    #[error(transparent)]
    Io(#[from] IoError),
    #[error("reading {path}: {err}")]
    Read { path: PathBuf, err: std::io::Error },
    #[error("parsing {path}: {err}")]
    Parse {
        path: PathBuf,
        err: serde_json::Error,
    },
    #[error("scars of {path}: {err}")]
    Scars {
        path: PathBuf,
        err: crate::stage2::particles::ScarError,
    },
    #[error("rasterising {figure}: {msg}")]
    Raster { figure: String, msg: String },
    #[error("{path}: the run recorded no surfaces")]
    NoSurfaces { path: PathBuf },
}

type Result<T, E = FigureError> = std::result::Result<T, E>;

/// Pentamer and hexamer points of one plot.
type PairSeries = (Vec<(f64, f64)>, Vec<(f64, f64)>);

/// The icosahedral runs of Fig 5.1, 5.2, 5.4 (N = 10T + 2).
pub const FIG5_ICOSAHEDRAL: [usize; 5] = [42, 92, 162, 252, 362];

fn load_run(dir: &Path) -> Result<(DefectsArtifact, TriMeshData)> {
    let json = dir.join("defects.json");
    let (art, mesh_path) = DefectsArtifact::load(&json)?;
    let mesh = art.load_mesh(&json, &mesh_path)?;
    Ok((art, mesh))
}

fn markers(particles: &[Particle]) -> Vec<Marker> {
    particles
        .iter()
        .filter(|p| p.coordination != 6)
        .map(|p| Marker {
            position: p.position,
            color: match p.coordination {
                5 => "#d62728".into(),
                4 => "#ff7f0e".into(),
                7 => "#1f77b4".into(),
                _ => "#000000".into(),
            },
            radius_px: 5.0,
            label: None,
        })
        .collect()
}

/// View from the centre of a curved icosahedral triangle: a pentamer and its two nearest pentamers.
fn face_view(particles: &[Particle]) -> [f64; 3] {
    let pent: Vec<[f64; 3]> = particles
        .iter()
        .filter(|p| p.coordination == 5)
        .map(|p| p.position)
        .collect();
    if pent.len() < 3 {
        return [0.3, 0.4, 1.0];
    }
    let p0 = pent[0];
    let mut others: Vec<[f64; 3]> = pent[1..].to_vec();
    others.sort_by(|a, b| norm(sub(*a, p0)).total_cmp(&norm(sub(*b, p0))));
    let c = [
        p0[0] + others[0][0] + others[1][0],
        p0[1] + others[0][1] + others[1][1],
        p0[2] + others[0][2] + others[1][2],
    ];
    normalize(c)
}

fn up_for(view: [f64; 3]) -> [f64; 3] {
    if view[2].abs() < 0.9 {
        [0.0, 0.0, 1.0]
    } else {
        [0.0, 1.0, 0.0]
    }
}

/// The fonts resvg draws the SVG text with: the system's, with the generic `sans-serif` the
/// figures ask for mapped to a family that is there (DejaVu Sans on Debian). Loaded once.
fn fonts() -> std::sync::Arc<resvg::usvg::fontdb::Database> {
    static DB: std::sync::OnceLock<std::sync::Arc<resvg::usvg::fontdb::Database>> =
        std::sync::OnceLock::new();
    DB.get_or_init(|| {
        let mut db = resvg::usvg::fontdb::Database::new();
        db.load_system_fonts();
        let families: Vec<String> = db
            .faces()
            .flat_map(|f| f.families.iter().map(|(n, _)| n.clone()))
            .collect();
        for want in ["DejaVu Sans", "Liberation Sans", "Noto Sans", "FreeSans"] {
            if families.iter().any(|f| f == want) {
                db.set_sans_serif_family(want);
                break;
            }
        }
        std::sync::Arc::new(db)
    })
    .clone()
}

/// Rasterises an SVG of this crate's plotting at its own size, on white. Text is drawn with the
/// system fonts; without any font the text is left out and the rest is drawn.
fn svg_to_pixmap(svg: &str) -> Result<resvg::tiny_skia::Pixmap> {
    use resvg::{tiny_skia, usvg};
    let raster = |msg: String| FigureError::Raster {
        figure: "SVG".into(),
        msg,
    };
    let opt = usvg::Options {
        fontdb: fonts(),
        ..Default::default()
    };
    let tree = usvg::Tree::from_str(svg, &opt).map_err(|e| raster(format!("parsing: {e}")))?;
    let size = tree.size().to_int_size();
    let mut pixmap = tiny_skia::Pixmap::new(size.width(), size.height())
        .ok_or_else(|| raster(format!("empty raster size {size:?}")))?;
    pixmap.fill(tiny_skia::Color::WHITE);
    resvg::render(&tree, tiny_skia::Transform::default(), &mut pixmap.as_mut());
    Ok(pixmap)
}

fn encode_png(pixmap: &resvg::tiny_skia::Pixmap) -> Result<Vec<u8>> {
    pixmap.encode_png().map_err(|e| FigureError::Raster {
        figure: "SVG".into(),
        msg: format!("encoding the PNG: {e}"),
    })
}

/// Rasterises an SVG of this crate's plotting to PNG at its own size, on white. Text is drawn
/// with the system fonts; without any font the text is left out and the rest is drawn.
pub fn svg_to_png(svg: &str) -> Result<Vec<u8>> {
    encode_png(&svg_to_pixmap(svg)?)
}

/// The PNG of `grid_svg(panels, cols, w, h, title)` drawn one panel at a time, for grids whose
/// SVG as a whole has more elements than the rasteriser accepts (a million). Each panel must be
/// `w` × `h` itself.
pub fn grid_png(panels: &[String], cols: usize, w: f64, h: f64, title: &str) -> Result<Vec<u8>> {
    let blank =
        format!("<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\"></svg>");
    let mut base = svg_to_pixmap(&grid_svg(&vec![blank; panels.len()], cols, w, h, title))?;
    let top = base.height() as f64 - h * panels.len().div_ceil(cols.max(1)) as f64;
    for (i, p) in panels.iter().enumerate() {
        let pm = svg_to_pixmap(p)?;
        let (x, y) = ((i % cols) as f64 * w, top + (i / cols) as f64 * h);
        base.draw_pixmap(
            x.round() as i32,
            y.round() as i32,
            pm.as_ref(),
            &resvg::tiny_skia::PixmapPaint::default(),
            resvg::tiny_skia::Transform::identity(),
            None,
        );
    }
    encode_png(&base)
}

/// A figure with 3-D panels: `<stem>.png` for viewing (the SVG of a shaded sphere is megabytes
/// of triangles) and `<stem>.svg` beside it.
fn save_raster(dir: &Path, stem: &str, svg: &str, written: &mut Vec<PathBuf>) -> Result<()> {
    save(dir, &format!("{stem}.svg"), svg, written)?;
    let p = dir.join(format!("{stem}.png"));
    let png = svg_to_png(svg).map_err(|e| match e {
        FigureError::Raster { msg, .. } => FigureError::Raster {
            figure: format!("{stem}.png"),
            msg,
        },
        e => e,
    })?;
    write_atomic(&p, &png)?;
    written.push(p);
    Ok(())
}

fn save(dir: &Path, name: &str, text: &str, written: &mut Vec<PathBuf>) -> Result<()> {
    let p = dir.join(name);
    write_atomic(&p, text.as_bytes())?;
    written.push(p);
    Ok(())
}

/// Draw Figs 5.1–5.4 from the runs under `data`; returns the files written.
pub fn fig5(data: &Path) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    let mut panels = Vec::new();
    let mut csv_e = String::from("N,R,e_pentamer_mean,e_hexamer_mean,g_pentamer_mean,g_hexamer_mean,n_pentamers,n_hexamers,e_pentamer_min,e_pentamer_max,e_hexamer_min,e_hexamer_max\n");
    let mut series_e = (Vec::new(), Vec::new());
    let mut series_g = (Vec::new(), Vec::new());
    for n in FIG5_ICOSAHEDRAL {
        let (art, mesh) = load_run(&data.join(format!("n{n}")))?;
        let rho = mesh.field("rho").expect("checked by load_mesh");
        let view = face_view(&art.particles);
        panels.push(mesh_view_svg(&MeshView {
            vertices: &mesh.points,
            triangles: &mesh.triangles,
            values: rho,
            markers: markers(&art.particles),
            view_dir: view,
            up: up_for(view),
            title: format!(
                "N = {} (R = {:.2}), pentamers red",
                art.summary.n_particles, art.resolved.radius
            ),
            colorbar_label: "rho".into(),
            ..Default::default()
        }));
        let s = &art.summary;
        let stats = |c: usize, f: &dyn Fn(&Particle) -> f64| {
            let v: Vec<f64> = art
                .particles
                .iter()
                .filter(|p| p.coordination == c)
                .map(f)
                .collect();
            (
                v.iter().cloned().fold(f64::INFINITY, f64::min),
                v.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            )
        };
        let (pmin, pmax) = stats(5, &|p| p.energy_density);
        let (hmin, hmax) = stats(6, &|p| p.energy_density);
        let nn = s.n_particles as f64;
        let val = |x: Option<f64>| x.unwrap_or(f64::NAN);
        let _ = writeln!(
            csv_e,
            "{},{},{},{},{},{},{},{},{},{},{},{}",
            s.n_particles,
            art.resolved.radius,
            val(s.pentamers.mean_energy_density),
            val(s.hexamers.mean_energy_density),
            val(s.pentamers.mean_g),
            val(s.hexamers.mean_g),
            s.pentamers.count,
            s.hexamers.count,
            pmin,
            pmax,
            hmin,
            hmax
        );
        series_e.0.push((nn, val(s.pentamers.mean_energy_density)));
        series_e.1.push((nn, val(s.hexamers.mean_energy_density)));
        series_g.0.push((nn, val(s.pentamers.mean_g)));
        series_g.1.push((nn, val(s.hexamers.mean_g)));
    }
    save_raster(
        data,
        "fig5_1",
        &grid_svg(
            &panels,
            3,
            520.0,
            480.0,
            "Fig 5.1: icosahedral arrangements (density rho, pentamers marked)",
        ),
        &mut written,
    )?;
    save(data, "fig5_2_4.csv", &csv_e, &mut written)?;
    let plot = |title: &str, y: &str, s: &PairSeries| {
        line_plot_svg(&LinePlot {
            title: title.into(),
            x_label: "number of particles N".into(),
            y_label: y.into(),
            series: vec![
                Series::new("pentamers (5-fold)", s.0.clone(), Style::LineMarkers),
                Series::new("hexamers (6-fold)", s.1.clone(), Style::LineMarkers),
            ],
            ..Default::default()
        })
    };
    save(
        data,
        "fig5_2.svg",
        &plot(
            "Fig 5.2: energy density e at particle centres",
            "e = f - |grad rho|^2 + (lap rho)^2/2 (dimensionless)",
            &series_e,
        ),
        &mut written,
    )?;
    save(
        data,
        "fig5_4.svg",
        &plot(
            "Fig 5.4: g at particle centres",
            "g = f - |grad rho|^2 - (lap rho)^2/2 (dimensionless)",
            &series_g,
        ),
        &mut written,
    )?;

    // Fig 5.3: the 73-particle sphere coloured by g of the nearest particle, and the histogram.
    let (art, mesh) = load_run(&data.join("n73"))?;
    let g_near: Vec<f64> = mesh
        .points
        .iter()
        .map(|x| {
            art.particles
                .iter()
                .max_by(|a, b| {
                    dot(normalize(*x), normalize(a.position))
                        .total_cmp(&dot(normalize(*x), normalize(b.position)))
                })
                .map_or(f64::NAN, |p| p.g)
        })
        .collect();
    let view = face_view(&art.particles);
    let sphere = mesh_view_svg(&MeshView {
        vertices: &mesh.points,
        triangles: &mesh.triangles,
        values: &g_near,
        markers: markers(&art.particles),
        view_dir: view,
        up: up_for(view),
        title: format!(
            "N = {}: g at the nearest particle (5-fold red, 7-fold blue)",
            art.summary.n_particles
        ),
        colorbar_label: "g".into(),
        ..Default::default()
    });
    let mut groups: Vec<(String, Vec<f64>)> = Vec::new();
    let mut csv_g = String::from("x,y,z,coordination,g,energy_density\n");
    for c in [4, 5, 6, 7, 8] {
        let v: Vec<f64> = art
            .particles
            .iter()
            .filter(|p| p.coordination == c)
            .map(|p| p.g)
            .collect();
        if !v.is_empty() {
            groups.push((format!("{c}-fold ({})", v.len()), v));
        }
    }
    for p in &art.particles {
        let _ = writeln!(
            csv_g,
            "{},{},{},{},{},{}",
            p.position[0], p.position[1], p.position[2], p.coordination, p.g, p.energy_density
        );
    }
    let hist = histogram_svg(&Histogram {
        title: "histogram of g".into(),
        x_label: "g (dimensionless)".into(),
        y_label: "particles".into(),
        groups,
        bins: 24,
        stacked: true,
        ..Default::default()
    });
    save_raster(
        data,
        "fig5_3",
        &grid_svg(
            &[sphere, hist],
            2,
            560.0,
            480.0,
            "Fig 5.3: 73 particles coloured by g",
        ),
        &mut written,
    )?;
    save(data, "fig5_3.csv", &csv_g, &mut written)?;
    Ok(written)
}

/// A stage-two run as written by `capsid morph`.
struct MorphRun {
    summary: crate::stage2::MorphSummary,
    series: crate::stage2::TimeSeries,
    dir: PathBuf,
}

fn load_morph(dir: &Path) -> Result<MorphRun> {
    let read = |name: &str| -> Result<String> {
        let p = dir.join(name);
        std::fs::read_to_string(&p).map_err(|err| FigureError::Read { path: p, err })
    };
    Ok(MorphRun {
        summary: serde_json::from_str(&read("summary.json")?).map_err(|err| {
            FigureError::Parse {
                path: dir.join("summary.json"),
                err,
            }
        })?,
        series: serde_json::from_str(&read("timeseries.json")?).map_err(|err| {
            FigureError::Parse {
                path: dir.join("timeseries.json"),
                err,
            }
        })?,
        dir: dir.to_path_buf(),
    })
    .and_then(|r| {
        ends(&r)?;
        Ok(r)
    })
}

/// The first and last surfaces of a run; a run without any is an error naming its summary.
fn ends(r: &MorphRun) -> Result<(&SurfaceRef, &SurfaceRef)> {
    let s = &r.summary.surfaces;
    s.first()
        .zip(s.last())
        .ok_or_else(|| FigureError::NoSurfaces {
            path: r.dir.join("summary.json"),
        })
}

/// The scars of a stage-two run's final particles, read from its `summary.json`.
pub fn run_scars(summary: &Path) -> Result<crate::stage2::particles::ScarReport> {
    let text = std::fs::read_to_string(summary).map_err(|err| FigureError::Read {
        path: summary.to_path_buf(),
        err,
    })?;
    let s: crate::stage2::MorphSummary =
        serde_json::from_str(&text).map_err(|err| FigureError::Parse {
            path: summary.to_path_buf(),
            err,
        })?;
    crate::stage2::particles::ScarReport::new(&s.final_particles, &summary.display().to_string())
        .map_err(|err| FigureError::Scars {
            path: summary.to_path_buf(),
            err,
        })
}

/// Which colouring of a surface.
#[derive(Clone, Copy)]
enum Colour {
    KappaN,
    Rho,
    /// |x − c| − mean: shows the facets.
    Radius,
}

/// A particle to mark on a surface: position and coordination.
type Mark = ([f64; 3], usize);

fn defect_colour(coordination: usize) -> String {
    match coordination {
        5 => "#d62728".into(),
        4 => "#ff7f0e".into(),
        7 => "#1f77b4".into(),
        _ => "#000000".into(),
    }
}

const DEFAULT_VIEW: [f64; 3] = [0.35, 0.5, 0.8];
/// Size of a Fig 7.3 panel in pixels.
const PANEL_73: (f64, f64) = (600.0, 560.0);

fn surface_view(
    run: &MorphRun,
    surface: &SurfaceRef,
    colour: Colour,
    title: &str,
) -> Result<String> {
    let mesh = crate::io::read_vtu(&run.dir.join(&surface.file))?;
    let marks: Vec<Mark> = run
        .summary
        .final_particles
        .iter()
        .map(|p| (p.position, p.coordination))
        .collect();
    let title = format!("{title}, t = {:.3}", surface.time);
    Ok(mesh_panel(
        &mesh,
        colour,
        &title,
        &marks,
        &[],
        &Look {
            view: normalize(DEFAULT_VIEW),
            radius_px: 4.0,
            size: (520.0, 480.0),
        },
    ))
}

/// Size of a final-shape panel ([`final_shape_panel`]), as Figs 7.1–7.6 draw them.
pub const SHAPE_PANEL: (f64, f64) = (520.0, 480.0);

/// A final stage-two surface as the Fig 7 final-shape panels draw it (coloured by the radius
/// deviation, seen from the default view, the defects among `particles` marked), so that other
/// figures (the shape study) show shapes the same way.
pub fn final_shape_panel(
    mesh: &TriMeshData,
    particles: &[crate::stage2::particles::Particle3],
    title: &str,
) -> String {
    let marks: Vec<Mark> = particles
        .iter()
        .map(|p| (p.position, p.coordination))
        .collect();
    mesh_panel(
        mesh,
        Colour::Radius,
        title,
        &marks,
        &[],
        &Look {
            view: normalize(DEFAULT_VIEW),
            radius_px: 4.0,
            size: SHAPE_PANEL,
        },
    )
}

/// How a surface panel is drawn: from where, marker radius and panel size in pixels.
#[derive(Clone, Copy)]
struct Look {
    view: [f64; 3],
    radius_px: f64,
    size: (f64, f64),
}

/// A surface coloured by `colour` with the defects of `marks` (coordination ≠ 6) marked and the
/// pairs `links` (indices into `marks`) joined.
fn mesh_panel(
    mesh: &TriMeshData,
    colour: Colour,
    title: &str,
    marks: &[Mark],
    links: &[[usize; 2]],
    look: &Look,
) -> String {
    let Look {
        view,
        radius_px,
        size,
    } = *look;
    let cen = crate::stage2::centroid(mesh.points.iter().copied());
    let values: Vec<f64> = match colour {
        Colour::KappaN => mesh.field("kappa_n").unwrap_or(&[]).to_vec(),
        Colour::Rho => mesh.field("rho").unwrap_or(&[]).to_vec(),
        Colour::Radius => {
            let r: Vec<f64> = mesh.points.iter().map(|p| norm(sub(*p, cen))).collect();
            let mean = r.iter().sum::<f64>() / r.len().max(1) as f64;
            r.iter().map(|x| x - mean).collect()
        }
    };
    // Final defects sit inside the layer, up to half its width off the isosurface: draw each at
    // the surface radius in its direction (the vertex closest in angle), 1 % outward so the
    // hidden-marker test keeps it. A single radius (the largest) left markers floating beside
    // elongated shapes.
    let dirs: Vec<([f64; 3], f64)> = mesh
        .points
        .iter()
        .map(|p| {
            let d = sub(*p, cen);
            (normalize(d), norm(d))
        })
        .collect();
    let surface_radius = |u: [f64; 3]| {
        dirs.iter()
            .map(|(d, r)| (d[0] * u[0] + d[1] * u[1] + d[2] * u[2], *r))
            .fold((f64::MIN, 0.0), |a, b| if b.0 > a.0 { b } else { a })
            .1
    };
    let mut marker_of = vec![None; marks.len()];
    let mut markers = Vec::new();
    for (i, (pos, c)) in marks.iter().enumerate() {
        if *c == 6 {
            continue;
        }
        let u = normalize(sub(*pos, cen));
        marker_of[i] = Some(markers.len());
        markers.push(Marker {
            position: crate::mesh::add(cen, crate::mesh::scale(u, 1.01 * surface_radius(u))),
            color: defect_colour(*c),
            radius_px,
            label: None,
        });
    }
    let links = links
        .iter()
        .filter_map(|&[a, b]| Some([(*marker_of.get(a)?)?, (*marker_of.get(b)?)?]))
        .collect();
    mesh_view_svg(&MeshView {
        vertices: &mesh.points,
        triangles: &mesh.triangles,
        values: &values,
        markers,
        links,
        view_dir: view,
        up: up_for(view),
        title: title.into(),
        colorbar_label: match colour {
            Colour::KappaN => "kappa_N".into(),
            Colour::Rho => "rho".into(),
            Colour::Radius => "|x - c| - mean (length)".into(),
        },
        width: size.0,
        height: size.1,
        ..Default::default()
    })
}

/// Fig 7.3: initial density, final shape and final κ_N, seen from two opposite sides, with the
/// 5- and 7-fold particles marked and the neighbours within a scar joined; the scar list goes to
/// `fig7_3_scars.json`, the particles with their scar to `fig7_3_particles.csv`. Final scars that
/// cannot be found leave the links and those two files out; an input surface that cannot be
/// read skips the figure: `Ok(Some(why))`.
fn fig7_3(data: &Path, r: &MorphRun, written: &mut Vec<PathBuf>) -> Result<Option<String>> {
    use crate::stage2::particles::{Particle3, ScarReport};
    let read = || -> Result<_> {
        let (s0, s1) = ends(r)?;
        let first = crate::io::read_vtu(&r.dir.join(&s0.file))?;
        let fmesh = crate::io::read_vtu(&r.dir.join(&s1.file))?;
        Ok((first, fmesh, s0.time, s1.time))
    };
    let (first, fmesh, t0, t1) = match read() {
        Ok(m) => m,
        Err(e) => return Ok(Some(e.to_string())),
    };
    let summary_path = r.dir.join("summary.json");
    let fin = ScarReport::new(
        &r.summary.final_particles,
        &summary_path.display().to_string(),
    )
    .map_err(|err| {
        let e = FigureError::Scars {
            path: summary_path.clone(),
            err,
        };
        eprintln!("fig7: Fig 7.3 final scars not joined, fig7_3_scars.json and fig7_3_particles.csv not written: {e}");
    })
    .ok();
    // The initial panels mark the stage-one particles the run started from, when that artifact
    // is still there (its path as recorded, relative to where `capsid morph` ran).
    let from = PathBuf::from(&r.summary.from);
    let initial: Option<(Vec<Particle3>, Option<ScarReport>)> = match DefectsArtifact::load(&from) {
        Ok((art, _)) => {
            let p: Vec<Particle3> = art
                .particles
                .iter()
                .map(|p| Particle3 {
                    position: p.position,
                    coordination: p.coordination,
                    g: p.g,
                })
                .collect();
            // Stage one counts coordination on the sphere itself; should the directions from
            // the centroid triangulate differently, mark the defects without links.
            let rep = ScarReport::new(&p, &r.summary.from)
                .map_err(|e| {
                    eprintln!(
                        "fig7: Fig 7.3 stage-one scars of {} not joined: {e}",
                        from.display()
                    )
                })
                .ok();
            Some((p, rep))
        }
        Err(e) => {
            eprintln!("fig7: Fig 7.3 initial panels without stage-one defects: {e}");
            None
        }
    };
    let links = |rep: &ScarReport| -> Vec<[usize; 2]> {
        rep.scars.iter().flat_map(|s| s.links.clone()).collect()
    };
    let marks =
        |p: &[Particle3]| -> Vec<Mark> { p.iter().map(|p| (p.position, p.coordination)).collect() };
    let fin_marks = marks(&r.summary.final_particles);
    let fin_links = fin.as_ref().map(links).unwrap_or_default();
    let (ini_marks, ini_links, ini_text) = match &initial {
        Some((p, Some(rep))) => (
            marks(p),
            links(rep),
            format!("stage-one defects, {} scars", rep.scars.len()),
        ),
        Some((p, None)) => (marks(p), Vec::new(), "stage-one defects".into()),
        None => (Vec::new(), Vec::new(), "stage-one defects not found".into()),
    };
    let front = normalize(DEFAULT_VIEW);
    let mut panels = Vec::new();
    for (side, view) in [("front", front), ("back", crate::mesh::scale(front, -1.0))] {
        let look = Look {
            view,
            radius_px: 5.0,
            size: PANEL_73,
        };
        panels.push(mesh_panel(
            &first,
            Colour::Rho,
            &format!("initial rho ({ini_text}), t = {t0:.2}, {side}"),
            &ini_marks,
            &ini_links,
            &look,
        ));
        panels.push(mesh_panel(
            &fmesh,
            Colour::Radius,
            &format!("final shape (radius deviation), t = {t1:.2}, {side}"),
            &fin_marks,
            &fin_links,
            &look,
        ));
        panels.push(mesh_panel(
            &fmesh,
            Colour::KappaN,
            &format!("final kappa_N, t = {t1:.2}, {side}"),
            &fin_marks,
            &fin_links,
            &look,
        ));
    }
    let n = r.summary.particles_final;
    let title = format!(
        "Fig 7.3: {n} particles, DDL (5-fold red, 7-fold blue, neighbours in a scar joined); at t = {t1:.2}: {}",
        fin.as_ref().map_or("scars not found".into(), |f| f.lengths_text())
    );
    let (w, h) = PANEL_73;
    // The SVG of six 0.2-million-triangle views is over the rasteriser's element limit as a
    // whole: the PNG is drawn panel by panel.
    save(
        data,
        "fig7_3.svg",
        &grid_svg(&panels, 3, w, h, &title),
        written,
    )?;
    let png = data.join("fig7_3.png");
    write_atomic(&png, &grid_png(&panels, 3, w, h, &title)?)?;
    written.push(png);
    save(data, "fig7_3.csv", &series_csv(r), written)?;
    let Some(fin) = fin else {
        // No stale scar list beside a figure drawn without one.
        for f in ["fig7_3_scars.json", "fig7_3_particles.csv"] {
            let _ = std::fs::remove_file(data.join(f));
        }
        return Ok(None);
    };
    let mut scar_of = vec![-1i64; r.summary.final_particles.len()];
    for (k, s) in fin.scars.iter().enumerate() {
        for &i in &s.particles {
            scar_of[i] = k as i64;
        }
    }
    let mut csv = String::from("x,y,z,coordination,scar\n");
    for (p, k) in r.summary.final_particles.iter().zip(&scar_of) {
        let _ = writeln!(
            csv,
            "{},{},{},{},{}",
            p.position[0], p.position[1], p.position[2], p.coordination, k
        );
    }
    save(data, "fig7_3_particles.csv", &csv, written)?;
    let json = serde_json::to_string_pretty(&fin).expect("a scar report serialises");
    save(data, "fig7_3_scars.json", &format!("{json}\n"), written)?;
    Ok(None)
}

fn series_plot(
    title: &str,
    y_label: &str,
    runs: &[(&str, &MorphRun)],
    f: &dyn Fn(&crate::stage2::TimeSeries) -> Vec<f64>,
    log_y: bool,
) -> String {
    let series = runs
        .iter()
        .map(|(label, r)| {
            Series::new(
                *label,
                r.series.time.iter().cloned().zip(f(&r.series)).collect(),
                Style::Line,
            )
        })
        .collect();
    line_plot_svg(&LinePlot {
        title: title.into(),
        x_label: "time t (dimensionless)".into(),
        y_label: y_label.into(),
        series,
        log_y,
        ..Default::default()
    })
}

fn series_csv(run: &MorphRun) -> String {
    let s = &run.series;
    let mut out = String::from("time,f_pfc,f_helfrich,a_kappa,v_kappa,area,volume,asphericity,particles,phi_iterations,rho_iterations\n");
    for i in 0..s.time.len() {
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{},{},{},{}",
            s.time[i],
            s.f_pfc[i],
            s.f_helfrich[i],
            s.a_kappa[i],
            s.v_kappa[i],
            s.area[i],
            s.volume[i],
            s.asphericity[i],
            s.particles[i],
            s.phi_iterations[i],
            s.rho_iterations[i]
        );
    }
    out
}

/// Draw the Fig 7 panels from the runs under `data` that exist (a missing run is reported and
/// skipped, so a partial `make fig7` still shows what it has). The skipped figures are listed
/// even when a figure fails.
pub fn fig7(data: &Path) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    let mut missing = Vec::new();
    let res = fig7_draw(data, &mut written, &mut missing);
    for m in &missing {
        eprintln!("fig7: skipped {m}");
    }
    res.map(|_| written)
}

fn fig7_draw(data: &Path, written: &mut Vec<PathBuf>, missing: &mut Vec<String>) -> Result<()> {
    let mut get = |name: &str, figure: &str| -> Option<MorphRun> {
        match load_morph(&data.join(name)) {
            Ok(r) => Some(r),
            Err(e) => {
                missing.push(format!("{figure} ({name}: {e})"));
                None
            }
        }
    };
    let f71 = get("fig7_1", "Fig 7.1");
    if let Some(r) = &f71 {
        let times = [0.0, 0.01, 0.02, 1.0];
        let mut panels = Vec::new();
        for t in times {
            if let Some(i) = r
                .summary
                .surfaces
                .iter()
                .position(|s| (s.time - t).abs() < 1e-6)
            {
                let s = &r.summary.surfaces[i];
                panels.push(surface_view(r, s, Colour::KappaN, "kappa_N")?);
            }
        }
        let (_, last) = ends(r)?;
        panels.push(surface_view(r, last, Colour::Radius, "radius deviation")?);
        panels.push(series_plot(
            "asphericity <dR^2>/R^2",
            "asphericity (dimensionless)",
            &[("DDL, 32 particles", r)],
            &|s| s.asphericity.clone(),
            false,
        ));
        save_raster(
            data,
            "fig7_1",
            &grid_svg(
                &panels,
                3,
                520.0,
                480.0,
                "Fig 7.1: 32 particles (12 disclinations, red), DDL",
            ),
            written,
        )?;
        save(data, "fig7_1.csv", &series_csv(r), written)?;
    }
    let mut panels72 = Vec::new();
    for name in ["fig7_2_n6", "fig7_2_n9", "fig7_2_n12"] {
        if let Some(r) = get(name, "a Fig 7.2 panel") {
            let (first, last) = ends(&r)?;
            let n = r.summary.particles_final;
            panels72.push(surface_view(
                &r,
                first,
                Colour::Rho,
                &format!("{n} particles: initial rho"),
            )?);
            panels72.push(surface_view(
                &r,
                last,
                Colour::Radius,
                &format!("{n}: final shape (radius deviation)"),
            )?);
            panels72.push(surface_view(
                &r,
                last,
                Colour::KappaN,
                &format!("{n}: final kappa_N"),
            )?);
            save(data, &format!("{name}.csv"), &series_csv(&r), written)?;
        }
    }
    if let Some(r) = &f71 {
        let (first, last) = ends(r)?;
        panels72.push(surface_view(
            r,
            first,
            Colour::Rho,
            "32 particles: initial rho",
        )?);
        panels72.push(surface_view(
            r,
            last,
            Colour::Radius,
            "32: final shape (radius deviation)",
        )?);
        panels72.push(surface_view(r, last, Colour::KappaN, "32: final kappa_N")?);
    }
    if !panels72.is_empty() {
        save_raster(
            data,
            "fig7_2",
            &grid_svg(
                &panels72,
                3,
                520.0,
                480.0,
                "Fig 7.2: DDL, initial / final / kappa_N",
            ),
            written,
        )?;
    }
    if let Some(r) = get("fig7_4", "Figs 7.4 and 7.5") {
        let mut panels = Vec::new();
        for t in [0.0, 5.0, 30.0] {
            if let Some(i) = r
                .summary
                .surfaces
                .iter()
                .position(|s| (s.time - t).abs() < 1e-6)
            {
                let s = &r.summary.surfaces[i];
                panels.push(surface_view(&r, s, Colour::KappaN, "kappa_N (VBS)")?);
            }
        }
        let (_, last) = ends(&r)?;
        panels.push(surface_view(&r, last, Colour::Radius, "radius deviation")?);
        save_raster(
            data,
            "fig7_4",
            &grid_svg(
                &panels,
                2,
                520.0,
                480.0,
                "Fig 7.4: 9 particles (4-fold orange, 5-fold red), VBS",
            ),
            written,
        )?;
        save(
            data,
            "fig7_5.svg",
            &series_plot(
                "Fig 7.5: F_PFC^kappa over time (the Fig 7.4 run)",
                "F_PFC^kappa (dimensionless)",
                &[("VBS, 9 particles", &r)],
                &|s| s.f_pfc.clone(),
                false,
            ),
            written,
        )?;
        save(data, "fig7_4_5.csv", &series_csv(&r), written)?;
    }
    let mut panels76 = Vec::new();
    for name in ["fig7_6_n9", "fig7_6_n12", "fig7_6_n32", "fig7_6_n93"] {
        if let Some(r) = get(name, "a Fig 7.6 panel") {
            let (_, last) = ends(&r)?;
            let n = r.summary.particles_final;
            panels76.push(surface_view(
                &r,
                last,
                Colour::Radius,
                &format!("{n} particles, final (radius deviation)"),
            )?);
            save(data, &format!("{name}.csv"), &series_csv(&r), written)?;
        }
    }
    if !panels76.is_empty() {
        save_raster(
            data,
            "fig7_6",
            &grid_svg(&panels76, 2, 520.0, 480.0, "Fig 7.6: VBS final shapes"),
            written,
        )?;
    }
    if let Some(r) = get("fig7_3", "Fig 7.3") {
        if let Some(why) = fig7_3(data, &r, written)? {
            missing.push(format!("Fig 7.3 ({why})"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::SphereMesh;

    #[test]
    fn raster_of_a_sphere_view_has_its_size_and_shows_the_sphere() {
        let m = SphereMesh::geodesic(6, 1.0);
        let vals: Vec<f64> = m.vertices.iter().map(|p| p[2]).collect();
        let svg = mesh_view_svg(&MeshView {
            vertices: &m.vertices,
            triangles: &m.triangles,
            values: &vals,
            view_dir: [0.3, 0.2, 1.0],
            title: "sphere".into(),
            colorbar_label: "z".into(),
            width: 400.0,
            height: 300.0,
            ..Default::default()
        });
        let png = svg_to_png(&svg).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let img = resvg::tiny_skia::Pixmap::decode_png(&png).unwrap();
        assert_eq!((img.width(), img.height()), (400, 300));
        let px = |x: u32, y: u32| img.pixel(x, y).unwrap();
        // White background in the corner, the shaded sphere (not white) in the middle.
        let corner = px(1, img.height() - 2);
        assert_eq!(
            (corner.red(), corner.green(), corner.blue()),
            (255, 255, 255)
        );
        let coloured = img
            .pixels()
            .iter()
            .filter(|p| p.red() != p.green() || p.green() != p.blue())
            .count();
        assert!(
            coloured > (img.width() * img.height() / 10) as usize,
            "only {coloured} coloured pixels"
        );
        assert!(svg_to_png("<svg").is_err(), "malformed SVG is an error");
    }
}
