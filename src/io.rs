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
    #[error("{dir}: output directory is in use by another capsid run (pid {pid}, lock file {lock}); wait for it to end or choose another --out")]
    Locked { dir: String, pid: u32, lock: String },
}

fn io_err(path: &Path, source: std::io::Error) -> IoError {
    IoError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Write `bytes` to `path` atomically: a temporary file in the same directory, then rename, so a
/// reader never sees a half-written artifact and a failed run leaves the previous file intact.
/// A failed write removes its temporary file, and the error names `path` (the write that failed),
/// not the temporary file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    write_atomic_as(path, path, bytes)
}

/// [`write_atomic`] to `path`, with errors naming `shown` (the file a staged write stands for).
fn write_atomic_as(path: &Path, shown: &Path, bytes: &[u8]) -> Result<(), IoError> {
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
    let written = (|| {
        use std::io::Write as _;
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    written.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        IoError::Io {
            path: format!("writing {}", shown.display()),
            source: e,
        }
    })
}

// ---------------------------------------------------------------------------------------------
// Checked JSON (checkpoints): schema name, version and a SHA-256 of the content.
// ---------------------------------------------------------------------------------------------

/// Write `content` as `{"schema":…,"schema_version":…,"sha256":…,"content":…}` on one line, the
/// checksum taken over the exact bytes of the (compact) content, atomically.
pub fn write_checked_json<T: serde::Serialize>(
    path: &Path,
    schema: &str,
    version: u32,
    content: &T,
) -> Result<(), IoError> {
    let body = serde_json::to_string(content).map_err(|e| IoError::Json {
        path: path.display().to_string(),
        msg: e.to_string(),
    })?;
    let text = format!(
        "{{\"schema\":{},\"schema_version\":{version},\"sha256\":\"{}\",\"content\":{body}}}\n",
        serde_json::Value::from(schema),
        sha256_hex(body.as_bytes())
    );
    write_atomic(path, text.as_bytes())
}

/// The fields both checked formats lead with.
#[derive(serde::Deserialize)]
struct CheckedHeader {
    schema: Option<String>,
    schema_version: Option<u64>,
    sha256: Option<String>,
}

impl CheckedHeader {
    /// Refuse another schema name or version.
    fn check_schema(&self, schema: &str, version: u32) -> Result<(), String> {
        if self.schema.as_deref() != Some(schema) {
            return Err(format!(
                "field `schema`: not a {schema} file (found {}; a checkpoint of an older capsid has none)",
                self.schema.as_ref().map_or("none".into(), |s| format!("{s:?}"))
            ));
        }
        if self.schema_version != Some(version as u64) {
            return Err(format!(
                "field `schema_version`: version {} is not supported (this build reads {version})",
                self.schema_version
                    .map_or("(none)".into(), |v| v.to_string())
            ));
        }
        Ok(())
    }

    /// Refuse content whose checksum (`found`) is not the recorded one.
    fn check_sha256(&self, found: &str) -> Result<(), String> {
        if self.sha256.as_deref() == Some(found) {
            return Ok(());
        }
        Err(format!(
            "field `sha256`: the content does not match its checksum (expected {:?}, found {found}): edited or damaged",
            self.sha256.clone().unwrap_or_default()
        ))
    }
}

/// Read a file written by [`write_checked_json`]: refused (with a message saying which) when the
/// schema name or version differs, when the checksum does not match the content (edited or
/// damaged), or when the content does not parse as `T`.
pub fn read_checked_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    schema: &str,
    version: u32,
) -> Result<T, IoError> {
    let err = |msg: String| IoError::Json {
        path: path.display().to_string(),
        msg,
    };
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    let h: CheckedHeader =
        serde_json::from_str(&text).map_err(|e| err(format!("not JSON: {e}")))?;
    h.check_schema(schema, version).map_err(err)?;
    let key = "\"content\":";
    let body = text
        .find(key)
        .map(|i| &text[i + key.len()..])
        .and_then(|b| b.trim_end().strip_suffix('}'))
        .ok_or_else(|| err("field `content` missing".into()))?;
    h.check_sha256(&sha256_hex(body.as_bytes())).map_err(err)?;
    serde_json::from_str(body).map_err(|e| err(format!("field `content`: {e}")))
}

// ---------------------------------------------------------------------------------------------
// Checked binary (large checkpoints): the same header as checked JSON, then raw f64 arrays.
// ---------------------------------------------------------------------------------------------

/// First bytes of a file written by [`write_checked_binary`].
pub const BINARY_MAGIC: &[u8; 8] = b"CAPSIDB\x01";

/// Write `meta` and the named `arrays` as: [`BINARY_MAGIC`]; the header length (u64 LE); a JSON
/// header `{"schema","schema_version","sha256","meta_bytes","arrays":[[name, len], …]}`; the
/// compact JSON of `meta`; the arrays as f64 little-endian, in order. The SHA-256 covers the array
/// list, the meta JSON and the array bytes; the file is written atomically. A 173³ grid's three
/// fields take 8 bytes a value here against about 20 as JSON text.
pub fn write_checked_binary<T: serde::Serialize>(
    path: &Path,
    schema: &str,
    version: u32,
    meta: &T,
    arrays: &[(&str, &[f64])],
) -> Result<(), IoError> {
    let json_err = |e: serde_json::Error| IoError::Json {
        path: path.display().to_string(),
        msg: e.to_string(),
    };
    let meta = serde_json::to_vec(meta).map_err(json_err)?;
    let list: Vec<(&str, usize)> = arrays.iter().map(|(n, a)| (*n, a.len())).collect();
    let list_json = serde_json::to_vec(&list).map_err(json_err)?;
    let n_values: usize = arrays.iter().map(|(_, a)| a.len()).sum();
    let mut body = Vec::with_capacity(meta.len() + 8 * n_values);
    body.extend_from_slice(&meta);
    for (_, a) in arrays {
        for v in a.iter() {
            body.extend_from_slice(&v.to_le_bytes());
        }
    }
    let mut hash = Sha256::new();
    hash.update(&list_json);
    hash.update(&body);
    let header = serde_json::json!({
        "schema": schema,
        "schema_version": version,
        "sha256": format!("{:x}", hash.finalize()),
        "meta_bytes": meta.len(),
        "arrays": list,
    })
    .to_string();
    let mut out = Vec::with_capacity(16 + header.len() + body.len());
    out.extend_from_slice(BINARY_MAGIC);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&body);
    write_atomic(path, &out)
}

/// Read a file written by [`write_checked_binary`]: `meta` and the arrays by name, in the order
/// written. Refused, with a message saying which, when the file is not one (magic), the schema
/// name or version differs, the checksum does not match (edited, damaged or truncated), the
/// header's lengths disagree with the file, or the meta does not parse as `T`.
#[allow(clippy::type_complexity)]
pub fn read_checked_binary<T: serde::de::DeserializeOwned>(
    path: &Path,
    schema: &str,
    version: u32,
) -> Result<(T, Vec<(String, Vec<f64>)>), IoError> {
    let err = |msg: String| IoError::Json {
        path: path.display().to_string(),
        msg,
    };
    let bytes = std::fs::read(path).map_err(|e| io_err(path, e))?;
    if bytes.len() < 16 || &bytes[..8] != BINARY_MAGIC {
        return Err(err(format!(
            "field `schema`: not a {schema} file (no capsid binary header; an older capsid wrote \
             its checkpoints as JSON)"
        )));
    }
    let hlen = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")) as usize;
    let header = bytes
        .get(16..16usize.saturating_add(hlen))
        .ok_or_else(|| err("truncated header".into()))?;
    #[derive(serde::Deserialize)]
    struct Header {
        #[serde(flatten)]
        checked: CheckedHeader,
        meta_bytes: usize,
        arrays: Vec<(String, usize)>,
    }
    let h: Header =
        serde_json::from_slice(header).map_err(|e| err(format!("header: not JSON: {e}")))?;
    h.checked.check_schema(schema, version).map_err(err)?;
    let body = &bytes[16 + hlen..];
    // The checksum first: an edit anywhere in the meta or the arrays reads as one.
    let list_json = serde_json::to_vec(&h.arrays).map_err(|e| err(e.to_string()))?;
    let mut hash = Sha256::new();
    hash.update(&list_json);
    hash.update(body);
    h.checked
        .check_sha256(&format!("{:x}", hash.finalize()))
        .map_err(err)?;
    let n_values = h
        .arrays
        .iter()
        .try_fold(0usize, |s, (_, n)| s.checked_add(*n))
        .ok_or_else(|| err("field `arrays`: lengths overflow".into()))?;
    let expected = n_values
        .checked_mul(8)
        .and_then(|b| b.checked_add(h.meta_bytes));
    if expected != Some(body.len()) {
        return Err(err(format!(
            "fields `arrays`/`meta_bytes`: the header's arrays ({}) and meta need {} bytes after \
             it, the file holds {}",
            h.arrays
                .iter()
                .map(|(n, l)| format!("{n} {l}"))
                .collect::<Vec<_>>()
                .join(", "),
            expected.map_or("more than addressable".into(), |e| e.to_string()),
            body.len()
        )));
    }
    let meta =
        serde_json::from_slice(&body[..h.meta_bytes]).map_err(|e| err(format!("meta: {e}")))?;
    let mut at = h.meta_bytes;
    let arrays = h
        .arrays
        .into_iter()
        .map(|(name, n)| {
            let a = body[at..at + 8 * n]
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect();
            at += 8 * n;
            (name, a)
        })
        .collect();
    Ok((meta, arrays))
}

// ---------------------------------------------------------------------------------------------
// Output directories: a lock per directory, and results staged then swapped in as a whole.
// ---------------------------------------------------------------------------------------------

/// Name of the lock file inside an output directory.
pub const LOCK_FILE: &str = ".capsid.lock";

/// Start time of a running process (clock ticks since boot, /proc/<pid>/stat field 22), where
/// /proc is; `None` for no such process or a zombie (ended, not yet reaped).
fn process_start(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after the last ')'.
    let mut rest = stat[stat.rfind(')')? + 1..].split_whitespace();
    if matches!(rest.next(), Some("Z" | "X")) {
        return None;
    }
    rest.nth(18)?.parse().ok()
}

/// Whether the process that wrote a lock is still running: its pid exists with the same start
/// time (so a reused pid does not count). Without /proc every holder counts as alive.
fn holder_alive(pid: u32, start: Option<u64>) -> bool {
    if !Path::new("/proc/self/stat").exists() {
        return true;
    }
    match process_start(pid) {
        None => false,
        Some(s) => start.is_none_or(|st| st == s),
    }
}

#[derive(serde::Serialize, serde::Deserialize, PartialEq)]
struct LockHolder {
    pid: u32,
    start: Option<u64>,
}

/// An exclusive claim on an output directory: `<dir>/.capsid.lock` holding the pid (and start
/// time) of the run, created atomically, removed on drop. A lock whose process is gone (a crashed
/// or killed run) is stale and taken over; one whose process is alive is refused, naming it.
pub struct DirLock {
    path: PathBuf,
}

impl DirLock {
    pub fn acquire(dir: &Path) -> Result<DirLock, IoError> {
        std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        let path = dir.join(LOCK_FILE);
        let me = LockHolder {
            pid: std::process::id(),
            start: process_start(std::process::id()),
        };
        let text = serde_json::to_string(&me).expect("lock serialises") + "\n";
        // Written under a private name, then hard-linked: the lock appears with its content.
        let tmp = dir.join(format!("{LOCK_FILE}.tmp{}", me.pid));
        std::fs::write(&tmp, &text).map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            io_err(&tmp, e)
        })?;
        let result = Self::link(dir, &path, &tmp);
        let _ = std::fs::remove_file(&tmp);
        result
    }

    fn link(dir: &Path, path: &Path, tmp: &Path) -> Result<DirLock, IoError> {
        let locked = |pid: u32| IoError::Locked {
            dir: dir.display().to_string(),
            pid,
            lock: path.display().to_string(),
        };
        for _ in 0..3 {
            match std::fs::hard_link(tmp, path) {
                Ok(()) => return Ok(DirLock { path: path.into() }),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => return Err(io_err(path, e)),
            }
            let held = std::fs::read_to_string(path).unwrap_or_default();
            let holder: Option<LockHolder> = serde_json::from_str(&held).ok();
            if let Some(h) = &holder {
                if holder_alive(h.pid, h.start) {
                    return Err(locked(h.pid));
                }
            }
            // Stale (or unreadable): move it aside under a private name, and check that what was
            // moved is the stale lock just read, not a fresh one another run made meanwhile.
            let aside = dir.join(format!("{LOCK_FILE}.stale{}", std::process::id()));
            if std::fs::rename(path, &aside).is_ok() {
                let moved = std::fs::read_to_string(&aside).unwrap_or_default();
                if moved != held {
                    let _ = std::fs::hard_link(&aside, path);
                    let _ = std::fs::remove_file(&aside);
                    let pid = serde_json::from_str::<LockHolder>(&moved).map_or(0, |h| h.pid);
                    return Err(locked(pid));
                }
                let _ = std::fs::remove_file(&aside);
            }
        }
        let pid = std::fs::read_to_string(path)
            .ok()
            .and_then(|t| serde_json::from_str::<LockHolder>(&t).ok())
            .map_or(0, |h| h.pid);
        Err(locked(pid))
    }
}

impl Drop for DirLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Remove what a killed run can leave in an output directory: staging directories `.run-<pid>`
/// and temporary files `.<name>.tmp<pid>`. Call with the directory's lock held.
pub fn remove_leftovers(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.strip_prefix(".run-").is_some_and(digits) {
            let _ = std::fs::remove_dir_all(e.path());
        } else if name.starts_with('.') && name.rsplit_once(".tmp").is_some_and(|(_, p)| digits(p))
        {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// A result set written into `<out>/.run-<pid>` and swapped into `<out>` as a whole by
/// [`Staging::commit`]; dropped uncommitted (a failed write), the staging directory is removed and
/// `<out>` is untouched.
pub struct Staging {
    out: PathBuf,
    dir: PathBuf,
    files: Vec<String>,
}

impl Staging {
    pub fn new(out: &Path) -> Result<Staging, IoError> {
        let dir = out.join(format!(".run-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(|e| io_err(&dir, e))?;
        Ok(Staging {
            out: out.into(),
            dir,
            files: Vec::new(),
        })
    }

    /// Stage `<out>/<name>`; an error names `<out>/<name>`.
    pub fn write(&mut self, name: &str, bytes: &[u8]) -> Result<(), IoError> {
        write_atomic_as(&self.dir.join(name), &self.out.join(name), bytes)?;
        self.files.push(name.into());
        Ok(())
    }

    /// Swap the staged files in. Files of the earlier result set (`old(name)`) that the new one
    /// lacks are removed. `last` (the file that says a result set is complete: defects.json,
    /// summary.json) is removed first and renamed in last, so an interrupted swap leaves no such
    /// file rather than an old one beside new data. Only renames within one directory: no data is
    /// written, so a full disk cannot stop it half way.
    pub fn commit(self, last: &str, old: impl Fn(&str) -> bool) -> Result<(), IoError> {
        let out_last = self.out.join(last);
        if out_last.exists() {
            std::fs::remove_file(&out_last).map_err(|e| io_err(&out_last, e))?;
        }
        if let Ok(entries) = std::fs::read_dir(&self.out) {
            for e in entries.flatten() {
                let name = e.file_name().to_string_lossy().into_owned();
                if old(&name) && !self.files.contains(&name) {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        let mut names: Vec<&String> = self.files.iter().filter(|n| *n != last).collect();
        names.extend(self.files.iter().filter(|n| *n == last));
        for name in names {
            let to = self.out.join(name);
            std::fs::rename(self.dir.join(name), &to).map_err(|e| io_err(&to, e))?;
        }
        Ok(())
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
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

    #[test]
    fn checked_binary_round_trips_bitwise_and_refuses_damage() {
        let dir = std::env::temp_dir().join(format!("capsid-io-bin-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let p = dir.join("c.bin");
        let phi = [
            0.0,
            1.0,
            -0.0,
            f64::MIN_POSITIVE,
            1.0 / 3.0,
            f64::INFINITY,
            f64::NAN,
        ];
        let mu: Vec<f64> = (0..1000).map(|i| (i as f64).sin()).collect();
        let meta = serde_json::json!({"step": 7, "time": 0.07});
        write_checked_binary(&p, "s", 3, &meta, &[("phi", &phi), ("mu", &mu)]).unwrap();
        let (m, arrays): (serde_json::Value, _) = read_checked_binary(&p, "s", 3).unwrap();
        assert_eq!(m, meta);
        assert_eq!(arrays.len(), 2);
        assert_eq!(arrays[0].0, "phi");
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&arrays[0].1), bits(&phi));
        assert_eq!(bits(&arrays[1].1), bits(&mu));
        // 8 bytes a value plus a short header.
        let len = std::fs::metadata(&p).unwrap().len() as usize;
        assert!(len < 8 * 1007 + 400, "{len}");

        let msg = |p: &Path| {
            read_checked_binary::<serde_json::Value>(p, "s", 3)
                .map(|_| ())
                .unwrap_err()
                .to_string()
        };
        let good = std::fs::read(&p).unwrap();
        let q = dir.join("d.bin");
        // One flipped bit in the last value: checksum.
        let mut b = good.clone();
        *b.last_mut().unwrap() ^= 1;
        std::fs::write(&q, &b).unwrap();
        assert!(msg(&q).contains("`sha256`"), "{}", msg(&q));
        // Truncated: the checksum no longer matches.
        std::fs::write(&q, &good[..good.len() - 8]).unwrap();
        assert!(msg(&q).contains("`sha256`"), "{}", msg(&q));
        // A header whose lengths disagree with the file (the checksum does not cover them).
        let key = b"\"meta_bytes\":";
        let i = good.windows(key.len()).position(|w| w == key).unwrap() + key.len();
        let mut b = good.clone();
        b[i] = if b[i] == b'9' { b'8' } else { b[i] + 1 };
        std::fs::write(&q, &b).unwrap();
        assert!(
            msg(&q).contains("`meta_bytes`") && msg(&q).contains("mu 1000"),
            "{}",
            msg(&q)
        );
        // Another schema or version, or not a binary file at all.
        assert!(read_checked_binary::<serde_json::Value>(&p, "t", 3)
            .unwrap_err()
            .to_string()
            .contains("`schema`"));
        assert!(read_checked_binary::<serde_json::Value>(&p, "s", 2)
            .unwrap_err()
            .to_string()
            .contains("`schema_version`"));
        std::fs::write(&q, b"{\"schema\": \"s\"}").unwrap();
        assert!(msg(&q).contains("no capsid binary header"), "{}", msg(&q));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
