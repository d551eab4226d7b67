//! The network input built on the GPU (kernel `wgsl/keyframe/network_input.wgsl`): a keyframe's gray
//! image and sparse points are uploaded once; the kernel resizes the gray image (area filter) and
//! splats the points (proximity, error proximity, validity) at the network resolution.
//! [`network_input_ref`] is the plain-Rust reference.

use crate::gpu::{with_constants, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

use super::{GrayImage, Observation};

const SRC: &str = include_str!("../../wgsl/keyframe/network_input.wgsl");

/// A keyframe's image and points on the device (uploaded once: two uploads).
pub struct KeyframeUpload {
    pub width: u32,
    pub height: u32,
    /// `[1, 1, height, width]` gray in [0, 1].
    pub gray: Tensor,
    /// `(u, v, depth_z, reprojection_error_px)` per point; at least one entry (a placeholder with
    /// depth 0 when there are no points).
    pub points: Tensor,
    pub num_points: u32,
}

impl KeyframeUpload {
    /// Validates and uploads. Points with invalid depth are an error here, not silently dropped.
    pub fn new(ctx: &GpuContext, gray: &GrayImage, observations: &[Observation]) -> Result<KeyframeUpload> {
        gray.validate()?;
        let mut packed = Vec::with_capacity(observations.len().max(1) * 4);
        for (i, o) in observations.iter().enumerate() {
            if !(o.depth_z.is_finite() && o.depth_z > 0.0) {
                return Err(Error::invalid(format!("observation {i}"), format!("depth {} must be finite and > 0", o.depth_z)));
            }
            if !(o.reprojection_error_px.is_finite() && o.reprojection_error_px >= 0.0) {
                return Err(Error::invalid(
                    format!("observation {i}"),
                    format!("reprojection error {} must be finite and >= 0", o.reprojection_error_px),
                ));
            }
            if !(o.u.is_finite() && o.v.is_finite()) {
                return Err(Error::invalid(format!("observation {i}"), format!("pixel ({}, {}) is not finite", o.u, o.v)));
            }
            packed.extend_from_slice(&[o.u, o.v, o.depth_z, o.reprojection_error_px]);
        }
        if observations.is_empty() {
            packed.extend_from_slice(&[-1.0, -1.0, 0.0, 0.0]);
        }
        Ok(KeyframeUpload {
            width: gray.width,
            height: gray.height,
            gray: Tensor::upload(ctx, Shape::new(1, 1, gray.height, gray.width), &gray.data)?,
            points: Tensor::upload(ctx, Shape::new(1, 1, 1, packed.len() as u32), &packed)?,
            num_points: observations.len() as u32,
        })
    }
}

/// Records the construction of the `[1, 4, H, W]` network input `output` from `kf`.
/// `avg_depth` is the proximity constant `a`, `reproj_avg_px` the error channel's `a_r`.
pub fn record_network_input(
    ctx: &GpuContext,
    rec: &mut Recorder,
    kf: &KeyframeUpload,
    avg_depth: f32,
    reproj_avg_px: f32,
    output: &Tensor,
) -> Result<()> {
    let s = output.shape;
    if s.n != 1 || s.c != 4 || !output.is_contiguous() {
        return Err(Error::invalid("network input", format!("output shape {s}, expected a contiguous [1, 4, H, W]")));
    }
    for (name, v) in [("average depth", avg_depth), ("reprojection-error constant", reproj_avg_px)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Error::invalid(name, format!("{v} must be finite and > 0")));
        }
    }
    let npoints = kf.num_points.max(1);
    let key = format!(
        "network_input_{}x{}_to_{}x{}_n{}_{:08x}_{:08x}",
        kf.width,
        kf.height,
        s.w,
        s.h,
        npoints,
        avg_depth.to_bits(),
        reproj_avg_px.to_bits()
    );
    let source = || {
        format!(
            "const AVG_DEPTH: f32 = {avg_depth:?}f;\nconst REPROJ_AVG: f32 = {reproj_avg_px:?}f;\n{}",
            with_constants(SRC, &[("SW", kf.width), ("SH", kf.height), ("W", s.w), ("H", s.h), ("NPOINTS", npoints)])
        )
    };
    let keys = Tensor::empty(ctx, Shape::new(1, 2, s.h, s.w));
    let buffers = [&kf.gray, &kf.points, &keys, output];
    let pixels = [s.w.div_ceil(16), s.h.div_ceil(16), 1];
    let per_point = [npoints.div_ceil(64), 1, 1];
    for (entry, groups) in
        [("gray_and_clear", pixels), ("closest_depth", per_point), ("lowest_index", per_point), ("write_sparse", pixels)]
    {
        let kernel = ctx.kernel_entry(&key, entry, source)?;
        rec.dispatch(&kernel, &buffers, groups)?;
    }
    Ok(())
}

/// Plain-Rust reference of [`record_network_input`]: `[4, height, width]` values.
pub fn network_input_ref(
    gray: &GrayImage,
    observations: &[Observation],
    width: u32,
    height: u32,
    avg_depth: f32,
    reproj_avg_px: f32,
) -> Result<Vec<f32>> {
    let resized = crate::data::resize::resize_gray_area(gray, width, height)?;
    let (w, h) = (width as usize, height as usize);
    let mut out = vec![0.0f32; 4 * w * h];
    out[..w * h].copy_from_slice(&resized.data);
    // Winner per pixel: smallest depth, then lowest index.
    let mut winner: Vec<Option<usize>> = vec![None; w * h];
    for (i, o) in observations.iter().enumerate() {
        // Same f32 arithmetic as the kernel, so that points on a pixel boundary land alike.
        let x = ((o.u + 0.5) * width as f32 / gray.width as f32).floor();
        let y = ((o.v + 0.5) * height as f32 / gray.height as f32).floor();
        if !(x >= 0.0 && x < width as f32 && y >= 0.0 && y < height as f32 && o.depth_z > 0.0 && o.depth_z.is_finite()) {
            continue;
        }
        let p = y as usize * w + x as usize;
        let better = match winner[p] {
            None => true,
            Some(j) => o.depth_z < observations[j].depth_z,
        };
        if better {
            winner[p] = Some(i);
        }
    }
    for (p, win) in winner.iter().enumerate() {
        if let Some(i) = *win {
            let o = &observations[i];
            out[w * h + p] = (avg_depth as f64 / (o.depth_z as f64 + avg_depth as f64)) as f32;
            out[2 * w * h + p] = (reproj_avg_px as f64 / (o.reprojection_error_px.max(0.0) as f64 + reproj_avg_px as f64)) as f32;
            out[3 * w * h + p] = 1.0;
        }
    }
    Ok(out)
}
