#![allow(clippy::unwrap_used)]

use super::*;
use nalgebra::{Quaternion, UnitQuaternion};
use proptest::prelude::*;

fn pose(roll: f64, pitch: f64, yaw: f64, t: [f64; 3]) -> Pose {
    Pose::from_quat(&UnitQuaternion::from_euler_angles(roll, pitch, yaw), Vector3::from(t))
}

fn cube_corners(h: f64) -> Vec<Vector3<f64>> {
    (0..8)
        .map(|i| {
            let c = |b: usize| if (i >> b) & 1 == 1 { h } else { -h };
            Vector3::new(c(0), c(1), c(2))
        })
        .collect()
}

#[test]
fn add_of_pure_translation_is_its_length() {
    let pts = cube_corners(0.05);
    let gt = pose(0.1, 0.2, 0.3, [0.0, 0.0, 1.0]);
    let mut est = gt;
    est.t += Vector3::new(0.003, -0.004, 0.0);
    assert!((add(&pts, &gt, &est) - 0.005).abs() < 1e-15);
    assert!((translation_error(&gt, &est) - 0.005).abs() < 1e-15);
    assert!(add(&[], &gt, &est).is_nan());
}

#[test]
fn adds_is_zero_for_a_symmetry_flip_and_matches_brute_force() {
    // Cube corners are invariant under 90° about z: ADD > 0 but ADD-S = 0.
    let pts = cube_corners(0.05);
    let gt = pose(0.4, -0.2, 1.0, [0.1, 0.0, 0.8]);
    let flip = Pose::from_quat(
        &UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        Vector3::zeros(),
    );
    let est = gt.compose(&flip);
    assert!(add(&pts, &gt, &est) > 0.05);
    assert!(adds(&pts, &gt, &est) < 1e-12);
    let est2 = pose(0.5, -0.1, 0.9, [0.12, 0.01, 0.79]);
    let (a, b) = (adds(&pts, &gt, &est2), adds_brute_force(&pts, &gt, &est2));
    assert!(a > 0.0 && (a - b).abs() < 1e-15, "{a} vs {b}");
}

#[test]
fn adds_direction_is_tree_on_estimate() {
    // Asymmetric case: model has a duplicated point so the two directions differ.
    let pts = vec![
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(1.0, 0.0, 0.0),
        Vector3::new(0.0, 2.0, 0.0),
    ];
    let gt = Pose::identity();
    let est = Pose::new(nalgebra::Matrix3::identity(), Vector3::new(0.5, 0.0, 0.0));
    // GT points queried against est points {0.5,0.5,1.5,(0.5,2)}: 0.5, 0.5, 0.5, 0.5.
    assert!((adds(&pts, &gt, &est) - 0.5).abs() < 1e-15);
    let est_pts: Vec<_> = pts.iter().map(|x| est.apply(x)).collect();
    let tree = PointTree::new(&est_pts).unwrap();
    assert_eq!(tree.len(), 4);
    assert!((adds_with_tree(&tree, &pts, &gt) - 0.5).abs() < 1e-15);
    assert_eq!(PointTree::new(&[]).unwrap_err(), MetricsError::Empty);
    assert_eq!(
        PointTree::new(&[Vector3::new(f64::NAN, 0.0, 0.0)]).unwrap_err(),
        MetricsError::NonFinite(0)
    );
    assert!(adds(&[], &gt, &est).is_nan());
}

#[test]
fn rotation_error_matches_angle() {
    let gt = pose(0.3, 0.2, -0.4, [0.0; 3]);
    let d = Pose::from_quat(
        &UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 30f64.to_radians()),
        Vector3::zeros(),
    );
    let est = d.compose(&gt);
    assert!((rotation_error_deg(&gt, &est) - 30.0).abs() < 1e-9);
}

#[test]
fn symmetry_expansion_counts_and_angles() {
    let flip = Pose::from_quat(
        &UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        Vector3::zeros(),
    );
    let cont = ContinuousSymmetry { axis: Vector3::new(0.0, 0.0, 2.0), offset: Vector3::zeros() };
    let s = expand_symmetries(&[flip], &[cont], 0.01);
    assert_eq!(s.len(), 630);
    // First is the identity, second a rotation by 2π/315 about z.
    assert!((s[0].r - nalgebra::Matrix3::identity()).abs().max() < 1e-15);
    let a = 2.0 * std::f64::consts::PI / 315.0;
    assert!((s[1].r[(0, 0)] - a.cos()).abs() < 1e-15 && (s[1].r[(1, 0)] - a.sin()).abs() < 1e-15);
    // Entry 315 is the flip itself (continuous identity ∘ flip).
    assert!((s[315].r - flip.r).abs().max() < 1e-15);
    assert!(s.iter().all(|p| p.is_valid(1e-12)));
    // Discrete only: identity + given.
    assert_eq!(expand_symmetries(&[flip], &[], 0.01).len(), 2);
    assert_eq!(expand_symmetries(&[], &[cont], 0.5).len(), 7); // ceil(π/0.5) = 7
                                                               // An offset axis: points on the axis stay fixed.
    let off = ContinuousSymmetry { axis: Vector3::z(), offset: Vector3::new(0.1, 0.2, 0.0) };
    for p in expand_symmetries(&[], &[off], 0.3) {
        assert!(
            (p.apply(&Vector3::new(0.1, 0.2, 0.7)) - Vector3::new(0.1, 0.2, 0.7)).norm() < 1e-14
        );
    }
}

#[test]
fn mssd_and_mspd_use_symmetries() {
    let pts = cube_corners(0.05);
    let gt = pose(0.2, 0.1, -0.3, [0.0, 0.0, 1.0]);
    let rz = Pose::from_quat(
        &UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        Vector3::zeros(),
    );
    let est = gt.compose(&rz);
    let k = Intrinsics { fx: 600.0, fy: 600.0, cx: 320.0, cy: 240.0, width: 640, height: 480 };
    assert!(mssd(&pts, &gt, &est, &[]) > 0.05);
    assert!(mspd(&pts, &k, &gt, &est, &[]) > 10.0);
    let syms = [Pose::identity(), rz];
    assert!(mssd(&pts, &gt, &est, &syms) < 1e-12);
    assert!(mspd(&pts, &k, &gt, &est, &syms) < 1e-9);
    // Pure translation error: mssd = its length; mspd = max pixel shift.
    let mut e2 = gt;
    e2.t.x += 0.01;
    assert!((mssd(&pts, &gt, &e2, &[]) - 0.01).abs() < 1e-14);
    let shift = pts
        .iter()
        .map(|x| {
            let a = gt.apply(x);
            let b = e2.apply(x);
            ((600.0 * b.x / b.z - 600.0 * a.x / a.z).powi(2)
                + (600.0 * b.y / b.z - 600.0 * a.y / a.z).powi(2))
            .sqrt()
        })
        .fold(0.0, f64::max);
    assert!((mspd(&pts, &k, &gt, &e2, &[]) - shift).abs() < 1e-9);
    let mut bad = gt;
    bad.t.z = f64::NAN;
    assert!(mssd(&pts, &gt, &bad, &syms).is_nan());
    assert!(mspd(&pts, &k, &gt, &bad, &syms).is_nan());
}

#[test]
fn sphere_gate_and_recalls() {
    let gt = Pose::identity();
    let mut est = gt;
    est.t.x = 0.1;
    assert_eq!(sphere_gate(0.02, &gt, &est, 0.1), f64::INFINITY); // ≥ is gated
    assert_eq!(sphere_gate(0.02, &gt, &est, 0.1001), 0.02);
    // Strict <: 0.1 is not correct at threshold 0.1.
    assert_eq!(recall(&[0.05, 0.1, 0.2, f64::INFINITY], 0.1), 0.25);
    assert_eq!(recall(&[], 0.1), 0.0);
    let th = mssd_thresholds();
    assert!((th[0] - 0.05).abs() < 1e-15 && (th[9] - 0.5).abs() < 1e-15);
    // 0.07 passes 9 of the 10 MSSD thresholds, 0.6 none: (0.9 + 0) / 2.
    assert!((ar_mssd(&[0.07, 0.6]) - 0.45).abs() < 1e-15);
    // 12 px passes θ = 15..50 (8 of 10); 5 px fails θ = 5 only (9 of 10).
    assert!((ar_mspd(&[12.0, 5.0]) - 0.85).abs() < 1e-15);
}

#[test]
fn vocap_hand_computed() {
    // n = 4 (one failure): finite sorted d = 0.02, 0.04, 0.04.
    // mrec = [0, .02, .04, .04, .1], mpre = [0, .25, .5, .75, .75].
    // Steps: .02·.25 + .02·.5 (.04 after .02) + skip (.04 = .04) + .06·.75 = .06
    // AUC = 100 · .06 / .1 = 60.
    let d = [0.04, f64::NAN, 0.02, 0.04];
    assert!((vocap_auc(&d, 0.1) - 60.0).abs() < 1e-12, "{}", vocap_auc(&d, 0.1));
    // Exact: (0.08 + 0.06 + 0.06) / (0.1 · 4) · 100 = 50; gap = 100·0.04/(0.1·4) = 10.
    assert!((exact_auc(&d, 0.1) - 50.0).abs() < 1e-12);
    assert_eq!(vocap_auc(&[], 0.1), 0.0);
    assert_eq!(vocap_auc(&[0.2, f64::INFINITY], 0.1), 0.0);
    assert_eq!(exact_auc(&[0.2], 0.1), 0.0);
    // All misses: +0, so tables print 0.00, not -0.00.
    assert!(exact_auc(&[f64::INFINITY], 0.1).is_sign_positive());
    assert_eq!(format!("{:.2}", exact_auc(&[f64::NAN, 0.5], 0.1)), "0.00");
    assert!(vocap_auc(&d, 0.0).is_nan() && exact_auc(&d, f64::NAN).is_nan());
    // A distance exactly at max is a success: VOCap credits the whole range (its
    // right-endpoint quirk), the exact area is 0.
    assert!((vocap_auc(&[0.1], 0.1) - 100.0).abs() < 1e-12);
    assert_eq!(exact_auc(&[0.1], 0.1), 0.0);
    assert!((vocap_auc(&[0.0], 0.1) - 100.0).abs() < 1e-12);
}

#[test]
fn auc_table_all_vs_mean() {
    let inst = |obj_id: u32, adds: Option<f64>, add: Option<f64>, symmetric: bool| InstanceResult {
        obj_id,
        name: format!("obj{obj_id}"),
        adds,
        add,
        symmetric,
    };
    let res = vec![
        inst(2, Some(0.01), Some(0.05), true),
        inst(2, None, None, true),
        inst(1, Some(0.0), Some(0.03), false),
        inst(1, Some(0.02), Some(0.2), false),
        inst(1, Some(0.005), Some(0.01), false),
    ];
    let t = AucTable::from_results(&res, 0.1);
    assert_eq!(t.rows().len(), 2);
    let r1 = &t.rows()[0];
    assert_eq!((r1.obj_id, r1.n, r1.name.as_str()), (Some(1), 3, "obj1"));
    let adds1 = [0.0, 0.02, 0.005];
    assert!((r1.adds_auc - vocap_auc(&adds1, 0.1)).abs() < 1e-12);
    // Not symmetric: ADD(S) = ADD.
    assert!((r1.add_s_auc - vocap_auc(&[0.03, 0.2, 0.01], 0.1)).abs() < 1e-12);
    assert!((r1.adds_auc_exact - exact_auc(&adds1, 0.1)).abs() < 1e-12);
    assert!((r1.adds_lt_2cm - 200.0 / 3.0).abs() < 1e-12); // 0.02 is not < 0.02
    let r2 = &t.rows()[1];
    // Symmetric: ADD(S) = ADD-S; the miss counts in n.
    assert!((r2.add_s_auc - r2.adds_auc).abs() < 1e-12);
    assert!((r2.adds_auc - vocap_auc(&[0.01, f64::INFINITY], 0.1)).abs() < 1e-12);
    let pooled = [0.01, f64::INFINITY, 0.0, 0.02, 0.005];
    assert_eq!(t.all().n, 5);
    assert!((t.all().adds_auc - vocap_auc(&pooled, 0.1)).abs() < 1e-12);
    assert!((t.mean().adds_auc - (r1.adds_auc + r2.adds_auc) / 2.0).abs() < 1e-12);
    assert!((t.all().adds_auc - t.mean().adds_auc).abs() > 1.0, "ALL and MEAN should differ here");
    let md = t.to_markdown();
    assert!(md.contains("ALL = every instance pooled") && md.contains("| MEAN |"));
    assert_eq!(md.lines().filter(|l| l.starts_with("| ")).count(), 5); // header + 4 rows
    let json = serde_json::to_value(&t).unwrap();
    assert_eq!(json["rows"].as_array().unwrap().len(), 2);
    assert_eq!(json["all"]["n"], 5);
    assert!(AucTable::from_results(&[], 0.1).mean().adds_auc.is_nan());
}

fn rotation() -> impl Strategy<Value = UnitQuaternion<f64>> {
    prop::array::uniform4(-1.0f64..1.0)
        .prop_filter("non-zero", |q| q.iter().map(|v| v * v).sum::<f64>() > 1e-3)
        .prop_map(|q| UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3])))
}

fn any_pose() -> impl Strategy<Value = Pose> {
    (rotation(), prop::array::uniform3(-0.3f64..0.3), 0.3f64..1.5)
        .prop_map(|(q, t, z)| Pose::from_quat(&q, Vector3::new(t[0], t[1], z)))
}

fn cloud() -> impl Strategy<Value = Vec<Vector3<f64>>> {
    prop::collection::vec(prop::array::uniform3(-0.1f64..0.1).prop_map(Vector3::from), 1..200)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn identical_poses_give_zero(pts in cloud(), p in any_pose()) {
        prop_assert!(add(&pts, &p, &p) < 1e-15);
        prop_assert!(adds(&pts, &p, &p) < 1e-15);
        prop_assert!(mssd(&pts, &p, &p, &[]) < 1e-15);
    }

    #[test]
    fn adds_le_add_and_matches_brute_force(pts in cloud(), gt in any_pose(), est in any_pose()) {
        let (a, s) = (add(&pts, &gt, &est), adds(&pts, &gt, &est));
        prop_assert!(s <= a + 1e-12, "adds {s} > add {a}");
        prop_assert!((s - adds_brute_force(&pts, &gt, &est)).abs() < 1e-12);
        // mssd is a max, add a mean, over the same correspondences (identity only).
        prop_assert!(mssd(&pts, &gt, &est, &[]) >= a - 1e-12);
    }

    #[test]
    fn auc_bounds(d in prop::collection::vec(prop_oneof![0.0f64..0.15, Just(f64::INFINITY)], 0..100)) {
        let (v, e) = (vocap_auc(&d, 0.1), exact_auc(&d, 0.1));
        prop_assert!((0.0..=100.0).contains(&v) && (0.0..=100.0).contains(&e));
        prop_assert!(v >= e - 1e-9, "vocap {v} < exact {e}");
        // The documented gap: 100·d_m/(max·n), d_m the largest distance ≤ max.
        let dm = d.iter().cloned().filter(|x| *x <= 0.1).fold(0.0, f64::max);
        if !d.is_empty() {
            prop_assert!((v - e - 100.0 * dm / (0.1 * d.len() as f64)).abs() < 1e-9);
        }
    }
}
