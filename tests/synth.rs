//! The synthetic-scene generator: the ray-cast kernel against its reference, depth against analytic
//! geometry, image/depth registration, multi-frame consistency through the dataset reader, seed
//! reproducibility, the sensor models and bad input.

mod common;

use codemapping::data::rng::Rng as SimRng;
use codemapping::data::{Dataset, DatasetKind, DatasetOptions};
use codemapping::gpu::Shape;
use codemapping::keyframe::{Intrinsics, Pose};
use codemapping::synth::raycast::{record_raycast, RAYCAST_CHANNELS};
use codemapping::synth::scene::{Light, Primitive, PrimitiveKind, Scene, Textures};
use codemapping::synth::sensor::{develop, CameraResponse, KinectModel, RealSenseModel};
use codemapping::synth::textures::texture_set;
use codemapping::synth::{generate, look_pose, random_scene, random_trajectory, raycast, raycast_ref, scene_folder, SceneOnGpu, SynthOptions};
use common::{ctx, poisoned, Rng};
use glam::{DVec3, Mat3, Vec3};

fn cast_poisoned(scene: &Scene, textures: &Textures, k: &Intrinsics, pose: &Pose) -> Vec<f32> {
    let gpu = SceneOnGpu::upload(ctx(), scene, textures).unwrap();
    let out = poisoned(Shape::new(1, RAYCAST_CHANNELS, k.height, k.width));
    let mut rec = ctx().recorder("test raycast");
    record_raycast(ctx(), &mut rec, &gpu, k, pose, &out).unwrap();
    rec.submit();
    out.download(ctx()).unwrap()
}

/// A flat (constant) texture set: texture i has value `values[i]`.
fn flat_textures(values: &[f32]) -> Textures {
    let size = 4;
    Textures { count: values.len() as u32, size, data: values.iter().flat_map(|&v| vec![v; 16]).collect() }
}

fn primitive(kind: PrimitiveKind, centre: Vec3, half_extents: Vec3, texture: u32) -> Primitive {
    Primitive { kind, centre, rotation: Mat3::IDENTITY, half_extents, texture, texture_scale: 1.0, albedo: 1.0 }
}

fn room(half: Vec3) -> Primitive {
    primitive(PrimitiveKind::Room, Vec3::new(0.0, half.y, 0.0), half, 0)
}

fn camera(w: u32, h: u32) -> Intrinsics {
    Intrinsics::new(0.8 * w as f64, 0.8 * w as f64, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0, w, h).unwrap()
}

#[test]
fn raycast_kernel_matches_reference_on_random_scenes() {
    let mut seeds = Rng::fresh("raycast_kernel_matches_reference_on_random_scenes");
    for _ in 0..3 {
        let mut rng = SimRng::new(seeds.next_u64());
        let scene = random_scene(&mut rng, 16);
        let textures = texture_set(&mut rng, &[], 16);
        let (w, h) = (61, 47); // odd sizes: partial workgroups
        let k = camera(w, h);
        let pose = random_trajectory(&mut rng, &scene, 1).unwrap().remove(0);
        let got = cast_poisoned(&scene, &textures, &k, &pose);
        let want = raycast_ref(&scene, &textures, &k, &pose);
        let plane = (w * h) as usize;
        assert!(got.iter().all(|v| v.is_finite()), "unwritten (NaN) output");
        // Where both hit the same primitive (ties at silhouettes may differ by rounding), depth and
        // incidence agree to 1e-4 relative, radiance to 1e-3 relative except where the shadow test
        // itself flips at a shadow boundary.
        let (mut same, mut shade_ok) = (0usize, 0usize);
        for i in 0..plane {
            if got[3 * plane + i] != want[3 * plane + i] {
                continue;
            }
            same += 1;
            let d = want[i];
            assert!((got[i] - d).abs() <= 1e-4 * d.max(1.0), "depth at {i}: {} vs {d}", got[i]);
            assert!((got[2 * plane + i] - want[2 * plane + i]).abs() <= 1e-4, "incidence at {i}");
            let r = want[plane + i];
            if (got[plane + i] - r).abs() <= 1e-3 * r.max(1e-2) {
                shade_ok += 1;
            }
        }
        assert!(same as f64 >= 0.995 * plane as f64, "primitive ids agree at {same} of {plane} pixels");
        assert!(shade_ok as f64 >= 0.995 * same as f64, "radiance agrees at {shade_ok} of {same} pixels");
        assert!(want[..plane].iter().all(|&d| d > 0.0), "a closed room: every ray hits something");
    }
}

/// Expected depth inside a room from first principles: the nearest of the six wall planes the ray
/// crosses within the room's bounds.
fn room_depth(half: Vec3, origin: DVec3, dir: DVec3) -> f64 {
    let (lo, hi) = (DVec3::new(-half.x as f64, 0.0, -half.z as f64), DVec3::new(half.x as f64, 2.0 * half.y as f64, half.z as f64));
    let mut best = f64::INFINITY;
    for axis in 0..3 {
        for bound in [lo[axis], hi[axis]] {
            let t = (bound - origin[axis]) / dir[axis];
            if t > 0.0 {
                let p = origin + dir * t;
                let inside = (0..3).all(|a| a == axis || (p[a] >= lo[a] - 1e-9 && p[a] <= hi[a] + 1e-9));
                if inside {
                    best = best.min(t);
                }
            }
        }
    }
    best
}

#[test]
fn room_depth_matches_analytic_planes() {
    let half = Vec3::new(2.0, 1.5, 3.0);
    let scene = Scene { primitives: vec![room(half)], lights: vec![], ambient: 0.5 };
    let textures = flat_textures(&[0.5]);
    let k = camera(64, 48);
    // Square on to the far wall (z = 3 from z = -0.5: depth 3.5 everywhere on it), then yawed,
    // pitched and rolled.
    for (yaw, pitch, roll) in [(0.0, 0.0, 0.0), (0.35, -0.2, 0.1), (2.5, 0.3, -0.05)] {
        let origin = Vec3::new(0.3, 1.2, -0.5);
        let pose = look_pose(origin, yaw, pitch, roll).unwrap();
        let out = cast_poisoned(&scene, &textures, &k, &pose);
        let r = pose.rotation_matrix();
        let mut worst = 0.0f64;
        for y in 0..k.height {
            for x in 0..k.width {
                let dc = DVec3::new((x as f64 - k.cx) / k.fx, (y as f64 - k.cy) / k.fy, 1.0);
                let want = room_depth(half, origin.as_dvec3(), r * dc);
                let got = out[(y * k.width + x) as usize] as f64;
                worst = worst.max((got - want).abs() / want);
            }
        }
        assert!(worst < 2e-6, "yaw {yaw}: worst relative depth error {worst:e}");
        if yaw == 0.0 {
            let centre = out[(24 * k.width + 32) as usize];
            assert!((centre - 3.5).abs() < 1e-5, "far wall at {centre} m, expected 3.5");
        }
    }
}

/// A box 1 m in front of the far wall, seen square on: (scene, camera pose, front-face depth, half width).
fn box_scene() -> (Scene, Pose, f32, f32) {
    let half = Vec3::new(2.0, 1.5, 3.0);
    let block = primitive(PrimitiveKind::Box, Vec3::new(0.0, 1.2, 1.0), Vec3::new(0.3, 0.3, 0.3), 1);
    let scene = Scene { primitives: vec![room(half), block], lights: vec![Light { position: Vec3::new(0.0, 2.5, -1.0), intensity: 3.0 }], ambient: 0.2 };
    let pose = look_pose(Vec3::new(0.0, 1.2, -1.0), 0.0, 0.0, 0.0).unwrap();
    (scene, pose, 1.7, 0.3)
}

#[test]
fn box_silhouette_lies_where_projection_puts_it() {
    let (scene, pose, front, half_width) = box_scene();
    let k = camera(96, 72);
    let out = cast_poisoned(&scene, &flat_textures(&[0.3, 0.9]), &k, &pose);
    let row = 36u32;
    let edge = k.fx as f32 * half_width / front; // pixels from cx to each vertical edge
    for x in 0..k.width {
        let d = out[(row * k.width + x) as usize];
        let off = (x as f32 - k.cx as f32).abs();
        if off < edge - 0.5 {
            assert!((d - front).abs() < 1e-5, "column {x} ({off} px from centre) should see the box at {front} m, got {d}");
        } else if off > edge + 0.5 {
            assert!(d > front + 1.0, "column {x} ({off} px from centre) should see the wall, got {d}");
        }
    }
}

#[test]
fn image_and_depth_edges_coincide() {
    let (scene, pose, _, _) = box_scene();
    let k = camera(96, 72);
    let raw = cast_poisoned(&scene, &flat_textures(&[0.3, 0.9]), &k, &pose);
    let plane = (k.width * k.height) as usize;
    let mut rng = SimRng::new(5);
    let response = CameraResponse { exposure: 1.0, gamma: 2.2, blur_sigma: 0.8, read_noise: 0.004, shot_noise: 0.01 };
    let gray = develop(&raw[plane..2 * plane], k.width as usize, k.height as usize, &response, &mut rng);
    // Per row through the box: the strongest gray step and the depth step, left and right halves.
    for row in [30u32, 36, 42] {
        let at = |v: &[f32], x: u32| v[(row * k.width + x) as usize];
        for (lo, hi) in [(1u32, k.width / 2), (k.width / 2, k.width - 1)] {
            let step = |v: &[f32]| (lo..hi).max_by(|&a, &b| (at(v, a) - at(v, a - 1)).abs().total_cmp(&(at(v, b) - at(v, b - 1)).abs())).unwrap();
            let (g, d) = (step(&gray), step(&raw[..plane]));
            assert!(g.abs_diff(d) <= 1, "row {row}: gray edge at column {g}, depth edge at {d}");
        }
    }
}

#[test]
fn frames_agree_with_each_other_through_the_reader() {
    let dir = std::env::temp_dir().join(format!("codemapping_synth_consistency_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let options = SynthOptions { scenes: 2, frames_per_scene: 6, seed: 11, width: 96, height: 72, ..SynthOptions::default() };
    let report = generate(ctx(), &dir, &options, |_, _| {}).unwrap();
    assert_eq!(report.frames, 12);
    assert!(report.depth_min_m >= 0.3, "depth starts at the clearance, got {}", report.depth_min_m);
    for s in 0..2 {
        let ds = Dataset::open(DatasetKind::SevenScenes, &scene_folder(&dir, s), &DatasetOptions::default()).unwrap();
        assert_eq!(ds.len(), 6);
        let (mut consistent, mut occluded, mut inconsistent) = (0, 0, 0);
        let (w, h) = (96usize, 72usize);
        // Each frame against the next (0.1-0.4 m and a few degrees apart).
        for f in 0..5 {
            let (fi, fj) = (ds.frame(f).unwrap(), ds.frame(f + 1).unwrap());
            let t_ji = Pose::relative(&fi.pose, &fj.pose); // frame i -> frame j
            let k = fi.intrinsics;
            let dj = |x: usize, y: usize| fj.depth.data[y * w + x] as f64;
            for y in 0..h {
                for x in 0..w {
                    let d = fi.depth.data[y * w + x] as f64;
                    let p = t_ji.transform_point(k.backproject(x as f64, y as f64, d));
                    let Some(uv) = k.project(p) else { continue };
                    let (x0, y0) = (uv.x.floor(), uv.y.floor());
                    if x0 < 0.0 || y0 < 0.0 || x0 + 1.0 >= w as f64 || y0 + 1.0 >= h as f64 {
                        continue;
                    }
                    let (x0, y0) = (x0 as usize, y0 as usize);
                    let n = [dj(x0, y0), dj(x0 + 1, y0), dj(x0, y0 + 1), dj(x0 + 1, y0 + 1)];
                    let (lo, hi) = n.iter().fold((f64::INFINITY, 0.0f64), |(a, b), &v| (a.min(v), b.max(v)));
                    if lo <= 0.0 || hi > lo * 1.02 {
                        continue; // a depth edge in j: no single surface to compare with
                    }
                    let (ax, ay) = (uv.x - x0 as f64, uv.y - y0 as f64);
                    let sampled = (n[0] * (1.0 - ax) + n[1] * ax) * (1.0 - ay) + (n[2] * (1.0 - ax) + n[3] * ax) * ay;
                    let tol = 0.002 + 0.004 * p.z; // 1 mm PNG steps, bilinear sampling on slanted surfaces
                    if (sampled - p.z).abs() <= tol {
                        consistent += 1;
                    } else if sampled < p.z {
                        occluded += 1; // something in front of it in frame j
                    } else {
                        inconsistent += 1; // sees through a surface: only sub-pixel thin parts, between samples
                    }
                }
            }
        }
        let tested = consistent + occluded + inconsistent;
        eprintln!("scene {s}: {tested} reprojected pixels: {consistent} consistent, {occluded} occluded, {inconsistent} inconsistent");
        assert!(tested > 5 * w * h / 4, "scene {s}: only {tested} pixels reproject into the next frames");
        assert!(consistent as f64 > 0.8 * tested as f64, "scene {s}: {consistent} of {tested} consistent");
        assert!(inconsistent as f64 <= 0.005 * tested as f64, "scene {s}: {inconsistent} of {tested} see through surfaces");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

fn files_of(dir: &std::path::Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    for s in std::fs::read_dir(dir).unwrap() {
        let s = s.unwrap().path();
        if s.is_dir() {
            for f in std::fs::read_dir(&s).unwrap() {
                let f = f.unwrap().path();
                files.push((f.strip_prefix(dir).unwrap().display().to_string(), std::fs::read(&f).unwrap()));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn a_steady_camera_changes_the_exposure_spread_and_nothing_else() {
    // With one camera response per scene the frames' brightness follows the scene's light, not a new
    // exposure and gamma per frame: the spread of the frames' mean gray shrinks, and the depth (the
    // geometry) is byte for byte the same.
    let base = std::env::temp_dir().join(format!("codemapping_synth_steady_{}", std::process::id()));
    let options = SynthOptions { scenes: 1, frames_per_scene: 8, seed: 5, width: 64, height: 48, ..SynthOptions::default() };
    let mut runs = Vec::new();
    for (name, steady) in [("varying", false), ("steady", true)] {
        let dir = base.join(name);
        let _ = std::fs::remove_dir_all(&dir);
        generate(ctx(), &dir, &SynthOptions { steady_camera: steady, ..options.clone() }, |_, _| {}).unwrap();
        runs.push(files_of(&dir));
    }
    let depth = |r: &Vec<(String, Vec<u8>)>| r.iter().filter(|f| f.0.ends_with(".depth.png")).map(|f| f.1.clone()).collect::<Vec<_>>();
    assert_eq!(depth(&runs[0]), depth(&runs[1]), "the steady camera changed the depth");
    let log_mean_spread = |r: &Vec<(String, Vec<u8>)>| {
        let logs: Vec<f64> = r
            .iter()
            .filter(|f| f.0.ends_with(".gray.png"))
            .map(|f| {
                let img = image::load_from_memory(&f.1).unwrap().to_luma8();
                (img.pixels().map(|p| p.0[0] as f64).sum::<f64>() / img.pixels().len() as f64).ln()
            })
            .collect();
        let m = logs.iter().sum::<f64>() / logs.len() as f64;
        (logs.iter().map(|l| (l - m) * (l - m)).sum::<f64>() / logs.len() as f64).sqrt()
    };
    let (varying, steady) = (log_mean_spread(&runs[0]), log_mean_spread(&runs[1]));
    // The view's content still moves the mean (seed 5: 0.104 against 0.162 per frame); an option
    // that changed nothing would give equal spreads.
    assert!(steady < 0.8 * varying, "spread of log mean gray: steady {steady:.4}, per-frame {varying:.4}");
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn the_seed_reproduces_the_bytes() {
    let base = std::env::temp_dir().join(format!("codemapping_synth_seed_{}", std::process::id()));
    let options = SynthOptions { scenes: 2, frames_per_scene: 2, seed: 3, width: 64, height: 48, ..SynthOptions::default() };
    let mut runs = Vec::new();
    for (name, seed) in [("a", 3), ("b", 3), ("c", 4)] {
        let dir = base.join(name);
        let _ = std::fs::remove_dir_all(&dir);
        generate(ctx(), &dir, &SynthOptions { seed, ..options.clone() }, |_, _| {}).unwrap();
        runs.push(files_of(&dir));
    }
    assert_eq!(runs[0].len(), 2 * (2 + 3 * 2), "camera.txt, provenance.json + 3 files per frame, per scene");
    assert!(runs[0] == runs[1], "same seed, different bytes");
    let gray = |r: &Vec<(String, Vec<u8>)>| r.iter().find(|f| f.0.ends_with("frame-000000.gray.png")).unwrap().1.clone();
    assert_ne!(gray(&runs[0]), gray(&runs[2]), "another seed gives the same image");
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn kinect_model_drops_grazing_and_far_returns_and_adds_distance_noise() {
    let (w, h) = (200usize, 100usize);
    let mut depth = vec![2.0f32; w * h];
    depth[0] = 9.0; // beyond range
    let mut cos = vec![1.0f32; w * h];
    cos[1] = 0.01; // grazing
    let model = KinectModel { grazing_cos: 0.1, edge_dropout: 1.0, max_range_m: 8.0 };
    model.degrade(&mut depth, &cos, w, h, &mut SimRng::new(1));
    assert_eq!(depth[0], 0.0, "beyond range");
    assert_eq!(depth[1], 0.0, "grazing");
    // The pixels beside the 9 m one are nearer: they stay; the rest is a 2 m plane.
    let kept: Vec<f64> = depth[w..].iter().map(|&d| d as f64).collect();
    let mean = kept.iter().sum::<f64>() / kept.len() as f64;
    let sd = (kept.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / kept.len() as f64).sqrt();
    let expected = 0.0012 + 0.0019 * 1.6f64.powi(2); // Nguyen et al. at 2 m
    assert!((mean - 2.0).abs() < 3e-3, "mean {mean}");
    assert!(sd > 0.7 * expected && sd < 1.5 * expected, "noise sd {sd} vs model {expected}");
}

#[test]
fn realsense_model_shadows_left_of_foreground_edges() {
    // Background at 3 m left of x = 100, foreground at 1 m from there; fx * baseline = 5 px m, so
    // the disparities are 5/3 and 5 px and the right imager cannot see background x in (96.7, 100).
    let (w, h, fx) = (200usize, 6usize, 100.0f32);
    let exact: Vec<f32> = (0..w * h).map(|i| if i % w < 100 { 3.0 } else { 1.0 }).collect();
    let mut depth = exact.clone();
    let model = RealSenseModel { baseline_m: 0.05, disparity_sigma_px: 0.0, speckle_probability: 0.0, max_range_m: 8.0 };
    model.degrade(&mut depth, fx, w, h, &mut SimRng::new(3));
    for y in 0..h {
        for x in 0..w {
            let (got, want) = (depth[y * w + x], exact[y * w + x]);
            if (97..100).contains(&x) {
                assert_eq!(got, 0.0, "({x}, {y}) is in the right imager's shadow");
            } else {
                assert!((got - want).abs() < 1e-5, "({x}, {y}): {got} against {want}");
            }
        }
    }
    // Mirrored (the foreground on the left), nothing is hidden from the right imager.
    let mirrored: Vec<f32> = (0..w * h).map(|i| if i % w < 100 { 1.0 } else { 3.0 }).collect();
    let mut depth = mirrored.clone();
    model.degrade(&mut depth, fx, w, h, &mut SimRng::new(3));
    assert!(depth.iter().zip(&mirrored).all(|(a, b)| (a - b).abs() < 1e-5), "a shadow right of the edge");
}

#[test]
fn realsense_model_noise_grows_with_depth_squared_and_speckle_makes_holes() {
    let (w, h, fx) = (400usize, 200usize, 200.0f32);
    let model = RealSenseModel { baseline_m: 0.05, disparity_sigma_px: 0.1, speckle_probability: 0.0, max_range_m: 8.0 };
    for d in [1.0f32, 2.0, 4.0] {
        let mut depth = vec![d; w * h];
        model.degrade(&mut depth, fx, w, h, &mut SimRng::new(5));
        let n = depth.len() as f64;
        let mean = depth.iter().map(|&v| v as f64).sum::<f64>() / n;
        let sd = (depth.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        let expected = model.depth_sigma(d, fx) as f64; // d^2 0.1 / 10: 1 cm at 1 m, 16 cm at 4 m
        assert!((mean - d as f64).abs() < 0.1 * expected, "{d} m: mean {mean}");
        assert!(sd > 0.85 * expected && sd < 1.2 * expected, "{d} m: sd {sd} against {expected}");
    }
    // Holes of radius 1 or 2 (5 or 13 pixels) at 1% of the pixels: about 9% of the image, less the overlaps.
    let speckled = RealSenseModel { disparity_sigma_px: 0.0, speckle_probability: 0.01, ..model };
    let mut depth = vec![2.0f32; w * h];
    speckled.degrade(&mut depth, fx, w, h, &mut SimRng::new(7));
    let lost = depth.iter().filter(|&&v| v == 0.0).count() as f64 / depth.len() as f64;
    assert!(lost > 0.07 && lost < 0.095, "speckle lost {lost}");
    // Beyond the range: lost.
    let mut far = vec![9.0f32; w * h];
    model.degrade(&mut far, fx, w, h, &mut SimRng::new(9));
    assert!(far.iter().all(|&v| v == 0.0), "returns beyond the range");
}

#[test]
fn bad_scenes_and_options_are_refused_by_name() {
    let textures = flat_textures(&[0.5]);
    let mut bad_rotation = room(Vec3::ONE);
    bad_rotation.rotation = Mat3::from_diagonal(Vec3::new(1.0, 2.0, 1.0));
    let mut bad_texture = room(Vec3::ONE);
    bad_texture.texture = 3;
    let mut flat_box = primitive(PrimitiveKind::Box, Vec3::ZERO, Vec3::new(1.0, 0.0, 1.0), 0);
    flat_box.albedo = 0.5;
    for (prim, words) in [(bad_rotation, "orthonormal"), (bad_texture, "texture 3 of 1"), (flat_box, "half extents")] {
        let scene = Scene { primitives: vec![prim], lights: vec![], ambient: 0.1 };
        let e = SceneOnGpu::upload(ctx(), &scene, &textures).err().expect("refused").to_string();
        assert!(e.contains("primitive 0") && e.contains(words), "{e}");
    }
    let empty = Scene { primitives: vec![], lights: vec![], ambient: 0.1 };
    assert!(SceneOnGpu::upload(ctx(), &empty, &textures).err().unwrap().to_string().contains("0 primitives"));
    for (options, words) in
        [(SynthOptions { scenes: 0, ..SynthOptions::default() }, "at least 1 scene"), (SynthOptions { width: 8, ..SynthOptions::default() }, "image size")]
    {
        let e = generate(ctx(), &std::env::temp_dir().join("codemapping_synth_never"), &options, |_, _| {}).err().unwrap().to_string();
        assert!(e.contains(words), "{e}");
    }
    let missing = SynthOptions { texture_folders: vec!["/nonexistent/frames".into()], ..SynthOptions::default() };
    let e = generate(ctx(), &std::env::temp_dir().join("codemapping_synth_never2"), &missing, |_, _| {}).err().unwrap().to_string();
    assert!(e.contains("/nonexistent/frames") && e.contains("not found"), "{e}");
}

#[test]
fn raycast_convenience_matches_the_recorded_kernel() {
    let (scene, pose, _, _) = box_scene();
    let k = camera(32, 24);
    let textures = flat_textures(&[0.3, 0.9]);
    let gpu = SceneOnGpu::upload(ctx(), &scene, &textures).unwrap();
    assert_eq!(raycast(ctx(), &gpu, &k, &pose).unwrap(), cast_poisoned(&scene, &textures, &k, &pose));
}

#[test]
fn cli_renders_a_scene_that_make_training_data_reads() {
    let dir = std::env::temp_dir().join(format!("codemapping_synth_cli_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let run = |args: &[&str]| common::run_cli(args, &[]);
    let out = dir.to_str().unwrap();
    let sheet = dir.join("sheet.png");
    let (ok, stdout, err) =
        run(&["synth", "--out", out, "--scenes", "2", "--frames-per-scene", "2", "--seed", "9", "--contact-sheet", sheet.to_str().unwrap(), "--quiet"]);
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(report["frames"], 4);
    assert_eq!(codemapping::data::image_io::image_size(&sheet).unwrap(), (4 * 320, 2 * 2 * 240));
    // Existing scenes are not overwritten silently.
    let (ok, _, err) = run(&["synth", "--out", out, "--scenes", "1", "--frames-per-scene", "1"]);
    assert!(!ok && err.contains("scene-0000") && err.contains("--overwrite"), "{err}");
    let shards = dir.join("shards");
    let scene = scene_folder(&dir, 1);
    let (ok, stdout, err) =
        run(&["make-training-data", "--dataset", "7scenes", "--path", scene.to_str().unwrap(), "--out", shards.to_str().unwrap(), "--samples-per-frame", "1"]);
    assert!(ok, "{err}");
    let shard_report: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(shard_report["samples"], 2, "{stdout}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Provenance end to end: a synth scene records its texture folders, `make-training-data` copies them
/// into the shard index, and `weights_tools/provenance.py` (what train.py runs) refuses training
/// shards whose source or textures overlap the validation source or a held-out folder.
#[test]
fn provenance_reaches_the_shards_and_training_refuses_held_out_sources() {
    let dir = std::env::temp_dir().join(format!("codemapping_synth_provenance_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // A texture folder: a few real gray frames under 7-Scenes names.
    let textures = dir.join("held_out").join("textures");
    std::fs::create_dir_all(&textures).unwrap();
    let gray = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy/gray");
    let mut frames: Vec<_> = std::fs::read_dir(&gray).unwrap().map(|e| e.unwrap().path()).collect();
    frames.sort();
    for (i, f) in frames.iter().take(3).enumerate() {
        std::fs::copy(f, textures.join(format!("frame-{i:06}.gray.png"))).unwrap();
    }
    let scenes = dir.join("scenes");
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let (ok, _, err) = common::run_cli(
        &[
            "synth",
            "--out",
            &s(&scenes),
            "--scenes",
            "2",
            "--frames-per-scene",
            "2",
            "--seed",
            "5",
            "--width",
            "64",
            "--height",
            "48",
            "--textures",
            &s(&textures),
            "--quiet",
        ],
        &[],
    );
    assert!(ok, "{err}");
    let canonical = |p: &std::path::Path| p.canonicalize().unwrap().display().to_string();
    let scene_provenance: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scene_folder(&scenes, 1).join("provenance.json")).unwrap()).unwrap();
    assert_eq!(scene_provenance["derived_from"], serde_json::json!([canonical(&textures)]));

    let shards = |scene: u32| {
        let out = dir.join(format!("shards-{scene}"));
        let (ok, _, err) = common::run_cli(
            &["make-training-data", "--dataset", "7scenes", "--path", &s(&scene_folder(&scenes, scene)), "--out", &s(&out), "--samples-per-frame", "1"],
            &[],
        );
        assert!(ok, "{err}");
        out
    };
    let (val, train) = (shards(0), shards(1));
    let index: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(train.join("index.json")).unwrap()).unwrap();
    assert_eq!(index["provenance"]["source"], serde_json::json!(canonical(&scene_folder(&scenes, 1))));
    assert_eq!(index["provenance"]["derived_from"], serde_json::json!([canonical(&textures)]));

    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights_tools/provenance.py");
    let check = |extra: &[&str]| {
        let out = std::process::Command::new("python3")
            .arg(&script)
            .args(["--train", &s(&train), "--val"])
            .args(extra)
            .output()
            .expect("python3 (the CI installs it; weights_tools/provenance.py needs only its standard library)");
        (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    // Two scenes of one run share textures but not sources: allowed.
    assert_eq!(check(&[&s(&val)]).0, Some(0));
    // The textures' folder, or a folder above it, held out: refused, naming it.
    for held_out in [&textures, &dir.join("held_out")] {
        let (code, err) = check(&[&s(&val), "--holdout", &s(held_out)]);
        assert_eq!(code, Some(1), "{err}");
        assert!(err.contains("derived from") && err.contains(&canonical(held_out)), "{err}");
    }
    // Validating on the training shards' own source: refused.
    let (code, err) = check(&[&s(&train)]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("made from") && err.contains(&canonical(&scene_folder(&scenes, 1))), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
