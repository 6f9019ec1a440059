//! Golden parity test against FFB6D's own pre-processing: the fixture
//! `../shared/parity/ffb6d_small.safetensors` (two 120×160 frames, N = 1536, made with
//! FFB6D's `get_item` semantics and scipy `cKDTree`; see `../shared/parity/README.md`).
//!
//! From `frame.depth_m`, `frame.K`, `input.rgb` and `input.choose` we recompute the
//! normal map, the point features and every index tensor and compare them with the
//! stored ones. Index rows must be identical, except rows whose neighbours differ only
//! in the order of equal-distance ties: those must have the same distance at every
//! position. Run with `--nocapture` for the match counts.

#![allow(clippy::unwrap_used)] // test helpers on a fixed fixture

use std::collections::BTreeMap;
use std::path::PathBuf;

use dks_geom::{DepthMap, Intrinsics, Rgb8};
use ffb6d_prep::grid_knn::dist2_f64;
use ffb6d_prep::normal_map_ffb6d;
use ffb6d_prep::{prepare_ffb6d_from_choose, Ffb6dConfig};
use safetensors::{Dtype, SafeTensors};

fn fixture_path() -> PathBuf {
    dkspose_shared::require("parity/ffb6d_small.safetensors")
}

struct Fixture<'a>(SafeTensors<'a>);

impl Fixture<'_> {
    fn f32s(&self, key: &str) -> (Vec<f32>, Vec<usize>) {
        let t = self.0.tensor(key).unwrap_or_else(|e| panic!("fixture key {key}: {e}"));
        assert_eq!(t.dtype(), Dtype::F32, "{key}");
        let v = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        (v, t.shape().to_vec())
    }

    fn i64s(&self, key: &str) -> (Vec<i64>, Vec<usize>) {
        let t = self.0.tensor(key).unwrap_or_else(|e| panic!("fixture key {key}: {e}"));
        assert_eq!(t.dtype(), Dtype::I64, "{key}");
        let v =
            t.data().chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect();
        (v, t.shape().to_vec())
    }
}

/// Per-key row statistics.
#[derive(Debug, Default, Clone, Copy)]
struct Stats {
    rows: usize,
    identical_rows: usize,
    tie_rows: usize,
    elems: usize,
    equal_elems: usize,
}

/// Compares `ours` with `theirs` (both `[rows × k]`), where row `r` lists neighbours of
/// `queries[r]` among `cands`. Panics on any difference that is not an equal-distance
/// tie reordering.
fn compare(
    key: &str,
    ours: &[u32],
    theirs: &[i64],
    k: usize,
    queries: &[[f32; 3]],
    cands: &[[f32; 3]],
) -> Stats {
    assert_eq!(ours.len(), theirs.len(), "{key}: length");
    assert_eq!(ours.len(), queries.len() * k, "{key}: rows");
    let mut s = Stats::default();
    for (r, (o, t)) in ours.chunks(k).zip(theirs.chunks(k)).enumerate() {
        s.rows += 1;
        s.elems += k;
        let eq = o.iter().zip(t).filter(|(a, b)| **a as i64 == **b).count();
        s.equal_elems += eq;
        if eq == k {
            s.identical_rows += 1;
            continue;
        }
        let q = &queries[r];
        for j in 0..k {
            let tj = usize::try_from(t[j]).unwrap();
            assert!(tj < cands.len(), "{key} row {r}: index {tj} out of range");
            let (d_o, d_t) = (dist2_f64(&cands[o[j] as usize], q), dist2_f64(&cands[tj], q));
            assert_eq!(d_o, d_t, "{key} row {r} position {j}: ours {o:?} vs fixture {t:?}");
        }
        // Same set, except possibly among the points tied at the last distance.
        let last = dist2_f64(&cands[o[k - 1] as usize], q);
        let mut a: Vec<i64> = o
            .iter()
            .filter(|&&i| dist2_f64(&cands[i as usize], q) < last)
            .map(|&i| i as i64)
            .collect();
        let mut b: Vec<i64> =
            t.iter().copied().filter(|&i| dist2_f64(&cands[i as usize], q) < last).collect();
        a.sort_unstable();
        b.sort_unstable();
        assert_eq!(a, b, "{key} row {r}: neighbour sets differ");
        s.tie_rows += 1;
    }
    s
}

#[test]
fn ffb6d_preprocessing_matches_the_fixture() {
    let bytes = std::fs::read(fixture_path()).unwrap();
    let fx = Fixture(SafeTensors::deserialize(&bytes).unwrap());
    let (depth, dshape) = fx.f32s("frame.depth_m");
    let (nmap, _) = fx.f32s("frame.normal_map");
    let (kmat, _) = fx.f32s("frame.K");
    let (rgb, _) = fx.f32s("input.rgb");
    let (choose, cshape) = fx.i64s("input.choose");
    let (cld, _) = fx.f32s("input.cld_rgb_nrm");
    let (b_n, h, w) = (dshape[0], dshape[1], dshape[2]);
    let n = cshape[2];
    let k = Intrinsics {
        fx: kmat[0] as f64,
        fy: kmat[4] as f64,
        cx: kmat[2] as f64,
        cy: kmat[5] as f64,
        width: w,
        height: h,
    };
    let cfg = Ffb6dConfig::default();
    let mut totals: BTreeMap<String, Stats> = BTreeMap::new();
    let (mut nrm_equal, mut nrm_total, mut nrm_max_diff) = (0usize, 0usize, 0f32);
    for b in 0..b_n {
        let hw = h * w;
        let dm = DepthMap { width: w, height: h, data: depth[b * hw..(b + 1) * hw].to_vec() };
        // Normal map.
        let ours = normal_map_ffb6d(&dm, &k, &cfg.normals).unwrap();
        for (p, o) in ours.iter().enumerate() {
            for c in 0..3 {
                let t = nmap[(b * hw + p) * 3 + c];
                nrm_total += 1;
                if o[c] == t {
                    nrm_equal += 1;
                }
                nrm_max_diff = nrm_max_diff.max((o[c] - t).abs());
            }
        }
        // Points and indices.
        let mut img = Rgb8::new(w, h);
        for p in 0..hw {
            let px = [0, 1, 2].map(|c| rgb[((b * 3 + c) * hw) + p] as u8);
            img.put(p % w, p / w, px);
        }
        let ch: Vec<u32> =
            choose[b * n..(b + 1) * n].iter().map(|&c| u32::try_from(c).unwrap()).collect();
        let inp = prepare_ffb6d_from_choose(&dm, &img, &k, &cfg, ch).unwrap();
        let feat = inp.cld_rgb_nrm();
        let (xyz0, _) = fx.f32s("input.cld_xyz0");
        for i in 0..n {
            for c in 0..3 {
                assert_eq!(inp.xyz[i][c], xyz0[(b * n + i) * 3 + c], "frame {b} point {i} xyz");
            }
        }
        // All 9 rows bit-identical (xyz, raw rgb, normals).
        for row in 0..9 {
            for i in 0..n {
                let (o, t) = (feat[row * n + i], cld[(b * 9 + row) * n + i]);
                assert_eq!(o, t, "frame {b} cld_rgb_nrm row {row} point {i}");
            }
        }
        let pyr = &inp.pyramid;
        let level = |i: usize| &inp.xyz[..pyr.n_points[i]];
        let all = point_sampling::backproject_depth(&dm, &k).unwrap();
        let grid = |s: usize| -> Vec<[f32; 3]> {
            let (gh, gw) = (h / s, w / s);
            (0..gh * gw).map(|g| all[(g / gw) * s * w + (g % gw) * s]).collect()
        };
        let mut check = |key: String, ours: &[u32], kk: usize, q: &[[f32; 3]], c: &[[f32; 3]]| {
            let (t, shape) = fx.i64s(&key);
            assert_eq!(shape[0], b_n, "{key}");
            let per = t.len() / b_n;
            let s = compare(&key, ours, &t[b * per..(b + 1) * per], kk, q, c);
            let e = totals.entry(key).or_default();
            e.rows += s.rows;
            e.identical_rows += s.identical_rows;
            e.tie_rows += s.tie_rows;
            e.elems += s.elems;
            e.equal_elems += s.equal_elems;
        };
        for (i, d) in pyr.ds.iter().enumerate() {
            let (ni, ns) = (pyr.n_points[i], pyr.n_points[i + 1]);
            let (xi, _) = fx.f32s(&format!("input.cld_xyz{i}"));
            assert_eq!(xi.len(), b_n * ni * 3, "cld_xyz{i} shape");
            for (j, p) in level(i).iter().enumerate() {
                assert_eq!(p[..], xi[(b * ni + j) * 3..][..3], "cld_xyz{i}[{j}]");
            }
            let g = grid(d.stride);
            check(format!("input.cld_nei_idx{i}"), &d.nei_idx, 16, level(i), level(i));
            check(format!("input.cld_sub_idx{i}"), pyr.sub_idx(i), 16, &level(i)[..ns], level(i));
            check(format!("input.cld_interp_idx{i}"), &d.interp_idx, 1, level(i), level(i + 1));
            check(format!("input.r2p_ds_nei_idx{i}"), &d.r2p_idx, 16, level(i + 1), &g);
            check(format!("input.p2r_ds_nei_idx{i}"), &d.p2r_idx, 1, &g, level(i + 1));
        }
        for (j, u) in pyr.up.iter().enumerate() {
            let g = grid(u.stride);
            check(format!("input.r2p_up_nei_idx{j}"), &u.r2p_idx, 16, level(u.level), &g);
            check(format!("input.p2r_up_nei_idx{j}"), &u.p2r_idx, 1, &g, level(u.level));
        }
    }
    println!(
        "normal_map: {nrm_equal}/{nrm_total} components bit-identical, max |diff| {nrm_max_diff:e}"
    );
    let (mut rows, mut ident, mut ties, mut elems, mut eq) = (0, 0, 0, 0, 0);
    for (key, s) in &totals {
        println!(
            "{key}: {}/{} rows identical, {} tie-reordered rows, {}/{} elements equal",
            s.identical_rows, s.rows, s.tie_rows, s.equal_elems, s.elems
        );
        rows += s.rows;
        ident += s.identical_rows;
        ties += s.tie_rows;
        elems += s.elems;
        eq += s.equal_elems;
    }
    println!("all {} index tensors: {ident}/{rows} rows identical, {ties} tie-reordered, {eq}/{elems} elements equal", totals.len());
    assert_eq!(totals.len(), 4 * 5 + 3 * 2);
    // normalSpeed's arithmetic is reproduced exactly: every component bit-identical.
    assert_eq!(nrm_equal, nrm_total, "normal map differs by up to {nrm_max_diff}");
}
