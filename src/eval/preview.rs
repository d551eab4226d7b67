//! 8-bit colour previews of depth maps (DESIGN.md "Files"): a perceptual colour ramp (near = warm,
//! far = cool), black where depth is invalid.

use std::path::Path;

use image::{ImageBuffer, Rgb};

use crate::{Error, Result};

/// Colour ramp: dark red -> orange -> yellow -> green -> cyan -> blue -> dark blue (t in [0, 1]).
pub(crate) fn ramp(t: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 7] =
        [[0.50, 0.00, 0.00], [1.00, 0.45, 0.00], [1.00, 0.90, 0.10], [0.30, 0.85, 0.30], [0.10, 0.80, 0.90], [0.15, 0.35, 0.95], [0.10, 0.05, 0.45]];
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

/// One frame's panels for [`save_comparison`] (all `width * height`, row-major).
pub struct Comparison<'a> {
    pub width: u32,
    pub height: u32,
    pub gray: &'a [f32],
    /// Sparse points (pixel, depth).
    pub points: &'a [(f32, f32, f32)],
    pub prediction: &'a [f32],
    /// The network's uncertainty in metres.
    pub uncertainty: &'a [f32],
    pub ground_truth: &'a [f32],
}

/// Writes a side-by-side PNG: input gray with the sparse points (coloured by depth), prediction,
/// uncertainty, ground truth (depth panels over `[min_m, max_m]`), and |prediction - ground truth|
/// (black where there is no ground truth), with colour bars under the depth panels (0.3-4 m style:
/// `min_m`..`max_m`), under uncertainty and error (0..`max_err_m`).
pub fn save_comparison(path: &Path, c: &Comparison, min_m: f32, max_m: f32, max_err_m: f32) -> Result<()> {
    let (w, h) = (c.width as usize, c.height as usize);
    let n = w * h;
    if [c.gray.len(), c.prediction.len(), c.uncertainty.len(), c.ground_truth.len()].iter().any(|&l| l != n) {
        return Err(Error::invalid("comparison preview", format!("panels must hold {w}x{h} values")));
    }
    const BAR: usize = 10;
    let gap = 4;
    let panels = 5;
    let (iw, ih) = (panels * w + (panels - 1) * gap, h + gap + BAR);
    let mut img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_pixel(iw as u32, ih as u32, Rgb([255, 255, 255]));
    let span = (max_m - min_m).max(1e-6);
    let depth_colour = |d: f32| if d.is_finite() && d > 0.0 { Rgb(ramp((d - min_m) / span)) } else { Rgb([0, 0, 0]) };
    let err_colour = |e: f32| if e.is_finite() && e >= 0.0 { Rgb(ramp(e / max_err_m.max(1e-6))) } else { Rgb([0, 0, 0]) };
    let mut put = |panel: usize, x: usize, y: usize, px: Rgb<u8>| img.put_pixel((panel * (w + gap) + x) as u32, y as u32, px);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let g = (c.gray[i].clamp(0.0, 1.0) * 255.0) as u8;
            put(0, x, y, Rgb([g, g, g]));
            put(1, x, y, depth_colour(c.prediction[i]));
            put(2, x, y, err_colour(c.uncertainty[i]));
            put(3, x, y, depth_colour(c.ground_truth[i]));
            let gt = c.ground_truth[i];
            put(4, x, y, if gt > 0.0 { err_colour((c.prediction[i] - gt).abs()) } else { Rgb([0, 0, 0]) });
        }
    }
    for &(u, v, d) in c.points {
        let (x, y) = (u.round() as i64, v.round() as i64);
        for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
            let (px, py) = (x + dx, y + dy);
            if px >= 0 && py >= 0 && (px as usize) < w && (py as usize) < h {
                put(0, px as usize, py as usize, depth_colour(d));
            }
        }
    }
    // Colour bars: depth under panels 0, 1 and 3; uncertainty and error scale under 2 and 4.
    for panel in 0..panels {
        for x in 0..w {
            let t = x as f32 / (w - 1).max(1) as f32;
            let px = if panel == 2 || panel == 4 { err_colour(t * max_err_m) } else { depth_colour(min_m + t * span) };
            for y in h + gap..h + gap + BAR {
                put(panel, x, y, px);
            }
        }
    }
    img.save(path).map_err(|e| Error::dataset(path, format!("cannot write PNG: {e}")))
}
