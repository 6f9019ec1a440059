//! A reader of MATLAB MAT-files, level 5 (the `-meta.mat` files of YCB-Video).
//!
//! Supported: little- and big-endian files, uncompressed and `miCOMPRESSED` (zlib)
//! elements, the small-element tag form, and numeric arrays of every class
//! (`double`, `single`, `int8` … `uint64`, `logical`, and `char` as code units),
//! real or complex. Cells, structs, objects and sparse matrices are listed with
//! their class but carry no values. Values are converted to `f64` and kept in
//! MATLAB's **column-major** order: element `(i0, i1, i2, …)` of an array with
//! dims `(d0, d1, d2, …)` is `real[i0 + d0·(i1 + d1·i2 …)]` (see [`MatArray::at`]).
//!
//! No input bytes make this reader panic: truncated data, bad tags, size overflows,
//! decompression failures and oversized claims are all [`IoError::Parse`] errors
//! naming the file, the variable (when known) and the byte offset.

use std::io::Read;
use std::path::{Path, PathBuf};

use crate::{read_bytes, IoError, Result};

/// Largest decompressed size accepted for one `miCOMPRESSED` element (bytes).
const MAX_INFLATED: u64 = 1 << 30;
/// Largest number of dimensions accepted for one array.
const MAX_DIMS: usize = 32;

/// MATLAB array class (`mxCLASS`) of a variable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatClass {
    Double,
    Single,
    Int8,
    UInt8,
    Int16,
    UInt16,
    Int32,
    UInt32,
    Int64,
    UInt64,
    /// Character array; values are the UTF-16 code units.
    Char,
    Cell,
    Struct,
    Object,
    Sparse,
    /// Any other class number.
    Other(u8),
}

impl MatClass {
    fn from_code(c: u8) -> MatClass {
        match c {
            1 => MatClass::Cell,
            2 => MatClass::Struct,
            3 => MatClass::Object,
            4 => MatClass::Char,
            5 => MatClass::Sparse,
            6 => MatClass::Double,
            7 => MatClass::Single,
            8 => MatClass::Int8,
            9 => MatClass::UInt8,
            10 => MatClass::Int16,
            11 => MatClass::UInt16,
            12 => MatClass::Int32,
            13 => MatClass::UInt32,
            14 => MatClass::Int64,
            15 => MatClass::UInt64,
            c => MatClass::Other(c),
        }
    }

    /// True for classes whose values this reader decodes (numeric and char).
    pub fn is_numeric(self) -> bool {
        !matches!(
            self,
            MatClass::Cell
                | MatClass::Struct
                | MatClass::Object
                | MatClass::Sparse
                | MatClass::Other(_)
        )
    }
}

/// One named variable of a MAT-file.
#[derive(Debug, Clone, PartialEq)]
pub struct MatArray {
    /// Variable name.
    pub name: String,
    pub class: MatClass,
    /// The `logical` flag of the array.
    pub logical: bool,
    /// Dimensions as stored (at least 2, MATLAB style: a scalar is `[1, 1]`).
    pub dims: Vec<usize>,
    /// Real parts, column-major, `dims.iter().product()` values (empty for
    /// non-numeric classes).
    pub real: Vec<f64>,
    /// Imaginary parts (same layout as `real`) of complex arrays.
    pub imag: Option<Vec<f64>>,
}

impl MatArray {
    /// Number of elements (product of `dims`).
    pub fn numel(&self) -> usize {
        self.dims.iter().product()
    }

    /// Value at a multi-index (column-major), `None` when out of range or of a
    /// different rank. Trailing singleton dimensions may be omitted or added.
    pub fn at(&self, idx: &[usize]) -> Option<f64> {
        let mut off = 0usize;
        let mut stride = 1usize;
        let n = idx.len().max(self.dims.len());
        for k in 0..n {
            let i = idx.get(k).copied().unwrap_or(0);
            let d = self.dims.get(k).copied().unwrap_or(1);
            if i >= d {
                return None;
            }
            off = off.checked_add(i.checked_mul(stride)?)?;
            stride = stride.checked_mul(d)?;
        }
        self.real.get(off).copied()
    }
}

/// A parsed MAT-file: its header text and variables in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct MatFile {
    path: PathBuf,
    /// The 116-byte descriptive text of the header, trimmed.
    pub header_text: String,
    /// Variables in file order.
    pub arrays: Vec<MatArray>,
}

impl MatFile {
    /// The file this was read from (used in error messages).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The variable called `name`, if any.
    pub fn get(&self, name: &str) -> Option<&MatArray> {
        self.arrays.iter().find(|a| a.name == name)
    }

    /// Variable names in file order.
    pub fn names(&self) -> Vec<&str> {
        self.arrays.iter().map(|a| a.name.as_str()).collect()
    }

    /// The numeric, real variable `name`, or an error naming the file, the variable
    /// and what the file holds instead.
    pub fn numeric(&self, name: &str) -> Result<&MatArray> {
        let a = self.get(name).ok_or_else(|| {
            IoError::invalid(
                &self.path,
                format!("variable '{name}' is missing (the file has: {})", self.names().join(", ")),
            )
        })?;
        if !a.class.is_numeric() {
            return Err(IoError::invalid(
                &self.path,
                format!("variable '{name}' is a {:?} array, expected a numeric array", a.class),
            ));
        }
        if a.imag.is_some() {
            return Err(IoError::invalid(
                &self.path,
                format!("variable '{name}' is complex, expected real values"),
            ));
        }
        Ok(a)
    }
}

/// Reads a MAT v5 file. See the module documentation for what is decoded.
pub fn read_mat(path: &Path) -> Result<MatFile> {
    let bytes = read_bytes(path)?;
    parse_mat(path, &bytes)
}

/// Parses MAT v5 bytes; `path` only names the source in errors.
pub fn parse_mat(path: &Path, bytes: &[u8]) -> Result<MatFile> {
    if bytes.len() < 128 {
        return Err(IoError::parse(
            path,
            format!("truncated MAT-file: {} bytes, the v5 header alone is 128", bytes.len()),
        ));
    }
    if bytes.starts_with(b"\x89HDF") || bytes[..128].windows(4).any(|w| w == b"HDF\r") {
        return Err(IoError::parse(path, "MAT v7.3 (HDF5) files are not supported, only v5"));
    }
    if !bytes.starts_with(b"MATLAB 5.0 MAT-file") {
        return Err(IoError::parse(
            path,
            "not a MAT v5 file (wrong magic: the header must start with \"MATLAB 5.0 MAT-file\")",
        ));
    }
    let big = match &bytes[126..128] {
        b"IM" => false,
        b"MI" => true,
        other => {
            return Err(IoError::parse(
                path,
                format!("bad endian indicator {other:?} at byte 126, expected \"IM\" or \"MI\""),
            ))
        }
    };
    let header_text =
        String::from_utf8_lossy(&bytes[..116]).trim_end_matches([' ', '\0']).to_string();
    let mut arrays = Vec::new();
    let mut r = Reader { path, buf: bytes, pos: 128, big, base: 0 };
    while r.pos < bytes.len() {
        // Trailing zero padding after the last element is tolerated.
        if bytes[r.pos..].iter().all(|&b| b == 0) && bytes.len() - r.pos < 8 {
            break;
        }
        let (ty, n, data_start) = r.tag("top-level element")?;
        match ty {
            MI_COMPRESSED => {
                let end = r.span(data_start, n, "compressed element")?;
                let raw = inflate(path, &bytes[data_start..end], data_start)?;
                let mut sub = Reader { path, buf: &raw, pos: 0, big, base: data_start };
                let (sty, sn, sstart) = sub.tag("decompressed element")?;
                if sty != MI_MATRIX {
                    return Err(sub.err(
                        sstart,
                        format!("compressed element holds data type {sty}, expected miMATRIX (14)"),
                    ));
                }
                let send = sub.span(sstart, sn, "decompressed miMATRIX")?;
                if let Some(a) = parse_matrix(&sub, sstart, send)? {
                    arrays.push(a);
                }
                r.pos = end;
            }
            MI_MATRIX => {
                let end = r.span(data_start, n, "miMATRIX element")?;
                if let Some(a) = parse_matrix(&r, data_start, end)? {
                    arrays.push(a);
                }
                r.pos = pad8(end).min(bytes.len());
            }
            _ => {
                // Any other top-level element is skipped.
                let end = r.span(data_start, n, "element")?;
                r.pos = pad8(end).min(bytes.len());
            }
        }
    }
    Ok(MatFile { path: path.to_path_buf(), header_text, arrays })
}

const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;
const MI_UTF8: u32 = 16;
const MI_UTF16: u32 = 17;
const MI_UTF32: u32 = 18;

fn pad8(x: usize) -> usize {
    x.saturating_add(7) / 8 * 8
}

fn inflate(path: &Path, data: &[u8], at: usize) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let dec = flate2::read::ZlibDecoder::new(data);
    dec.take(MAX_INFLATED + 1).read_to_end(&mut out).map_err(|e| {
        IoError::parse(path, format!("byte {at}: corrupt compressed (zlib) element: {e}"))
    })?;
    if out.len() as u64 > MAX_INFLATED {
        return Err(IoError::parse(
            path,
            format!("byte {at}: compressed element inflates to more than {MAX_INFLATED} bytes"),
        ));
    }
    Ok(out)
}

struct Reader<'a> {
    path: &'a Path,
    buf: &'a [u8],
    pos: usize,
    big: bool,
    /// File offset of `buf[0]` (for messages; inside a compressed element this is
    /// the offset of its compressed data).
    base: usize,
}

impl<'a> Reader<'a> {
    fn err(&self, at: usize, msg: impl std::fmt::Display) -> IoError {
        let loc = if self.base == 0 {
            format!("byte {at}")
        } else {
            format!("byte {at} of the compressed element at byte {}", self.base)
        };
        IoError::parse(self.path, format!("{loc}: {msg}"))
    }

    fn u32_at(&self, at: usize) -> Option<u32> {
        let b: [u8; 4] = self.buf.get(at..at.checked_add(4)?)?.try_into().ok()?;
        Some(if self.big { u32::from_be_bytes(b) } else { u32::from_le_bytes(b) })
    }

    /// Reads a tag at `self.pos`, advancing past it; returns (type, byte count,
    /// data start). Small-element tags put the data in the tag's second word.
    fn tag(&mut self, what: &str) -> Result<(u32, usize, usize)> {
        self.tag_small(what).map(|(t, n, s, _)| (t, n, s))
    }

    /// Like [`tag`](Self::tag), also telling whether it was a small-element tag.
    fn tag_small(&mut self, what: &str) -> Result<(u32, usize, usize, bool)> {
        let at = self.pos;
        let w0 = self
            .u32_at(at)
            .ok_or_else(|| self.err(at, format!("truncated {what}: no room for a data tag")))?;
        if w0 >> 16 != 0 {
            let ty = w0 & 0xffff;
            let n = (w0 >> 16) as usize;
            if n > 4 {
                return Err(self.err(at, format!("{what}: small element claims {n} bytes (max 4)")));
            }
            if at + 8 > self.buf.len() {
                return Err(self.err(at, format!("truncated {what}: small element cut short")));
            }
            self.pos = at + 8;
            return Ok((ty, n, at + 4, true));
        }
        let n = self
            .u32_at(at + 4)
            .ok_or_else(|| self.err(at, format!("truncated {what}: data tag cut short")))?;
        self.pos = at + 8;
        Ok((w0, n as usize, at + 8, false))
    }

    /// End of `n` bytes starting at `start`, checked against the buffer.
    fn span(&self, start: usize, n: usize, what: &str) -> Result<usize> {
        match start.checked_add(n) {
            Some(end) if end <= self.buf.len() => Ok(end),
            _ => Err(self.err(
                start,
                format!(
                    "truncated {what}: claims {n} bytes but only {} remain",
                    self.buf.len().saturating_sub(start)
                ),
            )),
        }
    }

    /// Reads one sub-element inside `[.., end)`: returns (type, data slice) and moves
    /// `pos` past its padding.
    fn sub(&mut self, end: usize, what: &str) -> Result<(u32, &'a [u8])> {
        if self.pos >= end {
            return Err(self.err(self.pos, format!("miMATRIX ends before its {what}")));
        }
        let (ty, n, start, small) = self.tag_small(what)?;
        let stop = start.checked_add(n).filter(|&e| e <= end).ok_or_else(|| {
            self.err(start, format!("truncated {what}: claims {n} bytes, beyond its miMATRIX"))
        })?;
        let buf: &'a [u8] = self.buf;
        let data = &buf[start..stop];
        if !small {
            self.pos = pad8(stop);
        }
        Ok((ty, data))
    }

    fn numbers(&self, ty: u32, data: &[u8], at: usize, what: &str) -> Result<Vec<f64>> {
        let big = self.big;
        macro_rules! conv {
            ($t:ty, $n:expr) => {{
                if data.len() % $n != 0 {
                    return Err(self.err(
                        at,
                        format!("{what}: {} bytes is not a multiple of {}", data.len(), $n),
                    ));
                }
                data.chunks_exact($n)
                    .map(|c| {
                        let mut b = [0u8; $n];
                        b.copy_from_slice(c);
                        (if big { <$t>::from_be_bytes(b) } else { <$t>::from_le_bytes(b) }) as f64
                    })
                    .collect()
            }};
        }
        Ok(match ty {
            MI_INT8 => data.iter().map(|&b| b as i8 as f64).collect(),
            MI_UINT8 | MI_UTF8 => data.iter().map(|&b| b as f64).collect(),
            MI_INT16 => conv!(i16, 2),
            MI_UINT16 | MI_UTF16 => conv!(u16, 2),
            MI_INT32 => conv!(i32, 4),
            MI_UINT32 | MI_UTF32 => conv!(u32, 4),
            MI_SINGLE => conv!(f32, 4),
            MI_DOUBLE => conv!(f64, 8),
            MI_INT64 => conv!(i64, 8),
            MI_UINT64 => conv!(u64, 8),
            t => return Err(self.err(at, format!("{what}: unknown numeric data type {t}"))),
        })
    }
}

/// Parses the body `[start, end)` of an miMATRIX element. Returns `None` for an
/// element without a name (never produced by MATLAB at top level).
fn parse_matrix(outer: &Reader<'_>, start: usize, end: usize) -> Result<Option<MatArray>> {
    let mut r =
        Reader { path: outer.path, buf: outer.buf, pos: start, big: outer.big, base: outer.base };
    if start == end {
        // An empty miMATRIX (allowed by the format): no variable.
        return Ok(None);
    }
    let at = r.pos;
    let (ty, flags) = r.sub(end, "array flags")?;
    if ty != MI_UINT32 || flags.len() < 8 {
        return Err(r.err(
            at,
            format!("array flags: type {ty} with {} bytes, expected miUINT32 × 2", flags.len()),
        ));
    }
    let f0 = if r.big {
        u32::from_be_bytes([flags[0], flags[1], flags[2], flags[3]])
    } else {
        u32::from_le_bytes([flags[0], flags[1], flags[2], flags[3]])
    };
    let class = MatClass::from_code((f0 & 0xff) as u8);
    let complex = f0 & 0x0800 != 0;
    let logical = f0 & 0x0200 != 0;

    let at = r.pos;
    let (ty, dd) = r.sub(end, "dimensions")?;
    if ty != MI_INT32 {
        return Err(r.err(at, format!("dimensions: data type {ty}, expected miINT32 (5)")));
    }
    let dvals = r.numbers(ty, dd, at, "dimensions")?;
    if dvals.len() < 2 || dvals.len() > MAX_DIMS {
        return Err(r.err(at, format!("{} dimensions, expected 2 to {MAX_DIMS}", dvals.len())));
    }
    let mut dims = Vec::with_capacity(dvals.len());
    for d in &dvals {
        if *d < 0.0 {
            return Err(r.err(at, format!("negative dimension {d}")));
        }
        dims.push(*d as usize);
    }
    let at = r.pos;
    let (ty, nm) = r.sub(end, "array name")?;
    if ty != MI_INT8 && ty != MI_UINT8 && ty != MI_UTF8 {
        return Err(r.err(at, format!("array name: data type {ty}, expected miINT8")));
    }
    let name = std::str::from_utf8(nm)
        .map_err(|_| r.err(at, "array name is not valid UTF-8"))?
        .trim_end_matches('\0')
        .to_string();
    let mut arr = MatArray { name, class, logical, dims, real: Vec::new(), imag: None };
    if !class.is_numeric() {
        return Ok(Some(arr));
    }
    let numel = arr.dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or_else(|| {
        r.err(at, format!("variable '{}': dimensions {:?} overflow", arr.name, arr.dims))
    })?;
    let ctx = format!("variable '{}' real part", arr.name);
    let at = r.pos;
    arr.real = if numel == 0 && r.pos >= end {
        Vec::new()
    } else {
        let (ty, data) = r.sub(end, &ctx)?;
        r.numbers(ty, data, at, &ctx)?
    };
    if arr.real.len() != numel {
        return Err(r.err(
            at,
            format!(
                "variable '{}': {} values for dimensions {:?} ({numel} expected)",
                arr.name,
                arr.real.len(),
                arr.dims
            ),
        ));
    }
    if complex {
        let ctx = format!("variable '{}' imaginary part", arr.name);
        let at = r.pos;
        let (ty, data) = r.sub(end, &ctx)?;
        let im = r.numbers(ty, data, at, &ctx)?;
        if im.len() != numel {
            return Err(r.err(at, format!("{ctx}: {} values, {numel} expected", im.len())));
        }
        arr.imag = Some(im);
    }
    Ok(Some(arr))
}

/// Writes a minimal little-endian MAT v5 file of real `double` arrays (column-major
/// `values`, uncompressed unless `compress`). For tests, fixtures and fuzz seeds.
pub fn mat_v5_bytes(arrays: &[(&str, &[usize], &[f64])], compress: bool) -> Vec<u8> {
    let mut out = Vec::new();
    let mut hdr = b"MATLAB 5.0 MAT-file, written by rgbd-io".to_vec();
    hdr.resize(116, b' ');
    out.extend_from_slice(&hdr);
    out.extend_from_slice(&[0u8; 8]);
    out.extend_from_slice(&0x0100u16.to_le_bytes());
    out.extend_from_slice(b"IM");
    for (name, dims, vals) in arrays {
        let mut body = Vec::new();
        let mut put = |ty: u32, data: &[u8]| {
            body.extend_from_slice(&ty.to_le_bytes());
            body.extend_from_slice(&(data.len() as u32).to_le_bytes());
            body.extend_from_slice(data);
            while body.len() % 8 != 0 {
                body.push(0);
            }
        };
        let mut flags = 6u32.to_le_bytes().to_vec();
        flags.extend_from_slice(&0u32.to_le_bytes());
        put(MI_UINT32, &flags);
        let d: Vec<u8> = dims.iter().flat_map(|&x| (x as i32).to_le_bytes()).collect();
        put(MI_INT32, &d);
        put(MI_INT8, name.as_bytes());
        let v: Vec<u8> = vals.iter().flat_map(|x| x.to_le_bytes()).collect();
        put(MI_DOUBLE, &v);
        let mut elem = MI_MATRIX.to_le_bytes().to_vec();
        elem.extend_from_slice(&(body.len() as u32).to_le_bytes());
        elem.extend_from_slice(&body);
        if compress {
            use std::io::Write;
            let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
            // Writing to a Vec cannot fail.
            let _ = z.write_all(&elem);
            let zb = z.finish().unwrap_or_default();
            out.extend_from_slice(&MI_COMPRESSED.to_le_bytes());
            out.extend_from_slice(&(zb.len() as u32).to_le_bytes());
            out.extend_from_slice(&zb);
        } else {
            out.extend_from_slice(&elem);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_written_arrays_column_major() {
        let vals: Vec<f64> = (0..24).map(|i| i as f64 * 0.5 - 3.0).collect();
        for compress in [false, true] {
            let b = mat_v5_bytes(&[("a", &[2, 3, 4], &vals), ("s", &[1, 1], &[7.25])], compress);
            let m = parse_mat(Path::new("x.mat"), &b).unwrap();
            assert_eq!(m.names(), vec!["a", "s"]);
            let a = m.numeric("a").unwrap();
            assert_eq!(a.dims, vec![2, 3, 4]);
            assert_eq!(a.real, vals);
            // (1, 2, 3) → 1 + 2·(2 + 3·3) = 23
            assert_eq!(a.at(&[1, 2, 3]), Some(vals[23]));
            assert_eq!(a.at(&[2, 0, 0]), None);
            assert_eq!(m.numeric("s").unwrap().at(&[0, 0]), Some(7.25));
            assert!(m.numeric("zz").unwrap_err().to_string().contains("'zz' is missing"));
        }
    }

    #[test]
    fn every_truncation_is_an_error_not_a_panic() {
        let vals: Vec<f64> = (0..6).map(f64::from).collect();
        for compress in [false, true] {
            let b = mat_v5_bytes(&[("abc", &[2, 3], &vals)], compress);
            for n in 0..b.len() {
                let r = parse_mat(Path::new("t.mat"), &b[..n]);
                // Cutting exactly at the end of the header leaves a valid empty file.
                if n == 128 {
                    assert!(r.unwrap().arrays.is_empty());
                } else {
                    assert!(r.is_err(), "cut at {n} of {} parsed", b.len());
                }
            }
        }
    }
}
