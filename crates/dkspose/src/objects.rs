//! The object set a model is trained for: ids, names, symmetry flags, keypoints and
//! model points, read from an objects directory.
//!
//! Layout of an objects directory (what `dkspose objects` writes for the built-in set,
//! and what a user provides for their own objects):
//! - `models/obj_%06d.ply` (millimetres) and `models/models_info.json` (BOP);
//! - `keypoints/obj_%06d_8_kps.txt` (FFB6D format, metres, model frame) and optionally
//!   `keypoints/obj_%06d_center.txt` (one row; default: the bbox centre);
//! - optionally `objects.json`: `[{"obj_id": 1, "name": "...", "symmetric": false}, ...]`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dks_geom::Mesh;
use nalgebra::Vector3;
use rgbd_io::{LengthUnit, ModelInfo};

use crate::{Error, Result};

/// One object of the set.
#[derive(Debug, Clone)]
pub struct ObjectEntry {
    /// The object's id (BOP `obj_id`, YCB-Video class index).
    pub obj_id: u32,
    /// The object's name (e.g. `025_mug`; `obj_000001` when none is given).
    pub name: String,
    /// Evaluated with ADD-S in ADD(S) (symmetric object).
    pub symmetric: bool,
    /// Keypoints in the model frame (m), FFB6D order.
    pub keypoints: Vec<Vector3<f64>>,
    /// The object centre in the model frame (m).
    pub center: Vector3<f64>,
    /// Model points used by the metrics (m): every vertex of the model (ADD-S and MSSD
    /// search them with a KD-tree), as the BOP toolkit and FFB6D evaluate.
    pub metric_points: Vec<Vector3<f64>>,
    /// Diameter and extent of the model (BOP `models_info.json`, m).
    pub info: ModelInfo,
    /// The model's mesh (m, model frame); empty when the set was loaded without meshes.
    pub mesh: Mesh,
}

/// The ordered object set. Class index `c` (1-based; 0 = background) is
/// `entries[c - 1]`.
#[derive(Debug, Clone)]
pub struct ObjectSet {
    /// The objects directory the set was loaded from.
    pub dir: PathBuf,
    /// The objects in class order.
    pub entries: Vec<ObjectEntry>,
}

/// Where [`ObjectSet::load_with`] takes the objects' meshes from.
#[derive(Debug, Clone, Copy)]
pub enum Meshes<'a> {
    /// `models/obj_ID.ply` of the directory (an error names a missing one).
    Here,
    /// `models/obj_ID.ply` where present, else `<dir>/obj_ID.ply` (a BOP models
    /// directory, mm), `<dir>/<name>/textured.obj` or `<dir>/<name>.obj` (metres).
    From(&'a Path),
    /// Names, keypoints and model info only: absent meshes stay empty (no vertices,
    /// no metric points). For object sets used only to match a model's objects by id.
    NotNeeded,
}

#[derive(serde::Deserialize)]
struct ObjectsJsonEntry {
    obj_id: u32,
    name: String,
    #[serde(default)]
    symmetric: bool,
}

impl ObjectSet {
    /// Reads an objects directory (see the module docs).
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_with(dir, Meshes::Here)
    }

    /// [`ObjectSet::load`], taking the mesh of an object whose `models/obj_ID.ply` is
    /// absent (a model shipped without meshes, whose licence is not ours) from
    /// `meshes`: `obj_ID.ply` (a BOP models directory, mm), else `<name>/textured.obj`
    /// or `<name>.obj` in metres (YCB-Video's `models/` layout), `<name>` from
    /// objects.json. Errors name the missing files.
    pub fn load_with_meshes(dir: &Path, meshes: Option<&Path>) -> Result<Self> {
        Self::load_with(dir, meshes.map_or(Meshes::Here, Meshes::From))
    }

    /// Reads an objects directory, with the meshes as `meshes` says.
    pub fn load_with(dir: &Path, meshes: Meshes<'_>) -> Result<Self> {
        let models_dir = dir.join("models");
        let info_path = models_dir.join("models_info.json");
        let infos = rgbd_io::read_models_info(&info_path)?;
        if infos.is_empty() {
            return Err(Error::invalid(&info_path, "no objects listed"));
        }
        let names: BTreeMap<u32, (String, bool)> = {
            let p = dir.join("objects.json");
            if p.exists() {
                let text = std::fs::read_to_string(&p)
                    .map_err(|source| Error::File { path: p.clone(), source })?;
                let list: Vec<ObjectsJsonEntry> = serde_json::from_str(&text)
                    .map_err(|source| Error::Json { path: p.clone(), source })?;
                list.into_iter().map(|e| (e.obj_id, (e.name, e.symmetric))).collect()
            } else {
                BTreeMap::new()
            }
        };
        let mut entries = Vec::new();
        for (&obj_id, info) in &infos {
            let ply = models_dir.join(format!("obj_{obj_id:06}.ply"));
            let bop_ply = match meshes {
                Meshes::From(m) => Some(m.join(format!("obj_{obj_id:06}.ply"))),
                _ => None,
            };
            let mesh = match (ply.is_file(), meshes, names.get(&obj_id)) {
                (false, Meshes::NotNeeded, _) => Mesh::default(),
                (false, Meshes::From(_), _) if bop_ply.as_ref().is_some_and(|p| p.is_file()) => {
                    let p = bop_ply.as_deref().unwrap_or(&ply);
                    rgbd_io::read_ply(p, LengthUnit::Millimetre)?
                }
                (false, Meshes::From(m), Some((name, _))) => {
                    let tex = m.join(name).join("textured.obj");
                    let obj = if tex.is_file() { tex } else { m.join(format!("{name}.obj")) };
                    if !obj.is_file() {
                        return Err(Error::invalid(
                            dir,
                            format!(
                                "no mesh for object {obj_id} ({name}): neither {}, {} nor {}",
                                m.join(format!("obj_{obj_id:06}.ply")).display(),
                                m.join(name).join("textured.obj").display(),
                                obj.display()
                            ),
                        ));
                    }
                    rgbd_io::obj::read_obj(&obj, 1.0)?
                }
                (false, Meshes::Here, _) => return Err(Error::MeshesNotShipped { path: ply }),
                _ => rgbd_io::read_ply(&ply, LengthUnit::Millimetre)?,
            };
            if mesh.vertices.len() < 4 && !matches!(meshes, Meshes::NotNeeded) {
                return Err(Error::invalid(&ply, "fewer than 4 vertices"));
            }
            let kp_path = dir.join("keypoints").join(format!("obj_{obj_id:06}_8_kps.txt"));
            let kps = rgbd_io::read_keypoints_txt(&kp_path)?;
            if kps.len() < 3 {
                return Err(Error::invalid(
                    &kp_path,
                    format!("{} keypoints, need at least 3", kps.len()),
                ));
            }
            let ctr_path = dir.join("keypoints").join(format!("obj_{obj_id:06}_center.txt"));
            let center = if ctr_path.exists() {
                let c = rgbd_io::read_keypoints_txt(&ctr_path)?;
                match c.first() {
                    Some(c) => Vector3::new(c[0], c[1], c[2]),
                    None => return Err(Error::invalid(&ctr_path, "empty centre file")),
                }
            } else {
                let (lo, hi) = mesh.bbox();
                Vector3::new(
                    (lo[0] + hi[0]) as f64 / 2.0,
                    (lo[1] + hi[1]) as f64 / 2.0,
                    (lo[2] + hi[2]) as f64 / 2.0,
                )
            };
            let (name, sym_flag) =
                names.get(&obj_id).cloned().unwrap_or_else(|| (format!("obj_{obj_id:06}"), false));
            let symmetric = sym_flag
                || !info.symmetries_continuous.is_empty()
                || !info.symmetries_discrete.is_empty();
            let metric_points = mesh.vertices.iter().map(dks_geom::v3).collect::<Vec<_>>();
            entries.push(ObjectEntry {
                obj_id,
                name,
                symmetric,
                keypoints: kps.iter().map(|k| Vector3::new(k[0], k[1], k[2])).collect(),
                center,
                metric_points,
                info: info.clone(),
                mesh,
            });
        }
        let n_kps = entries[0].keypoints.len();
        if let Some(bad) = entries.iter().find(|e| e.keypoints.len() != n_kps) {
            return Err(Error::invalid(dir, format!(
                "object {} has {} keypoints but object {} has {n_kps}; all objects need the same count",
                bad.obj_id,
                bad.keypoints.len(),
                entries[0].obj_id
            )));
        }
        Ok(ObjectSet { dir: dir.to_path_buf(), entries })
    }

    /// The objects as rgbd-io models (mesh in metres + BOP model info), e.g. for the
    /// synthetic generator.
    pub fn models(&self) -> Vec<rgbd_io::ObjectModel> {
        self.entries
            .iter()
            .map(|e| rgbd_io::ObjectModel {
                obj_id: e.obj_id,
                mesh: e.mesh.clone(),
                info: e.info.clone(),
            })
            .collect()
    }

    /// Number of classes including background.
    pub fn n_classes(&self) -> usize {
        self.entries.len() + 1
    }

    /// Keypoints per object (without the centre).
    pub fn n_kps(&self) -> usize {
        self.entries.first().map_or(0, |e| e.keypoints.len())
    }

    /// Class index (1-based) of an object id.
    pub fn class_of(&self, obj_id: u32) -> Option<u32> {
        self.entries.iter().position(|e| e.obj_id == obj_id).map(|i| i as u32 + 1)
    }

    /// The entry of a class index (1-based).
    pub fn by_class(&self, class: u32) -> Option<&ObjectEntry> {
        (class as usize).checked_sub(1).and_then(|i| self.entries.get(i))
    }

    /// The entry of an object id.
    pub fn by_id(&self, obj_id: u32) -> Option<&ObjectEntry> {
        self.entries.iter().find(|e| e.obj_id == obj_id)
    }

    /// A BOP dataset's own models for the objects of a model's set `model` (e.g. a
    /// shipped model's compact objects): `root/models/models_info.json` and
    /// `obj_ID.ply` (mm) for the metrics and ICP, the model's keypoints, centres and
    /// names, symmetric when the model says so or models_info.json lists symmetries.
    /// For scoring a model on a BOP dataset that has no keypoint files. Errors name an
    /// id the dataset lacks and the missing or broken file.
    pub fn from_bop_models(root: &Path, model: &ObjectSet) -> Result<Self> {
        let models_dir = root.join("models");
        let info_path = models_dir.join("models_info.json");
        let infos = rgbd_io::read_models_info(&info_path)?;
        let mut entries = Vec::new();
        for m in &model.entries {
            let Some(info) = infos.get(&m.obj_id) else {
                return Err(Error::ObjectNotInDataset {
                    obj_id: m.obj_id,
                    name: m.name.clone(),
                    model_dir: model.dir.clone(),
                    dataset_dir: root.to_path_buf(),
                });
            };
            let ply = models_dir.join(format!("obj_{:06}.ply", m.obj_id));
            let mesh = rgbd_io::read_ply(&ply, LengthUnit::Millimetre)?;
            if mesh.vertices.len() < 4 {
                return Err(Error::invalid(&ply, "fewer than 4 vertices"));
            }
            entries.push(ObjectEntry {
                obj_id: m.obj_id,
                name: m.name.clone(),
                symmetric: m.symmetric
                    || !info.symmetries_continuous.is_empty()
                    || !info.symmetries_discrete.is_empty(),
                keypoints: m.keypoints.clone(),
                center: m.center,
                metric_points: mesh.vertices.iter().map(dks_geom::v3).collect(),
                info: info.clone(),
                mesh,
            });
        }
        Ok(ObjectSet { dir: models_dir, entries })
    }

    /// The YCB-Video classes as an object set: `models/<name>/points.xyz` of the
    /// dataset for the metrics and the boxes, FFB6D's `<name>_8_kps.txt` keypoints from
    /// `keypoints_dir`, and the centre as the mean of `<name>_corners.txt`. Object id =
    /// 1-based class id of `classes.txt`; classes 13, 16, 19, 20, 21 are symmetric
    /// (FFB6D's `ycb_sym_cls_ids`). Errors name the missing or bad file.
    pub fn from_ycb(ds: &rgbd_io::YcbDataset, keypoints_dir: &Path) -> Result<Self> {
        use rgbd_io::RgbdDataset;
        const SYMMETRIC: [u32; 5] = [13, 16, 19, 20, 21];
        let mut entries = Vec::new();
        for (i, name) in ds.classes().iter().enumerate() {
            let id = i as u32 + 1;
            let pts_path = ds.root().join("models").join(name).join("points.xyz");
            let pts = rgbd_io::ycb::read_points_xyz(&pts_path)?;
            let kps =
                rgbd_io::read_keypoints_txt(&keypoints_dir.join(format!("{name}_8_kps.txt")))?;
            let corners_path = keypoints_dir.join(format!("{name}_corners.txt"));
            let corners = rgbd_io::read_corners_txt(&corners_path)?;
            if corners.is_empty() || pts.is_empty() {
                return Err(Error::invalid(
                    if pts.is_empty() { &pts_path } else { &corners_path },
                    format!("no points for class {name}"),
                ));
            }
            let center = corners.iter().map(|c| Vector3::from(*c)).sum::<Vector3<f64>>()
                / corners.len() as f64;
            let verts: Vec<[f32; 3]> = pts.iter().map(|p| p.map(|v| v as f32)).collect();
            let mesh = Mesh { vertices: verts.clone(), ..Default::default() };
            let (lo, hi) = mesh.bbox();
            entries.push(ObjectEntry {
                obj_id: id,
                name: name.clone(),
                symmetric: SYMMETRIC.contains(&id),
                keypoints: kps.iter().map(|k| Vector3::from(*k)).collect(),
                center,
                metric_points: pts.iter().map(|p| Vector3::from(*p)).collect(),
                info: ModelInfo {
                    diameter: dks_geom::points_diameter(&verts),
                    min: lo.map(f64::from),
                    size: [0, 1, 2].map(|k| f64::from(hi[k] - lo[k])),
                    symmetries_discrete: Vec::new(),
                    symmetries_continuous: Vec::new(),
                },
                mesh,
            });
        }
        Ok(ObjectSet { dir: keypoints_dir.to_path_buf(), entries })
    }

    /// Copies the objects directory this set was read from to `dst` (models, model
    /// info, keypoints, objects.json), each file written atomically, so that a training
    /// run or a shipped model carries the object set it was trained for.
    pub fn snapshot_to(&self, dst: &Path) -> Result<()> {
        let src = &self.dir;
        let mut files = vec![PathBuf::from("models/models_info.json")];
        for e in &self.entries {
            let id = e.obj_id;
            files.push(format!("models/obj_{id:06}.ply").into());
            // The PLY names its texture (`comment TextureFile`) when it has one.
            let tex = format!("models/obj_{id:06}_texture.png");
            if src.join(&tex).is_file() {
                files.push(tex.into());
            }
            for kind in ["8_kps", "center", "corners"] {
                files.push(format!("keypoints/obj_{id:06}_{kind}.txt").into());
            }
        }
        files.push("objects.json".into());
        for rel in files {
            let from = src.join(&rel);
            if !from.exists() && rel.extension().is_some_and(|x| x == "txt" || x == "json") {
                if rel.to_string_lossy().contains("_8_kps") {
                    return Err(Error::invalid(&from, "missing"));
                }
                continue; // optional files
            }
            let bytes = std::fs::read(&from)
                .map_err(|source| Error::File { path: from.clone(), source })?;
            rgbd_io::atomic_write(&dst.join(&rel), &bytes)?;
        }
        Ok(())
    }

    /// LineMOD's protocol: eggbox (object 10) and glue (11) are evaluated with ADD-S
    /// (as in PVN3D / FFB6D). Marks them symmetric; returns the ids changed.
    pub fn apply_linemod_symmetries(&mut self) -> Vec<u32> {
        let mut changed = Vec::new();
        for e in &mut self.entries {
            if [10, 11].contains(&e.obj_id) && !e.symmetric {
                e.symmetric = true;
                changed.push(e.obj_id);
            }
        }
        changed
    }

    /// Writes this set as a compact objects directory at `dst`: the meshes' vertices and
    /// faces only (no colours, UVs or textures: what prediction and evaluation use),
    /// model info, keypoints, centres and objects.json. For shipping a model. With
    /// `with_meshes == false` no mesh is written (meshes under someone else's licence):
    /// [`ObjectSet::load_with_meshes`] then takes them from the user's copy.
    pub fn write_compact(&self, dst: &Path, with_meshes: bool) -> Result<()> {
        let mut infos = BTreeMap::new();
        let mut list = Vec::new();
        std::fs::create_dir_all(dst.join("models"))
            .map_err(|source| Error::File { path: dst.to_path_buf(), source })?;
        for e in &self.entries {
            let id = e.obj_id;
            let mesh = Mesh {
                vertices: e.mesh.vertices.clone(),
                faces: e.mesh.faces.clone(),
                ..Default::default()
            };
            let ply = dst.join("models").join(format!("obj_{id:06}.ply"));
            if with_meshes {
                rgbd_io::write_ply(&ply, &mesh, LengthUnit::Millimetre)?;
            }
            infos.insert(id, e.info.clone());
            let kps: Vec<[f64; 3]> = e.keypoints.iter().map(|k| [k.x, k.y, k.z]).collect();
            let kp_dir = dst.join("keypoints");
            rgbd_io::write_keypoints_txt(&kp_dir.join(format!("obj_{id:06}_8_kps.txt")), &kps)?;
            let c = [[e.center.x, e.center.y, e.center.z]];
            rgbd_io::write_keypoints_txt(&kp_dir.join(format!("obj_{id:06}_center.txt")), &c)?;
            list.push(serde_json::json!({"obj_id": id, "name": e.name, "symmetric": e.symmetric}));
        }
        rgbd_io::write_models_info(&dst.join("models").join("models_info.json"), &infos)?;
        let text = serde_json::to_vec_pretty(&list)
            .map_err(|source| Error::Json { path: dst.join("objects.json"), source })?;
        rgbd_io::atomic_write(&dst.join("objects.json"), &text)?;
        Ok(())
    }

    /// The entries of `self` (a dataset's object set, e.g. YCB-Video's 21 classes) for
    /// the objects of a model's set `model`, matched by id, in `model`'s order, with the
    /// model's keypoints and centre (what the network predicts). Errors when an id of
    /// `model` is missing here or names differ (both named), so that a model is never
    /// scored against the wrong object.
    pub fn restrict_to(&self, model: &ObjectSet) -> Result<ObjectSet> {
        let mut entries = Vec::new();
        for m in &model.entries {
            let Some(d) = self.by_id(m.obj_id) else {
                return Err(Error::ObjectNotInDataset {
                    obj_id: m.obj_id,
                    name: m.name.clone(),
                    model_dir: model.dir.clone(),
                    dataset_dir: self.dir.clone(),
                });
            };
            let generic = |n: &str| n.starts_with("obj_");
            if d.name != m.name && !generic(&d.name) && !generic(&m.name) {
                return Err(Error::ObjectNameMismatch {
                    obj_id: m.obj_id,
                    model_name: m.name.clone(),
                    dataset_name: d.name.clone(),
                });
            }
            let mut e = d.clone();
            e.keypoints = m.keypoints.clone();
            e.center = m.center;
            entries.push(e);
        }
        Ok(ObjectSet { dir: self.dir.clone(), entries })
    }
}

/// The object set stored beside a checkpoint (`<checkpoint dir>/objects/`, written by
/// `dkspose train` and part of every shipped model), if there is one.
/// For FFB6D runs (`RUN/checkpoints/*.safetensors`) the run directory is looked at too.
pub fn objects_beside(checkpoint: &Path) -> Option<PathBuf> {
    let parent = checkpoint.parent()?;
    [Some(parent), parent.parent()]
        .into_iter()
        .flatten()
        .map(|d| d.join("objects"))
        .find(|d| d.join("models").join("models_info.json").is_file())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn builtin(dir: &Path) -> ObjectSet {
        dks_synth::objects::write_builtin_objects(dir).unwrap_or_else(|e| panic!("{e}"));
        ObjectSet::load(dir).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn snapshot_round_trips_and_restrict_matches_by_id() {
        let root = std::env::temp_dir().join(format!("dkspose-objset-{}", std::process::id()));
        let set = builtin(&root.join("a"));
        set.snapshot_to(&root.join("b")).unwrap_or_else(|e| panic!("{e}"));
        let back = ObjectSet::load(&root.join("b")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(back.entries.len(), set.entries.len());
        for (x, y) in back.entries.iter().zip(&set.entries) {
            assert_eq!((x.obj_id, &x.name, x.symmetric), (y.obj_id, &y.name, y.symmetric));
            assert_eq!(x.keypoints, y.keypoints);
            assert_eq!(x.mesh.vertices, y.mesh.vertices);
        }
        set.write_compact(&root.join("c"), true).unwrap_or_else(|e| panic!("{e}"));
        let c = ObjectSet::load(&root.join("c")).unwrap_or_else(|e| panic!("{e}"));
        // Without meshes: loading needs them from elsewhere, and says so.
        set.write_compact(&root.join("d"), false).unwrap_or_else(|e| panic!("{e}"));
        let err = ObjectSet::load(&root.join("d")).unwrap_err().to_string();
        assert!(err.contains("obj_000001.ply") && err.contains("--meshes"), "{err}");
        let meshes = root.join("meshes");
        for e in &set.entries {
            let m = Mesh {
                vertices: e.mesh.vertices.clone(),
                faces: e.mesh.faces.clone(),
                ..Default::default()
            };
            let p = meshes.join(format!("{}.obj", e.name));
            std::fs::create_dir_all(&meshes).unwrap_or_else(|e| panic!("{e}"));
            let mut text = String::new();
            for v in &m.vertices {
                text.push_str(&format!("v {} {} {}\n", v[0], v[1], v[2]));
            }
            for f in &m.faces {
                text.push_str(&format!("f {} {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1));
            }
            std::fs::write(&p, text).unwrap_or_else(|e| panic!("{e}"));
        }
        let d = ObjectSet::load_with_meshes(&root.join("d"), Some(&meshes))
            .unwrap_or_else(|e| panic!("{e}"));
        for (x, y) in d.entries.iter().zip(&set.entries) {
            // The OBJ reader may renumber vertices: compare the triangles' corners.
            assert_eq!(x.mesh.faces.len(), y.mesh.faces.len(), "{}", x.name);
            let corner = |m: &Mesh, f: &[u32; 3], k: usize| m.vertices[f[k] as usize];
            for (f, g) in x.mesh.faces.iter().zip(&y.mesh.faces) {
                for k in 0..3 {
                    let (a, b) = (corner(&x.mesh, f, k), corner(&y.mesh, g, k));
                    assert!((0..3).all(|i| (a[i] - b[i]).abs() < 1e-6), "{}: face corner", x.name);
                }
            }
            assert_eq!(
                x.keypoints,
                c.by_id(x.obj_id).map(|o| o.keypoints.clone()).unwrap_or_default()
            );
        }
        std::fs::remove_file(meshes.join(format!("{}.obj", set.entries[0].name)))
            .unwrap_or_else(|e| panic!("{e}"));
        let err =
            ObjectSet::load_with_meshes(&root.join("d"), Some(&meshes)).unwrap_err().to_string();
        assert!(err.contains("no mesh for object") && err.contains(&set.entries[0].name), "{err}");
        // A BOP models directory (obj_ID.ply, mm) serves as well: c/models is one.
        let bop =
            ObjectSet::load_with_meshes(&root.join("d"), Some(&root.join("c").join("models")))
                .unwrap_or_else(|e| panic!("{e}"));
        for (x, y) in bop.entries.iter().zip(&c.entries) {
            assert_eq!(x.mesh.faces, y.mesh.faces, "{}", x.name);
            assert_eq!(x.mesh.vertices, y.mesh.vertices, "{}", x.name);
        }
        let ids = ObjectSet::load_with(&root.join("d"), Meshes::NotNeeded)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(ids.entries.len(), set.entries.len());
        assert!(ids
            .entries
            .iter()
            .all(|e| e.mesh.vertices.is_empty() && e.metric_points.is_empty()));
        for (x, y) in c.entries.iter().zip(&set.entries) {
            assert_eq!((x.obj_id, &x.name, x.symmetric), (y.obj_id, &y.name, y.symmetric));
            assert_eq!(x.mesh.faces, y.mesh.faces);
            assert!(x.mesh.colors.is_none() && x.mesh.texture.is_none());
            for (a, b) in x.keypoints.iter().zip(&y.keypoints).chain([(&x.center, &y.center)]) {
                assert!((a - b).norm() < 1e-6, "{a:?} vs {b:?}");
            }
        }
        // A BOP dataset root whose models/ is c's: the model's keypoints, the models' meshes.
        let mut model = ObjectSet::load_with(&root.join("d"), Meshes::NotNeeded)
            .unwrap_or_else(|e| panic!("{e}"));
        model.entries.truncate(2);
        model.entries[1].keypoints[0].x += 0.5;
        let scored =
            ObjectSet::from_bop_models(&root.join("c"), &model).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(scored.entries.len(), 2);
        for (x, y) in scored.entries.iter().zip(&model.entries) {
            assert_eq!((x.obj_id, &x.name, &x.keypoints), (y.obj_id, &y.name, &y.keypoints));
            assert_eq!(
                x.mesh.vertices,
                c.by_id(x.obj_id).map(|o| o.mesh.vertices.clone()).unwrap_or_default()
            );
            assert!(!x.metric_points.is_empty());
        }
        model.entries[0].obj_id = 999;
        let err = ObjectSet::from_bop_models(&root.join("c"), &model).unwrap_err().to_string();
        assert!(err.contains("999"), "{err}");
        // LineMOD's eggbox (10) and glue (11): symmetric under its protocol.
        let mut lm = set.clone();
        lm.entries[0].obj_id = 10;
        lm.entries[1].obj_id = 11;
        lm.entries[0].symmetric = false;
        lm.entries[1].symmetric = false;
        assert_eq!(lm.apply_linemod_symmetries(), vec![10, 11]);
        assert!(lm.entries[0].symmetric && lm.entries[1].symmetric);
        assert!(lm.apply_linemod_symmetries().is_empty());
        // A model of two of the objects, with other keypoints.
        let mut model = set.clone();
        model.entries = vec![set.entries[2].clone(), set.entries[0].clone()];
        model.entries[0].keypoints[0].x += 0.01;
        let r = set.restrict_to(&model).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(r.entries.iter().map(|e| e.obj_id).collect::<Vec<_>>(), vec![3, 1]);
        assert_eq!(r.entries[0].keypoints, model.entries[0].keypoints);
        assert_eq!(r.entries[0].metric_points, set.entries[2].metric_points);
        // Unknown ids and mismatched names are errors.
        model.entries[1].obj_id = 99;
        let e = set.restrict_to(&model).unwrap_err().to_string();
        assert!(e.contains("99"), "{e}");
        model.entries[1] = set.entries[0].clone();
        model.entries[1].name = "something_else".into();
        let e = set.restrict_to(&model).unwrap_err().to_string();
        assert!(e.contains("something_else"), "{e}");
        let ck = root.join("b").join("model.safetensors");
        assert_eq!(objects_beside(&ck), None);
        assert_eq!(objects_beside(&root.join("x.safetensors")), None);
        std::fs::create_dir_all(root.join("run")).unwrap_or_else(|e| panic!("{e}"));
        set.snapshot_to(&root.join("run/objects")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(objects_beside(&root.join("run/m.safetensors")), Some(root.join("run/objects")));
        assert_eq!(
            objects_beside(&root.join("run/checkpoints/m.safetensors")),
            Some(root.join("run/objects"))
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
