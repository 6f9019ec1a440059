use super::*;
use proptest::prelude::*;
use rand::Rng;

fn intr(w: usize, h: usize) -> Intrinsics {
    Intrinsics {
        fx: 500.0,
        fy: 520.0,
        cx: w as f64 / 2.0 - 0.3,
        cy: h as f64 / 2.0 + 0.2,
        width: w,
        height: h,
    }
}

/// Depth map of the plane `nrm·X = d` (camera frame, m) seen by `k`.
fn plane_depth(k: &Intrinsics, nrm: Vector3<f64>, d: f64) -> DepthMap {
    let mut dm = DepthMap::new(k.width, k.height);
    for v in 0..k.height {
        for u in 0..k.width {
            let ray = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
            dm.data[v * k.width + u] = (d / nrm.dot(&ray)) as f32;
        }
    }
    dm
}

fn tilted_normal() -> Vector3<f64> {
    // Roughly facing the camera, tilted ~30° and ~20°; sign so that n·p < 0 for z > 0.
    Vector3::new(0.5f64.sin(), -(0.35f64.sin()), -1.0).normalize()
}

fn angle_deg(a: &[f32; 3], b: &Vector3<f64>) -> f64 {
    let a = Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64);
    (a.dot(b) / (a.norm() * b.norm())).clamp(-1.0, 1.0).acos().to_degrees()
}

fn gradient_rgb(w: usize, h: usize) -> Rgb8 {
    let mut img = Rgb8::new(w, h);
    for v in 0..h {
        for u in 0..w {
            img.put(u, v, [(u * 7 % 256) as u8, (v * 5 % 256) as u8, ((u + v) % 256) as u8]);
        }
    }
    img
}

#[test]
fn backprojected_plane_points_lie_on_the_plane() {
    let k = intr(40, 30);
    let nrm = tilted_normal();
    let d = -0.8; // nrm·X = d with X at z ≈ 0.8 m
    let mut dm = plane_depth(&k, nrm, d);
    // Invalid values of every kind.
    dm.data[0] = 0.0;
    dm.data[1] = f32::NAN;
    dm.data[2] = -1.0;
    dm.data[3] = f32::INFINITY;
    let pts = backproject_depth(&dm, &k).unwrap();
    assert_eq!(pts.len(), 40 * 30);
    for (i, p) in pts.iter().enumerate() {
        if i < 4 {
            assert_eq!(*p, [0.0; 3], "invalid pixel {i}");
            continue;
        }
        let x = dks_geom::v3(p);
        assert!((nrm.dot(&x) - d).abs() < 1e-5, "pixel {i} off plane");
        // Re-projection gives back the pixel centre.
        let [u, v] = k.project(&x).unwrap();
        assert!((u - (i % 40) as f64).abs() < 1e-3 && (v - (i / 40) as f64).abs() < 1e-3);
    }
}

#[test]
fn backproject_rejects_size_mismatch() {
    let k = intr(8, 6);
    let dm = DepthMap::new(8, 5);
    assert!(matches!(backproject_depth(&dm, &k), Err(SampleError::IntrinsicsSizeMismatch { .. })));
    let mut dm = DepthMap::new(8, 6);
    dm.data.pop();
    assert!(matches!(backproject_depth(&dm, &k), Err(SampleError::DepthDataLength { .. })));
    let bad = Intrinsics { fx: 0.0, ..k };
    assert_eq!(backproject_depth(&DepthMap::new(8, 6), &bad), Err(SampleError::InvalidIntrinsics));
}

#[test]
fn valid_pixels_respects_max_depth() {
    let mut dm = DepthMap::new(3, 2);
    dm.data = vec![0.0, 0.5, 1.5, f32::NAN, 1.0, -0.2];
    assert_eq!(valid_pixels(&dm, f32::INFINITY), vec![1, 2, 4]);
    assert_eq!(valid_pixels(&dm, 1.0), vec![1, 4]);
    assert!(valid_pixels(&dm, f32::NAN).is_empty());
}

#[test]
fn tilted_plane_normals_are_accurate_and_face_the_camera() {
    let k = intr(48, 40);
    let nrm = tilted_normal();
    let dm = plane_depth(&k, nrm, -0.8);
    let r = 2;
    let pixels: Vec<u32> =
        (r..40 - r).flat_map(|v| (r..48 - r).map(move |u| (v * 48 + u) as u32)).collect();
    let normals = estimate_normals(&dm, &k, &pixels, r, 0.02);
    let pts = backproject_depth(&dm, &k).unwrap();
    for (&pix, n) in pixels.iter().zip(&normals) {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-5);
        assert!(angle_deg(n, &nrm) < 1.0, "pixel {pix}: {n:?}");
        let p = pts[pix as usize];
        assert!(n[0] * p[0] + n[1] * p[1] + n[2] * p[2] < 0.0);
    }
}

#[test]
fn normals_ignore_neighbours_across_a_depth_jump() {
    // Fronto-parallel background at 1.0 m, a fronto-parallel box at 0.9 m on the left.
    let k = intr(30, 20);
    let mut dm = plane_depth(&k, Vector3::new(0.0, 0.0, -1.0), -1.0);
    for v in 0..20 {
        for u in 0..15 {
            dm.data[v * 30 + u] = 0.9;
        }
    }
    let pixels = [10 * 30 + 14, 10 * 30 + 15]; // on both sides of the edge
    let normals = estimate_normals(&dm, &k, &pixels, 2, 0.02);
    for n in &normals {
        assert!(angle_deg(n, &Vector3::new(0.0, 0.0, -1.0)) < 1e-3, "{n:?}");
    }
    // Without the jump test the fit mixes both surfaces and tilts.
    let mixed = estimate_normals(&dm, &k, &pixels, 2, 1.0);
    assert!(angle_deg(&mixed[0], &Vector3::new(0.0, 0.0, -1.0)) > 5.0);
}

#[test]
fn normals_zero_when_not_estimable() {
    let k = intr(10, 10);
    let mut dm = DepthMap::new(10, 10);
    dm.data[55] = 1.0; // isolated pixel
    for u in 0..10 {
        dm.data[20 + u] = 1.0; // a single row: collinear neighbours
    }
    let flat = plane_depth(&k, Vector3::new(0.0, 0.0, -1.0), -1.0);
    assert_eq!(estimate_normals(&dm, &k, &[55, 25, 0, 1000], 2, 0.02), vec![[0.0; 3]; 4]);
    assert_eq!(estimate_normals(&flat, &k, &[55], 0, 0.02), vec![[0.0; 3]]);
    assert_eq!(estimate_normals(&flat, &intr(11, 10), &[55], 2, 0.02), vec![[0.0; 3]]);
    assert_ne!(estimate_normals(&flat, &k, &[55], 1, 0.02), vec![[0.0; 3]]);
}

#[test]
fn sampling_is_deterministic_and_valid() {
    let k = intr(32, 24);
    let mut dm = plane_depth(&k, tilted_normal(), -0.8);
    for i in (0..dm.data.len()).step_by(3) {
        dm.data[i] = 0.0;
    }
    let rgb = gradient_rgb(32, 24);
    let a = sample_points(&dm, &rgb, &k, 100, 7).unwrap();
    let b = sample_points(&dm, &rgb, &k, 100, 7).unwrap();
    let c = sample_points(&dm, &rgb, &k, 100, 8).unwrap();
    assert_eq!(a, b);
    assert_ne!(a.pixel, c.pixel);
    assert_eq!((a.len(), a.rgb.len(), a.normals.len(), a.pixel.len()), (100, 100, 100, 100));
    let mut uniq = a.pixel.clone();
    uniq.sort_unstable();
    uniq.dedup();
    assert_eq!(uniq.len(), 100, "sampling without replacement");
    let all = backproject_depth(&dm, &k).unwrap();
    for i in 0..100 {
        let p = a.pixel[i] as usize;
        assert!(DepthMap::is_valid_value(dm.data[p]));
        assert_eq!(a.xyz[i], all[p]);
        let (u, v) = (p % 32, p / 32);
        let c = rgb.get(u, v);
        for ch in 0..3 {
            assert!((a.rgb[i][ch] - c[ch] as f32 / 255.0).abs() < 1e-6);
        }
    }
}

#[test]
fn sampling_wraps_when_few_valid_pixels() {
    let k = intr(10, 8);
    let mut dm = DepthMap::new(10, 8);
    let valid = [3u32, 17, 40, 41, 79];
    for &p in &valid {
        dm.data[p as usize] = 0.7;
    }
    let rgb = gradient_rgb(10, 8);
    let pc = sample_points(&dm, &rgb, &k, 12, 1).unwrap();
    assert_eq!(pc.len(), 12);
    let mut first: Vec<u32> = pc.pixel[..5].to_vec();
    first.sort_unstable();
    assert_eq!(first, valid);
    for i in 5..12 {
        assert_eq!(pc.pixel[i], pc.pixel[i - 5]);
        assert_eq!(pc.xyz[i], pc.xyz[i - 5]);
    }
}

#[test]
fn sampling_errors() {
    let k = intr(10, 8);
    let rgb = gradient_rgb(10, 8);
    let empty = DepthMap::new(10, 8);
    assert_eq!(sample_points(&empty, &rgb, &k, 5, 0), Err(SampleError::NoValidDepth));
    let mut dm = DepthMap::new(10, 8);
    dm.data.fill(1.0);
    assert_eq!(sample_points(&dm, &rgb, &k, 0, 0), Err(SampleError::ZeroPoints));
    assert!(matches!(
        sample_points(&dm, &gradient_rgb(10, 7), &k, 5, 0),
        Err(SampleError::RgbSizeMismatch { .. })
    ));
    let mut short = rgb.clone();
    short.data.truncate(10);
    assert!(matches!(sample_points(&dm, &short, &k, 5, 0), Err(SampleError::RgbDataLength { .. })));
    assert!(matches!(
        sample_points(&dm, &rgb, &intr(10, 9), 5, 0),
        Err(SampleError::IntrinsicsSizeMismatch { .. })
    ));
    assert_eq!(
        sample_points_in(&dm, &rgb, &k, &[1, 80], 5, 0),
        Err(SampleError::CandidateOutOfRange { index: 80, n_pixels: 80 })
    );
    assert_eq!(sample_points_in(&empty, &rgb, &k, &[1, 2], 5, 0), Err(SampleError::NoValidDepth));
}

#[test]
fn sampling_in_candidates_stays_inside_and_drops_invalid() {
    let k = intr(20, 20);
    let mut dm = plane_depth(&k, Vector3::new(0.0, 0.0, -1.0), -1.0);
    dm.data[5 * 20 + 5] = 0.0;
    let roi: Vec<u32> = (4..10).flat_map(|v| (4..10).map(move |u| v * 20 + u)).collect();
    let pc = sample_points_in(&dm, &gradient_rgb(20, 20), &k, &roi, 35, 3).unwrap();
    assert_eq!(pc.len(), 35);
    for &p in &pc.pixel {
        assert!(roi.contains(&p));
        assert_ne!(p, 5 * 20 + 5);
    }
    // Normals of interior ROI points on the frontal plane face the camera.
    assert!(pc.normals.iter().all(|n| (n[2] + 1.0).abs() < 1e-4));
}

fn brute_d2(points: &[[f32; 3]], q: &[f32; 3]) -> Vec<f32> {
    let mut d: Vec<f32> =
        points.iter().map(|p| (0..3).map(|c| (p[c] - q[c]).powi(2)).sum::<f32>()).collect();
    d.sort_by(f32::total_cmp);
    d
}

fn d2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (0..3).map(|c| (a[c] - b[c]).powi(2)).sum()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]
    #[test]
    fn knn_matches_brute_force(
        points in prop::collection::vec(prop::array::uniform3(-1.0f32..1.0), 1..300),
        queries in prop::collection::vec(prop::array::uniform3(-1.2f32..1.2), 1..20),
        k in 1usize..20,
    ) {
        let idx = knn_indices(&points, &queries, k);
        prop_assert_eq!(idx.len(), queries.len() * k);
        for (qi, q) in queries.iter().enumerate() {
            let want = brute_d2(&points, q);
            let row = &idx[qi * k..(qi + 1) * k];
            for j in 0..k {
                let got = d2(&points[row[j] as usize], q);
                let exp = want[j.min(points.len() - 1)];
                prop_assert!((got - exp).abs() <= 1e-6 * (1.0 + exp), "q{} j{}: {} vs {}", qi, j, got, exp);
            }
            if k <= points.len() {
                let mut r = row.to_vec();
                r.sort_unstable();
                r.dedup();
                prop_assert_eq!(r.len(), k, "distinct neighbours");
            }
        }
    }

    #[test]
    fn fps_matches_reference(
        points in prop::collection::vec(prop::array::uniform3(-1.0f32..1.0), 1..200),
        k in 1usize..40, start in 0usize..250,
    ) {
        prop_assert_eq!(farthest_point_sampling(&points, k, start), fps_reference(&points, k, start));
    }
}

/// The straightforward (unfused) farthest point sampling, as a reference.
fn fps_reference(points: &[[f32; 3]], k: usize, start: usize) -> Vec<usize> {
    let n = points.len();
    let mut picked = vec![start.min(n - 1)];
    let mut dist: Vec<f32> = points.iter().map(|p| d2(p, &points[picked[0]])).collect();
    while picked.len() < k.min(n) {
        let mut best = 0;
        for i in 0..n {
            if dist[i] > dist[best] {
                best = i;
            }
        }
        picked.push(best);
        for i in 0..n {
            dist[i] = dist[i].min(d2(&points[i], &points[best]));
        }
    }
    picked
}

#[test]
fn fps_picks_line_extremes() {
    let pts: Vec<[f32; 3]> = (0..11).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
    assert_eq!(farthest_point_sampling(&pts, 3, 5), vec![5, 0, 10]);
    assert!(farthest_point_sampling(&[], 3, 0).is_empty());
    assert_eq!(farthest_point_sampling(&pts, 30, 99).len(), 11);
}

#[test]
fn knn_tolerates_many_duplicates() {
    let mut pts = vec![[0.1f32, -0.2, 0.5]; 1000];
    pts.push([1.0, 1.0, 1.0]);
    let idx = knn_indices(&pts, &[[0.1, -0.2, 0.5], [1.0, 1.0, 1.1]], 16);
    assert_eq!(idx.len(), 32);
    assert!(idx[..16].iter().all(|&i| i < 1000));
    assert_eq!(idx[16], 1000);
    let own = knn_self(&pts, 8);
    assert_eq!(own.len(), 1001 * 8);
    for (i, row) in own.chunks(8).enumerate() {
        assert_eq!(row[0] as usize, i, "itself first");
        if i < 1000 {
            assert!(row.iter().all(|&j| j < 1000));
        }
    }
}

#[test]
fn knn_pads_and_handles_empty() {
    let pts = [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0]];
    assert_eq!(knn_indices(&pts, &[[0.1, 0.0, 0.0]], 4), vec![0, 1, 1, 1]);
    assert!(knn_indices(&[], &[[0.0; 3]], 3).is_empty());
    assert!(knn_indices(&pts, &[[0.0; 3]], 0).is_empty());
    assert!(knn_indices(&pts, &[], 2).is_empty());
    let nan = knn_indices(&pts, &[[f32::NAN; 3]], 2);
    assert!(nan.len() == 2 && nan.iter().all(|&i| i < 2));
}

#[test]
fn knn_self_random_rows_start_with_self_and_are_sorted() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let pts: Vec<[f32; 3]> =
        (0..500).map(|_| [rng.random::<f32>(), rng.random::<f32>(), rng.random::<f32>()]).collect();
    let idx = knn_self(&pts, 6);
    for (i, row) in idx.chunks(6).enumerate() {
        assert_eq!(row[0] as usize, i);
        let ds: Vec<f32> = row.iter().map(|&j| d2(&pts[j as usize], &pts[i])).collect();
        assert!(ds.windows(2).all(|w| w[0] <= w[1]));
        assert!((ds[5] - brute_d2(&pts, &pts[i])[5]).abs() < 1e-7);
    }
}
