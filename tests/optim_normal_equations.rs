//! The normal-equation reduction and the damped Cholesky solve against their f64 Rust references,
//! on fresh random problems (outputs poisoned first); the reduction's determinism (identical bytes
//! on rerun); the solver's status on a matrix that is not positive definite.
//! Tolerances: H, g 1e-5 relative to their max (f32 sums of up to 3001 terms); delta 1e-3
//! relative (f32 Cholesky of a well-conditioned 128 x 128 system).

mod common;

use codemapping::gpu::{Shape, Tensor};
use codemapping::optim::normal_equations::*;
use common::*;

struct Problem {
    jac: Vec<f32>,
    res: Vec<f32>,
    wts: Vec<f32>,
    k: usize,
}

fn problem(rng: &mut Rng, m: usize, k: usize) -> Problem {
    Problem { jac: rng.vec(m * k, -1.0, 1.0), res: rng.vec(m, -2.0, 2.0), wts: rng.vec(m, 0.0, 1.0), k }
}

fn reduce(p: &Problem, rows: u32) -> (Tensor, Vec<f32>) {
    let ctx = ctx();
    let m = p.res.len() as u32;
    let jac = Tensor::upload(ctx, Shape::new(1, 1, m, p.k as u32), &p.jac).unwrap();
    let res = Tensor::upload(ctx, Shape::new(1, 1, 1, m), &p.res).unwrap();
    let wts = Tensor::upload(ctx, Shape::new(1, 1, 1, m), &p.wts).unwrap();
    let out = poisoned(system_shape(m, p.k as u32, rows));
    let mut rec = ctx.recorder("test");
    record_normal_equations(ctx, &mut rec, &jac, &res, &wts, p.k as u32, rows, &out).unwrap();
    rec.submit();
    let all = out.download(ctx).unwrap();
    (out, all[..p.k * p.k + p.k + 1].to_vec())
}

#[test]
fn reduction_matches_reference_and_is_deterministic() {
    let mut rng = Rng::fresh("reduction_matches_reference_and_is_deterministic");
    for &(m, k, rows) in &[(3001usize, 128usize, 256u32), (517, 37, 64), (5, 3, 1), (64, 128, 1000), (300, 7, 16), (49, 8, 7)] {
        let p = problem(&mut rng, m, k);
        let (_, got) = reduce(&p, rows);
        let (h, g, cost) = normal_equations_ref(&p.jac, &p.res, &p.wts, k);
        let want: Vec<f32> = h.iter().chain(&g).map(|&v| v as f32).collect();
        assert_close(&format!("H, g for m={m} k={k} rows={rows}"), &got[..k * k + k], &want, 1e-5);
        assert_close(&format!("cost for m={m} k={k}"), &got[k * k + k..], &[cost as f32], 1e-5);
        let (_, again) = reduce(&p, rows);
        let same = got.iter().zip(&again).all(|(a, b)| a.to_bits() == b.to_bits());
        assert!(same, "reduction is not bit-identical on rerun (m={m} k={k})");
    }
}

/// The gram flavour (rows read from a planar basis at the samples of a grid, a per-row cost
/// addend) against its reference, for every grid spacing kind and odd sizes.
#[test]
fn gram_reduction_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("gram_reduction_matches_reference");
    for &(k, h, w, step, rows) in &[(32usize, 24usize, 32usize, 1usize, 64u32), (16, 12, 20, 1, 96), (8, 13, 17, 3, 16), (5, 6, 7, 2, 1), (33, 9, 11, 1, 256)] {
        let (sw, sh) = codemapping::optim::warp::sample_grid(h as u32, w as u32, step as u32);
        let m = (sw * sh) as usize;
        let basis = rng.vec(k * h * w, -1.0, 1.0);
        let (res, wts, extra) = (rng.vec(m, -1.0, 1.0), rng.vec(m, 0.0, 2.0), rng.vec(m + 3, 0.0, 0.5));
        let t = |v: &[f32], shape| Tensor::upload(ctx, shape, v).unwrap();
        let basis_t = t(&basis, Shape::new(k as u32, 1, h as u32, w as u32));
        let (res_t, wts_t, extra_t) =
            (t(&res, Shape::new(1, 1, 1, m as u32)), t(&wts, Shape::new(1, 1, 1, m as u32)), t(&extra, Shape::new(1, 1, 1, m as u32 + 3)));
        let out = poisoned(system_shape(m as u32, k as u32, rows));
        let mut rec = ctx.recorder("test");
        record_normal_equations_gram(ctx, &mut rec, &basis_t, &res_t, &wts_t, &extra_t, step as u32, rows, &out).unwrap();
        rec.submit();
        let got = out.download_prefix(ctx, k * k + k + 1).unwrap();
        let (hh, g, cost) = normal_equations_gram_ref(&basis, &res, &wts, &extra, k, h, w, step);
        let want: Vec<f32> = hh.iter().chain(&g).map(|&v| v as f32).collect();
        assert_close(&format!("gram H, g k={k} {w}x{h} step {step}"), &got[..k * k + k], &want, 1e-5);
        assert_close(&format!("gram cost k={k}"), &got[k * k + k..], &[cost as f32], 1e-5);
    }
}

/// The gram flavour that sums the whole triangle per invocation (column loads, K <= 32) takes the
/// same products in the same order as the 8 x 8 blocks of the row-major flavour: with no cost
/// addend, the same rows give the same bytes (one partial, and several).
#[test]
fn whole_triangle_gram_sums_the_bytes_that_the_blocks_do() {
    let ctx = ctx();
    let mut rng = Rng::fresh("whole_triangle_gram_sums_the_bytes_that_the_blocks_do");
    for &(k, h, w, rows) in &[(32usize, 24usize, 32usize, 64u32), (12, 12, 20, 16), (16, 12, 20, 512)] {
        let m = h * w;
        let basis = rng.vec(k * h * w, -1.0, 1.0);
        let (res, wts, extra) = (rng.vec(m, -1.0, 1.0), rng.vec(m, 0.0, 2.0), vec![0.0f32; m]);
        let t = |v: &[f32], shape| Tensor::upload(ctx, shape, v).unwrap();
        let (res_t, wts_t) = (t(&res, Shape::new(1, 1, 1, m as u32)), t(&wts, Shape::new(1, 1, 1, m as u32)));
        let gram = poisoned(system_shape(m as u32, k as u32, rows));
        let mut rec = ctx.recorder("test");
        let basis_t = t(&basis, Shape::new(k as u32, 1, h as u32, w as u32));
        let extra_t = t(&extra, Shape::new(1, 1, 1, m as u32));
        record_normal_equations_gram(ctx, &mut rec, &basis_t, &res_t, &wts_t, &extra_t, 1, rows, &gram).unwrap();
        rec.submit();
        let row_major: Vec<f32> = (0..m).flat_map(|r| (0..k).map(move |c| (r, c))).map(|(r, c)| basis[c * m + r]).collect();
        let blocks = reduce(&Problem { jac: row_major, res, wts, k }, rows).1;
        let gram = gram.download_prefix(ctx, k * k + k + 1).unwrap();
        let differ = gram.iter().zip(&blocks).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
        assert_eq!(differ, 0, "k={k} {w}x{h} rows={rows}: {differ} of {} values differ from the blocks' sums", blocks.len());
    }
}

#[test]
fn damped_solve_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("damped_solve_matches_reference");
    for &(m, k, lambda, mu) in &[(3000usize, 128usize, 0.0f32, 1.0f32), (400, 33, 0.1, 0.0), (10, 1, 0.5, 0.5)] {
        let p = problem(&mut rng, m, k);
        let (system, _) = reduce(&p, 128);
        let out = poisoned(Shape::new(1, 1, 1, k as u32 + 1));
        let mut rec = ctx.recorder("test");
        record_damped_solve(ctx, &mut rec, &system, k as u32, lambda, mu, &out).unwrap();
        rec.submit();
        let got = out.download(ctx).unwrap();
        let (h, g, _) = normal_equations_ref(&p.jac, &p.res, &p.wts, k);
        let want = damped_solve_ref(&h, &g, k, lambda as f64, mu as f64).expect("positive definite");
        let want: Vec<f32> = want.iter().map(|&v| v as f32).collect();
        assert_close(&format!("delta k={k} lambda={lambda} mu={mu}"), &got[..k], &want, 1e-3);
        assert_eq!(got[k], 1.0, "status must say positive definite");
    }
}

#[test]
fn not_positive_definite_is_reported_not_nan() {
    let ctx = ctx();
    let k = 4u32;
    // H = -I, g = 1: not positive definite without damping.
    let mut sys = vec![0.0f32; (k * k + k + 1) as usize];
    for i in 0..k as usize {
        sys[i * k as usize + i] = -1.0;
        sys[(k * k) as usize + i] = 1.0;
    }
    let system = Tensor::upload(ctx, Shape::new(1, 1, 1, sys.len() as u32), &sys).unwrap();
    let out = poisoned(Shape::new(1, 1, 1, k + 1));
    let mut rec = ctx.recorder("test");
    record_damped_solve(ctx, &mut rec, &system, k, 0.0, 0.0, &out).unwrap();
    rec.submit();
    let got = out.download(ctx).unwrap();
    assert_eq!(got, vec![0.0; 5], "delta 0 and status 0 expected, got {got:?}");
    // Enough damping (mu > 1) makes it solvable: (-1 + 2) delta = -1.
    let out = poisoned(Shape::new(1, 1, 1, k + 1));
    let mut rec = ctx.recorder("test");
    record_damped_solve(ctx, &mut rec, &system, k, 0.0, 2.0, &out).unwrap();
    rec.submit();
    assert_close("damped", &out.download(ctx).unwrap(), &[-1.0, -1.0, -1.0, -1.0, 1.0], 1e-6);
}

#[test]
fn bad_sizes_are_errors() {
    let ctx = ctx();
    let t = Tensor::upload(ctx, Shape::new(1, 1, 1, 6), &[0.0; 6]).unwrap();
    let out = Tensor::empty(ctx, system_shape(6, 2, 4));
    let mut rec = ctx.recorder("test");
    let e = record_normal_equations(ctx, &mut rec, &t, &t, &t, 0, 4, &out).unwrap_err().to_string();
    assert!(e.contains("normal equations") && e.contains("0 unknowns (1..=256)"), "{e}");
    let e = record_normal_equations(ctx, &mut rec, &t, &t, &t, 300, 4, &out).unwrap_err().to_string();
    assert!(e.contains("normal equations") && e.contains("300 unknowns (1..=256)"), "{e}");
    let e = record_normal_equations(ctx, &mut rec, &t, &t, &t, 2, 4, &out).unwrap_err().to_string();
    assert!(e.contains("do not match 6 residuals x 2 unknowns"), "6 residuals need 12 jacobian values: {e}");
    let e = record_normal_equations(ctx, &mut rec, &t, &t, &t, 1, 4, &t).unwrap_err().to_string();
    assert!(e.contains("invalid normal equations output") && e.contains("expected"), "output of the wrong shape: {e}");
    let solved = Tensor::empty(ctx, Shape::new(1, 1, 1, 5));
    let e = record_damped_solve(ctx, &mut rec, &t, 4, 0.0, 0.0, &solved).unwrap_err().to_string();
    assert!(e.contains("damped solve") && e.contains("holds fewer than 4x4 + 4 + 1 values"), "6 values cannot hold a 4x4 system: {e}");
    let e = record_damped_solve(ctx, &mut rec, &t, 1, f32::NAN, 0.0, &Tensor::empty(ctx, Shape::new(1, 1, 1, 2))).unwrap_err().to_string();
    assert!(e.contains("damping lambda") && e.contains("NaN must be finite and >= 0"), "{e}");
}
