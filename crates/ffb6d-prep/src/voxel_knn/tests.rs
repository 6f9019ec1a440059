//! The voxel searches against [`knn_brute_force`]: scenes with holes, non-finite
//! points, duplicates; dense query sets; the grid 1-NN.

use super::*;
use crate::grid_knn::knn_brute_force;
use proptest::prelude::*;

/// Points on a wavy surface with holes, duplicates, points behind the camera, a few
/// far outliers, and (optionally) non-finite points.
fn scene(seed: u64, n: usize, nonfinite: bool) -> Vec<[f32; 3]> {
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
        if nonfinite && r < 0.14 {
            v.push([f32::NAN, 0.0, 1.0]);
            continue;
        }
        if nonfinite && r < 0.145 {
            v.push([f32::INFINITY, 0.0, 1.0]);
            continue;
        }
        let u = rng.random_range(0.0..80.0f64);
        let w = rng.random_range(0.0..60.0f64);
        let mut z = 0.8 + 0.1 * (u / 7.0).sin() + if u > 50.0 { 0.3 } else { 0.0 };
        if r > 0.98 {
            z = rng.random_range(0.05..5.0);
        }
        let z = (z * 200.0).round() / 200.0;
        let x = (u.round() - 40.0) * z / 500.0;
        let y = (w.round() - 30.0) * z / 480.0;
        v.push([x as f32, y as f32, z as f32]);
    }
    v
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    #[test]
    fn voxel_knn_equals_brute_force(
        seed in 0u64..10_000,
        n in 1usize..400,
        k in 1usize..20,
        per_cell in 0.3f64..12.0,
        sub in 1usize..4,
        nonfinite in proptest::bool::ANY,
    ) {
        let pts = scene(seed, n, nonfinite);
        let mut queries = scene(seed + 77, 80, nonfinite);
        // Queries far outside the points' box too.
        queries.push([3.0, -2.0, 9.0]);
        queries.push([0.0, 0.0, -7.0]);
        let idx = VoxelIndex::new(&pts, per_cell).unwrap();
        let kk = k.min(n);
        let rows = knn_rows_voxel(&idx, &queries, k, sub);
        prop_assert_eq!(rows.len(), queries.len() * kk);
        for (q, row) in queries.iter().zip(rows.chunks(kk)) {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, q, kk, None));
        }
        let selfr = knn_self_rows_voxel(&idx, k, sub);
        for (i, row) in selfr.chunks(kk).enumerate() {
            prop_assert_eq!(row.to_vec(), knn_brute_force(&pts, &pts[i], kk, Some(i as u32)));
        }
    }

    #[test]
    fn dense_many_queries_equal_brute_force(seed in 0u64..10_000, n in 20usize..300, sub in 1usize..5) {
        // The p2r shape: many queries (a dense surface) against few points.
        let pts = scene(seed, n, false);
        let queries = scene(seed + 3, 1500, false);
        let idx = VoxelIndex::new(&pts, 2.0).unwrap();
        let rows = knn_rows_voxel(&idx, &queries, 1, sub);
        for (q, r) in queries.iter().zip(&rows) {
            prop_assert_eq!(vec![*r], knn_brute_force(&pts, q, 1, None));
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn grid_nn_equals_brute_force(seed in 0u64..10_000, n in 1usize..300, gw in 1usize..70, gh in 1usize..40, holes in proptest::bool::ANY) {
        // Organised queries: a back-projected wavy surface with a step, holes and
        // (sometimes) non-finite pixels; points: a scene (with or without holes).
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let grid: Vec<[f32; 3]> = (0..gw * gh)
            .map(|p| {
                let (u, v) = ((p % gw) as f64, (p / gw) as f64);
                let r: f64 = rng.random();
                if r < 0.05 {
                    return [0.0; 3];
                }
                if r < 0.06 {
                    return [f32::NAN, 0.0, 1.0];
                }
                let z = 0.8 + 0.1 * (u / 7.0).sin() + if u > 30.0 { 0.3 } else { 0.0 };
                let z = (z * 200.0).round() / 200.0;
                [((u - 35.0) * z / 500.0) as f32, ((v - 20.0) * z / 480.0) as f32, z as f32]
            })
            .collect();
        let mut pts = scene(seed + 9, n, false);
        if !holes {
            pts.retain(|p| *p != [0.0; 3]);
            if pts.is_empty() {
                pts.push([0.01, 0.02, 0.9]);
            }
        }
        let idx = VoxelIndex::new(&pts, 2.0).unwrap();
        let rows = nn_of_grid(&idx, &grid, gw, gh);
        prop_assert_eq!(rows.len(), grid.len());
        for (q, r) in grid.iter().zip(&rows) {
            prop_assert_eq!(vec![*r], knn_brute_force(&pts, q, 1, None));
        }
    }
}

#[test]
fn ties_holes_and_empty_sets() {
    let pts = vec![[0.1, 0.0, 1.0], [0.1, 0.0, 1.0], [0.0, 0.0, 1.0], [0.1, 0.0, 1.0]];
    let idx = VoxelIndex::new(&pts, 2.0).unwrap();
    assert_eq!(idx.knn(&[0.1, 0.0, 1.0], 4), vec![0, 1, 3, 2]);
    assert_eq!(knn_self_rows_voxel(&idx, 3, 1), vec![0, 1, 3, 1, 0, 3, 2, 0, 1, 3, 0, 1]);
    let pts = vec![[0.0; 3], [0.0, 0.0, 1.0], [0.0; 3]];
    let idx = VoxelIndex::new(&pts, 2.0).unwrap();
    assert_eq!(knn_rows_voxel(&idx, &[[0.0; 3]], 5, 1), vec![0, 2, 1]);
    assert_eq!(idx.knn(&[0.0, 0.0, 0.9], 2), vec![1, 0]);
    let empty = VoxelIndex::new(&[], 2.0).unwrap();
    assert!(empty.knn(&[0.0, 0.0, 1.0], 3).is_empty());
    assert!(knn_rows_voxel(&empty, &[[0.0; 3]], 3, 1).is_empty());
    let only_holes = VoxelIndex::new(&[[0.0; 3]; 3], 1.0).unwrap();
    assert_eq!(knn_rows_voxel(&only_holes, &[[1.0, 0.0, 0.0]], 2, 2), vec![0, 1]);
}
