//! Render targets: the depth, id and visibility buffers of a pixel window, and the
//! active (edge) pixels that a supersampled pass is restricted to.

// Doc links only.
#[cfg(doc)]
use super::rasterize::Tri;

/// No triangle in the visibility buffer ([`Target::prim`]).
pub(super) const NO_PRIM: u64 = u64::MAX;

/// A rectangular window `[ou, ou + w) × [ov, ov + h)` of image pixel coordinates with
/// its buffers: the depth buffer, ids and, for shaded renders, the visibility buffer.
/// Colour is computed afterwards, once per pixel, from the triangle that won the
/// depth test (deferred shading), so hidden surfaces are never shaded.
pub(super) struct Target {
    pub(super) ou: i64,
    pub(super) ov: i64,
    pub(super) w: usize,
    pub(super) h: usize,
    pub(super) depth: Vec<f64>,
    pub(super) id: Vec<u16>,
    /// Per pixel `instance index << 32 | swap bit << 31 | face index` of the visible
    /// triangle (swap bit: the setup swapped the face's 2nd and 3rd corners, see
    /// [`Tri::ci`]), or [`NO_PRIM`] (plane or nothing); empty when the target is not
    /// shaded.
    pub(super) prim: Vec<u64>,
    /// Per pixel the barycentric weights of the visible triangle at the pixel centre
    /// (in [`Tri`] corner order), as the depth test computed them; meaningful where
    /// `prim` is not [`NO_PRIM`], empty when the target is not shaded.
    pub(super) bary: Vec<[f64; 3]>,
    /// Supersampled colour pass restricted to some output pixels: only samples of
    /// active pixels are needed (others may be skipped or left unshaded).
    pub(super) active: Option<ActivePixels>,
}

/// The output pixels of a supersampled pass that need their sub-samples (the edge
/// pixels), with a summed-area table for "any active pixel in this box" queries.
pub(super) struct ActivePixels {
    /// Supersampling factor: sample `(x, y)` belongs to pixel `(x / ss, y / ss)`.
    ss: usize,
    /// Output image size.
    w: usize,
    h: usize,
    /// `w × h` flags, row-major.
    pub(super) on: Vec<bool>,
    /// `(w + 1) × (h + 1)` prefix counts of `on`.
    sat: Vec<u32>,
}

impl ActivePixels {
    pub(super) fn new(w: usize, h: usize, ss: usize, on: Vec<bool>) -> Self {
        let mut sat = vec![0u32; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut run = 0u32;
            for x in 0..w {
                run += u32::from(on[y * w + x]);
                sat[(y + 1) * (w + 1) + x + 1] = sat[y * (w + 1) + x + 1] + run;
            }
        }
        ActivePixels { ss, w, h, on, sat }
    }

    /// Is the pixel of sample `(x, y)` (image sample coordinates, ≥ 0) active?
    #[inline]
    pub(super) fn sample_on(&self, x: usize, y: usize) -> bool {
        let (px, py) = (x / self.ss, y / self.ss);
        px < self.w && py < self.h && self.on[py * self.w + px]
    }

    /// Any active pixel among those of the samples `[x0, x1] × [y0, y1]` (image sample
    /// coordinates, ≥ 0)?
    pub(super) fn any(&self, x0: usize, y0: usize, x1: usize, y1: usize) -> bool {
        let (px0, py0) = (x0 / self.ss, y0 / self.ss);
        let (px1, py1) = ((x1 / self.ss).min(self.w - 1), (y1 / self.ss).min(self.h - 1));
        if px0 > px1 || py0 > py1 {
            return false;
        }
        let w1 = self.w + 1;
        let s = |x: usize, y: usize| self.sat[y * w1 + x] as i64;
        s(px1 + 1, py1 + 1) - s(px0, py1 + 1) - s(px1 + 1, py0) + s(px0, py0) > 0
    }

    /// Bounding box `[x0, y0, x1, y1]` (inclusive, output pixels) of the active pixels.
    pub(super) fn bbox(&self) -> Option<[usize; 4]> {
        let mut b: Option<[usize; 4]> = None;
        for y in 0..self.h {
            for x in 0..self.w {
                if self.on[y * self.w + x] {
                    let r = b.get_or_insert([x, y, x, y]);
                    r[0] = r[0].min(x);
                    r[1] = r[1].min(y);
                    r[2] = r[2].max(x);
                    r[3] = r[3].max(y);
                }
            }
        }
        b
    }
}

impl Target {
    pub(super) fn new(ou: i64, ov: i64, w: usize, h: usize, shaded: bool) -> Self {
        let n = w * h;
        Target {
            ou,
            ov,
            w,
            h,
            depth: vec![f64::INFINITY; n],
            id: vec![0; n],
            prim: if shaded { vec![NO_PRIM; n] } else { Vec::new() },
            bary: if shaded { vec![[0.0; 3]; n] } else { Vec::new() },
            active: None,
        }
    }
}
