//! Every search against [`knn_brute_force`], on scenes with holes, ties and outliers.

use super::*;
use proptest::prelude::*;

fn proj() -> Projection {
    Projection { fx: 500.0, fy: 480.0, cx: 40.0, cy: 30.0 }
}

/// Points on a wavy surface seen by `proj()`, with some holes, a few duplicates,
/// some behind the camera and a few far outliers.
fn scene(seed: u64, n: usize) -> Vec<[f32; 3]> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut v = Vec::with_capacity(n);
    for _ in 0..n {
        let r: f64 = rng.random();
        if r < 0.08 {
            v.push([0.0; 3]);
            continue;
        }
        if r < 0.12 && !v.is_empty() {
            let j = rng.random_range(0..v.len());
            let p = v[j];
            v.push(p);
            continue;
        }
        if r < 0.13 {
            v.push([rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), -0.5]);
            continue;
        }
        let u = rng.random_range(0.0..80.0f64);
        let w = rng.random_range(0.0..60.0f64);
        let mut z = 0.8 + 0.1 * (u / 7.0).sin() + if u > 50.0 { 0.3 } else { 0.0 };
        if r > 0.98 {
            z = rng.random_range(0.05..5.0);
        }
        // Quantise to get exact ties (equal-distance neighbours on a grid).
        let z = (z * 200.0).round() / 200.0;
        let x = (u.round() - 40.0) * z / 500.0;
        let y = (w.round() - 30.0) * z / 480.0;
        v.push([x as f32, y as f32, z as f32]);
    }
    v
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn projected_knn_equals_brute_force(seed in 0u64..10_000, n in 1usize..400, k in 1usize..20, per_cell in 1.0f64..8.0) {
        let pts = scene(seed, n);
        let queries = scene(seed + 77, 60);
        let idx = ProjectedIndex::new(&pts, proj(), per_cell).unwrap();
        let rows = knn_rows(&idx, &queries, k);
        let kk = k.min(n);
        for (q, row) in queries.iter().zip(rows.chunks(kk)) {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, kk, None));
        }
        let selfr = knn_self_rows(&idx, k);
        for (i, row) in selfr.chunks(kk).enumerate() {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], kk, Some(i as u32)));
            prop_assert_eq!(row[0], i as u32);
        }
        // Every strategy, whatever `knn_rows` picks for this size.
        prop_assert_eq!(knn_rows_ring(&idx, &queries, k), rows.clone());
        prop_assert_eq!(knn_rows_window(&idx, &queries, k), rows.clone());
        prop_assert_eq!(knn_self_rows_window(&idx, k), selfr.clone());
        prop_assert_eq!(knn_self_rows_ring(&idx, k), selfr.clone());
        prop_assert_eq!(knn_rows_tiled(&idx, &queries, false, k, 1, 1), rows);
        prop_assert_eq!(knn_rows_tiled(&idx, &[], true, k, 2, 1), selfr);
    }

    #[test]
    fn tiling_only_changes_speed(seed in 0u64..10_000, n in 1usize..300, k in 1usize..18, tile in 1usize..5, margin in 0usize..4) {
        let pts = scene(seed, n);
        let queries = scene(seed + 5, 50);
        let idx = ProjectedIndex::new(&pts, proj(), 2.0).unwrap();
        let kk = k.min(n);
        let rows = knn_rows_tiled(&idx, &queries, false, k, tile, margin);
        for (q, row) in queries.iter().zip(rows.chunks(kk)) {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, kk, None));
        }
        let selfr = knn_rows_tiled(&idx, &[], true, k, tile, margin);
        for (i, row) in selfr.chunks(kk).enumerate() {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], kk, Some(i as u32)));
        }
    }

    /// Sets without unbinned points (the fast window path): exact ties from the
    /// quantised surface and duplicates, far outliers, correct and wrong
    /// projections.
    #[test]
    fn window_fast_path_equals_brute_force(seed in 0u64..10_000, n in 1usize..400, k in 1usize..20, per_cell in 1.0f64..6.0, wrong in proptest::bool::ANY) {
        let pts: Vec<[f32; 3]> = scene(seed, n).into_iter().filter(|p| p[2] > 0.0).collect();
        prop_assume!(!pts.is_empty());
        let queries: Vec<[f32; 3]> = scene(seed + 3, 40).into_iter().filter(|p| p[2] > 0.0).collect();
        let p = if wrong { Projection { fx: 60.0, fy: 2000.0, cx: -30.0, cy: 90.0 } } else { proj() };
        let idx = ProjectedIndex::new(&pts, p, per_cell).unwrap();
        let kk = k.min(pts.len());
        for (i, row) in knn_self_rows_window(&idx, k).chunks(kk).enumerate() {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], kk, Some(i as u32)));
        }
        for (q, row) in queries.iter().zip(knn_rows_window(&idx, &queries, k).chunks(kk)) {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, kk, None));
        }
    }

    #[test]
    fn wrong_projection_only_changes_speed(seed in 0u64..1000, fx in 1.0f64..5000.0, cx in -500.0f64..500.0) {
        let pts = scene(seed, 300);
        let queries = scene(seed + 1, 40);
        let p = Projection { fx, fy: fx * 0.7, cx, cy: -cx };
        let idx = ProjectedIndex::new(&pts, p, 3.0).unwrap();
        let rows = knn_rows_window(&idx, &queries, 16);
        for (q, row) in queries.iter().zip(rows.chunks(16)) {
            prop_assert_eq!(idx.knn(q, 16), knn_brute_force(&pts, q, 16, None));
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, 16, None));
        }
        for (i, row) in knn_self_rows_window(&idx, 16).chunks(16).enumerate() {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], 16, Some(i as u32)));
        }
    }
}

#[test]
fn ties_order_by_index_and_self_first() {
    // Four points at the same position, one query there.
    let pts = vec![[0.1, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.0, 1.0], [0.1, 0.0, 1.0]];
    let idx = ProjectedIndex::new(&pts, proj(), 2.0).unwrap();
    assert_eq!(idx.knn(&[0.1, 0.0, 1.0], 4), vec![0, 1, 3, 2]);
    assert_eq!(knn_self_rows(&idx, 3), vec![0, 1, 3, 1, 0, 3, 2, 0, 1, 3, 0, 1]);
}

#[test]
fn holes_and_small_sets() {
    let pts = vec![[0.0; 3], [0.0, 0.0, 1.0], [0.0; 3]];
    let idx = ProjectedIndex::new(&pts, proj(), 2.0).unwrap();
    // Origin query: the two holes at distance 0 first.
    assert_eq!(knn_rows(&idx, &[[0.0; 3]], 5), vec![0, 2, 1]);
    assert_eq!(idx.knn(&[0.0, 0.0, 0.9], 2), vec![1, 0]);
    let empty = ProjectedIndex::new(&[], proj(), 2.0).unwrap();
    assert!(empty.knn(&[0.0, 0.0, 1.0], 3).is_empty());
    assert!(knn_rows(&empty, &[[0.0; 3]], 3).is_empty());
    let bad = Projection { fx: 0.0, ..proj() };
    assert_eq!(ProjectedIndex::new(&pts, bad, 2.0).unwrap_err(), IndexError::InvalidProjection);
}
