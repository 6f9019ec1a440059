//! BOP JSON files: `camera.json`, `scene_camera.json`, `scene_gt.json`,
//! `scene_gt_info.json` and `models_info.json`.
//!
//! Files use millimetres for translations and sizes; the Rust types use metres.
//! Top-level keys are decimal strings of integer ids, written in numeric order.
//! Unknown extra keys are ignored when reading.

use std::collections::BTreeMap;
use std::path::Path;

use dks_geom::{Intrinsics, Pose};
use nalgebra::{Matrix3, Vector3};
use serde_json::{Map, Value};

use crate::{atomic_write, read_bytes, IoError, Result};

/// Millimetres per metre.
const MM_PER_M: f64 = 1000.0;
/// Orthonormality tolerance (max |RᵀR − I|) for rotations read from files. Real BOP
/// files are rounded and some are worse: LM-O scene 2 has `cam_R_m2c` up to 9.6e-3
/// off orthonormal (348 of 1517), so 1e-3 would reject real data.
const ROT_TOL_READ: f64 = 2e-2;
/// Tolerance for rotations we write (ours are exact up to float error).
const ROT_TOL_WRITE: f64 = 1e-3;

/// The dataset-level BOP `camera.json`: intrinsics in pixels of a `width × height`
/// image, and `depth_scale` (depth PNG value × `depth_scale` = millimetres).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraJson {
    /// `fx`, `fy`, `cx`, `cy` (pixels), `width`, `height`.
    pub intrinsics: Intrinsics,
    pub depth_scale: f64,
}

impl CameraJson {
    /// The intrinsics as a `dks-geom` type (a copy of the `intrinsics` field).
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }
}

/// One image's entry of `scene_camera.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneCamera {
    /// `cam_K`: the 3×3 camera matrix, row-major, pixels.
    pub k: [f64; 9],
    /// Depth PNG value × `depth_scale` = millimetres.
    pub depth_scale: f64,
}

impl SceneCamera {
    /// Builds the entry from intrinsics (zero skew).
    pub fn from_intrinsics(k: &Intrinsics, depth_scale: f64) -> Self {
        SceneCamera { k: [k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0], depth_scale }
    }

    /// The intrinsics for an image of `width × height` pixels (the JSON has no size).
    pub fn intrinsics(&self, width: usize, height: usize) -> Intrinsics {
        Intrinsics { fx: self.k[0], fy: self.k[4], cx: self.k[2], cy: self.k[5], width, height }
    }
}

/// One ground-truth instance of `scene_gt.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct GtEntry {
    pub obj_id: u32,
    /// Model→camera pose in metres. The file stores `cam_R_m2c` (row-major) and
    /// `cam_t_m2c` in millimetres; on reading the rotation is re-orthonormalised
    /// (BOP files are rounded to ~8 digits).
    pub pose: Pose,
}

/// One instance of `scene_gt_info.json` (same order as `scene_gt.json`).
#[derive(Debug, Clone, PartialEq)]
pub struct GtInfo {
    /// Box `(x, y, w, h)` in pixels of the whole projected object (may leave the image).
    pub bbox_obj: [i32; 4],
    /// Box `(x, y, w, h)` in pixels of the visible part; `[-1, -1, -1, -1]` if invisible.
    pub bbox_visib: [i32; 4],
    /// Pixels of the object silhouette inside the image.
    pub px_count_all: u64,
    /// Silhouette pixels with valid measured depth.
    pub px_count_valid: u64,
    /// Visible silhouette pixels.
    pub px_count_visib: u64,
    /// `px_count_visib / px_count_all`, in `[0, 1]`.
    pub visib_fract: f64,
}

/// A continuous symmetry: rotation about `axis` (unit, model frame) through `offset`
/// (metres, model frame).
#[derive(Debug, Clone, PartialEq)]
pub struct ContinuousSym {
    pub axis: [f64; 3],
    /// Metres (the file stores millimetres).
    pub offset: [f64; 3],
}

/// One object's entry of `models_info.json`, in metres (the file is in millimetres).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// Maximum vertex distance, metres.
    pub diameter: f64,
    /// Minimum corner of the model-frame bounding box, metres.
    pub min: [f64; 3],
    /// Extent of the bounding box, metres.
    pub size: [f64; 3],
    /// Discrete symmetry transforms (model→model, translation in metres); the file
    /// stores row-major 4×4 matrices with the translation in millimetres.
    pub symmetries_discrete: Vec<Pose>,
    pub symmetries_continuous: Vec<ContinuousSym>,
}

// ---------------------------------------------------------------- helpers

fn parse_json(path: &Path) -> Result<Value> {
    let bytes = read_bytes(path)?;
    serde_json::from_slice(&bytes)
        .map_err(|e| IoError::parse(path, format!("JSON syntax error: {e}")))
}

fn as_object<'a>(path: &Path, v: &'a Value, ctx: &str) -> Result<&'a Map<String, Value>> {
    v.as_object().ok_or_else(|| {
        IoError::invalid(path, format!("{ctx}expected a JSON object, found {}", kind(v)))
    })
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn parse_id(path: &Path, key: &str) -> Result<u32> {
    key.parse::<u32>().map_err(|_| {
        IoError::invalid(path, format!("key \"{key}\" is not a non-negative integer id"))
    })
}

fn field<'a>(path: &Path, obj: &'a Map<String, Value>, ctx: &str, name: &str) -> Result<&'a Value> {
    obj.get(name).ok_or_else(|| IoError::invalid(path, format!("{ctx}missing key \"{name}\"")))
}

fn finite(path: &Path, v: &Value, ctx: &str, what: &str) -> Result<f64> {
    match v.as_f64() {
        Some(x) if x.is_finite() => Ok(x),
        _ => Err(IoError::invalid(
            path,
            format!("{ctx}{what} is {}, expected a finite number", kind(v)),
        )),
    }
}

fn num(path: &Path, obj: &Map<String, Value>, ctx: &str, name: &str) -> Result<f64> {
    finite(path, field(path, obj, ctx, name)?, ctx, name)
}

fn uint(path: &Path, obj: &Map<String, Value>, ctx: &str, name: &str) -> Result<u64> {
    let v = field(path, obj, ctx, name)?;
    v.as_u64().ok_or_else(|| {
        IoError::invalid(path, format!("{ctx}{name} is {v}, expected a non-negative integer"))
    })
}

fn numbers(
    path: &Path,
    obj: &Map<String, Value>,
    ctx: &str,
    name: &str,
    n: usize,
) -> Result<Vec<f64>> {
    let v = field(path, obj, ctx, name)?;
    let arr = v.as_array().ok_or_else(|| {
        IoError::invalid(
            path,
            format!("{ctx}{name} is {}, expected an array of {n} numbers", kind(v)),
        )
    })?;
    if arr.len() != n {
        return Err(IoError::invalid(
            path,
            format!("{ctx}{name} has {} values, expected {n}", arr.len()),
        ));
    }
    arr.iter().enumerate().map(|(i, x)| finite(path, x, ctx, &format!("{name}[{i}]"))).collect()
}

fn ints4(path: &Path, obj: &Map<String, Value>, ctx: &str, name: &str) -> Result<[i32; 4]> {
    let vals = numbers(path, obj, ctx, name, 4)?;
    let mut out = [0i32; 4];
    for (o, x) in out.iter_mut().zip(&vals) {
        if x.fract() != 0.0 || x.abs() > i32::MAX as f64 {
            return Err(IoError::invalid(
                path,
                format!("{ctx}{name} holds {x}, expected integers"),
            ));
        }
        *o = *x as i32;
    }
    Ok(out)
}

/// Checks a row-major 3×3 rotation read from a file and returns the nearest exact one.
pub(crate) fn rotation(path: &Path, r: &[f64], ctx: &str, name: &str) -> Result<Matrix3<f64>> {
    let m = Matrix3::from_row_slice(r);
    let orth = (m.transpose() * m - Matrix3::identity()).abs().max();
    let det = m.determinant();
    if !(orth <= ROT_TOL_READ && det > 0.0) {
        return Err(IoError::invalid(
            path,
            format!("{ctx}{name} is not a rotation (|RᵀR − I| = {orth:.3e}, det = {det:.4})"),
        ));
    }
    nearest_rotation(&m).ok_or_else(|| {
        IoError::invalid(path, format!("{ctx}{name} is not a rotation (SVD failed)"))
    })
}

/// The rotation nearest to `m` in the Frobenius norm (`U·Vᵀ` of its SVD, with the
/// sign fixed so that det = +1). Exact for any angle, unlike an iterative
/// projection started from the identity (which stalls at 180°).
pub(crate) fn nearest_rotation(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        r = u2 * vt;
    }
    Some(r)
}

fn check_rotation_out(path: &Path, p: &Pose, ctx: &str) -> Result<()> {
    if !p.is_valid(ROT_TOL_WRITE) {
        return Err(IoError::invalid(
            path,
            format!("{ctx}refusing to write a pose that is not finite or not a rotation"),
        ));
    }
    Ok(())
}

fn row_major(m: &Matrix3<f64>) -> Vec<f64> {
    (0..3).flat_map(|i| (0..3).map(move |j| m[(i, j)])).collect()
}

fn finite_out(path: &Path, vals: &[f64], ctx: &str) -> Result<()> {
    if vals.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(IoError::invalid(path, format!("{ctx}refusing to write a non-finite number")))
    }
}

/// Writes `{ "id": value, ... }` with one id per line, in numeric id order.
fn write_id_map(path: &Path, entries: Vec<(u32, Value)>) -> Result<()> {
    let mut s = String::from("{\n");
    let n = entries.len();
    for (i, (id, v)) in entries.into_iter().enumerate() {
        let body = serde_json::to_string(&v)
            .map_err(|e| IoError::invalid(path, format!("cannot serialise JSON: {e}")))?;
        s.push_str(&format!("  \"{id}\": {body}{}\n", if i + 1 < n { "," } else { "" }));
    }
    s.push_str("}\n");
    atomic_write(path, s.as_bytes())
}

fn top_level(path: &Path) -> Result<Vec<(u32, Value)>> {
    let v = parse_json(path)?;
    let obj = as_object(path, &v, "top level: ")?;
    obj.iter().map(|(k, v)| Ok((parse_id(path, k)?, v.clone()))).collect()
}

/// Reads a per-image instance file (`scene_gt.json`, `scene_gt_info.json`):
/// `{ "image id": [instance, ...], ... }`, each instance parsed by
/// `parse(image id, index in the list, value)`.
fn read_instance_lists<T>(
    path: &Path,
    mut parse: impl FnMut(u32, usize, &Value) -> Result<T>,
) -> Result<BTreeMap<u32, Vec<T>>> {
    let mut out = BTreeMap::new();
    for (im, v) in top_level(path)? {
        let arr = v.as_array().ok_or_else(|| {
            IoError::invalid(path, format!("entry {im}: expected an array, found {}", kind(&v)))
        })?;
        let list =
            arr.iter().enumerate().map(|(i, inst)| parse(im, i, inst)).collect::<Result<_>>()?;
        out.insert(im, list);
    }
    Ok(out)
}

/// Writes a per-image instance file (atomically), each instance encoded by
/// `encode(image id, index in the list, instance)`; the inverse of [`read_instance_lists`].
fn write_instance_lists<T>(
    path: &Path,
    lists: &BTreeMap<u32, Vec<T>>,
    encode: impl Fn(u32, usize, &T) -> Result<Value>,
) -> Result<()> {
    let mut entries = Vec::with_capacity(lists.len());
    for (&im, list) in lists {
        let arr = list.iter().enumerate().map(|(i, e)| encode(im, i, e)).collect::<Result<_>>()?;
        entries.push((im, Value::Array(arr)));
    }
    write_id_map(path, entries)
}

// ---------------------------------------------------------------- test targets

/// One entry of `test_targets_bop19.json`: evaluate `inst_count` instances of
/// `obj_id` in image `im_id` of scene `scene_id`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct TestTarget {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub inst_count: u32,
}

/// Reads a BOP test-targets file (a JSON list of `{im_id, inst_count, obj_id,
/// scene_id}`).
pub fn read_test_targets(path: &Path) -> Result<Vec<TestTarget>> {
    let v = parse_json(path)?;
    let Value::Array(list) = &v else {
        return Err(IoError::invalid(
            path,
            format!("top level is {}, expected a list of targets", kind(&v)),
        ));
    };
    let mut out = Vec::with_capacity(list.len());
    for (i, e) in list.iter().enumerate() {
        let ctx = format!("target {i}: ");
        let o = as_object(path, e, &ctx)?;
        let get = |name: &str| -> Result<u32> {
            let x = uint(path, o, &ctx, name)?;
            u32::try_from(x)
                .map_err(|_| IoError::invalid(path, format!("{ctx}{name} {x} is too large")))
        };
        out.push(TestTarget {
            scene_id: get("scene_id")?,
            im_id: get("im_id")?,
            obj_id: get("obj_id")?,
            inst_count: get("inst_count")?,
        });
    }
    Ok(out)
}

// ---------------------------------------------------------------- camera.json

/// Reads a BOP `camera.json`. `depth_scale` defaults to 1 when absent.
pub fn read_camera_json(path: &Path) -> Result<CameraJson> {
    let v = parse_json(path)?;
    let o = as_object(path, &v, "")?;
    let ctx = "";
    let cam = CameraJson {
        intrinsics: Intrinsics {
            fx: num(path, o, ctx, "fx")?,
            fy: num(path, o, ctx, "fy")?,
            cx: num(path, o, ctx, "cx")?,
            cy: num(path, o, ctx, "cy")?,
            width: uint(path, o, ctx, "width")? as usize,
            height: uint(path, o, ctx, "height")? as usize,
        },
        depth_scale: match o.get("depth_scale") {
            Some(d) => finite(path, d, ctx, "depth_scale")?,
            None => 1.0,
        },
    };
    if !cam.intrinsics.is_valid() {
        return Err(IoError::invalid(
            path,
            "camera intrinsics are not valid (need fx, fy, width, height > 0)",
        ));
    }
    if cam.depth_scale <= 0.0 {
        return Err(IoError::invalid(
            path,
            format!("depth_scale is {}, expected > 0", cam.depth_scale),
        ));
    }
    Ok(cam)
}

/// Writes a BOP `camera.json` (atomically).
pub fn write_camera_json(path: &Path, cam: &CameraJson) -> Result<()> {
    let k = &cam.intrinsics;
    finite_out(path, &[k.fx, k.fy, k.cx, k.cy, cam.depth_scale], "")?;
    let v = serde_json::json!({
        "cx": k.cx, "cy": k.cy, "depth_scale": cam.depth_scale,
        "fx": k.fx, "fy": k.fy, "height": k.height, "width": k.width,
    });
    let s = serde_json::to_string_pretty(&v)
        .map_err(|e| IoError::invalid(path, format!("cannot serialise JSON: {e}")))?;
    atomic_write(path, format!("{s}\n").as_bytes())
}

// ---------------------------------------------------------------- scene_camera.json

/// Reads `scene_camera.json`: image id → camera. Checks `cam_K` (9 finite numbers,
/// positive focal lengths, zero skew, last row `0 0 1`) and `depth_scale > 0`
/// (defaults to 1 when absent). Extra keys (`cam_R_w2c`, ...) are ignored.
pub fn read_scene_camera(path: &Path) -> Result<BTreeMap<u32, SceneCamera>> {
    let mut out = BTreeMap::new();
    for (im, v) in top_level(path)? {
        let ctx = format!("entry {im}: ");
        let o = as_object(path, &v, &ctx)?;
        let kv = numbers(path, o, &ctx, "cam_K", 9)?;
        let mut k = [0.0; 9];
        k.copy_from_slice(&kv);
        if !(k[0] > 0.0 && k[4] > 0.0) {
            return Err(IoError::invalid(
                path,
                format!("{ctx}cam_K has non-positive focal length"),
            ));
        }
        if k[1].abs() > 1e-9 || k[3] != 0.0 || k[6] != 0.0 || k[7] != 0.0 || k[8] != 1.0 {
            return Err(IoError::invalid(
                path,
                format!("{ctx}cam_K is not a zero-skew pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1]"),
            ));
        }
        let depth_scale = match o.get("depth_scale") {
            Some(d) => finite(path, d, &ctx, "depth_scale")?,
            None => 1.0,
        };
        if depth_scale <= 0.0 {
            return Err(IoError::invalid(
                path,
                format!("{ctx}depth_scale is {depth_scale}, expected > 0"),
            ));
        }
        out.insert(im, SceneCamera { k, depth_scale });
    }
    Ok(out)
}

/// Writes `scene_camera.json` (atomically).
pub fn write_scene_camera(path: &Path, cams: &BTreeMap<u32, SceneCamera>) -> Result<()> {
    let mut entries = Vec::with_capacity(cams.len());
    for (im, c) in cams {
        finite_out(path, &c.k, &format!("entry {im}: "))?;
        finite_out(path, &[c.depth_scale], &format!("entry {im}: "))?;
        entries.push((
            *im,
            serde_json::json!({ "cam_K": c.k.to_vec(), "depth_scale": c.depth_scale }),
        ));
    }
    write_id_map(path, entries)
}

// ---------------------------------------------------------------- scene_gt.json

/// Reads `scene_gt.json`: image id → instances, poses converted to metres.
pub fn read_scene_gt(path: &Path) -> Result<BTreeMap<u32, Vec<GtEntry>>> {
    read_instance_lists(path, |im, i, inst| {
        let ctx0 = format!("entry {im}, gt {i}: ");
        let o = as_object(path, inst, &ctx0)?;
        let id = uint(path, o, &ctx0, "obj_id")?;
        let obj_id = u32::try_from(id)
            .map_err(|_| IoError::invalid(path, format!("{ctx0}obj_id {id} is too large")))?;
        let ctx = format!("entry {im}, gt {i}, obj {obj_id}: ");
        let r = numbers(path, o, &ctx, "cam_R_m2c", 9)?;
        let r = rotation(path, &r, &ctx, "cam_R_m2c")?;
        let t = numbers(path, o, &ctx, "cam_t_m2c", 3)?;
        let t = Vector3::new(t[0], t[1], t[2]) / MM_PER_M;
        Ok(GtEntry { obj_id, pose: Pose::new(r, t) })
    })
}

/// Writes `scene_gt.json` (atomically), translations in millimetres.
pub fn write_scene_gt(path: &Path, gt: &BTreeMap<u32, Vec<GtEntry>>) -> Result<()> {
    write_instance_lists(path, gt, |im, i, e| {
        check_rotation_out(path, &e.pose, &format!("entry {im}, gt {i}, obj {}: ", e.obj_id))?;
        let t: Vec<f64> = (e.pose.t * MM_PER_M).iter().copied().collect();
        Ok(serde_json::json!({
            "cam_R_m2c": row_major(&e.pose.r), "cam_t_m2c": t, "obj_id": e.obj_id,
        }))
    })
}

// ---------------------------------------------------------------- scene_gt_info.json

/// Reads `scene_gt_info.json`: image id → per-instance visibility statistics.
pub fn read_scene_gt_info(path: &Path) -> Result<BTreeMap<u32, Vec<GtInfo>>> {
    read_instance_lists(path, |im, i, inst| {
        let ctx = format!("entry {im}, gt {i}: ");
        let o = as_object(path, inst, &ctx)?;
        let visib_fract = num(path, o, &ctx, "visib_fract")?;
        if !(-1e-9..=1.0 + 1e-9).contains(&visib_fract) {
            return Err(IoError::invalid(
                path,
                format!("{ctx}visib_fract is {visib_fract}, expected a value in [0, 1]"),
            ));
        }
        Ok(GtInfo {
            bbox_obj: ints4(path, o, &ctx, "bbox_obj")?,
            bbox_visib: ints4(path, o, &ctx, "bbox_visib")?,
            px_count_all: uint(path, o, &ctx, "px_count_all")?,
            px_count_valid: uint(path, o, &ctx, "px_count_valid")?,
            px_count_visib: uint(path, o, &ctx, "px_count_visib")?,
            visib_fract,
        })
    })
}

/// Writes `scene_gt_info.json` (atomically).
pub fn write_scene_gt_info(path: &Path, info: &BTreeMap<u32, Vec<GtInfo>>) -> Result<()> {
    write_instance_lists(path, info, |im, i, g| {
        finite_out(path, &[g.visib_fract], &format!("entry {im}, gt {i}: "))?;
        Ok(serde_json::json!({
            "bbox_obj": g.bbox_obj, "bbox_visib": g.bbox_visib,
            "px_count_all": g.px_count_all, "px_count_valid": g.px_count_valid,
            "px_count_visib": g.px_count_visib, "visib_fract": g.visib_fract,
        }))
    })
}

// ---------------------------------------------------------------- models_info.json

/// Reads `models_info.json` (millimetres) and returns object id → info in metres.
/// `diameter` is required; the bounding box (`min_*`, `size_*`) too. Symmetries are
/// optional; discrete ones must be rigid 4×4 transforms with last row `0 0 0 1`.
pub fn read_models_info(path: &Path) -> Result<BTreeMap<u32, ModelInfo>> {
    let mut out = BTreeMap::new();
    for (id, v) in top_level(path)? {
        let ctx = format!("obj {id}: ");
        let o = as_object(path, &v, &ctx)?;
        let diameter = num(path, o, &ctx, "diameter")?;
        if diameter <= 0.0 {
            return Err(IoError::invalid(
                path,
                format!("{ctx}diameter is {diameter}, expected > 0"),
            ));
        }
        let mut min = [0.0; 3];
        let mut size = [0.0; 3];
        for (k, ax) in ["x", "y", "z"].iter().enumerate() {
            min[k] = num(path, o, &ctx, &format!("min_{ax}"))? / MM_PER_M;
            size[k] = num(path, o, &ctx, &format!("size_{ax}"))? / MM_PER_M;
            if size[k] < 0.0 {
                return Err(IoError::invalid(path, format!("{ctx}size_{ax} is negative")));
            }
        }
        let mut symmetries_discrete = Vec::new();
        if let Some(sd) = o.get("symmetries_discrete") {
            let arr = sd.as_array().ok_or_else(|| {
                IoError::invalid(
                    path,
                    format!("{ctx}symmetries_discrete is {}, expected an array", kind(sd)),
                )
            })?;
            for (i, m) in arr.iter().enumerate() {
                let c = format!("{ctx}symmetries_discrete[{i}]: ");
                let mut wrap = Map::new();
                wrap.insert("matrix".into(), m.clone());
                let vals = numbers(path, &wrap, &c, "matrix", 16)?;
                if vals[12] != 0.0 || vals[13] != 0.0 || vals[14] != 0.0 || vals[15] != 1.0 {
                    return Err(IoError::invalid(path, format!("{c}last row is not 0 0 0 1")));
                }
                let r = [
                    vals[0], vals[1], vals[2], vals[4], vals[5], vals[6], vals[8], vals[9],
                    vals[10],
                ];
                let r = rotation(path, &r, &c, "rotation")?;
                let t = Vector3::new(vals[3], vals[7], vals[11]) / MM_PER_M;
                symmetries_discrete.push(Pose::new(r, t));
            }
        }
        let mut symmetries_continuous = Vec::new();
        if let Some(sc) = o.get("symmetries_continuous") {
            let arr = sc.as_array().ok_or_else(|| {
                IoError::invalid(
                    path,
                    format!("{ctx}symmetries_continuous is {}, expected an array", kind(sc)),
                )
            })?;
            for (i, s) in arr.iter().enumerate() {
                let c = format!("{ctx}symmetries_continuous[{i}]: ");
                let so = as_object(path, s, &c)?;
                let a = numbers(path, so, &c, "axis", 3)?;
                let off = numbers(path, so, &c, "offset", 3)?;
                let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
                if n < 1e-9 {
                    return Err(IoError::invalid(path, format!("{c}axis is zero")));
                }
                symmetries_continuous.push(ContinuousSym {
                    axis: [a[0] / n, a[1] / n, a[2] / n],
                    offset: [off[0] / MM_PER_M, off[1] / MM_PER_M, off[2] / MM_PER_M],
                });
            }
        }
        out.insert(
            id,
            ModelInfo {
                diameter: diameter / MM_PER_M,
                min,
                size,
                symmetries_discrete,
                symmetries_continuous,
            },
        );
    }
    Ok(out)
}

/// Writes `models_info.json` in millimetres (atomically). Empty symmetry lists are
/// omitted, as in BOP.
pub fn write_models_info(path: &Path, models: &BTreeMap<u32, ModelInfo>) -> Result<()> {
    let mut entries = Vec::with_capacity(models.len());
    for (id, m) in models {
        let ctx = format!("obj {id}: ");
        let mut vals = vec![m.diameter];
        vals.extend_from_slice(&m.min);
        vals.extend_from_slice(&m.size);
        finite_out(path, &vals, &ctx)?;
        let mut o = Map::new();
        o.insert("diameter".into(), (m.diameter * MM_PER_M).into());
        for (k, ax) in ["x", "y", "z"].iter().enumerate() {
            o.insert(format!("min_{ax}"), (m.min[k] * MM_PER_M).into());
            o.insert(format!("size_{ax}"), (m.size[k] * MM_PER_M).into());
        }
        if !m.symmetries_discrete.is_empty() {
            let mut arr = Vec::new();
            for s in &m.symmetries_discrete {
                check_rotation_out(path, s, &ctx)?;
                let r = &s.r;
                let t = s.t * MM_PER_M;
                arr.push(serde_json::json!([
                    r[(0, 0)],
                    r[(0, 1)],
                    r[(0, 2)],
                    t.x,
                    r[(1, 0)],
                    r[(1, 1)],
                    r[(1, 2)],
                    t.y,
                    r[(2, 0)],
                    r[(2, 1)],
                    r[(2, 2)],
                    t.z,
                    0.0,
                    0.0,
                    0.0,
                    1.0
                ]));
            }
            o.insert("symmetries_discrete".into(), Value::Array(arr));
        }
        if !m.symmetries_continuous.is_empty() {
            let mut arr = Vec::new();
            for s in &m.symmetries_continuous {
                finite_out(path, &s.axis, &ctx)?;
                finite_out(path, &s.offset, &ctx)?;
                let off: Vec<f64> = s.offset.iter().map(|v| v * MM_PER_M).collect();
                arr.push(serde_json::json!({ "axis": s.axis, "offset": off }));
            }
            o.insert("symmetries_continuous".into(), Value::Array(arr));
        }
        entries.push((*id, Value::Object(o)));
    }
    write_id_map(path, entries)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("rgbd-io-json-unit-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d.join(name)
    }

    #[test]
    fn nearest_rotation_handles_half_turns_and_noise() {
        for axis in [Vector3::z(), Vector3::new(1.0, 2.0, -0.5)] {
            let r = *Rotation3::from_axis_angle(&Unit::new_normalize(axis), std::f64::consts::PI)
                .matrix();
            let noisy = r + Matrix3::new(3e-3, -2e-3, 0.0, 1e-3, 0.0, 4e-3, -1e-3, 2e-3, 0.0);
            let back = nearest_rotation(&noisy).unwrap();
            assert!((back.transpose() * back - Matrix3::identity()).abs().max() < 1e-12);
            assert!((back - r).abs().max() < 5e-3, "{back} vs {r}");
        }
    }

    #[test]
    fn scene_gt_converts_mm_and_reorthonormalises() {
        let p = tmp("gt_unit.json");
        // A 90° turn about z rounded to 3 digits, t in mm.
        std::fs::write(
            &p,
            r#"{"7": [{"cam_R_m2c": [0.001, -1.0, 0, 1.0, 0.001, 0, 0, 0, 1], "cam_t_m2c": [10, -20, 950.5], "obj_id": 4, "extra": true}]}"#,
        )
        .unwrap();
        let gt = read_scene_gt(&p).unwrap();
        let e = &gt[&7][0];
        assert_eq!(e.obj_id, 4);
        assert!((e.pose.t - Vector3::new(0.01, -0.02, 0.9505)).norm() < 1e-15);
        assert!(e.pose.is_valid(1e-12));
        assert!((e.pose.r[(1, 0)] - 1.0).abs() < 1e-5);
        // Written back in mm, numeric key order, re-read identically.
        let mut m = gt.clone();
        m.insert(10, vec![e.clone()]);
        write_scene_gt(&p, &m).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(text.find("\"7\"").unwrap() < text.find("\"10\"").unwrap());
        assert!(text.contains("950.5"));
        assert_eq!(read_scene_gt(&p).unwrap()[&10][0].pose.t, e.pose.t);
        std::fs::remove_file(&p).unwrap();
    }

    #[test]
    fn writer_refuses_non_rotation() {
        let p = tmp("gt_bad_write.json");
        let mut m = BTreeMap::new();
        m.insert(
            0,
            vec![GtEntry {
                obj_id: 1,
                pose: Pose::new(Matrix3::identity() * 2.0, Vector3::zeros()),
            }],
        );
        let e = write_scene_gt(&p, &m).unwrap_err().to_string();
        assert!(e.contains("gt_bad_write.json") && e.contains("not a rotation"), "{e}");
        assert!(!p.exists());
    }

    #[test]
    fn scene_camera_intrinsics_from_k() {
        let p = tmp("cam_unit.json");
        std::fs::write(&p, r#"{"0": {"cam_K": [500.5, 0, 320.25, 0, 501.5, 240.75, 0, 0, 1], "depth_scale": 0.1}}"#)
            .unwrap();
        let c = &read_scene_camera(&p).unwrap()[&0];
        let k = c.intrinsics(640, 480);
        assert_eq!((k.fx, k.fy, k.cx, k.cy, k.width), (500.5, 501.5, 320.25, 240.75, 640));
        assert_eq!(SceneCamera::from_intrinsics(&k, 0.1), *c);
        std::fs::remove_file(&p).unwrap();
    }
}
