//! Bad inputs, one table: every case names its layer (the Rust API, the command line, the C ABI),
//! what it feeds in, and the words its error must contain (the input and the problem). A case
//! passes when the input is rejected with such a message: an `Err`, a nonzero exit with the message
//! on stderr, or a `CM_ERR_*` status with the message in `cm_last_error()`. A panic (caught here),
//! an exit by panic (status 101) or a `CM_ERR_PANIC` fails it, and so does a hang: CLI cases are
//! killed after [`CLI_TIMEOUT`], and a watchdog ends the binary if an in-process case runs longer
//! than [`CASE_TIMEOUT`]. A few inputs are legal but degenerate (`Expect::Handled`): their case
//! checks the documented handling instead. README.md states the number of cases; a test checks it.

use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use codemapping::data::dataset::read_camera_file;
use codemapping::data::seven_scenes::read_pose_file;
use codemapping::data::slam::read_slam_dump;
use codemapping::data::tum::{parse_associations, parse_file_list, parse_groundtruth};
use codemapping::data::{Dataset, DatasetKind, DatasetOptions};
use codemapping::ffi::*;
use codemapping::fusion::{BlockConfig, TsdfConfig, VolumeConfig};
use codemapping::gpu::{GpuContext, Shape, Tensor};
use codemapping::keyframe::{DepthImage, GrayImage, Intrinsics, Keyframe, Observation, Pose};
use codemapping::mapper::{Mapper, MapperOptions, WindowSubmission};
use codemapping::net::Weights;
use codemapping::optim::window::select_window;
use glam::{DMat4, DQuat, DVec3};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};

const CLI_TIMEOUT: Duration = Duration::from_secs(120);
const CASE_TIMEOUT: Duration = Duration::from_secs(300);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Layer {
    Api,
    Cli,
    CAbi,
}

enum Expect {
    /// Rejected; the message contains every word.
    Error(&'static [&'static str]),
    /// Accepted by design; the case's own description of what happened contains every word.
    Handled(&'static [&'static str]),
}

/// `Err(message)`: rejected with that message; `Ok(note)`: accepted, `note` says what happened.
type Outcome = Result<String, String>;

struct Case {
    name: &'static str,
    layer: Layer,
    expect: Expect,
    run: fn(&mut Env) -> Outcome,
}

/// What the cases of one layer share, created when first needed.
struct Env {
    dir: PathBuf,
    mapper: Option<Mapper>,
    ctx: Option<GpuContext>,
    cm: *mut CmMapper,
}

impl Env {
    fn new(layer: Layer) -> Env {
        std::env::set_var("XDG_RUNTIME_DIR", "/tmp");
        let dir = std::env::temp_dir().join(format!("codemapping-bad-input-{layer:?}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Env { dir, mapper: None, ctx: None, cm: std::ptr::null_mut() }
    }
    /// A fresh empty folder for one case.
    fn folder(&self, name: &str) -> PathBuf {
        let d = self.dir.join(name);
        std::fs::remove_dir_all(&d).ok();
        std::fs::create_dir_all(&d).unwrap();
        d
    }
    /// A mapper (64x48 fixture network) that has keyframe 0 already.
    fn mapper(&mut self) -> &mut Mapper {
        self.mapper.get_or_insert_with(|| {
            let mut m = Mapper::new(small_weights(), blocks()).unwrap();
            m.submit(WindowSubmission { new_keyframes: vec![keyframe(0)], window: vec![0] }).unwrap();
            m
        })
    }
    fn submit(&mut self, new_keyframes: Vec<Keyframe>, window: Vec<u64>) -> Outcome {
        self.mapper().submit(WindowSubmission { new_keyframes, window }).map(|n| format!("accepted ({n} coalesced)")).map_err(|e| e.to_string())
    }
    fn ctx(&mut self) -> &GpuContext {
        self.ctx.get_or_insert_with(|| GpuContext::new().unwrap())
    }
    /// A C mapper (fixture network) that has keyframe 0 already.
    fn cm(&mut self) -> *mut CmMapper {
        if self.cm.is_null() {
            let path = CString::new(fixture("net_small.safetensors").to_str().unwrap()).unwrap();
            let mut m = std::ptr::null_mut();
            unsafe {
                assert_eq!(cm_mapper_create(path.as_ptr(), &c_options(), &mut m), CmStatus::Ok, "{}", last_error());
                let k = CKeyframe::new(keyframe(0));
                assert_eq!(cm_submit_window(m, &k.raw(), 1, [0u64].as_ptr(), 1, std::ptr::null_mut()), CmStatus::Ok, "{}", last_error());
            }
            self.cm = m;
        }
        self.cm
    }
}

impl Drop for Env {
    fn drop(&mut self) {
        unsafe { cm_mapper_destroy(self.cm) };
        std::fs::remove_dir_all(&self.dir).ok();
    }
}

// ---------------------------------------------------------------------------------------------
// Inputs

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}
fn sample() -> PathBuf {
    root().join("assets/tum_fr1_rpy")
}
fn fixture(name: &str) -> PathBuf {
    root().join("tests/fixtures").join(name)
}
fn small_weights() -> Weights {
    Weights::load(&fixture("net_small.safetensors")).unwrap()
}
fn blocks() -> MapperOptions {
    MapperOptions::new(VolumeConfig::Blocks(BlockConfig { voxel_size: 0.05, truncation: 0.2, max_blocks: 1024 }))
}
fn c_options() -> CmOptions {
    CmOptions {
        volume_min: [0.0; 3],
        volume_max: [0.0; 3],
        voxel_size: 0.05,
        truncation_voxels: 4.0,
        queue_capacity: 0,
        max_blocks: 1024,
        retained_keyframes: 0,
        refinement: 0,
        flip_average: 0,
    }
}

/// A valid 32x24 keyframe facing a wall at 2 m, with 12 points on it.
fn keyframe(id: u64) -> Keyframe {
    let (w, h) = (32u32, 24u32);
    let intrinsics = Intrinsics::new(30.0, 30.0, 15.5, 11.5, w, h).unwrap();
    let gray = GrayImage { width: w, height: h, data: (0..w * h).map(|p| 0.5 + 0.4 * ((p % w) as f32 * 0.7).sin()).collect() };
    let observations = (0..12u64)
        .map(|l| Observation { u: 2.0 + 2.5 * l as f32, v: 4.0 + (l % 4) as f32 * 5.0, depth_z: 2.0, reprojection_error_px: 1.0, landmark_id: l })
        .collect();
    let pose = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(0.02 * id as f64, 0.0, 0.0)).unwrap();
    Keyframe { id, timestamp: id as f64 * 0.1, intrinsics, pose, gray, observations, covisibility: vec![] }
}

/// Keyframe 1 changed by `edit`, submitted with the window [0, 1].
fn submit_edited(env: &mut Env, edit: fn(&mut Keyframe)) -> Outcome {
    let mut kf = keyframe(1);
    edit(&mut kf);
    env.submit(vec![kf], vec![0, 1])
}

/// A keyframe as the C ABI takes it, owning the memory its pointers point into.
struct CKeyframe {
    kf: Keyframe,
    t_wc: [f64; 16],
    obs: Vec<CmObservation>,
    gray_len: usize,
    gray_null: bool,
}

impl CKeyframe {
    fn new(kf: Keyframe) -> CKeyframe {
        let obs = kf
            .observations
            .iter()
            .map(|o| CmObservation { u: o.u, v: o.v, depth_z: o.depth_z, reprojection_error_px: o.reprojection_error_px, landmark_id: o.landmark_id })
            .collect();
        CKeyframe { t_wc: kf.pose.to_row_major(), gray_len: kf.gray.data.len(), obs, kf, gray_null: false }
    }
    fn raw(&self) -> CmKeyframe {
        let k = &self.kf.intrinsics;
        CmKeyframe {
            id: self.kf.id,
            timestamp: self.kf.timestamp,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            width: k.width,
            height: k.height,
            t_wc: self.t_wc,
            gray: if self.gray_null { std::ptr::null() } else { self.kf.gray.data.as_ptr() },
            gray_len: self.gray_len,
            observations: self.obs.as_ptr(),
            num_observations: self.obs.len(),
            covisible_ids: std::ptr::null(),
            covisible_weights: std::ptr::null(),
            num_covisible: 0,
        }
    }
}

fn last_error() -> String {
    unsafe { CStr::from_ptr(cm_last_error()) }.to_string_lossy().into_owned()
}

/// A C ABI status as an outcome; the message must be set on failure.
fn status(s: CmStatus) -> Outcome {
    match s {
        CmStatus::Ok => Ok("CM_OK".into()),
        s => Err(format!("{s:?}: {}", last_error())),
    }
}

/// Keyframe 1 changed by `edit` (the C description), submitted through `cm_submit_window`.
fn c_submit_edited(env: &mut Env, edit: fn(&mut CKeyframe)) -> Outcome {
    let m = env.cm();
    let mut k = CKeyframe::new(keyframe(1));
    edit(&mut k);
    status(unsafe { cm_submit_window(m, &k.raw(), 1, [0u64, 1].as_ptr(), 2, std::ptr::null_mut()) })
}

unsafe extern "C" fn ignore_log(_level: std::ffi::c_int, _message: *const std::ffi::c_char, _user_data: *mut std::ffi::c_void) {}

fn c_create(path: Option<&Path>, options: CmOptions) -> Outcome {
    let path = path.map(|p| CString::new(p.to_str().unwrap()).unwrap());
    let mut m = std::ptr::null_mut();
    let s = unsafe { cm_mapper_create(path.as_ref().map_or(std::ptr::null(), |p| p.as_ptr()), &options, &mut m) };
    unsafe { cm_mapper_destroy(m) };
    status(s)
}

fn identity_row_major() -> [f64; 16] {
    Pose::IDENTITY.to_row_major()
}

/// The fixture weights rewritten: `edit` may change the tensors (name, dtype, shape, bytes) and
/// the metadata.
fn rewrite_weights(edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut std::collections::HashMap<String, String>)) -> Vec<u8> {
    rewrite_weights_of("net_small.safetensors", edit)
}

/// Fixture `name` with `from` replaced by `to` in its architecture JSON (the case fails loudly if
/// the fixture's JSON no longer holds `from`).
fn edit_arch(name: &str, from: &str, to: &str) -> Vec<u8> {
    rewrite_weights_of(name, |_, m| {
        let arch = m["codemapping.arch"].replace(from, to);
        assert_ne!(arch, m["codemapping.arch"], "fixture arch JSON changed form; update this case");
        m.insert("codemapping.arch".into(), arch);
    })
}

fn rewrite_weights_of(
    name: &str,
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut std::collections::HashMap<String, String>),
) -> Vec<u8> {
    let bytes = std::fs::read(fixture(name)).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> =
        st.tensors().into_iter().map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec())).collect();
    edit(&mut tensors, &mut meta);
    let views: Vec<(String, TensorView)> = tensors.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, Some(meta)).unwrap()
}

fn weights_error(bytes: &[u8]) -> Outcome {
    Weights::from_bytes(bytes, "test.safetensors").map(|_| "loaded".into()).map_err(|e| e.to_string())
}

fn truncated_weights() -> Vec<u8> {
    let b = std::fs::read(fixture("net_small.safetensors")).unwrap();
    b[..b.len() / 2].to_vec()
}
fn wrong_dtype_weights() -> Vec<u8> {
    rewrite_weights(|t, _| t.iter_mut().find(|(n, ..)| n == "enc0.bias").unwrap().1 = Dtype::I32)
}
fn wrong_shape_weights() -> Vec<u8> {
    rewrite_weights(|t, _| t.iter_mut().find(|(n, ..)| n == "enc1b.weight").unwrap().2 = vec![24, 24, 9])
}
fn missing_tensor_weights() -> Vec<u8> {
    rewrite_weights(|t, _| t.retain(|(n, ..)| n != "feat1.weight"))
}

/// `bytes` written to `name` in a fresh folder of the case.
fn file_with(env: &Env, case: &str, name: &str, bytes: &[u8]) -> PathBuf {
    let p = env.folder(case).join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// A copy of the bundled TUM sample's text files (image folders linked), with `file` replaced by
/// `edit` of its text.
fn tum_copy(env: &Env, case: &str, file: &str, edit: impl FnOnce(&str) -> String) -> PathBuf {
    let d = env.folder(case).join("tum_fr1_copy");
    std::fs::create_dir_all(&d).unwrap();
    for f in ["associations.txt", "groundtruth.txt", "camera.txt"] {
        std::fs::copy(sample().join(f), d.join(f)).unwrap();
    }
    for f in ["gray", "depth"] {
        std::os::unix::fs::symlink(sample().join(f), d.join(f)).unwrap();
    }
    let text = std::fs::read_to_string(d.join(file)).unwrap_or_default();
    std::fs::write(d.join(file), edit(&text)).unwrap();
    d
}

/// The TUM copy whose first association points at `image` (written into the copy).
fn tum_with_first_image(env: &Env, case: &str, image: impl FnOnce(&Path)) -> PathBuf {
    let d = tum_copy(env, case, "associations.txt", |t| {
        let mut lines: Vec<String> = t.lines().map(String::from).collect();
        let f: Vec<&str> = lines[0].split_whitespace().collect();
        lines[0] = format!("{} bad.png {} {}", f[0], f[2], f[3]);
        lines.join("\n")
    });
    image(&d.join("bad.png"));
    d
}

/// A copy of the bundled ORB-SLAM3 dump with `file` replaced by `edit` of its text.
fn slam_copy(env: &Env, case: &str, file: &str, edit: impl FnOnce(&str) -> String) -> PathBuf {
    let d = env.folder(case).join("slam");
    std::fs::create_dir_all(&d).unwrap();
    for f in ["keyframes.csv", "observations.csv", "covisibility.csv"] {
        std::fs::copy(sample().join("orbslam3").join(f), d.join(f)).unwrap();
    }
    let text = std::fs::read_to_string(d.join(file)).unwrap();
    std::fs::write(d.join(file), edit(&text)).unwrap();
    d
}

/// `text` with line `n` (0-based) replaced.
fn with_line(text: &str, n: usize, line: &str) -> String {
    let mut lines: Vec<&str> = text.lines().collect();
    lines[n] = line;
    lines.join("\n") + "\n"
}

/// Line `n` of a CSV with column `column` (by header name) set to `value`.
fn with_cell(text: &str, n: usize, column: &str, value: &str) -> String {
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    let c = lines[0].split(',').position(|h| h == column).unwrap();
    let mut cells: Vec<String> = lines[n].split(',').map(String::from).collect();
    cells[c] = value.into();
    lines[n] = cells.join(",");
    lines.join("\n") + "\n"
}

fn dataset_error(kind: DatasetKind, path: &Path) -> Outcome {
    Dataset::open(kind, path, &DatasetOptions::default()).and_then(|d| d.frame(0)).map(|_| "opened".into()).map_err(|e| e.to_string())
}

fn text_file(env: &Env, case: &str, name: &str, text: &str) -> PathBuf {
    file_with(env, case, name, text.as_bytes())
}

/// A one-frame 7-Scenes folder with the given pose file text.
fn seven_scenes_with_pose(env: &Env, case: &str, pose: &str) -> PathBuf {
    let d = env.folder(case);
    image::GrayImage::from_pixel(64, 48, image::Luma([128u8])).save(d.join("frame-000000.gray.png")).unwrap();
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(64, 48, image::Luma([2000u16])).save(d.join("frame-000000.depth.png")).unwrap();
    std::fs::write(d.join("frame-000000.pose.txt"), pose).unwrap();
    d
}

/// Runs the CLI with a timeout; `Err(stderr)` on a nonzero exit. Exit by panic (101) or by the
/// timeout is reported as accepted-with-a-note, so that the case fails with that note.
fn cli(args: &[&str]) -> Outcome {
    let mut child =
        Command::new(env!("CARGO_BIN_EXE_codemapping")).args(args).env("XDG_RUNTIME_DIR", "/tmp").stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            return match status.code() {
                Some(0) => Ok(format!("exit 0: {err}")),
                Some(1) => Err(err),
                other => Ok(format!("exit {other:?} (a panic or a signal): {err}")),
            };
        }
        if start.elapsed() > CLI_TIMEOUT {
            child.kill().ok();
            child.wait().ok();
            return Ok(format!("hung: killed after {CLI_TIMEOUT:?}"));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn kernel_error(ctx: &GpuContext, key: &str, source: &str) -> Outcome {
    let result = ctx.kernel(key, || source.to_string());
    // The context must stay usable after the refusal.
    let t = Tensor::empty(ctx, Shape::new(1, 1, 1, 8));
    codemapping::gpu::common::fill(ctx, &t, 2.0).map_err(|e| format!("context unusable after the bad kernel: {e}"))?;
    match t.download(ctx) {
        Ok(v) if v == vec![2.0; 8] => {}
        other => return Ok(format!("context unusable after the bad kernel: {other:?}")),
    }
    result.map(|_| "compiled".into()).map_err(|e| e.to_string())
}

// ---------------------------------------------------------------------------------------------
// The cases

use Expect::{Error as E, Handled as H};
use Layer::{Api, CAbi, Cli};

static CASES: &[Case] = &[
    // Images: wrong size, empty, out-of-range values.
    Case {
        name: "gray image with fewer values than its size",
        layer: Api,
        expect: E(&["gray image", "needs 6 values, got 5"]),
        run: |_| GrayImage::new(3, 2, vec![0.5; 5]).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "empty gray image (0x0)",
        layer: Api,
        expect: E(&["gray image", "size must be > 0"]),
        run: |_| GrayImage::new(0, 0, vec![]).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "gray value outside [0, 1]",
        layer: Api,
        expect: E(&["gray image", "pixel (1, 0) is 1.5"]),
        run: |_| GrayImage::new(2, 1, vec![0.5, 1.5]).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "keyframe gray image of another size than its intrinsics",
        layer: Api,
        expect: E(&["keyframe 1", "gray image is 16x24 but the intrinsics are for 32x24"]),
        run: |e| submit_edited(e, |k| k.gray = GrayImage::filled(16, 24, 0.5)),
    },
    Case {
        name: "keyframe with an empty gray image",
        layer: Api,
        expect: E(&["keyframe 1", "gray image", "size must be > 0"]),
        run: |e| submit_edited(e, |k| k.gray = GrayImage { width: 0, height: 0, data: vec![] }),
    },
    Case {
        name: "keyframe gray with NaN",
        layer: Api,
        expect: E(&["keyframe 1: gray image", "NaN"]),
        run: |e| submit_edited(e, |k| k.gray.data[5] = f32::NAN),
    },
    Case {
        name: "depth image with more values than its size",
        layer: Api,
        expect: E(&["depth image", "needs 4 values, got 5"]),
        run: |_| DepthImage::new(2, 2, vec![1.0; 5]).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "C: gray length differs from width x height",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1", "gray has 767 values for 32x24"]),
        run: |e| c_submit_edited(e, |k| k.gray_len -= 1),
    },
    Case { name: "C: gray pointer NULL", layer: CAbi, expect: E(&["ErrNull", "keyframe 1 gray is NULL"]), run: |e| c_submit_edited(e, |k| k.gray_null = true) },
    Case {
        name: "C: empty image (0x0, no pixels)",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1", "image size must be > 0"]),
        run: |e| {
            c_submit_edited(e, |k| {
                k.kf.intrinsics.width = 0;
                k.kf.intrinsics.height = 0;
                k.gray_len = 0;
            })
        },
    },
    Case {
        name: "dataset image of the wrong size",
        layer: Api,
        expect: E(&["bad.png", "inconsistent sizes", "10x10", "320x240"]),
        run: |e| {
            let d = tum_with_first_image(e, "wrong-size-image", |p| image::GrayImage::new(10, 10).save(p).unwrap());
            dataset_error(DatasetKind::Tum, &d)
        },
    },
    Case {
        name: "dataset image file empty (0 bytes)",
        layer: Api,
        expect: E(&["bad.png", "unreadable image"]),
        run: |e| {
            let d = tum_with_first_image(e, "empty-image", |p| std::fs::write(p, b"").unwrap());
            dataset_error(DatasetKind::Tum, &d)
        },
    },
    Case {
        name: "CLI: dataset image of the wrong size",
        layer: Cli,
        expect: E(&["bad.png", "inconsistent sizes"]),
        run: |e| {
            let d = tum_with_first_image(e, "cli-wrong-size-image", |p| image::GrayImage::new(10, 10).save(p).unwrap());
            cli(&["eval", "--dataset", "tum", "--path", s(&d), "--frames", "1"])
        },
    },
    Case {
        name: "CLI: dataset image file empty",
        layer: Cli,
        expect: E(&["bad.png", "unreadable image"]),
        run: |e| {
            let d = tum_with_first_image(e, "cli-empty-image", |p| std::fs::write(p, b"").unwrap());
            cli(&["eval", "--dataset", "tum", "--path", s(&d), "--frames", "1"])
        },
    },
    Case {
        name: "CLI: dataset image that is not a PNG",
        layer: Cli,
        expect: E(&["bad.png", "unreadable image"]),
        run: |e| {
            let d = tum_with_first_image(e, "cli-text-image", |p| std::fs::write(p, b"not an image at all").unwrap());
            cli(&["eval", "--dataset", "tum", "--path", s(&d), "--frames", "1"])
        },
    },
    // Depth: NaN, inf, negative, zero.
    Case {
        name: "depth image with NaN",
        layer: Api,
        expect: E(&["depth image", "pixel (1, 0) is NaN"]),
        run: |_| DepthImage::new(2, 1, vec![1.0, f32::NAN]).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "depth image with inf",
        layer: Api,
        expect: E(&["depth image", "is inf"]),
        run: |_| DepthImage::new(2, 1, vec![f32::INFINITY, 1.0]).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "depth image with a negative value",
        layer: Api,
        expect: E(&["depth image", "is -1", ">= 0"]),
        run: |_| DepthImage::new(2, 1, vec![1.0, -1.0]).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "observation depth NaN",
        layer: Api,
        expect: E(&["keyframe 1 observation 3 (landmark 3)", "depth_z is NaN"]),
        run: |e| submit_edited(e, |k| k.observations[3].depth_z = f32::NAN),
    },
    Case {
        name: "observation depth inf",
        layer: Api,
        expect: E(&["keyframe 1 observation 0", "depth_z is inf"]),
        run: |e| submit_edited(e, |k| k.observations[0].depth_z = f32::INFINITY),
    },
    Case {
        name: "observation depth negative",
        layer: Api,
        expect: E(&["keyframe 1 observation 0", "depth_z is -2", "> 0"]),
        run: |e| submit_edited(e, |k| k.observations[0].depth_z = -2.0),
    },
    Case {
        name: "observation depth zero",
        layer: Api,
        expect: E(&["keyframe 1 observation 0", "depth_z is 0", "> 0"]),
        run: |e| submit_edited(e, |k| k.observations[0].depth_z = 0.0),
    },
    Case {
        name: "observation reprojection error negative",
        layer: Api,
        expect: E(&["keyframe 1 observation 0", "reprojection_error_px is -1"]),
        run: |e| submit_edited(e, |k| k.observations[0].reprojection_error_px = -1.0),
    },
    Case {
        name: "C: observation depth NaN",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1 observation 2", "depth_z is NaN"]),
        run: |e| c_submit_edited(e, |k| k.obs[2].depth_z = f32::NAN),
    },
    Case {
        name: "C: observation depth zero",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1 observation 0", "depth_z is 0"]),
        run: |e| c_submit_edited(e, |k| k.obs[0].depth_z = 0.0),
    },
    Case {
        name: "C: observation depth -inf",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1 observation 0", "depth_z is -inf"]),
        run: |e| c_submit_edited(e, |k| k.obs[0].depth_z = f32::NEG_INFINITY),
    },
    Case {
        name: "SLAM dump: observation with negative depth",
        layer: Api,
        expect: E(&["observations.csv", "line 2", "depth (> 0)"]),
        run: |e| {
            let d = slam_copy(e, "slam-negative-depth", "observations.csv", |t| with_cell(t, 1, "depth_cam", "-1.5"));
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "CLI: SLAM dump observation depth NaN",
        layer: Cli,
        expect: E(&["observations.csv", "line 2", "must be finite"]),
        run: |e| {
            let d = slam_copy(e, "cli-slam-nan-depth", "observations.csv", |t| with_cell(t, 1, "depth_cam", "nan"));
            cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--slam", s(&d), "--frames", "2"])
        },
    },
    // Observations outside the image, duplicate landmarks, empty lists.
    Case {
        name: "observation right of the image",
        layer: Api,
        expect: E(&["keyframe 1 observation 0", "pixel (40, 4) is outside the 32x24 image"]),
        run: |e| submit_edited(e, |k| k.observations[0].u = 40.0),
    },
    Case {
        name: "observation above the image",
        layer: Api,
        expect: E(&["keyframe 1 observation 1", "outside the 32x24 image"]),
        run: |e| submit_edited(e, |k| k.observations[1].v = -0.6),
    },
    Case {
        name: "observation pixel NaN",
        layer: Api,
        expect: E(&["keyframe 1 observation 0", "is not finite"]),
        run: |e| submit_edited(e, |k| k.observations[0].u = f32::NAN),
    },
    Case {
        name: "C: observation outside the image",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1 observation 0", "outside the 32x24 image"]),
        run: |e| c_submit_edited(e, |k| k.obs[0].v = 1e6),
    },
    Case {
        name: "duplicate landmark id in one keyframe",
        layer: Api,
        expect: H(&["accepted", "ambiguous landmark left out of matching"]),
        run: |e| {
            // Real ORB-SLAM3 dumps have these (27 of 3497 observations in assets/): accepted, and the
            // landmark is left out of the keypoint matches as ambiguous.
            let mut kf = keyframe(50);
            kf.observations[1].landmark_id = 0;
            let matches = codemapping::optim::reprojection::matches_by_landmark(&kf.observations, &keyframe(0).observations);
            let kept = matches.len();
            let note = e.submit(vec![kf], vec![0, 50])?;
            if kept == 10 {
                Ok(format!("{note}; ambiguous landmark left out of matching ({kept} of 12 matched)"))
            } else {
                Ok(format!("{kept} matches"))
            }
        },
    },
    Case {
        name: "keyframe with no observations",
        layer: Api,
        expect: E(&["keyframe 1", "has no observations"]),
        run: |e| submit_edited(e, |k| k.observations.clear()),
    },
    Case {
        name: "C: keyframe with no observations",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1", "has no observations"]),
        run: |e| c_submit_edited(e, |k| k.obs.clear()),
    },
    Case {
        name: "C: observations NULL with a nonzero count",
        layer: CAbi,
        expect: E(&["ErrNull", "keyframe 1 observations is NULL"]),
        run: |e| {
            let m = e.cm();
            let k = CKeyframe::new(keyframe(1));
            let raw = CmKeyframe { observations: std::ptr::null(), ..k.raw() };
            status(unsafe { cm_submit_window(m, &raw, 1, [0u64, 1].as_ptr(), 2, std::ptr::null_mut()) })
        },
    },
    Case {
        name: "SLAM dump with no observations at all",
        layer: Api,
        expect: E(&["keyframe", "no observations"]),
        run: |e| {
            let d = slam_copy(e, "slam-no-observations", "observations.csv", |t| t.lines().next().unwrap().to_string() + "\n");
            let dump = read_slam_dump(&d).map_err(|e| e.to_string())?;
            let ds = Dataset::open(DatasetKind::Tum, &sample(), &DatasetOptions::default()).unwrap();
            let kfs = codemapping::data::slam::keyframes_on_dataset(&dump, &ds).map_err(|e| e.to_string())?;
            let mut m = Mapper::new(small_weights(), blocks()).unwrap();
            m.submit(WindowSubmission { new_keyframes: vec![kfs[0].0.clone()], window: vec![kfs[0].0.id] })
                .map(|_| "accepted".into())
                .map_err(|e| e.to_string())
        },
    },
    // Poses: non-finite, non-rigid.
    Case {
        name: "pose matrix with NaN",
        layer: Api,
        expect: E(&["pose", "NaN or infinite"]),
        run: |_| {
            let mut m = identity_row_major();
            m[3] = f64::NAN;
            Pose::from_row_major(&m).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "pose scaled (not rigid)",
        layer: Api,
        expect: E(&["pose", "not orthonormal"]),
        run: |_| Pose::from_matrix(&(DMat4::from_scale(DVec3::splat(1.5)))).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "pose with a reflection",
        layer: Api,
        expect: E(&["pose", "determinant must be +1"]),
        run: |_| Pose::from_matrix(&DMat4::from_scale(DVec3::new(1.0, 1.0, -1.0))).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "pose bottom row not 0 0 0 1",
        layer: Api,
        expect: E(&["pose", "bottom row must be 0 0 0 1"]),
        run: |_| {
            let mut m = identity_row_major();
            m[12] = 0.5;
            Pose::from_row_major(&m).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "pose quaternion of zero length",
        layer: Api,
        expect: E(&["pose", "zero length"]),
        run: |_| Pose::from_quat_translation(DQuat::from_xyzw(0.0, 0.0, 0.0, 0.0), DVec3::ZERO).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "pose translation inf",
        layer: Api,
        expect: E(&["pose", "NaN or infinite"]),
        run: |_| Pose::from_quat_translation(DQuat::IDENTITY, DVec3::new(f64::INFINITY, 0.0, 0.0)).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case { name: "keyframe timestamp NaN", layer: Api, expect: E(&["keyframe 1", "timestamp is NaN"]), run: |e| submit_edited(e, |k| k.timestamp = f64::NAN) },
    Case {
        name: "C: pose with NaN",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1", "pose", "NaN"]),
        run: |e| c_submit_edited(e, |k| k.t_wc[7] = f64::NAN),
    },
    Case {
        name: "C: pose scaled (not rigid)",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1", "pose", "not orthonormal"]),
        run: |e| {
            c_submit_edited(e, |k| {
                k.t_wc[0] = 2.0;
                k.t_wc[5] = 2.0;
                k.t_wc[10] = 2.0;
            })
        },
    },
    Case {
        name: "C: pose with a reflection",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1", "pose", "determinant"]),
        run: |e| c_submit_edited(e, |k| k.t_wc[10] = -1.0),
    },
    Case {
        name: "7-Scenes pose file not rigid",
        layer: Api,
        expect: E(&["frame-000000.pose.txt", "not orthonormal"]),
        run: |e| {
            let d = seven_scenes_with_pose(e, "7s-scaled-pose", "2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n");
            dataset_error(DatasetKind::SevenScenes, &d)
        },
    },
    Case {
        name: "SLAM dump: keyframe pose not rigid",
        layer: Api,
        expect: E(&["keyframes.csv", "line 2", "keyframe 0", "pose"]),
        run: |e| {
            let d = slam_copy(e, "slam-scaled-pose", "keyframes.csv", |t| with_cell(t, 1, "T_wc_00", "3"));
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "CLI: ground-truth quaternion of zero length",
        layer: Cli,
        expect: E(&["groundtruth.txt", "line 4", "zero length"]),
        run: |e| {
            let d = tum_copy(e, "cli-gt-zero-quat", "groundtruth.txt", |t| with_line(t, 3, "1305031229.5232 1.3 0.6 1.5 0 0 0 0"));
            cli(&["eval", "--dataset", "tum", "--path", s(&d), "--frames", "1"])
        },
    },
    Case {
        name: "CLI: ground-truth pose with inf",
        layer: Cli,
        expect: E(&["groundtruth.txt", "line 4", "NaN or infinite"]),
        run: |e| {
            let d = tum_copy(e, "cli-gt-inf", "groundtruth.txt", |t| with_line(t, 3, "1305031229.5232 inf 0.6 1.5 0 0 0 1"));
            cli(&["eval", "--dataset", "tum", "--path", s(&d), "--frames", "1"])
        },
    },
    // Intrinsics.
    Case {
        name: "intrinsics fx = 0",
        layer: Api,
        expect: E(&["intrinsics", "focal lengths must be finite and > 0", "fx 0"]),
        run: |_| Intrinsics::new(0.0, 500.0, 320.0, 240.0, 640, 480).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "intrinsics fy < 0",
        layer: Api,
        expect: E(&["intrinsics", "fy -5"]),
        run: |_| Intrinsics::new(500.0, -5.0, 320.0, 240.0, 640, 480).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "intrinsics principal point NaN",
        layer: Api,
        expect: E(&["intrinsics", "principal point"]),
        run: |_| Intrinsics::new(500.0, 500.0, f64::NAN, 240.0, 640, 480).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "intrinsics finite but huge (found by fuzzing)",
        layer: Api,
        expect: E(&["intrinsics", "beyond 1e12 px"]),
        run: |_| Intrinsics::new(1e306, 500.0, 320.0, 240.0, 640, 480).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "weights reshape whose dims overflow (found by fuzzing)",
        layer: Api,
        expect: E(&["codemapping.arch", "cannot reshape"]),
        run: |_| {
            weights_error(&rewrite_weights(|_, m| {
                let arch = &m["codemapping.arch"];
                let at = arch.find(r#""op": "reshape""#).expect("the fixture has a reshape");
                let (head, tail) = arch.split_at(at);
                let start = tail.find(r#""shape": ["#).unwrap() + r#""shape": ["#.len();
                let end = start + tail[start..].find(']').unwrap();
                let edited = format!("{head}{}65536, 65536, 1{}", &tail[..start], &tail[end..]);
                m.insert("codemapping.arch".into(), edited);
            }))
        },
    },
    Case {
        name: "keyframe intrinsics fx < 0",
        layer: Api,
        expect: E(&["keyframe 1: intrinsics", "fx -30"]),
        run: |e| submit_edited(e, |k| k.intrinsics.fx = -30.0),
    },
    Case {
        name: "C: intrinsics fx = 0",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1: intrinsics", "fx 0"]),
        run: |e| c_submit_edited(e, |k| k.kf.intrinsics.fx = 0.0),
    },
    Case {
        name: "C: intrinsics fy NaN",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 1: intrinsics", "fy NaN"]),
        run: |e| c_submit_edited(e, |k| k.kf.intrinsics.fy = f64::NAN),
    },
    Case {
        name: "camera.txt with fx <= 0",
        layer: Api,
        expect: E(&["camera.txt", "line 1", "focal lengths"]),
        run: |e| {
            let p = text_file(e, "camera-negative-f", "camera.txt", "-258.6 258.2 159.0 127.4 320 240\n");
            read_camera_file(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "CLI: camera.txt with fx = 0",
        layer: Cli,
        expect: E(&["camera.txt", "focal lengths", "fx 0"]),
        run: |e| {
            let d = tum_copy(e, "cli-camera-zero-f", "camera.txt", |_| "0 258.25 159.05 127.4 320 240 5000\n".into());
            cli(&["eval", "--dataset", "tum", "--path", s(&d), "--frames", "1"])
        },
    },
    Case {
        name: "SLAM dump: keyframe fx = 0",
        layer: Api,
        expect: E(&["keyframes.csv", "line 2", "fx, fy > 0"]),
        run: |e| {
            let d = slam_copy(e, "slam-zero-fx", "keyframes.csv", |t| with_cell(t, 1, "fx", "0"));
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    // Windows.
    Case { name: "empty window", layer: Api, expect: E(&["window", "0 keyframes, expected 1 to 8"]), run: |e| e.submit(vec![], vec![]) },
    Case {
        name: "window of 9 keyframes",
        layer: Api,
        expect: E(&["window", "9 keyframes, expected 1 to 8"]),
        run: |e| {
            let kfs: Vec<Keyframe> = (101..109).map(keyframe).collect();
            e.submit(kfs, std::iter::once(0).chain(101..109).collect())
        },
    },
    Case { name: "window with an unknown keyframe id", layer: Api, expect: E(&["window", "keyframe 42 is unknown"]), run: |e| e.submit(vec![], vec![0, 42]) },
    Case { name: "window listing a keyframe twice", layer: Api, expect: E(&["window", "keyframe 0 is listed twice"]), run: |e| e.submit(vec![], vec![0, 0]) },
    Case { name: "keyframe id submitted twice", layer: Api, expect: E(&["keyframe 0", "submitted before"]), run: |e| e.submit(vec![keyframe(0)], vec![0]) },
    Case {
        name: "two new keyframes with one id",
        layer: Api,
        expect: E(&["keyframe 5", "submitted before"]),
        run: |e| e.submit(vec![keyframe(5), keyframe(5)], vec![5]),
    },
    Case {
        name: "window selection of size 1",
        layer: Api,
        expect: E(&["window size", "at least 2 keyframes"]),
        run: |_| {
            let k = keyframe(1);
            select_window(&k, &[keyframe(0)], 1).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "window selection with no covisible keyframe",
        layer: Api,
        expect: E(&["keyframe 1", "shares no landmark"]),
        run: |_| {
            let k = keyframe(1);
            select_window(&k, &[keyframe(0)], 4).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "covisibility naming the keyframe itself",
        layer: Api,
        expect: E(&["keyframe 1", "covisibility lists the keyframe itself"]),
        run: |e| submit_edited(e, |k| k.covisibility = vec![(1, 10)]),
    },
    Case {
        name: "C: empty window",
        layer: CAbi,
        expect: E(&["ErrInvalid", "window", "0 keyframes"]),
        run: |e| status(unsafe { cm_submit_window(e.cm(), std::ptr::null(), 0, std::ptr::null(), 0, std::ptr::null_mut()) }),
    },
    Case {
        name: "C: window with an unknown keyframe id",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 77 is unknown"]),
        run: |e| status(unsafe { cm_submit_window(e.cm(), std::ptr::null(), 0, [0u64, 77].as_ptr(), 2, std::ptr::null_mut()) }),
    },
    Case {
        name: "C: window ids NULL with a nonzero length",
        layer: CAbi,
        expect: E(&["ErrNull", "window_ids is NULL"]),
        run: |e| status(unsafe { cm_submit_window(e.cm(), std::ptr::null(), 0, std::ptr::null(), 2, std::ptr::null_mut()) }),
    },
    Case {
        name: "C: keyframe id submitted twice",
        layer: CAbi,
        expect: E(&["ErrInvalid", "keyframe 0", "submitted before"]),
        run: |e| {
            let m = e.cm();
            let k = CKeyframe::new(keyframe(0));
            status(unsafe { cm_submit_window(m, &k.raw(), 1, [0u64].as_ptr(), 1, std::ptr::null_mut()) })
        },
    },
    Case {
        name: "C: depth of an unknown keyframe",
        layer: CAbi,
        expect: E(&["ErrNotFound", "keyframe 99 has no depth"]),
        run: |e| {
            let (mut w, mut h, mut r) = (0u32, 0u32, 0u32);
            let mut buf = [0f32; 4];
            status(unsafe { cm_get_depth(e.cm(), 99, buf.as_mut_ptr(), std::ptr::null_mut(), 4, &mut w, &mut h, &mut r) })
        },
    },
    // Weights files.
    Case { name: "weights truncated", layer: Api, expect: E(&["test.safetensors", "truncated"]), run: |_| weights_error(&truncated_weights()) },
    Case { name: "weights empty (0 bytes)", layer: Api, expect: E(&["test.safetensors", "not a valid safetensors file"]), run: |_| weights_error(&[]) },
    Case {
        name: "weights of an unsupported dtype",
        layer: Api,
        expect: E(&["enc0.bias", "dtype I32 is not supported"]),
        run: |_| weights_error(&wrong_dtype_weights()),
    },
    Case {
        name: "weights tensor of the wrong shape",
        layer: Api,
        expect: E(&["enc1b.weight", "shape [24, 24, 9]"]),
        run: |_| weights_error(&wrong_shape_weights()),
    },
    Case { name: "weights missing a tensor", layer: Api, expect: E(&["feat1.weight", "missing"]), run: |_| weights_error(&missing_tensor_weights()) },
    Case {
        name: "weights with a NaN value",
        layer: Api,
        expect: E(&["lin2.weight", "not finite"]),
        run: |_| {
            weights_error(&rewrite_weights(|t, _| t.iter_mut().find(|(n, ..)| n == "lin2.weight").unwrap().3[0..4].copy_from_slice(&f32::NAN.to_le_bytes())))
        },
    },
    Case {
        name: "weights metadata key missing",
        layer: Api,
        expect: E(&["avg_depth", "missing"]),
        run: |_| {
            weights_error(&rewrite_weights(|_, m| {
                m.remove("avg_depth");
            }))
        },
    },
    Case {
        name: "weights avg_depth negative",
        layer: Api,
        expect: E(&["avg_depth = -1", "> 0"]),
        run: |_| {
            weights_error(&rewrite_weights(|_, m| {
                m.insert("avg_depth".into(), "-1".into());
            }))
        },
    },
    Case {
        name: "weights of another format version",
        layer: Api,
        expect: E(&["codemapping.version is '7'"]),
        run: |_| {
            weights_error(&rewrite_weights(|_, m| {
                m.insert("codemapping.version".into(), "7".into());
            }))
        },
    },
    Case {
        name: "weights input size contradicting the architecture",
        layer: Api,
        expect: E(&["input 128x48", "architecture says"]),
        run: |_| {
            weights_error(&rewrite_weights(|_, m| {
                m.insert("input_width".into(), "128".into());
            }))
        },
    },
    Case {
        name: "weights architecture not JSON",
        layer: Api,
        expect: E(&["codemapping.arch", "JSON"]),
        run: |_| {
            weights_error(&rewrite_weights(|_, m| {
                m.insert("codemapping.arch".into(), "{not json".into());
            }))
        },
    },
    Case {
        name: "weights graph not affine in the code",
        layer: Api,
        expect: E(&["lin2", "affine"]),
        run: |_| {
            weights_error(&edit_arch(
                "net_small.safetensors",
                r#""name": "lin2", "op": "conv2d", "inputs": ["ccat2"], "out_channels": 8, "kernel": 3, "stride": 1, "act": "none""#,
                r#""name": "lin2", "op": "conv2d", "inputs": ["ccat2"], "out_channels": 8, "kernel": 3, "stride": 1, "act": "relu""#,
            ))
        },
    },
    Case {
        name: "weights code basis not given the code",
        layer: Api,
        expect: E(&["node 'y0'", "code_basis takes [basis, the code]"]),
        run: |_| {
            weights_error(&edit_arch(
                "net_small_v3.safetensors",
                r#""name": "y0", "op": "code_basis", "inputs": ["basis0", "code"]"#,
                r#""name": "y0", "op": "code_basis", "inputs": ["basis0", "input"]"#,
            ))
        },
    },
    Case {
        name: "weights code basis of the wrong width",
        layer: Api,
        expect: E(&["node 'y0'", "basis has 16 channels, the code 32 values"]),
        run: |_| {
            weights_error(&edit_arch(
                "net_small_v3.safetensors",
                r#""name": "basis0", "op": "conv2d", "inputs": ["bcat0"], "out_channels": 32"#,
                r#""name": "basis0", "op": "conv2d", "inputs": ["bcat0"], "out_channels": 16"#,
            ))
        },
    },
    Case {
        name: "weights code basis that depends on the code",
        layer: Api,
        expect: E(&["node 'y1'", "not affine"]),
        run: |_| {
            weights_error(&edit_arch(
                "net_small_v3.safetensors",
                r#""name": "y1", "op": "code_basis", "inputs": ["basis1", "code"]"#,
                r#""name": "y1a", "op": "code_basis", "inputs": ["basis1", "code"]}, {"name": "y1b", "op": "upsample2x", "inputs": ["y1a"], "mode": "nearest"}, {"name": "y1c", "op": "concat", "inputs": ["y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b", "y1b"]}, {"name": "y1", "op": "code_basis", "inputs": ["y1c", "code"]"#,
            ))
        },
    },
    Case {
        name: "weights constant given an input",
        layer: Api,
        expect: E(&["node 'code0'", "takes 0 input(s), has 1"]),
        run: |_| {
            weights_error(&edit_arch(
                "net_small_v4.safetensors",
                r#""name": "code0", "op": "constant", "inputs": []"#,
                r#""name": "code0", "op": "constant", "inputs": ["input"]"#,
            ))
        },
    },
    Case {
        name: "weights constant whose tensor has another shape",
        layer: Api,
        expect: E(&["code0.weight", "shape [8, 192], the architecture needs [8, 12, 16]"]),
        run: |_| {
            weights_error(&rewrite_weights_of("net_small_v4.safetensors", |t, _| t.iter_mut().find(|(n, ..)| n == "code0.weight").unwrap().2 = vec![8, 192]))
        },
    },
    Case {
        name: "weights constant without its tensor",
        layer: Api,
        expect: E(&["code0.weight", "missing from the weights file"]),
        run: |_| weights_error(&rewrite_weights_of("net_small_v4.safetensors", |t, _| t.retain(|(n, ..)| n != "code0.weight"))),
    },
    Case {
        name: "weights file missing",
        layer: Api,
        expect: E(&["/nonexistent/w.safetensors", "No such file"]),
        run: |_| Weights::load(Path::new("/nonexistent/w.safetensors")).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "C: weights truncated",
        layer: CAbi,
        expect: E(&["ErrWeights", "truncated.safetensors", "truncated"]),
        run: |e| {
            let p = file_with(e, "c-truncated", "truncated.safetensors", &truncated_weights());
            c_create(Some(&p), c_options())
        },
    },
    Case {
        name: "C: weights of the wrong dtype",
        layer: CAbi,
        expect: E(&["ErrWeights", "enc0.bias", "dtype"]),
        run: |e| {
            let p = file_with(e, "c-dtype", "dtype.safetensors", &wrong_dtype_weights());
            c_create(Some(&p), c_options())
        },
    },
    Case {
        name: "C: weights of the wrong shape",
        layer: CAbi,
        expect: E(&["ErrWeights", "enc1b.weight", "shape"]),
        run: |e| {
            let p = file_with(e, "c-shape", "shape.safetensors", &wrong_shape_weights());
            c_create(Some(&p), c_options())
        },
    },
    Case {
        name: "C: weights missing a tensor",
        layer: CAbi,
        expect: E(&["ErrWeights", "feat1.weight", "missing"]),
        run: |e| {
            let p = file_with(e, "c-missing-tensor", "missing.safetensors", &missing_tensor_weights());
            c_create(Some(&p), c_options())
        },
    },
    Case {
        name: "C: weights file missing",
        layer: CAbi,
        expect: E(&["ErrIo", "/nonexistent/weights.safetensors"]),
        run: |_| c_create(Some(Path::new("/nonexistent/weights.safetensors")), c_options()),
    },
    Case {
        name: "C: weights path not UTF-8",
        layer: CAbi,
        expect: E(&["ErrInvalid", "weights path", "not UTF-8"]),
        run: |_| {
            let bad: &[u8] = b"/tmp/\xff\xfe.safetensors\0";
            let mut m = std::ptr::null_mut();
            status(unsafe { cm_mapper_create(bad.as_ptr() as *const c_char, &c_options(), &mut m) })
        },
    },
    Case {
        name: "CLI: weights truncated",
        layer: Cli,
        expect: E(&["truncated.safetensors", "truncated"]),
        run: |e| {
            let p = file_with(e, "cli-truncated", "truncated.safetensors", &truncated_weights());
            cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--frames", "1", "--weights", s(&p)])
        },
    },
    Case {
        name: "CLI: weights of the wrong dtype",
        layer: Cli,
        expect: E(&["enc0.bias", "dtype I32"]),
        run: |e| {
            let p = file_with(e, "cli-dtype", "dtype.safetensors", &wrong_dtype_weights());
            cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--frames", "1", "--weights", s(&p)])
        },
    },
    Case {
        name: "CLI: weights of the wrong shape",
        layer: Cli,
        expect: E(&["enc1b.weight", "shape"]),
        run: |e| {
            let p = file_with(e, "cli-shape", "shape.safetensors", &wrong_shape_weights());
            cli(&["demo", "--frames", "4", "--quiet", "--out", s(&e.folder("cli-shape-out")), "--weights", s(&p)])
        },
    },
    Case {
        name: "CLI: weights missing a tensor",
        layer: Cli,
        expect: E(&["feat1.weight", "missing"]),
        run: |e| {
            let p = file_with(e, "cli-missing-tensor", "missing.safetensors", &missing_tensor_weights());
            cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--frames", "1", "--weights", s(&p)])
        },
    },
    Case {
        name: "CLI: weights file missing",
        layer: Cli,
        expect: E(&["/nonexistent/w.safetensors", "No such file"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--frames", "1", "--weights", "/nonexistent/w.safetensors"]),
    },
    // Dataset folders and files.
    Case {
        name: "TUM folder missing",
        layer: Api,
        expect: E(&["/nonexistent/tum_seq", "dataset folder not found"]),
        run: |_| dataset_error(DatasetKind::Tum, Path::new("/nonexistent/tum_seq")),
    },
    Case {
        name: "7-Scenes folder missing",
        layer: Api,
        expect: E(&["/nonexistent/seq-01", "dataset folder not found"]),
        run: |_| dataset_error(DatasetKind::SevenScenes, Path::new("/nonexistent/seq-01")),
    },
    Case {
        name: "SLAM dump folder missing",
        layer: Api,
        expect: E(&["/nonexistent/slam", "is not a folder"]),
        run: |_| read_slam_dump(Path::new("/nonexistent/slam")).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "TUM folder without association or file lists",
        layer: Api,
        expect: E(&["neither associations.txt nor rgb.txt + depth.txt"]),
        run: |e| dataset_error(DatasetKind::Tum, &e.folder("empty-tum")),
    },
    Case {
        name: "TUM groundtruth.txt missing",
        layer: Api,
        expect: E(&["groundtruth.txt", "file not found"]),
        run: |e| {
            let d = tum_copy(e, "no-groundtruth", "camera.txt", |t| t.to_string());
            std::fs::remove_file(d.join("groundtruth.txt")).unwrap();
            dataset_error(DatasetKind::Tum, &d)
        },
    },
    Case {
        name: "CLI: TUM folder missing",
        layer: Cli,
        expect: E(&["/nonexistent/tum_seq", "not found"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", "/nonexistent/tum_seq"]),
    },
    Case {
        name: "CLI: 7-Scenes folder missing",
        layer: Cli,
        expect: E(&["/nonexistent/seq-01", "not found"]),
        run: |_| cli(&["fuse", "--dataset", "7scenes", "--path", "/nonexistent/seq-01", "--out", "/tmp/never.ply"]),
    },
    Case {
        name: "CLI: SLAM dump folder missing",
        layer: Cli,
        expect: E(&["/nonexistent/slam", "is not a folder"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--slam", "/nonexistent/slam"]),
    },
    Case {
        name: "association line with 2 columns",
        layer: Api,
        expect: E(&["associations.txt", "line 2", "expected 'timestamp image timestamp depth'"]),
        run: |e| {
            let p = text_file(e, "assoc-2-columns", "associations.txt", "1.0 gray/a.png 1.0 depth/a.png\n2.0 gray/b.png\n");
            parse_associations(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "association timestamp not a number",
        layer: Api,
        expect: E(&["associations.txt", "line 1", "got 'x1.0 gray/a.png 1.0 depth/a.png'"]),
        run: |e| {
            let p = text_file(e, "assoc-bad-time", "associations.txt", "x1.0 gray/a.png 1.0 depth/a.png\n");
            parse_associations(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "association timestamp NaN",
        layer: Api,
        expect: E(&["associations.txt", "line 1"]),
        run: |e| {
            let p = text_file(e, "assoc-nan-time", "associations.txt", "NaN gray/a.png 1.0 depth/a.png\n");
            parse_associations(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "association naming a missing image",
        layer: Api,
        expect: E(&["gray/missing.png", "not found"]),
        run: |e| {
            let d = tum_copy(e, "assoc-missing-image", "associations.txt", |t| {
                with_line(t, 0, "1305031229.528748 gray/missing.png 1305031229.528784 depth/1305031229.528784.png")
            });
            dataset_error(DatasetKind::Tum, &d)
        },
    },
    Case {
        name: "rgb.txt line with 3 columns",
        layer: Api,
        expect: E(&["rgb.txt", "line 1", "expected 'timestamp path'"]),
        run: |e| {
            let p = text_file(e, "rgb-3-columns", "rgb.txt", "1.0 rgb/a.png extra\n");
            parse_file_list(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "ground-truth line with 7 values",
        layer: Api,
        expect: E(&["groundtruth.txt", "line 1", "7 values instead of 8"]),
        run: |e| {
            let p = text_file(e, "gt-7-values", "groundtruth.txt", "1.0 0 0 0 0 0 1\n");
            parse_groundtruth(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "ground-truth value not a number",
        layer: Api,
        expect: E(&["groundtruth.txt", "line 2", "not a number"]),
        run: |e| {
            let p = text_file(e, "gt-not-number", "groundtruth.txt", "1.0 0 0 0 0 0 0 1\n2.0 0 0 zero 0 0 0 1\n");
            parse_groundtruth(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "ground-truth file with no poses",
        layer: Api,
        expect: E(&["groundtruth.txt", "no poses"]),
        run: |e| {
            let p = text_file(e, "gt-empty", "groundtruth.txt", "# only a comment\n");
            parse_groundtruth(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "7-Scenes pose file with 3 rows",
        layer: Api,
        expect: E(&["frame-000000.pose.txt", "expected a 4x4 matrix, got 3 rows"]),
        run: |e| {
            let d = seven_scenes_with_pose(e, "7s-3-rows", "1 0 0 0\n0 1 0 0\n0 0 1 0\n");
            dataset_error(DatasetKind::SevenScenes, &d)
        },
    },
    Case {
        name: "7-Scenes pose row with 3 values",
        layer: Api,
        expect: E(&["pose.txt", "line 2", "expected 4 values"]),
        run: |e| {
            let p = text_file(e, "7s-row-3", "frame-000000.pose.txt", "1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n");
            read_pose_file(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "7-Scenes pose row not numbers",
        layer: Api,
        expect: E(&["pose.txt", "line 1", "not a row of numbers"]),
        run: |e| {
            let p = text_file(e, "7s-row-text", "frame-000000.pose.txt", "one 0 0 0\n");
            read_pose_file(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "camera.txt with 5 values",
        layer: Api,
        expect: E(&["camera.txt", "line 1", "expected 'fx fy cx cy width height [depth_scale]'"]),
        run: |e| {
            let p = text_file(e, "camera-5", "camera.txt", "258 258 159 127 320\n");
            read_camera_file(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "camera.txt with a fractional width",
        layer: Api,
        expect: E(&["camera.txt", "line 1"]),
        run: |e| {
            let p = text_file(e, "camera-fraction", "camera.txt", "258 258 159 127 320.5 240\n");
            read_camera_file(&p).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "SLAM CSV row with a missing field",
        layer: Api,
        expect: E(&["covisibility.csv", "line 3", "3 fields, the header has 4"]),
        run: |e| {
            let d = slam_copy(e, "slam-short-row", "covisibility.csv", |t| with_line(t, 2, "0,0,3"));
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "SLAM CSV value not a number",
        layer: Api,
        expect: E(&["keyframes.csv", "line 2", "timestamp 'soon' is not a valid number"]),
        run: |e| {
            let d = slam_copy(e, "slam-bad-number", "keyframes.csv", |t| with_cell(t, 1, "timestamp", "soon"));
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "SLAM CSV missing a column",
        layer: Api,
        expect: E(&["observations.csv", "no column u"]),
        run: |e| {
            let d = slam_copy(e, "slam-no-column", "observations.csv", |t| t.replacen(",u,", ",uu,", 1));
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "SLAM observation of an unknown keyframe",
        layer: Api,
        expect: E(&["observations.csv", "line 2", "keyframe 9999 is not in keyframes.csv"]),
        run: |e| {
            let d = slam_copy(e, "slam-unknown-kf", "observations.csv", |t| with_cell(t, 1, "kf_id", "9999"));
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "SLAM keyframe listed twice",
        layer: Api,
        expect: E(&["keyframes.csv", "line 3", "keyframe 0 is listed twice"]),
        run: |e| {
            let d = slam_copy(e, "slam-duplicate-kf", "keyframes.csv", |t| with_cell(t, 2, "kf_id", "0"));
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "SLAM keyframes.csv empty",
        layer: Api,
        expect: E(&["keyframes.csv", "is empty"]),
        run: |e| {
            let d = slam_copy(e, "slam-empty", "keyframes.csv", |_| String::new());
            read_slam_dump(&d).map(|_| "read".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "CLI: association line with 3 columns",
        layer: Cli,
        expect: E(&["associations.txt", "line 2", "expected 'timestamp image timestamp depth'"]),
        run: |e| {
            let d = tum_copy(e, "cli-assoc-3", "associations.txt", |t| with_line(t, 1, "1305031229.628753 gray/1305031229.628753.png 1305031229.628790"));
            cli(&["eval", "--dataset", "tum", "--path", s(&d), "--frames", "1"])
        },
    },
    Case {
        name: "CLI: ground-truth line not numbers",
        layer: Cli,
        expect: E(&["groundtruth.txt", "line 5", "not a number"]),
        run: |e| {
            let d = tum_copy(e, "cli-gt-text", "groundtruth.txt", |t| with_line(t, 4, "1305031229.5332 a b c d e f g"));
            cli(&["run", "--dataset", "tum", "--path", s(&d), "--frames", "4", "--quiet", "--out", s(&e.folder("cli-gt-text-out"))])
        },
    },
    Case {
        name: "CLI: 7-Scenes pose file malformed",
        layer: Cli,
        expect: E(&["frame-000000.pose.txt", "got 3 rows"]),
        run: |e| {
            let d = seven_scenes_with_pose(e, "cli-7s-3-rows", "1 0 0 0\n0 1 0 0\n0 0 1 0\n");
            cli(&["fuse", "--dataset", "7scenes", "--path", s(&d), "--out", s(&d.join("m.ply"))])
        },
    },
    Case {
        name: "CLI: SLAM keyframes.csv line malformed",
        layer: Cli,
        expect: E(&["keyframes.csv", "line 2"]),
        run: |e| {
            let d = slam_copy(e, "cli-slam-short", "keyframes.csv", |t| with_line(t, 1, "0,0,1305031229.528748"));
            cli(&["demo", "--slam", s(&d), "--frames", "2", "--quiet", "--out", s(&e.folder("cli-slam-short-out"))])
        },
    },
    // Options and arguments.
    Case {
        name: "mapper queue capacity 0",
        layer: Api,
        expect: E(&["mapper options", "queue capacity 0"]),
        run: |_| {
            let o = MapperOptions { queue_capacity: 0, ..blocks() };
            Mapper::new(small_weights(), o).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "mapper retains fewer keyframes than a window",
        layer: Api,
        expect: E(&["mapper options", "retained keyframes 4 (>= 8)"]),
        run: |_| {
            let o = MapperOptions { retained_keyframes: 4, ..blocks() };
            Mapper::new(small_weights(), o).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "mapper photometric step 0",
        layer: Api,
        expect: E(&["mapper options", "photometric and geometric steps"]),
        run: |_| {
            let mut o = blocks();
            o.gauss_newton.photometric_step = 0;
            Mapper::new(small_weights(), o).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "mapper stop tolerance NaN",
        layer: Api,
        expect: E(&["mapper options", "stop tolerance NaN must be finite and >= 0"]),
        run: |_| {
            let mut o = blocks();
            o.gauss_newton.stop_tolerance = Some(f32::NAN);
            Mapper::new(small_weights(), o).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "mapper photometric uncertainty negative",
        layer: Api,
        expect: E(&["mapper options", "photometric uncertainty Some(-0.02) must be finite and > 0"]),
        run: |_| {
            let mut o = MapperOptions::new(VolumeConfig::Blocks(BlockConfig { voxel_size: 0.05, truncation: 0.2, max_blocks: 16 }));
            o.gauss_newton.photometric_uncertainty = Some(-0.02);
            Mapper::new(small_weights(), o).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "voxel size negative",
        layer: Api,
        expect: E(&["voxel size", "-0.1 must be finite and > 0"]),
        run: |_| {
            let o = MapperOptions::new(VolumeConfig::Blocks(BlockConfig { voxel_size: -0.1, truncation: 0.2, max_blocks: 16 }));
            Mapper::new(small_weights(), o).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "fusion gray image of another size than the depth map",
        layer: Api,
        expect: E(&["fusion gray image", "shape [1, 1, 4, 6]", "like the depth map"]),
        run: |e| {
            let ctx = e.ctx().clone();
            let k = Intrinsics::new(8.0, 8.0, 3.5, 2.5, 8, 6).map_err(|e| e.to_string())?;
            let mut volume = codemapping::fusion::Volume::new(&ctx, VolumeConfig::Blocks(BlockConfig { voxel_size: 0.1, truncation: 0.3, max_blocks: 16 }))
                .map_err(|e| e.to_string())?;
            let depth = Tensor::upload(&ctx, Shape::new(1, 1, 6, 8), &[1.0; 48]).map_err(|e| e.to_string())?;
            let gray = Tensor::upload(&ctx, Shape::new(1, 1, 4, 6), &[0.5; 24]).map_err(|e| e.to_string())?;
            let mut rec = ctx.recorder("bad input");
            volume
                .record_integrate(&ctx, &mut rec, &depth, None, &gray, &k, &Pose::IDENTITY, codemapping::fusion::Sign::Add)
                .map(|_| String::new())
                .map_err(|e| e.to_string())
        },
    },
    Case {
        name: "TSDF block pool full",
        layer: Api,
        expect: E(&["TSDF block pool", "1 depth map(s)", "not fused", "all 1 blocks are allocated", "raise max_blocks"]),
        run: |e| {
            let ctx = e.ctx().clone();
            let k = Intrinsics::new(8.0, 8.0, 3.5, 2.5, 8, 6).map_err(|e| e.to_string())?;
            let mut volume = codemapping::fusion::Volume::new(&ctx, VolumeConfig::Blocks(BlockConfig { voxel_size: 0.01, truncation: 0.03, max_blocks: 1 }))
                .map_err(|e| e.to_string())?;
            let depth = Tensor::upload(&ctx, Shape::new(1, 1, 6, 8), &[1.0; 48]).map_err(|e| e.to_string())?;
            let gray = Tensor::upload(&ctx, Shape::new(1, 1, 6, 8), &[0.5; 48]).map_err(|e| e.to_string())?;
            let mut rec = ctx.recorder("bad input");
            volume.record_integrate(&ctx, &mut rec, &depth, None, &gray, &k, &Pose::IDENTITY, codemapping::fusion::Sign::Add).map_err(|e| e.to_string())?;
            rec.submit();
            volume.check(&ctx).map(|_| String::new()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "TSDF bounds empty",
        layer: Api,
        expect: E(&["TSDF bounds", "axis 0", "is empty"]),
        run: |_| TsdfConfig::covering([1.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.1, 3.0).map(|_| String::new()).map_err(|e| e.to_string()),
    },
    Case {
        name: "C: options NULL",
        layer: CAbi,
        expect: E(&["ErrNull", "options is NULL"]),
        run: |_| {
            let mut m = std::ptr::null_mut();
            status(unsafe { cm_mapper_create(std::ptr::null(), std::ptr::null(), &mut m) })
        },
    },
    Case {
        name: "C: out pointer NULL",
        layer: CAbi,
        expect: E(&["ErrNull", "out is NULL"]),
        run: |_| status(unsafe { cm_mapper_create(std::ptr::null(), &c_options(), std::ptr::null_mut()) }),
    },
    Case {
        name: "C: log level unknown",
        layer: CAbi,
        expect: E(&["ErrInvalid", "invalid log level: 9"]),
        run: |_| status(unsafe { cm_set_log_callback(Some(ignore_log), 9, std::ptr::null_mut()) }),
    },
    Case {
        name: "C: refinement mode unknown",
        layer: CAbi,
        expect: E(&["ErrInvalid", "invalid refinement: 7"]),
        run: |_| c_create(Some(&fixture("net_small.safetensors")), CmOptions { refinement: 7, ..c_options() }),
    },
    Case {
        name: "C: flip average mode unknown",
        layer: CAbi,
        expect: E(&["ErrInvalid", "invalid flip_average: 3"]),
        run: |_| c_create(Some(&fixture("net_small.safetensors")), CmOptions { flip_average: 3, ..c_options() }),
    },
    Case {
        name: "C: truncation below one voxel",
        layer: CAbi,
        expect: E(&["ErrInvalid", "truncation", "0.5 voxels"]),
        run: |_| c_create(Some(&fixture("net_small.safetensors")), CmOptions { truncation_voxels: 0.5, ..c_options() }),
    },
    Case {
        name: "C: truncation NaN",
        layer: CAbi,
        expect: E(&["ErrInvalid", "truncation", "NaN"]),
        run: |_| c_create(Some(&fixture("net_small.safetensors")), CmOptions { truncation_voxels: f32::NAN, ..c_options() }),
    },
    Case {
        name: "C: voxel size 0",
        layer: CAbi,
        expect: E(&["ErrInvalid", "voxel size", "0 must be finite"]),
        run: |_| c_create(Some(&fixture("net_small.safetensors")), CmOptions { voxel_size: 0.0, ..c_options() }),
    },
    Case {
        name: "C: retained keyframes below a window",
        layer: CAbi,
        expect: E(&["ErrInvalid", "retained keyframes 3"]),
        run: |_| c_create(Some(&fixture("net_small.safetensors")), CmOptions { retained_keyframes: 3, ..c_options() }),
    },
    Case {
        name: "C: dense volume with empty bounds",
        layer: CAbi,
        expect: E(&["ErrInvalid", "TSDF bounds"]),
        run: |_| c_create(Some(&fixture("net_small.safetensors")), CmOptions { max_blocks: 0, ..c_options() }),
    },
    Case {
        name: "C: NULL mapper to every call",
        layer: CAbi,
        expect: E(&["ErrNull", "mapper is NULL"]),
        run: |_| unsafe {
            let (mut w, mut h, mut r, mut nv, mut nt) = (0u32, 0u32, 0u32, 0usize, 0usize);
            let mut buf = [0f32; 1];
            let path = c"/tmp/never.ply";
            let statuses = [
                cm_flush(std::ptr::null_mut()),
                cm_submit_window(std::ptr::null_mut(), std::ptr::null(), 0, [0u64].as_ptr(), 1, std::ptr::null_mut()),
                cm_get_depth(std::ptr::null_mut(), 0, buf.as_mut_ptr(), std::ptr::null_mut(), 1, &mut w, &mut h, &mut r),
                cm_extract_mesh(std::ptr::null_mut(), std::ptr::null_mut(), std::ptr::null_mut(), 0, std::ptr::null_mut(), 0, &mut nv, &mut nt),
                cm_write_mesh_ply(std::ptr::null_mut(), path.as_ptr(), std::ptr::null_mut(), std::ptr::null_mut()),
            ];
            match statuses.iter().find(|s| **s != CmStatus::ErrNull) {
                Some(s) => Ok(format!("one call returned {s:?}")),
                None => status(CmStatus::ErrNull),
            }
        },
    },
    Case {
        name: "C: depth with NULL size outputs",
        layer: CAbi,
        expect: E(&["ErrNull", "width, height or revision is NULL"]),
        run: |e| {
            let mut buf = [0f32; 1];
            status(unsafe {
                cm_get_depth(e.cm(), 0, buf.as_mut_ptr(), std::ptr::null_mut(), 1, std::ptr::null_mut(), std::ptr::null_mut(), std::ptr::null_mut())
            })
        },
    },
    Case {
        name: "C: depth buffer too small",
        layer: CAbi,
        expect: E(&["ErrBufferTooSmall", "depth buffer holds 4 values, 3072 needed"]),
        run: |e| {
            let m = e.cm();
            unsafe { cm_flush(m) };
            let (mut w, mut h, mut r) = (0u32, 0u32, 0u32);
            let mut buf = [0f32; 4];
            status(unsafe { cm_get_depth(m, 0, buf.as_mut_ptr(), std::ptr::null_mut(), 4, &mut w, &mut h, &mut r) })
        },
    },
    Case {
        name: "C: mesh with NULL count outputs",
        layer: CAbi,
        expect: E(&["ErrNull", "num_vertices or num_triangles is NULL"]),
        run: |e| {
            status(unsafe {
                cm_extract_mesh(e.cm(), std::ptr::null_mut(), std::ptr::null_mut(), 0, std::ptr::null_mut(), 0, std::ptr::null_mut(), std::ptr::null_mut())
            })
        },
    },
    Case {
        name: "C: mesh PLY path NULL",
        layer: CAbi,
        expect: E(&["ErrNull", "path is NULL"]),
        run: |e| status(unsafe { cm_write_mesh_ply(e.cm(), std::ptr::null(), std::ptr::null_mut(), std::ptr::null_mut()) }),
    },
    Case {
        name: "C: mesh PLY into a missing folder",
        layer: CAbi,
        expect: E(&["ErrIo", "/nonexistent/dir/mesh.ply"]),
        run: |e| status(unsafe { cm_write_mesh_ply(e.cm(), c"/nonexistent/dir/mesh.ply".as_ptr(), std::ptr::null_mut(), std::ptr::null_mut()) }),
    },
    Case {
        name: "CLI: --frames 0",
        layer: Cli,
        expect: E(&["frames", "0 frames", "at least 1"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--frames", "0"]),
    },
    Case {
        name: "CLI: --points 0",
        layer: Cli,
        expect: E(&["--points", "at least 1"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--points", "0"]),
    },
    Case {
        name: "CLI: --refine not auto, on or off",
        layer: Cli,
        expect: E(&["--refine", "invalid value 'sometimes'", "auto, on, off"]),
        run: |e| cli(&["demo", "--refine", "sometimes", "--quiet", "--out", s(&e.folder("cli-refine-out"))]),
    },
    Case {
        name: "CLI: --stride 0",
        layer: Cli,
        expect: E(&["--stride", "at least 1"]),
        run: |e| cli(&["demo", "--stride", "0", "--quiet", "--out", s(&e.folder("cli-stride-out"))]),
    },
    Case {
        name: "CLI: --voxel negative",
        layer: Cli,
        expect: E(&["voxel size", "-1"]),
        run: |e| cli(&["demo", "--voxel", "-1", "--frames", "4", "--quiet", "--out", s(&e.folder("cli-voxel-out"))]),
    },
    Case {
        name: "CLI: --truncation below a voxel",
        layer: Cli,
        expect: E(&["truncation", "at least one voxel"]),
        run: |_| cli(&["fuse", "--dataset", "tum", "--path", s(&sample()), "--out", "/tmp/never.ply", "--frames", "2", "--truncation", "0.001"]),
    },
    Case {
        name: "CLI: --slam-scale NaN",
        layer: Cli,
        expect: E(&["SLAM scale", "NaN"]),
        run: |e| cli(&["demo", "--monocular", "--slam-scale", "nan", "--frames", "4", "--quiet", "--out", s(&e.folder("cli-scale-out"))]),
    },
    Case {
        name: "CLI: --iterations not numbers",
        layer: Cli,
        expect: E(&["--iterations", "invalid value 'x'"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--multiview", "--iterations", "1,x"]),
    },
    Case {
        name: "CLI: --factors unknown",
        layer: Cli,
        expect: E(&["--factors", "invalid value 'optical'", "photometric, reprojection, geometric"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--multiview", "--factors", "photometric,optical"]),
    },
    Case {
        name: "CLI: --noise unknown",
        layer: Cli,
        expect: E(&["loud"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--noise", "loud"]),
    },
    Case {
        name: "CLI: --dataset unknown",
        layer: Cli,
        expect: E(&["--dataset", "invalid value 'kitti'", "tum, 7scenes"]),
        run: |_| cli(&["eval", "--dataset", "kitti", "--path", "."]),
    },
    Case { name: "CLI: option without its value", layer: Cli, expect: E(&["--runs", "a value is required"]), run: |_| cli(&["bench", "--runs"]) },
    Case { name: "CLI: option value not a number", layer: Cli, expect: E(&["--runs", "invalid value 'many'"]), run: |_| cli(&["bench", "--runs", "many"]) },
    Case { name: "CLI: warmup on 0 threads", layer: Cli, expect: E(&["--threads", "must be at least 1"]), run: |_| cli(&["warmup", "--threads", "0"]) },
    Case { name: "CLI: warmup for voxels of -1 m", layer: Cli, expect: E(&["voxel size", "must be finite and > 0"]), run: |_| cli(&["warmup", "--voxel=-1"]) },
    Case {
        name: "CLI: zero-code prior 0",
        layer: Cli,
        expect: E(&["--prior", "must be a positive number"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--multiview", "--prior", "0"]),
    },
    Case {
        name: "CLI: photometric Huber threshold -1",
        layer: Cli,
        expect: E(&["--photometric-huber", "must be a positive number"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--multiview", "--photometric-huber", "-1"]),
    },
    Case {
        name: "CLI: photometric uncertainty sigma 0",
        layer: Cli,
        expect: E(&["--photometric-uncertainty", "must be a positive number"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--multiview", "--photometric-uncertainty", "0"]),
    },
    Case {
        name: "CLI: photometric misregistration -1",
        layer: Cli,
        expect: E(&["--photometric-misregistration", "must be a number of pixels >= 0"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--multiview", "--photometric-misregistration", "-1"]),
    },
    Case {
        name: "CLI: uncertainty gate not positive",
        layer: Cli,
        expect: E(&["uncertainty gate", "-1", "positive number"]),
        run: |_| cli(&["eval", "--dataset", "tum", "--path", s(&sample()), "--frames", "1", "--gate", "0.2,-1"]),
    },
    Case {
        name: "CLI: photometric step 0",
        layer: Cli,
        expect: E(&["--photometric-step", "0: expected 1"]),
        run: |_| cli(&["bench", "--photometric-step", "0"]),
    },
    Case {
        name: "CLI: --path missing",
        layer: Cli,
        expect: E(&["required arguments were not provided", "--path <DIR>"]),
        run: |_| cli(&["eval", "--dataset", "tum"]),
    },
    Case { name: "CLI: unexpected argument", layer: Cli, expect: E(&["unexpected argument '--verbose'"]), run: |_| cli(&["info", "--verbose"]) },
    Case { name: "CLI: unknown command", layer: Cli, expect: E(&["unrecognized subcommand 'frobnicate'"]), run: |_| cli(&["frobnicate"]) },
    Case { name: "CLI: synth without --out", layer: Cli, expect: E(&["required arguments were not provided", "--out <DIR>"]), run: |_| cli(&["synth"]) },
    Case {
        name: "CLI: synth with 0 scenes",
        layer: Cli,
        expect: E(&["synth", "at least 1 scene", "got 0"]),
        run: |_| cli(&["synth", "--out", "/nonexistent/synth_out", "--scenes", "0"]),
    },
    Case {
        name: "CLI: synth image too small",
        layer: Cli,
        expect: E(&["synth image size", "8x240"]),
        run: |_| cli(&["synth", "--out", "/nonexistent/synth_out", "--width", "8"]),
    },
    Case {
        name: "CLI: make-training-data on a folder with a malformed provenance file",
        layer: Cli,
        expect: E(&["provenance.json", "has no \"derived_from\" list"]),
        run: |e| {
            let d = seven_scenes_with_pose(e, "cli-bad-provenance", "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n");
            std::fs::write(d.join("provenance.json"), "{\"from\": []}").unwrap();
            cli(&["make-training-data", "--dataset", "7scenes", "--path", s(&d), "--out", s(&e.folder("cli-bad-provenance-out"))])
        },
    },
    Case {
        name: "CLI: make-training-data outlier share above 1",
        layer: Cli,
        expect: E(&["shard option outliers", "2 is not a fraction in [0, 1]"]),
        run: |e| cli(&["make-training-data", "--dataset", "tum", "--path", s(&sample()), "--out", s(&e.folder("cli-outliers-out")), "--outliers", "2"]),
    },
    Case {
        name: "CLI: synth texture folder missing",
        layer: Cli,
        expect: E(&["/nonexistent/frames", "texture folder not found"]),
        run: |_| cli(&["synth", "--out", "/nonexistent/synth_out", "--textures", "/nonexistent/frames"]),
    },
    // GPU: what naga accepts and the device refuses must be an error, not a wgpu panic.
    Case {
        name: "kernel with a workgroup larger than the device allows",
        layer: Api,
        expect: E(&["kernel too_wide@main", "pipeline creation failed", "Workgroup size [1024, 1024, 1]"]),
        run: |e| {
            let src = "@group(0) @binding(0) var<storage, read_write> x: array<f32>;\n@compute @workgroup_size(1024, 1024, 1) fn main(@builtin(global_invocation_id) g: vec3<u32>) { x[g.x] = 1.0; }\n";
            kernel_error(e.ctx(), "too_wide", src)
        },
    },
    Case {
        name: "kernel that is not valid WGSL",
        layer: Api,
        expect: E(&["kernel broken", "WGSL parse error"]),
        run: |e| kernel_error(e.ctx(), "broken", "fn main( {"),
    },
    Case {
        name: "dispatch beyond the workgroup-count limit",
        layer: Api,
        expect: E(&["kernel fill_ok@main", "exceed the limit"]),
        run: |e| {
            let ctx = e.ctx().clone();
            let src = "@group(0) @binding(0) var<storage, read_write> x: array<f32>;\n@compute @workgroup_size(1) fn main(@builtin(global_invocation_id) g: vec3<u32>) { x[0] = 1.0; }\n";
            let k = ctx.kernel("fill_ok", || src.to_string()).map_err(|e| format!("valid kernel refused: {e}"))?;
            let t = Tensor::empty(&ctx, Shape::new(1, 1, 1, 4));
            let mut rec = ctx.recorder("too many workgroups");
            let r = rec.dispatch(&k, &[&t], [u32::MAX, 1, 1]);
            rec.submit();
            r.map(|_| "dispatched".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "dispatch with the wrong number of buffers",
        layer: Api,
        expect: E(&["kernel fill_ok2@main", "takes 1 buffers, 2 given"]),
        run: |e| {
            let ctx = e.ctx().clone();
            let src = "@group(0) @binding(0) var<storage, read_write> x: array<f32>;\n@compute @workgroup_size(1) fn main() { x[0] = 1.0; }\n";
            let k = ctx.kernel("fill_ok2", || src.to_string()).map_err(|e| format!("valid kernel refused: {e}"))?;
            let t = Tensor::empty(&ctx, Shape::new(1, 1, 1, 4));
            let mut rec = ctx.recorder("wrong buffers");
            rec.dispatch(&k, &[&t, &t], [1, 1, 1]).map(|_| "dispatched".into()).map_err(|e| e.to_string())
        },
    },
    Case {
        name: "tensor upload of the wrong length",
        layer: Api,
        expect: E(&["tensor upload", "3 values for shape"]),
        run: |e| Tensor::upload(e.ctx(), Shape::new(1, 1, 2, 2), &[1.0; 3]).map(|_| String::new()).map_err(|e| e.to_string()),
    },
];

// ---------------------------------------------------------------------------------------------
// The runner

/// The case running now and since when, for the watchdog.
static RUNNING: Mutex<Option<(&'static str, Instant)>> = Mutex::new(None);

fn start_watchdog() {
    static STARTED: std::sync::Once = std::sync::Once::new();
    STARTED.call_once(|| {
        std::thread::spawn(|| loop {
            std::thread::sleep(Duration::from_millis(500));
            if let Some((name, since)) = *RUNNING.lock().unwrap_or_else(|p| p.into_inner()) {
                if since.elapsed() > CASE_TIMEOUT {
                    eprintln!("bad input case '{name}' hung (over {CASE_TIMEOUT:?})");
                    std::process::exit(2);
                }
            }
        });
    });
}

/// Runs every case of `layer`; returns the failures.
fn run_layer(layer: Layer) -> Vec<String> {
    start_watchdog();
    let mut env = Env::new(layer);
    let mut failures = Vec::new();
    let cases: Vec<&Case> = CASES.iter().filter(|c| c.layer == layer).collect();
    for case in &cases {
        *RUNNING.lock().unwrap() = Some((case.name, Instant::now()));
        let outcome = catch_unwind(AssertUnwindSafe(|| (case.run)(&mut env)));
        *RUNNING.lock().unwrap() = None;
        let verdict = match (outcome, &case.expect) {
            (Err(p), _) => Err(format!(
                "panicked: {}",
                p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default()
            )),
            (Ok(Err(message)), Expect::Error(words)) => check(&message, words),
            (Ok(Ok(note)), Expect::Error(_)) => Err(format!("accepted ({note})")),
            (Ok(Ok(note)), Expect::Handled(words)) => check(&note, words),
            (Ok(Err(message)), Expect::Handled(_)) => Err(format!("rejected: {message}")),
        };
        match verdict {
            Ok(message) => eprintln!("ok   [{layer:?}] {}: {}", case.name, message.trim()),
            Err(why) => failures.push(format!("[{layer:?}] {}: {why}", case.name)),
        }
    }
    eprintln!("{} {layer:?} cases, {} failed", cases.len(), failures.len());
    failures
}

fn check(message: &str, words: &[&str]) -> Result<String, String> {
    if message.contains("ErrPanic") || message.contains("panicked") {
        return Err(format!("a panic: {message}"));
    }
    match words.iter().find(|w| !message.contains(**w)) {
        None => Ok(message.to_string()),
        Some(w) => Err(format!("message lacks '{w}': {message}")),
    }
}

#[test]
fn api_cases() {
    let failures = run_layer(Api);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn cli_cases() {
    let failures = run_layer(Cli);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn c_abi_cases() {
    let failures = run_layer(CAbi);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// README.md's "Reliability" section states the count of each layer; it must be this table's.
#[test]
fn the_readme_states_the_case_count() {
    let readme = std::fs::read_to_string(root().join("README.md")).unwrap();
    let count = |l: Layer| CASES.iter().filter(|c| c.layer == l).count();
    let (api, cli, c) = (count(Api), count(Cli), count(CAbi));
    let want = format!("**{} bad-input cases** ({api} through the Rust API, {cli} through the command line, {c} through the C ABI)", CASES.len());
    assert!(readme.contains(&want), "README.md should say: {want}");
    let mut names: Vec<&str> = CASES.iter().map(|c| c.name).collect();
    names.sort_unstable();
    let n = names.len();
    names.dedup();
    assert_eq!(names.len(), n, "case names must be unique");
}
