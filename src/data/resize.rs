//! Resizing to the network resolution (DESIGN.md): gray by an area filter, depth by the nearest valid
//! sample (never a blend of two surfaces), intrinsics scaled to match. This is the CPU reference of what
//! the GPU input kernel does.

use crate::data::dataset::Frame;
pub use crate::keyframe::resize::resize_gray_area;
use crate::keyframe::resize::{check_size, footprint};
use crate::keyframe::DepthImage;
use crate::Result;

/// Network input width (DESIGN.md).
pub const NETWORK_WIDTH: u32 = 256;
/// Network input height (DESIGN.md).
pub const NETWORK_HEIGHT: u32 = 192;

/// Nearest-valid-sample resize: each output pixel takes the valid input sample (depth > 0) closest to
/// its centre among the input pixels its footprint overlaps; 0 if none is valid.
pub fn resize_depth_nearest_valid(img: &DepthImage, width: u32, height: u32) -> Result<DepthImage> {
    img.validate()?;
    check_size("depth resize", width, height)?;
    let rx = img.width as f64 / width as f64;
    let ry = img.height as f64 / height as f64;
    let iw = img.width as usize;
    // Input index ranges per output column / row.
    let span = |o: u32, n_in: u32, n_out: u32| {
        let (first, w) = footprint(o, n_in, n_out);
        first..first + w.len() as u32
    };
    let xs: Vec<_> = (0..width).map(|x| span(x, img.width, width)).collect();
    let mut out = vec![0.0f32; width as usize * height as usize];
    for y in 0..height {
        let ys = span(y, img.height, height);
        let cy = (y as f64 + 0.5) * ry - 0.5;
        for x in 0..width {
            let cx = (x as f64 + 0.5) * rx - 0.5;
            let mut best = (f64::INFINITY, 0.0f32);
            for j in ys.clone() {
                for i in xs[x as usize].clone() {
                    let d = img.data[j as usize * iw + i as usize];
                    if d > 0.0 {
                        let dist = (i as f64 - cx).powi(2) + (j as f64 - cy).powi(2);
                        // Strict: ties keep the first in scan order, so the result is deterministic.
                        if dist < best.0 {
                            best = (dist, d);
                        }
                    }
                }
            }
            out[y as usize * width as usize + x as usize] = best.1;
        }
    }
    Ok(DepthImage { width, height, data: out })
}

/// A frame resized to `width` x `height` (gray: area, depth: nearest valid, intrinsics scaled).
pub fn resize_frame(frame: &Frame, width: u32, height: u32) -> Result<Frame> {
    if frame.gray.width == width && frame.gray.height == height {
        return Ok(frame.clone());
    }
    Ok(Frame {
        index: frame.index,
        timestamp: frame.timestamp,
        gray: resize_gray_area(&frame.gray, width, height)?,
        depth: resize_depth_nearest_valid(&frame.depth, width, height)?,
        pose: frame.pose,
        intrinsics: frame.intrinsics.scaled_to(width, height)?,
    })
}

/// A frame at the network resolution, 256x192.
pub fn to_network_resolution(frame: &Frame) -> Result<Frame> {
    resize_frame(frame, NETWORK_WIDTH, NETWORK_HEIGHT)
}
