//! Property-based fuzzing (proptest) of the parsers and validators: whatever the input, an `Err`
//! or a valid result, never a panic (proptest reports a panic as a failure and shrinks it).
//! Targets: the weights loader (byte mutations, truncations and splices of the embedded weights;
//! edits of its architecture JSON), the dataset readers (random lines for association, file-list,
//! ground-truth, pose and camera files and the SLAM CSV dumps), keyframe and pose validation
//! (random values, NaN and inf included), the edge-aware fill (random points and guide images), and
//! the C ABI entry points (random arguments; pointers valid or NULL, never dangling).
//!
//! CI runs 64 cases per property (seconds); `PROPTEST_CASES=N` runs N. Failures found are saved
//! in `tests/fuzz.proptest-regressions` (committed) and replayed first on every run.

use std::cell::Cell;
use std::collections::HashMap;
use std::ffi::{CStr, CString};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use codemapping::data::dataset::read_camera_file;
use codemapping::data::seven_scenes::read_pose_file;
use codemapping::data::slam::read_slam_dump;
use codemapping::data::tum::{parse_associations, parse_file_list, parse_groundtruth};
use codemapping::ffi::*;
use codemapping::keyframe::fill::{edge_aware_fill, InputFill, SparsePoint};
use codemapping::keyframe::{GrayImage, Intrinsics, Keyframe, Observation, Pose, ROTATION_TOLERANCE};
use codemapping::net::{Weights, EMBEDDED_WEIGHTS};
use proptest::prelude::*;
use proptest::test_runner::{Config, FileFailurePersistence, TestCaseError, TestRunner};
use safetensors::tensor::TensorView;
use safetensors::SafeTensors;

fn config() -> Config {
    let cases = std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(64);
    // Failures go to one committed file (the default looks for src/lib.rs beside the test).
    let regressions = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fuzz.proptest-regressions");
    Config { cases, failure_persistence: Some(Box::new(FileFailurePersistence::Direct(regressions))), ..Config::default() }
}

fn scratch() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = std::env::temp_dir().join(format!("codemapping-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    })
    .clone()
}

/// `text` written to `name` in a folder of its own per thread and call.
fn write(name: &str, text: &str) -> PathBuf {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let d = scratch().join(N.fetch_add(1, std::sync::atomic::Ordering::Relaxed).to_string());
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

// ---------------------------------------------------------------------------------------------
// Weights

/// The embedded weights' tensors and metadata, to re-serialise with edits.
fn embedded_parts() -> &'static (Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>, HashMap<String, String>) {
    static PARTS: OnceLock<(Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>, HashMap<String, String>)> = OnceLock::new();
    PARTS.get_or_init(|| {
        let st = SafeTensors::deserialize(EMBEDDED_WEIGHTS).unwrap();
        let (_, header) = SafeTensors::read_metadata(EMBEDDED_WEIGHTS).unwrap();
        let tensors = st.tensors().into_iter().map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec())).collect();
        (tensors, header.metadata().clone().unwrap())
    })
}

fn with_metadata(meta: HashMap<String, String>) -> Vec<u8> {
    let (tensors, _) = embedded_parts();
    let views: Vec<(String, TensorView)> = tensors.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, Some(meta)).unwrap()
}

#[test]
fn input_fill_metadata_is_read_and_checked() {
    let (_, meta) = embedded_parts();
    let load = |value: Option<&str>| {
        let mut m = meta.clone();
        m.remove("input_fill");
        if let Some(v) = value {
            m.insert("input_fill".into(), v.into());
        }
        Weights::from_bytes(&with_metadata(m), "edited")
    };
    assert_eq!(load(None).unwrap().input_fill, InputFill::Linear);
    assert_eq!(load(Some("linear")).unwrap().input_fill, InputFill::Linear);
    assert_eq!(load(Some("edge_aware")).unwrap().input_fill, InputFill::EdgeAware);
    let err = load(Some("cubic")).err().expect("an unknown fill accepted").to_string();
    assert!(err.contains("input_fill") && err.contains("cubic"), "{err}");
}

/// The header's length (8 bytes) + the JSON header: where most mutations matter.
fn header_end() -> usize {
    8 + u64::from_le_bytes(EMBEDDED_WEIGHTS[..8].try_into().unwrap()) as usize
}

#[derive(Debug, Clone)]
enum ByteEdit {
    Set(usize, u8),
    Truncate(usize),
    /// Copy `len` bytes from `from` to `to`.
    Splice {
        from: usize,
        to: usize,
        len: usize,
    },
    Insert(usize, Vec<u8>),
}

fn byte_edit() -> impl Strategy<Value = ByteEdit> {
    let n = EMBEDDED_WEIGHTS.len();
    let h = header_end();
    // Half the edits land in the 8-byte length and the JSON header.
    let pos = prop_oneof![0..h, 0..n];
    prop_oneof![
        (pos.clone(), any::<u8>()).prop_map(|(p, b)| ByteEdit::Set(p, b)),
        (0..n).prop_map(ByteEdit::Truncate),
        (0..n, 0..n, 1..256usize).prop_map(|(from, to, len)| ByteEdit::Splice { from, to, len }),
        (pos, prop::collection::vec(any::<u8>(), 1..16)).prop_map(|(p, b)| ByteEdit::Insert(p, b)),
    ]
}

fn apply(bytes: &mut Vec<u8>, e: &ByteEdit) {
    match e {
        ByteEdit::Set(p, b) => {
            if !bytes.is_empty() {
                let n = bytes.len();
                bytes[p % n] = *b;
            }
        }
        ByteEdit::Truncate(n) => bytes.truncate(*n),
        ByteEdit::Splice { from, to, len } => {
            let n = bytes.len();
            if n == 0 {
                return;
            }
            let (from, to) = (from % n, to % n);
            let len = (*len).min(n - from).min(n - to);
            let chunk = bytes[from..from + len].to_vec();
            bytes[to..to + len].copy_from_slice(&chunk);
        }
        ByteEdit::Insert(p, b) => {
            let p = p % (bytes.len() + 1);
            bytes.splice(p..p, b.iter().copied());
        }
    }
}

/// A loaded network description is self-consistent.
fn check_loaded(w: &Weights) {
    assert!(w.avg_depth.is_finite() && w.avg_depth > 0.0);
    assert!(w.tensors.values().all(|t| t.data.iter().all(|v| v.is_finite()) && t.data.len() == t.shape.iter().product::<usize>()));
}

/// Edits of a JSON text: characters replaced, deleted, or inserted from JSON's vocabulary.
fn json_edit() -> impl Strategy<Value = (usize, u8, String)> {
    let tokens = prop_oneof![
        Just("0".to_string()),
        Just("-1".to_string()),
        Just("4294967296".to_string()),
        Just("1e300".to_string()),
        Just("null".to_string()),
        Just("\"\"".to_string()),
        Just("[]".to_string()),
        Just("{}".to_string()),
        Just(",".to_string()),
        Just("\"code\"".to_string()),
        Just("\"input\"".to_string()),
        Just("\"conv2d\"".to_string()),
        Just("\"concat\"".to_string()),
        Just("\"mul\"".to_string()),
        Just("\"reshape\"".to_string()),
        "[a-z_0-9]{1,6}".prop_map(|s| s),
    ];
    (any::<usize>(), 0u8..3, tokens)
}

fn edit_json(text: &str, edits: &[(usize, u8, String)]) -> String {
    let mut s: Vec<char> = text.chars().collect();
    for (pos, kind, token) in edits {
        let p = pos % (s.len() + 1);
        match kind {
            0 if p < s.len() => {
                // Replace a token-sized run.
                let end = (p + token.len()).min(s.len());
                s.splice(p..end, token.chars());
            }
            1 if p < s.len() => {
                let end = (p + 1 + pos % 8).min(s.len());
                s.drain(p..end);
            }
            _ => {
                s.splice(p..p, token.chars());
            }
        }
    }
    s.into_iter().collect()
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn weights_bytes_mutated(edits in prop::collection::vec(byte_edit(), 1..4)) {
        let mut bytes = EMBEDDED_WEIGHTS.to_vec();
        for e in &edits {
            apply(&mut bytes, e);
        }
        if let Ok(w) = Weights::from_bytes(&bytes, "fuzzed") {
            check_loaded(&w);
        }
    }

    #[test]
    fn weights_architecture_edited(edits in prop::collection::vec(json_edit(), 1..4)) {
        let (_, meta) = embedded_parts();
        let mut meta = meta.clone();
        let arch = edit_json(&meta["codemapping.arch"], &edits);
        meta.insert("codemapping.arch".into(), arch);
        if let Ok(w) = Weights::from_bytes(&with_metadata(meta), "fuzzed") {
            check_loaded(&w);
            // A graph that loads describes shapes the network can be built from.
            prop_assert!(w.arch.nodes.iter().all(|n| n.shape.numel() > 0));
        }
    }

    #[test]
    fn weights_metadata_values_edited(key in prop::sample::select(vec!["avg_depth", "reproj_avg_px", "input_fill", "code_size", "input_width", "input_height", "codemapping.version"]), value in "[-+0-9.eEinfaNx ]{0,12}") {
        let (_, meta) = embedded_parts();
        let mut meta = meta.clone();
        meta.insert(key.into(), value);
        if let Ok(w) = Weights::from_bytes(&with_metadata(meta), "fuzzed") {
            check_loaded(&w);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Text files

/// A token of a numeric text line: numbers of every kind, words, separators.
fn token() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => any::<f64>().prop_map(|v| v.to_string()),
        3 => (-5i64..5).prop_map(|v| v.to_string()),
        2 => (0u64..2_000_000_000).prop_map(|v| format!("{}.{:06}", v, v % 1_000_000)),
        1 => prop::sample::select(vec!["nan", "NaN", "inf", "-inf", "1e309", "-0", "", "#", ",", ",,", "\t", "gray/x.png", "depth/x.png", "rgb/1.png", "0x10", "é", "1,5", "\u{0}"]).prop_map(String::from),
        1 => "[ -~]{0,8}",
    ]
}

fn line() -> impl Strategy<Value = String> {
    (prop::collection::vec(token(), 0..18), prop::sample::select(vec![" ", ",", "\t", "  "])).prop_map(|(t, sep)| t.join(sep))
}

fn text() -> impl Strategy<Value = String> {
    prop::collection::vec(line(), 0..8).prop_map(|l| l.join("\n"))
}

/// A CSV: the header of a real dump (maybe shuffled or cut) and random rows.
fn csv(header: &'static str) -> impl Strategy<Value = String> {
    let columns: Vec<&'static str> = header.split(',').collect();
    let n = columns.len();
    (Just(columns).prop_shuffle(), 0..=n, prop::collection::vec(prop::collection::vec(token(), 0..n + 3), 0..6)).prop_map(move |(cols, keep, rows)| {
        let keep = if keep == 0 { n } else { keep };
        let mut out = cols[..keep].join(",");
        for r in rows {
            out.push('\n');
            out.push_str(&r.iter().map(|c| c.replace(',', ";")).collect::<Vec<_>>().join(","));
        }
        out
    })
}

const KEYFRAMES_HEADER: &str = "kf_id,timestamp,fx,fy,cx,cy,width,height,T_wc_00,T_wc_01,T_wc_02,T_wc_03,T_wc_10,T_wc_11,T_wc_12,T_wc_13,T_wc_20,T_wc_21,T_wc_22,T_wc_23,T_wc_30,T_wc_31,T_wc_32,T_wc_33";
const OBSERVATIONS_HEADER: &str = "kf_id,u,v,landmark_id,depth_z,reprojection_error_px";
const COVISIBILITY_HEADER: &str = "kf_id,covis_kf_id,weight";

/// A valid keyframes.csv row for id `id` (so that the other two files get exercised too).
fn valid_keyframe_row(id: u64) -> String {
    format!("{id},{}.5,500,500,320,240,640,480,1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1", 1000 + id)
}

fn check_pose(p: &Pose) {
    let r = p.rotation_matrix();
    let rtr = r.transpose() * r;
    assert!((rtr - glam::DMat3::IDENTITY).to_cols_array().iter().all(|v| v.abs() < 1e-6), "not rigid: {p:?}");
    assert!(p.translation().is_finite());
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn associations_lines(t in text()) {
        if let Ok(list) = parse_associations(&write("associations.txt", &t)) {
            prop_assert!(list.iter().all(|a| a.image_time.is_finite() && a.depth_time.is_finite()));
        }
    }

    #[test]
    fn file_list_lines(t in text()) {
        if let Ok(list) = parse_file_list(&write("rgb.txt", &t)) {
            prop_assert!(list.iter().all(|(ts, _)| ts.is_finite()));
        }
    }

    #[test]
    fn groundtruth_lines(t in text()) {
        if let Ok(poses) = parse_groundtruth(&write("groundtruth.txt", &t)) {
            prop_assert!(!poses.is_empty());
            for (ts, p) in &poses {
                prop_assert!(ts.is_finite());
                check_pose(p);
            }
        }
    }

    #[test]
    fn pose_file_lines(t in text(), rigid_rows in prop::bool::ANY) {
        // Half the cases start from a valid matrix, so that value edits reach the rigidity check.
        let t = if rigid_rows { format!("1 0 0 {t}\n0 1 0 0\n0 0 1 0\n0 0 0 1") } else { t };
        if let Ok(Some(p)) = read_pose_file(&write("frame-000000.pose.txt", &t)) {
            check_pose(&p);
        }
    }

    #[test]
    fn camera_file_lines(t in text()) {
        if let Ok((k, scale)) = read_camera_file(&write("camera.txt", &t)) {
            prop_assert!(k.validate().is_ok());
            prop_assert!(scale.is_none_or(|s| s.is_finite() && s > 0.0));
        }
    }

    #[test]
    fn slam_dump_files(k in csv(KEYFRAMES_HEADER), o in csv(OBSERVATIONS_HEADER), c in csv(COVISIBILITY_HEADER), valid_keyframes in 0u64..3) {
        let mut k = k;
        if valid_keyframes > 0 {
            // A valid header and rows, so that observations and covisibility are parsed too.
            k = std::iter::once(KEYFRAMES_HEADER.to_string()).chain((0..valid_keyframes).map(valid_keyframe_row)).collect::<Vec<_>>().join("\n");
        }
        let dir = write("keyframes.csv", &k);
        let dir = dir.parent().unwrap();
        std::fs::write(dir.join("observations.csv"), &o).unwrap();
        std::fs::write(dir.join("covisibility.csv"), &c).unwrap();
        if let Ok(dump) = read_slam_dump(dir) {
            for kf in &dump.keyframes {
                check_pose(&kf.pose);
                prop_assert!(kf.observations.iter().all(|o| o.depth_z > 0.0 && o.u.is_finite() && o.v.is_finite()));
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Keyframes and poses

/// f64 values, weighted towards the awkward ones.
fn value() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -3.0..3.0f64,
        2 => prop::sample::select(vec![0.0, -0.0, 1.0, -1.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e-300, 1e300, f64::MIN_POSITIVE]),
        1 => any::<f64>(),
    ]
}

fn value32() -> impl Strategy<Value = f32> {
    value().prop_map(|v| v as f32)
}

fn observation() -> impl Strategy<Value = Observation> {
    (value32(), value32(), value32(), value32(), 0u64..20).prop_map(|(u, v, d, e, l)| Observation {
        u: (u + 1.0) * 8.0,
        v: (v + 1.0) * 6.0,
        depth_z: d,
        reprojection_error_px: e,
        landmark_id: l,
    })
}

fn keyframe() -> impl Strategy<Value = Keyframe> {
    (
        (0u64..4, value(), prop::array::uniform4(value()), 0u32..20, 0u32..16, prop_oneof![Just(None), (0usize..400).prop_map(Some)]),
        (
            prop::array::uniform4(value()),
            prop::array::uniform3(value()),
            prop::collection::vec(value32(), 0..8),
            prop::collection::vec(observation(), 0..10),
            prop::collection::vec((0u64..4, any::<u32>()), 0..3),
        ),
    )
        .prop_map(|((id, ts, k, w, h, len), (q, t, gray_values, observations, covisibility))| {
            let pose = Pose::from_quat_translation(glam::DQuat::from_xyzw(q[0], q[1], q[2], q[3]), glam::DVec3::from_array(t)).unwrap_or(Pose::IDENTITY);
            // Half the images have as many values as their size says, so that the rest gets checked.
            let len = len.unwrap_or((w * h) as usize);
            let data = (0..len).map(|i| gray_values.get(i % gray_values.len().max(1)).copied().unwrap_or(0.5).abs().min(1.0)).collect();
            Keyframe {
                id,
                timestamp: ts,
                intrinsics: Intrinsics { fx: k[0] * 100.0, fy: k[1] * 100.0, cx: k[2] * 10.0, cy: k[3] * 10.0, width: w, height: h },
                pose,
                gray: GrayImage { width: w, height: h, data },
                observations,
                covisibility,
            }
        })
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn edge_aware_fill_points(points in prop::collection::vec((value32(), value32(), value32()), 0..60), gray in prop::collection::vec(value32(), 16 * 12), guide_len in prop::option::weighted(0.9, Just(16usize * 12))) {
        // Random points (NaN, infinities, off-image and duplicate pixels, depths of any sign) and a
        // random guide (not only [0, 1]): an error for a guide of the wrong size or with a
        // non-finite pixel, else finite depth >= 0 everywhere, > 0 everywhere when a usable point exists.
        let pts: Vec<SparsePoint> = points.iter().map(|&(u, v, d)| SparsePoint { u: (u + 1.0) * 8.0, v: (v + 1.0) * 6.0, depth: d.abs() * 4.0 }).collect();
        let guide = &gray[..guide_len.unwrap_or(7)];
        match edge_aware_fill(&pts, guide, 16, 12) {
            Err(e) => prop_assert!(guide.len() != 16 * 12 || guide.iter().any(|g| !g.is_finite()), "{e}"),
            Ok(fill) => {
                prop_assert_eq!(fill.len(), 16 * 12);
                prop_assert!(fill.iter().all(|d| d.is_finite() && *d >= 0.0), "{:?}", fill);
                let usable = pts.iter().any(|p| p.depth.is_finite() && p.depth > 0.0 && p.u.round() >= 0.0 && p.v.round() >= 0.0 && p.u.round() < 16.0 && p.v.round() < 12.0);
                prop_assert_eq!(fill.iter().all(|d| *d > 0.0), usable);
            }
        }
    }

    #[test]
    fn keyframe_validation(kf in keyframe()) {
        if kf.validate().is_ok() {
            // What validation promises the GPU side.
            let k = kf.intrinsics;
            prop_assert!(k.fx > 0.0 && k.fy > 0.0 && k.cx.is_finite() && k.cy.is_finite());
            prop_assert_eq!(kf.gray.data.len(), (k.width * k.height) as usize);
            for o in &kf.observations {
                prop_assert!(k.contains(o.u as f64, o.v as f64) && o.depth_z > 0.0 && o.depth_z.is_finite());
            }
            // And what the mapper does with it first: resizing to the network resolution.
            let r = kf.resized(64, 48);
            prop_assert!(r.is_ok(), "{:?}", r.err());
            prop_assert!(r.unwrap().validate().is_ok());
        }
    }

    #[test]
    fn pose_from_matrix(values in prop::array::uniform16(value()), rotation in prop::array::uniform3(-4.0..4.0f64), noise in 0usize..3) {
        // A rigid matrix perturbed in `noise` entries, or 16 random values.
        let m = if noise < 2 {
            let r = glam::DMat4::from_euler(glam::EulerRot::XYZ, rotation[0], rotation[1], rotation[2]);
            let mut a = r.transpose().to_cols_array();
            for (i, v) in values.iter().enumerate().take(noise * 3) {
                a[(i * 7) % 16] += v * 1e-3;
            }
            a
        } else {
            values
        };
        if let Ok(p) = Pose::from_row_major(&m) {
            check_pose(&p);
            let back = p.to_row_major();
            prop_assert!(back.iter().zip(&m).all(|(a, b)| (a - b).abs() <= 10.0 * ROTATION_TOLERANCE * b.abs().max(1.0)));
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The C ABI

/// A mapper for the C ABI cases, on the small test network.
fn c_mapper() -> *mut CmMapper {
    std::env::set_var("XDG_RUNTIME_DIR", "/tmp");
    let path = CString::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_small.safetensors").to_str().unwrap()).unwrap();
    let opts = CmOptions {
        volume_min: [0.0; 3],
        volume_max: [0.0; 3],
        voxel_size: 0.1,
        truncation_voxels: 3.0,
        queue_capacity: 1,
        max_blocks: 256,
        retained_keyframes: 0,
        refinement: 0,
        flip_average: 0,
    };
    let mut m = std::ptr::null_mut();
    assert_eq!(unsafe { cm_mapper_create(path.as_ptr(), &opts, &mut m) }, CmStatus::Ok);
    m
}

/// A C keyframe whose every pointer is NULL or points at a buffer of at least the stated length.
#[derive(Debug, Clone)]
struct CInput {
    id: u64,
    values: [f64; 5],
    width: u32,
    height: u32,
    t_wc: [f64; 16],
    gray: Option<Vec<f32>>,
    gray_len: usize,
    observations: Option<Vec<(f32, f32, f32, f32, u64)>>,
    num_observations: usize,
    covisible: Option<Vec<(u64, u32)>>,
    /// Sizes, lengths, pose and focal lengths made consistent (half the inputs), so that valid
    /// keyframes reach the mapper and the checks after validation run too.
    consistent: bool,
}

fn c_input() -> impl Strategy<Value = CInput> {
    (
        (0u64..64, prop::array::uniform5(value()), 0u32..12, 0u32..10, prop::array::uniform16(value()), prop::bool::weighted(0.5)),
        (prop::option::weighted(0.9, prop::collection::vec(0.0f32..1.0, 0..120)), prop_oneof![Just(None), (0usize..130).prop_map(Some)]),
        (prop::option::weighted(0.9, prop::collection::vec((value32(), value32(), value32(), value32(), 0u64..30), 0..12)), 0usize..14),
        prop::option::of(prop::collection::vec((0u64..64, any::<u32>()), 0..4)),
        prop::bool::ANY,
    )
        .prop_map(|((id, values, width, height, t, identity), (gray, gray_len), (observations, num_observations), covisible, consistent)| {
            let (width, height) = if consistent { (width.max(2), height.max(2)) } else { (width, height) };
            let (identity, gray_len, num_observations) = if consistent { (true, None, usize::MAX) } else { (identity, gray_len, num_observations) };
            let gray = if consistent { Some(gray.unwrap_or_default()) } else { gray };
            let finite = |x: f32| if x.is_finite() { x.clamp(-1.0, 1.0) } else { 0.5 };
            let observations = if consistent {
                let mut o: Vec<_> =
                    observations.unwrap_or_default().into_iter().map(|(u, v, d, e, l)| (finite(u), finite(v), finite(d), finite(e), l)).collect();
                o.push((0.0, 0.0, 1.0, 1.0, 1));
                Some(o)
            } else {
                observations
            };
            // Half the poses are the identity, so that the other fields get checked.
            let t_wc = if identity { Pose::IDENTITY.to_row_major() } else { t };
            // Lengths never exceed the buffers (a longer length would be the caller's bug).
            // Half the images are as long as their size says (and the buffer holds that many).
            let pixels = (width * height) as usize;
            let gray = gray.map(|g| if gray_len.is_none() { vec![g.first().copied().unwrap_or(0.5); pixels] } else { g });
            let gray_len = gray_len.unwrap_or(pixels);
            let gray_len = gray.as_ref().map_or(gray_len, |g| gray_len.min(g.len()));
            let num_observations = observations.as_ref().map_or(num_observations, |o| num_observations.min(o.len()));
            CInput { id, values, width, height, t_wc, gray, gray_len, observations, num_observations, covisible, consistent }
        })
}

/// Arguments of one C call sequence: keyframes, a window and its length, a depth query's id and
/// capacity, and which output pointers are NULL.
type CAbiCase = (Vec<CInput>, Option<Vec<u64>>, usize, u64, usize, [bool; 4]);

fn c_abi_case() -> impl Strategy<Value = CAbiCase> {
    (
        prop::collection::vec(c_input(), 0..3),
        prop::option::weighted(0.9, prop::collection::vec(0u64..64, 0..10)),
        0usize..11,
        0u64..64,
        0usize..4000,
        any::<[bool; 4]>(),
    )
}

/// `cm_submit_window` with the case's keyframes and window, then `cm_get_depth`: never a panic,
/// never an error without a message, only finite depth.
fn c_abi_calls(m: *mut CmMapper, (inputs, window, window_len, depth_id, capacity, null_outputs): CAbiCase, accepted: &Cell<u64>) -> Result<(), TestCaseError> {
    let obs: Vec<Vec<CmObservation>> = inputs
        .iter()
        .map(|i| {
            // Most pixels land in the image (when the values are in [-1, 1]) and most depths
            // are positive, so that valid keyframes reach the mapper too.
            let (w, h) = (i.width as f32, i.height as f32);
            i.observations
                .iter()
                .flatten()
                .map(|&(u, v, d, e, l)| CmObservation {
                    u: (u.clamp(-2.0, 2.0) + 1.0) * 0.5 * (w - 1.0),
                    v: (v.clamp(-2.0, 2.0) + 1.0) * 0.5 * (h - 1.0),
                    depth_z: d.abs() + if l % 3 == 0 { 0.0 } else { 1.0 },
                    reprojection_error_px: e.abs(),
                    landmark_id: l,
                })
                .collect()
        })
        .collect();
    let cov: Vec<(Vec<u64>, Vec<u32>)> = inputs.iter().map(|i| i.covisible.iter().flatten().copied().unzip()).collect();
    let kfs: Vec<CmKeyframe> = inputs
        .iter()
        .zip(&obs)
        .zip(&cov)
        .map(|((i, o), (cid, cw))| CmKeyframe {
            id: i.id,
            fx: 20.0 + i.values[1].abs(),
            fy: if i.values[2] > 0.0 || i.consistent { 20.0 } else { i.values[2] },
            timestamp: if i.consistent { 0.0 } else { i.values[0] },
            cx: if i.consistent { 1.0 } else { i.values[3] + 5.0 },
            cy: if i.consistent { 1.0 } else { i.values[4] + 4.0 },
            width: i.width,
            height: i.height,
            t_wc: i.t_wc,
            gray: i.gray.as_ref().map_or(std::ptr::null(), |g| g.as_ptr()),
            gray_len: i.gray_len,
            observations: if i.observations.is_some() { o.as_ptr() } else { std::ptr::null() },
            num_observations: i.num_observations,
            covisible_ids: if i.covisible.is_some() { cid.as_ptr() } else { std::ptr::null() },
            covisible_weights: if i.covisible.is_some() { cw.as_ptr() } else { std::ptr::null() },
            num_covisible: if i.covisible.is_some() { cid.len() } else { 0 },
        })
        .collect();
    // Often a window of the new keyframes themselves, which the mapper may accept.
    let window = match (inputs.first(), window_len % 2) {
        (Some(first), 0) if first.consistent => Some(inputs.iter().map(|i| i.id).collect()),
        _ => window,
    };
    let window_len = window.as_ref().map_or(window_len, |w| if window_len % 2 == 0 { w.len() } else { window_len.min(w.len()) });
    let mut coalesced = 0u32;
    let s = unsafe {
        cm_submit_window(
            m,
            if kfs.is_empty() { std::ptr::null() } else { kfs.as_ptr() },
            kfs.len(),
            window.as_ref().map_or(std::ptr::null(), |w| w.as_ptr()),
            window_len,
            if null_outputs[0] { std::ptr::null_mut() } else { &mut coalesced },
        )
    };
    let message = unsafe { CStr::from_ptr(cm_last_error()) }.to_string_lossy().into_owned();
    prop_assert_ne!(s, CmStatus::ErrPanic, "{}", message);
    prop_assert!(s == CmStatus::Ok || !message.is_empty(), "{:?} without a message", s);
    if std::env::var("CODEMAPPING_FUZZ_VERBOSE").is_ok() {
        eprintln!("cm_submit_window: {s:?} {message}");
    }
    if s == CmStatus::Ok {
        accepted.set(accepted.get() + 1);
    }

    let mut depth = vec![0f32; capacity];
    let mut uncertainty = vec![0f32; capacity];
    let (mut w, mut h, mut r) = (0u32, 0u32, 0u32);
    let s = unsafe {
        cm_get_depth(
            m,
            depth_id,
            if null_outputs[1] { std::ptr::null_mut() } else { depth.as_mut_ptr() },
            if null_outputs[2] { std::ptr::null_mut() } else { uncertainty.as_mut_ptr() },
            capacity,
            &mut w,
            &mut h,
            if null_outputs[3] { std::ptr::null_mut() } else { &mut r },
        )
    };
    prop_assert_ne!(s, CmStatus::ErrPanic);
    if s == CmStatus::Ok {
        prop_assert!(depth[..(w * h) as usize].iter().all(|d| d.is_finite() && *d >= 0.0));
    }
    Ok(())
}

#[test]
fn c_abi_random_arguments_then_mesh() {
    // Random calls, then a mesh of whatever they left (the two-call protocol), then the mapper is
    // destroyed: its worker and its Vulkan device end before the process does.
    let m = c_mapper();
    let accepted = Cell::new(0u64);
    let calls = TestRunner::new(config()).run(&c_abi_case(), |case| c_abi_calls(m, case, &accepted));
    let (mut nv, mut nt) = (0usize, 0usize);
    let mesh = unsafe {
        let flushed = cm_flush(m);
        let sized = cm_extract_mesh(m, std::ptr::null_mut(), std::ptr::null_mut(), 0, std::ptr::null_mut(), 0, &mut nv, &mut nt);
        let (mut p, mut n, mut t) = (vec![0f32; 3 * nv], vec![0f32; 3 * nv], vec![0u32; 3 * nt]);
        let filled = cm_extract_mesh(m, p.as_mut_ptr(), n.as_mut_ptr(), nv, t.as_mut_ptr(), nt, &mut nv, &mut nt);
        (flushed, sized, filled, t.iter().all(|&i| (i as usize) < nv))
    };
    unsafe { cm_mapper_destroy(m) };
    calls.unwrap();
    let (flushed, sized, filled, indices_in_range) = mesh;
    assert_ne!(flushed, CmStatus::ErrPanic);
    assert!(sized == CmStatus::Ok || sized == CmStatus::ErrBufferTooSmall, "{sized:?}");
    assert_eq!(filled, CmStatus::Ok);
    assert!(indices_in_range);
    eprintln!("C ABI: {} random submissions accepted; mesh of {nv} vertices", accepted.get());
}
