//! The `full` method: multi-view code optimisation over a dataset. Keyframes (every `stride`-th
//! frame at 256x192) get simulated sparse SLAM points with shared landmark ids and covisibility;
//! each is predicted by the network once; each new keyframe's window (itself and its 3 most
//! covisible among the recent keyframes) is optimised on the GPU with photometric, geometric and
//! reprojection factors; the keyframe's refined depth is then scored. Poses are the dataset's.

use std::collections::VecDeque;

use crate::data::resize::to_network_resolution;
use crate::data::sparse_sim::{camera_centres, simulate_keyframes};
use crate::data::{Dataset, SimConfig};
use crate::gpu::common::{record_proximity, Proximity};
use crate::gpu::{GpuContext, Tensor};
use crate::keyframe::{DepthImage, Keyframe};
use crate::net::Network;
use crate::optim::gauss_newton::GaussNewtonOptions;
use crate::optim::window::{consecutive_pairs, refine_window, select_window, upload_pair_matches, KeyframeOnGpu, WINDOW_SIZE};
use crate::{Error, Result};

use super::{classify, DepthMetrics, MetricSums, SparsePoint};

/// Settings of [`evaluate_multiview`].
#[derive(Clone, Debug)]
pub struct MultiviewOptions {
    pub sim: SimConfig,
    /// Every `stride`-th frame is a keyframe.
    pub stride: usize,
    /// Frames considered (all when `None`).
    pub frames: Option<usize>,
    /// Keyframes kept on the GPU as window candidates (a sliding set, newest last).
    pub recent: usize,
    /// Gauss-Newton iterations per level, fine to coarse.
    pub iterations: Vec<u32>,
    pub gauss_newton: GaussNewtonOptions,
}

impl Default for MultiviewOptions {
    fn default() -> Self {
        MultiviewOptions {
            sim: SimConfig::default(),
            stride: 5,
            frames: None,
            recent: 8,
            iterations: crate::optim::window::WINDOW_ITERATIONS.to_vec(),
            gauss_newton: GaussNewtonOptions::window(),
        }
    }
}

/// What the windows' Levenberg-Marquardt step control did at one pyramid level, summed over the
/// windows (`gauss_newton::SUMMARY_LEN`'s counts): systems built, of which the first of each
/// window and every kept step were accepted and the rest undone, and windows whose stop rule fired.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct LevelSteps {
    pub windows: u64,
    pub systems: u64,
    pub accepted: u64,
    pub undone: u64,
    pub stopped: u64,
}

impl LevelSteps {
    fn add(&mut self, summary: &[f32]) {
        self.windows += 1;
        self.systems += summary[3] as u64;
        self.accepted += summary[4] as u64;
        self.undone += summary[5] as u64;
        self.stopped += (summary[crate::optim::gauss_newton::SUMMARY_STOPPED as usize] == 1.0) as u64;
    }
}

/// [`evaluate_multiview`]'s result: the metrics of the refined depth of every keyframe but the
/// first (which has no window), of the same keyframes' zero-code prediction, and the step control's
/// counts per level (level 0 first).
pub struct MultiviewResult {
    pub full: DepthMetrics,
    pub single_view_keyframes: DepthMetrics,
    pub steps: Vec<LevelSteps>,
}

/// The multi-view evaluation of a dataset's frames with simulated SLAM points.
pub fn evaluate_multiview(ctx: &GpuContext, net: &Network, dataset: &Dataset, options: &MultiviewOptions) -> Result<MultiviewResult> {
    if options.stride == 0 || options.recent < 2 {
        return Err(Error::invalid("multi-view evaluation", format!("stride {} (>= 1), recent {} (>= 2)", options.stride, options.recent)));
    }
    let n = options.frames.unwrap_or(dataset.len()).min(dataset.len());
    let indices: Vec<usize> = (0..n).step_by(options.stride).collect();
    if indices.len() < 2 {
        return Err(Error::dataset(dataset.root(), format!("{n} frames at stride {} give fewer than 2 keyframes", options.stride)));
    }
    let frames = indices.iter().map(|&i| dataset.frame(i).and_then(|f| to_network_resolution(&f))).collect::<Result<Vec<_>>>()?;
    let centres = camera_centres(&dataset.poses());
    let keyframes: Vec<Keyframe> = simulate_keyframes(&frames, &centres, &options.sim)?;
    let depths: Vec<&DepthImage> = frames.iter().map(|f| &f.depth).collect();
    evaluate_multiview_keyframes(ctx, net, &keyframes, &depths, options)
}

/// [`evaluate_multiview`] on given keyframes (in time order, at the network resolution) with
/// their ground-truth depth: each keyframe but the first is scored after its window's refinement.
pub fn evaluate_multiview_keyframes(
    ctx: &GpuContext,
    net: &Network,
    keyframes: &[Keyframe],
    depths: &[&DepthImage],
    options: &MultiviewOptions,
) -> Result<MultiviewResult> {
    if keyframes.len() != depths.len() || options.recent < 2 {
        return Err(Error::invalid("multi-view evaluation", format!("{} keyframes, {} depth maps, recent {}", keyframes.len(), depths.len(), options.recent)));
    }
    let gn = GaussNewtonOptions { avg_depth: net.avg_depth, ..options.gauss_newton };

    let (mut full, mut single) = (MetricSums::default(), MetricSums::default());
    let mut steps: Vec<LevelSteps> = Vec::new();
    // (index into `keyframes`, its GPU data), newest last.
    let mut recent: VecDeque<(usize, KeyframeOnGpu)> = VecDeque::new();
    for (idx, kf) in keyframes.iter().enumerate() {
        // Prediction and image pyramid, once per keyframe.
        let mut rec = ctx.recorder("keyframe");
        let on_gpu = KeyframeOnGpu::prepare(ctx, &mut rec, net, kf, &options.iterations)?;
        rec.try_submit()?;
        recent.push_back((idx, on_gpu));
        if recent.len() > options.recent {
            recent.pop_front();
        }
        if recent.len() < 2 {
            continue;
        }
        // The window among the recent keyframes, by covisibility.
        let candidates: Vec<Keyframe> = recent.iter().map(|(i, _)| keyframes[*i].clone()).collect();
        let Ok(window) = select_window(kf, &candidates, WINDOW_SIZE) else { continue };
        let members: Vec<&KeyframeOnGpu> =
            window.iter().map(|w| &recent.iter().find(|(i, _)| keyframes[*i].id == w.id).expect("window keyframe is recent").1).collect();
        let match_tensors = upload_pair_matches(ctx, &window, &consecutive_pairs(window.len()))?;
        let matches: Vec<Option<&Tensor>> = match_tensors.iter().map(|m| m.as_ref()).collect();
        let summaries = refine_window(ctx, &members, &matches, &options.iterations, &gn)?;
        let summaries = Tensor::download_all(ctx, &summaries.iter().collect::<Vec<_>>())?;
        // Coarse to fine as run; steps are listed finest first.
        for (level, summary) in summaries.iter().rev().enumerate() {
            if steps.len() <= level {
                steps.push(LevelSteps::default());
            }
            steps[level].add(summary);
        }
        // Refined and zero-code depth of the new keyframe.
        let newest = &recent.back().expect("just pushed").1;
        let mut rec = ctx.recorder("window depth");
        let d_full = newest.record_depth(ctx, &mut rec, net)?;
        let d_single = Tensor::empty(ctx, newest.prediction.prox0[0].shape);
        record_proximity(ctx, &mut rec, &newest.prediction.prox0[0], Proximity::ToDepth, net.avg_depth, &d_single)?;
        rec.try_submit()?;
        let gt = depths[idx];
        let points = SparsePoint::of_observations(&kf.observations);
        let classes = classify(&gt.data, gt.width, gt.height, &points);
        full.accumulate_classified(&d_full.download(ctx)?, &gt.data, &classes)?;
        single.accumulate_classified(&d_single.download(ctx)?, &gt.data, &classes)?;
    }
    Ok(MultiviewResult { full: full.metrics(), single_view_keyframes: single.metrics(), steps })
}
