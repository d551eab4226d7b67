//! `codemapping run` and `codemapping demo` (the bundled TUM sample): a sequence end to end through
//! the library's [`Mapper`]:
//! simulated sparse SLAM keyframes (every `stride`-th frame), the network's prediction per keyframe,
//! multi-view refinement of each new keyframe's window, TSDF fusion, mesh. Writes refined depth and
//! uncertainty PNGs, colour previews, `mesh.ply`, `mesh.png` and `metrics.json`.
//!
//! The demo is offline: it waits for each window ([`Mapper::flush`]) so that every window is
//! refined; a live SLAM system would not wait, and the mapper would coalesce instead.

use std::path::{Path, PathBuf};

use crate::data::image_io::save_depth_png;
use crate::data::resize::to_network_resolution;
use crate::data::slam::read_slam_dump;
use crate::data::sparse_sim::{camera_centres, simulate_keyframes};
use crate::data::{Dataset, DatasetKind, DatasetOptions, SimConfig};
use crate::eval::baselines::SparsePoint;
use crate::eval::network::predict_depth;
use crate::eval::preview::save_depth_preview;
use crate::eval::slam::slam_keyframes;
use crate::eval::{classify, MetricSums, INTERP_BASELINE};
use crate::fusion::render::save_mesh_png;
use crate::fusion::{write_ply, BlockConfig, VolumeConfig};
use crate::gpu::GpuContext;
use crate::keyframe::{DepthImage, Keyframe, Observation};
use crate::mapper::{Mapper, MapperOptions, Refinement, WindowSubmission};
use crate::net::{Network, Weights};
use crate::optim::window::{select_window, WINDOW_SIZE};
use crate::{Error, Result};

/// The bundled sample (TUM fr1/rpy excerpt, CC BY 4.0; see assets/tum_fr1_rpy/README.md).
pub fn bundled_sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy")
}

/// Settings of [`run_demo`].
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// Frames of the sequence used (all when `None`).
    pub frames: Option<usize>,
    /// Every `stride`-th frame is a keyframe.
    pub stride: usize,
    /// Voxel size of the fusion volume (m).
    pub voxel_size: f32,
    /// Show a progress bar on stderr.
    pub progress: bool,
    /// Monocular mode: the SLAM map has an unknown scale; align it as the paper does (scale =
    /// median training depth / median SLAM depth of the first keyframe), map at that scale and
    /// hand results back in SLAM units.
    pub monocular: bool,
    /// Emulates a monocular SLAM's arbitrary scale: the simulated sparse depths and the pose
    /// translations are multiplied by this (1 = metric). Metrics divide it out again.
    pub slam_scale: f64,
    /// Real SLAM keyframes (a dump folder, `data::slam`) instead of simulated ones: their points,
    /// poses and covisibility; `frames` then limits the keyframes and `stride` does not apply.
    pub slam: Option<PathBuf>,
    /// Whether windows refine their codes ([`Refinement`]; `Auto` skips it for weights whose code
    /// has no per-pixel authority, such as the shipped v2).
    pub refinement: Refinement,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions { frames: None, stride: 2, voxel_size: 0.02, progress: true, monocular: false, slam_scale: 1.0, slam: None, refinement: Refinement::Auto }
    }
}

pub struct DemoSummary {
    pub keyframes: usize,
    pub metrics: serde_json::Value,
}

/// Blocks in the demo's fusion pool: 32768 x 4 KiB = 128 MiB, the largest binding wgpu allows by
/// default (at 2 cm voxels, 335 m^2 of surface seen through an 8 cm band).
pub const DEMO_MAX_BLOCKS: u32 = 32768;

/// The keyframe with its sparse depths and pose translation multiplied by `s` (a change of the
/// map's scale; images, pixels and rotations are unchanged).
pub fn scaled_keyframe(kf: &Keyframe, s: f64) -> Result<Keyframe> {
    let pose = crate::keyframe::Pose::from_quat_translation(kf.pose.rotation(), kf.pose.translation() * s)?;
    let observations = kf.observations.iter().map(|o| Observation { depth_z: (o.depth_z as f64 * s) as f32, ..*o }).collect();
    Ok(Keyframe { pose, observations, ..kf.clone() })
}

/// The paper's monocular scale alignment: `training_depth / median(sparse depth of keyframe)`.
pub fn monocular_scale(first: &Keyframe, training_depth: f64) -> Result<f64> {
    let mut d: Vec<f64> = first.observations.iter().map(|o| o.depth_z as f64).collect();
    if d.is_empty() {
        return Err(Error::invalid(format!("keyframe {}", first.id), "has no sparse points: no monocular scale"));
    }
    d.sort_by(f64::total_cmp);
    Ok(training_depth / d[d.len() / 2])
}

/// Runs a sequence (`kind` layout at `dataset_path`) end to end, writing into `out`. `net` (on
/// `ctx`) gives the single-view comparison; the mapper builds its own network from `weights` on
/// its own thread.
#[allow(clippy::too_many_arguments)]
pub fn run_sequence(
    ctx: &GpuContext,
    net: &Network,
    weights: &Weights,
    weights_note: &str,
    kind: DatasetKind,
    dataset_path: &Path,
    out: &Path,
    options: &DemoOptions,
) -> Result<DemoSummary> {
    if !(options.slam_scale.is_finite() && options.slam_scale > 0.0) {
        return Err(Error::invalid("SLAM scale", format!("{} must be finite and > 0", options.slam_scale)));
    }
    let dataset = Dataset::open(kind, dataset_path, &DatasetOptions::default())?;
    let config = SimConfig::default();
    // Keyframes at the network resolution with their ground truth: real SLAM ones, or simulated on
    // every `stride`-th frame.
    let (source_keyframes, depths, n) = match &options.slam {
        Some(dir) => {
            let (k, d) = slam_keyframes(&read_slam_dump(dir)?, &dataset, options.frames)?;
            let n = k.len();
            (k, d, n)
        }
        None => {
            let n = options.frames.unwrap_or(dataset.len()).min(dataset.len());
            if options.stride == 0 {
                return Err(Error::invalid("--stride", "must be at least 1"));
            }
            let indices: Vec<usize> = (0..n).step_by(options.stride).collect();
            let frames = indices.iter().map(|&i| dataset.frame(i).and_then(|f| to_network_resolution(&f))).collect::<Result<Vec<_>>>()?;
            let k = simulate_keyframes(&frames, &camera_centres(&dataset.poses()), &config)?;
            (k, frames.into_iter().map(|f| f.depth).collect(), n)
        }
    };
    if source_keyframes.len() < 2 {
        return Err(Error::dataset(dataset_path, format!("{} keyframes: the pipeline needs at least 2", source_keyframes.len())));
    }
    for dir in ["depth", "uncertainty", "preview"] {
        std::fs::create_dir_all(out.join(dir)).map_err(|e| Error::io(out.join(dir), e))?;
    }
    let started = std::time::Instant::now();
    let slam_keyframes: Vec<Keyframe> = source_keyframes.iter().map(|k| scaled_keyframe(k, options.slam_scale)).collect::<Result<_>>()?;
    // The mapper works at metric-like scale: the SLAM's own (stereo/RGB-D), or aligned (monocular).
    let align = if options.monocular { monocular_scale(&slam_keyframes[0], net.avg_depth as f64)? } else { 1.0 };
    let keyframes: Vec<Keyframe> = slam_keyframes.iter().map(|k| scaled_keyframe(k, align)).collect::<Result<_>>()?;
    // Mapper units -> metres, for metrics against the sensor depth.
    let to_metres = 1.0 / (align * options.slam_scale);
    let blocks = BlockConfig { voxel_size: options.voxel_size, truncation: 4.0 * options.voxel_size, max_blocks: DEMO_MAX_BLOCKS };
    // The mapper predicts as `net` does, so that its depth and `single_view` come from one setting.
    let mapper_options = MapperOptions { refinement: options.refinement, flip_average: net.flip_average, ..MapperOptions::new(VolumeConfig::Blocks(blocks)) };
    let mut mapper = Mapper::new(weights.clone(), mapper_options)?;
    let refinement_note = mapper.refinement_note();

    let bar = options.progress.then(|| progress_bar(keyframes.len() as u64, "keyframes"));
    for (i, kf) in keyframes.iter().enumerate() {
        let window = match select_window(kf, &keyframes[..i], WINDOW_SIZE) {
            Ok(w) => w.iter().map(|k| k.id).collect(),
            Err(_) => vec![kf.id],
        };
        mapper.submit(WindowSubmission { new_keyframes: vec![kf.clone()], window })?;
        mapper.flush();
        if let Some(bar) = &bar {
            bar.inc(1);
        }
    }
    if let Some(bar) = bar {
        bar.finish();
    }
    let mesh = mapper.extract_mesh()?;
    let refined: Vec<_> = keyframes.iter().map(|k| mapper.depth(k.id)).collect();
    let report = mapper.finish()?;
    let mapping_s = started.elapsed().as_secs_f64();

    let (mut interp, mut single, mut full) = (MetricSums::default(), MetricSums::default(), MetricSums::default());
    for ((kf, gt), result) in keyframes.iter().zip(&depths).zip(&refined) {
        let result = result.as_ref().ok_or_else(|| Error::Gpu(format!("keyframe {} has no depth: {:?}", kf.id, report.failures)))?;
        let (w, h) = (gt.width, gt.height);
        let metres = |d: &[f32]| -> Vec<f32> { d.iter().map(|&v| (v as f64 * to_metres) as f32).collect() };
        let points = SparsePoint::of_observations(&kf.observations);
        let interp_pred = metres(&INTERP_BASELINE.predict(&points, &kf.gray.data, w, h)?);
        let single_pred = metres(&predict_depth(ctx, net, &kf.gray, &kf.observations)?.depth);
        let refined = metres(&result.depth);
        let classes = classify(&gt.data, w, h, &points);
        interp.accumulate_classified(&interp_pred, &gt.data, &classes)?;
        single.accumulate_classified(&single_pred, &gt.data, &classes)?;
        full.accumulate_classified(&refined, &gt.data, &classes)?;

        let stem = format!("{:06}", kf.id);
        save_depth_png(&out.join("depth").join(format!("{stem}.png")), &DepthImage { width: w, height: h, data: refined.clone() }, 5000.0)?;
        let sigma = DepthImage { width: w, height: h, data: metres(&result.uncertainty) };
        save_depth_png(&out.join("uncertainty").join(format!("{stem}.png")), &sigma, 5000.0)?;
        let (lo, hi) = (0.3, 4.0);
        let preview = |name: &str, d: &[f32]| save_depth_preview(&out.join("preview").join(format!("{stem}_{name}.png")), d, w, h, lo, hi);
        preview("refined", &refined)?;
        preview("single_view", &single_pred)?;
        preview("interp", &interp_pred)?;
        preview("groundtruth", &gt.data)?;
    }
    // The mesh in SLAM units (what a SLAM user overlays on its map).
    let mut mesh = mesh;
    let to_slam = 1.0 / align;
    for p in mesh.positions.iter_mut() {
        *p = p.map(|v| (v as f64 * to_slam) as f32);
    }
    write_ply(&mesh, &out.join("mesh.ply"))?;
    // The mesh seen from the first keyframe, pulled back 0.5 m, at 640x480.
    let first = &slam_keyframes[0];
    let view_k = first.intrinsics.scaled_to(640, 480)?;
    let back = crate::keyframe::Pose::from_quat_translation(glam::DQuat::IDENTITY, glam::DVec3::new(0.0, 0.0, -0.5))?;
    save_mesh_png(&out.join("mesh.png"), &mesh, &view_k, &first.pose.compose(&back))?;

    let s = &report.stats;
    let metrics = serde_json::json!({
        "dataset": kind.name(),
        "sequence": dataset.name(),
        "monocular": options.monocular,
        "slam_scale": options.slam_scale,
        "monocular_alignment": align,
        "frames": n,
        "keyframes": keyframes.len(),
        "stride": options.stride,
        "points_source": if options.slam.is_some() { "slam" } else { "simulated" },
        "noise": if options.slam.is_some() { "real" } else { config.noise.name() },
        "points": config.max_points,
        "weights": weights_note,
        "interp_method": INTERP_BASELINE.name(),
        "methods": {
            "interp": interp.metrics().to_json(),
            "single_view": single.metrics().to_json(),
            "full": full.metrics().to_json(),
        },
        "mapper": {
            "windows_processed": s.windows_processed,
            "windows_coalesced": s.windows_coalesced,
            "windows_failed": s.windows_failed,
            "keyframes_predicted": s.keyframes_predicted,
            "refinements": s.refinements,
            "refinement": refinement_note,
            "seconds": mapping_s,
        },
        "mesh": {
            "vertices": mesh.positions.len(),
            "triangles": mesh.triangles.len(),
            "voxel_size_m": blocks.voxel_size,
            "truncation_m": blocks.truncation,
        },
    });
    let text = serde_json::to_string_pretty(&metrics).expect("JSON");
    std::fs::write(out.join("metrics.json"), text).map_err(|e| Error::io(out.join("metrics.json"), e))?;
    Ok(DemoSummary { keyframes: keyframes.len(), metrics })
}

/// A progress bar on stderr counting `what` (drawn only when stderr is a terminal).
pub fn progress_bar(total: u64, what: &str) -> indicatif::ProgressBar {
    let style = indicatif::ProgressStyle::with_template(&format!("[{{bar:30}}] {{pos}}/{{len}} {what}, {{elapsed}}, ~{{eta}} left"))
        .expect("a valid template")
        .progress_chars("#> ");
    indicatif::ProgressBar::new(total).with_style(style)
}

/// [`run_sequence`] on the bundled TUM sample.
pub fn run_demo(ctx: &GpuContext, net: &Network, weights: &Weights, weights_note: &str, out: &Path, options: &DemoOptions) -> Result<DemoSummary> {
    run_sequence(ctx, net, weights, weights_note, DatasetKind::Tum, &bundled_sample(), out, options)
}
