//! Loading arbitrary object meshes as generator inputs ([`ObjectModel`], metres).
//!
//! - [`load_bop_models`]: a BOP `models/` directory (`models_info.json` +
//!   `obj_XXXXXX.ply` in millimetres, optional textures).
//! - [`load_obj_models`]: a directory of OBJ files (metres, or any unit via `scale`):
//!   `DIR/<name>.obj` or `DIR/<name>/textured.obj` (YCB layout); ids 1.. in name
//!   order; `models_info` computed (diameter = max vertex distance, bbox; no
//!   symmetries).

use std::path::{Path, PathBuf};

use dks_geom::Mesh;
use rgbd_io::{LengthUnit, ModelInfo, ObjectModel};

use crate::SynthError;

/// The `models_info` entry of a mesh (metres): diameter over at most 4,000 evenly
/// strided vertices plus the bbox extremes, bbox min and size, no symmetries.
pub fn model_info_of(mesh: &Mesh) -> ModelInfo {
    let (lo, hi) = mesh.bbox();
    let step = mesh.vertices.len().div_ceil(4000).max(1);
    let mut pts: Vec<[f32; 3]> = mesh.vertices.iter().step_by(step).copied().collect();
    for axis in 0..3 {
        let by = |a: &&[f32; 3], b: &&[f32; 3]| a[axis].total_cmp(&b[axis]);
        pts.extend(mesh.vertices.iter().min_by(by).copied());
        pts.extend(mesh.vertices.iter().max_by(by).copied());
    }
    ModelInfo {
        diameter: dks_geom::points_diameter(&pts),
        min: lo.map(f64::from),
        size: [0, 1, 2].map(|k| (hi[k] - lo[k]) as f64),
        symmetries_discrete: Vec::new(),
        symmetries_continuous: Vec::new(),
    }
}

/// Reads a BOP models directory: every id of `dir/models_info.json` with its
/// `dir/obj_{id:06}.ply` (mm → m). Errors name the missing or broken file.
pub fn load_bop_models(dir: &Path) -> Result<Vec<ObjectModel>, SynthError> {
    let infos = rgbd_io::read_models_info(&dir.join("models_info.json"))?;
    let mut out = Vec::with_capacity(infos.len());
    for (id, info) in infos {
        let mesh =
            rgbd_io::read_ply(&dir.join(format!("obj_{id:06}.ply")), LengthUnit::Millimetre)?;
        out.push(ObjectModel { obj_id: id, mesh, info });
    }
    if out.is_empty() {
        return Err(SynthError::NoModels);
    }
    Ok(out)
}

/// Reads OBJ models from `dir` (`<name>.obj` files, or `<name>/textured.obj`),
/// multiplying lengths by `scale` (1.0 for metres). Returns `(name, model)` pairs
/// with ids 1.. in name order.
pub fn load_obj_models(dir: &Path, scale: f64) -> Result<Vec<(String, ObjectModel)>, SynthError> {
    let rd = std::fs::read_dir(dir).map_err(|e| {
        SynthError::InvalidConfig(format!("{}: cannot list OBJ models: {e}", dir.display()))
    })?;
    let mut found: Vec<(String, PathBuf)> = Vec::new();
    for e in rd.filter_map(|e| e.ok()) {
        let p = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        if p.is_dir() && p.join("textured.obj").is_file() {
            found.push((name, p.join("textured.obj")));
        } else if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("obj")) {
            let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or(name);
            found.push((stem, p));
        }
    }
    found.sort();
    if found.is_empty() {
        return Err(SynthError::InvalidConfig(format!("{}: no OBJ models found", dir.display())));
    }
    let mut out = Vec::with_capacity(found.len());
    for (i, (name, p)) in found.into_iter().enumerate() {
        let mesh = rgbd_io::obj::read_obj(&p, scale)?;
        let info = model_info_of(&mesh);
        out.push((name, ObjectModel { obj_id: i as u32 + 1, mesh, info }));
    }
    Ok(out)
}

/// Gives every `(name, model)` the 1-based position of `name` in `classes` as its
/// object id (e.g. YCB-Video's `classes.txt`, so ids match the dataset's class ids),
/// and sorts by id. Errors name a model that is not in the list.
pub fn assign_class_ids(
    models: &mut [(String, ObjectModel)],
    classes: &[String],
) -> Result<(), SynthError> {
    for (name, m) in models.iter_mut() {
        let pos = classes.iter().position(|c| c == name).ok_or_else(|| {
            SynthError::InvalidConfig(format!("model '{name}' is not in the class list"))
        })?;
        m.obj_id = pos as u32 + 1;
    }
    models.sort_by_key(|(_, m)| m.obj_id);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::builtin_objects;

    #[test]
    fn bop_models_round_trip_through_the_writer() {
        let dir = std::env::temp_dir().join(format!("dks-models-{}", std::process::id()));
        let ms: Vec<ObjectModel> =
            builtin_objects().iter().take(2).map(|o| o.to_object_model()).collect();
        crate::objects::write_models_dir(&dir, &ms).unwrap();
        let back = load_bop_models(&dir).unwrap();
        assert_eq!(back.len(), 2);
        for (a, b) in ms.iter().zip(&back) {
            assert_eq!(a.obj_id, b.obj_id);
            assert_eq!(a.mesh.faces, b.mesh.faces);
            assert!((a.info.diameter - b.info.diameter).abs() < 1e-6);
            let d = model_info_of(&b.mesh).diameter;
            assert!(
                (d - a.info.diameter).abs() < 0.05 * a.info.diameter,
                "{d} vs {}",
                a.info.diameter
            );
        }
        let e = load_bop_models(&dir.join("nope")).unwrap_err();
        assert!(e.to_string().contains("nope"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn obj_models_load_from_the_ycb_layout() {
        let root = dkspose_shared::require("data/ycbv/models");
        let dir = std::env::temp_dir().join(format!("dks-objmodels-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("tri.obj"), "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n").unwrap();
        let ms = load_obj_models(&dir, 1.0).unwrap();
        assert_eq!(ms.len(), 1);
        assert_eq!(ms[0].0, "tri");
        assert!((ms[0].1.info.diameter - 0.1f64 * 2f64.sqrt()).abs() < 1e-6);
        let _ = std::fs::remove_dir_all(&dir);
        assert!(load_obj_models(&root.join("missing"), 1.0).is_err());
    }

    #[test]
    fn class_ids_follow_the_class_list() {
        let m = |id| ObjectModel {
            obj_id: id,
            mesh: Default::default(),
            info: model_info_of(&Default::default()),
        };
        let mut ms = vec![("b".to_string(), m(1)), ("a".to_string(), m(2))];
        let classes: Vec<String> = ["x", "a", "y", "b"].map(String::from).to_vec();
        assign_class_ids(&mut ms, &classes).unwrap();
        assert_eq!(ms[0].0, "a");
        assert_eq!((ms[0].1.obj_id, ms[1].1.obj_id), (2, 4));
        let mut bad = vec![("z".to_string(), m(1))];
        let e = assign_class_ids(&mut bad, &classes).unwrap_err();
        assert!(e.to_string().contains("'z'"), "{e}");
    }
}
