//! Kernel benchmark: does half precision make the conv faster on this adapter? One 3x3 conv
//! (`cargo bench --bench f16 -- [CIN COUT H W]`, default 40 16 192 256: the decoder's full-resolution
//! conv without its upsampled channels), the runtime's generated kernel at its default tile, in three
//! precisions, alternated in one process:
//! - `f32`: the runtime's kernel as it is;
//! - `f16 storage`: the input tensor stored as f16 and converted to f32 as it is loaded;
//! - `f16 arithmetic`: f16 input, f16 weights and f16 accumulators (the output stays f32).
//!
//! Needs SHADER_F16 (Mesa >= 24 lavapipe reports it). Prints each variant's median of 10 runs (after 2
//! warm-ups) in each of 3 rounds, and its largest difference from the f32 output.

use std::time::Instant;

use codemapping::bench::median;
use codemapping::gpu::{GpuContext, Shape, Tensor};
use codemapping::net::layers::conv2d::{default_tile, generate, out_size, ConvSpec};
use codemapping::net::layers::{Activation, ConvWeights};

#[derive(Clone, Copy, PartialEq)]
enum Precision {
    F32,
    F16Storage,
    F16Arithmetic,
}

impl Precision {
    fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::F16Storage => "f16 storage",
            Precision::F16Arithmetic => "f16 arithmetic",
        }
    }
}

/// The runtime's kernel source, rewritten for `precision`. The generated code's shapes are known
/// (vec4 input loads `let m = select(vec4<f32>(0.0), inp[..], ok);`, scalar ones
/// `let l = select(0.0, inp[..].w, ok);`, vec4 accumulators, `fma(vec4<f32>(x), w, a)`), so the
/// rewrite is line by line.
fn rewrite(source: &str, precision: Precision) -> String {
    if precision == Precision::F32 {
        return source.to_string();
    }
    let arithmetic = precision == Precision::F16Arithmetic;
    let mut out = String::from("enable f16;\n");
    for line in source.lines() {
        let mut l = line.replace("var<storage, read> inp: array<vec4<f32>>", "var<storage, read> inp: array<vec4<f16>>");
        if l.trim_start().starts_with("let ") && l.contains("inp[") {
            l = l.replace("select(vec4<f32>(0.0)", "select(vec4<f16>(0.0)");
            if !arithmetic {
                // Converted once per load; the arithmetic stays f32.
                let to_f32 = if l.contains("select(vec4<f16>") { "vec4<f32>(" } else { "f32(" };
                l = l.replacen("= select(", &format!("= {to_f32}select("), 1).replacen(");", "));", 1);
            }
        }
        if arithmetic {
            l = l.replace("= vec4<f32>(0.0);", "= vec4<f16>(0.0);");
            if l.contains("= wts[") {
                l = l.replacen("= wts[", "= vec4<f16>(wts[", 1).replacen("];", "]);", 1);
            }
            l = l.replace("= fma(vec4<f32>(", "= fma(vec4<f16>(");
            if l.contains("= activate(a") {
                l = l.replacen("activate(a", "activate(vec4<f32>(a", 1).replacen(" + bv", ") + bv", 1);
            }
        }
        out.push_str(&l);
        out.push('\n');
    }
    out
}

fn main() {
    let args: Vec<u32> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let [cin, cout, h, w] = if args.len() >= 4 { [args[0], args[1], args[2], args[3]] } else { [40, 16, 192, 256] };
    let ctx = GpuContext::new().expect("GPU adapter");
    if !ctx.features.contains(wgpu::Features::SHADER_F16) {
        eprintln!("{} does not report SHADER_F16", ctx.describe());
        std::process::exit(2);
    }
    let x: Vec<f32> = (0..cin * h * w).map(|i| ((i % 97) as f32) / 97.0).collect();
    let wt: Vec<f32> = (0..cout * cin * 9).map(|i| ((i % 13) as f32 - 6.0) / 50.0).collect();
    let b: Vec<f32> = (0..cout).map(|i| i as f32 / 100.0).collect();
    let halves: Vec<u16> = x.iter().map(|&v| half::f16::from_f32(v).to_bits()).collect();
    let input32 = Tensor::upload(&ctx, Shape::new(1, cin, h, w), &x).unwrap();
    let input16 = Tensor::upload(&ctx, Shape::new(1, 1, 1, cin * h * w / 2), bytemuck::cast_slice(&halves)).unwrap();
    let weights = ConvWeights::upload(&ctx, &wt, Some(&b), cout, cin, 3).unwrap();
    assert_eq!(weights.chunk_groups, weights.total_groups, "one chunk of weights");
    let (ho, wo) = out_size(h, w, 3, 1);
    let (px, rows) = default_tile(wo);
    let spec = ConvSpec {
        n: 1,
        cin,
        h,
        w,
        cout,
        kernel: 3,
        stride: 1,
        act: Activation::Relu,
        in_coff: 0,
        in_cstride: cin,
        out_coff: 0,
        out_cstride: cout,
        px,
        rows,
        nv: weights.nv,
        g0: 0,
        groups: weights.total_groups,
        gstride: weights.gstride,
        up_cin: 0,
        up_coff: 0,
        up_cstride: 0,
        gate: None,
        head: false,
        bilinear: false,
    };
    let flop = 2.0 * (cout * ho * wo) as f64 * (cin * 9) as f64;
    println!("conv {cin}->{cout} {h}x{w} k3, {} channels x {px} px x {rows} rows, on {}: {:.3} GFLOP", 4 * weights.nv, ctx.describe(), flop / 1e9);
    let precisions = [Precision::F32, Precision::F16Storage, Precision::F16Arithmetic];
    let base = generate(&spec);
    let kernels: Vec<_> = precisions
        .iter()
        .map(|&p| ctx.kernel(&format!("f16bench_{}", p.name()), || rewrite(&base, p)).unwrap_or_else(|e| panic!("{}: {e}", p.name())))
        .collect();
    let outputs: Vec<Tensor> = precisions.iter().map(|_| Tensor::empty(&ctx, Shape::new(1, cout, ho, wo))).collect();
    for round in 1..=3 {
        for (i, &p) in precisions.iter().enumerate() {
            let input = if p == Precision::F32 { &input32 } else { &input16 };
            let mut times = Vec::new();
            for run in 0..12 {
                let t0 = Instant::now();
                let mut rec = ctx.recorder("f16 bench");
                rec.dispatch(&kernels[i], &[input, &weights.packed, &weights.bias, &outputs[i]], spec.workgroups()).unwrap();
                rec.submit();
                ctx.wait().unwrap();
                if run >= 2 {
                    times.push(t0.elapsed().as_secs_f64() * 1e3);
                }
            }
            let m = median(&times);
            println!("  round {round}  {:15} {m:7.2} ms  {:6.1} GFLOP/s", p.name(), flop / m / 1e6);
        }
    }
    let reference = outputs[0].download(&ctx).unwrap();
    let scale = reference.iter().fold(0f32, |a, v| a.max(v.abs()));
    for (i, &p) in precisions.iter().enumerate().skip(1) {
        let got = outputs[i].download(&ctx).unwrap();
        let worst = reference.iter().zip(&got).fold(0f32, |a, (r, g)| a.max((r - g).abs()));
        println!("  {:15} largest difference from f32: {worst:.2e} (outputs up to {scale:.2})", p.name());
    }
}
