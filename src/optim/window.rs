//! The optimisation window (DESIGN.md): the newest keyframe and its most covisible ones, factors
//! between consecutive keyframes in both directions, and the coarse-to-fine Gauss-Newton over the
//! pyramid. Each keyframe's GPU data (image levels, p0, J, code) is built once and stays resident.

use crate::gpu::common::{record_downsample2x, record_fill, record_proximity, Proximity};
use crate::gpu::{GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::input::{record_network_input, KeyframeUpload};
use crate::keyframe::{Intrinsics, Keyframe, Pose};
use crate::net::{Network, Prediction};
use crate::{Error, Result};

use super::decode::record_decode_depth;
use super::gauss_newton::{record_gauss_newton, GaussNewtonOptions, KeyframeLevel, WindowPair, SUMMARY_LEN};
use super::photometric::record_image_level;
use super::points::{factor_keypoints, upload_keypoints};
use super::reprojection::{matches_by_landmark, upload_matches};

/// Keyframes per window: the newest and its 3 most covisible.
pub const WINDOW_SIZE: usize = 4;

/// The window of `newest`: itself, then up to `size - 1` keyframes of `candidates` with the most
/// landmarks shared with it (by `newest.covisibility`; ties to the lower id), ordered by timestamp.
pub fn select_window<'a>(newest: &'a Keyframe, candidates: &'a [Keyframe], size: usize) -> Result<Vec<&'a Keyframe>> {
    if size < 2 {
        return Err(Error::invalid("window size", format!("{size}: a window needs at least 2 keyframes")));
    }
    let mut scored: Vec<(&Keyframe, u32)> = candidates
        .iter()
        .filter(|k| k.id != newest.id)
        .filter_map(|k| newest.covisibility.iter().find(|(id, _)| *id == k.id).map(|&(_, shared)| (k, shared)))
        .filter(|&(_, shared)| shared > 0)
        .collect();
    scored.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.id.cmp(&b.0.id)));
    let mut window: Vec<&Keyframe> = std::iter::once(newest).chain(scored.into_iter().take(size - 1).map(|(k, _)| k)).collect();
    if window.len() < 2 {
        return Err(Error::invalid(format!("keyframe {}", newest.id), "shares no landmark with any other keyframe: no window"));
    }
    window.sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp).then(a.id.cmp(&b.id)));
    Ok(window)
}

/// Factor pairs between consecutive window keyframes, both directions: (0,1), (1,0), (1,2), ...
pub fn consecutive_pairs(n: usize) -> Vec<(usize, usize)> {
    (1..n).flat_map(|i| [(i - 1, i), (i, i - 1)]).collect()
}

/// A keyframe's data for the optimisation, on the device, built once.
pub struct KeyframeOnGpu {
    pub pose: Pose,
    /// Intrinsics at level 0 (the network resolution).
    pub intrinsics: Intrinsics,
    /// Per level: `[1, 3, H, W]` = (I, dI/du, dI/dv); empty for a keyframe prepared for fusion
    /// only ([`KeyframeOnGpu::prepare_for_fusion`]).
    pub images: Vec<Tensor>,
    /// `[1, 1, H, W]`: the gray image as uploaded, which fusion reads for the volume's intensity.
    pub gray: Tensor,
    pub prediction: Prediction,
    /// The code, `[1, NC]`, refined in place.
    pub code: Tensor,
    /// The keypoints of the SLAM points observed in the keyframe, for the point factor
    /// (`optim::points`): uploaded by [`KeyframeOnGpu::prepare`]; `None` without points.
    pub keypoints: Option<Tensor>,
}

impl KeyframeOnGpu {
    /// Puts `kf` (at the network resolution) on the device for windows refined with `iterations`
    /// per level (fine to coarse): its network input, the prediction (the Jacobian deferred at the
    /// levels with no iterations, [`Network::record_predict_for_window`]) and the image pyramid.
    /// The gray image is uploaded once, and the pyramid is built from the input kernel's copy.
    /// The mapper, `eval --multiview` and the benchmark all start here.
    pub fn prepare(ctx: &GpuContext, rec: &mut Recorder, net: &Network, kf: &Keyframe, iterations: &[u32]) -> Result<KeyframeOnGpu> {
        let (input, upload) = record_input(ctx, rec, net, kf)?;
        let prediction = net.record_predict_for_window(ctx, rec, &input, iterations)?;
        let mut on_gpu = KeyframeOnGpu::record(ctx, rec, kf.pose, kf.intrinsics, &upload.gray, prediction)?;
        on_gpu.keypoints = upload_keypoints(ctx, &factor_keypoints(&kf.observations))?;
        Ok(on_gpu)
    }

    /// What a mapper that never refines needs: the network input and the zero-code prediction,
    /// without the Jacobian and the image pyramid (which only the optimisation reads). Such a
    /// keyframe cannot join a window (the optimisation reports its missing levels).
    pub fn prepare_for_fusion(ctx: &GpuContext, rec: &mut Recorder, net: &Network, kf: &Keyframe) -> Result<KeyframeOnGpu> {
        let (input, upload) = record_input(ctx, rec, net, kf)?;
        let prediction = net.record_zero_code_prediction(ctx, rec, &input)?;
        let want = prediction.prox0[0].shape;
        if (upload.gray.shape.h, upload.gray.shape.w) != (want.h, want.w) {
            return Err(Error::invalid("keyframe image", format!("{} is not at the network resolution {want}", upload.gray.shape)));
        }
        let nc = net.code_size();
        let code = Tensor::upload(ctx, Shape::new(1, nc, 1, 1), &vec![0.0; nc as usize])?;
        Ok(KeyframeOnGpu { pose: kf.pose, intrinsics: kf.intrinsics, images: Vec::new(), gray: upload.gray, prediction, code, keypoints: None })
    }

    /// Records level-0 depth (metres) at the current code, `a / (p0 + J c) - a` with `a` the
    /// network's `avg_depth` (at code 0, and for a keyframe prepared for fusion only, `a / p0 - a`:
    /// the same values). `net` is the network that made the prediction.
    pub fn record_depth(&self, ctx: &GpuContext, rec: &mut Recorder, net: &Network) -> Result<Tensor> {
        let (p0, avg_depth) = (&self.prediction.prox0[0], net.avg_depth);
        let depth = Tensor::empty(ctx, p0.shape);
        match self.prediction.jacobian.first() {
            Some(jacobian) => match net.record_code_product(ctx, rec, jacobian, &self.code)? {
                Some((product, unit)) => record_decode_depth(ctx, rec, p0, &product, &unit, avg_depth, &depth)?,
                None => record_decode_depth(ctx, rec, p0, jacobian.dense().expect("a level not deferred"), &self.code, avg_depth, &depth)?,
            },
            None => record_proximity(ctx, rec, p0, Proximity::ToDepth, avg_depth, &depth)?,
        }
        Ok(depth)
    }

    /// Records the image pyramid of `gray` (`[1, 1, H, W]` at the network resolution, on the
    /// device) and takes the network's prediction for this keyframe; the code starts at zero.
    pub fn record(ctx: &GpuContext, rec: &mut Recorder, pose: Pose, intrinsics: Intrinsics, gray: &Tensor, prediction: Prediction) -> Result<KeyframeOnGpu> {
        let levels = prediction.prox0.len();
        let mut images = Vec::with_capacity(levels);
        let mut level_gray = gray.clone();
        for l in 0..levels {
            if l > 0 {
                let s = level_gray.shape;
                let smaller = Tensor::empty(ctx, Shape::new(1, 1, s.h / 2, s.w / 2));
                record_downsample2x(ctx, rec, &level_gray, false, &smaller)?;
                level_gray = smaller;
            }
            let want = prediction.prox0[l].shape;
            if (level_gray.shape.h, level_gray.shape.w) != (want.h, want.w) {
                return Err(Error::invalid("keyframe image", format!("level {l} is {}, the prediction's is {want}", level_gray.shape)));
            }
            let image = Tensor::empty(ctx, Shape::new(1, 3, want.h, want.w));
            record_image_level(ctx, rec, &level_gray, &image)?;
            images.push(image);
        }
        let nc = prediction.jacobian.first().ok_or_else(|| Error::invalid("keyframe prediction", "has no Jacobian: a keyframe to refine needs one"))?.shape().n;
        let code = Tensor::upload(ctx, Shape::new(1, nc, 1, 1), &vec![0.0; nc as usize])?;
        Ok(KeyframeOnGpu { pose, intrinsics, images, gray: gray.clone(), prediction, code, keypoints: None })
    }
}

/// Uploads `kf`'s gray image and points and records its network input (both prepare paths).
fn record_input(ctx: &GpuContext, rec: &mut Recorder, net: &Network, kf: &Keyframe) -> Result<(Tensor, KeyframeUpload)> {
    let input = Tensor::empty(ctx, net.input_shape());
    let upload = KeyframeUpload::new(ctx, &kf.gray, &kf.observations, input.shape.w, input.shape.h, net.input_fill)?;
    record_network_input(ctx, rec, &upload, net.avg_depth, net.reproj_avg_px, &input)?;
    Ok((input, upload))
}

/// The landmark matches of keyframes `i` and `j`, uploaded (None where they share none).
pub fn upload_matches_of(ctx: &GpuContext, i: &Keyframe, j: &Keyframe) -> Result<Option<Tensor>> {
    let m = matches_by_landmark(&i.observations, &j.observations);
    if m.is_empty() {
        Ok(None)
    } else {
        upload_matches(ctx, &m).map(Some)
    }
}

/// [`upload_matches_of`] for each pair of `keyframes`.
pub fn upload_pair_matches(ctx: &GpuContext, keyframes: &[&Keyframe], pairs: &[(usize, usize)]) -> Result<Vec<Option<Tensor>>> {
    pairs.iter().map(|&(i, j)| upload_matches_of(ctx, keyframes[i], keyframes[j])).collect()
}

/// Refines the codes of `members` over consecutive pairs both ways ([`consecutive_pairs`]), with
/// `matches` per pair ([`upload_pair_matches`]), and submits: the window step shared by the mapper
/// and `eval --multiview`. Nothing is read back; returns each level's step-control summary, coarse
/// to fine (`gauss_newton::SUMMARY_LEN` values each), for callers that want to read it.
pub fn refine_window(
    ctx: &GpuContext,
    members: &[&KeyframeOnGpu],
    matches: &[Option<&Tensor>],
    iterations: &[u32],
    options: &GaussNewtonOptions,
) -> Result<Vec<Tensor>> {
    let pairs = consecutive_pairs(members.len());
    let mut rec = ctx.recorder("window");
    let s = record_optimise_window(ctx, &mut rec, members, &pairs, matches, iterations, options)?;
    rec.try_submit()?;
    Ok(s)
}

/// Records `iterations` Gauss-Newton iterations of the window's codes at pyramid `level` alone
/// (one step of [`record_optimise_window`]; the benchmark times the levels with it). Returns the
/// level's step-control summary (`gauss_newton::SUMMARY_LEN` values, not read back). A level
/// with no iterations builds no system (its codes could not change) and reports zeros: no cost,
/// no system built.
#[allow(clippy::too_many_arguments)]
pub fn record_optimise_level(
    ctx: &GpuContext,
    rec: &mut Recorder,
    window: &[&KeyframeOnGpu],
    pairs: &[(usize, usize)],
    matches: &[Option<&Tensor>],
    level: usize,
    iterations: u32,
    options: &GaussNewtonOptions,
) -> Result<Tensor> {
    if matches.len() != pairs.len() {
        return Err(Error::invalid("matches", format!("{} lists for {} pairs", matches.len(), pairs.len())));
    }
    if let Some(k) = window.iter().find(|k| k.images.len() <= level) {
        return Err(Error::invalid("pyramid level", format!("{level} of {} levels", k.images.len())));
    }
    if iterations == 0 {
        let summary = Tensor::empty(ctx, Shape::new(1, 1, 1, SUMMARY_LEN));
        record_fill(ctx, rec, &summary, 0.0)?;
        return Ok(summary);
    }
    let window_pairs: Vec<WindowPair> = pairs.iter().zip(matches).map(|(&(i, j), m)| WindowPair { i, j, matches: *m }).collect();
    let kfs: Vec<KeyframeLevel> = window
        .iter()
        .map(|k| -> Result<KeyframeLevel> {
            Ok(KeyframeLevel {
                pose: k.pose,
                intrinsics: k.intrinsics.pyramid_level(level as u32)?,
                image: &k.images[level],
                prox0: &k.prediction.prox0[level],
                jacobian: k.prediction.jacobian.get(level).and_then(|j| j.dense()).ok_or_else(|| {
                    Error::invalid(format!("pyramid level {level}"), "the keyframe was prepared without its Jacobian there (for no iterations at that level)")
                })?,
                code: &k.code,
                log_b: k.prediction.log_b.get(level),
                keypoints: k.keypoints.as_ref(),
            })
        })
        .collect::<Result<_>>()?;
    let photometric_step = if level == 0 { options.photometric_step } else { 1 };
    let opts = GaussNewtonOptions { iterations, level: level as u32, photometric_step, ..*options };
    record_gauss_newton(ctx, rec, &kfs, &window_pairs, &opts)
}

/// The window's Gauss-Newton iterations per level, fine to coarse: the mapper's, `eval
/// --multiview`'s and `bench`'s default. None at full resolution: there, on real images, the
/// photometric factor fits what the poses' error and the sensor make of fine texture, and the
/// window made depth worse (V3 on tum_fr3_cabinet 1.0080x the single view with 4 iterations,
/// 0.9879x with none; the real ORB-SLAM3 keyframes 1.0033x and 0.9994x); rendered scenes give up
/// about half their gain (weights_tools/MODEL_CARD.md, "Session 28"). With the stop rule no window
/// measured used more than 4 at level 2 ("Session 16": the same depth to the last digit with 4 as
/// with 15).
pub const WINDOW_ITERATIONS: [u32; 3] = [0, 8, 4];

/// Records the coarse-to-fine optimisation of the window's codes: `iterations[l]` Gauss-Newton
/// iterations at level l, run from the coarsest level to level 0 ([`WINDOW_ITERATIONS`] by
/// default). `matches[p]`: keypoint matches of pair p of `pairs` (level-0 pixels), if any. Returns
/// the levels' step-control summaries, coarse to fine.
pub fn record_optimise_window(
    ctx: &GpuContext,
    rec: &mut Recorder,
    window: &[&KeyframeOnGpu],
    pairs: &[(usize, usize)],
    matches: &[Option<&Tensor>],
    iterations: &[u32],
    options: &GaussNewtonOptions,
) -> Result<Vec<Tensor>> {
    if window.len() < 2 {
        return Err(Error::invalid("window", format!("{} keyframes: the optimisation needs at least 2", window.len())));
    }
    if let Some(&(i, j)) = pairs.iter().find(|&&(i, j)| i == j || i >= window.len() || j >= window.len()) {
        return Err(Error::invalid("window pairs", format!("pair ({i}, {j}) is not two different keyframes of the {}", window.len())));
    }
    let levels = window.first().map_or(0, |k| k.images.len());
    if iterations.len() != levels {
        return Err(Error::invalid("iterations per level", format!("{} values for {levels} levels", iterations.len())));
    }
    let mut s = Vec::new();
    for level in (0..levels).rev() {
        s.push(record_optimise_level(ctx, rec, window, pairs, matches, level, iterations[level], options)?);
    }
    Ok(s)
}
