//! A dataset: an ordered list of frames (gray + depth + pose + intrinsics), images loaded lazily.

use std::path::{Path, PathBuf};

use crate::data::image_io;
use crate::keyframe::{DepthImage, GrayImage, Intrinsics, Pose};
use crate::{Error, Result};

/// The folder layouts this crate reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DatasetKind {
    /// TUM RGB-D: `associations.txt` (or `rgb.txt` + `depth.txt`), `groundtruth.txt`, image folders.
    Tum,
    /// 7-Scenes / ScanNet-style export: `frame-NNNNNN.{gray|color}.png`, `.depth.png`, `.pose.txt`.
    SevenScenes,
}

impl DatasetKind {
    /// The name the command line uses: `tum` or `7scenes`.
    pub fn name(&self) -> &'static str {
        match self {
            DatasetKind::Tum => "tum",
            DatasetKind::SevenScenes => "7scenes",
        }
    }

    /// Parses `tum`, `7scenes` (also `7-scenes`, `sevenscenes`, `scannet`).
    pub fn parse(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "tum" => Ok(DatasetKind::Tum),
            "7scenes" | "7-scenes" | "sevenscenes" | "scannet" => Ok(DatasetKind::SevenScenes),
            _ => Err(Error::invalid("dataset kind", format!("'{s}' is not one of: tum, 7scenes"))),
        }
    }
}

/// Published calibrations, given at 640x480 and scaled to the stored image size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CameraPreset {
    /// TUM freiburg1 (Kinect): 517.3, 516.5, 318.6, 255.3.
    TumFr1,
    /// TUM freiburg2: 520.9, 521.0, 325.1, 249.7.
    TumFr2,
    /// TUM freiburg3: 535.4, 539.2, 320.1, 247.6.
    TumFr3,
    /// Microsoft 7-Scenes: 585, 585, 320, 240.
    SevenScenes,
}

impl CameraPreset {
    /// The calibration at 640x480.
    pub fn intrinsics_640x480(&self) -> Intrinsics {
        let (fx, fy, cx, cy) = match self {
            CameraPreset::TumFr1 => (517.3, 516.5, 318.6, 255.3),
            CameraPreset::TumFr2 => (520.9, 521.0, 325.1, 249.7),
            CameraPreset::TumFr3 => (535.4, 539.2, 320.1, 247.6),
            CameraPreset::SevenScenes => (585.0, 585.0, 320.0, 240.0),
        };
        Intrinsics { fx, fy, cx, cy, width: 640, height: 480 }
    }

    /// Depth PNG scale of the dataset (metres = value / scale).
    pub fn depth_scale(&self) -> f64 {
        match self {
            CameraPreset::SevenScenes => 1000.0,
            _ => image_io::TUM_DEPTH_SCALE,
        }
    }

    /// Parses `fr1`, `fr2`, `fr3` (or `freiburg1`...), `7scenes`.
    pub fn parse(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "fr1" | "freiburg1" => Ok(CameraPreset::TumFr1),
            "fr2" | "freiburg2" => Ok(CameraPreset::TumFr2),
            "fr3" | "freiburg3" => Ok(CameraPreset::TumFr3),
            "7scenes" | "7-scenes" => Ok(CameraPreset::SevenScenes),
            _ => Err(Error::invalid("camera preset", format!("'{s}' is not one of: fr1, fr2, fr3, 7scenes"))),
        }
    }

    /// The TUM preset a folder name implies (`rgbd_dataset_freiburg1_rpy`, `tum_fr1_rpy`, ...).
    pub fn from_tum_folder_name(name: &str) -> Option<Self> {
        let n = name.to_ascii_lowercase();
        if n.contains("freiburg1") || n.contains("fr1") {
            Some(CameraPreset::TumFr1)
        } else if n.contains("freiburg2") || n.contains("fr2") {
            Some(CameraPreset::TumFr2)
        } else if n.contains("freiburg3") || n.contains("fr3") {
            Some(CameraPreset::TumFr3)
        } else {
            None
        }
    }
}

/// Where the intrinsics come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IntrinsicsSource {
    /// `camera.txt` if present; else a preset (TUM: from the folder name; 7-Scenes: its calibration).
    Auto,
    /// `camera.txt`, required.
    CameraFile,
    /// A published calibration, scaled to the image size.
    Preset(CameraPreset),
}

/// Options for opening a dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetOptions {
    pub intrinsics: IntrinsicsSource,
    /// Override of the depth scale (else `camera.txt`'s, else the layout's: TUM 5000, 7-Scenes 1000).
    pub depth_scale: Option<f64>,
    /// TUM: largest gray/depth timestamp difference when associating `rgb.txt` with `depth.txt` (s).
    pub max_time_difference: f64,
    /// TUM: largest gap between the two ground-truth samples a pose is interpolated between (s);
    /// frames in longer gaps, or outside the ground truth by more than `max_time_difference`, are left out.
    pub max_groundtruth_gap: f64,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        DatasetOptions { intrinsics: IntrinsicsSource::Auto, depth_scale: None, max_time_difference: 0.02, max_groundtruth_gap: 0.25 }
    }
}

/// One frame's files and pose (what a [`Dataset`] holds before loading images).
#[derive(Clone, Debug, PartialEq)]
pub struct FrameFiles {
    /// Seconds (TUM: the gray/rgb timestamp; 7-Scenes: frame number / 30).
    pub timestamp: f64,
    pub gray: PathBuf,
    pub depth: PathBuf,
    /// Camera-to-world `T_wc`.
    pub pose: Pose,
}

/// A loaded frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Position in the dataset.
    pub index: usize,
    pub timestamp: f64,
    pub gray: GrayImage,
    /// Sensor depth, metres, 0 = none.
    pub depth: DepthImage,
    /// Camera-to-world `T_wc`.
    pub pose: Pose,
    /// Intrinsics of `gray` and `depth` (same size).
    pub intrinsics: Intrinsics,
}

/// How to pick keyframes from a sequence.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum KeyframeSelection {
    /// Every frame.
    All,
    /// Frames 0, k, 2k, ...
    EveryKth(usize),
    /// The first frame, then each frame that moved more than `translation_m` metres or rotated more
    /// than `rotation_deg` degrees from the last keyframe taken.
    Motion { translation_m: f64, rotation_deg: f64 },
}

/// A dataset: frames in time order with poses and intrinsics; images are read by [`Dataset::frame`].
#[derive(Clone, Debug)]
pub struct Dataset {
    pub(crate) kind: DatasetKind,
    pub(crate) root: PathBuf,
    pub(crate) intrinsics: Intrinsics,
    pub(crate) depth_scale: f64,
    pub(crate) frames: Vec<FrameFiles>,
    pub(crate) frames_without_pose: usize,
}

impl Dataset {
    /// Builds a dataset from an explicit frame list (all images of one size, described by `intrinsics`).
    pub fn from_frames(kind: DatasetKind, root: &Path, intrinsics: Intrinsics, depth_scale: f64, frames: Vec<FrameFiles>) -> Result<Dataset> {
        intrinsics.validate()?;
        if !(depth_scale.is_finite() && depth_scale > 0.0) {
            return Err(Error::dataset(root, format!("depth scale must be > 0, got {depth_scale}")));
        }
        if frames.is_empty() {
            return Err(Error::dataset(root, "no frames"));
        }
        Ok(Dataset { kind, root: root.to_path_buf(), intrinsics, depth_scale, frames, frames_without_pose: 0 })
    }

    /// The layout.
    pub fn kind(&self) -> DatasetKind {
        self.kind
    }

    /// The folder it was read from.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The folder's name (e.g. `tum_fr1_rpy`).
    pub fn name(&self) -> String {
        self.root.canonicalize().unwrap_or_else(|_| self.root.clone()).file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
    }

    /// Intrinsics of the stored images.
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// Depth PNG scale (metres = value / scale).
    pub fn depth_scale(&self) -> f64 {
        self.depth_scale
    }

    /// Number of frames (with a pose).
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether there are no frames (never true for an opened dataset).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Image frames left out because no ground-truth pose covers them.
    pub fn frames_without_pose(&self) -> usize {
        self.frames_without_pose
    }

    /// Files, timestamp and pose of frame `i` (panics out of range).
    pub fn files(&self, i: usize) -> &FrameFiles {
        &self.frames[i]
    }

    /// Pose `T_wc` of frame `i` (panics out of range).
    pub fn pose(&self, i: usize) -> Pose {
        self.frames[i].pose
    }

    /// All poses, in order.
    pub fn poses(&self) -> Vec<Pose> {
        self.frames.iter().map(|f| f.pose).collect()
    }

    /// Timestamp of frame `i` (panics out of range).
    pub fn timestamp(&self, i: usize) -> f64 {
        self.frames[i].timestamp
    }

    /// Loads frame `i`: reads both images and checks their sizes against each other and the intrinsics.
    pub fn frame(&self, i: usize) -> Result<Frame> {
        let files = self.frames.get(i).ok_or_else(|| Error::invalid("frame index", format!("{i} is out of range (dataset has {} frames)", self.len())))?;
        let gray = image_io::load_gray(&files.gray)?;
        let depth = image_io::load_depth(&files.depth, self.depth_scale)?;
        let k = self.intrinsics;
        if gray.width != k.width || gray.height != k.height {
            return Err(Error::dataset(
                &files.gray,
                format!("inconsistent sizes: image is {}x{} but the intrinsics are for {}x{}", gray.width, gray.height, k.width, k.height),
            ));
        }
        if depth.width != gray.width || depth.height != gray.height {
            return Err(Error::dataset(
                &files.depth,
                format!("inconsistent sizes: depth image is {}x{} but its gray image is {}x{}", depth.width, depth.height, gray.width, gray.height),
            ));
        }
        Ok(Frame { index: i, timestamp: files.timestamp, gray, depth, pose: files.pose, intrinsics: k })
    }

    /// Indices of the keyframes `selection` picks, in order.
    pub fn select_keyframes(&self, selection: &KeyframeSelection) -> Result<Vec<usize>> {
        select_keyframes(&self.poses(), selection)
    }
}

/// Keyframe indices picked from a pose sequence (see [`KeyframeSelection`]).
pub fn select_keyframes(poses: &[Pose], selection: &KeyframeSelection) -> Result<Vec<usize>> {
    match *selection {
        KeyframeSelection::All => Ok((0..poses.len()).collect()),
        KeyframeSelection::EveryKth(k) => {
            if k == 0 {
                return Err(Error::invalid("keyframe selection", "every k-th frame needs k >= 1"));
            }
            Ok((0..poses.len()).step_by(k).collect())
        }
        KeyframeSelection::Motion { translation_m, rotation_deg } => {
            if !(translation_m >= 0.0 && rotation_deg >= 0.0) {
                return Err(Error::invalid("keyframe selection", format!("motion thresholds must be >= 0, got {translation_m} m, {rotation_deg} deg")));
            }
            let mut picked = Vec::new();
            let mut last: Option<Pose> = None;
            for (i, p) in poses.iter().enumerate() {
                let take = match &last {
                    None => true,
                    Some(l) => l.translation_distance(p) > translation_m || l.rotation_angle_deg(p) > rotation_deg,
                };
                if take {
                    picked.push(i);
                    last = Some(*p);
                }
            }
            Ok(picked)
        }
    }
}

/// Strips `#` comments and surrounding blanks; `None` for an empty line.
pub(crate) fn content_of(line: &str) -> Option<&str> {
    let s = match line.find('#') {
        Some(i) => &line[..i],
        None => line,
    }
    .trim();
    if s.is_empty() {
        None
    } else {
        Some(s)
    }
}

/// Parses whitespace- or comma-separated numbers of one line.
pub(crate) fn parse_numbers(s: &str) -> Option<Vec<f64>> {
    s.split(|c: char| c.is_whitespace() || c == ',').filter(|t| !t.is_empty()).map(|t| t.parse::<f64>().ok()).collect()
}

/// Reads a text file, naming it in the error.
pub(crate) fn read_text(path: &Path) -> Result<String> {
    if !path.is_file() {
        return Err(Error::dataset(path, "file not found"));
    }
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// Writes a `camera.txt` that [`read_camera_file`] reads, with a comment naming `producer`.
pub fn write_camera_file(path: &Path, k: &Intrinsics, depth_scale: f64, producer: &str) -> Result<()> {
    let text = format!(
        "# fx fy cx cy width height depth_scale ({producer})\n{:.6} {:.6} {:.6} {:.6} {} {} {}\n",
        k.fx, k.fy, k.cx, k.cy, k.width, k.height, depth_scale
    );
    std::fs::write(path, text).map_err(|e| Error::io(path, e))
}

/// A `camera.txt`: `fx fy cx cy width height [depth_scale]` (one line; `#` comments allowed).
pub fn read_camera_file(path: &Path) -> Result<(Intrinsics, Option<f64>)> {
    let text = read_text(path)?;
    for (n, line) in text.lines().enumerate() {
        let Some(s) = content_of(line) else { continue };
        let bad = || Error::dataset(path, format!("line {}: expected 'fx fy cx cy width height [depth_scale]', got '{}'", n + 1, line.trim()));
        let v = parse_numbers(s).ok_or_else(bad)?;
        if v.len() != 6 && v.len() != 7 {
            return Err(bad());
        }
        let size_ok = |x: f64| x >= 1.0 && x.fract() == 0.0 && x <= u32::MAX as f64;
        if !size_ok(v[4]) || !size_ok(v[5]) {
            return Err(bad());
        }
        let k = Intrinsics { fx: v[0], fy: v[1], cx: v[2], cy: v[3], width: v[4] as u32, height: v[5] as u32 };
        k.validate().map_err(|e| Error::dataset(path, format!("line {}: {e}", n + 1)))?;
        let scale = v.get(6).copied();
        if let Some(s) = scale {
            if !(s.is_finite() && s > 0.0) {
                return Err(Error::dataset(path, format!("line {}: depth scale must be > 0, got {s}", n + 1)));
            }
        }
        return Ok((k, scale));
    }
    Err(Error::dataset(path, "no 'fx fy cx cy width height [depth_scale]' line"))
}

/// Resolves intrinsics and depth scale for a dataset whose first gray image is `first_image`.
pub(crate) fn resolve_camera(
    root: &Path,
    options: &DatasetOptions,
    auto_preset: Option<CameraPreset>,
    layout_depth_scale: f64,
    first_image: &Path,
) -> Result<(Intrinsics, f64)> {
    let camera_file = root.join("camera.txt");
    let (w, h) = image_io::image_size(first_image)?;
    let from_file = match options.intrinsics {
        IntrinsicsSource::CameraFile => true,
        IntrinsicsSource::Auto => camera_file.is_file() || auto_preset.is_none(),
        IntrinsicsSource::Preset(_) => false,
    };
    if let Some(s) = options.depth_scale {
        if !(s.is_finite() && s > 0.0) {
            return Err(Error::invalid("depth scale", format!("must be finite and > 0, got {s}")));
        }
    }
    let (k, scale) = if from_file {
        if !camera_file.is_file() && options.intrinsics == IntrinsicsSource::Auto {
            return Err(Error::dataset(&camera_file, "file not found, and no camera preset applies to this folder: pass one (fr1, fr2, fr3, 7scenes)"));
        }
        let (k, scale) = read_camera_file(&camera_file)?;
        if k.width != w || k.height != h {
            return Err(Error::dataset(
                first_image,
                format!("inconsistent sizes: image is {w}x{h} but {} is for {}x{}", camera_file.display(), k.width, k.height),
            ));
        }
        (k, scale.unwrap_or(layout_depth_scale))
    } else {
        let preset = match options.intrinsics {
            IntrinsicsSource::Preset(p) => p,
            _ => auto_preset.expect("auto preset checked above"),
        };
        // Presets are 4:3; other shapes would need a crop we cannot guess.
        if w as u64 * 3 != h as u64 * 4 {
            return Err(Error::dataset(first_image, format!("inconsistent sizes: image is {w}x{h}, not 4:3 like the {preset:?} calibration (640x480)")));
        }
        (preset.intrinsics_640x480().scaled_to(w, h)?, preset.depth_scale())
    };
    Ok((k, options.depth_scale.unwrap_or(scale)))
}
