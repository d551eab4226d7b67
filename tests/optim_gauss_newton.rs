//! Gauss-Newton on the GPU recovers a known code: keyframe i's image is rendered from keyframe j's
//! texture through the depth p0 + J c*, and the optimisation, started at c = 0 with poses fixed,
//! must bring c close to c* and the photometric cost down by more than 20x (what remains is the
//! bilinear resampling of the texture, which the rendering does not share).

mod common;

use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::{Intrinsics, Pose};
use codemapping::optim::gauss_newton::{
    record_gauss_newton, record_step_decision, step_decision_ref, GaussNewtonOptions, KeyframeLevel, WindowPair, SUMMARY_LEN,
};
use codemapping::optim::photometric::{image_level_ref, photometric_ref, PairParams};
use common::*;
use glam::{DQuat, DVec3};

fn texture(u: f64, v: f64) -> f64 {
    0.5 + 0.2 * (0.21 * u + 0.4).sin() * (0.17 * v).cos() + 0.1 * (0.05 * u + 0.08 * v).sin()
}

/// The known-code scene: keyframe j's texture, keyframe i's image rendered through p0 + J c*.
struct KnownCode {
    h: usize,
    w: usize,
    nc: usize,
    k: Intrinsics,
    t_wi: Pose,
    t_wj: Pose,
    pair: PairParams,
    jac: Vec<f32>,
    p0: Vec<f32>,
    c_true: Vec<f32>,
    level_i: Vec<f32>,
    level_j: Vec<f32>,
}

impl KnownCode {
    /// The scene's image levels, p0 and J on the device: `[img_i, img_j, p0, jac]`.
    fn upload(&self, ctx: &codemapping::gpu::GpuContext) -> [Tensor; 4] {
        let (h, w, nc) = (self.h as u32, self.w as u32, self.nc as u32);
        [
            Tensor::upload(ctx, Shape::new(1, 3, h, w), &self.level_i).unwrap(),
            Tensor::upload(ctx, Shape::new(1, 3, h, w), &self.level_j).unwrap(),
            Tensor::upload(ctx, Shape::new(1, 1, h, w), &self.p0).unwrap(),
            Tensor::upload(ctx, Shape::new(nc, 1, h, w), &self.jac).unwrap(),
        ]
    }

    /// The reference's photometric cost at `code` (keyframe i's).
    fn cost(&self, code: &[f32]) -> f64 {
        let (_, res, wts) = photometric_ref(&self.level_i, &self.level_j, &self.p0, &self.jac, code, &self.pair, self.h, self.w, 1);
        res.iter().zip(&wts).map(|(e, w)| (w * e * e) as f64).sum::<f64>()
    }
}

fn known_code_scene(rng: &mut Rng) -> KnownCode {
    let (h, w, nc) = (48usize, 64usize, 8usize);
    let a = 2.0f64;
    let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5, w as u32, h as u32).unwrap();
    // Smooth code basis, zero-code proximity 0.5 (depth 2 m).
    let jac: Vec<f32> = (0..nc * h * w)
        .map(|i| {
            let (kk, p) = (i / (h * w), i % (h * w));
            let (u, v) = ((p % w) as f64 / w as f64, (p / w) as f64 / h as f64);
            let phase = kk as f64 * 0.7;
            (0.03 * ((kk as f64 + 1.0) * 1.3 * u + phase).sin() * ((kk % 3) as f64 * 1.7 * v + phase).cos()) as f32
        })
        .collect();
    let p0 = vec![0.5f32; h * w];
    let c_true: Vec<f32> = rng.vec(nc, -1.0, 1.0);
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let t_wj = Pose::from_quat_translation(DQuat::from_rotation_y(0.02), DVec3::new(0.15, 0.02, 0.03)).unwrap();
    // The optimiser's own Huber threshold, so that `cost` is the cost it minimises.
    let pair = PairParams::new(&t_wi, &t_wj, &k, a as f32, GaussNewtonOptions::default().huber_delta).unwrap();

    // Keyframe j: the texture on its pixel grid. Keyframe i: the texture seen through the true depth.
    let gray_j: Vec<f32> = (0..h * w).map(|p| texture((p % w) as f64, (p / w) as f64) as f32).collect();
    let t_ji = Pose::relative(&t_wi, &t_wj);
    let gray_i: Vec<f32> = (0..h * w)
        .map(|p| {
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            let prox = 0.5 + (0..nc).map(|kk| jac[kk * h * w + p] as f64 * c_true[kk] as f64).sum::<f64>();
            let d = a / prox - a;
            let x = t_ji.transform_point(d * DVec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0));
            texture(k.fx * x.x / x.z + k.cx, k.fy * x.y / x.z + k.cy) as f32
        })
        .collect();
    let (level_i, level_j) = (image_level_ref(&gray_i, h, w), image_level_ref(&gray_j, h, w));
    KnownCode { h, w, nc, k, t_wi, t_wj, pair, jac, p0, c_true, level_i, level_j }
}

#[test]
fn recovers_a_known_code() {
    // Its own context: the transfer counter below must see this test's transfers only.
    let own = codemapping::gpu::GpuContext::new().unwrap();
    let ctx = &own;
    let mut rng = Rng::fresh("recovers_a_known_code");
    let scene = known_code_scene(&mut rng);
    let [img_i, img_j, p0_t, jac_t] = scene.upload(ctx);
    let (nc, k, t_wi, t_wj, c_true) = (scene.nc, scene.k, scene.t_wi, scene.t_wj, &scene.c_true);
    let code_i = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
    let code_j = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
    let window = [
        KeyframeLevel { pose: t_wi, intrinsics: k, image: &img_i, prox0: &p0_t, jacobian: &jac_t, code: &code_i, log_b: None, keypoints: None },
        KeyframeLevel { pose: t_wj, intrinsics: k, image: &img_j, prox0: &p0_t, jacobian: &jac_t, code: &code_j, log_b: None, keypoints: None },
    ];
    // Without DSO's rule, so that the accepted cost is the cost at the final codes alone (with it,
    // samples that left the image since the start keep their energy in it).
    let options = GaussNewtonOptions { iterations: 15, prior: 1e-4, keep_out_of_bounds_energy: false, ..Default::default() };
    let before = ctx.transfers.snapshot();
    let mut rec = ctx.recorder("gauss-newton");
    let summary = record_gauss_newton(ctx, &mut rec, &window, &[WindowPair { i: 0, j: 1, matches: None }], &options).unwrap();
    rec.submit();
    ctx.wait().unwrap();
    let d = ctx.transfers.snapshot() - before;
    assert_eq!(d.downloads, 0, "the optimisation reads nothing back");
    assert_eq!(d.uploads, 2, "two uploads: the pair's constants, once for all iterations, and the stop gate's counts");

    let c = code_i.download(ctx).unwrap();
    let err: f64 = c.iter().zip(c_true).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
    let norm: f64 = c_true.iter().map(|&b| (b as f64).powi(2)).sum::<f64>().sqrt();
    let (c0, c1) = (scene.cost(&vec![0.0; nc]), scene.cost(&c));
    eprintln!("code error {err:.4} of {norm:.4}; cost {c0:.4e} -> {c1:.4e}; c = {c:?}, c* = {c_true:?}");
    assert!(err < 0.1 * norm, "code error {err} of |c*| = {norm}");
    assert!(c1 < 0.05 * c0, "cost {c0} -> {c1}");
    assert_eq!(code_j.download(ctx).unwrap(), vec![0.0; nc], "keyframe j has no factor of its own: only the prior, at its minimum");

    // Step control: at most 16 systems for 15 steps, fewer only when the stop rule fired; the
    // accepted cost is the cost of the codes left behind (the GPU's photometric cost plus the
    // prior), and it fell from the first one.
    let s = summary.download(ctx).unwrap();
    let (accepted, first, systems, taken, undone) = (s[0] as f64, s[6] as f64, s[3], s[4], s[5]);
    eprintln!("summary: cost {first:.4e} -> {accepted:.4e}, lambda {}, {taken} accepted, {undone} undone, {systems} systems, stopped {}", s[1], s[7]);
    assert!((2.0..=16.0).contains(&systems), "{systems} systems");
    assert!(systems == 16.0 || s[7] == 1.0, "fewer than 16 systems ({systems}) without the stop flag");
    assert_eq!(taken + undone, systems);
    let prior: f64 = c.iter().map(|&v| options.prior as f64 * (v as f64).powi(2)).sum();
    assert!((accepted - (c1 + prior)).abs() <= 1e-3 * accepted.max(1e-12), "accepted cost {accepted} vs the reference at the final codes {}", c1 + prior);
    assert!((first - c0).abs() <= 1e-3 * first, "first cost {first} vs the reference at code 0 {c0}");
}

/// The stop rule ends the iterations where they no longer pay: on the known-code scene the codes
/// it leaves are as good as those of all 15 iterations, from fewer systems.
#[test]
fn stopping_early_leaves_the_codes_all_iterations_reach() {
    let ctx = ctx();
    let mut rng = Rng::fresh("stopping_early_leaves_the_codes_all_iterations_reach");
    let scene = known_code_scene(&mut rng);
    let [img_i, img_j, p0_t, jac_t] = scene.upload(ctx);
    let (nc, k, t_wi, t_wj, c_true) = (scene.nc, scene.k, scene.t_wi, scene.t_wj, &scene.c_true);
    let run = |stop_tolerance: Option<f32>| {
        let code_i = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
        let code_j = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
        let window = [
            KeyframeLevel { pose: t_wi, intrinsics: k, image: &img_i, prox0: &p0_t, jacobian: &jac_t, code: &code_i, log_b: None, keypoints: None },
            KeyframeLevel { pose: t_wj, intrinsics: k, image: &img_j, prox0: &p0_t, jacobian: &jac_t, code: &code_j, log_b: None, keypoints: None },
        ];
        let options = GaussNewtonOptions { iterations: 15, prior: 1e-4, stop_tolerance, ..Default::default() };
        let mut rec = ctx.recorder("gauss-newton");
        let summary = record_gauss_newton(ctx, &mut rec, &window, &[WindowPair { i: 0, j: 1, matches: None }], &options).unwrap();
        rec.submit();
        (code_i.download(ctx).unwrap(), summary.download(ctx).unwrap())
    };
    let (c_all, s_all) = run(None);
    let (c_stop, s_stop) = run(Some(1e-4));
    let cost = |code: &[f32]| scene.cost(code);
    let norm: f64 = c_true.iter().map(|&b| (b as f64).powi(2)).sum::<f64>().sqrt();
    let gap: f64 = c_all.iter().zip(&c_stop).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
    eprintln!("systems {} (all) vs {} (stopped); cost {:.4e} vs {:.4e}; code gap {gap:.2e} of {norm:.3}", s_all[3], s_stop[3], cost(&c_all), cost(&c_stop));
    assert_eq!((s_all[3], s_all[7]), (16.0, 0.0), "without a tolerance every iteration runs and none stops");
    assert_eq!(s_stop[7], 1.0, "the stop rule fired");
    assert!(s_stop[3] < 16.0, "it saved systems: {}", s_stop[3]);
    assert!(gap <= 0.02 * norm, "codes differ by {gap} (|c*| = {norm})");
    // With the defaults (DSO's rule included), the known code is recovered.
    let err: f64 = c_stop.iter().zip(c_true).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
    assert!(err < 0.1 * norm, "code error {err} of |c*| = {norm} with the default options");
    assert!(cost(&c_stop) <= 1.5 * cost(&c_all), "cost {} after stopping vs {} after all iterations", cost(&c_stop), cost(&c_all));
}

/// `decide` (step_control.wgsl) against its reference on random systems and states: first
/// systems, accepted, rejected and non-finite costs, and the stop rules (a small change, vanishing
/// steps, steps undone in a row).
#[test]
fn the_step_decision_matches_its_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("the_step_decision_matches_its_reference");
    let k = 3u32;
    let len = (k * k + k + 1) as usize;
    let mut stopped_by_undone = 0;
    for case in 0..24 {
        let mut total = rng.vec(len, -2.0, 2.0);
        let accepted_cost = rng.uniform(1.0, 10.0);
        let cost = match case % 6 {
            0 => accepted_cost * rng.uniform(0.2, 0.99),         // lower: accepted
            1 => accepted_cost * rng.uniform(1.01, 3.0),         // higher: rejected
            2 => accepted_cost * (1.0 - rng.uniform(0.0, 5e-5)), // lower by less than the tolerance
            3 => accepted_cost * (1.0 + rng.uniform(0.0, 5e-5)), // higher by less than it
            4 => f32::NAN,
            _ => f32::INFINITY,
        };
        total[len - 1] = cost;
        let first = case % 4 == 0 && case >= 12;
        let lambda = if case % 5 == 0 { rng.uniform(2e9, 5e9) } else { rng.uniform(0.0, 10.0) };
        // Steps undone in a row so far: 2 turns a rejection into the third, which stops the level.
        let undone = (case % 4) as f32;
        let mut state = vec![accepted_cost, lambda, 0.0, if first { 0.0 } else { rng.uniform(1.0, 9.0).floor() }, 1.0, 2.0, 7.0, 0.0, undone];
        let tol = if case % 3 == 2 { None } else { Some(1e-4) };
        let lambda0 = rng.uniform(0.0, 1.0);
        let (total_t, state_t) =
            (Tensor::upload(ctx, Shape::new(1, 1, 1, len as u32), &total).unwrap(), Tensor::upload(ctx, Shape::new(1, 1, 1, SUMMARY_LEN), &state).unwrap());
        let old_accepted = rng.vec(len, -1.0, 1.0);
        let accepted_t = Tensor::upload(ctx, Shape::new(1, 1, 1, len as u32), &old_accepted).unwrap();
        let mut rec = ctx.recorder("decide");
        record_step_decision(ctx, &mut rec, &total_t, &accepted_t, &state_t, k, lambda0, tol).unwrap();
        rec.submit();
        let mut accepted = old_accepted.clone();
        step_decision_ref(&mut state, &mut accepted, &total, lambda0, tol);
        let (got_state, got_accepted) = (state_t.download(ctx).unwrap(), accepted_t.download(ctx).unwrap());
        assert_eq!(got_state.len(), state.len());
        for (i, (g, w)) in got_state.iter().zip(&state).enumerate() {
            assert!(
                (g - w).abs() <= 1e-6 * w.abs().max(1.0) || (g.is_nan() && w.is_nan()),
                "case {case}: state[{i}] {g} vs reference {w} (cost {cost}, tol {tol:?})"
            );
        }
        assert_eq!(
            got_accepted.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            accepted.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
            "case {case}: accepted system"
        );
        // Rejected with an ordinary damping and a large change: only the undone-in-a-row rule stops it.
        if state[7] == 1.0 && state[2] == 0.0 && state[1] < 1e10 && !(cost - accepted_cost).abs().le(&(1e-4 * accepted_cost)) {
            assert!(state[8] >= codemapping::optim::gauss_newton::STOP_AFTER_UNDONE as f32, "case {case}: {state:?}");
            stopped_by_undone += 1;
        }
    }
    assert!(stopped_by_undone > 0, "no case exercised the undone-in-a-row rule");
}

/// A step that raises the cost is undone: from a code far off, with no damping and a strong
/// prior pulling back, the accepted cost never rises, whatever the steps do.
#[test]
fn step_control_never_leaves_a_worse_code() {
    let ctx = ctx();
    let mut rng = Rng::fresh("step_control_never_leaves_a_worse_code");
    let (h, w, nc) = (48usize, 64usize, 8usize);
    let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5, w as u32, h as u32).unwrap();
    let jac: Vec<f32> = rng.vec(nc * h * w, -0.05, 0.05);
    let gray_i: Vec<f32> = (0..h * w).map(|p| texture((p % w) as f64, (p / w) as f64) as f32).collect();
    let gray_j: Vec<f32> = (0..h * w).map(|p| texture((p % w) as f64 + 3.0, (p / w) as f64) as f32).collect();
    let (level_i, level_j) = (image_level_ref(&gray_i, h, w), image_level_ref(&gray_j, h, w));
    let s3 = Shape::new(1, 3, h as u32, w as u32);
    let img_i = Tensor::upload(ctx, s3, &level_i).unwrap();
    let img_j = Tensor::upload(ctx, s3, &level_j).unwrap();
    let p0_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &vec![0.5; h * w]).unwrap();
    let jac_t = Tensor::upload(ctx, Shape::new(nc as u32, 1, h as u32, w as u32), &jac).unwrap();
    let start: Vec<f32> = rng.vec(nc, -3.0, 3.0);
    let code_i = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &start).unwrap();
    let code_j = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let t_wj = Pose::from_quat_translation(DQuat::from_rotation_y(0.05), DVec3::new(0.2, 0.0, 0.0)).unwrap();
    let window = [
        KeyframeLevel { pose: t_wi, intrinsics: k, image: &img_i, prox0: &p0_t, jacobian: &jac_t, code: &code_i, log_b: None, keypoints: None },
        KeyframeLevel { pose: t_wj, intrinsics: k, image: &img_j, prox0: &p0_t, jacobian: &jac_t, code: &code_j, log_b: None, keypoints: None },
    ];
    // Without DSO's rule: the fresh evaluation below has no energies of samples that left.
    let options = GaussNewtonOptions { iterations: 10, prior: 0.5, lambda: 0.0, mu: 0.0, keep_out_of_bounds_energy: false, ..Default::default() };
    let mut rec = ctx.recorder("gauss-newton");
    let summary = record_gauss_newton(ctx, &mut rec, &window, &[WindowPair { i: 0, j: 1, matches: None }], &options).unwrap();
    rec.submit();
    let s = summary.download(ctx).unwrap();
    eprintln!("summary: cost {:.4e} -> {:.4e}, {} accepted, {} undone", s[6], s[0], s[4], s[5]);
    assert!(s[0].is_finite() && s[0] <= s[6], "accepted cost {} above the first {}", s[0], s[6]);
    // The codes left behind are the accepted ones: a fresh evaluation there gives the accepted cost.
    let mut rec = ctx.recorder("evaluate");
    let check =
        record_gauss_newton(ctx, &mut rec, &window, &[WindowPair { i: 0, j: 1, matches: None }], &GaussNewtonOptions { iterations: 0, ..options }).unwrap();
    rec.submit();
    let c = check.download(ctx).unwrap();
    assert!((c[6] - s[0]).abs() <= 1e-4 * s[0].abs().max(1e-12), "cost at the final codes {} vs accepted {}", c[6], s[0]);
}

#[test]
fn geometric_factor_carries_depth_to_the_second_keyframe() {
    // A fronto-parallel plane at 2.4 m in keyframe i; keyframe j moved 0.1 m forward sees it at
    // 2.3 m. Codes: [constant offset, horizontal slope]. The photometric factor (i -> j) fixes c_i;
    // only the geometric factor says anything about c_j, which must reach the plane's proximity.
    let ctx = ctx();
    let (h, w, nc) = (48usize, 64usize, 2usize);
    let a = 2.0f64;
    let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5, w as u32, h as u32).unwrap();
    let jac: Vec<f32> = (0..nc * h * w).map(|i| if i < h * w { 0.03 } else { (0.03 * ((i % w) as f64 / w as f64 - 0.5)) as f32 }).collect();
    let p0 = vec![0.5f32; h * w];
    let c_i_true = [((a / (2.4 + a) - 0.5) / 0.03) as f32, 0.0];
    let c_j_true = [((a / (2.3 + a) - 0.5) / 0.03) as f32, 0.0];
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let t_wj = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(0.12, 0.0, 0.1)).unwrap();
    let t_ji = Pose::relative(&t_wi, &t_wj);
    let gray_j: Vec<f32> = (0..h * w).map(|p| texture((p % w) as f64, (p / w) as f64) as f32).collect();
    let gray_i: Vec<f32> = (0..h * w)
        .map(|p| {
            let (u, v) = ((p % w) as f64, (p / w) as f64);
            let x = t_ji.transform_point(2.4 * DVec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0));
            texture(k.fx * x.x / x.z + k.cx, k.fy * x.y / x.z + k.cy) as f32
        })
        .collect();
    let s3 = Shape::new(1, 3, h as u32, w as u32);
    let img_i = Tensor::upload(ctx, s3, &image_level_ref(&gray_i, h, w)).unwrap();
    let img_j = Tensor::upload(ctx, s3, &image_level_ref(&gray_j, h, w)).unwrap();
    let p0_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &p0).unwrap();
    let jac_t = Tensor::upload(ctx, Shape::new(nc as u32, 1, h as u32, w as u32), &jac).unwrap();
    let code_i = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
    let code_j = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
    let window = [
        KeyframeLevel { pose: t_wi, intrinsics: k, image: &img_i, prox0: &p0_t, jacobian: &jac_t, code: &code_i, log_b: None, keypoints: None },
        KeyframeLevel { pose: t_wj, intrinsics: k, image: &img_j, prox0: &p0_t, jacobian: &jac_t, code: &code_j, log_b: None, keypoints: None },
    ];
    let options = GaussNewtonOptions { iterations: 15, prior: 1e-4, geometric_step: Some(4), geometric_weight: 100.0, ..Default::default() };
    let mut rec = ctx.recorder("gauss-newton");
    record_gauss_newton(ctx, &mut rec, &window, &[WindowPair { i: 0, j: 1, matches: None }], &options).unwrap();
    rec.submit();
    let (ci, cj) = (code_i.download(ctx).unwrap(), code_j.download(ctx).unwrap());
    eprintln!("c_i {ci:?} (true {c_i_true:?}), c_j {cj:?} (true {c_j_true:?})");
    for (got, want, name) in [(&ci, &c_i_true, "c_i"), (&cj, &c_j_true, "c_j")] {
        assert!((got[0] - want[0]).abs() < 0.05 * want[0].abs(), "{name}[0] = {} vs {}", got[0], want[0]);
        assert!(got[1].abs() < 0.1, "{name}[1] = {} (plane has no slope)", got[1]);
    }
}

#[test]
fn reprojection_alone_recovers_the_depth_of_matched_keypoints() {
    // Photometric weight 0: only keypoint matches (projected through a plane at 2.4 m) constrain c_i.
    let ctx = ctx();
    let (h, w, nc) = (48usize, 64usize, 2usize);
    let a = 2.0f64;
    let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5, w as u32, h as u32).unwrap();
    let jac: Vec<f32> = (0..nc * h * w).map(|i| if i < h * w { 0.03 } else { (0.03 * ((i % w) as f64 / w as f64 - 0.5)) as f32 }).collect();
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let t_wj = Pose::from_quat_translation(DQuat::from_rotation_y(-0.03), DVec3::new(0.2, 0.0, 0.05)).unwrap();
    let t_ji = Pose::relative(&t_wi, &t_wj);
    let mut matches = Vec::new();
    for v in (4..h - 4).step_by(5) {
        for u in (4..w - 4).step_by(5) {
            let (uf, vf) = (u as f64 + 0.3, v as f64 + 0.6);
            let x = t_ji.transform_point(2.4 * DVec3::new((uf - k.cx) / k.fx, (vf - k.cy) / k.fy, 1.0));
            matches.push([uf as f32, vf as f32, (k.fx * x.x / x.z + k.cx) as f32, (k.fy * x.y / x.z + k.cy) as f32]);
        }
    }
    let m_t = codemapping::optim::reprojection::upload_matches(ctx, &matches).unwrap();
    let s3 = Shape::new(1, 3, h as u32, w as u32);
    let img = Tensor::upload(ctx, s3, &vec![0.5; 3 * h * w]).unwrap();
    let p0_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &vec![0.5; h * w]).unwrap();
    let jac_t = Tensor::upload(ctx, Shape::new(nc as u32, 1, h as u32, w as u32), &jac).unwrap();
    let code_i = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
    let code_j = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &vec![0.0; nc]).unwrap();
    let window = [
        KeyframeLevel { pose: t_wi, intrinsics: k, image: &img, prox0: &p0_t, jacobian: &jac_t, code: &code_i, log_b: None, keypoints: None },
        KeyframeLevel { pose: t_wj, intrinsics: k, image: &img, prox0: &p0_t, jacobian: &jac_t, code: &code_j, log_b: None, keypoints: None },
    ];
    let options = GaussNewtonOptions { iterations: 10, prior: 1e-4, photometric_weight: 0.0, ..Default::default() };
    let mut rec = ctx.recorder("gauss-newton");
    record_gauss_newton(ctx, &mut rec, &window, &[WindowPair { i: 0, j: 1, matches: Some(&m_t) }], &options).unwrap();
    rec.submit();
    let ci = code_i.download(ctx).unwrap();
    let want = ((a / (2.4 + a) - 0.5) / 0.03) as f32;
    assert!((ci[0] - want).abs() < 0.01 * want.abs() && ci[1].abs() < 0.05, "c_i = {ci:?}, want [{want}, 0]");
}

/// The depth at a code (p0 + J c, to depth) against its reference, on random inputs, some pixels
/// pushed outside (0, 1] (depth 0); output poisoned first. Tolerance 1e-5 relative.
#[test]
fn decoded_depth_matches_reference() {
    use codemapping::optim::decode::{decode_depth_ref, record_decode_depth};
    let ctx = ctx();
    let mut rng = Rng::fresh("decoded_depth_matches_reference");
    let (h, w, nc) = (37u32, 53u32, 32u32);
    let n = (h * w) as usize;
    let mut p0 = rng.vec(n, 0.2, 0.9);
    for v in p0.iter_mut().step_by(17) {
        *v = -0.1;
    }
    let jac = rng.vec(n * nc as usize, -0.01, 0.01);
    let code = rng.vec(nc as usize, -1.0, 1.0);
    let t_p0 = Tensor::upload(ctx, Shape::new(1, 1, h, w), &p0).unwrap();
    let t_jac = Tensor::upload(ctx, Shape::new(nc, 1, h, w), &jac).unwrap();
    let t_code = Tensor::upload(ctx, Shape::new(1, nc, 1, 1), &code).unwrap();
    let out = poisoned(Shape::new(1, 1, h, w));
    let mut rec = ctx.recorder("test");
    record_decode_depth(ctx, &mut rec, &t_p0, &t_jac, &t_code, 2.0, &out).unwrap();
    rec.submit();
    let want = decode_depth_ref(&p0, &jac, &code, 2.0);
    assert!(want.iter().filter(|&&d| d == 0.0).count() >= n / 17);
    assert_close("decoded depth", &out.download(ctx).unwrap(), &want, 1e-5);
}

/// The proximity at a code (p0 + J c, what the window's factor kernels read) against its reference,
/// on random inputs; output poisoned first. Tolerance 1e-5 relative.
#[test]
fn decoded_proximity_matches_reference() {
    use codemapping::optim::decode::{decode_proximity_ref, record_decode_proximity};
    let ctx = ctx();
    let mut rng = Rng::fresh("decoded_proximity_matches_reference");
    let (h, w, nc) = (29u32, 41u32, 32u32);
    let n = (h * w) as usize;
    let p0 = rng.vec(n, -0.2, 1.2);
    let jac = rng.vec(n * nc as usize, -0.01, 0.01);
    let code = rng.vec(nc as usize, -1.0, 1.0);
    let t_p0 = Tensor::upload(ctx, Shape::new(1, 1, h, w), &p0).unwrap();
    let t_jac = Tensor::upload(ctx, Shape::new(nc, 1, h, w), &jac).unwrap();
    let t_code = Tensor::upload(ctx, Shape::new(1, nc, 1, 1), &code).unwrap();
    let out = poisoned(Shape::new(1, 1, h, w));
    let mut rec = ctx.recorder("test");
    record_decode_proximity(ctx, &mut rec, &t_p0, &t_jac, &t_code, &out).unwrap();
    rec.submit();
    assert_close("decoded proximity", &out.download(ctx).unwrap(), &decode_proximity_ref(&p0, &jac, &code), 1e-5);
}
