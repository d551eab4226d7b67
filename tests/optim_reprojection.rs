//! The reprojection factor's kernel against its f64 reference on fresh random matches (outputs
//! poisoned first), the reference's Jacobian against central finite differences, and matching by
//! landmark id. Tolerance 1e-3 relative over matches valid in both.

mod common;

use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::{Intrinsics, Observation, Pose};
use codemapping::optim::photometric::PairParams;
use codemapping::optim::reprojection::*;
use codemapping::optim::FactorOutputs;
use common::*;
use glam::{DQuat, DVec3};

/// p0, J, code, matches, pair parameters.
type Setup = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<[f32; 4]>, PairParams);

fn setup(rng: &mut Rng, h: usize, w: usize, nc: usize, nm: usize, level: u32) -> Setup {
    let p0: Vec<f32> = (0..h * w).map(|i| 0.45 + 0.1 * ((i % w) as f32 * 0.1).sin()).collect();
    let jac: Vec<f32> = (0..nc * h * w).map(|i| 0.02 * ((i % w) as f32 * 0.07 + (i / (h * w)) as f32).cos()).collect();
    let code = rng.vec(nc, -1.0, 1.0);
    let (w0, h0) = ((w << level) as f32, (h << level) as f32);
    let matches: Vec<[f32; 4]> =
        (0..nm).map(|_| [rng.uniform(-2.0, w0 + 2.0), rng.uniform(-2.0, h0 + 2.0), rng.uniform(0.0, w0), rng.uniform(0.0, h0)]).collect();
    let k = Intrinsics::new(0.9 * w as f64, 0.9 * w as f64, w as f64 / 2.0, h as f64 / 2.0, w as u32, h as u32).unwrap();
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let t_wj = Pose::from_quat_translation(DQuat::from_rotation_z(0.03), DVec3::new(0.1, 0.05, -0.02)).unwrap();
    let pair = PairParams::new(&t_wi, &t_wj, &k, 2.0, 3.0).unwrap().with_weight(0.5).unwrap().at_level(level);
    (p0, jac, code, matches, pair)
}

#[test]
fn reprojection_factor_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("reprojection_factor_matches_reference");
    for &(h, w, nc, nm, level) in &[(48usize, 64usize, 32usize, 300usize, 0u32), (24, 32, 7, 51, 1)] {
        let (p0, jac, code, matches, pair) = setup(&mut rng, h, w, nc, nm, level);
        let up = |s: Shape, v: &[f32]| Tensor::upload(ctx, s, v).unwrap();
        let p0_t = up(Shape::new(1, 1, h as u32, w as u32), &p0);
        let jac_t = up(Shape::new(nc as u32, 1, h as u32, w as u32), &jac);
        let code_t = up(Shape::new(1, nc as u32, 1, 1), &code);
        let m_t = upload_matches(ctx, &matches).unwrap();
        let pair_t = pair.upload(ctx).unwrap();
        let n = 2 * nm as u32;
        let (rows, res, wts) = (poisoned(Shape::new(1, 1, n, nc as u32)), poisoned(Shape::new(1, 1, 1, n)), poisoned(Shape::new(1, 1, 1, n)));
        let mut rec = ctx.recorder("test");
        record_reprojection(ctx, &mut rec, &p0_t, &jac_t, &code_t, &m_t, &pair_t, &FactorOutputs { rows: &rows, res: &res, wts: &wts }).unwrap();
        rec.submit();
        let (g_rows, g_res, g_wts) = (rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
        let (r_rows, r_res, r_wts) = reprojection_ref(&p0, &jac, &code, &matches, &pair, h, w);
        assert!(g_rows.iter().chain(&g_res).chain(&g_wts).all(|v| v.is_finite()));
        let both: Vec<usize> = (0..n as usize).filter(|&s| g_wts[s] > 0.0 && r_wts[s] > 0.0).collect();
        let differ = (0..n as usize).filter(|&s| (g_wts[s] > 0.0) != (r_wts[s] > 0.0)).count();
        assert!(both.len() > n as usize / 2, "only {} of {n} residuals valid", both.len());
        assert!(differ <= 2, "{differ} residuals differ in validity");
        let pick = |v: &[f32], k: usize| -> Vec<f32> { both.iter().flat_map(|&s| v[s * k..(s + 1) * k].to_vec()).collect() };
        assert_close("residuals", &pick(&g_res, 1), &pick(&r_res, 1), 1e-3);
        assert_close("weights", &pick(&g_wts, 1), &pick(&r_wts, 1), 1e-3);
        assert_close("rows", &pick(&g_rows, nc), &pick(&r_rows, nc), 1e-3);
    }
}

#[test]
fn reference_jacobian_matches_finite_differences() {
    let mut rng = Rng::fresh("reprojection reference_jacobian_matches_finite_differences");
    let (h, w, nc) = (40usize, 56usize, 3usize);
    let (p0, jac, code, matches, pair) = setup(&mut rng, h, w, nc, 200, 0);
    let (rows, _, wts) = reprojection_ref(&p0, &jac, &code, &matches, &pair, h, w);
    // Residuals are f32 pixels (up to ~50): a step of 1e-2 keeps their rounding well below the tolerance.
    let eps = 1e-2f32;
    let mut checked = 0;
    for k in 0..nc {
        let (mut plus, mut minus) = (code.clone(), code.clone());
        plus[k] += eps;
        minus[k] -= eps;
        let (_, rp, _) = reprojection_ref(&p0, &jac, &plus, &matches, &pair, h, w);
        let (_, rm, _) = reprojection_ref(&p0, &jac, &minus, &matches, &pair, h, w);
        for s in 0..wts.len() {
            if wts[s] == 0.0 {
                continue;
            }
            let fd = (rp[s] as f64 - rm[s] as f64) / (2.0 * eps as f64);
            let an = rows[s * nc + k] as f64;
            assert!((fd - an).abs() <= 1e-3 + 1e-2 * an.abs(), "residual {s} code {k}: analytic {an} vs finite difference {fd}");
            checked += 1;
        }
    }
    assert!(checked > 200, "only {checked} derivatives checked");
}

#[test]
fn matches_pair_observations_by_landmark() {
    let o = |u: f32, id: u64| Observation { u, v: 1.0, depth_z: 1.0, reprojection_error_px: 0.5, landmark_id: id };
    let obs_i = [o(1.0, 10), o(2.0, 11), o(3.0, 12), o(4.0, 12), o(5.0, 13)];
    let obs_j = [o(20.0, 13), o(21.0, 10), o(22.0, 14), o(23.0, 11), o(24.0, 11)];
    // 10 matches; 11 is twice in j and 12 twice in i (ambiguous); 13 matches; 14 is only in j.
    assert_eq!(matches_by_landmark(&obs_i, &obs_j), vec![[1.0, 1.0, 21.0, 1.0], [5.0, 1.0, 20.0, 1.0]]);
    let e = upload_matches(ctx(), &[[f32::NAN, 0.0, 0.0, 0.0]]).err().expect("a NaN match accepted").to_string();
    assert!(e.contains("invalid match 0") && e.contains("is not finite"), "{e}");
}
