//! Kernel benchmark: the normal-equation reductions of the window at the sizes it runs them, on the
//! current adapter. `cargo bench --bench normal -- [ROWS_PER_PARTIAL]` (default 256, the window's).
//! The gram flavour (one keyframe's photometric system: 32 codes, every pixel of 256x192, 128x96,
//! 64x48) and the plain flavour (a geometric pair: 64 codes, every 8th pixel of 256x192).
//! Prints the median of 10 runs after 2 warm-ups.

use std::time::Instant;

use codemapping::bench::median;
use codemapping::gpu::{GpuContext, Shape, Tensor};
use codemapping::optim::normal_equations::{record_normal_equations, record_normal_equations_gram, system_shape};

fn values(n: u32, seed: u32) -> Vec<f32> {
    (0..n).map(|i| (((i.wrapping_mul(2654435761).wrapping_add(seed)) >> 8) % 1000) as f32 / 1000.0 - 0.5).collect()
}

fn time(ctx: &GpuContext, mut record: impl FnMut(&mut codemapping::gpu::Recorder)) -> f64 {
    let mut times = Vec::new();
    for i in 0..12 {
        let t0 = Instant::now();
        let mut rec = ctx.recorder("normal equations bench");
        record(&mut rec);
        rec.submit();
        ctx.wait().unwrap();
        if i >= 2 {
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    median(&times)
}

fn main() {
    let rows: u32 = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(256);
    let ctx = GpuContext::new().expect("GPU adapter");
    println!("normal equations on {}, {rows} rows per partial", ctx.describe());
    let k = 32;
    for (w, h) in [(256u32, 192u32), (128, 96), (64, 48)] {
        let m = w * h;
        let basis = Tensor::upload(&ctx, Shape::new(k, 1, h, w), &values(k * m, 1)).unwrap();
        let res = Tensor::upload(&ctx, Shape::new(1, 1, 1, m), &values(m, 2)).unwrap();
        let wts = Tensor::upload(&ctx, Shape::new(1, 1, 1, m), &values(m, 3).iter().map(|v| v + 0.5).collect::<Vec<_>>()).unwrap();
        let extra = Tensor::upload(&ctx, Shape::new(1, 1, 1, m), &values(m, 4)).unwrap();
        let out = Tensor::empty(&ctx, system_shape(m, k, rows));
        let ms = time(&ctx, |rec| record_normal_equations_gram(&ctx, rec, &basis, &res, &wts, &extra, 1, rows, &out).unwrap());
        println!("  gram  {w:3}x{h:3}, {k} codes: {ms:7.2} ms");
    }
    let (k, m) = (64u32, 32 * 24);
    let jac = Tensor::upload(&ctx, Shape::new(1, 1, m, k), &values(k * m, 5)).unwrap();
    let res = Tensor::upload(&ctx, Shape::new(1, 1, 1, m), &values(m, 6)).unwrap();
    let wts = Tensor::upload(&ctx, Shape::new(1, 1, 1, m), &values(m, 7).iter().map(|v| v + 0.5).collect::<Vec<_>>()).unwrap();
    let out = Tensor::empty(&ctx, system_shape(m, k, rows));
    let ms = time(&ctx, |rec| record_normal_equations(&ctx, rec, &jac, &res, &wts, k, rows, &out).unwrap());
    println!("  plain {m} rows, {k} codes: {ms:7.2} ms");
}
