//! View sampling: hemisphere cameras looking at the clutter (with optional roll)
//! and the lights of each view.

use dks_geom::Pose;
use nalgebra::{Matrix3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::rng::{rng_for, uniform, TAG_VIEW};
use super::{SceneLayout, SynthConfig, ViewSample};
use crate::raster::{Light, PointLight};

/// World→camera pose of a camera at `eye` looking at `target` (world z up), OpenCV
/// axes: x right, y down, z forward. `None` when looking straight up or down.
pub fn look_at(eye: &Vector3<f64>, target: &Vector3<f64>) -> Option<Pose> {
    let f = (target - eye).try_normalize(1e-12)?;
    let right = f.cross(&Vector3::z()).try_normalize(1e-9)?;
    let down = f.cross(&right);
    let r = Matrix3::from_rows(&[right.transpose(), down.transpose(), f.transpose()]);
    Some(Pose::new(r, -(r * eye)))
}

/// Samples camera and light of view `view` of a scene (deterministic in
/// `(cfg.seed, scene, view)`).
pub fn sample_view(cfg: &SynthConfig, layout: &SceneLayout, scene: u32, view: u32) -> ViewSample {
    let mut rng = rng_for(cfg.seed, TAG_VIEW, scene as u64, view as u64);
    let j = cfg.look_at_jitter_m;
    let jit = |rng: &mut ChaCha8Rng| if j > 0.0 { rng.random_range(-j..=j) } else { 0.0 };
    let target =
        layout.center + Vector3::new(jit(&mut rng), jit(&mut rng), 0.5 * jit(&mut rng).abs());
    let az = rng.random_range(0.0..std::f64::consts::TAU);
    let (e0, e1) = cfg.cam_elevation_deg;
    let el = uniform(&mut rng, (e0.to_radians(), e1.to_radians()));
    let dist = uniform(&mut rng, cfg.cam_distance);
    let eye = target + dist * Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
    // Elevation < 90° (validated), so the look-at frame exists.
    let mut world_to_cam = look_at(&eye, &target).unwrap_or_default();
    let laz = rng.random_range(0.0..std::f64::consts::TAU);
    let lel = rng.random_range(30f64.to_radians()..90f64.to_radians());
    let dir_world = Vector3::new(lel.cos() * laz.cos(), lel.cos() * laz.sin(), lel.sin());
    let light = Light {
        dir_cam: world_to_cam.r * dir_world,
        ambient: rng.random_range(0.25..0.45),
        diffuse: rng.random_range(0.45..0.75),
        ..Default::default()
    };
    let jc = cfg.light_color_jitter;
    let tint = |rng: &mut ChaCha8Rng| {
        [0, 1, 2].map(|_| if jc > 0.0 { 1.0 + rng.random_range(-jc..=jc) } else { 1.0 })
    };
    let light = Light { color: tint(&mut rng), ..light };
    let point_light = if rng.random::<f64>() < cfg.point_light_prob {
        // Somewhere 0.3–0.9 m above the clutter, within 0.5 m sideways.
        let p = layout.center
            + Vector3::new(
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(0.3..0.9),
            );
        Some(PointLight {
            pos_cam: world_to_cam.apply(&p),
            intensity: rng.random_range(0.05..0.3),
            color: tint(&mut rng),
        })
    } else {
        None
    };
    // Draws only when the option is on, so default configs render as before.
    let light = if cfg.light_scale != (1.0, 1.0) {
        let f = uniform(&mut rng, cfg.light_scale);
        Light { ambient: light.ambient * f, diffuse: light.diffuse * f, ..light }
    } else {
        light
    };
    let light = if cfg.specular.1 > 0.0 {
        let specular = uniform(&mut rng, cfg.specular);
        Light { specular, shininess: rng.random_range(8.0..64.0), ..light }
    } else {
        light
    };
    if cfg.cam_roll_deg > 0.0 {
        // Roll about the optical axis: rotate the camera frame (and the lights in it).
        let a = rng.random_range(-cfg.cam_roll_deg..=cfg.cam_roll_deg).to_radians();
        let roll = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), a).into_inner();
        world_to_cam = Pose::new(roll * world_to_cam.r, roll * world_to_cam.t);
        let light = Light { dir_cam: roll * light.dir_cam, ..light };
        let point_light = point_light.map(|p| PointLight { pos_cam: roll * p.pos_cam, ..p });
        return ViewSample { world_to_cam, light, point_light };
    }
    ViewSample { world_to_cam, light, point_light }
}
