//! Frame → FFB6D network input ([`Ffb6dSample`]): the frame resampled to the
//! network's image size, FFB6D's point sampling, normals and index pyramid
//! ([`ffb6d_prep::prepare_ffb6d`]) and, for training, per-point targets.

use dks_geom::{DepthMap, Intrinsics, Mask};
use fusion_net::ffb6d::train::Ffb6dSample;
use rgbd_io::Frame;
use serde::{Deserialize, Serialize};

use crate::objects::ObjectSet;
use crate::prep::{point_offsets, point_targets, resize_rgb, Prepared};
use crate::{Error, Result};
use fusion_net::NetSample;

/// How a frame becomes an FFB6D input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ffb6dPrepConfig {
    /// Points per frame N (a multiple of 256 keeps every pyramid level whole).
    pub n_points: usize,
    /// Neighbours per point (RandLA-Net `k_n`, also the pixel count of the fusion).
    pub k_n: usize,
    /// Network image size H × W (multiples of 8); frames are resampled to it.
    pub height: usize,
    /// See `height`.
    pub width: usize,
}

impl Ffb6dPrepConfig {
    /// The sizes of a network preset: `tiny` 120×160 / 1,536 points, `paper`
    /// 480×640 / 12,800 points; k = the config's `k_n`.
    pub fn for_net(cfg: &fusion_net::ffb6d::Ffb6dConfig, preset_paper: bool) -> Self {
        let ((height, width), n_points) = if preset_paper {
            ((480, 640), 12_800)
        } else {
            (fusion_net::ffb6d::TINY_IMAGE, fusion_net::ffb6d::TINY_POINTS)
        };
        Self { n_points, k_n: cfg.k_n, height, width }
    }
}

/// Source pixel (row-major index at the original `sw × sh`) of target pixel `(u, v)`
/// of a `w × h` resampling: `⌊(u + 0.5)·sw/w⌋` (nearest, pixel centres at integers).
fn source_pixel(u: usize, v: usize, (sw, sh): (usize, usize), (w, h): (usize, usize)) -> usize {
    let su = (((u as f64 + 0.5) * sw as f64 / w as f64) as usize).min(sw - 1);
    let sv = (((v as f64 + 0.5) * sh as f64 / h as f64) as usize).min(sh - 1);
    sv * sw + su
}

/// Resamples a frame to `w × h`: RGB bilinear, depth and visible masks nearest
/// ([`source_pixel`]), intrinsics `f' = f·w/W`, `c' = (c + 0.5)·w/W − 0.5`. Metric
/// depth is unchanged, so back-projected points are points of the original frame.
pub fn resize_frame(f: &Frame, w: usize, h: usize) -> Frame {
    let (sw, sh) = (f.depth.width, f.depth.height);
    if sw == w && sh == h {
        return f.clone();
    }
    let mut depth = DepthMap::new(w, h);
    for v in 0..h {
        for u in 0..w {
            depth.data[v * w + u] = f.depth.data[source_pixel(u, v, (sw, sh), (w, h))];
        }
    }
    let (ax, ay) = (w as f64 / sw as f64, h as f64 / sh as f64);
    let k = &f.intrinsics;
    let intrinsics = Intrinsics {
        fx: k.fx * ax,
        fy: k.fy * ay,
        cx: (k.cx + 0.5) * ax - 0.5,
        cy: (k.cy + 0.5) * ay - 0.5,
        width: w,
        height: h,
    };
    let mut gt = f.gt.clone();
    for g in &mut gt {
        let resize = |m: &Mask| {
            let mut out = Mask::new(w, h);
            for v in 0..h {
                for u in 0..w {
                    out.data[v * w + u] = m.data[source_pixel(u, v, (sw, sh), (w, h))];
                }
            }
            out
        };
        // Masks of another size are left alone: `point_targets` reports them.
        if let Some(m) = g.mask_visib.as_ref().filter(|m| m.width == sw && m.height == sh) {
            g.mask_visib = Some(resize(m));
        }
    }
    Frame {
        scene_id: f.scene_id,
        im_id: f.im_id,
        rgb: resize_rgb(&f.rgb, w, h),
        depth,
        intrinsics,
        gt,
    }
}

/// Prepares a frame for the FFB6D network. The frame is resampled to the config's size
/// unless it already has it; [`Prepared::pixel`] is the source pixel at the frame's own
/// resolution. RGB is kept at 0..255 (FFB6D-compatible mode normalises inside the
/// network only in clean mode). With `with_targets`, labels and offsets come from the
/// visible masks and GT poses.
pub fn prepare_ffb6d(
    frame: &Frame,
    objects: &ObjectSet,
    cfg: &Ffb6dPrepConfig,
    with_targets: bool,
    seed: u64,
) -> Result<Prepared> {
    let small = resize_frame(frame, cfg.width, cfg.height);
    prepare_resized(
        &small,
        (frame.depth.width, frame.depth.height),
        objects,
        cfg,
        with_targets,
        seed,
    )
}

/// As [`prepare_ffb6d`] for a frame already at the network size whose original size
/// was `orig` (for [`Prepared::pixel`]).
pub fn prepare_resized(
    frame: &Frame,
    orig: (usize, usize),
    objects: &ObjectSet,
    cfg: &Ffb6dPrepConfig,
    with_targets: bool,
    seed: u64,
) -> Result<Prepared> {
    let ctx = |e: String| Error::frame(frame, e);
    let (w, h) = (frame.depth.width, frame.depth.height);
    if (w, h) != (cfg.width, cfg.height) {
        return Err(ctx(format!(
            "frame is {w}×{h}, the FFB6D input is {}×{}",
            cfg.width, cfg.height
        )));
    }
    let ps = ffb6d_prep::Ffb6dConfig {
        n_points: cfg.n_points,
        pyramid: ffb6d_prep::PyramidConfig { k: cfg.k_n, ..Default::default() },
        ..Default::default()
    };
    let inp = ffb6d_prep::prepare_ffb6d(&frame.depth, &frame.rgb, &frame.intrinsics, &ps, seed)
        .map_err(|e| ctx(e.to_string()))?;
    let pyr = &inp.pyramid;
    if pyr.ds.len() != 4 || pyr.up.len() != 3 {
        return Err(ctx(format!(
            "index pyramid has {} encoder / {} decoder levels, FFB6D needs 4 / 3",
            pyr.ds.len(),
            pyr.up.len()
        )));
    }
    let hw = w * h;
    let mut rgb = vec![0f32; 3 * hw];
    for i in 0..hw {
        for c in 0..3 {
            rgb[c * hw + i] = f32::from(frame.rgb.data[i * 3 + c]);
        }
    }
    let flat = |m: usize| inp.xyz[..m].iter().flat_map(|p| p.iter().copied()).collect::<Vec<f32>>();
    let mut sample = Ffb6dSample {
        height: h,
        width: w,
        rgb,
        cld_rgb_nrm: inp.cld_rgb_nrm(),
        choose: inp.choose.clone(),
        cld_xyz: (0..4).map(|i| flat(pyr.n_points[i])).collect(),
        cld_nei_idx: pyr.ds.iter().map(|d| d.nei_idx.clone()).collect(),
        cld_sub_idx: (0..4).map(|i| pyr.sub_idx(i).to_vec()).collect(),
        cld_interp_idx: pyr.ds.iter().map(|d| d.interp_idx.clone()).collect(),
        r2p_ds_nei_idx: pyr.ds.iter().map(|d| d.r2p_idx.clone()).collect(),
        p2r_ds_nei_idx: pyr.ds.iter().map(|d| d.p2r_idx.clone()).collect(),
        r2p_up_nei_idx: pyr.up.iter().map(|u| u.r2p_idx.clone()).collect(),
        p2r_up_nei_idx: pyr.up.iter().map(|u| u.p2r_idx.clone()).collect(),
        labels: Vec::new(),
        kp_targ_ofst: Vec::new(),
        ctr_targ_ofst: Vec::new(),
    };
    let mut targets = None;
    if with_targets {
        let t = point_targets(frame, objects, &inp.choose)?;
        let (ctr, kp) = point_offsets(frame, objects, &t, &inp.xyz);
        sample.labels = t.labels.clone();
        sample.ctr_targ_ofst = ctr;
        sample.kp_targ_ofst = kp;
        targets = Some(t);
    }
    let pixel = inp
        .choose
        .iter()
        .map(|&p| {
            let (u, v) = (p as usize % w, p as usize / w);
            source_pixel(u, v, orig, (w, h)) as u32
        })
        .collect();
    Ok(Prepared { input: NetSample::Ffb6d(Box::new(sample)), xyz: inp.xyz, pixel, targets })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dks_geom::Rgb8;

    #[test]
    fn resize_frame_scales_intrinsics_and_samples_nearest() {
        let k = Intrinsics { fx: 100.0, fy: 80.0, cx: 3.5, cy: 1.5, width: 8, height: 4 };
        let mut depth = DepthMap::new(8, 4);
        for (i, d) in depth.data.iter_mut().enumerate() {
            *d = i as f32;
        }
        let f = Frame {
            scene_id: 1,
            im_id: 2,
            rgb: Rgb8::new(8, 4),
            depth,
            intrinsics: k,
            gt: Vec::new(),
        };
        let r = resize_frame(&f, 4, 2);
        assert_eq!((r.depth.width, r.depth.height, r.rgb.width), (4, 2, 4));
        // target (u', v') = (1, 1) ← source (⌊1.5·2⌋, ⌊1.5·2⌋) = (3, 3) → 3·8 + 3.
        assert_eq!(r.depth.data[4 + 1], 27.0);
        assert_eq!((r.intrinsics.fx, r.intrinsics.fy), (50.0, 40.0));
        // The image centre stays the centre: (3.5 + 0.5)/2 − 0.5 = 1.5.
        assert_eq!((r.intrinsics.cx, r.intrinsics.cy), (1.5, 0.5));
        assert_eq!(resize_frame(&f, 8, 4), f);
        assert_eq!(source_pixel(1, 1, (8, 4), (4, 2)), 27);
    }
}
