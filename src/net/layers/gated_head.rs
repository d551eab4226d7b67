//! The Jacobian's most expensive pattern, fused (`wgsl/net/gated_head_jvp.wgsl`): a 1-channel 1x1
//! head over a gated 1x1 conv of a bilinear x2 upsampling of code tangents (v2's level 0:
//! `prox0 = head(lin0(up(h1)) * gate0)`). Its JVP is
//! `J[n] = sum_c w_c gate_c up(u)[n, c]` with `u = lin(tangent)` at the low resolution, since a
//! 1x1 conv commutes with the upsampling.

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

use super::{upsample2x_ref, Upsample};

const GATED_HEAD_SRC: &str = include_str!("../../../wgsl/net/gated_head_jvp.wgsl");

/// Records `output[n, 0] = sum_c weight[c] * gate[0, c] * up(u)[n, c]` for `u` `[N, C, H, W]`
/// (contiguous), `gate` `[1, C, 2H, 2W]` (may be a channel view), `weight` `[C]` and `output`
/// `[N, 1, 2H, 2W]` (contiguous).
pub fn record_gated_head_jvp(ctx: &GpuContext, rec: &mut Recorder, u: &Tensor, gate: &Tensor, weight: &Tensor, output: &Tensor) -> Result<()> {
    let s = u.shape;
    if !u.is_contiguous() || !output.is_contiguous() {
        return Err(Error::invalid("gated head", "the tangents and the output must be contiguous"));
    }
    if gate.shape != Shape::new(1, s.c, 2 * s.h, 2 * s.w) {
        return Err(Error::invalid("gated head gate", format!("shape {}, tangents {} need [1, {}, {}, {}]", gate.shape, s, s.c, 2 * s.h, 2 * s.w)));
    }
    if weight.shape.numel() != s.c as usize {
        return Err(Error::invalid("gated head weight", format!("{} values for {} channels", weight.shape.numel(), s.c)));
    }
    if output.shape != Shape::new(s.n, 1, 2 * s.h, 2 * s.w) {
        return Err(Error::invalid("gated head output", format!("shape {}, expected [{}, 1, {}, {}]", output.shape, s.n, 2 * s.h, 2 * s.w)));
    }
    let values = [("N", s.n), ("C", s.c), ("H", s.h), ("W", s.w), ("G_COFF", gate.channel_offset), ("G_CSTRIDE", gate.channel_stride)];
    let kernel = ctx.specialised_kernel("gated_head_jvp", "main", Constants { values: &values, typed: &[] }, || GATED_HEAD_SRC.to_string())?;
    // One invocation per low-resolution pixel and 4 tangents.
    rec.dispatch(&kernel, &[u, gate, weight, output], [s.w.div_ceil(64), s.h, s.n.div_ceil(4)])
}

/// Plain-Rust reference of [`record_gated_head_jvp`] (`u` `[n, c, h, w]`, `gate` `[c, 2h, 2w]`),
/// from [`upsample2x_ref`], accumulated in f64.
pub fn gated_head_jvp_ref(u: &[f32], gate: &[f32], weight: &[f32], n: usize, c: usize, h: usize, w: usize) -> Vec<f32> {
    let up = upsample2x_ref(u, n, c, h, w, Upsample::Bilinear);
    let plane = 4 * h * w;
    let mut out = vec![0.0f32; n * plane];
    for b in 0..n {
        for (p, o) in out[b * plane..(b + 1) * plane].iter_mut().enumerate() {
            let acc: f64 = (0..c).map(|k| weight[k] as f64 * gate[k * plane + p] as f64 * up[(b * c + k) * plane + p] as f64).sum();
            *o = acc as f32;
        }
    }
    out
}
