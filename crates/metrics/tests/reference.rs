//! Cross-check against bop_toolkit reference values (`shared/reference/bop_pose_errors.json`):
//! 200 cases on a box (3 discrete symmetries) and a cylinder (continuous z + x flip).
//!
//! The file is in millimetres; everything is converted to metres here (the crate's
//! convention) and errors are converted back to mm for the comparison.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashMap;

use dks_geom::{Intrinsics, Pose};
use metrics::*;
use nalgebra::{Matrix3, Matrix4, Vector3};
use serde_json::Value;

/// Relative tolerance of the comparison; reference values that are exactly 0 (exact
/// symmetry flips, zero translation error) are compared with an absolute floor of 1e-9
/// (mm, px or degrees), since a relative check cannot pass there.
const REL: f64 = 1e-6;
const ABS_FLOOR: f64 = 1e-9;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= REL * b.abs() + ABS_FLOOR
}

fn load() -> Value {
    let path = dkspose_shared::require("reference/bop_pose_errors.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("reference file {} is unreadable ({e})", path.display()));
    serde_json::from_str(&text).expect("bop_pose_errors.json is not valid JSON")
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("expected a number, got {v}"))
}

fn mat3(v: &Value) -> Matrix3<f64> {
    let rows = v.as_array().unwrap();
    Matrix3::from_fn(|i, j| f(&rows[i][j]))
}

fn vec3(v: &Value, scale: f64) -> Vector3<f64> {
    let a = v.as_array().unwrap();
    Vector3::new(f(&a[0]), f(&a[1]), f(&a[2])) * scale
}

struct Model {
    pts: Vec<Vector3<f64>>,
    diameter_mm: f64,
    syms: Vec<Pose>,
}

fn model(v: &Value) -> Model {
    let pts = v["points"].as_array().unwrap().iter().map(|p| vec3(p, 1e-3)).collect();
    let info = &v["models_info"];
    let discrete: Vec<Pose> = info["symmetries_discrete"]
        .as_array()
        .map(|l| {
            l.iter()
                .map(|s| {
                    let n: Vec<f64> = s.as_array().unwrap().iter().map(f).collect();
                    let m = Matrix4::from_row_slice(&n);
                    let r = m.fixed_view::<3, 3>(0, 0).into_owned();
                    let t = m.fixed_view::<3, 1>(0, 3).into_owned() * 1e-3;
                    Pose { r, t }
                })
                .collect()
        })
        .unwrap_or_default();
    let continuous: Vec<ContinuousSymmetry> = info["symmetries_continuous"]
        .as_array()
        .map(|l| {
            l.iter()
                .map(|s| ContinuousSymmetry {
                    axis: vec3(&s["axis"], 1.0),
                    offset: vec3(&s["offset"], 1e-3),
                })
                .collect()
        })
        .unwrap_or_default();
    Model {
        pts,
        diameter_mm: f(&info["diameter"]),
        syms: expand_symmetries(&discrete, &continuous, 0.01),
    }
}

#[test]
fn bop_reference_values() {
    let data = load();
    let k = mat3(&data["K"]);
    // The file gives only K; YCB-V images are 640×480 (needed only for 640/width = 1).
    let intr = Intrinsics {
        fx: k[(0, 0)],
        fy: k[(1, 1)],
        cx: k[(0, 2)],
        cy: k[(1, 2)],
        width: 640,
        height: 480,
    };
    assert!(k[(0, 1)] == 0.0 && k[(1, 0)] == 0.0, "skewed K not supported");
    let models: HashMap<u32, Model> = data["models"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(id, m)| (id.parse::<u32>().unwrap(), model(m)))
        .collect();
    assert_eq!(models[&1].syms.len(), 4, "box: identity + 3 discrete");
    assert_eq!(models[&2].syms.len(), 630, "cylinder: 315 continuous × (identity + flip)");

    let cases = data["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 200);
    const KEYS: [&str; 6] = ["add", "adi", "mssd", "mspd", "re", "te"];
    let cases: Vec<(u32, Pose, Pose)> = cases
        .iter()
        .map(|c| {
            let obj = c["obj_id"].as_u64().unwrap() as u32;
            let gt = Pose { r: mat3(&c["R_gt"]), t: vec3(&c["t_gt"], 1e-3) };
            let est = Pose { r: mat3(&c["R_est"]), t: vec3(&c["t_est"], 1e-3) };
            (obj, gt, est)
        })
        .collect();
    // Errors in the file's units (mm, px, degrees), in KEYS order.
    let compute = |(obj, gt, est): &(u32, Pose, Pose)| -> [f64; 6] {
        let m = &models[obj];
        [
            add(&m.pts, gt, est) * 1e3,
            adds(&m.pts, gt, est) * 1e3,
            mssd(&m.pts, gt, est, &m.syms) * 1e3,
            mspd(&m.pts, &intr, gt, est, &m.syms),
            rotation_error_deg(gt, est),
            translation_error(gt, est) * 1e3,
        ]
    };
    // The 200 cases are independent: spread them over the available cores.
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(8);
    let chunk = cases.len().div_ceil(threads);
    let errors: Vec<[f64; 6]> = std::thread::scope(|s| {
        let handles: Vec<_> = cases
            .chunks(chunk)
            .map(|part| s.spawn(|| part.iter().map(compute).collect::<Vec<_>>()))
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });

    let mut failures = Vec::new();
    let (mut add_m, mut adi_m, mut results) = (Vec::new(), Vec::new(), Vec::new());
    let (mut add_d, mut adi_d, mut mssd_d, mut mspd_px) = (vec![], vec![], vec![], vec![]);
    for (i, ((obj, gt, est), e)) in cases.iter().zip(&errors).enumerate() {
        let (obj, gt, est) = (*obj, gt, est);
        let m = &models[&obj];
        let c = &data["cases"][i];
        let got: Vec<(&str, f64)> = KEYS.iter().copied().zip(e.iter().copied()).collect();
        for &(key, value) in &got {
            let want = f(&c[key]);
            if !close(value, want) {
                failures.push(format!("case {i} (obj {obj}) {key}: got {value}, want {want}"));
            }
        }
        let (a, s) = (got[0].1, got[1].1);
        add_m.push(a * 1e-3);
        adi_m.push(s * 1e-3);
        results.push(InstanceResult {
            obj_id: obj,
            name: format!("obj{obj}"),
            adds: Some(s * 1e-3),
            add: Some(a * 1e-3),
            // Both reference objects are symmetric, so ADD(S) uses ADI for both.
            symmetric: true,
        });
        add_d.push(a / m.diameter_mm);
        adi_d.push(s / m.diameter_mm);
        // BOP gates mssd with the sphere test; mspd is not gated.
        let gated_m = sphere_gate(got[2].1 * 1e-3, gt, est, m.diameter_mm * 1e-3);
        mssd_d.push(gated_m * 1e3 / m.diameter_mm);
        mspd_px.push(got[3].1 * 640.0 / intr.width as f64);
    }
    assert!(failures.is_empty(), "{} mismatches:\n{}", failures.len(), failures.join("\n"));

    // Summary: every AUC pools all 200 cases (distances in metres, max 0.1 m).
    let s = &data["summary"];
    let table = AucTable::from_results(&results, 0.1);
    let summary = [
        ("auc_add_vocap", vocap_auc(&add_m, 0.1)),
        ("auc_add_exact", exact_auc(&add_m, 0.1)),
        ("auc_adds_vocap", vocap_auc(&adi_m, 0.1)),
        ("auc_adds_exact", exact_auc(&adi_m, 0.1)),
        ("auc_adds_vocap", table.all().adds_auc),
        ("auc_adds_exact", table.all().adds_auc_exact),
        ("auc_add(s)_vocap", table.all().add_s_auc),
        ("recall_add_0p1d", recall(&add_d, 0.1)),
        ("recall_adi_0p1d", recall(&adi_d, 0.1)),
        ("AR_mssd", ar_mssd(&mssd_d)),
        ("AR_mspd", ar_mspd(&mspd_px)),
    ];
    let bad: Vec<String> = summary
        .iter()
        .filter(|(key, v)| !close(*v, f(&s[*key])))
        .map(|(key, v)| format!("{key}: got {v}, want {}", f(&s[*key])))
        .collect();
    assert!(bad.is_empty(), "summary mismatches:\n{}", bad.join("\n"));
    // The class mean differs from the pooled number in general; here both objects have
    // 100 cases, so it is only checked to be a plain mean of the rows.
    let rows = table.rows();
    assert_eq!(rows.len(), 2);
    assert!((table.mean().adds_auc - (rows[0].adds_auc + rows[1].adds_auc) / 2.0).abs() < 1e-12);
}
