//! The SLAM keyframe reader on the committed ORB-SLAM3 sample and on files written in the
//! codemapping format (equivalence, malformed lines named), and the covisibility windowing on real
//! keyframes.

use std::fs;
use std::path::{Path, PathBuf};

use codemapping::data::slam::{keyframes_on_dataset, read_slam_dump};
use codemapping::data::{Dataset, DatasetKind, DatasetOptions};
use codemapping::optim::window::{select_window, WINDOW_SIZE};

fn sample() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy")
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("codemapping-slam-{name}-{}", std::process::id()));
    fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn orbslam3_sample_reads_and_maps_onto_the_images() {
    let dump = read_slam_dump(&sample().join("orbslam3")).unwrap();
    assert_eq!(dump.format, "orbslam3");
    let ids: Vec<u64> = dump.keyframes.iter().map(|k| k.id).collect();
    assert_eq!(ids, vec![0, 3, 4, 7, 9, 10, 14, 16, 21, 25, 28, 31, 32, 35]);
    assert_eq!(dump.keyframes[0].observations.len(), 211, "n_obs of keyframe 0 in keyframes.csv");
    assert!(dump.keyframes[0].pose.translation().length() < 1e-9, "the world is keyframe 0's camera");

    let dataset = Dataset::open(DatasetKind::Tum, &sample(), &DatasetOptions::default()).unwrap();
    let kfs = keyframes_on_dataset(&dump, &dataset).unwrap();
    assert_eq!(kfs.len(), 14);
    let (kf0, frame0) = &kfs[0];
    assert_eq!(*frame0, 0);
    assert_eq!((kf0.gray.width, kf0.gray.height), (320, 240));
    // The README's first observation: (337, 289) in 640x480 -> ((337 - 0.5) / 2, (289 - 0.5) / 2).
    let o = kf0.observations.iter().find(|o| o.landmark_id == 5).unwrap();
    assert_eq!((o.u, o.v), (168.25, 144.25));
    assert!((o.depth_z - 1.343181).abs() < 1e-6 && (o.reprojection_error_px - 1.315131).abs() < 1e-6);
    // Sensor depth agrees with the map points at their pixels (median |error| ~3 cm in the dump).
    let frame = dataset.frame(0).unwrap();
    let mut diffs: Vec<f32> = kf0
        .observations
        .iter()
        .filter_map(|o| {
            let d = frame.depth.get(o.u.round() as u32, o.v.round() as u32);
            (d > 0.0).then(|| (d - o.depth_z).abs())
        })
        .collect();
    diffs.sort_by(f32::total_cmp);
    assert!(diffs.len() > 150 && diffs[diffs.len() / 2] < 0.05, "median |sensor - map point| {}", diffs[diffs.len() / 2]);
    // Covisibility keeps matched keyframes only, most shared first.
    for (k, _) in &kfs {
        assert!(k.covisibility.iter().all(|(id, _)| ids.contains(id)));
        assert!(k.covisibility.windows(2).all(|w| w[0].1 >= w[1].1));
    }
}

#[test]
fn windows_follow_the_real_covisibility() {
    let dump = read_slam_dump(&sample().join("orbslam3")).unwrap();
    let dataset = Dataset::open(DatasetKind::Tum, &sample(), &DatasetOptions::default()).unwrap();
    let kfs: Vec<_> = keyframes_on_dataset(&dump, &dataset).unwrap().into_iter().map(|(k, _)| k).collect();
    let newest = kfs.last().unwrap();
    let window = select_window(newest, &kfs[..kfs.len() - 1], WINDOW_SIZE).unwrap();
    assert_eq!(window.len(), WINDOW_SIZE);
    assert_eq!(window.last().unwrap().id, newest.id, "time order, newest last");
    // The three others are the newest keyframe's three most covisible ones.
    let mut want: Vec<u64> = newest.covisibility.iter().take(3).map(|c| c.0).collect();
    let mut got: Vec<u64> = window[..3].iter().map(|k| k.id).collect();
    want.sort_unstable();
    got.sort_unstable();
    assert_eq!(got, want);
}

/// The same keyframes written in the codemapping format read back equal (pixels, depth, error,
/// landmark, pose, covisibility), with the image size given explicitly.
#[test]
fn codemapping_format_round_trip() {
    let dump = read_slam_dump(&sample().join("orbslam3")).unwrap();
    let dir = temp_dir("roundtrip");
    let mut k = String::from("kf_id,timestamp,fx,fy,cx,cy,width,height");
    for i in 0..16 {
        k += &format!(",T_wc_{}{}", i / 4, i % 4);
    }
    k += "\n";
    let mut o = String::from("kf_id,u,v,landmark_id,depth_z,reprojection_error_px\n");
    let mut c = String::from("kf_id,covis_kf_id,weight\n");
    for kf in &dump.keyframes {
        let [fx, fy, cx, cy] = kf.intrinsics;
        k += &format!("{},{:.6},{fx},{fy},{cx},{cy},640,480", kf.id, kf.timestamp);
        for v in kf.pose.to_row_major() {
            k += &format!(",{v:e}");
        }
        k += "\n";
        for ob in &kf.observations {
            o += &format!("{},{},{},{},{},{}\n", kf.id, ob.u, ob.v, ob.landmark_id, ob.depth_z, ob.reprojection_error_px);
        }
        for (other, w) in &kf.covisibility {
            c += &format!("{},{other},{w}\n", kf.id);
        }
    }
    fs::write(dir.join("keyframes.csv"), k).unwrap();
    fs::write(dir.join("observations.csv"), &o).unwrap();
    fs::write(dir.join("covisibility.csv"), &c).unwrap();
    let back = read_slam_dump(&dir).unwrap();
    assert_eq!(back.format, "codemapping");
    assert_eq!(back.keyframes.len(), dump.keyframes.len());
    for (a, b) in back.keyframes.iter().zip(&dump.keyframes) {
        assert_eq!((a.id, a.size), (b.id, Some((640, 480))));
        assert_eq!(a.observations, b.observations);
        assert_eq!(a.covisibility, b.covisibility);
        assert!(a.pose.translation_distance(&b.pose) < 1e-7 && a.pose.rotation_angle_deg(&b.pose) < 1e-4);
    }

    // Malformed lines are named: a bad number, a missing column, an unknown keyframe, bad depth.
    let cases = [
        ("observations.csv", o.replacen("\n0,", "\n0,x", 1), "observations.csv: line 2: u 'x"),
        ("observations.csv", o.replace("depth_z", "depth"), "no column depth_z or depth_cam"),
        ("observations.csv", format!("{o}999,1,1,1,1,1\n"), "keyframe 999 is not in keyframes.csv"),
        ("observations.csv", format!("{o}0,1,1,1,-2,1\n"), "depth (> 0)"),
        ("covisibility.csv", format!("{c}0,0,5\n"), "covisible with itself"),
    ];
    for (file, text, want) in cases {
        let d = temp_dir("bad");
        for f in ["keyframes.csv", "observations.csv", "covisibility.csv"] {
            fs::copy(dir.join(f), d.join(f)).unwrap();
        }
        fs::write(d.join(file), text).unwrap();
        let err = read_slam_dump(&d).unwrap_err().to_string();
        assert!(err.contains(want), "{err} (expected '{want}')");
        fs::remove_dir_all(&d).ok();
    }
    let err = read_slam_dump(&dir.join("missing")).unwrap_err().to_string();
    assert!(err.contains("is not a folder"), "{err}");
    fs::remove_dir_all(&dir).ok();
}
