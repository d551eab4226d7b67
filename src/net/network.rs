//! The conditional VAE on the GPU, built from the weights' architecture graph: the forward pass
//! (U-Net features, uncertainty, decoder) and the decoder's Jacobian w.r.t. the code by forward-mode
//! JVPs with all code tangents batched.

use std::path::Path;

use crate::gpu::{GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

use super::graph::{Architecture, Op, Source};
use super::layers::{
    record_code_basis, record_conv2d, record_eltwise, record_linear, record_upsample2x, Activation, ConvWeights, Eltwise,
    LinearWeights,
};
use super::weights::Weights;

/// Device-side parameters of one node.
enum Params {
    None,
    Conv(ConvWeights),
    Linear(LinearWeights),
}

/// The network, ready to run. All weights are uploaded once, at load.
pub struct Network {
    pub arch: Architecture,
    /// Proximity constant `a` (metres) the network was trained with.
    pub avg_depth: f32,
    /// Constant of the reprojection-error input channel (pixels).
    pub reproj_avg_px: f32,
    params: Vec<Params>,
    /// Per code-dependent conv/linear: the same layer without bias, restricted to the input
    /// channels that depend on the code (the JVP).
    tangent_params: Vec<Params>,
    /// Per node: the concat node whose buffer it writes into, and at which channel.
    placement: Vec<Option<(usize, u32)>>,
    zero_code: Tensor,
    /// The code tangents: the identity, `[code_size, code_size]`.
    code_tangents: Tensor,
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
/// (one planar image per code dimension). `p(c) = p0 + J c`.
pub struct Prediction {
    pub prox0: Vec<Tensor>,
    pub log_b: Vec<Tensor>,
    pub jacobian: Vec<Tensor>,
}

impl Network {
    pub fn from_file(ctx: &GpuContext, path: &Path) -> Result<Network> {
        Network::new(ctx, &Weights::load(path)?)
    }

    pub fn new(ctx: &GpuContext, weights: &Weights) -> Result<Network> {
        let arch = weights.arch.clone();
        let mut params = Vec::with_capacity(arch.nodes.len());
        let mut tangent_params = Vec::with_capacity(arch.nodes.len());
        for node in &arch.nodes {
            let in_shape = arch.shape_of(node.inputs[0]);
            let (p, t) = match &node.op {
                Op::Conv2d { out_channels, kernel, weight, bias, .. } => {
                    let (co, ci, k) = (*out_channels, in_shape.c, *kernel);
                    let w = weights.tensor(weight, &[co as usize, ci as usize, k as usize, k as usize])?;
                    let b = match bias {
                        Some(b) => Some(&weights.tensor(b, &[co as usize])?.data[..]),
                        None => None,
                    };
                    let p = Params::Conv(ConvWeights::upload(ctx, &w.data, b, co, ci, k)?);
                    let t = if node.code_dependent {
                        // JVP: keep only the weight columns of code-dependent input channels.
                        let chans = code_channels(&arch, node.inputs[0]);
                        let kk = (k * k) as usize;
                        let mut wt = Vec::with_capacity(co as usize * chans.len() * kk);
                        for o in 0..co as usize {
                            for &c in &chans {
                                let base = (o * ci as usize + c as usize) * kk;
                                wt.extend_from_slice(&w.data[base..base + kk]);
                            }
                        }
                        Params::Conv(ConvWeights::upload(ctx, &wt, None, co, chans.len() as u32, k)?)
                    } else {
                        Params::None
                    };
                    (p, t)
                }
                Op::Linear { out_features, weight, bias } => {
                    let (o, i) = (*out_features, in_shape.numel() as u32);
                    let w = weights.tensor(weight, &[o as usize, i as usize])?;
                    let b = match bias {
                        Some(b) => Some(&weights.tensor(b, &[o as usize])?.data[..]),
                        None => None,
                    };
                    let p = Params::Linear(LinearWeights::upload(ctx, &w.data, b, o, i)?);
                    let t = if node.code_dependent {
                        Params::Linear(LinearWeights::upload(ctx, &w.data, None, o, i)?)
                    } else {
                        Params::None
                    };
                    (p, t)
                }
                _ => (Params::None, Params::None),
            };
            params.push(p);
            tangent_params.push(t);
        }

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
                    let placeable = feeds[i] == 1 && !matches!(arch.nodes[i].op, Op::Reshape { .. } | Op::Concat);
                    if placeable && node.inputs.iter().filter(|&&x| x == *s).count() == 1 {
                        placement[i] = Some((k, offset));
                    }
                }
                offset += arch.shape_of(*s).c;
            }
        }

        let n = arch.code_size as usize;
        let mut identity = vec![0.0f32; n * n];
        for i in 0..n {
            identity[i * n + i] = 1.0;
        }
        Ok(Network {
            zero_code: Tensor::upload(ctx, Shape::new(1, arch.code_size, 1, 1), &vec![0.0; n])?,
            code_tangents: Tensor::upload(ctx, Shape::new(arch.code_size, arch.code_size, 1, 1), &identity)?,
            avg_depth: weights.avg_depth,
            reproj_avg_px: weights.reproj_avg_px,
            arch,
            params,
            tangent_params,
            placement,
        })
    }

    pub fn code_size(&self) -> u32 {
        self.arch.code_size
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
        let mut concat_buffers: Vec<Option<Tensor>> = self
            .arch
            .nodes
            .iter()
            .map(|n| (n.op == Op::Concat).then(|| Tensor::empty(ctx, n.shape)))
            .collect();
        for (i, node) in self.arch.nodes.iter().enumerate() {
            let src = |s: Source| -> Tensor {
                match s {
                    Source::Input => input.clone(),
                    Source::Code => code.clone(),
                    Source::Node(j) => values[j].clone(),
                }
            };
            let out = match self.placement[i] {
                Some((k, off)) => concat_buffers[k].as_ref().expect("concat buffer").channels(off, node.shape.c),
                None if node.op == Op::Concat => concat_buffers[i].take().expect("concat buffer"),
                None => Tensor::empty(ctx, node.shape),
            };
            let value = match (&node.op, &self.params[i]) {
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
        let t = self.arch.code_size;
        let mut tangents: Vec<Option<Tensor>> = Vec::with_capacity(self.arch.nodes.len());
        for (i, node) in self.arch.nodes.iter().enumerate() {
            if !node.code_dependent {
                tangents.push(None);
                continue;
            }
            let tan = |s: Source| -> Tensor {
                match s {
                    Source::Code => self.code_tangents.clone(),
                    Source::Node(j) => tangents[j].clone().expect("tangent of a code-dependent node"),
                    Source::Input => unreachable!("the input does not depend on the code"),
                }
            };
            let batched = |s: Shape| Shape { n: t, ..s };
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
                        Source::Node(j) => fwd.values[j].clone(),
                        _ => return Err(Error::invalid("network graph", format!("node '{}': gate must be a node", node.name))),
                    };
                    let ta = tan(varying);
                    let out = Tensor::empty(ctx, ta.shape);
                    record_eltwise(ctx, rec, Eltwise::Mul, &ta, Some(&factor), &out)?;
                    out
                }
                (Op::Act(_), _) => tan(node.inputs[0]), // affinity check: only "none" gets here
                (Op::CodeBasis, _) => {
                    // Along code dimension k the tangent is basis_k itself: the forward's basis
                    // seen as `[code_size, 1, H, W]`, no work (a copy only for a channel view).
                    let basis = match node.inputs[0] {
                        Source::Node(j) => fwd.values[j].clone(),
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
            tangents.push(Some(value));
        }
        Ok(self.arch.prox.iter().map(|&i| tangents[i].clone().expect("prox depends on the code")).collect())
    }

    /// Runs the forward pass at `code` in one submit; returns proximity and log b, fine to coarse.
    pub fn forward(&self, ctx: &GpuContext, input: &Tensor, code: &Tensor) -> Result<ForwardOutputs> {
        let mut rec = ctx.recorder("forward");
        let out = self.record_forward(ctx, &mut rec, input, code)?;
        rec.submit();
        Ok(out)
    }

    /// Records the zero-code forward and the Jacobian: everything a keyframe needs.
    pub fn record_predict(&self, ctx: &GpuContext, rec: &mut Recorder, input: &Tensor) -> Result<Prediction> {
        let fwd = self.record_forward(ctx, rec, input, &self.zero_code)?;
        let jacobian = self.record_jacobian(ctx, rec, &fwd)?;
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
