//! The C ABI: the C and C++ examples (examples/c/minimal.c, examples/cpp/minimal.cpp) compiled
//! against include/codemapping.h and libcodemapping.so and run end to end (needs `cc` and `c++`); and the boundary's error
//! handling called from Rust (NULL pointers, bad options, a shut-down handle).

use std::ffi::CStr;
use std::path::PathBuf;
use std::process::Command;

use codemapping::ffi::*;

/// Where cargo left libcodemapping.so: `target/<profile>/deps` (what `cargo test` builds; the test
/// binary lives there too), or `target/<profile>` (after `cargo build`).
fn library_dir() -> PathBuf {
    let deps = std::env::current_exe().unwrap().parent().unwrap().to_path_buf();
    let profile = deps.parent().unwrap().to_path_buf();
    if deps.join("libcodemapping.so").exists() { deps } else { profile }
}

/// Compiles `source` with `compiler` against the header and the library, runs it, and checks it
/// prints "ok".
fn build_and_run(compiler: &str, flags: &[&str], source: &str, name: &str) {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let lib = library_dir();
    assert!(lib.join("libcodemapping.so").exists(), "libcodemapping.so not built in {}", lib.display());
    let exe = std::env::temp_dir().join(format!("codemapping-{name}-{}", std::process::id()));
    let build = Command::new(compiler)
        .args(flags)
        .args(["-Wall", "-Wextra", "-Werror", "-I"])
        .arg(root.join("include"))
        .arg(root.join(source))
        .arg("-L")
        .arg(&lib)
        .args(["-lcodemapping", "-lm", "-o"])
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("{compiler} is needed for this test (apt-get install gcc g++): {e}"));
    assert!(build.status.success(), "{compiler} failed:\n{}", String::from_utf8_lossy(&build.stderr));
    let run = Command::new(&exe).env("LD_LIBRARY_PATH", &lib).output().unwrap();
    let (out, err) = (String::from_utf8_lossy(&run.stdout), String::from_utf8_lossy(&run.stderr));
    assert!(run.status.success() && out.starts_with("ok"), "{source} failed:\n{out}\n{err}");
    std::fs::remove_file(&exe).ok();
}

#[test]
fn the_c_example_runs() {
    build_and_run("cc", &["-std=c99"], "examples/c/minimal.c", "minimal-c");
}

#[test]
fn the_cpp_example_runs() {
    build_and_run("c++", &["-std=c++17"], "examples/cpp/minimal.cpp", "minimal-cpp");
}

fn last_error() -> String {
    unsafe { CStr::from_ptr(cm_last_error()) }.to_string_lossy().into_owned()
}

#[test]
fn errors_at_the_boundary() {
    let opts = CmOptions { volume_min: [-1.0; 3], volume_max: [1.0; 3], voxel_size: 0.05, truncation_voxels: 4.0, queue_capacity: 0, max_blocks: 0 };
    let mut m: *mut CmMapper = std::ptr::null_mut();
    unsafe {
        assert_eq!(cm_mapper_create(std::ptr::null(), std::ptr::null(), &mut m), CmStatus::ErrNull);
        assert!(last_error().contains("options"), "{}", last_error());
        assert_eq!(cm_mapper_create(std::ptr::null(), &opts, std::ptr::null_mut()), CmStatus::ErrNull);
        let bad = CmOptions { voxel_size: -1.0, ..opts };
        assert_eq!(cm_mapper_create(std::ptr::null(), &bad, &mut m), CmStatus::ErrInvalid);
        assert!(last_error().contains("voxel size"), "{}", last_error());
        let missing = c"/nonexistent/weights.safetensors";
        let s = cm_mapper_create(missing.as_ptr(), &opts, &mut m);
        assert!(matches!(s, CmStatus::ErrIo | CmStatus::ErrWeights), "{s:?}");
        assert!(last_error().contains("/nonexistent/weights.safetensors"), "{}", last_error());
        assert_eq!(cm_flush(std::ptr::null_mut()), CmStatus::ErrNull);
        assert_eq!(cm_submit_window(std::ptr::null_mut(), std::ptr::null(), 0, std::ptr::null(), 0, std::ptr::null_mut()), CmStatus::ErrNull);

        assert_eq!(cm_mapper_create(std::ptr::null(), &opts, &mut m), CmStatus::Ok, "{}", last_error());
        assert!(!m.is_null());
        // An empty window, then a window naming an unknown keyframe.
        assert_eq!(cm_submit_window(m, std::ptr::null(), 0, std::ptr::null(), 0, std::ptr::null_mut()), CmStatus::ErrInvalid);
        let ids = [5u64];
        assert_eq!(cm_submit_window(m, std::ptr::null(), 0, ids.as_ptr(), 1, std::ptr::null_mut()), CmStatus::ErrInvalid);
        assert!(last_error().contains("keyframe 5 is unknown"), "{}", last_error());
        // A keyframe whose gray length does not match its size, and one with a NULL image.
        let gray = vec![0.5f32; 16];
        let mut kf = CmKeyframe {
            id: 1,
            timestamp: 0.0,
            fx: 10.0,
            fy: 10.0,
            cx: 1.5,
            cy: 1.5,
            width: 4,
            height: 4,
            t_wc: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            gray: gray.as_ptr(),
            gray_len: 15,
            observations: std::ptr::null(),
            num_observations: 0,
            covisible_ids: std::ptr::null(),
            covisible_weights: std::ptr::null(),
            num_covisible: 0,
        };
        let one = [1u64];
        assert_eq!(cm_submit_window(m, &kf, 1, one.as_ptr(), 1, std::ptr::null_mut()), CmStatus::ErrInvalid);
        assert!(last_error().contains("keyframe 1"), "{}", last_error());
        kf.gray_len = 16;
        kf.gray = std::ptr::null();
        assert_eq!(cm_submit_window(m, &kf, 1, one.as_ptr(), 1, std::ptr::null_mut()), CmStatus::ErrNull);
        // A non-rigid pose.
        kf.gray = gray.as_ptr();
        kf.t_wc[0] = 2.0;
        assert_eq!(cm_submit_window(m, &kf, 1, one.as_ptr(), 1, std::ptr::null_mut()), CmStatus::ErrInvalid);
        assert!(last_error().contains("keyframe 1") && last_error().contains("pose"), "{}", last_error());
        let (mut w, mut h, mut r) = (0u32, 0u32, 0u32);
        let mut buf = [0f32; 4];
        assert_eq!(cm_get_depth(m, 1, buf.as_mut_ptr(), std::ptr::null_mut(), 4, &mut w, &mut h, &mut r), CmStatus::ErrNotFound);
        cm_mapper_destroy(m);
        cm_mapper_destroy(std::ptr::null_mut());
    }
}
