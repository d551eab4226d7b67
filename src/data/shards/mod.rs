//! Training shards (DESIGN.md "Training data"): randomised 256x192 samples of a
//! dataset's frames, each with freshly simulated sparse points, the 5-channel network input built by
//! the GPU kernel the runtime uses ([`record_network_input`]), and the ground-truth depth. Written as
//! `.safetensors` shards that `weights_tools/shards.py` reads for training, so the simulation and the
//! input encoding exist once, here.
//!
//! Per frame `f` and sample `s` (all random choices from one stream seeded by [`sample_seed`]):
//! 1. **View**: a source rectangle of the frame, resized to 256x192 ([`make_view`]; gray by the area
//!    filter, depth by the nearest valid sample, intrinsics scaled). With probability
//!    `crop_probability`, when a crop fits, a random crop: scale `s` uniform in `crop_scale`, rectangle
//!    `4k x 3k` native pixels with `k = round(64 / s)` (exact 4:3; clamped so that it fits the frame) at a
//!    uniform position; principal point shifted by the offset, then everything scaled by `256 / 4k`.
//!    At `s = 1` the crop is 256x192 native pixels, untouched. Otherwise the whole frame.
//! 2. **Points**: `N` uniform in `[points_min, points_max]`; [`simulate_frame`] on the 256x192 view (as
//!    `codemapping eval` does, so reprojection errors are in 256x192 pixels) with `max_points = N`, the
//!    chosen noise mode, and a seed drawn from the sample's stream. Virtual keyframe candidates are all
//!    camera centres of the sequence. The error input is each point's own `r` (0 in `none` mode).
//! 3. **Input**: [`KeyframeUpload`] + [`record_network_input`] on the view's gray and the points, then
//!    downloaded. The upload is padded to `points_max` points with off-image dummies (the kernel drops
//!    points outside the image), so that one specialised pipeline serves every `N`.
//! 4. **Ground truth**: the view's depth (metres, 0 = invalid) and the mask `depth > 0`.
//!
//! Files: `shard-00000.safetensors`, ... with `samples_per_shard` samples each (the last may hold
//! fewer), in (frame, sample) order, and `index.json`. Tensors (S samples): `input` `[S,5,192,256]`,
//! `depth` `[S,1,192,256]` (F16 or F32), `mask` `[S,1,192,256]` U8, `intrinsics` `[S,4]` F32 (fx, fy,
//! cx, cy at 256x192), `frame_index`, `sample_index`, `num_points` `[S]` I64, `view` `[S,4]` I64 (x0, y0,
//! width, height of the source rectangle in frame pixels). Metadata: one key, [`METADATA_KEY`], a
//! JSON object (see [`ShardOptions::metadata_json`]); one key only because the safetensors crate
//! writes metadata keys in `HashMap` order, and the bytes must be the same on every run. The index
//! also carries `"provenance"` (the source folder and what it was derived from; `data::provenance`),
//! which training checks against its validation set.

use std::path::PathBuf;

use glam::DVec3;

use crate::data::dataset::{Dataset, Frame};
use crate::data::resize::{resize_frame, NETWORK_HEIGHT, NETWORK_WIDTH};
use crate::data::rng::{splitmix64, Rng};
use crate::data::sparse_sim::{simulate_frame, NoiseMode, SimConfig};
use crate::gpu::{GpuContext, Shape, Tensor};
use crate::keyframe::fill::InputFill;
use crate::keyframe::input::{record_network_input, KeyframeUpload};
use crate::keyframe::{DepthImage, GrayImage, Intrinsics, Observation};
use crate::{Error, Result};

mod writer;

pub use writer::{make_training_shards, shard_file_name};

/// Shard format version (the `version` field of the metadata).
pub const SHARDS_VERSION: u32 = 2;
/// Channels of the stored network input (version 2: gray, sparse proximity, error proximity,
/// validity, interpolation proximity; a v1 network reads the first 4).
pub const INPUT_CHANNELS: u32 = 5;
/// The safetensors metadata key holding the shard description (JSON).
pub const METADATA_KEY: &str = "codemapping.shards";
/// Name of the index file in the output folder.
pub const INDEX_FILE: &str = "index.json";

/// Options of [`make_training_shards`].
#[derive(Clone, Debug, PartialEq)]
pub struct ShardOptions {
    /// Randomised samples per frame (default 3).
    pub samples_per_frame: usize,
    /// Sparse points requested per sample, uniform in `[points_min, points_max]` (200, 1000).
    pub points_min: usize,
    pub points_max: usize,
    /// Sparse-point protocol (default `paper`).
    pub noise: NoiseMode,
    pub seed: u64,
    /// Use frames `0, stride, 2 stride, ...` (default 1) ...
    pub stride: usize,
    /// ... at most this many of them (default all).
    pub frames: Option<usize>,
    /// Samples per shard file (default 256).
    pub samples_per_shard: usize,
    /// Proximity constant `a` (m) and error constant `a_r` (px): must match the network's metadata.
    pub avg_depth: f32,
    pub reproj_avg_px: f32,
    /// Store `input` and `depth` as F16 (default) or F32.
    pub f16: bool,
    /// Probability of a random crop rather than the whole frame, where a crop fits (default 0.5).
    pub crop_probability: f64,
    /// Range of the crop's scale factor (default 0.8-1.25; `(1, 1)`: native 256x192 crops only).
    pub crop_scale: (f64, f64),
    /// Replace shards and the index already in the output folder (else that is an error).
    pub overwrite: bool,
    /// Share of each sample's points made gross outliers ([`SimConfig::outlier_fraction`]).
    pub outlier_fraction: f64,
    /// The interpolation channel's fill (default linear): must match the network's `input_fill`.
    pub input_fill: InputFill,
}

impl Default for ShardOptions {
    fn default() -> Self {
        ShardOptions {
            samples_per_frame: 3,
            points_min: 200,
            points_max: 1000,
            noise: NoiseMode::Paper,
            seed: 0,
            stride: 1,
            frames: None,
            samples_per_shard: 256,
            avg_depth: 2.0,
            reproj_avg_px: 1.0,
            f16: true,
            crop_probability: 0.5,
            crop_scale: (0.8, 1.25),
            overwrite: false,
            outlier_fraction: 0.0,
            input_fill: InputFill::Linear,
        }
    }
}

impl ShardOptions {
    /// Checks every option; the error names the option.
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str, problem: String| Err(Error::invalid(format!("shard option {what}"), problem));
        if self.samples_per_frame == 0 {
            return bad("samples per frame", "must be >= 1, got 0".into());
        }
        if !(0.0..=1.0).contains(&self.outlier_fraction) {
            return bad("outliers", format!("{} is not a fraction in [0, 1]", self.outlier_fraction));
        }
        if self.samples_per_shard == 0 {
            return bad("samples per shard", "must be >= 1, got 0".into());
        }
        if self.points_max == 0 {
            return bad("points", "the maximum must be >= 1, got 0".into());
        }
        if self.points_min > self.points_max {
            return bad("points", format!("minimum {} is larger than the maximum {}", self.points_min, self.points_max));
        }
        if self.stride == 0 {
            return bad("stride", "must be >= 1, got 0".into());
        }
        if self.frames == Some(0) {
            return bad("frames", "must be >= 1, got 0".into());
        }
        for (what, v) in [("avg depth", self.avg_depth), ("reprojection-error constant", self.reproj_avg_px)] {
            if !(v.is_finite() && v > 0.0) {
                return bad(what, format!("must be finite and > 0, got {v}"));
            }
        }
        if !(0.0..=1.0).contains(&self.crop_probability) {
            return bad("crop probability", format!("must be in [0, 1], got {}", self.crop_probability));
        }
        let (lo, hi) = self.crop_scale;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
            return bad("crop scale", format!("needs 0 < min <= max, got {lo}..{hi}"));
        }
        Ok(())
    }

    /// The metadata JSON every shard and the index carry: `version`, `dataset`, `sequence`, `noise`,
    /// `points_min`, `points_max`, `avg_depth`, `reproj_avg_px`, `seed`, `width`, `height`, and the
    /// remaining options (`samples_per_frame`, `stride`, `crop_probability`, `crop_scale`, `dtype`,
    /// `outlier_fraction` when it is not 0, and `input_fill` when it is not linear).
    pub fn metadata_json(&self, dataset: &Dataset) -> serde_json::Value {
        let mut json = serde_json::json!({
            "version": SHARDS_VERSION,
            "dataset": dataset.kind().name(),
            "sequence": dataset.name(),
            "noise": self.noise.name(),
            "points_min": self.points_min,
            "points_max": self.points_max,
            "avg_depth": self.avg_depth,
            "reproj_avg_px": self.reproj_avg_px,
            "seed": self.seed,
            "width": NETWORK_WIDTH,
            "height": NETWORK_HEIGHT,
            "samples_per_frame": self.samples_per_frame,
            "stride": self.stride,
            "crop_probability": self.crop_probability,
            "crop_scale": [self.crop_scale.0, self.crop_scale.1],
            "dtype": if self.f16 { "F16" } else { "F32" },
        });
        // Only when used, so that shards made without outliers keep their bytes.
        if self.outlier_fraction > 0.0 {
            json["outlier_fraction"] = serde_json::json!(self.outlier_fraction);
        }
        if self.input_fill != InputFill::Linear {
            json["input_fill"] = serde_json::json!(self.input_fill.name());
        }
        json
    }
}

/// A source rectangle of a frame, in its pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ViewRect {
    pub x0: u32,
    pub y0: u32,
    pub width: u32,
    pub height: u32,
}

/// The random choices of one sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SamplePlan {
    pub frame_index: usize,
    pub sample_index: usize,
    /// Source rectangle resized to 256x192 (the whole frame unless `cropped`).
    pub view: ViewRect,
    pub cropped: bool,
    /// Points requested (the simulator's `max_points`); fewer may be found.
    pub points: usize,
    /// Seed of the simulator for this sample.
    pub sim_seed: u64,
}

/// One sample ready for the GPU: the 256x192 view (its depth is the ground truth) and its points.
#[derive(Clone, Debug, PartialEq)]
pub struct PreparedSample {
    pub plan: SamplePlan,
    pub view: Frame,
    pub observations: Vec<Observation>,
}

/// One written shard.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ShardInfo {
    pub file: String,
    pub samples: usize,
    pub bytes: u64,
}

/// What [`make_training_shards`] wrote.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ShardSummary {
    #[serde(serialize_with = "path_as_text")]
    pub out_dir: PathBuf,
    pub shards: Vec<ShardInfo>,
    pub frames: usize,
    pub samples: usize,
    /// Samples that are crops (the rest are whole frames).
    pub cropped: usize,
    /// Mean sparse points per sample, and the fewest in one sample.
    pub mean_points: f64,
    pub min_points: usize,
    /// Total size of the shards.
    pub bytes: u64,
    /// The metadata JSON of every shard.
    pub metadata: serde_json::Value,
}

/// A path as the text a user reads (lossy for non-UTF-8 names, never an error).
fn path_as_text<S: serde::Serializer>(path: &std::path::Path, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(&path.display().to_string())
}

impl ShardSummary {
    /// A JSON report (for the command line).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("a summary of numbers and names serialises")
    }
}

/// The seed of sample `sample` of frame `frame` in a run seeded with `seed` (independent of the order
/// in which samples are made).
pub fn sample_seed(seed: u64, frame: usize, sample: usize) -> u64 {
    let mut s = seed ^ 0x5348_4152_4453_5631; // "SHARDSV1"
    let a = splitmix64(&mut s);
    let mut t = a ^ (frame as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let b = splitmix64(&mut t);
    let mut u = b ^ (sample as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    splitmix64(&mut u)
}

/// Frame indices used by `options` for a dataset of `len` frames.
pub fn frame_indices(len: usize, options: &ShardOptions) -> Vec<usize> {
    let it = (0..len).step_by(options.stride.max(1));
    match options.frames {
        Some(n) => it.take(n).collect(),
        None => it.collect(),
    }
}

/// The random choices of sample `sample_index` of a `width` x `height` frame (see the module docs).
pub fn plan_sample(frame_index: usize, sample_index: usize, width: u32, height: u32, options: &ShardOptions) -> SamplePlan {
    let mut rng = Rng::new(sample_seed(options.seed, frame_index, sample_index));
    let span = (options.points_max - options.points_min) as u64 + 1;
    let points = options.points_min + rng.below(span) as usize;
    // Crops are 4k x 3k source pixels (exactly the network's 4:3 aspect), k = 64 / scale rounded, so
    // k = 64 is a native 256x192 crop. Crops must fit the frame.
    const UNIT: u32 = NETWORK_WIDTH / 4;
    const _: () = assert!(NETWORK_WIDTH / 4 == NETWORK_HEIGHT / 3 && NETWORK_WIDTH % 4 == 0);
    let unit = UNIT as f64;
    let (lo, hi) = options.crop_scale;
    let k_min = (unit / hi - 1e-9).ceil().max(1.0) as u32;
    let k_max = ((unit / lo + 1e-9).floor() as u32).min(width / 4).min(height / 3);
    let crop = k_min <= k_max && rng.uniform() < options.crop_probability;
    let view = if crop {
        let s = if hi > lo { rng.uniform_range(lo, hi) } else { lo };
        let k = ((unit / s).round() as u32).clamp(k_min, k_max);
        let (cw, ch) = (4 * k, 3 * k);
        let x0 = rng.below((width - cw) as u64 + 1) as u32;
        let y0 = rng.below((height - ch) as u64 + 1) as u32;
        ViewRect { x0, y0, width: cw, height: ch }
    } else {
        ViewRect { x0: 0, y0: 0, width, height }
    };
    SamplePlan { frame_index, sample_index, view, cropped: crop, points, sim_seed: rng.next_u64() }
}

/// The frame's `rect` resized to 256x192: gray by the area filter, depth by the nearest valid sample,
/// intrinsics shifted by the offset and scaled. A 256x192 rectangle is the native pixels.
pub fn make_view(frame: &Frame, rect: ViewRect) -> Result<Frame> {
    let (w, h) = (frame.gray.width, frame.gray.height);
    if rect.width == 0 || rect.height == 0 || rect.x0 + rect.width > w || rect.y0 + rect.height > h {
        return Err(Error::invalid("view rectangle", format!("{rect:?} does not lie inside the {w}x{h} frame {}", frame.index)));
    }
    let cropped = if rect == (ViewRect { x0: 0, y0: 0, width: w, height: h }) {
        frame.clone()
    } else {
        let rows = |data: &[f32]| {
            let mut out = Vec::with_capacity(rect.width as usize * rect.height as usize);
            for y in rect.y0..rect.y0 + rect.height {
                let start = (y * w + rect.x0) as usize;
                out.extend_from_slice(&data[start..start + rect.width as usize]);
            }
            out
        };
        let k = frame.intrinsics;
        Frame {
            index: frame.index,
            timestamp: frame.timestamp,
            gray: GrayImage::new(rect.width, rect.height, rows(&frame.gray.data))?,
            depth: DepthImage::new(rect.width, rect.height, rows(&frame.depth.data))?,
            pose: frame.pose,
            intrinsics: Intrinsics::new(k.fx, k.fy, k.cx - rect.x0 as f64, k.cy - rect.y0 as f64, rect.width, rect.height)?,
        }
    };
    resize_frame(&cropped, NETWORK_WIDTH, NETWORK_HEIGHT)
}

/// Builds a sample's view and simulates its points (everything but the GPU input). `centres` are the
/// sequence's camera centres ([`crate::data::sparse_sim::camera_centres`]).
pub fn prepare_sample(frame: &Frame, centres: &[DVec3], plan: &SamplePlan, options: &ShardOptions) -> Result<PreparedSample> {
    let view = make_view(frame, plan.view)?;
    let config =
        SimConfig { max_points: plan.points, noise: options.noise, seed: plan.sim_seed, outlier_fraction: options.outlier_fraction, ..SimConfig::default() };
    let sim = simulate_frame(&view, centres, &config)?;
    let observations = sim.observations();
    Ok(PreparedSample { plan: *plan, view, observations })
}

/// All samples of one frame (loads it).
pub fn prepare_frame_samples(dataset: &Dataset, frame_index: usize, centres: &[DVec3], options: &ShardOptions) -> Result<Vec<PreparedSample>> {
    let frame = dataset.frame(frame_index)?;
    (0..options.samples_per_frame)
        .map(|s| {
            let plan = plan_sample(frame_index, s, frame.gray.width, frame.gray.height, options);
            prepare_sample(&frame, centres, &plan, options)
        })
        .collect()
}

/// The network input `[5, 192, 256]` of a prepared sample (interpolation channel made with `fill`),
/// built on the GPU by the runtime's kernel.
/// The upload is padded to `pad_to` points with off-image dummies (ignored by the kernel) so that the
/// kernel's specialisation does not depend on the point count.
pub fn network_input_gpu(ctx: &GpuContext, sample: &PreparedSample, avg_depth: f32, reproj_avg_px: f32, pad_to: usize, fill: InputFill) -> Result<Vec<f32>> {
    let mut obs = sample.observations.clone();
    let dummy = Observation { u: -1.0e6, v: -1.0e6, depth_z: 1.0, reprojection_error_px: 0.0, landmark_id: u64::MAX };
    obs.resize(obs.len().max(pad_to), dummy);
    let kf = KeyframeUpload::new(ctx, &sample.view.gray, &obs, NETWORK_WIDTH, NETWORK_HEIGHT, fill)?;
    let out = Tensor::empty(ctx, Shape::new(1, INPUT_CHANNELS, NETWORK_HEIGHT, NETWORK_WIDTH));
    let mut rec = ctx.recorder("training shard input");
    record_network_input(ctx, &mut rec, &kf, avg_depth, reproj_avg_px, &out)?;
    rec.submit();
    out.download(ctx)
}
