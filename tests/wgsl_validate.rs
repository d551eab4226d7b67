//! Every WGSL source in wgsl/ is compiled in at least one variant, and every variant the network
//! and the input stage use validates with naga (independently of the validation at load).

mod common;

use std::path::Path;

use codemapping::fusion::{BlockConfig, BlockVolume, Sign, TsdfConfig, TsdfVolume};
use codemapping::gpu::common::{record_downsample2x, record_fill, record_proximity, Proximity};
use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::fill::InputFill;
use codemapping::keyframe::input::{record_network_input, KeyframeUpload};
use codemapping::keyframe::{GrayImage, Observation};
use codemapping::net::{Network, Weights};
use codemapping::optim::gauss_newton::{record_gauss_newton, GaussNewtonOptions, KeyframeLevel, WindowPair};
use codemapping::optim::normal_equations::{record_damped_solve, record_normal_equations, system_shape};
use codemapping::optim::photometric::{record_image_level, record_photometric, PairParams};
use codemapping::optim::FactorOutputs;
use common::*;

/// `(file stem, text)` of every WGSL file under `dir`.
fn wgsl_files(dir: &Path, out: &mut Vec<(String, String)>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            wgsl_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "wgsl") {
            out.push((p.file_stem().unwrap().to_string_lossy().to_string(), std::fs::read_to_string(&p).unwrap()));
        }
    }
}

#[test]
fn every_used_variant_validates_and_every_source_is_used() {
    let ctx = ctx();
    // The whole network at full size (forward + Jacobian) ...
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_full.safetensors");
    let net = Network::new(ctx, &Weights::load(&path).unwrap()).unwrap();
    let input = Tensor::empty(ctx, net.input_shape());
    // ... fed by the input kernel ...
    let gray = GrayImage { width: 320, height: 240, data: vec![0.5; 320 * 240] };
    let obs = [Observation { u: 10.0, v: 20.0, depth_z: 1.5, reprojection_error_px: 0.5, landmark_id: 1 }];
    let kf = KeyframeUpload::new(ctx, &gray, &obs, input.shape.w, input.shape.h, InputFill::Linear).unwrap();
    let mut rec = ctx.recorder("validate");
    record_network_input(ctx, &mut rec, &kf, net.avg_depth, net.reproj_avg_px, &input).unwrap();
    let pred = net.record_predict(ctx, &mut rec, &input).unwrap();
    // (and with level 0's Jacobian deferred, decoded at a code by a 1-tangent JVP) ...
    let deferred = net.record_predict_for_window(ctx, &mut rec, &input, &[0, 1, 1]).unwrap();
    net.record_code_product(ctx, &mut rec, &deferred.jacobian[0], net.zero_code()).unwrap().expect("v2's level 0 is deferred");
    // ... architecture v3's ops (code_basis) ...
    // (with the flip average: flip.wgsl) ...
    let mut v3 = Network::new(ctx, &Weights::load(&path.with_file_name("net_small_v3.safetensors")).unwrap()).unwrap();
    v3.flip_average = true;
    v3.record_predict(ctx, &mut rec, &Tensor::empty(ctx, v3.input_shape())).unwrap();
    // ... and the shared kernels, as the later stages use them.
    let p0 = &pred.prox0[0];
    let j0 = pred.jacobian[0].dense().unwrap();
    let small = Tensor::empty(ctx, Shape::new(1, 1, p0.shape.h / 2, p0.shape.w / 2));
    record_downsample2x(ctx, &mut rec, p0, true, &small).unwrap();
    let depth = Tensor::empty(ctx, p0.shape);
    record_proximity(ctx, &mut rec, p0, Proximity::ToDepth, net.avg_depth, &depth).unwrap();
    record_fill(ctx, &mut rec, &small, 0.0).unwrap();
    // Odd widths take the scalar upsampling kernel.
    let odd = Tensor::empty(ctx, Shape::new(1, 2, 3, 5));
    let odd_up = Tensor::empty(ctx, Shape::new(1, 2, 6, 10));
    codemapping::net::layers::record_upsample2x(ctx, &mut rec, &odd, codemapping::net::layers::Upsample::Nearest, &odd_up).unwrap();
    // ... as does the gated head's JVP.
    let gate = Tensor::empty(ctx, Shape::new(1, 2, 6, 10));
    let head_weights = Tensor::empty(ctx, Shape::new(1, 2, 1, 1));
    let jvp = Tensor::empty(ctx, Shape::new(1, 1, 6, 10));
    codemapping::net::layers::record_gated_head_jvp(ctx, &mut rec, &odd, &gate, &head_weights, &jvp).unwrap();
    // The optimiser's reduction and solve on a small system.
    let jac = Tensor::empty(ctx, Shape::new(1, 1, 10, 4));
    let res = Tensor::empty(ctx, Shape::new(1, 1, 1, 10));
    let system = Tensor::empty(ctx, system_shape(10, 4, 4));
    record_normal_equations(ctx, &mut rec, &jac, &res, &res, 4, 4, &system).unwrap();
    record_damped_solve(ctx, &mut rec, &system, 4, 0.1, 1.0, &Tensor::empty(ctx, Shape::new(1, 1, 1, 5))).unwrap();
    // The photometric factor at the finest level.
    let (h, w) = (p0.shape.h, p0.shape.w);
    let level = Tensor::empty(ctx, Shape::new(1, 3, h, w));
    let gray_level = Tensor::empty(ctx, Shape::new(1, 1, h, w));
    record_image_level(ctx, &mut rec, &gray_level, &level).unwrap();
    let k = codemapping::keyframe::Intrinsics::new(200.0, 200.0, 128.0, 96.0, w, h).unwrap();
    let pose = codemapping::keyframe::Pose::from_quat_translation(glam::DQuat::IDENTITY, glam::DVec3::ZERO).unwrap();
    let pair = PairParams::new(&pose, &pose, &k, 2.0, 0.1).unwrap().upload(ctx).unwrap();
    let (rows, res, wts) =
        (Tensor::empty(ctx, Shape::new(1, 1, h * w, 32)), Tensor::empty(ctx, Shape::new(1, 1, 1, h * w)), Tensor::empty(ctx, Shape::new(1, 1, 1, h * w)));
    let out = FactorOutputs { rows: &rows, res: &res, wts: &wts };
    let code = Tensor::empty(ctx, Shape::new(1, 32, 1, 1));
    record_photometric(ctx, &mut rec, &level, &level, p0, j0, &code, &pair, 1, None, None, &out).unwrap();
    // One Gauss-Newton iteration over a two-keyframe window (assembly, prior, step).
    let code2 = Tensor::empty(ctx, Shape::new(1, 32, 1, 1));
    let keypoints = codemapping::optim::points::upload_keypoints(ctx, &[[10.0, 10.0]]).unwrap();
    let kf = |c| KeyframeLevel { pose, intrinsics: k, image: &level, prox0: p0, jacobian: j0, code: c, log_b: None, keypoints: keypoints.as_ref() };
    let options = GaussNewtonOptions { iterations: 1, geometric_step: Some(8), photometric_brightness: true, point_weight: 1.0, ..Default::default() };
    let matches = codemapping::optim::reprojection::upload_matches(ctx, &[[10.0, 10.0, 12.0, 11.0]]).unwrap();
    let pairs = [WindowPair { i: 0, j: 1, matches: Some(&matches) }];
    record_gauss_newton(ctx, &mut rec, &[kf(&code), kf(&code2)], &pairs, &options).unwrap();
    // The refined depth at a code, made ready for fusion, and fusion into both volume kinds.
    let refined = Tensor::empty(ctx, p0.shape);
    codemapping::optim::decode::record_decode_depth(ctx, &mut rec, p0, j0, &code, 2.0, &refined).unwrap();
    let dense = TsdfVolume::new(ctx, TsdfConfig::covering([-1.0; 3], [1.0; 3], 0.1, 3.0).unwrap()).unwrap();
    let ones = vec![1.0f32; (h * w) as usize];
    let ones_t = Tensor::upload(ctx, Shape::new(1, 1, h, w), &ones).unwrap();
    dense.record_integrate(ctx, &mut rec, &refined, None, &ones_t, &k, &pose, Sign::Add).unwrap();
    let fusion = codemapping::fusion::DepthWeights::empty(ctx, &refined);
    codemapping::fusion::record_depth_weights(ctx, &mut rec, &refined, &pred.log_b[0], 2.0, 4.0, Some(0.1), &fusion).unwrap();
    let mut blocks = BlockVolume::new(ctx, BlockConfig { voxel_size: 0.1, truncation: 0.3, max_blocks: 64 }).unwrap();
    blocks.record_integrate(ctx, &mut rec, &ones_t, Some(&ones_t), &ones_t, &k, &pose, Sign::Add).unwrap();
    // The synthetic-scene ray caster.
    let scene = codemapping::synth::random_scene(&mut codemapping::data::rng::Rng::new(1), 2);
    let textures = codemapping::synth::Textures { count: 2, size: 4, data: vec![0.5; 32] };
    let gpu_scene = codemapping::synth::SceneOnGpu::upload(ctx, &scene, &textures).unwrap();
    let small_k = codemapping::keyframe::Intrinsics::new(20.0, 20.0, 8.0, 6.0, 16, 12).unwrap();
    let cast = Tensor::empty(ctx, Shape::new(1, codemapping::synth::raycast::RAYCAST_CHANNELS, 12, 16));
    codemapping::synth::record_raycast(ctx, &mut rec, &gpu_scene, &small_k, &pose, &cast).unwrap();
    rec.submit();
    ctx.wait().unwrap();

    let sources = ctx.pipelines.sources();
    assert!(sources.len() > 30, "only {} kernels compiled", sources.len());
    for (key, src) in &sources {
        let module = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{key}: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{key}: {e:?}"));
    }
    let mut files = Vec::new();
    wgsl_files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("wgsl"), &mut files);
    // Kernel keys start with their source file's name (conv2d_..., upsample2x_scalar_...): map each
    // key to the longest file name it starts with; every file needs at least one key, or, for a
    // snippet prepended to other kernels (warp.wgsl), its text inside a compiled source (for
    // decode_sum.wgsl, with its keyframe role `_KF` named `_i`).
    for (f, text) in &files {
        let used = sources.iter().any(|(k, src)| {
            let owner = files.iter().filter(|(g, _)| k.starts_with(&format!("{g}_"))).max_by_key(|(g, _)| g.len());
            owner.map(|(g, _)| g) == Some(f) || src.contains(text.as_str()) || src.contains(&text.replace("_KF", "_i"))
        });
        assert!(used, "wgsl/{f}.wgsl is compiled in no variant");
    }
}
