//! TUM reader: the bundled sample, a hand-made interpolation case, association, presets, bad inputs.

use std::fs;
use std::path::{Path, PathBuf};

use codemapping::data::image_io::{save_depth_png, save_gray_png};
use codemapping::data::tum::{associate, interpolate_pose};
use codemapping::data::{CameraPreset, Dataset, DatasetKind, DatasetOptions, IntrinsicsSource, KeyframeSelection};
use codemapping::keyframe::{DepthImage, GrayImage, Pose};
use glam::{DQuat, DVec3};

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy")
}

fn fresh_dir(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("data_tum").join(name);
    let _ = fs::remove_dir_all(&d);
    fs::create_dir_all(&d).unwrap();
    d
}

fn open(root: &Path) -> codemapping::Result<Dataset> {
    Dataset::open(DatasetKind::Tum, root, &DatasetOptions::default())
}

/// A tiny TUM folder: 3 frames of 8x6 at t = 1.0, 1.1, 1.2 and ground truth at 0.95 .. 1.25.
fn tiny_tum(name: &str) -> PathBuf {
    let d = fresh_dir(name);
    fs::create_dir_all(d.join("gray")).unwrap();
    fs::create_dir_all(d.join("depth")).unwrap();
    let mut assoc = String::from("# timestamp gray timestamp depth\n");
    for (i, t) in [1.0, 1.1, 1.2].iter().enumerate() {
        let g = GrayImage::filled(8, 6, 0.1 * (i + 1) as f32);
        let mut depth = DepthImage::filled(8, 6, 1.0 + i as f32);
        depth.data[0] = 0.0;
        save_gray_png(&d.join(format!("gray/{t:.6}.png")), &g).unwrap();
        save_depth_png(&d.join(format!("depth/{t:.6}.png")), &depth, 5000.0).unwrap();
        assoc += &format!("{t:.6} gray/{t:.6}.png {:.6} depth/{t:.6}.png\n", t + 0.001);
    }
    fs::write(d.join("associations.txt"), assoc).unwrap();
    fs::write(
        d.join("groundtruth.txt"),
        "# timestamp tx ty tz qx qy qz qw\n\
         0.95 0 0 0 0 0 0 1\n\
         1.05 1 0 0 0 0 0.7071067811865476 0.7071067811865476\n\
         1.25 1 2 0 0 0 0.7071067811865476 0.7071067811865476\n",
    )
    .unwrap();
    fs::write(d.join("camera.txt"), "# fx fy cx cy width height depth_scale\n10 10 3.5 2.5 8 6 5000\n").unwrap();
    d
}

#[test]
fn sample_parses() {
    let ds = open(&sample()).unwrap();
    assert_eq!(ds.len(), 40);
    assert_eq!(ds.frames_without_pose(), 0);
    assert_eq!(ds.kind(), DatasetKind::Tum);
    assert_eq!(ds.name(), "tum_fr1_rpy");
    let k = ds.intrinsics();
    assert_eq!((k.width, k.height), (320, 240));
    assert!((k.fx - 258.65).abs() < 1e-9 && (k.cy - 127.4).abs() < 1e-9);
    assert_eq!(ds.depth_scale(), 5000.0);
    let f = ds.frame(0).unwrap();
    assert_eq!((f.gray.width, f.gray.height, f.depth.width), (320, 240, 320));
    assert!((f.timestamp - 1305031229.528748).abs() < 1e-6);
    f.gray.validate().unwrap();
    f.depth.validate().unwrap();
    let valid: Vec<f32> = f.depth.data.iter().copied().filter(|d| *d > 0.0).collect();
    assert!(valid.len() > 320 * 240 / 2, "most pixels have depth");
    assert!(valid.iter().all(|d| *d > 0.3 && *d < 10.0));
    // Timestamps increase; the camera moves a little between frames.
    for i in 1..ds.len() {
        assert!(ds.timestamp(i) > ds.timestamp(i - 1));
        assert!(ds.pose(i).translation_distance(&ds.pose(i - 1)) < 0.1);
    }
    let e = ds.frame(40).unwrap_err().to_string();
    assert!(e.contains("frame index") && e.contains("40 is out of range"), "{e}");
}

#[test]
fn sample_pose_matches_groundtruth_interpolation() {
    // First image 1305031229.528748 lies between gt 1305031229.5232 and .5332 (from groundtruth.txt).
    let ds = open(&sample()).unwrap();
    let s = (1305031229.528748 - 1305031229.5232) / 0.01;
    let t0 = DVec3::new(1.3001, 0.6882, 1.5745);
    let t1 = DVec3::new(1.2989, 0.6880, 1.5734);
    let expected = t0.lerp(t1, s);
    assert!((ds.pose(0).translation() - expected).length() < 1e-6);
}

#[test]
fn hand_made_interpolation() {
    let ds = open(&tiny_tum("interp")).unwrap();
    assert_eq!(ds.len(), 3);
    // t = 1.0: halfway between 0.95 (identity, origin) and 1.05 (90 deg about z, x = 1).
    let p = ds.pose(0);
    assert!((p.translation() - DVec3::new(0.5, 0.0, 0.0)).length() < 1e-9);
    let expected = DQuat::from_rotation_z(std::f64::consts::FRAC_PI_4);
    assert!(p.rotation().angle_between(expected) < 1e-9);
    // t = 1.1: a quarter of the way from 1.05 to 1.25: translation y = 0.5, rotation constant.
    let p = ds.pose(1);
    assert!((p.translation() - DVec3::new(1.0, 0.5, 0.0)).length() < 1e-9);
    assert!(p.rotation().angle_between(DQuat::from_rotation_z(std::f64::consts::FRAC_PI_2)) < 1e-9);
    // Depth: scale 5000, 0 = invalid.
    let f = ds.frame(2).unwrap();
    assert_eq!(f.depth.data[0], 0.0);
    assert!((f.depth.data[1] - 3.0).abs() < 1e-6);
    assert!((f.gray.data[0] - 0.3).abs() < 1.0 / 255.0);
}

#[test]
fn interpolation_ends_and_gaps() {
    let a = Pose::IDENTITY;
    let b = Pose::from_quat_translation(DQuat::IDENTITY, DVec3::X).unwrap();
    let traj = vec![(0.0, a), (1.0, b), (5.0, a)];
    assert!(interpolate_pose(&traj, -0.01, 0.02, 2.0).is_some());
    assert!(interpolate_pose(&traj, -0.03, 0.02, 2.0).is_none());
    assert!(interpolate_pose(&traj, 5.01, 0.02, 2.0).is_some());
    let mid = interpolate_pose(&traj, 0.5, 0.02, 2.0).unwrap();
    assert!((mid.translation().x - 0.5).abs() < 1e-12);
    // 1.0 .. 5.0 is a 4 s gap: no pose.
    assert!(interpolate_pose(&traj, 3.0, 0.02, 2.0).is_none());
    assert!(interpolate_pose(&traj, 1.0, 0.02, 2.0).is_some());
}

#[test]
fn associates_rgb_and_depth_lists() {
    let rgb: Vec<(f64, String)> = [1.0, 1.033, 1.066, 1.2].iter().map(|t| (*t, format!("rgb/{t}.png"))).collect();
    let depth: Vec<(f64, String)> = [1.005, 1.03, 1.07, 1.5].iter().map(|t| (*t, format!("depth/{t}.png"))).collect();
    assert_eq!(associate(&rgb, &depth, 0.02), vec![(0, 0), (1, 1), (2, 2)]);

    // Whole folder with rgb.txt / depth.txt and colour images (converted to luma).
    let d = fresh_dir("lists");
    fs::create_dir_all(d.join("rgb")).unwrap();
    fs::create_dir_all(d.join("depth")).unwrap();
    let mut rgb_txt = String::from("# color images\n");
    let mut depth_txt = String::from("# depth maps\n");
    for (i, t) in [10.0, 10.05].iter().enumerate() {
        let img = image::RgbImage::from_pixel(16, 12, image::Rgb([255, 0, 0]));
        img.save(d.join(format!("rgb/{i}.png"))).unwrap();
        save_depth_png(&d.join(format!("depth/{i}.png")), &DepthImage::filled(16, 12, 2.0), 5000.0).unwrap();
        rgb_txt += &format!("{t} rgb/{i}.png\n");
        depth_txt += &format!("{} depth/{i}.png\n", t + 0.01);
    }
    fs::write(d.join("rgb.txt"), rgb_txt).unwrap();
    fs::write(d.join("depth.txt"), depth_txt).unwrap();
    fs::write(d.join("groundtruth.txt"), "9.9 0 0 0 0 0 0 1\n10.1 0 0 1 0 0 0 1\n").unwrap();
    // No camera.txt: the fr1 preset (chosen explicitly; the folder name names no camera), scaled to 16x12.
    let opts = DatasetOptions { intrinsics: IntrinsicsSource::Preset(CameraPreset::TumFr1), ..Default::default() };
    let ds = Dataset::open(DatasetKind::Tum, &d, &opts).unwrap();
    assert_eq!(ds.len(), 2);
    let k = ds.intrinsics();
    assert_eq!((k.width, k.height), (16, 12));
    assert!((k.fx - 517.3 / 40.0).abs() < 1e-9);
    assert!((k.cx - ((318.6 + 0.5) / 40.0 - 0.5)).abs() < 1e-9);
    let f = ds.frame(1).unwrap();
    assert!((f.gray.data[0] - 0.299).abs() < 1e-3, "BT.601 luma of pure red");
    assert!((f.pose.translation().z - 0.75).abs() < 1e-9);
    // Auto without camera.txt and without a camera in the folder name: a clear error.
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("camera.txt") && e.contains("preset"), "{e}");
}

#[test]
fn keyframe_selection() {
    let ds = open(&sample()).unwrap();
    assert_eq!(ds.select_keyframes(&KeyframeSelection::EveryKth(10)).unwrap(), vec![0, 10, 20, 30]);
    assert_eq!(ds.select_keyframes(&KeyframeSelection::All).unwrap().len(), 40);
    let e = ds.select_keyframes(&KeyframeSelection::EveryKth(0)).unwrap_err().to_string();
    assert!(e.contains("every k-th frame needs k >= 1"), "{e}");
    let m = ds.select_keyframes(&KeyframeSelection::Motion { translation_m: 0.05, rotation_deg: 5.0 }).unwrap();
    assert_eq!(m[0], 0);
    assert!(m.len() > 2 && m.len() < 40, "{m:?}");
    for w in m.windows(2) {
        let (a, b) = (ds.pose(w[0]), ds.pose(w[1]));
        assert!(a.translation_distance(&b) > 0.05 || a.rotation_angle_deg(&b) > 5.0);
    }
    let none_move = ds.select_keyframes(&KeyframeSelection::Motion { translation_m: 100.0, rotation_deg: 360.0 }).unwrap();
    assert_eq!(none_move, vec![0]);
}

#[test]
fn missing_folder_and_files() {
    let e = open(Path::new("/nonexistent/tum")).unwrap_err().to_string();
    assert!(e.contains("/nonexistent/tum") && e.contains("not found"), "{e}");

    let d = tiny_tum("missing_gt");
    fs::remove_file(d.join("groundtruth.txt")).unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("groundtruth.txt") && e.contains("not found"), "{e}");

    let d = tiny_tum("missing_assoc");
    fs::remove_file(d.join("associations.txt")).unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("associations.txt") && e.contains("rgb.txt"), "{e}");

    let d = tiny_tum("missing_image");
    fs::remove_file(d.join("depth/1.100000.png")).unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("depth/1.100000.png") && e.contains("not found"), "{e}");
}

#[test]
fn malformed_lines_name_file_and_line() {
    let d = tiny_tum("bad_gt");
    let gt = fs::read_to_string(d.join("groundtruth.txt")).unwrap();
    fs::write(d.join("groundtruth.txt"), gt.replace("1.05 1 0 0", "1.05 1 zero 0")).unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("groundtruth.txt") && e.contains("line 3"), "{e}");

    let d = tiny_tum("short_gt");
    fs::write(d.join("groundtruth.txt"), "0.95 0 0 0 0 0 0 1\n1.25 1 2 0 0 0\n").unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("line 2") && e.contains("6 values instead of 8"), "{e}");

    let d = tiny_tum("zero_quat");
    fs::write(d.join("groundtruth.txt"), "0.95 0 0 0 0 0 0 0\n").unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("line 1") && e.contains("zero length"), "{e}");

    let d = tiny_tum("bad_assoc");
    let a = fs::read_to_string(d.join("associations.txt")).unwrap();
    let broken: Vec<&str> = a.lines().collect();
    fs::write(d.join("associations.txt"), format!("{}\n{}\n1.1 gray/1.100000.png\n", broken[0], broken[1])).unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("associations.txt") && e.contains("line 3"), "{e}");

    let d = tiny_tum("bad_camera");
    fs::write(d.join("camera.txt"), "10 10 3.5 2.5 8\n").unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("camera.txt") && e.contains("line 1"), "{e}");
}

#[test]
fn unreadable_image_and_inconsistent_sizes() {
    let d = tiny_tum("garbage_png");
    fs::write(d.join("gray/1.100000.png"), b"not a png at all").unwrap();
    let ds = open(&d).unwrap();
    ds.frame(0).unwrap();
    let e = ds.frame(1).unwrap_err().to_string();
    assert!(e.contains("gray/1.100000.png") && e.contains("unreadable image"), "{e}");

    let d = tiny_tum("depth_size");
    save_depth_png(&d.join("depth/1.200000.png"), &DepthImage::filled(10, 6, 1.0), 5000.0).unwrap();
    let e = open(&d).unwrap().frame(2).unwrap_err().to_string();
    assert!(e.contains("depth/1.200000.png") && e.contains("inconsistent sizes") && e.contains("10x6"), "{e}");

    let d = tiny_tum("camera_size");
    fs::write(d.join("camera.txt"), "10 10 3.5 2.5 16 12 5000\n").unwrap();
    let e = open(&d).unwrap_err().to_string();
    assert!(e.contains("inconsistent sizes") && e.contains("16x12"), "{e}");

    let d = tiny_tum("depth_8bit");
    save_gray_png(&d.join("depth/1.000000.png"), &GrayImage::filled(8, 6, 0.5)).unwrap();
    let e = open(&d).unwrap().frame(0).unwrap_err().to_string();
    assert!(e.contains("16-bit"), "{e}");
}
