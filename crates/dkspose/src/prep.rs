//! Frame → network sample: point sampling, neighbour indices, image resizing and
//! (for training) per-point targets from the ground truth.

use dks_geom::{Intrinsics, Rgb8};
use fusion_net::compact::Sample;
use fusion_net::NetSample;
use nalgebra::Vector3;
use rgbd_io::Frame;
use serde::{Deserialize, Serialize};

use crate::objects::ObjectSet;
use crate::{Error, Result};

/// ImageNet mean and standard deviation used to normalise the network's RGB input.
pub const RGB_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// See [`RGB_MEAN`].
pub const RGB_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// How a frame becomes a network sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PrepConfig {
    /// Points sampled per frame (N).
    pub n_points: usize,
    /// Self-neighbours per point for the point branch.
    pub knn_k: usize,
    /// Network image size (H × W); frames of another size are resampled.
    pub img_height: usize,
    /// See `img_height`.
    pub img_width: usize,
    /// Points farther than this (m) are not sampled.
    pub max_depth: f32,
    /// Feed colour to the network. `false` (depth-only input): the network image and
    /// the points' colour channels are zeros, whatever the frame's RGB.
    #[serde(default = "yes")]
    pub color: bool,
}

fn yes() -> bool {
    true
}

impl PrepConfig {
    /// The `tiny` preset: 120×160 images, 1,024 points, k = 16.
    pub fn tiny() -> Self {
        PrepConfig {
            n_points: 1024,
            knn_k: 16,
            img_height: 120,
            img_width: 160,
            max_depth: 3.0,
            color: true,
        }
    }
}

/// Resamples an RGB image to `w × h` (bilinear, pixel centres at integers: the source
/// coordinate of target pixel `u'` is `(u' + 0.5)·W/w − 0.5`).
pub fn resize_rgb(img: &Rgb8, w: usize, h: usize) -> Rgb8 {
    if img.width == w && img.height == h {
        return img.clone();
    }
    let mut out = Rgb8::new(w, h);
    let sx = img.width as f32 / w as f32;
    let sy = img.height as f32 / h as f32;
    for v in 0..h {
        let fy = ((v as f32 + 0.5) * sy - 0.5).clamp(0.0, (img.height - 1) as f32);
        let y0 = fy.floor() as usize;
        let y1 = (y0 + 1).min(img.height - 1);
        let ay = fy - y0 as f32;
        for u in 0..w {
            let fx = ((u as f32 + 0.5) * sx - 0.5).clamp(0.0, (img.width - 1) as f32);
            let x0 = fx.floor() as usize;
            let x1 = (x0 + 1).min(img.width - 1);
            let ax = fx - x0 as f32;
            let mut c = [0u8; 3];
            for (k, ck) in c.iter_mut().enumerate() {
                let p = |x: usize, y: usize| img.data[(y * img.width + x) * 3 + k] as f32;
                let top = p(x0, y0) * (1.0 - ax) + p(x1, y0) * ax;
                let bot = p(x0, y1) * (1.0 - ax) + p(x1, y1) * ax;
                *ck = (top * (1.0 - ay) + bot * ay).round().clamp(0.0, 255.0) as u8;
            }
            out.put(u, v, c);
        }
    }
    out
}

/// Per-point ground truth of a frame: class (0 = background), the instance index in
/// `frame.gt` (or `usize::MAX`), for every sampled point.
#[derive(Debug, Clone)]
pub struct PointTargets {
    /// Class per point (0 = background).
    pub labels: Vec<u32>,
    /// Index in `frame.gt` of each point's instance (`usize::MAX` for background).
    pub instance: Vec<usize>,
}

/// Assigns each sampled pixel the GT instance whose visible mask covers it.
pub fn point_targets(frame: &Frame, objects: &ObjectSet, pixels: &[u32]) -> Result<PointTargets> {
    let mut labels = vec![0u32; pixels.len()];
    let mut instance = vec![usize::MAX; pixels.len()];
    for (gi, g) in frame.gt.iter().enumerate() {
        let Some(class) = objects.class_of(g.obj_id) else {
            return Err(Error::frame(
                frame,
                format!(
                    "ground-truth object id {} is not in the object set {}",
                    g.obj_id,
                    objects.dir.display()
                ),
            ));
        };
        let Some(mask) = &g.mask_visib else {
            return Err(Error::frame(
                frame,
                format!(
                "object {} (gt {}) has no mask_visib; training and GT-sanity need visible masks",
                g.obj_id, g.gt_index
            ),
            ));
        };
        if mask.width != frame.depth.width || mask.height != frame.depth.height {
            return Err(Error::frame(
                frame,
                format!(
                    "mask of gt {} is {}×{}, depth is {}×{}",
                    g.gt_index, mask.width, mask.height, frame.depth.width, frame.depth.height
                ),
            ));
        }
        for (i, &p) in pixels.iter().enumerate() {
            if mask.data[p as usize] {
                labels[i] = class;
                instance[i] = gi;
            }
        }
    }
    Ok(PointTargets { labels, instance })
}

/// Per-point centre and keypoint offsets `point − target` (m, camera frame) of the
/// points `xyz` from their GT instances: `(ctr_of [N × 3], kp_of [N × n_kps × 3])`, zero
/// for background points.
pub fn point_offsets(
    frame: &Frame,
    objects: &ObjectSet,
    t: &PointTargets,
    xyz: &[[f32; 3]],
) -> (Vec<f32>, Vec<f32>) {
    let n = xyz.len();
    let n_kps = objects.n_kps();
    let mut ctr_of = vec![0f32; n * 3];
    let mut kp_of = vec![0f32; n * n_kps * 3];
    for i in 0..n {
        let gi = t.instance[i];
        if gi == usize::MAX {
            continue;
        }
        let g = &frame.gt[gi];
        let Some(obj) = objects.by_id(g.obj_id) else { continue };
        let p = Vector3::new(xyz[i][0] as f64, xyz[i][1] as f64, xyz[i][2] as f64);
        let c = p - g.pose.apply(&obj.center);
        for d in 0..3 {
            ctr_of[i * 3 + d] = c[d] as f32;
        }
        for (j, kp) in obj.keypoints.iter().enumerate() {
            let o = p - g.pose.apply(kp);
            for d in 0..3 {
                kp_of[(i * n_kps + j) * 3 + d] = o[d] as f32;
            }
        }
    }
    (ctr_of, kp_of)
}

/// A prepared frame: the network input plus what voting needs afterwards.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The network input: [`NetSample::Compact`] from [`prepare`],
    /// [`NetSample::Ffb6d`] from [`crate::prep_ffb6d::prepare_ffb6d`].
    pub input: NetSample,
    /// Sampled points in the camera frame (m), N.
    pub xyz: Vec<[f32; 3]>,
    /// Source pixel (v·W + u at the frame's resolution) of each point.
    pub pixel: Vec<u32>,
    /// Per-point GT (only when prepared with targets).
    pub targets: Option<PointTargets>,
}

impl Prepared {
    /// The compact network's sample, if prepared for it.
    pub fn compact_sample(&self) -> Option<&Sample> {
        match &self.input {
            NetSample::Compact(s) => Some(s),
            NetSample::Ffb6d(_) => None,
        }
    }

    /// Ground-truth `(labels [N], ctr_of [N × 3], kp_of [N × n_kps × 3])` (flat, m) of a
    /// frame prepared with targets (empty otherwise).
    pub fn gt_flat(&self) -> (&[u32], &[f32], &[f32]) {
        match &self.input {
            NetSample::Compact(s) => (&s.labels, &s.ctr_of, &s.kp_of),
            NetSample::Ffb6d(s) => (&s.labels, &s.ctr_targ_ofst, &s.kp_targ_ofst),
        }
    }
}

/// Prepares one frame. With `with_targets`, per-point labels and offsets come from the
/// frame's ground truth (visible masks and poses) and the object set's keypoints.
pub fn prepare(
    frame: &Frame,
    objects: &ObjectSet,
    cfg: &PrepConfig,
    with_targets: bool,
    seed: u64,
) -> Result<Prepared> {
    let k: &Intrinsics = &frame.intrinsics;
    let cloud = point_sampling::sample_points(&frame.depth, &frame.rgb, k, cfg.n_points, seed)
        .map_err(|e| Error::frame(frame, e.to_string()))?;
    let n = cloud.xyz.len();
    let knn = point_sampling::knn_self(&cloud.xyz, cfg.knn_k);
    let img = resize_rgb(&frame.rgb, cfg.img_width, cfg.img_height);
    let hw = cfg.img_width * cfg.img_height;
    let mut rgb = vec![0f32; 3 * hw];
    if cfg.color {
        for i in 0..hw {
            for c in 0..3 {
                rgb[c * hw + i] = (img.data[i * 3 + c] as f32 / 255.0 - RGB_MEAN[c]) / RGB_STD[c];
            }
        }
    }
    let sx = cfg.img_width as f64 / frame.depth.width as f64;
    let sy = cfg.img_height as f64 / frame.depth.height as f64;
    let pix: Vec<u32> = cloud
        .pixel
        .iter()
        .map(|&p| {
            let u = (p as usize % frame.depth.width) as f64;
            let v = (p as usize / frame.depth.width) as f64;
            let u2 = (((u + 0.5) * sx).floor() as usize).min(cfg.img_width - 1);
            let v2 = (((v + 0.5) * sy).floor() as usize).min(cfg.img_height - 1);
            (v2 * cfg.img_width + u2) as u32
        })
        .collect();
    let mut points = Vec::with_capacity(n * 9);
    for i in 0..n {
        points.extend_from_slice(&cloud.xyz[i]);
        points.extend_from_slice(if cfg.color { &cloud.rgb[i] } else { &[0.0; 3] });
        points.extend_from_slice(&cloud.normals[i]);
    }
    let mut sample = Sample {
        height: cfg.img_height,
        width: cfg.img_width,
        rgb,
        points,
        pix,
        knn,
        labels: Vec::new(),
        ctr_of: Vec::new(),
        kp_of: Vec::new(),
        loss_weights: Vec::new(),
    };
    let mut targets = None;
    if with_targets {
        let t = point_targets(frame, objects, &cloud.pixel)?;
        let (ctr_of, kp_of) = point_offsets(frame, objects, &t, &cloud.xyz);
        sample.labels = t.labels.clone();
        sample.ctr_of = ctr_of;
        sample.kp_of = kp_of;
        targets = Some(t);
    }
    Ok(Prepared { input: NetSample::Compact(sample), xyz: cloud.xyz, pixel: cloud.pixel, targets })
}

/// Offset-loss weights of the paper's FPS8 baseline (Table 4): the sampled point of each
/// GT instance nearest to each of its object's mesh keypoints (at the GT pose) weighs
/// `cfg.w_selected`, the other foreground points `cfg.w_foreground`, background
/// `cfg.w_background`. `p` must have been prepared with targets; N weights.
pub fn fps8_weights(
    p: &Prepared,
    frame: &Frame,
    objects: &ObjectSet,
    cfg: &fusion_net::DksConfig,
) -> Result<Vec<f32>> {
    let t = p
        .targets
        .as_ref()
        .ok_or_else(|| Error::frame(frame, "FPS8 weights need a frame prepared with targets"))?;
    let group: Vec<Option<usize>> =
        t.instance.iter().map(|&g| (g != usize::MAX).then_some(g)).collect();
    let mut targets = Vec::new();
    for (gi, g) in frame.gt.iter().enumerate() {
        if let Some(obj) = objects.by_id(g.obj_id) {
            for kp in &obj.keypoints {
                let c = g.pose.apply(kp);
                targets.push((gi, [c[0] as f32, c[1] as f32, c[2] as f32]));
            }
        }
    }
    let selected = dks_select::nearest_points(&p.xyz, &group, &targets);
    let fg: Vec<bool> = t.labels.iter().map(|&l| l > 0).collect();
    Ok(dks_select::loss_weights(p.xyz.len(), &selected, &fg, cfg))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 32×24 frame of a tilted plane 0.5–0.6 m away with a colour gradient.
    fn frame() -> Frame {
        let k = Intrinsics { fx: 40.0, fy: 40.0, cx: 15.5, cy: 11.5, width: 32, height: 24 };
        let mut depth = dks_geom::DepthMap::new(32, 24);
        let mut rgb = Rgb8::new(32, 24);
        for v in 0..24 {
            for u in 0..32 {
                depth.data[v * 32 + u] = 0.5 + 0.003 * u as f32;
                rgb.data[(v * 32 + u) * 3..][..3].copy_from_slice(&[
                    (8 * u) as u8,
                    (10 * v) as u8,
                    200,
                ]);
            }
        }
        Frame { scene_id: 0, im_id: 0, rgb, depth, intrinsics: k, gt: Vec::new() }
    }

    #[test]
    fn depth_only_input_has_no_colour_and_the_same_geometry() {
        let objects = ObjectSet { dir: "objects".into(), entries: Vec::new() };
        let cfg = PrepConfig {
            n_points: 64,
            knn_k: 4,
            img_height: 12,
            img_width: 16,
            ..PrepConfig::tiny()
        };
        let with = prepare(&frame(), &objects, &cfg, false, 3).unwrap();
        let without =
            prepare(&frame(), &objects, &PrepConfig { color: false, ..cfg }, false, 3).unwrap();
        let (a, b) = (with.compact_sample().unwrap(), without.compact_sample().unwrap());
        assert!(a.rgb.iter().any(|&x| x != 0.0));
        assert!(b.rgb.iter().all(|&x| x == 0.0), "the depth-only image must be zeros");
        for (pa, pb) in a.points.chunks_exact(9).zip(b.points.chunks_exact(9)) {
            assert_eq!(pa[..3], pb[..3], "same points");
            assert_eq!(pa[6..], pb[6..], "same normals");
            assert_eq!(pb[3..6], [0.0; 3], "no point colour");
        }
        assert!(a.points.chunks_exact(9).any(|p| p[3..6] != [0.0; 3]));
        assert_eq!((a.pix.clone(), a.knn.clone()), (b.pix.clone(), b.knn.clone()));
    }
}
