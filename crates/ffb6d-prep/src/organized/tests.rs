//! The direct searches against [`knn_brute_force`], and the row kernels at every SIMD
//! level against the scalar formulas.

use super::grid::QProj;
use super::kernels::{cert_row, row_planes_dev};
use super::*;
use crate::grid_knn::{dist2_f64, knn_brute_force, ProjectedIndex, Projection};
use crate::kbest::Candidates;
use proptest::prelude::*;

fn proj() -> Projection {
    Projection { fx: 120.0, fy: 110.0, cx: 31.3, cy: 22.7 }
}

/// A back-projected `gh × gw` stride-`s` grid of a bumpy two-layer surface with
/// holes, plus quantised depths for exact ties.
fn grid(seed: u64, gw: usize, gh: usize, s: usize) -> Vec<[f32; 3]> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let p = proj();
    (0..gw * gh)
        .map(|g| {
            let (u, v) = ((g % gw * s) as f64, (g / gw * s) as f64);
            if rng.random::<f64>() < 0.1 || (u > 20.0 && u < 30.0 && v < 12.0) {
                return [0.0; 3];
            }
            let mut z = 0.7
                + 0.1 * (u / 3.0).sin()
                + 0.05 * (v / 4.0).cos()
                + if v > 25.0 { 0.25 } else { 0.0 };
            if rng.random::<f64>() < 0.02 {
                z = rng.random_range(0.2..3.0);
            }
            let z = (z * 100.0).round() / 100.0;
            [((u - p.cx) * z / p.fx) as f32, ((v - p.cy) * z / p.fy) as f32, z as f32]
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn direct_searches_equal_brute_force(
        seed in 0u64..10_000,
        s in 1usize..4,
        k in 1usize..20,
        n in 1usize..150,
        w in 0.0f64..8.0,
    ) {
        let (gw, gh) = (60 / s, 45 / s);
        let g = grid(seed, gw, gh, s);
        let og = OrganizedGrid::new(&g, gw, gh, s, proj()).unwrap();
        // Points: grid pixels of the full-res surface (some holes), permuted,
        // plus a duplicate and an off-surface point.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let full = grid(seed, 60, 45, 1);
        let mut pts: Vec<[f32; 3]> = (0..n)
            .map(|_| {
                let mut p = full[rng.random_range(0..full.len())];
                if rng.random::<f64>() < 0.3 {
                    p = p.map(|c| c * rng.random_range(0.97..1.03f32));
                }
                p
            })
            .collect();
        pts.push(pts[0]);
        pts.push([0.01, -0.02, 0.5]);
        let rows = og.knn_rows(&pts, k).unwrap();
        let kk = k.min(g.len());
        for (q, row) in pts.iter().zip(rows.chunks(kk)) {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&g, q, kk, None));
        }
        let idx = ProjectedIndex::new(&pts, proj(), 3.0).unwrap();
        let nn = og.nn_of_points(&pts, &idx, w);
        prop_assert_eq!(nn.len(), g.len());
        for (q, &i) in g.iter().zip(&nn) {
            prop_assert_eq!(vec![i], knn_brute_force(&pts, q, 1, None));
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    /// The k-NN rows with the queries' guesses (window, distance threshold) carried
    /// from neighbour to neighbour: clustered queries with exact ties, queries
    /// inside a large hole (wide windows, lists filled by holes) and off-surface
    /// ones, pixels behind the camera, against brute force.
    #[test]
    fn knn_rows_with_carried_guesses_equal_brute_force(
        seed in 0u64..10_000,
        s in 1usize..3,
        k in 1usize..24,
        hole in 0usize..3,
    ) {
        use rand::{Rng, SeedableRng};
        let (gw, gh) = (64 / s, 48 / s);
        let mut g = grid(seed, gw, gh, s);
        // A large hole: the left third, the upper half or nearly everything.
        for (q, p) in g.iter_mut().enumerate() {
            let (j, i) = (q % gw * s, q / gw * s);
            let inside = match hole {
                0 => j < 22,
                1 => i < 24,
                _ => !(j > 56 && i > 40),
            };
            if inside {
                *p = [0.0; 3];
            }
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xa11);
        // Pixels behind the camera (not binned, always candidates).
        for _ in 0..24 {
            let q = rng.random_range(0..g.len());
            g[q] = [rng.random_range(-0.2..0.2f32), rng.random_range(-0.2..0.2f32), -0.3];
        }
        let og = OrganizedGrid::new(&g, gw, gh, s, proj()).unwrap();
        let full = grid(seed, 64, 48, 1);
        let mut pts: Vec<[f32; 3]> = Vec::new();
        for _ in 0..60 {
            let p = full[rng.random_range(0..full.len())];
            // Clusters of exact duplicates and near copies.
            for _ in 0..rng.random_range(1..4) {
                let f = if rng.random::<f64>() < 0.5 { 1.0 } else { rng.random_range(0.9..1.1f32) };
                pts.push(p.map(|c| c * f));
            }
        }
        for _ in 0..6 {
            let z = rng.random_range(0.3..3.0f32);
            pts.push([rng.random_range(-0.3..0.3f32) * z, rng.random_range(-0.3..0.3f32) * z, z]);
        }
        let rows = og.knn_rows(&pts, k).unwrap();
        let kk = k.min(g.len());
        for (q, row) in pts.iter().zip(rows.chunks(kk)) {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&g, q, kk, None));
        }
        // The whole-grid search of the queries the windows cannot answer.
        let mut c = Candidates::default();
        let mut row = vec![0u32; kk];
        for q in pts.iter().step_by(7).chain([[0.0f32; 3], [0.05, 0.02, -0.4]].iter()) {
            og.knn_whole_grid(q, kk, &mut c, &mut row);
            prop_assert_eq!(row.clone(), knn_brute_force(&g, q, kk, None));
        }
    }
}

/// A pixel whose only scattered candidate is not its nearest point: the nearer
/// one lies just outside the scatter window and must still be found.
#[test]
fn nearest_point_outside_the_window_is_found() {
    let p = Projection { fx: 100.0, fy: 100.0, cx: 0.0, cy: 0.0 };
    let (gw, gh) = (12, 3);
    // A plane at z = 1 m seen by pixels (u, v) = (j, i).
    let g: Vec<[f32; 3]> =
        (0..gw * gh).map(|q| [(q % gw) as f32 / 100.0, (q / gw) as f32 / 100.0, 1.0]).collect();
    let og = OrganizedGrid::new(&g, gw, gh, 1, p).unwrap();
    // Point 0: 1 px off pixel (0, 1) but 5 cm behind the plane; point 1: on the
    // plane 5 px off (4.2 cm away, nearer).
    let pts = vec![[0.0105, 0.01, 1.05], [0.05, 0.01, 1.0]];
    let idx = ProjectedIndex::new(&pts, p, 1.0).unwrap();
    for w in [0.0, 3.0, 5.5, 20.0] {
        let nn = og.nn_of_points(&pts, &idx, w);
        assert_eq!(nn[gw], 1, "window {w}");
        for (q, &i) in g.iter().zip(&nn) {
            assert_eq!(vec![i], knn_brute_force(&pts, q, 1, None));
        }
    }
    // The k-NN of a query between the rows, from the first window on.
    let rows = og.knn_rows(&pts, 5).unwrap();
    for (q, row) in pts.iter().zip(rows.chunks(5)) {
        assert_eq!(row, knn_brute_force(&g, q, 5, None));
    }
}

#[test]
fn unorganised_grids_are_refused() {
    let g = grid(1, 20, 15, 1);
    assert!(OrganizedGrid::new(&g, 20, 15, 1, proj()).is_some());
    assert!(OrganizedGrid::new(&g, 20, 14, 1, proj()).is_none());
    // The same xyz claimed to be a stride-3 grid re-projects far off.
    assert!(OrganizedGrid::new(&g, 20, 15, 3, proj()).is_none());
    let bad = Projection { fx: -1.0, ..proj() };
    assert!(OrganizedGrid::new(&g, 20, 15, 1, bad).is_none());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    /// The per-pixel kernels of `new` and of the certificates (whichever CPU path
    /// runs) against `QProj`: the same pixels project, `1/k` and the margins agree
    /// to a relative 10⁻¹⁴ and the offsets to 10⁻¹² of the pixel coordinates (one
    /// division instead of two rounds a few ulp apart; the bounds' margin is
    /// ≥ 10⁻³ pixels), on pixels with holes, NaN, ±∞, `Z ≤ 0` and tiny `Z`.
    #[test]
    fn pixel_kernels_match_qproj(seed in 0u64..10_000, n in 0usize..70, s in 1usize..5) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let p = proj();
        let v_nom = (s * rng.random_range(0..40)) as f64;
        let pts: Vec<[f32; 3]> = (0..n)
            .map(|j| match rng.random_range(0..12) {
                0 => [0.0; 3],
                1 => [0.1, -0.2, -0.5],
                2 => [f32::NAN, 0.1, 1.0],
                3 => [0.1, f32::INFINITY, 1.0],
                4 => [0.1, 0.2, f32::INFINITY],
                5 => [1e30, 0.2, 1e-30],
                _ => {
                    let z = rng.random_range(0.2..3.0f64);
                    let (u, v) = ((s * j) as f64 + rng.random_range(-0.5..0.5), v_nom);
                    [((u - p.cx) * z / p.fx) as f32, ((v - p.cy) * z / p.fy) as f32, z as f32]
                }
            })
            .collect();
        // Both kernels at one SIMD level; every copy must give the baseline's bits.
        let kernels = |level: crate::simd::SimdLevel| {
            crate::simd::set_thread_cap(Some(level));
            let mut planes = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
            let mut ok = vec![false; n];
            let [x, y, z] = &mut planes;
            let (du, dv, n_ok) =
                row_planes_dev(&p, s as f64, v_nom, &pts, [x, y, z], &mut ok);
            let mut certs = [0, 1, 2, 3, 4, 5].map(|_| vec![f64::NAN; n]);
            {
                let [cz, cdu, cdv, ciku, cikv, cm] = &mut certs;
                let [x, y, z] = &planes;
                cert_row(&p, s as f64, v_nom, [x, y, z], [cz, cdu, cdv, ciku, cikv, cm]);
            }
            crate::simd::set_thread_cap(None);
            (du, dv, n_ok, planes, ok, certs)
        };
        // Every output as raw bits, so NaNs compare too.
        let bits = |level| {
            let (du, dv, n_ok, planes, ok, certs) = kernels(level);
            let mut b = vec![du.to_bits(), dv.to_bits(), n_ok as u64];
            b.extend(planes.iter().chain(&certs).flatten().map(|v: &f64| v.to_bits()));
            b.extend(ok.iter().map(|&o| u64::from(o)));
            b
        };
        let base_bits = bits(crate::simd::SimdLevel::Scalar);
        for level in crate::simd::SimdLevel::supported() {
            prop_assert_eq!(bits(level), base_bits.clone(), "level {}", level);
        }
        let (du, dv, n_ok, planes, ok, certs) = kernels(crate::simd::SimdLevel::Scalar);
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-14 * a.abs().max(b.abs()).max(1.0);
        let near = |a: f64, b: f64, px: f64| (a - b).abs() <= 1e-12 * (1.0 + px);
        let (mut du_ref, mut dv_ref, mut px_max) = (0.0f64, 0.0f64, 0.0f64);
        for (j, q) in pts.iter().enumerate() {
            prop_assert_eq!(planes[0][j].to_bits(), f64::from(q[0]).to_bits());
            prop_assert_eq!(planes[2][j].to_bits(), f64::from(q[2]).to_bits());
            let qp = QProj::new(&p, q);
            prop_assert_eq!(ok[j], qp.is_some(), "pixel {:?}", q);
            match qp {
                Some(qp) => {
                    let (eu, ev) = ((qp.u - (s * j) as f64).abs(), (qp.v - v_nom).abs());
                    du_ref = du_ref.max(eu);
                    dv_ref = dv_ref.max(ev);
                    let px = qp.u.abs() + qp.v.abs();
                    px_max = px_max.max(px);
                    prop_assert_eq!(certs[0][j], qp.z);
                    prop_assert!(near(certs[1][j], eu, px) && near(certs[2][j], ev, px));
                    prop_assert!(close(certs[3][j], 1.0 / qp.ku));
                    prop_assert!(close(certs[4][j], 1.0 / qp.kv));
                    prop_assert!(close(certs[5][j], qp.margin));
                }
                None => {
                    for c in &certs {
                        prop_assert_eq!(c[j], 0.0);
                    }
                }
            }
        }
        prop_assert_eq!(n_ok, ok.iter().filter(|&&o| o).count());
        prop_assert!(near(du, du_ref, px_max) && near(dv, dv_ref, px_max));
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    /// Every copy of the scatter's row kernel gives bit for bit what the scalar
    /// one-pixel update gives: ties, holes, NaN pixels and NaN or infinite bests.
    #[test]
    fn scatter_row_equals_the_scalar_update(
        seed in 0u64..10_000,
        n in 0usize..70,
        pi in 0u32..50,
    ) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let pts: Vec<[f32; 3]> = (0..n)
            .map(|_| match rng.random_range(0..7) {
                0 => [0.0; 3],
                1 => [0.1, -0.2, -0.5],
                2 => [f32::NAN, 0.1, 0.5],
                _ => [0, 1, 2].map(|_| (rng.random_range(-300..300) as f32) / 256.0),
            })
            .collect();
        let q: [f32; 3] = [0.25, 0.5, 0.75];
        let planes: [Vec<f64>; 3] =
            [0, 1, 2].map(|c| pts.iter().map(|p| f64::from(p[c])).collect());
        let [x, y, z] = &planes;
        let q64 = q.map(f64::from);
        let bd: Vec<f64> = (0..n)
            .map(|j| match j % 4 {
                0 => f64::INFINITY,
                1 => f64::NAN,
                _ => dist2_f64(&pts[j], &q),
            })
            .collect();
        let bi: Vec<u32> = (0..n).map(|_| rng.random_range(0..100)).collect();
        let (mut bd_ref, mut bi_ref) = (bd.clone(), bi.clone());
        for j in 0..n {
            let dj = dist2_f64(&q, &pts[j]);
            if dj < bd_ref[j] || (dj == bd_ref[j] && pi < bi_ref[j]) {
                (bd_ref[j], bi_ref[j]) = (dj, pi);
            }
        }
        for level in crate::simd::SimdLevel::supported() {
            crate::simd::set_thread_cap(Some(level));
            let (mut bd, mut bi) = (bd.clone(), bi.clone());
            scatter_row(&q64, pi, [x, y, z], &mut bd, &mut bi);
            crate::simd::set_thread_cap(None);
            prop_assert_eq!(bd.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                bd_ref.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "level {}", level);
            prop_assert_eq!(&bi, &bi_ref, "level {}", level);
        }
    }
}
