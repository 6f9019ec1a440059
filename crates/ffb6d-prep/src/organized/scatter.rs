//! Grid pixel → nearest point (FFB6D's `p2r`): the points scattered to the pixels of a
//! window around their projection, each pixel's result checked by its certificate.

use std::sync::OnceLock;

use rayon::prelude::*;

use super::grid::{OrganizedGrid, QProj, ROWS_PER_TASK};
use super::kernels::{cert_row, scatter_row};
use crate::grid_knn::{dist2_f64, ProjectedIndex};
use crate::pack::scatter_block;

/// Per-pixel data of the certificate of [`OrganizedGrid::nn_of_points`], one plane
/// per field (row-major like the grid): the pixel's `Z`, its re-projection's offsets
/// `|u − s·j|`, `|v − s·i|` (pixels) from the nominal position, `1/k_u`, `1/k_v` and
/// the margin of [`QProj`]; `z = 0` (and all other fields 0) for a pixel that does
/// not project.
#[derive(Debug, Clone, Default)]
pub(super) struct PixCerts {
    z: Vec<f64>,
    du: Vec<f64>,
    dv: Vec<f64>,
    iku: Vec<f64>,
    ikv: Vec<f64>,
    margin: Vec<f64>,
}

impl PixCerts {
    /// True when every point within squared distance `d2` of pixel `g` projects
    /// within `w` pixels (Chebyshev) of its nominal position: the test
    /// `B_a(r) + d_a ≤ w` of both axes ([`QProj::bound`], `B = f·k + margin`,
    /// `f = r/(Z − r)`) solved for `r`: `f ≤ F = min_a (w − margin − d_a)/k_a`, i.e.
    /// `r ≤ F·Z/(1 + F)` (which implies `r < Z`), shrunk by a relative `10⁻¹²`
    /// against rounding (the margin of the bound is far larger).
    #[inline(always)]
    fn covers(&self, g: usize, d2: f64, w: f64) -> bool {
        let (z, m) = (self.z[g], self.margin[g]);
        let f = ((w - m - self.du[g]) * self.iku[g]).min((w - m - self.dv[g]) * self.ikv[g]);
        let t = f * z / (1.0 + f);
        z > 0.0 && f >= 0.0 && d2 <= t * t * (1.0 - 1e-12)
    }
}

impl OrganizedGrid<'_> {
    /// Builds the certificates of [`OrganizedGrid::nn_of_points`] now (in parallel)
    /// rather than on first need. They are built behind a `OnceLock`, and a thread
    /// that needs them while another builds them waits outside rayon. So a caller that
    /// starts several scatters on one grid at once (the index pyramid) builds them
    /// first.
    pub fn prepare_scatter(&self) {
        self.cert.get_or_init(|| self.pixel_certs());
    }

    /// [`PixCerts`] of every pixel, in parallel.
    fn pixel_certs(&self) -> PixCerts {
        let n = self.pts.len();
        let mut c = PixCerts {
            z: vec![0.0; n],
            du: vec![0.0; n],
            dv: vec![0.0; n],
            iku: vec![0.0; n],
            ikv: vec![0.0; n],
            margin: vec![0.0; n],
        };
        let (gw, s, chunk) = (self.gw, self.stride, self.gw.max(1) * ROWS_PER_TASK);
        let [xs, ys, zs] = &self.planes;
        let PixCerts { z, du, dv, iku, ikv, margin } = &mut c;
        let outs = z
            .par_chunks_mut(chunk)
            .zip(du.par_chunks_mut(chunk))
            .zip(dv.par_chunks_mut(chunk))
            .zip(iku.par_chunks_mut(chunk))
            .zip(ikv.par_chunks_mut(chunk))
            .zip(margin.par_chunks_mut(chunk));
        outs.enumerate().for_each(|(c, (((((z, du), dv), iku), ikv), margin))| {
            for (r, o) in z.chunks_mut(gw).enumerate() {
                let i = c * ROWS_PER_TASK + r;
                let (a, b) = (i * gw, i * gw + o.len());
                let ro = r * gw..r * gw + o.len();
                cert_row(
                    &self.proj,
                    s,
                    s * i as f64,
                    [&xs[a..b], &ys[a..b], &zs[a..b]],
                    [
                        o,
                        &mut du[ro.clone()],
                        &mut dv[ro.clone()],
                        &mut iku[ro.clone()],
                        &mut ikv[ro.clone()],
                        &mut margin[ro],
                    ],
                );
            }
        });
        c
    }

    /// The nearest of `points` (ties: lowest index) of every grid pixel, `gw·gh`
    /// entries, in parallel, by scattering each point to the grid pixels whose nominal
    /// position lies within `w_px` pixels (Chebyshev) of its projection. `index` must
    /// be a [`ProjectedIndex`] of `points` (it answers the pixels the scatter does not
    /// cover). Exact for any `w_px`; FFB6D's levels want about 1.5× the point spacing.
    /// An empty `points` gives an empty result.
    pub fn nn_of_points(&self, points: &[[f32; 3]], index: &ProjectedIndex, w_px: f64) -> Vec<u32> {
        if points.is_empty() || index.len() != points.len() || self.pts.is_empty() {
            return Vec::new();
        }
        let w = if w_px.is_finite() { w_px.max(0.0) } else { 0.0 };
        // Projectable points sorted by v; the rest is checked by brute force per pixel.
        let mut proj_pts: Vec<(f64, f64, u32)> = Vec::with_capacity(points.len());
        let mut extra: Vec<u32> = Vec::new();
        for (i, p) in points.iter().enumerate() {
            match QProj::new(&self.proj, p) {
                Some(qp) => proj_pts.push((qp.v, qp.u, i as u32)),
                None => extra.push(i as u32),
            }
        }
        proj_pts.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
        let cert = self.cert.get_or_init(|| self.pixel_certs());
        let [xs, ys, zs] = &self.planes;
        let origin_nn = OnceLock::new();
        let gw = self.gw;
        let band = 8usize;
        let mut out = vec![0u32; self.pts.len()];
        out.par_chunks_mut(gw * band).enumerate().for_each(|(b, o)| {
            let (i_lo, i_hi) = (b * band, b * band + o.len() / gw - 1);
            let mut bd = vec![f64::INFINITY; o.len()];
            let mut bi = vec![u32::MAX; o.len()];
            let (v_lo, v_hi) = (self.stride * i_lo as f64 - w, self.stride * i_hi as f64 + w);
            let a = proj_pts.partition_point(|p| p.0 < v_lo);
            for &(vc, uc, pi) in proj_pts[a..].iter().take_while(|p| p.0 <= v_hi) {
                let (Some((r0, r1)), Some((c0, c1))) =
                    (self.range(vc, w, self.gh), self.range(uc, w, gw))
                else {
                    continue;
                };
                let p = points[pi as usize].map(f64::from);
                let (i0, i1) = (r0.max(i_lo), r1.min(i_hi));
                if i0 <= i1 {
                    // The window's rows in this band: one block (in range by
                    // construction; `scatter_block` checks it all the same).
                    scatter_block(
                        &p,
                        pi,
                        [xs, ys, zs],
                        (i0 * gw + c0, gw),
                        &mut bd,
                        &mut bi,
                        ((i0 - i_lo) * gw + c0, gw),
                        (i1 + 1 - i0, c1 + 1 - c0),
                        scatter_row,
                    );
                }
            }
            let g0 = i_lo * gw;
            for (o_g, (g, q)) in o.iter_mut().zip(self.pts[g0..].iter().enumerate()) {
                *o_g = if cert.z[g0 + g] > 0.0 {
                    if bi[g] != u32::MAX && cert.covers(g0 + g, bd[g], w) {
                        let (mut d0, mut i0) = (bd[g], bi[g]);
                        for &e in &extra {
                            let d = dist2_f64(&points[e as usize], q);
                            if d.total_cmp(&d0).then(e.cmp(&i0)).is_lt() {
                                (d0, i0) = (d, e);
                            }
                        }
                        i0
                    } else if bi[g] != u32::MAX {
                        // The window's best bounds the search (≈ 3 % of the pixels
                        // of the YCB-Video frame's stride-2 grid come here).
                        index.nn_seeded(q, bd[g], bi[g])
                    } else {
                        index.knn(q, 1).first().copied().unwrap_or(0)
                    }
                } else if *q == [0.0; 3] {
                    *origin_nn.get_or_init(|| index.knn(&[0.0; 3], 1).first().copied().unwrap_or(0))
                } else {
                    index.knn(q, 1).first().copied().unwrap_or(0)
                };
            }
        });
        out
    }
}
