//! TUM RGB-D layout: `associations.txt` (`ts image ts depth` per line, as TUM's associate.py writes it)
//! or `rgb.txt` + `depth.txt` associated here by timestamp; `groundtruth.txt`
//! (`ts tx ty tz qx qy qz qw`, camera-to-world) interpolated to the image timestamps; intrinsics from
//! `camera.txt` or a freiburg preset. Images may be the shared gray half-resolution copies (`gray/`) or
//! the 640x480 colour originals (`rgb/`, converted to luma on load).

use std::path::Path;

use glam::{DQuat, DVec3};

use crate::data::dataset::{content_of, parse_numbers, read_text, resolve_camera, CameraPreset, Dataset, DatasetKind, DatasetOptions, FrameFiles};
use crate::keyframe::Pose;
use crate::{Error, Result};

/// One line of `associations.txt`: image timestamp and path, depth timestamp and path (paths relative
/// to the dataset folder).
#[derive(Clone, Debug, PartialEq)]
pub struct Association {
    pub image_time: f64,
    pub image: String,
    pub depth_time: f64,
    pub depth: String,
}

/// Opens a TUM sequence folder.
pub fn open(root: &Path, options: &DatasetOptions) -> Result<Dataset> {
    if !root.is_dir() {
        return Err(Error::dataset(root, "dataset folder not found"));
    }
    let assoc_path = root.join("associations.txt");
    let associations = if assoc_path.is_file() {
        parse_associations(&assoc_path)?
    } else {
        let image_list = ["rgb.txt", "gray.txt"].iter().map(|n| root.join(n)).find(|p| p.is_file());
        let depth_list = root.join("depth.txt");
        let Some(image_list) = image_list else {
            return Err(Error::dataset(root, "neither associations.txt nor rgb.txt + depth.txt found"));
        };
        if !depth_list.is_file() {
            return Err(Error::dataset(&depth_list, "file not found (needed with rgb.txt when there is no associations.txt)"));
        }
        let images = parse_file_list(&image_list)?;
        let depths = parse_file_list(&depth_list)?;
        associate(&images, &depths, options.max_time_difference)
            .into_iter()
            .map(|(i, d)| Association { image_time: images[i].0, image: images[i].1.clone(), depth_time: depths[d].0, depth: depths[d].1.clone() })
            .collect()
    };
    if associations.is_empty() {
        return Err(Error::dataset(root, "no image/depth pairs (empty association list)"));
    }
    for a in &associations {
        for rel in [&a.image, &a.depth] {
            let p = root.join(rel);
            if !p.is_file() {
                return Err(Error::dataset(p, "image file listed in the association list not found"));
            }
        }
    }

    let gt_path = root.join("groundtruth.txt");
    let groundtruth = parse_groundtruth(&gt_path)?;
    let mut frames = Vec::with_capacity(associations.len());
    let mut without_pose = 0;
    for a in &associations {
        match interpolate_pose(&groundtruth, a.image_time, options.max_time_difference, options.max_groundtruth_gap) {
            Some(pose) => frames.push(FrameFiles { timestamp: a.image_time, gray: root.join(&a.image), depth: root.join(&a.depth), pose }),
            None => without_pose += 1,
        }
    }
    if frames.is_empty() {
        return Err(Error::dataset(&gt_path, "no image timestamp is covered by the ground truth"));
    }

    let folder = root.canonicalize().unwrap_or_else(|_| root.to_path_buf());
    let auto = folder.file_name().and_then(|n| CameraPreset::from_tum_folder_name(&n.to_string_lossy()));
    let (intrinsics, depth_scale) = resolve_camera(root, options, auto, crate::data::image_io::TUM_DEPTH_SCALE, &frames[0].gray)?;
    let mut ds = Dataset::from_frames(DatasetKind::Tum, root, intrinsics, depth_scale, frames)?;
    ds.frames_without_pose = without_pose;
    Ok(ds)
}

/// The error for malformed line `n` (0-based) of a text file: the file, the line number, `why`
/// (may be empty), the expected form and the line itself.
fn line_error(path: &Path, n: usize, line: &str, why: &str, expected: &str) -> Error {
    let why = if why.is_empty() { String::new() } else { format!("{why}; ") };
    Error::dataset(path, format!("line {}: {why}expected '{expected}', got '{}'", n + 1, line.trim()))
}

/// Parses `associations.txt`. Either column order is accepted (image first, as TUM's associate.py run
/// on rgb.txt depth.txt writes it, or depth first): the column whose path names `depth` is the depth.
pub fn parse_associations(path: &Path) -> Result<Vec<Association>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let Some(s) = content_of(line) else { continue };
        let t: Vec<&str> = s.split_whitespace().collect();
        let bad = || line_error(path, n, line, "", "timestamp image timestamp depth");
        if t.len() != 4 {
            return Err(bad());
        }
        let t0: f64 = t[0].parse().map_err(|_| bad())?;
        let t2: f64 = t[2].parse().map_err(|_| bad())?;
        if !(t0.is_finite() && t2.is_finite()) {
            return Err(bad());
        }
        let depth_first = t[1].contains("depth") && !t[3].contains("depth");
        out.push(if depth_first {
            Association { image_time: t2, image: t[3].to_string(), depth_time: t0, depth: t[1].to_string() }
        } else {
            Association { image_time: t0, image: t[1].to_string(), depth_time: t2, depth: t[3].to_string() }
        });
    }
    Ok(out)
}

/// Parses a TUM file list (`rgb.txt`, `depth.txt`): `timestamp path` per line.
pub fn parse_file_list(path: &Path) -> Result<Vec<(f64, String)>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let Some(s) = content_of(line) else { continue };
        let t: Vec<&str> = s.split_whitespace().collect();
        let bad = || line_error(path, n, line, "", "timestamp path");
        if t.len() != 2 {
            return Err(bad());
        }
        let ts: f64 = t[0].parse().map_err(|_| bad())?;
        if !ts.is_finite() {
            return Err(bad());
        }
        out.push((ts, t[1].to_string()));
    }
    Ok(out)
}

/// Pairs two timestamped lists as TUM's associate.py does: among all pairs closer than `max_difference`
/// seconds, take the closest first, each entry at most once. Returns `(index in a, index in b)` sorted
/// by `a`'s timestamp.
pub fn associate(a: &[(f64, String)], b: &[(f64, String)], max_difference: f64) -> Vec<(usize, usize)> {
    let mut candidates = Vec::new();
    for (i, (ta, _)) in a.iter().enumerate() {
        for (j, (tb, _)) in b.iter().enumerate() {
            let d = (ta - tb).abs();
            if d < max_difference {
                candidates.push((d, i, j));
            }
        }
    }
    candidates.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
    let mut used_a = vec![false; a.len()];
    let mut used_b = vec![false; b.len()];
    let mut pairs = Vec::new();
    for (_, i, j) in candidates {
        if !used_a[i] && !used_b[j] {
            used_a[i] = true;
            used_b[j] = true;
            pairs.push((i, j));
        }
    }
    pairs.sort_by(|x, y| a[x.0].0.total_cmp(&a[y.0].0));
    pairs
}

/// Parses `groundtruth.txt`: `timestamp tx ty tz qx qy qz qw` per line (camera-to-world), sorted by time.
pub fn parse_groundtruth(path: &Path) -> Result<Vec<(f64, Pose)>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let Some(s) = content_of(line) else { continue };
        let bad = |why: &str| line_error(path, n, line, why, "timestamp tx ty tz qx qy qz qw");
        let v = parse_numbers(s).ok_or_else(|| bad("not a number"))?;
        if v.len() != 8 {
            return Err(bad(&format!("{} values instead of 8", v.len())));
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(bad("NaN or infinite value"));
        }
        let pose = Pose::from_quat_translation(DQuat::from_xyzw(v[4], v[5], v[6], v[7]), DVec3::new(v[1], v[2], v[3])).map_err(|e| bad(&e.to_string()))?;
        out.push((v[0], pose));
    }
    if out.is_empty() {
        return Err(Error::dataset(path, "no poses"));
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

/// The pose at time `t` from a time-sorted trajectory: linear in translation, slerp in rotation between
/// the two samples around `t`. Times within `end_tolerance` of either end take the end pose; `None`
/// outside, or where the two samples are more than `max_gap` seconds apart (unless `t` is within
/// `end_tolerance` of one of them).
pub fn interpolate_pose(trajectory: &[(f64, Pose)], t: f64, end_tolerance: f64, max_gap: f64) -> Option<Pose> {
    let (first, last) = (trajectory.first()?, trajectory.last()?);
    if t <= first.0 {
        return (first.0 - t <= end_tolerance).then_some(first.1);
    }
    if t >= last.0 {
        return (t - last.0 <= end_tolerance).then_some(last.1);
    }
    // First sample strictly after t; it exists and is not the first sample.
    let hi = trajectory.partition_point(|(ts, _)| *ts <= t);
    let (t0, p0) = trajectory[hi - 1];
    let (t1, p1) = trajectory[hi];
    if t1 - t0 > max_gap {
        // Across a gap only a sample within the tolerance serves.
        return if t - t0 <= end_tolerance {
            Some(p0)
        } else if t1 - t <= end_tolerance {
            Some(p1)
        } else {
            None
        };
    }
    let s = if t1 > t0 { (t - t0) / (t1 - t0) } else { 0.0 };
    Some(p0.interpolate(&p1, s))
}
