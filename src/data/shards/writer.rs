//! Writing shards: the sample tensors packed into `.safetensors` files of `samples_per_shard`
//! samples each, and the index, in a folder that holds nothing else of ours.

use std::path::Path;

use half::f16;
use safetensors::tensor::{Dtype, TensorView};

use crate::data::dataset::Dataset;
use crate::gpu::GpuContext;
use crate::{Error, Result};

use crate::data::resize::{NETWORK_HEIGHT, NETWORK_WIDTH};
use crate::data::sparse_sim::camera_centres;

use super::{
    frame_indices, network_input_gpu, prepare_frame_samples, PreparedSample, ShardInfo, ShardOptions, ShardSummary, INDEX_FILE, INPUT_CHANNELS, METADATA_KEY,
    SHARDS_VERSION,
};

/// Host buffers of the shard being filled.
#[derive(Default)]
struct ShardBuffers {
    input: Vec<u8>,
    depth: Vec<u8>,
    mask: Vec<u8>,
    intrinsics: Vec<u8>,
    frame_index: Vec<u8>,
    sample_index: Vec<u8>,
    num_points: Vec<u8>,
    view: Vec<u8>,
    samples: usize,
}

fn push_floats(dst: &mut Vec<u8>, values: &[f32], as_f16: bool) {
    if as_f16 {
        dst.reserve(values.len() * 2);
        for v in values {
            dst.extend_from_slice(&f16::from_f32(*v).to_le_bytes());
        }
    } else {
        dst.reserve(values.len() * 4);
        for v in values {
            dst.extend_from_slice(&v.to_le_bytes());
        }
    }
}

fn push_i64(dst: &mut Vec<u8>, values: &[i64]) {
    for v in values {
        dst.extend_from_slice(&v.to_le_bytes());
    }
}

impl ShardBuffers {
    fn push(&mut self, sample: &PreparedSample, input: &[f32], as_f16: bool) {
        push_floats(&mut self.input, input, as_f16);
        let depth = &sample.view.depth.data;
        push_floats(&mut self.depth, depth, as_f16);
        self.mask.extend(depth.iter().map(|d| u8::from(*d > 0.0)));
        let k = sample.view.intrinsics;
        push_floats(&mut self.intrinsics, &[k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32], false);
        let p = &sample.plan;
        push_i64(&mut self.frame_index, &[p.frame_index as i64]);
        push_i64(&mut self.sample_index, &[p.sample_index as i64]);
        push_i64(&mut self.num_points, &[sample.observations.len() as i64]);
        push_i64(&mut self.view, &[p.view.x0 as i64, p.view.y0 as i64, p.view.width as i64, p.view.height as i64]);
        self.samples += 1;
    }

    fn write(&self, path: &Path, metadata: &str, as_f16: bool) -> Result<()> {
        let s = self.samples;
        let (h, w) = (NETWORK_HEIGHT as usize, NETWORK_WIDTH as usize);
        let fdt = if as_f16 { Dtype::F16 } else { Dtype::F32 };
        fn view(dt: Dtype, shape: Vec<usize>, data: &[u8]) -> Result<TensorView<'_>> {
            TensorView::new(dt, shape, data).map_err(|e| Error::invalid("training shard", format!("tensor layout: {e}")))
        }
        let tensors = vec![
            ("input", view(fdt, vec![s, INPUT_CHANNELS as usize, h, w], &self.input)?),
            ("depth", view(fdt, vec![s, 1, h, w], &self.depth)?),
            ("mask", view(Dtype::U8, vec![s, 1, h, w], &self.mask)?),
            ("intrinsics", view(Dtype::F32, vec![s, 4], &self.intrinsics)?),
            ("frame_index", view(Dtype::I64, vec![s], &self.frame_index)?),
            ("sample_index", view(Dtype::I64, vec![s], &self.sample_index)?),
            ("num_points", view(Dtype::I64, vec![s], &self.num_points)?),
            ("view", view(Dtype::I64, vec![s, 4], &self.view)?),
        ];
        let meta = std::collections::HashMap::from([(METADATA_KEY.to_string(), metadata.to_string())]);
        let bytes =
            safetensors::serialize(tensors, Some(meta)).map_err(|e| Error::invalid("training shard", format!("serialising {}: {e}", path.display())))?;
        std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
    }
}

/// Name of shard `i`.
pub fn shard_file_name(i: usize) -> String {
    format!("shard-{i:05}.safetensors")
}

fn is_shard_output(name: &str) -> bool {
    name == INDEX_FILE || (name.starts_with("shard-") && name.ends_with(".safetensors"))
}

/// Prepares the output folder: creates it; existing shards or an index are an error unless
/// `overwrite`, which removes them.
fn prepare_out_dir(out_dir: &Path, overwrite: bool) -> Result<()> {
    std::fs::create_dir_all(out_dir).map_err(|e| Error::io(out_dir, e))?;
    if !out_dir.is_dir() {
        return Err(Error::invalid("shard output folder", format!("{} is not a folder", out_dir.display())));
    }
    let mut existing = Vec::new();
    for entry in std::fs::read_dir(out_dir).map_err(|e| Error::io(out_dir, e))? {
        let entry = entry.map_err(|e| Error::io(out_dir, e))?;
        if is_shard_output(&entry.file_name().to_string_lossy()) {
            existing.push(entry.path());
        }
    }
    if existing.is_empty() {
        return Ok(());
    }
    if !overwrite {
        return Err(Error::invalid(
            "shard output folder",
            format!("{} already holds shards ({} files); pass --overwrite to replace them", out_dir.display(), existing.len()),
        ));
    }
    existing.sort();
    for p in existing {
        std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
    }
    Ok(())
}

/// Writes training shards of `dataset` into `out_dir` (see the module docs). Same options, same bytes.
/// The CPU side (image loading, views, simulation) runs on all cores, frames in parallel; the network
/// input is built on the GPU in order.
pub fn make_training_shards(ctx: &GpuContext, dataset: &Dataset, out_dir: &Path, options: &ShardOptions) -> Result<ShardSummary> {
    options.validate()?;
    let frames = frame_indices(dataset.len(), options);
    if frames.is_empty() {
        return Err(Error::dataset(dataset.root(), "no frames to make shards from"));
    }
    // Read before any work, so that a bad provenance file fails fast. It goes in the index only:
    // the shards' bytes stay independent of where the data lies.
    let provenance = crate::data::provenance::provenance_json(dataset.root())?;
    prepare_out_dir(out_dir, options.overwrite)?;
    let metadata = options.metadata_json(dataset);
    let metadata_text = metadata.to_string();
    let centres = camera_centres(&dataset.poses());
    let workers = std::thread::available_parallelism().map(|p| p.get()).unwrap_or(1).clamp(1, 16);
    let chunk = workers * 4;

    let mut summary = ShardSummary {
        out_dir: out_dir.to_path_buf(),
        shards: Vec::new(),
        frames: frames.len(),
        samples: 0,
        cropped: 0,
        mean_points: 0.0,
        min_points: usize::MAX,
        bytes: 0,
        metadata: metadata.clone(),
    };
    let mut total_points = 0usize;
    let mut buffers = ShardBuffers::default();
    let flush = |buffers: &mut ShardBuffers, summary: &mut ShardSummary| -> Result<()> {
        let name = shard_file_name(summary.shards.len());
        let path = out_dir.join(&name);
        buffers.write(&path, &metadata_text, options.f16)?;
        let bytes = std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?.len();
        summary.shards.push(ShardInfo { file: name, samples: buffers.samples, bytes });
        summary.bytes += bytes;
        *buffers = ShardBuffers::default();
        Ok(())
    };

    for group in frames.chunks(chunk) {
        // CPU: frames of this group in parallel, results in order.
        let mut prepared: Vec<Option<Result<Vec<PreparedSample>>>> = (0..group.len()).map(|_| None).collect();
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..workers.min(group.len()))
                .map(|w| {
                    let centres = &centres;
                    scope.spawn(move || {
                        (w..group.len()).step_by(workers).map(|j| (j, prepare_frame_samples(dataset, group[j], centres, options))).collect::<Vec<_>>()
                    })
                })
                .collect();
            for h in handles {
                for (j, r) in h.join().expect("shard worker panicked") {
                    prepared[j] = Some(r);
                }
            }
        });
        // GPU, in order.
        for samples in prepared {
            for sample in samples.expect("every frame prepared")? {
                let input = network_input_gpu(ctx, &sample, options.avg_depth, options.reproj_avg_px, options.points_max, options.input_fill)?;
                buffers.push(&sample, &input, options.f16);
                summary.samples += 1;
                summary.cropped += usize::from(sample.plan.cropped);
                total_points += sample.observations.len();
                summary.min_points = summary.min_points.min(sample.observations.len());
                if buffers.samples == options.samples_per_shard {
                    flush(&mut buffers, &mut summary)?;
                }
            }
        }
    }
    if buffers.samples > 0 {
        flush(&mut buffers, &mut summary)?;
    }
    summary.mean_points = total_points as f64 / summary.samples as f64;

    let index = serde_json::json!({
        "version": SHARDS_VERSION,
        "metadata": metadata,
        "provenance": provenance,
        "frames": summary.frames,
        "samples": summary.samples,
        "shards": summary.shards.iter().map(|s| serde_json::json!({"file": s.file, "samples": s.samples})).collect::<Vec<_>>(),
    });
    let index_path = out_dir.join(INDEX_FILE);
    let text = serde_json::to_string_pretty(&index).expect("index JSON") + "\n";
    std::fs::write(&index_path, text).map_err(|e| Error::io(&index_path, e))?;
    Ok(summary)
}
