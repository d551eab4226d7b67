//! The network input built on the GPU (kernel `wgsl/keyframe/network_input.wgsl`): a keyframe's gray
//! image and sparse points are uploaded once; the kernel resizes the gray image (area filter) and
//! splats the points (proximity, error proximity, validity) at the network resolution.
//! [`network_input_ref`] is the plain-Rust reference.
//!
//! Networks with a 5-channel input (architecture v2) also get the *interpolation* channel: the
//! piecewise-linear fill, in inverse depth, of the splatted points over their Delaunay triangulation
//! (nearest point outside the hull), or its edge-aware form guided by the gray image at the input
//! size ([`InputFill`]), as proximity. It is the one host step of the input: the points are few
//! (~1000), the triangulation is Bowyer-Watson with exact predicates, and the rasterised
//! fill is uploaded with the image ([`interp_fill_depth`], 6-14 ms per keyframe on 2 cores:
//! benches/RESULTS.md, "session 17").

use super::fill::{edge_aware_fill, linear_fill, InputFill, SparsePoint};
use crate::gpu::{with_constants, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

use super::{GrayImage, Observation};

const SRC: &str = include_str!("../../wgsl/keyframe/network_input.wgsl");

/// A keyframe's image, points and interpolation fill on the device (uploaded once: three uploads).
pub struct KeyframeUpload {
    /// Source image size.
    pub width: u32,
    pub height: u32,
    /// Network input size the fill was made for.
    pub input_width: u32,
    pub input_height: u32,
    /// `[1, 1, height, width]` gray in [0, 1].
    pub gray: Tensor,
    /// `(u, v, depth_z, reprojection_error_px)` per point; at least one entry (a placeholder with
    /// depth 0 when there are no points).
    pub points: Tensor,
    pub num_points: u32,
    /// `[1, 1, input_height, input_width]` interpolated depth (m) of the splatted points, 0 where
    /// there are none at all ([`interp_fill_depth`]).
    pub fill: Tensor,
}

impl KeyframeUpload {
    /// Validates and uploads, for a network input of `input_width x input_height` whose
    /// interpolation channel is `fill`. Points with invalid depth are an error here, not silently
    /// dropped.
    pub fn new(
        ctx: &GpuContext,
        gray: &GrayImage,
        observations: &[Observation],
        input_width: u32,
        input_height: u32,
        fill: InputFill,
    ) -> Result<KeyframeUpload> {
        gray.validate()?;
        if input_width == 0 || input_height == 0 {
            return Err(Error::invalid("network input size", format!("{input_width}x{input_height} is empty")));
        }
        let mut packed = Vec::with_capacity(observations.len().max(1) * 4);
        for (i, o) in observations.iter().enumerate() {
            if !(o.depth_z.is_finite() && o.depth_z > 0.0) {
                return Err(Error::invalid(format!("observation {i}"), format!("depth {} must be finite and > 0", o.depth_z)));
            }
            if !(o.reprojection_error_px.is_finite() && o.reprojection_error_px >= 0.0) {
                return Err(Error::invalid(format!("observation {i}"), format!("reprojection error {} must be finite and >= 0", o.reprojection_error_px)));
            }
            if !(o.u.is_finite() && o.v.is_finite()) {
                return Err(Error::invalid(format!("observation {i}"), format!("pixel ({}, {}) is not finite", o.u, o.v)));
            }
            packed.extend_from_slice(&[o.u, o.v, o.depth_z, o.reprojection_error_px]);
        }
        if observations.is_empty() {
            packed.extend_from_slice(&[-1.0, -1.0, 0.0, 0.0]);
        }
        let fill = interp_fill_depth(gray, observations, input_width, input_height, fill)?;
        Ok(KeyframeUpload {
            width: gray.width,
            height: gray.height,
            input_width,
            input_height,
            gray: Tensor::upload(ctx, Shape::new(1, 1, gray.height, gray.width), &gray.data)?,
            points: Tensor::upload(ctx, Shape::new(1, 1, 1, packed.len() as u32), &packed)?,
            num_points: observations.len() as u32,
            fill: Tensor::upload(ctx, Shape::new(1, 1, input_height, input_width), &fill)?,
        })
    }
}

/// Records the construction of the `[1, C, H, W]` network input `output` from `kf`, `C` = 4 (v1
/// networks) or 5 (v2: plus the interpolation channel). `avg_depth` is the proximity constant `a`,
/// `reproj_avg_px` the error channel's `a_r`.
pub fn record_network_input(ctx: &GpuContext, rec: &mut Recorder, kf: &KeyframeUpload, avg_depth: f32, reproj_avg_px: f32, output: &Tensor) -> Result<()> {
    let s = output.shape;
    if s.n != 1 || !(s.c == 4 || s.c == 5) || !output.is_contiguous() {
        return Err(Error::invalid("network input", format!("output shape {s}, expected a contiguous [1, 4 or 5, H, W]")));
    }
    if (s.w, s.h) != (kf.input_width, kf.input_height) {
        return Err(Error::invalid(
            "network input",
            format!("output is {}x{} but the keyframe was uploaded for {}x{}", s.w, s.h, kf.input_width, kf.input_height),
        ));
    }
    for (name, v) in [("average depth", avg_depth), ("reprojection-error constant", reproj_avg_px)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Error::invalid(name, format!("{v} must be finite and > 0")));
        }
    }
    // The point count stays out of the key (the kernel reads it from the buffer): real keyframes each
    // have their own, and a new pipeline costs more than the whole prediction on lavapipe.
    let npoints = kf.num_points.max(1);
    if kf.points.shape.numel() != 4 * npoints as usize || kf.points.buffer().size() != 16 * npoints as u64 {
        return Err(Error::invalid(
            "network input",
            format!(
                "the points tensor holds {} values in a {}-byte buffer, expected 4 per point for {npoints}",
                kf.points.shape.numel(),
                kf.points.buffer().size()
            ),
        ));
    }
    let key = format!("network_input_{}x{}_to_{}x{}x{}_{:08x}_{:08x}", kf.width, kf.height, s.c, s.w, s.h, avg_depth.to_bits(), reproj_avg_px.to_bits());
    let source = || {
        format!(
            "const AVG_DEPTH: f32 = {avg_depth:?}f;\nconst REPROJ_AVG: f32 = {reproj_avg_px:?}f;\n{}",
            with_constants(SRC, &[("SW", kf.width), ("SH", kf.height), ("W", s.w), ("H", s.h), ("C", s.c)],)
        )
    };
    let keys = Tensor::empty(ctx, Shape::new(1, 2, s.h, s.w));
    let buffers = [&kf.gray, &kf.points, &keys, &kf.fill, output];
    let pixels = [s.w.div_ceil(16), s.h.div_ceil(16), 1];
    let per_point = [npoints.div_ceil(64), 1, 1];
    for (entry, groups) in [("gray_and_clear", pixels), ("closest_depth", per_point), ("lowest_index", per_point), ("write_sparse", pixels)] {
        let kernel = ctx.kernel_entry(&key, entry, source)?;
        rec.dispatch(&kernel, &buffers, groups)?;
    }
    Ok(())
}

/// Output pixel of each point that wins its pixel (smallest depth, then lowest index), as
/// `(pixel index, observation index)`, in pixel order: the splat rule of the kernel.
fn splat_winners(source_width: u32, source_height: u32, observations: &[Observation], width: u32, height: u32) -> Vec<(usize, usize)> {
    let mut winner: Vec<Option<usize>> = vec![None; width as usize * height as usize];
    for (i, o) in observations.iter().enumerate() {
        // Same f32 arithmetic as the kernel, so that points on a pixel boundary land alike.
        let x = ((o.u + 0.5) * width as f32 / source_width as f32).floor();
        let y = ((o.v + 0.5) * height as f32 / source_height as f32).floor();
        if !(x >= 0.0 && x < width as f32 && y >= 0.0 && y < height as f32 && o.depth_z > 0.0 && o.depth_z.is_finite()) {
            continue;
        }
        let p = y as usize * width as usize + x as usize;
        let better = match winner[p] {
            None => true,
            Some(j) => o.depth_z < observations[j].depth_z,
        };
        if better {
            winner[p] = Some(i);
        }
    }
    winner.iter().enumerate().filter_map(|(p, w)| w.map(|i| (p, i))).collect()
}

/// The interpolation channel's depth (m, `width * height`): the splatted points at their pixel
/// centres, filled in inverse depth over their Delaunay triangulation, piecewise-linearly (the
/// `interp` baseline's rule) or edge-aware, guided by `gray` area-resized to the input size;
/// nearest point outside the hull; all 0 when no point lands.
pub fn interp_fill_depth(gray: &GrayImage, observations: &[Observation], width: u32, height: u32, fill: InputFill) -> Result<Vec<f32>> {
    let points: Vec<SparsePoint> = splat_winners(gray.width, gray.height, observations, width, height)
        .into_iter()
        .map(|(p, i)| SparsePoint { u: (p % width as usize) as f32, v: (p / width as usize) as f32, depth: observations[i].depth_z })
        .collect();
    match fill {
        InputFill::Linear => Ok(linear_fill(&points, width, height, true)),
        InputFill::EdgeAware => {
            let guide = super::resize::resize_gray_area(gray, width, height)?;
            edge_aware_fill(&points, &guide.data, width, height)
        }
    }
}

/// Plain-Rust reference of [`record_network_input`]: `[channels, height, width]` values,
/// `channels` = 4 or 5 (the interpolation channel made with `fill`).
#[allow(clippy::too_many_arguments)]
pub fn network_input_ref(
    gray: &GrayImage,
    observations: &[Observation],
    width: u32,
    height: u32,
    channels: u32,
    avg_depth: f32,
    reproj_avg_px: f32,
    fill: InputFill,
) -> Result<Vec<f32>> {
    if !(channels == 4 || channels == 5) {
        return Err(Error::invalid("network input", format!("{channels} channels, expected 4 or 5")));
    }
    let resized = super::resize::resize_gray_area(gray, width, height)?;
    let (w, h) = (width as usize, height as usize);
    let mut out = vec![0.0f32; channels as usize * w * h];
    out[..w * h].copy_from_slice(&resized.data);
    let proximity = |d: f32| (avg_depth as f64 / (d as f64 + avg_depth as f64)) as f32;
    for (p, i) in splat_winners(gray.width, gray.height, observations, width, height) {
        let o = &observations[i];
        out[w * h + p] = proximity(o.depth_z);
        out[2 * w * h + p] = (reproj_avg_px as f64 / (o.reprojection_error_px.max(0.0) as f64 + reproj_avg_px as f64)) as f32;
        out[3 * w * h + p] = 1.0;
    }
    if channels == 5 {
        let fill = interp_fill_depth(gray, observations, width, height, fill)?;
        for (o, d) in out[4 * w * h..].iter_mut().zip(fill) {
            *o = if d > 0.0 { proximity(d) } else { 0.0 };
        }
    }
    Ok(out)
}
