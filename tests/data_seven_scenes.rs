//! 7-Scenes / ScanNet layout reader on hand-made folders.

use std::fs;
use std::path::{Path, PathBuf};

use codemapping::data::image_io::save_gray_png;
use codemapping::data::{Dataset, DatasetKind, DatasetOptions};
use codemapping::keyframe::GrayImage;
use glam::DVec3;

fn fresh_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("data_seven_scenes").join(name);
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    d
}

fn write_depth_raw(path: &Path, w: u32, h: u32, values: &[u16]) {
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, values.to_vec()).unwrap().save(path).unwrap();
}

/// Three 8x6 frames; depth 1.5 m (scale 1000) with one 65535 and one 0 pixel; pose x = 0.5 * i.
fn tiny(name: &str, with_camera: bool) -> PathBuf {
    let d = fresh_dir(name);
    for i in 0..3 {
        let stem = format!("frame-{i:06}");
        save_gray_png(&d.join(format!("{stem}.gray.png")), &GrayImage::filled(8, 6, 0.25)).unwrap();
        let mut raw = vec![1500u16; 48];
        raw[0] = 65535;
        raw[1] = 0;
        write_depth_raw(&d.join(format!("{stem}.depth.png")), 8, 6, &raw);
        let pose = format!("1 0 0 {}\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", 0.5 * i as f64);
        fs::write(d.join(format!("{stem}.pose.txt")), pose).unwrap();
    }
    if with_camera {
        fs::write(d.join("camera.txt"), "# fx fy cx cy width height depth_scale\n7 7 3.5 2.5 8 6 1000\n").unwrap();
    }
    d
}

fn open(root: &Path) -> codemapping::Result<Dataset> {
    Dataset::open(DatasetKind::SevenScenes, root, &DatasetOptions::default())
}

#[test]
fn reads_frames_poses_and_invalid_depth() {
    let ds = open(&tiny("basic", true)).unwrap();
    assert_eq!(ds.len(), 3);
    assert_eq!(ds.kind(), DatasetKind::SevenScenes);
    assert_eq!(ds.depth_scale(), 1000.0);
    assert!((ds.pose(2).translation() - DVec3::new(1.0, 0.0, 0.0)).length() < 1e-12);
    assert!((ds.timestamp(1) - 1.0 / 30.0).abs() < 1e-12);
    let f = ds.frame(1).unwrap();
    assert_eq!(f.depth.data[0], 0.0, "65535 means no measurement");
    assert_eq!(f.depth.data[1], 0.0);
    assert!((f.depth.data[2] - 1.5).abs() < 1e-6);
    assert!((f.gray.data[0] - 0.25).abs() < 1.0 / 255.0);
    assert_eq!(f.intrinsics.fx, 7.0);
}

#[test]
fn color_images_and_preset_without_camera_file() {
    let d = tiny("color", false);
    for i in 0..3 {
        let stem = format!("frame-{i:06}");
        fs::remove_file(d.join(format!("{stem}.gray.png"))).unwrap();
        image::RgbImage::from_pixel(8, 6, image::Rgb([0, 255, 0])).save(d.join(format!("{stem}.color.png"))).unwrap();
    }
    let ds = open(&d).unwrap();
    // 7-Scenes calibration 585, 585, 320, 240 at 640x480, scaled by 1/80.
    let k = ds.intrinsics();
    assert!((k.fx - 585.0 / 80.0).abs() < 1e-9);
    assert!((k.cx - ((320.0 + 0.5) / 80.0 - 0.5)).abs() < 1e-9);
    let f = ds.frame(0).unwrap();
    assert!((f.gray.data[0] - 0.587).abs() < 1e-3, "BT.601 luma of pure green");
}

/// The shared data of the development machines (not in the repository, so ignored by default):
/// `CODEMAPPING_SHARED_DATA=DIR cargo test --test data_seven_scenes -- --ignored`, with DIR the
/// folder holding `7scenes_redkitchen/` (default: `../shared/data` beside the repository).
#[test]
#[ignore = "needs the shared 7-Scenes copy (CODEMAPPING_SHARED_DATA)"]
fn shared_copies_parse() {
    let data = std::env::var("CODEMAPPING_SHARED_DATA").map(PathBuf::from).unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    let root = data.join("7scenes_redkitchen");
    assert!(root.is_dir(), "{} not found: set CODEMAPPING_SHARED_DATA to the folder that holds it", root.display());
    let ds = open(&root).unwrap();
    assert_eq!(ds.len(), 1000);
    assert_eq!((ds.intrinsics().width, ds.depth_scale()), (320, 1000.0));
    let f = ds.frame(0).unwrap();
    assert_eq!(f.depth.width, 320);
}

#[test]
fn bad_inputs_give_clear_errors() {
    let e = open(Path::new("/nonexistent/7scenes")).unwrap_err().to_string();
    assert!(e.contains("not found"), "{e}");

    let d = fresh_dir("empty");
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("no frame-NNNNNN"), "{e}");

    let d = tiny("missing_pose", true);
    fs::remove_file(d.join("frame-000001.pose.txt")).unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("frame-000001.pose.txt") && e.contains("not found"), "{e}");

    let d = tiny("missing_depth", true);
    fs::remove_file(d.join("frame-000002.depth.png")).unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("frame-000002.depth.png"), "{e}");

    let d = tiny("malformed_pose", true);
    fs::write(d.join("frame-000001.pose.txt"), "1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n").unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("frame-000001.pose.txt") && e.contains("line 2"), "{e}");

    let d = tiny("text_pose", true);
    fs::write(d.join("frame-000001.pose.txt"), "1 0 0 0\n0 1 0 0\n0 0 one 0\n0 0 0 1\n").unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("frame-000001.pose.txt") && e.contains("line 3"), "{e}");

    let d = tiny("scaled_pose", true);
    fs::write(d.join("frame-000000.pose.txt"), "2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n").unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("frame-000000.pose.txt") && e.contains("orthonormal"), "{e}");

    let d = tiny("depth_size", true);
    write_depth_raw(&d.join("frame-000001.depth.png"), 4, 6, &[1000u16; 24]);
    let ds = open(&d).unwrap();
    let e = ds.frame(1).unwrap_err().to_string();
    assert!(e.contains("frame-000001.depth.png") && e.contains("inconsistent sizes"), "{e}");

    let d = tiny("garbage", true);
    fs::write(d.join("frame-000002.gray.png"), [0u8; 20]).unwrap();
    let e = open(&d).unwrap().frame(2).unwrap_err().to_string();
    assert!(e.contains("frame-000002.gray.png") && e.contains("unreadable"), "{e}");
}

#[test]
fn infinite_pose_frames_are_left_out() {
    // ScanNet marks lost tracking with -inf poses.
    let d = tiny("inf_pose", true);
    fs::write(d.join("frame-000001.pose.txt"), "-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n").unwrap();
    let ds = open(&d).unwrap();
    assert_eq!(ds.len(), 2);
    assert_eq!(ds.frames_without_pose(), 1);
    assert!((ds.pose(1).translation().x - 1.0).abs() < 1e-12);
}
