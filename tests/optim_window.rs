//! Window selection by covisibility, its factor pairs, and the coarse-to-fine optimisation of a
//! rendered two-keyframe window over a 3-level pyramid built on the GPU.

mod common;

use codemapping::gpu::common::downsample2x_ref;
use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::{GrayImage, Intrinsics, Keyframe, Pose};
use codemapping::net::{Jacobian, Prediction};
use codemapping::optim::gauss_newton::GaussNewtonOptions;
use codemapping::optim::window::*;
use common::*;
use glam::{DQuat, DVec3};

fn keyframe(id: u64, timestamp: f64, covisibility: Vec<(u64, u32)>) -> Keyframe {
    let k = Intrinsics::new(50.0, 50.0, 16.0, 12.0, 32, 24).unwrap();
    Keyframe {
        id,
        timestamp,
        intrinsics: k,
        pose: Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap(),
        gray: GrayImage { width: 32, height: 24, data: vec![0.5; 32 * 24] },
        observations: Vec::new(),
        covisibility,
    }
}

#[test]
fn window_is_the_newest_and_its_most_covisible_in_time_order() {
    let others: Vec<Keyframe> = (0..6).map(|i| keyframe(i, i as f64, Vec::new())).collect();
    let newest = keyframe(9, 9.0, vec![(0, 5), (1, 80), (2, 80), (3, 10), (4, 0), (5, 40), (77, 500)]);
    let ids: Vec<u64> = select_window(&newest, &others, 4).unwrap().iter().map(|k| k.id).collect();
    // Top 3 by shared landmarks: 1 and 2 (80, tie to the lower id first), 5 (40); 77 is unknown.
    assert_eq!(ids, vec![1, 2, 5, 9]);
    let lonely = keyframe(10, 10.0, vec![(4, 0)]);
    let err = match select_window(&lonely, &others, 4) {
        Ok(_) => panic!("a window without covisible keyframes"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("keyframe 10"), "{err}");
    let err = match select_window(&newest, &others, 1) {
        Ok(_) => panic!("a window of 1 keyframe"),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("window size") && err.contains("a window needs at least 2 keyframes"), "{err}");
    assert_eq!(consecutive_pairs(3), vec![(0, 1), (1, 0), (1, 2), (2, 1)]);
}

fn texture(u: f64, v: f64) -> f64 {
    0.5 + 0.2 * (0.11 * u + 0.4).sin() * (0.09 * v).cos() + 0.1 * (0.03 * u + 0.05 * v).sin()
}

#[test]
fn coarse_to_fine_recovers_a_known_code() {
    let ctx = ctx();
    let mut rng = Rng::fresh("coarse_to_fine_recovers_a_known_code");
    let (h, w, nc) = (96usize, 128usize, 4usize);
    let a = 2.0f64;
    let k = Intrinsics::new(120.0, 120.0, 63.5, 47.5, w as u32, h as u32).unwrap();
    let jac: Vec<f32> = (0..nc * h * w)
        .map(|i| {
            let (kk, p) = (i / (h * w), i % (h * w));
            let (u, v) = ((p % w) as f64 / w as f64, (p / w) as f64 / h as f64);
            (0.04 * ((kk as f64 + 1.0) * 1.1 * u + kk as f64).sin() * ((kk % 2) as f64 * 1.9 * v + 0.3).cos()) as f32
        })
        .collect();
    let p0 = vec![0.5f32; h * w];
    let c_true = rng.vec(nc, -1.0, 1.0);
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let t_wj = Pose::from_quat_translation(DQuat::from_rotation_y(0.02), DVec3::new(0.15, 0.02, 0.03)).unwrap();
    let t_ji = Pose::relative(&t_wi, &t_wj);
    let gray_j: Vec<f32> = (0..h * w).map(|p| texture((p % w) as f64, (p / w) as f64) as f32).collect();
    let gray_i: Vec<f32> = (0..h * w)
        .map(|p| {
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            let prox = 0.5 + (0..nc).map(|kk| jac[kk * h * w + p] as f64 * c_true[kk] as f64).sum::<f64>();
            let x = t_ji.transform_point((a / prox - a) * DVec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0));
            texture(k.fx * x.x / x.z + k.cx, k.fy * x.y / x.z + k.cy) as f32
        })
        .collect();
    // The prediction's pyramid: 2x2 box averages of p0 and J (affine in the code at every level).
    let prediction = || {
        let (mut prox0, mut jacobian, mut log_b) = (Vec::new(), Vec::new(), Vec::new());
        let (mut p, mut j, mut hh, mut ww) = (p0.clone(), jac.clone(), h, w);
        for l in 0..3 {
            if l > 0 {
                p = downsample2x_ref(&p, 1, hh, ww, false);
                j = downsample2x_ref(&j, nc, hh, ww, false);
                hh /= 2;
                ww /= 2;
            }
            prox0.push(Tensor::upload(ctx, Shape::new(1, 1, hh as u32, ww as u32), &p).unwrap());
            jacobian.push(Jacobian::Dense(Tensor::upload(ctx, Shape::new(nc as u32, 1, hh as u32, ww as u32), &j).unwrap()));
            log_b.push(Tensor::upload(ctx, Shape::new(1, 1, hh as u32, ww as u32), &vec![0.0; hh * ww]).unwrap());
        }
        Prediction { prox0, log_b, jacobian }
    };
    let gray = |g: &[f32]| Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), g).unwrap();
    // Keyframe j also through another exposure (gain 0.8, offset 0.07).
    let exposed_j: Vec<f32> = gray_j.iter().map(|&g| 0.8 * g + 0.07).collect();
    let mut rec = ctx.recorder("window");
    let kf_i = KeyframeOnGpu::record(ctx, &mut rec, t_wi, k, &gray(&gray_i), prediction()).unwrap();
    let kf_j = KeyframeOnGpu::record(ctx, &mut rec, t_wj, k, &gray(&gray_j), prediction()).unwrap();
    let kf_exposed = KeyframeOnGpu::record(ctx, &mut rec, t_wj, k, &gray(&exposed_j), prediction()).unwrap();
    rec.submit();
    let norm: f64 = c_true.iter().map(|&b| (b as f64).powi(2)).sum::<f64>().sqrt();
    let code_error = |j: &KeyframeOnGpu, photometric_step: u32, photometric_brightness: bool| -> f64 {
        kf_i.code.write(ctx, &vec![0.0; nc]).unwrap();
        j.code.write(ctx, &vec![0.0; nc]).unwrap();
        let options = GaussNewtonOptions { prior: 1e-4, photometric_step, photometric_brightness, ..Default::default() };
        let mut rec = ctx.recorder("window");
        record_optimise_window(ctx, &mut rec, &[&kf_i, j], &[(0, 1)], &[None], &[6, 6, 6], &options).unwrap();
        rec.submit();
        let c = kf_i.code.download(ctx).unwrap();
        let err: f64 = c.iter().zip(&c_true).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
        eprintln!("step {photometric_step}, brightness {photometric_brightness}: c = {c:?}, c* = {c_true:?}, error {err:.4} of {norm:.4}");
        err
    };
    // Every level-0 pixel, and level 0 subsampled 2x2 (a quarter of its residuals); with the
    // pair's brightness fitted too, which must find no change to undo.
    for (photometric_step, brightness) in [(1, false), (2, false), (1, true)] {
        let err = code_error(&kf_j, photometric_step, brightness);
        assert!(err < 0.1 * norm, "step {photometric_step}, brightness {brightness}: code error {err} of |c*| {norm}");
    }
    // Through the exposure change the fitted brightness recovers the code; without it, it does not.
    let (with, without) = (code_error(&kf_exposed, 1, true), code_error(&kf_exposed, 1, false));
    assert!(with < 0.1 * norm, "exposure change, brightness fitted: code error {with} of |c*| {norm}");
    assert!(without > 2.0 * with, "exposure change: code error {without} without the brightness, {with} with it");
    let options = GaussNewtonOptions { prior: 1e-4, ..Default::default() };
    // A level with no iterations builds no system: one dispatch (its summary's zeros), the codes
    // untouched; a level the pyramid lacks is still an error.
    let start = rng.vec(nc, -1.0, 1.0);
    kf_i.code.write(ctx, &start).unwrap();
    let mut rec = ctx.recorder("level 0, no iterations");
    let summary = record_optimise_level(ctx, &mut rec, &[&kf_i, &kf_j], &[(0, 1)], &[None], 0, 0, &options).unwrap();
    assert_eq!(rec.dispatches(), 1, "a level with no iterations records only its summary");
    rec.submit();
    assert_eq!(summary.download(ctx).unwrap(), vec![0.0; codemapping::optim::gauss_newton::SUMMARY_LEN as usize]);
    assert_eq!(kf_i.code.download(ctx).unwrap(), start, "no iterations, no change");
    let err = record_optimise_level(ctx, &mut ctx.recorder("x"), &[&kf_i, &kf_j], &[(0, 1)], &[None], 3, 0, &options).err().map(|e| e.to_string());
    assert!(err.as_deref().is_some_and(|e| e.contains("pyramid level") && e.contains("3 of 3 levels")), "{err:?}");
    let err = record_optimise_window(ctx, &mut ctx.recorder("x"), &[&kf_i, &kf_j], &[(0, 1)], &[None], &[6, 6], &options).unwrap_err().to_string();
    assert!(err.contains("iterations per level") && err.contains("2 values for 3 levels"), "{err}");
}

/// 4 keyframes at the network's resolution, 2 cm apart along x, sharing 40 landmarks.
fn window_keyframes(net: &codemapping::net::Network, rng: &mut Rng) -> Vec<Keyframe> {
    let s = net.input_shape();
    let (w, h) = (s.w, s.h);
    let k = Intrinsics::new(0.8 * w as f64, 0.8 * w as f64, w as f64 / 2.0, h as f64 / 2.0, w, h).unwrap();
    (0..4u64)
        .map(|i| Keyframe {
            id: i,
            timestamp: i as f64,
            intrinsics: k,
            pose: Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(0.02 * i as f64, 0.0, 0.0)).unwrap(),
            gray: GrayImage { width: w, height: h, data: (0..w * h).map(|p| texture((p % w) as f64, (p / w) as f64) as f32).collect() },
            observations: (0..40u64)
                .map(|id| codemapping::keyframe::Observation {
                    u: rng.uniform(2.0, w as f32 - 3.0),
                    v: rng.uniform(2.0, h as f32 - 3.0),
                    depth_z: rng.uniform(1.0, 3.0),
                    reprojection_error_px: 0.5,
                    landmark_id: id,
                })
                .collect(),
            covisibility: Vec::new(),
        })
        .collect()
}

/// The window step the mapper runs (`refine_window`) on 4 keyframes put on the GPU by
/// `KeyframeOnGpu::prepare`, with shared landmarks so that every pair has matches: nothing is read
/// back, and the only uploads are each pair's matches and, once per level, the constants of each of
/// its three factors (photometric, geometric, reprojection) and the stop gate's workgroup counts.
#[test]
fn a_window_reads_nothing_back() {
    // Its own context: the transfer counter must see this test's transfers only.
    let ctx = codemapping::gpu::GpuContext::new().unwrap();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_small.safetensors");
    let net = codemapping::net::Network::new(&ctx, &codemapping::net::Weights::load(&path).unwrap()).unwrap();
    let keyframes = window_keyframes(&net, &mut Rng::fresh("a_window_reads_nothing_back"));
    let mut rec = ctx.recorder("prepare");
    let on_gpu: Vec<KeyframeOnGpu> = keyframes.iter().map(|kf| KeyframeOnGpu::prepare(&ctx, &mut rec, &net, kf, &[2, 2, 2]).unwrap()).collect();
    rec.submit();
    ctx.wait().unwrap();
    let members: Vec<&KeyframeOnGpu> = on_gpu.iter().collect();
    let refs: Vec<&Keyframe> = keyframes.iter().collect();
    let options = GaussNewtonOptions { avg_depth: net.avg_depth, geometric_step: Some(4), ..Default::default() };
    let pairs = consecutive_pairs(4);
    let match_tensors = upload_pair_matches(&ctx, &refs, &pairs).unwrap();
    assert!(match_tensors.iter().all(Option::is_some), "every pair shares landmarks");
    let matches: Vec<Option<&Tensor>> = match_tensors.iter().map(|m| m.as_ref()).collect();
    let before = ctx.transfers.snapshot();
    refine_window(&ctx, &members, &matches, &[2, 2, 2], &options).unwrap();
    ctx.wait().unwrap();
    let d = ctx.transfers.snapshot() - before;
    assert_eq!(d.downloads, 0, "a window reads nothing back");
    let (levels, factors) = (3, 3);
    assert_eq!(d.uploads, (pairs.len() as u64 * factors + 1) * levels, "uploads: each pair's factors' constants and the stop gate, once per level");
}

/// A keyframe prepared for fusion only (no Jacobian, no pyramid) gives the same depth bytes as one
/// prepared for the optimisation, at code 0, and cannot join a window.
#[test]
fn a_keyframe_prepared_for_fusion_gives_the_same_depth() {
    let ctx = ctx();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_small.safetensors");
    let net = codemapping::net::Network::new(ctx, &codemapping::net::Weights::load(&path).unwrap()).unwrap();
    let s = net.input_shape();
    let (w, h) = (s.w, s.h);
    let mut rng = Rng::fresh("a_keyframe_prepared_for_fusion_gives_the_same_depth");
    let kf = Keyframe {
        id: 0,
        timestamp: 0.0,
        intrinsics: Intrinsics::new(0.8 * w as f64, 0.8 * w as f64, w as f64 / 2.0, h as f64 / 2.0, w, h).unwrap(),
        pose: Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap(),
        gray: GrayImage { width: w, height: h, data: rng.vec((w * h) as usize, 0.0, 1.0) },
        observations: (0..30u64)
            .map(|id| codemapping::keyframe::Observation {
                u: rng.uniform(1.0, w as f32 - 2.0),
                v: rng.uniform(1.0, h as f32 - 2.0),
                depth_z: rng.uniform(0.5, 4.0),
                reprojection_error_px: rng.uniform(0.0, 2.0),
                landmark_id: id,
            })
            .collect(),
        covisibility: Vec::new(),
    };
    let mut rec = ctx.recorder("prepare");
    let full = KeyframeOnGpu::prepare(ctx, &mut rec, &net, &kf, &WINDOW_ITERATIONS).unwrap();
    let fusion = KeyframeOnGpu::prepare_for_fusion(ctx, &mut rec, &net, &kf).unwrap();
    let (d_full, d_fusion) = (full.record_depth(ctx, &mut rec, &net).unwrap(), fusion.record_depth(ctx, &mut rec, &net).unwrap());
    rec.submit();
    assert!(fusion.prediction.jacobian.is_empty() && fusion.images.is_empty(), "no Jacobian, no pyramid");
    let bits = |t: &Tensor| t.download(ctx).unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let got = bits(&d_fusion);
    assert!(got.iter().any(|&b| f32::from_bits(b) > 0.0), "some valid depth");
    assert_eq!(got, bits(&d_full), "the same depth bytes as the optimisation's keyframe at code 0");
    let err = refine_window(ctx, &[&full, &fusion], &[None, None], &[1, 1, 1], &GaussNewtonOptions::default()).unwrap_err().to_string();
    assert!(err.contains("pyramid level") && err.contains("of 0 levels"), "{err}");
}

/// Level 0's Jacobian deferred (a window with no level-0 iterations, v2's gated head): the window
/// refines the same codes, bit for bit, as with the dense Jacobian, and the depth decoded at them
/// by the 1-tangent JVP is the dense decoding's, within float rounding. A window that iterates at
/// level 0 refuses such keyframes with a clear error.
#[test]
fn a_deferred_level_zero_jacobian_refines_and_decodes_as_the_dense_one() {
    let ctx = ctx();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_small.safetensors");
    let mut net = codemapping::net::Network::new(ctx, &codemapping::net::Weights::load(&path).unwrap()).unwrap();
    assert_eq!(net.deferrable_levels(), vec![0]);
    // Some draws give windows whose every step raises the cost, so that no code moves and the
    // comparison would hold trivially: such a draw is checked too, then replaced, up to 5 draws.
    let mut rng = Rng::fresh("a_deferred_level_zero_jacobian_refines_and_decodes_as_the_dense_one");
    let mut moved = false;
    for _draw in 0..5 {
        let keyframes = window_keyframes(&net, &mut rng);
        moved = true;
        for flip_average in [false, true] {
            net.flip_average = flip_average;
            moved &= deferred_window_matches_dense(ctx, &net, &keyframes);
        }
        if moved {
            break;
        }
    }
    assert!(moved, "no draw of 5 gave a window that moved a code in both flip settings");
}

/// [`a_deferred_level_zero_jacobian_refines_and_decodes_as_the_dense_one`] for one set of
/// keyframes and `net`'s flip setting; whether the window moved any code.
fn deferred_window_matches_dense(ctx: &codemapping::gpu::GpuContext, net: &codemapping::net::Network, keyframes: &[Keyframe]) -> bool {
    let flip_average = net.flip_average;
    let refs: Vec<&Keyframe> = keyframes.iter().collect();
    let pairs = consecutive_pairs(4);
    let match_tensors = upload_pair_matches(ctx, &refs, &pairs).unwrap();
    let matches: Vec<Option<&Tensor>> = match_tensors.iter().map(|m| m.as_ref()).collect();
    let options = GaussNewtonOptions { avg_depth: net.avg_depth, geometric_step: Some(4), ..Default::default() };
    let refined = |prepared_for: &[u32]| {
        let mut rec = ctx.recorder("prepare");
        let on_gpu: Vec<KeyframeOnGpu> = keyframes.iter().map(|kf| KeyframeOnGpu::prepare(ctx, &mut rec, net, kf, prepared_for).unwrap()).collect();
        rec.submit();
        let members: Vec<&KeyframeOnGpu> = on_gpu.iter().collect();
        refine_window(ctx, &members, &matches, &[0, 3, 3], &options).unwrap();
        let mut rec = ctx.recorder("depth");
        let depths: Vec<Tensor> = on_gpu.iter().map(|k| k.record_depth(ctx, &mut rec, net).unwrap()).collect();
        rec.submit();
        let codes: Vec<Vec<f32>> = on_gpu.iter().map(|k| k.code.download(ctx).unwrap()).collect();
        let depths: Vec<Vec<f32>> = depths.iter().map(|d| d.download(ctx).unwrap()).collect();
        (on_gpu, codes, depths)
    };
    let (deferred, codes, depths) = refined(&[0, 3, 3]);
    let (dense, dense_codes, dense_depths) = refined(&[3, 3, 3]);
    assert!(deferred.iter().all(|k| k.prediction.jacobian[0].is_deferred() && !k.prediction.jacobian[1].is_deferred()), "level 0 deferred");
    assert!(dense.iter().all(|k| k.prediction.jacobian.iter().all(|j| !j.is_deferred())), "nothing deferred");
    assert_eq!(codes, dense_codes, "flip {flip_average}: the same refined codes");
    // Compared as proximity: a far pixel's depth magnifies rounding by 1 / p^2.
    let proximity = |d: &[f32]| d.iter().map(|&d| net.avg_depth / (d + net.avg_depth)).collect::<Vec<f32>>();
    for (i, (got, want)) in depths.iter().zip(&dense_depths).enumerate() {
        assert!(got.iter().zip(want).all(|(g, w)| (*g > 0.0) == (*w > 0.0)), "flip {flip_average}: keyframe {i}: the same valid pixels");
        assert_close(&format!("flip {flip_average}: keyframe {i}'s proximity at its refined code"), &proximity(got), &proximity(want), 1e-5);
    }
    let members: Vec<&KeyframeOnGpu> = deferred.iter().collect();
    let err = refine_window(ctx, &members, &matches, &[1, 3, 3], &options).unwrap_err().to_string();
    assert!(err.contains("pyramid level 0") && err.contains("prepared without its Jacobian"), "{err}");
    codes.iter().any(|c| c.iter().any(|&v| v != 0.0))
}
