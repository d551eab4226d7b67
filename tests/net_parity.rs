//! Parity of the WGSL network with its PyTorch twin (fixtures written by
//! weights_tools/make_fixtures.py): every op, the whole forward, the Jacobian (torch.func.jacfwd),
//! and the affinity p(c) = p0 + J c. Tolerance: max|err| / max|ref| <= 1e-4 at every level.

mod common;

use std::path::PathBuf;

use codemapping::gpu::{Shape, Tensor};
use codemapping::net::layers::*;
use codemapping::net::weights::read_tensor_f32;
use codemapping::net::{Network, Prediction, Weights};
use common::*;
use safetensors::SafeTensors;

const TOL: f64 = 1e-4;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

fn shape4(s: &[usize]) -> Shape {
    let mut d = [1u32; 4];
    let off = 4 - s.len();
    for (i, &v) in s.iter().enumerate() {
        d[off + i] = v as u32;
    }
    if s.len() == 2 {
        // [n, features] -> [n, features, 1, 1]
        return Shape::new(s[0] as u32, s[1] as u32, 1, 1);
    }
    Shape::new(d[0], d[1], d[2], d[3])
}

#[test]
fn every_op_matches_pytorch() {
    let ctx = ctx();
    let bytes = std::fs::read(fixture("ops.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let cases: serde_json::Value = serde_json::from_str(&header.metadata().as_ref().unwrap()["ops"]).unwrap();
    let mut checked = 0;
    for (case, spec) in cases.as_object().unwrap() {
        let get = |t: &str| read_tensor_f32(&st, "ops", &format!("op.{case}.{t}")).unwrap();
        let x = get("x");
        let y = get("y");
        let xt = Tensor::upload(ctx, shape4(&x.shape), &x.data).unwrap();
        let out = poisoned(shape4(&y.shape));
        let mut rec = ctx.recorder("op");
        let act = |s: &serde_json::Value| Activation::parse(s["act"].as_str().unwrap()).unwrap();
        match spec["op"].as_str().unwrap() {
            "conv2d" => {
                let w = get("w");
                let b = get("b");
                let (cout, cin, k) = (w.shape[0] as u32, w.shape[1] as u32, w.shape[2] as u32);
                let cw = ConvWeights::upload(ctx, &w.data, Some(&b.data), cout, cin, k).unwrap();
                record_conv2d(ctx, &mut rec, &xt, &cw, spec["stride"].as_u64().unwrap() as u32, act(spec), &out).unwrap();
            }
            "linear" => {
                let w = get("w");
                let b = get("b");
                let lw = LinearWeights::upload(ctx, &w.data, Some(&b.data), w.shape[0] as u32, w.shape[1] as u32).unwrap();
                record_linear(ctx, &mut rec, &xt, &lw, &out).unwrap();
            }
            "upsample2x" => {
                let mode = if spec["mode"] == "bilinear" { Upsample::Bilinear } else { Upsample::Nearest };
                record_upsample2x(ctx, &mut rec, &xt, mode, &out).unwrap();
            }
            "concat" => {
                let x2 = get("x2");
                let x2t = Tensor::upload(ctx, shape4(&x2.shape), &x2.data).unwrap();
                let c1 = xt.shape.c;
                record_eltwise(ctx, &mut rec, Eltwise::Copy, &xt, None, &out.channels(0, c1)).unwrap();
                record_eltwise(ctx, &mut rec, Eltwise::Copy, &x2t, None, &out.channels(c1, x2t.shape.c)).unwrap();
            }
            "mul" => {
                let x2 = get("x2");
                let x2t = Tensor::upload(ctx, shape4(&x2.shape), &x2.data).unwrap();
                record_eltwise(ctx, &mut rec, Eltwise::Mul, &xt, Some(&x2t), &out).unwrap();
            }
            "act" => record_eltwise(ctx, &mut rec, Eltwise::Act(act(spec)), &xt, None, &out).unwrap(),
            "code_basis" => {
                let code = get("x2");
                let code_t = Tensor::upload(ctx, shape4(&code.shape), &code.data).unwrap();
                record_code_basis(ctx, &mut rec, &xt, &code_t, &out).unwrap();
            }
            other => panic!("fixture has an op this test does not know: {other}"),
        }
        rec.submit();
        assert_close(&format!("op {case}"), &out.download(ctx).unwrap(), &y.data, TOL);
        checked += 1;
    }
    assert!(checked >= 32, "only {checked} op cases in the fixture");
}

struct Fixture {
    net: Network,
    input: Tensor,
    code: Tensor,
    code_host: Vec<f32>,
    st_bytes: Vec<u8>,
}

fn load_net(name: &str) -> Fixture {
    let ctx = ctx();
    let path = fixture(name);
    let weights = Weights::load(&path).unwrap();
    let net = Network::new(ctx, &weights).unwrap();
    let st_bytes = std::fs::read(&path).unwrap();
    let st = SafeTensors::deserialize(&st_bytes).unwrap();
    let x = read_tensor_f32(&st, name, "fixture.input").unwrap();
    let c = read_tensor_f32(&st, name, "fixture.code").unwrap();
    let input = Tensor::upload(ctx, net.input_shape(), &x.data).unwrap();
    let code = Tensor::upload(ctx, Shape::new(1, net.code_size(), 1, 1), &c.data).unwrap();
    Fixture { net, input, code, code_host: c.data, st_bytes }
}

fn expected(f: &Fixture, name: &str) -> Vec<f32> {
    let st = SafeTensors::deserialize(&f.st_bytes).unwrap();
    read_tensor_f32(&st, "fixture", name).unwrap().data
}

fn check_forward(name: &str) {
    let ctx = ctx();
    let f = load_net(name);
    let at_code = f.net.forward(ctx, &f.input, &f.code).unwrap();
    let at_zero = f.net.forward(ctx, &f.input, f.net.zero_code()).unwrap();
    for l in 0..f.net.levels() {
        assert_close(&format!("{name} prox at code, level {l}"), &at_code.prox[l].download(ctx).unwrap(), &expected(&f, &format!("fixture.prox_code{l}")), TOL);
        assert_close(&format!("{name} prox0, level {l}"), &at_zero.prox[l].download(ctx).unwrap(), &expected(&f, &format!("fixture.prox0_{l}")), TOL);
        assert_close(&format!("{name} log b, level {l}"), &at_zero.log_b[l].download(ctx).unwrap(), &expected(&f, &format!("fixture.logb{l}")), TOL);
    }
}

#[test]
fn forward_matches_pytorch_small() {
    // The decoder's three U-Net convs read their nearest upsampling's source directly, and each
    // level's gated head runs as one kernel with its log b head (level 0's with its inner 1x1 conv
    // too): this parity covers those paths, at the code and at code 0.
    let net = load_net("net_small.safetensors").net;
    assert_eq!(net.convs_over_upsampled_sources(), vec!["feat2", "feat1", "feat0"]);
    assert_eq!(net.fused_forward_heads(), vec![("prox2", Some("logb2")), ("prox1", Some("logb1")), ("prox0", Some("logb0"))]);
    check_forward("net_small.safetensors");
}

#[test]
fn forward_matches_pytorch_full_size() {
    let net = load_net("net_full.safetensors").net;
    assert_eq!(net.convs_over_upsampled_sources(), vec!["feat2", "feat1", "feat0"]);
    assert_eq!(net.fused_forward_heads(), vec![("prox2", Some("logb2")), ("prox1", Some("logb1")), ("prox0", Some("logb0"))]);
    check_forward("net_full.safetensors");
}

#[test]
fn forward_matches_pytorch_v3() {
    check_forward("net_small_v3.safetensors");
}

fn check_jacobian(name: &str) {
    let ctx = ctx();
    let f = load_net(name);
    let pred = f.net.predict(ctx, &f.input).unwrap();
    for l in 0..f.net.levels() {
        let got = pred.jacobian[l].dense().unwrap().download(ctx).unwrap();
        assert_close(&format!("{name} J level {l}"), &got, &expected(&f, &format!("fixture.jac{l}")), TOL);
    }
}

#[test]
fn jacobian_matches_jacfwd() {
    // v2's level-0 head runs fused (upsampling, 1x1 conv, gate and head in one kernel): this
    // parity covers that path too.
    // Its code path up to the first gate depends on the weights alone, computed at load: the
    // parity covers those tangents as well.
    let net = load_net("net_small.safetensors").net;
    assert_eq!(net.fused_jacobian_heads(), vec!["prox0"]);
    assert_eq!(net.constant_tangent_nodes(), vec!["code_fc", "code_grid", "code_up16", "code_up8", "ccat2", "lin2"]);
    // Level 1's 3x3 tangent conv runs with its gate and head in one pass.
    assert_eq!(net.gated_tangent_convs(), vec![("lin1", Some("prox1"))]);
    // ... reading the bilinear upsampling of its input from the source (hup1's tangents never formed).
    assert_eq!(net.gated_tangent_convs_over_bilinear_sources(), vec!["lin1"]);
    check_jacobian("net_small.safetensors");
}

#[test]
fn jacobian_matches_jacfwd_v3() {
    // v3's J is its per-pixel basis through the heads: no tangent batch through a decoder.
    assert!(load_net("net_small_v3.safetensors").net.fused_jacobian_heads().is_empty());
    check_jacobian("net_small_v3.safetensors");
}

#[test]
fn decoder_is_affine_in_the_code() {
    check_affine("net_small.safetensors");
}

#[test]
fn decoder_is_affine_in_the_code_v3() {
    check_affine("net_small_v3.safetensors");
}

#[test]
fn forward_matches_pytorch_v4() {
    check_forward("net_small_v4.safetensors");
}

#[test]
fn jacobian_matches_jacfwd_v4() {
    check_jacobian("net_small_v4.safetensors");
}

#[test]
fn decoder_is_affine_in_the_code_v4() {
    check_affine("net_small_v4.safetensors");
}

#[test]
fn forward_matches_pytorch_v4_hidden_basis() {
    check_forward("net_small_v4h.safetensors");
}

#[test]
fn jacobian_matches_jacfwd_v4_hidden_basis() {
    check_jacobian("net_small_v4h.safetensors");
}

#[test]
fn decoder_is_affine_in_the_code_v4_hidden_basis() {
    check_affine("net_small_v4h.safetensors");
}

#[test]
fn v4_coarse_jacobians_are_the_pooled_basis() {
    // One code means one depth change at every level: J_{l+1} is the 2x2 mean of J_l, as the
    // runtime computes it (not only as the fixture stores it).
    let ctx = ctx();
    let f = load_net("net_small_v4.safetensors");
    let pred = f.net.predict(ctx, &f.input).unwrap();
    let k = f.net.code_size() as usize;
    for l in 0..f.net.levels() - 1 {
        let fine = pred.jacobian[l].dense().unwrap().download(ctx).unwrap();
        let coarse = pred.jacobian[l + 1].dense().unwrap().download(ctx).unwrap();
        let (w, h) = (pred.jacobian[l].shape().w as usize, pred.jacobian[l].shape().h as usize);
        let (wc, hc) = (w / 2, h / 2);
        assert_eq!(coarse.len(), k * wc * hc);
        let mut want = vec![0f32; coarse.len()];
        for j in 0..k {
            for y in 0..hc {
                for x in 0..wc {
                    let at = |yy: usize, xx: usize| fine[j * w * h + yy * w + xx] as f64;
                    want[j * wc * hc + y * wc + x] =
                        (0.25 * (at(2 * y, 2 * x) + at(2 * y, 2 * x + 1) + at(2 * y + 1, 2 * x) + at(2 * y + 1, 2 * x + 1))) as f32;
                }
            }
        }
        assert_close(&format!("J level {} vs pooled J level {l}", l + 1), &coarse, &want, TOL);
    }
}

fn check_affine(name: &str) {
    // p(c) from the full decoder equals p0 + J c, for fresh random codes.
    let ctx = ctx();
    let f = load_net(name);
    let pred = f.net.predict(ctx, &f.input).unwrap();
    let p0: Vec<Vec<f32>> = pred.prox0.iter().map(|t| t.download(ctx).unwrap()).collect();
    let jac: Vec<Vec<f32>> = pred.jacobian.iter().map(|j| j.dense().unwrap().download(ctx).unwrap()).collect();
    let mut rng = Rng::fresh(&format!("decoder_is_affine_in_the_code {name}"));
    let k = f.net.code_size() as usize;
    for trial in 0..3 {
        let code: Vec<f32> = if trial == 0 { f.code_host.clone() } else { rng.vec(k, -2.0, 2.0) };
        let code_t = Tensor::upload(ctx, Shape::new(1, k as u32, 1, 1), &code).unwrap();
        let out = f.net.forward(ctx, &f.input, &code_t).unwrap();
        for l in 0..f.net.levels() {
            let hw = p0[l].len();
            let want: Vec<f32> = (0..hw).map(|i| (p0[l][i] as f64 + (0..k).map(|j| jac[l][j * hw + i] as f64 * code[j] as f64).sum::<f64>()) as f32).collect();
            assert_close(&format!("p(c) vs p0 + J c, trial {trial}, level {l}"), &out.prox[l].download(ctx).unwrap(), &want, TOL);
        }
    }
}

/// The flip average: the prediction (p0, log b, J at every level) is the mean of the plain one
/// and the mirror image's, mirrored back; both of which the tests above hold to the twin.
fn check_flip_average(name: &str) {
    let ctx = ctx();
    let mut f = load_net(name);
    let x = f.input.download(ctx).unwrap();
    let w = f.input.shape.w as usize;
    let mirrored_input = Tensor::upload(ctx, f.input.shape, &flip_ref(&x, &x, w, false)).unwrap();
    let plain = f.net.predict(ctx, &f.input).unwrap();
    let mirrored = f.net.predict(ctx, &mirrored_input).unwrap();
    f.net.flip_average = true;
    let averaged = f.net.predict(ctx, &f.input).unwrap();
    let mut rec = ctx.recorder("test");
    let zero_code_only = f.net.record_zero_code_prediction(ctx, &mut rec, &f.input).unwrap();
    rec.submit();
    let dense = |p: &Prediction| p.jacobian.iter().map(|j| j.dense().unwrap().clone()).collect::<Vec<Tensor>>();
    for (what, a, b, got) in [
        ("p0", &plain.prox0, &mirrored.prox0, &averaged.prox0),
        ("log b", &plain.log_b, &mirrored.log_b, &averaged.log_b),
        ("J", &dense(&plain), &dense(&mirrored), &dense(&averaged)),
    ] {
        assert_eq!(got.len(), f.net.levels(), "{name} {what}");
        for l in 0..f.net.levels() {
            let (a, b) = (a[l].download(ctx).unwrap(), b[l].download(ctx).unwrap());
            let want = flip_ref(&a, &b, got[l].shape.w as usize, true);
            assert_close(&format!("{name} flip-averaged {what}, level {l}"), &got[l].download(ctx).unwrap(), &want, TOL);
        }
    }
    assert_close(
        &format!("{name} flip-averaged zero-code p0"),
        &zero_code_only.prox0[0].download(ctx).unwrap(),
        &averaged.prox0[0].download(ctx).unwrap(),
        0.0,
    );
}

#[test]
fn flip_average_is_the_mean_of_the_image_and_its_mirror_image() {
    check_flip_average("net_small.safetensors");
    check_flip_average("net_small_v4h.safetensors");
}

/// A deferred level's Jacobian ([`codemapping::net::Jacobian::Deferred`]): its expansion is the
/// dense prediction's bit for bit, the other levels are untouched, and `J c` by the JVP along `c`
/// is the dense `J`'s product with fresh random codes, with and without the flip average.
#[test]
fn a_deferred_jacobian_expands_and_multiplies_as_the_dense_one() {
    let ctx = ctx();
    let mut f = load_net("net_small.safetensors");
    assert_eq!(f.net.deferrable_levels(), vec![0], "v2's level 0 ends in a gated head");
    assert!(load_net("net_small_v3.safetensors").net.deferrable_levels().is_empty(), "v3's levels end in its basis");
    let k = f.net.code_size() as usize;
    let mut rng = Rng::fresh("a_deferred_jacobian_expands_and_multiplies_as_the_dense_one");
    for flip_average in [false, true] {
        f.net.flip_average = flip_average;
        let dense = f.net.predict(ctx, &f.input).unwrap();
        let mut rec = ctx.recorder("deferred");
        let deferred = f.net.record_predict_for_window(ctx, &mut rec, &f.input, &[0, 8, 4]).unwrap();
        let expanded = f.net.record_dense_jacobian(ctx, &mut rec, &deferred.jacobian[0]).unwrap();
        let codes: Vec<Vec<f32>> = (0..3).map(|_| rng.vec(k, -2.0, 2.0)).collect();
        let code_tensors: Vec<Tensor> = codes.iter().map(|c| Tensor::upload(ctx, Shape::new(1, k as u32, 1, 1), c).unwrap()).collect();
        let products: Vec<(Tensor, Tensor)> =
            code_tensors.iter().map(|c| f.net.record_code_product(ctx, &mut rec, &deferred.jacobian[0], c).unwrap().expect("deferred")).collect();
        rec.submit();
        assert!(deferred.jacobian[0].is_deferred() && deferred.jacobian[0].dense().is_none());
        assert_eq!(deferred.jacobian[0].shape(), dense.jacobian[0].shape());
        let bits = |t: &Tensor| t.download(ctx).unwrap().iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
        let j0 = dense.jacobian[0].dense().unwrap();
        assert_eq!(bits(&expanded), bits(j0), "flip {flip_average}: expanded J0 is the dense J0");
        for l in 1..f.net.levels() {
            assert_eq!(bits(deferred.jacobian[l].dense().unwrap()), bits(dense.jacobian[l].dense().unwrap()), "flip {flip_average}: level {l}");
            assert!(
                f.net.record_code_product(ctx, &mut ctx.recorder("x"), &dense.jacobian[l], &code_tensors[0]).unwrap().is_none(),
                "a dense level has no product"
            );
        }
        let j0 = j0.download(ctx).unwrap();
        let hw = j0.len() / k;
        for (code, (product, unit)) in codes.iter().zip(&products) {
            assert_eq!(unit.download(ctx).unwrap(), vec![1.0]);
            let want: Vec<f32> = (0..hw).map(|i| (0..k).map(|j| j0[j * hw + i] as f64 * code[j] as f64).sum::<f64>() as f32).collect();
            assert_close(&format!("flip {flip_average}: J0 c"), &product.download(ctx).unwrap(), &want, TOL);
        }
        let wrong = Tensor::upload(ctx, Shape::new(1, 3, 1, 1), &[0.0; 3]).unwrap();
        let err = f.net.record_code_product(ctx, &mut ctx.recorder("x"), &deferred.jacobian[0], &wrong).err().map(|e| e.to_string());
        assert!(err.as_deref().is_some_and(|e| e.contains("3 values") && e.contains(&format!("{k} code dimensions"))), "{err:?}");
    }
}
