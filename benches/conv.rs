//! Kernel benchmark: one conv2d shape across register tiles (output channels x pixels x rows per
//! invocation), on the current adapter.
//! `cargo bench --bench conv -- [CIN COUT H W K STRIDE [UP_CIN]]` (default: 32 32 192 256 3 1, the
//! shape of the lavapipe probe in ../shared/notes). With UP_CIN > 0 (3x3, stride 1) the first
//! UP_CIN input channels are read from a nearest x2 upsampled source at half resolution, as the
//! decoder's convs do (`record_conv2d_upsampled`). Prints the median of 10 runs after 2 warm-ups per
//! tile; GFLOP/s counts the MACs the kernel does (4 per upsampled channel and output, not 9).
//! `CONV_TILES="NV,PX,ROWS;..."` times those tiles, in that order, instead of the built-in list.

use std::time::Instant;

use codemapping::bench::median;
use codemapping::gpu::{GpuContext, Shape, Tensor};
use codemapping::net::layers::conv2d::{out_size, record_conv2d_tiled, record_conv2d_upsampled_tiled};
use codemapping::net::layers::{Activation, ConvWeights};

fn main() {
    let args: Vec<u32> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let [cin, cout, h, w, k, s] = if args.len() >= 6 { [args[0], args[1], args[2], args[3], args[4], args[5]] } else { [32, 32, 192, 256, 3, 1] };
    let up = args.get(6).copied().unwrap_or(0);
    if up > 0 && (k != 3 || s != 1 || up > cin || h % 2 != 0 || w % 2 != 0) {
        eprintln!("UP_CIN {up} needs a 3x3 stride-1 conv of even size with at least that many input channels");
        std::process::exit(2);
    }
    let ctx = GpuContext::new().expect("GPU adapter");
    let x: Vec<f32> = (0..cin * h * w).map(|i| ((i % 97) as f32) / 97.0).collect();
    let xu: Vec<f32> = (0..up * h * w / 4).map(|i| ((i % 89) as f32) / 89.0).collect();
    let wt: Vec<f32> = (0..cout * cin * k * k).map(|i| ((i % 13) as f32 - 6.0) / 50.0).collect();
    let input = Tensor::upload(&ctx, Shape::new(1, cin, h, w), &x).unwrap();
    let source = (up > 0).then(|| Tensor::upload(&ctx, Shape::new(1, up, h / 2, w / 2), &xu).unwrap());
    let (ho, wo) = out_size(h, w, k, s);
    let out = Tensor::empty(&ctx, Shape::new(1, cout, ho, wo));
    let macs_per_output = (cin - up) * k * k + up * 4;
    let flop = 2.0 * (cout * ho * wo) as f64 * macs_per_output as f64;
    let upsampled = if up > 0 { format!(", {up} channels upsampled") } else { String::new() };
    println!("conv {cin}->{cout} {h}x{w} k{k} s{s}{upsampled} on {}: {:.3} GFLOP", ctx.describe(), flop / 1e9);
    let listed = std::env::var("CONV_TILES").ok().map(|v| parse_tiles(&v));
    let tiles: &[(u32, u32, u32)] = if let Some(listed) = &listed {
        listed
    } else if up > 0 {
        &[(1, 8, 2), (1, 8, 4), (1, 16, 2), (2, 8, 2), (2, 8, 4), (2, 8, 6), (2, 8, 8), (2, 16, 2), (2, 16, 4), (2, 4, 2), (2, 4, 4), (1, 4, 4)]
    } else {
        &[
            (1, 8, 3),
            (1, 8, 4),
            (1, 8, 6),
            (1, 8, 8),
            (1, 16, 4),
            (1, 4, 4),
            (2, 8, 2),
            (2, 4, 3),
            (2, 8, 3),
            (2, 8, 4),
            (2, 8, 6),
            (2, 8, 8),
            (2, 4, 4),
            (4, 4, 2),
            (4, 4, 1),
        ]
    };
    for &(nv, px, rows) in tiles {
        let weights = match &source {
            Some(_) => ConvWeights::upload_upsampled_for(&ctx, &wt, None, cout, cin, up, nv).unwrap(),
            None => ConvWeights::upload_for(&ctx, &wt, None, cout, cin, k, nv).unwrap(),
        };
        let mut times = Vec::new();
        for i in 0..12 {
            let t0 = Instant::now();
            let mut rec = ctx.recorder("conv bench");
            match &source {
                Some(src) => record_conv2d_upsampled_tiled(&ctx, &mut rec, &input, src, &weights, Activation::Relu, &out, Some((px, rows))).unwrap(),
                None => record_conv2d_tiled(&ctx, &mut rec, &input, &weights, s, Activation::Relu, &out, Some((px, rows))).unwrap(),
            }
            rec.submit();
            ctx.wait().unwrap();
            if i >= 2 {
                times.push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
        let m = median(&times);
        println!("  {:2} channels x {px:2} px x {rows} rows: {m:7.2} ms  {:6.1} GFLOP/s", 4 * weights.nv, flop / m / 1e6);
    }
}

/// `CONV_TILES="NV,PX,ROWS;..."`: the tiles to time instead of the built-in list, in this order (a
/// tile may repeat, so that alternating runs show the machine's drift).
fn parse_tiles(list: &str) -> Vec<(u32, u32, u32)> {
    list.split(';')
        .filter(|t| !t.trim().is_empty())
        .map(|t| {
            let v: Vec<u32> = t.split(',').filter_map(|x| x.trim().parse().ok()).collect();
            if v.len() != 3 {
                eprintln!("CONV_TILES: {t:?} is not NV,PX,ROWS");
                std::process::exit(2);
            }
            (v[0], v[1], v[2])
        })
        .collect()
}
