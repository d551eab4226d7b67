//! Procedurally rendered indoor scenes with exact, registered depth, for training (`codemapping
//! synth`). Each scene is a furnished room (`scene`), textured with procedural patterns and crops of
//! real gray images (`textures`), seen along a smooth hand-held trajectory. Frames are ray-cast on
//! the GPU (`raycast`, `wgsl/synth/raycast.wgsl`); exposure, gamma, blur, noise and the optional
//! Kinect-like or RealSense-like depth degradations run on the host (`sensor`). Output: one 7-Scenes-layout folder per
//! scene, so the dataset readers, `make-training-data` and `eval` load it unchanged.

pub mod raycast;
pub mod scene;
pub mod sensor;
pub mod textures;

use std::path::{Path, PathBuf};

use glam::{DMat4, DVec3, Vec3};

use crate::data::dataset::write_camera_file;
use crate::data::image_io::{save_depth_png, save_gray_png};
use crate::data::provenance::write_provenance;
use crate::data::rng::Rng;
use crate::data::seven_scenes::write_pose_file;
use crate::gpu::GpuContext;
use crate::keyframe::{DepthImage, GrayImage, Intrinsics, Pose};
use crate::{Error, Result};

pub use raycast::{raycast, raycast_ref, record_raycast, SceneOnGpu};
pub use scene::{random_scene, Light, Primitive, PrimitiveKind, Scene, Textures};

/// Depth PNG scale of the written frames (7-Scenes: millimetres).
pub const DEPTH_SCALE: f64 = 1000.0;
/// Textures per scene.
pub const TEXTURES_PER_SCENE: u32 = 16;
/// Image crops drawn once per run from the texture folders, shared by all scenes.
const CROP_POOL: usize = 64;
/// The camera never comes closer than this to a surface (the sensor's near limit).
pub const MIN_CLEARANCE_M: f32 = 0.35;

/// What `codemapping synth` makes.
#[derive(Clone, Debug)]
pub struct SynthOptions {
    pub scenes: u32,
    pub frames_per_scene: u32,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    /// Folders of real gray frames to crop textures from (empty: procedural textures only).
    pub texture_folders: Vec<PathBuf>,
    /// The depth sensor's degradations (default: exact depth).
    pub depth_sensor: DepthSensor,
    /// One camera response and exposure per scene instead of per frame, so that frames agree
    /// photometrically (for multi-view evaluation; training data keeps the per-frame variety).
    pub steady_camera: bool,
    /// Replace existing scene folders.
    pub overwrite: bool,
}

impl Default for SynthOptions {
    fn default() -> Self {
        SynthOptions {
            scenes: 10,
            frames_per_scene: 20,
            seed: 0,
            width: 320,
            height: 240,
            texture_folders: Vec::new(),
            depth_sensor: DepthSensor::Exact,
            steady_camera: false,
            overwrite: false,
        }
    }
}

/// Which depth sensor the rendered depth imitates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthSensor {
    /// The ray-cast depth as it is.
    Exact,
    /// [`sensor::KinectModel`]: structured light; holes at grazing angles and depth edges, noise, quantisation.
    Kinect,
    /// [`sensor::RealSenseModel`]: active stereo; the right imager's shadow, correlated noise, speckle holes.
    RealSense,
}

impl DepthSensor {
    /// The name in synth.json.
    pub fn name(self) -> &'static str {
        match self {
            DepthSensor::Exact => "exact",
            DepthSensor::Kinect => "kinect",
            DepthSensor::RealSense => "realsense",
        }
    }
}

impl SynthOptions {
    pub fn validate(&self) -> Result<()> {
        if self.scenes == 0 || self.frames_per_scene == 0 {
            return Err(Error::invalid("synth", format!("needs at least 1 scene and 1 frame per scene, got {} and {}", self.scenes, self.frames_per_scene)));
        }
        if self.width < 16 || self.height < 16 || self.width > 4096 || self.height > 4096 {
            return Err(Error::invalid("synth image size", format!("{}x{} (16..=4096 per side)", self.width, self.height)));
        }
        Ok(())
    }
}

/// Per-run summary (also written as `synth.json`).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SynthReport {
    pub scenes: u32,
    pub frames: u32,
    pub texture_images: usize,
    pub valid_fraction: f64,
    pub depth_min_m: f32,
    pub depth_median_m: f32,
    pub depth_max_m: f32,
    pub seconds: f64,
}

impl SynthReport {
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("a report of numbers serialises")
    }
}

/// Folder of scene `i` under the output folder.
pub fn scene_folder(out: &Path, i: u32) -> PathBuf {
    out.join(format!("scene-{i:04}"))
}

/// Intrinsics drawn around typical RGB-D values (Kinect v1: 525 px at 640 wide, +-10%).
pub fn random_intrinsics(rng: &mut Rng, width: u32, height: u32) -> Result<Intrinsics> {
    let s = width as f64 / 640.0;
    let f = 525.0 * s * rng.uniform_range(0.9, 1.1);
    let fy = f * rng.uniform_range(0.99, 1.01);
    let cx = (width as f64 - 1.0) / 2.0 + rng.uniform_range(-8.0, 8.0) * s;
    let cy = (height as f64 - 1.0) / 2.0 + rng.uniform_range(-8.0, 8.0) * s;
    Intrinsics::new(f, fy, cx, cy, width, height)
}

/// Camera-to-world pose at `position` looking along yaw/pitch (world y up) with `roll`; camera axes
/// x right, y down, z forward (DESIGN.md).
pub fn look_pose(position: Vec3, yaw: f64, pitch: f64, roll: f64) -> Result<Pose> {
    let f = DVec3::new(pitch.cos() * yaw.sin(), pitch.sin(), pitch.cos() * yaw.cos());
    let right = f.cross(DVec3::Y).normalize();
    let down = f.cross(right);
    let (s, c) = roll.sin_cos();
    let (x, y) = (right * c + down * s, down * c - right * s);
    let m = DMat4::from_cols(x.extend(0.0), y.extend(0.0), f.extend(0.0), position.as_dvec3().extend(1.0));
    Pose::from_matrix(&m)
}

/// A smooth hand-held path: a cubic Bezier of 0.5-2 m chord through free space, with slowly
/// swaying yaw, pitch and roll. Every position keeps [`MIN_CLEARANCE_M`] from all surfaces.
pub fn random_trajectory(rng: &mut Rng, scene: &Scene, frames: u32) -> Result<Vec<Pose>> {
    let half = scene.room_half_extents();
    let room_h = 2.0 * half.y;
    let u = |rng: &mut Rng, lo: f32, hi: f32| rng.uniform_range(lo as f64, hi as f64) as f32;
    for _attempt in 0..500 {
        let margin = 0.4;
        let p0 = Vec3::new(u(rng, -half.x + margin, half.x - margin), u(rng, 0.7, (room_h - 0.5).min(1.9)), u(rng, -half.z + margin, half.z - margin));
        let length = u(rng, 0.5, 2.0);
        let heading = u(rng, 0.0, std::f32::consts::TAU);
        let dir = Vec3::new(heading.cos(), u(rng, -0.15, 0.15), heading.sin()).normalize();
        let p3 = p0 + dir * length;
        let jitter = |rng: &mut Rng| Vec3::new(u(rng, -1.0, 1.0), u(rng, -0.3, 0.3), u(rng, -1.0, 1.0)) * 0.25 * length;
        let p1 = p0.lerp(p3, 1.0 / 3.0) + jitter(rng);
        let p2 = p0.lerp(p3, 2.0 / 3.0) + jitter(rng);
        let at = |s: f32| {
            let t = 1.0 - s;
            p0 * (t * t * t) + p1 * (3.0 * t * t * s) + p2 * (3.0 * t * s * s) + p3 * (s * s * s)
        };
        let positions: Vec<Vec3> = (0..frames).map(|k| at(if frames > 1 { k as f32 / (frames - 1) as f32 } else { 0.0 })).collect();
        if positions.iter().any(|&p| scene.clearance(p) < MIN_CLEARANCE_M) {
            continue;
        }
        // Look at a piece of furniture (primitives after the room, floor and ceiling), as people
        // filming a room do, rather than at a wall a few centimetres past the clearance.
        let target = if scene.primitives.len() > 3 {
            scene.primitives[3 + rng.below(scene.primitives.len() as u64 - 3) as usize].centre
        } else {
            scene.primitives[0].centre
        };
        let to = (target - positions[frames as usize / 2]).as_dvec3();
        let yaw0 = to.x.atan2(to.z) + rng.uniform_range(-0.3, 0.3);
        let pitch0 = (to.y / to.length().max(1e-6)).asin().clamp(-0.7, 0.25) + rng.uniform_range(-0.1, 0.1);
        let roll0 = rng.uniform_range(-0.05, 0.05);
        let mut sway = |amplitude: f64| {
            let (a, f, phase) = (rng.uniform_range(0.0, amplitude), rng.uniform_range(0.3, 1.2), rng.uniform_range(0.0, std::f64::consts::TAU));
            move |s: f64| a * (std::f64::consts::TAU * f * s + phase).sin()
        };
        let (yaw_s, pitch_s, roll_s) = (sway(0.6), sway(0.2), sway(0.08));
        return positions
            .iter()
            .enumerate()
            .map(|(k, &p)| {
                let s = if frames > 1 { k as f64 / (frames - 1) as f64 } else { 0.0 };
                look_pose(p, yaw0 + yaw_s(s), pitch0 + pitch_s(s), roll0 + roll_s(s))
            })
            .collect();
    }
    Err(Error::invalid("synth trajectory", "no collision-free path found in 500 attempts (room too cluttered)"))
}

/// One scene's content, drawn from its own random stream (so scene i does not depend on the others).
pub struct SceneSpec {
    pub scene: Scene,
    pub textures: Textures,
    pub intrinsics: Intrinsics,
    pub poses: Vec<Pose>,
}

/// Scene `index` of a run seeded with `seed`, textured from `crops` (may be empty).
pub fn scene_spec(seed: u64, index: u32, crops: &[Vec<f32>], options: &SynthOptions) -> Result<SceneSpec> {
    let mut rng = Rng::for_stream(seed, 1 + index as u64);
    // A room too cluttered for a collision-free path is replaced by the next one of the same stream
    // (deterministic), so that one unlucky draw does not end a long run.
    let mut last_error = None;
    for _ in 0..8 {
        let scene = random_scene(&mut rng, TEXTURES_PER_SCENE);
        let textures = textures::texture_set(&mut rng, crops, TEXTURES_PER_SCENE);
        let intrinsics = random_intrinsics(&mut rng, options.width, options.height)?;
        match random_trajectory(&mut rng, &scene, options.frames_per_scene) {
            Ok(poses) => return Ok(SceneSpec { scene, textures, intrinsics, poses }),
            Err(e) => last_error = Some(e),
        }
    }
    Err(last_error.expect("8 attempts"))
}

/// Gray image and depth of one ray-cast frame (`raw`: the kernel's 4 planes) after the camera and
/// sensor models; `rng` is the frame's own stream. `steady`: the scene's camera response and gain
/// (else the frame draws its own and auto-exposes).
pub fn develop_frame(
    raw: &[f32],
    k: &Intrinsics,
    depth_sensor: DepthSensor,
    steady: Option<(&sensor::CameraResponse, f32)>,
    rng: &mut Rng,
) -> (Vec<f32>, Vec<f32>) {
    let (w, h) = (k.width as usize, k.height as usize);
    let plane = w * h;
    // Drawn even for a steady camera, so that the frame's later draws (noise, Kinect model) do not move.
    let response = sensor::CameraResponse::random(rng);
    let gray = match steady {
        Some((scene_response, gain)) => sensor::develop_at_gain(&raw[plane..2 * plane], w, h, scene_response, gain, rng),
        None => sensor::develop(&raw[plane..2 * plane], w, h, &response, rng),
    };
    let mut depth = raw[..plane].to_vec();
    match depth_sensor {
        DepthSensor::Exact => {}
        DepthSensor::Kinect => sensor::KinectModel::random(rng).degrade(&mut depth, &raw[2 * plane..3 * plane], w, h, rng),
        DepthSensor::RealSense => sensor::RealSenseModel::random(rng).degrade(&mut depth, k.fx as f32, w, h, rng),
    }
    (gray, depth)
}

/// Renders `options.scenes` scenes into `out/scene-NNNN/` (7-Scenes layout) and writes `synth.json`.
/// `progress(done, total)` is called after each frame.
pub fn generate(ctx: &GpuContext, out: &Path, options: &SynthOptions, mut progress: impl FnMut(u32, u32)) -> Result<SynthReport> {
    options.validate()?;
    let t0 = std::time::Instant::now();
    let images = textures::find_texture_images(&options.texture_folders)?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let crops = textures::image_crops(&mut Rng::for_stream(options.seed, 0), &images, if images.is_empty() { 0 } else { CROP_POOL }, textures::TEXTURE_SIZE)?;
    let total = options.scenes * options.frames_per_scene;
    let mut depths_sample = Vec::new();
    let (mut valid, mut pixels) = (0usize, 0usize);
    for s in 0..options.scenes {
        let dir = scene_folder(out, s);
        if dir.exists() {
            if !options.overwrite {
                return Err(Error::invalid("synth --out", format!("{} exists; pass --overwrite to replace it", dir.display())));
            }
            std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        let spec = scene_spec(options.seed, s, &crops, options)?;
        let k = &spec.intrinsics;
        let gpu = SceneOnGpu::upload(ctx, &spec.scene, &spec.textures)?;
        write_camera_file(&dir.join("camera.txt"), k, DEPTH_SCALE, "codemapping synth")?;
        // The scene shows crops of the texture images: training must know it came from them.
        write_provenance(&dir, &options.texture_folders)?;
        let mut steady = None;
        for (f, pose) in spec.poses.iter().enumerate() {
            let raw = raycast(ctx, &gpu, k, pose)?;
            let mut rng = Rng::for_stream(options.seed ^ 0x5EED_F4A3, ((s as u64) << 32) | f as u64);
            if options.steady_camera && steady.is_none() {
                // The scene's camera, exposed once for its first frame.
                let response = sensor::CameraResponse::random(&mut Rng::for_stream(options.seed ^ 0xCA3E_5EED, s as u64));
                let plane = (k.width * k.height) as usize;
                steady = Some((response, sensor::auto_exposure_gain(&raw[plane..2 * plane], &response)));
            }
            let (gray, depth) = develop_frame(&raw, k, options.depth_sensor, steady.as_ref().map(|(r, g)| (r, *g)), &mut rng);
            valid += depth.iter().filter(|&&d| d > 0.0).count();
            pixels += depth.len();
            depths_sample.extend(depth.iter().step_by(97).copied().filter(|&d| d > 0.0));
            let stem = dir.join(format!("frame-{f:06}"));
            save_gray_png(&stem.with_extension("gray.png"), &GrayImage::new(k.width, k.height, gray)?)?;
            save_depth_png(&stem.with_extension("depth.png"), &DepthImage::new(k.width, k.height, depth)?, DEPTH_SCALE)?;
            write_pose_file(&stem.with_extension("pose.txt"), pose)?;
            progress(s * options.frames_per_scene + f as u32 + 1, total);
        }
    }
    depths_sample.sort_by(f32::total_cmp);
    let pick = |q: f64| depths_sample.get(((depths_sample.len().max(1) - 1) as f64 * q) as usize).copied().unwrap_or(0.0);
    let report = SynthReport {
        scenes: options.scenes,
        frames: total,
        texture_images: images.len(),
        valid_fraction: valid as f64 / pixels.max(1) as f64,
        depth_min_m: pick(0.0),
        depth_median_m: pick(0.5),
        depth_max_m: pick(1.0),
        seconds: t0.elapsed().as_secs_f64(),
    };
    let mut json = report.to_json();
    json["options"] = serde_json::json!({
        "scenes": options.scenes, "frames_per_scene": options.frames_per_scene, "seed": options.seed,
        "width": options.width, "height": options.height, "depth_sensor": options.depth_sensor.name(),
        "kinect": options.depth_sensor == DepthSensor::Kinect, "steady_camera": options.steady_camera,
        "texture_folders": options.texture_folders.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
    });
    let path = out.join("synth.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json).expect("JSON")).map_err(|e| Error::io(&path, e))?;
    Ok(report)
}

/// A contact sheet of the first frame of up to `columns * rows` scenes: gray above colour depth
/// (0.3-8 m ramp), read back from the written files.
pub fn write_contact_sheet(out: &Path, scenes: u32, columns: u32, rows: u32, path: &Path) -> Result<()> {
    use crate::data::image_io::{load_depth, load_gray};
    let cells = (columns * rows).min(scenes);
    if cells == 0 {
        return Err(Error::invalid("contact sheet", "no scenes"));
    }
    let first = scene_folder(out, 0).join("frame-000000.gray.png");
    let (w, h) = crate::data::image_io::image_size(&first)?;
    let mut sheet = image::RgbImage::new(columns * w, rows * 2 * h);
    for c in 0..cells {
        let dir = scene_folder(out, c);
        // Middle frame of the scene: the first often faces a wall.
        let frames = std::fs::read_dir(&dir)
            .map_err(|e| Error::io(&dir, e))?
            .filter(|e| e.as_ref().is_ok_and(|e| e.file_name().to_string_lossy().ends_with(".gray.png")))
            .count();
        let stem = dir.join(format!("frame-{:06}", frames / 2));
        let gray = load_gray(&stem.with_extension("gray.png"))?;
        let depth = load_depth(&stem.with_extension("depth.png"), DEPTH_SCALE)?;
        let (ox, oy) = ((c % columns) * w, (c / columns) * 2 * h);
        for y in 0..h {
            for x in 0..w {
                let g = (gray.get(x, y) * 255.0).round() as u8;
                sheet.put_pixel(ox + x, oy + y, image::Rgb([g, g, g]));
                let d = depth.get(x, y);
                let colour = if d > 0.0 { crate::eval::preview::ramp((d - 0.3) / (8.0 - 0.3)) } else { [0, 0, 0] };
                sheet.put_pixel(ox + x, oy + h + y, image::Rgb(colour));
            }
        }
    }
    sheet.save(path).map_err(|e| Error::dataset(path, format!("cannot write PNG: {e}")))
}
