//! The runtime's bookkeeping: transfers are counted and only happen where asked, buffers are
//! recycled from the pool, pipelines are compiled once per specialisation. Each test has its own
//! context: the counters are per context and tests run in parallel.

use std::path::Path;

use codemapping::gpu::{GpuContext, Shape, Tensor};
use codemapping::net::{Network, Weights};

fn own_ctx() -> GpuContext {
    std::env::set_var("XDG_RUNTIME_DIR", "/tmp");
    GpuContext::new().expect("a GPU adapter (on Linux: apt-get install -y mesa-vulkan-drivers)")
}

#[test]
fn transfers_are_counted_and_a_prediction_makes_none() {
    let ctx = &own_ctx();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_small.safetensors");
    let net = Network::new(ctx, &Weights::load(&path).unwrap()).unwrap();
    let input_data = vec![0.25f32; net.input_shape().numel()];

    let before = ctx.transfers.snapshot();
    let input = Tensor::upload(ctx, net.input_shape(), &input_data).unwrap();
    let after_upload = ctx.transfers.snapshot();
    let d = after_upload - before;
    assert_eq!((d.uploads, d.upload_bytes, d.downloads), (1, input_data.len() as u64 * 4, 0));

    // Forward + Jacobian: everything stays on the device.
    let pred = net.predict(ctx, &input).unwrap();
    ctx.wait().unwrap();
    let after_predict = ctx.transfers.snapshot();
    assert_eq!(after_predict - after_upload, Default::default(), "predict must not transfer");

    // Reading one level back is one counted download of exactly its bytes.
    let p0 = pred.prox0[0].download(ctx).unwrap();
    let d = ctx.transfers.snapshot() - after_predict;
    assert_eq!((d.uploads, d.downloads, d.download_bytes), (0, 1, p0.len() as u64 * 4));
}

#[test]
fn several_tensors_come_back_in_one_download() {
    let ctx = &own_ctx();
    let (a, b, c) = ((0..24).map(|v| v as f32).collect::<Vec<_>>(), vec![-1.5f32; 7], vec![3.0f32]);
    let ta = Tensor::upload(ctx, Shape::new(1, 2, 3, 4), &a).unwrap();
    let tb = Tensor::upload(ctx, Shape::new(1, 1, 1, 7), &b).unwrap();
    let tc = Tensor::upload(ctx, Shape::new(1, 1, 1, 1), &c).unwrap();
    let before = ctx.transfers.snapshot();
    let got = Tensor::download_all(ctx, &[&tb, &ta, &tc, &tb]).unwrap();
    assert_eq!(got, vec![b.clone(), a.clone(), c, b]);
    let d = ctx.transfers.snapshot() - before;
    assert_eq!((d.uploads, d.downloads, d.download_bytes), (0, 1, (7 + 24 + 1 + 7) * 4), "one download of the bytes asked for");
    assert_eq!(Tensor::download_all(ctx, &[]).unwrap(), Vec::<Vec<f32>>::new());
    let err = Tensor::download_all(ctx, &[&ta.channels(1, 1)]).err().expect("a channel view was downloaded").to_string();
    assert!(err.contains("channel view") && err.contains("[1, 1, 3, 4]"), "{err}");
}

#[test]
fn buffers_and_pipelines_are_reused_across_keyframes() {
    let ctx = &own_ctx();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_small.safetensors");
    let net = Network::new(ctx, &Weights::load(&path).unwrap()).unwrap();
    let input = Tensor::upload(ctx, net.input_shape(), &vec![0.5f32; net.input_shape().numel()]).unwrap();
    drop(net.predict(ctx, &input).unwrap());
    ctx.wait().unwrap();
    let pipelines = ctx.pipelines.len();
    let allocated = ctx.pool.allocated();
    for _ in 0..3 {
        drop(net.predict(ctx, &input).unwrap());
        ctx.wait().unwrap();
    }
    assert_eq!(ctx.pipelines.len(), pipelines, "no new pipelines after the first keyframe");
    assert_eq!(ctx.pool.allocated(), allocated, "no new buffers after the first keyframe");
}

#[test]
fn uploads_of_the_wrong_size_are_errors() {
    let ctx = &own_ctx();
    let err = Tensor::upload(ctx, Shape::new(1, 2, 3, 4), &[0.0; 5]).err().expect("accepted 5 values for 24").to_string();
    assert!(err.contains("5 values") && err.contains("[1, 2, 3, 4]"), "{err}");
}

#[test]
fn an_upload_never_overwrites_data_a_pending_dispatch_reads() {
    // Regression: a dropped input went back to the pool and the next upload of the same size
    // took it and queued its write, which wgpu executes before the pending dispatch.
    use codemapping::net::layers::{record_eltwise, Eltwise};
    let ctx = &own_ctx();
    let s = Shape::new(1, 1, 4, 8);
    let out = Tensor::empty(ctx, s);
    let mut rec = ctx.recorder("hazard");
    {
        let a = Tensor::upload(ctx, s, &[1.0; 32]).unwrap();
        record_eltwise(ctx, &mut rec, Eltwise::Copy, &a, None, &out).unwrap();
    }
    let _b = Tensor::upload(ctx, s, &[2.0; 32]).unwrap();
    rec.submit();
    assert_eq!(out.download(ctx).unwrap(), vec![1.0; 32]);
}

#[test]
fn the_mesa_release_is_read_from_lavapipes_driver_string() {
    use codemapping::gpu::context::{mesa_version, slow_driver_warning};
    assert_eq!(mesa_version("Mesa 25.0.7-2~bpo12+1 (LLVM 19.1.7)"), Some((25, 0)));
    assert_eq!(mesa_version("Mesa 22.3.6 (LLVM 15.0.6)"), Some((22, 3)));
    assert_eq!(mesa_version("NVIDIA 550.54"), None);
    let (m22, m25) = ("Mesa 22.3.6 (LLVM 15.0.6)", "Mesa 25.0.7-2~bpo12+1 (LLVM 19.1.7)");
    let old = slow_driver_warning("llvmpipe (LLVM 15.0.6, 256 bits)", m22, false);
    assert!(old.as_deref().is_some_and(|w| w.contains("Mesa 22.3") && w.contains("bookworm-backports")), "{old:?}");
    assert_eq!(slow_driver_warning("llvmpipe (LLVM 19.1.7, 256 bits)", m25, false), None);
    // With AVX-512, Mesa 22 is about as fast (benches/RESULTS.md): no warning.
    assert_eq!(slow_driver_warning("llvmpipe (LLVM 15.0.6, 512 bits)", m22, true), None);
    // Another vendor's driver is never called slow, whatever its version string says.
    assert_eq!(slow_driver_warning("AMD Radeon (RADV)", "Mesa 22.3.6", false), None);
}

#[test]
fn the_host_cpu_is_read_from_proc_cpuinfo() {
    use codemapping::gpu::context::{parse_cpuinfo, HostCpu};
    // Two processors: the first one's fields are read, "model" is not confused with "model name".
    let amd = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2\n\n\
               processor\t: 1\ncpu family\t: 26\nmodel\t\t: 2\nmodel name\t: other\n";
    assert_eq!(parse_cpuinfo(amd), (Some("AMD EPYC".to_string()), Some(25), Some(1)));
    let intel = "processor : 0\nmodel name : Intel(R) Xeon(R) Processor\ncpu family : 6\nmodel : 143\n";
    assert_eq!(parse_cpuinfo(intel), (Some("Intel(R) Xeon(R) Processor".to_string()), Some(6), Some(143)));
    // An ARM cpuinfo has none of the three.
    assert_eq!(parse_cpuinfo("processor\t: 0\nBogoMIPS\t: 50.00\nCPU implementer\t: 0x41\n"), (None, None, None));
    let cpu = HostCpu { model: "AMD EPYC".into(), family: Some(25), model_number: Some(1), cores: 2, avx512: false };
    assert_eq!(cpu.describe(), "AMD EPYC (family 25, model 1), 2 cores, AVX-512: no");
    let bare = HostCpu { model: "unknown".into(), family: None, model_number: None, cores: 1, avx512: true };
    assert_eq!(bare.describe(), "unknown, 1 core, AVX-512: yes");
}

/// A kernel with one storage binding that writes its invocation index (unique per `tag`).
fn tiny_kernel(tag: u32) -> String {
    format!("@group(0) @binding(0) var<storage, read_write> out: array<u32>;\n@compute @workgroup_size(64, 1, 1)\nfn main(@builtin(global_invocation_id) gid: vec3<u32>) {{\n    out[gid.x] = gid.x + {tag}u;\n}}\n")
}

#[test]
fn warm_up_compiles_each_kernel_once_on_its_workers() {
    std::env::set_var("XDG_RUNTIME_DIR", "/tmp");
    let kernels: Vec<(String, String)> = (0..5).map(|i| (format!("warm_up_test_{i}@main"), tiny_kernel(i))).collect();
    let seen = std::sync::Mutex::new(Vec::new());
    codemapping::gpu::warmup::compile_in_parallel(&kernels, 2, &|done, total| seen.lock().unwrap().push((done, total))).unwrap();
    let mut seen = seen.into_inner().unwrap();
    seen.sort();
    assert_eq!(seen, (1..=5).map(|d| (d, 5)).collect::<Vec<_>>(), "one progress report per kernel");
}

#[test]
fn warm_up_names_a_kernel_that_does_not_compile() {
    std::env::set_var("XDG_RUNTIME_DIR", "/tmp");
    let kernels = vec![("warm_up_good@main".to_string(), tiny_kernel(7)), ("warm_up_broken@main".to_string(), "fn main() { let x: u32 = 1.5; }".to_string())];
    let err = codemapping::gpu::warmup::compile_in_parallel(&kernels, 2, &|_, _| {}).unwrap_err().to_string();
    assert!(err.contains("warm_up_broken"), "{err}");
    let err = codemapping::gpu::warmup::compile_in_parallel(&[("no_entry".to_string(), tiny_kernel(1))], 1, &|_, _| {}).unwrap_err().to_string();
    assert!(err.contains("no_entry") && err.contains("@entry"), "{err}");
}

/// `codemapping warmup` compiles what `record_kernel_set` records: every stage of a refining and a
/// fusing mapper's keyframe must be in it.
#[test]
fn the_warm_up_kernel_set_covers_every_stage() {
    use codemapping::fusion::BlockConfig;
    let ctx = &own_ctx();
    let weights = codemapping::net::embedded_weights().unwrap();
    codemapping::bench::record_kernel_set(ctx, &weights, 4.0, BlockConfig { voxel_size: 0.02, truncation: 0.08, max_blocks: 4096 }).unwrap();
    let keys: Vec<String> = ctx.pipelines.sources().into_iter().map(|(k, _)| k).collect();
    for stage in [
        "network_input_",
        "conv2d_",
        "gated_head_",
        "gated_head_jvp",
        "flip_",
        "sobel_",
        "decode_",
        "photometric_",
        "geometric_",
        "points_",
        "normal_equations_gram_",
        "cholesky_",
        "depth_weights_",
        "tsdf_blocks_",
    ] {
        assert!(keys.iter().any(|k| k.starts_with(stage)), "no {stage} kernel among the {} recorded: {keys:?}", keys.len());
    }
}

/// A buffer dropped while a recording that writes it is not yet submitted must not serve another
/// thread's tensor: that thread may submit and keep it before the first recording runs and
/// overwrites it. Here thread A fills a temporary with 1 and drops it before submitting; thread B
/// then makes a tensor of the same size, fills it with 2 and submits first; B's tensor must still
/// hold 2 after A's work has run.
#[test]
fn a_buffer_freed_before_its_recording_is_submitted_serves_no_other_thread() {
    use codemapping::gpu::common::record_fill;
    use std::sync::mpsc::channel;
    let ctx = &own_ctx();
    let shape = Shape::new(1, 1, 64, 64);
    let (a_dropped, b_waits) = channel();
    let (b_submitted, a_waits) = channel();
    let (a_done, b_reads) = channel();
    std::thread::scope(|scope| {
        scope.spawn(move || {
            let mut rec = ctx.recorder("thread a");
            let temporary = Tensor::empty(ctx, shape);
            record_fill(ctx, &mut rec, &temporary, 1.0).unwrap();
            drop(temporary);
            a_dropped.send(()).unwrap();
            a_waits.recv().unwrap();
            rec.submit();
            ctx.wait().unwrap();
            a_done.send(()).unwrap();
        });
        scope.spawn(move || {
            b_waits.recv().unwrap();
            let kept = Tensor::empty(ctx, shape);
            let mut rec = ctx.recorder("thread b");
            record_fill(ctx, &mut rec, &kept, 2.0).unwrap();
            rec.submit();
            ctx.wait().unwrap();
            b_submitted.send(()).unwrap();
            b_reads.recv().unwrap();
            assert!(kept.download(ctx).unwrap().iter().all(|&v| v == 2.0), "thread a's fill landed in thread b's tensor");
        });
    });
}

/// A recorder puts its dispatches into one compute pass (a pass each when profiled): each dispatch
/// must still see every earlier one's writes, read-after-write and write-after-read, in place or
/// across buffers. A random chain of `b = 2 a + 1` and in-place `a = a - b` steps, against the host.
#[test]
fn the_dispatches_of_one_recording_see_each_others_writes_in_order() {
    let ctx = &own_ctx();
    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().subsec_nanos() as u64;
    let mut state = seed | 1;
    let mut next = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let src = "@group(0) @binding(0) var<storage, read_write> a: array<f32>;\n@group(0) @binding(1) var<storage, read_write> b: array<f32>;\n\
               @compute @workgroup_size(64, 1, 1)\nfn double(@builtin(global_invocation_id) g: vec3<u32>) {\n    if (g.x < arrayLength(&a)) { b[g.x] = 2.0 * a[g.x] + 1.0; }\n}\n\
               @compute @workgroup_size(64, 1, 1)\nfn subtract(@builtin(global_invocation_id) g: vec3<u32>) {\n    if (g.x < arrayLength(&a)) { a[g.x] = a[g.x] - b[g.x]; }\n}\n";
    let double = ctx.kernel_entry("recording_order_test", "double", || src.to_string()).unwrap();
    let subtract = ctx.kernel_entry("recording_order_test", "subtract", || src.to_string()).unwrap();
    let n = 200;
    let shape = Shape::new(1, 1, 1, n as u32);
    for profiled in [false, true] {
        let a0: Vec<f32> = (0..n).map(|_| (next() % 1000) as f32 / 100.0 - 5.0).collect();
        let steps: Vec<bool> = (0..40).map(|_| next() % 2 == 0).collect();
        let (a, b) = (Tensor::upload(ctx, shape, &a0).unwrap(), Tensor::upload(ctx, shape, &vec![f32::NAN; n]).unwrap());
        let mut profiler = codemapping::gpu::profile::Profiler::new(ctx, 64);
        let mut rec = match profiler.as_mut().filter(|_| profiled) {
            Some(p) => ctx.recorder("order test").with_profiler(p),
            None => ctx.recorder("order test"),
        };
        // The first step doubles, so that b holds no NaN when a subtraction reads it.
        for (i, &is_double) in steps.iter().enumerate() {
            rec.dispatch(if i == 0 || is_double { &double } else { &subtract }, &[&a, &b], [n.div_ceil(64) as u32, 1, 1]).unwrap();
        }
        rec.try_submit().unwrap();
        let (mut want_a, mut want_b) = (a0.clone(), vec![0.0f32; n]);
        for (i, &is_double) in steps.iter().enumerate() {
            for (x, y) in want_a.iter_mut().zip(want_b.iter_mut()) {
                if i == 0 || is_double {
                    *y = 2.0 * *x + 1.0;
                } else {
                    *x -= *y;
                }
            }
        }
        assert_eq!(a.download(ctx).unwrap(), want_a, "a (profiled: {profiled}, seed {seed})");
        assert_eq!(b.download(ctx).unwrap(), want_b, "b (profiled: {profiled}, seed {seed})");
    }
}
