//! `codemapping demo`: the bundled TUM sample end to end, as far as the pipeline goes today:
//! simulated sparse SLAM points per frame, the GPU network input, the network's dense depth, the
//! classical baseline beside it; depth PNGs, colour previews and metrics.json.

use std::path::{Path, PathBuf};

use crate::data::image_io::save_depth_png;
use crate::data::sparse_sim::camera_centres;
use crate::data::{Dataset, DatasetKind, DatasetOptions, SimConfig};
use crate::eval::network::predict_depth;
use crate::eval::preview::save_depth_preview;
use crate::eval::{prepare_frame, Baseline, MetricSums, INTERP_BASELINE};
use crate::gpu::GpuContext;
use crate::keyframe::DepthImage;
use crate::net::Network;
use crate::{Error, Result};

/// The bundled sample (TUM fr1/rpy excerpt, CC BY 4.0; see assets/tum_fr1_rpy/README.md).
pub fn bundled_sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy")
}

pub struct DemoSummary {
    pub frames: usize,
    pub metrics: serde_json::Value,
}

/// Runs the demo on `dataset_path` (TUM layout), writing into `out`.
pub fn run_demo(ctx: &GpuContext, net: &Network, weights_note: &str, dataset_path: &Path, out: &Path, frames: Option<usize>) -> Result<DemoSummary> {
    let dataset = Dataset::open(DatasetKind::Tum, dataset_path, &DatasetOptions::default())?;
    let n = frames.unwrap_or(dataset.len()).min(dataset.len());
    if n == 0 {
        return Err(Error::dataset(dataset_path, "has no frames"));
    }
    for dir in ["depth", "preview"] {
        std::fs::create_dir_all(out.join(dir)).map_err(|e| Error::io(out.join(dir), e))?;
    }
    let config = SimConfig::default();
    let centres = camera_centres(&dataset.poses());
    let (mut sparse, mut interp, mut single) = (MetricSums::default(), MetricSums::default(), MetricSums::default());
    let mut points = 0usize;
    for i in 0..n {
        let input = prepare_frame(&dataset.frame(i)?, &centres, &config)?;
        let gt = &input.frame.depth;
        let (w, h) = (gt.width, gt.height);
        points += input.points.len();
        let sparse_pred = Baseline::Sparse.predict(&input.points, w, h);
        let interp_pred = INTERP_BASELINE.predict(&input.points, w, h);
        let net_pred = predict_depth(ctx, net, &input.frame.gray, &input.observations)?;
        sparse.accumulate(&sparse_pred, &gt.data)?;
        interp.accumulate(&interp_pred, &gt.data)?;
        single.accumulate(&net_pred.depth, &gt.data)?;

        let stem = format!("{:06}", i);
        let net_depth = DepthImage { width: w, height: h, data: net_pred.depth.clone() };
        save_depth_png(&out.join("depth").join(format!("{stem}.png")), &net_depth, 5000.0)?;
        let (lo, hi) = (0.3, 4.0);
        save_depth_preview(&out.join("preview").join(format!("{stem}_network.png")), &net_pred.depth, w, h, lo, hi)?;
        save_depth_preview(&out.join("preview").join(format!("{stem}_interp.png")), &interp_pred, w, h, lo, hi)?;
        save_depth_preview(&out.join("preview").join(format!("{stem}_groundtruth.png")), &gt.data, w, h, lo, hi)?;
    }
    let metrics = serde_json::json!({
        "dataset": "tum",
        "sequence": dataset.name(),
        "frames": n,
        "noise": config.noise.name(),
        "points": config.max_points,
        "mean_points": points as f64 / n as f64,
        "weights": weights_note,
        "interp_method": INTERP_BASELINE.name(),
        "methods": {
            "sparse": sparse.metrics().to_json(),
            "interp": interp.metrics().to_json(),
            "single_view": single.metrics().to_json(),
        },
    });
    let text = serde_json::to_string_pretty(&metrics).expect("JSON");
    std::fs::write(out.join("metrics.json"), text).map_err(|e| Error::io(out.join("metrics.json"), e))?;
    Ok(DemoSummary { frames: n, metrics })
}
