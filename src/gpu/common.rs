//! Small kernels every stage uses (`wgsl/common/`): fill, 2x2 pyramid downsampling, proximity
//! conversions; each with its plain-Rust reference.

use crate::{Error, Result};

use super::{Constants, GpuContext, Recorder, Shape, Tensor};

const FILL_SRC: &str = include_str!("../../wgsl/common/fill.wgsl");
const DOWNSAMPLE_SRC: &str = include_str!("../../wgsl/common/downsample2x.wgsl");
const PROXIMITY_SRC: &str = include_str!("../../wgsl/common/proximity.wgsl");

/// 1-D element count spread over a 2-D grid of 256-wide workgroups (stays under 65535 per axis).
pub(crate) fn flat_workgroups(len: u32) -> [u32; 3] {
    flat_workgroups_of(len, 256)
}

/// [`flat_workgroups`] for workgroups of `size` invocations; the kernel's flat index is
/// `gid.y * x * size + gid.x` with `x` the first value returned.
pub(crate) fn flat_workgroups_of(len: u32, size: u32) -> [u32; 3] {
    let groups = len.div_ceil(size).max(1);
    let x = groups.min(4096);
    [x, groups.div_ceil(x), 1]
}

/// Records a fill of the whole buffer behind `t` (all channels of a view's buffer) with `value`.
pub fn record_fill(ctx: &GpuContext, rec: &mut Recorder, t: &Tensor, value: f32) -> Result<()> {
    let len = (t.buffer().size() / 4) as u32;
    let bits = value.to_bits();
    let constants = Constants { values: &[("LEN", len), ("VALUE_BITS", bits)], typed: &[] };
    let kernel = ctx.specialised_kernel("fill", "main", constants, || FILL_SRC.to_string())?;
    rec.dispatch(&kernel, &[t], flat_workgroups(len))
}

/// Fills `t`'s buffer with `value` now (one submit). Used to zero-initialise and, in tests, to
/// poison outputs with NaN before a kernel runs.
pub fn fill(ctx: &GpuContext, t: &Tensor, value: f32) -> Result<()> {
    let mut rec = ctx.recorder("fill");
    record_fill(ctx, &mut rec, t, value)?;
    rec.submit();
    Ok(())
}

/// Records 2x2 box downsampling of a contiguous `[n, c, h, w]` tensor into `[n, c, h/2, w/2]`.
/// `masked`: samples <= 0 are missing (mean of the valid ones; 0 where none).
pub fn record_downsample2x(ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, masked: bool, output: &Tensor) -> Result<()> {
    let s = input.shape;
    let want = Shape::new(s.n, s.c, s.h / 2, s.w / 2);
    if output.shape != want || !input.is_contiguous() || !output.is_contiguous() {
        return Err(Error::invalid("downsample2x", format!("{} -> {}, expected contiguous {want}", s, output.shape)));
    }
    let nc = s.n * s.c;
    let masked = masked.to_string();
    let constants = Constants { values: &[("NC", nc), ("H", s.h), ("W", s.w)], typed: &[("MASKED", "bool", &masked)] };
    let kernel = ctx.specialised_kernel("downsample2x", "main", constants, || DOWNSAMPLE_SRC.to_string())?;
    rec.dispatch(&kernel, &[input, output], [want.w.div_ceil(16), want.h.div_ceil(16), nc])
}

/// Plain-Rust reference of [`record_downsample2x`] on `nc` planes of `h x w`.
pub fn downsample2x_ref(x: &[f32], nc: usize, h: usize, w: usize, masked: bool) -> Vec<f32> {
    let (ho, wo) = (h / 2, w / 2);
    let mut y = vec![0.0f32; nc * ho * wo];
    for p in 0..nc {
        for oy in 0..ho {
            for ox in 0..wo {
                let at = |dy: usize, dx: usize| x[p * h * w + (2 * oy + dy) * w + 2 * ox + dx] as f64;
                let s = [at(0, 0), at(0, 1), at(1, 0), at(1, 1)];
                let v = if masked {
                    let valid: Vec<f64> = s.iter().copied().filter(|&v| v > 0.0).collect();
                    if valid.is_empty() {
                        0.0
                    } else {
                        valid.iter().sum::<f64>() / valid.len() as f64
                    }
                } else {
                    s.iter().sum::<f64>() / 4.0
                };
                y[p * ho * wo + oy * wo + ox] = v as f32;
            }
        }
    }
    y
}

/// Direction of a proximity conversion.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Proximity {
    /// depth (m) -> p = a / (d + a); invalid depth -> 0.
    FromDepth,
    /// p -> depth d = a / p - a; p outside (0, 1] -> 0.
    ToDepth,
}

/// Records an element-wise proximity conversion of a contiguous tensor with constant `avg_depth`.
pub fn record_proximity(ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, dir: Proximity, avg_depth: f32, output: &Tensor) -> Result<()> {
    if input.shape != output.shape || !input.is_contiguous() || !output.is_contiguous() {
        return Err(Error::invalid("proximity conversion", format!("{} -> {}", input.shape, output.shape)));
    }
    if !(avg_depth.is_finite() && avg_depth > 0.0) {
        return Err(Error::invalid("average depth", format!("{avg_depth} (must be finite and > 0)")));
    }
    let len = input.shape.numel() as u32;
    let to = dir == Proximity::FromDepth;
    let (to, a) = (to.to_string(), format!("{avg_depth:?}f"));
    let constants = Constants { values: &[("LEN", len)], typed: &[("TO_PROXIMITY", "bool", &to), ("AVG_DEPTH", "f32", &a)] };
    let kernel = ctx.specialised_kernel("proximity", "main", constants, || PROXIMITY_SRC.to_string())?;
    rec.dispatch(&kernel, &[input, output], flat_workgroups(len))
}

/// The network's Laplace scale `b` (given as log b in proximity units) in metres at each pixel of
/// `depth`: `b a / p^2 = b (d + a)^2 / a`, since `|dd/dp| = a / p^2`; 0 where the depth is invalid.
pub fn uncertainty_in_metres(depth: &[f32], log_b: &[f32], avg_depth: f32) -> Vec<f32> {
    let a = avg_depth;
    depth.iter().zip(log_b).map(|(&d, &l)| if d > 0.0 { l.exp() * (d + a) * (d + a) / a } else { 0.0 }).collect()
}

/// Plain-Rust reference of [`record_proximity`] (one value).
pub fn proximity_ref(v: f32, dir: Proximity, a: f32) -> f32 {
    let (v, a) = (v as f64, a as f64);
    let r = match dir {
        Proximity::FromDepth if v > 0.0 && v.is_finite() => a / (v + a),
        Proximity::ToDepth if v > 0.0 && v <= 1.0 => a / v - a,
        _ => 0.0,
    };
    r as f32
}
