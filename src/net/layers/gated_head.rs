//! v2's gated heads, each as one kernel.
//!
//! The forward's ([`record_gated_head`], `wgsl/net/gated_head.wgsl`): a level's gate conv, product,
//! concat and 1x1 head (and a 1x1 inner conv, and the log b head beside) in one pass over its pixels.
//!
//! The Jacobian's most expensive pattern ([`record_gated_head_jvp`], `wgsl/net/gated_head_jvp_rows4.wgsl`,
//! or `gated_head_jvp.wgsl` where rows are not whole vec4s):
//! a 1-channel 1x1 head over a gated 1x1 conv of a bilinear x2 upsampling of code tangents (v2's
//! level 0: `prox0 = head(lin0(up(h1)) * gate0)`). Its JVP is
//! `J[n] = sum_c w_c gate_c up(u)[n, c]` with `u = lin(tangent)` at the low resolution, since a
//! 1x1 conv commutes with the upsampling; the network folds `w` and `lin` into the gate instead
//! (`w = 1`, `u` the tangent itself), so that no conv runs on the tangents.

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

use super::{upsample2x_ref, Upsample};

const GATED_HEAD_SRC: &str = include_str!("../../../wgsl/net/gated_head_jvp.wgsl");
const GATED_HEAD_ROWS4_SRC: &str = include_str!("../../../wgsl/net/gated_head_jvp_rows4.wgsl");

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
    let constants = Constants { values: &values, typed: &[] };
    if s.w % 4 == 0 {
        // Rows of whole vec4s: one invocation per 4 low-resolution pixels and 4 tangents.
        let kernel = ctx.specialised_kernel("gated_head_jvp_rows4", "main", constants, || GATED_HEAD_ROWS4_SRC.to_string())?;
        rec.dispatch(&kernel, &[u, gate, weight, output], [(s.w / 4).div_ceil(16), s.h.div_ceil(4), s.n.div_ceil(4)])
    } else {
        // One invocation per low-resolution pixel and 4 tangents.
        let kernel = ctx.specialised_kernel("gated_head_jvp", "main", constants, || GATED_HEAD_SRC.to_string())?;
        rec.dispatch(&kernel, &[u, gate, weight, output], [s.w.div_ceil(64), s.h, s.n.div_ceil(4)])
    }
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

const GATED_HEAD_FORWARD_SRC: &str = include_str!("../../../wgsl/net/gated_head.wgsl");

/// One 1x1 conv's weights `[out, in]` and bias `[out]`.
pub struct Conv1x1<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
    pub inputs: u32,
}

/// What a gated head computes ([`record_gated_head`]).
pub struct GatedHeadParams<'a> {
    /// Gated channels C (a multiple of 4).
    pub channels: u32,
    /// The inner 1x1 conv when it is fused (`None`: the kernel reads its output).
    pub lin: Option<Conv1x1<'a>>,
    /// The gate's 1x1 conv (sigmoid).
    pub gate: Conv1x1<'a>,
    /// The head's weights on h's C channels and on base's channels, and its bias.
    pub head_h: &'a [f32],
    pub head_base: &'a [f32],
    pub head_bias: f32,
    /// A one-channel 1x1 conv over the gate's input, computed beside (v2's log b head).
    pub side: Option<Conv1x1<'a>>,
}

/// The parameters of a gated head on the device, laid out as `wgsl/net/gated_head.wgsl` reads them.
pub struct GatedHeadWeights {
    pub channels: u32,
    /// Input channels of the inner 1x1 conv when it is fused.
    pub lin_inputs: Option<u32>,
    /// Input channels of the gate's 1x1 conv.
    pub gate_inputs: u32,
    /// Channels of the head's other input (`base`).
    pub base_channels: u32,
    /// Whether the side head is computed.
    pub side: bool,
    /// All of them in the kernel's order, as a uniform array of vec4s.
    vectors: Tensor,
}

impl GatedHeadWeights {
    pub fn upload(ctx: &GpuContext, params: &GatedHeadParams) -> Result<Self> {
        let c = params.channels as usize;
        if c == 0 || c % 4 != 0 {
            return Err(Error::weights("gated head", format!("{c} gated channels, expected a multiple of 4")));
        }
        let check = |what: &str, conv: &Conv1x1, outputs: usize| -> Result<()> {
            if conv.weight.len() != outputs * conv.inputs as usize || conv.bias.len() != outputs {
                return Err(Error::weights(
                    what,
                    format!("{} weights and {} biases for {outputs}x{} channels", conv.weight.len(), conv.bias.len(), conv.inputs),
                ));
            }
            Ok(())
        };
        if let Some(l) = &params.lin {
            check("gated head inner conv", l, c)?;
        }
        check("gated head gate", &params.gate, c)?;
        if let Some(side) = &params.side {
            check("gated head side head", side, 1)?;
            if side.inputs != params.gate.inputs {
                return Err(Error::weights("gated head side head", format!("{} inputs, the gate reads {}", side.inputs, params.gate.inputs)));
            }
        }
        if params.head_h.len() != c {
            return Err(Error::weights("gated head", format!("{} head weights on the gated channels, expected {c}", params.head_h.len())));
        }
        if params.head_base.is_empty() {
            return Err(Error::weights("gated head", "the head has no base channels (it must be a 1x1 conv over [h, base])"));
        }
        let mut vectors = Vec::new();
        for conv in params.lin.iter().chain([&params.gate]).chain(&params.side) {
            vectors.extend_from_slice(conv.weight);
            vectors.extend_from_slice(conv.bias);
        }
        vectors.extend_from_slice(params.head_h);
        vectors.extend_from_slice(params.head_base);
        vectors.push(params.head_bias);
        vectors.resize(vectors.len().div_ceil(4) * 4, 0.0);
        let bytes = 4 * vectors.len() as u64;
        if bytes > ctx.limits.max_uniform_buffer_binding_size {
            return Err(Error::weights("gated head", format!("{bytes} bytes of weights exceed one uniform binding")));
        }
        Ok(GatedHeadWeights {
            channels: params.channels,
            lin_inputs: params.lin.as_ref().map(|l| l.inputs),
            gate_inputs: params.gate.inputs,
            base_channels: params.head_base.len() as u32,
            side: params.side.is_some(),
            vectors: Tensor::upload(ctx, Shape::new(1, 1, 1, vectors.len() as u32), &vectors)?,
        })
    }
}

/// The tensors a gated head writes: the gate, h (when another node reads it), the proximity, and
/// the side head's output (when the weights have one). Each `[1, channels, H, W]`, may be a view.
pub struct GatedHeadOutputs<'a> {
    pub gate: &'a Tensor,
    pub h: Option<&'a Tensor>,
    pub prox: &'a Tensor,
    pub side: Option<&'a Tensor>,
}

/// Records a gated head (`wgsl/net/gated_head.wgsl`): `gate = sigmoid(W_gate y + b_gate)`,
/// `h = lin * gate` with `lin = W_lin x + b_lin` when the weights hold the inner conv (else `x`
/// is lin), `prox = w_h . h + w_base . base + b`, and the side head `W_side y + b_side`. Every
/// tensor has batch 1 and the same H, W, and may be a channel view.
pub fn record_gated_head(
    ctx: &GpuContext,
    rec: &mut Recorder,
    x: &Tensor,
    y: &Tensor,
    base: &Tensor,
    weights: &GatedHeadWeights,
    out: &GatedHeadOutputs,
) -> Result<()> {
    let c = weights.channels;
    let (h, w) = (out.prox.shape.h, out.prox.shape.w);
    let expect = |what: &str, t: &Tensor, channels: u32| -> Result<()> {
        if t.shape != Shape::new(1, channels, h, w) {
            return Err(Error::invalid(what, format!("shape {}, expected [1, {channels}, {h}, {w}]", t.shape)));
        }
        Ok(())
    };
    expect("gated head input", x, weights.lin_inputs.unwrap_or(c))?;
    expect("gated head gate input", y, weights.gate_inputs)?;
    expect("gated head base", base, weights.base_channels)?;
    expect("gated head gate output", out.gate, c)?;
    expect("gated head output", out.prox, 1)?;
    if let Some(t) = out.h {
        expect("gated head h output", t, c)?;
    }
    match (out.side, weights.side) {
        (Some(t), true) => expect("gated head side output", t, 1)?,
        (None, false) => {}
        _ => return Err(Error::invalid("gated head side output", "given exactly when the weights have a side head")),
    }
    // LANES keys the kernel by its vector type (HWV alone can coincide).
    let (lanes, hwv, alias) = super::plane_vectors(h * w);
    let values = [
        ("HWV", hwv),
        ("LANES", lanes),
        ("C", c),
        ("CX", weights.lin_inputs.unwrap_or(c)),
        ("CY", weights.gate_inputs),
        ("K", weights.base_channels),
        ("NV", weights.vectors.shape.numel() as u32 / 4),
        ("LIN_1X1", weights.lin_inputs.is_some() as u32),
        ("WRITE_H", out.h.is_some() as u32),
        ("SIDE", weights.side as u32),
        ("X_COFF", x.channel_offset),
        ("Y_COFF", y.channel_offset),
        ("BASE_COFF", base.channel_offset),
        ("GATE_COFF", out.gate.channel_offset),
        ("H_COFF", out.h.map_or(0, |t| t.channel_offset)),
        ("PROX_COFF", out.prox.channel_offset),
        ("SIDE_COFF", out.side.map_or(0, |t| t.channel_offset)),
    ];
    let source = || format!("{alias}{}", gated_head_src(weights, out.h.is_some()));
    let kernel = ctx.specialised_kernel("gated_head", "main", Constants { values: &values, typed: &[] }, source)?;
    // Outputs not written are bound to the gate's or the proximity's buffer.
    let buffers = [x, y, base, &weights.vectors, out.gate, out.h.unwrap_or(out.gate), out.prox, out.side.unwrap_or(out.prox)];
    rec.dispatch(&kernel, &buffers, [hwv.div_ceil(64), 1, 1])
}

/// The kernel's source with its channel loops unrolled for these weights.
fn gated_head_src(weights: &GatedHeadWeights, write_h: bool) -> String {
    let c = weights.channels as usize;
    // Weight j of the flat list, as the uniform array holds it.
    let w = |j: usize| format!("wv[{}u][{}]", j / 4, j % 4);
    let load = |buffer: &str, coff: &str, ch: usize| format!("{buffer}[({coff} + {ch}u) * HWV + p]");
    let mut at = 0;
    let mut lin = String::new();
    match weights.lin_inputs {
        Some(cx) => {
            let cx = cx as usize;
            for o in 0..c {
                lin += &format!("    var l{o} = V({});\n", w(c * cx + o));
            }
            for i in 0..cx {
                lin += &format!("    let x{i} = {};\n", load("x", "X_COFF", i));
                for o in 0..c {
                    lin += &format!("    l{o} += x{i} * {};\n", w(o * cx + i));
                }
            }
            at = c * cx + c;
        }
        None => {
            for o in 0..c {
                lin += &format!("    let l{o} = {};\n", load("x", "X_COFF", o));
            }
        }
    }
    let cy = weights.gate_inputs as usize;
    let side = at + c * cy + c;
    let mut gate = String::new();
    for o in 0..c {
        gate += &format!("    var g{o} = V({});\n", w(at + c * cy + o));
    }
    if weights.side {
        gate += &format!("    var side = V({});\n", w(side + cy));
    }
    for i in 0..cy {
        gate += &format!("    let y{i} = {};\n", load("y", "Y_COFF", i));
        for o in 0..c {
            gate += &format!("    g{o} += y{i} * {};\n", w(at + o * cy + i));
        }
        if weights.side {
            gate += &format!("    side += y{i} * {};\n", w(side + i));
        }
    }
    if weights.side {
        gate += "    side_out[SIDE_COFF * HWV + p] = side;\n";
        at = side + cy + 1;
    } else {
        at = side;
    }
    let k = weights.base_channels as usize;
    let mut store = format!("    var prox = V({});\n", w(at + c + k));
    for o in 0..c {
        store += &format!("    g{o} = 1.0 / (1.0 + exp(-g{o}));\n    let h{o} = l{o} * g{o};\n    prox += h{o} * {};\n", w(at + o));
        store += &format!("    gate_out[(GATE_COFF + {o}u) * HWV + p] = g{o};\n");
        if write_h {
            store += &format!("    h_out[(H_COFF + {o}u) * HWV + p] = h{o};\n");
        }
    }
    let mut base = String::new();
    for j in 0..k {
        base += &format!("    prox += {} * {};\n", load("base", "BASE_COFF", j), w(at + c + j));
    }
    GATED_HEAD_FORWARD_SRC.replace("///LIN\n", &lin).replace("///GATE\n", &gate).replace("///STORE\n", &store).replace("///BASE\n", &base)
}

/// What [`gated_head_ref`] computes: each `[channels, hw]`.
pub struct GatedHeadRef {
    pub gate: Vec<f32>,
    pub h: Vec<f32>,
    pub prox: Vec<f32>,
    /// Empty without a side head.
    pub side: Vec<f32>,
}

/// Plain-Rust reference of [`record_gated_head`] on planes of `hw` pixels (accumulated in f64).
/// `x` has the inner conv's input channels when `params.lin` is given, else C channels (lin).
pub fn gated_head_ref(x: &[f32], y: &[f32], base: &[f32], params: &GatedHeadParams, hw: usize) -> GatedHeadRef {
    let c = params.channels as usize;
    let conv = |conv: &Conv1x1, input: &[f32], o: usize, p: usize| -> f64 {
        conv.bias[o] as f64 + (0..conv.inputs as usize).map(|i| conv.weight[o * conv.inputs as usize + i] as f64 * input[i * hw + p] as f64).sum::<f64>()
    };
    let mut out = GatedHeadRef { gate: vec![0.0; c * hw], h: vec![0.0; c * hw], prox: vec![0.0; hw], side: Vec::new() };
    for p in 0..hw {
        let mut acc = params.head_bias as f64;
        for o in 0..c {
            let l = match &params.lin {
                Some(l) => conv(l, x, o, p),
                None => x[o * hw + p] as f64,
            };
            let g = super::Activation::Sigmoid.apply_f64(conv(&params.gate, y, o, p));
            out.gate[o * hw + p] = g as f32;
            out.h[o * hw + p] = (l * g) as f32;
            acc += params.head_h[o] as f64 * l * g;
        }
        for (k, &wb) in params.head_base.iter().enumerate() {
            acc += wb as f64 * base[k * hw + p] as f64;
        }
        out.prox[p] = acc as f32;
        if let Some(side) = &params.side {
            out.side.push(conv(side, y, 0, p) as f32);
        }
    }
    out
}
