//! The network as a depth-completion method (`single_view`): a frame's gray image and sparse points
//! go up once, the input is built on the GPU, the network predicts p0, and p0 becomes depth on the
//! GPU; only the depth map (and log b) come back.

use crate::gpu::common::{record_proximity, Proximity};
use crate::gpu::{GpuContext, Tensor};
use crate::keyframe::input::{record_network_input, KeyframeUpload};
use crate::keyframe::{GrayImage, Observation};
use crate::net::Network;
use crate::Result;

/// Dense depth (metres, 0 where the prediction is not a valid proximity) and log b at level 0.
pub struct DensePrediction {
    pub width: u32,
    pub height: u32,
    pub depth: Vec<f32>,
    pub log_b: Vec<f32>,
}

/// Runs the network on one keyframe (zero code; with its flip average when `net.flip_average`) in
/// one submit; downloads depth and log b.
pub fn predict_depth(ctx: &GpuContext, net: &Network, gray: &GrayImage, obs: &[Observation]) -> Result<DensePrediction> {
    let input = Tensor::empty(ctx, net.input_shape());
    let kf = KeyframeUpload::new(ctx, gray, obs, input.shape.w, input.shape.h, net.input_fill)?;
    let mut rec = ctx.recorder("single view");
    record_network_input(ctx, &mut rec, &kf, net.avg_depth, net.reproj_avg_px, &input)?;
    let prediction = net.record_zero_code_prediction(ctx, &mut rec, &input)?;
    let p0 = &prediction.prox0[0];
    let depth = Tensor::empty(ctx, p0.shape);
    record_proximity(ctx, &mut rec, p0, Proximity::ToDepth, net.avg_depth, &depth)?;
    rec.submit();
    Ok(DensePrediction { width: p0.shape.w, height: p0.shape.h, depth: depth.download(ctx)?, log_b: prediction.log_b[0].download(ctx)? })
}

/// The reprojection error every point gets for `no_rep_error` (the same weights with the error
/// channel neutralised): the mean of the paper's fitted error distribution, 0.44 + 4.31 x 0.20 px.
pub const NEUTRAL_ERROR_PX: f32 = 1.302;

/// The observations with every reprojection error set to [`NEUTRAL_ERROR_PX`] (`no_rep_error`).
pub fn neutralised(observations: &[Observation]) -> Vec<Observation> {
    observations.iter().map(|o| Observation { reprojection_error_px: NEUTRAL_ERROR_PX, ..*o }).collect()
}

/// `single_view` and `no_rep_error` on a dataset: the first `frames` frames (all when `None`), each
/// resized to 256x192 with `points` simulated sparse points (`noise`, `seed`: the same points the
/// baselines of [`super::evaluate_baselines`] see), metrics of the zero-code prediction against
/// sensor depth; `no_rep_error` is the same network with every point's error set to
/// [`NEUTRAL_ERROR_PX`] (the error channel neutralised).
#[allow(clippy::too_many_arguments)]
pub fn evaluate_network(
    ctx: &GpuContext,
    net: &Network,
    dataset: &crate::data::Dataset,
    frames: Option<usize>,
    points: usize,
    noise: crate::data::NoiseMode,
    seed: u64,
    gates: &[f32],
) -> Result<NetworkMetrics> {
    if let Some(g) = gates.iter().find(|g| !(g.is_finite() && **g > 0.0)) {
        return Err(crate::Error::invalid("uncertainty gate", format!("{g}: the largest relative uncertainty kept must be a positive number")));
    }
    let n = frames.unwrap_or(dataset.len()).min(dataset.len());
    let config = crate::data::SimConfig { max_points: points, noise, seed, ..Default::default() };
    let centres = crate::data::sparse_sim::camera_centres(&dataset.poses());
    let (mut sums, mut neutral) = (super::MetricSums::default(), super::MetricSums::default());
    let mut gated = vec![super::MetricSums::default(); gates.len()];
    for i in 0..n {
        let input = super::prepare_frame(&dataset.frame(i)?, &centres, &config)?;
        let classes = input.classes();
        let gt = &input.frame.depth;
        let pred = predict_depth(ctx, net, &input.frame.gray, &input.observations)?;
        sums.accumulate_classified(&pred.depth, &gt.data, &classes)?;
        let flat = neutralised(&input.observations);
        neutral.accumulate_classified(&predict_depth(ctx, net, &input.frame.gray, &flat)?.depth, &gt.data, &classes)?;
        if !gates.is_empty() {
            let sigma = crate::gpu::common::uncertainty_in_metres(&pred.depth, &pred.log_b, net.avg_depth);
            let fill = super::INTERP_BASELINE.predict(&input.points, &input.frame.gray.data, gt.width, gt.height)?;
            for (g, s) in gates.iter().zip(&mut gated) {
                s.accumulate_classified(&uncertainty_gate(&pred.depth, &sigma, &fill, *g), &gt.data, &classes)?;
            }
        }
    }
    Ok(NetworkMetrics {
        single_view: sums.metrics(),
        no_rep_error: neutral.metrics(),
        gated: gates.iter().zip(gated).map(|(g, s)| (*g, s.metrics())).collect(),
    })
}

/// What [`evaluate_network`] measured.
pub struct NetworkMetrics {
    pub single_view: super::DepthMetrics,
    /// The same weights with the error channel neutralised.
    pub no_rep_error: super::DepthMetrics,
    /// Per gate: [`uncertainty_gate`] of the single-view prediction with the interpolation.
    pub gated: Vec<(f32, super::DepthMetrics)>,
}

/// The uncertainty gate: the network's depth where its uncertainty (Laplace scale, metres) is at
/// most `max_relative` of that depth, the interpolation `fill` elsewhere (and where the network
/// gives no depth).
pub fn uncertainty_gate(depth: &[f32], sigma: &[f32], fill: &[f32], max_relative: f32) -> Vec<f32> {
    depth.iter().zip(sigma).zip(fill).map(|((&d, &s), &f)| if d > 0.0 && s <= max_relative * d { d } else { f }).collect()
}

/// `codemapping eval --previews DIR`: side-by-side PNGs ([`super::preview::save_comparison`]) of
/// `count` frames spread over the first `frames` (all when `None`), with the simulated points of
/// the evaluation (`config`): `DIR/<sequence>_<frame>.png`. Depth panels 0.3-4 m, uncertainty and
/// error 0-0.5 m.
pub fn write_previews(
    ctx: &GpuContext,
    net: &Network,
    dataset: &crate::data::Dataset,
    frames: Option<usize>,
    config: &crate::data::SimConfig,
    dir: &std::path::Path,
    count: usize,
) -> Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|e| crate::Error::io(dir, e))?;
    let n = frames.unwrap_or(dataset.len()).min(dataset.len());
    let centres = crate::data::sparse_sim::camera_centres(&dataset.poses());
    let picks: Vec<usize> = (0..count.min(n)).map(|k| k * n / count.min(n).max(1)).collect();
    let mut written = Vec::new();
    for i in picks {
        let input = super::prepare_frame(&dataset.frame(i)?, &centres, config)?;
        let pred = predict_depth(ctx, net, &input.frame.gray, &input.observations)?;
        let sigma = crate::gpu::common::uncertainty_in_metres(&pred.depth, &pred.log_b, net.avg_depth);
        let points: Vec<(f32, f32, f32)> = input.points.iter().map(|p| (p.u, p.v, p.depth)).collect();
        let c = super::preview::Comparison {
            width: pred.width,
            height: pred.height,
            gray: &input.frame.gray.data,
            points: &points,
            prediction: &pred.depth,
            uncertainty: &sigma,
            ground_truth: &input.frame.depth.data,
        };
        let path = dir.join(format!("{}_{i:06}.png", dataset.name()));
        super::preview::save_comparison(&path, &c, 0.3, 4.0, 0.5)?;
        written.push(path);
    }
    Ok(written)
}
