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

const GATED_HEAD_FORWARD_SRC: &str = include_str!("../../../wgsl/net/gated_head.wgsl");

/// The parameters of a fused gated head ([`record_gated_head`]) on the device, laid out as
/// `wgsl/net/gated_head.wgsl` reads them.
pub struct GatedHeadWeights {
    /// Gated channels C (a multiple of 4).
    pub channels: u32,
    /// Input channels of the inner 1x1 conv when it is fused (`None`: the kernel reads its output).
    pub lin_inputs: Option<u32>,
    /// Input channels of the gate's 1x1 conv.
    pub gate_inputs: u32,
    /// Channels of the head's other input (`base`).
    pub base_channels: u32,
    /// All of them in the kernel's order (`wgsl/net/gated_head.wgsl`), as a uniform array of vec4s.
    vectors: Tensor,
}

/// One 1x1 conv's weights `[out, in]` and bias `[out]`.
pub struct Conv1x1<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
    pub inputs: u32,
}

impl GatedHeadWeights {
    /// `lin`: the inner 1x1 conv when it is fused; `gate`: the gate's conv (sigmoid); `head_h` and
    /// `head_base`: the head's weights on h's C channels and on base's channels, `head_bias` its bias.
    pub fn upload(ctx: &GpuContext, channels: u32, lin: Option<Conv1x1>, gate: Conv1x1, head_h: &[f32], head_base: &[f32], head_bias: f32) -> Result<Self> {
        let c = channels as usize;
        if c == 0 || c % 4 != 0 {
            return Err(Error::weights("gated head", format!("{c} gated channels, expected a multiple of 4")));
        }
        let check = |what: &str, conv: &Conv1x1| -> Result<()> {
            if conv.weight.len() != c * conv.inputs as usize || conv.bias.len() != c {
                return Err(Error::weights(what, format!("{} weights and {} biases for {c}x{} channels", conv.weight.len(), conv.bias.len(), conv.inputs)));
            }
            Ok(())
        };
        if let Some(l) = &lin {
            check("gated head inner conv", l)?;
        }
        check("gated head gate", &gate)?;
        if head_h.len() != c {
            return Err(Error::weights("gated head", format!("{} head weights on the gated channels, expected {c}", head_h.len())));
        }
        if head_base.is_empty() {
            return Err(Error::weights("gated head", "the head has no base channels (it must be a 1x1 conv over [h, base])"));
        }
        let mut vectors = Vec::new();
        for conv in lin.iter().chain([&gate]) {
            vectors.extend_from_slice(conv.weight);
            vectors.extend_from_slice(conv.bias);
        }
        vectors.extend_from_slice(head_h);
        vectors.extend_from_slice(head_base);
        vectors.push(head_bias);
        vectors.resize(vectors.len().div_ceil(4) * 4, 0.0);
        let bytes = 4 * vectors.len() as u64;
        if bytes > ctx.limits.max_uniform_buffer_binding_size {
            return Err(Error::weights("gated head", format!("{bytes} bytes of weights exceed one uniform binding")));
        }
        Ok(GatedHeadWeights {
            channels,
            lin_inputs: lin.map(|l| l.inputs),
            gate_inputs: gate.inputs,
            base_channels: head_base.len() as u32,
            vectors: Tensor::upload(ctx, Shape::new(1, 1, 1, vectors.len() as u32), &vectors)?,
        })
    }
}

/// Records a gated head (`wgsl/net/gated_head.wgsl`): `gate = sigmoid(W_gate y + b_gate)`,
/// `h = lin * gate` with `lin = W_lin x + b_lin` when the weights hold the inner conv (else `x`
/// is lin), and `prox = w_h . h + w_base . base + b`. Writes `gate_out`, `h_out` when given, and
/// `prox_out`. Every tensor has batch 1 and the same H, W, and may be a channel view.
#[allow(clippy::too_many_arguments)]
pub fn record_gated_head(
    ctx: &GpuContext,
    rec: &mut Recorder,
    x: &Tensor,
    y: &Tensor,
    base: &Tensor,
    weights: &GatedHeadWeights,
    gate_out: &Tensor,
    h_out: Option<&Tensor>,
    prox_out: &Tensor,
) -> Result<()> {
    let c = weights.channels;
    let (h, w) = (prox_out.shape.h, prox_out.shape.w);
    let cx = weights.lin_inputs.unwrap_or(c);
    let expect = |what: &str, t: &Tensor, channels: u32| -> Result<()> {
        if t.shape != Shape::new(1, channels, h, w) {
            return Err(Error::invalid(what, format!("shape {}, expected [1, {channels}, {h}, {w}]", t.shape)));
        }
        Ok(())
    };
    expect("gated head input", x, cx)?;
    expect("gated head gate input", y, weights.gate_inputs)?;
    expect("gated head base", base, weights.base_channels)?;
    expect("gated head gate output", gate_out, c)?;
    expect("gated head output", prox_out, 1)?;
    if let Some(t) = h_out {
        expect("gated head h output", t, c)?;
    }
    // LANES keys the kernel by its vector type (HWV alone can coincide).
    let (lanes, hwv, alias) = super::plane_vectors(h * w);
    let values = [
        ("HWV", hwv),
        ("LANES", lanes),
        ("C", c),
        ("CX", cx),
        ("CY", weights.gate_inputs),
        ("K", weights.base_channels),
        ("NV", weights.vectors.shape.numel() as u32 / 4),
        ("LIN_1X1", weights.lin_inputs.is_some() as u32),
        ("WRITE_H", h_out.is_some() as u32),
        ("X_COFF", x.channel_offset),
        ("Y_COFF", y.channel_offset),
        ("BASE_COFF", base.channel_offset),
        ("GATE_COFF", gate_out.channel_offset),
        ("H_COFF", h_out.map_or(0, |t| t.channel_offset)),
        ("PROX_COFF", prox_out.channel_offset),
    ];
    let kernel = ctx.specialised_kernel("gated_head", "main", Constants { values: &values, typed: &[] }, || format!("{alias}{}", gated_head_src(weights, h_out.is_some())))?;
    // Without h, the gate's buffer stands in for it (the kernel does not write it then).
    rec.dispatch(&kernel, &[x, y, base, &weights.vectors, gate_out, h_out.unwrap_or(gate_out), prox_out], [hwv.div_ceil(64), 1, 1])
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
    let mut gate = String::new();
    for o in 0..c {
        gate += &format!("    var g{o} = V({});\n", w(at + c * cy + o));
    }
    for i in 0..cy {
        gate += &format!("    let y{i} = {};\n", load("y", "Y_COFF", i));
        for o in 0..c {
            gate += &format!("    g{o} += y{i} * {};\n", w(at + o * cy + i));
        }
    }
    at += c * cy + c;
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

/// Plain-Rust reference of [`record_gated_head`] on planes of `hw` pixels (accumulated in f64):
/// `(gate, h, prox)`. `x` has `lin`'s input channels when `lin` is given, else C channels (lin).
#[allow(clippy::too_many_arguments)]
pub fn gated_head_ref(
    x: &[f32],
    y: &[f32],
    base: &[f32],
    lin: Option<&Conv1x1>,
    gate: &Conv1x1,
    head_h: &[f32],
    head_base: &[f32],
    head_bias: f32,
    hw: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let c = head_h.len();
    let conv = |conv: &Conv1x1, input: &[f32], o: usize, p: usize| -> f64 {
        conv.bias[o] as f64 + (0..conv.inputs as usize).map(|i| conv.weight[o * conv.inputs as usize + i] as f64 * input[i * hw + p] as f64).sum::<f64>()
    };
    let (mut g, mut h, mut prox) = (vec![0.0f32; c * hw], vec![0.0f32; c * hw], vec![0.0f32; hw]);
    for p in 0..hw {
        let mut acc = head_bias as f64;
        for o in 0..c {
            let l = match lin {
                Some(l) => conv(l, x, o, p),
                None => x[o * hw + p] as f64,
            };
            let gv = super::Activation::Sigmoid.apply_f64(conv(gate, y, o, p));
            g[o * hw + p] = gv as f32;
            h[o * hw + p] = (l * gv) as f32;
            acc += head_h[o] as f64 * l * gv;
        }
        for (k, &wb) in head_base.iter().enumerate() {
            acc += wb as f64 * base[k * hw + p] as f64;
        }
        prox[p] = acc as f32;
    }
    (g, h, prox)
}
