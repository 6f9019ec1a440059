//! Scene layouts: objects and distractors placed upright without collisions or
//! dropped with physics, and the table's look.

use dks_geom::Pose;
use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rgbd_io::ObjectModel;

use super::rng::{rng_for, TAG_DISTRACTOR, TAG_LAYOUT, TAG_TABLE};
use super::{
    PlacedDistractor, PlacedObject, SceneLayout, SynthConfig, TableLook, TablePattern,
    TablePatterns,
};
use crate::physics::{drop_objects, DropObject};

/// Rotation taking model axis `up` (0..6 = +x, −x, +y, −y, +z, −z) to world +z.
fn up_rotation(up: usize) -> Matrix3<f64> {
    use std::f64::consts::{FRAC_PI_2, PI};
    let r = match up {
        0 => Rotation3::from_axis_angle(&Vector3::y_axis(), -FRAC_PI_2),
        1 => Rotation3::from_axis_angle(&Vector3::y_axis(), FRAC_PI_2),
        2 => Rotation3::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2),
        3 => Rotation3::from_axis_angle(&Vector3::x_axis(), -FRAC_PI_2),
        4 => Rotation3::identity(),
        _ => Rotation3::from_axis_angle(&Vector3::x_axis(), PI),
    };
    *r.matrix()
}

/// Samples the objects and the table of scene `scene` (deterministic in
/// `(cfg.seed, scene)`). Each model may appear up to `cfg.instances_per_object`
/// times. Without physics, objects that find no free spot in 200 tries are left out;
/// with physics, objects that end off the table (or outside the bin) are left out.
pub fn sample_layout(cfg: &SynthConfig, models: &[ObjectModel], scene: u32) -> SceneLayout {
    let mut rng = rng_for(cfg.seed, TAG_LAYOUT, scene as u64, 0);
    let (omin, omax) = cfg.objects_per_scene;
    let reps = cfg.instances_per_object.max(1);
    let n_max = omax.min(models.len() * reps);
    let n = if omin >= n_max { n_max } else { rng.random_range(omin..=n_max) };
    let mut order: Vec<usize> = (0..models.len() * reps).map(|i| i % models.len()).collect();
    order.shuffle(&mut rng);
    order.truncate(n);
    let h = cfg.placement_half_extent_m;
    let mut placed: Vec<(PlacedObject, [f64; 2], f64)> = Vec::new();
    // Distractors come from their own random stream, so turning them on changes
    // neither which objects a scene holds nor (without physics) where they stand.
    let mut drng = rng_for(cfg.seed, TAG_DISTRACTOR, scene as u64, 0);
    let dmeshes: Vec<std::sync::Arc<dks_geom::Mesh>> = (0..cfg.distractors)
        .map(|_| std::sync::Arc::new(crate::objects::random_distractor(&mut drng)))
        .collect();
    let mut distractors = Vec::new();
    if let Some(pc) = &cfg.physics {
        let meshes: Vec<&dks_geom::Mesh> = order
            .iter()
            .map(|&mi| &models[mi].mesh)
            .chain(dmeshes.iter().map(|m| m.as_ref()))
            .collect();
        let zs = crate::physics::stacked_heights(&meshes, pc.drop_height_m, pc.drop_spacing_m);
        let random_start = |rng: &mut ChaCha8Rng, z: f64| {
            let q: nalgebra::UnitQuaternion<f64> =
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    rng.sample::<f64, _>(rand_distr::StandardNormal),
                    rng.sample::<f64, _>(rand_distr::StandardNormal),
                    rng.sample::<f64, _>(rand_distr::StandardNormal),
                    rng.sample::<f64, _>(rand_distr::StandardNormal),
                ));
            let e = 0.6 * pc.half_extent_m;
            let t = Vector3::new(rng.random_range(-e..=e), rng.random_range(-e..=e), z);
            Pose::new(*q.to_rotation_matrix().matrix(), t)
        };
        let mut starts: Vec<DropObject> = order
            .iter()
            .enumerate()
            .map(|(i, &mi)| DropObject {
                mesh: &models[mi].mesh,
                start: random_start(&mut rng, zs[i]),
            })
            .collect();
        for (j, m) in dmeshes.iter().enumerate() {
            let start = random_start(&mut drng, zs[order.len() + j]);
            starts.push(DropObject { mesh: m.as_ref(), start });
        }
        let res = drop_objects(&starts, pc);
        let lim = if pc.bin_wall_height_m > 0.0 { pc.half_extent_m + 0.02 } else { 1.5 };
        let kept = |mesh: &dks_geom::Mesh, pose: &Pose| {
            let zmin =
                mesh.vertices.iter().map(|v| pose.apply_f32(v).z).fold(f64::INFINITY, f64::min);
            zmin.is_finite() && zmin > -0.02 && pose.t.x.abs() < lim && pose.t.y.abs() < lim
        };
        for (&mi, pose) in order.iter().zip(&res.poses) {
            let m = &models[mi];
            if !kept(&m.mesh, pose) {
                continue;
            }
            placed.push((
                PlacedObject { model_index: mi, obj_id: m.obj_id, model_to_world: *pose },
                [pose.t.x, pose.t.y],
                0.0,
            ));
        }
        for (m, pose) in dmeshes.iter().zip(&res.poses[order.len()..]) {
            if kept(m, pose) {
                distractors.push(PlacedDistractor { mesh: m.clone(), model_to_world: *pose });
            }
        }
    } else {
        let mut circles: Vec<([f64; 2], f64)> = Vec::new();
        for &mi in &order {
            let m = &models[mi];
            let gap = cfg.placement_gap_m;
            if let Some((pose, xy, rad)) = place_upright(&m.mesh, &mut rng, &circles, h, gap) {
                circles.push((xy, rad));
                placed.push((
                    PlacedObject { model_index: mi, obj_id: m.obj_id, model_to_world: pose },
                    xy,
                    rad,
                ));
            }
        }
        for m in &dmeshes {
            let gap = cfg.placement_gap_m;
            if let Some((pose, xy, rad)) = place_upright(m, &mut drng, &circles, h, gap) {
                circles.push((xy, rad));
                distractors.push(PlacedDistractor { mesh: m.clone(), model_to_world: pose });
            }
        }
    }
    let mut center = Vector3::zeros();
    for (_, c, _) in &placed {
        center += Vector3::new(c[0], c[1], 0.0) / placed.len() as f64;
    }
    let hue = rng.random::<f64>();
    let color_a =
        crate::objects::hsv(hue, rng.random_range(0.1..0.6), rng.random_range(0.55..0.95));
    let color_b = crate::objects::hsv(
        hue + rng.random_range(-0.15..0.15),
        rng.random_range(0.1..0.7),
        rng.random_range(0.2..0.6),
    );
    let n_img = cfg.table_images.0.len();
    let image = (n_img > 0 && rng.random::<f64>() < 0.8).then(|| rng.random_range(0..n_img));
    let table = TableLook {
        image,
        tile_m: rng.random_range(0.25..0.8),
        color_a,
        color_b,
        cell_m: rng.random_range(0.02..0.08),
        noise_amp: rng.random_range(0.05..0.3),
        noise_cell_m: rng.random_range(0.004..0.03),
        noise_seed: rng.random::<u32>(),
        pattern: TablePattern::Checker,
    };
    // Its own stream: with checkers only, layouts are those of earlier versions.
    let table = match cfg.table_patterns {
        TablePatterns::Checker => table,
        TablePatterns::Mixed => {
            mixed_table(table, &mut rng_for(cfg.seed, TAG_TABLE, scene as u64, 0))
        }
    };
    SceneLayout {
        objects: placed.into_iter().map(|(p, _, _)| p).collect(),
        distractors,
        table,
        center,
    }
}

/// Redraws the pattern and colours of a checker table for [`TablePatterns::Mixed`].
fn mixed_table(t: TableLook, rng: &mut ChaCha8Rng) -> TableLook {
    let r = rng.random::<f64>();
    if r < 0.25 {
        return t;
    }
    let hue = rng.random::<f64>();
    let (sat, val) = (rng.random_range(0.0..0.6), rng.random_range(0.08..0.9));
    let color_a = crate::objects::hsv(hue, sat, val);
    let color_b = crate::objects::hsv(
        hue + rng.random_range(-0.08..0.08),
        (sat * rng.random_range(0.5..1.5)).min(1.0),
        (val * rng.random_range(0.5..1.5)).clamp(0.03, 1.0),
    );
    let (pattern, cell_m) = if r < 0.5 {
        (TablePattern::Plain, t.cell_m)
    } else if r < 0.8 {
        (TablePattern::Noise, rng.random_range(0.01..0.2))
    } else {
        let angle = rng.random_range(0.0..std::f64::consts::PI);
        (TablePattern::Grain { angle }, rng.random_range(0.005..0.04))
    };
    TableLook { color_a, color_b, cell_m, pattern, ..t }
}

/// Places `mesh` upright on a random bbox face with a random yaw at a random spot of
/// `[-h, h]²` whose xy bounding circle keeps `gap` (m) from the `circles` already
/// there; 200 tries. Returns the model→world pose, the spot and the circle radius.
fn place_upright(
    mesh: &dks_geom::Mesh,
    rng: &mut ChaCha8Rng,
    circles: &[([f64; 2], f64)],
    h: f64,
    gap: f64,
) -> Option<(Pose, [f64; 2], f64)> {
    let up = rng.random_range(0..6usize);
    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let r = *Rotation3::from_axis_angle(&Vector3::z_axis(), yaw).matrix() * up_rotation(up);
    let (mut zmin, mut rad) = (f64::INFINITY, 0.0f64);
    for v in &mesh.vertices {
        let q = r * dks_geom::v3(v);
        zmin = zmin.min(q.z);
        rad = rad.max(q.x.hypot(q.y));
    }
    if !zmin.is_finite() {
        return None;
    }
    for _ in 0..200 {
        let xy = [rng.random_range(-h..=h), rng.random_range(-h..=h)];
        let free =
            circles.iter().all(|(c, r2)| (xy[0] - c[0]).hypot(xy[1] - c[1]) > rad + r2 + gap);
        if free {
            return Some((Pose::new(r, Vector3::new(xy[0], xy[1], -zmin)), xy, rad));
        }
    }
    None
}
