//! The `codemapping` command line: parses arguments (clap), calls the library, prints. See README.md.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, ValueEnum};

mod cli;

use cli::{BenchArgs, Cli, Command, DatasetArgs, EvalArgs, Factor, FuseArgs, MapperRunArgs, ShardArgs, SynthArgs, WarmupArgs};

use codemapping::data::shards::ShardOptions;
use codemapping::data::{Dataset, DatasetKind, DatasetOptions, NoiseMode};
use codemapping::gpu::GpuContext;
use codemapping::keyframe::fill::InputFill;
use codemapping::net::{Network, Weights};
use codemapping::optim::gauss_newton::{GaussNewtonOptions, DEFAULT_STOP_TOLERANCE};
use codemapping::synth::SynthOptions;
use codemapping::{bench, demo as demo_lib, eval as eval_lib, Error, Result};

// What the reports name as the weights when none are given (weights_tools/MODEL_CARD.md).
use codemapping::net::EMBEDDED_WEIGHTS_NOTE as DEFAULT_WEIGHTS_NOTE;

fn main() -> ExitCode {
    restore_default_sigpipe();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            use clap::error::ErrorKind;
            // Help and version go to stdout with success; usage errors exit 1 like every other error.
            let shown = matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand);
            let _ = e.print();
            return if shown { ExitCode::SUCCESS } else { ExitCode::FAILURE };
        }
    };
    let result = match cli.command {
        Command::Info => info(),
        Command::Demo(options) => run_cmd(None, options),
        Command::Run { dataset, options } => run_cmd(Some(dataset), options),
        Command::Fuse(args) => fuse(args),
        Command::Eval(args) => eval(args),
        Command::MakeTrainingData(args) => make_training_data(args),
        Command::Bench(args) => bench_cmd(args),
        Command::Synth(args) => synth(args),
        Command::Warmup(args) => warmup(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn info() -> Result<()> {
    let ctx = GpuContext::new()?;
    let i = &ctx.adapter_info;
    println!("adapter:  {}", i.name);
    println!("backend:  {:?}", i.backend);
    println!("type:     {:?}", i.device_type);
    println!("driver:   {} {}", i.driver, i.driver_info);
    println!("host cpu: {}", codemapping::gpu::context::host_cpu().describe());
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

fn load_weights(path: Option<&PathBuf>) -> Result<Weights> {
    match path {
        Some(p) => Weights::load(p),
        None => codemapping::net::embedded_weights(),
    }
}

/// `--photometric-step N` of `bench` and `eval`: level-0 photometric residuals every N pixels.
fn check_photometric_step(step: u32) -> Result<u32> {
    if !(1..=16).contains(&step) {
        return Err(Error::invalid("--photometric-step", format!("{step}: expected 1 (every level-0 pixel) to 16")));
    }
    Ok(step)
}

/// An optional option that must be a finite number > 0 (`what` names it in the error).
fn check_positive(flag: &str, value: Option<f32>, what: &str) -> Result<()> {
    match value {
        Some(v) if !(v.is_finite() && v > 0.0) => Err(Error::invalid(flag, format!("{v}: {what} must be a positive number"))),
        _ => Ok(()),
    }
}

fn bench_cmd(args: BenchArgs) -> Result<()> {
    let BenchArgs { json, profile, weights: weights_path, runs, photometric_step, iterations } = args;
    let photometric_step = check_photometric_step(photometric_step)?;
    if runs == 0 {
        return Err(Error::invalid("--runs", "must be at least 1"));
    }
    let ctx = gpu_context()?;
    let weights = load_weights(weights_path.as_ref())?;
    let net = Network::new(&ctx, &weights)?;
    let window_iterations = iterations.unwrap_or(codemapping::optim::window::WINDOW_ITERATIONS.to_vec());
    let t = bench::time_network(&ctx, &net, &window_iterations, 3, runs)?;
    let profile_rows = if profile { bench::profile_network(&ctx, &net)? } else { None };
    let setting = bench::WindowSetting { photometric_step, stop_tolerance: Some(DEFAULT_STOP_TOLERANCE) };
    let every_iteration = bench::WindowSetting { stop_tolerance: None, ..setting };
    let optimise_ms = bench::time_window(&ctx, &net, &window_iterations, setting, 1, runs.min(5))?;
    let optimise_all_ms = bench::time_window(&ctx, &net, &window_iterations, every_iteration, 1, runs.min(5))?;
    let window_ms = bench::time_window_from_scratch(&ctx, &net, &window_iterations, setting, 1, runs.min(5))?;
    let levels = bench::time_window_levels(&ctx, &net, &window_iterations, setting, 1, runs.min(5))?;
    let keyframe_ms = bench::time_keyframe(&ctx, &net, true, &window_iterations, 2, runs)?;
    let keyframe_fusion_ms = bench::time_keyframe(&ctx, &net, false, &window_iterations, 2, runs)?;
    // The mapper's default: the image and its mirror image through the network.
    let mut flip_net = Network::new(&ctx, &weights)?;
    flip_net.flip_average = true;
    let keyframe_flip_ms = bench::time_keyframe(&ctx, &flip_net, true, &window_iterations, 2, runs)?;
    let keyframe_fusion_flip_ms = bench::time_keyframe(&ctx, &flip_net, false, &window_iterations, 2, runs)?;
    let tsdf_ms = bench::time_tsdf_integrate(&ctx, 2, runs)?;
    let tsdf_blocks_ms = bench::time_tsdf_blocks_integrate(&ctx, 2, runs)?;
    let fill_linear_ms = bench::time_input_fill(InputFill::Linear, runs)?;
    let fill_edge_aware_ms = bench::time_input_fill(InputFill::EdgeAware, runs)?;
    // One iteration per level: the profile's composition per iteration, within the query limit.
    let window_profile = if profile { bench::profile_window(&ctx, &net, &[1, 1, 1], every_iteration)? } else { None };
    let keyframe_profile = if profile { bench::profile_keyframe(&ctx, &net)? } else { None };
    let host = codemapping::gpu::context::host_cpu();
    if json {
        let mut obj = serde_json::json!({
            "adapter": t.adapter,
            "host_cpu": host.describe(),
            "host_avx512": host.avx512,
            "forward_ms": t.forward_ms,
            "jacobian_ms": t.jacobian_ms,
            "jacobian_window_ms": t.jacobian_window_ms,
            "optimise_ms": optimise_ms,
            "optimise_every_iteration_ms": optimise_all_ms,
            "stop_tolerance": DEFAULT_STOP_TOLERANCE,
            "window_ms": window_ms,
            "keyframe_ms": keyframe_ms,
            "keyframe_fusion_only_ms": keyframe_fusion_ms,
            "keyframe_flip_average_ms": keyframe_flip_ms,
            "keyframe_fusion_only_flip_average_ms": keyframe_fusion_flip_ms,
            "tsdf_integrate_ms": tsdf_ms,
            "tsdf_voxels": bench::TSDF_BENCH_DIMS,
            "tsdf_blocks_integrate_ms": tsdf_blocks_ms,
            "input_fill_linear_ms": fill_linear_ms,
            "input_fill_edge_aware_ms": fill_edge_aware_ms,
            "optimise_iterations": window_iterations,
            "optimise_levels": serde_json::to_value(&levels).expect("numbers serialise"),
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
        println!("host cpu:    {}", host.describe());
        println!("forward:     {:.2} ms (median of {runs}; {:.2} GFLOP)", t.forward_ms, net.arch.flops() as f64 / 1e9);
        println!("jacobian:    {:.2} ms (median of {runs}; {} code tangents, dense at every level)", t.jacobian_ms, net.code_size());
        println!(
            "  for the window: {:.2} ms (deferred at levels {:?}, which get no iterations: a code is decoded there by a 1-tangent JVP)",
            t.jacobian_window_ms,
            net.deferrable_levels().into_iter().filter(|&l| window_iterations.get(l) == Some(&0)).collect::<Vec<_>>()
        );
        println!(
            "optimise:    {optimise_ms:.1} ms (median of {}; 4-keyframe window, 6 pairs, photometric (level-0 step {photometric_step}) + geometric, at most {window_iterations:?} iterations at levels 0/1/2, stopping below a {DEFAULT_STOP_TOLERANCE:e} relative cost change)",
            runs.min(5)
        );
        println!("  every iteration: {optimise_all_ms:.1} ms (no stop rule)");
        for l in &levels {
            if l.iterations == 0 {
                println!("  level {}:   no iterations: no system built", l.level);
                continue;
            }
            println!(
                "  level {}:   {:.1} ms, {} of {} systems built ({} steps kept, {} undone), {} dispatches recorded; cost {:.6e} -> {:.6e}",
                l.level,
                l.ms,
                l.systems,
                l.iterations + 1,
                l.accepted.saturating_sub(1),
                l.rejected,
                l.dispatches,
                l.cost_first,
                l.cost_final
            );
        }
        println!("window:      {window_ms:.1} ms (median of {}; 4 inputs, predictions with Jacobians and pyramids + the optimisation)", runs.min(5));
        println!("keyframe:    {keyframe_ms:.1} ms (median of {runs}; input, prediction, Jacobian, pyramid and depth: a refining mapper's keyframe)");
        println!("  no refinement: {keyframe_fusion_ms:.1} ms (input, zero-code prediction and depth: what the mapper does when it does not refine)");
        println!("  with the flip average (the mapper's default): {keyframe_flip_ms:.1} ms refining, {keyframe_fusion_flip_ms:.1} ms not");
        println!("tsdf:        {tsdf_ms:.1} ms (median of {runs}; one 256x192 depth map into {:?} voxels at 2 cm)", bench::TSDF_BENCH_DIMS);
        println!("tsdf blocks: {tsdf_blocks_ms:.1} ms (median of {runs}; the same map into voxel blocks, blocks found on the GPU)");
        println!("input fill:  linear {fill_linear_ms:.2} ms, edge-aware {fill_edge_aware_ms:.2} ms (median of {runs}; host, 1000 points at 256x192 across depth steps)");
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
        if let Some(p) = keyframe_profile {
            let total: f64 = p.kernels.iter().map(|r| r.1).sum();
            println!(
                "one refining keyframe: {:.1} ms recording (host), {:.1} ms from submit to done, of which {total:.1} ms in {} kernels:",
                p.record_ms,
                p.submit_to_done_ms,
                p.kernels.len()
            );
            for (k, ms) in &p.kernels {
                println!("  {ms:8.3} ms  {k}");
            }
        }
    }
    Ok(())
}

fn warmup(args: WarmupArgs) -> Result<()> {
    use codemapping::fusion::{BlockConfig, VolumeConfig};
    use codemapping::mapper::MapperOptions;
    let WarmupArgs { weights: weights_path, threads, voxel } = args;
    if threads == Some(0) {
        return Err(Error::invalid("--threads", "must be at least 1"));
    }
    let threads = threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let blocks = BlockConfig { voxel_size: voxel, truncation: 4.0 * voxel, max_blocks: demo_lib::DEMO_MAX_BLOCKS };
    blocks.validate()?;
    let t0 = std::time::Instant::now();
    let ctx = gpu_context()?;
    let weights = load_weights(weights_path.as_ref())?;
    bench::record_kernel_set(&ctx, &weights, MapperOptions::new(VolumeConfig::Blocks(blocks)).max_fusion_depth, blocks)?;
    let kernels = ctx.pipelines.sources();
    drop(ctx);
    eprintln!("compiling {} kernels on {threads} threads ({})", kernels.len(), shader_cache_note());
    // Progress only on a terminal, like the other commands' progress bars.
    let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
    codemapping::gpu::warmup::compile_in_parallel(&kernels, threads, &|done, total| {
        if terminal {
            eprint!("\r{done} / {total}");
        }
    })?;
    if terminal {
        eprintln!();
    }
    println!("warmup: {} kernels compiled in {:.1} s", kernels.len(), t0.elapsed().as_secs_f64());
    Ok(())
}

/// Where Mesa keeps what `warmup` compiles.
fn shader_cache_note() -> String {
    if std::env::var("MESA_SHADER_CACHE_DISABLE").is_ok_and(|v| v == "true" || v == "1") {
        return "MESA_SHADER_CACHE_DISABLE is set: Mesa keeps nothing, so this only costs time".to_string();
    }
    match std::env::var("MESA_SHADER_CACHE_DIR") {
        Ok(dir) => format!("Mesa's shader cache: {dir}"),
        Err(_) => "Mesa's shader cache: ~/.cache/mesa_shader_cache_db unless MESA_SHADER_CACHE_DIR is set".to_string(),
    }
}

/// `demo` (the bundled sample) and `run` (a dataset): the same pipeline.
fn run_cmd(dataset: Option<DatasetArgs>, args: MapperRunArgs) -> Result<()> {
    let demo = dataset.is_none();
    let (kind, path) = match &dataset {
        None => (DatasetKind::Tum, demo_lib::bundled_sample()),
        Some(d) => (d.kind(), d.path.clone()),
    };
    let out = args.out.unwrap_or_else(|| PathBuf::from(if demo { "codemapping-demo" } else { "codemapping-run" }));
    let options = demo_lib::DemoOptions {
        frames: args.frames,
        stride: args.stride,
        voxel_size: args.voxel,
        progress: !args.quiet,
        monocular: args.monocular,
        slam_scale: args.slam_scale,
        slam: args.slam,
        refinement: args.refine.into(),
    };
    let weights_path = args.weights;
    let note = match &weights_path {
        Some(p) => format!("weights file {}", p.display()),
        None => DEFAULT_WEIGHTS_NOTE.to_string(),
    };
    let ctx = gpu_context()?;
    let weights = load_weights(weights_path.as_ref())?;
    let mut net = Network::new(&ctx, &weights)?;
    net.flip_average = !args.no_flip_average;
    let t0 = std::time::Instant::now();
    let summary = demo_lib::run_sequence(&ctx, &net, &weights, &note, kind, &path, &out, &options)?;
    let what = if demo { "the bundled TUM fr1/rpy sample".to_string() } else { path.display().to_string() };
    println!("codemapping {}: {} keyframes of {what} on {}", if demo { "demo" } else { "run" }, summary.keyframes, ctx.describe());
    println!("weights: {note}");
    println!("refinement: {}", summary.metrics["mapper"]["refinement"].as_str().unwrap_or("?"));
    let m = &summary.metrics["methods"];
    for name in ["interp", "single_view", "full"] {
        let x = &m[name];
        println!(
            "  {name:12} MAE {:.4} m  RMSE {:.4} m  delta1 {:.3}  coverage {:.3}",
            x["mae"].as_f64().unwrap_or(f64::NAN),
            x["rmse"].as_f64().unwrap_or(f64::NAN),
            x["delta1"].as_f64().unwrap_or(f64::NAN),
            x["coverage"].as_f64().unwrap_or(f64::NAN)
        );
    }
    let mesh = &summary.metrics["mesh"];
    println!("  mesh: {} vertices, {} triangles ({:.3} m voxels)", mesh["vertices"], mesh["triangles"], mesh["voxel_size_m"].as_f64().unwrap_or(f64::NAN));
    println!(
        "wrote {0}/depth, {0}/uncertainty, {0}/preview, {0}/mesh.ply, {0}/mesh.png, {0}/metrics.json in {1:.1} s",
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `fuse`: the dataset's sensor depth (256x192, its poses) into voxel blocks: timing and mesh, the
/// input of the Open3D comparison (benches/open3d_tsdf.py).
fn fuse(args: FuseArgs) -> Result<()> {
    use codemapping::data::resize::to_network_resolution;
    use codemapping::fusion::{extract_mesh, write_ply, BlockConfig, BlockVolume, Sign};
    let FuseArgs { dataset, out, frames, voxel, truncation, max_depth, dump, profile } = args;
    let trunc = truncation.unwrap_or(4.0 * voxel);
    let dataset = Dataset::open(dataset.kind(), &dataset.path, &DatasetOptions::default())?;
    let mut dumped = Vec::new();
    if let Some(d) = &dump {
        std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
    }
    let n = frames.unwrap_or(dataset.len()).min(dataset.len());
    let ctx = gpu_context()?;
    let config = BlockConfig { voxel_size: voxel, truncation: trunc, max_blocks: 32768 };
    let mut volume = BlockVolume::new(&ctx, config)?;
    let mut ms = Vec::with_capacity(n);
    let mut inputs = Vec::new();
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
        volume.record_integrate(&ctx, &mut rec, &t, None, &gray, &f.intrinsics, &f.pose, Sign::Add)?;
        rec.submit();
        ctx.wait()?;
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        volume.check(&ctx).map_err(|e| Error::invalid(format!("frame {i}"), e.to_string()))?;
        if profile {
            inputs.push((t, gray, f.intrinsics, f.pose));
        }
    }
    let profile_ms = if profile { Some(bench::profile_block_integration(&ctx, config, &inputs)?) } else { None };
    let t0 = std::time::Instant::now();
    let mesh = extract_mesh(&volume.download(&ctx)?, 0.5);
    let mesh_ms = t0.elapsed().as_secs_f64() * 1e3;
    write_ply(&mesh, &out)?;
    if let Some(d) = &dump {
        let text = serde_json::to_string_pretty(&dumped).expect("JSON");
        std::fs::write(d.join("frames.json"), text).map_err(|e| Error::io(d.join("frames.json"), e))?;
    }
    let mut report = serde_json::json!({"frames": n, "voxel_m": voxel, "truncation_m": trunc, "integrate_ms_median": bench::median(&ms),
        "blocks": volume.allocated(), "mesh_ms": mesh_ms, "vertices": mesh.positions.len(), "triangles": mesh.triangles.len(), "mesh": out});
    match profile_ms {
        Some(Some(rows)) => report["profile_ms_median"] = rows.iter().map(|(k, ms)| serde_json::json!([k, ms])).collect(),
        Some(None) => report["profile_ms_median"] = serde_json::Value::Null,
        None => {}
    }
    println!("{report}");
    Ok(())
}

fn eval(args: EvalArgs) -> Result<()> {
    let EvalArgs {
        dataset,
        frames,
        points,
        noise,
        seed,
        weights: weights_path,
        input_fill,
        no_flip_average,
        json,
        multiview,
        stride,
        iterations,
        photometric_step,
        prior,
        photometric_huber,
        photometric_uncertainty,
        photometric_misregistration,
        no_photometric_uncertainty,
        geometric_uncertainty,
        no_photometric_brightness,
        point_weight,
        point_huber,
        factors,
        slam,
        previews,
        gate: gates,
    } = args;
    let noise = NoiseMode::from(noise);
    let photometric_step = photometric_step.map(check_photometric_step).transpose()?;
    if slam.is_some() && !gates.is_empty() {
        return Err(Error::invalid("--gate", "applies to simulated points only, not with --slam"));
    }
    check_positive("--prior", prior, "the zero-code prior's weight")?;
    check_positive("--photometric-huber", photometric_huber, "the Huber threshold")?;
    check_positive("--photometric-uncertainty", photometric_uncertainty, "the image noise")?;
    check_positive("--point-weight", point_weight, "the point factor's weight")?;
    check_positive("--point-huber", point_huber, "the Huber threshold")?;
    if points == 0 {
        return Err(Error::invalid("--points", "must be at least 1"));
    }
    let dataset = Dataset::open(dataset.kind(), &dataset.path, &DatasetOptions::default())?;
    let ctx = gpu_context()?;
    let mut net = Network::new(&ctx, &load_weights(weights_path.as_ref())?)?;
    if let Some(fill) = input_fill {
        net.input_fill = fill.into();
    }
    net.flip_average = !no_flip_average;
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
    if let Some(h) = photometric_huber {
        mv.gauss_newton.huber_delta = h;
    }
    if photometric_uncertainty.is_some() {
        mv.gauss_newton.photometric_uncertainty = photometric_uncertainty;
    }
    if no_photometric_uncertainty {
        mv.gauss_newton.photometric_uncertainty = None;
    }
    if no_photometric_brightness {
        mv.gauss_newton.photometric_brightness = false;
    }
    if geometric_uncertainty.is_some() {
        mv.gauss_newton.geometric_uncertainty = geometric_uncertainty;
    }
    if let Some(px) = photometric_misregistration {
        if !(px.is_finite() && px >= 0.0) {
            return Err(Error::invalid("--photometric-misregistration", format!("{px}: the misregistration must be a number of pixels >= 0")));
        }
        mv.gauss_newton.photometric_misregistration = px;
    }
    if let Some(w) = point_weight {
        mv.gauss_newton.point_weight = w;
    }
    if let Some(h) = point_huber {
        mv.gauss_newton.point_huber = h;
    }
    if let Some(list) = &factors {
        // The per-factor ablation: the factors not listed get weight 0 (geometric: not built).
        let gn = &mut mv.gauss_newton;
        if !list.contains(&Factor::Photometric) {
            gn.photometric_weight = 0.0;
        }
        // Reprojection is off in the window's defaults: listed, it gets the optimiser's default weight.
        gn.reprojection_weight = if list.contains(&Factor::Reprojection) { GaussNewtonOptions::default().reprojection_weight } else { 0.0 };
        if !list.contains(&Factor::Geometric) {
            gn.geometric_step = None;
        }
        if !list.contains(&Factor::Points) {
            gn.point_weight = 0.0;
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
            let network = eval_lib::network::evaluate_network(&ctx, &net, &dataset, frames, points, noise, seed, &gates)?;
            report.set_method("single_view", network.single_view);
            report.set_method("no_rep_error", network.no_rep_error);
            for (g, m) in network.gated {
                report.set_method(&format!("gated_{g}"), m);
            }
            if multiview {
                let result = eval_lib::multiview::evaluate_multiview(&ctx, &net, &dataset, &mv)?;
                report.set_method("full", result.full);
                // The zero-code prediction on the same keyframes, for a like-for-like comparison.
                report.set_method("single_view_keyframes", result.single_view_keyframes);
                report.window_steps = result.steps;
            }
            report
        }
    };
    let mut obj = report.to_json();
    obj["weights"] = serde_json::Value::String(weights_path.map_or_else(|| DEFAULT_WEIGHTS_NOTE.to_string(), |p| p.display().to_string()));
    obj["input_fill"] = serde_json::Value::String(net.input_fill.name().to_string());
    obj["flip_average"] = serde_json::Value::Bool(net.flip_average);
    if multiview {
        let gn = &mv.gauss_newton;
        let used = [
            (Factor::Photometric, gn.photometric_weight > 0.0),
            (Factor::Reprojection, gn.reprojection_weight > 0.0),
            (Factor::Geometric, gn.geometric_step.is_some()),
            (Factor::Points, gn.point_weight > 0.0),
        ];
        let factors: Vec<Factor> = used.iter().filter(|(_, on)| *on).map(|(f, _)| *f).collect();
        let names: Vec<String> = factors.iter().map(|f| f.to_possible_value().expect("no skipped variants").get_name().to_string()).collect();
        obj["factors"] = serde_json::Value::String(names.join(","));
        obj["iterations"] = serde_json::json!(mv.iterations);
        obj["photometric_step"] = serde_json::json!(mv.gauss_newton.photometric_step);
        obj["prior"] = serde_json::json!(mv.gauss_newton.prior);
        obj["photometric_huber"] = serde_json::json!(mv.gauss_newton.huber_delta);
        obj["photometric_uncertainty"] = serde_json::json!(mv.gauss_newton.photometric_uncertainty);
        obj["photometric_misregistration"] = serde_json::json!(mv.gauss_newton.photometric_misregistration);
        obj["photometric_brightness"] = serde_json::json!(mv.gauss_newton.photometric_brightness);
        obj["geometric_uncertainty"] = serde_json::json!(mv.gauss_newton.geometric_uncertainty);
        obj["point_weight"] = serde_json::json!(mv.gauss_newton.point_weight);
        obj["point_huber"] = serde_json::json!(mv.gauss_newton.point_huber);
        obj["window_steps"] = serde_json::json!(report.window_steps);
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
        "{} {}: {} frames, {} points ({}, {:.0} per frame), weights {}{}\n",
        report["dataset"].as_str().unwrap_or("?"),
        report["sequence"].as_str().unwrap_or("?"),
        report["frames"],
        report["points"],
        report["noise"].as_str().unwrap_or("?"),
        num(&report["mean_points"]),
        report["weights"].as_str().unwrap_or("?"),
        if report["flip_average"].as_bool() == Some(false) { ", no flip average" } else { "" },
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
    if let Some(levels) = report["window_steps"].as_array().filter(|l| !l.is_empty()) {
        let level = |l: &serde_json::Value| format!("{}/{}/{}/{}", l["systems"], l["accepted"], l["undone"], l["stopped"]);
        let all: Vec<String> = levels.iter().enumerate().map(|(i, l)| format!("level {i} {}", level(l))).collect();
        out += &format!("window steps over {} windows (systems/accepted/undone/stopped): {}\n", levels[0]["windows"], all.join(", "));
    }
    out
}

fn make_training_data(args: ShardArgs) -> Result<()> {
    use codemapping::data::shards::make_training_shards;
    let options = ShardOptions {
        samples_per_frame: args.samples_per_frame,
        points_min: args.points_min,
        points_max: args.points_max,
        noise: args.noise.into(),
        seed: args.seed,
        frames: args.frames,
        stride: args.stride,
        samples_per_shard: args.samples_per_shard,
        avg_depth: args.avg_depth,
        reproj_avg_px: args.reproj_avg_px,
        crop_probability: args.crop_probability,
        outlier_fraction: args.outliers,
        input_fill: args.input_fill.into(),
        f16: !args.f32,
        overwrite: args.overwrite,
        ..ShardOptions::default()
    };
    let (dataset, out) = (Dataset::open(args.dataset.kind(), &args.dataset.path, &DatasetOptions::default())?, args.out);
    let ctx = gpu_context()?;
    let t = std::time::Instant::now();
    let mut report = make_training_shards(&ctx, &dataset, &out, &options)?.to_json();
    report["seconds"] = t.elapsed().as_secs_f64().into();
    println!("{}", serde_json::to_string_pretty(&report).expect("JSON"));
    Ok(())
}

fn synth(args: SynthArgs) -> Result<()> {
    use codemapping::synth::{generate, write_contact_sheet, DepthSensor};
    let options = SynthOptions {
        scenes: args.scenes,
        frames_per_scene: args.frames_per_scene,
        seed: args.seed,
        width: args.width,
        height: args.height,
        texture_folders: args.textures,
        depth_sensor: match (args.kinect, args.realsense) {
            (true, _) => DepthSensor::Kinect,
            (_, true) => DepthSensor::RealSense,
            _ => DepthSensor::Exact,
        },
        steady_camera: args.steady_camera,
        overwrite: args.overwrite,
    };
    let (out, sheet, quiet) = (args.out, args.contact_sheet, args.quiet);
    options.validate()?;
    let ctx = gpu_context()?;
    let bar = (!quiet).then(|| demo_lib::progress_bar(u64::from(options.scenes) * u64::from(options.frames_per_scene), "frames"));
    let report = generate(&ctx, &out, &options, |done, _| {
        if let Some(bar) = &bar {
            bar.set_position(u64::from(done));
        }
    })?;
    if let Some(bar) = bar {
        bar.finish();
    }
    if let Some(sheet) = sheet {
        write_contact_sheet(&out, options.scenes, 4, 2, &sheet)?;
    }
    println!("{}", serde_json::to_string_pretty(&report.to_json()).expect("JSON"));
    Ok(())
}

/// A reader that closes the pipe (`codemapping info | head -3`) ends the process quietly, as it
/// does other Unix tools, instead of making the next print panic: Rust ignores SIGPIPE by default.
fn restore_default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: called once, first thing in main, before any thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
