//! Optional depth refinement of estimated poses: point-to-plane ICP of the model's
//! camera-facing points against the frame's measured depth around the estimate.
//! Uses the depth the sensor measured rather than what the network inferred from it,
//! which sidesteps part of the synthetic-to-real gap (off by default; the paper's
//! numbers are without refinement).

use dks_geom::{Intrinsics, Mesh, Pose};
use nalgebra::Vector3;
use pose_fit::{IcpConfig, SceneCloud};
use rgbd_io::Frame;

use crate::objects::ObjectSet;
use crate::predictor::PoseEstimate;

/// Settings of [`refine_estimates`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineConfig {
    /// ICP settings; `max_distance` is that of the last stage.
    pub icp: IcpConfig,
    /// Correspondence gates (m) of the coarse stages run before the last, so that
    /// estimates a few centimetres off are pulled in step by step.
    pub coarse_gates: [f64; 2],
    /// Pixel stride of the depth points used as the scene.
    pub stride: usize,
    /// Scene points within this fraction of the object's diameter of the estimated
    /// centre are used.
    pub radius: f64,
    /// At most this many model points (camera-facing vertices, evenly strided).
    pub max_model_points: usize,
    /// A refinement moving the centre by more than this fraction of the diameter is
    /// rejected (ICP slid off the object).
    pub max_shift: f64,
}

impl Default for RefineConfig {
    /// Chosen on the shipped model's own held-out renders (docs/sim-to-real.md): as
    /// accurate there as 30 iterations, stride 2 and 1,500 model points, at a fifth of
    /// the time.
    fn default() -> Self {
        RefineConfig {
            icp: IcpConfig { max_iterations: 15, max_distance: 0.01, ..IcpConfig::default() },
            coarse_gates: [0.04, 0.02],
            stride: 3,
            radius: 0.7,
            max_model_points: 400,
            max_shift: 0.3,
        }
    }
}

/// Area-weighted vertex normals of a triangle mesh (model frame); `None` without faces.
fn vertex_normals(mesh: &Mesh) -> Option<Vec<Vector3<f64>>> {
    if mesh.faces.is_empty() {
        return None;
    }
    let v: Vec<Vector3<f64>> = mesh.vertices.iter().map(dks_geom::v3).collect();
    let mut n = vec![Vector3::zeros(); v.len()];
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| i as usize);
        if a >= v.len() || b >= v.len() || c >= v.len() {
            continue;
        }
        let fn_ = (v[b] - v[a]).cross(&(v[c] - v[a]));
        for i in [a, b, c] {
            n[i] += fn_;
        }
    }
    Some(n)
}

/// Back-projected depth pixels (stride `s`) within `r` metres of `c` (camera frame),
/// with normals from the neighbouring pixels, turned towards the camera.
fn scene_around(
    depth: &[f32],
    k: &Intrinsics,
    s: usize,
    c: &Vector3<f64>,
    r: f64,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let (w, h) = (k.width, k.height);
    let at = |u: usize, v: usize| -> Option<Vector3<f64>> {
        let z = f64::from(*depth.get(v * w + u)?);
        (z > 0.0 && z.is_finite())
            .then(|| Vector3::new((u as f64 - k.cx) * z / k.fx, (v as f64 - k.cy) * z / k.fy, z))
    };
    let (mut pts, mut nrm) = (Vec::new(), Vec::new());
    // Only the pixels of the sphere's image-space box.
    let Some([cu, cv]) = k.project(c) else { return (pts, nrm) };
    let rad_px = (r * k.fx.max(k.fy) / c.z.max(0.05)).ceil();
    let lo_u = (cu - rad_px).max(s as f64) as usize;
    let lo_v = (cv - rad_px).max(s as f64) as usize;
    let hi_u = ((cu + rad_px) as usize).min(w.saturating_sub(s + 1));
    let hi_v = ((cv + rad_px) as usize).min(h.saturating_sub(s + 1));
    for v in (lo_v..=hi_v).step_by(s) {
        for u in (lo_u..=hi_u).step_by(s) {
            let Some(p) = at(u, v) else { continue };
            if (p - c).norm() > r {
                continue;
            }
            let (Some(l), Some(rr), Some(t), Some(b)) =
                (at(u - s, v), at(u + s, v), at(u, v - s), at(u, v + s))
            else {
                continue;
            };
            let mut n = (rr - l).cross(&(b - t));
            if n.dot(&p) > 0.0 {
                n = -n;
            }
            if let Some(n) = n.try_normalize(1e-12) {
                pts.push([p.x as f32, p.y as f32, p.z as f32]);
                nrm.push([n.x as f32, n.y as f32, n.z as f32]);
            }
        }
    }
    (pts, nrm)
}

/// Refines each estimate in place against `frame`'s depth; an estimate stays as it was
/// when ICP fails, finds too little depth, or moves the centre too far. Returns how
/// many were refined.
pub fn refine_estimates(
    frame: &Frame,
    objects: &ObjectSet,
    est: &mut [PoseEstimate],
    cfg: &RefineConfig,
) -> usize {
    let k = &frame.intrinsics;
    let mut refined = 0;
    for e in est.iter_mut() {
        let Some(obj) = objects.by_id(e.obj_id) else { continue };
        let diameter = obj.info.diameter;
        let c = e.pose.apply(&obj.center);
        let (pts, nrm) =
            scene_around(&frame.depth.data, k, cfg.stride.max(1), &c, cfg.radius * diameter);
        if pts.len() < 30 {
            continue;
        }
        let Ok(scene) = SceneCloud::new(&pts, &nrm) else { continue };
        // The model points the camera sees at the current estimate.
        let verts: Vec<Vector3<f64>> = obj.mesh.vertices.iter().map(dks_geom::v3).collect();
        let facing: Vec<Vector3<f64>> = match vertex_normals(&obj.mesh) {
            Some(ns) => verts
                .iter()
                .zip(&ns)
                .filter(|(x, n)| (e.pose.r * *n).dot(&e.pose.apply(x)) < 0.0)
                .map(|(x, _)| *x)
                .collect(),
            None => verts,
        };
        let step = facing.len().div_ceil(cfg.max_model_points.max(1)).max(1);
        let model: Vec<Vector3<f64>> = facing.into_iter().step_by(step).collect();
        let mut pose = e.pose;
        let mut last = None;
        for gate in cfg.coarse_gates.iter().copied().chain([cfg.icp.max_distance]) {
            let icp = IcpConfig { max_distance: gate, ..cfg.icp };
            match pose_fit::refine_icp(&pose, &model, &scene, &icp) {
                Ok(r) => {
                    pose = r.pose;
                    last = Some(r);
                }
                Err(_) => {
                    last = None;
                    break;
                }
            }
        }
        let Some(r) = last else { continue };
        let moved = (r.pose.apply(&obj.center) - c).norm();
        // Most of the visible model must end up on measured depth.
        if moved <= cfg.max_shift * diameter && r.n_correspondences * 3 >= model.len() {
            e.pose = Pose::new(r.pose.r, r.pose.t);
            refined += 1;
        }
    }
    refined
}

#[cfg(test)]
mod tests {
    use super::*;
    use dks_synth::raster::{render, RenderInstance, RenderOptions};
    use nalgebra::{Matrix3, Rotation3};

    fn builtin() -> ObjectSet {
        let dir = std::env::temp_dir().join(format!("dkspose-refine-{}", std::process::id()));
        dks_synth::objects::write_builtin_objects(&dir).unwrap_or_else(|e| panic!("{e}"));
        ObjectSet::load(&dir).unwrap_or_else(|e| panic!("{e}"))
    }

    #[test]
    fn icp_pulls_a_perturbed_pose_back_onto_the_measured_depth() {
        let objects = builtin();
        let obj = &objects.entries[0];
        let k = Intrinsics { fx: 500.0, fy: 500.0, cx: 159.5, cy: 119.5, width: 320, height: 240 };
        let r = Rotation3::from_euler_angles(0.4, -0.3, 0.2).into_inner();
        let gt = Pose::new(r, Vector3::new(0.02, -0.01, 0.6));
        let opts = RenderOptions { cull_backfaces: false, ..Default::default() };
        let out =
            render(&k, &[RenderInstance { mesh: &obj.mesh, pose: gt, instance_id: 1 }], &opts);
        let frame = Frame {
            scene_id: 0,
            im_id: 0,
            rgb: out.rgb,
            depth: out.depth,
            intrinsics: k,
            gt: Vec::new(),
        };
        let d = Rotation3::from_euler_angles(0.03, 0.02, -0.03).into_inner();
        let start = Pose::new(d * r, gt.t + Vector3::new(0.006, -0.004, 0.008));
        let mut est = vec![PoseEstimate {
            obj_id: obj.obj_id,
            pose: start,
            score: 1.0,
            n_points: 0,
            n_votes: 0,
            instance: 0,
            flags: pose_fit::PoseFlags::empty(),
            keypoints: Vec::new(),
        }];
        let pts = &obj.metric_points;
        let before = metrics::add(pts, &gt, &start);
        assert_eq!(refine_estimates(&frame, &objects, &mut est, &RefineConfig::default()), 1);
        let after = metrics::add(pts, &gt, &est[0].pose);
        assert!(after < 0.25 * before && after < 0.003, "ADD {before} → {after}");
        // Far from any depth: left alone.
        let lost = Pose::new(Matrix3::identity(), Vector3::new(0.5, 0.5, 2.0));
        est[0].pose = lost;
        assert_eq!(refine_estimates(&frame, &objects, &mut est, &RefineConfig::default()), 0);
        assert_eq!(est[0].pose, lost);
    }
}
