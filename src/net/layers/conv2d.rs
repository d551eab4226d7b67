//! conv2d (1x1 and 3x3, stride 1 and 2, zero padding k/2) with fused bias and activation:
//! the generated WGSL kernel (template `wgsl/net/conv2d.wgsl`) and its plain-Rust reference.

use std::fmt::Write;

use crate::gpu::{GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

use super::Activation;

const TEMPLATE: &str = include_str!("../../../wgsl/net/conv2d.wgsl");

const COMPONENTS: [&str; 4] = ["x", "y", "z", "w"];

/// Output channels per invocation (one vec4).
const CO: u32 = 4;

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
}

impl ConvSpec {
    pub fn out_hw(&self) -> (u32, u32) {
        out_size(self.h, self.w, self.kernel, self.stride)
    }
    /// Rows can be read as vec4 when they are whole vec4s and the tile starts on one.
    fn vec4_loads(&self) -> bool {
        self.w % 4 == 0 && self.px % 4 == 0
    }
    /// Output rows as vec4 stores: whole vec4 rows, tiles starting on one.
    fn vec4_stores(&self) -> bool {
        self.out_hw().1 % 4 == 0 && self.px % 4 == 0
    }
    fn groups(&self) -> u32 {
        self.cout.div_ceil(CO)
    }
    fn key(&self) -> String {
        format!(
            "conv2d_n{}_ci{}_{}x{}_co{}_k{}_s{}_{:?}_in{}of{}_out{}of{}_t{}x{}",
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
            self.rows
        )
    }
    pub fn workgroups(&self) -> [u32; 3] {
        let (ho, wo) = self.out_hw();
        [wo.div_ceil(8 * self.px), ho.div_ceil(8 * self.rows), self.n * self.groups()]
    }
}

/// Output size of a conv with padding k/2.
pub fn out_size(h: u32, w: u32, kernel: u32, stride: u32) -> (u32, u32) {
    let pad = kernel / 2;
    ((h + 2 * pad - kernel) / stride + 1, (w + 2 * pad - kernel) / stride + 1)
}

/// Register tile chosen by shape: wide tiles where the image is wide enough (measured fastest on
/// lavapipe: 8 px x 3 rows for 3x3 stride 1), narrower ones for small images and strided convs.
pub fn default_tile(kernel: u32, stride: u32, wo: u32) -> (u32, u32) {
    let px = if wo >= 64 { 8 } else if wo >= 32 { 4 } else { 2 };
    let rows = if kernel == 1 { 2 } else if stride == 1 { 3 } else { 2 };
    (px, rows)
}

/// Generates the specialised WGSL source.
pub fn generate(spec: &ConvSpec, max_workgroup_bytes: u32) -> String {
    let k = spec.kernel;
    let s = spec.stride;
    let kk = k * k;
    let (ho, wo) = spec.out_hw();
    let staged = spec.cin * kk * 16 <= max_workgroup_bytes;
    let vec4_loads = spec.vec4_loads();
    let vec4_stores = spec.vec4_stores();

    let mut src = String::new();
    for (name, v) in [
        ("CIN", spec.cin),
        ("H", spec.h),
        ("W", spec.w),
        ("COUT", spec.cout),
        ("HO", ho),
        ("WO", wo),
        ("KK", kk),
        ("GROUPS", spec.groups()),
        ("PX", spec.px),
        ("ROWS", spec.rows),
        ("IN_COFF", spec.in_coff),
        ("IN_CSTRIDE", spec.in_cstride),
        ("OUT_COFF", spec.out_coff),
        ("OUT_CSTRIDE", spec.out_cstride),
    ] {
        writeln!(src, "const {name}: u32 = {v}u;").unwrap();
    }

    let staging_decl = if staged { format!("var<workgroup> sw: array<vec4<f32>, {}>;", spec.cin * kk) } else { String::new() };
    let staging_load = if staged {
        "    let lidx = lid.y * 8u + lid.x;\n    for (var i = lidx; i < CIN * KK; i += 64u) {\n        sw[i] = wts[wbase + i];\n    }\n    workgroupBarrier();".to_string()
    } else {
        String::new()
    };
    let activation = match spec.act {
        Activation::None => "    return v;",
        Activation::Relu => "    return max(v, vec4<f32>(0.0));",
        Activation::Sigmoid => "    return 1.0 / (1.0 + exp(-v));",
    };

    let mut accumulators = String::new();
    for r in 0..spec.rows {
        for j in 0..spec.px {
            writeln!(accumulators, "    var a{r}_{j} = vec4<f32>(0.0);").unwrap();
        }
    }

    let InputCode { geometry, loads, val } = input_code(spec);
    let mut body = loads;
    for ky in 0..k {
        for kx in 0..k {
            let tap = ky * k + kx;
            if staged {
                writeln!(body, "        let w{tap} = sw[ci * KK + {tap}u];").unwrap();
            } else {
                writeln!(body, "        let w{tap} = wts[wbase + ci * KK + {tap}u];").unwrap();
            }
            for r in 0..spec.rows {
                for j in 0..spec.px {
                    let ir = r * s + ky;
                    let ic = j * s + kx;
                    writeln!(body, "        a{r}_{j} = fma(vec4<f32>({}), w{tap}, a{r}_{j});", val(ir, ic)).unwrap();
                }
            }
        }
    }

    let mut store = String::new();
    let channel_guard = spec.cout % CO != 0;
    let guarded = |q: usize, line: String| {
        if channel_guard && q > 0 {
            format!("            if (g * 4u + {q}u < COUT) {{ {line} }}\n")
        } else {
            format!("            {line}\n")
        }
    };
    for r in 0..spec.rows {
        writeln!(store, "    if (y0 + {r}u < HO) {{").unwrap();
        if vec4_stores {
            // Four pixels of one channel per store: lavapipe scatters each lane's store, so fewer,
            // wider stores are faster.
            for j4 in 0..spec.px / 4 {
                writeln!(store, "        if (x0 + {}u < WO) {{", 4 * j4).unwrap();
                for j in 4 * j4..4 * j4 + 4 {
                    writeln!(store, "            let o{r}_{j} = activate(a{r}_{j} + bv);").unwrap();
                }
                writeln!(store, "            let p{r}_{j4} = (out_batch + (y0 + {r}u) * WO + x0) / 4u + {j4}u;").unwrap();
                for (q, comp) in ["x", "y", "z", "w"].iter().enumerate() {
                    let j = 4 * j4;
                    let line = format!(
                        "outp[p{r}_{j4} + {q}u * HO * WO / 4u] = vec4<f32>(o{r}_{}.{comp}, o{r}_{}.{comp}, o{r}_{}.{comp}, o{r}_{}.{comp});",
                        j, j + 1, j + 2, j + 3
                    );
                    store.push_str(&guarded(q, line));
                }
                writeln!(store, "        }}").unwrap();
            }
        } else {
            for j in 0..spec.px {
                writeln!(store, "        if (x0 + {j}u < WO) {{").unwrap();
                writeln!(store, "            let o{r}_{j} = activate(a{r}_{j} + bv);").unwrap();
                writeln!(store, "            let p{r}_{j} = out_batch + (y0 + {r}u) * WO + x0 + {j}u;").unwrap();
                for (q, comp) in ["x", "y", "z", "w"].iter().enumerate() {
                    store.push_str(&guarded(q, format!("outp[p{r}_{j} + {q}u * HO * WO] = o{r}_{j}.{comp};")));
                }
                writeln!(store, "        }}").unwrap();
            }
        }
        writeln!(store, "    }}").unwrap();
    }

    src.push_str(
        &TEMPLATE
            .replace("///OUTPUT_DECL", if vec4_stores {
                "@group(0) @binding(3) var<storage, read_write> outp: array<vec4<f32>>;"
            } else {
                "@group(0) @binding(3) var<storage, read_write> outp: array<f32>;"
            })
            .replace("///INPUT_DECL", if vec4_loads {
                "@group(0) @binding(0) var<storage, read> inp: array<vec4<f32>>;"
            } else {
                "@group(0) @binding(0) var<storage, read> inp: array<f32>;"
            })
            .replace("///CHANNEL_BASE", if vec4_loads {
                "        let cb4 = (in_batch + ci * H * W) / 4u;"
            } else {
                "        let cb = in_batch + ci * H * W;"
            })
            .replace("///STAGING_DECL", &staging_decl)
            .replace("///STAGING_LOAD", &staging_load)
            .replace("///ACTIVATION", activation)
            .replace("///GEOMETRY", &geometry)
            .replace("///ACCUMULATORS", &accumulators)
            .replace("///BODY", &body)
            .replace("///STORE", &store),
    );
    src
}

/// Generated input addressing (outside the channel loop), per-channel loads, and the expression of
/// the input value at tile row `r`, column `c` (rows/columns counted from the tile's first input).
struct InputCode {
    geometry: String,
    loads: String,
    val: Box<dyn Fn(u32, u32) -> String>,
}

fn input_code(spec: &ConvSpec) -> InputCode {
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

/// Conv weights on the device, packed for the kernel (see the template's header).
pub struct ConvWeights {
    pub cout: u32,
    pub cin: u32,
    pub kernel: u32,
    pub packed: Tensor,
    pub bias: Tensor,
}

impl ConvWeights {
    /// `weight`: `[cout, cin, k, k]` row-major (PyTorch); `bias`: `[cout]` or `None` (zero).
    pub fn upload(ctx: &GpuContext, weight: &[f32], bias: Option<&[f32]>, cout: u32, cin: u32, kernel: u32) -> Result<Self> {
        let kk = (kernel * kernel) as usize;
        let (co, ci) = (cout as usize, cin as usize);
        if weight.len() != co * ci * kk {
            return Err(Error::weights("conv2d weight", format!("{} values, expected {cout}x{cin}x{kernel}x{kernel}", weight.len())));
        }
        if let Some(b) = bias {
            if b.len() != co {
                return Err(Error::weights("conv2d bias", format!("{} values, expected {cout}", b.len())));
            }
        }
        let groups = co.div_ceil(CO as usize);
        let mut packed = vec![0.0f32; groups * ci * kk * 4];
        for o in 0..co {
            let (g, q) = (o / 4, o % 4);
            for i in 0..ci {
                for t in 0..kk {
                    packed[((g * ci + i) * kk + t) * 4 + q] = weight[(o * ci + i) * kk + t];
                }
            }
        }
        let mut b4 = vec![0.0f32; groups * 4];
        if let Some(b) = bias {
            b4[..co].copy_from_slice(b);
        }
        Ok(ConvWeights {
            cout,
            cin,
            kernel,
            packed: Tensor::upload(ctx, Shape::new(1, 1, 1, packed.len() as u32), &packed)?,
            bias: Tensor::upload(ctx, Shape::new(1, 1, 1, b4.len() as u32), &b4)?,
        })
    }
}

/// Records `output = act(conv(input, weights) + bias)`. `output` may be a channel view.
pub fn record_conv2d(
    ctx: &GpuContext,
    rec: &mut Recorder,
    input: &Tensor,
    weights: &ConvWeights,
    stride: u32,
    act: Activation,
    output: &Tensor,
) -> Result<()> {
    record_conv2d_tiled(ctx, rec, input, weights, stride, act, output, None)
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
    let (h, w) = (input.shape.h, input.shape.w);
    if input.shape.c != weights.cin {
        return Err(Error::invalid("conv2d input", format!("{} channels, weights take {}", input.shape.c, weights.cin)));
    }
    if stride != 1 && stride != 2 {
        return Err(Error::invalid("conv2d stride", format!("{stride} (1 or 2 supported)")));
    }
    let (ho, wo) = out_size(h, w, weights.kernel, stride);
    let want = Shape::new(input.shape.n, weights.cout, ho, wo);
    if output.shape != want {
        return Err(Error::invalid("conv2d output", format!("shape {} but the conv gives {}", output.shape, want)));
    }
    let (px, rows) = tile.unwrap_or_else(|| default_tile(weights.kernel, stride, wo));
    if px == 0 || rows == 0 || px > 16 || rows > 8 {
        return Err(Error::invalid("conv2d tile", format!("{px} x {rows} (px 1..=16, rows 1..=8)")));
    }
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
    };
    let max_wg = ctx.limits.max_compute_workgroup_storage_size;
    let kernel = ctx.kernel(&spec.key(), || generate(&spec, max_wg))?;
    rec.dispatch(&kernel, &[input, &weights.packed, &weights.bias, output], spec.workgroups())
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
