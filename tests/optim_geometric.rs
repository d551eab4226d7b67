//! The sparse geometric factor's kernel against its f64 reference on fresh random inputs (outputs
//! poisoned first), with and without DSO's energy rule and the uncertainty term, and the
//! reference's two-code Jacobian against central finite differences. Tolerance 1e-3 relative over
//! samples valid in both (f32 warps).

mod common;

use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::{Intrinsics, Pose};
use codemapping::optim::geometric::*;
use codemapping::optim::photometric::PairParams;
use codemapping::optim::{Energies, EnergyRef, FactorOutputs};
use common::*;
use glam::{DQuat, DVec3};

struct Case {
    p0_i: Vec<f32>,
    jac_i: Vec<f32>,
    code_i: Vec<f32>,
    p0_j: Vec<f32>,
    jac_j: Vec<f32>,
    code_j: Vec<f32>,
    pair: PairParams,
}

fn smooth(rng: &mut Rng, n: usize, w: usize, amp: f32, base: f32) -> Vec<f32> {
    let (a, b, c) = (rng.uniform(0.02, 0.15), rng.uniform(0.02, 0.15), rng.uniform(0.0, 6.0));
    (0..n).map(|i| base + amp * ((a * (i % w) as f32 + c).sin() * (b * ((i / w) % 1000) as f32).cos())).collect()
}

fn case(rng: &mut Rng, h: usize, w: usize, nc: usize) -> Case {
    let k = Intrinsics::new(0.9 * w as f64, 0.9 * w as f64, w as f64 / 2.0, h as f64 / 2.0, w as u32, h as u32).unwrap();
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let t_wj = Pose::from_quat_translation(DQuat::from_rotation_x(0.02), DVec3::new(0.1, -0.03, 0.05)).unwrap();
    Case {
        p0_i: smooth(rng, h * w, w, 0.1, 0.5),
        jac_i: smooth(rng, nc * h * w, w, 0.02, 0.0),
        code_i: rng.vec(nc, -1.0, 1.0),
        p0_j: smooth(rng, h * w, w, 0.1, 0.5),
        jac_j: smooth(rng, nc * h * w, w, 0.02, 0.0),
        code_j: rng.vec(nc, -1.0, 1.0),
        pair: PairParams::new(&t_wi, &t_wj, &k, 2.0, 0.05).unwrap().with_weight(2.5).unwrap(),
    }
}

/// With and without the uncertainty term (random log b of both keyframes, so that its weights
/// range from near 1 to near 0).
#[test]
fn geometric_factor_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("geometric_factor_matches_reference");
    for &(h, w, nc, step, with_uncertainty) in &[(48usize, 64usize, 32usize, 4usize, false), (23, 41, 5, 3, false), (48, 64, 32, 4, true), (23, 41, 5, 3, true)]
    {
        let c = case(&mut rng, h, w, nc);
        let (log_b_i, log_b_j) = (rng.vec(h * w, -8.0, -2.0), rng.vec(h * w, -8.0, -2.0));
        let sigma = 0.03;
        let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
        let samples = (sw * sh) as usize;
        let lvl = Shape::new(1, 1, h as u32, w as u32);
        let jac = Shape::new(nc as u32, 1, h as u32, w as u32);
        let code = Shape::new(1, nc as u32, 1, 1);
        let up = |s: Shape, v: &[f32]| Tensor::upload(ctx, s, v).unwrap();
        let (p0_i, jac_i, code_i) = (up(lvl, &c.p0_i), up(jac, &c.jac_i), up(code, &c.code_i));
        let (p0_j, jac_j, code_j) = (up(lvl, &c.p0_j), up(jac, &c.jac_j), up(code, &c.code_j));
        let pair = c.pair.upload(ctx).unwrap();
        let rows = poisoned(Shape::new(1, 1, samples as u32, 2 * nc as u32));
        let res = poisoned(Shape::new(1, 1, 1, samples as u32));
        let wts = poisoned(Shape::new(1, 1, 1, samples as u32));
        let inp = GeometricInputs { p0_i: &p0_i, jac_i: &jac_i, code_i: &code_i, p0_j: &p0_j, jac_j: &jac_j, code_j: &code_j, p0_at_code: false };
        let (log_b_i_t, log_b_j_t) = (up(lvl, &log_b_i), up(lvl, &log_b_j));
        let uncertainty = with_uncertainty.then_some(GeometricUncertainty { log_b_i: &log_b_i_t, log_b_j: &log_b_j_t, sigma });
        let mut rec = ctx.recorder("test");
        record_geometric(ctx, &mut rec, &inp, &pair, step as u32, None, uncertainty, &FactorOutputs { rows: &rows, res: &res, wts: &wts }).unwrap();
        rec.submit();
        let (g_rows, g_res, g_wts) = (rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
        let uncertainty_ref = with_uncertainty.then_some(GeometricUncertaintyRef { log_b_i: &log_b_i, log_b_j: &log_b_j, sigma });
        let (r_rows, r_res, r_wts, _) =
            geometric_kept_ref(&c.p0_i, &c.jac_i, &c.code_i, &c.p0_j, &c.jac_j, &c.code_j, &c.pair, h, w, step, EnergyRef::Off, uncertainty_ref);
        if with_uncertainty {
            // The term must matter: weights well below the Huber weights without it, and not all alike.
            let (_, _, plain) = geometric_ref(&c.p0_i, &c.jac_i, &c.code_i, &c.p0_j, &c.jac_j, &c.code_j, &c.pair, h, w, step);
            let ratios: Vec<f32> = (0..samples).filter(|&s| plain[s] > 0.0).map(|s| r_wts[s] / plain[s]).collect();
            let (lo, hi) = ratios.iter().fold((f32::MAX, 0.0f32), |(lo, hi), &r| (lo.min(r), hi.max(r)));
            assert!(lo < 0.2 && hi > 0.5, "uncertainty factors span {lo}..{hi}: the test needs both kinds");
        }
        assert!(g_rows.iter().chain(&g_res).chain(&g_wts).all(|v| v.is_finite()), "every output written");
        let both: Vec<usize> = (0..samples).filter(|&s| g_wts[s] > 0.0 && r_wts[s] > 0.0).collect();
        let differ = (0..samples).filter(|&s| (g_wts[s] > 0.0) != (r_wts[s] > 0.0)).count();
        assert!(both.len() > samples / 2, "only {} of {samples} samples valid", both.len());
        assert!(differ <= samples / 200 + 1, "{differ} samples differ in validity");
        let pick = |v: &[f32], n: usize| -> Vec<f32> { both.iter().flat_map(|&s| v[s * n..(s + 1) * n].to_vec()).collect() };
        assert_close("residuals", &pick(&g_res, 1), &pick(&r_res, 1), 1e-3);
        assert_close("weights", &pick(&g_wts, 1), &pick(&r_wts, 1), 1e-3);
        assert_close("rows", &pick(&g_rows, 2 * nc), &pick(&r_rows, 2 * nc), 1e-3);
    }
}

/// DSO's rule in the geometric factor: the level's samples are those valid at its first system;
/// one not valid now keeps its accepted energy (r = sqrt(e_lin), w = 1, a zero row), one outside
/// the set is zero even where valid; every sample's energy is written for the next step, and a
/// kept step's energies become the accepted ones first. Against the reference, with the last step
/// kept and undone and at a first system, on a motion that takes many samples out of the image.
#[test]
fn out_of_bounds_samples_keep_their_geometric_energy() {
    let ctx = ctx();
    let mut rng = Rng::fresh("out_of_bounds_samples_keep_their_geometric_energy");
    let (h, w, nc, step) = (48usize, 64usize, 6usize, 2usize);
    let mut c = case(&mut rng, h, w, nc);
    let k = Intrinsics::new(0.9 * w as f64, 0.9 * w as f64, w as f64 / 2.0, h as f64 / 2.0, w as u32, h as u32).unwrap();
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let t_wj = Pose::from_quat_translation(DQuat::from_rotation_y(0.05), DVec3::new(0.6, -0.1, 0.05)).unwrap();
    c.pair = PairParams::new(&t_wi, &t_wj, &k, 2.0, 0.05).unwrap().with_weight(2.5).unwrap();
    let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
    let m = (sw * sh) as usize;
    let (.., wts_now) = geometric_ref(&c.p0_i, &c.jac_i, &c.code_i, &c.p0_j, &c.jac_j, &c.code_j, &c.pair, h, w, step);
    let invalid = wts_now.iter().filter(|&&v| v == 0.0).count();
    assert!(invalid > m / 5 && invalid < m * 4 / 5, "the motion leaves {invalid} of {m} samples out");
    let lvl = Shape::new(1, 1, h as u32, w as u32);
    let jac = Shape::new(nc as u32, 1, h as u32, w as u32);
    let code = Shape::new(1, nc as u32, 1, 1);
    let plane = Shape::new(1, 1, 1, m as u32);
    let up = |s: Shape, v: &[f32]| Tensor::upload(ctx, s, v).unwrap();
    let (p0_i, jac_i, code_i) = (up(lvl, &c.p0_i), up(jac, &c.jac_i), up(code, &c.code_i));
    let (p0_j, jac_j, code_j) = (up(lvl, &c.p0_j), up(jac, &c.jac_j), up(code, &c.code_j));
    let pair = c.pair.upload(ctx).unwrap();
    let inp = GeometricInputs { p0_i: &p0_i, jac_i: &jac_i, code_i: &code_i, p0_j: &p0_j, jac_j: &jac_j, code_j: &code_j, p0_at_code: false };
    // (the last step kept, the level's first system); a tenth of the samples outside the set (-1).
    for (kept, first) in [(false, false), (true, false), (false, true)] {
        let energies = |rng: &mut Rng| -> Vec<f32> { (0..m).map(|_| if rng.uniform(0.0, 1.0) < 0.1 { -1.0 } else { rng.uniform(0.0, 0.01) }).collect() };
        let (e_lin, trial_prev) = (energies(&mut rng), energies(&mut rng));
        let (e_lin_t, trial_t) = (up(plane, &e_lin), up(plane, &trial_prev));
        let state_t = up(Shape::new(1, 1, 1, 9), &[0.0, 0.0, if kept { 1.0 } else { 0.0 }, if first { 0.0 } else { 3.0 }, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let (rows, res, wts) = (poisoned(Shape::new(1, 1, m as u32, 2 * nc as u32)), poisoned(plane), poisoned(plane));
        let mut rec = ctx.recorder("test");
        let energy = Energies { e_lin: &e_lin_t, trial: &trial_t, state: &state_t };
        record_geometric(ctx, &mut rec, &inp, &pair, step as u32, Some(energy), None, &FactorOutputs { rows: &rows, res: &res, wts: &wts }).unwrap();
        rec.submit();
        let lin = if kept { &trial_prev } else { &e_lin };
        let state = if first { EnergyRef::FirstSystem } else { EnergyRef::Accepted(lin) };
        let (r_rows, r_res, r_wts, r_trial) = geometric_kept_ref(&c.p0_i, &c.jac_i, &c.code_i, &c.p0_j, &c.jac_j, &c.code_j, &c.pair, h, w, step, state, None);
        assert_close(&format!("accepted energies after the step (kept {kept})"), &e_lin_t.download(ctx).unwrap(), lin, 0.0);
        let (g_rows, g_res, g_wts, g_trial) =
            (rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap(), trial_t.download(ctx).unwrap());
        assert!(g_rows.iter().chain(&g_res).chain(&g_wts).chain(&g_trial).all(|v| v.is_finite()), "every output written");
        // Samples whose f32 warp lands on the other side of a border than the f64 one differ in
        // validity, and so in everything: allow a few, hold the rest to the reference.
        let close = |a: f32, b: f32| (a - b).abs() <= 1e-3 * a.abs().max(b.abs()) + 1e-7;
        let agree = |s: usize| {
            close(g_res[s], r_res[s])
                && close(g_wts[s], r_wts[s])
                && close(g_trial[s], r_trial[s])
                && (0..2 * nc).all(|q| close(g_rows[s * 2 * nc + q], r_rows[s * 2 * nc + q]))
        };
        let differ = (0..m).filter(|&s| !agree(s)).count();
        assert!(differ <= m / 200 + 1, "{differ} of {m} samples differ from the reference (kept {kept}, first {first})");
        let kept_energy = (0..m).filter(|&s| r_wts[s] == 1.0 && r_rows[s * 2 * nc..(s + 1) * 2 * nc].iter().all(|&v| v == 0.0) && r_trial[s] >= 0.0).count();
        let outside = r_trial.iter().filter(|&&v| v == -1.0).count();
        if first {
            assert_eq!(outside, invalid, "at a first system the set is the valid samples");
        } else {
            assert!(kept_energy > m / 10 && outside >= m / 20, "{kept_energy} samples keep their energy, {outside} are outside the set, of {m}");
        }
    }
}

#[test]
fn reference_jacobian_matches_finite_differences() {
    let mut rng = Rng::fresh("geometric reference_jacobian_matches_finite_differences");
    let (h, w, nc, step) = (40usize, 56usize, 3usize, 3usize);
    let c = case(&mut rng, h, w, nc);
    let eval = |ci: &[f32], cj: &[f32]| geometric_ref(&c.p0_i, &c.jac_i, ci, &c.p0_j, &c.jac_j, cj, &c.pair, h, w, step);
    let (rows, _, wts) = eval(&c.code_i, &c.code_j);
    let eps = 1e-3f32;
    let (mut checked, mut off) = (0, 0);
    for which in 0..2 {
        for k in 0..nc {
            let bump = |sign: f32| {
                let (mut ci, mut cj) = (c.code_i.clone(), c.code_j.clone());
                if which == 0 {
                    ci[k] += sign * eps
                } else {
                    cj[k] += sign * eps
                }
                eval(&ci, &cj)
            };
            let ((_, rp, wp), (_, rm, wm)) = (bump(1.0), bump(-1.0));
            for s in 0..wts.len() {
                if wts[s] == 0.0 || wp[s] == 0.0 || wm[s] == 0.0 {
                    continue;
                }
                let fd = (rp[s] as f64 - rm[s] as f64) / (2.0 * eps as f64);
                let an = rows[s * 2 * nc + which * nc + k] as f64;
                checked += 1;
                // A finite difference across a bilinear cell edge averages two slopes: allow a few.
                if (fd - an).abs() > 1e-5 + 1e-2 * an.abs() {
                    off += 1;
                }
            }
        }
    }
    assert!(checked > 500, "only {checked} derivatives checked");
    assert!(off * 50 <= checked, "{off} of {checked} derivatives disagree with finite differences");
}

#[test]
fn bad_step_is_an_error() {
    let ctx = ctx();
    let t = Tensor::empty(ctx, Shape::new(1, 1, 8, 8));
    let inp = GeometricInputs { p0_i: &t, jac_i: &t, code_i: &t, p0_j: &t, jac_j: &t, code_j: &t, p0_at_code: false };
    let out = FactorOutputs { rows: &t, res: &t, wts: &t };
    let mut rec = ctx.recorder("test");
    let e = record_geometric(ctx, &mut rec, &inp, &t, 0, None, None, &out).unwrap_err().to_string();
    assert!(e.contains("geometric factor step") && e.contains("0 on a 8x8 level (1 to 8)"), "{e}");
    let e = record_geometric(ctx, &mut rec, &inp, &t, 9, None, None, &out).unwrap_err().to_string();
    assert!(e.contains("geometric factor step") && e.contains("9 on a 8x8 level (1 to 8)"), "{e}");
    // The uncertainty term's inputs.
    let (jac, code) = (Tensor::empty(ctx, Shape::new(2, 1, 8, 8)), Tensor::empty(ctx, Shape::new(1, 2, 1, 1)));
    let pair = Tensor::empty(ctx, Shape::new(1, 1, 1, 20));
    let inp = GeometricInputs { p0_i: &t, jac_i: &jac, code_i: &code, p0_j: &t, jac_j: &jac, code_j: &code, p0_at_code: false };
    let (rows, plane) = (Tensor::empty(ctx, Shape::new(1, 1, 16, 4)), Tensor::empty(ctx, Shape::new(1, 1, 1, 16)));
    let out = FactorOutputs { rows: &rows, res: &plane, wts: &plane };
    let small = Tensor::empty(ctx, Shape::new(1, 1, 4, 4));
    let e = record_geometric(ctx, &mut rec, &inp, &pair, 2, None, Some(GeometricUncertainty { log_b_i: &t, log_b_j: &small, sigma: 0.01 }), &out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("geometric factor uncertainty") && e.contains("log b of j"), "{e}");
    let e = record_geometric(ctx, &mut rec, &inp, &pair, 2, None, Some(GeometricUncertainty { log_b_i: &t, log_b_j: &t, sigma: 0.0 }), &out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("geometric uncertainty sigma") && e.contains("must be finite and > 0"), "{e}");
}

/// A window asked for an uncertainty term whose keyframes carry no log b is an error naming the
/// term, not a window weighed without it.
#[test]
fn uncertainty_terms_without_log_b_are_errors() {
    use codemapping::optim::gauss_newton::{record_gauss_newton, GaussNewtonOptions, KeyframeLevel, WindowPair};
    let ctx = ctx();
    let (h, w, nc) = (16u32, 16u32, 2u32);
    let k = Intrinsics::new(16.0, 16.0, 7.5, 7.5, w, h).unwrap();
    let pose = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let other = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(0.1, 0.0, 0.0)).unwrap();
    let img = Tensor::empty(ctx, Shape::new(1, 3, h, w));
    let p0 = Tensor::empty(ctx, Shape::new(1, 1, h, w));
    let jac = Tensor::empty(ctx, Shape::new(nc, 1, h, w));
    let (code_i, code_j) = (Tensor::empty(ctx, Shape::new(1, nc, 1, 1)), Tensor::empty(ctx, Shape::new(1, nc, 1, 1)));
    let window = [
        KeyframeLevel { pose, intrinsics: k, image: &img, prox0: &p0, jacobian: &jac, code: &code_i, log_b: None, keypoints: None },
        KeyframeLevel { pose: other, intrinsics: k, image: &img, prox0: &p0, jacobian: &jac, code: &code_j, log_b: None, keypoints: None },
    ];
    let pairs = [WindowPair { i: 0, j: 1, matches: None }];
    let geometric = GaussNewtonOptions { geometric_step: Some(4), geometric_uncertainty: Some(0.01), photometric_weight: 0.0, ..Default::default() };
    let photometric = GaussNewtonOptions { photometric_uncertainty: Some(0.02), ..Default::default() };
    for (options, want) in [(geometric, "geometric uncertainty"), (photometric, "photometric uncertainty")] {
        let mut rec = ctx.recorder("test");
        let e = record_gauss_newton(ctx, &mut rec, &window, &pairs, &options).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains(want) && e.contains("log b"), "{want}: {e:?}");
    }
}

/// The window decodes each keyframe's proximity once per system and the geometric kernel reads
/// both (`p0_at_code`): the same bits as when it decodes them itself (with the uncertainty term).
#[test]
fn geometric_factor_reads_the_decoded_proximity_as_it_decodes_it() {
    use codemapping::optim::decode::record_decode_proximity;
    let ctx = ctx();
    let mut rng = Rng::fresh("geometric_factor_reads_the_decoded_proximity_as_it_decodes_it");
    let (h, w, nc, step) = (48usize, 64usize, 32usize, 4usize);
    let c = case(&mut rng, h, w, nc);
    let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
    let samples = (sw * sh) as usize;
    let lvl = Shape::new(1, 1, h as u32, w as u32);
    let up = |s: Shape, v: &[f32]| Tensor::upload(ctx, s, v).unwrap();
    let jac = Shape::new(nc as u32, 1, h as u32, w as u32);
    let code = Shape::new(1, nc as u32, 1, 1);
    let (p0_i, jac_i, code_i) = (up(lvl, &c.p0_i), up(jac, &c.jac_i), up(code, &c.code_i));
    let (p0_j, jac_j, code_j) = (up(lvl, &c.p0_j), up(jac, &c.jac_j), up(code, &c.code_j));
    let (log_b_i, log_b_j) = (up(lvl, &rng.vec(h * w, -8.0, -2.0)), up(lvl, &rng.vec(h * w, -8.0, -2.0)));
    let (at_i, at_j) = (poisoned(lvl), poisoned(lvl));
    let pair = c.pair.upload(ctx).unwrap();
    let mut rec = ctx.recorder("test");
    record_decode_proximity(ctx, &mut rec, &p0_i, &jac_i, &code_i, &at_i).unwrap();
    record_decode_proximity(ctx, &mut rec, &p0_j, &jac_j, &code_j, &at_j).unwrap();
    rec.submit();
    let run = |decoded: bool| -> Vec<Vec<f32>> {
        let (pi, pj) = if decoded { (&at_i, &at_j) } else { (&p0_i, &p0_j) };
        let inp = GeometricInputs { p0_i: pi, jac_i: &jac_i, code_i: &code_i, p0_j: pj, jac_j: &jac_j, code_j: &code_j, p0_at_code: decoded };
        let rows = poisoned(Shape::new(1, 1, samples as u32, 2 * nc as u32));
        let (res, wts) = (poisoned(Shape::new(1, 1, 1, samples as u32)), poisoned(Shape::new(1, 1, 1, samples as u32)));
        let uncertainty = Some(GeometricUncertainty { log_b_i: &log_b_i, log_b_j: &log_b_j, sigma: 0.03 });
        let mut rec = ctx.recorder("test");
        record_geometric(ctx, &mut rec, &inp, &pair, step as u32, None, uncertainty, &FactorOutputs { rows: &rows, res: &res, wts: &wts }).unwrap();
        rec.submit();
        vec![rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap()]
    };
    let (own, read) = (run(false), run(true));
    assert!(own[2].iter().filter(|&&w| w > 0.0).count() > samples / 2, "too few valid samples for the test to mean anything");
    for (name, (a, b)) in ["rows", "residuals", "weights"].iter().zip(own.iter().zip(&read)) {
        assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "{name} differ when the kernel reads the decoded proximity");
    }
}
