//! Offline keyframes from a SLAM system (README.md, "Keyframes from any SLAM system"): three CSV
//! files in a folder, read by column name, so that both layouts below load with one reader.
//!
//! - **codemapping keyframe format v1** (write this from any SLAM system):
//!   - `keyframes.csv`: `kf_id,timestamp,fx,fy,cx,cy,width,height,T_wc_00,...,T_wc_33` (intrinsics
//!     in the SLAM's own pixel frame of `width x height`; `T_wc` camera-to-world, row-major);
//!   - `observations.csv`: `kf_id,u,v,landmark_id,depth_z,reprojection_error_px`;
//!   - `covisibility.csv`: `kf_id,covis_kf_id,weight` (shared landmarks).
//! - **the ORB-SLAM3 dump** of ../shared/data/tum_fr1_rpy_orbslam3 (`map_id`, `mp_id`,
//!   `depth_cam`, `mean_reproj_err` and extra columns; no image size: the pixel scale to the images
//!   comes from the intrinsics, see [`keyframes_on_dataset`]).
//!
//! Images are matched by timestamp to a dataset's frames (within 1 ms). Pixels map between the
//! SLAM's frame and the images by `u' = (u + 0.5) s - 0.5` (pixel centres at integers).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::data::dataset::read_text;
use crate::data::Dataset;
use crate::keyframe::{Intrinsics, Keyframe, Observation, Pose};
use crate::{Error, Result};

/// Largest timestamp difference (s) between a keyframe and the dataset image it is matched to.
pub const TIMESTAMP_TOLERANCE_S: f64 = 1e-3;

/// One keyframe as the SLAM system wrote it (its pixel frame).
#[derive(Clone, Debug, PartialEq)]
pub struct SlamKeyframe {
    pub id: u64,
    pub timestamp: f64,
    /// fx, fy, cx, cy in the SLAM's pixel frame.
    pub intrinsics: [f64; 4],
    /// The SLAM's image size, when the file says it.
    pub size: Option<(u32, u32)>,
    pub pose: Pose,
    pub observations: Vec<Observation>,
    /// (other keyframe id, shared landmarks), most first.
    pub covisibility: Vec<(u64, u32)>,
}

/// A folder of SLAM keyframes.
#[derive(Clone, Debug)]
pub struct SlamDump {
    pub dir: PathBuf,
    /// `"codemapping"` or `"orbslam3"`.
    pub format: &'static str,
    /// In time order.
    pub keyframes: Vec<SlamKeyframe>,
}

/// A CSV file's header and rows, looked up by column name.
struct Csv {
    path: PathBuf,
    columns: HashMap<String, usize>,
    rows: Vec<(usize, Vec<String>)>,
}

impl Csv {
    fn read(path: &Path) -> Result<Csv> {
        let text = read_text(path)?;
        let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
        let (_, header) = lines.next().ok_or_else(|| Error::dataset(path, "is empty (expected a header line)"))?;
        let columns = header.split(',').enumerate().map(|(i, c)| (c.trim().to_string(), i)).collect::<HashMap<_, _>>();
        let width = columns.len();
        let mut rows = Vec::new();
        for (n, line) in lines {
            let cells: Vec<String> = line.split(',').map(|c| c.trim().to_string()).collect();
            if cells.len() != width {
                return Err(Error::dataset(path, format!("line {}: {} fields, the header has {width}", n + 1, cells.len())));
            }
            rows.push((n + 1, cells));
        }
        Ok(Csv { path: path.to_path_buf(), columns, rows })
    }

    /// Index of the first present column among `names`.
    fn column(&self, names: &[&str]) -> Result<usize> {
        names.iter().find_map(|n| self.columns.get(*n).copied()).ok_or_else(|| Error::dataset(&self.path, format!("no column {}", names.join(" or "))))
    }

    fn has(&self, name: &str) -> bool {
        self.columns.contains_key(name)
    }

    fn value<T: std::str::FromStr>(&self, line: usize, row: &[String], column: usize, name: &str) -> Result<T> {
        row[column].parse().map_err(|_| Error::dataset(&self.path, format!("line {line}: {name} '{}' is not a valid number", row[column])))
    }
}

/// Reads a folder in either layout (see the module docs); errors name the file and line.
pub fn read_slam_dump(dir: &Path) -> Result<SlamDump> {
    if !dir.is_dir() {
        return Err(Error::dataset(dir, "is not a folder (expected keyframes.csv, observations.csv, covisibility.csv)"));
    }
    let kfs = Csv::read(&dir.join("keyframes.csv"))?;
    let obs = Csv::read(&dir.join("observations.csv"))?;
    let cov = Csv::read(&dir.join("covisibility.csv"))?;
    let format = if obs.has("mp_id") { "orbslam3" } else { "codemapping" };

    let c_id = kfs.column(&["kf_id"])?;
    let c_t = kfs.column(&["timestamp"])?;
    let c_k = [kfs.column(&["fx"])?, kfs.column(&["fy"])?, kfs.column(&["cx"])?, kfs.column(&["cy"])?];
    let c_size = match (kfs.columns.get("width"), kfs.columns.get("height")) {
        (Some(&w), Some(&h)) => Some((w, h)),
        _ => None,
    };
    let c_pose: Vec<usize> = (0..16).map(|i| kfs.column(&[&format!("T_wc_{}{}", i / 4, i % 4)])).collect::<Result<_>>()?;
    let mut keyframes = Vec::with_capacity(kfs.rows.len());
    let mut index: HashMap<u64, usize> = HashMap::new();
    for (line, row) in &kfs.rows {
        let id: u64 = kfs.value(*line, row, c_id, "kf_id")?;
        let timestamp: f64 = kfs.value(*line, row, c_t, "timestamp")?;
        let k: Vec<f64> = c_k.iter().zip(["fx", "fy", "cx", "cy"]).map(|(&c, n)| kfs.value(*line, row, c, n)).collect::<Result<_>>()?;
        let size = match c_size {
            Some((cw, ch)) => Some((kfs.value(*line, row, cw, "width")?, kfs.value(*line, row, ch, "height")?)),
            None => None,
        };
        let m: Vec<f64> = c_pose.iter().map(|&c| kfs.value(*line, row, c, "T_wc")).collect::<Result<_>>()?;
        let pose =
            Pose::from_row_major(&m.try_into().expect("16 values")).map_err(|e| Error::dataset(&kfs.path, format!("line {line}: keyframe {id}: {e}")))?;
        if !(timestamp.is_finite() && k.iter().all(|v| v.is_finite()) && k[0] > 0.0 && k[1] > 0.0) {
            return Err(Error::dataset(&kfs.path, format!("line {line}: keyframe {id}: timestamp and intrinsics must be finite, fx, fy > 0")));
        }
        if index.insert(id, keyframes.len()).is_some() {
            return Err(Error::dataset(&kfs.path, format!("line {line}: keyframe {id} is listed twice")));
        }
        keyframes.push(SlamKeyframe { id, timestamp, intrinsics: [k[0], k[1], k[2], k[3]], size, pose, observations: Vec::new(), covisibility: Vec::new() });
    }

    let (o_id, o_u, o_v) = (obs.column(&["kf_id"])?, obs.column(&["u"])?, obs.column(&["v"])?);
    let o_l = obs.column(&["landmark_id", "mp_id"])?;
    let o_d = obs.column(&["depth_z", "depth_cam"])?;
    let o_e = obs.column(&["reprojection_error_px", "mean_reproj_err"])?;
    for (line, row) in &obs.rows {
        let id: u64 = obs.value(*line, row, o_id, "kf_id")?;
        let &k = index.get(&id).ok_or_else(|| Error::dataset(&obs.path, format!("line {line}: keyframe {id} is not in keyframes.csv")))?;
        let o = Observation {
            u: obs.value(*line, row, o_u, "u")?,
            v: obs.value(*line, row, o_v, "v")?,
            landmark_id: obs.value(*line, row, o_l, "landmark id")?,
            depth_z: obs.value(*line, row, o_d, "depth")?,
            reprojection_error_px: obs.value(*line, row, o_e, "reprojection error")?,
        };
        if !(o.u.is_finite()
            && o.v.is_finite()
            && o.depth_z.is_finite()
            && o.depth_z > 0.0
            && o.reprojection_error_px.is_finite()
            && o.reprojection_error_px >= 0.0)
        {
            return Err(Error::dataset(&obs.path, format!("line {line}: pixel, depth (> 0) and error (>= 0) must be finite: {o:?}")));
        }
        keyframes[k].observations.push(o);
    }

    let (c_a, c_b, c_w) = (cov.column(&["kf_id"])?, cov.column(&["covis_kf_id"])?, cov.column(&["weight"])?);
    for (line, row) in &cov.rows {
        let a: u64 = cov.value(*line, row, c_a, "kf_id")?;
        let b: u64 = cov.value(*line, row, c_b, "covis_kf_id")?;
        let w: u32 = cov.value(*line, row, c_w, "weight")?;
        let &k = index.get(&a).ok_or_else(|| Error::dataset(&cov.path, format!("line {line}: keyframe {a} is not in keyframes.csv")))?;
        if a == b {
            return Err(Error::dataset(&cov.path, format!("line {line}: keyframe {a} is covisible with itself")));
        }
        keyframes[k].covisibility.push((b, w));
    }
    for kf in &mut keyframes {
        kf.covisibility.sort_by(|x, y| y.1.cmp(&x.1).then(x.0.cmp(&y.0)));
    }
    keyframes.sort_by(|a, b| a.timestamp.total_cmp(&b.timestamp).then(a.id.cmp(&b.id)));
    Ok(SlamDump { dir: dir.to_path_buf(), format, keyframes })
}

/// Keyframes on the dataset's images: each SLAM keyframe gets the frame whose timestamp is within
/// [`TIMESTAMP_TOLERANCE_S`], that frame's gray image and intrinsics, the SLAM's own pose, and its
/// observations mapped into the image by the pixel scale `s` (image size / SLAM image size; the SLAM
/// size is the dump's, or the integer size the ratio `image fx / SLAM fx` implies; x and y scales must
/// agree within 1%, and the focal lengths within 5%). Covisibility
/// keeps only keyframes that were matched. Returns `(keyframe, frame index)` in time order;
/// keyframes without a matching image are an error naming them.
pub fn keyframes_on_dataset(dump: &SlamDump, dataset: &Dataset) -> Result<Vec<(Keyframe, usize)>> {
    let image_k = dataset.intrinsics();
    let mut by_time: Vec<(f64, usize)> = (0..dataset.len()).map(|i| (dataset.timestamp(i), i)).collect();
    by_time.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut matched = Vec::new();
    let mut missing = Vec::new();
    for kf in &dump.keyframes {
        let pos = by_time.partition_point(|(t, _)| *t < kf.timestamp);
        let near = [pos.checked_sub(1), Some(pos)]
            .into_iter()
            .flatten()
            .filter_map(|p| by_time.get(p))
            .min_by(|a, b| (a.0 - kf.timestamp).abs().total_cmp(&(b.0 - kf.timestamp).abs()));
        match near {
            Some(&(t, i)) if (t - kf.timestamp).abs() <= TIMESTAMP_TOLERANCE_S => matched.push((kf, i)),
            _ => missing.push(kf.id),
        }
    }
    if !missing.is_empty() {
        return Err(Error::dataset(
            &dump.dir,
            format!(
                "{} keyframes have no image in {} within {} ms (ids {:?})",
                missing.len(),
                dataset.root().display(),
                TIMESTAMP_TOLERANCE_S * 1e3,
                &missing[..missing.len().min(8)]
            ),
        ));
    }
    let present: std::collections::HashSet<u64> = matched.iter().map(|(k, _)| k.id).collect();
    matched
        .into_iter()
        .map(|(kf, frame)| {
            let s = pixel_scale(kf, &image_k).map_err(|p| Error::dataset(&dump.dir, format!("keyframe {}: {p}", kf.id)))?;
            let observations = kf
                .observations
                .iter()
                .map(|o| Observation { u: (o.u + 0.5) * s as f32 - 0.5, v: (o.v + 0.5) * s as f32 - 0.5, ..*o })
                .filter(|o| image_k.contains(o.u as f64, o.v as f64))
                .collect();
            let keyframe = Keyframe {
                id: kf.id,
                timestamp: kf.timestamp,
                intrinsics: image_k,
                pose: kf.pose,
                gray: dataset.frame(frame)?.gray,
                observations,
                covisibility: kf.covisibility.iter().copied().filter(|(id, _)| present.contains(id)).collect(),
            };
            keyframe.validate()?;
            Ok((keyframe, frame))
        })
        .collect()
}

/// The SLAM-to-image pixel scale of a keyframe.
fn pixel_scale(kf: &SlamKeyframe, image: &Intrinsics) -> std::result::Result<f64, String> {
    let [fx, fy, _, _] = kf.intrinsics;
    // The SLAM's image size: given, or the integer size the focal-length ratio implies (so that a
    // 640x480 SLAM on 320x240 images scales by exactly 1/2).
    let (w, h) = kf.size.unwrap_or_else(|| ((image.width as f64 * fx / image.fx).round() as u32, (image.height as f64 * fy / image.fy).round() as u32));
    if w == 0 || h == 0 {
        return Err(format!("SLAM image size {w}x{h} is empty"));
    }
    let (s, sy) = (image.width as f64 / w as f64, image.height as f64 / h as f64);
    if ((s - sy) / s).abs() > 0.01 || !(s > 0.0) {
        return Err(format!("pixel scales {s:.4} (x) and {sy:.4} (y) to the images differ: are the intrinsics of the same camera?"));
    }
    if ((image.fx / fx - s) / s).abs() > 0.05 {
        return Err(format!("SLAM fx {fx} scaled by {s:.4} is {:.1}, the images' is {:.1}", fx * s, image.fx));
    }
    Ok(s)
}
