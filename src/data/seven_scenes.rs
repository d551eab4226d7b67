//! 7-Scenes / ScanNet-style layout: per frame `frame-NNNNNN.gray.png` (or `.color.png`, converted to
//! luma), `frame-NNNNNN.depth.png` (16-bit; 0 and 65535 = no measurement) and `frame-NNNNNN.pose.txt`
//! (4x4 camera-to-world, row-major, metres); intrinsics from `camera.txt`, else the published
//! 7-Scenes calibration scaled to the image size.

use std::path::Path;

use crate::data::dataset::{content_of, parse_numbers, read_text, resolve_camera, CameraPreset, Dataset, DatasetKind, DatasetOptions, FrameFiles};
use crate::keyframe::Pose;
use crate::{Error, Result};

/// Frame rate used for timestamps (the layout stores none): Kinect v1, 30 Hz.
pub const FRAME_RATE_HZ: f64 = 30.0;

/// Opens a 7-Scenes-layout folder (one sequence, e.g. `redkitchen/seq-01`).
pub fn open(root: &Path, options: &DatasetOptions) -> Result<Dataset> {
    if !root.is_dir() {
        return Err(Error::dataset(root, "dataset folder not found"));
    }
    let entries = std::fs::read_dir(root).map_err(|e| Error::io(root, e))?;
    // (frame number, image file name); gray wins over color when both exist.
    let mut numbered: Vec<(u64, String, bool)> = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(root, e))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix("frame-") else {
            continue;
        };
        let (number, is_gray) = if let Some(n) = rest.strip_suffix(".gray.png") {
            (n, true)
        } else if let Some(n) = rest.strip_suffix(".color.png") {
            (n, false)
        } else {
            continue;
        };
        let Ok(number) = number.parse::<u64>() else {
            continue;
        };
        numbered.push((number, name, is_gray));
    }
    // Gray first within a number so that dedup keeps it.
    numbered.sort_by(|a, b| a.0.cmp(&b.0).then(b.2.cmp(&a.2)));
    numbered.dedup_by_key(|e| e.0);
    if numbered.is_empty() {
        return Err(Error::dataset(root, "no frame-NNNNNN.gray.png or frame-NNNNNN.color.png images"));
    }

    let mut frames = Vec::with_capacity(numbered.len());
    let mut without_pose = 0;
    for (number, image_name, _) in &numbered {
        let stem = &image_name[..image_name.find('.').expect("name has a dot")];
        let depth = root.join(format!("{stem}.depth.png"));
        let pose_path = root.join(format!("{stem}.pose.txt"));
        if !depth.is_file() {
            return Err(Error::dataset(depth, "depth image not found"));
        }
        match read_pose_file(&pose_path)? {
            Some(pose) => frames.push(FrameFiles { timestamp: *number as f64 / FRAME_RATE_HZ, gray: root.join(image_name), depth, pose }),
            // ScanNet writes -inf poses where its tracking failed: leave those frames out.
            None => without_pose += 1,
        }
    }
    if frames.is_empty() {
        return Err(Error::dataset(root, "no frame has a finite pose"));
    }
    let (intrinsics, depth_scale) = resolve_camera(root, options, Some(CameraPreset::SevenScenes), 1000.0, &frames[0].gray)?;
    let mut ds = Dataset::from_frames(DatasetKind::SevenScenes, root, intrinsics, depth_scale, frames)?;
    ds.frames_without_pose = without_pose;
    Ok(ds)
}

/// Reads a 4x4 row-major pose file. `Ok(None)` when it holds non-finite values (ScanNet's marker of a
/// lost frame); an error when it is malformed or not rigid.
pub fn read_pose_file(path: &Path) -> Result<Option<Pose>> {
    let text = read_text(path)?;
    let mut values = Vec::with_capacity(16);
    let mut rows = 0;
    for (n, line) in text.lines().enumerate() {
        let Some(s) = content_of(line) else { continue };
        let v = parse_numbers(s).ok_or_else(|| Error::dataset(path, format!("line {}: not a row of numbers: '{}'", n + 1, line.trim())))?;
        if v.len() != 4 {
            return Err(Error::dataset(path, format!("line {}: expected 4 values of a 4x4 matrix row, got {}: '{}'", n + 1, v.len(), line.trim())));
        }
        rows += 1;
        if rows > 4 {
            return Err(Error::dataset(path, format!("line {}: more than 4 matrix rows", n + 1)));
        }
        values.extend(v);
    }
    if rows != 4 {
        return Err(Error::dataset(path, format!("expected a 4x4 matrix, got {rows} rows")));
    }
    if values.iter().any(|v| !v.is_finite()) {
        return Ok(None);
    }
    let arr: [f64; 16] = values.try_into().expect("16 values");
    Pose::from_row_major(&arr).map(Some).map_err(|e| Error::dataset(path, e.to_string()))
}

/// Writes `pose` as [`read_pose_file`] reads it: 4 rows of 4 values, row-major, 9 decimals.
pub fn write_pose_file(path: &Path, pose: &Pose) -> Result<()> {
    let m = pose.to_row_major();
    let mut text = String::new();
    for r in 0..4 {
        let row: Vec<String> = (0..4).map(|c| format!("{:.9}", m[4 * r + c])).collect();
        text.push_str(&row.join(" "));
        text.push('\n');
    }
    std::fs::write(path, text).map_err(|e| Error::io(path, e))
}
