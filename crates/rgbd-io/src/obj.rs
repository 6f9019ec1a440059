//! Wavefront OBJ (+ MTL + diffuse texture) reader producing a [`dks_geom::Mesh`].
//!
//! - Faces are triangulated (polygons fan-split by `tobj`); all objects / groups of
//!   the file are merged into one mesh.
//! - Vertices are split per unique (position, uv, normal) index triple, so every
//!   output vertex carries exactly one UV and one normal.
//! - UVs keep the OBJ convention: origin at the **bottom-left** of the texture,
//!   `v` up (texel row = (1 − v)·H, column = u·W); values outside [0, 1] mean the
//!   texture repeats.
//! - The diffuse texture (`map_Kd`) is read relative to the MTL file's directory. At
//!   most one distinct texture image is supported per file. A material without a
//!   texture but with a diffuse colour `Kd` gives its faces' vertices that colour;
//!   OBJ vertex colours (`v x y z r g b`) are used when present.
//! - Lengths are multiplied by `scale` (OBJ files carry no unit: pass 1.0 for a file
//!   in metres, 0.001 for millimetres).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use dks_geom::{Mesh, Rgb8};

use crate::{IoError, Result};

/// Reads an OBJ file (metres after multiplying by `scale`) with its MTL materials and
/// diffuse texture.
///
/// Errors name the file: missing OBJ / MTL / texture files, syntax errors, indices out
/// of range, non-finite coordinates, several different textures, an empty mesh.
pub fn read_obj(path: &Path, scale: f64) -> Result<Mesh> {
    if !(scale.is_finite() && scale > 0.0) {
        return Err(IoError::invalid(path, format!("scale must be > 0, got {scale}")));
    }
    if !path.is_file() {
        return Err(IoError::NotFound { path: path.to_path_buf() });
    }
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
    };
    let (models, materials) = tobj::load_obj(path, &opts)
        .map_err(|e| IoError::parse(path, format!("OBJ syntax error: {e}")))?;
    // A missing or broken MTL file is an error only when faces use its materials.
    let uses_material = models.iter().any(|m| m.mesh.material_id.is_some());
    let materials = match materials {
        Ok(m) => m,
        Err(e) if uses_material => {
            return Err(IoError::parse(path, format!("cannot load its MTL material file: {e}")))
        }
        Err(_) => Vec::new(),
    };
    let dir = path.parent().map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));

    // The (single) diffuse texture.
    let mut tex_name: Option<String> = None;
    for m in &models {
        if let Some(t) = m
            .mesh
            .material_id
            .and_then(|i| materials.get(i))
            .and_then(|mat| mat.diffuse_texture.as_ref().filter(|s| !s.trim().is_empty()))
        {
            match &tex_name {
                None => tex_name = Some(t.trim().to_string()),
                Some(prev) if prev != t.trim() => {
                    return Err(IoError::invalid(
                        path,
                        format!("several diffuse textures ({prev}, {t}); only one is supported"),
                    ))
                }
                Some(_) => {}
            }
        }
    }
    let texture: Option<Rgb8> = match &tex_name {
        Some(n) => Some(crate::read_rgb(&dir.join(n))?),
        None => None,
    };

    let mut mesh = Mesh::default();
    let mut uvs: Vec<[f32; 2]> = Vec::new();
    let mut normals: Vec<[f32; 3]> = Vec::new();
    let mut colors: Vec<[u8; 3]> = Vec::new();
    let (mut any_uv, mut any_normal, mut any_color) = (false, false, false);
    for (mi, m) in models.iter().enumerate() {
        let tm = &m.mesh;
        let np = tm.positions.len() / 3;
        let nt = tm.texcoords.len() / 2;
        let nn = tm.normals.len() / 3;
        let has_vc = tm.vertex_color.len() == tm.positions.len();
        let mat = tm.material_id.and_then(|i| materials.get(i));
        let textured = mat.is_some_and(|m| m.diffuse_texture.is_some()) && texture.is_some();
        let kd = mat
            .and_then(|m| m.diffuse)
            .map(|c| c.map(|x| (x.clamp(0.0, 1.0) * 255.0).round() as u8));
        let has_uv = !tm.texcoord_indices.is_empty() && nt > 0;
        let has_n = !tm.normal_indices.is_empty() && nn > 0;
        if has_uv && tm.texcoord_indices.len() != tm.indices.len() {
            return Err(IoError::invalid(path, format!("object {mi}: some faces lack UVs")));
        }
        if has_n && tm.normal_indices.len() != tm.indices.len() {
            return Err(IoError::invalid(path, format!("object {mi}: some faces lack normals")));
        }
        if tm.indices.len() % 3 != 0 {
            return Err(IoError::invalid(path, format!("object {mi}: face list is not triangles")));
        }
        let mut map: HashMap<(u32, u32, u32), u32> = HashMap::new();
        let mut corner_index = |c: usize, mesh: &mut Mesh| -> Result<u32> {
            let pi = tm.indices[c];
            let ti = if has_uv { tm.texcoord_indices[c] } else { u32::MAX };
            let ni = if has_n { tm.normal_indices[c] } else { u32::MAX };
            if let Some(&i) = map.get(&(pi, ti, ni)) {
                return Ok(i);
            }
            let p = pi as usize;
            if p >= np {
                return Err(IoError::invalid(
                    path,
                    format!("vertex index {} out of range", pi + 1),
                ));
            }
            let pos = [0, 1, 2].map(|k| (tm.positions[3 * p + k] as f64 * scale) as f32);
            if pos.iter().any(|x| !x.is_finite()) {
                return Err(IoError::invalid(path, format!("vertex {} is not finite", pi + 1)));
            }
            let uv = if has_uv {
                let t = ti as usize;
                if t >= nt {
                    return Err(IoError::invalid(
                        path,
                        format!("UV index {} out of range", ti + 1),
                    ));
                }
                [tm.texcoords[2 * t], tm.texcoords[2 * t + 1]]
            } else {
                [0.0, 0.0]
            };
            let nrm = if has_n {
                let n = ni as usize;
                if n >= nn {
                    return Err(IoError::invalid(
                        path,
                        format!("normal index {} out of range", ni + 1),
                    ));
                }
                [tm.normals[3 * n], tm.normals[3 * n + 1], tm.normals[3 * n + 2]]
            } else {
                [0.0, 0.0, 0.0]
            };
            let col = if has_vc {
                [0, 1, 2]
                    .map(|k| (tm.vertex_color[3 * p + k].clamp(0.0, 1.0) * 255.0).round() as u8)
            } else if textured {
                [255, 255, 255]
            } else {
                kd.unwrap_or([180, 180, 180])
            };
            let i = mesh.vertices.len() as u32;
            mesh.vertices.push(pos);
            uvs.push(uv);
            normals.push(nrm);
            colors.push(col);
            map.insert((pi, ti, ni), i);
            Ok(i)
        };
        for tri in 0..tm.indices.len() / 3 {
            let f = [
                corner_index(3 * tri, &mut mesh)?,
                corner_index(3 * tri + 1, &mut mesh)?,
                corner_index(3 * tri + 2, &mut mesh)?,
            ];
            mesh.faces.push(f);
        }
        any_uv |= has_uv && textured;
        any_normal |= has_n;
        any_color |= has_vc || (!textured && kd.is_some());
    }
    if mesh.faces.is_empty() {
        return Err(IoError::invalid(path, "no triangles"));
    }
    if any_uv {
        mesh.uvs = Some(uvs);
        mesh.texture = texture;
    }
    if any_normal {
        mesh.normals = Some(normals);
    }
    if any_color {
        mesh.colors = Some(colors);
    }
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp_dir(tag: &str) -> PathBuf {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let d =
            std::env::temp_dir().join(format!("rgbd-io-obj-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn reads_a_textured_quad_with_mtl() {
        let d = temp_dir("quad");
        let mut tex = Rgb8::new(2, 2);
        tex.put(0, 0, [255, 0, 0]);
        tex.put(1, 1, [0, 0, 255]);
        crate::write_rgb_png(&d.join("t.png"), &tex).unwrap();
        std::fs::write(d.join("m.mtl"), "newmtl a\nKd 1 1 1\nmap_Kd t.png\n").unwrap();
        std::fs::write(
            d.join("q.obj"),
            "mtllib m.mtl\nv 0 0 0\nv 1000 0 0\nv 1000 1000 0\nv 0 1000 0\n\
             vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvn 0 0 1\nusemtl a\nf 1/1/1 2/2/1 3/3/1 4/4/1\n",
        )
        .unwrap();
        let m = read_obj(&d.join("q.obj"), 0.001).unwrap();
        assert_eq!(m.faces.len(), 2);
        assert_eq!(m.vertices.len(), 4);
        assert!((m.vertices[2][0] - 1.0).abs() < 1e-6 && (m.vertices[2][1] - 1.0).abs() < 1e-6);
        let uvs = m.uvs.as_ref().unwrap();
        assert_eq!(uvs[2], [1.0, 1.0]);
        assert_eq!(m.normals.as_ref().unwrap()[0], [0.0, 0.0, 1.0]);
        assert_eq!(m.texture.as_ref().unwrap(), &tex);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn untextured_material_gives_vertex_colours_and_seams_split_vertices() {
        let d = temp_dir("kd");
        std::fs::write(d.join("m.mtl"), "newmtl red\nKd 1 0 0\n").unwrap();
        // Two triangles share vertices 1 and 3 but with different normals: split.
        std::fs::write(
            d.join("a.obj"),
            "mtllib m.mtl\nusemtl red\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nvn 0 0 -1\n\
             f 1//1 2//1 3//1\nf 1//2 3//2 4//2\n",
        )
        .unwrap();
        let m = read_obj(&d.join("a.obj"), 1.0).unwrap();
        assert_eq!(m.faces.len(), 2);
        assert_eq!(m.vertices.len(), 6);
        assert!(m.uvs.is_none() && m.texture.is_none());
        assert!(m.colors.as_ref().unwrap().iter().all(|c| *c == [255, 0, 0]));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn bad_files_give_errors_naming_the_file() {
        let d = temp_dir("bad");
        let missing = d.join("missing.obj");
        assert!(matches!(read_obj(&missing, 1.0), Err(IoError::NotFound { .. })));
        std::fs::write(d.join("oob.obj"), "v 0 0 0\nv 1 0 0\nf 1 2 9\n").unwrap();
        let e = read_obj(&d.join("oob.obj"), 1.0).unwrap_err();
        assert!(e.to_string().contains("oob.obj"), "{e}");
        std::fs::write(d.join("empty.obj"), "v 0 0 0\n").unwrap();
        let e = read_obj(&d.join("empty.obj"), 1.0).unwrap_err();
        assert!(e.to_string().contains("empty.obj"), "{e}");
        std::fs::write(d.join("m.mtl"), "newmtl a\nmap_Kd nothere.png\n").unwrap();
        std::fs::write(
            d.join("t.obj"),
            "mtllib m.mtl\nusemtl a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n",
        )
        .unwrap();
        let e = read_obj(&d.join("t.obj"), 1.0).unwrap_err();
        assert!(e.to_string().contains("nothere.png"), "{e}");
        assert!(read_obj(&d.join("t.obj"), -1.0).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }
}
