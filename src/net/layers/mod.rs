//! The network's operations: each is a WGSL kernel (in `wgsl/net/`) plus a plain-Rust reference
//! written to the same spec, which the tests hold the kernel to.

pub mod conv2d;
pub mod flip;
pub mod gated_head;

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

pub use conv2d::{
    conv2d_gated_ref, conv2d_ref, record_conv2d, record_conv2d_gated, record_conv2d_gated_bilinear, record_conv2d_upsampled, record_conv2d_upsampled_tiled,
    ConvGate, ConvWeights,
};
pub use flip::{flip_ref, record_flip_average, record_flip_x};
pub use gated_head::{
    gated_head_jvp_ref, gated_head_ref, record_gated_head, record_gated_head_jvp, Conv1x1, GatedHeadOutputs, GatedHeadParams, GatedHeadRef, GatedHeadWeights,
};

const UPSAMPLE_SRC: &str = include_str!("../../../wgsl/net/upsample2x.wgsl");
const UPSAMPLE_BLOCK_SRC: &str = include_str!("../../../wgsl/net/upsample2x_bilinear_block.wgsl");
/// The bilinear x2 source taps of the upsampling.
pub(crate) const BILINEAR2X_SRC: &str = include_str!("../../../wgsl/net/bilinear2x.wgsl");
const LINEAR_SRC: &str = include_str!("../../../wgsl/net/linear.wgsl");
const ELTWISE_SRC: &str = include_str!("../../../wgsl/net/eltwise.wgsl");
const CODE_BASIS_SRC: &str = include_str!("../../../wgsl/net/code_basis.wgsl");

/// Activation fused into a layer or applied alone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Activation {
    None,
    Relu,
    Sigmoid,
}

impl Activation {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "none" => Some(Activation::None),
            "relu" => Some(Activation::Relu),
            "sigmoid" => Some(Activation::Sigmoid),
            _ => None,
        }
    }
    pub fn apply_f64(self, v: f64) -> f64 {
        match self {
            Activation::None => v,
            Activation::Relu => v.max(0.0),
            Activation::Sigmoid => 1.0 / (1.0 + (-v).exp()),
        }
    }
}

/// x2 upsampling mode (PyTorch `F.interpolate`, `align_corners=False`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Upsample {
    Nearest,
    Bilinear,
}

fn check_shape(what: &str, got: Shape, want: Shape) -> Result<()> {
    if got != want {
        return Err(Error::invalid(what, format!("shape {got}, expected {want}")));
    }
    Ok(())
}

/// Records `output = upsample2x(input)`; both may be channel views.
pub fn record_upsample2x(ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, mode: Upsample, output: &Tensor) -> Result<()> {
    let s = input.shape;
    check_shape("upsample2x output", output.shape, Shape::new(s.n, s.c, 2 * s.h, 2 * s.w))?;
    let bilinear = mode == Upsample::Bilinear;
    // Even input width: output rows are whole vec4s, written 4 pixels per invocation.
    let wide = s.w % 2 == 0;
    let lanes = if wide { 4 } else { 1 };
    let values = [
        ("N", s.n),
        ("C", s.c),
        ("H", s.h),
        ("W", s.w),
        ("LANES", lanes),
        ("IN_COFF", input.channel_offset),
        ("IN_CSTRIDE", input.channel_stride),
        ("OUT_COFF", output.channel_offset),
        ("OUT_CSTRIDE", output.channel_stride),
    ];
    let bilinear_text = bilinear.to_string();
    let constants = Constants { values: &values, typed: &[("BILINEAR", "bool", &bilinear_text)] };
    if bilinear && wide {
        // Bilinear, even width: 4x2 output blocks.
        let kernel = ctx.specialised_kernel("upsample2x_bilinear_block", "main", constants, || UPSAMPLE_BLOCK_SRC.to_string())?;
        return rec.dispatch(&kernel, &[input, output], [(s.w / 2).div_ceil(16), s.h.div_ceil(16), s.n * s.c]);
    }
    // LANES decides the store and the vector type, so the key (from the constants) covers them.
    let kernel = ctx.specialised_kernel("upsample2x", "main", constants, || upsample_src(wide))?;
    rec.dispatch(&kernel, &[input, output], [(2 * s.w).div_ceil(16 * lanes), (2 * s.h).div_ceil(16), s.n * s.c])
}

/// The upsampling kernel's source: `wide` stores vec4s.
fn upsample_src(wide: bool) -> String {
    let store = if wide {
        "    outp[(ob + y * 2u * W + x) / 4u] = vec4<f32>(sample(ib, x, y), sample(ib, x + 1u, y), sample(ib, x + 2u, y), sample(ib, x + 3u, y));"
    } else {
        "    outp[ob + y * 2u * W + x] = sample(ib, x, y);"
    };
    let alias = if wide { "vec4<f32>" } else { "f32" };
    format!("alias V = {alias};\n{BILINEAR2X_SRC}\n{}", UPSAMPLE_SRC.replace("///STORE", store))
}

/// Plain-Rust reference of [`record_upsample2x`] on `[n, c, h, w]`.
pub fn upsample2x_ref(x: &[f32], n: usize, c: usize, h: usize, w: usize, mode: Upsample) -> Vec<f32> {
    let (ho, wo) = (2 * h, 2 * w);
    let mut y = vec![0.0f32; n * c * ho * wo];
    for p in 0..n * c {
        let src = &x[p * h * w..(p + 1) * h * w];
        for oy in 0..ho {
            for ox in 0..wo {
                let v = match mode {
                    Upsample::Nearest => src[(oy / 2) * w + ox / 2] as f64,
                    Upsample::Bilinear => {
                        let sx = (ox as f64 * 0.5 - 0.25).max(0.0);
                        let sy = (oy as f64 * 0.5 - 0.25).max(0.0);
                        let (x0, y0) = (sx as usize, sy as usize);
                        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                        let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
                        let at = |yy: usize, xx: usize| src[yy * w + xx] as f64;
                        let top = at(y0, x0) * (1.0 - fx) + at(y0, x1) * fx;
                        let bot = at(y1, x0) * (1.0 - fx) + at(y1, x1) * fx;
                        top * (1.0 - fy) + bot * fy
                    }
                };
                y[p * ho * wo + oy * wo + ox] = v as f32;
            }
        }
    }
    y
}

/// Fully connected weights on the device. `weight` is `[out, in]` row-major (PyTorch).
pub struct LinearWeights {
    pub in_features: u32,
    pub out_features: u32,
    pub weight: Tensor,
    pub bias: Tensor,
}

impl LinearWeights {
    pub fn upload(ctx: &GpuContext, weight: &[f32], bias: Option<&[f32]>, out_features: u32, in_features: u32) -> Result<Self> {
        let (o, i) = (out_features as usize, in_features as usize);
        if weight.len() != o * i {
            return Err(Error::weights("linear weight", format!("{} values, expected {o}x{i}", weight.len())));
        }
        let zeros = vec![0.0f32; o];
        let bias = bias.unwrap_or(&zeros);
        if bias.len() != o {
            return Err(Error::weights("linear bias", format!("{} values, expected {o}", bias.len())));
        }
        Ok(LinearWeights {
            in_features,
            out_features,
            weight: Tensor::upload(ctx, Shape::new(1, 1, out_features, in_features), weight)?,
            bias: Tensor::upload(ctx, Shape::new(1, 1, 1, out_features), bias)?,
        })
    }
}

/// Records `output = input * W^T + b` for `input` `[n, in]` (any NCHW shape with n rows of `in`
/// values) into a contiguous `output` with n rows of `out` values.
pub fn record_linear(ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, weights: &LinearWeights, output: &Tensor) -> Result<()> {
    let n = input.shape.n;
    if !input.is_contiguous() || !output.is_contiguous() {
        return Err(Error::invalid("linear", "input and output must be contiguous"));
    }
    if input.shape.numel() != (n * weights.in_features) as usize {
        return Err(Error::invalid("linear input", format!("shape {}, expected {n} rows of {}", input.shape, weights.in_features)));
    }
    if output.shape.numel() != (n * weights.out_features) as usize || output.shape.n != n {
        return Err(Error::invalid("linear output", format!("shape {}, expected {n} rows of {}", output.shape, weights.out_features)));
    }
    let constants = Constants { values: &[("N", n), ("IN", weights.in_features), ("OUT", weights.out_features)], typed: &[] };
    let kernel = ctx.specialised_kernel("linear", "main", constants, || LINEAR_SRC.to_string())?;
    rec.dispatch(&kernel, &[input, &weights.weight, &weights.bias, output], [weights.out_features.div_ceil(64), n, 1])
}

/// Plain-Rust reference of [`record_linear`].
pub fn linear_ref(x: &[f32], n: usize, weight: &[f32], bias: Option<&[f32]>, out_f: usize, in_f: usize) -> Vec<f32> {
    let mut y = vec![0.0f32; n * out_f];
    for b in 0..n {
        for o in 0..out_f {
            let mut acc = bias.map_or(0.0, |bb| bb[o] as f64);
            for i in 0..in_f {
                acc += weight[o * in_f + i] as f64 * x[b * in_f + i] as f64;
            }
            y[b * out_f + o] = acc as f32;
        }
    }
    y
}

/// Element-wise operations (kernel `wgsl/net/eltwise.wgsl`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Eltwise {
    Copy,
    Act(Activation),
    /// Multiply by a second tensor with the same C, H, W and either the same batch or batch 1.
    Mul,
}

/// Elements per invocation of the per-plane kernels (eltwise, code_basis) for `hw` pixels: whole
/// vec4s when the plane allows (every network level), else scalars. `(lanes, hw / lanes, the WGSL
/// alias of V)`.
pub(crate) fn plane_vectors(hw: u32) -> (u32, u32, &'static str) {
    if hw % 4 == 0 {
        (4, hw / 4, "alias V = vec4<f32>;\n")
    } else {
        (1, hw, "alias V = f32;\n")
    }
}

/// Records `output = op(a[, b])`. All three may be channel views.
pub fn record_eltwise(ctx: &GpuContext, rec: &mut Recorder, op: Eltwise, a: &Tensor, b: Option<&Tensor>, output: &Tensor) -> Result<()> {
    let s = a.shape;
    check_shape("element-wise output", output.shape, s)?;
    let op_code = match op {
        Eltwise::Copy | Eltwise::Act(Activation::None) => 0,
        Eltwise::Act(Activation::Relu) => 1,
        Eltwise::Act(Activation::Sigmoid) => 2,
        Eltwise::Mul => 3,
    };
    let b = match (op, b) {
        (Eltwise::Mul, Some(b)) => {
            if b.shape.c != s.c || b.shape.h != s.h || b.shape.w != s.w || (b.shape.n != s.n && b.shape.n != 1) {
                return Err(Error::invalid("mul operand", format!("shape {} does not match {}", b.shape, s)));
            }
            b
        }
        (Eltwise::Mul, None) => return Err(Error::invalid("mul", "needs a second operand")),
        (_, _) => a,
    };
    let (lanes, hwv, alias) = plane_vectors(s.h * s.w);
    let values = [
        ("OP", op_code),
        ("N", s.n),
        ("C", s.c),
        ("HWV", hwv),
        ("LANES", lanes),
        ("NB", b.shape.n),
        ("A_COFF", a.channel_offset),
        ("A_CSTRIDE", a.channel_stride),
        ("B_COFF", b.channel_offset),
        ("B_CSTRIDE", b.channel_stride),
        ("OUT_COFF", output.channel_offset),
        ("OUT_CSTRIDE", output.channel_stride),
    ];
    let constants = Constants { values: &values, typed: &[] };
    let kernel = ctx.specialised_kernel("eltwise", "main", constants, || format!("{alias}{ELTWISE_SRC}"))?;
    rec.dispatch(&kernel, &[a, b, output], [hwv.div_ceil(256), s.c, s.n])
}

/// Plain-Rust reference of [`record_eltwise`] for `a` `[n, c, h, w]` and `b` `[nb, c, h, w]`.
pub fn eltwise_ref(op: Eltwise, a: &[f32], b: Option<&[f32]>, nb: usize) -> Vec<f32> {
    match op {
        Eltwise::Copy => a.to_vec(),
        Eltwise::Act(act) => a.iter().map(|&v| act.apply_f64(v as f64) as f32).collect(),
        Eltwise::Mul => {
            let b = b.expect("mul needs b");
            let per_item = b.len() / nb;
            a.iter()
                .enumerate()
                .map(|(i, &v)| {
                    let j = if nb == 1 { i % per_item } else { i };
                    (v as f64 * b[j] as f64) as f32
                })
                .collect()
        }
    }
}

/// Records `output[n] = sum_k code[n, k] * basis[n, k]` (one channel) for basis `[N, K, H, W]`
/// (may be a channel view), code `[N, K, 1, 1]` (contiguous) and output `[N, 1, H, W]` (may be a
/// channel view): architecture v3's per-pixel code basis.
pub fn record_code_basis(ctx: &GpuContext, rec: &mut Recorder, basis: &Tensor, code: &Tensor, output: &Tensor) -> Result<()> {
    let s = basis.shape;
    if code.shape != Shape::new(s.n, s.c, 1, 1) || !code.is_contiguous() {
        return Err(Error::invalid("code basis code", format!("shape {}, the basis {} needs [{}, {}, 1, 1]", code.shape, s, s.n, s.c)));
    }
    check_shape("code basis output", output.shape, Shape::new(s.n, 1, s.h, s.w))?;
    let (lanes, hwv, alias) = plane_vectors(s.h * s.w);
    let values = [
        ("HWV", hwv),
        ("LANES", lanes),
        ("K", s.c),
        ("B_COFF", basis.channel_offset),
        ("B_CSTRIDE", basis.channel_stride),
        ("OUT_COFF", output.channel_offset),
        ("OUT_CSTRIDE", output.channel_stride),
    ];
    let constants = Constants { values: &values, typed: &[] };
    let kernel = ctx.specialised_kernel("code_basis", "main", constants, || format!("{alias}{CODE_BASIS_SRC}"))?;
    rec.dispatch(&kernel, &[basis, code, output], [hwv.div_ceil(256), 1, s.n])
}

/// Plain-Rust reference of [`record_code_basis`] for basis `[n, k, h, w]` and code `[n, k]`
/// (accumulated in f64).
pub fn code_basis_ref(basis: &[f32], code: &[f32], n: usize, k: usize, hw: usize) -> Vec<f32> {
    let mut y = vec![0.0f32; n * hw];
    for b in 0..n {
        for (i, out) in y[b * hw..(b + 1) * hw].iter_mut().enumerate() {
            let acc: f64 = (0..k).map(|j| code[b * k + j] as f64 * basis[(b * k + j) * hw + i] as f64).sum();
            *out = acc as f32;
        }
    }
    y
}
