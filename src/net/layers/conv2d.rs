//! conv2d (1x1 and 3x3, stride 1 and 2, zero padding k/2) with fused bias and activation:
//! the generated WGSL kernel (template `wgsl/net/conv2d.wgsl`) and its plain-Rust reference.

use std::fmt::Write;

use crate::gpu::{Binding, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

use super::Activation;

const TEMPLATE: &str = include_str!("../../../wgsl/net/conv2d.wgsl");

const COMPONENTS: [&str; 4] = ["x", "y", "z", "w"];

/// Everything a conv kernel is specialised on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ConvSpec {
    pub n: u32,
    pub cin: u32,
    pub h: u32,
    pub w: u32,
    pub cout: u32,
    pub kernel: u32,
    pub stride: u32,
    pub act: Activation,
    pub in_coff: u32,
    pub in_cstride: u32,
    pub out_coff: u32,
    pub out_cstride: u32,
    /// Pixels along x per invocation.
    pub px: u32,
    /// Output rows per invocation.
    pub rows: u32,
    /// vec4 accumulators (4 output channels each) per pixel.
    pub nv: u32,
    /// First channel group of this dispatch, and how many groups it covers.
    pub g0: u32,
    pub groups: u32,
    /// vec4s per group in the weight buffer (padded for uniform-buffer offset alignment).
    pub gstride: u32,
    /// Leading input channels read from a nearest x2 upsampled low-resolution source (0: none),
    /// and that source's channel view.
    pub up_cin: u32,
    pub up_coff: u32,
    pub up_cstride: u32,
    /// The output multiplied by a gate `[1, COUT, HO, WO]` (the same for every batch item) at
    /// this channel offset, and whether a 1x1 head's sum over the gated channels
    /// is written beside ([`record_conv2d_gated`]).
    pub gate: Option<u32>,
    pub head: bool,
    /// The input is the low-resolution source (`[N, CIN, H/2, W/2]`) of a bilinear x2 upsampling
    /// (PyTorch's, align_corners=False), interpolated as it is loaded: the upsampled tensor is
    /// never written ([`record_conv2d_gated_bilinear`]; 3x3, stride 1, PX a multiple of 8).
    pub bilinear: bool,
}

impl ConvSpec {
    pub fn out_hw(&self) -> (u32, u32) {
        out_size(self.h, self.w, self.kernel, self.stride)
    }
    /// Rows can be read as vec4 when they are whole vec4s and the tile starts on one.
    fn vec4_loads(&self) -> bool {
        self.w % 4 == 0 && self.px % 4 == 0
    }
    /// The upsampled source's rows can be read as vec4: a tile's PX/2 inner source columns start
    /// on a vec4 (PX a multiple of 8) and the source's rows are whole vec4s.
    fn up_vec4_loads(&self) -> bool {
        self.up_cin > 0 && self.px % 8 == 0 && (self.w / 2) % 4 == 0
    }
    /// Output rows as vec4 stores: whole vec4 rows, tiles starting on one.
    fn vec4_stores(&self) -> bool {
        self.out_hw().1 % 4 == 0 && self.px % 4 == 0
    }
    fn key(&self) -> String {
        format!(
            "conv2d_n{}_ci{}_{}x{}_co{}_k{}_s{}_{:?}_in{}of{}_out{}of{}_t{}x{}x{}_g{}+{}{}{}{}",
            self.n,
            self.cin,
            self.h,
            self.w,
            self.cout,
            self.kernel,
            self.stride,
            self.act,
            self.in_coff,
            self.in_cstride,
            self.out_coff,
            self.out_cstride,
            self.px,
            self.rows,
            self.nv,
            self.g0,
            self.groups,
            if self.up_cin > 0 { format!("_up{}_{}of{}", self.up_cin, self.up_coff, self.up_cstride) } else { String::new() },
            match self.gate {
                Some(coff) => format!("_gate{coff}{}", if self.head { "_head" } else { "" }),
                None => String::new(),
            },
            if self.bilinear { "_bilinear" } else { "" }
        )
    }
    pub fn workgroups(&self) -> [u32; 3] {
        let (ho, wo) = self.out_hw();
        [wo.div_ceil(8 * self.px), ho.div_ceil(8 * self.rows), self.n * self.groups]
    }
}

/// Output size of a conv with padding k/2.
pub fn out_size(h: u32, w: u32, kernel: u32, stride: u32) -> (u32, u32) {
    let pad = kernel / 2;
    ((h + 2 * pad - kernel) / stride + 1, (w + 2 * pad - kernel) / stride + 1)
}

/// Register tile `(px, rows)`: 8 pixels x 3 rows where the image is wide enough, narrower for
/// small images. `cargo bench --bench conv` measured 4-8 channels x 8 px x 3 rows at 20-37 GFLOP/s
/// on lavapipe, the other tiles tried within noise of it or slower (benches/RESULTS.md).
pub fn default_tile(wo: u32) -> (u32, u32) {
    let px = if wo >= 64 {
        8
    } else if wo >= 16 {
        4
    } else {
        2
    };
    (px, 3)
}

/// Output rows per invocation of the conv over an upsampled source: a tile of R rows reads R/2 + 2
/// source rows, so taller tiles reuse each load more. `cargo bench --bench conv -- CIN COUT H W 3 1
/// UP_CIN` on the decoder's three shapes (benches/RESULTS.md, session 24): 8 rows fastest at 192 rows
/// (46 against 28 GFLOP/s at 2 rows), 4 rows at 96 and 48 (taller tiles leave too few workgroups).
pub fn default_upsampled_rows(h: u32) -> u32 {
    if h >= 192 {
        8
    } else {
        4
    }
}

/// vec4 output-channel groups per invocation (1 or 2): more channels per invocation reuse each
/// input load for more FMAs; beyond 8 channels register pressure cancels the gain. Picks the
/// count that wastes fewest padded channels (24 -> 3 groups of 8, 1 -> 1 group of 4).
pub fn default_nv(cout: u32) -> u32 {
    (1..=2u32).rev().min_by_key(|&nv| cout.div_ceil(4 * nv) * 4 * nv - cout).expect("non-empty")
}

/// Generates the specialised WGSL source.
pub fn generate(spec: &ConvSpec) -> String {
    let k = spec.kernel;
    let s = spec.stride;
    let kk = k * k;
    let nv = spec.nv;
    let (ho, wo) = spec.out_hw();
    let vec4_loads = spec.vec4_loads();
    let vec4_stores = spec.vec4_stores();
    let total_groups = spec.cout.div_ceil(4 * nv);

    let mut src = String::new();
    for (name, v) in [
        ("CIN", spec.cin),
        ("H", spec.h),
        ("W", spec.w),
        ("COUT", spec.cout),
        ("HO", ho),
        ("WO", wo),
        ("KK", kk),
        ("NV", nv),
        ("G0", spec.g0),
        ("GROUPS", spec.groups),
        ("GSTRIDE", spec.gstride),
        ("WLEN", spec.groups * spec.gstride),
        ("BLEN", total_groups * nv),
        ("PX", spec.px),
        ("ROWS", spec.rows),
        ("IN_COFF", spec.in_coff),
        ("IN_CSTRIDE", spec.in_cstride),
        ("OUT_COFF", spec.out_coff),
        ("OUT_CSTRIDE", spec.out_cstride),
        ("CI_BEGIN", spec.up_cin),
    ] {
        writeln!(src, "const {name}: u32 = {v}u;").unwrap();
    }
    if spec.up_cin > 0 {
        for (name, v) in [
            ("UP_CIN", spec.up_cin),
            ("UH", spec.h / 2),
            ("UW", spec.w / 2),
            ("UP_COFF", spec.up_coff),
            ("UP_CSTRIDE", spec.up_cstride),
            ("UP_WBASE", (spec.cin - spec.up_cin) * kk * nv),
        ] {
            writeln!(src, "const {name}: u32 = {v}u;").unwrap();
        }
    }
    if let Some(coff) = spec.gate {
        writeln!(src, "const G_COFF: u32 = {coff}u;").unwrap();
    }
    if spec.bilinear {
        writeln!(src, "const SW4: u32 = {}u;", spec.w / 8).unwrap();
    }
    let activation = match spec.act {
        Activation::None => "    return v;",
        Activation::Relu => "    return max(v, vec4<f32>(0.0));",
        Activation::Sigmoid => "    return 1.0 / (1.0 + exp(-v));",
    };

    let mut accumulators = String::new();
    for r in 0..spec.rows {
        for j in 0..spec.px {
            for v in 0..nv {
                writeln!(accumulators, "    var a{r}_{j}_{v} = vec4<f32>(0.0);").unwrap();
            }
        }
    }
    let InputCode { geometry, loads, val } = input_code(spec);
    let mut body = loads;
    for ky in 0..k {
        for kx in 0..k {
            let tap = ky * k + kx;
            for v in 0..nv {
                writeln!(body, "        let w{tap}_{v} = wts[wbase + ((ci - CI_BEGIN) * KK + {tap}u) * NV + {v}u];").unwrap();
            }
            for r in 0..spec.rows {
                for j in 0..spec.px {
                    let x = val(r * s + ky, j * s + kx);
                    for v in 0..nv {
                        writeln!(body, "        a{r}_{j}_{v} = fma(vec4<f32>({x}), w{tap}_{v}, a{r}_{j}_{v});").unwrap();
                    }
                }
            }
        }
    }

    let mut store = String::new();
    for v in 0..nv {
        writeln!(store, "    let bv{v} = bias[g * NV + {v}u];").unwrap();
    }
    // One channel's store of `value` at `out_index`: times the gate at `gate_index` and added
    // into the head's accumulator `acc` with weight `weight` when the spec has them.
    let gated_store = |value: String, out_index: String, gate_index: String, acc: String, weight: String| {
        let value = if spec.gate.is_some() { format!("{value} * gt[{gate_index}]") } else { value };
        if spec.head {
            format!("{{ let s = {value}; outp[{out_index}] = s; {acc} = fma({weight}, s, {acc}); }}")
        } else {
            format!("outp[{out_index}] = {value};")
        }
    };
    let guarded = |v: u32, q: usize, line: String| {
        if spec.cout % (4 * nv) != 0 {
            format!("            if (g * 4u * NV + {}u < COUT) {{ {line} }}\n", 4 * v as usize + q)
        } else {
            format!("            {line}\n")
        }
    };
    for r in 0..spec.rows {
        writeln!(store, "    if (y0 + {r}u < HO) {{").unwrap();
        if vec4_stores {
            // Four pixels of one channel per store: lavapipe stores lane by lane, so fewer, wider
            // stores are faster.
            for j4 in 0..spec.px / 4 {
                writeln!(store, "        if (x0 + {}u < WO) {{", 4 * j4).unwrap();
                writeln!(store, "            let p{r}_{j4} = (out_batch + (y0 + {r}u) * WO + x0) / 4u + {j4}u;").unwrap();
                if spec.head {
                    writeln!(store, "            var hp{r}_{j4} = vec4<f32>(0.0);").unwrap();
                }
                for v in 0..nv {
                    for j in 4 * j4..4 * j4 + 4 {
                        writeln!(store, "            let o{r}_{j}_{v} = activate(a{r}_{j}_{v} + bv{v});").unwrap();
                    }
                    for (q, comp) in COMPONENTS.iter().enumerate() {
                        let j = 4 * j4;
                        let c = 4 * v as usize + q;
                        let line = gated_store(
                            format!("vec4<f32>(o{r}_{}_{v}.{comp}, o{r}_{}_{v}.{comp}, o{r}_{}_{v}.{comp}, o{r}_{}_{v}.{comp})", j, j + 1, j + 2, j + 3),
                            format!("p{r}_{j4} + {c}u * HO * WO / 4u"),
                            format!("(G_COFF + g * 4u * NV + {c}u) * HO * WO / 4u + ((y0 + {r}u) * WO + x0) / 4u + {j4}u"),
                            format!("hp{r}_{j4}"),
                            format!("vec4<f32>(hw[{c}u])"),
                        );
                        store.push_str(&guarded(v, q, line));
                    }
                }
                if spec.head {
                    writeln!(store, "            hout[(n * HO * WO + (y0 + {r}u) * WO + x0) / 4u + {j4}u] = hp{r}_{j4};").unwrap();
                }
                writeln!(store, "        }}").unwrap();
            }
        } else {
            for j in 0..spec.px {
                writeln!(store, "        if (x0 + {j}u < WO) {{").unwrap();
                writeln!(store, "            let p{r}_{j} = out_batch + (y0 + {r}u) * WO + x0 + {j}u;").unwrap();
                if spec.head {
                    writeln!(store, "            var hp{r}_{j} = 0.0;").unwrap();
                }
                for v in 0..nv {
                    writeln!(store, "            let o{r}_{j}_{v} = activate(a{r}_{j}_{v} + bv{v});").unwrap();
                    for (q, comp) in COMPONENTS.iter().enumerate() {
                        let c = 4 * v as usize + q;
                        let line = gated_store(
                            format!("o{r}_{j}_{v}.{comp}"),
                            format!("p{r}_{j} + {c}u * HO * WO"),
                            format!("(G_COFF + g * 4u * NV + {c}u) * HO * WO + (y0 + {r}u) * WO + x0 + {j}u"),
                            format!("hp{r}_{j}"),
                            format!("hw[{c}u]"),
                        );
                        store.push_str(&guarded(v, q, line));
                    }
                }
                if spec.head {
                    writeln!(store, "            hout[n * HO * WO + (y0 + {r}u) * WO + x0 + {j}u] = hp{r}_{j};").unwrap();
                }
                writeln!(store, "        }}").unwrap();
            }
        }
        writeln!(store, "    }}").unwrap();
    }

    src.push_str(
        &TEMPLATE
            .replace(
                "///OUTPUT_DECL",
                if vec4_stores {
                    "@group(0) @binding(3) var<storage, read_write> outp: array<vec4<f32>>;"
                } else {
                    "@group(0) @binding(3) var<storage, read_write> outp: array<f32>;"
                },
            )
            .replace(
                "///INPUT_DECL",
                if vec4_loads {
                    "@group(0) @binding(0) var<storage, read> inp: array<vec4<f32>>;"
                } else {
                    "@group(0) @binding(0) var<storage, read> inp: array<f32>;"
                },
            )
            .replace(
                "///CHANNEL_BASE",
                if spec.bilinear {
                    "        let cb4 = (n * IN_CSTRIDE + IN_COFF + ci) * (H / 2u) * SW4;"
                } else if vec4_loads {
                    "        let cb4 = (in_batch + ci * H * W) / 4u;"
                } else {
                    "        let cb = in_batch + ci * H * W;"
                },
            )
            .replace("///ACTIVATION", activation)
            .replace("///GEOMETRY", &geometry)
            .replace("///ACCUMULATORS", &accumulators)
            .replace("///BODY", &body)
            .replace("///STORE", &store)
            .replace(
                "///UP_DECL",
                if spec.up_cin == 0 {
                    ""
                } else if spec.up_vec4_loads() {
                    "@group(0) @binding(4) var<storage, read> up: array<vec4<f32>>;"
                } else {
                    "@group(0) @binding(4) var<storage, read> up: array<f32>;"
                },
            )
            .replace("///UP_LOOP", &upsampled_channels_code(spec))
            .replace("///GATE_DECL", &gate_declarations(spec)),
    );
    src
}

/// The gate's and the head's bindings (after the upsampled source's, if any).
fn gate_declarations(spec: &ConvSpec) -> String {
    if spec.gate.is_none() {
        return String::new();
    }
    let b = if spec.up_cin > 0 { 5 } else { 4 };
    let ty = if spec.vec4_stores() { "vec4<f32>" } else { "f32" };
    let mut decl = format!("@group(0) @binding({b}) var<storage, read> gt: array<{ty}>;\n");
    if spec.head {
        decl.push_str(&format!("@group(0) @binding({}) var<storage, read> hw: array<f32>;\n", b + 1));
        decl.push_str(&format!("@group(0) @binding({}) var<storage, read_write> hout: array<{ty}>;\n", b + 2));
    }
    decl
}

/// The loop over the channels read from the nearest x2 upsampled source (empty without them):
/// output row r of the tile (y0 even) covers source rows r/2 + r%2 + {0, 1} counted from
/// y0/2 - 1, and likewise for columns; the tap weights depend on the parity (r%2, j%2).
fn upsampled_channels_code(spec: &ConvSpec) -> String {
    if spec.up_cin == 0 {
        return String::new();
    }
    let nv = spec.nv;
    let (src_rows, src_cols) = (spec.rows / 2 + 2, spec.px / 2 + 2);
    let mut code = String::new();
    for r in 0..src_rows {
        writeln!(code, "    let ur{r} = i32(y0 / 2u) - 1 + {r};").unwrap();
        writeln!(code, "    let urv{r} = ur{r} >= 0 && ur{r} < i32(UH);").unwrap();
        writeln!(code, "    let uro{r} = u32(clamp(ur{r}, 0, i32(UH) - 1)) * UW;").unwrap();
    }
    // With vec4 loads only the outer two columns are addressed one by one.
    let scalar_columns: Vec<u32> = if spec.up_vec4_loads() { vec![0, src_cols - 1] } else { (0..src_cols).collect() };
    for c in scalar_columns {
        writeln!(code, "    let uc{c} = i32(x0 / 2u) - 1 + {c};").unwrap();
        writeln!(code, "    let ucv{c} = uc{c} >= 0 && uc{c} < i32(UW);").unwrap();
        writeln!(code, "    let uco{c} = u32(clamp(uc{c}, 0, i32(UW) - 1));").unwrap();
    }
    if spec.up_vec4_loads() {
        for q in 0..spec.px / 8 {
            writeln!(code, "    let uqv{q} = x0 / 8u + {q}u < UW / 4u;").unwrap();
            writeln!(code, "    let uq{q} = min(x0 / 8u + {q}u, UW / 4u - 1u);").unwrap();
        }
    }
    writeln!(code, "    let up_batch = (n * UP_CSTRIDE + UP_COFF) * UH * UW;").unwrap();
    // Kept a loop, as the main channel loop is (conv2d.wgsl).
    writeln!(code, "    let up_end = select(UP_CIN, 0u, arrayLength(&up) == 0u);").unwrap();
    writeln!(code, "    for (var ci = 0u; ci < up_end; ci++) {{").unwrap();
    writeln!(code, "        let ub = up_batch + ci * UH * UW;").unwrap();
    if spec.up_vec4_loads() {
        // Source columns x0/2 - 1 (the .w of the vec4 before), x0/2 .. x0/2 + PX/2 - 1 (whole,
        // aligned vec4s; the image's last ones may lie outside a partial tile), and x0/2 + PX/2
        // (the .x of the vec4 after).
        writeln!(code, "        let ub4 = ub / 4u;").unwrap();
        let last = src_cols - 1;
        for r in 0..src_rows {
            writeln!(code, "        let u{r}_0 = select(0.0, up[ub4 + uro{r} / 4u + uco0 / 4u].w, urv{r} && ucv0);").unwrap();
            for q in 0..spec.px / 8 {
                writeln!(code, "        let um{r}_{q} = select(vec4<f32>(0.0), up[ub4 + uro{r} / 4u + uq{q}], urv{r} && uqv{q});").unwrap();
                for (i, comp) in COMPONENTS.iter().enumerate() {
                    writeln!(code, "        let u{r}_{} = um{r}_{q}.{comp};", 1 + 4 * q + i as u32).unwrap();
                }
            }
            writeln!(code, "        let u{r}_{last} = select(0.0, up[ub4 + uro{r} / 4u + uco{last} / 4u].x, urv{r} && ucv{last});").unwrap();
        }
    } else {
        for r in 0..src_rows {
            for c in 0..src_cols {
                writeln!(code, "        let u{r}_{c} = select(0.0, up[ub + uro{r} + uco{c}], urv{r} && ucv{c});").unwrap();
            }
        }
    }
    for parity in 0..4 {
        for tap in 0..4 {
            for v in 0..nv {
                writeln!(code, "        let wu{parity}_{tap}_{v} = wts[wbase + UP_WBASE + (ci * 16u + {}u) * NV + {v}u];", parity * 4 + tap).unwrap();
            }
        }
    }
    for r in 0..spec.rows {
        for j in 0..spec.px {
            let (pr, pj) = (r % 2, j % 2);
            let (row, col) = (r / 2 + pr, j / 2 + pj);
            for (ty, tx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                for v in 0..nv {
                    writeln!(code, "        a{r}_{j}_{v} = fma(vec4<f32>(u{}_{}), wu{}_{}_{v}, a{r}_{j}_{v});", row + ty, col + tx, pr * 2 + pj, ty * 2 + tx)
                        .unwrap();
                }
            }
        }
    }
    writeln!(code, "    }}").unwrap();
    code
}

/// The 3x3 taps `k` (0..3) of one axis that fall on source pixel `tap` (0: the first, 1: the
/// second of the two) of a nearest x2 upsampling at output parity `parity`: at an even output
/// coordinate 2i the window's first tap reads source pixel i - 1 and the other two pixel i; at an
/// odd one 2i + 1 the first two read pixel i and the last pixel i + 1.
fn upsampled_taps(parity: usize, tap: usize) -> &'static [usize] {
    match (parity, tap) {
        (0, 0) => &[0],
        (0, _) => &[1, 2],
        (_, 0) => &[0, 1],
        _ => &[2],
    }
}

/// Generated input addressing (outside the channel loop), per-channel loads, and the expression of
/// the input value at tile row `r`, column `c` (rows/columns counted from the tile's first input).
struct InputCode {
    geometry: String,
    loads: String,
    val: Box<dyn Fn(u32, u32) -> String>,
}

fn input_code(spec: &ConvSpec) -> InputCode {
    if spec.bilinear {
        return bilinear_input_code(spec);
    }
    let k = spec.kernel;
    let s = spec.stride;
    let pad = k / 2;
    let in_rows = (spec.rows - 1) * s + k;
    let in_cols = (spec.px - 1) * s + k;
    let vec4_loads = spec.vec4_loads();
    // vec4 loads covering input columns x0*S - pad + pad .. the tile's last column.
    let n_vec = (in_cols - pad).div_ceil(4);
    let mut geometry = String::new();
    for r in 0..in_rows {
        writeln!(geometry, "    let iy{r} = i32(y0 * {s}u + {r}u) - {pad};").unwrap();
        writeln!(geometry, "    let rv{r} = iy{r} >= 0 && iy{r} < i32(H);").unwrap();
        if vec4_loads {
            writeln!(geometry, "    let ro4_{r} = u32(clamp(iy{r}, 0, i32(H) - 1)) * (W / 4u);").unwrap();
        } else {
            writeln!(geometry, "    let ro{r} = u32(clamp(iy{r}, 0, i32(H) - 1)) * W;").unwrap();
        }
    }
    if vec4_loads {
        // q0: the vec4 holding input column x0 * S (aligned: x0 is a multiple of PX, PX of 4).
        writeln!(geometry, "    let q0 = x0 * {s}u / 4u;").unwrap();
        if pad == 1 {
            writeln!(geometry, "    let lv = q0 > 0u;").unwrap();
            writeln!(geometry, "    let ql = select(0u, q0 - 1u, lv);").unwrap();
        }
        for v in 0..n_vec {
            writeln!(geometry, "    let qv{v} = q0 + {v}u < W / 4u;").unwrap();
            writeln!(geometry, "    let qc{v} = min(q0 + {v}u, W / 4u - 1u);").unwrap();
        }
    } else {
        for c in 0..in_cols {
            writeln!(geometry, "    let ix{c} = i32(x0 * {s}u + {c}u) - {pad};").unwrap();
            writeln!(geometry, "    let cv{c} = ix{c} >= 0 && ix{c} < i32(W);").unwrap();
            writeln!(geometry, "    let co{c} = u32(clamp(ix{c}, 0, i32(W) - 1));").unwrap();
        }
    }
    // Input loads. With W % 4 == 0 (every level of the network) rows are read as vec4: a tile row
    // of 8 pixels needs 2-3 vector loads instead of 10 scalar ones.
    let mut loads = String::new();
    let val: Box<dyn Fn(u32, u32) -> String> = if vec4_loads {
        for r in 0..in_rows {
            if pad == 1 {
                writeln!(loads, "        let l{r} = select(0.0, inp[cb4 + ro4_{r} + ql].w, rv{r} && lv);").unwrap();
            }
            for v in 0..n_vec {
                let needed = (in_cols - pad - 4 * v).min(4);
                if needed == 4 {
                    writeln!(loads, "        let m{r}_{v} = select(vec4<f32>(0.0), inp[cb4 + ro4_{r} + qc{v}], rv{r} && qv{v});").unwrap();
                } else {
                    // A partly used vector: load only the components the tile needs.
                    for comp in &COMPONENTS[..needed as usize] {
                        writeln!(loads, "        let m{r}_{v}{comp} = select(0.0, inp[cb4 + ro4_{r} + qc{v}].{comp}, rv{r} && qv{v});").unwrap();
                    }
                }
            }
        }
        Box::new(move |r, c| {
            if pad == 1 && c == 0 {
                format!("l{r}")
            } else {
                let i = c - pad;
                let v = i / 4;
                let comp = COMPONENTS[(i % 4) as usize];
                if (in_cols - pad - 4 * v) >= 4 {
                    format!("m{r}_{v}.{comp}")
                } else {
                    format!("m{r}_{v}{comp}")
                }
            }
        })
    } else {
        for r in 0..in_rows {
            for c in 0..in_cols {
                writeln!(loads, "        let v{r}_{c} = select(0.0, inp[cb + ro{r} + co{c}], rv{r} && cv{c});").unwrap();
            }
        }
        Box::new(|r, c| format!("v{r}_{c}"))
    };
    InputCode { geometry, loads, val }
}

/// [`input_code`] for a bilinear x2 upsampled input read from its low-resolution source
/// (`spec.bilinear`; 3x3, stride 1, PX a multiple of 8, source rows whole vec4s). The tile's fine
/// rows y0 - 1 .. y0 + ROWS interpolate source rows (y0 / 2) - 1 .. (y0 / 2) + ROWS / 2 + 1
/// (clamped, as PyTorch clamps the source coordinate), and its fine columns x0 - 1 .. x0 + PX the
/// source columns x0 / 2 - 1 .. x0 / 2 + PX / 2: per source row PX / 8 vec4s and the neighbours'
/// edge components. Fine pixel Y takes rows floor((Y - 1) / 2) and the next with weights 3/4, 1/4
/// (Y odd) or 1/4, 3/4 (Y even). Columns have a fixed parity per tile (x0 is even); rows do not
/// (ROWS may be odd), so each fine row is the select of its two cases on y0's parity. Fine pixels
/// outside the image are the conv's zero padding.
fn bilinear_input_code(spec: &ConvSpec) -> InputCode {
    assert!(spec.kernel == 3 && spec.stride == 1 && spec.px % 8 == 0 && (spec.w / 2) % 4 == 0 && spec.up_cin == 0, "checked by the caller");
    let (px, rows) = (spec.px, spec.rows);
    let pxv = px / 8;
    let in_rows = rows + 2;
    let source_rows = rows / 2 + 3;
    let mut geometry = String::new();
    writeln!(geometry, "    let q0 = x0 / 8u;").unwrap();
    writeln!(geometry, "    let lfirst = q0 == 0u;").unwrap();
    writeln!(geometry, "    let lq = select(q0 - 1u, 0u, lfirst);").unwrap();
    writeln!(geometry, "    let rlast = q0 + {pxv}u >= SW4;").unwrap();
    writeln!(geometry, "    let rq = min(q0 + {pxv}u, SW4 - 1u);").unwrap();
    writeln!(geometry, "    let sb = i32(y0 / 2u) - 1;").unwrap();
    for j in 0..source_rows {
        writeln!(geometry, "    let so{j} = u32(clamp(sb + {j}, 0, i32(H / 2u) - 1)) * SW4;").unwrap();
    }
    writeln!(geometry, "    let odd = (y0 & 1u) == 1u;").unwrap();
    for r in 0..in_rows {
        writeln!(geometry, "    let fy{r} = i32(y0) - 1 + {r};").unwrap();
        writeln!(geometry, "    let rv{r} = fy{r} >= 0 && fy{r} < i32(H);").unwrap();
    }
    writeln!(geometry, "    let cl = x0 > 0u;").unwrap();
    writeln!(geometry, "    let cr = x0 + {px}u < W;").unwrap();
    let mut loads = String::new();
    for j in 0..source_rows {
        for v in 0..pxv {
            writeln!(loads, "        let sm{j}_{v} = inp[cb4 + so{j} + q0 + {v}u];").unwrap();
        }
        writeln!(loads, "        let sl{j} = select(inp[cb4 + so{j} + lq].w, sm{j}_0.x, lfirst);").unwrap();
        writeln!(loads, "        let sr{j} = select(inp[cb4 + so{j} + rq].x, sm{j}_{}.w, rlast);", pxv - 1).unwrap();
    }
    // Source column i of the tile's list: the left neighbour, PX / 2 inner columns, the right one.
    let column = |j: u32, i: u32| {
        if i == 0 {
            format!("sl{j}")
        } else if i <= px / 2 {
            format!("sm{j}_{}.{}", (i - 1) / 4, COMPONENTS[((i - 1) % 4) as usize])
        } else {
            format!("sr{j}")
        }
    };
    // Fine column c (x = x0 - 1 + c) of source row j: odd x (c even) weighs the next column 1/4.
    for j in 0..source_rows {
        for c in 0..px + 2 {
            let t = if c % 2 == 0 { "0.25" } else { "0.75" };
            writeln!(loads, "        let h{j}_{c} = mix({}, {}, {t});", column(j, c / 2), column(j, c / 2 + 1)).unwrap();
        }
    }
    // Fine row r (y = y0 - 1 + r): with y0 even it starts at source row r / 2 and y is odd for
    // even r; with y0 odd at (r + 1) / 2, y odd for odd r.
    for r in 0..in_rows {
        let (lo_e, t_e) = (r / 2, if r % 2 == 0 { "0.25" } else { "0.75" });
        let (lo_o, t_o) = ((r + 1) / 2, if r % 2 == 0 { "0.75" } else { "0.25" });
        for c in 0..px + 2 {
            let valid = match c {
                0 => format!("rv{r} && cl"),
                c if c == px + 1 => format!("rv{r} && cr"),
                _ => format!("rv{r}"),
            };
            writeln!(
                loads,
                "        let f{r}_{c} = select(0.0, select(mix(h{lo_e}_{c}, h{}_{c}, {t_e}), mix(h{lo_o}_{c}, h{}_{c}, {t_o}), odd), {valid});",
                lo_e + 1,
                lo_o + 1
            )
            .unwrap();
        }
    }
    InputCode { geometry, loads, val: Box::new(|r, c| format!("f{r}_{c}")) }
}

/// Conv weights on the device, packed for the kernel (see the template's header), in chunks of
/// channel groups that each fit one uniform-buffer binding.
pub struct ConvWeights {
    pub cout: u32,
    pub cin: u32,
    pub kernel: u32,
    /// vec4 output-channel groups per invocation the packing is for.
    pub nv: u32,
    /// vec4s per channel group (padded to the uniform-buffer offset alignment).
    pub gstride: u32,
    /// Channel groups per chunk (one dispatch each).
    pub chunk_groups: u32,
    pub total_groups: u32,
    /// Leading input channels packed for a nearest x2 upsampled source ([`record_conv2d_upsampled`]).
    pub up_cin: u32,
    pub packed: Tensor,
    pub bias: Tensor,
}

impl ConvWeights {
    /// `weight`: `[cout, cin, k, k]` row-major (PyTorch); `bias`: `[cout]` or `None` (zero).
    pub fn upload(ctx: &GpuContext, weight: &[f32], bias: Option<&[f32]>, cout: u32, cin: u32, kernel: u32) -> Result<Self> {
        Self::upload_for(ctx, weight, bias, cout, cin, kernel, default_nv(cout))
    }

    /// [`ConvWeights::upload`] packed for `nv` vec4 channel groups per invocation (benchmarks).
    pub fn upload_for(ctx: &GpuContext, weight: &[f32], bias: Option<&[f32]>, cout: u32, cin: u32, kernel: u32, nv: u32) -> Result<Self> {
        Self::pack(ctx, weight, bias, cout, cin, kernel, nv, 0)
    }

    /// A 3x3 conv whose first `up_cin` input channels are a nearest x2 upsampling, packed for
    /// [`record_conv2d_upsampled`]: those channels' 16 parity taps (the template's header).
    pub fn upload_upsampled(ctx: &GpuContext, weight: &[f32], bias: Option<&[f32]>, cout: u32, cin: u32, up_cin: u32) -> Result<Self> {
        Self::upload_upsampled_for(ctx, weight, bias, cout, cin, up_cin, default_nv(cout))
    }

    /// [`ConvWeights::upload_upsampled`] packed for `nv` vec4 channel groups per invocation
    /// (benchmarks).
    pub fn upload_upsampled_for(ctx: &GpuContext, weight: &[f32], bias: Option<&[f32]>, cout: u32, cin: u32, up_cin: u32, nv: u32) -> Result<Self> {
        if up_cin == 0 || up_cin > cin {
            return Err(Error::invalid("conv2d upsampled channels", format!("{up_cin} of {cin} input channels")));
        }
        Self::pack(ctx, weight, bias, cout, cin, 3, nv, up_cin)
    }

    #[allow(clippy::too_many_arguments)]
    fn pack(ctx: &GpuContext, weight: &[f32], bias: Option<&[f32]>, cout: u32, cin: u32, kernel: u32, nv: u32, up_cin: u32) -> Result<Self> {
        let kk = (kernel * kernel) as usize;
        let (co, ci, up) = (cout as usize, cin as usize, up_cin as usize);
        // vec4 slots per output-channel vec4: 3x3 taps of the full-resolution channels, 16 parity
        // taps of the upsampled ones.
        let slots = (ci - up) * kk + up * 16;
        if weight.len() != co * ci * kk {
            return Err(Error::weights("conv2d weight", format!("{} values, expected {cout}x{cin}x{kernel}x{kernel}", weight.len())));
        }
        if let Some(b) = bias {
            if b.len() != co {
                return Err(Error::weights("conv2d bias", format!("{} values, expected {cout}", b.len())));
            }
        }
        if !(1..=4).contains(&nv) {
            return Err(Error::invalid("conv2d channel groups", format!("{nv} (1..=4)")));
        }
        let max_bytes = ctx.limits.max_uniform_buffer_binding_size.min(u32::MAX as u64) as u32;
        let align_vec4 = (ctx.limits.min_uniform_buffer_offset_alignment / 16).max(1);
        // Fewer channels per invocation when one group's weights would not fit a binding.
        let mut nv = nv;
        let gstride = loop {
            let g = slots as u32 * nv;
            let g = g.div_ceil(align_vec4) * align_vec4;
            if g * 16 <= max_bytes {
                break g;
            }
            if nv == 1 {
                return Err(Error::weights(
                    "conv2d weight",
                    format!("{cin} input channels x {kernel}x{kernel} exceed one uniform binding ({max_bytes} bytes)"),
                ));
            }
            nv -= 1;
        };
        let nvu = nv as usize;
        let total_groups = cout.div_ceil(4 * nv);
        let chunk_groups = (max_bytes / (gstride * 16)).clamp(1, total_groups);
        let padded_groups = total_groups.div_ceil(chunk_groups) * chunk_groups;
        let mut packed = vec![0.0f32; (padded_groups * gstride) as usize * 4];
        for o in 0..co {
            let (g, within) = (o / (4 * nvu), o % (4 * nvu));
            let (v, q) = (within / 4, within % 4);
            let base = g * gstride as usize;
            for i in up..ci {
                for t in 0..kk {
                    let vec = base + ((i - up) * kk + t) * nvu + v;
                    packed[vec * 4 + q] = weight[(o * ci + i) * kk + t];
                }
            }
            let up_base = base + (ci - up) * kk * nvu;
            for i in 0..up {
                let w3 = &weight[(o * ci + i) * 9..(o * ci + i + 1) * 9];
                for parity in 0..4 {
                    for tap in 0..4 {
                        let sum: f64 = upsampled_taps(parity / 2, tap / 2)
                            .iter()
                            .flat_map(|&ky| upsampled_taps(parity % 2, tap % 2).iter().map(move |&kx| w3[ky * 3 + kx] as f64))
                            .sum();
                        let vec = up_base + (i * 16 + parity * 4 + tap) * nvu + v;
                        packed[vec * 4 + q] = sum as f32;
                    }
                }
            }
        }
        let mut b4 = vec![0.0f32; (total_groups * nv) as usize * 4];
        if let Some(b) = bias {
            b4[..co].copy_from_slice(b);
        }
        Ok(ConvWeights {
            cout,
            cin,
            kernel,
            nv,
            gstride,
            chunk_groups,
            total_groups,
            up_cin,
            packed: Tensor::upload(ctx, Shape::new(1, 1, 1, packed.len() as u32), &packed)?,
            bias: Tensor::upload(ctx, Shape::new(1, 1, 1, b4.len() as u32), &b4)?,
        })
    }
}

/// Records `output = act(conv(input, weights) + bias)`. `output` may be a channel view.
pub fn record_conv2d(ctx: &GpuContext, rec: &mut Recorder, input: &Tensor, weights: &ConvWeights, stride: u32, act: Activation, output: &Tensor) -> Result<()> {
    record_conv2d_tiled(ctx, rec, input, weights, stride, act, output, None)
}

/// Records the 3x3 stride-1 conv of `input` whose first `weights.up_cin` channels are
/// `upsample2x(up_source, Nearest)`, reading `up_source` (`[N, up_cin, H/2, W/2]`, may be a channel
/// view) instead: those channels of `input` are not read, so they need not be written. Weights
/// from [`ConvWeights::upload_upsampled`].
pub fn record_conv2d_upsampled(
    ctx: &GpuContext,
    rec: &mut Recorder,
    input: &Tensor,
    up_source: &Tensor,
    weights: &ConvWeights,
    act: Activation,
    output: &Tensor,
) -> Result<()> {
    record_conv2d_upsampled_tiled(ctx, rec, input, up_source, weights, act, output, None)
}

/// [`record_conv2d_upsampled`] with an explicit register tile `(px, rows)`, both even (kernel
/// benchmarks), or the default for the shape.
#[allow(clippy::too_many_arguments)]
pub fn record_conv2d_upsampled_tiled(
    ctx: &GpuContext,
    rec: &mut Recorder,
    input: &Tensor,
    up_source: &Tensor,
    weights: &ConvWeights,
    act: Activation,
    output: &Tensor,
    tile: Option<(u32, u32)>,
) -> Result<()> {
    let s = input.shape;
    if weights.up_cin == 0 {
        return Err(Error::invalid("conv2d upsampled source", "the weights were not packed for one (ConvWeights::upload_upsampled)"));
    }
    check_conv_shapes(input, weights, 1, output)?;
    if s.h % 2 != 0 || s.w % 2 != 0 || up_source.shape != Shape::new(s.n, weights.up_cin, s.h / 2, s.w / 2) {
        return Err(Error::invalid(
            "conv2d upsampled source",
            format!("shape {} for an input of {}: needs [{}, {}, {}, {}] (even input sizes)", up_source.shape, s, s.n, weights.up_cin, s.h / 2, s.w / 2),
        ));
    }
    // Even tiles, so that every tile starts on an even row and column.
    let (px, rows) = tile.unwrap_or_else(|| (default_tile(s.w).0.max(2), default_upsampled_rows(s.h)));
    if px == 0 || rows == 0 || px % 2 != 0 || rows % 2 != 0 || px > 16 || rows > 8 {
        return Err(Error::invalid("conv2d upsampled tile", format!("{px} x {rows} (even; px 2..=16, rows 2..=8)")));
    }
    record_conv2d_spec(ctx, rec, input, Some(up_source), weights, 1, act, output, (px, rows), None, false)
}

/// [`record_conv2d`] with an explicit register tile `(px, rows)` (kernel benchmarks), or the
/// default for the shape.
#[allow(clippy::too_many_arguments)]
pub fn record_conv2d_tiled(
    ctx: &GpuContext,
    rec: &mut Recorder,
    input: &Tensor,
    weights: &ConvWeights,
    stride: u32,
    act: Activation,
    output: &Tensor,
    tile: Option<(u32, u32)>,
) -> Result<()> {
    check_conv_shapes(input, weights, stride, output)?;
    let (px, rows) = tile.unwrap_or_else(|| default_tile(output.shape.w));
    if px == 0 || rows == 0 || px > 16 || rows > 8 {
        return Err(Error::invalid("conv2d tile", format!("{px} x {rows} (px 1..=16, rows 1..=8)")));
    }
    if weights.up_cin > 0 {
        return Err(Error::invalid("conv2d weights", "packed for an upsampled source: record_conv2d_upsampled"));
    }
    record_conv2d_spec(ctx, rec, input, None, weights, stride, act, output, (px, rows), None, false)
}

/// The gate of [`record_conv2d_gated`], and the head's weights `[cout]` and output `[N, 1, HO, WO]`.
pub struct ConvGate<'a> {
    pub gate: &'a Tensor,
    pub head: Option<(&'a Tensor, &'a Tensor)>,
}

/// Records `output = act(conv(input)) * gate`, `gate.gate` `[1, cout, HO, WO]` (a channel view
/// may be) multiplying every batch item alike, and with `gate.head = (weight, out)` also
/// `out[n] = sum_c weight[c] * output[n, c]`: a 1x1 head over a gated conv, as the JVP of a
/// level's head needs it, in one pass. The head needs every output channel in one channel group
/// (`cout <= 4 * weights.nv`).
#[allow(clippy::too_many_arguments)]
pub fn record_conv2d_gated(
    ctx: &GpuContext,
    rec: &mut Recorder,
    input: &Tensor,
    weights: &ConvWeights,
    stride: u32,
    act: Activation,
    gate: &ConvGate,
    output: &Tensor,
) -> Result<()> {
    check_conv_shapes(input, weights, stride, output)?;
    check_gate(weights, gate, output)?;
    let tile = default_tile(output.shape.w);
    record_conv2d_spec(ctx, rec, input, None, weights, stride, act, output, tile, Some(gate), false)
}

/// [`record_conv2d_gated`] (3x3, stride 1) over the bilinear x2 upsampling (PyTorch's,
/// align_corners=False) of `source` `[N, cin, H/2, W/2]`, interpolated as the conv loads it: the
/// upsampled tensor is never formed. `output` is `[N, cout, H, W]`; needs `W % 8 == 0` (8-pixel
/// tiles on whole source vec4s). `source` may be a channel view.
#[allow(clippy::too_many_arguments)]
pub fn record_conv2d_gated_bilinear(
    ctx: &GpuContext,
    rec: &mut Recorder,
    source: &Tensor,
    weights: &ConvWeights,
    act: Activation,
    gate: &ConvGate,
    output: &Tensor,
) -> Result<()> {
    let s = output.shape;
    let want = Shape::new(s.n, weights.cin, s.h / 2, s.w / 2);
    if weights.kernel != 3 || s.h % 2 != 0 || s.w % 8 != 0 || source.shape != want {
        return Err(Error::invalid(
            "conv2d over a bilinear source",
            format!(
                "source {}, {}x{} weights, output {s}: needs a 3x3 conv, a source {want} and an output width that is a multiple of 8",
                source.shape, weights.kernel, weights.kernel
            ),
        ));
    }
    if weights.cout != s.c {
        return Err(Error::invalid("conv2d output", format!("{} channels, weights give {}", s.c, weights.cout)));
    }
    check_gate(weights, gate, output)?;
    // 8 pixels per invocation at every width: the source's vec4s hold a tile's columns.
    let tile = (8, default_tile(s.w).1);
    record_conv2d_spec(ctx, rec, source, None, weights, 1, act, output, tile, Some(gate), true)
}

/// The gate's and the head's shapes against the conv's output.
fn check_gate(weights: &ConvWeights, gate: &ConvGate, output: &Tensor) -> Result<()> {
    if weights.up_cin > 0 {
        return Err(Error::invalid("conv2d gated", "weights packed for an upsampled source are not supported"));
    }
    let s = output.shape;
    if gate.gate.shape != Shape::new(1, s.c, s.h, s.w) {
        return Err(Error::invalid("conv2d gate", format!("shape {}, the output {} needs [1, {}, {}, {}]", gate.gate.shape, s, s.c, s.h, s.w)));
    }
    if let Some((weight, out)) = gate.head {
        if weights.total_groups != 1 {
            return Err(Error::invalid(
                "conv2d gated head",
                format!("{} output channels in {} groups: the head needs one", weights.cout, weights.total_groups),
            ));
        }
        if weight.shape.numel() != s.c as usize {
            return Err(Error::invalid("conv2d gated head weight", format!("{} values for {} channels", weight.shape.numel(), s.c)));
        }
        if out.shape != Shape::new(s.n, 1, s.h, s.w) || !out.is_contiguous() {
            return Err(Error::invalid("conv2d gated head output", format!("shape {}, expected [{}, 1, {}, {}] (contiguous)", out.shape, s.n, s.h, s.w)));
        }
    }
    Ok(())
}

/// Plain-Rust reference of [`record_conv2d_gated`] from [`conv2d_ref`]: the gated output, and the
/// head's sum over channels with `head` weights.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_gated_ref(
    x: &[f32],
    n: usize,
    cin: usize,
    h: usize,
    w: usize,
    weight: &[f32],
    cout: usize,
    kernel: usize,
    stride: usize,
    gate: &[f32],
    head: &[f32],
) -> (Vec<f32>, Vec<f32>) {
    let mut y = conv2d_ref(x, n, cin, h, w, weight, None, cout, kernel, stride, Activation::None);
    let plane = y.len() / (n * cout);
    let mut sum = vec![0.0f32; n * plane];
    for b in 0..n {
        for c in 0..cout {
            for p in 0..plane {
                let v = &mut y[(b * cout + c) * plane + p];
                *v *= gate[c * plane + p];
                sum[b * plane + p] += head[c] * *v;
            }
        }
    }
    (y, sum)
}

fn check_conv_shapes(input: &Tensor, weights: &ConvWeights, stride: u32, output: &Tensor) -> Result<()> {
    if input.shape.c != weights.cin {
        return Err(Error::invalid("conv2d input", format!("{} channels, weights take {}", input.shape.c, weights.cin)));
    }
    if stride != 1 && stride != 2 {
        return Err(Error::invalid("conv2d stride", format!("{stride} (1 or 2 supported)")));
    }
    let (ho, wo) = out_size(input.shape.h, input.shape.w, weights.kernel, stride);
    let want = Shape::new(input.shape.n, weights.cout, ho, wo);
    if output.shape != want {
        return Err(Error::invalid("conv2d output", format!("shape {} but the conv gives {}", output.shape, want)));
    }
    Ok(())
}

/// The dispatches of a checked conv, one per chunk of channel groups.
#[allow(clippy::too_many_arguments)]
fn record_conv2d_spec(
    ctx: &GpuContext,
    rec: &mut Recorder,
    input: &Tensor,
    up_source: Option<&Tensor>,
    weights: &ConvWeights,
    stride: u32,
    act: Activation,
    output: &Tensor,
    (px, rows): (u32, u32),
    gate: Option<&ConvGate>,
    bilinear: bool,
) -> Result<()> {
    // A bilinear source is read at half the conv's input resolution.
    let (h, w) = if bilinear { (2 * input.shape.h, 2 * input.shape.w) } else { (input.shape.h, input.shape.w) };
    let chunk_bytes = (weights.chunk_groups * weights.gstride * 16) as u64;
    for (chunk, g0) in (0..weights.total_groups).step_by(weights.chunk_groups as usize).enumerate() {
        let spec = ConvSpec {
            n: input.shape.n,
            cin: weights.cin,
            h,
            w,
            cout: weights.cout,
            kernel: weights.kernel,
            stride,
            act,
            in_coff: input.channel_offset,
            in_cstride: input.channel_stride,
            out_coff: output.channel_offset,
            out_cstride: output.channel_stride,
            px,
            rows,
            nv: weights.nv,
            g0,
            groups: weights.chunk_groups.min(weights.total_groups - g0),
            gstride: weights.gstride,
            up_cin: weights.up_cin,
            up_coff: up_source.map_or(0, |u| u.channel_offset),
            up_cstride: up_source.map_or(0, |u| u.channel_stride),
            gate: gate.map(|g| g.gate.channel_offset),
            head: gate.is_some_and(|g| g.head.is_some()),
            bilinear,
        };
        let kernel = ctx.kernel(&spec.key(), || generate(&spec))?;
        // The chunk's weights are bound at its offset; the shader declares a full chunk.
        let mut bindings = vec![
            Binding::whole(input),
            Binding::range(&weights.packed, chunk as u64 * chunk_bytes, (spec.groups * spec.gstride * 16) as u64),
            Binding::whole(&weights.bias),
            Binding::whole(output),
        ];
        if let Some(u) = up_source {
            bindings.push(Binding::whole(u));
        }
        if let Some(g) = gate {
            bindings.push(Binding::whole(g.gate));
            if let Some((weight, out)) = g.head {
                bindings.extend([Binding::whole(weight), Binding::whole(out)]);
            }
        }
        rec.dispatch_bindings(&kernel, &bindings, spec.workgroups())?;
    }
    Ok(())
}

/// Plain-Rust reference (f64 accumulation): `x` `[n, cin, h, w]`, `weight` `[cout, cin, k, k]`.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_ref(
    x: &[f32],
    n: usize,
    cin: usize,
    h: usize,
    w: usize,
    weight: &[f32],
    bias: Option<&[f32]>,
    cout: usize,
    kernel: usize,
    stride: usize,
    act: Activation,
) -> Vec<f32> {
    let pad = (kernel / 2) as isize;
    let (ho, wo) = out_size(h as u32, w as u32, kernel as u32, stride as u32);
    let (ho, wo) = (ho as usize, wo as usize);
    let mut y = vec![0.0f32; n * cout * ho * wo];
    for b in 0..n {
        for o in 0..cout {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut acc = bias.map_or(0.0, |bb| bb[o] as f64);
                    for i in 0..cin {
                        for ky in 0..kernel {
                            let iy = (oy * stride) as isize + ky as isize - pad;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            for kx in 0..kernel {
                                let ix = (ox * stride) as isize + kx as isize - pad;
                                if ix < 0 || ix >= w as isize {
                                    continue;
                                }
                                let xv = x[((b * cin + i) * h + iy as usize) * w + ix as usize] as f64;
                                let wv = weight[((o * cin + i) * kernel + ky) * kernel + kx] as f64;
                                acc += xv * wv;
                            }
                        }
                    }
                    y[((b * cout + o) * ho + oy) * wo + ox] = act.apply_f64(acc) as f32;
                }
            }
        }
    }
    y
}
