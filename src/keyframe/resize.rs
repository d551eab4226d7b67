//! Area-filter resize of gray images (the CPU reference of the GPU input kernel's gray path; the
//! mapper keeps its host copy of each keyframe at the network resolution with it).

use super::GrayImage;
use crate::{Error, Result};

/// For output pixel `o` of `n_out`, the input pixels `[first, last]` its footprint overlaps (in pixel-edge
/// coordinates the footprint is `[o, o+1] * n_in / n_out`), with the overlap lengths.
pub(crate) fn footprint(o: u32, n_in: u32, n_out: u32) -> (u32, Vec<f64>) {
    let ratio = n_in as f64 / n_out as f64;
    let a = o as f64 * ratio;
    let b = (o as f64 + 1.0) * ratio;
    let first = a.floor() as u32;
    let last = ((b.ceil() as u32).max(first + 1) - 1).min(n_in - 1);
    let weights = (first..=last).map(|i| (b.min(i as f64 + 1.0) - a.max(i as f64)).max(0.0)).collect();
    (first, weights)
}

pub(crate) fn check_size(what: &str, width: u32, height: u32) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::invalid(what, format!("target size must be > 0, got {width}x{height}")));
    }
    Ok(())
}

/// Area-filter resize (each output pixel is the overlap-weighted mean of the input pixels it covers).
pub fn resize_gray_area(img: &GrayImage, width: u32, height: u32) -> Result<GrayImage> {
    img.validate()?;
    check_size("gray resize", width, height)?;
    let xs: Vec<(u32, Vec<f64>)> = (0..width).map(|x| footprint(x, img.width, width)).collect();
    let ys: Vec<(u32, Vec<f64>)> = (0..height).map(|y| footprint(y, img.height, height)).collect();
    let iw = img.width as usize;
    // Horizontal pass into f64 rows, then vertical.
    let mut tmp = vec![0.0f64; width as usize * img.height as usize];
    for r in 0..img.height as usize {
        let row = &img.data[r * iw..(r + 1) * iw];
        for (x, (first, w)) in xs.iter().enumerate() {
            let (mut acc, mut sum) = (0.0, 0.0);
            for (k, wk) in w.iter().enumerate() {
                acc += wk * row[*first as usize + k] as f64;
                sum += wk;
            }
            tmp[r * width as usize + x] = acc / sum;
        }
    }
    let mut out = vec![0.0f32; width as usize * height as usize];
    for (y, (first, w)) in ys.iter().enumerate() {
        for x in 0..width as usize {
            let (mut acc, mut sum) = (0.0, 0.0);
            for (k, wk) in w.iter().enumerate() {
                acc += wk * tmp[(*first as usize + k) * width as usize + x];
                sum += wk;
            }
            out[y * width as usize + x] = ((acc / sum) as f32).clamp(0.0, 1.0);
        }
    }
    Ok(GrayImage { width, height, data: out })
}
