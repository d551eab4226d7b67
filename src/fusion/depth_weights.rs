//! A decoded depth map made ready for fusion on the GPU (`wgsl/fusion/depth_weights.wgsl`): its
//! uncertainty in metres, the depth cut at the fusion range, and the per-pixel fusion weight. The
//! mapper fuses these tensors directly, so depth stays on the device from prediction to the volume.

use crate::gpu::common::flat_workgroups;
use crate::gpu::{Constants, GpuContext, Recorder, Tensor};
use crate::{Error, Result};

const SRC: &str = include_str!("../../wgsl/fusion/depth_weights.wgsl");

/// What [`record_depth_weights`] makes of one depth map, each `[1, 1, H, W]`.
#[derive(Clone)]
pub struct DepthWeights {
    /// The network's Laplace scale in metres, `b (d + a)^2 / a`; 0 where the depth is invalid.
    pub uncertainty: Tensor,
    /// The depth where `0 < d <= max_depth`, else 0 (not fused).
    pub fused_depth: Tensor,
    /// `1 / (1 + (uncertainty / sigma0)^2)`, or 1 without a `sigma0`.
    pub weight: Tensor,
}

impl DepthWeights {
    /// New output tensors of `depth`'s shape (contents undefined until recorded).
    pub fn empty(ctx: &GpuContext, depth: &Tensor) -> DepthWeights {
        DepthWeights { uncertainty: Tensor::empty(ctx, depth.shape), fused_depth: Tensor::empty(ctx, depth.shape), weight: Tensor::empty(ctx, depth.shape) }
    }
}

/// Records [`DepthWeights`] of `depth` (metres) and the network's `log_b` (proximity units) into
/// `out`. `max_depth` may be infinite (every finite depth is fused); `sigma0`, the weight's scale,
/// must be finite and > 0 where given.
pub fn record_depth_weights(
    ctx: &GpuContext,
    rec: &mut Recorder,
    depth: &Tensor,
    log_b: &Tensor,
    avg_depth: f32,
    max_depth: f32,
    sigma0: Option<f32>,
    out: &DepthWeights,
) -> Result<()> {
    let s = depth.shape;
    let all = [depth, log_b, &out.uncertainty, &out.fused_depth, &out.weight];
    if s.n != 1 || s.c != 1 || all.iter().any(|t| t.shape != s || !t.is_contiguous()) {
        let shapes: Vec<String> = all.iter().map(|t| t.shape.to_string()).collect();
        return Err(Error::invalid("depth weights", format!("depth, log b and outputs must be one contiguous [1, 1, H, W] shape, got {}", shapes.join(", "))));
    }
    if !(avg_depth.is_finite() && avg_depth > 0.0) {
        return Err(Error::invalid("average depth", format!("{avg_depth} (must be finite and > 0)")));
    }
    if !(max_depth > 0.0) {
        return Err(Error::invalid("max fusion depth", format!("{max_depth} (must be > 0)")));
    }
    if sigma0.is_some_and(|s0| !(s0.is_finite() && s0 > 0.0)) {
        return Err(Error::invalid("uncertainty weight scale", format!("{sigma0:?} (must be finite and > 0)")));
    }
    let len = s.numel() as u32;
    let max = format!("{:?}f", max_depth.min(f32::MAX));
    let (a, s0, weighted) = (format!("{avg_depth:?}f"), format!("{:?}f", sigma0.unwrap_or(1.0)), sigma0.is_some().to_string());
    let typed = [("AVG_DEPTH", "f32", a.as_str()), ("MAX_DEPTH", "f32", max.as_str()), ("SIGMA0", "f32", s0.as_str()), ("WEIGHTED", "bool", weighted.as_str())];
    let constants = Constants { values: &[("LEN", len)], typed: &typed };
    let kernel = ctx.specialised_kernel("depth_weights", "main", constants, || SRC.to_string())?;
    rec.dispatch(&kernel, &all, flat_workgroups(len))
}

/// Plain-Rust reference of [`record_depth_weights`]: (uncertainty, fused depth, weight).
pub fn depth_weights_ref(depth: &[f32], log_b: &[f32], avg_depth: f32, max_depth: f32, sigma0: Option<f32>) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let a = avg_depth as f64;
    let max = max_depth.min(f32::MAX);
    let mut out = (Vec::with_capacity(depth.len()), Vec::with_capacity(depth.len()), Vec::with_capacity(depth.len()));
    for (&d, &l) in depth.iter().zip(log_b) {
        let sigma = if d > 0.0 { (l as f64).exp() * (d as f64 + a).powi(2) / a } else { 0.0 };
        let weight = sigma0.map_or(1.0, |s0| 1.0 / (1.0 + (sigma / s0 as f64).powi(2)));
        out.0.push(sigma as f32);
        out.1.push(if d > 0.0 && d <= max { d } else { 0.0 });
        out.2.push(weight as f32);
    }
    out
}
