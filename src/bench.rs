//! Timing harness behind `codemapping bench` and `cargo bench`: medians after warm-up, measured as
//! record + submit + wait on the current adapter, and per-kernel GPU times from timestamp queries.

use std::time::Instant;

use crate::gpu::{GpuContext, Profiler, Recorder, Tensor};
use crate::keyframe::{GrayImage, Intrinsics, Keyframe, Observation, Pose};
use crate::net::Network;
use crate::optim::gauss_newton::GaussNewtonOptions;
use crate::optim::window::{consecutive_pairs, record_optimise_level, record_optimise_window, KeyframeOnGpu, WINDOW_ITERATIONS, WINDOW_SIZE};
use crate::Result;

/// Timings of the network stages (milliseconds, medians).
#[derive(Clone, Debug)]
pub struct NetworkTimings {
    pub adapter: String,
    pub forward_ms: f64,
    /// Dense at every level (what PyTorch's 32-tangent JVP computes).
    pub jacobian_ms: f64,
    /// As a keyframe for the benchmark's window gets it: deferred at the levels with no
    /// iterations ([`Network::record_jacobian_for_window`]).
    pub jacobian_window_ms: f64,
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

/// Keyframe `index` of the benchmark window: [`sample_input`]'s gray image and sparse points
/// (landmark ids unique to the keyframe), 3 cm along x per index.
pub fn sample_keyframe(net: &Network, index: usize) -> Result<Keyframe> {
    let x = sample_input(net);
    let s = net.input_shape();
    let (w, h) = (s.w as usize, s.h as usize);
    let plane = w * h;
    let a = net.avg_depth;
    let observations = (0..plane)
        .filter(|&i| s.c >= 4 && x[3 * plane + i] > 0.0)
        .map(|i| Observation {
            u: (i % w) as f32,
            v: (i / w) as f32,
            depth_z: a / x[plane + i] - a,
            reprojection_error_px: 1.0,
            landmark_id: (index * plane + i) as u64,
        })
        .collect();
    Ok(Keyframe {
        id: index as u64,
        timestamp: index as f64,
        intrinsics: Intrinsics::new(0.8 * s.w as f64, 0.8 * s.w as f64, s.w as f64 / 2.0, s.h as f64 / 2.0, s.w, s.h)?,
        pose: Pose::from_quat_translation(glam::DQuat::IDENTITY, glam::DVec3::new(0.03 * index as f64, 0.0, 0.0))?,
        gray: GrayImage::new(s.w, s.h, x[..plane].to_vec())?,
        observations,
        covisibility: Vec::new(),
    })
}

/// Times the forward pass (zero code), the dense Jacobian and the Jacobian for a window with
/// `iterations` per level: `warmup` unmeasured runs, then `runs`.
pub fn time_network(ctx: &GpuContext, net: &Network, iterations: &[u32], warmup: usize, runs: usize) -> Result<NetworkTimings> {
    let input = Tensor::upload(ctx, net.input_shape(), &sample_input(net))?;
    let mut forward_samples = Vec::new();
    let mut jacobian_samples = Vec::new();
    let mut window_samples = Vec::new();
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
        let mut rec = ctx.recorder("bench window jacobian");
        let window_jac = net.record_jacobian_for_window(ctx, &mut rec, &fwd, iterations)?;
        rec.submit();
        ctx.wait()?;
        let t3 = Instant::now();
        drop((fwd, jac, window_jac));
        if i >= warmup {
            forward_samples.push((t1 - t0).as_secs_f64() * 1e3);
            jacobian_samples.push((t2 - t1).as_secs_f64() * 1e3);
            window_samples.push((t3 - t2).as_secs_f64() * 1e3);
        }
    }
    Ok(NetworkTimings {
        adapter: ctx.describe(),
        forward_ms: median(&forward_samples),
        jacobian_ms: median(&jacobian_samples),
        jacobian_window_ms: median(&window_samples),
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

/// Per-kernel GPU time of integrating `frames` (depth, gray, intrinsics, pose) one by one into a
/// fresh voxel-block volume: each dispatch's median over the frames, in dispatch order. `None` when
/// the adapter has no timestamp queries.
pub fn profile_block_integration(
    ctx: &GpuContext,
    config: crate::fusion::BlockConfig,
    frames: &[(Tensor, Tensor, Intrinsics, Pose)],
) -> Result<Option<Vec<(String, f64)>>> {
    use crate::fusion::{BlockVolume, Sign};
    let mut volume = BlockVolume::new(ctx, config)?;
    let Some(mut profiler) = Profiler::new(ctx, 16) else { return Ok(None) };
    let mut per_dispatch: Vec<(String, Vec<f64>)> = Vec::new();
    for (depth, gray, k, pose) in frames {
        let mut rec = ctx.recorder("profile tsdf blocks").with_profiler(&mut profiler);
        volume.record_integrate(ctx, &mut rec, depth, None, gray, k, pose, Sign::Add)?;
        rec.submit();
        ctx.wait()?;
        for (i, (label, ms)) in profiler.read(ctx)?.into_iter().enumerate() {
            if i == per_dispatch.len() {
                per_dispatch.push((label, Vec::new()));
            }
            per_dispatch[i].1.push(ms);
        }
    }
    volume.check(ctx)?;
    Ok(Some(per_dispatch.into_iter().map(|(label, ms)| (label, median(&ms))).collect()))
}

/// The benchmark window: 4 keyframes of the sample input, poses 3 cm apart along x, consecutive
/// pairs both ways, photometric (on level 0's grid of spacing `photometric_step`) + geometric factors.
/// The keyframes share no landmark, so there are no reprojection factors.
struct BenchWindow {
    keyframes: Vec<Keyframe>,
    pairs: Vec<(usize, usize)>,
    options: GaussNewtonOptions,
}

impl BenchWindow {
    fn new(net: &Network, setting: WindowSetting) -> Result<BenchWindow> {
        let keyframes = (0..WINDOW_SIZE).map(|i| sample_keyframe(net, i)).collect::<Result<_>>()?;
        let WindowSetting { photometric_step, stop_tolerance } = setting;
        Ok(BenchWindow {
            keyframes,
            pairs: consecutive_pairs(WINDOW_SIZE),
            options: GaussNewtonOptions { photometric_step, avg_depth: net.avg_depth, stop_tolerance, ..GaussNewtonOptions::window() },
        })
    }

    /// The window and its 4 keyframes on the GPU, submitted: the setup the timings start from.
    fn prepared(ctx: &GpuContext, net: &Network, setting: WindowSetting, iterations: &[u32]) -> Result<(BenchWindow, Vec<KeyframeOnGpu>)> {
        let bench = BenchWindow::new(net, setting)?;
        let mut rec = ctx.recorder("bench window setup");
        let window = bench.record_keyframes(ctx, &mut rec, net, iterations)?;
        rec.submit();
        Ok((bench, window))
    }

    /// Records the 4 keyframes' inputs, predictions and image pyramids for `iterations` per level
    /// (the mapper's path).
    fn record_keyframes(&self, ctx: &GpuContext, rec: &mut Recorder, net: &Network, iterations: &[u32]) -> Result<Vec<KeyframeOnGpu>> {
        self.keyframes.iter().map(|kf| KeyframeOnGpu::prepare(ctx, rec, net, kf, iterations)).collect()
    }

    fn record_optimise(&self, ctx: &GpuContext, rec: &mut Recorder, window: &[KeyframeOnGpu], iterations: &[u32]) -> Result<()> {
        let refs: Vec<&KeyframeOnGpu> = window.iter().collect();
        let matches = vec![None; self.pairs.len()];
        record_optimise_window(ctx, rec, &refs, &self.pairs, &matches, iterations, &self.options).map(drop)
    }
}

/// How the benchmark window is optimised: the level-0 photometric grid spacing, and the
/// Gauss-Newton's stop tolerance (`None`: every iteration runs).
#[derive(Clone, Copy, Debug)]
pub struct WindowSetting {
    pub photometric_step: u32,
    pub stop_tolerance: Option<f32>,
}

/// Median of `runs` timings of `f` (record + submit + wait inside) after `warmup` untimed ones.
fn median_ms(ctx: &GpuContext, warmup: usize, runs: usize, mut f: impl FnMut(&mut Recorder) -> Result<()>) -> Result<f64> {
    let mut samples = Vec::new();
    for i in 0..warmup + runs {
        let t0 = Instant::now();
        let mut rec = ctx.recorder("bench");
        f(&mut rec)?;
        rec.submit();
        ctx.wait()?;
        if i >= warmup {
            samples.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(median(&samples))
}

/// Median milliseconds of one window optimisation (the benchmark window: 4 keyframes, 6 pairs) with `iterations` per level
/// (fine to coarse). The predictions are made once, outside the timing: this is the cost of the
/// Gauss-Newton itself.
pub fn time_window(ctx: &GpuContext, net: &Network, iterations: &[u32], setting: WindowSetting, warmup: usize, runs: usize) -> Result<f64> {
    let (bench, window) = BenchWindow::prepared(ctx, net, setting, iterations)?;
    median_ms(ctx, warmup, runs, |rec| bench.record_optimise(ctx, rec, &window, iterations))
}

/// One pyramid level of the window optimisation, timed alone ([`time_window_levels`]).
#[derive(Clone, Debug, serde::Serialize)]
pub struct LevelTiming {
    pub level: usize,
    pub iterations: u32,
    /// Median milliseconds of the level's iterations (record + submit + wait).
    pub ms: f64,
    /// Dispatches recorded for them (gated ones included: a stopped level records them all).
    pub dispatches: usize,
    /// Systems built (normal equations evaluated): `iterations + 1` unless the level stopped; none
    /// for a level with no iterations, which the window skips.
    pub systems: u32,
    /// Steps kept and undone by the step control.
    pub accepted: u32,
    pub rejected: u32,
    /// The window's cost (factors and prior) at the level's start and at its accepted codes.
    pub cost_first: f32,
    pub cost_final: f32,
}

/// [`time_window`] level by level: each level's `iterations[level]` iterations alone, from the
/// same predictions (coarse levels first, as the optimisation runs them).
pub fn time_window_levels(ctx: &GpuContext, net: &Network, iterations: &[u32], setting: WindowSetting, warmup: usize, runs: usize) -> Result<Vec<LevelTiming>> {
    let (bench, window) = BenchWindow::prepared(ctx, net, setting, iterations)?;
    let refs: Vec<&KeyframeOnGpu> = window.iter().collect();
    let matches = vec![None; bench.pairs.len()];
    (0..iterations.len())
        .rev()
        .map(|level| {
            let mut dispatches = 0;
            let mut summary = None;
            let ms = median_ms(ctx, warmup, runs, |rec| {
                summary = Some(record_optimise_level(ctx, rec, &refs, &bench.pairs, &matches, level, iterations[level], &bench.options)?);
                dispatches = rec.dispatches();
                Ok(())
            })?;
            // The last run's summary, read after the timing.
            let s = match summary {
                Some(s) => s.download(ctx)?,
                None => vec![0.0; crate::optim::gauss_newton::SUMMARY_LEN as usize],
            };
            Ok(LevelTiming {
                level,
                iterations: iterations[level],
                ms,
                dispatches,
                systems: s[3] as u32,
                accepted: s[4] as u32,
                rejected: s[5] as u32,
                cost_first: s[6],
                cost_final: s[0],
            })
        })
        .collect()
}

/// Median milliseconds of one keyframe as the mapper prepares it, from the host keyframe to its
/// level-0 depth on the GPU: network input, prediction, and (`for_refinement`) the Jacobian for a
/// window with `iterations` per level and the image pyramid, or (otherwise) the zero-code
/// prediction alone, as a mapper that does not refine does.
pub fn time_keyframe(ctx: &GpuContext, net: &Network, for_refinement: bool, iterations: &[u32], warmup: usize, runs: usize) -> Result<f64> {
    let kf = sample_keyframe(net, 0)?;
    median_ms(ctx, warmup, runs, |rec| {
        let on_gpu =
            if for_refinement { KeyframeOnGpu::prepare(ctx, rec, net, &kf, iterations)? } else { KeyframeOnGpu::prepare_for_fusion(ctx, rec, net, &kf)? };
        on_gpu.record_depth(ctx, rec, net)?;
        Ok(())
    })
}

/// Records, and never submits, the GPU work of a mapper's and `eval`'s keyframes with `weights`: the
/// prediction with and without the flip average and the Jacobian, the depth and its fusion weights
/// (`max_fusion_depth`), the benchmark window's optimisation with the window's defaults, and a
/// depth map's integration into voxel blocks of `blocks`. Afterwards `ctx.pipelines` holds every
/// kernel they use (`codemapping warmup` compiles them ahead of time).
pub fn record_kernel_set(ctx: &GpuContext, weights: &crate::net::Weights, max_fusion_depth: f32, blocks: crate::fusion::BlockConfig) -> Result<()> {
    use crate::fusion::{record_depth_weights, BlockVolume, DepthWeights, Sign};
    let mut rec = ctx.recorder("kernel set");
    let mut net = Network::new(ctx, weights)?;
    let kf = sample_keyframe(&net, 0)?;
    for flip_average in [false, true] {
        net.flip_average = flip_average;
        for on_gpu in [KeyframeOnGpu::prepare_for_fusion(ctx, &mut rec, &net, &kf)?, KeyframeOnGpu::prepare(ctx, &mut rec, &net, &kf, &WINDOW_ITERATIONS)?] {
            let depth = on_gpu.record_depth(ctx, &mut rec, &net)?;
            let fusion = DepthWeights::empty(ctx, &depth);
            record_depth_weights(ctx, &mut rec, &depth, &on_gpu.prediction.log_b[0], net.avg_depth, max_fusion_depth, None, &fusion)?;
            let mut volume = BlockVolume::new(ctx, blocks)?;
            volume.record_integrate(ctx, &mut rec, &fusion.fused_depth, None, &on_gpu.gray, &kf.intrinsics, &kf.pose, Sign::Add)?;
        }
        let bench = BenchWindow::new(&net, WindowSetting { photometric_step: 1, stop_tolerance: GaussNewtonOptions::window().stop_tolerance })?;
        let window = bench.record_keyframes(ctx, &mut rec, &net, &WINDOW_ITERATIONS)?;
        bench.record_optimise(ctx, &mut rec, &window, &WINDOW_ITERATIONS)?;
    }
    Ok(())
}

/// One refining keyframe's path ([`time_keyframe`]'s) after a warm-up: the host's milliseconds to
/// record it (input fill and uploads included), from the submit to the end of the GPU work, and
/// the GPU time of each kernel (timestamp queries), so that what is neither kernel time nor
/// recording shows as the difference. `None` without timestamp queries.
pub fn profile_keyframe(ctx: &GpuContext, net: &Network) -> Result<Option<KeyframeProfile>> {
    let kf = sample_keyframe(net, 0)?;
    let mut rec = ctx.recorder("bench keyframe warm-up");
    KeyframeOnGpu::prepare(ctx, &mut rec, net, &kf, &WINDOW_ITERATIONS)?.record_depth(ctx, &mut rec, net)?;
    rec.submit();
    ctx.wait()?;
    let Some(mut profiler) = Profiler::new(ctx, 512) else { return Ok(None) };
    let t0 = Instant::now();
    let mut rec = ctx.recorder("profile keyframe").with_profiler(&mut profiler);
    let on_gpu = KeyframeOnGpu::prepare(ctx, &mut rec, net, &kf, &WINDOW_ITERATIONS)?;
    let depth = on_gpu.record_depth(ctx, &mut rec, net)?;
    let t1 = Instant::now();
    rec.submit();
    ctx.wait()?;
    let t2 = Instant::now();
    drop((on_gpu, depth));
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    Ok(Some(KeyframeProfile { record_ms: ms(t0, t1), submit_to_done_ms: ms(t1, t2), kernels: profiler.read(ctx)? }))
}

/// [`profile_keyframe`]'s result.
#[derive(Clone, Debug)]
pub struct KeyframeProfile {
    pub record_ms: f64,
    pub submit_to_done_ms: f64,
    pub kernels: Vec<(String, f64)>,
}

/// Median milliseconds of a whole window from scratch: 4 network predictions (forward +
/// Jacobian) with their image pyramids, then the optimisation as in [`time_window`], in one submit.
pub fn time_window_from_scratch(ctx: &GpuContext, net: &Network, iterations: &[u32], setting: WindowSetting, warmup: usize, runs: usize) -> Result<f64> {
    let bench = BenchWindow::new(net, setting)?;
    median_ms(ctx, warmup, runs, |rec| {
        let window = bench.record_keyframes(ctx, rec, net, iterations)?;
        bench.record_optimise(ctx, rec, &window, iterations)
    })
}

/// GPU time per kernel family (the key up to its first `_`), summed over one window
/// optimisation with `iterations` per level after a warm-up (keep them small: at most 2048
/// dispatches are timed); `None` without timestamp queries.
pub fn profile_window(ctx: &GpuContext, net: &Network, iterations: &[u32], setting: WindowSetting) -> Result<Option<Vec<(String, f64)>>> {
    let (bench, window) = BenchWindow::prepared(ctx, net, setting, iterations)?;
    let mut rec = ctx.recorder("bench window warm-up");
    bench.record_optimise(ctx, &mut rec, &window, iterations)?;
    rec.submit();
    ctx.wait()?;
    let Some(mut profiler) = Profiler::new(ctx, 2048) else { return Ok(None) };
    let mut rec = ctx.recorder("profile window").with_profiler(&mut profiler);
    bench.record_optimise(ctx, &mut rec, &window, iterations)?;
    rec.submit();
    ctx.wait()?;
    let mut sums: Vec<(String, f64)> = Vec::new();
    for (key, ms) in profiler.read(ctx)? {
        let family = key.split('_').next().unwrap_or(&key).to_string();
        match sums.iter_mut().find(|(f, _)| *f == family) {
            Some(e) => e.1 += ms,
            None => sums.push((family, ms)),
        }
    }
    Ok(Some(sums))
}

/// Median milliseconds (host) of the network input's interpolation fill with `fill`: 1000 points at
/// random pixels of a 256x192 image whose depth and gray both step every 32 columns (1, 1.5, 2.25 m
/// ...; 0.2 / 0.7), so that many triangles span a jump; the splat and the Delaunay triangulation
/// included ([`crate::keyframe::input::interp_fill_depth`]).
pub fn time_input_fill(fill: crate::keyframe::fill::InputFill, runs: usize) -> Result<f64> {
    let (w, h) = (256u32, 192u32);
    let stripe = |x: f32| (x / 32.0).floor() as i32;
    let gray = GrayImage { width: w, height: h, data: (0..w * h).map(|i| if stripe((i % w) as f32) % 2 == 0 { 0.2 } else { 0.7 }).collect() };
    let mut rng = crate::data::rng::Rng::new(17);
    let observations: Vec<Observation> = (0..1000)
        .map(|i| {
            let (u, v) = (rng.below(w as u64) as f32, rng.below(h as u64) as f32);
            Observation { u, v, depth_z: 1.5f32.powi(stripe(u) % 4), reprojection_error_px: 0.5, landmark_id: i }
        })
        .collect();
    let mut samples = Vec::with_capacity(runs);
    for _ in 0..runs + 1 {
        let t0 = std::time::Instant::now();
        std::hint::black_box(crate::keyframe::input::interp_fill_depth(&gray, &observations, w, h, fill)?);
        samples.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(&samples[1..]))
}

/// The volume of [`time_tsdf_integrate`]: a 4 m x 3 m x 4 m room at 2 cm (200 x 150 x 200 = 6 M
/// voxels), camera in the middle of one wall.
pub const TSDF_BENCH_DIMS: [u32; 3] = [200, 150, 200];

/// Median milliseconds of one TSDF integration of a 256x192 depth map (a slanted plane 1-3 m away)
/// into the [`TSDF_BENCH_DIMS`] volume at 2 cm voxels, 8 cm truncation (record + submit + wait).
pub fn time_tsdf_integrate(ctx: &GpuContext, warmup: usize, runs: usize) -> Result<f64> {
    use crate::fusion::{Sign, TsdfConfig, TsdfVolume};
    let config = TsdfConfig { origin: [-2.0, -1.5, 0.0], dims: TSDF_BENCH_DIMS, voxel_size: 0.02, truncation: 0.08 };
    let volume = TsdfVolume::new(ctx, config)?;
    let k = Intrinsics::new(262.5, 262.5, 127.5, 95.5, 256, 192)?;
    let depth: Vec<f32> = (0..256 * 192).map(|i| 1.0 + 2.0 * (i % 256) as f32 / 255.0).collect();
    let depth = crate::gpu::Tensor::upload(ctx, crate::gpu::Shape::new(1, 1, 192, 256), &depth)?;
    let gray = crate::gpu::Tensor::upload(ctx, depth.shape, &vec![0.5; 256 * 192])?;
    median_ms(ctx, warmup, runs, |rec| volume.record_integrate(ctx, rec, &depth, None, &gray, &k, &Pose::IDENTITY, Sign::Add))
}

/// Median milliseconds of one voxel-block integration of the [`time_tsdf_integrate`] depth map
/// (2 cm voxels, 8 cm truncation) into a volume that already holds its blocks: finding the blocks
/// and updating them, record + submit + wait.
pub fn time_tsdf_blocks_integrate(ctx: &GpuContext, warmup: usize, runs: usize) -> Result<f64> {
    use crate::fusion::{BlockConfig, BlockVolume, Sign};
    let mut volume = BlockVolume::new(ctx, BlockConfig { voxel_size: 0.02, truncation: 0.08, max_blocks: 32768 })?;
    let k = Intrinsics::new(262.5, 262.5, 127.5, 95.5, 256, 192)?;
    let host: Vec<f32> = (0..256 * 192).map(|i| 1.0 + 2.0 * (i % 256) as f32 / 255.0).collect();
    let depth = crate::gpu::Tensor::upload(ctx, crate::gpu::Shape::new(1, 1, 192, 256), &host)?;
    let gray = crate::gpu::Tensor::upload(ctx, depth.shape, &vec![0.5; 256 * 192])?;
    let ms = median_ms(ctx, warmup, runs, |rec| volume.record_integrate(ctx, rec, &depth, None, &gray, &k, &Pose::IDENTITY, Sign::Add))?;
    volume.check(ctx)?;
    Ok(ms)
}
