//! The point factor's kernel against its f64 reference on fresh random keypoints (outputs
//! poisoned first), at level 0 and 1; the factor alone through the optimiser; and the keypoints a
//! keyframe's observations give. Tolerance 1e-3 relative.

mod common;

use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::{Intrinsics, Observation, Pose};
use codemapping::optim::gauss_newton::{record_gauss_newton, GaussNewtonOptions, KeyframeLevel, WindowPair};
use codemapping::optim::photometric::{image_level_ref, PairParams};
use codemapping::optim::points::*;
use codemapping::optim::FactorOutputs;
use common::*;
use glam::{DQuat, DVec3};

#[test]
fn point_factor_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("point_factor_matches_reference");
    for &(h, w, nc, np, level) in &[(48usize, 64usize, 32usize, 300usize, 0u32), (24, 32, 7, 51, 1)] {
        let jac = rng.vec(nc * h * w, -0.02, 0.02);
        let code = rng.vec(nc, -1.0, 1.0);
        let (w0, h0) = ((w << level) as f32, (h << level) as f32);
        // Some outside the image.
        let keypoints: Vec<[f32; 2]> = (0..np).map(|_| [rng.uniform(-2.0, w0 + 2.0), rng.uniform(-2.0, h0 + 2.0)]).collect();
        let k = Intrinsics::new(0.9 * w as f64, 0.9 * w as f64, w as f64 / 2.0, h as f64 / 2.0, w as u32, h as u32).unwrap();
        let pose = Pose::from_quat_translation(DQuat::from_rotation_z(0.3), DVec3::new(0.1, 0.05, -0.02)).unwrap();
        let params = PairParams::new(&pose, &pose, &k, 2.0, 0.01).unwrap().with_weight(3.0).unwrap().at_level(level);
        let up = |s: Shape, v: &[f32]| Tensor::upload(ctx, s, v).unwrap();
        let jac_t = up(Shape::new(nc as u32, 1, h as u32, w as u32), &jac);
        let code_t = up(Shape::new(1, nc as u32, 1, 1), &code);
        let keypoints_t = upload_keypoints(ctx, &keypoints).unwrap().expect("keypoints");
        // Padded with keypoints outside the image to a multiple of KEYPOINTS_PADDING.
        let n = np.next_multiple_of(KEYPOINTS_PADDING);
        assert_eq!(keypoints_t.shape.numel(), 2 * n);
        let params_t = params.upload(ctx).unwrap();
        let (rows, res, wts) =
            (poisoned(Shape::new(1, 1, n as u32, nc as u32)), poisoned(Shape::new(1, 1, 1, n as u32)), poisoned(Shape::new(1, 1, 1, n as u32)));
        let mut rec = ctx.recorder("test");
        record_points(ctx, &mut rec, &jac_t, &code_t, &keypoints_t, &params_t, &FactorOutputs { rows: &rows, res: &res, wts: &wts }).unwrap();
        rec.submit();
        let (g_rows, g_res, g_wts) = (rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
        let (r_rows, r_res, r_wts) = points_ref(&jac, &code, &keypoints, &params, h, w);
        assert!(g_rows.iter().chain(&g_res).chain(&g_wts).all(|v| v.is_finite()), "every output written");
        let valid = r_wts.iter().filter(|&&v| v > 0.0).count();
        assert!(valid > np / 2 && valid < np, "{valid} of {np} keypoints valid: the test needs both kinds");
        // Large residuals are down-weighted by Huber, small ones not: the test needs both too.
        assert!(r_wts.iter().any(|&v| v > 0.0 && v < 3.0) && r_wts.contains(&3.0), "Huber weights not exercised");
        assert!(g_wts[np..].iter().chain(&g_res[np..]).chain(&g_rows[np * nc..]).all(|&v| v == 0.0), "the padding is zero");
        assert_close("residuals", &g_res[..np], &r_res, 1e-3);
        assert_close("weights", &g_wts[..np], &r_wts, 1e-3);
        assert_close("rows", &g_rows[..np * nc], &r_rows, 1e-3);
    }
}

/// Photometric weight 0, no prior: the point factor alone takes a moved code back to the
/// single-view depth at the keypoints (code 0, the Jacobian there having full rank), and a
/// keyframe without keypoints keeps its code.
#[test]
fn the_point_factor_holds_the_depth_at_the_keypoints() {
    let ctx = ctx();
    let mut rng = Rng::fresh("the_point_factor_holds_the_depth_at_the_keypoints");
    let (h, w, nc) = (48usize, 64usize, 4usize);
    let k = Intrinsics::new(60.0, 60.0, 31.5, 23.5, w as u32, h as u32).unwrap();
    let p0 = rng.vec(h * w, 0.4, 0.6);
    let jac = rng.vec(nc * h * w, -0.03, 0.03);
    let c_start = rng.vec(nc, -1.0, 1.0);
    let keypoints: Vec<[f32; 2]> = (0..200).map(|n| [(1 + (n * 7) % (w - 2)) as f32 + 0.3, (1 + (n * 13) % (h - 2)) as f32 + 0.6]).collect();
    let keypoints_t = upload_keypoints(ctx, &keypoints).unwrap().expect("keypoints");
    let pose = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let other = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(0.1, 0.0, 0.0)).unwrap();
    let img = Tensor::upload(ctx, Shape::new(1, 3, h as u32, w as u32), &image_level_ref(&vec![0.5; h * w], h, w)).unwrap();
    let p0_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &p0).unwrap();
    let jac_t = Tensor::upload(ctx, Shape::new(nc as u32, 1, h as u32, w as u32), &jac).unwrap();
    let code_shape = Shape::new(1, nc as u32, 1, 1);
    for weight in [100.0, 0.0] {
        let (code_i, code_j) = (Tensor::upload(ctx, code_shape, &c_start).unwrap(), Tensor::upload(ctx, code_shape, &c_start).unwrap());
        let window = [
            KeyframeLevel { pose, intrinsics: k, image: &img, prox0: &p0_t, jacobian: &jac_t, code: &code_i, log_b: None, keypoints: Some(&keypoints_t) },
            KeyframeLevel { pose: other, intrinsics: k, image: &img, prox0: &p0_t, jacobian: &jac_t, code: &code_j, log_b: None, keypoints: None },
        ];
        let options = GaussNewtonOptions {
            iterations: 10,
            prior: 0.0,
            photometric_weight: 0.0,
            reprojection_weight: 0.0,
            point_weight: weight,
            point_huber: 1.0,
            ..Default::default()
        };
        let mut rec = ctx.recorder("gauss-newton");
        record_gauss_newton(ctx, &mut rec, &window, &[WindowPair { i: 0, j: 1, matches: None }], &options).unwrap();
        rec.submit();
        let (ci, cj) = (code_i.download(ctx).unwrap(), code_j.download(ctx).unwrap());
        let moved = |c: &[f32]| c.iter().zip(&c_start).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        if weight > 0.0 {
            assert!(ci.iter().all(|&v| v.abs() < 1e-3), "code {ci:?}, from {c_start:?}: not back at 0");
        } else {
            assert!(moved(&ci) < 1e-3, "without the factor nothing holds the code, and it moved: {ci:?} from {c_start:?}");
        }
        assert!(moved(&cj) < 1e-3, "keyframe j has no keypoints, and its code moved: {cj:?} from {c_start:?}");
    }
}

#[test]
fn observations_become_keypoints_and_bad_keypoints_are_errors() {
    let ctx = ctx();
    let obs = |u: f32, depth: f32| Observation { landmark_id: 0, u, v: 2.0, depth_z: depth, reprojection_error_px: 0.0 };
    let keypoints = factor_keypoints(&[obs(1.0, 2.0), obs(3.0, 0.0), obs(4.0, f32::NAN), obs(f32::INFINITY, 1.0), obs(5.0, 6.0)]);
    assert_eq!(keypoints, vec![[1.0, 2.0], [5.0, 2.0]], "depths <= 0 or not finite, and pixels not finite, are left out");
    assert!(upload_keypoints(ctx, &[]).unwrap().is_none(), "no keypoints, no tensor");
    let e = upload_keypoints(ctx, &[[1.0, f32::NAN]]).unwrap_err().to_string();
    assert!(e.contains("factor keypoint 0") && e.contains("not finite"), "{e}");
    let t = Tensor::empty(ctx, Shape::new(1, 1, 8, 8));
    let odd = Tensor::empty(ctx, Shape::new(1, 1, 1, 5));
    let mut rec = ctx.recorder("test");
    let e = record_points(ctx, &mut rec, &t, &t, &odd, &t, &FactorOutputs { rows: &t, res: &t, wts: &t }).unwrap_err().to_string();
    assert!(e.contains("factor keypoints") && e.contains("2 per keypoint"), "{e}");
}
