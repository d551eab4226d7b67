//! Depth at a code: `d = a / (p0 + J c) - a` per pixel (`wgsl/optim/decode.wgsl`), exact because the
//! decoder is affine in the code; it replaces a second forward pass after the optimisation.

use crate::gpu::common::flat_workgroups;
use crate::gpu::{Constants, GpuContext, Recorder, Tensor};

use super::warp::{assembled_kernel, Snippets};
use crate::{Error, Result};

const SRC: &str = include_str!("../../wgsl/optim/decode.wgsl");

/// Records `depth = a / (p0 + J code) - a` (0 where the proximity leaves (0, 1]): `p0`, `depth`
/// `[1, 1, H, W]`, `jacobian` `[NC, 1, H, W]`, `code` NC values.
pub fn record_decode_depth(ctx: &GpuContext, rec: &mut Recorder, p0: &Tensor, jacobian: &Tensor, code: &Tensor, avg_depth: f32, depth: &Tensor) -> Result<()> {
    if !(avg_depth.is_finite() && avg_depth > 0.0) {
        return Err(Error::invalid("average depth", format!("{avg_depth} (must be finite and > 0)")));
    }
    record_decode(ctx, rec, p0, jacobian, code, Some(avg_depth), depth)
}

/// Records the proximity at a code, `out = p0 + J code` (shapes as [`record_decode_depth`]'s): the
/// window decodes each keyframe once per system, and its factor kernels read it.
pub fn record_decode_proximity(ctx: &GpuContext, rec: &mut Recorder, p0: &Tensor, jacobian: &Tensor, code: &Tensor, out: &Tensor) -> Result<()> {
    record_decode(ctx, rec, p0, jacobian, code, None, out)
}

/// Depth with `avg_depth`, else proximity.
fn record_decode(ctx: &GpuContext, rec: &mut Recorder, p0: &Tensor, jacobian: &Tensor, code: &Tensor, avg_depth: Option<f32>, out: &Tensor) -> Result<()> {
    let s = p0.shape;
    let nc = jacobian.shape.n;
    let ok = s.n == 1
        && s.c == 1
        && out.shape == s
        && jacobian.shape.c == 1
        && (jacobian.shape.h, jacobian.shape.w) == (s.h, s.w)
        && code.shape.numel() == nc as usize
        && [p0, jacobian, code, out].iter().all(|t| t.is_contiguous());
    if !ok {
        return Err(Error::invalid(
            "code decoding",
            format!("p0 {s}, jacobian {}, code {}, output {}: expected [1,1,H,W], [NC,1,H,W], NC, [1,1,H,W]", jacobian.shape, code.shape, out.shape),
        ));
    }
    let a = format!("{:?}f", avg_depth.unwrap_or(1.0));
    let proximity = avg_depth.is_none().to_string();
    let constants = Constants { values: &[("H", s.h), ("W", s.w), ("NC", nc)], typed: &[("AVG_DEPTH", "f32", &a), ("PROXIMITY", "bool", &proximity)] };
    let snippets = Snippets { decoded: &["i"], ..Snippets::default() };
    let kernel = assembled_kernel(ctx, "decode", "main", constants, SRC, snippets)?;
    rec.dispatch(&kernel, &[p0, jacobian, code, out], flat_workgroups(s.hw() as u32))
}

/// `p0 + J code` per pixel, in f64: what both references decode.
fn proximity_f64<'a>(p0: &'a [f32], jacobian: &'a [f32], code: &'a [f32]) -> impl Iterator<Item = f64> + 'a {
    let len = p0.len();
    (0..len).map(move |i| p0[i] as f64 + code.iter().enumerate().map(|(k, &c)| jacobian[k * len + i] as f64 * c as f64).sum::<f64>())
}

/// Plain-Rust reference of [`record_decode_proximity`] (f64 sums).
pub fn decode_proximity_ref(p0: &[f32], jacobian: &[f32], code: &[f32]) -> Vec<f32> {
    proximity_f64(p0, jacobian, code).map(|p| p as f32).collect()
}

/// Plain-Rust reference of [`record_decode_depth`] (f64).
pub fn decode_depth_ref(p0: &[f32], jacobian: &[f32], code: &[f32], avg_depth: f32) -> Vec<f32> {
    let a = avg_depth as f64;
    proximity_f64(p0, jacobian, code).map(|p| if p > 0.0 && p <= 1.0 { (a / p - a) as f32 } else { 0.0 }).collect()
}
