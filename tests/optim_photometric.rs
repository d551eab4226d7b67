//! The photometric factor's kernels against their f64 references on fresh random inputs (outputs
//! poisoned first), and the reference's Jacobian against central finite differences.
//! Tolerances: image level 1e-5; residuals and rows 1e-3 relative to their max over pixels valid in
//! both (f32 warps); validity may differ only where a warp lands within rounding of the border.

mod common;

use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::{Intrinsics, Pose};
use codemapping::optim::geometric::sample_grid;
use codemapping::optim::photometric::*;
use codemapping::optim::warp::warp_ref;
use codemapping::optim::FactorOutputs;
use common::*;
use glam::{DQuat, DVec3};

fn smooth_image(rng: &mut Rng, h: usize, w: usize) -> Vec<f32> {
    let (a, b, c, d) = (rng.uniform(0.02, 0.2), rng.uniform(0.02, 0.2), rng.uniform(0.0, 6.0), rng.uniform(0.0, 6.0));
    (0..h * w)
        .map(|i| {
            let (x, y) = ((i % w) as f32, (i / w) as f32);
            0.5 + 0.25 * (a * x + c).sin() * (b * y + d).cos() + 0.1 * (0.37 * x + 0.11 * y).sin()
        })
        .collect()
}

/// The values of samples `at` of a per-sample buffer with `stride` values per sample.
fn at_samples(v: &[f32], at: &[usize], stride: usize) -> Vec<f32> {
    at.iter().flat_map(|&s| v[s * stride..(s + 1) * stride].to_vec()).collect()
}

fn small_motion(rng: &mut Rng) -> (Pose, Pose) {
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let axis = DVec3::new(rng.uniform(-1.0, 1.0) as f64, rng.uniform(-1.0, 1.0) as f64, rng.uniform(-1.0, 1.0) as f64).normalize();
    let rot = DQuat::from_axis_angle(axis, rng.uniform(0.01, 0.05) as f64);
    let t = DVec3::new(rng.uniform(-0.05, 0.05) as f64, rng.uniform(-0.05, 0.05) as f64, rng.uniform(-0.05, 0.05) as f64);
    (t_wi, Pose::from_quat_translation(rot, t).unwrap())
}

/// Keyframe i and two neighbours j: random smooth images, proximity, basis and code, small random
/// motions; on the host and uploaded (the merged factor's inputs).
struct TwoPairs {
    level_i: Vec<f32>,
    levels_j: Vec<Vec<f32>>,
    p0: Vec<f32>,
    jac: Vec<f32>,
    code: Vec<f32>,
    pairs: Vec<PairParams>,
    li: Tensor,
    ljs: Vec<Tensor>,
    p0_t: Tensor,
    jac_t: Tensor,
    code_t: Tensor,
    pair_ts: Vec<Tensor>,
}

impl TwoPairs {
    fn new(rng: &mut Rng, h: usize, w: usize, nc: usize) -> TwoPairs {
        let ctx = ctx();
        let level_i = image_level_ref(&smooth_image(rng, h, w), h, w);
        let levels_j: Vec<Vec<f32>> = (0..2).map(|_| image_level_ref(&smooth_image(rng, h, w), h, w)).collect();
        let p0: Vec<f32> = rng.vec(h * w, 0.3, 0.7);
        let jac = rng.vec(nc * h * w, -0.01, 0.01);
        let code = rng.vec(nc, -1.0, 1.0);
        let k = Intrinsics::new(0.8 * w as f64, 0.8 * w as f64, w as f64 / 2.0 - 0.3, h as f64 / 2.0 + 0.2, w as u32, h as u32).unwrap();
        let pairs: Vec<PairParams> = (0..2)
            .map(|_| {
                let (t_wi, t_wj) = small_motion(rng);
                PairParams::new(&t_wi, &t_wj, &k, 2.0, 0.05).unwrap()
            })
            .collect();
        let s3 = Shape::new(1, 3, h as u32, w as u32);
        let li = Tensor::upload(ctx, s3, &level_i).unwrap();
        let ljs: Vec<Tensor> = levels_j.iter().map(|l| Tensor::upload(ctx, s3, l).unwrap()).collect();
        let p0_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &p0).unwrap();
        let jac_t = Tensor::upload(ctx, Shape::new(nc as u32, 1, h as u32, w as u32), &jac).unwrap();
        let code_t = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &code).unwrap();
        let pair_ts: Vec<Tensor> = pairs.iter().map(|p| p.upload(ctx).unwrap()).collect();
        TwoPairs { level_i, levels_j, p0, jac, code, pairs, li, ljs, p0_t, jac_t, code_t, pair_ts }
    }
}

#[test]
fn image_level_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("image_level_matches_reference");
    for &(h, w) in &[(48usize, 64usize), (7, 13), (1, 1)] {
        let gray = rng.vec(h * w, 0.0, 1.0);
        let g = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &gray).unwrap();
        let out = poisoned(Shape::new(1, 3, h as u32, w as u32));
        let mut rec = ctx.recorder("test");
        record_image_level(ctx, &mut rec, &g, &out).unwrap();
        rec.submit();
        assert_close(&format!("image level {h}x{w}"), &out.download(ctx).unwrap(), &image_level_ref(&gray, h, w), 1e-5);
    }
}

#[test]
fn photometric_factor_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("photometric_factor_matches_reference");
    // Every pixel, and the level-0 subsampling grids (odd sizes leave partial rows and columns).
    for &(h, w, nc, step) in &[(48usize, 64usize, 32usize, 1usize), (24, 37, 8, 1), (48, 64, 32, 2), (25, 37, 8, 3)] {
        let (img_i, img_j) = (smooth_image(&mut rng, h, w), smooth_image(&mut rng, h, w));
        let level_i = image_level_ref(&img_i, h, w);
        let level_j = image_level_ref(&img_j, h, w);
        let p0: Vec<f32> = rng.vec(h * w, 0.3, 0.7);
        let jac = rng.vec(nc * h * w, -0.01, 0.01);
        let code = rng.vec(nc, -1.0, 1.0);
        let (t_wi, t_wj) = small_motion(&mut rng);
        let k = Intrinsics::new(0.8 * w as f64, 0.8 * w as f64, w as f64 / 2.0 - 0.3, h as f64 / 2.0 + 0.2, w as u32, h as u32).unwrap();
        let pair = PairParams::new(&t_wi, &t_wj, &k, 2.0, 0.05).unwrap();

        let s3 = Shape::new(1, 3, h as u32, w as u32);
        let (li, lj) = (Tensor::upload(ctx, s3, &level_i).unwrap(), Tensor::upload(ctx, s3, &level_j).unwrap());
        let p0_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &p0).unwrap();
        let jac_t = Tensor::upload(ctx, Shape::new(nc as u32, 1, h as u32, w as u32), &jac).unwrap();
        let code_t = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &code).unwrap();
        let pair_t = pair.upload(ctx).unwrap();
        let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
        let n = (sw * sh) as usize;
        assert_eq!((sw as usize, sh as usize), ((w - step / 2).div_ceil(step), (h - step / 2).div_ceil(step)));
        let rows = poisoned(Shape::new(1, 1, n as u32, nc as u32));
        let res = poisoned(Shape::new(1, 1, 1, n as u32));
        let wts = poisoned(Shape::new(1, 1, 1, n as u32));
        let mut rec = ctx.recorder("test");
        let out = FactorOutputs { rows: &rows, res: &res, wts: &wts };
        record_photometric(ctx, &mut rec, &li, &lj, &p0_t, &jac_t, &code_t, &pair_t, step as u32, None, None, &out).unwrap();
        rec.submit();
        let (g_rows, g_res, g_wts) = (rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
        let (r_rows, r_res, r_wts) = photometric_ref(&level_i, &level_j, &p0, &jac, &code, &pair, h, w, step);
        assert_eq!((r_res.len(), r_rows.len()), (n, n * nc));
        if step > 1 {
            // The grid's samples are the full factor's pixels at (step/2 + gx step, step/2 + gy step).
            let (_, full_res, _) = photometric_ref(&level_i, &level_j, &p0, &jac, &code, &pair, h, w, 1);
            let at = |s: usize| full_res[(step / 2 + (s / sw as usize) * step) * w + step / 2 + (s % sw as usize) * step];
            assert!((0..n).all(|s| r_res[s] == at(s)), "step {step}: the reference samples other pixels");
        }

        assert!(g_rows.iter().chain(&g_res).chain(&g_wts).all(|v| v.is_finite()), "every output written and finite");
        let both: Vec<usize> = (0..n).filter(|&p| g_wts[p] > 0.0 && r_wts[p] > 0.0).collect();
        let differ = (0..n).filter(|&p| (g_wts[p] > 0.0) != (r_wts[p] > 0.0)).count();
        assert!(both.len() > n / 2, "only {} of {n} samples valid", both.len());
        assert!(differ <= n / 500 + 1, "{differ} samples differ in validity");
        let pick = |v: &[f32], stride: usize| at_samples(v, &both, stride);
        assert_close("residuals", &pick(&g_res, 1), &pick(&r_res, 1), 1e-3);
        assert_close("weights", &pick(&g_wts, 1), &pick(&r_wts, 1), 1e-3);
        assert_close("jacobian rows", &pick(&g_rows, nc), &pick(&r_rows, nc), 1e-3);
    }
}

/// The merged photometric factor of a keyframe with two neighbours (both pairs summed per sample)
/// against its reference; then its gram reduction against the sum of the two pairs' own systems
/// (rows reduced separately), on the GPU and in the references: one reduction serves both pairs.
#[test]
fn merged_pairs_match_the_sum_of_their_systems() {
    use codemapping::optim::normal_equations::{
        normal_equations_gram_ref, normal_equations_ref, record_normal_equations, record_normal_equations_gram, system_shape,
    };
    let ctx = ctx();
    let mut rng = Rng::fresh("merged_pairs_match_the_sum_of_their_systems");
    for &(h, w, nc, step) in &[(48usize, 64usize, 32usize, 1usize), (25, 37, 8, 3)] {
        let TwoPairs { level_i, levels_j, p0, jac, code, pairs, li, ljs, p0_t, jac_t, code_t, pair_ts } = TwoPairs::new(&mut rng, h, w, nc);
        let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
        let n = (sw * sh) as usize;
        let rows = poisoned(Shape::new(1, 1, n as u32, nc as u32));
        let res = poisoned(Shape::new(1, 1, 1, n as u32));
        let wts = poisoned(Shape::new(1, 1, 1, n as u32));
        let out = FactorOutputs { rows: &rows, res: &res, wts: &wts };
        let rpp = 64;
        let merged = poisoned(system_shape(n as u32, nc as u32, rpp));
        let mut rec = ctx.recorder("test");
        for p in 0..2 {
            let stage = MergeStage { first: p == 0, last: p == 1 };
            record_photometric_merged(ctx, &mut rec, &li, &ljs[p], &p0_t, &jac_t, &code_t, false, &pair_ts[p], step as u32, stage, None, None, None, &out)
                .unwrap();
        }
        record_normal_equations_gram(ctx, &mut rec, &jac_t, &res, &wts, &rows, step as u32, rpp, &merged).unwrap();
        rec.submit();
        let (g_d, g_res, g_wts) = (rows.download_prefix(ctx, n).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
        let pair_refs: Vec<MergedPairRef> =
            levels_j.iter().zip(&pairs).map(|(l, pair)| MergedPairRef { img_j: l, pair, energy: EnergyRef::Off, brightness: None }).collect();
        let (r_d, r_res, r_wts, _) = photometric_merged_ref(&level_i, &pair_refs, &p0, &jac, &code, None, h, w, step);
        assert!(g_d.iter().chain(&g_res).chain(&g_wts).all(|v| v.is_finite()), "every output written and finite");
        // Samples whose validity agrees in both pairs (a warp within rounding of the border may not).
        let valid_ref: Vec<[bool; 2]> = (0..n)
            .map(|s| {
                let mut v = [false; 2];
                for p in 0..2 {
                    v[p] = photometric_ref(&level_i, &levels_j[p], &p0, &jac, &code, &pairs[p], h, w, step).2[s] > 0.0;
                }
                v
            })
            .collect();
        let both: Vec<usize> = (0..n).filter(|&s| valid_ref[s] == [true, true] && g_wts[s] > 0.0).collect();
        assert!(both.len() > n / 3, "only {} of {n} samples valid in both pairs", both.len());
        let pick = |v: &[f32]| at_samples(v, &both, 1);
        assert_close("merged weights W", &pick(&g_wts), &pick(&r_wts), 1e-3);
        // G / W is ill-conditioned where W is small (a flat image gradient): compare G = (G / W) W.
        let g_of = |r: &[f32], wt: &[f32]| -> Vec<f32> { both.iter().map(|&s| r[s] * wt[s]).collect() };
        assert_close("merged gradient sums G", &g_of(&g_res, &g_wts), &g_of(&r_res, &r_wts), 1e-3);
        // D = C - G^2 / W: a difference of similar numbers; held against the cost it completes.
        let c_ref: Vec<f32> = both.iter().map(|&s| r_d[s] + r_res[s] * r_res[s] * r_wts[s]).collect();
        let d_err = both.iter().map(|&s| (g_d[s] - r_d[s]).abs() as f64).fold(0.0, f64::max);
        let c_max = c_ref.iter().map(|&v| v.abs() as f64).fold(1e-30, f64::max);
        assert!(d_err <= 1e-3 * c_max, "D differs by {d_err} (cost per sample up to {c_max})");

        // The gram reference equals the sum of the two pairs' systems (exact algebra, f64).
        let (gh, gg, gc) = normal_equations_gram_ref(&jac, &r_res, &r_wts, &r_d, nc, h, w, step);
        let (mut sh_, mut sg, mut scost) = (vec![0.0f64; nc * nc], vec![0.0f64; nc], 0.0f64);
        let mut pair_systems = Vec::new();
        for p in 0..2 {
            let (rr, re, rw) = photometric_ref(&level_i, &levels_j[p], &p0, &jac, &code, &pairs[p], h, w, step);
            let (hh, g, c) = normal_equations_ref(&rr, &re, &rw, nc);
            sh_.iter_mut().zip(&hh).for_each(|(a, b)| *a += b);
            sg.iter_mut().zip(&g).for_each(|(a, b)| *a += b);
            scost += c;
            pair_systems.push((rr, re, rw));
        }
        let rel = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max) / b.iter().map(|v| v.abs()).fold(1e-30, f64::max);
        assert!(rel(&gh, &sh_) < 1e-4 && rel(&gg, &sg) < 1e-4 && (gc - scost).abs() < 1e-4 * scost, "gram reference vs the pairs' sum");

        // The GPU's merged system against the GPU's two separate systems, summed.
        let mut rec = ctx.recorder("test");
        let separate: Vec<Tensor> = pair_systems
            .iter()
            .map(|(rr, re, rw)| {
                let t = |v: &[f32], shape| Tensor::upload(ctx, shape, v).unwrap();
                let out = poisoned(system_shape(n as u32, nc as u32, rpp));
                let (rows_t, res_t, wts_t) =
                    (t(rr, Shape::new(1, 1, n as u32, nc as u32)), t(re, Shape::new(1, 1, 1, n as u32)), t(rw, Shape::new(1, 1, 1, n as u32)));
                record_normal_equations(ctx, &mut rec, &rows_t, &res_t, &wts_t, nc as u32, rpp, &out).unwrap();
                out
            })
            .collect();
        rec.submit();
        let len = nc * nc + nc + 1;
        let got = merged.download_prefix(ctx, len).unwrap();
        let sum: Vec<f32> = {
            let (a, b) = (separate[0].download_prefix(ctx, len).unwrap(), separate[1].download_prefix(ctx, len).unwrap());
            a.iter().zip(&b).map(|(x, y)| x + y).collect()
        };
        assert_close("merged H", &got[..nc * nc], &sum[..nc * nc], 2e-3);
        assert_close("merged g", &got[nc * nc..nc * nc + nc], &sum[nc * nc..nc * nc + nc], 2e-3);
        assert_close("merged cost", &got[len - 1..], &sum[len - 1..], 2e-3);
    }
}

/// DSO's rule in the merged factor: the level's samples are those valid at its first system;
/// those that are not valid now count their energy at the accepted codes; every sample's energy
/// is written for the next step; a kept step's energies become the accepted ones first. Against
/// the reference, with the last step kept and undone and at a first system, on a motion large
/// enough that many samples leave the image.
#[test]
fn out_of_bounds_samples_keep_their_energy() {
    let ctx = ctx();
    let mut rng = Rng::fresh("out_of_bounds_samples_keep_their_energy");
    let (h, w, nc, step) = (40usize, 56usize, 8usize, 1usize);
    let level_i = image_level_ref(&smooth_image(&mut rng, h, w), h, w);
    let levels_j: Vec<Vec<f32>> = (0..2).map(|_| image_level_ref(&smooth_image(&mut rng, h, w), h, w)).collect();
    let p0: Vec<f32> = rng.vec(h * w, 0.3, 0.7);
    let jac = rng.vec(nc * h * w, -0.01, 0.01);
    let code = rng.vec(nc, -1.0, 1.0);
    let k = Intrinsics::new(0.8 * w as f64, 0.8 * w as f64, w as f64 / 2.0, h as f64 / 2.0, w as u32, h as u32).unwrap();
    let t_wi = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let pairs: Vec<PairParams> = [0.4, -0.3]
        .iter()
        .map(|&x| PairParams::new(&t_wi, &Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(x, 0.05, 0.0)).unwrap(), &k, 2.0, 0.05).unwrap())
        .collect();
    let m = h * w;
    let t = |v: &[f32], shape| Tensor::upload(ctx, shape, v).unwrap();
    let s3 = Shape::new(1, 3, h as u32, w as u32);
    let (li, p0_t) = (t(&level_i, s3), t(&p0, Shape::new(1, 1, h as u32, w as u32)));
    let ljs: Vec<Tensor> = levels_j.iter().map(|l| t(l, s3)).collect();
    let (jac_t, code_t) = (t(&jac, Shape::new(nc as u32, 1, h as u32, w as u32)), t(&code, Shape::new(1, nc as u32, 1, 1)));
    let pair_ts: Vec<Tensor> = pairs.iter().map(|p| p.upload(ctx).unwrap()).collect();
    // (the last step kept, the level's first system); a tenth of the samples outside the set (-1).
    for (kept, first) in [(false, false), (true, false), (false, true)] {
        let plane = Shape::new(1, 1, 1, m as u32);
        let energies = |rng: &mut Rng| -> Vec<f32> { (0..m).map(|_| if rng.uniform(0.0, 1.0) < 0.1 { -1.0 } else { rng.uniform(0.0, 0.01) }).collect() };
        let e_lin: Vec<Vec<f32>> = (0..2).map(|_| energies(&mut rng)).collect();
        let trial_prev: Vec<Vec<f32>> = (0..2).map(|_| energies(&mut rng)).collect();
        let e_lin_t: Vec<Tensor> = e_lin.iter().map(|v| t(v, plane)).collect();
        let trial_t: Vec<Tensor> = trial_prev.iter().map(|v| t(v, plane)).collect();
        let state_t = t(&[0.0, 0.0, if kept { 1.0 } else { 0.0 }, if first { 0.0 } else { 3.0 }, 0.0, 0.0, 0.0, 0.0], Shape::new(1, 1, 1, 8));
        let (rows, res, wts) = (poisoned(Shape::new(1, 1, m as u32, 4)), poisoned(plane), poisoned(plane));
        let out = FactorOutputs { rows: &rows, res: &res, wts: &wts };
        let mut rec = ctx.recorder("test");
        for p in 0..2 {
            let stage = MergeStage { first: p == 0, last: p == 1 };
            let energy = Energies { e_lin: &e_lin_t[p], trial: &trial_t[p], state: &state_t };
            record_photometric_merged(
                ctx,
                &mut rec,
                &li,
                &ljs[p],
                &p0_t,
                &jac_t,
                &code_t,
                false,
                &pair_ts[p],
                step as u32,
                stage,
                Some(energy),
                None,
                None,
                &out,
            )
            .unwrap();
        }
        rec.submit();
        // The accepted energies the kernel should use: the kept step's, or the old ones.
        let lin: Vec<&[f32]> = (0..2).map(|p| if kept { &trial_prev[p][..] } else { &e_lin[p][..] }).collect();
        let refs: Vec<MergedPairRef> = (0..2)
            .map(|p| MergedPairRef {
                img_j: &levels_j[p],
                pair: &pairs[p],
                energy: if first { EnergyRef::FirstSystem } else { EnergyRef::Accepted(lin[p]) },
                brightness: None,
            })
            .collect();
        let (r_d, r_res, r_wts, r_trials) = photometric_merged_ref(&level_i, &refs, &p0, &jac, &code, None, h, w, step);
        let invalid = (0..2)
            .map(|p| photometric_ref(&level_i, &levels_j[p], &p0, &jac, &code, &pairs[p], h, w, step).2.iter().filter(|&&v| v == 0.0).count())
            .collect::<Vec<_>>();
        assert!(invalid.iter().all(|&n| n > m / 10), "the motion leaves too few samples out: {invalid:?} of {m}");
        for p in 0..2 {
            assert_close(&format!("accepted energies after the step (kept {kept}), pair {p}"), &e_lin_t[p].download(ctx).unwrap(), lin[p], 0.0);
            assert_close(&format!("energies now (kept {kept}, first {first}), pair {p}"), &trial_t[p].download(ctx).unwrap(), &r_trials[p], 1e-3);
        }
        // The cost per sample, C = D + G^2 / W, with the kept energies of the samples that left.
        let (g_d, g_res, g_wts) = (rows.download_prefix(ctx, m).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
        let cost = |d: &[f32], r: &[f32], wt: &[f32]| -> Vec<f32> { (0..m).map(|s| d[s] + r[s] * r[s] * wt[s]).collect() };
        assert_close(&format!("cost per sample (kept {kept})"), &cost(&g_d, &g_res, &g_wts), &cost(&r_d, &r_res, &r_wts), 1e-3);
    }
}

/// The uncertainty term of the merged factor against its reference (random log b, two pairs,
/// outputs poisoned), without and with a misregistration: the merged weights W and sums G within
/// 1e-3; the term only lowers weights, and with a sigma far above every |s| b changes nothing.
#[test]
fn the_uncertainty_weight_matches_its_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("the_uncertainty_weight_matches_its_reference");
    let (h, w, nc, step) = (40usize, 56usize, 8usize, 2usize);
    let TwoPairs { level_i, levels_j, p0, jac, code, pairs, li, ljs, p0_t, jac_t, code_t, pair_ts } = TwoPairs::new(&mut rng, h, w, nc);
    let log_b = rng.vec(h * w, -6.0, -2.0);
    let log_b_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &log_b).unwrap();
    let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
    let n = (sw * sh) as usize;
    let pair_refs: Vec<MergedPairRef> =
        levels_j.iter().zip(&pairs).map(|(l, pair)| MergedPairRef { img_j: l, pair, energy: EnergyRef::Off, brightness: None }).collect();
    let (_, _, plain_wts, _) = photometric_merged_ref(&level_i, &pair_refs, &p0, &jac, &code, None, h, w, step);
    // |s| b per sample is about 1e-4 to 1e-1 here: sigma 0.01 weighs them very differently.
    for (sigma, pixels) in [(0.01f32, 0.0f32), (0.01, 0.7), (1e3, 0.0)] {
        let rows = poisoned(Shape::new(1, 1, n as u32, 4));
        let (res, wts) = (poisoned(Shape::new(1, 1, 1, n as u32)), poisoned(Shape::new(1, 1, 1, n as u32)));
        let out = FactorOutputs { rows: &rows, res: &res, wts: &wts };
        let mut rec = ctx.recorder("test");
        for p in 0..2 {
            let stage = MergeStage { first: p == 0, last: p == 1 };
            let uncertainty = Some(Uncertainty { log_b: &log_b_t, sigma, pixels });
            record_photometric_merged(
                ctx,
                &mut rec,
                &li,
                &ljs[p],
                &p0_t,
                &jac_t,
                &code_t,
                false,
                &pair_ts[p],
                step as u32,
                stage,
                None,
                uncertainty,
                None,
                &out,
            )
            .unwrap();
        }
        rec.submit();
        let (g_res, g_wts) = (res.download(ctx).unwrap(), wts.download(ctx).unwrap());
        let (_, r_res, r_wts, _) =
            photometric_merged_ref(&level_i, &pair_refs, &p0, &jac, &code, Some(UncertaintyRef { log_b: &log_b, sigma, pixels }), h, w, step);
        assert!(g_res.iter().chain(&g_wts).all(|v| v.is_finite()), "every output written and finite");
        let both: Vec<usize> = (0..n).filter(|&s| r_wts[s] > 0.0 && g_wts[s] > 0.0 && plain_wts[s] > 0.0).collect();
        assert!(both.len() > n / 3, "only {} of {n} samples valid", both.len());
        let pick = |v: &[f32]| at_samples(v, &both, 1);
        assert_close("weights W", &pick(&g_wts), &pick(&r_wts), 1e-3);
        let g_of = |r: &[f32], wt: &[f32]| -> Vec<f32> { both.iter().map(|&s| r[s] * wt[s]).collect() };
        assert_close("gradient sums G", &g_of(&g_res, &g_wts), &g_of(&r_res, &r_wts), 1e-3);
        let ratio: Vec<f32> = both.iter().map(|&s| r_wts[s] / plain_wts[s]).collect();
        assert!(ratio.iter().all(|&q| q <= 1.0 + 1e-6), "the term raised a weight");
        let lowest = ratio.iter().cloned().fold(f32::INFINITY, f32::min);
        if sigma < 1.0 {
            assert!(lowest < 0.5, "sigma {sigma}: the lowest weight ratio is {lowest}");
        } else {
            assert!(lowest > 0.999, "sigma {sigma}: a weight changed ({lowest})");
            assert_close("weights at a large sigma", &pick(&g_wts), &pick(&plain_wts), 1e-3);
        }
    }
    // A log b of another size than the level is an error naming it.
    let rows = poisoned(Shape::new(1, 1, n as u32, 4));
    let (res, wts) = (poisoned(Shape::new(1, 1, 1, n as u32)), poisoned(Shape::new(1, 1, 1, n as u32)));
    let out = FactorOutputs { rows: &rows, res: &res, wts: &wts };
    let small = Tensor::upload(ctx, Shape::new(1, 1, 2, 2), &[0.0; 4]).unwrap();
    let mut rec = ctx.recorder("test");
    let stage = MergeStage { first: true, last: true };
    let err = record_photometric_merged(
        ctx,
        &mut rec,
        &li,
        &ljs[0],
        &p0_t,
        &jac_t,
        &code_t,
        false,
        &pair_ts[0],
        step as u32,
        stage,
        None,
        Some(Uncertainty { log_b: &small, sigma: 0.02, pixels: 0.0 }),
        None,
        &out,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("photometric factor uncertainty") && err.contains("log b"), "{err}");
}

#[test]
fn reference_jacobian_matches_finite_differences() {
    // On a linear intensity ramp, Sobel/8 is the exact gradient and bilinear sampling is exact, so
    // the analytic rows must equal central differences of the residual (away from the border).
    let mut rng = Rng::fresh("reference_jacobian_matches_finite_differences");
    let (h, w, nc) = (40usize, 56usize, 4usize);
    let ramp: Vec<f32> = (0..h * w).map(|i| 0.2 + 0.004 * (i % w) as f32 + 0.003 * (i / w) as f32).collect();
    let level_j = image_level_ref(&ramp, h, w);
    let level_i = image_level_ref(&smooth_image(&mut rng, h, w), h, w);
    let p0: Vec<f32> = rng.vec(h * w, 0.4, 0.6);
    let jac = rng.vec(nc * h * w, -0.02, 0.02);
    let code = rng.vec(nc, -0.5, 0.5);
    let (t_wi, t_wj) = small_motion(&mut rng);
    let k = Intrinsics::new(45.0, 45.0, 27.5, 19.5, w as u32, h as u32).unwrap();
    let pair = PairParams::new(&t_wi, &t_wj, &k, 2.0, 10.0).unwrap();
    let (rows, res, wts) = photometric_ref(&level_i, &level_j, &p0, &jac, &code, &pair, h, w, 1);
    let eps = 1e-2f32;
    let mut checked = 0;
    for kk in 0..nc {
        let mut plus = code.clone();
        plus[kk] += eps;
        let mut minus = code.clone();
        minus[kk] -= eps;
        let (_, rp, wp) = photometric_ref(&level_i, &level_j, &p0, &jac, &plus, &pair, h, w, 1);
        let (_, rm, wm) = photometric_ref(&level_i, &level_j, &p0, &jac, &minus, &pair, h, w, 1);
        for p in 0..h * w {
            let (x, y) = (p % w, p / w);
            if wts[p] == 0.0 || wp[p] == 0.0 || wm[p] == 0.0 || x < 3 || y < 3 || x + 4 > w || y + 4 > h {
                continue;
            }
            // Sobel is exact on the ramp only away from j's border too (it clamps there).
            let prox = p0[p] as f64 + (0..nc).map(|c| jac[c * h * w + p] as f64 * code[c] as f64).sum::<f64>();
            let uv = warp_ref(&pair, x as f64, y as f64, prox).expect("a valid residual has a warp").uv;
            if uv[0] < 2.0 || uv[1] < 2.0 || uv[0] > (w - 3) as f64 || uv[1] > (h - 3) as f64 {
                continue;
            }
            let fd = (rp[p] as f64 - rm[p] as f64) / (2.0 * eps as f64);
            let an = rows[p * nc + kk] as f64;
            assert!((fd - an).abs() <= 2e-4 + 1e-2 * an.abs(), "pixel {p} code {kk}: analytic {an} vs finite difference {fd}");
            checked += 1;
        }
    }
    assert!(checked > 1000, "only {checked} derivatives checked");
    let _ = res;
}

#[test]
fn bad_pair_parameters_are_errors() {
    let k = Intrinsics::new(50.0, 50.0, 32.0, 24.0, 64, 48).unwrap();
    let p = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    let e = PairParams::new(&p, &p, &k, 0.0, 0.1).unwrap_err().to_string();
    assert!(e.contains("invalid average depth") && e.contains("0 must be finite and > 0"), "{e}");
    let e = PairParams::new(&p, &p, &k, 2.0, f32::NAN).unwrap_err().to_string();
    assert!(e.contains("invalid Huber delta") && e.contains("NaN must be finite and > 0"), "{e}");
}

/// The training twin's photometric factor (weights_tools/factors.py, which fits codes in training
/// with it) against the kernel and its reference: the image levels, residuals, weights and rows of
/// tests/fixtures/photometric_twin.safetensors (`python weights_tools/factors.py --fixture ...`),
/// with the uncertainty term, with an affine brightness, and the twin's brightness fit.
#[test]
fn the_training_twin_matches_the_kernel() {
    use codemapping::net::weights::read_tensor_f32;
    let ctx = ctx();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/photometric_twin.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let get = |name: &str| read_tensor_f32(&st, "photometric_twin", name).unwrap();
    let (gray_i, jac) = (get("gray_i"), get("jac"));
    let (h, w, nc) = (gray_i.shape[0], gray_i.shape[1], jac.shape[0]);
    let (level_i, level_j) = (get("level_i").data, get("level_j").data);
    assert_close("twin image level i", &image_level_ref(&gray_i.data, h, w), &level_i, 1e-5);
    assert_close("twin image level j", &image_level_ref(&get("gray_j").data, h, w), &level_j, 1e-5);
    let (rt, k, params) = (get("rt").data, get("intrinsics").data, get("params").data);
    let pair = PairParams {
        rt: [[rt[0], rt[1], rt[2], rt[3]], [rt[4], rt[5], rt[6], rt[7]], [rt[8], rt[9], rt[10], rt[11]]],
        intrinsics: [k[0], k[1], k[2], k[3]],
        avg_depth: params[0],
        huber_delta: params[1],
        weight: params[2],
        level_scale: 1.0,
    };
    let step = params[3] as usize;
    let (p0, code) = (get("p0").data, get("code").data);
    let (t_res, t_wts, t_rows) = (get("res").data, get("wts").data, get("rows").data);

    let s3 = Shape::new(1, 3, h as u32, w as u32);
    let (li, lj) = (Tensor::upload(ctx, s3, &level_i).unwrap(), Tensor::upload(ctx, s3, &level_j).unwrap());
    let p0_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &p0).unwrap();
    let jac_t = Tensor::upload(ctx, Shape::new(nc as u32, 1, h as u32, w as u32), &jac.data).unwrap();
    let code_t = Tensor::upload(ctx, Shape::new(1, nc as u32, 1, 1), &code).unwrap();
    let pair_t = pair.upload(ctx).unwrap();
    let n = t_res.len();
    let rows = poisoned(Shape::new(1, 1, n as u32, nc as u32));
    let res = poisoned(Shape::new(1, 1, 1, n as u32));
    let wts = poisoned(Shape::new(1, 1, 1, n as u32));
    let mut rec = ctx.recorder("test");
    record_photometric(ctx, &mut rec, &li, &lj, &p0_t, &jac_t, &code_t, &pair_t, step as u32, None, None, &FactorOutputs { rows: &rows, res: &res, wts: &wts })
        .unwrap();
    rec.submit();
    let (r_rows, r_res, r_wts) = photometric_ref(&level_i, &level_j, &p0, &jac.data, &code, &pair, h, w, step);
    let gpu = (rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
    let valid = t_wts.iter().filter(|&&v| v > 0.0).count();
    assert!(valid > n * 3 / 4, "only {valid} of {n} twin samples valid");
    for (who, (g_rows, g_res, g_wts)) in [("reference", (r_rows, r_res, r_wts)), ("kernel", gpu)] {
        assert_eq!((g_res.len(), g_rows.len()), (n, n * nc), "{who}: sample count");
        // f32 against f64 warps: validity may differ only for a sample within rounding of the border.
        let differ = (0..n).filter(|&s| (g_wts[s] > 0.0) != (t_wts[s] > 0.0)).count();
        assert!(differ <= 1, "{who}: {differ} samples differ in validity from the twin's");
        let both: Vec<usize> = (0..n).filter(|&s| g_wts[s] > 0.0 && t_wts[s] > 0.0).collect();
        let pick = |v: &[f32], stride: usize| at_samples(v, &both, stride);
        assert_close(&format!("{who} residuals"), &pick(&g_res, 1), &pick(&t_res, 1), 1e-3);
        assert_close(&format!("{who} weights"), &pick(&g_wts, 1), &pick(&t_wts, 1), 1e-3);
        assert_close(&format!("{who} rows"), &pick(&g_rows, nc), &pick(&t_rows, nc), 1e-3);
    }

    // The uncertainty term's weights.
    let (log_b, noise, t_unc) = (get("log_b").data, get("noise").data, get("wts_uncertain").data);
    let (sigma, pixels) = (noise[0], noise[1]);
    let log_b_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &log_b).unwrap();
    let wts = poisoned(Shape::new(1, 1, 1, n as u32));
    let mut rec = ctx.recorder("test");
    let uncertainty = Some(Uncertainty { log_b: &log_b_t, sigma, pixels });
    record_photometric(
        ctx,
        &mut rec,
        &li,
        &lj,
        &p0_t,
        &jac_t,
        &code_t,
        &pair_t,
        step as u32,
        uncertainty,
        None,
        &FactorOutputs { rows: &rows, res: &res, wts: &wts },
    )
    .unwrap();
    rec.submit();
    let (_, _, r_unc) =
        photometric_uncertain_ref(&level_i, &level_j, &p0, &jac.data, &code, &pair, Some(UncertaintyRef { log_b: &log_b, sigma, pixels }), None, h, w, step);
    assert!(t_unc.iter().zip(&t_wts).any(|(u, w)| *u < 0.5 * w), "the fixture's uncertainty term lowers no weight much");
    for (who, g_unc) in [("reference", r_unc), ("kernel", wts.download(ctx).unwrap())] {
        let both: Vec<usize> = (0..n).filter(|&s| g_unc[s] > 0.0 && t_unc[s] > 0.0).collect();
        assert!(both.len() + 1 >= valid, "{who}: {} samples valid with the uncertainty term, {valid} without", both.len());
        assert_close(&format!("{who} weights with uncertainty"), &at_samples(&g_unc, &both, 1), &at_samples(&t_unc, &both, 1), 1e-3);
    }

    // The factor with an affine brightness.
    let brightness = get("brightness").data;
    let (t_res, t_wts, t_rows) = (get("res_bright").data, get("wts_bright").data, get("rows_bright").data);
    let brightness_t = Tensor::upload(ctx, Shape::new(1, 1, 1, 2), &brightness).unwrap();
    let (rows, res, wts) = (poisoned(Shape::new(1, 1, n as u32, nc as u32)), poisoned(Shape::new(1, 1, 1, n as u32)), poisoned(Shape::new(1, 1, 1, n as u32)));
    let mut rec = ctx.recorder("test");
    record_photometric(
        ctx,
        &mut rec,
        &li,
        &lj,
        &p0_t,
        &jac_t,
        &code_t,
        &pair_t,
        step as u32,
        None,
        Some(&brightness_t),
        &FactorOutputs { rows: &rows, res: &res, wts: &wts },
    )
    .unwrap();
    rec.submit();
    let r = photometric_uncertain_ref(&level_i, &level_j, &p0, &jac.data, &code, &pair, None, Some([brightness[0], brightness[1]]), h, w, step);
    for (who, (g_rows, g_res, g_wts)) in [("reference", r), ("kernel", (rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap()))] {
        let both: Vec<usize> = (0..n).filter(|&s| g_wts[s] > 0.0 && t_wts[s] > 0.0).collect();
        assert!(both.len() + 1 >= valid, "{who}: {} samples valid with the brightness, {valid} without", both.len());
        let pick = |v: &[f32], stride: usize| at_samples(v, &both, stride);
        assert_close(&format!("{who} residuals with brightness"), &pick(&g_res, 1), &pick(&t_res, 1), 1e-3);
        assert_close(&format!("{who} weights with brightness"), &pick(&g_wts, 1), &pick(&t_wts, 1), 1e-3);
        assert_close(&format!("{who} rows with brightness"), &pick(&g_rows, nc), &pick(&t_rows, nc), 1e-3);
    }

    // The brightness fit of j against itself through an exposure change.
    use codemapping::optim::brightness::{brightness_fit_ref, record_brightness_fit};
    let (rt_fit, t_fit) = (get("rt_fit").data, get("fit").data);
    let level_exposed = image_level_ref(&get("gray_exposed").data, h, w);
    let fit_pair = PairParams {
        rt: [[rt_fit[0], rt_fit[1], rt_fit[2], rt_fit[3]], [rt_fit[4], rt_fit[5], rt_fit[6], rt_fit[7]], [rt_fit[8], rt_fit[9], rt_fit[10], rt_fit[11]]],
        ..pair
    };
    let out = poisoned(Shape::new(1, 1, 1, 2));
    let exposed_t = Tensor::upload(ctx, s3, &level_exposed).unwrap();
    let mut rec = ctx.recorder("test");
    record_brightness_fit(ctx, &mut rec, &lj, &exposed_t, &p0_t, &jac_t, &code_t, false, &fit_pair.upload(ctx).unwrap(), step as u32, &out).unwrap();
    rec.submit();
    assert!((t_fit[0] - 1.25).abs() < 0.02, "the twin's fit {t_fit:?} is far from the exposure's inverse (1.25, -0.0625)");
    let r_fit = brightness_fit_ref(&level_j, &level_exposed, &p0, &jac.data, &code, &fit_pair, h, w, step);
    for (who, fit) in [("reference", r_fit.to_vec()), ("kernel", out.download(ctx).unwrap())] {
        assert_close(&format!("{who} brightness fit"), &fit, &t_fit, 1e-4);
    }
}

/// Keyframe i's image level, and j's as i's image seen through another exposure: `gain` and
/// `offset` applied to a copy of it, with `spots` of its pixels
/// replaced by random values (occlusions); i = (j - offset) / gain off the spots.
fn exposure_pair(rng: &mut Rng, h: usize, w: usize, gain: f32, offset: f32, spots: f32) -> (Vec<f32>, Vec<f32>) {
    let gray_i = smooth_image(rng, h, w);
    let gray_j: Vec<f32> = gray_i.iter().map(|&g| if rng.uniform(0.0, 1.0) < spots { rng.uniform(0.0, 1.0) } else { gain * g + offset }).collect();
    (image_level_ref(&gray_i, h, w), image_level_ref(&gray_j, h, w))
}

/// The brightness fit against its reference on fresh random inputs (output poisoned), on small
/// random motions, grids of spacing 1 and 2, a level too small to fit (alpha 1, beta 0); and on
/// an exposure change with 5% occluded pixels, which both recover (the reweighted passes), also
/// on a level large enough for the fit to take a coarser grid than the factor's.
#[test]
fn the_brightness_fit_matches_its_reference() {
    use codemapping::optim::brightness::{brightness_fit_ref, brightness_fit_step, record_brightness_fit, BRIGHTNESS_MAX_SAMPLES};
    let ctx = ctx();
    assert_eq!((brightness_fit_step(1, 48, 64), brightness_fit_step(1, 128, 160), brightness_fit_step(3, 128, 160)), (1, 2, 3));
    assert_eq!(brightness_fit_step(1, 192, 256), 2, "the runtime's level 0: {BRIGHTNESS_MAX_SAMPLES} samples at most");
    let mut rng = Rng::fresh("the_brightness_fit_matches_its_reference");
    let identity = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::ZERO).unwrap();
    // A hundredth of a pixel or so: no warp lands within rounding of a pixel or the border.
    let nudged = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(0.003, 0.002, 0.0)).unwrap();
    for &(h, w, nc, step, exposure) in &[
        (48usize, 64usize, 8usize, 1usize, false),
        (25, 37, 8, 2, false),
        (6, 7, 4, 1, false),
        (48, 64, 8, 1, true),
        (48, 64, 8, 2, true),
        (128, 160, 4, 1, true),
    ] {
        let (gain, offset) = (rng.uniform(0.7, 1.4), rng.uniform(-0.1, 0.1));
        let (level_i, level_j) = if exposure {
            exposure_pair(&mut rng, h, w, gain, offset, 0.05)
        } else {
            let l = |rng: &mut Rng| image_level_ref(&smooth_image(rng, h, w), h, w);
            (l(&mut rng), l(&mut rng))
        };
        let p0: Vec<f32> = rng.vec(h * w, 0.3, 0.7);
        let jac = rng.vec(nc * h * w, -0.01, 0.01);
        let code = rng.vec(nc, -1.0, 1.0);
        let k = Intrinsics::new(0.8 * w as f64, 0.8 * w as f64, w as f64 / 2.0 - 0.3, h as f64 / 2.0 + 0.2, w as u32, h as u32).unwrap();
        let (t_wi, t_wj) = if exposure { (identity, nudged) } else { small_motion(&mut rng) };
        // Unrelated images leave residuals far above 0.02: a larger threshold keeps their weight.
        let pair = PairParams::new(&t_wi, &t_wj, &k, 2.0, if exposure { 0.02 } else { 0.2 }).unwrap();
        let t = |v: &[f32], shape| Tensor::upload(ctx, shape, v).unwrap();
        let s3 = Shape::new(1, 3, h as u32, w as u32);
        let (li, lj) = (t(&level_i, s3), t(&level_j, s3));
        let (p0_t, jac_t) = (t(&p0, Shape::new(1, 1, h as u32, w as u32)), t(&jac, Shape::new(nc as u32, 1, h as u32, w as u32)));
        let code_t = t(&code, Shape::new(1, nc as u32, 1, 1));
        let out = poisoned(Shape::new(1, 1, 1, 2));
        let mut rec = ctx.recorder("test");
        record_brightness_fit(ctx, &mut rec, &li, &lj, &p0_t, &jac_t, &code_t, false, &pair.upload(ctx).unwrap(), step as u32, &out).unwrap();
        rec.submit();
        let got = out.download(ctx).unwrap();
        let want = brightness_fit_ref(&level_i, &level_j, &p0, &jac, &code, &pair, h, w, step);
        let case = format!("{w}x{h}, step {step}, exposure {exposure}");
        assert!((got[0] - want[0]).abs() < 1e-4 && (got[1] - want[1]).abs() < 1e-4, "{case}: kernel {got:?}, reference {want:?}");
        if h * w < 64 {
            // Fewer samples than the fit's minimum weight.
            assert_eq!(got, vec![1.0, 0.0], "{case}: too few samples to fit");
        } else if exposure {
            // i = (j - offset) / gain, so I_i ~ alpha I_j + beta with alpha = 1 / gain, beta = -offset / gain.
            let (alpha, beta) = (1.0 / gain, -offset / gain);
            assert!((want[0] - alpha).abs() < 0.01 * alpha && (want[1] - beta).abs() < 0.01, "{case}: fit {want:?}, true ({alpha}, {beta})");
        } else {
            assert!(got != vec![1.0, 0.0], "{case}: nothing fitted ({got:?})");
        }
    }
}

/// The factor with a pair's brightness: on j's image through an exposure change, the residuals,
/// weights and rows with the inverse brightness are the ones without the change (the affine map
/// undoes it exactly, gradients included); and the merged kernel with a brightness per pair, with
/// the uncertainty term, against its reference.
#[test]
fn the_brightness_maps_j_as_its_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("the_brightness_maps_j_as_its_reference");
    let (h, w, nc, step) = (40usize, 56usize, 8usize, 2usize);
    let TwoPairs { level_i, levels_j, p0, jac, code, pairs, li, ljs, p0_t, jac_t, code_t, pair_ts } = TwoPairs::new(&mut rng, h, w, nc);
    let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
    let n = (sw * sh) as usize;
    let (gain, offset) = (1.3f32, -0.08f32);
    let exposed: Vec<f32> = levels_j[0].iter().enumerate().map(|(i, &v)| if i < h * w { gain * v + offset } else { gain * v }).collect();
    let inverse = [1.0 / gain, -offset / gain];
    let (_, plain_res, plain_wts) = photometric_ref(&level_i, &levels_j[0], &p0, &jac, &code, &pairs[0], h, w, step);
    let (r_rows, r_res, r_wts) = photometric_uncertain_ref(&level_i, &exposed, &p0, &jac, &code, &pairs[0], None, Some(inverse), h, w, step);
    assert_close("reference residuals through the exposure and back", &r_res, &plain_res, 1e-5);
    assert_close("reference weights through the exposure and back", &r_wts, &plain_wts, 1e-5);
    let (rows, res, wts) = (poisoned(Shape::new(1, 1, n as u32, nc as u32)), poisoned(Shape::new(1, 1, 1, n as u32)), poisoned(Shape::new(1, 1, 1, n as u32)));
    let exposed_t = Tensor::upload(ctx, Shape::new(1, 3, h as u32, w as u32), &exposed).unwrap();
    let inverse_t = Tensor::upload(ctx, Shape::new(1, 1, 1, 2), &inverse).unwrap();
    let mut rec = ctx.recorder("test");
    record_photometric(
        ctx,
        &mut rec,
        &li,
        &exposed_t,
        &p0_t,
        &jac_t,
        &code_t,
        &pair_ts[0],
        step as u32,
        None,
        Some(&inverse_t),
        &FactorOutputs { rows: &rows, res: &res, wts: &wts },
    )
    .unwrap();
    rec.submit();
    let (g_rows, g_res, g_wts) = (rows.download(ctx).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
    let both: Vec<usize> = (0..n).filter(|&s| g_wts[s] > 0.0 && r_wts[s] > 0.0).collect();
    assert!(both.len() > n / 2, "only {} of {n} samples valid", both.len());
    assert_close("kernel residuals with the brightness", &at_samples(&g_res, &both, 1), &at_samples(&r_res, &both, 1), 1e-3);
    assert_close("kernel rows with the brightness", &at_samples(&g_rows, &both, nc), &at_samples(&r_rows, &both, nc), 1e-3);

    // Merged, a brightness per pair, with the uncertainty term.
    let log_b = rng.vec(h * w, -6.0, -2.0);
    let log_b_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &log_b).unwrap();
    let fits = [[1.2f32, -0.05], [0.85, 0.06]];
    let fit_ts: Vec<Tensor> = fits.iter().map(|f| Tensor::upload(ctx, Shape::new(1, 1, 1, 2), f).unwrap()).collect();
    let rows = poisoned(Shape::new(1, 1, n as u32, 4));
    let (res, wts) = (poisoned(Shape::new(1, 1, 1, n as u32)), poisoned(Shape::new(1, 1, 1, n as u32)));
    let out = FactorOutputs { rows: &rows, res: &res, wts: &wts };
    let (sigma, pixels) = (0.02, 0.5);
    let mut rec = ctx.recorder("test");
    for p in 0..2 {
        let stage = MergeStage { first: p == 0, last: p == 1 };
        let uncertainty = Some(Uncertainty { log_b: &log_b_t, sigma, pixels });
        record_photometric_merged(
            ctx,
            &mut rec,
            &li,
            &ljs[p],
            &p0_t,
            &jac_t,
            &code_t,
            false,
            &pair_ts[p],
            step as u32,
            stage,
            None,
            uncertainty,
            Some(&fit_ts[p]),
            &out,
        )
        .unwrap();
    }
    rec.submit();
    let refs: Vec<MergedPairRef> =
        (0..2).map(|p| MergedPairRef { img_j: &levels_j[p], pair: &pairs[p], energy: EnergyRef::Off, brightness: Some(fits[p]) }).collect();
    let (r_d, r_res, r_wts, _) = photometric_merged_ref(&level_i, &refs, &p0, &jac, &code, Some(UncertaintyRef { log_b: &log_b, sigma, pixels }), h, w, step);
    let (g_d, g_res, g_wts) = (rows.download_prefix(ctx, n).unwrap(), res.download(ctx).unwrap(), wts.download(ctx).unwrap());
    let both: Vec<usize> = (0..n).filter(|&s| g_wts[s] > 0.0 && r_wts[s] > 0.0).collect();
    assert!(both.len() > n / 3, "only {} of {n} samples valid", both.len());
    assert_close("merged weights W with brightness", &at_samples(&g_wts, &both, 1), &at_samples(&r_wts, &both, 1), 1e-3);
    let g_of = |r: &[f32], wt: &[f32]| -> Vec<f32> { both.iter().map(|&s| r[s] * wt[s]).collect() };
    assert_close("merged sums G with brightness", &g_of(&g_res, &g_wts), &g_of(&r_res, &r_wts), 1e-3);
    let cost = |d: &[f32], r: &[f32], wt: &[f32]| -> Vec<f32> { both.iter().map(|&s| d[s] + r[s] * r[s] * wt[s]).collect() };
    assert_close("merged cost with brightness", &cost(&g_d, &g_res, &g_wts), &cost(&r_d, &r_res, &r_wts), 1e-3);
    let (_, _, plain_merged, _) = photometric_merged_ref(
        &level_i,
        &refs.iter().map(|r| MergedPairRef { brightness: None, ..*r }).collect::<Vec<_>>(),
        &p0,
        &jac,
        &code,
        Some(UncertaintyRef { log_b: &log_b, sigma, pixels }),
        h,
        w,
        step,
    );
    assert!(both.iter().any(|&s| (plain_merged[s] - r_wts[s]).abs() > 1e-3 * r_wts[s].abs()), "the brightness changed no weight");

    // A brightness of another size is an error naming it.
    let three = Tensor::upload(ctx, Shape::new(1, 1, 1, 3), &[1.0, 0.0, 0.0]).unwrap();
    let stage = MergeStage { first: true, last: true };
    let err = record_photometric_merged(
        ctx,
        &mut ctx.recorder("test"),
        &li,
        &ljs[0],
        &p0_t,
        &jac_t,
        &code_t,
        false,
        &pair_ts[0],
        step as u32,
        stage,
        None,
        None,
        Some(&three),
        &out,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("photometric factor brightness") && err.contains("expected 2"), "{err}");
}

/// The window decodes each keyframe's proximity once per system (`record_decode_proximity`) and
/// the factor kernels read it (`p0_at_code`): the merged factor (with the uncertainty term and a
/// brightness) and the brightness fit must give the same bits as when they decode it themselves.
#[test]
fn factors_read_the_decoded_proximity_as_they_decode_it() {
    use codemapping::optim::brightness::record_brightness_fit;
    use codemapping::optim::decode::record_decode_proximity;
    let ctx = ctx();
    let mut rng = Rng::fresh("factors_read_the_decoded_proximity_as_they_decode_it");
    let (h, w, nc, step) = (40usize, 56usize, 32usize, 1usize);
    let TwoPairs { li, ljs, p0_t, jac_t, code_t, pair_ts, .. } = TwoPairs::new(&mut rng, h, w, nc);
    let log_b_t = Tensor::upload(ctx, Shape::new(1, 1, h as u32, w as u32), &rng.vec(h * w, -6.0, -3.0)).unwrap();
    let at_code = poisoned(Shape::new(1, 1, h as u32, w as u32));
    let mut rec = ctx.recorder("test");
    record_decode_proximity(ctx, &mut rec, &p0_t, &jac_t, &code_t, &at_code).unwrap();
    rec.submit();
    let n = h * w;
    let run = |decoded: bool| -> Vec<Vec<f32>> {
        let p0 = if decoded { &at_code } else { &p0_t };
        let rows = poisoned(Shape::new(1, 1, n as u32, 4));
        let (res, wts) = (poisoned(Shape::new(1, 1, 1, n as u32)), poisoned(Shape::new(1, 1, 1, n as u32)));
        let fits: Vec<Tensor> = (0..2).map(|_| poisoned(Shape::new(1, 1, 1, 2))).collect();
        let out = FactorOutputs { rows: &rows, res: &res, wts: &wts };
        let mut rec = ctx.recorder("test");
        for p in 0..2 {
            record_brightness_fit(ctx, &mut rec, &li, &ljs[p], p0, &jac_t, &code_t, decoded, &pair_ts[p], step as u32, &fits[p]).unwrap();
            let stage = MergeStage { first: p == 0, last: p == 1 };
            let uncertainty = Some(Uncertainty { log_b: &log_b_t, sigma: 0.02, pixels: 0.5 });
            record_photometric_merged(
                ctx,
                &mut rec,
                &li,
                &ljs[p],
                p0,
                &jac_t,
                &code_t,
                decoded,
                &pair_ts[p],
                step as u32,
                stage,
                None,
                uncertainty,
                Some(&fits[p]),
                &out,
            )
            .unwrap();
        }
        rec.submit();
        vec![
            fits[0].download(ctx).unwrap(),
            fits[1].download(ctx).unwrap(),
            rows.download(ctx).unwrap(),
            res.download(ctx).unwrap(),
            wts.download(ctx).unwrap(),
        ]
    };
    let (own, read) = (run(false), run(true));
    assert!(own[4].iter().filter(|&&w| w > 0.0).count() > n / 3, "too few valid samples for the test to mean anything");
    for (name, (a, b)) in ["fit 0", "fit 1", "rows", "residuals", "weights"].iter().zip(own.iter().zip(&read)) {
        assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "{name} differ when the kernel reads the decoded proximity");
    }
}
