//! Shared geometric types and conventions of dkspose.
//!
//! Conventions (every crate relies on them):
//! - Poses map model to camera: `x_cam = R_m2c · x_model + t_m2c`.
//! - Metres everywhere; millimetres only at the BOP file edge (rgbd-io).
//! - Camera frame is OpenCV's: x right, y down, z forward.
//! - Pixel centres sit at integer coordinates: pixel (u, v) = column u, row v covers
//!   `[u - 0.5, u + 0.5) × [v - 0.5, v + 0.5)`, and `u = fx·x/z + cx`.
//! - Images are row-major H×W; index = `v * width + u`.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Pinhole intrinsics of an image of `width × height` pixels (focal lengths and
/// principal point in pixels, pixel centres at integer coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

impl Intrinsics {
    /// Projects a camera-frame point (m) to pixel coordinates; `None` when `z <= 0`.
    pub fn project(&self, p: &Vector3<f64>) -> Option<[f64; 2]> {
        if p.z <= 0.0 || !p.z.is_finite() {
            return None;
        }
        Some([self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy])
    }

    /// Back-projects pixel `(u, v)` at z-depth `z` (m) into the camera frame.
    pub fn backproject(&self, u: f64, v: f64, z: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z)
    }

    /// Intrinsics of the same camera with the image resized by `s` (e.g. 0.25 for
    /// 640×480 → 160×120), keeping the integer-pixel-centre convention exact:
    /// a continuous image point maps as `u' = (u + 0.5)·s − 0.5`.
    pub fn scaled(&self, s: f64) -> Intrinsics {
        Intrinsics {
            fx: self.fx * s,
            fy: self.fy * s,
            cx: (self.cx + 0.5) * s - 0.5,
            cy: (self.cy + 0.5) * s - 0.5,
            width: (self.width as f64 * s).round() as usize,
            height: (self.height as f64 * s).round() as usize,
        }
    }

    /// The 3×3 camera matrix K.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// True when every value is finite and the focal lengths and size are positive.
    pub fn is_valid(&self) -> bool {
        [self.fx, self.fy, self.cx, self.cy].iter().all(|v| v.is_finite())
            && self.fx > 0.0
            && self.fy > 0.0
            && self.width > 0
            && self.height > 0
    }
}

/// A rigid model→camera transform, metres: `x_cam = r · x_model + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

impl Default for Pose {
    fn default() -> Self {
        Self::identity()
    }
}

impl Pose {
    pub fn identity() -> Self {
        Pose { r: Matrix3::identity(), t: Vector3::zeros() }
    }

    pub fn new(r: Matrix3<f64>, t: Vector3<f64>) -> Self {
        Pose { r, t }
    }

    /// From a unit quaternion and a translation (m).
    pub fn from_quat(q: &UnitQuaternion<f64>, t: Vector3<f64>) -> Self {
        Pose { r: *q.to_rotation_matrix().matrix(), t }
    }

    /// Applies the pose to a model-frame point.
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * x + self.t
    }

    /// Applies the pose to an f32 point, computing in f64.
    pub fn apply_f32(&self, x: &[f32; 3]) -> Vector3<f64> {
        self.apply(&Vector3::new(x[0] as f64, x[1] as f64, x[2] as f64))
    }

    /// The inverse transform (camera→model).
    pub fn inverse(&self) -> Pose {
        let rt = self.r.transpose();
        Pose { r: rt, t: -(rt * self.t) }
    }

    /// `self ∘ other`: first `other`, then `self`.
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose { r: self.r * other.r, t: self.r * other.t + self.t }
    }

    /// True when every entry is finite and `r` is a proper rotation (RᵀR = I, det = +1)
    /// within `tol`.
    pub fn is_valid(&self, tol: f64) -> bool {
        let finite = self.r.iter().chain(self.t.iter()).all(|v| v.is_finite());
        finite
            && (self.r.transpose() * self.r - Matrix3::identity()).abs().max() <= tol
            && (self.r.determinant() - 1.0).abs() <= tol
    }

    /// Rotation angle (degrees) between two poses' rotations.
    pub fn rotation_error_deg(&self, other: &Pose) -> f64 {
        let d = self.r * other.r.transpose();
        let c = ((d.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        c.acos().to_degrees()
    }

    /// Re-orthonormalises `r` (nearest rotation), useful after reading rounded files.
    pub fn orthonormalized(&self) -> Pose {
        let rot = Rotation3::from_matrix(&self.r);
        Pose { r: *rot.matrix(), t: self.t }
    }
}

/// A row-major `width × height` z-depth map in metres; `0.0` marks missing depth.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl DepthMap {
    pub fn new(width: usize, height: usize) -> Self {
        DepthMap { width, height, data: vec![0.0; width * height] }
    }
    /// Depth (m) at column `u`, row `v`.
    pub fn get(&self, u: usize, v: usize) -> f32 {
        self.data[v * self.width + u]
    }
    /// True when the value is a usable depth (finite and > 0).
    pub fn is_valid_value(z: f32) -> bool {
        z.is_finite() && z > 0.0
    }
}

/// An 8-bit RGB image, row-major H×W×3.
#[derive(Debug, Clone, PartialEq)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Rgb8 {
    pub fn new(width: usize, height: usize) -> Self {
        Rgb8 { width, height, data: vec![0; width * height * 3] }
    }
    pub fn get(&self, u: usize, v: usize) -> [u8; 3] {
        let i = (v * self.width + u) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }
    pub fn put(&mut self, u: usize, v: usize, c: [u8; 3]) {
        let i = (v * self.width + u) * 3;
        self.data[i..i + 3].copy_from_slice(&c);
    }
}

/// A binary instance mask, row-major H×W (`true` = object pixel).
#[derive(Debug, Clone, PartialEq)]
pub struct Mask {
    pub width: usize,
    pub height: usize,
    pub data: Vec<bool>,
}

impl Mask {
    pub fn new(width: usize, height: usize) -> Self {
        Mask { width, height, data: vec![false; width * height] }
    }
    pub fn get(&self, u: usize, v: usize) -> bool {
        self.data[v * self.width + u]
    }
    /// Number of `true` pixels.
    pub fn count(&self) -> usize {
        self.data.iter().filter(|b| **b).count()
    }
    /// Tight box `(x, y, w, h)` of the `true` pixels, BOP style; `None` when empty.
    pub fn bbox(&self) -> Option<[i32; 4]> {
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0usize, 0usize);
        for v in 0..self.height {
            for u in 0..self.width {
                if self.data[v * self.width + u] {
                    x0 = x0.min(u);
                    y0 = y0.min(v);
                    x1 = x1.max(u);
                    y1 = y1.max(v);
                }
            }
        }
        (x0 != usize::MAX)
            .then(|| [x0 as i32, y0 as i32, (x1 - x0 + 1) as i32, (y1 - y0 + 1) as i32])
    }
}

/// A triangle mesh in metres (model frame). Optional per-vertex colours (sRGB 0–255),
/// normals and UVs (with `texture`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub faces: Vec<[u32; 3]>,
    pub colors: Option<Vec<[u8; 3]>>,
    pub normals: Option<Vec<[f32; 3]>>,
    pub uvs: Option<Vec<[f32; 2]>>,
    pub texture: Option<Rgb8>,
}

impl Mesh {
    /// Axis-aligned bounding box `(min, max)` of the vertices (m).
    pub fn bbox(&self) -> ([f32; 3], [f32; 3]) {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for v in &self.vertices {
            for k in 0..3 {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
        (lo, hi)
    }

    /// Maximum vertex-to-vertex distance (m), as BOP's `calc_pts_diameter`. O(n²).
    pub fn diameter(&self) -> f64 {
        points_diameter(&self.vertices)
    }
}

/// Maximum pairwise distance of a point set (m). O(n²); fine for a few thousand points.
pub fn points_diameter(pts: &[[f32; 3]]) -> f64 {
    let mut best = 0.0f64;
    for (i, a) in pts.iter().enumerate() {
        for b in &pts[i + 1..] {
            let d = (0..3).map(|k| ((a[k] - b[k]) as f64).powi(2)).sum::<f64>();
            if d > best {
                best = d;
            }
        }
    }
    best.sqrt()
}

/// Converts `[f32; 3]` to an f64 vector.
pub fn v3(p: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn k() -> Intrinsics {
        Intrinsics { fx: 572.4, fy: 573.6, cx: 325.3, cy: 242.0, width: 640, height: 480 }
    }

    #[test]
    fn scaled_intrinsics_keep_pixel_centre_convention() {
        let k = k();
        let s = k.scaled(0.25);
        let p = Vector3::new(0.05, -0.03, 0.8);
        let [u, v] = k.project(&p).unwrap();
        let [us, vs] = s.project(&p).unwrap();
        assert!(((u + 0.5) * 0.25 - 0.5 - us).abs() < 1e-9);
        assert!(((v + 0.5) * 0.25 - 0.5 - vs).abs() < 1e-9);
        assert_eq!((s.width, s.height), (160, 120));
    }

    #[test]
    fn diameter_of_unit_cube_corners() {
        let pts: Vec<[f32; 3]> = (0..8)
            .map(|i| [(i & 1) as f32, ((i >> 1) & 1) as f32, ((i >> 2) & 1) as f32])
            .collect();
        assert!((points_diameter(&pts) - 3f64.sqrt()).abs() < 1e-6);
    }

    proptest! {
        #[test]
        fn project_backproject_roundtrip(u in 0.0f64..640.0, v in 0.0f64..480.0, z in 0.1f64..5.0) {
            let k = k();
            let p = k.backproject(u, v, z);
            let [u2, v2] = k.project(&p).unwrap();
            prop_assert!((u - u2).abs() < 1e-9 && (v - v2).abs() < 1e-9);
        }

        #[test]
        fn inverse_composes_to_identity(ax in -3.0f64..3.0, ay in -3.0f64..3.0, az in -3.0f64..3.0,
                                        tx in -1.0f64..1.0, ty in -1.0f64..1.0, tz in 0.1f64..2.0) {
            let q = UnitQuaternion::from_euler_angles(ax, ay, az);
            let p = Pose::from_quat(&q, Vector3::new(tx, ty, tz));
            prop_assert!(p.is_valid(1e-9));
            let id = p.compose(&p.inverse());
            prop_assert!((id.r - Matrix3::identity()).abs().max() < 1e-12);
            prop_assert!(id.t.norm() < 1e-12);
        }
    }
}
