//! Bad weight files give clear errors naming the file or tensor and the problem, never a panic:
//! truncated, missing tensor, wrong shape, unsupported dtype, non-finite values, missing or wrong
//! metadata, and graphs that are not affine in the code.

use std::collections::HashMap;
use std::path::Path;

use codemapping::net::Weights;
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

fn fixture() -> Vec<u8> {
    std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_small.safetensors")).unwrap()
}

/// Rewrites the fixture: `edit` may change the tensors (name -> (dtype, shape, bytes)) and metadata.
fn rewrite(edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut HashMap<String, String>)) -> Vec<u8> {
    let bytes = fixture();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> =
        st.tensors().into_iter().map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec())).collect();
    edit(&mut tensors, &mut meta);
    let views: Vec<(String, TensorView)> =
        tensors.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, Some(meta)).unwrap()
}

fn error_of(bytes: &[u8]) -> String {
    match Weights::from_bytes(bytes, "test.safetensors") {
        Ok(_) => panic!("bad weights accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_fixture_itself_loads() {
    Weights::from_bytes(&fixture(), "net_small").unwrap();
}

#[test]
fn truncated_file() {
    let bytes = fixture();
    for cut in [0, 7, 100, bytes.len() / 2, bytes.len() - 1] {
        let e = error_of(&bytes[..cut]);
        assert!(e.contains("test.safetensors") && e.contains("truncated"), "cut at {cut}: {e}");
    }
}

#[test]
fn missing_tensor() {
    let bytes = rewrite(|t, _| t.retain(|(n, ..)| n != "feat1.weight"));
    let e = error_of(&bytes);
    assert!(e.contains("feat1.weight") && e.contains("missing"), "{e}");
}

#[test]
fn wrong_shape() {
    let bytes = rewrite(|t, _| {
        let w = t.iter_mut().find(|(n, ..)| n == "enc1b.weight").unwrap();
        w.2 = vec![24, 24, 9]; // same bytes, wrong rank
    });
    let e = error_of(&bytes);
    assert!(e.contains("enc1b.weight") && e.contains("shape"), "{e}");
}

#[test]
fn unsupported_dtype() {
    let bytes = rewrite(|t, _| {
        let w = t.iter_mut().find(|(n, ..)| n == "enc0.bias").unwrap();
        w.1 = Dtype::I32;
    });
    let e = error_of(&bytes);
    assert!(e.contains("enc0.bias") && e.contains("dtype"), "{e}");
}

#[test]
fn non_finite_weight() {
    let bytes = rewrite(|t, _| {
        let w = t.iter_mut().find(|(n, ..)| n == "lin2.weight").unwrap();
        w.3[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    let e = error_of(&bytes);
    assert!(e.contains("lin2.weight") && e.contains("not finite"), "{e}");
}

#[test]
fn missing_or_wrong_metadata() {
    let e = error_of(&rewrite(|_, m| {
        m.remove("avg_depth");
    }));
    assert!(e.contains("avg_depth") && e.contains("missing"), "{e}");
    let e = error_of(&rewrite(|_, m| {
        m.insert("avg_depth".into(), "-1".into());
    }));
    assert!(e.contains("avg_depth"), "{e}");
    let e = error_of(&rewrite(|_, m| {
        m.insert("codemapping.version".into(), "7".into());
    }));
    assert!(e.contains("version"), "{e}");
    let e = error_of(&rewrite(|_, m| {
        m.insert("input_width".into(), "128".into());
    }));
    assert!(e.contains("128"), "{e}");
    let e = error_of(&rewrite(|_, m| {
        m.insert("codemapping.arch".into(), "{not json".into());
    }));
    assert!(e.contains("JSON"), "{e}");
}

#[test]
fn graph_not_affine_in_the_code() {
    let e = error_of(&rewrite(|_, m| {
        let arch = m["codemapping.arch"].replace(
            r#""name": "lin2", "op": "conv2d", "inputs": ["ccat2"], "out_channels": 8, "kernel": 3, "stride": 1, "act": "none""#,
            r#""name": "lin2", "op": "conv2d", "inputs": ["ccat2"], "out_channels": 8, "kernel": 3, "stride": 1, "act": "relu""#,
        );
        assert_ne!(arch, m["codemapping.arch"], "fixture arch JSON changed form; update this test");
        m.insert("codemapping.arch".into(), arch);
    }));
    assert!(e.contains("lin2") && e.contains("affine"), "{e}");
}
