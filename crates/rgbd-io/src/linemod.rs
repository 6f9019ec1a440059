//! LineMOD as preprocessed for DenseFusion / PVN3D / FFB6D
//! (`Linemod_preprocessed`), and its YAML files.
//!
//! Layout: `root/data/NN/{rgb/IIII.png, depth/IIII.png, mask/IIII.png, gt.yml,
//! info.yml, train.txt, test.txt}` and `root/models/{obj_NN.ply, models_info.yml}`.
//! `gt.yml` maps each image index to a list of `{cam_R_m2c: 9 numbers row-major,
//! cam_t_m2c: 3 numbers in mm, obj_bb: [x, y, w, h], obj_id}`; `info.yml` (optional)
//! maps it to `{cam_K: 9 numbers row-major, depth_scale}`. Depth PNGs are uint16 mm
//! (times `depth_scale`); masks are 8-bit or RGB with the object > 127 (255). Models
//! are PLY in millimetres; `models_info.yml` holds diameters and boxes in mm.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dks_geom::{DepthMap, Intrinsics, Mask, Mesh, Pose, Rgb8};
use nalgebra::Vector3;
use yaml_rust2::{Yaml, YamlLoader};

use crate::json::rotation;
use crate::ply::LengthUnit;
use crate::{read_bytes, Frame, GtInstance, IoError, ModelInfo, Result};

/// The LineMOD Kinect camera, used when a frame has no `info.yml` entry.
pub const LINEMOD_K: (f64, f64, f64, f64) = (572.4114, 573.57043, 325.2611, 242.04899);

/// One `gt.yml` instance.
#[derive(Debug, Clone, PartialEq)]
pub struct LinemodGt {
    pub obj_id: u32,
    /// Model→camera pose, metres.
    pub pose: Pose,
    /// `[x, y, w, h]` pixels.
    pub obj_bb: Option<[i32; 4]>,
}

/// One `info.yml` entry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinemodInfo {
    /// `(fx, fy, cx, cy)`, pixels.
    pub k: (f64, f64, f64, f64),
    /// Depth PNG value × `depth_scale` = mm.
    pub depth_scale: f64,
}

/// Parses a YAML file into its first document (errors name the file and line).
pub fn read_yaml(path: &Path) -> Result<Yaml> {
    let bytes = read_bytes(path)?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|_| IoError::parse(path, "YAML file is not valid UTF-8 text"))?;
    let docs = YamlLoader::load_from_str(text)
        .map_err(|e| IoError::parse(path, format!("YAML syntax error: {e}")))?;
    docs.into_iter().next().ok_or_else(|| IoError::parse(path, "empty YAML file (no document)"))
}

fn yaml_num(y: &Yaml) -> Option<f64> {
    match y {
        Yaml::Integer(i) => Some(*i as f64),
        Yaml::Real(s) => s.parse::<f64>().ok(),
        _ => None,
    }
}

fn yaml_kind(y: &Yaml) -> &'static str {
    match y {
        Yaml::Real(_) | Yaml::Integer(_) => "a number",
        Yaml::String(_) => "a string",
        Yaml::Boolean(_) => "a boolean",
        Yaml::Array(_) => "a list",
        Yaml::Hash(_) => "a mapping",
        Yaml::Alias(_) => "an alias",
        Yaml::Null => "null",
        Yaml::BadValue => "a bad value",
    }
}

fn id_key(path: &Path, k: &Yaml, what: &str) -> Result<u32> {
    let bad =
        || IoError::invalid(path, format!("{what} key {k:?} is not a non-negative integer id"));
    match k {
        Yaml::Integer(i) => u32::try_from(*i).map_err(|_| bad()),
        Yaml::String(s) => s.parse::<u32>().map_err(|_| bad()),
        _ => Err(bad()),
    }
}

fn top_map<'a>(path: &Path, y: &'a Yaml) -> Result<&'a yaml_rust2::yaml::Hash> {
    match y {
        Yaml::Hash(h) => Ok(h),
        other => Err(IoError::invalid(
            path,
            format!("top level is {}, expected a mapping of ids", yaml_kind(other)),
        )),
    }
}

fn get<'a>(path: &Path, m: &'a yaml_rust2::yaml::Hash, ctx: &str, name: &str) -> Result<&'a Yaml> {
    m.get(&Yaml::String(name.to_string()))
        .ok_or_else(|| IoError::invalid(path, format!("{ctx}missing key \"{name}\"")))
}

fn nums(path: &Path, y: &Yaml, ctx: &str, name: &str, n: usize) -> Result<Vec<f64>> {
    let Yaml::Array(a) = y else {
        return Err(IoError::invalid(
            path,
            format!("{ctx}{name} is {}, expected a list of {n} numbers", yaml_kind(y)),
        ));
    };
    if a.len() != n {
        return Err(IoError::invalid(
            path,
            format!("{ctx}{name} has {} values, expected {n}", a.len()),
        ));
    }
    a.iter()
        .enumerate()
        .map(|(i, v)| match yaml_num(v) {
            Some(x) if x.is_finite() => Ok(x),
            _ => Err(IoError::invalid(
                path,
                format!("{ctx}{name}[{i}] is {} ({v:?}), expected a finite number", yaml_kind(v)),
            )),
        })
        .collect()
}

/// Reads a `gt.yml`: image index → instances (poses converted mm → m, rotations
/// checked and re-orthonormalised).
pub fn read_linemod_gt(path: &Path) -> Result<BTreeMap<u32, Vec<LinemodGt>>> {
    let y = read_yaml(path)?;
    let mut out = BTreeMap::new();
    for (k, v) in top_map(path, &y)? {
        let im = id_key(path, k, "image")?;
        let Yaml::Array(list) = v else {
            return Err(IoError::invalid(
                path,
                format!("image {im}: is {}, expected a list of instances", yaml_kind(v)),
            ));
        };
        let mut inst = Vec::with_capacity(list.len());
        for (i, e) in list.iter().enumerate() {
            let ctx = format!("image {im}, gt {i}: ");
            let Yaml::Hash(m) = e else {
                return Err(IoError::invalid(
                    path,
                    format!("{ctx}is {}, expected a mapping", yaml_kind(e)),
                ));
            };
            let obj = get(path, m, &ctx, "obj_id")?;
            let obj_id = match obj {
                Yaml::Integer(x) if *x >= 1 && *x <= i64::from(u32::MAX) => *x as u32,
                _ => {
                    return Err(IoError::invalid(
                        path,
                        format!("{ctx}obj_id is {obj:?}, expected an integer ≥ 1"),
                    ))
                }
            };
            let ctx = format!("image {im}, gt {i}, obj {obj_id}: ");
            let r = nums(path, get(path, m, &ctx, "cam_R_m2c")?, &ctx, "cam_R_m2c", 9)?;
            let t = nums(path, get(path, m, &ctx, "cam_t_m2c")?, &ctx, "cam_t_m2c", 3)?;
            let r = rotation(path, &r, &ctx, "cam_R_m2c")?;
            let obj_bb = match m.get(&Yaml::String("obj_bb".into())) {
                Some(b) => {
                    let v = nums(path, b, &ctx, "obj_bb", 4)?;
                    Some([v[0] as i32, v[1] as i32, v[2] as i32, v[3] as i32])
                }
                None => None,
            };
            let pose = Pose::new(r, Vector3::new(t[0], t[1], t[2]) / 1000.0);
            inst.push(LinemodGt { obj_id, pose, obj_bb });
        }
        out.insert(im, inst);
    }
    Ok(out)
}

/// Reads an `info.yml`: image index → K and depth scale.
pub fn read_linemod_info(path: &Path) -> Result<BTreeMap<u32, LinemodInfo>> {
    let y = read_yaml(path)?;
    let mut out = BTreeMap::new();
    for (k, v) in top_map(path, &y)? {
        let im = id_key(path, k, "image")?;
        let ctx = format!("image {im}: ");
        let Yaml::Hash(m) = v else {
            return Err(IoError::invalid(
                path,
                format!("{ctx}is {}, expected a mapping", yaml_kind(v)),
            ));
        };
        let kk = nums(path, get(path, m, &ctx, "cam_K")?, &ctx, "cam_K", 9)?;
        if kk[1] != 0.0
            || kk[3] != 0.0
            || kk[6] != 0.0
            || kk[7] != 0.0
            || kk[8] != 1.0
            || kk[0] <= 0.0
            || kk[4] <= 0.0
        {
            return Err(IoError::invalid(path, format!("{ctx}cam_K {kk:?} is not a pinhole K")));
        }
        let depth_scale = match m.get(&Yaml::String("depth_scale".into())) {
            Some(d) => match yaml_num(d) {
                Some(x) if x.is_finite() && x > 0.0 => x,
                _ => {
                    return Err(IoError::invalid(
                        path,
                        format!("{ctx}depth_scale is {d:?}, expected a number > 0"),
                    ))
                }
            },
            None => 1.0,
        };
        out.insert(im, LinemodInfo { k: (kk[0], kk[4], kk[2], kk[5]), depth_scale });
    }
    Ok(out)
}

/// Reads LineMOD's `models_info.yml` (mm) into metres: `{id: {diameter, min_x,
/// min_y, min_z, size_x, size_y, size_z}}`. No symmetries are stored there.
pub fn read_linemod_models_info(path: &Path) -> Result<BTreeMap<u32, ModelInfo>> {
    let y = read_yaml(path)?;
    let mut out = BTreeMap::new();
    for (k, v) in top_map(path, &y)? {
        let id = id_key(path, k, "object")?;
        let ctx = format!("object {id}: ");
        let Yaml::Hash(m) = v else {
            return Err(IoError::invalid(
                path,
                format!("{ctx}is {}, expected a mapping", yaml_kind(v)),
            ));
        };
        let f = |name: &str| -> Result<f64> {
            let y = get(path, m, &ctx, name)?;
            match yaml_num(y) {
                Some(x) if x.is_finite() => Ok(x / 1000.0),
                _ => Err(IoError::invalid(
                    path,
                    format!("{ctx}{name} is {}, expected a finite number (mm)", yaml_kind(y)),
                )),
            }
        };
        let diameter = f("diameter")?;
        if diameter <= 0.0 {
            return Err(IoError::invalid(path, format!("{ctx}diameter must be > 0")));
        }
        out.insert(
            id,
            ModelInfo {
                diameter,
                min: [f("min_x")?, f("min_y")?, f("min_z")?],
                size: [f("size_x")?, f("size_y")?, f("size_z")?],
                symmetries_discrete: Vec::new(),
                symmetries_continuous: Vec::new(),
            },
        );
    }
    Ok(out)
}

/// Reads a LineMOD mask: 8-bit gray or RGB(A), object where any channel > 127.
pub fn read_linemod_mask(path: &Path) -> Result<Mask> {
    let bytes = read_bytes(path)?;
    let img = image::load_from_memory(&bytes)
        .map_err(|e| IoError::parse(path, format!("cannot decode mask image: {e}")))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let rgb = img.to_rgb8();
    let data = rgb.pixels().map(|p| p.0.iter().any(|&c| c > 127)).collect();
    Ok(Mask { width: w, height: h, data })
}

/// One object folder's `gt.yml` and optional `info.yml`, keyed by image index.
type ObjectFolder = (BTreeMap<u32, Vec<LinemodGt>>, Option<BTreeMap<u32, LinemodInfo>>);

/// A preprocessed LineMOD dataset. All `gt.yml` / `info.yml` files are read at
/// [`open`](Self::open).
#[derive(Debug, Clone)]
pub struct LinemodDataset {
    root: PathBuf,
    /// Object number → (gt, info).
    objects: BTreeMap<u32, ObjectFolder>,
    split: Option<String>,
}

impl LinemodDataset {
    /// Opens `root`: every `data/NN/` with a `gt.yml` is an object.
    pub fn open(root: &Path) -> Result<Self> {
        let data = root.join("data");
        if !data.is_dir() {
            return Err(IoError::NotFound { path: data });
        }
        let mut objects = BTreeMap::new();
        for d in crate::bop::read_dir_sorted(&data)? {
            let Some(n) = d.file_name().and_then(|n| n.to_str()) else { continue };
            let Ok(obj) = n.parse::<u32>() else { continue };
            let gt_p = d.join("gt.yml");
            if !gt_p.is_file() {
                continue;
            }
            let gt = read_linemod_gt(&gt_p)?;
            let info_p = d.join("info.yml");
            let info = if info_p.is_file() { Some(read_linemod_info(&info_p)?) } else { None };
            objects.insert(obj, (gt, info));
        }
        if objects.is_empty() {
            return Err(IoError::invalid(&data, "no object folder data/NN/ with a gt.yml"));
        }
        Ok(LinemodDataset { root: root.to_path_buf(), objects, split: None })
    }

    /// Restricts [`frame_ids`](crate::RgbdDataset::frame_ids) to the images listed in
    /// each object's `train.txt` or `test.txt` (`split` = `"train"` / `"test"`).
    pub fn with_split(mut self, split: &str) -> Self {
        self.split = Some(split.to_string());
        self
    }

    /// The object folder of object `obj`.
    pub fn object_dir(&self, obj: u32) -> PathBuf {
        self.root.join("data").join(format!("{obj:02}"))
    }

    /// Reads `data/NN/{split}.txt`: image indices, one per line.
    pub fn split_list(&self, obj: u32, split: &str) -> Result<Vec<u32>> {
        let p = self.object_dir(obj).join(format!("{split}.txt"));
        crate::ycb::read_list_txt(&p)?
            .iter()
            .enumerate()
            .map(|(i, l)| {
                l.parse::<u32>().map_err(|_| {
                    IoError::parse(&p, format!("line {}: \"{l}\" is not an image index", i + 1))
                })
            })
            .collect()
    }

    /// The ground truth of object `obj`'s folder (image → instances).
    pub fn gt(&self, obj: u32) -> Option<&BTreeMap<u32, Vec<LinemodGt>>> {
        self.objects.get(&obj).map(|o| &o.0)
    }

    /// `models/models_info.yml`, in metres.
    pub fn models_info(&self) -> Result<BTreeMap<u32, ModelInfo>> {
        read_linemod_models_info(&self.root.join("models").join("models_info.yml"))
    }

    /// Loads image `im` of object folder `obj`: `rgb/IIII.png`, `depth/IIII.png`
    /// (mm × depth_scale → metres), K from `info.yml` (else [`LINEMOD_K`]), every
    /// `gt.yml` instance; the folder's own object gets `mask/IIII.png` as its
    /// visible mask.
    pub fn load(&self, obj: u32, im: u32) -> Result<Frame> {
        let dir = self.object_dir(obj);
        let (gt, info) =
            self.objects.get(&obj).ok_or_else(|| IoError::NotFound { path: dir.join("gt.yml") })?;
        let gt_p = dir.join("gt.yml");
        let entries = gt
            .get(&im)
            .ok_or_else(|| IoError::invalid(&gt_p, format!("no entry for image {im}")))?;
        let info = match info {
            Some(m) => Some(*m.get(&im).ok_or_else(|| {
                IoError::invalid(&dir.join("info.yml"), format!("no entry for image {im}"))
            })?),
            None => None,
        };
        let (k, depth_scale) = info.map(|i| (i.k, i.depth_scale)).unwrap_or((LINEMOD_K, 1.0));
        let stem = format!("{im:04}");
        let rgb = crate::images::read_rgb(&dir.join("rgb").join(format!("{stem}.png")))?;
        let depth_p = dir.join("depth").join(format!("{stem}.png"));
        let depth = crate::images::read_depth(&depth_p, depth_scale)?;
        let size = (rgb.width, rgb.height);
        if (depth.width, depth.height) != size {
            return Err(IoError::invalid(
                &depth_p,
                format!(
                    "size mismatch: depth is {}×{} but rgb is {}×{}",
                    depth.width, depth.height, size.0, size.1
                ),
            ));
        }
        let mask_p = dir.join("mask").join(format!("{stem}.png"));
        let mut mask = if mask_p.is_file() { Some(read_linemod_mask(&mask_p)?) } else { None };
        if let Some(m) = &mask {
            if (m.width, m.height) != size {
                return Err(IoError::invalid(
                    &mask_p,
                    format!(
                        "size mismatch: mask is {}×{} but rgb is {}×{}",
                        m.width, m.height, size.0, size.1
                    ),
                ));
            }
        }
        let intrinsics =
            Intrinsics { fx: k.0, fy: k.1, cx: k.2, cy: k.3, width: size.0, height: size.1 };
        let gt = entries
            .iter()
            .enumerate()
            .map(|(i, e)| GtInstance {
                obj_id: e.obj_id,
                gt_index: i,
                pose: e.pose,
                mask_visib: if e.obj_id == obj { mask.take() } else { None },
                visib_fract: None,
            })
            .collect();
        Ok(Frame { scene_id: obj, im_id: im, rgb, depth, intrinsics, gt })
    }
}

/// FFB6D's LineMOD object names and ids (`obj_dict` of its LineMOD loader), for the
/// folders of `renders/` and `fuse/`.
pub const LINEMOD_NAMES: [(&str, u32); 15] = [
    ("ape", 1),
    ("benchvise", 2),
    ("bowl", 3),
    ("cam", 4),
    ("can", 5),
    ("cat", 6),
    ("cup", 7),
    ("driller", 8),
    ("duck", 9),
    ("eggbox", 10),
    ("glue", 11),
    ("holepuncher", 12),
    ("iron", 13),
    ("lamp", 14),
    ("phone", 15),
];

/// The splits of FFB6D's synthetic LineMOD frames: `renders/<name>/N.pkl` (one object
/// rendered on a background) and `fuse/<name>/N.pkl` (several objects cut out and
/// pasted together), written by ethnhe/raster_triangle.
pub const SYNTHETIC_SPLITS: [&str; 2] = ["renders", "fuse"];

impl LinemodDataset {
    /// `root/<split>/<name>/`, for a split of [`SYNTHETIC_SPLITS`] and an object id.
    fn synthetic_dir(&self, split: &str, obj: u32) -> Option<PathBuf> {
        let name = LINEMOD_NAMES.iter().find(|(_, id)| *id == obj)?.0;
        Some(self.root.join(split).join(name))
    }

    /// The frame numbers `N` of `root/<split>/<name>/N.pkl`, sorted.
    fn synthetic_frames(&self, split: &str, obj: u32) -> Result<Vec<u32>> {
        let Some(dir) = self.synthetic_dir(split, obj).filter(|d| d.is_dir()) else {
            return Ok(Vec::new());
        };
        let mut out: Vec<u32> = crate::bop::read_dir_sorted(&dir)?
            .iter()
            .filter(|p| p.extension().is_some_and(|x| x == "pkl"))
            .filter_map(|p| p.file_stem()?.to_str()?.parse().ok())
            .collect();
        out.sort_unstable();
        Ok(out)
    }

    /// Loads FFB6D's synthetic frame `root/<split>/<name>/<im>.pkl`: a pickled dict
    /// of `rgb` (H×W×3 uint8), `depth` (H×W, metres), `mask` (H×W uint8: the
    /// object > 0 in renders, the object's id in fused frames), `K` (3×3), `RT`
    /// (3×4 model→camera, metres) and `rnd_typ`. One GT instance: the object.
    pub fn load_synthetic(&self, split: &str, obj: u32, im: u32) -> Result<Frame> {
        let dir = self
            .synthetic_dir(split, obj)
            .ok_or_else(|| IoError::invalid(&self.root, format!("no LineMOD object {obj}")))?;
        let path = dir.join(format!("{im}.pkl"));
        let v = crate::pickle::read_pickle(&path)?;
        let field =
            |k: &str| v.get(k).ok_or_else(|| IoError::invalid(&path, format!("no '{k}' entry")));
        let array = |k: &str| -> Result<&crate::pickle::NdArray> {
            match field(k)? {
                crate::pickle::Value::Array(a) => Ok(a),
                _ => Err(IoError::invalid(&path, format!("'{k}' is not a numpy array"))),
            }
        };
        let floats = |k: &str| -> Result<(Vec<usize>, Vec<f64>)> {
            let a = array(k)?;
            let v = a.to_f64().ok_or_else(|| {
                IoError::invalid(&path, format!("'{k}' has element type {}", a.dtype))
            })?;
            Ok((a.shape.clone(), v))
        };
        let (ds, depth) = floats("depth")?;
        let (rs, rgb) = floats("rgb")?;
        let (ms, mask) = floats("mask")?;
        let (ks, k) = floats("K")?;
        let (ts, rt) = floats("RT")?;
        let [h, w] = ds[..] else {
            return Err(IoError::invalid(&path, format!("depth has shape {ds:?}, not H×W")));
        };
        if rs != [h, w, 3] && rs.get(..2) != Some(&[h, w][..]) {
            return Err(IoError::invalid(&path, format!("rgb has shape {rs:?}, depth {ds:?}")));
        }
        let channels = rs.get(2).copied().unwrap_or(0);
        if channels < 3 || rs.len() != 3 {
            return Err(IoError::invalid(&path, format!("rgb has shape {rs:?}, not H×W×3")));
        }
        if ms[..] != [h, w] && ms.get(..2) != Some(&[h, w][..]) {
            return Err(IoError::invalid(&path, format!("mask has shape {ms:?}, depth {ds:?}")));
        }
        if ks != [3, 3] || ts != [3, 4] {
            return Err(IoError::invalid(
                &path,
                format!("K is {ks:?} and RT {ts:?}; need 3×3 and 3×4"),
            ));
        }
        if depth.iter().any(|z| !z.is_finite() || *z < 0.0) {
            return Err(IoError::invalid(&path, "depth holds negative or non-finite values"));
        }
        let fuse = matches!(field("rnd_typ"), Ok(crate::pickle::Value::Str(t)) if t == "fuse");
        let mut img = Rgb8::new(w, h);
        for (i, px) in img.data.chunks_exact_mut(3).enumerate() {
            for c in 0..3 {
                px[c] = rgb[i * channels + c].clamp(0.0, 255.0) as u8;
            }
        }
        let mchan = ms.get(2).copied().unwrap_or(1);
        let mut m = Mask::new(w, h);
        for (i, o) in m.data.iter_mut().enumerate() {
            let l = mask[i * mchan];
            *o = if fuse { l == obj as f64 } else { l > 0.0 };
        }
        let r =
            nalgebra::Matrix3::new(rt[0], rt[1], rt[2], rt[4], rt[5], rt[6], rt[8], rt[9], rt[10]);
        let t = nalgebra::Vector3::new(rt[3], rt[7], rt[11]);
        let intrinsics = Intrinsics { fx: k[0], fy: k[4], cx: k[2], cy: k[5], width: w, height: h };
        let depth =
            DepthMap { width: w, height: h, data: depth.iter().map(|&z| z as f32).collect() };
        let gt = vec![GtInstance {
            obj_id: obj,
            gt_index: 0,
            pose: Pose { r, t },
            mask_visib: Some(m),
            visib_fract: None,
        }];
        Ok(Frame { scene_id: obj, im_id: im, rgb: img, depth, intrinsics, gt })
    }
}

impl crate::dataset::RgbdDataset for LinemodDataset {
    fn name(&self) -> &str {
        "linemod"
    }

    fn root(&self) -> &Path {
        &self.root
    }

    /// Split `data`, scene = object folder number, image = index; all `gt.yml`
    /// images, or the `train.txt` / `test.txt` ones after `with_split`. Then FFB6D's
    /// synthetic frames where present: splits `renders` and `fuse` (scene = object
    /// id, image = N of `N.pkl`; lists do not apply to them).
    fn frame_ids(&self) -> Result<Vec<crate::dataset::FrameId>> {
        let mut out = Vec::new();
        for (&obj, (gt, _)) in &self.objects {
            let ims: Vec<u32> = match &self.split {
                Some(s) => self.split_list(obj, s)?,
                None => gt.keys().copied().collect(),
            };
            out.extend(ims.into_iter().map(|image| crate::dataset::FrameId {
                split: "data".into(),
                scene: obj,
                image,
            }));
        }
        for split in SYNTHETIC_SPLITS {
            for (_, obj) in LINEMOD_NAMES {
                for image in self.synthetic_frames(split, obj)? {
                    out.push(crate::dataset::FrameId { split: split.into(), scene: obj, image });
                }
            }
        }
        Ok(out)
    }

    fn load_frame(&self, id: &crate::dataset::FrameId) -> Result<Frame> {
        match id.split.as_str() {
            "data" => self.load(id.scene, id.image),
            s if SYNTHETIC_SPLITS.contains(&s) => self.load_synthetic(s, id.scene, id.image),
            _ => Err(IoError::invalid(
                &self.root,
                format!("frame {id}: LineMOD frames have split data, renders or fuse"),
            )),
        }
    }

    /// The object folders `data/NN/`.
    fn object_ids(&self) -> Result<Vec<u32>> {
        Ok(self.objects.keys().copied().collect())
    }

    /// `models/obj_NN.ply` (mm in the file), extent-checked.
    fn model(&self, obj_id: u32) -> Result<Mesh> {
        crate::dataset::read_model_ply(&self.model_path(obj_id), LengthUnit::Millimetre)
    }

    fn model_path(&self, obj_id: u32) -> PathBuf {
        self.root.join("models").join(format!("obj_{obj_id:02}.ply"))
    }
}
