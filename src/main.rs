//! The `codemapping` command line: parses arguments, calls the library, prints. See README.md.

use std::path::PathBuf;
use std::process::ExitCode;

use codemapping::gpu::GpuContext;
use codemapping::net::{Network, Weights};
use codemapping::data::{Dataset, DatasetKind, DatasetOptions, NoiseMode};
use codemapping::{bench, demo as demo_lib, eval as eval_lib, Error, Result};

const USAGE: &str = "\
codemapping: a GPU-first dense mapper for sparse visual SLAM

USAGE:
    codemapping demo [--out DIR] [--frames N] [--stride K] [--voxel M] [--monocular]
                     [--slam-scale S] [--quiet] [--weights FILE] [--refine auto|on|off]
                                              the bundled TUM sample end to end through the
                                              mapper (simulated sparse SLAM on every K-th frame,
                                              prediction, multi-view refinement, TSDF fusion):
                                              depth + uncertainty PNGs, previews, mesh.ply,
                                              mesh.png, metrics.json; --refine auto (default)
                                              skips refinement for weights whose code has no
                                              per-pixel basis (the embedded v2)
    codemapping run --dataset tum|7scenes --path DIR [--slam DIR] [the options of demo]
                                              the same on a dataset; --slam: real SLAM
                                              keyframes (README.md) instead of simulated ones;
                                              --monocular aligns an unknown SLAM scale
                                              (emulated by --slam-scale)
    codemapping eval --dataset tum|7scenes --path DIR [--frames N] [--points N]
                     [--noise paper|none] [--seed S] [--weights FILE] [--json]
                     [--multiview [--stride K] [--iterations I0,I1,I2] [--photometric-step N] [--prior W]
                     [--factors photometric,reprojection,geometric]] [--slam DIR]
                     [--previews DIR]
                                              depth metrics of the classical baselines and of the
                                              network (embedded weights unless --weights); with
                                              --multiview also `full`: every K-th frame a
                                              keyframe, windows optimised on the GPU; with
                                              --slam the keyframes, points, poses and windows
                                              of a SLAM dump (README.md) instead of simulated
                                              ones (--frames then counts keyframes);
                                              --previews: side-by-side PNGs of 4 frames (gray
                                              + points, prediction, uncertainty, ground truth,
                                              error, with colour bars)
    codemapping make-training-data --dataset tum|7scenes --path DIR --out DIR
                     [--samples-per-frame 3] [--points-min 200] [--points-max 1000]
                     [--noise paper|none] [--seed S] [--frames N] [--stride K]
                     [--samples-per-shard 256] [--avg-depth 2.0] [--reproj-avg-px 1.0]
                     [--crop-probability 0.5] [--outliers F] [--f32] [--overwrite]
                                              training shards for weights_tools/train.py;
                                              --outliers: that share of the points gets a
                                              4-20 px reprojection error and the depth error
                                              it implies (gross outliers, as real SLAM has)
    codemapping fuse --dataset tum|7scenes --path DIR --out MESH.ply [--frames N] [--voxel M]
                     [--truncation M] [--max-depth M] [--dump DIR]
                                              the dataset's own sensor depth (256x192) fused
                                              into voxel blocks: timing (JSON) and mesh
    codemapping synth --out DIR [--scenes 10] [--frames-per-scene 20] [--seed S]
                     [--width 320] [--height 240] [--textures DIR]... [--kinect]
                     [--contact-sheet FILE.png] [--overwrite] [--quiet]
                                              procedurally furnished rooms ray-cast on the GPU
                                              along hand-held paths: gray, exact 16-bit depth,
                                              pose per frame (7-Scenes layout, one folder per
                                              scene); --textures: crop surface textures from
                                              real frames (never the evaluation sequence);
                                              --kinect: Kinect-like holes, noise, quantisation
    codemapping info                          adapter, backend, features and limits
    codemapping bench [--json] [--profile] [--weights FILE] [--runs N] [--photometric-step N]
                                              network and window-optimisation timings (medians)

ENVIRONMENT:
    CODEMAPPING_ADAPTER   substring of the adapter name to use (e.g. llvmpipe)
    WGPU_BACKEND          restrict backends (vulkan, metal, dx12, gl)
";

/// Weights used when none are given: architecture v2 trained on 7-Scenes redkitchen, HoloLens office
/// and 50 synthetic scenes (weights_tools/MODEL_CARD.md), f16, 327 KB.
use codemapping::net::EMBEDDED_WEIGHTS_NOTE as DEFAULT_WEIGHTS_NOTE;

/// Minimal flag parser: `--name value` pairs and boolean `--name` switches.
struct Args {
    rest: Vec<String>,
}

impl Args {
    fn flag(&mut self, name: &str) -> bool {
        if let Some(i) = self.rest.iter().position(|a| a == name) {
            self.rest.remove(i);
            return true;
        }
        false
    }
    fn value(&mut self, name: &str) -> Result<Option<String>> {
        let Some(i) = self.rest.iter().position(|a| a == name) else { return Ok(None) };
        if i + 1 >= self.rest.len() {
            return Err(Error::invalid(name, "needs a value"));
        }
        let v = self.rest.remove(i + 1);
        self.rest.remove(i);
        Ok(Some(v))
    }
    fn number<T: std::str::FromStr>(&mut self, name: &str) -> Result<Option<T>> {
        match self.value(name)? {
            None => Ok(None),
            Some(v) => v.parse().map(Some).map_err(|_| Error::invalid(name, format!("'{v}' is not a valid number"))),
        }
    }
    fn finish(self) -> Result<()> {
        if let Some(a) = self.rest.first() {
            return Err(Error::invalid("command line", format!("unexpected argument '{a}'")));
        }
        Ok(())
    }
}

fn main() -> ExitCode {
    let mut argv: Vec<String> = std::env::args().skip(1).collect();
    if argv.is_empty() || argv[0] == "--help" || argv[0] == "-h" || argv[0] == "help" {
        print!("{USAGE}");
        return ExitCode::SUCCESS;
    }
    let command = argv.remove(0);
    let args = Args { rest: argv };
    let result = match command.as_str() {
        "info" => info(args),
        "demo" => demo(args),
        "run" => run(args),
        "fuse" => fuse(args),
        "eval" => eval(args),
        "make-training-data" => make_training_data(args),
        "bench" => bench_cmd(args),
        "synth" => synth(args),
        other => Err(Error::invalid("command", format!("unknown command '{other}'; run `codemapping --help`"))),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn info(args: Args) -> Result<()> {
    args.finish()?;
    let ctx = GpuContext::new()?;
    let i = &ctx.adapter_info;
    println!("adapter:  {}", i.name);
    println!("backend:  {:?}", i.backend);
    println!("type:     {:?}", i.device_type);
    println!("driver:   {} {}", i.driver, i.driver_info);
    if let Some(warning) = ctx.slow_driver_warning() {
        println!("warning:  {warning}");
    }
    println!("features: {:?}", ctx.features);
    let l = &ctx.limits;
    println!("limits:");
    println!("  max_storage_buffer_binding_size: {}", l.max_storage_buffer_binding_size);
    println!("  max_uniform_buffer_binding_size: {}", l.max_uniform_buffer_binding_size);
    println!("  max_uniform_buffers_per_shader_stage: {}", l.max_uniform_buffers_per_shader_stage);
    println!("  max_buffer_size: {}", l.max_buffer_size);
    println!("  max_storage_buffers_per_shader_stage: {}", l.max_storage_buffers_per_shader_stage);
    println!("  max_compute_workgroup_storage_size: {}", l.max_compute_workgroup_storage_size);
    println!("  max_compute_invocations_per_workgroup: {}", l.max_compute_invocations_per_workgroup);
    println!("  max_compute_workgroups_per_dimension: {}", l.max_compute_workgroups_per_dimension);
    Ok(())
}

/// The GPU context of every command but `info`, with a warning on stderr when the driver is a
/// known slow one.
fn gpu_context() -> Result<GpuContext> {
    let ctx = GpuContext::new()?;
    if let Some(warning) = ctx.slow_driver_warning() {
        eprintln!("warning: {warning}");
    }
    Ok(ctx)
}

/// The required `--dataset tum|7scenes` and `--path DIR` of the dataset commands.
fn dataset_args(args: &mut Args) -> Result<(DatasetKind, PathBuf)> {
    let kind = DatasetKind::parse(&args.value("--dataset")?.ok_or_else(|| Error::invalid("--dataset", "is required (tum or 7scenes)"))?)?;
    let path = PathBuf::from(args.value("--path")?.ok_or_else(|| Error::invalid("--path", "is required"))?);
    Ok((kind, path))
}

fn load_weights(path: Option<String>) -> Result<Weights> {
    match path {
        Some(p) => Weights::load(&PathBuf::from(p)),
        None => codemapping::net::embedded_weights(),
    }
}

/// `--photometric-step N` of `bench` and `eval`: level-0 photometric residuals every N pixels.
fn photometric_step_arg(args: &mut Args) -> Result<Option<u32>> {
    let step: Option<u32> = args.number("--photometric-step")?;
    if let Some(s) = step.filter(|s| !(1..=16).contains(s)) {
        return Err(Error::invalid("--photometric-step", format!("{s}: expected 1 (every level-0 pixel) to 16")));
    }
    Ok(step)
}

fn bench_cmd(mut args: Args) -> Result<()> {
    let json = args.flag("--json");
    let profile = args.flag("--profile");
    let weights_path = args.value("--weights")?;
    let runs: usize = args.number("--runs")?.unwrap_or(20);
    let photometric_step = photometric_step_arg(&mut args)?.unwrap_or(1);
    args.finish()?;
    if runs == 0 {
        return Err(Error::invalid("--runs", "must be at least 1"));
    }
    let ctx = gpu_context()?;
    let weights = load_weights(weights_path)?;
    let net = Network::new(&ctx, &weights)?;
    let t = bench::time_network(&ctx, &net, 3, runs)?;
    let profile_rows = if profile { bench::profile_network(&ctx, &net)? } else { None };
    // DeepFactors' iteration counts, 15/8/4 coarse to fine (here fine to coarse).
    let window_iterations = [4, 8, 15];
    let optimise_ms = bench::time_window(&ctx, &net, &window_iterations, photometric_step, 1, runs.min(5))?;
    let window_ms = bench::time_window_from_scratch(&ctx, &net, &window_iterations, photometric_step, 1, runs.min(5))?;
    let tsdf_ms = bench::time_tsdf_integrate(&ctx, 2, runs)?;
    let tsdf_blocks_ms = bench::time_tsdf_blocks_integrate(&ctx, 2, runs)?;
    // One iteration per level: the profile's composition per iteration, within the query limit.
    let window_profile = if profile { bench::profile_window(&ctx, &net, &[1, 1, 1], photometric_step)? } else { None };
    if json {
        let mut obj = serde_json::json!({
            "adapter": t.adapter,
            "forward_ms": t.forward_ms,
            "jacobian_ms": t.jacobian_ms,
            "optimise_ms": optimise_ms,
            "window_ms": window_ms,
            "tsdf_integrate_ms": tsdf_ms,
            "tsdf_voxels": bench::TSDF_BENCH_DIMS,
            "tsdf_blocks_integrate_ms": tsdf_blocks_ms,
            "optimise_iterations": window_iterations,
            "photometric_step": photometric_step,
            "runs": runs,
            "input": format!("{}x{}", net.arch.input_width, net.arch.input_height),
            "gflop_forward": net.arch.flops() as f64 / 1e9,
        });
        if let Some(rows) = &profile_rows {
            obj["profile_ms"] = rows.iter().map(|(k, ms)| serde_json::json!([k, ms])).collect();
        }
        if let Some(rows) = &window_profile {
            obj["optimise_profile_ms"] = rows.iter().map(|(k, ms)| serde_json::json!([k, ms])).collect();
        }
        println!("{obj}");
    } else {
        println!("adapter:     {}", t.adapter);
        println!("forward:     {:.2} ms (median of {runs}; {:.2} GFLOP)", t.forward_ms, net.arch.flops() as f64 / 1e9);
        println!("jacobian:    {:.2} ms (median of {runs}; {} code tangents)", t.jacobian_ms, net.code_size());
        println!(
            "optimise:    {optimise_ms:.1} ms (median of {}; 4-keyframe window, 6 pairs, photometric (level-0 step {photometric_step}) + geometric, {window_iterations:?} iterations at levels 0/1/2)",
            runs.min(5)
        );
        println!("window:      {window_ms:.1} ms (median of {}; 4 predictions with Jacobians and pyramids + the optimisation)", runs.min(5));
        println!("tsdf:        {tsdf_ms:.1} ms (median of {runs}; one 256x192 depth map into {:?} voxels at 2 cm)", bench::TSDF_BENCH_DIMS);
        println!("tsdf blocks: {tsdf_blocks_ms:.1} ms (median of {runs}; the same map into voxel blocks, host block search included)");
        match profile_rows {
            Some(rows) => {
                println!("per-kernel GPU time of one forward + Jacobian (timestamp queries):");
                let total: f64 = rows.iter().map(|r| r.1).sum();
                for (k, ms) in &rows {
                    println!("  {ms:8.3} ms  {k}");
                }
                println!("  {total:8.3} ms  total");
            }
            None if profile => println!("(this adapter has no timestamp queries: no per-kernel profile)"),
            None => {}
        }
        if let Some(rows) = window_profile {
            println!("GPU time per kernel family of one window optimisation with 1 iteration per level:");
            for (k, ms) in &rows {
                println!("  {ms:9.2} ms  {k}");
            }
        }
    }
    Ok(())
}

fn demo(args: Args) -> Result<()> {
    run_cmd(args, true)
}

fn run(args: Args) -> Result<()> {
    run_cmd(args, false)
}

/// `demo` (the bundled sample) and `run` (a dataset): the same pipeline.
fn run_cmd(mut args: Args, demo: bool) -> Result<()> {
    let (kind, path) = if demo {
        (DatasetKind::Tum, demo_lib::bundled_sample())
    } else {
        dataset_args(&mut args)?
    };
    let default_out = if demo { "codemapping-demo" } else { "codemapping-run" };
    let out = PathBuf::from(args.value("--out")?.unwrap_or_else(|| default_out.into()));
    let defaults = demo_lib::DemoOptions::default();
    let options = demo_lib::DemoOptions {
        frames: args.number("--frames")?,
        stride: args.number("--stride")?.unwrap_or(defaults.stride),
        voxel_size: args.number("--voxel")?.unwrap_or(defaults.voxel_size),
        progress: !args.flag("--quiet"),
        monocular: args.flag("--monocular"),
        slam_scale: args.number("--slam-scale")?.unwrap_or(defaults.slam_scale),
        slam: args.value("--slam")?.map(PathBuf::from),
        refinement: match args.value("--refine")? {
            Some(r) => codemapping::mapper::Refinement::parse(&r)?,
            None => defaults.refinement,
        },
    };
    let weights_path = args.value("--weights")?;
    args.finish()?;
    let note = match &weights_path {
        Some(p) => format!("weights file {p}"),
        None => DEFAULT_WEIGHTS_NOTE.to_string(),
    };
    let ctx = gpu_context()?;
    let weights = load_weights(weights_path)?;
    let net = Network::new(&ctx, &weights)?;
    let t0 = std::time::Instant::now();
    let summary = demo_lib::run_sequence(&ctx, &net, &weights, &note, kind, &path, &out, &options)?;
    let what = if demo { "the bundled TUM fr1/rpy sample".to_string() } else { path.display().to_string() };
    println!("codemapping {}: {} keyframes of {what} on {}", if demo { "demo" } else { "run" }, summary.keyframes, ctx.describe());
    println!("weights: {note}");
    println!("refinement: {}", summary.metrics["mapper"]["refinement"].as_str().unwrap_or("?"));
    let m = &summary.metrics["methods"];
    for name in ["interp", "single_view", "full"] {
        let x = &m[name];
        println!("  {name:12} MAE {:.4} m  RMSE {:.4} m  delta1 {:.3}  coverage {:.3}", x["mae"].as_f64().unwrap_or(f64::NAN), x["rmse"].as_f64().unwrap_or(f64::NAN), x["delta1"].as_f64().unwrap_or(f64::NAN), x["coverage"].as_f64().unwrap_or(f64::NAN));
    }
    let mesh = &summary.metrics["mesh"];
    println!("  mesh: {} vertices, {} triangles ({:.3} m voxels)", mesh["vertices"], mesh["triangles"], mesh["voxel_size_m"].as_f64().unwrap_or(f64::NAN));
    println!("wrote {0}/depth, {0}/uncertainty, {0}/preview, {0}/mesh.ply, {0}/mesh.png, {0}/metrics.json in {1:.1} s", out.display(), t0.elapsed().as_secs_f64());
    Ok(())
}

/// `fuse`: the dataset's sensor depth (256x192, its poses) into voxel blocks: timing and mesh, the
/// input of the Open3D comparison (benches/open3d_tsdf.py).
fn fuse(mut args: Args) -> Result<()> {
    use codemapping::data::resize::to_network_resolution;
    use codemapping::fusion::{write_ply, BlockConfig, BlockVolume, Sign, extract_mesh};
    let (kind, path) = dataset_args(&mut args)?;
    let out = PathBuf::from(args.value("--out")?.ok_or_else(|| Error::invalid("--out", "is required (a .ply path)"))?);
    let frames: Option<usize> = args.number("--frames")?;
    let voxel: f32 = args.number("--voxel")?.unwrap_or(0.02);
    let trunc: f32 = args.number("--truncation")?.unwrap_or(4.0 * voxel);
    let max_depth: f32 = args.number("--max-depth")?.unwrap_or(4.0);
    let dump: Option<PathBuf> = args.value("--dump")?.map(PathBuf::from);
    args.finish()?;
    let dataset = Dataset::open(kind, &path, &DatasetOptions::default())?;
    let mut dumped = Vec::new();
    if let Some(d) = &dump {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    let n = frames.unwrap_or(dataset.len()).min(dataset.len());
    let ctx = gpu_context()?;
    let mut volume = BlockVolume::new(&ctx, BlockConfig { voxel_size: voxel, truncation: trunc, max_blocks: 32768 })?;
    let mut ms = Vec::with_capacity(n);
    for i in 0..n {
        let f = to_network_resolution(&dataset.frame(i)?)?;
        let depth: Vec<f32> = f.depth.data.iter().map(|&d| if d > 0.0 && d <= max_depth { d } else { 0.0 }).collect();
        let shape = codemapping::gpu::Shape::new(1, 1, f.depth.height, f.depth.width);
        let (t, gray) = (codemapping::gpu::Tensor::upload(&ctx, shape, &depth)?, codemapping::gpu::Tensor::upload(&ctx, shape, &f.gray.data)?);
        if let Some(d) = &dump {
            // The exact input, for another fusion implementation (16-bit PNG, metres = value / 5000).
            let file = d.join(format!("{i:06}.png"));
            let img = codemapping::keyframe::DepthImage { width: f.depth.width, height: f.depth.height, data: depth.clone() };
            codemapping::data::image_io::save_depth_png(&file, &img, 5000.0)?;
            let k = f.intrinsics;
            dumped.push(serde_json::json!({"depth": file, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height, "t_wc": f.pose.to_row_major()}));
        }
        ctx.wait()?;
        let t0 = std::time::Instant::now();
        let mut rec = ctx.recorder("fuse");
        volume.record_integrate(&ctx, &mut rec, &t, &depth, None, &gray, &f.intrinsics, &f.pose, Sign::Add)?;
        rec.submit();
        ctx.wait()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let t0 = std::time::Instant::now();
    let mesh = extract_mesh(&volume.download(&ctx)?, 0.5);
    let mesh_ms = t0.elapsed().as_secs_f64() * 1e3;
    write_ply(&mesh, &out)?;
    if let Some(d) = &dump {
        let text = serde_json::to_string_pretty(&dumped).expect("JSON");
        std::fs::write(d.join("frames.json"), text).map_err(|e| Error::io(d.join("frames.json"), e))?;
    }
    println!(
        "{}",
        serde_json::json!({"frames": n, "voxel_m": voxel, "truncation_m": trunc, "integrate_ms_median": bench::median(&ms),
            "blocks": volume.allocated(), "mesh_ms": mesh_ms, "vertices": mesh.positions.len(), "triangles": mesh.triangles.len(), "mesh": out})
    );
    Ok(())
}

fn eval(mut args: Args) -> Result<()> {
    let (kind, path) = dataset_args(&mut args)?;
    let frames: Option<usize> = args.number("--frames")?;
    let points: usize = args.number("--points")?.unwrap_or(1000);
    let noise = match args.value("--noise")? {
        Some(n) => NoiseMode::parse(&n)?,
        None => NoiseMode::Paper,
    };
    let seed: u64 = args.number("--seed")?.unwrap_or(0);
    let weights_path = args.value("--weights")?;
    let json = args.flag("--json");
    let multiview = args.flag("--multiview");
    let stride: Option<usize> = args.number("--stride")?;
    let iterations: Option<Vec<u32>> = match args.value("--iterations")? {
        None => None,
        Some(list) => Some(
            list.split(',')
                .map(|v| v.trim().parse::<u32>().map_err(|_| Error::invalid("--iterations", format!("'{list}' is not a comma-separated list of counts"))))
                .collect::<Result<_>>()?,
        ),
    };
    let slam: Option<PathBuf> = args.value("--slam")?.map(PathBuf::from);
    let factors: Option<String> = args.value("--factors")?;
    let photometric_step = photometric_step_arg(&mut args)?;
    let prior: Option<f32> = args.number("--prior")?;
    if let Some(p) = prior.filter(|p| !(p.is_finite() && *p > 0.0)) {
        return Err(Error::invalid("--prior", format!("{p}: the zero-code prior's weight must be a positive number")));
    }
    let previews: Option<PathBuf> = args.value("--previews")?.map(PathBuf::from);
    args.finish()?;
    if points == 0 {
        return Err(Error::invalid("--points", "must be at least 1"));
    }
    let dataset = Dataset::open(kind, &path, &DatasetOptions::default())?;
    let ctx = gpu_context()?;
    let net = Network::new(&ctx, &load_weights(weights_path.clone())?)?;
    let d = eval_lib::multiview::MultiviewOptions::default();
    let mut mv = eval_lib::multiview::MultiviewOptions {
        sim: codemapping::data::SimConfig { max_points: points, noise, seed, ..Default::default() },
        stride: stride.unwrap_or(d.stride),
        frames,
        iterations: iterations.unwrap_or(d.iterations.clone()),
        ..d
    };
    if let Some(step) = photometric_step {
        mv.gauss_newton.photometric_step = step;
    }
    if let Some(p) = prior {
        mv.gauss_newton.prior = p;
    }
    if let Some(list) = &factors {
        // The per-factor ablation: the factors not listed get weight 0 (geometric: not built).
        let names: Vec<&str> = list.split(',').map(str::trim).collect();
        if let Some(bad) = names.iter().find(|n| !["photometric", "reprojection", "geometric"].contains(n)) {
            return Err(Error::invalid("--factors", format!("unknown factor '{bad}' (photometric, reprojection, geometric)")));
        }
        let gn = &mut mv.gauss_newton;
        if !names.contains(&"photometric") {
            gn.photometric_weight = 0.0;
        }
        if !names.contains(&"reprojection") {
            gn.reprojection_weight = 0.0;
        }
        if !names.contains(&"geometric") {
            gn.geometric_step = None;
        }
    }
    if let Some(dir) = &previews {
        let written = eval_lib::network::write_previews(&ctx, &net, &dataset, frames, &mv.sim, dir, 4)?;
        eprintln!("previews: {}", written.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "));
    }
    let report = match &slam {
        Some(dir) => {
            // Real SLAM keyframes: --frames limits the keyframes; --points, --noise, --seed and
            // --stride do not apply.
            let dump = codemapping::data::slam::read_slam_dump(dir)?;
            eval_lib::slam::evaluate_slam(&ctx, &net, &dataset, &dump, frames, multiview.then_some(&mv))?
        }
        None => {
            let mut report = eval_lib::evaluate_baselines(&dataset, frames, points, noise, seed)?;
            let (single, neutral) = eval_lib::network::evaluate_network(&ctx, &net, &dataset, frames, points, noise, seed)?;
            report.set_method("single_view", single);
            report.set_method("no_rep_error", neutral);
            if multiview {
                let (full, keyframes_single) = eval_lib::multiview::evaluate_multiview(&ctx, &net, &dataset, &mv)?;
                report.set_method("full", full);
                // The zero-code prediction on the same keyframes, for a like-for-like comparison.
                report.set_method("single_view_keyframes", keyframes_single);
            }
            report
        }
    };
    let mut obj = report.to_json();
    obj["weights"] = serde_json::Value::String(weights_path.unwrap_or_else(|| DEFAULT_WEIGHTS_NOTE.to_string()));
    if multiview {
        obj["factors"] = serde_json::Value::String(factors.unwrap_or_else(|| "photometric,reprojection,geometric".into()));
        obj["iterations"] = serde_json::json!(mv.iterations);
        obj["photometric_step"] = serde_json::json!(mv.gauss_newton.photometric_step);
        obj["prior"] = serde_json::json!(mv.gauss_newton.prior);
    }
    if json {
        println!("{obj}");
    } else {
        print!("{}", eval_table(&obj));
    }
    Ok(())
}

/// The text output of `eval`: one line per method, with the MAE of each pixel class
/// (eval::classes) beside the overall metrics.
fn eval_table(report: &serde_json::Value) -> String {
    use codemapping::eval::PixelClass;
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let mut out = format!(
        "{} {}: {} frames, {} points ({}, {:.0} per frame), weights {}\n",
        report["dataset"].as_str().unwrap_or("?"),
        report["sequence"].as_str().unwrap_or("?"),
        report["frames"],
        report["points"],
        report["noise"].as_str().unwrap_or("?"),
        num(&report["mean_points"]),
        report["weights"].as_str().unwrap_or("?"),
    );
    out += &format!("{:22} {:>8} {:>8} {:>7} {:>8}", "method", "MAE m", "RMSE m", "delta1", "coverage");
    for class in PixelClass::ALL {
        out += &format!(" {:>13}", class.name());
    }
    out += "\n";
    let Some(methods) = report["methods"].as_object() else { return out };
    let interp_mae = num(&report["methods"]["interp"]["mae"]);
    for (name, m) in methods {
        out += &format!("{name:22} {:8.4} {:8.4} {:7.3} {:8.3}", num(&m["mae"]), num(&m["rmse"]), num(&m["delta1"]), num(&m["coverage"]));
        for class in PixelClass::ALL {
            out += &format!(" {:13.4}", num(&m["classes"][class.name()]["mae"]));
        }
        out += &format!("  ({:.3}x interp)\n", num(&m["mae"]) / interp_mae);
    }
    if let Some(interp) = report["methods"]["interp"]["classes"].as_object() {
        let total: f64 = interp.values().map(|c| num(&c["pixels"])).sum();
        out += &format!("{:22} {:>8} {:>8} {:>7} {:>8}", "pixels (share)", "", "", "", "");
        for class in PixelClass::ALL {
            out += &format!(" {:>13}", format!("{:.1}%", 100.0 * num(&interp[class.name()]["pixels"]) / total));
        }
        out += "\n";
    }
    out
}

fn make_training_data(mut args: Args) -> Result<()> {
    use codemapping::data::shards::{make_training_shards, ShardOptions};
    let (kind, path) = dataset_args(&mut args)?;
    let out = PathBuf::from(args.value("--out")?.ok_or_else(|| Error::invalid("--out", "is required"))?);
    let d = ShardOptions::default();
    let options = ShardOptions {
        samples_per_frame: args.number("--samples-per-frame")?.unwrap_or(d.samples_per_frame),
        points_min: args.number("--points-min")?.unwrap_or(d.points_min),
        points_max: args.number("--points-max")?.unwrap_or(d.points_max),
        noise: match args.value("--noise")? {
            Some(n) => NoiseMode::parse(&n)?,
            None => d.noise,
        },
        seed: args.number("--seed")?.unwrap_or(d.seed),
        frames: args.number("--frames")?,
        stride: args.number("--stride")?.unwrap_or(d.stride),
        samples_per_shard: args.number("--samples-per-shard")?.unwrap_or(d.samples_per_shard),
        avg_depth: args.number("--avg-depth")?.unwrap_or(d.avg_depth),
        reproj_avg_px: args.number("--reproj-avg-px")?.unwrap_or(d.reproj_avg_px),
        crop_probability: args.number("--crop-probability")?.unwrap_or(d.crop_probability),
        outlier_fraction: args.number("--outliers")?.unwrap_or(d.outlier_fraction),
        f16: !args.flag("--f32"),
        overwrite: args.flag("--overwrite"),
        ..d
    };
    args.finish()?;
    let dataset = Dataset::open(kind, &path, &DatasetOptions::default())?;
    let ctx = gpu_context()?;
    let t = std::time::Instant::now();
    let mut report = make_training_shards(&ctx, &dataset, &out, &options)?.to_json();
    report["seconds"] = t.elapsed().as_secs_f64().into();
    println!("{}", serde_json::to_string_pretty(&report).expect("JSON"));
    Ok(())
}

fn synth(mut args: Args) -> Result<()> {
    use codemapping::synth::{generate, write_contact_sheet, SynthOptions};
    let out = PathBuf::from(args.value("--out")?.ok_or_else(|| Error::invalid("--out", "is required"))?);
    let d = SynthOptions::default();
    let mut texture_folders = Vec::new();
    while let Some(t) = args.value("--textures")? {
        texture_folders.push(PathBuf::from(t));
    }
    let options = SynthOptions {
        scenes: args.number("--scenes")?.unwrap_or(d.scenes),
        frames_per_scene: args.number("--frames-per-scene")?.unwrap_or(d.frames_per_scene),
        seed: args.number("--seed")?.unwrap_or(d.seed),
        width: args.number("--width")?.unwrap_or(d.width),
        height: args.number("--height")?.unwrap_or(d.height),
        texture_folders,
        kinect: args.flag("--kinect"),
        overwrite: args.flag("--overwrite"),
    };
    let sheet: Option<PathBuf> = args.value("--contact-sheet")?.map(PathBuf::from);
    let quiet = args.flag("--quiet");
    args.finish()?;
    options.validate()?;
    let ctx = gpu_context()?;
    let t0 = std::time::Instant::now();
    let report = generate(&ctx, &out, &options, |done, total| {
        if !quiet && (done % 10 == 0 || done == total) {
            eprint!("\rsynth: {done}/{total} frames, {:.0} s ", t0.elapsed().as_secs_f64());
            if done == total {
                eprintln!();
            }
        }
    })?;
    if let Some(sheet) = sheet {
        write_contact_sheet(&out, options.scenes, 4, 2, &sheet)?;
    }
    println!("{}", serde_json::to_string_pretty(&report.to_json()).expect("JSON"));
    Ok(())
}
