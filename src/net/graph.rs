//! The architecture graph read from the weights' metadata (`codemapping.arch`, see
//! weights_tools/ARCHITECTURE.md): parsing, shape inference, code dependence and the affinity check
//! that makes `p(c) = p0 + J c` exact.

use serde::Deserialize;

use crate::gpu::Shape;
use crate::{Error, Result};

use super::layers::{Activation, Upsample};

/// One operation of the graph.
#[derive(Clone, Debug, PartialEq)]
pub enum Op {
    Conv2d {
        out_channels: u32,
        kernel: u32,
        stride: u32,
        act: Activation,
        weight: String,
        bias: Option<String>,
    },
    Linear {
        out_features: u32,
        weight: String,
        bias: Option<String>,
    },
    Reshape {
        c: u32,
        h: u32,
        w: u32,
    },
    Upsample2x(Upsample),
    Concat,
    Mul,
    Act(Activation),
    /// `sum_k code_k basis_k`: inputs `[basis (code_size channels), code]`, one output channel.
    CodeBasis,
    /// A stored `[C, H, W]` tensor, no inputs (v4's code-0 grid from v2's weights).
    Constant {
        weight: String,
    },
}

/// A node: its op, the indices of its inputs (see [`Source`]) and its inferred output shape
/// (batch 1).
#[derive(Clone, Debug)]
pub struct Node {
    pub name: String,
    pub op: Op,
    pub inputs: Vec<Source>,
    pub shape: Shape,
    /// Whether the output depends on the code (then the node is affine in it).
    pub code_dependent: bool,
}

/// Where a node input comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Source {
    /// The `[1, 4, H, W]` network input.
    Input,
    /// The `[1, code_size]` code.
    Code,
    /// The output of node `i`.
    Node(usize),
}

#[derive(Clone, Debug)]
pub struct Architecture {
    pub input_channels: u32,
    pub input_height: u32,
    pub input_width: u32,
    pub code_size: u32,
    pub nodes: Vec<Node>,
    /// Proximity outputs, fine to coarse (node indices).
    pub prox: Vec<usize>,
    /// log b outputs, fine to coarse.
    pub log_b: Vec<usize>,
}

fn err(what: impl Into<String>, problem: impl Into<String>) -> Error {
    Error::weights(format!("codemapping.arch {}", what.into()), problem)
}

/// The graph as ARCHITECTURE.md writes it, before its meaning is checked.
#[derive(Deserialize)]
struct ArchJson {
    input: InputJson,
    code: CodeJson,
    nodes: Vec<NodeJson>,
    outputs: OutputsJson,
}

#[derive(Deserialize)]
struct InputJson {
    name: String,
    channels: u32,
    height: u32,
    width: u32,
}

#[derive(Deserialize)]
struct CodeJson {
    name: String,
    size: u32,
}

/// One node: the fields every op has, and those of some ops (checked per op).
#[derive(Deserialize)]
struct NodeJson {
    name: String,
    op: String,
    inputs: Vec<String>,
    out_channels: Option<u32>,
    out_features: Option<u32>,
    kernel: Option<u32>,
    stride: Option<u32>,
    act: Option<String>,
    mode: Option<String>,
    shape: Option<Vec<u64>>,
    weight: Option<String>,
    bias: Option<String>,
}

#[derive(Deserialize)]
struct OutputsJson {
    prox: Vec<String>,
    log_b: Vec<String>,
}

/// A field that `ctx`'s op needs.
fn required<T: Clone>(v: &Option<T>, key: &str, ctx: &str) -> Result<T> {
    v.clone().ok_or_else(|| err(ctx, format!("field '{key}' is missing")))
}

fn nonzero(x: u32, key: &str, ctx: &str) -> Result<u32> {
    if x == 0 {
        return Err(err(ctx, format!("field '{key}' must be a positive integer")));
    }
    Ok(x)
}

/// A positive integer that `ctx`'s op needs.
fn positive(v: &Option<u32>, key: &str, ctx: &str) -> Result<u32> {
    nonzero(required(v, key, ctx)?, key, ctx)
}

/// The `[C, H, W]` of a node's 'shape' field, each entry a positive u32 (no silent truncation).
fn chw_shape(n: &NodeJson, ctx: &str) -> Result<[u32; 3]> {
    let dims = required(&n.shape, "shape", ctx)?;
    if dims.len() != 3 {
        return Err(err(ctx, "'shape' must be [C, H, W]"));
    }
    let d: Vec<u32> = dims.iter().map(|&x| if x <= u32::MAX as u64 { x as u32 } else { 0 }).collect();
    if d.contains(&0) {
        return Err(err(ctx, "'shape' entries must be positive integers below 2^32"));
    }
    Ok([d[0], d[1], d[2]])
}

fn activation(n: &NodeJson, ctx: &str) -> Result<Activation> {
    let s = required(&n.act, "act", ctx)?;
    Activation::parse(&s).ok_or_else(|| err(ctx, format!("unknown activation '{s}' (none, relu, sigmoid)")))
}

impl Architecture {
    pub fn parse(json: &str) -> Result<Architecture> {
        let v: ArchJson = serde_json::from_str(json).map_err(|e| err("", format!("is not valid JSON of the architecture graph: {e}")))?;
        let input_name = v.input.name;
        let (input_channels, input_height, input_width) =
            (nonzero(v.input.channels, "channels", "input")?, nonzero(v.input.height, "height", "input")?, nonzero(v.input.width, "width", "input")?);
        let code_name = v.code.name;
        let code_size = nonzero(v.code.size, "size", "code")?;

        let mut nodes: Vec<Node> = Vec::with_capacity(v.nodes.len());
        let input_shape = Shape::new(1, input_channels, input_height, input_width);
        let code_shape = Shape::new(1, code_size, 1, 1);
        for nv in &v.nodes {
            let name = nv.name.clone();
            let ctx = format!("node '{name}'");
            if name == input_name || name == code_name || nodes.iter().any(|n| n.name == name) {
                return Err(err(&ctx, "name is used twice"));
            }
            let mut inputs = Vec::new();
            for s in &nv.inputs {
                let src = if *s == input_name {
                    Source::Input
                } else if *s == code_name {
                    Source::Code
                } else {
                    let i = nodes
                        .iter()
                        .position(|n| n.name == *s)
                        .ok_or_else(|| err(&ctx, format!("input '{s}' is not an earlier node (nodes must be in execution order)")))?;
                    Source::Node(i)
                };
                inputs.push(src);
            }
            let shape_of = |s: Source| match s {
                Source::Input => input_shape,
                Source::Code => code_shape,
                Source::Node(i) => nodes[i].shape,
            };
            let depends = |s: Source| match s {
                Source::Input => false,
                Source::Code => true,
                Source::Node(i) => nodes[i].code_dependent,
            };
            let arity = |n: usize| -> Result<()> {
                if inputs.len() != n {
                    return Err(err(&ctx, format!("takes {n} input(s), has {}", inputs.len())));
                }
                Ok(())
            };
            let bias = nv.bias.clone();
            let (op, shape) = match nv.op.as_str() {
                "conv2d" => {
                    arity(1)?;
                    let kernel = positive(&nv.kernel, "kernel", &ctx)?;
                    let stride = positive(&nv.stride, "stride", &ctx)?;
                    if kernel != 1 && kernel != 3 {
                        return Err(err(&ctx, format!("kernel {kernel} is not supported (1 or 3)")));
                    }
                    if stride != 1 && stride != 2 {
                        return Err(err(&ctx, format!("stride {stride} is not supported (1 or 2)")));
                    }
                    let out_channels = positive(&nv.out_channels, "out_channels", &ctx)?;
                    let s = shape_of(inputs[0]);
                    let (h, w) = super::layers::conv2d::out_size(s.h, s.w, kernel, stride);
                    let op = Op::Conv2d { out_channels, kernel, stride, act: activation(nv, &ctx)?, weight: required(&nv.weight, "weight", &ctx)?, bias };
                    (op, Shape::new(1, out_channels, h, w))
                }
                "linear" => {
                    arity(1)?;
                    let out_features = positive(&nv.out_features, "out_features", &ctx)?;
                    (Op::Linear { out_features, weight: required(&nv.weight, "weight", &ctx)?, bias }, Shape::new(1, out_features, 1, 1))
                }
                "reshape" => {
                    arity(1)?;
                    let [c, h, w] = chw_shape(nv, &ctx)?;
                    let s = shape_of(inputs[0]);
                    if [c, h, w].iter().map(|&v| v as u64).product::<u64>() != s.numel() as u64 {
                        return Err(err(&ctx, format!("cannot reshape {} values to {:?}", s.numel(), [c, h, w])));
                    }
                    (Op::Reshape { c, h, w }, Shape::new(1, c, h, w))
                }
                "constant" => {
                    arity(0)?;
                    let [c, h, w] = chw_shape(nv, &ctx)?;
                    if [c, h, w].iter().map(|&v| v as u64).product::<u64>() > u32::MAX as u64 {
                        return Err(err(&ctx, format!("a constant of shape {:?} is too large", [c, h, w])));
                    }
                    (Op::Constant { weight: required(&nv.weight, "weight", &ctx)? }, Shape::new(1, c, h, w))
                }
                "upsample2x" => {
                    arity(1)?;
                    let mode = match required(&nv.mode, "mode", &ctx)?.as_str() {
                        "nearest" => Upsample::Nearest,
                        "bilinear" => Upsample::Bilinear,
                        m => return Err(err(&ctx, format!("unknown upsampling mode '{m}'"))),
                    };
                    let s = shape_of(inputs[0]);
                    let (h, w) = s.h.checked_mul(2).zip(s.w.checked_mul(2)).ok_or_else(|| err(&ctx, format!("upsampling {s} overflows")))?;
                    (Op::Upsample2x(mode), Shape::new(1, s.c, h, w))
                }
                "concat" => {
                    if inputs.len() < 2 {
                        return Err(err(&ctx, "concat needs at least 2 inputs"));
                    }
                    let first = shape_of(inputs[0]);
                    let mut c = 0;
                    for &i in &inputs {
                        let s = shape_of(i);
                        if (s.h, s.w) != (first.h, first.w) {
                            return Err(err(&ctx, format!("inputs differ in size: {} vs {}", first, s)));
                        }
                        c = s.c.checked_add(c).ok_or_else(|| err(&ctx, "channel count overflows"))?;
                    }
                    (Op::Concat, Shape::new(1, c, first.h, first.w))
                }
                "mul" => {
                    arity(2)?;
                    let (a, b) = (shape_of(inputs[0]), shape_of(inputs[1]));
                    if a != b {
                        return Err(err(&ctx, format!("operands differ in shape: {a} vs {b}")));
                    }
                    (Op::Mul, a)
                }
                "act" => {
                    arity(1)?;
                    (Op::Act(activation(nv, &ctx)?), shape_of(inputs[0]))
                }
                "code_basis" => {
                    arity(2)?;
                    let basis = shape_of(inputs[0]);
                    if inputs[1] != Source::Code || !matches!(inputs[0], Source::Node(_)) {
                        return Err(err(&ctx, "code_basis takes [basis, the code], the basis a node's output"));
                    }
                    if basis.c != code_size {
                        return Err(err(&ctx, format!("basis has {} channels, the code {code_size} values", basis.c)));
                    }
                    (Op::CodeBasis, Shape::new(1, 1, basis.h, basis.w))
                }
                other => return Err(err(&ctx, format!("unknown op '{other}'"))),
            };
            if matches!(op, Op::Conv2d { .. } | Op::Upsample2x(_) | Op::Concat | Op::Mul | Op::Act(_)) {
                for &i in &inputs {
                    if i == Source::Code {
                        return Err(err(&ctx, "the code is a vector: only 'linear' may take it"));
                    }
                }
            }
            let dependent_inputs = inputs.iter().filter(|&&i| depends(i)).count();
            let code_dependent = dependent_inputs > 0;
            // Affinity: a code-dependent node must be affine in the code.
            if code_dependent {
                let affine = match &op {
                    Op::Conv2d { act, .. } => *act == Activation::None,
                    Op::Act(act) => *act == Activation::None,
                    Op::Mul => dependent_inputs == 1,
                    Op::CodeBasis => !depends(inputs[0]),
                    Op::Linear { .. } | Op::Reshape { .. } | Op::Upsample2x(_) | Op::Concat => true,
                    Op::Constant { .. } => unreachable!("a constant has no inputs"),
                };
                if !affine {
                    return Err(err(
                        &ctx,
                        "depends on the code but is not affine in it (activation, product of two code-dependent tensors, or a code-dependent basis)",
                    ));
                }
            }
            nodes.push(Node { name, op, inputs, shape, code_dependent });
        }

        let list = |names: &[String]| -> Result<Vec<usize>> {
            names.iter().map(|s| nodes.iter().position(|x| x.name == *s).ok_or_else(|| err("outputs", format!("'{s}' is not a node")))).collect()
        };
        let prox = list(&v.outputs.prox)?;
        let log_b = list(&v.outputs.log_b)?;
        if prox.is_empty() || prox.len() != log_b.len() {
            return Err(err("outputs", "needs one or more levels, as many 'prox' as 'log_b'"));
        }
        for (l, (&p, &b)) in prox.iter().zip(&log_b).enumerate() {
            let (ps, bs) = (nodes[p].shape, nodes[b].shape);
            let (eh, ew) = (input_height >> l, input_width >> l);
            if ps.c != 1 || bs.c != 1 || (ps.h, ps.w) != (eh, ew) || (bs.h, bs.w) != (eh, ew) {
                return Err(err("outputs", format!("level {l} must be 1 x {eh} x {ew}; prox is {ps}, log_b is {bs}")));
            }
            if !nodes[p].code_dependent {
                return Err(err("outputs", format!("prox level {l} does not depend on the code")));
            }
            if nodes[b].code_dependent {
                return Err(err("outputs", format!("log_b level {l} must not depend on the code")));
            }
        }
        Ok(Architecture { input_channels, input_height, input_width, code_size, nodes, prox, log_b })
    }

    /// Shape of a source at batch 1.
    pub fn shape_of(&self, s: Source) -> Shape {
        match s {
            Source::Input => Shape::new(1, self.input_channels, self.input_height, self.input_width),
            Source::Code => Shape::new(1, self.code_size, 1, 1),
            Source::Node(i) => self.nodes[i].shape,
        }
    }

    pub fn depends_on_code(&self, s: Source) -> bool {
        match s {
            Source::Input => false,
            Source::Code => true,
            Source::Node(i) => self.nodes[i].code_dependent,
        }
    }

    /// Multiply-adds x 2 of one forward at the stored input size (convs and linears).
    pub fn flops(&self) -> u64 {
        let mut f = 0u64;
        for n in &self.nodes {
            match &n.op {
                Op::Conv2d { kernel, .. } => {
                    let cin = self.shape_of(n.inputs[0]).c as u64;
                    f += 2 * n.shape.numel() as u64 * cin * (*kernel as u64).pow(2);
                }
                Op::Linear { out_features, .. } => {
                    f += 2 * *out_features as u64 * self.shape_of(n.inputs[0]).numel() as u64;
                }
                Op::CodeBasis => f += 2 * self.shape_of(n.inputs[0]).numel() as u64,
                _ => {}
            }
        }
        f
    }
}
