//! Real-data check: the textured YCB meshes rendered together at the ground-truth
//! poses of two real YCB-Video frames (../shared/data/ycbv/data/0000/00000{1,2}) with
//! the real intrinsics must reproduce the real label masks: per object IoU ≥ 0.99,
//! mask-centroid offset ≤ 0.15 px (a half-pixel convention error moves it by ≈ 0.5 px)
//! and median |rendered − real depth| ≤ 2 mm over the object's pixels.

use std::collections::BTreeMap;
use std::path::PathBuf;

use dks_geom::Mesh;
use dks_synth::{render, RenderInstance, RenderOptions};
use rgbd_io::ycb::{read_label_png, read_list_txt, read_meta, read_ycb_depth};

fn shared_ycbv() -> PathBuf {
    dkspose_shared::require("data/ycbv")
}

#[test]
fn textured_ycb_meshes_reproduce_the_real_label_masks_and_depth() {
    let root = shared_ycbv();
    let classes = read_list_txt(&root.join("image_sets/classes.txt")).unwrap();
    let mut meshes: BTreeMap<u32, Mesh> = BTreeMap::new();
    for frame in ["000001", "000002"] {
        let prefix = root.join("data/0000").join(frame);
        let with = |s: &str| PathBuf::from(format!("{}-{s}", prefix.display()));
        let meta = read_meta(&with("meta.mat")).unwrap();
        let k = meta.intrinsics;
        assert!((k.fx - 1066.778).abs() < 1e-3 && (k.cy - 241.3109).abs() < 1e-3);
        let (w, h, label) = read_label_png(&with("label.png")).unwrap();
        assert_eq!((w, h), (k.width, k.height));
        let depth = read_ycb_depth(&with("depth.png"), meta.factor_depth).unwrap();
        for (cls, _) in &meta.poses {
            let name = &classes[*cls as usize - 1];
            meshes.entry(*cls).or_insert_with(|| {
                let p = root.join("models").join(name).join("textured.obj");
                rgbd_io::obj::read_obj(&p, 1.0).unwrap()
            });
        }
        let insts: Vec<RenderInstance> = meta
            .poses
            .iter()
            .enumerate()
            .map(|(i, (cls, pose))| RenderInstance {
                mesh: &meshes[cls],
                pose: *pose,
                instance_id: i as u16 + 1,
            })
            .collect();
        // The scanned meshes are not guaranteed closed and consistently oriented.
        let opts = RenderOptions { cull_backfaces: false, ..Default::default() };
        let out = render(&k, &insts, &opts);
        assert!(!meta.poses.is_empty());
        for (i, (cls, _)) in meta.poses.iter().enumerate() {
            let id = i as u16 + 1;
            let (mut inter, mut uni) = (0usize, 0usize);
            let (mut sr, mut nr, mut sa, mut na) = ([0.0f64; 2], 0.0, [0.0f64; 2], 0.0);
            let mut dz = Vec::new();
            for v in 0..h {
                for u in 0..w {
                    let j = v * w + u;
                    let r = out.instance[j] == id;
                    let a = label[j] as u32 == *cls;
                    inter += usize::from(r && a);
                    uni += usize::from(r || a);
                    if r {
                        sr[0] += u as f64;
                        sr[1] += v as f64;
                        nr += 1.0;
                    }
                    if a {
                        sa[0] += u as f64;
                        sa[1] += v as f64;
                        na += 1.0;
                    }
                    let real = depth.data[j];
                    if r && a && real > 0.0 {
                        dz.push(((out.depth.data[j] - real) as f64).abs());
                    }
                }
            }
            let iou = inter as f64 / uni.max(1) as f64;
            let off = (sr[0] / nr - sa[0] / na).hypot(sr[1] / nr - sa[1] / na);
            dz.sort_by(f64::total_cmp);
            let med_mm = dz[dz.len() / 2] * 1000.0;
            println!(
                "frame {frame} {}: IoU {iou:.4}, centroid offset {off:.3} px, median |dz| {med_mm:.2} mm ({} px)",
                classes[*cls as usize - 1],
                na
            );
            assert!(iou >= 0.99, "frame {frame} class {cls}: IoU {iou}");
            assert!(off <= 0.15, "frame {frame} class {cls}: centroid offset {off} px");
            assert!(med_mm <= 2.0, "frame {frame} class {cls}: median depth error {med_mm} mm");
        }
    }
}
