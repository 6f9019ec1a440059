//! RGB, depth and mask images (PNG; RGB also JPEG). All images are row-major H×W.

use std::io::Cursor;
use std::path::Path;

use dks_geom::{DepthMap, Mask, Rgb8};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{DynamicImage, ExtendedColorType, ImageEncoder};

use crate::{atomic_write, read_bytes, IoError, Result};

/// Millimetres per metre.
const MM_PER_M: f64 = 1000.0;

/// Decodes any supported image, format guessed from the content.
fn decode(path: &Path) -> Result<DynamicImage> {
    let bytes = read_bytes(path)?;
    if bytes.is_empty() {
        return Err(IoError::parse(path, "cannot decode image: file is empty"));
    }
    let reader = image::ImageReader::new(Cursor::new(&bytes))
        .with_guessed_format()
        .map_err(|e| IoError::io(path, e))?;
    if reader.format().is_none() {
        return Err(IoError::parse(path, "cannot decode image: unknown or corrupt image format"));
    }
    reader.decode().map_err(|e| IoError::parse(path, format!("cannot decode image: {e}")))
}

fn color_name(img: &DynamicImage) -> String {
    format!("{:?}", img.color())
}

fn dims(path: &Path, w: usize, h: usize, len: usize, channels: usize) -> Result<(u32, u32)> {
    let wu = u32::try_from(w).map_err(|_| IoError::invalid(path, "image width too large"))?;
    let hu = u32::try_from(h).map_err(|_| IoError::invalid(path, "image height too large"))?;
    if w == 0 || h == 0 || w.checked_mul(h).and_then(|n| n.checked_mul(channels)) != Some(len) {
        return Err(IoError::invalid(
            path,
            format!("image size mismatch: {w}×{h}×{channels} does not match {len} values"),
        ));
    }
    Ok((wu, hu))
}

/// PNG encoder settings: deflate level and row filter (`None` = the `image` crate's
/// defaults, which [`write_rgb_png`], [`write_depth_png`] and [`write_mask_png`] use).
pub(crate) type PngSettings = Option<(CompressionType, FilterType)>;

/// Encodes `bytes` (row-major, 16-bit samples in native byte order) as a `w × h` PNG.
fn encode_png(
    path: &Path,
    bytes: &[u8],
    (w, h): (u32, u32),
    ct: ExtendedColorType,
    settings: PngSettings,
) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(bytes.len() / 2 + 1024);
    let enc = match settings {
        None => PngEncoder::new(&mut out),
        Some((c, f)) => PngEncoder::new_with_quality(&mut out, c, f),
    };
    enc.write_image(bytes, w, h, ct)
        .map_err(|e| IoError::invalid(path, format!("cannot encode PNG: {e}")))?;
    Ok(out)
}

/// Reads an 8-bit colour image (PNG or JPEG, detected from the content) as RGB,
/// row-major H×W×3. Gray, gray+alpha and RGBA inputs are converted (alpha dropped);
/// 16-bit or float images are rejected.
pub fn read_rgb(path: &Path) -> Result<Rgb8> {
    let img = decode(path)?;
    let rgb = match img {
        DynamicImage::ImageRgb8(b) => b,
        DynamicImage::ImageLuma8(_)
        | DynamicImage::ImageLumaA8(_)
        | DynamicImage::ImageRgba8(_) => img.to_rgb8(),
        other => {
            return Err(IoError::invalid(
                path,
                format!("expected an 8-bit colour image, found {}", color_name(&other)),
            ))
        }
    };
    Ok(Rgb8 { width: rgb.width() as usize, height: rgb.height() as usize, data: rgb.into_raw() })
}

/// Writes an RGB image (row-major H×W×3) as an 8-bit PNG, atomically.
pub fn write_rgb_png(path: &Path, img: &Rgb8) -> Result<()> {
    atomic_write(path, &rgb_png_bytes(path, img, None)?)
}

/// The PNG file bytes of [`write_rgb_png`] with encoder `settings` (`path` only
/// names the file in errors).
pub(crate) fn rgb_png_bytes(path: &Path, img: &Rgb8, settings: PngSettings) -> Result<Vec<u8>> {
    let wh = dims(path, img.width, img.height, img.data.len(), 3)?;
    encode_png(path, &img.data, wh, ExtendedColorType::Rgb8, settings)
}

/// Reads a 16-bit single-channel depth PNG where `value · depth_scale` is
/// millimetres, and returns z-depth in metres (0 = missing). 8-bit, colour or
/// multi-channel images are rejected.
pub fn read_depth(path: &Path, depth_scale: f64) -> Result<DepthMap> {
    if !(depth_scale.is_finite() && depth_scale > 0.0) {
        return Err(IoError::invalid(path, format!("depth_scale is {depth_scale}, expected > 0")));
    }
    let img = decode(path)?;
    let DynamicImage::ImageLuma16(buf) = img else {
        return Err(IoError::invalid(
            path,
            format!("depth must be a 16-bit single-channel PNG, found {}", color_name(&img)),
        ));
    };
    let s = depth_scale / MM_PER_M;
    let data = buf.as_raw().iter().map(|&v| (v as f64 * s) as f32).collect();
    Ok(DepthMap { width: buf.width() as usize, height: buf.height() as usize, data })
}

/// Writes depth (metres, row-major H×W) as a 16-bit PNG of
/// `round(1000 · z / depth_scale)`, atomically. NaN, zero and negative values become
/// 0 (missing); a value that does not fit in 16 bits (including +∞) is an error.
pub fn write_depth_png(path: &Path, depth: &DepthMap, depth_scale: f64) -> Result<()> {
    atomic_write(path, &depth_png_bytes(path, depth, depth_scale, None)?)
}

/// The PNG file bytes of [`write_depth_png`] with encoder `settings`.
pub(crate) fn depth_png_bytes(
    path: &Path,
    depth: &DepthMap,
    depth_scale: f64,
    settings: PngSettings,
) -> Result<Vec<u8>> {
    if !(depth_scale.is_finite() && depth_scale > 0.0) {
        return Err(IoError::invalid(path, format!("depth_scale is {depth_scale}, expected > 0")));
    }
    let wh = dims(path, depth.width, depth.height, depth.data.len(), 1)?;
    let mut out = Vec::with_capacity(depth.data.len() * 2);
    for (i, &z) in depth.data.iter().enumerate() {
        if z.is_nan() || z <= 0.0 {
            out.extend_from_slice(&0u16.to_ne_bytes());
            continue;
        }
        let q = (z as f64 * MM_PER_M / depth_scale).round();
        if q > u16::MAX as f64 {
            return Err(IoError::invalid(
                path,
                format!(
                    "depth {z} m at pixel ({}, {}) is out of the 16-bit range for depth_scale {depth_scale}",
                    i % depth.width,
                    i / depth.width
                ),
            ));
        }
        out.extend_from_slice(&(q as u16).to_ne_bytes());
    }
    encode_png(path, &out, wh, ExtendedColorType::L16, settings)
}

/// Reads an 8-bit single-channel mask PNG; values > 127 are object (`true`).
pub fn read_mask(path: &Path) -> Result<Mask> {
    let img = decode(path)?;
    let DynamicImage::ImageLuma8(buf) = img else {
        return Err(IoError::invalid(
            path,
            format!("mask must be an 8-bit single-channel image, found {}", color_name(&img)),
        ));
    };
    let data = buf.as_raw().iter().map(|&v| v > 127).collect();
    Ok(Mask { width: buf.width() as usize, height: buf.height() as usize, data })
}

/// Writes a mask (row-major H×W) as an 8-bit gray PNG, 255 = object, 0 = background.
pub fn write_mask_png(path: &Path, mask: &Mask) -> Result<()> {
    atomic_write(path, &mask_png_bytes(path, mask, None)?)
}

/// The PNG file bytes of [`write_mask_png`] with encoder `settings`.
pub(crate) fn mask_png_bytes(path: &Path, mask: &Mask, settings: PngSettings) -> Result<Vec<u8>> {
    let wh = dims(path, mask.width, mask.height, mask.data.len(), 1)?;
    let px: Vec<u8> = mask.data.iter().map(|&b| if b { 255 } else { 0 }).collect();
    encode_png(path, &px, wh, ExtendedColorType::L8, settings)
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{ImageBuffer, ImageFormat, Luma, Rgb};

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("rgbd-io-img-unit-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d.join(name)
    }

    #[test]
    fn depth_quantises_to_depth_scale_and_zeroes_invalid() {
        let p = tmp("d.png");
        let mut d = DepthMap::new(3, 2);
        d.data = vec![0.0, 1.23456, f32::NAN, -0.5, 6.5535, 0.00004];
        write_depth_png(&p, &d, 0.1).unwrap();
        let back = read_depth(&p, 0.1).unwrap();
        assert_eq!((back.width, back.height), (3, 2));
        // 1.23456 m = 12345.6 units of 0.1 mm → 12346 → 1.2346 m.
        assert!((back.data[1] - 1.2346).abs() < 1e-6);
        assert_eq!(back.data[2], 0.0);
        assert_eq!(back.data[3], 0.0);
        assert!((back.data[4] - 6.5535).abs() < 1e-6, "u16::MAX fits");
        assert!((back.data[5] - 0.0).abs() < 1e-9, "0.04 mm rounds to 0 units");
        // Reading with another scale scales linearly (value · scale = mm).
        let b1 = read_depth(&p, 1.0).unwrap();
        assert!((b1.data[1] - 12.346).abs() < 1e-4);
        d.data[0] = 6.55356;
        assert!(write_depth_png(&p, &d, 0.1).is_err());
        std::fs::remove_file(&p).unwrap();
    }

    #[test]
    fn gray_and_rgba_pngs_read_as_rgb() {
        let p = tmp("rgba.png");
        let buf: ImageBuffer<image::Rgba<u8>, Vec<u8>> =
            ImageBuffer::from_raw(2, 1, vec![10, 20, 30, 0, 40, 50, 60, 255]).unwrap();
        buf.save_with_format(&p, ImageFormat::Png).unwrap();
        assert_eq!(read_rgb(&p).unwrap().data, vec![10, 20, 30, 40, 50, 60]);
        let g: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::from_raw(2, 1, vec![7, 200]).unwrap();
        g.save_with_format(&p, ImageFormat::Png).unwrap();
        assert_eq!(read_rgb(&p).unwrap().data, vec![7, 7, 7, 200, 200, 200]);
        // The same 8-bit gray PNG as a mask: threshold at 128.
        assert_eq!(read_mask(&p).unwrap().data, vec![false, true]);
        std::fs::remove_file(&p).unwrap();
    }

    #[test]
    fn jpeg_is_detected_by_content() {
        let p = tmp("photo_with_png_name.png");
        let mut img = ImageBuffer::<Rgb<u8>, Vec<u8>>::new(16, 16);
        img.pixels_mut().for_each(|px| *px = Rgb([200, 100, 50]));
        img.save_with_format(&p, ImageFormat::Jpeg).unwrap();
        let back = read_rgb(&p).unwrap();
        assert_eq!((back.width, back.height), (16, 16));
        assert!(back
            .data
            .chunks(3)
            .all(|c| (c[0] as i32 - 200).abs() < 8 && (c[2] as i32 - 50).abs() < 8));
        std::fs::remove_file(&p).unwrap();
    }
}
