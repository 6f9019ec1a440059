//! A CPU z-buffer triangle rasterizer producing exact RGB-D + instance images.
//!
//! Conventions (see `dks-geom`): OpenCV camera frame (x right, y down, z forward),
//! metres, pixel `(u, v)` (column, row) is sampled at its centre, the integer point
//! `(u, v)` of the image plane, with `u = fx·x/z + cx` and no half-pixel offset.
//!
//! - **Coverage**: a pixel centre is covered when it lies strictly inside the
//!   projected triangle; centres exactly on an edge are resolved by a consistent tie
//!   rule (top-left style: for an edge shared by two triangles exactly one of them
//!   draws it). Edge functions are evaluated in a canonical vertex order, so the value
//!   computed for a shared edge is bit-exactly negated in the two triangles: no cracks
//!   and no double hits.
//! - **Back faces** are rasterized (the z-buffer resolves them) unless
//!   [`RenderOptions::cull_backfaces`] is on, or, per instance,
//!   [`RenderOptions::cull_instances`] is set for a mesh where
//!   [`is_closed_outward`] holds: there culling by the projected winding is exact
//!   (same silhouette, same visible surface) and halves the triangles set up.
//! - **Near plane**: triangles with any vertex at `z ≤ near` are skipped (no
//!   clipping); keep the objects farther than `near` (default 0.05 m).
//! - **Depth** is metric z-depth (not ray length), interpolated perspective-correctly
//!   (1/z is linear in screen space), hence exact for planar triangles up to rounding.
//!   `0` = nothing. Depth and instance ids are always sampled at the pixel centres,
//!   also when the colour is supersampled.
//! - **Colour**: albedo = per-vertex colour (sRGB bytes, default grey 180) × the UV
//!   texture (bilinear, wrapping, OBJ convention: origin bottom-left, texel row
//!   `(1 − v)·H`), all attributes interpolated perspective-correctly; shaded by
//!   Lambert: `ambient + Σ_lights colour·intensity·max(0, n·l)` with the interpolated
//!   vertex normals (rotated into the camera frame) when the mesh has them and
//!   [`RenderOptions::smooth_shading`] is on, else the face normal; normals are turned
//!   towards the camera. Lights: one directional light plus an optional point light
//!   (inverse-square fall-off, distance in m).
//! - **Anti-aliasing**: with [`RenderOptions::supersample`] `s > 1` the colour of
//!   *edge pixels* (an id or depth discontinuity in their 8-neighbourhood) is the box
//!   filter of `s × s` sub-samples rendered at `s×` resolution (intrinsics scaled with
//!   `(c + 0.5)·s − 0.5`, so sub-pixel centres are uniformly spread over each pixel);
//!   triangles away from every edge pixel are skipped in that pass. Other pixels keep
//!   the colour shaded at their centre, as with MSAA. Depth and ids always come from
//!   the exact pass at the pixel centres.
//! - **Deferred shading**: the rasterizer only resolves visibility (depth, id and,
//!   per pixel, the instance and face that won the depth test); colour is computed
//!   afterwards once per pixel (or sub-sample) from that triangle, with the
//!   barycentrics the depth test computed (kept per pixel), so hidden surfaces and
//!   overdrawn plane pixels are never shaded and no triangle is set up twice. Each triangle row is clipped to the span its edge functions allow (plus
//!   one pixel of margin) before the exact per-pixel test.
//! - **Background**: an optional ground plane (checker + noise, or a tiled image),
//!   intersected analytically per pixel (exact depth); rays that miss it or hit it
//!   beyond `max_depth` get depth 0 and the [`Backdrop`] colour.

mod background;
mod culling;
mod masks;
mod pipeline;
mod rasterize;
mod sampling;
mod shading;
mod target;

pub use culling::is_closed_outward;

use dks_geom::DepthMap;
use dks_geom::{Intrinsics, Mask, Mesh, Pose, Rgb8};
use nalgebra::Vector3;

use masks::{full_mask_in, projected_window};
use pipeline::render_impl;

/// One object to draw: a mesh (model frame, m), its model→camera pose and a non-zero
/// id written to [`RenderOutput::instance`].
#[derive(Debug, Clone, Copy)]
pub struct RenderInstance<'a> {
    pub mesh: &'a Mesh,
    pub pose: Pose,
    /// Must be ≥ 1 (0 is the background).
    pub instance_id: u16,
}

/// One directional light plus the ambient term (camera frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Unit direction from the surface *towards* the light, camera frame.
    pub dir_cam: Vector3<f64>,
    /// Ambient factor (0–1), white.
    pub ambient: f64,
    /// Diffuse factor (0–1) of the directional light.
    pub diffuse: f64,
    /// RGB colour of the directional light (multiplies `diffuse`; 1 = white).
    pub color: [f64; 3],
    /// Blinn-Phong specular strength of the directional light on objects (0–255 units
    /// added at full highlight, tinted by `color`; 0 = matte). Not applied to the plane.
    pub specular: f64,
    /// Blinn-Phong exponent (larger = smaller, sharper highlights).
    pub shininess: f64,
}

impl Default for Light {
    fn default() -> Self {
        Light {
            dir_cam: Vector3::new(0.3, -0.5, -0.8).normalize(),
            ambient: 0.35,
            diffuse: 0.65,
            color: [1.0; 3],
            specular: 0.0,
            shininess: 32.0,
        }
    }
}

/// A point light (camera frame): contributes `intensity·color·max(0, n·l) / d²`
/// with `d` the distance in metres (clamped to ≥ 0.1 m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointLight {
    /// Position, camera frame (m).
    pub pos_cam: Vector3<f64>,
    /// Intensity at 1 m.
    pub intensity: f64,
    /// RGB colour (1 = white).
    pub color: [f64; 3],
}

/// How the ground plane is coloured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PlaneTexture<'a> {
    /// A checker of cells `cell_m` (m) in world xy, colours `color_a` / `color_b`.
    Checker { color_a: [u8; 3], color_b: [u8; 3], cell_m: f64 },
    /// An image tiled over world xy, one copy per `tile_m × tile_m` square (m),
    /// bilinear, image row 0 at the +y side of a tile.
    Image { image: &'a Rgb8, tile_m: f64 },
    /// Three octaves of value noise in world xy (features of about `cell_m`, m)
    /// blending `color_a` and `color_b`: mottled surfaces such as laminate, granite or
    /// carpet; with close colours, a nearly plain table.
    Noise { color_a: [u8; 3], color_b: [u8; 3], cell_m: f64, seed: u32 },
    /// Wood-like grain: bands of period `period_m` (m) across direction `angle` (rad,
    /// world xy), warped by value noise, blending `color_a` and `color_b`.
    Stripes { color_a: [u8; 3], color_b: [u8; 3], period_m: f64, angle: f64, seed: u32 },
}

/// A textured ground plane `z = 0` of a world frame, with the [`PlaneTexture`]
/// modulated by a random brightness per small square tile of side `noise_cell_m`
/// (m), of relative amplitude `noise_amp`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GroundPlane<'a> {
    /// World→camera transform (m).
    pub world_to_cam: Pose,
    /// Plane points farther than this z-depth (m) are left empty (depth 0).
    pub max_depth: f64,
    pub texture: PlaneTexture<'a>,
    pub noise_amp: f64,
    pub noise_cell_m: f64,
    /// Seed of the noise pattern.
    pub noise_seed: u32,
}

impl<'a> GroundPlane<'a> {
    /// A checker plane (the original constructor's fields).
    pub fn checker(
        world_to_cam: Pose,
        max_depth: f64,
        color_a: [u8; 3],
        color_b: [u8; 3],
        cell_m: f64,
        noise_amp: f64,
        noise_cell_m: f64,
        noise_seed: u32,
    ) -> Self {
        GroundPlane {
            world_to_cam,
            max_depth,
            texture: PlaneTexture::Checker { color_a, color_b, cell_m },
            noise_amp,
            noise_cell_m,
            noise_seed,
        }
    }
}

/// Colour of pixels where nothing (no object, no plane) is drawn; depth stays 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Backdrop<'a> {
    /// One colour.
    Flat([u8; 3]),
    /// Value noise of two octaves, features of about `cell_px` pixels, blending
    /// `color_a` and `color_b`.
    Noise { color_a: [u8; 3], color_b: [u8; 3], cell_px: f64, seed: u32 },
    /// An image stretched over the whole frame (bilinear).
    Image(&'a Rgb8),
}

/// Rendering options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderOptions<'a> {
    /// Triangles with any vertex at `z ≤ near` (m) are skipped. Default 0.05 m.
    pub near: f64,
    /// Skip triangles facing away from the camera (valid for closed meshes with
    /// outward faces). Default true.
    pub cull_backfaces: bool,
    /// Per instance (index into the instance slice): skip its back faces even when
    /// `cull_backfaces` is off. Set it only for meshes where [`is_closed_outward`]
    /// holds, for which culling is exact; missing entries count as `false`. The test
    /// is the sign of the projected area (back face: the corners appear clockwise in
    /// the image, with v down), the quantity that decides coverage. Default empty.
    pub cull_instances: &'a [bool],
    pub light: Light,
    /// Optional point light. Default none.
    pub point_light: Option<PointLight>,
    /// Interpolate vertex normals when the mesh has them. Default true.
    pub smooth_shading: bool,
    /// Colour supersampling factor per axis for edge pixels (1 = off). Default 1.
    pub supersample: u32,
    /// Optional ground plane drawn behind everything (its own depth test applies).
    pub background: Option<GroundPlane<'a>>,
    /// Colour of pixels where nothing is drawn. Default black.
    pub backdrop: Backdrop<'a>,
    /// Kept for compatibility: the colour of empty pixels when `backdrop` is
    /// `Flat` — `backdrop` wins when both are set to different colours.
    pub empty_rgb: [u8; 3],
}

impl Default for RenderOptions<'_> {
    fn default() -> Self {
        RenderOptions {
            near: 0.05,
            cull_backfaces: true,
            cull_instances: &[],
            light: Light::default(),
            point_light: None,
            smooth_shading: true,
            supersample: 1,
            background: None,
            backdrop: Backdrop::Flat([0, 0, 0]),
            empty_rgb: [0, 0, 0],
        }
    }
}

/// The rendered images, all `k.width × k.height`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOutput {
    pub rgb: Rgb8,
    /// Metric z-depth (m); 0 where nothing was drawn.
    pub depth: DepthMap,
    /// Per pixel: 0 = background or nothing, else the `instance_id` drawn there.
    pub instance: Vec<u16>,
}

/// The full (unoccluded) silhouette of one instance rendered alone.
#[derive(Debug, Clone, PartialEq)]
pub struct FullMask {
    /// In-image part of the silhouette (`k.width × k.height`).
    pub mask: Mask,
    /// Silhouette pixels on a canvas three times the image size in each direction
    /// (image in the middle), so truncated parts count too (as bop_toolkit's
    /// `px_count_all`).
    pub px_count_all: u64,
    /// Untruncated box `[x, y, w, h]` in image pixel coordinates (may extend outside
    /// the image), bop_toolkit style (`w = x_max − x_min`, no +1); `None` when empty.
    pub bbox: Option<[i32; 4]>,
}

/// Renders the instances (and the optional ground plane) into `k.width × k.height`
/// images. Instances with `instance_id == 0` are drawn but indistinguishable from the
/// background in [`RenderOutput::instance`].
pub fn render(k: &Intrinsics, instances: &[RenderInstance], opts: &RenderOptions) -> RenderOutput {
    render_impl(k, instances, opts, None).0
}

/// [`render`] and [`render_full_masks`] in one go, with identical results: the full
/// silhouettes of instances whose projection lies inside the image are taken from the
/// coverage of the main pass (no extra rasterization); only truncated instances are
/// rendered again on the 3W × 3H canvas.
pub fn render_with_full_masks(
    k: &Intrinsics,
    instances: &[RenderInstance],
    opts: &RenderOptions,
) -> (RenderOutput, Vec<FullMask>) {
    let (out, masks) = render_impl(k, instances, opts, Some(instances.len()));
    (out, masks.unwrap_or_default())
}

/// As [`render_with_full_masks`], with full masks for the first `n_masked` instances
/// only (the others, e.g. distractors, are drawn and occlude but get no mask).
pub fn render_with_full_masks_of(
    k: &Intrinsics,
    instances: &[RenderInstance],
    n_masked: usize,
    opts: &RenderOptions,
) -> (RenderOutput, Vec<FullMask>) {
    let (out, masks) = render_impl(k, instances, opts, Some(n_masked.min(instances.len())));
    (out, masks.unwrap_or_default())
}

/// Full (unoccluded) silhouettes: each instance rendered alone, without the ground
/// plane and without shading, on a window of the 3W × 3H canvas (image in the middle)
/// that covers its projection. Same coverage rule as [`render`].
pub fn render_full_masks(
    k: &Intrinsics,
    instances: &[RenderInstance],
    opts: &RenderOptions,
) -> Vec<FullMask> {
    instances
        .iter()
        .enumerate()
        .map(|(ii, inst)| {
            let cull = opts.cull_instances.get(ii).copied().unwrap_or(false);
            full_mask_in(k, inst, cull, opts, projected_window(k, inst, opts))
        })
        .collect()
}

#[cfg(test)]
mod tests;
