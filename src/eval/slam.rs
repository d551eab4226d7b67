//! Evaluation on real SLAM keyframes (`codemapping eval --slam DIR`): the network input comes from
//! the SLAM's own observations (depth_z, mean reprojection error), windows are chosen by its
//! covisibility, poses are its own, and the ground truth is the sensor depth of the matched frames.
//! Every method is scored on the same keyframes at 256x192.

use crate::data::resize::{to_network_resolution, NETWORK_HEIGHT, NETWORK_WIDTH};
use crate::data::slam::{keyframes_on_dataset, SlamDump};
use crate::data::{Dataset, NoiseMode};
use crate::gpu::GpuContext;
use crate::keyframe::{DepthImage, Keyframe};
use crate::net::Network;
use crate::Result;

use super::baselines::{Baseline, SparsePoint, INTERP_BASELINE};
use super::multiview::{evaluate_multiview_keyframes, MultiviewOptions};
use super::network::{neutralised, predict_depth};
use super::{classify, EvalReport, MetricSums};

/// The SLAM keyframes on the dataset's images at the network resolution, with their ground truth.
pub fn slam_keyframes(dump: &SlamDump, dataset: &Dataset, max_keyframes: Option<usize>) -> Result<(Vec<Keyframe>, Vec<DepthImage>)> {
    let mut keyframes = Vec::new();
    let mut depths = Vec::new();
    for (kf, frame) in keyframes_on_dataset(dump, dataset)?.into_iter().take(max_keyframes.unwrap_or(usize::MAX)) {
        depths.push(to_network_resolution(&dataset.frame(frame)?)?.depth);
        keyframes.push(kf.resized(NETWORK_WIDTH, NETWORK_HEIGHT)?);
    }
    Ok((keyframes, depths))
}

/// `sparse`, `interp` (and every baseline), `single_view`, `no_rep_error`, and with `multiview`
/// also `full` and `single_view_keyframes` (the zero-code prediction on the keyframes `full`
/// scores: all but the first).
pub fn evaluate_slam(
    ctx: &GpuContext,
    net: &Network,
    dataset: &Dataset,
    dump: &SlamDump,
    max_keyframes: Option<usize>,
    multiview: Option<&MultiviewOptions>,
) -> Result<EvalReport> {
    let (keyframes, depths) = slam_keyframes(dump, dataset, max_keyframes)?;
    let mut baselines = vec![MetricSums::default(); Baseline::ALL.len()];
    let (mut single, mut neutral) = (MetricSums::default(), MetricSums::default());
    let mut points = 0usize;
    for (kf, gt) in keyframes.iter().zip(&depths) {
        let sparse = SparsePoint::of_observations(&kf.observations);
        points += sparse.len();
        let classes = classify(&gt.data, gt.width, gt.height, &sparse);
        for (b, sums) in Baseline::ALL.iter().zip(baselines.iter_mut()) {
            sums.accumulate_classified(&b.predict(&sparse, &kf.gray.data, gt.width, gt.height)?, &gt.data, &classes)?;
        }
        single.accumulate_classified(&predict_depth(ctx, net, &kf.gray, &kf.observations)?.depth, &gt.data, &classes)?;
        neutral.accumulate_classified(&predict_depth(ctx, net, &kf.gray, &neutralised(&kf.observations))?.depth, &gt.data, &classes)?;
    }
    let of = |b: Baseline| baselines[Baseline::ALL.iter().position(|x| *x == b).expect("listed")].metrics();
    let mut methods = vec![("sparse".to_string(), of(Baseline::Sparse)), ("interp".to_string(), of(INTERP_BASELINE))];
    for b in Baseline::ALL.iter().filter(|b| **b != Baseline::Sparse) {
        methods.push((b.name().to_string(), of(*b)));
    }
    methods.push(("single_view".to_string(), single.metrics()));
    methods.push(("no_rep_error".to_string(), neutral.metrics()));
    let mut window_steps = Vec::new();
    if let Some(options) = multiview {
        let gts: Vec<&DepthImage> = depths.iter().collect();
        let result = evaluate_multiview_keyframes(ctx, net, &keyframes, &gts, options)?;
        methods.push(("full".to_string(), result.full));
        methods.push(("single_view_keyframes".to_string(), result.single_view_keyframes));
        window_steps = result.steps;
    }
    let n = keyframes.len();
    Ok(EvalReport {
        dataset: dataset.kind().name().to_string(),
        sequence: dataset.name(),
        frames: n,
        points_source: format!("slam:{}", dump.format),
        noise: NoiseMode::None,
        points: 0,
        mean_points: if n > 0 { points as f64 / n as f64 } else { 0.0 },
        seed: 0,
        width: NETWORK_WIDTH,
        height: NETWORK_HEIGHT,
        methods,
        window_steps,
    })
}
