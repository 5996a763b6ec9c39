//! Files: atomic writes, SHA-256 checksums, and VTK XML UnstructuredGrid (.vtu, ASCII) triangle
//! meshes with point data, which ParaView and meshio both read. Numbers are written with Rust's
//! shortest round-trip formatting, so a mesh read back is bit-identical.

use sha2::{Digest, Sha256};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: malformed VTU: {msg}")]
    Vtu { path: String, msg: String },
    #[error("{path}: {msg}")]
    Json { path: String, msg: String },
}

fn io_err(path: &Path, source: std::io::Error) -> IoError {
    IoError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Write `bytes` to `path` atomically: a temporary file in the same directory, then rename, so a
/// reader never sees a half-written artifact and a failed run leaves the previous file intact.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let name = path
        .file_name()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let tmp: PathBuf = dir.join(format!(".{name}.tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes).map_err(|e| io_err(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}

/// Serialise to pretty JSON and write atomically.
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<(), IoError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| IoError::Json {
        path: path.display().to_string(),
        msg: e.to_string(),
    })?;
    write_atomic(path, (text + "\n").as_bytes())
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn sha256_file(path: &Path) -> Result<String, IoError> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    Ok(sha256_hex(&bytes))
}

/// A triangle mesh with named scalar point data.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMeshData {
    pub points: Vec<[f64; 3]>,
    pub triangles: Vec<[usize; 3]>,
    pub point_data: Vec<(String, Vec<f64>)>,
}

impl TriMeshData {
    pub fn field(&self, name: &str) -> Option<&[f64]> {
        self.point_data
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_slice())
    }
}

/// VTK XML UnstructuredGrid, ASCII, triangle cells (type 5).
pub fn vtu_string(mesh: &TriMeshData) -> String {
    let mut s = String::new();
    let np = mesh.points.len();
    let nc = mesh.triangles.len();
    s.push_str("<?xml version=\"1.0\"?>\n<VTKFile type=\"UnstructuredGrid\" version=\"0.1\" byte_order=\"LittleEndian\">\n<UnstructuredGrid>\n");
    let _ = writeln!(s, "<Piece NumberOfPoints=\"{np}\" NumberOfCells=\"{nc}\">");
    s.push_str("<PointData>\n");
    for (name, vals) in &mesh.point_data {
        let _ = writeln!(
            s,
            "<DataArray type=\"Float64\" Name=\"{name}\" format=\"ascii\">"
        );
        for v in vals {
            let _ = writeln!(s, "{v:?}");
        }
        s.push_str("</DataArray>\n");
    }
    s.push_str("</PointData>\n<Points>\n<DataArray type=\"Float64\" NumberOfComponents=\"3\" format=\"ascii\">\n");
    for p in &mesh.points {
        let _ = writeln!(s, "{:?} {:?} {:?}", p[0], p[1], p[2]);
    }
    s.push_str("</DataArray>\n</Points>\n<Cells>\n<DataArray type=\"Int64\" Name=\"connectivity\" format=\"ascii\">\n");
    for t in &mesh.triangles {
        let _ = writeln!(s, "{} {} {}", t[0], t[1], t[2]);
    }
    s.push_str("</DataArray>\n<DataArray type=\"Int64\" Name=\"offsets\" format=\"ascii\">\n");
    for i in 0..nc {
        let _ = writeln!(s, "{}", 3 * (i + 1));
    }
    s.push_str("</DataArray>\n<DataArray type=\"UInt8\" Name=\"types\" format=\"ascii\">\n");
    for _ in 0..nc {
        s.push_str("5\n");
    }
    s.push_str("</DataArray>\n</Cells>\n</Piece>\n</UnstructuredGrid>\n</VTKFile>\n");
    s
}

/// Read back a VTU written by [`vtu_string`] (ASCII arrays; triangles only).
pub fn read_vtu(path: &Path) -> Result<TriMeshData, IoError> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    parse_vtu(&text).map_err(|msg| IoError::Vtu {
        path: path.display().to_string(),
        msg,
    })
}

fn attr<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
    let key = format!("{name}=\"");
    let i = tag.find(&key)? + key.len();
    let j = tag[i..].find('"')? + i;
    Some(&tag[i..j])
}

pub fn parse_vtu(text: &str) -> Result<TriMeshData, String> {
    let mut mesh = TriMeshData::default();
    let mut connectivity: Vec<usize> = Vec::new();
    let mut types: Vec<u8> = Vec::new();
    let mut section = "";
    let mut rest = text;
    while let Some(start) = rest.find('<') {
        let end = rest[start..].find('>').ok_or("unterminated tag")? + start;
        let tag = &rest[start + 1..end];
        rest = &rest[end + 1..];
        if tag.starts_with("PointData") {
            section = "point";
        } else if tag.starts_with("Points") {
            section = "points";
        } else if tag.starts_with("Cells") {
            section = "cells";
        } else if tag.starts_with("DataArray") {
            if attr(tag, "format").is_some_and(|f| f != "ascii") {
                return Err("only ascii DataArrays are supported".into());
            }
            let close = rest.find("</DataArray>").ok_or("unterminated DataArray")?;
            let body = &rest[..close];
            rest = &rest[close..];
            let nums = body.split_whitespace();
            let name = attr(tag, "Name").unwrap_or("");
            match section {
                "point" => {
                    let v: Result<Vec<f64>, _> = nums.map(str::parse::<f64>).collect();
                    mesh.point_data.push((
                        name.to_string(),
                        v.map_err(|e| format!("array {name}: {e}"))?,
                    ));
                }
                "points" => {
                    let v: Result<Vec<f64>, _> = nums.map(str::parse::<f64>).collect();
                    let v = v.map_err(|e| format!("points: {e}"))?;
                    if v.len() % 3 != 0 {
                        return Err("points: length not a multiple of 3".into());
                    }
                    mesh.points = v.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
                }
                "cells" => match name {
                    "connectivity" => {
                        let v: Result<Vec<usize>, _> = nums.map(str::parse::<usize>).collect();
                        connectivity = v.map_err(|e| format!("connectivity: {e}"))?;
                    }
                    "types" => {
                        let v: Result<Vec<u8>, _> = nums.map(str::parse::<u8>).collect();
                        types = v.map_err(|e| format!("types: {e}"))?;
                    }
                    _ => {}
                },
                _ => {}
            }
        }
    }
    if types.iter().any(|&t| t != 5) || connectivity.len() != 3 * types.len() {
        return Err("only triangle cells (type 5) are supported".into());
    }
    mesh.triangles = connectivity.chunks(3).map(|c| [c[0], c[1], c[2]]).collect();
    let np = mesh.points.len();
    if mesh.triangles.iter().flatten().any(|&i| i >= np) {
        return Err("connectivity index out of range".into());
    }
    if let Some((name, _)) = mesh.point_data.iter().find(|(_, v)| v.len() != np) {
        return Err(format!("point data `{name}` has the wrong length"));
    }
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vtu_round_trip_is_exact() {
        let m = crate::mesh::SphereMesh::geodesic(3, 7.3);
        let data: Vec<f64> = m.vertices.iter().map(|v| v[2].sin() / 3.0).collect();
        let mesh = TriMeshData {
            points: m.vertices.clone(),
            triangles: m.triangles.clone(),
            point_data: vec![("rho".into(), data)],
        };
        let back = parse_vtu(&vtu_string(&mesh)).unwrap();
        assert_eq!(back, mesh);
    }

    #[test]
    fn atomic_write_replaces_and_checksum_is_sha256() {
        let dir = std::env::temp_dir().join(format!("capsid-io-{}", std::process::id()));
        let p = dir.join("a.txt");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"abc").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"abc");
        assert_eq!(
            sha256_file(&p).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        std::fs::remove_dir_all(dir).unwrap();
    }
}
