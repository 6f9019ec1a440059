//! Basic sanity checks of a pose estimate.

use dks_geom::{Intrinsics, Pose};
use nalgebra::Vector3;

/// A set of sanity-check failures of a pose (bit flags); empty = passed.
///
/// Display: `ok`, or the names of the set flags joined by `|` in bit order, e.g.
/// `behind_camera|outside_image`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct PoseFlags(u8);

impl PoseFlags {
    /// The translation has `t.z <= 0`: the model origin is not in front of the camera.
    pub const BEHIND_CAMERA: PoseFlags = PoseFlags(1);
    /// The model centre, posed into the camera frame, has `z <= 0`.
    pub const CENTER_BEHIND_CAMERA: PoseFlags = PoseFlags(1 << 1);
    /// The posed model centre projects outside the image `[-0.5, W - 0.5) × [-0.5,
    /// H - 0.5)` (pixel centres at integers); not checked when it is behind the camera.
    pub const OUTSIDE_IMAGE: PoseFlags = PoseFlags(1 << 2);
    /// Fewer votes than required.
    pub const TOO_FEW_VOTES: PoseFlags = PoseFlags(1 << 3);
    /// The pose has a non-finite entry or its rotation is not proper (within 1e-6).
    pub const INVALID_POSE: PoseFlags = PoseFlags(1 << 4);

    const NAMES: [(PoseFlags, &'static str); 5] = [
        (PoseFlags::BEHIND_CAMERA, "behind_camera"),
        (PoseFlags::CENTER_BEHIND_CAMERA, "center_behind_camera"),
        (PoseFlags::OUTSIDE_IMAGE, "outside_image"),
        (PoseFlags::TOO_FEW_VOTES, "too_few_votes"),
        (PoseFlags::INVALID_POSE, "invalid_pose"),
    ];

    /// No flag set.
    pub const fn empty() -> Self {
        PoseFlags(0)
    }
    /// True when no check failed.
    pub const fn is_ok(self) -> bool {
        self.0 == 0
    }
    /// True when every flag of `other` is set in `self`.
    pub const fn contains(self, other: PoseFlags) -> bool {
        self.0 & other.0 == other.0
    }
    /// Sets the flags of `other`.
    pub fn insert(&mut self, other: PoseFlags) {
        self.0 |= other.0;
    }
    /// The raw bits.
    pub const fn bits(self) -> u8 {
        self.0
    }
    /// The names of the set flags, in bit order.
    pub fn names(self) -> Vec<&'static str> {
        Self::NAMES.iter().filter(|(f, _)| self.contains(*f)).map(|(_, n)| *n).collect()
    }
}

impl std::ops::BitOr for PoseFlags {
    type Output = PoseFlags;
    fn bitor(self, rhs: PoseFlags) -> PoseFlags {
        PoseFlags(self.0 | rhs.0)
    }
}

impl std::fmt::Display for PoseFlags {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_ok() {
            write!(f, "ok")
        } else {
            write!(f, "{}", self.names().join("|"))
        }
    }
}

/// Sanity flags of `pose` (model → camera, m) for an object whose centre is
/// `model_center` (model frame, m), seen by a camera `intr` (its `width × height`
/// is the image), estimated from `n_votes` votes of which at least `min_votes` are
/// required.
pub fn check_pose(
    pose: &Pose,
    model_center: &Vector3<f64>,
    intr: &Intrinsics,
    n_votes: usize,
    min_votes: usize,
) -> PoseFlags {
    let mut flags = PoseFlags::empty();
    if !pose.is_valid(1e-6) {
        flags.insert(PoseFlags::INVALID_POSE);
    }
    if pose.t.z.is_nan() || pose.t.z <= 0.0 {
        flags.insert(PoseFlags::BEHIND_CAMERA);
    }
    let c = pose.apply(model_center);
    if c.z.is_nan() || c.z <= 0.0 {
        flags.insert(PoseFlags::CENTER_BEHIND_CAMERA);
    } else if let Some([u, v]) = intr.project(&c) {
        let inside =
            u >= -0.5 && u < intr.width as f64 - 0.5 && v >= -0.5 && v < intr.height as f64 - 0.5;
        if !inside {
            flags.insert(PoseFlags::OUTSIDE_IMAGE);
        }
    } else {
        flags.insert(PoseFlags::OUTSIDE_IMAGE);
    }
    if n_votes < min_votes {
        flags.insert(PoseFlags::TOO_FEW_VOTES);
    }
    flags
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn k() -> Intrinsics {
        Intrinsics { fx: 600.0, fy: 600.0, cx: 319.5, cy: 239.5, width: 640, height: 480 }
    }

    #[test]
    fn flags_fire() {
        let c = Vector3::new(0.0, 0.0, 0.05);
        let good = Pose::new(Matrix3::identity(), Vector3::new(0.0, 0.0, 0.8));
        assert_eq!(check_pose(&good, &c, &k(), 100, 10), PoseFlags::empty());
        assert_eq!(check_pose(&good, &c, &k(), 100, 10).to_string(), "ok");
        assert_eq!(check_pose(&good, &c, &k(), 9, 10), PoseFlags::TOO_FEW_VOTES);

        let behind = Pose::new(Matrix3::identity(), Vector3::new(0.0, 0.0, -0.8));
        let f = check_pose(&behind, &c, &k(), 100, 10);
        assert_eq!(f, PoseFlags::BEHIND_CAMERA | PoseFlags::CENTER_BEHIND_CAMERA);
        assert_eq!(f.to_string(), "behind_camera|center_behind_camera");

        // Origin just in front, centre (5 cm further along −z) behind the camera.
        let edge = Pose::new(Matrix3::identity(), Vector3::new(0.0, 0.0, 0.02));
        let c_back = Vector3::new(0.0, 0.0, -0.05);
        assert_eq!(check_pose(&edge, &c_back, &k(), 100, 10), PoseFlags::CENTER_BEHIND_CAMERA);

        // u = 600·0.6/0.8 + 319.5 = 769.5 > 639.5.
        let right = Pose::new(Matrix3::identity(), Vector3::new(0.6, 0.0, 0.75));
        assert_eq!(check_pose(&right, &c, &k(), 100, 10), PoseFlags::OUTSIDE_IMAGE);
        // The last pixel's edge: u = 639.49 inside, 639.5 outside.
        let at = |u: f64| {
            Pose::new(Matrix3::identity(), Vector3::new((u - 319.5) / 600.0 * 0.85, 0.0, 0.8))
        };
        assert!(check_pose(&at(639.49), &c, &k(), 1, 1).is_ok());
        assert_eq!(check_pose(&at(639.51), &c, &k(), 1, 1), PoseFlags::OUTSIDE_IMAGE);

        let nan = Pose::new(Matrix3::identity(), Vector3::new(f64::NAN, 0.0, 0.8));
        let f = check_pose(&nan, &c, &k(), 0, 1);
        assert!(f.contains(PoseFlags::INVALID_POSE) && f.contains(PoseFlags::TOO_FEW_VOTES));
        let scaled = Pose::new(Matrix3::identity() * 2.0, Vector3::new(0.0, 0.0, 0.8));
        assert_eq!(check_pose(&scaled, &c, &k(), 1, 1), PoseFlags::INVALID_POSE);
    }
}
