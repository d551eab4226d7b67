//! The conditional VAE on the GPU, built from the weights' architecture graph: the forward pass
//! (U-Net features, uncertainty, decoder) and the decoder's Jacobian w.r.t. the code by forward-mode
//! JVPs with all code tangents batched.

use std::path::Path;

use crate::gpu::{GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::fill::InputFill;
use crate::{Error, Result};

use super::graph::{Architecture, Op, Source};
use super::jacobian::{DeferredJacobian, Jacobian, TangentGates};
use super::layers::{
    record_code_basis, record_conv2d, record_conv2d_gated, record_conv2d_gated_bilinear, record_conv2d_upsampled, record_eltwise, record_flip_average,
    record_flip_x, record_gated_head, record_gated_head_jvp, record_linear, record_upsample2x, Activation, Conv1x1, ConvGate, ConvWeights, Eltwise,
    GatedHeadOutputs, GatedHeadParams, GatedHeadWeights, LinearWeights, Upsample,
};
use super::weights::Weights;

/// Device-side parameters of one node.
enum Params {
    None,
    Conv(ConvWeights),
    Linear(LinearWeights),
    /// A constant node's value, uploaded once.
    Constant(Tensor),
}

/// The network, ready to run. All weights are uploaded once, at load.
pub struct Network {
    pub arch: Architecture,
    /// Proximity constant `a` (metres) the network was trained with.
    pub avg_depth: f32,
    /// Constant of the reprojection-error input channel (pixels).
    pub reproj_avg_px: f32,
    /// The fill of the interpolation input channel (from the weights; callers may override it).
    pub input_fill: InputFill,
    /// Whether predictions ([`Network::record_predict`], [`Network::record_zero_code_prediction`])
    /// average the outputs for the input and for its mirror image, mirrored back: proximity, log b
    /// and the Jacobian, at twice the network's cost. Off from [`Network::new`]; the mapper and the
    /// CLI turn it on by default (`MapperOptions::flip_average`).
    pub flip_average: bool,
    params: Vec<Params>,
    /// `[1]` = 1, for deferred Jacobians ([`DeferredJacobian`]).
    unit: Tensor,
    /// Per code-dependent conv/linear: the same layer without bias, restricted to the input
    /// channels that depend on the code (the JVP).
    tangent_params: Vec<Params>,
    /// Per node: the concat node whose buffer it writes into, and at which channel.
    placement: Vec<Option<(usize, u32)>>,
    /// Per node: the fused JVP of a gated head ending at it ([`find_gated_head`]), if any.
    gated_heads: Vec<Option<GatedHead>>,
    /// Nodes whose tangents a fused head makes unnecessary.
    fused_away: Vec<bool>,
    /// Per 3x3 conv over `[nearest upsampling, ...]`: the upsampling node, which the conv reads
    /// through ([`record_conv2d_upsampled`]) and the forward skips ([`find_upsampled_conv`]).
    upsampled_convs: Vec<Option<usize>>,
    /// Upsampling nodes whose output no kernel reads, so the forward does not compute it.
    skipped: Vec<bool>,
    /// Per head node: its level's gated head, run as one kernel in the forward ([`find_fused_head`]).
    fused_heads: Vec<Option<FusedHead>>,
    /// Nodes a fused head computes (the gate, the product) or makes unnecessary (the concat, a
    /// fused 1x1 inner conv): the forward records no kernel for them.
    in_fused_head: Vec<bool>,
    zero_code: Tensor,
    /// The code tangents: the identity, `[code_size, code_size]`.
    code_tangents: Tensor,
    /// Per node: whether its tangent depends on the weights alone (the code tangents through
    /// linear layers that no gate or basis has touched yet), so it is computed once, at load.
    constant_tangent: Vec<bool>,
    /// The constant tangents a Jacobian reads (those of nodes feeding a varying tangent).
    constant_tangents: Vec<Option<Tensor>>,
    /// Per conv node: its JVP run with the gate that multiplies it, and the level's head, in one
    /// pass ([`find_gated_conv`]).
    gated_convs: Vec<Option<GatedConv>>,
}

/// `mul = lin * gate` with `lin` a conv read by nothing else: `lin`'s tangent conv multiplies by
/// the gate as it stores, so the tangent of `lin` is never formed and the product is no pass of
/// its own; with `head`, a 1x1 head over `[mul, base]` (`base` code-independent) sums the gated
/// tangents in the same pass.
struct GatedConv {
    mul: usize,
    gate: usize,
    /// The head node and its weights on the gated channels, `[C]`.
    head: Option<(usize, Tensor)>,
    /// Where the conv's input tangent is a bilinear x2 upsampling that nothing else reads: the
    /// upsampling's source, which the conv reads at its own resolution
    /// ([`record_conv2d_gated_bilinear`]; the upsampled tangents are never formed).
    bilinear_source: Option<Source>,
}

/// What a tangent pass computes ([`Network::record_tangents`]).
#[derive(Clone, Copy)]
enum Pass<'a> {
    /// At load: the tangents that depend on the weights alone, along every code dimension.
    Constant,
    /// A keyframe's Jacobian along every code dimension: the varying tangents, from `gates` and
    /// the constant tangents kept at load; the nodes of `skip` get none.
    Jacobian { gates: &'a TangentGates, skip: &'a [usize] },
    /// The tangents of the `needed` nodes along the directions of `code` (`[n, code_size, 1, 1]`),
    /// constant ones included (along one direction they cost next to nothing).
    Along { gates: &'a TangentGates, code: &'a Tensor, needed: &'a [bool] },
}

/// A 1x1 head whose JVP runs fused ([`record_gated_head_jvp`]): `head(lin(up(source)) * gate)`,
/// through concats that carry one code-dependent input. Its JVP
/// `sum_c h_c gate_c sum_k L_ck up(t_k)` is `sum_k up(t_k) G_k` with `G_k = sum_c h_c L_ck gate_c`: the
/// head's and the inner conv's weights fold into the gate once per Jacobian, instead of the inner
/// conv running on every tangent.
struct GatedHead {
    /// The low-resolution tangent the upsampling reads.
    source: Source,
    /// The code-independent gate node.
    gate: usize,
    /// `G = folded(gate)`: a 1x1 conv (no bias) with weights `[k][c] = h_c L_ck`.
    folded: ConvWeights,
    /// Ones, `[K]`: the fused kernel's per-channel weights once `G` holds them.
    ones: Tensor,
}

/// A level's gated head run as one kernel in the forward ([`record_gated_head`]):
/// `head(concat[lin * gate, base])` with `gate` a 1x1 sigmoid conv, and `lin` fused too when it is a
/// 1x1 conv.
struct FusedHead {
    /// What the kernel reads as `x`: the inner conv's input when it is fused, else its output.
    x: Source,
    /// The gate conv's input.
    y: Source,
    base: Source,
    gate: usize,
    mul: usize,
    /// Whether a node besides the head reads the product (the kernel writes it then).
    write_h: bool,
    /// A log b head over the gate's input, computed beside.
    side: Option<usize>,
    weights: GatedHeadWeights,
}

/// Outputs of a forward pass, fine to coarse: proximity and log b, each `[1, 1, H_l, W_l]`.
pub struct ForwardOutputs {
    pub prox: Vec<Tensor>,
    pub log_b: Vec<Tensor>,
    /// Every node's output (kept for the JVP, which needs the gates).
    values: Vec<Tensor>,
}

/// What a keyframe needs from the network, fine to coarse: zero-code proximity `p0`
/// `[1, 1, H_l, W_l]`, log b `[1, 1, H_l, W_l]`, and `J = dp/dc` `[code_size, 1, H_l, W_l]`
/// (empty for a zero-code-only prediction, see [`Network::record_zero_code_prediction`]; deferred
/// at the levels a window does not iterate at, see [`Network::record_predict_for_window`]).
/// `p(c) = p0 + J c`.
pub struct Prediction {
    pub prox0: Vec<Tensor>,
    pub log_b: Vec<Tensor>,
    pub jacobian: Vec<Jacobian>,
}

impl Network {
    pub fn from_file(ctx: &GpuContext, path: &Path) -> Result<Network> {
        Network::new(ctx, &Weights::load(path)?)
    }

    pub fn new(ctx: &GpuContext, weights: &Weights) -> Result<Network> {
        let arch = weights.arch.clone();
        // Concatenation without copies: a node that feeds exactly one concat, and is itself a
        // computed node (not a reshape view or another concat), writes straight into its slice.
        let mut placement = vec![None; arch.nodes.len()];
        let mut feeds = vec![0usize; arch.nodes.len()];
        for node in &arch.nodes {
            if node.op == Op::Concat {
                for s in &node.inputs {
                    if let Source::Node(i) = s {
                        feeds[*i] += 1;
                    }
                }
            }
        }
        for (k, node) in arch.nodes.iter().enumerate() {
            if node.op != Op::Concat {
                continue;
            }
            let mut offset = 0;
            for s in &node.inputs {
                if let Source::Node(i) = *s {
                    let placeable = feeds[i] == 1 && !matches!(arch.nodes[i].op, Op::Reshape { .. } | Op::Concat | Op::Constant { .. });
                    if placeable && node.inputs.iter().filter(|&&x| x == *s).count() == 1 {
                        placement[i] = Some((k, offset));
                    }
                }
                offset += arch.shape_of(*s).c;
            }
        }

        let mut consumers = vec![0usize; arch.nodes.len()];
        for s in arch.nodes.iter().flat_map(|n| &n.inputs) {
            if let Source::Node(i) = s {
                consumers[*i] += 1;
            }
        }
        // 3x3 convs over a nearest upsampling read its low-resolution source, so their weights are
        // packed for that and the upsampling is not run.
        let mut upsampled_convs = vec![None; arch.nodes.len()];
        let mut skipped = vec![false; arch.nodes.len()];
        // Each level's gated head runs as one kernel in the forward, which holds the weights of its
        // convs (the head, the gate, a fused inner conv, the log b head beside): they need no
        // weights of their own for the forward.
        let found_heads: Vec<(usize, FoundHead)> = arch.prox.iter().filter_map(|&p| Some((p, find_fused_head(&arch, &consumers, p)?))).collect();
        let mut in_fused_head = vec![false; arch.nodes.len()];
        for (_, found) in &found_heads {
            for i in [found.gate, found.mul, found.concat].into_iter().chain(found.side).chain(found.lin_fused.then_some(found.lin)) {
                in_fused_head[i] = true;
            }
        }
        let mut params = Vec::with_capacity(arch.nodes.len());
        let mut tangent_params = Vec::with_capacity(arch.nodes.len());
        for (i, node) in arch.nodes.iter().enumerate() {
            let in_shape = || arch.shape_of(node.inputs[0]);
            let (p, t) = match &node.op {
                Op::Conv2d { out_channels, kernel, .. } => {
                    let (co, ci, k) = (*out_channels, in_shape().c, *kernel);
                    let (w, b) = conv_tensors(&arch, weights, i)?;
                    let p = match find_upsampled_conv(&arch, &consumers, &placement, i) {
                        _ if in_fused_head[i] || found_heads.iter().any(|(p, _)| *p == i) => Params::None,
                        Some(u) => {
                            upsampled_convs[i] = Some(u);
                            skipped[u] = true;
                            Params::Conv(ConvWeights::upload_upsampled(ctx, w, b, co, ci, arch.nodes[u].shape.c)?)
                        }
                        None => Params::Conv(ConvWeights::upload(ctx, w, b, co, ci, k)?),
                    };
                    let t = if node.code_dependent {
                        let (wt, chans) = tangent_conv_weights(&arch, node, w);
                        Params::Conv(ConvWeights::upload(ctx, &wt, None, co, chans, k)?)
                    } else {
                        Params::None
                    };
                    (p, t)
                }
                Op::Linear { out_features, weight, bias } => {
                    let (o, i) = (*out_features, in_shape().numel() as u32);
                    let w = weights.tensor(weight, &[o as usize, i as usize])?;
                    let b = match bias {
                        Some(b) => Some(&weights.tensor(b, &[o as usize])?.data[..]),
                        None => None,
                    };
                    let p = Params::Linear(LinearWeights::upload(ctx, &w.data, b, o, i)?);
                    let t = if node.code_dependent { Params::Linear(LinearWeights::upload(ctx, &w.data, None, o, i)?) } else { Params::None };
                    (p, t)
                }
                Op::Constant { weight } => {
                    let s = node.shape;
                    let v = weights.tensor(weight, &[s.c as usize, s.h as usize, s.w as usize])?;
                    (Params::Constant(Tensor::upload(ctx, s, &v.data)?), Params::None)
                }
                _ => (Params::None, Params::None),
            };
            params.push(p);
            tangent_params.push(t);
        }

        let mut gated_heads: Vec<Option<GatedHead>> = (0..arch.nodes.len()).map(|_| None).collect();
        let mut fused_away = vec![false; arch.nodes.len()];
        for &p in &arch.prox {
            let Some((chain, source, lin, gate)) = find_gated_head(&arch, &consumers, p) else { continue };
            let (w, _) = conv_tensors(&arch, weights, p)?;
            let (head, gated) = tangent_conv_weights(&arch, &arch.nodes[p], w);
            let (w, _) = conv_tensors(&arch, weights, lin)?;
            let (inner, tangent_channels) = tangent_conv_weights(&arch, &arch.nodes[lin], w);
            let (c_n, k_n) = (gated as usize, tangent_channels as usize);
            if inner.len() != c_n * k_n {
                return Err(Error::weights(
                    format!("gated head {}", arch.nodes[p].name),
                    format!("inner conv of {} weights for {c_n} gated channels", inner.len()),
                ));
            }
            let mut folded = Vec::with_capacity(k_n * c_n);
            for k in 0..k_n {
                for c in 0..c_n {
                    folded.push(head[c] * inner[c * k_n + k]);
                }
            }
            let folded = ConvWeights::upload(ctx, &folded, None, tangent_channels, gated, 1)?;
            let ones = Tensor::upload(ctx, Shape::new(1, tangent_channels, 1, 1), &vec![1.0; k_n])?;
            // The JVP forms neither the chain's tangents nor runs the head as a conv, so their
            // tangent weights are not kept (the inner conv's and the head's are in `folded`).
            for i in chain {
                fused_away[i] = true;
                tangent_params[i] = Params::None;
            }
            tangent_params[p] = Params::None;
            gated_heads[p] = Some(GatedHead { source, gate, folded, ones });
        }

        let mut fused_heads: Vec<Option<FusedHead>> = (0..arch.nodes.len()).map(|_| None).collect();
        for (p, found) in found_heads {
            let conv = |i: usize| -> Result<(Vec<f32>, Vec<f32>, u32)> {
                let (w, b) = conv_tensors(&arch, weights, i)?;
                let b = b.map_or_else(|| vec![0.0; arch.nodes[i].shape.c as usize], <[f32]>::to_vec);
                Ok((w.to_vec(), b, arch.shape_of(arch.nodes[i].inputs[0]).c))
            };
            let c = arch.nodes[found.gate].shape.c;
            let gate = conv(found.gate)?;
            let lin = if found.lin_fused { Some(conv(found.lin)?) } else { None };
            let side = found.side.map(conv).transpose()?;
            let (head_w, head_b, _) = conv(p)?;
            // The head's weights in its concat's order: [h, base] or [base, h].
            let split = if found.h_first { c as usize } else { head_w.len() - c as usize };
            let (first, second) = head_w.split_at(split);
            let (head_h, head_base) = if found.h_first { (first, second) } else { (second, first) };
            let params = GatedHeadParams {
                channels: c,
                lin: lin.as_ref().map(as_conv),
                gate: as_conv(&gate),
                head_h,
                head_base,
                head_bias: head_b[0],
                side: side.as_ref().map(as_conv),
            };
            let x = if found.lin_fused { arch.nodes[found.lin].inputs[0] } else { Source::Node(found.lin) };
            fused_heads[p] = Some(FusedHead {
                x,
                y: arch.nodes[found.gate].inputs[0],
                base: found.base,
                gate: found.gate,
                mul: found.mul,
                write_h: consumers[found.mul] > 1,
                side: found.side,
                weights: GatedHeadWeights::upload(ctx, &params)?,
            });
        }

        let constant_tangent = constant_tangent_nodes(&arch, &fused_away, &gated_heads);
        let mut gated_convs: Vec<Option<GatedConv>> = (0..arch.nodes.len()).map(|_| None).collect();
        for lin in 0..arch.nodes.len() {
            let Params::Conv(w) = &tangent_params[lin] else { continue };
            let Some((mul, gate, head)) = find_gated_conv(&arch, &consumers, &constant_tangent, &fused_away, &gated_heads, lin) else { continue };
            let head = match head {
                Some(p) if w.total_groups == 1 => {
                    let (hw, _) = conv_tensors(&arch, weights, p)?;
                    let (hw, _) = tangent_conv_weights(&arch, &arch.nodes[p], hw);
                    Some((p, Tensor::upload(ctx, Shape::new(1, hw.len() as u32, 1, 1), &hw)?))
                }
                _ => None,
            };
            // The head's tangent is the gated conv's sum: its own tangent weights are not kept.
            if let Some((p, _)) = &head {
                tangent_params[*p] = Params::None;
            }
            let bilinear = find_bilinear_source(&arch, &constant_tangent, &fused_away, &gated_heads, lin);
            let bilinear_source = bilinear.map(|(skipped, source)| {
                for i in skipped {
                    fused_away[i] = true;
                }
                source
            });
            gated_convs[lin] = Some(GatedConv { mul, gate, head, bilinear_source });
        }
        let n = arch.code_size as usize;
        let mut identity = vec![0.0f32; n * n];
        for i in 0..n {
            identity[i * n + i] = 1.0;
        }
        let mut network = Network {
            zero_code: Tensor::upload(ctx, Shape::new(1, arch.code_size, 1, 1), &vec![0.0; n])?,
            unit: Tensor::upload(ctx, Shape::new(1, 1, 1, 1), &[1.0])?,
            code_tangents: Tensor::upload(ctx, Shape::new(arch.code_size, arch.code_size, 1, 1), &identity)?,
            avg_depth: weights.avg_depth,
            reproj_avg_px: weights.reproj_avg_px,
            input_fill: weights.input_fill,
            flip_average: false,
            arch,
            params,
            tangent_params,
            placement,
            gated_heads,
            fused_away,
            upsampled_convs,
            skipped,
            fused_heads,
            in_fused_head,
            constant_tangent,
            constant_tangents: Vec::new(),
            gated_convs,
        };
        network.constant_tangents = network.compute_constant_tangents(ctx)?;
        Ok(network)
    }

    /// Runs the constant part of the JVP once and keeps the tangents that varying nodes, fused
    /// heads or the outputs read.
    fn compute_constant_tangents(&self, ctx: &GpuContext) -> Result<Vec<Option<Tensor>>> {
        let mut rec = ctx.recorder("constant tangents");
        let mut tangents = self.record_tangents(ctx, &mut rec, Pass::Constant)?;
        rec.submit();
        let is_varying = |j: usize| self.arch.nodes[j].code_dependent && !self.constant_tangent[j] && !self.fused_away[j];
        let mut read = vec![false; tangents.len()];
        for j in 0..self.arch.nodes.len() {
            if is_varying(j) {
                for s in self.tangent_inputs(j) {
                    if let Source::Node(i) = s {
                        read[i] = true;
                    }
                }
            }
        }
        for &p in &self.arch.prox {
            read[p] = true;
        }
        for (t, read) in tangents.iter_mut().zip(read) {
            if !read {
                *t = None;
            }
        }
        Ok(tangents)
    }

    pub fn code_size(&self) -> u32 {
        self.arch.code_size
    }

    /// Names of the output heads whose Jacobian runs fused ([`record_gated_head_jvp`]).
    pub fn fused_jacobian_heads(&self) -> Vec<&str> {
        self.gated_heads.iter().zip(&self.arch.nodes).filter(|(h, _)| h.is_some()).map(|(_, n)| n.name.as_str()).collect()
    }

    /// Names of the nodes whose tangents are computed once, at load ([`constant_tangent_nodes`]).
    pub fn constant_tangent_nodes(&self) -> Vec<&str> {
        self.arch.nodes.iter().zip(&self.constant_tangent).filter(|(_, &c)| c).map(|(n, _)| n.name.as_str()).collect()
    }

    /// Names of the convs whose JVP runs gated ([`GatedConv`]), each with its head, if any.
    pub fn gated_tangent_convs(&self) -> Vec<(&str, Option<&str>)> {
        let name = |i: usize| self.arch.nodes[i].name.as_str();
        self.gated_convs.iter().enumerate().filter_map(|(i, g)| Some((name(i), g.as_ref()?.head.as_ref().map(|(p, _)| name(*p))))).collect()
    }

    /// Names of the gated tangent convs that read their input's bilinear upsampling from its source
    /// ([`record_conv2d_gated_bilinear`]).
    pub fn gated_tangent_convs_over_bilinear_sources(&self) -> Vec<&str> {
        let name = |i: usize| self.arch.nodes[i].name.as_str();
        self.gated_convs.iter().enumerate().filter(|(_, g)| g.as_ref().is_some_and(|g| g.bilinear_source.is_some())).map(|(i, _)| name(i)).collect()
    }

    /// Names of the output heads whose level runs as one gated-head kernel in the forward
    /// ([`record_gated_head`]), each with the log b head computed beside it, if any.
    pub fn fused_forward_heads(&self) -> Vec<(&str, Option<&str>)> {
        let name = |i: usize| self.arch.nodes[i].name.as_str();
        self.fused_heads.iter().enumerate().filter_map(|(i, h)| h.as_ref().map(|h| (name(i), h.side.map(name)))).collect()
    }

    /// Names of the 3x3 convs that read a nearest upsampling's source directly
    /// ([`record_conv2d_upsampled`]; the upsampling is not run).
    pub fn convs_over_upsampled_sources(&self) -> Vec<&str> {
        self.upsampled_convs.iter().zip(&self.arch.nodes).filter(|(u, _)| u.is_some()).map(|(_, n)| n.name.as_str()).collect()
    }

    /// `[1, channels, height, width]` of the network input.
    pub fn input_shape(&self) -> Shape {
        self.arch.shape_of(Source::Input)
    }

    pub fn levels(&self) -> usize {
        self.arch.prox.len()
    }

    /// The all-zero code, on the device.
    pub fn zero_code(&self) -> &Tensor {
        &self.zero_code
    }

    /// Records the forward pass at `code` (`[1, code_size]`).
    pub fn record_forward(&self, ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, code: &Tensor) -> Result<ForwardOutputs> {
        if input.shape != self.input_shape() {
            return Err(Error::invalid("network input", format!("shape {}, the network takes {}", input.shape, self.input_shape())));
        }
        if code.shape.numel() != self.arch.code_size as usize || code.shape.n != 1 {
            return Err(Error::invalid("code", format!("shape {}, expected {} values", code.shape, self.arch.code_size)));
        }
        let code = code.reshaped(Shape::new(1, self.arch.code_size, 1, 1))?;
        let mut values: Vec<Tensor> = Vec::with_capacity(self.arch.nodes.len());
        // Concat buffers exist before their producers run.
        let mut concat_buffers: Vec<Option<Tensor>> = self.arch.nodes.iter().map(|n| (n.op == Op::Concat).then(|| Tensor::empty(ctx, n.shape))).collect();
        for (i, node) in self.arch.nodes.iter().enumerate() {
            let src = |s: Source| -> Tensor {
                match s {
                    Source::Input => input.clone(),
                    Source::Code => code.clone(),
                    Source::Node(j) => values[j].clone(),
                }
            };
            if let Params::Constant(value) = &self.params[i] {
                values.push(value.clone());
                continue;
            }
            let out = match self.placement[i] {
                Some((k, off)) => concat_buffers[k].as_ref().expect("concat buffer").channels(off, node.shape.c),
                None if node.op == Op::Concat => concat_buffers[i].take().expect("concat buffer"),
                None => Tensor::empty(ctx, node.shape),
            };
            if let Some(head) = &self.fused_heads[i] {
                let outputs =
                    GatedHeadOutputs { gate: &values[head.gate], h: head.write_h.then(|| &values[head.mul]), prox: &out, side: head.side.map(|j| &values[j]) };
                record_gated_head(ctx, rec, &src(head.x), &src(head.y), &src(head.base), &head.weights, &outputs)?;
                values.push(out);
                continue;
            }
            let value = match (&node.op, &self.params[i]) {
                (_, _) if self.skipped[i] || self.in_fused_head[i] => out,
                (Op::Conv2d { act, .. }, Params::Conv(w)) if self.upsampled_convs[i].is_some() => {
                    let up = self.upsampled_convs[i].expect("checked");
                    record_conv2d_upsampled(ctx, rec, &src(node.inputs[0]), &src(self.arch.nodes[up].inputs[0]), w, *act, &out)?;
                    out
                }
                (Op::Conv2d { stride, act, .. }, Params::Conv(w)) => {
                    record_conv2d(ctx, rec, &src(node.inputs[0]), w, *stride, *act, &out)?;
                    out
                }
                (Op::Linear { .. }, Params::Linear(w)) => {
                    record_linear(ctx, rec, &src(node.inputs[0]), w, &out)?;
                    out
                }
                (Op::Reshape { c, h, w }, _) => src(node.inputs[0]).reshaped(Shape::new(1, *c, *h, *w))?,
                (Op::Upsample2x(mode), _) => {
                    record_upsample2x(ctx, rec, &src(node.inputs[0]), *mode, &out)?;
                    out
                }
                (Op::Concat, _) => {
                    let mut offset = 0;
                    for s in &node.inputs {
                        let c = self.arch.shape_of(*s).c;
                        let placed = matches!(s, Source::Node(j) if self.placement[*j].map(|p| p.0) == Some(i));
                        if !placed {
                            record_eltwise(ctx, rec, Eltwise::Copy, &src(*s), None, &out.channels(offset, c))?;
                        }
                        offset += c;
                    }
                    out
                }
                (Op::Mul, _) => {
                    record_eltwise(ctx, rec, Eltwise::Mul, &src(node.inputs[0]), Some(&src(node.inputs[1])), &out)?;
                    out
                }
                (Op::Act(act), _) => {
                    record_eltwise(ctx, rec, Eltwise::Act(*act), &src(node.inputs[0]), None, &out)?;
                    out
                }
                (Op::CodeBasis, _) => {
                    record_code_basis(ctx, rec, &src(node.inputs[0]), &src(node.inputs[1]), &out)?;
                    out
                }
                _ => unreachable!("parameters are built per op in Network::new"),
            };
            values.push(value);
        }
        Ok(ForwardOutputs {
            prox: self.arch.prox.iter().map(|&i| values[i].clone()).collect(),
            log_b: self.arch.log_b.iter().map(|&i| values[i].clone()).collect(),
            values,
        })
    }

    /// Records the Jacobian `dp/dc` at every level by forward-mode JVPs of the code-dependent
    /// nodes, all `code_size` tangents batched. Needs the forward's gates (`fwd`); since the decoder
    /// is affine in the code, the code `fwd` was run at does not matter.
    pub fn record_jacobian(&self, ctx: &GpuContext, rec: &mut Recorder, fwd: &ForwardOutputs) -> Result<Vec<Tensor>> {
        let levels = self.record_jacobian_for_window(ctx, rec, fwd, &[])?;
        Ok(levels.into_iter().map(|j| j.dense().expect("no level deferred").clone()).collect())
    }

    /// [`Network::record_jacobian`] for a window with `iterations` per level (fine to coarse):
    /// the levels with none are deferred where the network allows it ([`Network::deferrable_levels`]).
    pub fn record_jacobian_for_window(&self, ctx: &GpuContext, rec: &mut Recorder, fwd: &ForwardOutputs, iterations: &[u32]) -> Result<Vec<Jacobian>> {
        let gates = self.record_tangent_gates(ctx, rec, fwd)?;
        let deferred: Vec<usize> = self.deferrable_levels().into_iter().filter(|&l| iterations.get(l) == Some(&0)).map(|l| self.arch.prox[l]).collect();
        let tangents = self.record_tangents(ctx, rec, Pass::Jacobian { gates: &gates, skip: &deferred })?;
        Ok(self
            .arch
            .prox
            .iter()
            .map(|&p| match deferred.contains(&p) {
                false => Jacobian::Dense(tangents[p].clone().expect("prox depends on the code")),
                true => Jacobian::Deferred(DeferredJacobian {
                    node: p,
                    parts: vec![gates.clone()],
                    shape: Shape { n: self.arch.code_size, ..self.arch.nodes[p].shape },
                }),
            })
            .collect())
    }

    /// Levels whose Jacobian can be deferred: those whose output is a gated head's JVP
    /// ([`record_gated_head_jvp`]) that no other tangent reads, with no code basis on the way
    /// (its tangent along a code is not a view). v2: level 0.
    pub fn deferrable_levels(&self) -> Vec<usize> {
        let read = |p: usize| tangent_readers(&self.arch, &self.gated_heads, p) > 0;
        let through_basis = |p: usize| self.tangent_ancestors(p).iter().zip(&self.arch.nodes).any(|(&a, n)| a && n.op == Op::CodeBasis);
        self.arch.prox.iter().enumerate().filter(|&(_, &p)| self.gated_heads[p].is_some() && !read(p) && !through_basis(p)).map(|(l, _)| l).collect()
    }

    /// Records `J c` at a deferred level for a `[1, code_size]` code: `[1, 1, H, W]`, with the
    /// `[1]` code 1 that decodes it as a 1-dimensional Jacobian (`p0 + (J c) 1`), so that callers
    /// decode both kinds of level with one kernel. `None` for a dense level. `J c` is the JVP
    /// along `c` alone: every tangent recorded for one direction instead of `code_size`.
    pub fn record_code_product(&self, ctx: &GpuContext, rec: &mut Recorder, jacobian: &Jacobian, code: &Tensor) -> Result<Option<(Tensor, Tensor)>> {
        let Jacobian::Deferred(d) = jacobian else { return Ok(None) };
        if code.shape.numel() != self.arch.code_size as usize {
            return Err(Error::invalid("code", format!("{} values for a Jacobian of {} code dimensions", code.shape.numel(), self.arch.code_size)));
        }
        let code = code.reshaped(Shape::new(1, self.arch.code_size, 1, 1))?;
        Ok(Some((self.record_along(ctx, rec, d, &code)?, self.unit.clone())))
    }

    /// Records a level's dense `J` (a dense level: itself, no work); a deferred level's is the
    /// dense prediction's bit for bit, at about the cost of the Jacobian pass.
    pub fn record_dense_jacobian(&self, ctx: &GpuContext, rec: &mut Recorder, jacobian: &Jacobian) -> Result<Tensor> {
        match jacobian {
            Jacobian::Dense(t) => Ok(t.clone()),
            Jacobian::Deferred(d) => self.record_along(ctx, rec, d, &self.code_tangents),
        }
    }

    /// The deferred level's tangent along the directions of `code` (`[n, code_size, 1, 1]`), flip
    /// averaged as the prediction was.
    fn record_along(&self, ctx: &GpuContext, rec: &mut Recorder, d: &DeferredJacobian, code: &Tensor) -> Result<Tensor> {
        let needed = self.tangent_ancestors(d.node);
        let mut parts = Vec::with_capacity(d.parts.len());
        for gates in &d.parts {
            if gates.values.len() != self.arch.nodes.len() {
                return Err(Error::invalid("deferred Jacobian", "made by another network"));
            }
            let tangents = self.record_tangents(ctx, rec, Pass::Along { gates, code, needed: &needed })?;
            parts.push(tangents[d.node].clone().expect("the deferred node is needed"));
        }
        if parts.len() == 1 {
            return Ok(parts.remove(0));
        }
        let out = Tensor::empty(ctx, parts[0].shape);
        record_flip_average(ctx, rec, &parts[0], &parts[1], &out)?;
        Ok(out)
    }

    /// The sources node `i`'s tangent is computed from (a gated head's: its low-resolution
    /// source, past the nodes it fuses).
    fn tangent_inputs(&self, i: usize) -> impl Iterator<Item = Source> + '_ {
        tangent_inputs(&self.arch, &self.gated_heads, i)
    }

    /// Per node: whether node `p`'s tangent depends on its tangent (`p` included).
    fn tangent_ancestors(&self, p: usize) -> Vec<bool> {
        let mut needed = vec![false; self.arch.nodes.len()];
        needed[p] = true;
        for i in (0..=p).rev() {
            if needed[i] {
                for s in self.tangent_inputs(i).collect::<Vec<_>>() {
                    if let Source::Node(j) = s {
                        needed[j] = true;
                    }
                }
            }
        }
        needed
    }

    /// What the varying tangents read from `fwd` ([`TangentGates`]): the forward's values they
    /// multiply by, and each gated head's gate with the head's weights folded in.
    fn record_tangent_gates(&self, ctx: &GpuContext, rec: &mut Recorder, fwd: &ForwardOutputs) -> Result<TangentGates> {
        let mut values = vec![None; self.arch.nodes.len()];
        let mut folded = vec![None; self.arch.nodes.len()];
        for (i, node) in self.arch.nodes.iter().enumerate() {
            if !node.code_dependent || self.constant_tangent[i] || self.fused_away[i] {
                continue;
            }
            if let Some(head) = &self.gated_heads[i] {
                let gate = &fwd.values[head.gate];
                let g = Tensor::empty(ctx, Shape::new(1, head.folded.cout, gate.shape.h, gate.shape.w));
                record_conv2d(ctx, rec, gate, &head.folded, 1, Activation::None, &g)?;
                folded[i] = Some(g);
            } else if let Some(gated) = &self.gated_convs[i] {
                values[gated.gate] = Some(fwd.values[gated.gate].clone());
            } else if matches!(node.op, Op::Mul | Op::CodeBasis) {
                for s in &node.inputs {
                    if let Source::Node(j) = *s {
                        if !self.arch.depends_on_code(*s) {
                            values[j] = Some(fwd.values[j].clone());
                        }
                    }
                }
            }
        }
        Ok(TangentGates { values, folded })
    }

    /// Records the tangents of the code-dependent nodes that `pass` asks for.
    fn record_tangents(&self, ctx: &GpuContext, rec: &mut Recorder, pass: Pass) -> Result<Vec<Option<Tensor>>> {
        let batch = self.batch(pass);
        let mut tangents: Vec<Option<Tensor>> = Vec::with_capacity(self.arch.nodes.len());
        // Tangents a gated conv recorded ahead of their nodes' turn (the product, the head).
        let mut ahead: Vec<Option<Tensor>> = vec![None; self.arch.nodes.len()];
        for (i, node) in self.arch.nodes.iter().enumerate() {
            let wanted = node.code_dependent
                && !self.fused_away[i]
                && match pass {
                    Pass::Constant => self.constant_tangent[i],
                    Pass::Jacobian { skip, .. } => !skip.contains(&i),
                    Pass::Along { needed, .. } => needed[i],
                };
            let value = match (pass, ahead[i].take(), &self.gated_convs[i]) {
                _ if !wanted => None,
                (Pass::Jacobian { .. }, _, _) if self.constant_tangent[i] => self.constant_tangents[i].clone(),
                (_, Some(t), _) => Some(t),
                (_, None, Some(gated)) => {
                    let Params::Conv(w) = &self.tangent_params[i] else { unreachable!("a gated conv has tangent weights") };
                    let Op::Conv2d { stride, .. } = node.op else { unreachable!("a gated conv is a conv") };
                    let out = Tensor::empty(ctx, Shape { n: batch, ..node.shape });
                    let head = gated.head.as_ref().map(|(p, hw)| (*p, hw, Tensor::empty(ctx, Shape { n: batch, ..self.arch.nodes[*p].shape })));
                    let gate = ConvGate { gate: self.gate_value(pass, gated.gate), head: head.as_ref().map(|(_, hw, out)| (*hw, out)) };
                    match gated.bilinear_source {
                        Some(s) => record_conv2d_gated_bilinear(ctx, rec, &self.tangent_of(s, &tangents, pass), w, Activation::None, &gate, &out)?,
                        None => record_conv2d_gated(ctx, rec, &self.tangent_of(node.inputs[0], &tangents, pass), w, stride, Activation::None, &gate, &out)?,
                    }
                    ahead[gated.mul] = Some(out);
                    if let Some((p, _, out)) = head {
                        ahead[p] = Some(out);
                    }
                    None
                }
                (_, None, None) => Some(self.record_tangent(ctx, rec, i, &tangents, pass)?),
            };
            tangents.push(value);
        }
        Ok(tangents)
    }

    /// Tangents per node in `pass`: one per code dimension, or one per direction.
    fn batch(&self, pass: Pass) -> u32 {
        match pass {
            Pass::Along { code, .. } => code.shape.n,
            _ => self.arch.code_size,
        }
    }

    /// The forward value node `j` a varying tangent reads.
    fn gate_value<'a>(&self, pass: Pass<'a>, j: usize) -> &'a Tensor {
        match pass {
            Pass::Jacobian { gates, .. } | Pass::Along { gates, .. } => gates.values[j].as_ref().expect("a gate kept for the tangents"),
            Pass::Constant => unreachable!("a constant tangent reads no gate"),
        }
    }

    /// The tangent of `s`, from the nodes' tangents so far.
    fn tangent_of(&self, s: Source, tangents: &[Option<Tensor>], pass: Pass) -> Tensor {
        match (s, pass) {
            (Source::Code, Pass::Along { code, .. }) => code.clone(),
            (Source::Code, _) => self.code_tangents.clone(),
            (Source::Node(j), _) => tangents[j].clone().expect("tangent of a code-dependent node"),
            (Source::Input, _) => unreachable!("the input does not depend on the code"),
        }
    }

    /// Records node `i`'s tangent from its inputs' (`tangents`).
    fn record_tangent(&self, ctx: &GpuContext, rec: &mut Recorder, i: usize, tangents: &[Option<Tensor>], pass: Pass) -> Result<Tensor> {
        let t = self.batch(pass);
        let node = &self.arch.nodes[i];
        let tan = |s: Source| self.tangent_of(s, tangents, pass);
        let batched = |s: Shape| Shape { n: t, ..s };
        if let Some(head) = &self.gated_heads[i] {
            let folded = match pass {
                Pass::Jacobian { gates, .. } | Pass::Along { gates, .. } => gates.folded[i].as_ref().expect("a gated head's folded gate"),
                Pass::Constant => unreachable!("a gated head's tangent is not constant"),
            };
            let out = Tensor::empty(ctx, batched(node.shape));
            record_gated_head_jvp(ctx, rec, &tan(head.source), folded, &head.ones, &out)?;
            return Ok(out);
        }
        let value = match (&node.op, &self.tangent_params[i]) {
            (Op::Conv2d { stride, .. }, Params::Conv(w)) => {
                let out = Tensor::empty(ctx, batched(node.shape));
                record_conv2d(ctx, rec, &tan(node.inputs[0]), w, *stride, Activation::None, &out)?;
                out
            }
            (Op::Linear { .. }, Params::Linear(w)) => {
                let out = Tensor::empty(ctx, batched(node.shape));
                record_linear(ctx, rec, &tan(node.inputs[0]), w, &out)?;
                out
            }
            (Op::Reshape { c, h, w }, _) => tan(node.inputs[0]).reshaped(Shape::new(t, *c, *h, *w))?,
            (Op::Upsample2x(mode), _) => {
                let out = Tensor::empty(ctx, batched(node.shape));
                record_upsample2x(ctx, rec, &tan(node.inputs[0]), *mode, &out)?;
                out
            }
            (Op::Concat, _) => {
                // The tangent holds only the code-dependent inputs, in order (see code_channels).
                let dependent: Vec<Source> = node.inputs.iter().copied().filter(|&s| self.arch.depends_on_code(s)).collect();
                if dependent.len() == 1 {
                    tan(dependent[0])
                } else {
                    let c: u32 = dependent.iter().map(|&s| tan(s).shape.c).sum();
                    let out = Tensor::empty(ctx, Shape::new(t, c, node.shape.h, node.shape.w));
                    let mut offset = 0;
                    for s in dependent {
                        let ts = tan(s);
                        record_eltwise(ctx, rec, Eltwise::Copy, &ts, None, &out.channels(offset, ts.shape.c))?;
                        offset += ts.shape.c;
                    }
                    out
                }
            }
            (Op::Mul, _) => {
                let (a, b) = (node.inputs[0], node.inputs[1]);
                let (varying, constant) = if self.arch.depends_on_code(a) { (a, b) } else { (b, a) };
                let factor = match constant {
                    Source::Node(j) => self.gate_value(pass, j).clone(),
                    _ => return Err(Error::invalid("network graph", format!("node '{}': gate must be a node", node.name))),
                };
                let ta = tan(varying);
                let out = Tensor::empty(ctx, ta.shape);
                record_eltwise(ctx, rec, Eltwise::Mul, &ta, Some(&factor), &out)?;
                out
            }
            (Op::Act(_), _) => tan(node.inputs[0]), // affinity check: only "none" gets here
            (Op::CodeBasis, _) if matches!(pass, Pass::Along { .. }) => {
                unreachable!("deferrable_levels: no code basis on a deferred level's way")
            }
            (Op::CodeBasis, _) => {
                // Along code dimension k the tangent is basis_k itself: the forward's basis
                // seen as `[code_size, 1, H, W]`, no work (a copy only for a channel view).
                let basis = match node.inputs[0] {
                    Source::Node(j) => self.gate_value(pass, j).clone(),
                    _ => unreachable!("graph check: the basis is a node's output"),
                };
                let basis = if basis.is_contiguous() {
                    basis
                } else {
                    let copy = Tensor::empty(ctx, basis.shape);
                    record_eltwise(ctx, rec, Eltwise::Copy, &basis, None, &copy)?;
                    copy
                };
                basis.reshaped(Shape::new(t, 1, node.shape.h, node.shape.w))?
            }
            _ => unreachable!("tangent parameters are built per op in Network::new"),
        };
        Ok(value)
    }

    /// Runs the forward pass at `code` in one submit; returns proximity and log b, fine to coarse.
    pub fn forward(&self, ctx: &GpuContext, input: &Tensor, code: &Tensor) -> Result<ForwardOutputs> {
        let mut rec = ctx.recorder("forward");
        let out = self.record_forward(ctx, &mut rec, input, code)?;
        rec.submit();
        Ok(out)
    }

    /// Records the zero-code forward and the dense Jacobian at every level.
    pub fn record_predict(&self, ctx: &GpuContext, rec: &mut Recorder, input: &Tensor) -> Result<Prediction> {
        self.record_predict_for_window(ctx, rec, input, &[])
    }

    /// Records what a keyframe refined with `iterations` per level (fine to coarse) needs: the
    /// zero-code forward and the Jacobian, deferred ([`Jacobian::Deferred`]) at the levels with
    /// no iterations where the network allows it ([`Network::deferrable_levels`]). Decoding a
    /// code there costs a 1-tangent JVP; v2's level 0 saves about half of the Jacobian.
    pub fn record_predict_for_window(&self, ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, iterations: &[u32]) -> Result<Prediction> {
        self.record_prediction(ctx, rec, input, Some(iterations))
    }

    /// Records the zero-code forward alone (`jacobian` left empty): all a keyframe needs when its
    /// code is never refined, at about half the cost of [`Network::record_predict`].
    pub fn record_zero_code_prediction(&self, ctx: &GpuContext, rec: &mut Recorder, input: &Tensor) -> Result<Prediction> {
        self.record_prediction(ctx, rec, input, None)
    }

    /// `window`: the window's iterations per level ([`Network::record_jacobian_for_window`]);
    /// `None`: no Jacobian.
    fn record_prediction(&self, ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, window: Option<&[u32]>) -> Result<Prediction> {
        let plain = self.record_plain_prediction(ctx, rec, input, window)?;
        if !self.flip_average {
            return Ok(plain);
        }
        // The network is not mirror-symmetric (nor is v2's code grid), so the mirror image gives a
        // second estimate; trained with flips, it is about as good, and the mean is better.
        let mirrored_input = Tensor::empty(ctx, input.shape);
        record_flip_x(ctx, rec, input, &mirrored_input)?;
        let mirrored = self.record_plain_prediction(ctx, rec, &mirrored_input, window)?;
        let average = |rec: &mut Recorder, a: &Tensor, b: &Tensor| -> Result<Tensor> {
            let out = Tensor::empty(ctx, a.shape);
            record_flip_average(ctx, rec, a, b, &out)?;
            Ok(out)
        };
        let average_all =
            |rec: &mut Recorder, a: &[Tensor], b: &[Tensor]| -> Result<Vec<Tensor>> { a.iter().zip(b).map(|(a, b)| average(rec, a, b)).collect() };
        let jacobian = plain
            .jacobian
            .into_iter()
            .zip(mirrored.jacobian)
            .map(|pair| match pair {
                (Jacobian::Dense(a), Jacobian::Dense(b)) => Ok(Jacobian::Dense(average(rec, &a, &b)?)),
                (Jacobian::Deferred(a), Jacobian::Deferred(b)) => Ok(Jacobian::Deferred(DeferredJacobian { parts: [a.parts, b.parts].concat(), ..a })),
                _ => unreachable!("both predictions defer the same levels"),
            })
            .collect::<Result<_>>()?;
        Ok(Prediction { prox0: average_all(rec, &plain.prox0, &mirrored.prox0)?, log_b: average_all(rec, &plain.log_b, &mirrored.log_b)?, jacobian })
    }

    fn record_plain_prediction(&self, ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, window: Option<&[u32]>) -> Result<Prediction> {
        let fwd = self.record_forward(ctx, rec, input, &self.zero_code)?;
        let jacobian = match window {
            Some(iterations) => self.record_jacobian_for_window(ctx, rec, &fwd, iterations)?,
            None => Vec::new(),
        };
        Ok(Prediction { prox0: fwd.prox, log_b: fwd.log_b, jacobian })
    }

    /// [`Network::record_predict`] in one submit.
    pub fn predict(&self, ctx: &GpuContext, input: &Tensor) -> Result<Prediction> {
        let mut rec = ctx.recorder("predict");
        let p = self.record_predict(ctx, &mut rec, input)?;
        rec.submit();
        Ok(p)
    }
}

/// A conv node's weight `[co, ci, k, k]` and bias `[co]` (if any), checked against the graph's shapes.
fn conv_tensors<'a>(arch: &Architecture, weights: &'a Weights, i: usize) -> Result<(&'a [f32], Option<&'a [f32]>)> {
    let Op::Conv2d { out_channels: co, kernel: k, weight, bias, .. } = &arch.nodes[i].op else { unreachable!("a conv node") };
    let ci = arch.shape_of(arch.nodes[i].inputs[0]).c;
    let w = weights.tensor(weight, &[*co as usize, ci as usize, *k as usize, *k as usize])?;
    let b = bias.as_ref().map(|b| weights.tensor(b, &[*co as usize])).transpose()?;
    Ok((&w.data, b.map(|b| &b.data[..])))
}

/// The JVP weights of a code-dependent conv: only the weight columns of its code-dependent input
/// channels (`[co, chans, k, k]`), and how many channels those are.
fn tangent_conv_weights(arch: &Architecture, node: &super::graph::Node, w: &[f32]) -> (Vec<f32>, u32) {
    let Op::Conv2d { out_channels: co, kernel: k, .. } = &node.op else { unreachable!("a conv node") };
    let ci = arch.shape_of(node.inputs[0]).c as usize;
    let chans = code_channels(arch, node.inputs[0]);
    let kk = (k * k) as usize;
    let mut wt = Vec::with_capacity(*co as usize * chans.len() * kk);
    for o in 0..*co as usize {
        for &c in &chans {
            let base = (o * ci + c as usize) * kk;
            wt.extend_from_slice(&w[base..base + kk]);
        }
    }
    (wt, chans.len() as u32)
}

/// A conv's weights, bias and input channels as [`Conv1x1`] borrows them.
fn as_conv((weight, bias, inputs): &(Vec<f32>, Vec<f32>, u32)) -> Conv1x1<'_> {
    Conv1x1 { weight, bias, inputs: *inputs }
}

/// The nearest x2 upsampling that conv `i` can read through, if `i` is a code-independent 3x3
/// stride-1 conv whose input is a concat, read by nothing else, that starts with that upsampling,
/// itself read by nothing else and written into the concat's buffer.
fn find_upsampled_conv(arch: &Architecture, consumers: &[usize], placement: &[Option<(usize, u32)>], i: usize) -> Option<usize> {
    let node = &arch.nodes[i];
    if !matches!(node.op, Op::Conv2d { kernel: 3, stride: 1, .. }) || node.code_dependent {
        return None;
    }
    let Source::Node(k) = node.inputs[0] else { return None };
    if arch.nodes[k].op != Op::Concat || consumers[k] != 1 || arch.prox.contains(&k) || arch.log_b.contains(&k) {
        return None;
    }
    let Source::Node(u) = arch.nodes[k].inputs[0] else { return None };
    let up = &arch.nodes[u];
    let readable = up.op == Op::Upsample2x(Upsample::Nearest) && consumers[u] == 1 && placement[u] == Some((k, 0)) && !up.code_dependent;
    readable.then_some(u)
}

/// The nodes of a level's gated head ending at prox node `p`, if the forward can run it as one
/// kernel: `p` a 1x1 conv to one channel (no activation) of a concat of exactly `h = mul(lin,
/// gate)` and one code-independent `base`; `gate` a 1x1 stride-1 sigmoid conv, `lin` a stride-1
/// conv without activation (fused too when 1x1), both with C channels, C a multiple of 4. The
/// gate, `lin` and the concat feed only the next node, none of them is an output, and every other
/// reader of `h` comes after `p` (the kernel writes `h` at `p`'s turn). A log b output that is a 1x1
/// conv to one channel (no activation) of the gate's input, read by no node before `p`, is
/// computed beside (`side`).
struct FoundHead {
    lin: usize,
    lin_fused: bool,
    gate: usize,
    mul: usize,
    concat: usize,
    base: Source,
    /// Whether the concat holds `h` before `base`.
    h_first: bool,
    side: Option<usize>,
}

fn find_fused_head(arch: &Architecture, consumers: &[usize], p: usize) -> Option<FoundHead> {
    let is_output = |i: usize| arch.prox.contains(&i) || arch.log_b.contains(&i);
    let conv = |i: usize| match &arch.nodes[i].op {
        Op::Conv2d { kernel, stride: 1, act, out_channels, .. } => Some((*kernel, *act, *out_channels)),
        _ => None,
    };
    if conv(p) != Some((1, Activation::None, 1)) {
        return None;
    }
    let Source::Node(concat) = arch.nodes[p].inputs[0] else { return None };
    let cat = &arch.nodes[concat];
    if cat.op != Op::Concat || cat.inputs.len() != 2 || consumers[concat] != 1 || is_output(concat) {
        return None;
    }
    let is_mul = |s: Source| matches!(s, Source::Node(i) if arch.nodes[i].op == Op::Mul);
    let (h, base, h_first) = if is_mul(cat.inputs[0]) { (cat.inputs[0], cat.inputs[1], true) } else { (cat.inputs[1], cat.inputs[0], false) };
    let Source::Node(mul) = h else { return None };
    if !is_mul(h) || arch.depends_on_code(base) || cat.inputs[0] == cat.inputs[1] || is_output(mul) {
        return None;
    }
    let later_readers_only = arch.nodes.iter().enumerate().all(|(j, n)| j > p || j == concat || !n.inputs.contains(&h));
    let (a, b) = (arch.nodes[mul].inputs[0], arch.nodes[mul].inputs[1]);
    let (Source::Node(a), Source::Node(b)) = (a, b) else { return None };
    let is_gate = |i: usize| conv(i).is_some_and(|(k, act, _)| k == 1 && act == Activation::Sigmoid) && !arch.nodes[i].code_dependent;
    let (gate, lin) = if is_gate(b) {
        (b, a)
    } else if is_gate(a) {
        (a, b)
    } else {
        return None;
    };
    let (lin_kernel, lin_act, c) = conv(lin)?;
    let single_use = |i: usize| consumers[i] == 1 && !is_output(i);
    let fits = lin_act == Activation::None && arch.nodes[gate].shape.c == c && c % 4 == 0 && single_use(gate) && single_use(lin) && gate != lin;
    let y = arch.nodes[gate].inputs[0];
    let read_after_p = |l: usize| arch.nodes.iter().enumerate().all(|(j, n)| j > p || !n.inputs.contains(&Source::Node(l)));
    let side = arch.log_b.iter().copied().find(|&l| conv(l) == Some((1, Activation::None, 1)) && arch.nodes[l].inputs[0] == y && read_after_p(l));
    (fits && later_readers_only).then_some(FoundHead { lin, lin_fused: lin_kernel == 1, gate, mul, concat, base, h_first, side })
}

/// The chain of a gated head ending at prox node `p`, if its JVP can run fused: `p` a 1x1 conv
/// to one channel (no activation) of `mul(lin, gate)`, `lin` a 1x1 stride-1 conv (no activation)
/// of a bilinear x2 upsampling of a code-dependent source, each link possibly through concats
/// with one code-dependent input. Every node between the source and `p` must feed only the next
/// one and be no output, since its tangent is never formed. Returns those nodes, the source, `lin`
/// and the gate. `consumers[i]`: how many node inputs read node i.
fn find_gated_head(arch: &Architecture, consumers: &[usize], p: usize) -> Option<(Vec<usize>, Source, usize, usize)> {
    let is_1x1 = |i: usize, channels: Option<u32>| {
        matches!(&arch.nodes[i].op, Op::Conv2d { kernel: 1, stride: 1, act: Activation::None, out_channels, .. }
            if channels.map_or(true, |c| c == *out_channels))
    };
    let mut chain = Vec::new();
    // Follows `s` through concats with one code-dependent input; each node passed is in the chain.
    let through = |s: Source, chain: &mut Vec<usize>| -> Option<usize> {
        let mut s = s;
        loop {
            let Source::Node(i) = s else { return None };
            if consumers[i] != 1 || arch.prox.contains(&i) || !arch.nodes[i].code_dependent {
                return None;
            }
            chain.push(i);
            if arch.nodes[i].op != Op::Concat {
                return Some(i);
            }
            let mut dependent = arch.nodes[i].inputs.iter().copied().filter(|&x| arch.depends_on_code(x));
            s = dependent.next()?;
            if dependent.next().is_some() {
                return None;
            }
        }
    };
    if !is_1x1(p, Some(1)) || !arch.nodes[p].code_dependent {
        return None;
    }
    let mul = through(arch.nodes[p].inputs[0], &mut chain)?;
    if arch.nodes[mul].op != Op::Mul {
        return None;
    }
    let (a, b) = (arch.nodes[mul].inputs[0], arch.nodes[mul].inputs[1]);
    let (varying, gate) = if arch.depends_on_code(a) { (a, b) } else { (b, a) };
    let Source::Node(gate) = gate else { return None };
    if arch.depends_on_code(Source::Node(gate)) {
        return None;
    }
    let lin = through(varying, &mut chain)?;
    if !is_1x1(lin, None) {
        return None;
    }
    let up = through(arch.nodes[lin].inputs[0], &mut chain)?;
    if arch.nodes[up].op != Op::Upsample2x(Upsample::Bilinear) {
        return None;
    }
    let source = arch.nodes[up].inputs[0];
    arch.depends_on_code(source).then_some((chain, source, lin, gate))
}

/// Per node: whether its tangent is constant, i.e. depends on the weights alone. It is when every
/// code-dependent input's tangent is (the code's is the identity) and the node is linear in them
/// without reading the forward: no gate, no basis, not a fused head.
fn constant_tangent_nodes(arch: &Architecture, fused_away: &[bool], gated_heads: &[Option<GatedHead>]) -> Vec<bool> {
    let mut constant = vec![false; arch.nodes.len()];
    for (i, node) in arch.nodes.iter().enumerate() {
        let linear = matches!(node.op, Op::Conv2d { .. } | Op::Linear { .. } | Op::Reshape { .. } | Op::Upsample2x(_) | Op::Concat | Op::Act(_));
        let inputs_constant = node.inputs.iter().all(|&s| match s {
            Source::Node(j) => !arch.nodes[j].code_dependent || constant[j],
            Source::Code | Source::Input => true,
        });
        constant[i] = node.code_dependent && linear && inputs_constant && !fused_away[i] && gated_heads[i].is_none();
    }
    constant
}

/// The product and gate of conv `lin`'s gated JVP ([`GatedConv`]), and the head over the product
/// if there is one: `lin` a varying code-dependent conv read only by `mul = lin * gate` with
/// `gate` code-independent and of `lin`'s shape; the head a 1x1 conv to one channel (no
/// activation) of a concat of exactly `[mul, base]` or `[base, mul]`, read by nothing else, with
/// `base` code-independent.
fn find_gated_conv(
    arch: &Architecture,
    consumers: &[usize],
    constant: &[bool],
    fused_away: &[bool],
    gated_heads: &[Option<GatedHead>],
    lin: usize,
) -> Option<(usize, usize, Option<usize>)> {
    let varying = |i: usize| arch.nodes[i].code_dependent && !constant[i] && !fused_away[i] && gated_heads[i].is_none();
    if !matches!(arch.nodes[lin].op, Op::Conv2d { .. }) || !varying(lin) || consumers[lin] != 1 || arch.prox.contains(&lin) || arch.log_b.contains(&lin) {
        return None;
    }
    let mul = arch.nodes.iter().position(|n| n.op == Op::Mul && n.inputs.contains(&Source::Node(lin)))?;
    let Some(&Source::Node(gate)) = arch.nodes[mul].inputs.iter().find(|&&s| s != Source::Node(lin)) else { return None };
    if !varying(mul) || arch.nodes[gate].code_dependent || arch.nodes[gate].shape != arch.nodes[lin].shape {
        return None;
    }
    let head = arch.nodes.iter().enumerate().find_map(|(cat, n)| {
        let base = match n.inputs[..] {
            [a, b] if a == Source::Node(mul) => b,
            [a, b] if b == Source::Node(mul) => a,
            _ => return None,
        };
        if n.op != Op::Concat || arch.depends_on_code(base) || consumers[cat] != 1 || arch.prox.contains(&cat) || arch.log_b.contains(&cat) {
            return None;
        }
        let p = arch.nodes.iter().position(|h| h.inputs == [Source::Node(cat)])?;
        let is_head = matches!(arch.nodes[p].op, Op::Conv2d { kernel: 1, stride: 1, act: Activation::None, out_channels: 1, .. });
        (is_head && varying(p)).then_some(p)
    });
    Some((mul, gate, head))
}

/// The sources node `i`'s tangent is computed from (a gated head's: its low-resolution source,
/// past the nodes it fuses).
fn tangent_inputs<'a>(arch: &'a Architecture, gated_heads: &'a [Option<GatedHead>], i: usize) -> impl Iterator<Item = Source> + 'a {
    arch.nodes[i].inputs.iter().copied().chain(gated_heads[i].as_ref().map(|h| h.source))
}

/// How many code-dependent nodes' tangents read node `j`'s tangent.
fn tangent_readers(arch: &Architecture, gated_heads: &[Option<GatedHead>], j: usize) -> usize {
    (0..arch.nodes.len()).filter(|&i| arch.nodes[i].code_dependent && tangent_inputs(arch, gated_heads, i).any(|s| s == Source::Node(j))).count()
}

/// The bilinear x2 upsampling whose tangent is gated conv `lin`'s input tangent (directly or as the
/// only code-dependent input of a concat) and that no other tangent reads: the nodes whose
/// tangents the conv then makes unnecessary, and the upsampling's source. The source's tangent
/// must be varying (recorded per keyframe, not kept from load). Needs a 3x3 stride-1 conv whose
/// output width is a multiple of 8 ([`record_conv2d_gated_bilinear`]).
fn find_bilinear_source(
    arch: &Architecture,
    constant: &[bool],
    fused_away: &[bool],
    gated_heads: &[Option<GatedHead>],
    lin: usize,
) -> Option<(Vec<usize>, Source)> {
    let Op::Conv2d { kernel: 3, stride: 1, .. } = arch.nodes[lin].op else { return None };
    let shape = arch.nodes[lin].shape;
    if shape.w % 8 != 0 || shape.h % 2 != 0 {
        return None;
    }
    let tangent_readers = |j: usize| tangent_readers(arch, gated_heads, j);
    let varying = |i: usize| arch.nodes[i].code_dependent && !constant[i] && !fused_away[i] && gated_heads[i].is_none();
    let mut skipped = Vec::new();
    let Source::Node(mut u) = arch.nodes[lin].inputs[0] else { return None };
    if arch.nodes[u].op == Op::Concat {
        let dependent: Vec<Source> = arch.nodes[u].inputs.iter().copied().filter(|&s| arch.depends_on_code(s)).collect();
        let [Source::Node(only)] = dependent[..] else { return None };
        if tangent_readers(u) != 1 {
            return None;
        }
        skipped.push(u);
        u = only;
    }
    let (Op::Upsample2x(Upsample::Bilinear), [source]) = (&arch.nodes[u].op, &arch.nodes[u].inputs[..]) else { return None };
    let source_varying = matches!(*source, Source::Node(j) if varying(j));
    if !varying(u) || tangent_readers(u) != 1 || !source_varying {
        return None;
    }
    skipped.push(u);
    Some((skipped, *source))
}

/// Channels of `s` that depend on the code, in the order the JVP's tangent of `s` holds them.
fn code_channels(arch: &Architecture, s: Source) -> Vec<u32> {
    match s {
        Source::Input => Vec::new(),
        Source::Code => (0..arch.code_size).collect(),
        Source::Node(i) => {
            let node = &arch.nodes[i];
            if !node.code_dependent {
                return Vec::new();
            }
            if node.op != Op::Concat {
                return (0..node.shape.c).collect();
            }
            let mut chans = Vec::new();
            let mut offset = 0;
            for &inp in &node.inputs {
                chans.extend(code_channels(arch, inp).into_iter().map(|c| c + offset));
                offset += arch.shape_of(inp).c;
            }
            chans
        }
    }
}
