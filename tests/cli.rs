//! The command line: clear errors (exit status 1, a message naming the problem) for a missing GPU
//! adapter or an unknown one (bad arguments and files: tests/bad_input.rs); `info`, short `demo`,
//! `eval` and `run` runs.

mod common;

use common::run_cli as codemapping;

#[test]
fn no_adapter_tells_what_to_install() {
    // A backend this platform has no adapter for stands in for a machine without any.
    let backend = if cfg!(target_os = "linux") { "dx12" } else { "gl" };
    let (ok, _, err) = codemapping(&["info"], &[("WGPU_BACKEND", backend)]);
    assert!(!ok);
    assert!(err.contains("no GPU adapter"), "{err}");
    if cfg!(target_os = "linux") {
        assert!(err.contains("mesa-vulkan-drivers"), "{err}");
    }
}

#[test]
fn unknown_adapter_name_lists_the_available_ones() {
    let (ok, _, err) = codemapping(&["info"], &[("CODEMAPPING_ADAPTER", "no-such-gpu-xyz")]);
    assert!(!ok);
    assert!(err.contains("no-such-gpu-xyz") && err.contains("available"), "{err}");
}

#[test]
fn info_and_a_short_demo_run() {
    let (ok, out, err) = codemapping(&["info"], &[]);
    assert!(ok, "{err}");
    assert!(out.contains("adapter:") && out.contains("max_storage_buffer_binding_size"), "{out}");
    let dir = std::env::temp_dir().join(format!("codemapping-demo-test-{}", std::process::id()));
    let (ok, out, err) = codemapping(&["demo", "--out", dir.to_str().unwrap(), "--frames", "4", "--stride", "2", "--quiet"], &[]);
    assert!(ok, "{err}");
    assert!(out.contains("interp") && out.contains("single_view") && out.contains("full"), "{out}");
    let metrics: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!((metrics["frames"].as_u64(), metrics["keyframes"].as_u64()), (Some(4), Some(2)));
    for m in ["interp", "single_view", "full"] {
        assert!(metrics["methods"][m]["mae"].as_f64().unwrap() > 0.0, "{m}");
    }
    assert_eq!(metrics["mapper"]["windows_processed"], 2);
    assert!(metrics["mesh"]["triangles"].as_u64().unwrap() > 1000, "{}", metrics["mesh"]);
    for f in ["depth/000002.png", "uncertainty/000002.png", "preview/000002_refined.png", "preview/000002_groundtruth.png", "mesh.ply", "mesh.png"] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn eval_json_with_the_network_and_multiview() {
    // The bundled sample with the embedded weights: the methods appear with the DESIGN.md keys.
    let sample = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/tum_fr1_rpy");
    let previews = std::env::temp_dir().join(format!("codemapping-previews-{}", std::process::id()));
    let args = [
        "eval",
        "--dataset",
        "tum",
        "--path",
        sample,
        "--frames",
        "6",
        "--multiview",
        "--stride",
        "3",
        "--iterations",
        "1,1,1",
        "--json",
        "--previews",
        previews.to_str().unwrap(),
    ];
    let (ok, out, err) = codemapping(&args, &[]);
    assert!(ok, "{err}");
    let pngs = std::fs::read_dir(&previews).unwrap().count();
    assert_eq!(pngs, 4, "4 side-by-side previews");
    let img = image::open(previews.join("tum_fr1_rpy_000000.png")).unwrap();
    assert_eq!((img.width(), img.height()), (5 * 256 + 4 * 4, 192 + 4 + 10), "5 panels with colour bars");
    std::fs::remove_dir_all(&previews).ok();
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["dataset"], "tum");
    assert_eq!(v["frames"], 6);
    for m in ["sparse", "interp", "single_view", "full", "single_view_keyframes"] {
        for key in ["mae", "rmse", "absrel", "delta1", "coverage"] {
            assert!(v["methods"][m].get(key).is_some(), "{m}.{key} missing: {out}");
        }
        let pixels: u64 = ["edge", "outside_hull", "far", "smooth"].iter().map(|c| v["methods"][m]["classes"][c]["pixels"].as_u64().unwrap()).sum();
        assert_eq!(pixels, v["methods"][m]["valid_pixels"].as_u64().unwrap(), "{m}: the classes partition the pixels");
    }
    // 6 frames at stride 3: 2 keyframes, one window; at most 1 step per level, each checked.
    let steps = v["window_steps"].as_array().unwrap_or_else(|| panic!("window_steps missing: {out}"));
    assert_eq!(steps.len(), 3, "one entry per level: {out}");
    for s in steps {
        let n = |k: &str| s[k].as_u64().unwrap_or_else(|| panic!("window_steps.{k}: {s}"));
        assert_eq!(n("windows"), 1, "{s}");
        assert!((1..=2).contains(&n("systems")) && n("accepted") >= 1 && n("accepted") + n("undone") == n("systems") && n("stopped") <= 1, "{s}");
    }
    // The embedded network is a real one: on these frames it is in the range of the baselines.
    let mae = v["methods"]["single_view"]["mae"].as_f64().unwrap();
    assert!(mae > 0.0 && mae < 0.5, "single_view MAE {mae} m");
}

#[test]
fn run_on_a_dataset_in_monocular_mode() {
    let sample = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/tum_fr1_rpy");
    let (ok, _, err) = codemapping(&["run", "--path", sample], &[]);
    assert!(!ok && err.contains("--dataset"), "{err}");
    let dir = std::env::temp_dir().join(format!("codemapping-run-test-{}", std::process::id()));
    let args = [
        "run",
        "--dataset",
        "tum",
        "--path",
        sample,
        "--out",
        dir.to_str().unwrap(),
        "--frames",
        "4",
        "--stride",
        "2",
        "--quiet",
        "--monocular",
        "--slam-scale",
        "0.3",
    ];
    let (ok, out, err) = codemapping(&args, &[]);
    assert!(ok, "{err}");
    assert!(out.contains("codemapping run"), "{out}");
    let m: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!((m["monocular"].as_bool(), m["slam_scale"].as_f64()), (Some(true), Some(0.3)));
    // The alignment undoes most of the emulated scale: a / median(depth * 0.3) with a = 2 m and
    // indoor medians of 0.5-4 m.
    let align = m["monocular_alignment"].as_f64().unwrap();
    assert!((1.6..14.0).contains(&align), "alignment {align}");
    // Back in metres, the refined depth is in the range of the classical baseline.
    let (full, interp) = (m["methods"]["full"]["mae"].as_f64().unwrap(), m["methods"]["interp"]["mae"].as_f64().unwrap());
    assert!(full > 0.0 && full < 5.0 * interp.max(0.05), "full {full} m, interp {interp} m");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn eval_and_demo_on_real_orbslam3_keyframes() {
    let sample = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/tum_fr1_rpy");
    let slam = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/tum_fr1_rpy/orbslam3");
    let args = ["eval", "--dataset", "tum", "--path", sample, "--slam", slam, "--frames", "4", "--multiview", "--iterations", "1,1,1", "--json"];
    let (ok, out, err) = codemapping(&args, &[]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!((v["frames"].as_u64(), v["points_source"].as_str(), v["noise"].as_str()), (Some(4), Some("slam:orbslam3"), Some("real")));
    for m in ["sparse", "interp", "single_view", "no_rep_error", "full", "single_view_keyframes"] {
        let mae = v["methods"][m]["mae"].as_f64().unwrap_or(f64::NAN);
        assert!(mae > 0.0 && mae < 1.0, "{m} MAE {mae}: {out}");
    }
    // ORB-SLAM3 gives ~200-300 points per keyframe here.
    let points = v["mean_points"].as_f64().unwrap();
    assert!((150.0..400.0).contains(&points), "{points} points per keyframe");

    let dir = std::env::temp_dir().join(format!("codemapping-slam-demo-{}", std::process::id()));
    let (ok, out, err) = codemapping(&["demo", "--slam", slam, "--frames", "3", "--quiet", "--out", dir.to_str().unwrap()], &[]);
    assert!(ok, "{err}");
    assert!(out.contains("3 keyframes"), "{out}");
    assert!(dir.join("depth/000004.png").exists(), "keyframe ids name the files");
    std::fs::remove_dir_all(&dir).ok();
}

/// `bench --json --iterations` on the small fixture network: every figure is there, and the
/// optimisation is reported level by level (coarse first, as it runs), each with the dispatches
/// it records.
#[test]
fn bench_reports_the_window_level_by_level() {
    let weights = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/net_small.safetensors");
    let (ok, out, err) = codemapping(&["bench", "--json", "--runs", "1", "--weights", weights, "--iterations", "2,5,3"], &[]);
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    for key in [
        "forward_ms",
        "jacobian_ms",
        "optimise_ms",
        "optimise_every_iteration_ms",
        "window_ms",
        "keyframe_ms",
        "keyframe_fusion_only_ms",
        "tsdf_integrate_ms",
        "tsdf_blocks_integrate_ms",
    ] {
        assert!(report[key].as_f64().is_some_and(|ms| ms > 0.0), "{key}: {report}");
    }
    let levels = report["optimise_levels"].as_array().unwrap_or_else(|| panic!("no optimise_levels: {report}"));
    let iterations = report["optimise_iterations"].as_array().unwrap();
    assert_eq!(report["optimise_iterations"], serde_json::json!([2, 5, 3]), "--iterations not used");
    assert_eq!(levels.len(), iterations.len());
    for (k, l) in levels.iter().enumerate() {
        let level = iterations.len() - 1 - k;
        assert_eq!(l["level"].as_u64(), Some(level as u64), "{l}");
        assert_eq!(l["iterations"], iterations[level], "{l}");
        assert!(l["ms"].as_f64().is_some_and(|ms| ms > 0.0) && l["dispatches"].as_u64().is_some_and(|d| d > 0), "{l}");
        // At least the first system and the first step's; at most one per iteration and one more.
        let systems = l["systems"].as_u64().unwrap_or_else(|| panic!("no systems: {l}"));
        assert!((2..=iterations[level].as_u64().unwrap() + 1).contains(&systems), "{l}");
    }
    // More iterations, more dispatches: the levels run 3, 5 and 2 (coarse to fine).
    let d: Vec<u64> = levels.iter().map(|l| l["dispatches"].as_u64().unwrap()).collect();
    assert!(d[1] > d[0] && d[0] > d[2], "{d:?}");
}

/// A reader that stops reading (`codemapping info | head -1`) ends the command by SIGPIPE, as it
/// does other Unix tools, with no panic. The reader here exits before the command starts, so the
/// command's first print meets a closed pipe.
#[cfg(unix)]
#[test]
fn a_closed_stdout_ends_the_command_quietly() {
    let bin = env!("CARGO_BIN_EXE_codemapping");
    let out = std::process::Command::new("sh")
        .args(["-c", r#"(sleep 1; "$0" info; echo "exit status $?" >&2) | :"#, bin])
        .env("XDG_RUNTIME_DIR", "/tmp")
        .output()
        .expect("run sh");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("exit status 141"), "killed by SIGPIPE (128 + 13): {err}");
}
