//! Timing harness behind `codemapping bench` and `cargo bench`: medians after warm-up, measured as
//! record + submit + wait on the current adapter, and per-kernel GPU times from timestamp queries.

use std::time::Instant;

use crate::gpu::{GpuContext, Profiler, Tensor};
use crate::net::Network;
use crate::Result;

/// Timings of the network stages (milliseconds, medians).
#[derive(Clone, Debug)]
pub struct NetworkTimings {
    pub adapter: String,
    pub forward_ms: f64,
    pub jacobian_ms: f64,
    pub forward_samples: Vec<f64>,
    pub jacobian_samples: Vec<f64>,
}

pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let n = s.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    }
}

/// A deterministic, realistic-looking network input: a smooth gray image and ~2% sparse points.
pub fn sample_input(net: &Network) -> Vec<f32> {
    let s = net.input_shape();
    let (h, w) = (s.h as usize, s.w as usize);
    let mut x = vec![0.0f32; s.numel()];
    let mut state = 0x2545F4914F6CDD1Du64;
    for y in 0..h {
        for xx in 0..w {
            let i = y * w + xx;
            x[i] = 0.5 + 0.4 * ((xx as f32 * 0.05).sin() * (y as f32 * 0.07).cos());
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            if state % 50 == 0 && s.c >= 4 {
                x[h * w + i] = 0.3 + 0.4 * (state >> 40) as f32 / (1u64 << 24) as f32;
                x[2 * h * w + i] = 0.6;
                x[3 * h * w + i] = 1.0;
            }
        }
    }
    x
}

/// Times the forward pass (zero code) and the Jacobian: `warmup` unmeasured runs, then `runs`.
pub fn time_network(ctx: &GpuContext, net: &Network, warmup: usize, runs: usize) -> Result<NetworkTimings> {
    let input = Tensor::upload(ctx, net.input_shape(), &sample_input(net))?;
    let mut forward_samples = Vec::new();
    let mut jacobian_samples = Vec::new();
    for i in 0..warmup + runs {
        let t0 = Instant::now();
        let mut rec = ctx.recorder("bench forward");
        let fwd = net.record_forward(ctx, &mut rec, &input, net.zero_code())?;
        rec.submit();
        ctx.wait()?;
        let t1 = Instant::now();
        let mut rec = ctx.recorder("bench jacobian");
        let jac = net.record_jacobian(ctx, &mut rec, &fwd)?;
        rec.submit();
        ctx.wait()?;
        let t2 = Instant::now();
        drop((fwd, jac));
        if i >= warmup {
            forward_samples.push((t1 - t0).as_secs_f64() * 1e3);
            jacobian_samples.push((t2 - t1).as_secs_f64() * 1e3);
        }
    }
    Ok(NetworkTimings {
        adapter: ctx.describe(),
        forward_ms: median(&forward_samples),
        jacobian_ms: median(&jacobian_samples),
        forward_samples,
        jacobian_samples,
    })
}

/// Per-kernel GPU time of one forward + Jacobian (after one warm-up), in dispatch order.
/// `None` when the adapter has no timestamp queries.
pub fn profile_network(ctx: &GpuContext, net: &Network) -> Result<Option<Vec<(String, f64)>>> {
    let input = Tensor::upload(ctx, net.input_shape(), &sample_input(net))?;
    // Warm-up compiles every pipeline.
    let _ = net.predict(ctx, &input)?;
    ctx.wait()?;
    let Some(mut profiler) = Profiler::new(ctx, 512) else { return Ok(None) };
    let mut rec = ctx.recorder("profile").with_profiler(&mut profiler);
    let pred = net.record_predict(ctx, &mut rec, &input)?;
    rec.submit();
    ctx.wait()?;
    drop(pred);
    Ok(Some(profiler.read(ctx)?))
}
