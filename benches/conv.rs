//! Kernel benchmark: one conv2d shape across register tiles (output channels x pixels x rows per
//! invocation), on the current adapter.
//! `cargo bench --bench conv -- [CIN COUT H W K STRIDE]` (default: 32 32 192 256 3 1, the shape of
//! the lavapipe probe in ../shared/notes). Prints the median of 10 runs after 2 warm-ups per tile.

use std::time::Instant;

use codemapping::bench::median;
use codemapping::gpu::{GpuContext, Shape, Tensor};
use codemapping::net::layers::conv2d::{out_size, record_conv2d_tiled};
use codemapping::net::layers::{Activation, ConvWeights};

fn main() {
    let args: Vec<u32> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
    let [cin, cout, h, w, k, s] = if args.len() == 6 { [args[0], args[1], args[2], args[3], args[4], args[5]] } else { [32, 32, 192, 256, 3, 1] };
    let ctx = GpuContext::new().expect("GPU adapter");
    let x: Vec<f32> = (0..cin * h * w).map(|i| ((i % 97) as f32) / 97.0).collect();
    let wt: Vec<f32> = (0..cout * cin * k * k).map(|i| ((i % 13) as f32 - 6.0) / 50.0).collect();
    let input = Tensor::upload(&ctx, Shape::new(1, cin, h, w), &x).unwrap();
    let (ho, wo) = out_size(h, w, k, s);
    let out = Tensor::empty(&ctx, Shape::new(1, cout, ho, wo));
    let flop = 2.0 * (cout * ho * wo) as f64 * (cin * k * k) as f64;
    println!("conv {cin}->{cout} {h}x{w} k{k} s{s} on {}: {:.3} GFLOP", ctx.describe(), flop / 1e9);
    for (nv, px, rows) in
        [(1, 8, 3), (1, 8, 4), (1, 8, 6), (1, 8, 8), (1, 16, 4), (1, 4, 4), (2, 8, 2), (2, 4, 3), (2, 8, 3), (2, 8, 4), (2, 4, 4), (4, 4, 2), (4, 4, 1)]
    {
        let weights = ConvWeights::upload_for(&ctx, &wt, None, cout, cin, k, nv).unwrap();
        let mut times = Vec::new();
        for i in 0..12 {
            let t0 = Instant::now();
            let mut rec = ctx.recorder("conv bench");
            record_conv2d_tiled(&ctx, &mut rec, &input, &weights, s, Activation::Relu, &out, Some((px, rows))).unwrap();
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
