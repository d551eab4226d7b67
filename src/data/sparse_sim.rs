//! Simulated sparse SLAM: what ORB-SLAM3 would hand over, made from a dataset's depth and poses
//! (DESIGN.md, "Training data"; paper Sec. IV-B).
//!
//! Per frame: FAST-9 corners (3x3 non-maximum suppression), the `max_points` strongest among those with
//! a valid sensor depth; each corner's point is the sensor depth back-projected. Noise (`paper` mode):
//! sample `r ~ exponnorm(K=4.31, loc=0.44, scale=0.20)` px, pick a virtual keyframe centre, move the 3D
//! point along the line to that centre until its projection in the reference frame is exactly `r`
//! pixels from the corner (closed form, below); the moved point's depth is the observation's depth and
//! `r` its reprojection error. `none` mode: the sensor depth at the corner (as ORB-SLAM3's RGB-D mode
//! creates its points) and reprojection error 0 for matched points.
//!
//! Choices made here (documented so that the training and evaluation sides agree):
//! - Samples `r <= 0` (0.1 % of exponnorm's mass) are redrawn: a reprojection error is a distance.
//! - Virtual keyframe: one per frame; a frame of the sequence whose centre is 0.5-2 m away, chosen
//!   uniformly, when one exists; else a synthetic centre at a uniform [0.5, 2] m distance in a uniformly
//!   random direction in the reference camera's image plane. The direction of the move (towards or away
//!   from the virtual centre) is a fair coin per point, falling back to the other where the first is
//!   geometrically impossible. With a real virtual frame, a point whose moved depth would leave
//!   [depth/2, 2 depth] in both directions (the virtual centre lies almost on its viewing ray: a SLAM
//!   system would never triangulate it from there) takes a per-point synthetic centre instead.
//! - Each observation gets its own noise draw (the paper perturbs per frame, not per landmark).
//! - Landmark association uses the noise-free surface points: a landmark is projected into a later
//!   keyframe and matched to the nearest corner within `association_radius_px` whose sensor depth agrees
//!   within `association_depth_tolerance` (relative), one to one. Points that end up in one keyframe only
//!   carry `unmatched_error_px` (10 px, the paper's rule), in both noise modes.
//! - `r` is in pixels of the image the simulation runs on (evaluation: 256x192).

use std::collections::HashMap;

use glam::{DVec2, DVec3};

use crate::data::corners::{detect_fast, DEFAULT_FAST_THRESHOLD};
use crate::data::dataset::Frame;
use crate::data::rng::Rng;
use crate::keyframe::{Intrinsics, Keyframe, Observation, Pose};
use crate::{Error, Result};

/// scipy `exponnorm` shape K of the paper's reprojection-error fit.
pub const EXPONNORM_K: f64 = 4.31;
/// scipy `exponnorm` loc (px).
pub const EXPONNORM_LOC: f64 = 0.44;
/// scipy `exponnorm` scale (px).
pub const EXPONNORM_SCALE: f64 = 0.20;
/// Reprojection error of points no other keyframe matched (paper; DESIGN.md).
pub const UNMATCHED_ERROR_PX: f32 = 10.0;

/// Which sparse-point protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NoiseMode {
    /// The paper's reprojection-noise rule (the default).
    Paper,
    /// Sensor depth at the corners.
    None,
}

impl NoiseMode {
    /// `paper` or `none` (the JSON and command-line names).
    pub fn name(&self) -> &'static str {
        match self {
            NoiseMode::Paper => "paper",
            NoiseMode::None => "none",
        }
    }

    /// Parses `paper` or `none`.
    pub fn parse(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "paper" => Ok(NoiseMode::Paper),
            "none" => Ok(NoiseMode::None),
            _ => Err(Error::invalid("noise mode", format!("'{s}' is not one of: paper, none"))),
        }
    }
}

/// Simulator settings.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    /// Corners kept per frame (the strongest with valid depth).
    pub max_points: usize,
    /// FAST threshold in gray units.
    pub fast_threshold: f32,
    pub noise: NoiseMode,
    pub seed: u64,
    /// Virtual keyframe distance range (m).
    pub virtual_min_distance_m: f64,
    pub virtual_max_distance_m: f64,
    /// Landmark association: pixel radius, relative depth tolerance, and how many previous keyframes
    /// (in the given order) are searched (0 = all).
    pub association_radius_px: f64,
    pub association_depth_tolerance: f64,
    pub association_window: usize,
    /// Error given to points seen in one keyframe only.
    pub unmatched_error_px: f32,
    /// Share of points made gross outliers (`--noise paper` only): their reprojection error is drawn
    /// uniformly from [`OUTLIER_ERROR_PX`] instead of the paper's distribution, and the point moves
    /// along the line to the virtual keyframe by that much, as real SLAM outliers do. 0: none (the
    /// default; the random stream is then what it was without outliers).
    pub outlier_fraction: f64,
}

/// The range (px) of an outlier's reprojection error ([`SimConfig::outlier_fraction`]); the paper's
/// distribution puts under 2% of points above its lower end.
pub const OUTLIER_ERROR_PX: (f64, f64) = (4.0, 20.0);

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            max_points: 1000,
            fast_threshold: DEFAULT_FAST_THRESHOLD,
            noise: NoiseMode::Paper,
            seed: 0,
            virtual_min_distance_m: 0.5,
            virtual_max_distance_m: 2.0,
            association_radius_px: 2.0,
            association_depth_tolerance: 0.05,
            association_window: 30,
            unmatched_error_px: UNMATCHED_ERROR_PX,
            outlier_fraction: 0.0,
        }
    }
}

impl SimConfig {
    fn validate(&self) -> Result<()> {
        let ok = self.virtual_min_distance_m > 0.0
            && self.virtual_max_distance_m >= self.virtual_min_distance_m
            && self.virtual_max_distance_m.is_finite()
            && self.association_radius_px >= 0.0
            && self.association_depth_tolerance >= 0.0
            && self.unmatched_error_px.is_finite()
            && self.unmatched_error_px >= 0.0
            && self.fast_threshold.is_finite()
            && (0.0..=1.0).contains(&self.outlier_fraction);
        if !ok {
            return Err(Error::invalid("simulator settings", format!("{self:?}")));
        }
        Ok(())
    }
}

/// One simulated sparse point of a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimulatedPoint {
    /// Corner pixel (integer coordinates).
    pub u: f32,
    pub v: f32,
    /// FAST score of the corner.
    pub score: f32,
    /// Sensor depth at the corner (m).
    pub sensor_depth: f32,
    /// Depth handed to the mapper (m): moved point's depth (`paper`) or `sensor_depth` (`none`).
    pub depth: f32,
    /// Distance between the moved point's projection and the corner (px); 0 in `none` mode.
    pub error_px: f32,
}

/// What was simulated for one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameSimulation {
    pub points: Vec<SimulatedPoint>,
    /// Virtual keyframe centre, world coordinates (`None` in `none` mode).
    pub virtual_centre_world: Option<DVec3>,
    /// The dataset frame used as virtual keyframe, if a real one was.
    pub virtual_frame: Option<usize>,
    /// Points that needed a per-point synthetic centre (see the module notes).
    pub synthetic_fallbacks: usize,
}

impl FrameSimulation {
    /// The points as a SLAM system hands them over: depth, reprojection error, and the point's
    /// index as its landmark id.
    pub fn observations(&self) -> Vec<Observation> {
        self.points
            .iter()
            .enumerate()
            .map(|(i, p)| Observation { u: p.u, v: p.v, depth_z: p.depth, reprojection_error_px: p.error_px, landmark_id: i as u64 })
            .collect()
    }
}

/// One draw of scipy's `exponnorm(K, loc, scale)` (may be negative).
pub fn sample_exponnorm(rng: &mut Rng) -> f64 {
    rng.exponnorm(EXPONNORM_K, EXPONNORM_LOC, EXPONNORM_SCALE)
}

/// A reprojection error in px: an `exponnorm` draw, redrawn while `<= 0`.
pub fn sample_reprojection_error(rng: &mut Rng) -> f64 {
    loop {
        let r = sample_exponnorm(rng);
        if r > 0.0 {
            return r;
        }
    }
}

/// Moves camera-frame point `x` along the line to `centre` (camera frame) until its projection is
/// exactly `r` px from its original projection. `towards` picks the direction (towards the centre, so
/// nearer it, or away); `None` where that direction cannot reach `r` in front of both cameras.
///
/// With `X(t) = x + t (centre - x)` the projection moves on a line:
/// `pi(X(t)) - pi(x) = t g / (x.z + t D.z)`, `D = centre - x`,
/// `g = (fx (D.x x.z - x.x D.z), fy (D.y x.z - x.y D.z)) / x.z`, so `|.| = r` solves in closed form:
/// `t = r x.z / (|g| - r D.z)` (towards, needs `0 < t < 1`) or `t = -r x.z / (|g| + r D.z)` (away).
pub fn perturb_along_line(k: &Intrinsics, x: DVec3, centre: DVec3, r: f64, towards: bool) -> Option<DVec3> {
    if !(x.z > 0.0 && r >= 0.0 && x.is_finite() && centre.is_finite()) {
        return None;
    }
    let d = centre - x;
    let g = DVec2::new(k.fx * (d.x * x.z - x.x * d.z), k.fy * (d.y * x.z - x.y * d.z)) / x.z;
    let gn = g.length();
    let t = if towards {
        let den = gn - r * d.z;
        if den <= 0.0 {
            return None;
        }
        let t = r * x.z / den;
        if t >= 1.0 {
            return None;
        }
        t
    } else {
        let den = gn + r * d.z;
        if den <= 0.0 {
            return None;
        }
        -r * x.z / den
    };
    let moved = x + t * d;
    (moved.z > 0.0 && moved.is_finite()).then_some(moved)
}

/// A synthetic virtual centre in the reference camera frame: distance uniform in `[min, max]` m, direction
/// uniform in the image plane (z = 0).
fn synthetic_centre(rng: &mut Rng, min: f64, max: f64) -> DVec3 {
    let dist = rng.uniform_range(min, max);
    let angle = rng.uniform_range(0.0, std::f64::consts::TAU);
    DVec3::new(dist * angle.cos(), dist * angle.sin(), 0.0)
}

/// Picks the virtual keyframe for a reference pose: a uniformly chosen frame whose camera centre
/// (`centres`, world) is within `[min, max]` m, else a synthetic centre. Returns the centre in world
/// coordinates and the frame index when a real frame was used.
pub fn choose_virtual_centre(reference: &Pose, centres: &[DVec3], min: f64, max: f64, rng: &mut Rng) -> (DVec3, Option<usize>) {
    let here = reference.translation();
    let candidates: Vec<usize> = centres
        .iter()
        .enumerate()
        .filter(|(_, c)| {
            let d = (**c - here).length();
            d >= min && d <= max
        })
        .map(|(i, _)| i)
        .collect();
    if candidates.is_empty() {
        let c = synthetic_centre(rng, min, max);
        (reference.transform_point(c), None)
    } else {
        let i = candidates[rng.below(candidates.len() as u64) as usize];
        (centres[i], Some(i))
    }
}

/// Images and intrinsics of one size, valid values.
fn check_frame(frame: &Frame) -> Result<()> {
    frame.intrinsics.validate()?;
    frame.gray.validate()?;
    frame.depth.validate()?;
    let k = frame.intrinsics;
    let sizes = [(frame.gray.width, frame.gray.height), (frame.depth.width, frame.depth.height)];
    if sizes.iter().any(|s| *s != (k.width, k.height)) {
        return Err(Error::invalid(
            format!("frame {}", frame.index),
            format!("inconsistent sizes: gray {}x{}, depth {}x{}, intrinsics {}x{}", sizes[0].0, sizes[0].1, sizes[1].0, sizes[1].1, k.width, k.height),
        ));
    }
    Ok(())
}

/// The corners a frame's simulation starts from: FAST-9 after non-maximum suppression, with valid sensor
/// depth, the `max_points` strongest, as `(x, y, score, sensor depth)`.
pub fn select_corners(frame: &Frame, config: &SimConfig) -> Result<Vec<(u32, u32, f32, f32)>> {
    check_frame(frame)?;
    Ok(detect_fast(&frame.gray, config.fast_threshold)
        .into_iter()
        .filter_map(|c| {
            let d = frame.depth.get(c.x, c.y);
            (d > 0.0 && d.is_finite()).then_some((c.x, c.y, c.score, d))
        })
        .take(config.max_points)
        .collect())
}

/// Simulates one frame's sparse points. `centres` are the world camera centres of the sequence's frames
/// (virtual keyframe candidates; may be empty). Reproducible: the random stream depends on
/// `config.seed` and `frame.index` only.
pub fn simulate_frame(frame: &Frame, centres: &[DVec3], config: &SimConfig) -> Result<FrameSimulation> {
    config.validate()?;
    let corners = select_corners(frame, config)?;
    let mut rng = Rng::for_stream(config.seed, frame.index as u64);
    let k = frame.intrinsics;
    if config.noise == NoiseMode::None {
        let points =
            corners.iter().map(|&(x, y, score, d)| SimulatedPoint { u: x as f32, v: y as f32, score, sensor_depth: d, depth: d, error_px: 0.0 }).collect();
        return Ok(FrameSimulation { points, virtual_centre_world: None, virtual_frame: None, synthetic_fallbacks: 0 });
    }

    let (min, max) = (config.virtual_min_distance_m, config.virtual_max_distance_m);
    let (centre_world, virtual_frame) = choose_virtual_centre(&frame.pose, centres, min, max, &mut rng);
    let centre_cam = frame.pose.inverse().transform_point(centre_world);
    let mut points = Vec::with_capacity(corners.len());
    let mut fallbacks = 0;
    for &(x, y, score, d) in &corners {
        let outlier = config.outlier_fraction > 0.0 && rng.uniform() < config.outlier_fraction;
        let r = if outlier { rng.uniform_range(OUTLIER_ERROR_PX.0, OUTLIER_ERROR_PX.1) } else { sample_reprojection_error(&mut rng) };
        let towards = rng.coin();
        let p = k.backproject(x as f64, y as f64, d as f64);
        let try_centre = |c: DVec3, bounded: bool| {
            let ok = |m: &DVec3| !bounded || (m.z >= p.z * 0.5 && m.z <= p.z * 2.0);
            perturb_along_line(&k, p, c, r, towards).filter(ok).or_else(|| perturb_along_line(&k, p, c, r, !towards).filter(ok))
        };
        let moved = match try_centre(centre_cam, virtual_frame.is_some()) {
            Some(m) => Some(m),
            None => {
                fallbacks += 1;
                let c = synthetic_centre(&mut rng, min, max);
                try_centre(c, false)
            }
        };
        // An image-plane centre always allows the move towards it; `None` only for degenerate input.
        let Some(moved) = moved else { continue };
        points.push(SimulatedPoint { u: x as f32, v: y as f32, score, sensor_depth: d, depth: moved.z as f32, error_px: r as f32 });
    }
    Ok(FrameSimulation { points, virtual_centre_world: Some(centre_world), virtual_frame, synthetic_fallbacks: fallbacks })
}

/// Simulates keyframes as a sparse SLAM system would hand them over: points per frame (see
/// [`simulate_frame`]), landmark ids shared where the same surface point is seen, error
/// `unmatched_error_px` for points seen once, covisibility (shared landmark counts, most first).
/// Keyframe ids are the frames' dataset indices.
pub fn simulate_keyframes(frames: &[Frame], centres: &[DVec3], config: &SimConfig) -> Result<Vec<Keyframe>> {
    let sims: Vec<FrameSimulation> = frames.iter().map(|f| simulate_frame(f, centres, config)).collect::<Result<_>>()?;
    let ids = associate_landmarks(frames, &sims, config);

    // Observation count per landmark decides the error of points seen once.
    let mut seen: HashMap<u64, Vec<usize>> = HashMap::new();
    for (fi, frame_ids) in ids.iter().enumerate() {
        for id in frame_ids {
            seen.entry(*id).or_default().push(fi);
        }
    }
    let mut shared: Vec<HashMap<usize, u32>> = vec![HashMap::new(); frames.len()];
    for kfs in seen.values() {
        for &a in kfs {
            for &b in kfs {
                if a != b {
                    *shared[a].entry(b).or_default() += 1;
                }
            }
        }
    }

    let mut out = Vec::with_capacity(frames.len());
    for (fi, (frame, sim)) in frames.iter().zip(&sims).enumerate() {
        let observations = sim
            .points
            .iter()
            .zip(&ids[fi])
            .map(|(p, id)| Observation {
                u: p.u,
                v: p.v,
                depth_z: p.depth,
                reprojection_error_px: if seen[id].len() >= 2 { p.error_px } else { config.unmatched_error_px },
                landmark_id: *id,
            })
            .collect();
        let mut covisibility: Vec<(u64, u32)> = shared[fi].iter().map(|(other, n)| (frames[*other].index as u64, *n)).collect();
        covisibility.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        let kf = Keyframe {
            id: frame.index as u64,
            timestamp: frame.timestamp,
            intrinsics: frame.intrinsics,
            pose: frame.pose,
            gray: frame.gray.clone(),
            observations,
            covisibility,
        };
        kf.validate()?;
        out.push(kf);
    }
    Ok(out)
}

/// Landmark ids per frame and point (parallel to `sims[i].points`).
fn associate_landmarks(frames: &[Frame], sims: &[FrameSimulation], config: &SimConfig) -> Vec<Vec<u64>> {
    struct Landmark {
        world: DVec3,
        last_frame: usize,
    }
    let mut landmarks: Vec<Landmark> = Vec::new();
    let mut ids: Vec<Vec<u64>> = Vec::with_capacity(frames.len());
    let radius = config.association_radius_px;
    let cell = radius.max(1.0);
    for (fi, (frame, sim)) in frames.iter().zip(sims).enumerate() {
        let k = frame.intrinsics;
        let world_to_cam = frame.pose.inverse();
        // Corners of this frame bucketed on a grid of `cell` pixels.
        let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
        for (pi, p) in sim.points.iter().enumerate() {
            let key = ((p.u as f64 / cell).floor() as i64, (p.v as f64 / cell).floor() as i64);
            grid.entry(key).or_default().push(pi);
        }
        let oldest = if config.association_window == 0 { 0 } else { fi.saturating_sub(config.association_window) };
        let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
        for (li, lm) in landmarks.iter().enumerate() {
            if lm.last_frame < oldest {
                continue;
            }
            let pc = world_to_cam.transform_point(lm.world);
            let Some(px) = k.project(pc) else { continue };
            if !k.contains(px.x, px.y) {
                continue;
            }
            let (gx, gy) = ((px.x / cell).floor() as i64, (px.y / cell).floor() as i64);
            let reach = (radius / cell).ceil() as i64;
            for cy in gy - reach..=gy + reach {
                for cx in gx - reach..=gx + reach {
                    let Some(list) = grid.get(&(cx, cy)) else {
                        continue;
                    };
                    for &pi in list {
                        let p = &sim.points[pi];
                        let dist = ((p.u as f64 - px.x).powi(2) + (p.v as f64 - px.y).powi(2)).sqrt();
                        let depth_ok = (p.sensor_depth as f64 - pc.z).abs() <= config.association_depth_tolerance * pc.z;
                        if dist <= radius && depth_ok {
                            candidates.push((dist, li, pi));
                        }
                    }
                }
            }
        }
        // Closest pairs first, one to one.
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut point_id: Vec<Option<u64>> = vec![None; sim.points.len()];
        let mut landmark_used = vec![false; landmarks.len()];
        for (_, li, pi) in candidates {
            if point_id[pi].is_none() && !landmark_used[li] {
                point_id[pi] = Some(li as u64);
                landmark_used[li] = true;
                landmarks[li].last_frame = fi;
            }
        }
        let mut frame_ids = Vec::with_capacity(sim.points.len());
        for (pi, p) in sim.points.iter().enumerate() {
            let id = match point_id[pi] {
                Some(id) => id,
                None => {
                    let world = frame.pose.transform_point(k.backproject(p.u as f64, p.v as f64, p.sensor_depth as f64));
                    landmarks.push(Landmark { world, last_frame: fi });
                    (landmarks.len() - 1) as u64
                }
            };
            frame_ids.push(id);
        }
        ids.push(frame_ids);
    }
    ids
}

/// World camera centres of a pose list (virtual keyframe candidates).
pub fn camera_centres(poses: &[Pose]) -> Vec<DVec3> {
    poses.iter().map(|p| p.translation()).collect()
}
