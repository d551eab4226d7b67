//! PNG reading and writing for gray and depth images.

use std::path::Path;

use image::{DynamicImage, ImageBuffer, Luma};

use crate::keyframe::{DepthImage, GrayImage};
use crate::{Error, Result};

/// Raw 16-bit value that 7-Scenes (and some exporters) write for "no measurement".
pub const DEPTH_INVALID_MAX: u16 = 65535;

/// TUM depth scale: metres = value / 5000 (DESIGN.md, "Files").
pub const TUM_DEPTH_SCALE: f64 = 5000.0;

fn decode(path: &Path) -> Result<DynamicImage> {
    if !path.is_file() {
        return Err(Error::dataset(path, "image file not found"));
    }
    let reader = image::ImageReader::open(path).map_err(|e| Error::io(path, e))?.with_guessed_format().map_err(|e| Error::io(path, e))?;
    reader.decode().map_err(|e| Error::dataset(path, format!("unreadable image: {e}")))
}

/// Width and height of an image file from its header (cheap; no pixel decoding).
pub fn image_size(path: &Path) -> Result<(u32, u32)> {
    if !path.is_file() {
        return Err(Error::dataset(path, "image file not found"));
    }
    image::image_dimensions(path).map_err(|e| Error::dataset(path, format!("unreadable image: {e}")))
}

/// BT.601 luma (as OpenCV's `cvtColor(..., RGB2GRAY)`, which ORB-SLAM uses), inputs and output in [0, 1].
pub fn luma(r: f32, g: f32, b: f32) -> f32 {
    (0.299 * r + 0.587 * g + 0.114 * b).clamp(0.0, 1.0)
}

/// Luma of interleaved 8-bit RGB(A) pixels with `channels` values each.
fn luma_of_8bit(raw: &[u8], channels: usize) -> Vec<f32> {
    raw.chunks_exact(channels).map(|p| luma(p[0] as f32 / 255.0, p[1] as f32 / 255.0, p[2] as f32 / 255.0)).collect()
}

/// Loads a gray image in [0, 1]: 8- or 16-bit gray as is, colour (the TUM `rgb/` originals) converted to
/// luma; alpha is ignored.
pub fn load_gray(path: &Path) -> Result<GrayImage> {
    let img = decode(path)?;
    let (w, h) = (img.width(), img.height());
    let data: Vec<f32> = match &img {
        DynamicImage::ImageLuma8(b) => b.as_raw().iter().map(|v| *v as f32 / 255.0).collect(),
        DynamicImage::ImageLuma16(b) => b.as_raw().iter().map(|v| *v as f32 / 65535.0).collect(),
        DynamicImage::ImageLumaA8(b) => b.as_raw().chunks_exact(2).map(|p| p[0] as f32 / 255.0).collect(),
        DynamicImage::ImageRgb8(b) => luma_of_8bit(b.as_raw(), 3),
        DynamicImage::ImageRgba8(b) => luma_of_8bit(b.as_raw(), 4),
        other => other.to_rgb32f().as_raw().chunks_exact(3).map(|p| luma(p[0], p[1], p[2])).collect(),
    };
    Ok(GrayImage { width: w, height: h, data })
}

/// Loads a 16-bit depth PNG: metres = value / `depth_scale`; 0 and 65535 mean no measurement.
pub fn load_depth(path: &Path, depth_scale: f64) -> Result<DepthImage> {
    if !(depth_scale.is_finite() && depth_scale > 0.0) {
        return Err(Error::invalid("depth scale", format!("must be finite and > 0, got {depth_scale}")));
    }
    let img = decode(path)?;
    let (w, h) = (img.width(), img.height());
    let raw = match img {
        DynamicImage::ImageLuma16(b) => b.into_raw(),
        other => return Err(Error::dataset(path, format!("depth PNG must be 16-bit single channel, got {:?}", other.color()))),
    };
    let inv = 1.0 / depth_scale;
    let data = raw.iter().map(|v| if *v == 0 || *v == DEPTH_INVALID_MAX { 0.0 } else { (*v as f64 * inv) as f32 }).collect();
    Ok(DepthImage { width: w, height: h, data })
}

/// Writes an 8-bit gray PNG (values clamped to [0, 1]).
pub fn save_gray_png(path: &Path, img: &GrayImage) -> Result<()> {
    let buf: ImageBuffer<Luma<u8>, Vec<u8>> =
        ImageBuffer::from_raw(img.width, img.height, img.data.iter().map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect())
            .ok_or_else(|| Error::invalid("gray image", "data length does not match its size"))?;
    buf.save(path).map_err(|e| Error::dataset(path, format!("cannot write PNG: {e}")))
}

/// Writes a 16-bit depth PNG with `value = round(metres * depth_scale)` (0 = no measurement; depths
/// beyond the 16-bit range are written as 0 rather than clipped to a wrong value).
pub fn save_depth_png(path: &Path, img: &DepthImage, depth_scale: f64) -> Result<()> {
    let buf: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(
        img.width,
        img.height,
        img.data
            .iter()
            .map(|d| {
                let v = (*d as f64 * depth_scale).round();
                if d.is_finite() && v > 0.0 && v < DEPTH_INVALID_MAX as f64 {
                    v as u16
                } else {
                    0
                }
            })
            .collect(),
    )
    .ok_or_else(|| Error::invalid("depth image", "data length does not match its size"))?;
    buf.save(path).map_err(|e| Error::dataset(path, format!("cannot write PNG: {e}")))
}
