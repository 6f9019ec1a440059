//! FFB6D's training-data treatment (its YCB-Video loader, `ycb_dataset.py`):
//! ColorJitter(0.2, 0.2, 0.2, 0.05) on every frame; on synthetic frames also
//! [`rgb_add_noise`] (HSV scaling, sharpen, motion and Gaussian blur, noise), a real
//! frame's background pasted into the pixels without an object (colour) and into the
//! missing depth, and with p = 0.2 a second [`rgb_add_noise`]. No geometric
//! augmentation. Not done: FFB6D's depth completion (`fill_missing`, ip_basic) of
//! every frame. All effects are seeded by the caller's RNG.

use dks_geom::{Mask, Rgb8};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rgbd_io::Frame;

/// The union of a frame's visible GT masks (W×H), `None` when it has none of its size.
pub fn object_mask(frame: &Frame) -> Option<Mask> {
    let (w, h) = (frame.rgb.width, frame.rgb.height);
    let mut out: Option<Mask> = None;
    for m in frame.gt.iter().filter_map(|g| g.mask_visib.as_ref()) {
        if m.width != w || m.height != h {
            continue;
        }
        let o = out.get_or_insert_with(|| Mask::new(w, h));
        for (a, &b) in o.data.iter_mut().zip(&m.data) {
            *a |= b;
        }
    }
    out
}

/// Object colour randomisation: each GT instance with a visible mask of the frame's size
/// is, with probability `p`, recoloured by rotating the hue of its visible pixels by
/// 0.15–0.85 of a turn (saturation and value kept, so greys, whites and the texture's
/// light-dark pattern stay). A network can then not name an object by its colour
/// alone, and has to use its shape and texture layout as well. Returns the number of
/// instances recoloured. Deterministic for a seeded `rng`.
pub fn object_hue(frame: &mut Frame, p: f64, rng: &mut ChaCha8Rng) -> usize {
    let (w, h) = (frame.rgb.width, frame.rgb.height);
    let mut n = 0;
    for g in &frame.gt {
        let Some(m) = g.mask_visib.as_ref().filter(|m| m.width == w && m.height == h) else {
            continue;
        };
        if rng.random::<f64>() >= p {
            continue;
        }
        let shift = rng.random_range(0.15f32..0.85);
        for (px, _) in frame.rgb.data.chunks_exact_mut(3).zip(&m.data).filter(|(_, &on)| on) {
            let [hh, ss, vv] = rgb_to_hsv([px[0] as f32, px[1] as f32, px[2] as f32]);
            let q = hsv_to_rgb([(hh + shift).rem_euclid(1.0), ss, vv]);
            for (c, x) in px.iter_mut().zip(q) {
                *c = to_u8(x);
            }
        }
        n += 1;
    }
    n
}

fn rgb_to_hsv(p: [f32; 3]) -> [f32; 3] {
    let (r, g, b) = (p[0] / 255.0, p[1] / 255.0, p[2] / 255.0);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let h = if d <= 0.0 {
        0.0
    } else if max == r {
        ((g - b) / d).rem_euclid(6.0) / 6.0
    } else if max == g {
        ((b - r) / d + 2.0) / 6.0
    } else {
        ((r - g) / d + 4.0) / 6.0
    };
    let s = if max <= 0.0 { 0.0 } else { d / max };
    [h, s, max]
}

/// [`dks_synth::objects::hsv_to_rgb`] on f32 triples (h in turns, RGB 0–255).
fn hsv_to_rgb([h, s, v]: [f32; 3]) -> [f32; 3] {
    dks_synth::objects::hsv_to_rgb(h as f64, s as f64, v as f64).map(|c| c as f32)
}

fn to_u8(x: f32) -> u8 {
    x.round().clamp(0.0, 255.0) as u8
}

/// torchvision's ColorJitter(0.2, 0.2, 0.2, 0.05), in its fixed order: brightness,
/// contrast (about the mean grey), saturation, hue (a shift of ±0.05 of a turn).
pub fn color_jitter(rgb: &mut Rgb8, rng: &mut ChaCha8Rng) {
    let bright = rng.random_range(0.8f32..1.2);
    let contrast = rng.random_range(0.8f32..1.2);
    let sat = rng.random_range(0.8f32..1.2);
    let hue = rng.random_range(-0.05f32..0.05);
    let grey = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    let mut img: Vec<f32> = rgb.data.iter().map(|&x| (x as f32 * bright).min(255.0)).collect();
    let n = (img.len() / 3).max(1) as f32;
    let mean = img.chunks_exact(3).map(grey).sum::<f32>() / n;
    for px in img.chunks_exact_mut(3) {
        for c in px.iter_mut() {
            *c = ((*c - mean) * contrast + mean).clamp(0.0, 255.0);
        }
        let g = grey(px);
        for c in px.iter_mut() {
            *c = (g + (*c - g) * sat).clamp(0.0, 255.0);
        }
        let [h, s, v] = rgb_to_hsv([px[0], px[1], px[2]]);
        px.copy_from_slice(&hsv_to_rgb([h + hue, s, v]));
    }
    for (o, x) in rgb.data.iter_mut().zip(&img) {
        *o = to_u8(*x);
    }
}

/// Wide photometric randomisation in the spirit of GDRNPP's synthetic-to-real recipe:
/// each of the effects below with its own probability, in random order — saturation
/// ×0.3–2 (0.4), brightness ×0.5–1.6 (0.5), contrast ×0.5–2 about the mean grey
/// (0.4), gamma 0.6–1.6 (0.3), per-channel gains ×0.7–1.3 (0.5), per-channel offsets
/// ±25 (0.4), hue shift ±0.06 of a turn (0.3), one channel inverted (0.03), coarse
/// dropout of 2–10 % of 8–24 px cells to black (0.3). RGB only; seeded by `rng`.
pub fn photometric_wide(rgb: &mut Rgb8, rng: &mut ChaCha8Rng) {
    let mut order: Vec<u8> = (0..9).collect();
    rand::seq::SliceRandom::shuffle(order.as_mut_slice(), rng);
    let mut img: Vec<f32> = rgb.data.iter().map(|&x| x as f32).collect();
    let grey = |p: &[f32]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    for op in order {
        match op {
            0 if rng.random_bool(0.4) => {
                let s = rng.random_range(0.3f32..2.0);
                for px in img.chunks_exact_mut(3) {
                    let g = grey(px);
                    px.iter_mut().for_each(|c| *c = (g + (*c - g) * s).clamp(0.0, 255.0));
                }
            }
            1 if rng.random_bool(0.5) => {
                let b = rng.random_range(0.5f32..1.6);
                img.iter_mut().for_each(|c| *c = (*c * b).min(255.0));
            }
            2 if rng.random_bool(0.4) => {
                let k = rng.random_range(0.5f32..2.0);
                let n = (img.len() / 3).max(1) as f32;
                let mean = img.chunks_exact(3).map(grey).sum::<f32>() / n;
                img.iter_mut().for_each(|c| *c = ((*c - mean) * k + mean).clamp(0.0, 255.0));
            }
            3 if rng.random_bool(0.3) => {
                let g = rng.random_range(0.6f32..1.6);
                img.iter_mut().for_each(|c| *c = 255.0 * (*c / 255.0).max(0.0).powf(g));
            }
            4 if rng.random_bool(0.5) => {
                let k: [f32; 3] = std::array::from_fn(|_| rng.random_range(0.7f32..1.3));
                for px in img.chunks_exact_mut(3) {
                    px.iter_mut().zip(k).for_each(|(c, k)| *c = (*c * k).min(255.0));
                }
            }
            5 if rng.random_bool(0.4) => {
                let o: [f32; 3] = std::array::from_fn(|_| rng.random_range(-25.0f32..25.0));
                for px in img.chunks_exact_mut(3) {
                    px.iter_mut().zip(o).for_each(|(c, o)| *c = (*c + o).clamp(0.0, 255.0));
                }
            }
            6 if rng.random_bool(0.3) => {
                let hue = rng.random_range(-0.06f32..0.06);
                for px in img.chunks_exact_mut(3) {
                    let [h, s, v] = rgb_to_hsv([px[0], px[1], px[2]]);
                    px.copy_from_slice(&hsv_to_rgb([h + hue, s, v]));
                }
            }
            7 if rng.random_bool(0.03) => {
                let c = rng.random_range(0..3usize);
                for px in img.chunks_exact_mut(3) {
                    px[c] = 255.0 - px[c];
                }
            }
            8 if rng.random_bool(0.3) => {
                let (w, h) = (rgb.width, rgb.height);
                let cell = rng.random_range(8..=24usize);
                let frac = rng.random_range(0.02f64..0.10);
                for cy in 0..h.div_ceil(cell) {
                    for cx in 0..w.div_ceil(cell) {
                        if !rng.random_bool(frac) {
                            continue;
                        }
                        for y in cy * cell..((cy + 1) * cell).min(h) {
                            let row = &mut img
                                [(y * w + cx * cell) * 3..(y * w + ((cx + 1) * cell).min(w)) * 3];
                            row.fill(0.0);
                        }
                    }
                }
            }
            _ => {}
        }
    }
    for (o, x) in rgb.data.iter_mut().zip(&img) {
        *o = to_u8(*x);
    }
}

/// 3×3 convolution of every channel with `k` (row-major), borders clamped.
fn convolve3(rgb: &mut Rgb8, k: &[f32; 9]) {
    let (w, h) = (rgb.width, rgb.height);
    let src = rgb.data.clone();
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut acc = 0.0f32;
                for (i, kv) in k.iter().enumerate() {
                    let xx = (x as i64 + (i % 3) as i64 - 1).clamp(0, w as i64 - 1) as usize;
                    let yy = (y as i64 + (i / 3) as i64 - 1).clamp(0, h as i64 - 1) as usize;
                    acc += kv * src[(yy * w + xx) * 3 + c] as f32;
                }
                rgb.data[(y * w + x) * 3 + c] = to_u8(acc);
            }
        }
    }
}

/// Averages the pixels on a line of `len` px at `angle` (radians) starting at each
/// pixel (FFB6D's kernel: a line from the kernel centre, one-sided).
fn motion_blur(rgb: &mut Rgb8, len: usize, angle: f32) {
    let (w, h) = (rgb.width, rgb.height);
    let src = rgb.data.clone();
    let (dx, dy) = (angle.cos(), angle.sin());
    let n = len + 1;
    for y in 0..h {
        for x in 0..w {
            let mut acc = [0f32; 3];
            for t in 0..n {
                let s = t as f32;
                let xx = (x as f32 + s * dx).round().clamp(0.0, (w - 1) as f32) as usize;
                let yy = (y as f32 + s * dy).round().clamp(0.0, (h - 1) as f32) as usize;
                for (c, a) in acc.iter_mut().enumerate() {
                    *a += src[(yy * w + xx) * 3 + c] as f32;
                }
            }
            for (c, a) in acc.iter().enumerate() {
                rgb.data[(y * w + x) * 3 + c] = to_u8(a / n as f32);
            }
        }
    }
}

fn gaussian_noise(rgb: &mut Rgb8, sigma: f32, rng: &mut ChaCha8Rng) {
    if let Ok(n) = Normal::new(0.0f32, sigma.max(1e-6)) {
        for x in rgb.data.iter_mut() {
            *x = to_u8(*x as f32 + n.sample(rng));
        }
    }
}

/// Gaussian blur with a `size`×`size` kernel (3 or 5) of standard deviation `sigma`
/// (px; ≤ 0: OpenCV's default for the size, 0.3·((size − 1)/2 − 1) + 0.8).
fn gaussian_blur(rgb: &mut Rgb8, size: usize, sigma: f32) {
    let half = (size / 2) as i64;
    let sigma = if sigma > 0.0 { sigma } else { 0.3 * ((size as f32 - 1.0) / 2.0 - 1.0) + 0.8 };
    let k: Vec<f32> =
        (-half..=half).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| v / sum).collect();
    let (w, h) = (rgb.width, rgb.height);
    let mut tmp = vec![0f32; w * h * 3];
    let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                tmp[(y * w + x) * 3 + c] = (-half..=half)
                    .map(|i| {
                        k[(i + half) as usize]
                            * rgb.data[(y * w + clamp(x as i64 + i, w)) * 3 + c] as f32
                    })
                    .sum();
            }
        }
    }
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let v: f32 = (-half..=half)
                    .map(|i| k[(i + half) as usize] * tmp[(clamp(y as i64 + i, h) * w + x) * 3 + c])
                    .sum();
                rgb.data[(y * w + x) * 3 + c] = to_u8(v);
            }
        }
    }
}

/// FFB6D's `rgb_add_noise` (YCB-Video): HSV scaling (S ×1.25–1.45, V ×1.15–1.35);
/// p = 0.2 each: sharpen (−1 around a centre of 9–12, normalised), motion blur
/// (1–15 px at a random angle), Gaussian blur (3×3, or 5×5 with p = 0.2, σ < 1);
/// Gaussian noise of σ = 0–14 (0–24 with p = 0.2); p = 0.2: more noise of σ = 7.
pub fn rgb_add_noise(rgb: &mut Rgb8, rng: &mut ChaCha8Rng) {
    let s_gain = rng.random_range(1.25f32..1.45);
    let v_gain = rng.random_range(1.15f32..1.35);
    for px in rgb.data.chunks_exact_mut(3) {
        let [h, s, v] = rgb_to_hsv([px[0] as f32, px[1] as f32, px[2] as f32]);
        let out = hsv_to_rgb([h, (s * s_gain).min(1.0), (v * v_gain).min(1.0)]);
        for (o, x) in px.iter_mut().zip(out) {
            *o = to_u8(x);
        }
    }
    if rng.random_bool(0.2) {
        let centre = rng.random_range(9.0f32..12.0);
        let sum = centre - 8.0;
        let mut k = [-1.0 / sum; 9];
        k[4] = centre / sum;
        convolve3(rgb, &k);
    }
    if rng.random_bool(0.2) {
        let angle = (rng.random_range(0..360u32) as f32).to_radians();
        let len = rng.random_range(1..=15usize);
        motion_blur(rgb, len, angle);
    }
    if rng.random_bool(0.2) {
        let size = if rng.random_bool(0.8) { 3 } else { 5 };
        gaussian_blur(rgb, size, rng.random_range(0.0f32..1.0));
    }
    let sigma =
        if rng.random_bool(0.8) { rng.random_range(0..15u32) } else { rng.random_range(0..25u32) };
    gaussian_noise(rgb, sigma as f32, rng);
    if rng.random_bool(0.2) {
        gaussian_noise(rgb, 7.0, rng);
    }
}

/// FFB6D's treatment of a synthetic training frame (YCB-Video's `data_syn`), in
/// place: [`rgb_add_noise`]; with `background` (a real frame and its
/// [`object_mask`]), [`paste_real_background`]; p = 0.2: [`rgb_add_noise`] again.
/// The ground truth is untouched.
pub fn ffb6d_synthetic(
    frame: &mut Frame,
    background: Option<(&Frame, Option<&Mask>)>,
    rng: &mut ChaCha8Rng,
) {
    rgb_add_noise(&mut frame.rgb, rng);
    if let Some((bg, bg_mask)) = background {
        paste_real_background(frame, bg, bg_mask);
    }
    if rng.random_bool(0.2) {
        rgb_add_noise(&mut frame.rgb, rng);
    }
}

/// The background paste of [`ffb6d_synthetic`]; a background of another size is
/// sampled at the nearest pixel.
pub fn paste_real_background(frame: &mut Frame, bg: &Frame, bg_mask: Option<&Mask>) {
    let (w, h) = (frame.rgb.width, frame.rgb.height);
    let (bw, bh) = (bg.rgb.width, bg.rgb.height);
    if w == 0 || h == 0 || bw == 0 || bh == 0 || bg.depth.data.len() != bw * bh {
        return;
    }
    let own = object_mask(frame);
    for y in 0..h {
        let by = ((y as f64 + 0.5) * bh as f64 / h as f64) as usize;
        for x in 0..w {
            let bx = ((x as f64 + 0.5) * bw as f64 / w as f64) as usize;
            let (i, j) = (y * w + x, by.min(bh - 1) * bw + bx.min(bw - 1));
            let bg_is_object = bg_mask.is_some_and(|m| m.data.get(j) == Some(&true));
            if !own.as_ref().is_some_and(|m| m.data[i]) {
                for c in 0..3 {
                    frame.rgb.data[i * 3 + c] =
                        if bg_is_object { 0 } else { bg.rgb.data[j * 3 + c] };
                }
            }
            if frame.depth.data.get(i) == Some(&0.0) {
                frame.depth.data[i] = if bg_is_object { 0.0 } else { bg.depth.data[j] };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dks_geom::{DepthMap, Intrinsics};
    use rand::SeedableRng;

    fn frame(w: usize, h: usize, color: [u8; 3], z: f32) -> Frame {
        let k = Intrinsics { fx: 50.0, fy: 50.0, cx: 7.5, cy: 5.5, width: w, height: h };
        let mut rgb = Rgb8::new(w, h);
        rgb.data.chunks_exact_mut(3).for_each(|p| p.copy_from_slice(&color));
        let depth = DepthMap { width: w, height: h, data: vec![z; w * h] };
        Frame { scene_id: 0, im_id: 0, rgb, depth, intrinsics: k, gt: Vec::new() }
    }

    fn with_object(mut f: Frame, x0: usize, x1: usize) -> Frame {
        let (w, h) = (f.rgb.width, f.rgb.height);
        let mut m = Mask::new(w, h);
        for y in 0..h {
            for x in x0..x1 {
                m.data[y * w + x] = true;
            }
        }
        f.gt.push(rgbd_io::GtInstance {
            obj_id: 1,
            gt_index: 0,
            pose: dks_geom::Pose::identity(),
            visib_fract: Some(1.0),
            mask_visib: Some(m),
        });
        f
    }

    #[test]
    fn object_hue_recolours_only_the_objects_and_keeps_greys() {
        let mut f = with_object(frame(16, 12, [200, 30, 30], 1.0), 4, 10);
        // A white stripe on the object: its hue is undefined and must stay white.
        for y in 0..12 {
            f.rgb.data[(y * 16 + 5) * 3..(y * 16 + 6) * 3].copy_from_slice(&[250, 250, 250]);
        }
        let orig = f.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        assert_eq!(object_hue(&mut f.clone(), 0.0, &mut rng), 0);
        assert_eq!(object_hue(&mut f, 1.0, &mut rng), 1);
        for y in 0..12 {
            for x in 0..16 {
                let i = (y * 16 + x) * 3;
                let (a, b) = (&orig.rgb.data[i..i + 3], &f.rgb.data[i..i + 3]);
                if !(4..10).contains(&x) || x == 5 {
                    assert_eq!(a, b, "({x}, {y}) outside the red object changed");
                } else {
                    // Red became another hue of the same value and saturation.
                    assert_ne!(a, b);
                    let (h0, h1) = (
                        rgb_to_hsv([200.0, 30.0, 30.0]),
                        rgb_to_hsv([b[0] as f32, b[1] as f32, b[2] as f32]),
                    );
                    let dh = (h1[0] - h0[0]).rem_euclid(1.0);
                    assert!((0.14..0.86).contains(&dh), "hue moved by {dh}");
                    assert!((h1[2] - h0[2]).abs() < 0.01 && (h1[1] - h0[1]).abs() < 0.02);
                }
            }
        }
        // Same seed, same result.
        let mut again = orig.clone();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        object_hue(&mut orig.clone(), 0.0, &mut rng);
        object_hue(&mut again, 1.0, &mut rng);
        assert_eq!(again.rgb, f.rgb);
    }

    #[test]
    fn filters_keep_flat_images_flat_and_blur_spreads_a_dot() {
        let mut flat = frame(9, 7, [100, 50, 200], 1.0).rgb;
        let orig = flat.clone();
        let mut k = [-1.0 / 2.5; 9];
        k[4] = 10.5 / 2.5;
        convolve3(&mut flat, &k);
        gaussian_blur(&mut flat, 5, 0.7);
        motion_blur(&mut flat, 6, 0.4);
        assert_eq!(flat, orig, "normalised kernels keep a flat image");
        let mut dot = frame(9, 7, [0, 0, 0], 1.0).rgb;
        dot.put(4, 3, [255, 255, 255]);
        gaussian_blur(&mut dot, 3, 0.0);
        let at = |x: usize, y: usize| dot.data[(y * 9 + x) * 3] as i32;
        assert!(at(4, 3) > at(5, 3) && at(5, 3) > at(6, 3) && at(6, 3) == 0, "{dot:?}");
        let total: i32 = dot.data.iter().step_by(3).map(|&v| v as i32).sum();
        assert!((total - 255).abs() <= 6, "{total}");
    }

    #[test]
    fn wide_photometric_is_seeded_and_spans_far_more_than_jitter() {
        // A saturated red patch on grey, like a YCB object on a table.
        let mut base = frame(128, 96, [120, 120, 120], 1.0).rgb;
        for y in 24..72 {
            for x in 32..96 {
                base.put(x, y, [150, 60, 50]);
            }
        }
        let sat = |img: &Rgb8| rgb_to_hsv(img.get(64, 48).map(f32::from))[1];
        let run = |seed| {
            let mut img = base.clone();
            photometric_wide(&mut img, &mut ChaCha8Rng::seed_from_u64(seed));
            img
        };
        assert_eq!(run(3).data, run(3).data);
        let (mut changed, mut sats, mut dropped) = (0, Vec::new(), 0);
        for seed in 0..200 {
            let img = run(seed);
            assert_eq!((img.width, img.height), (128, 96));
            changed += usize::from(img.data != base.data);
            if img.get(64, 48) != [0, 0, 0] {
                sats.push(sat(&img) / sat(&base));
            }
            dropped += usize::from(img.data.chunks_exact(3).any(|p| p == [0, 0, 0]));
        }
        let (lo, hi) = sats.iter().fold((f32::MAX, f32::MIN), |(a, b), &s| (a.min(s), b.max(s)));
        // ColorJitter(0.2, …) moves saturation by ±20 %; the real Xtion frames are far
        // more saturated than the scanned textures.
        assert!(changed > 180, "{changed} of 200 changed");
        assert!(lo < 0.6 && hi > 1.4, "saturation ratio range {lo}..{hi}");
        assert!(dropped > 10 && dropped < 120, "coarse dropout in {dropped} of 200");
    }

    #[test]
    fn hsv_round_trips() {
        for p in [[0.0, 0.0, 0.0], [255.0, 0.0, 0.0], [10.0, 200.0, 90.0], [255.0, 255.0, 255.0]] {
            let q = hsv_to_rgb(rgb_to_hsv(p));
            assert!((0..3).all(|c| (p[c] - q[c]).abs() < 1e-3), "{p:?} → {q:?}");
        }
    }

    #[test]
    fn jitter_is_seeded_bounded_and_keeps_grey_grey_under_hue_shift() {
        let base = frame(16, 12, [120, 120, 120], 1.0);
        let run = |seed| {
            let mut f = base.clone();
            color_jitter(&mut f.rgb, &mut ChaCha8Rng::seed_from_u64(seed));
            f.rgb
        };
        assert_eq!(run(1), run(1));
        for seed in 0..10 {
            let img = run(seed);
            // Brightness 0.8–1.2 of 120; a grey image has no saturation or hue to change.
            assert!(img.data.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]));
            assert!(img.data.iter().all(|&v| (95..=145).contains(&v)), "seed {seed}");
        }
        assert!((0..10).any(|s| run(s) != base.rgb));
    }

    #[test]
    fn real_background_fills_colour_off_the_objects_and_missing_depth() {
        let (w, h) = (16, 12);
        // Synthetic: object in columns 4..8 (red), no depth off the object.
        let mut syn = with_object(frame(w, h, [200, 0, 0], 0.0), 4, 8);
        for y in 0..h {
            for x in 4..8 {
                syn.depth.data[y * w + x] = 0.7;
            }
        }
        // Real: green, depth 1.5 m, its own object in columns 10..12.
        let real = with_object(frame(w, h, [0, 150, 0], 1.5), 10, 12);
        let m = object_mask(&real);
        paste_real_background(&mut syn, &real, m.as_ref());
        for y in 0..h {
            for x in 0..w {
                let (i, px) = (y * w + x, &syn.rgb.data[(y * w + x) * 3..(y * w + x) * 3 + 3]);
                let z = syn.depth.data[i];
                match x {
                    4..8 => assert!(px == [200, 0, 0] && z == 0.7, "object kept at {x}"),
                    10..12 => assert!(px == [0, 0, 0] && z == 0.0, "real object masked at {x}"),
                    _ => assert!(px == [0, 150, 0] && z == 1.5, "background pasted at {x}"),
                }
            }
        }
        // The whole treatment is seeded and leaves the ground truth alone.
        let base = with_object(frame(w, h, [90, 60, 30], 0.0), 4, 8);
        let run = |seed| {
            let mut f = base.clone();
            ffb6d_synthetic(
                &mut f,
                Some((&real, m.as_ref())),
                &mut ChaCha8Rng::seed_from_u64(seed),
            );
            f
        };
        assert_eq!(run(5).rgb, run(5).rgb);
        assert_eq!(run(5).gt, base.gt);
        assert!(run(5).depth.data.iter().filter(|&&z| z == 1.5).count() > 0);
    }
}
