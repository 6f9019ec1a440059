//! PLY meshes: ASCII, binary little-endian and binary big-endian.
//!
//! Reading understands vertex `x y z` (any numeric type), optional `nx ny nz`,
//! `red green blue` (integer 0–255, or float 0–1) and `texture_u/texture_v`, `s/t`
//! or `u/v`; faces as a list property `vertex_indices` or `vertex_index` (any integer
//! types), polygons triangulated as a fan. Other elements and properties are skipped.
//! A `comment TextureFile <name>` next to UVs loads that image as the texture.

use std::path::Path;

use dks_geom::Mesh;

use crate::images::{read_rgb, write_rgb_png};
use crate::{atomic_write, read_bytes, IoError, Result};

/// Length unit of coordinates inside a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LengthUnit {
    Metre,
    Millimetre,
}

impl LengthUnit {
    /// File units per metre.
    fn per_metre(self) -> f64 {
        match self {
            LengthUnit::Metre => 1.0,
            LengthUnit::Millimetre => 1000.0,
        }
    }
}

/// Encoding of a PLY body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Option<Ty> {
        Some(match s {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }
    fn is_float(self) -> bool {
        matches!(self, Ty::F32 | Ty::F64)
    }
}

#[derive(Debug, Clone)]
enum Prop {
    Scalar(Ty, String),
    List(Ty, Ty, String),
}

impl Prop {
    fn name(&self) -> &str {
        match self {
            Prop::Scalar(_, n) | Prop::List(_, _, n) => n,
        }
    }
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Prop>,
}

#[derive(Debug)]
struct Header {
    format: PlyFormat,
    elements: Vec<Element>,
    texture_file: Option<String>,
    /// Byte offset of the body.
    body: usize,
}

fn parse_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    if !bytes.starts_with(b"ply") {
        return Err(IoError::parse(path, "bad PLY header: file does not start with \"ply\""));
    }
    let marker = b"end_header";
    let end = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .ok_or_else(|| IoError::parse(path, "bad PLY header: no end_header line"))?;
    let mut body = end + marker.len();
    // The header ends with the line break after end_header (\n or \r\n).
    while body < bytes.len() && bytes[body] == b' ' {
        body += 1;
    }
    if bytes.get(body) == Some(&b'\r') {
        body += 1;
    }
    if bytes.get(body) == Some(&b'\n') {
        body += 1;
    }
    let text = std::str::from_utf8(&bytes[..end])
        .map_err(|_| IoError::parse(path, "bad PLY header: header is not text"))?;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    let mut texture_file = None;
    for (ln, line) in text.lines().enumerate().skip(1) {
        let tok: Vec<&str> = line.split_whitespace().collect();
        let bad = |msg: &str| {
            IoError::parse(path, format!("bad PLY header, line {}: {msg}: \"{line}\"", ln + 1))
        };
        match tok.first().copied() {
            None => {}
            Some("comment") if tok.len() >= 3 && tok[1].eq_ignore_ascii_case("texturefile") => {
                texture_file = Some(tok[2..].join(" "));
            }
            Some("comment") | Some("obj_info") => {}
            Some("format") => {
                format = Some(match tok.get(1).copied() {
                    Some("ascii") => PlyFormat::Ascii,
                    Some("binary_little_endian") => PlyFormat::BinaryLittleEndian,
                    Some("binary_big_endian") => PlyFormat::BinaryBigEndian,
                    _ => return Err(bad("unknown format")),
                });
            }
            Some("element") => {
                if tok.len() != 3 {
                    return Err(bad("expected \"element <name> <count>\""));
                }
                let count =
                    tok[2].parse::<usize>().map_err(|_| bad("element count is not a number"))?;
                elements.push(Element { name: tok[1].to_string(), count, props: Vec::new() });
            }
            Some("property") => {
                let el = elements.last_mut().ok_or_else(|| bad("property before any element"))?;
                let prop = if tok.get(1) == Some(&"list") {
                    if tok.len() != 5 {
                        return Err(bad(
                            "expected \"property list <count type> <item type> <name>\"",
                        ));
                    }
                    let ct = Ty::parse(tok[2]).ok_or_else(|| bad("unknown type"))?;
                    let it = Ty::parse(tok[3]).ok_or_else(|| bad("unknown type"))?;
                    if ct.is_float() {
                        return Err(bad("list count type must be an integer type"));
                    }
                    Prop::List(ct, it, tok[4].to_string())
                } else {
                    if tok.len() != 3 {
                        return Err(bad("expected \"property <type> <name>\""));
                    }
                    Prop::Scalar(
                        Ty::parse(tok[1]).ok_or_else(|| bad("unknown type"))?,
                        tok[2].to_string(),
                    )
                };
                el.props.push(prop);
            }
            Some(_) => return Err(bad("unknown keyword")),
        }
    }
    let format = format.ok_or_else(|| IoError::parse(path, "bad PLY header: no format line"))?;
    Ok(Header { format, elements, texture_file, body })
}

/// Source of property values for the body, ASCII or binary.
trait Values {
    /// Starts element instance `i` (ASCII: takes the next line).
    fn begin(&mut self) -> std::result::Result<(), String>;
    fn value(&mut self, ty: Ty) -> std::result::Result<f64, String>;
    /// Ends the instance (ASCII: checks that the line is used up).
    fn end(&mut self) -> std::result::Result<(), String>;
}

struct Binary<'a> {
    data: &'a [u8],
    pos: usize,
    big: bool,
}

impl Values for Binary<'_> {
    fn begin(&mut self) -> std::result::Result<(), String> {
        Ok(())
    }
    fn value(&mut self, ty: Ty) -> std::result::Result<f64, String> {
        let n = ty.size();
        let Some(b) = self.data.get(self.pos..self.pos + n) else {
            return Err(
                "unexpected end of data (file truncated, fewer entries than declared)".into()
            );
        };
        self.pos += n;
        let mut a = [0u8; 8];
        a[..n].copy_from_slice(b);
        if self.big {
            a[..n].reverse();
        }
        Ok(match ty {
            Ty::I8 => a[0] as i8 as f64,
            Ty::U8 => a[0] as f64,
            Ty::I16 => i16::from_le_bytes([a[0], a[1]]) as f64,
            Ty::U16 => u16::from_le_bytes([a[0], a[1]]) as f64,
            Ty::I32 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Ty::U32 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Ty::F32 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Ty::F64 => f64::from_le_bytes(a),
        })
    }
    fn end(&mut self) -> std::result::Result<(), String> {
        Ok(())
    }
}

struct Ascii<'a> {
    lines: std::iter::Peekable<std::str::Lines<'a>>,
    tokens: Vec<&'a str>,
    next: usize,
}

impl Values for Ascii<'_> {
    fn begin(&mut self) -> std::result::Result<(), String> {
        loop {
            match self.lines.next() {
                None => {
                    return Err(
                        "unexpected end of file (file truncated, fewer entries than declared)"
                            .into(),
                    )
                }
                Some(l) if l.trim().is_empty() => continue,
                Some(l) => {
                    self.tokens = l.split_whitespace().collect();
                    self.next = 0;
                    return Ok(());
                }
            }
        }
    }
    fn value(&mut self, ty: Ty) -> std::result::Result<f64, String> {
        let t = self.tokens.get(self.next).ok_or_else(|| {
            format!(
                "line has only {} values, more expected (fewer values than declared)",
                self.tokens.len()
            )
        })?;
        self.next += 1;
        let v: f64 = t.parse().map_err(|_| format!("\"{t}\" is not a number"))?;
        if !ty.is_float() && v.fract() != 0.0 {
            return Err(format!("\"{t}\" is not an integer"));
        }
        Ok(v)
    }
    fn end(&mut self) -> std::result::Result<(), String> {
        if self.next != self.tokens.len() {
            return Err(format!(
                "line has {} values, expected {} (malformed line)",
                self.tokens.len(),
                self.next
            ));
        }
        Ok(())
    }
}

fn col(props: &[Prop], names: &[&str]) -> Option<usize> {
    props.iter().position(|p| matches!(p, Prop::Scalar(..)) && names.contains(&p.name()))
}

/// Reads a PLY mesh whose coordinates are in `unit` and returns it in metres.
///
/// Errors (never panics) on a malformed header, truncated body, non-finite
/// coordinates, face indices out of range, or an extent implausible for `unit`
/// (millimetres with a largest extent under 1 mm, or metres with one over 10 m).
pub fn read_ply(path: &Path, unit: LengthUnit) -> Result<Mesh> {
    let bytes = read_bytes(path)?;
    let h = parse_header(path, &bytes)?;
    let body = &bytes[h.body.min(bytes.len())..];
    let mut mesh = match h.format {
        PlyFormat::Ascii => {
            let text = std::str::from_utf8(body)
                .map_err(|_| IoError::parse(path, "ASCII PLY body is not text (corrupt file)"))?;
            let mut src = Ascii { lines: text.lines().peekable(), tokens: Vec::new(), next: 0 };
            read_body(path, &h, &mut src)?
        }
        PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
            let big = h.format == PlyFormat::BinaryBigEndian;
            let mut src = Binary { data: body, pos: 0, big };
            read_body(path, &h, &mut src)?
        }
    };
    // Plausibility of the declared unit, judged in file units.
    let (lo, hi) = mesh.bbox();
    let extent = (0..3).map(|k| (hi[k] - lo[k]) as f64).fold(0.0, f64::max);
    match unit {
        LengthUnit::Millimetre if extent < 1.0 => {
            return Err(IoError::invalid(
                path,
                format!(
                "implausible extent {extent} for millimetres (under 1 mm: is the file in metres?)"
            ),
            ))
        }
        LengthUnit::Metre if extent > 10.0 => {
            return Err(IoError::invalid(
                path,
                format!(
                "implausible extent {extent} for metres (over 10 m: is the file in millimetres?)"
            ),
            ))
        }
        _ => {}
    }
    let s = 1.0 / unit.per_metre();
    for v in &mut mesh.vertices {
        for c in v.iter_mut() {
            *c = (*c as f64 * s) as f32;
        }
    }
    if let (Some(name), Some(_)) = (&h.texture_file, &mesh.uvs) {
        let tex = path.parent().unwrap_or(Path::new(".")).join(name);
        mesh.texture = Some(read_rgb(&tex)?);
    }
    Ok(mesh)
}

fn read_body(path: &Path, h: &Header, src: &mut dyn Values) -> Result<Mesh> {
    let mut mesh = Mesh::default();
    let mut have_vertex = false;
    let mut n_vertices = 0usize;
    let mut raw_faces: Vec<(usize, Vec<f64>)> = Vec::new();
    for el in &h.elements {
        let err = |i: usize, msg: String| {
            IoError::parse(path, format!("element {} {i} of {}: {msg}", el.name, el.count))
        };
        let is_vertex = el.name == "vertex";
        let is_face = el.name == "face";
        let (mut xyz, mut nrm, mut rgb, mut uv) = (None, None, None, None);
        let mut color_float = false;
        let mut face_list = None;
        if is_vertex {
            if have_vertex {
                return Err(IoError::parse(path, "bad PLY header: two vertex elements"));
            }
            have_vertex = true;
            n_vertices = el.count;
            let c = |n: &[&str]| col(&el.props, n);
            xyz = match (c(&["x"]), c(&["y"]), c(&["z"])) {
                (Some(a), Some(b), Some(d)) => Some([a, b, d]),
                _ => return Err(IoError::parse(path, "bad PLY header: vertex lacks x, y or z")),
            };
            if let (Some(a), Some(b), Some(d)) = (c(&["nx"]), c(&["ny"]), c(&["nz"])) {
                nrm = Some([a, b, d]);
            }
            if let (Some(a), Some(b), Some(d)) = (c(&["red"]), c(&["green"]), c(&["blue"])) {
                color_float = [a, b, d]
                    .iter()
                    .any(|&i| matches!(el.props[i], Prop::Scalar(t, _) if t.is_float()));
                rgb = Some([a, b, d]);
            }
            if let (Some(a), Some(b)) = (c(&["texture_u", "s", "u"]), c(&["texture_v", "t", "v"])) {
                uv = Some([a, b]);
            }
            // Avoid huge allocations from a lying header: grow as data arrives.
            let cap = el.count.min(1 << 20);
            mesh.vertices.reserve(cap);
        }
        if is_face {
            face_list = el.props.iter().position(|p| {
                matches!(p, Prop::List(..))
                    && (p.name() == "vertex_indices" || p.name() == "vertex_index")
            });
            if face_list.is_none() {
                return Err(IoError::parse(
                    path,
                    "bad PLY header: face lacks a vertex_indices list",
                ));
            }
        }
        let mut vals = vec![0.0f64; el.props.len()];
        let mut nc = Vec::new();
        let mut cc = Vec::new();
        let mut uc = Vec::new();
        for i in 0..el.count {
            src.begin().map_err(|m| err(i, m))?;
            let mut list = Vec::new();
            for (pi, p) in el.props.iter().enumerate() {
                match p {
                    Prop::Scalar(t, _) => vals[pi] = src.value(*t).map_err(|m| err(i, m))?,
                    Prop::List(ct, it, _) => {
                        let n = src.value(*ct).map_err(|m| err(i, m))?;
                        if !(0.0..=1e6).contains(&n) {
                            return Err(err(
                                i,
                                format!("list length {n} is not plausible (corrupt data)"),
                            ));
                        }
                        let keep = face_list == Some(pi);
                        for _ in 0..n as usize {
                            let v = src.value(*it).map_err(|m| err(i, m))?;
                            if keep {
                                list.push(v);
                            }
                        }
                    }
                }
            }
            src.end().map_err(|m| err(i, m))?;
            if let Some([a, b, d]) = xyz {
                let p = [vals[a] as f32, vals[b] as f32, vals[d] as f32];
                if !p.iter().all(|c| c.is_finite()) {
                    return Err(err(i, "vertex coordinate is not finite (corrupt data)".into()));
                }
                mesh.vertices.push(p);
            }
            if let Some([a, b, d]) = nrm {
                nc.push([vals[a] as f32, vals[b] as f32, vals[d] as f32]);
            }
            if let Some(idx) = rgb {
                let conv = |v: f64| {
                    let v = if color_float { v * 255.0 } else { v };
                    if v.is_nan() {
                        0
                    } else {
                        v.round().clamp(0.0, 255.0) as u8
                    }
                };
                cc.push([conv(vals[idx[0]]), conv(vals[idx[1]]), conv(vals[idx[2]])]);
            }
            if let Some([a, b]) = uv {
                uc.push([vals[a] as f32, vals[b] as f32]);
            }
            if face_list.is_some() {
                raw_faces.push((i, list));
            }
        }
        if is_vertex {
            mesh.normals = nrm.map(|_| nc);
            mesh.colors = rgb.map(|_| cc);
            mesh.uvs = uv.map(|_| uc);
        }
    }
    if !have_vertex || mesh.vertices.is_empty() {
        return Err(IoError::invalid(path, "PLY has no vertices"));
    }
    for (i, list) in raw_faces {
        if list.len() < 3 {
            return Err(IoError::invalid(
                path,
                format!("face {i}: has {} vertices, expected at least 3", list.len()),
            ));
        }
        let mut idx = Vec::with_capacity(list.len());
        for v in list {
            if v < 0.0 || v >= n_vertices as f64 {
                return Err(IoError::invalid(
                    path,
                    format!("face {i}: vertex index {v} out of range ({n_vertices} vertices)"),
                ));
            }
            idx.push(v as u32);
        }
        for k in 1..idx.len() - 1 {
            mesh.faces.push([idx[0], idx[k], idx[k + 1]]);
        }
    }
    Ok(mesh)
}

/// Writes a binary little-endian PLY with coordinates in `unit` (atomically).
/// Colours, normals and UVs are written when present; a texture is written next to
/// the PLY as `<stem>_texture.png` and named by a `comment TextureFile` line.
pub fn write_ply(path: &Path, mesh: &Mesh, unit: LengthUnit) -> Result<()> {
    write_ply_with(path, mesh, unit, PlyFormat::BinaryLittleEndian)
}

/// Like [`write_ply`] with a chosen body encoding.
pub fn write_ply_with(path: &Path, mesh: &Mesh, unit: LengthUnit, format: PlyFormat) -> Result<()> {
    let n = mesh.vertices.len();
    let check = |len: Option<usize>, what: &str| match len {
        Some(l) if l != n => Err(IoError::invalid(
            path,
            format!("mesh has {l} {what} for {n} vertices (size mismatch)"),
        )),
        _ => Ok(()),
    };
    check(mesh.normals.as_ref().map(Vec::len), "normals")?;
    check(mesh.colors.as_ref().map(Vec::len), "colours")?;
    check(mesh.uvs.as_ref().map(Vec::len), "uvs")?;
    if let Some(f) = mesh.faces.iter().find(|f| f.iter().any(|&i| i as usize >= n)) {
        return Err(IoError::invalid(
            path,
            format!("face {f:?}: vertex index out of range ({n} vertices)"),
        ));
    }
    if !mesh.vertices.iter().flatten().all(|c| c.is_finite()) {
        return Err(IoError::invalid(path, "refusing to write a non-finite vertex"));
    }
    let scale = unit.per_metre();
    let mut head = String::from("ply\n");
    head.push_str(match format {
        PlyFormat::Ascii => "format ascii 1.0\n",
        PlyFormat::BinaryLittleEndian => "format binary_little_endian 1.0\n",
        PlyFormat::BinaryBigEndian => "format binary_big_endian 1.0\n",
    });
    head.push_str(&format!(
        "comment written by dkspose rgbd-io, unit {}\n",
        if unit == LengthUnit::Metre { "m" } else { "mm" }
    ));
    if let (Some(tex), Some(_)) = (&mesh.texture, &mesh.uvs) {
        let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let name = format!("{stem}_texture.png");
        write_rgb_png(&path.parent().unwrap_or(Path::new(".")).join(&name), tex)?;
        head.push_str(&format!("comment TextureFile {name}\n"));
    }
    head.push_str(&format!(
        "element vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
    ));
    if mesh.normals.is_some() {
        head.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if mesh.colors.is_some() {
        head.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    if mesh.uvs.is_some() {
        head.push_str("property float texture_u\nproperty float texture_v\n");
    }
    head.push_str(&format!(
        "element face {}\nproperty list uchar uint vertex_indices\nend_header\n",
        mesh.faces.len()
    ));
    let mut out = head.into_bytes();
    let big = format == PlyFormat::BinaryBigEndian;
    let f32b = |out: &mut Vec<u8>, v: f32| {
        out.extend_from_slice(&if big { v.to_be_bytes() } else { v.to_le_bytes() })
    };
    for i in 0..n {
        let p = mesh.vertices[i];
        let xyz = [p[0] as f64 * scale, p[1] as f64 * scale, p[2] as f64 * scale];
        if format == PlyFormat::Ascii {
            let mut line = format!("{:?} {:?} {:?}", xyz[0], xyz[1], xyz[2]);
            if let Some(nm) = &mesh.normals {
                line.push_str(&format!(" {:?} {:?} {:?}", nm[i][0], nm[i][1], nm[i][2]));
            }
            if let Some(c) = &mesh.colors {
                line.push_str(&format!(" {} {} {}", c[i][0], c[i][1], c[i][2]));
            }
            if let Some(uv) = &mesh.uvs {
                line.push_str(&format!(" {:?} {:?}", uv[i][0], uv[i][1]));
            }
            line.push('\n');
            out.extend_from_slice(line.as_bytes());
        } else {
            for c in xyz {
                f32b(&mut out, c as f32);
            }
            if let Some(nm) = &mesh.normals {
                nm[i].iter().for_each(|&c| f32b(&mut out, c));
            }
            if let Some(c) = &mesh.colors {
                out.extend_from_slice(&c[i]);
            }
            if let Some(uv) = &mesh.uvs {
                uv[i].iter().for_each(|&c| f32b(&mut out, c));
            }
        }
    }
    for f in &mesh.faces {
        if format == PlyFormat::Ascii {
            out.extend_from_slice(format!("3 {} {} {}\n", f[0], f[1], f[2]).as_bytes());
        } else {
            out.push(3);
            for &i in f {
                out.extend_from_slice(&if big { i.to_be_bytes() } else { i.to_le_bytes() });
            }
        }
    }
    atomic_write(path, &out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str, bytes: &[u8]) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("rgbd-io-ply-unit-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn ascii_with_extra_elements_doubles_and_st_uvs() {
        let text = "ply\r\nformat ascii 1.0\r\ncomment hello\r\nelement vertex 4\r\nproperty double x\r\nproperty double y\r\nproperty double z\r\nproperty float s\r\nproperty float t\r\nproperty uchar alpha\r\nelement face 1\r\nproperty list int uint vertex_index\r\nproperty uchar flags\r\nelement edge 1\r\nproperty int vertex1\r\nproperty int vertex2\r\nend_header\r\n0 0 0 0 0 1\r\n1000 0 0 1 0 2\r\n1000 2000 0 1 1 3\r\n0 2000 0 0 1 4\r\n4 0 1 2 3 9\r\n0 1\r\n";
        let p = tmp("a.ply", text.as_bytes());
        let m = read_ply(&p, LengthUnit::Millimetre).unwrap();
        assert_eq!(m.vertices[2], [1.0, 2.0, 0.0]);
        assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
        assert_eq!(m.uvs.unwrap()[1], [1.0, 0.0]);
        assert!(m.colors.is_none() && m.normals.is_none());
    }

    #[test]
    fn float_colours_scale_to_bytes() {
        let text = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty float red\nproperty float green\nproperty float blue\nend_header\n0.5 0 0 1.0 0.5 0\n";
        let p = tmp("c.ply", text.as_bytes());
        let m = read_ply(&p, LengthUnit::Metre).unwrap();
        assert_eq!(m.colors.unwrap()[0], [255, 128, 0]);
    }
}
