//! Pictures of poses over the RGB image: projected model points and 3-D bounding boxes
//! (estimates in colour, ground truth in white), like the paper's Fig. 2.

use dks_geom::{Intrinsics, Pose, Rgb8};
use nalgebra::Vector3;

use dkspose::objects::ObjectSet;
use dkspose::predictor::PoseEstimate;

/// A distinct colour per class index.
pub fn class_color(i: usize) -> [u8; 3] {
    const C: [[u8; 3]; 10] = [
        [255, 64, 64],
        [64, 220, 64],
        [64, 128, 255],
        [255, 220, 0],
        [255, 0, 255],
        [0, 230, 230],
        [255, 140, 0],
        [160, 90, 255],
        [140, 255, 140],
        [255, 160, 200],
    ];
    C[i % C.len()]
}

fn upscale(img: &Rgb8, s: usize) -> Rgb8 {
    let mut out = Rgb8::new(img.width * s, img.height * s);
    for v in 0..out.height {
        for u in 0..out.width {
            out.put(u, v, img.get(u / s, v / s));
        }
    }
    out
}

fn put(img: &mut Rgb8, u: i64, v: i64, c: [u8; 3]) {
    if u >= 0 && v >= 0 && (u as usize) < img.width && (v as usize) < img.height {
        img.put(u as usize, v as usize, c);
    }
}

fn line(img: &mut Rgb8, a: [f64; 2], b: [f64; 2], c: [u8; 3]) {
    let steps = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).clamp(1, 10_000);
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let u = a[0] + (b[0] - a[0]) * t;
        let v = a[1] + (b[1] - a[1]) * t;
        put(img, u.round() as i64, v.round() as i64, c);
    }
}

/// Projects `p` (model frame) at `pose` into an image scaled by `s` (integer upscale),
/// keeping the pixel-centre convention.
fn proj(k: &Intrinsics, pose: &Pose, p: &Vector3<f64>, s: f64) -> Option<[f64; 2]> {
    let [u, v] = k.project(&pose.apply(p))?;
    Some([(u + 0.5) * s - 0.5, (v + 0.5) * s - 0.5])
}

fn draw_box(
    img: &mut Rgb8,
    k: &Intrinsics,
    pose: &Pose,
    lo: [f32; 3],
    hi: [f32; 3],
    s: f64,
    c: [u8; 3],
) {
    let corner = |i: usize| {
        Vector3::new(
            if i & 1 == 0 { lo[0] } else { hi[0] } as f64,
            if i & 2 == 0 { lo[1] } else { hi[1] } as f64,
            if i & 4 == 0 { lo[2] } else { hi[2] } as f64,
        )
    };
    for a in 0..8usize {
        for bit in [1usize, 2, 4] {
            let b = a | bit;
            if b != a {
                if let (Some(pa), Some(pb)) =
                    (proj(k, pose, &corner(a), s), proj(k, pose, &corner(b), s))
                {
                    line(img, pa, pb, c);
                }
            }
        }
    }
}

/// Draws the estimates (projected model points and 3-D boxes in the class colour) and,
/// when given, the ground-truth boxes in white, on a copy of `rgb` upscaled by `scale`.
pub fn draw_overlay(
    rgb: &Rgb8,
    k: &Intrinsics,
    objects: &ObjectSet,
    estimates: &[PoseEstimate],
    gt: &[(u32, Pose)],
    scale: usize,
) -> Rgb8 {
    let scale = scale.max(1);
    let mut img = upscale(rgb, scale);
    let s = scale as f64;
    for (obj_id, pose) in gt {
        if let Some(o) = objects.by_id(*obj_id) {
            let (lo, hi) = o.mesh.bbox();
            draw_box(&mut img, k, pose, lo, hi, s, [255, 255, 255]);
        }
    }
    for e in estimates {
        let Some(ci) = objects.class_of(e.obj_id) else { continue };
        let Some(o) = objects.by_id(e.obj_id) else { continue };
        let c = class_color(ci as usize - 1);
        for p in o.metric_points.iter().step_by(4) {
            if let Some([u, v]) = proj(k, &e.pose, p, s) {
                put(&mut img, u.round() as i64, v.round() as i64, c);
            }
        }
        let (lo, hi) = o.mesh.bbox();
        draw_box(&mut img, k, &e.pose, lo, hi, s, c);
    }
    img
}
