//! Parity of the WGSL network on the SHIPPED weights (assets/weights/codemapping_v2.safetensors) with
//! the PyTorch twin. The expected outputs (tests/fixtures/shipped_expected.safetensors, written by
//! `weights_tools/train.py --ship`) were computed by the float64 twin from the trained float32 weights,
//! on one real 256x192 network input (a tum_fr3_cabinet validation sample, stored exactly as F16).
//! So when the shipped file is F16 this test checks f16 quantisation and the runtime together.
//! Tolerance: max|err| / max|ref| <= 1e-3 at every level for F16 weights, 1e-4 for F32.

mod common;

use std::path::PathBuf;

use codemapping::gpu::{Shape, Tensor};
use codemapping::keyframe::fill::InputFill;
use codemapping::net::weights::read_tensor_f32;
use codemapping::net::{Network, Weights};
use common::*;
use safetensors::SafeTensors;

fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

const WEIGHTS: &str = "assets/weights/codemapping_v2.safetensors";
const EXPECTED: &str = "tests/fixtures/shipped_expected.safetensors";

struct Expected {
    bytes: Vec<u8>,
    dtype: String,
}

impl Expected {
    fn load() -> Expected {
        let bytes = std::fs::read(repo(EXPECTED)).unwrap();
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let dtype = header.metadata().as_ref().unwrap()["weights_dtype"].clone();
        Expected { bytes, dtype }
    }
    fn get(&self, name: &str) -> Vec<f32> {
        let st = SafeTensors::deserialize(&self.bytes).unwrap();
        read_tensor_f32(&st, EXPECTED, name).unwrap().data
    }
    fn tol(&self) -> f64 {
        if self.dtype == "F16" {
            1e-3
        } else {
            1e-4
        }
    }
}

#[test]
fn shipped_weights_metadata() {
    let w = Weights::load(&repo(WEIGHTS)).unwrap();
    assert_eq!((w.input_width, w.input_height, w.code_size), (256, 192, 32));
    assert_eq!(w.avg_depth, 2.0);
    assert_eq!(w.reproj_avg_px, 1.0);
    assert_eq!(w.input_fill, InputFill::EdgeAware, "run with the edge-aware fill (MODEL_CARD, session 17)");
    let exp = Expected::load();
    let stored = format!("{:?}", w.tensors["enc0.weight"].stored_dtype);
    assert_eq!(stored, exp.dtype, "the fixture was made for {} weights, the shipped file holds {stored}", exp.dtype);
    let params: usize = w.tensors.values().map(|t| t.data.len()).sum();
    assert_eq!(params, 158_093, "architecture v2 has 158,093 parameters");
}

#[test]
fn shipped_weights_match_the_twin() {
    let ctx = ctx();
    let weights = Weights::load(&repo(WEIGHTS)).unwrap();
    let net = Network::new(ctx, &weights).unwrap();
    let exp = Expected::load();
    let tol = exp.tol();
    let input = Tensor::upload(ctx, net.input_shape(), &exp.get("fixture.input")).unwrap();
    let code = Tensor::upload(ctx, Shape::new(1, net.code_size(), 1, 1), &exp.get("fixture.code")).unwrap();
    let at_zero = net.forward(ctx, &input, net.zero_code()).unwrap();
    let at_code = net.forward(ctx, &input, &code).unwrap();
    assert_eq!(net.levels(), 3);
    for l in 0..net.levels() {
        let p0 = at_zero.prox[l].download(ctx).unwrap();
        let want = exp.get(&format!("fixture.prox0_{l}"));
        eprintln!("prox0 level {l}: rel err {:e}", rel_err(&p0, &want));
        assert_close(&format!("shipped prox0, level {l}"), &p0, &want, tol);
        let lb = at_zero.log_b[l].download(ctx).unwrap();
        let want = exp.get(&format!("fixture.logb{l}"));
        eprintln!("log b level {l}: rel err {:e}", rel_err(&lb, &want));
        assert_close(&format!("shipped log b, level {l}"), &lb, &want, tol);
        if l > 0 {
            let pc = at_code.prox[l].download(ctx).unwrap();
            let want = exp.get(&format!("fixture.prox_code{l}"));
            eprintln!("prox at code level {l}: rel err {:e}", rel_err(&pc, &want));
            assert_close(&format!("shipped prox at code, level {l}"), &pc, &want, tol);
        }
    }
}

#[test]
fn shipped_weights_give_plausible_depth() {
    // Not a parity check: the trained network's zero-code proximity on the fixture input lies in (0, 1]
    // (a valid depth) almost everywhere, unlike random weights.
    let exp = Expected::load();
    let p0 = exp.get("fixture.prox0_0");
    let valid = p0.iter().filter(|&&p| p > 0.0 && p <= 1.0).count();
    assert!(valid as f64 >= 0.99 * p0.len() as f64, "only {valid} of {} proximities in (0, 1]", p0.len());
}
