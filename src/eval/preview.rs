//! 8-bit colour previews of depth maps (DESIGN.md "Files"): a perceptual colour ramp (near = warm,
//! far = cool), black where depth is invalid.

use std::path::Path;

use image::{ImageBuffer, Rgb};

use crate::{Error, Result};

/// Colour ramp: dark red -> orange -> yellow -> green -> cyan -> blue -> dark blue (t in [0, 1]).
fn ramp(t: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 7] = [
        [0.50, 0.00, 0.00],
        [1.00, 0.45, 0.00],
        [1.00, 0.90, 0.10],
        [0.30, 0.85, 0.30],
        [0.10, 0.80, 0.90],
        [0.15, 0.35, 0.95],
        [0.10, 0.05, 0.45],
    ];
    let x = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    let mut c = [0u8; 3];
    for k in 0..3 {
        c[k] = ((STOPS[i][k] * (1.0 - f) + STOPS[i + 1][k] * f) * 255.0).round() as u8;
    }
    c
}

/// Writes a colour PNG of `depth` (metres) mapped over `[min_m, max_m]`.
pub fn save_depth_preview(path: &Path, depth: &[f32], width: u32, height: u32, min_m: f32, max_m: f32) -> Result<()> {
    if depth.len() != (width * height) as usize {
        return Err(Error::invalid("depth preview", format!("{} values for {width}x{height}", depth.len())));
    }
    let span = (max_m - min_m).max(1e-6);
    let mut img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::new(width, height);
    for (i, px) in img.pixels_mut().enumerate() {
        let d = depth[i];
        *px = if d.is_finite() && d > 0.0 { Rgb(ramp((d - min_m) / span)) } else { Rgb([0, 0, 0]) };
    }
    img.save(path).map_err(|e| Error::dataset(path, format!("cannot write PNG: {e}")))
}
