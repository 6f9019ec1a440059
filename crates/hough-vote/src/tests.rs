use super::*;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn dist(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn gaussian_cluster(rng: &mut ChaCha8Rng, c: [f32; 3], sigma: f32, n: usize) -> Vec<[f32; 3]> {
    let g = Normal::new(0.0f32, sigma).unwrap();
    (0..n).map(|_| [c[0] + g.sample(rng), c[1] + g.sample(rng), c[2] + g.sample(rng)]).collect()
}

fn uniform_box(rng: &mut ChaCha8Rng, c: [f32; 3], half: f32, n: usize) -> Vec<[f32; 3]> {
    (0..n).map(|_| [0, 1, 2].map(|k| c[k] + rng.random_range(-half..half))).collect()
}

fn all_modes() -> [MeanShiftConfig; 3] {
    [MeanShiftMode::Ffb6d, MeanShiftMode::Seeded, MeanShiftMode::Fast]
        .map(|mode| MeanShiftConfig { mode, ..Default::default() })
}

#[test]
fn cluster_with_outliers_finds_centre() {
    for seed in 0..6 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let c = [0.1f32, -0.05, 0.7];
        let mut pts = gaussian_cluster(&mut rng, c, 0.005, 350);
        pts.extend(uniform_box(&mut rng, c, 0.2, 150)); // 30 % outliers
        for cfg in all_modes() {
            let m = meanshift(&pts, &cfg).unwrap();
            assert!(dist(&m.position, &c) < 0.003, "seed {seed} {cfg:?}: mode {:?}", m.position);
            assert!(m.n_support >= 340, "seed {seed} {cfg:?}: support {}", m.n_support);
            let cluster_in = m.inliers.iter().filter(|&&i| i < 350).count();
            assert!(cluster_in >= 345, "seed {seed} {cfg:?}: cluster inliers {cluster_in}");
            assert!(m.inliers.windows(2).all(|w| w[0] < w[1]));
            // Deterministic.
            assert_eq!(meanshift(&pts, &cfg).unwrap(), m);
        }
    }
}

#[test]
fn bigger_of_two_clusters_wins() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let a = [0.0f32, 0.0, 0.5];
    let b = [0.3f32, 0.1, 0.6];
    let big = gaussian_cluster(&mut rng, a, 0.006, 200);
    let small = gaussian_cluster(&mut rng, b, 0.006, 120);
    for (pts, cfg) in [[big.clone(), small.clone()].concat(), [small, big].concat()]
        .into_iter()
        .flat_map(|p| all_modes().map(|c| (p.clone(), c)))
    {
        let m = meanshift(&pts, &cfg).unwrap();
        assert!(dist(&m.position, &a) < 0.003, "mode {:?}", m.position);
        assert_eq!(m.n_support, 200);
        assert_eq!(m.inliers.len(), 200);
    }
}

#[test]
fn subsampled_seeds_still_find_centre_and_assign_all_points() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let c = [-0.2f32, 0.1, 1.1];
    let mut pts = gaussian_cluster(&mut rng, c, 0.005, 2100);
    pts.extend(uniform_box(&mut rng, c, 0.3, 900));
    let cfg = MeanShiftConfig { max_seeds: 400, mode: MeanShiftMode::Seeded, ..Default::default() };
    let m = meanshift(&pts, &cfg).unwrap();
    assert!(dist(&m.position, &c) < 0.003, "mode {:?}", m.position);
    assert!(m.n_support <= 400);
    // Non-seed cluster points are inliers too (seed stride is 3000/400 = 7.5).
    let cluster_in = m.inliers.iter().filter(|&&i| i < 2100).count();
    assert!(cluster_in >= 2050, "cluster inliers {cluster_in}");
    assert!(m.inliers.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn degenerate_inputs() {
    for cfg in all_modes() {
        degenerate_inputs_for(cfg);
    }
}

fn degenerate_inputs_for(cfg: MeanShiftConfig) {
    assert_eq!(meanshift(&[], &cfg), None);
    assert_eq!(meanshift(&[[f32::NAN, 0.0, 0.0]], &cfg), None);
    assert_eq!(meanshift(&[[0.0; 3]], &MeanShiftConfig { bandwidth: 0.0, ..cfg }), None);
    assert_eq!(meanshift(&[[0.0; 3]], &MeanShiftConfig { bandwidth: f32::NAN, ..cfg }), None);
    let one = meanshift(&[[0.1, 0.2, 0.3]], &cfg).unwrap();
    assert_eq!((one.position, one.n_support, one.inliers), ([0.1, 0.2, 0.3], 1, vec![0]));
    // A NaN vote neither contaminates the mode nor becomes an inlier.
    let pts = [[0.0, 0.0, 1.0], [f32::NAN, 0.0, 1.0], [0.002, 0.0, 1.0], [0.0, f32::INFINITY, 1.0]];
    let m = meanshift(&pts, &cfg).unwrap();
    assert!(dist(&m.position, &[0.001, 0.0, 1.0]) < 1e-6);
    assert_eq!(m.inliers, vec![0, 2]);
}

#[test]
fn zero_iterations_pick_the_densest_input_point() {
    let pts = [[0.0f32, 0.0, 0.0], [0.5, 0.0, 0.0], [0.51, 0.0, 0.0], [0.52, 0.0, 0.0]];
    let cfg = MeanShiftConfig { max_iter: 0, mode: MeanShiftMode::Seeded, ..Default::default() };
    let m = meanshift(&pts, &cfg).unwrap();
    // Seeds 1–3 each have 3 seeds within 4 cm, seed 0 only itself: tie → seed 1.
    assert_eq!(m.position, [0.5, 0.0, 0.0]);
    assert_eq!((m.n_support, m.inliers.clone()), (3, vec![1, 2, 3]));
}

/// One synthetic object: (label, centre, keypoints, number of points).
type ClassSpec = (u32, [f32; 3], Vec<[f32; 3]>, usize);
/// Network-output-like arrays: xyz, labels, centre offsets, keypoint offsets.
type Scene = (Vec<[f32; 3]>, Vec<u32>, Vec<[f32; 3]>, Vec<[f32; 3]>);

/// Synthetic scene with exact offsets for `classes`, plus labelled-background points.
fn scene(rng: &mut ChaCha8Rng, classes: &[ClassSpec], n_kps: usize) -> Scene {
    let (mut xyz, mut labels, mut ctr, mut kp) = (vec![], vec![], vec![], vec![]);
    let sub = |a: &[f32; 3], b: &[f32; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    for (label, c, kps, n) in classes {
        for p in uniform_box(rng, *c, 0.05, *n) {
            xyz.push(p);
            labels.push(*label);
            ctr.push(sub(&p, c));
            for k in kps {
                kp.push(sub(&p, k));
            }
        }
    }
    // Background points with garbage offsets.
    for p in uniform_box(rng, [0.0, 0.0, 1.0], 0.5, 40) {
        xyz.push(p);
        labels.push(0);
        ctr.push([9.0, 9.0, 9.0]);
        kp.extend(std::iter::repeat_n([-9.0f32, 3.0, 1.0], n_kps));
    }
    (xyz, labels, ctr, kp)
}

#[test]
fn exact_offsets_recover_centres_and_keypoints() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let c7 = [0.1f32, 0.0, 0.8];
    let k7 = vec![[0.15f32, 0.02, 0.8], [0.05, -0.03, 0.85], [0.1, 0.05, 0.75]];
    let c2 = [-0.2f32, 0.1, 0.9];
    let k2 = vec![[-0.25f32, 0.1, 0.9], [-0.2, 0.15, 0.95], [-0.18, 0.08, 0.88]];
    let c4 = [0.3f32, 0.3, 1.0];
    let k4 = vec![[0.3f32, 0.3, 1.05]; 3];
    let classes =
        vec![(7, c7, k7.clone(), 150), (2, c2, k2.clone(), 90), (4, c4, k4, 4 /* < min_points */)];
    let (xyz, labels, ctr, kp) = scene(&mut rng, &classes, 3);
    for ms in all_modes() {
        let cfg = VoteConfig { meanshift: ms, ..Default::default() };
        let out = vote_objects(&xyz, &labels, &ctr, &kp, 3, &cfg).unwrap();
        assert_eq!(out.iter().map(|o| o.class_id).collect::<Vec<_>>(), vec![2, 7]);
        for (o, c, kps, n) in [(&out[0], c2, &k2, 90), (&out[1], c7, &k7, 150)] {
            // Exact up to the f32 rounding of `p − (p − target)`.
            assert!(dist(&o.center, &c) < 1e-6, "{ms:?}: {:?} vs {c:?}", o.center);
            assert_eq!(o.keypoints.len(), 3);
            for (got, want) in o.keypoints.iter().zip(kps) {
                assert!(dist(got, want) < 1e-6, "{ms:?}: {got:?} vs {want:?}");
            }
            assert_eq!((o.n_points, o.n_inliers, o.n_votes), (n, n, 4 * n));
            assert_eq!((o.inlier_ratio, o.score, o.instance), (1.0, 1.0, 0));
        }
    }
}

#[test]
fn centre_outliers_are_excluded_from_keypoint_votes() {
    // Half the points have a wrong centre offset and a wrong keypoint offset; the
    // bigger correct half decides the centre and so the keypoint.
    let n = 60;
    let c = [0.0f32, 0.0, 1.0];
    let kpt = [0.05f32, 0.0, 1.0];
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let xyz = uniform_box(&mut rng, c, 0.05, n);
    let labels = vec![1u32; n];
    let sub = |a: &[f32; 3], b: &[f32; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let wrong_c = [0.3f32, 0.0, 1.0];
    let wrong_k = [-0.3f32, 0.0, 1.0];
    let ctr: Vec<[f32; 3]> =
        xyz.iter().enumerate().map(|(i, p)| sub(p, if i < 36 { &c } else { &wrong_c })).collect();
    // Points 0–11 and 36–59 vote for the wrong keypoint: 36 of 60 overall, but only
    // 12 of the 36 centre inliers.
    let kp: Vec<[f32; 3]> = xyz
        .iter()
        .enumerate()
        .map(|(i, p)| sub(p, if !(12..36).contains(&i) { &wrong_k } else { &kpt }))
        .collect();
    let out = vote_objects(&xyz, &labels, &ctr, &kp, 1, &VoteConfig::default()).unwrap();
    assert_eq!(out.len(), 1);
    assert!(dist(&out[0].center, &c) < 1e-5);
    assert!(dist(&out[0].keypoints[0], &kpt) < 1e-5, "{:?}", out[0].keypoints[0]);
    assert_eq!(out[0].n_inliers, 36);
    assert!((out[0].inlier_ratio - 0.6).abs() < 1e-6);
}

#[test]
fn empty_and_invalid_inputs() {
    let cfg = VoteConfig::default();
    assert!(vote_objects(&[], &[], &[], &[], 8, &cfg).unwrap().is_empty());
    let xyz = [[0.0f32; 3]; 6];
    let bg = [0u32; 6];
    assert!(vote_objects(&xyz, &bg, &xyz, &[[0.0; 3]; 12], 2, &cfg).unwrap().is_empty());
    assert_eq!(
        vote_objects(&xyz, &[1; 5], &xyz, &[[0.0; 3]; 12], 2, &cfg),
        Err(VoteError::LengthMismatch { what: "labels", got: 5, expected: 6 })
    );
    assert!(matches!(
        vote_objects(&xyz, &bg, &xyz[..4], &[[0.0; 3]; 12], 2, &cfg),
        Err(VoteError::LengthMismatch { what: "ctr_offsets", .. })
    ));
    assert!(matches!(
        vote_objects(&xyz, &bg, &xyz, &[[0.0; 3]; 11], 2, &cfg),
        Err(VoteError::LengthMismatch { what: "kp_offsets", .. })
    ));
    let bad =
        VoteConfig { meanshift: MeanShiftConfig { bandwidth: -1.0, ..Default::default() }, ..cfg };
    assert_eq!(
        vote_objects(&xyz, &bg, &xyz, &[[0.0; 3]; 12], 2, &bad),
        Err(VoteError::InvalidBandwidth(-1.0))
    );
}

#[test]
fn foreground_filter() {
    assert_eq!(filter_foreground(&[0, 3, 0, 1, 1, 0]), vec![1, 3, 4]);
    assert!(filter_foreground(&[0, 0]).is_empty());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    #[test]
    fn mode_is_inside_the_hull_and_inliers_are_consistent(
        pts in prop::collection::vec(prop::array::uniform3(-0.2f32..0.2), 1..60),
        shift in prop::array::uniform3(-1.0f32..1.0),
    ) {
        for cfg in all_modes() {
        let m = meanshift(&pts, &cfg).unwrap();
        for k in 0..3 {
            let lo = pts.iter().map(|p| p[k]).fold(f32::INFINITY, f32::min);
            let hi = pts.iter().map(|p| p[k]).fold(f32::NEG_INFINITY, f32::max);
            prop_assert!(m.position[k] >= lo - 1e-5 && m.position[k] <= hi + 1e-5);
        }
        prop_assert!(m.n_support <= pts.len());
        // Fast's mean of a sparse set can end farther than the bandwidth from every
        // point (n_support 0); its inliers then hold the nearest point (checked below).
        if cfg.mode != MeanShiftMode::Fast {
            prop_assert!(m.n_support >= 1);
        }
        prop_assert!(!m.inliers.is_empty());
        prop_assert!(m.inliers.windows(2).all(|w| w[0] < w[1]));
        prop_assert!(m.inliers.iter().all(|&i| i < pts.len()));
        // Translation equivariance (up to f32 rounding of the shifted inputs); not for
        // Fast, whose grid start may change when rounding moves a point across a cell
        // boundary.
        if cfg.mode == MeanShiftMode::Fast {
            continue;
        }
        let moved: Vec<[f32; 3]> = pts.iter().map(|p| [0, 1, 2].map(|k| p[k] + shift[k])).collect();
        let m2 = meanshift(&moved, &cfg).unwrap();
        let back = [0, 1, 2].map(|k| m2.position[k] - shift[k]);
        // Ffb6d sums its kernels in f32 (as FFB6D) over up to 300 blurring updates: a
        // slowly merging pair amplifies the f32 rounding of the shifted inputs to
        // ~0.2 mm (found by proptest, see proptest-regressions/tests.txt).
        let tol = if cfg.mode == MeanShiftMode::Ffb6d { 5e-4 } else { 1e-4 };
        prop_assert!(
            dist(&back, &m.position) < tol,
            "{:?}: {:?} vs {:?}",
            cfg.mode,
            back,
            m.position
        );
        }
    }
}

/// Gaussian votes (σ) around `c` plus a fraction of uniform outliers in a ±`half` box.
fn typical_votes(
    seed: u64,
    c: [f32; 3],
    sigma: f32,
    n: usize,
    outlier_frac: f64,
    half: f32,
) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n_out = (n as f64 * outlier_frac).round() as usize;
    let mut v = gaussian_cluster(&mut rng, c, sigma, n - n_out);
    v.extend(uniform_box(&mut rng, c, half, n_out));
    v
}

#[test]
fn fast_agrees_with_ffb6d_within_1mm() {
    let ffb6d = MeanShiftConfig::ffb6d();
    let fast = MeanShiftConfig::default();
    let mut worst = 0.0f32;
    for seed in 0..16u64 {
        let c = [0.05 * seed as f32 - 0.3, 0.02, 0.6 + 0.05 * seed as f32];
        for (sigma, frac) in [(0.01f32, 0.2f64), (0.01, 0.1), (0.002, 0.2), (0.0005, 0.0)] {
            let v = typical_votes(seed, c, sigma, 500, frac, 0.1);
            let a = meanshift(&v, &ffb6d).unwrap();
            let b = meanshift(&v, &fast).unwrap();
            let d = dist(&a.position, &b.position);
            worst = worst.max(d);
            assert!(
                d < 1e-3,
                "seed {seed} σ {sigma} outliers {frac}: {:?} vs {:?} ({d} m)",
                a.position,
                b.position
            );
        }
    }
    eprintln!("worst fast-vs-ffb6d mode distance {worst} m");
}

#[test]
fn three_separated_instances_of_one_class_give_three_instances() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut classes = Vec::new();
    let mut truth = Vec::new();
    for (k, n) in [(0usize, 150usize), (1, 120), (2, 90)] {
        let c = [-0.25 + 0.25 * k as f32, 0.05 * k as f32, 0.9];
        let kps: Vec<[f32; 3]> =
            (0..4).map(|j| [c[0] + 0.03 * j as f32, c[1] - 0.02, c[2] + 0.01]).collect();
        classes.push((3u32, c, kps.clone(), n));
        truth.push((c, kps, n));
    }
    let (xyz, labels, ctr, kp) = scene(&mut rng, &classes, 4);
    for mode in [MeanShiftMode::Ffb6d, MeanShiftMode::Seeded, MeanShiftMode::Fast] {
        let cfg = VoteConfig {
            meanshift: MeanShiftConfig { mode, ..Default::default() },
            max_instances: 8,
            ..Default::default()
        };
        let out = vote_objects(&xyz, &labels, &ctr, &kp, 4, &cfg).unwrap();
        assert_eq!(out.len(), 3, "{mode:?}: {out:?}");
        for (i, o) in out.iter().enumerate() {
            assert_eq!((o.class_id, o.instance), (3, i));
            // Instances come in order of support: 150, 120, 90 points.
            let (c, kps, n) = &truth[i];
            assert!(dist(&o.center, c) < 1e-5, "{mode:?} {i}: {:?} vs {c:?}", o.center);
            for (got, want) in o.keypoints.iter().zip(kps) {
                assert!(dist(got, want) < 1e-5, "{mode:?} {i}: {got:?} vs {want:?}");
            }
            assert_eq!((o.n_points, o.n_inliers, o.n_votes), (360, *n, n * 5));
            assert_eq!(o.score, 1.0);
        }
        // One instance per class by default (FFB6D): the biggest.
        let one =
            vote_objects(&xyz, &labels, &ctr, &kp, 4, &VoteConfig { max_instances: 1, ..cfg })
                .unwrap();
        assert_eq!(one.len(), 1);
        assert!(dist(&one[0].center, &truth[0].0) < 1e-5);
    }
}

#[test]
fn outlier_votes_do_not_become_instances() {
    // One object with noisy votes and 20 % scattered centre votes: only one instance.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let c = [0.0f32, 0.0, 0.8];
    let n = 400;
    let xyz = uniform_box(&mut rng, c, 0.05, n);
    let noise = Normal::new(0.0f32, 0.01).unwrap();
    let ctr: Vec<[f32; 3]> = xyz
        .iter()
        .map(|p| {
            let t = if rng.random_bool(0.2) {
                [0, 1, 2].map(|k| c[k] + rng.random_range(-0.3..0.3))
            } else {
                [0, 1, 2].map(|k| c[k] + noise.sample(&mut rng))
            };
            sub(p, &t)
        })
        .collect();
    // Keypoint votes: σ = 1 cm around a keypoint, 20 % outliers of their own.
    let kpt = [0.03f32, 0.0, 0.8];
    let kp: Vec<[f32; 3]> = xyz
        .iter()
        .map(|p| {
            let t = if rng.random_bool(0.2) {
                [0, 1, 2].map(|k| kpt[k] + rng.random_range(-0.3..0.3))
            } else {
                [0, 1, 2].map(|k| kpt[k] + noise.sample(&mut rng))
            };
            sub(p, &t)
        })
        .collect();
    let cfg = VoteConfig { max_instances: 8, ..Default::default() };
    let out = vote_objects(&xyz, &vec![1; n], &ctr, &kp, 1, &cfg).unwrap();
    assert_eq!(out.len(), 1, "{out:?}");
    assert!(dist(&out[0].center, &c) < 3e-3);
    assert!(dist(&out[0].keypoints[0], &kpt) < 3e-3);
    // About 80 % of the keypoint votes are near the mode.
    assert!(out[0].score > 0.7 && out[0].score < 0.95, "score {}", out[0].score);
}

fn sub(a: &[f32; 3], b: &[f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[test]
fn centre_cluster_filter_reassigns_mislabelled_points() {
    // Object 1 (120 points) and object 2 (100 points); 30 points of object 2 are
    // mislabelled as class 1 but vote object 2's centre.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let c1 = [-0.15f32, 0.0, 0.8];
    let c2 = [0.15f32, 0.0, 0.8];
    let k1 = [-0.12f32, 0.02, 0.8];
    let k2 = [0.18f32, -0.02, 0.8];
    let mut xyz = uniform_box(&mut rng, c1, 0.04, 120);
    xyz.extend(uniform_box(&mut rng, c2, 0.04, 100));
    let truth = |i: usize| if i < 120 { (c1, k1) } else { (c2, k2) };
    let labels: Vec<u32> = (0..220).map(|i| if i < 150 { 1 } else { 2 }).collect();
    let ctr: Vec<[f32; 3]> = xyz.iter().enumerate().map(|(i, p)| sub(p, &truth(i).0)).collect();
    let kp: Vec<[f32; 3]> = xyz.iter().enumerate().map(|(i, p)| sub(p, &truth(i).1)).collect();
    for mode in [MeanShiftMode::Ffb6d, MeanShiftMode::Fast] {
        let base = VoteConfig {
            meanshift: MeanShiftConfig { mode, ..Default::default() },
            ..Default::default()
        };
        let input = VoteInput {
            xyz: &xyz,
            labels: &labels,
            ctr_offsets: &ctr,
            kp_offsets: &kp,
            n_kps: 1,
            class_radius: &[(1, 0.1), (2, 0.1)],
        };
        let off = vote_instances(&input, &base).unwrap();
        assert_eq!((off[0].n_points, off[1].n_points), (150, 70), "{mode:?}");
        let on = vote_instances(&input, &VoteConfig { center_filter: Some(0.8), ..base }).unwrap();
        assert_eq!(on.len(), 2);
        assert_eq!((on[0].n_points, on[1].n_points), (120, 100), "{mode:?}");
        assert_eq!((on[0].n_inliers, on[1].n_inliers), (120, 100), "{mode:?}");
        assert!(dist(&on[0].keypoints[0], &k1) < 1e-5 && dist(&on[1].keypoints[0], &k2) < 1e-5);
        // Without a radius for class 2 nothing moves to it.
        let no_r = VoteInput { class_radius: &[(1, 0.1)], ..input };
        let kept = vote_instances(&no_r, &VoteConfig { center_filter: Some(0.8), ..base }).unwrap();
        assert_eq!((kept[0].n_points, kept[1].n_points), (150, 70), "{mode:?}");
        let bad = VoteInput { class_radius: &[(1, -0.1)], ..input };
        assert_eq!(
            vote_instances(&bad, &VoteConfig { center_filter: Some(0.8), ..base }),
            Err(VoteError::InvalidRadius { class_id: 1, radius: -0.1 })
        );
    }
}

#[test]
fn fbp_off_lets_background_points_vote() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let c = [0.1f32, 0.0, 0.9];
    let k = [[0.12f32, 0.0, 0.9]];
    let (xyz, labels, ctr, kp) = scene(&mut rng, &[(1, c, k.to_vec(), 100)], 1);
    let on = vote_objects(&xyz, &labels, &ctr, &kp, 1, &VoteConfig::default()).unwrap();
    let off =
        vote_objects(&xyz, &labels, &ctr, &kp, 1, &VoteConfig { fbp: false, ..Default::default() })
            .unwrap();
    assert_eq!(on[0].n_points, 100);
    // The 40 background points join the voting set; their garbage votes are outliers.
    assert_eq!(off[0].n_points, 140);
    assert!(dist(&off[0].center, &c) < 1e-5);
    assert!(off[0].inlier_ratio < 0.75);
}
