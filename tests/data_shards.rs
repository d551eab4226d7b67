//! Training shards on the bundled TUM sample: files parse, shapes / dtypes / metadata, the input
//! equals the resized gray and the sparse channels equal `network_input_ref` for the same points
//! (recomputed from the plan), mask == depth > 0, same bytes on a rerun, sample planning (crops,
//! principal point), bad options. Tolerances: F16 storage rounds to half an ulp (2^-11 relative).

mod common;

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use codemapping::data::resize::{NETWORK_HEIGHT, NETWORK_WIDTH};
use codemapping::data::shards::{frame_indices, make_training_shards, make_view, plan_sample, prepare_sample, ShardOptions, ViewRect, METADATA_KEY};
use codemapping::data::sparse_sim::camera_centres;
use codemapping::data::{Dataset, DatasetKind, DatasetOptions};
use codemapping::keyframe::fill::InputFill;
use codemapping::keyframe::input::network_input_ref;
use common::*;
use half::f16;
use safetensors::tensor::Dtype;
use safetensors::SafeTensors;

const W: usize = NETWORK_WIDTH as usize;
const H: usize = NETWORK_HEIGHT as usize;

fn sample_dataset() -> Dataset {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy");
    Dataset::open(DatasetKind::Tum, &root, &DatasetOptions::default()).unwrap()
}

fn fresh_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("data_shards").join(name);
    let _ = fs::remove_dir_all(&d);
    d
}

/// 3 frames (0, 7, 14), 2 samples each, 4 per shard: two shards of 4 and 2 samples.
fn small_options() -> ShardOptions {
    ShardOptions { samples_per_frame: 2, frames: Some(3), stride: 7, samples_per_shard: 4, seed: 11, ..ShardOptions::default() }
}

fn floats(view: &safetensors::tensor::TensorView<'_>) -> Vec<f32> {
    match view.dtype() {
        Dtype::F16 => view.data().chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32()).collect(),
        Dtype::F32 => view.data().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect(),
        d => panic!("not a float tensor: {d:?}"),
    }
}

fn ints(view: &safetensors::tensor::TensorView<'_>) -> Vec<i64> {
    assert_eq!(view.dtype(), Dtype::I64);
    view.data().chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect()
}

/// Max |got - want| with F16 rounding allowed: |err| <= 2^-11 |want| + tiny (f16 subnormals).
fn assert_f16_close(what: &str, got: &[f32], want: &[f32], extra: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let tol = w.abs() * (1.0 / 2048.0) + 6.0e-8 + extra;
        assert!((g - w).abs() <= tol, "{what}: element {i}: {g} vs {w} (tolerance {tol})");
    }
}

fn dir_bytes(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (e.file_name().to_string_lossy().into_owned(), fs::read(e.path()).unwrap())
        })
        .collect()
}

#[test]
fn shards_match_the_reference_and_are_deterministic() {
    let ctx = ctx();
    let dataset = sample_dataset();
    let options = small_options();
    let out = fresh_dir("main");
    let summary = make_training_shards(ctx, &dataset, &out, &options).unwrap();
    assert_eq!(summary.frames, 3);
    assert_eq!(summary.samples, 6);
    assert_eq!(summary.shards.iter().map(|s| s.samples).collect::<Vec<_>>(), vec![4, 2]);
    assert!(summary.min_points >= 50, "too few points: {}", summary.min_points);

    // index.json
    let index: serde_json::Value = serde_json::from_str(&fs::read_to_string(out.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["version"], 2);
    assert_eq!(index["samples"], 6);
    assert_eq!(index["shards"][0]["file"], "shard-00000.safetensors");
    assert_eq!(index["shards"][1]["samples"], 2);

    let centres = camera_centres(&dataset.poses());
    let frames = frame_indices(dataset.len(), &options);
    assert_eq!(frames, vec![0, 7, 14]);
    let mut expected = frames.iter().flat_map(|&f| (0..2).map(move |s| (f, s)));
    let (a, ar) = (options.avg_depth, options.reproj_avg_px);
    let mut seen_points = 0usize;
    for (si, shard) in summary.shards.iter().enumerate() {
        let bytes = fs::read(out.join(&shard.file)).unwrap();
        assert_eq!(bytes.len() as u64, shard.bytes);
        let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta = meta.metadata().as_ref().expect("metadata");
        assert_eq!(meta.len(), 1);
        let m: serde_json::Value = serde_json::from_str(&meta[METADATA_KEY]).unwrap();
        assert_eq!(m["version"], 2);
        assert_eq!(m["dataset"], "tum");
        assert_eq!(m["sequence"], "tum_fr1_rpy");
        assert_eq!(m["noise"], "paper");
        assert_eq!((m["points_min"].clone(), m["points_max"].clone()), (200.into(), 1000.into()));
        assert_eq!(m["avg_depth"].as_f64(), Some(2.0));
        assert_eq!(m["reproj_avg_px"].as_f64(), Some(1.0));
        assert_eq!(m["seed"], 11);
        assert_eq!((m["width"].clone(), m["height"].clone()), (256.into(), 192.into()));
        assert_eq!(m, summary.metadata);

        let st = SafeTensors::deserialize(&bytes).unwrap();
        let s = shard.samples;
        let check = |name: &str, dt: Dtype, shape: &[usize]| {
            let t = st.tensor(name).unwrap_or_else(|_| panic!("shard {si}: no tensor {name}"));
            assert_eq!(t.dtype(), dt, "{name} dtype");
            assert_eq!(t.shape(), shape, "{name} shape");
            t
        };
        let input = floats(&check("input", Dtype::F16, &[s, 5, H, W]));
        let depth = floats(&check("depth", Dtype::F16, &[s, 1, H, W]));
        let mask = check("mask", Dtype::U8, &[s, 1, H, W]).data().to_vec();
        let intr = floats(&check("intrinsics", Dtype::F32, &[s, 4]));
        let frame_index = ints(&check("frame_index", Dtype::I64, &[s]));
        let sample_index = ints(&check("sample_index", Dtype::I64, &[s]));
        let num_points = ints(&check("num_points", Dtype::I64, &[s]));
        let view = ints(&check("view", Dtype::I64, &[s, 4]));
        assert_eq!(st.len(), 8);

        let plane = W * H;
        for i in 0..s {
            let (f, k) = expected.next().unwrap();
            assert_eq!((frame_index[i], sample_index[i]), (f as i64, k as i64));
            // Recompute the sample's view and points from its plan.
            let frame = dataset.frame(f).unwrap();
            let plan = plan_sample(f, k, frame.gray.width, frame.gray.height, &options);
            let prep = prepare_sample(&frame, &centres, &plan, &options).unwrap();
            let r = plan.view;
            assert_eq!(&view[4 * i..4 * i + 4], &[r.x0 as i64, r.y0 as i64, r.width as i64, r.height as i64]);
            assert_eq!(num_points[i] as usize, prep.observations.len());
            assert!((200..=1000).contains(&plan.points));
            assert!(prep.observations.len() <= plan.points);
            seen_points += prep.observations.len();

            let got = &input[5 * plane * i..5 * plane * (i + 1)];
            let what = format!("shard {si} sample {i} (frame {f}, sample {k}, view {r:?})");
            assert_f16_close(&format!("{what}: gray"), &got[..plane], &prep.view.gray.data, 0.0);
            // The GPU kernel's sparse channels equal the reference on the same points.
            let want = network_input_ref(&prep.view.gray, &prep.observations, NETWORK_WIDTH, NETWORK_HEIGHT, 5, a, ar, InputFill::Linear).unwrap();
            assert_f16_close(&format!("{what}: gray vs reference"), &got[..plane], &want[..plane], 1e-5);
            assert_f16_close(&format!("{what}: sparse channels"), &got[plane..], &want[plane..], 1e-6);
            let placed = got[3 * plane..4 * plane].iter().filter(|&&v| v == 1.0).count();
            assert!(placed * 2 > prep.observations.len(), "{what}: only {placed} points placed");

            let d = &depth[plane * i..plane * (i + 1)];
            assert_f16_close(&format!("{what}: depth"), d, &prep.view.depth.data, 0.0);
            let mk = &mask[plane * i..plane * (i + 1)];
            assert!(mk.iter().zip(d).all(|(m, d)| *m == u8::from(*d > 0.0)), "{what}: mask != depth > 0");
            assert!(mk.iter().zip(&prep.view.depth.data).all(|(m, d)| *m == u8::from(*d > 0.0)));
            let valid = mk.iter().filter(|&&m| m == 1).count();
            assert!(valid > plane / 2, "{what}: only {valid} valid depth pixels");
            let kk = prep.view.intrinsics;
            assert_eq!(&intr[4 * i..4 * i + 4], &[kk.fx as f32, kk.fy as f32, kk.cx as f32, kk.cy as f32]);
        }
    }
    assert!(expected.next().is_none());
    assert!((summary.mean_points - seen_points as f64 / 6.0).abs() < 1e-9);

    // Same options, same bytes: in a new folder, and over the old one with `overwrite`.
    let again = fresh_dir("again");
    make_training_shards(ctx, &dataset, &again, &options).unwrap();
    assert_eq!(dir_bytes(&out), dir_bytes(&again), "a rerun wrote different bytes");
    let err = make_training_shards(ctx, &dataset, &again, &options).unwrap_err().to_string();
    assert!(err.contains("already holds shards") && err.contains("--overwrite"), "{err}");
    make_training_shards(ctx, &dataset, &again, &ShardOptions { overwrite: true, ..options.clone() }).unwrap();
    assert_eq!(dir_bytes(&out), dir_bytes(&again), "an overwrite wrote different bytes");
    // Another seed gives other samples.
    let other = fresh_dir("other");
    make_training_shards(ctx, &dataset, &other, &ShardOptions { seed: 12, ..options.clone() }).unwrap();
    assert_ne!(dir_bytes(&out)["shard-00000.safetensors"], dir_bytes(&other)["shard-00000.safetensors"]);
}

#[test]
fn f32_shards_equal_the_reference() {
    let ctx = ctx();
    let dataset = sample_dataset();
    let options = ShardOptions {
        samples_per_frame: 1,
        frames: Some(1),
        f16: false,
        points_min: 300,
        points_max: 300,
        crop_probability: 1.0,
        crop_scale: (1.0, 1.0),
        noise: codemapping::data::NoiseMode::None,
        avg_depth: 1.5,
        reproj_avg_px: 0.5,
        ..ShardOptions::default()
    };
    let out = fresh_dir("f32");
    let summary = make_training_shards(ctx, &dataset, &out, &options).unwrap();
    assert_eq!((summary.samples, summary.cropped, summary.shards.len()), (1, 1, 1));
    let bytes = fs::read(out.join("shard-00000.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let input = st.tensor("input").unwrap();
    assert_eq!(input.dtype(), Dtype::F32);
    assert_eq!(st.tensor("depth").unwrap().dtype(), Dtype::F32);
    let got = floats(&input);
    let frame = dataset.frame(0).unwrap();
    let plan = plan_sample(0, 0, frame.gray.width, frame.gray.height, &options);
    assert_eq!((plan.view.width, plan.view.height), (256, 192), "scale 1: a native crop");
    let prep = prepare_sample(&frame, &camera_centres(&dataset.poses()), &plan, &options).unwrap();
    assert!(prep.observations.iter().all(|o| o.reprojection_error_px == 0.0), "noise none: error 0");
    let want = network_input_ref(&prep.view.gray, &prep.observations, NETWORK_WIDTH, NETWORK_HEIGHT, 5, 1.5, 0.5, InputFill::Linear).unwrap();
    assert_close("f32 input vs reference", &got, &want, 1e-6);
    // A native crop: channel 0 is the frame's pixels, exactly.
    let r = plan.view;
    for y in 0..H {
        for x in 0..W {
            let src = frame.gray.get(r.x0 + x as u32, r.y0 + y as u32);
            assert_eq!(got[y * W + x], src, "gray at ({x}, {y})");
        }
    }
    let depth = floats(&st.tensor("depth").unwrap());
    assert_eq!(depth, prep.view.depth.data);
    let m: serde_json::Value = serde_json::from_str(&SafeTensors::read_metadata(&bytes).unwrap().1.metadata().as_ref().unwrap()[METADATA_KEY]).unwrap();
    assert_eq!((m["noise"].as_str(), m["dtype"].as_str(), m["avg_depth"].as_f64()), (Some("none"), Some("F32"), Some(1.5)));
}

#[test]
fn views_and_plans() {
    let dataset = sample_dataset();
    let frame = dataset.frame(3).unwrap();
    let (fw, fh) = (frame.gray.width, frame.gray.height);
    assert_eq!((fw, fh), (320, 240));
    let k = frame.intrinsics;

    // Native crop: pixels copied, principal point shifted, focal lengths kept.
    let rect = ViewRect { x0: 37, y0: 21, width: 256, height: 192 };
    let v = make_view(&frame, rect).unwrap();
    assert_eq!(v.gray.get(0, 0), frame.gray.get(37, 21));
    assert_eq!(v.depth.get(255, 191), frame.depth.get(37 + 255, 21 + 191));
    assert_eq!((v.intrinsics.fx, v.intrinsics.fy), (k.fx, k.fy));
    assert_eq!((v.intrinsics.cx, v.intrinsics.cy), (k.cx - 37.0, k.cy - 21.0));
    // Whole frame: the resize of DESIGN.md, intrinsics scaled.
    let whole = make_view(&frame, ViewRect { x0: 0, y0: 0, width: fw, height: fh }).unwrap();
    assert_eq!(whole.intrinsics, k.scaled_to(256, 192).unwrap());
    assert_eq!(whole, codemapping::data::resize::to_network_resolution(&frame).unwrap());
    // A scaled crop: shift, then scale; a pixel's ray is unchanged.
    let rect = ViewRect { x0: 10, y0: 30, width: 208, height: 156 };
    let v = make_view(&frame, rect).unwrap();
    let s = 256.0 / 208.0;
    assert!((v.intrinsics.fx - k.fx * s).abs() < 1e-9);
    let (u, w) = (100.0, 80.0); // a source pixel
    let (cu, cw) = ((u - 10.0 + 0.5) * s - 0.5, (w - 30.0 + 0.5) * s - 0.5);
    let ray_src = ((u - k.cx) / k.fx, (w - k.cy) / k.fy);
    let ray_view = ((cu - v.intrinsics.cx) / v.intrinsics.fx, (cw - v.intrinsics.cy) / v.intrinsics.fy);
    assert!((ray_src.0 - ray_view.0).abs() < 1e-12 && (ray_src.1 - ray_view.1).abs() < 1e-12);
    let err = make_view(&frame, ViewRect { x0: 100, y0: 0, width: 256, height: 192 }).unwrap_err().to_string();
    assert!(err.contains("invalid view rectangle") && err.contains("does not lie inside the 320x240 frame"), "{err}");

    // Plans: deterministic, about half crops, inside the frame, points in range, scale in range.
    let options = ShardOptions::default();
    let n = 2000;
    let mut crops = 0;
    let mut points_sum = 0.0;
    let (mut small, mut large) = (u32::MAX, 0);
    for i in 0..n {
        let p = plan_sample(i / 3, i % 3, fw, fh, &options);
        assert_eq!(p, plan_sample(i / 3, i % 3, fw, fh, &options));
        assert!((200..=1000).contains(&p.points));
        points_sum += p.points as f64;
        let r = p.view;
        assert!(r.x0 + r.width <= fw && r.y0 + r.height <= fh, "{r:?}");
        if p.cropped {
            crops += 1;
            small = small.min(r.width);
            large = large.max(r.width);
            assert_eq!(r.width * 3, r.height * 4, "{r:?}");
        } else {
            assert_eq!(r, ViewRect { x0: 0, y0: 0, width: fw, height: fh });
        }
    }
    let frac = crops as f64 / n as f64;
    assert!((frac - 0.5).abs() < 0.05, "crop fraction {frac}");
    assert!((points_sum / n as f64 - 600.0).abs() < 20.0, "mean points {}", points_sum / n as f64);
    // Scale 0.8..1.25: crops 4k x 3k, k in 52..=80 (208x156 .. 320x240).
    assert_eq!((small, large), (208, 320), "crop widths {small}..{large}");
    // A frame too small for a crop is always resized whole.
    for i in 0..50 {
        let p = plan_sample(i, 0, 200, 150, &options);
        assert!(!p.cropped);
        assert_eq!(p.view, ViewRect { x0: 0, y0: 0, width: 200, height: 150 });
    }
}

#[test]
fn bad_options_are_rejected() {
    let ctx = ctx();
    let dataset = sample_dataset();
    let base = small_options();
    let cases: Vec<(ShardOptions, &str)> = vec![
        (ShardOptions { points_min: 500, points_max: 400, ..base.clone() }, "minimum 500 is larger than the maximum 400"),
        (ShardOptions { points_min: 0, points_max: 0, ..base.clone() }, "points"),
        (ShardOptions { samples_per_frame: 0, ..base.clone() }, "samples per frame"),
        (ShardOptions { samples_per_shard: 0, ..base.clone() }, "samples per shard"),
        (ShardOptions { stride: 0, ..base.clone() }, "stride"),
        (ShardOptions { frames: Some(0), ..base.clone() }, "frames"),
        (ShardOptions { avg_depth: 0.0, ..base.clone() }, "avg depth"),
        (ShardOptions { reproj_avg_px: f32::NAN, ..base.clone() }, "reprojection-error constant"),
        (ShardOptions { crop_probability: 1.5, ..base.clone() }, "crop probability"),
        (ShardOptions { crop_scale: (1.3, 1.2), ..base.clone() }, "crop scale"),
    ];
    for (i, (opts, needle)) in cases.into_iter().enumerate() {
        let out = fresh_dir(&format!("bad{i}"));
        let err = make_training_shards(ctx, &dataset, &out, &opts).unwrap_err().to_string();
        assert!(err.contains(needle), "case {i}: '{err}' does not mention '{needle}'");
        assert!(!out.exists(), "case {i}: output folder created for bad options");
    }
    // An output folder that cannot be created (below a regular file).
    let dir = fresh_dir("blocked");
    fs::create_dir_all(&dir).unwrap();
    let file = dir.join("a_file");
    fs::write(&file, b"x").unwrap();
    let err = make_training_shards(ctx, &dataset, &file.join("shards"), &base).unwrap_err().to_string();
    assert!(err.contains("a_file"), "{err}");
}
