//! Horizontal flips for the network's flip average (`wgsl/net/flip.wgsl`): the input mirrored, and
//! a mirrored prediction mirrored back and averaged with the plain one.

use super::check_shape;
use crate::gpu::{Constants, GpuContext, Recorder, Tensor};
use crate::Result;

const FLIP_SRC: &str = include_str!("../../../wgsl/net/flip.wgsl");

/// Records `output = flip_x(input)`. Both may be channel views.
pub fn record_flip_x(ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, output: &Tensor) -> Result<()> {
    record_flip(ctx, rec, 0, input, input, output)
}

/// Records `output = 0.5 (a + flip_x(b))`. All three may be channel views, of one shape.
pub fn record_flip_average(ctx: &GpuContext, rec: &mut Recorder, a: &Tensor, b: &Tensor, output: &Tensor) -> Result<()> {
    record_flip(ctx, rec, 1, a, b, output)
}

fn record_flip(ctx: &GpuContext, rec: &mut Recorder, average: u32, a: &Tensor, b: &Tensor, output: &Tensor) -> Result<()> {
    let s = output.shape;
    check_shape("flip input", a.shape, s)?;
    check_shape("flipped operand", b.shape, s)?;
    let values = [
        ("AVERAGE", average),
        ("N", s.n),
        ("C", s.c),
        ("H", s.h),
        ("W", s.w),
        ("A_COFF", a.channel_offset),
        ("A_CSTRIDE", a.channel_stride),
        ("B_COFF", b.channel_offset),
        ("B_CSTRIDE", b.channel_stride),
        ("OUT_COFF", output.channel_offset),
        ("OUT_CSTRIDE", output.channel_stride),
    ];
    let kernel = ctx.specialised_kernel("flip", "main", Constants { values: &values, typed: &[] }, || FLIP_SRC.to_string())?;
    rec.dispatch(&kernel, &[a, b, output], [s.w.div_ceil(64), s.h, s.n * s.c])
}

/// Plain-Rust reference of [`record_flip_x`] (`average` false: `a` unused) and
/// [`record_flip_average`] (`average` true), on whole `[n, c, h, w]` tensors of rows `w` wide.
pub fn flip_ref(a: &[f32], b: &[f32], w: usize, average: bool) -> Vec<f32> {
    (0..b.len())
        .map(|i| {
            let mirrored = b[i - i % w + (w - 1 - i % w)];
            if average {
                (0.5 * (a[i] as f64 + mirrored as f64)) as f32
            } else {
                mirrored
            }
        })
        .collect()
}
