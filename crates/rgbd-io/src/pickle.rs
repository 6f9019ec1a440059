//! A small reader of Python pickles (protocols 2–4) holding plain values and NumPy
//! arrays — what FFB6D's LineMOD renders and fused frames (`renders/<cls>/N.pkl`,
//! `fuse/<cls>/N.pkl`, written by raster_triangle with `pickle.dump`) contain. It
//! builds values only: no Python code runs, and an unknown global is kept as a name,
//! so a hostile file can at worst fail to parse.

use std::collections::HashMap;
use std::path::Path;

use crate::{IoError, Result};

/// A NumPy array: element type, shape (C order) and raw little-endian bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// NumPy's type string without byte order, e.g. `f8`, `f4`, `u1`, `u2`, `i8`.
    pub dtype: String,
    /// Dimensions.
    pub shape: Vec<usize>,
    /// The data, C order, little-endian.
    pub data: Vec<u8>,
}

impl NdArray {
    fn elem_size(&self) -> usize {
        self.dtype.get(1..).and_then(|d| d.parse().ok()).unwrap_or(0)
    }

    /// The values as f64 (any float, integer or unsigned element type); `None` for
    /// other types.
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        let sz = self.elem_size();
        if sz == 0 || !self.data.len().is_multiple_of(sz) {
            return None;
        }
        let kind = *self.dtype.as_bytes().first()?;
        let conv = |c: &[u8]| -> Option<f64> {
            Some(match (kind, sz) {
                (b'f', 8) => f64::from_le_bytes(c.try_into().ok()?),
                (b'f', 4) => f32::from_le_bytes(c.try_into().ok()?) as f64,
                (b'u', 1) => c[0] as f64,
                (b'b', 1) => c[0] as f64,
                (b'u', 2) => u16::from_le_bytes(c.try_into().ok()?) as f64,
                (b'u', 4) => u32::from_le_bytes(c.try_into().ok()?) as f64,
                (b'i', 1) => c[0] as i8 as f64,
                (b'i', 2) => i16::from_le_bytes(c.try_into().ok()?) as f64,
                (b'i', 4) => i32::from_le_bytes(c.try_into().ok()?) as f64,
                (b'i', 8) => i64::from_le_bytes(c.try_into().ok()?) as f64,
                (b'u', 8) => u64::from_le_bytes(c.try_into().ok()?) as f64,
                _ => return None,
            })
        };
        self.data.chunks_exact(sz).map(conv).collect()
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).unwrap_or(usize::MAX)
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A value of the pickle.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// `True` / `False`.
    Bool(bool),
    /// An integer that fits i64.
    Int(i64),
    /// A float.
    Float(f64),
    /// A `str`.
    Str(String),
    /// A `bytes` object.
    Bytes(Vec<u8>),
    /// A tuple.
    Tuple(Vec<Value>),
    /// A list.
    List(Vec<Value>),
    /// A dict, in insertion order.
    Dict(Vec<(Value, Value)>),
    /// A NumPy array.
    Array(NdArray),
    /// A NumPy dtype (its type string, e.g. `f8`, and byte order `<`, `>`, `|`, `=`).
    Dtype(String, char),
    /// A global (class or function) by module and name, not resolved.
    Global(String, String),
    /// Any other object: a callable applied to arguments, then its `__setstate__`.
    Object(Box<Value>, Box<Value>, Option<Box<Value>>),
}

impl Value {
    /// The entry of a dict with a `str` key.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => {
                items.iter().find(|(k, _)| matches!(k, Value::Str(s) if s == key)).map(|(_, v)| v)
            }
            _ => None,
        }
    }
}

fn bad(path: &Path, msg: impl Into<String>) -> IoError {
    IoError::parse(path, msg)
}

fn is_numpy(module: &str) -> bool {
    module == "numpy" || module.starts_with("numpy.")
}

/// Applies `callable` to `args` where the result is a known value.
fn reduce(path: &Path, callable: Value, args: Value) -> Result<Value> {
    let Value::Tuple(a) = &args else {
        return Ok(Value::Object(Box::new(callable), Box::new(args), None));
    };
    match &callable {
        Value::Global(m, n) if is_numpy(m) && n == "_reconstruct" => {
            Ok(Value::Array(NdArray { dtype: String::new(), shape: Vec::new(), data: Vec::new() }))
        }
        Value::Global(m, n) if is_numpy(m) && n == "dtype" => match a.first() {
            Some(Value::Str(t)) => Ok(Value::Dtype(t.clone(), '|')),
            _ => Err(bad(path, "numpy.dtype without a type string")),
        },
        // Protocol 2 writes bytes as _codecs.encode(str, 'latin1').
        Value::Global(m, n) if m == "_codecs" && n == "encode" => match a.as_slice() {
            [Value::Str(s), Value::Str(enc)] if enc == "latin1" || enc == "latin-1" => s
                .chars()
                .map(|c| u8::try_from(c as u32).map_err(|_| bad(path, "non-latin1 bytes")))
                .collect::<Result<Vec<u8>>>()
                .map(Value::Bytes),
            [Value::Str(s)] => Ok(Value::Bytes(s.as_bytes().to_vec())),
            _ => Err(bad(path, "_codecs.encode with unexpected arguments")),
        },
        Value::Global(m, n) if m == "builtins" && n == "bytearray" => match a.as_slice() {
            [Value::Bytes(b)] => Ok(Value::Bytes(b.clone())),
            _ => Ok(Value::Bytes(Vec::new())),
        },
        _ => Ok(Value::Object(Box::new(callable), Box::new(args), None)),
    }
}

/// `obj.__setstate__(state)` for the objects this reader knows.
fn build(path: &Path, obj: Value, state: Value) -> Result<Value> {
    match (obj, state) {
        (Value::Array(_), Value::Tuple(st)) => {
            // (version, shape, dtype, is_fortran, data)
            let [_, Value::Tuple(shape), Value::Dtype(dtype, order), Value::Bool(fortran), data] =
                st.as_slice()
            else {
                return Err(bad(
                    path,
                    "numpy array state is not (version, shape, dtype, fortran, data)",
                ));
            };
            if *fortran {
                return Err(bad(path, "Fortran-ordered numpy arrays are not supported"));
            }
            if *order == '>' {
                return Err(bad(path, "big-endian numpy arrays are not supported"));
            }
            let shape = shape
                .iter()
                .map(|d| match d {
                    Value::Int(v) if *v >= 0 => Ok(*v as usize),
                    _ => Err(bad(path, "bad numpy shape")),
                })
                .collect::<Result<Vec<_>>>()?;
            let data = match data {
                Value::Bytes(b) => b.clone(),
                _ => {
                    return Err(bad(
                        path,
                        "numpy array data is not bytes (object arrays are not supported)",
                    ))
                }
            };
            let arr = NdArray { dtype: dtype.clone(), shape, data };
            let sz = arr.elem_size();
            if sz == 0 || arr.len().checked_mul(sz) != Some(arr.data.len()) {
                return Err(bad(
                    path,
                    format!(
                        "numpy array {:?} of {} has {} bytes",
                        arr.shape,
                        arr.dtype,
                        arr.data.len()
                    ),
                ));
            }
            Ok(Value::Array(arr))
        }
        (Value::Dtype(t, _), Value::Tuple(st)) => {
            let order = match st.get(1) {
                Some(Value::Str(o)) => o.chars().next().unwrap_or('|'),
                _ => '|',
            };
            Ok(Value::Dtype(t, order))
        }
        (Value::Object(c, a, _), s) => Ok(Value::Object(c, a, Some(Box::new(s)))),
        (o, _) => Ok(o),
    }
}

/// Parses pickle bytes (protocols 2–4; `path` names the source in errors).
pub fn parse(path: &Path, b: &[u8]) -> Result<Value> {
    let mut stack: Vec<Value> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();
    let mut i = 0usize;
    let take = |i: &mut usize, n: usize| -> Result<&[u8]> {
        let s = b.get(*i..*i + n).ok_or_else(|| bad(path, "truncated pickle"))?;
        *i += n;
        Ok(s)
    };
    let u32le = |s: &[u8]| u32::from_le_bytes([s[0], s[1], s[2], s[3]]);
    let pop =
        |stack: &mut Vec<Value>| stack.pop().ok_or_else(|| bad(path, "pickle stack underflow"));
    let pop_mark = |stack: &mut Vec<Value>, marks: &mut Vec<usize>| -> Result<Vec<Value>> {
        let m = marks.pop().ok_or_else(|| bad(path, "pickle MARK missing"))?;
        if m > stack.len() {
            return Err(bad(path, "pickle MARK beyond the stack"));
        }
        Ok(stack.split_off(m))
    };
    let text = |s: &[u8]| {
        String::from_utf8(s.to_vec()).map_err(|_| bad(path, "invalid UTF-8 in a pickle string"))
    };
    loop {
        let op = *take(&mut i, 1)?.first().ok_or_else(|| bad(path, "truncated pickle"))?;
        match op {
            0x80 => {
                let p = take(&mut i, 1)?[0];
                if !(2..=4).contains(&p) {
                    return Err(bad(
                        path,
                        format!("pickle protocol {p}: only 2–4 are read (re-save with protocol=4)"),
                    ));
                }
            }
            0x95 => {
                take(&mut i, 8)?;
            }
            b'.' => return pop(&mut stack),
            b'(' => marks.push(stack.len()),
            b'}' => stack.push(Value::Dict(Vec::new())),
            b']' => stack.push(Value::List(Vec::new())),
            b')' => stack.push(Value::Tuple(Vec::new())),
            b't' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                stack.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(bad(path, "pickle stack underflow"));
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Value::Tuple(items));
            }
            b'a' => {
                let v = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::List(l)) => l.push(v),
                    _ => return Err(bad(path, "APPEND to a non-list")),
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                match stack.last_mut() {
                    Some(Value::List(l)) => l.extend(items),
                    _ => return Err(bad(path, "APPENDS to a non-list")),
                }
            }
            b's' => {
                let v = pop(&mut stack)?;
                let k = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::Dict(d)) => d.push((k, v)),
                    _ => return Err(bad(path, "SETITEM on a non-dict")),
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                if !items.len().is_multiple_of(2) {
                    return Err(bad(path, "SETITEMS with an odd number of items"));
                }
                let Some(Value::Dict(d)) = stack.last_mut() else {
                    return Err(bad(path, "SETITEMS on a non-dict"));
                };
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
            }
            b'X' => {
                let n = u32le(take(&mut i, 4)?) as usize;
                let s = text(take(&mut i, n)?)?;
                stack.push(Value::Str(s));
            }
            0x8c => {
                let n = take(&mut i, 1)?[0] as usize;
                let s = text(take(&mut i, n)?)?;
                stack.push(Value::Str(s));
            }
            0x8d => {
                let n = u64::from_le_bytes(
                    take(&mut i, 8)?.try_into().map_err(|_| bad(path, "truncated"))?,
                ) as usize;
                let s = text(take(&mut i, n)?)?;
                stack.push(Value::Str(s));
            }
            // Python 2 `str` (SHORT_BINSTRING, BINSTRING): bytes.
            b'U' => {
                let n = take(&mut i, 1)?[0] as usize;
                stack.push(Value::Bytes(take(&mut i, n)?.to_vec()));
            }
            b'T' => {
                let n = u32le(take(&mut i, 4)?) as usize;
                stack.push(Value::Bytes(take(&mut i, n)?.to_vec()));
            }
            b'C' => {
                let n = take(&mut i, 1)?[0] as usize;
                stack.push(Value::Bytes(take(&mut i, n)?.to_vec()));
            }
            b'B' => {
                let n = u32le(take(&mut i, 4)?) as usize;
                stack.push(Value::Bytes(take(&mut i, n)?.to_vec()));
            }
            0x8e => {
                let n = u64::from_le_bytes(
                    take(&mut i, 8)?.try_into().map_err(|_| bad(path, "truncated"))?,
                ) as usize;
                stack.push(Value::Bytes(take(&mut i, n)?.to_vec()));
            }
            b'J' => {
                let v = i32::from_le_bytes(
                    take(&mut i, 4)?.try_into().map_err(|_| bad(path, "truncated"))?,
                );
                stack.push(Value::Int(v as i64));
            }
            b'K' => {
                let v = take(&mut i, 1)?[0];
                stack.push(Value::Int(v as i64));
            }
            b'M' => {
                let s = take(&mut i, 2)?;
                stack.push(Value::Int(u16::from_le_bytes([s[0], s[1]]) as i64));
            }
            0x8a => {
                let n = take(&mut i, 1)?[0] as usize;
                let s = take(&mut i, n)?;
                if n > 8 {
                    return Err(bad(path, "integer wider than 64 bits"));
                }
                let mut v: i64 = 0;
                for (k, &byte) in s.iter().enumerate() {
                    v |= (byte as i64) << (8 * k);
                }
                if n > 0 && n < 8 && s[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Value::Int(v));
            }
            b'G' => {
                let v = f64::from_be_bytes(
                    take(&mut i, 8)?.try_into().map_err(|_| bad(path, "truncated"))?,
                );
                stack.push(Value::Float(v));
            }
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'c' => {
                let mut line = || -> Result<String> {
                    let start = i;
                    while *b.get(i).ok_or_else(|| bad(path, "truncated GLOBAL"))? != b'\n' {
                        i += 1;
                    }
                    let s = text(&b[start..i])?;
                    i += 1;
                    Ok(s)
                };
                let m = line()?;
                let n = line()?;
                stack.push(Value::Global(m, n));
            }
            0x93 => {
                let n = pop(&mut stack)?;
                let m = pop(&mut stack)?;
                match (m, n) {
                    (Value::Str(m), Value::Str(n)) => stack.push(Value::Global(m, n)),
                    _ => return Err(bad(path, "STACK_GLOBAL without two strings")),
                }
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let callable = pop(&mut stack)?;
                stack.push(reduce(path, callable, args)?);
            }
            0x81 => {
                let args = pop(&mut stack)?;
                let cls = pop(&mut stack)?;
                stack.push(Value::Object(Box::new(cls), Box::new(args), None));
            }
            b'b' => {
                let state = pop(&mut stack)?;
                let obj = pop(&mut stack)?;
                stack.push(build(path, obj, state)?);
            }
            b'q' => {
                let k = take(&mut i, 1)?[0] as u32;
                memo.insert(
                    k,
                    stack.last().cloned().ok_or_else(|| bad(path, "BINPUT on an empty stack"))?,
                );
            }
            b'r' => {
                let k = u32le(take(&mut i, 4)?);
                memo.insert(
                    k,
                    stack
                        .last()
                        .cloned()
                        .ok_or_else(|| bad(path, "LONG_BINPUT on an empty stack"))?,
                );
            }
            0x94 => {
                let k = memo.len() as u32;
                memo.insert(
                    k,
                    stack.last().cloned().ok_or_else(|| bad(path, "MEMOIZE on an empty stack"))?,
                );
            }
            b'h' => {
                let k = take(&mut i, 1)?[0] as u32;
                stack.push(
                    memo.get(&k).cloned().ok_or_else(|| bad(path, format!("memo {k} unset")))?,
                );
            }
            b'j' => {
                let k = u32le(take(&mut i, 4)?);
                stack.push(
                    memo.get(&k).cloned().ok_or_else(|| bad(path, format!("memo {k} unset")))?,
                );
            }
            other => {
                return Err(bad(
                    path,
                    format!("unsupported pickle opcode 0x{other:02x} at byte {}", i - 1),
                ));
            }
        }
    }
}

/// Reads and parses a pickle file.
pub fn read_pickle(path: &Path) -> Result<Value> {
    let bytes = std::fs::read(path).map_err(|e| IoError::io(path, e))?;
    parse(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_and_truncations_are_errors_not_panics() {
        let p = Path::new("x.pkl");
        let good = std::fs::read(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/ffb6d_linemod/fuse/ape/3.pkl"),
        )
        .unwrap_or_default();
        assert!(parse(p, &good).is_ok());
        for n in 0..good.len() {
            assert!(parse(p, &good[..n]).is_err(), "truncated at {n}");
        }
        // SplitMix64 stream: deterministic byte flips and junk.
        let mut z = 1u64;
        let mut next = move || {
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            x ^ (x >> 31)
        };
        for _ in 0..2000 {
            let mut b = good.clone();
            for _ in 0..1 + next() % 5 {
                let i = (next() as usize) % b.len().max(1);
                if let Some(x) = b.get_mut(i) {
                    *x = next() as u8;
                }
            }
            let _ = parse(p, &b);
            let junk: Vec<u8> = (0..next() % 64).map(|_| next() as u8).collect();
            let _ = parse(p, &junk);
        }
    }
}
