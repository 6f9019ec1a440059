//! Physically settled clutter: objects dropped with rapier3d onto the table plane
//! `z = 0` (world frame, z up, metres), optionally inside a square bin, simulated
//! until every body sleeps or `max_steps` is reached.
//!
//! Each object gets a convex-hull collider of its mesh vertices, decimated to at most
//! [`MAX_HULL_VERTICES`] hull vertices (a bounding-box
//! cuboid when the hull is degenerate); concave objects therefore rest on their hull.
//! The body frame is the model frame, so the final body poses are the model→world
//! poses. Rapier runs single-threaded here, so the result depends only on the inputs
//! (the same seed gives the same scene).

use ::nalgebra::{Matrix3, UnitQuaternion, Vector3};
use dks_geom::{Mesh, Pose};
use rapier3d::prelude::*;

/// Parameters of a drop simulation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DropConfig {
    /// Half side (m) of the square area (centred at the origin) the objects are
    /// dropped over; also the inner half side of the bin when `bin_wall_height_m > 0`.
    pub half_extent_m: f64,
    /// Height (m) of the bin walls; 0 = no bin, just the table.
    pub bin_wall_height_m: f64,
    /// Gap (m) between the table and the lowest object's bounding sphere; further
    /// objects are stacked with `drop_spacing_m` between bounding spheres (see
    /// [`stacked_heights`]).
    pub drop_height_m: f64,
    pub drop_spacing_m: f64,
    /// Simulation step (s) and maximum number of steps.
    pub dt_s: f64,
    pub max_steps: usize,
    /// Friction and restitution of every collider.
    pub friction: f64,
    pub restitution: f64,
    /// Time (s) a body must stay below rapier's sleep velocity thresholds before it
    /// is put to sleep (rapier's own default is 2 s, which simulates resting clutter
    /// for 2 s more than needed). Default 0.4 s.
    pub sleep_after_s: f64,
}

impl Default for DropConfig {
    fn default() -> Self {
        DropConfig {
            half_extent_m: 0.12,
            bin_wall_height_m: 0.0,
            drop_height_m: 0.03,
            drop_spacing_m: 0.02,
            dt_s: 1.0 / 120.0,
            max_steps: 480,
            friction: 0.8,
            restitution: 0.05,
            sleep_after_s: 0.4,
        }
    }
}

/// One object to drop: its mesh (model frame, m) and its initial model→world pose.
#[derive(Debug, Clone, Copy)]
pub struct DropObject<'a> {
    pub mesh: &'a Mesh,
    pub start: Pose,
}

/// Result of [`drop_objects`].
#[derive(Debug, Clone, PartialEq)]
pub struct DropResult {
    /// Final model→world pose per input object (same order).
    pub poses: Vec<Pose>,
    /// Steps simulated.
    pub steps: usize,
    /// True when every body was asleep at the end.
    pub settled: bool,
}

/// Start heights (m, world z of the model origin) that stack the objects without
/// initial overlap: the bounding sphere (about the model origin) of object `i` starts
/// `gap` above that of object `i − 1`, and the first one `base` above the table.
pub fn stacked_heights(meshes: &[&Mesh], base: f64, gap: f64) -> Vec<f64> {
    let mut out = Vec::with_capacity(meshes.len());
    let mut top = base;
    for m in meshes {
        let r = m.vertices.iter().map(|v| dks_geom::v3(v).norm()).fold(0.0, f64::max);
        out.push(top + r);
        top += 2.0 * r + gap;
    }
    out
}

/// Maximum number of vertices of a collision hull (see [`hull_points`]).
pub const MAX_HULL_VERTICES: usize = 48;

fn hull_points(mesh: &Mesh) -> Vec<Point<Real>> {
    // At most ~2000 points for the hull: every k-th vertex plus the bbox extremes
    // along each axis (so the hull keeps the full extent).
    let n = mesh.vertices.len();
    let step = n.div_ceil(2000).max(1);
    let mut pts: Vec<Point<Real>> =
        mesh.vertices.iter().step_by(step).map(|v| point![v[0], v[1], v[2]]).collect();
    for axis in 0..3 {
        let by = |a: &&[f32; 3], b: &&[f32; 3]| a[axis].total_cmp(&b[axis]);
        if let Some(v) = mesh.vertices.iter().min_by(by) {
            pts.push(point![v[0], v[1], v[2]]);
        }
        if let Some(v) = mesh.vertices.iter().max_by(by) {
            pts.push(point![v[0], v[1], v[2]]);
        }
    }
    decimate_hull(pts, MAX_HULL_VERTICES)
}

/// Reduces a point set to at most `max` of its convex-hull vertices: the bbox
/// extremes along each axis first, then farthest-point sampling over the remaining
/// hull vertices. The hull of the result lies inside the original hull and keeps its
/// extent along the axes; contact queries on it cost O(`max`) instead of O(hull
/// size) (a scanned mesh's hull has hundreds of vertices).
fn decimate_hull(pts: Vec<Point<Real>>, max: usize) -> Vec<Point<Real>> {
    let hull: Vec<Point<Real>> = if pts.len() >= 4 {
        let (v, _) = rapier3d::parry::transformation::convex_hull(&pts);
        if v.len() >= 4 {
            v
        } else {
            pts
        }
    } else {
        pts
    };
    if hull.len() <= max {
        return hull;
    }
    let mut chosen: Vec<usize> = Vec::with_capacity(max);
    for axis in 0..3 {
        let by =
            |a: &(usize, &Point<Real>), b: &(usize, &Point<Real>)| a.1[axis].total_cmp(&b.1[axis]);
        for i in [hull.iter().enumerate().min_by(by), hull.iter().enumerate().max_by(by)]
            .into_iter()
            .flatten()
            .map(|(i, _)| i)
        {
            if !chosen.contains(&i) {
                chosen.push(i);
            }
        }
    }
    let mut d2: Vec<Real> = hull
        .iter()
        .map(|p| chosen.iter().map(|&c| (p - hull[c]).norm_squared()).fold(Real::MAX, Real::min))
        .collect();
    while chosen.len() < max {
        let Some((far, _)) =
            d2.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).filter(|(_, d)| **d > 0.0)
        else {
            break;
        };
        chosen.push(far);
        for (d, p) in d2.iter_mut().zip(&hull) {
            *d = d.min((p - hull[far]).norm_squared());
        }
    }
    chosen.into_iter().map(|i| hull[i]).collect()
}

fn collider_for(mesh: &Mesh) -> ColliderBuilder {
    ColliderBuilder::convex_hull(&hull_points(mesh)).unwrap_or_else(|| {
        let (lo, hi) = mesh.bbox();
        let half = [0, 1, 2].map(|k| ((hi[k] - lo[k]) * 0.5).max(1e-3));
        let c = [0, 1, 2].map(|k| (hi[k] + lo[k]) * 0.5);
        ColliderBuilder::cuboid(half[0], half[1], half[2]).translation(vector![c[0], c[1], c[2]])
    })
}

/// Drops the objects (in order) and simulates until all bodies sleep or
/// `cfg.max_steps`. Objects with empty meshes keep their start pose.
pub fn drop_objects(objects: &[DropObject], cfg: &DropConfig) -> DropResult {
    let mut bodies = RigidBodySet::new();
    let mut colliders = ColliderSet::new();
    let (fr, re) = (cfg.friction as Real, cfg.restitution as Real);
    // Table: a thick fixed box with its top face at z = 0.
    let ground = ColliderBuilder::cuboid(2.0, 2.0, 0.1)
        .translation(vector![0.0, 0.0, -0.1])
        .friction(fr)
        .restitution(re)
        .build();
    colliders.insert(ground);
    if cfg.bin_wall_height_m > 0.0 {
        let (h, wh, t) = (cfg.half_extent_m as Real, cfg.bin_wall_height_m as Real, 0.05);
        for (x, y, hx, hy) in [
            (h + t, 0.0, t, h + 2.0 * t),
            (-h - t, 0.0, t, h + 2.0 * t),
            (0.0, h + t, h, t),
            (0.0, -h - t, h, t),
        ] {
            colliders.insert(
                ColliderBuilder::cuboid(hx, hy, wh * 0.5)
                    .translation(vector![x, y, wh * 0.5])
                    .friction(fr)
                    .build(),
            );
        }
    }
    let mut handles = Vec::with_capacity(objects.len());
    for o in objects {
        if o.mesh.vertices.is_empty() {
            handles.push(None);
            continue;
        }
        let q = UnitQuaternion::from_matrix(&o.start.r);
        let axis = q.scaled_axis();
        let t = o.start.t;
        let mut rb = RigidBodyBuilder::dynamic()
            .translation(vector![t.x as Real, t.y as Real, t.z as Real])
            .rotation(vector![axis.x as Real, axis.y as Real, axis.z as Real])
            .linear_damping(0.2)
            .angular_damping(0.8)
            .ccd_enabled(true)
            .build();
        rb.activation_mut().time_until_sleep = cfg.sleep_after_s.max(0.0) as Real;
        let h = bodies.insert(rb);
        let col = collider_for(o.mesh).density(400.0).friction(fr).restitution(re).build();
        colliders.insert_with_parent(col, h, &mut bodies);
        handles.push(Some(h));
    }
    let gravity = vector![0.0, 0.0, -9.81];
    let params = IntegrationParameters { dt: cfg.dt_s as Real, ..Default::default() };
    let mut pipeline = PhysicsPipeline::new();
    let mut islands = IslandManager::new();
    let mut broad_phase = DefaultBroadPhase::new();
    let mut narrow_phase = NarrowPhase::new();
    let mut impulse_joints = ImpulseJointSet::new();
    let mut multibody_joints = MultibodyJointSet::new();
    let mut ccd = CCDSolver::new();
    let mut steps = 0;
    let mut settled = false;
    while steps < cfg.max_steps {
        pipeline.step(
            &gravity,
            &params,
            &mut islands,
            &mut broad_phase,
            &mut narrow_phase,
            &mut bodies,
            &mut colliders,
            &mut impulse_joints,
            &mut multibody_joints,
            &mut ccd,
            None,
            &(),
            &(),
        );
        steps += 1;
        if steps > 10 && islands.active_dynamic_bodies().is_empty() {
            settled = true;
            break;
        }
    }
    let poses = objects
        .iter()
        .zip(&handles)
        .map(|(o, h)| match h.and_then(|h| bodies.get(h)) {
            Some(b) => {
                let iso = b.position();
                let m = iso.rotation.to_rotation_matrix();
                let r = Matrix3::from_fn(|i, j| m.matrix()[(i, j)] as f64);
                let t = iso.translation.vector;
                Pose::new(r, Vector3::new(t.x as f64, t.y as f64, t.z as f64)).orthonormalized()
            }
            None => o.start,
        })
        .collect();
    DropResult { poses, steps, settled }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::objects::builtin_objects;
    use ::nalgebra::Rotation3;

    #[test]
    fn decimated_hull_keeps_the_extent_and_stays_inside() {
        let objs = builtin_objects();
        for o in &objs {
            let full: Vec<Point<Real>> =
                o.mesh.vertices.iter().map(|v| point![v[0], v[1], v[2]]).collect();
            let dec = decimate_hull(full.clone(), 24);
            assert!(dec.len() <= 24 && dec.len() >= 4, "{}", dec.len());
            // Every kept point is a mesh vertex, and the bbox is unchanged.
            assert!(dec.iter().all(|p| full.contains(p)));
            for axis in 0..3 {
                let lo = |ps: &[Point<Real>]| ps.iter().map(|p| p[axis]).fold(Real::MAX, Real::min);
                let hi = |ps: &[Point<Real>]| ps.iter().map(|p| p[axis]).fold(Real::MIN, Real::max);
                assert_eq!(lo(&dec), lo(&full));
                assert_eq!(hi(&dec), hi(&full));
            }
        }
    }

    #[test]
    fn dropped_objects_come_to_rest_on_the_table() {
        let objs = builtin_objects();
        let cfg = DropConfig { bin_wall_height_m: 0.1, ..Default::default() };
        let meshes: Vec<&Mesh> = objs.iter().take(5).map(|o| &o.mesh).collect();
        let zs = stacked_heights(&meshes, cfg.drop_height_m, cfg.drop_spacing_m);
        let starts: Vec<DropObject> = objs
            .iter()
            .take(5)
            .enumerate()
            .map(|(i, o)| {
                let r = Rotation3::from_euler_angles(0.3 * i as f64, 0.7, 1.1 * i as f64);
                let t = Vector3::new(0.03 * i as f64 - 0.06, 0.02 * (i % 2) as f64, zs[i]);
                DropObject { mesh: &o.mesh, start: Pose::new(*r.matrix(), t) }
            })
            .collect();
        let res = drop_objects(&starts, &cfg);
        let again = drop_objects(&starts, &cfg);
        assert_eq!(res, again, "simulation must be deterministic");
        assert_eq!(res.poses.len(), 5);
        let mut lowest = f64::INFINITY;
        for (p, s) in res.poses.iter().zip(&starts) {
            assert!(p.is_valid(1e-6));
            let zs: Vec<f64> = s.mesh.vertices.iter().map(|v| p.apply_f32(v).z).collect();
            let zmin = zs.iter().cloned().fold(f64::INFINITY, f64::min);
            // Nothing sinks into the table (hull margin ~ mm) and everything fell.
            assert!(zmin > -0.004, "object below the table: {zmin}");
            assert!(p.t.z < s.start.t.z - 0.02, "object did not fall");
            // Inside the bin.
            assert!(
                p.t.x.abs() < cfg.half_extent_m + 0.01 && p.t.y.abs() < cfg.half_extent_m + 0.01,
                "outside the bin: {:?} steps {} settled {}",
                p.t,
                res.steps,
                res.settled
            );
            lowest = lowest.min(zmin);
        }
        assert!(lowest.abs() < 0.004, "no object touches the table: {lowest}");
        assert!(res.steps <= cfg.max_steps);
    }
}
