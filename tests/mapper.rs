//! The mapper thread: a producer thread submitting windows faster than the mapper sustains (the
//! queue coalesces, nothing is lost, every keyframe gets depth), results and mesh on request, bad
//! submissions rejected with the mapper still usable. Uses the 64x48 fixture network for speed.

mod common;

use std::path::Path;

use codemapping::fusion::Mesh;
use codemapping::fusion::{BlockConfig, TsdfConfig, VolumeConfig};
use codemapping::keyframe::{GrayImage, Intrinsics, Keyframe, Observation, Pose};
use codemapping::mapper::{Mapper, MapperEvent, MapperOptions, MapperReport, Refinement, WindowSubmission};
use codemapping::net::Weights;
use codemapping::optim::gauss_newton::GaussNewtonOptions;
use common::Rng;
use glam::{DQuat, DVec3};

fn weights() -> Weights {
    Weights::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net_small.safetensors")).unwrap()
}

/// Defaults with refinement forced on: the fixture network's code has no per-pixel basis, so
/// `Auto` would skip it, and these tests are about the refining mapper.
fn refining(volume: VolumeConfig) -> MapperOptions {
    MapperOptions { refinement: Refinement::Always, ..MapperOptions::new(volume) }
}

fn options() -> MapperOptions {
    refining(VolumeConfig::Dense(TsdfConfig::covering([-1.5, -1.2, 0.5], [1.5, 1.2, 3.5], 0.05, 3.0).unwrap()))
}

/// Keyframe `i` of a camera sliding along x in front of a textured wall at z = 2 m, with sparse
/// points on the wall (shared landmark ids, so that neighbouring keyframes match).
fn keyframe(i: u64, rng: &mut Rng) -> Keyframe {
    let (w, h) = (80u32, 60u32);
    let k = Intrinsics::new(70.0, 70.0, 39.5, 29.5, w, h).unwrap();
    let cx = 0.02 * i as f64;
    let pose = Pose::from_quat_translation(DQuat::from_rotation_y(0.01 * i as f64), DVec3::new(cx, 0.0, 0.0)).unwrap();
    let gray = GrayImage { width: w, height: h, data: (0..w * h).map(|p| 0.5 + 0.4 * (((p % w) as f32 + cx as f32 * 35.0) * 0.3).sin()).collect() };
    let observations = (0..120u64)
        .filter_map(|l| {
            let world = DVec3::new(-1.0 + 0.05 * (l % 40) as f64, -0.6 + 0.4 * (l / 40) as f64, 2.0);
            let pc = pose.inverse().transform_point(world);
            let uv = k.project(pc)?;
            k.contains(uv.x, uv.y).then(|| Observation {
                u: uv.x as f32,
                v: uv.y as f32,
                depth_z: pc.z as f32,
                reprojection_error_px: rng.uniform(0.2, 2.0),
                landmark_id: l,
            })
        })
        .collect();
    let covisibility = (i.saturating_sub(3)..i).map(|j| (j, 100)).collect();
    Keyframe { id: i, timestamp: i as f64 * 0.1, intrinsics: k, pose, gray, observations, covisibility }
}

#[test]
fn a_fast_producer_loses_nothing() {
    let mut rng = Rng::fresh("a_fast_producer_loses_nothing");
    let keyframes: Vec<Keyframe> = (0..24).map(|i| keyframe(i, &mut rng)).collect();
    let mapper = Mapper::new(weights(), options()).unwrap();
    let producer = std::thread::spawn(move || {
        let mut mapper = mapper;
        for kf in keyframes {
            let id = kf.id;
            let window: Vec<u64> = (id.saturating_sub(3)..=id).collect();
            mapper.submit(WindowSubmission { new_keyframes: vec![kf], window }).unwrap();
        }
        mapper
    });
    let mapper = producer.join().unwrap();
    let mesh = mapper.extract_mesh().unwrap();
    mapper.flush();
    let final_mesh = mapper.extract_mesh().unwrap();
    let events: Vec<MapperEvent> = mapper.events().try_iter().collect();
    let report = mapper.finish().unwrap();
    let s = &report.stats;
    assert_eq!(s.windows_submitted, 24);
    assert_eq!(s.windows_processed + s.windows_coalesced + s.windows_failed, 24, "{s:?}");
    assert_eq!(s.windows_failed, 0, "{s:?} {:?}", report.failures);
    assert!(s.windows_coalesced > 0, "the producer never got ahead of the mapper: {s:?}");
    assert_eq!(s.keyframes_submitted, 24);
    assert_eq!(s.keyframes_predicted, 24, "{s:?}");
    assert!(report.failed.is_empty());
    let ids: Vec<u64> = report.done.iter().map(|d| d.0).collect();
    assert_eq!(ids, (0..24).collect::<Vec<_>>(), "every keyframe has depth");
    assert!(report.done.iter().any(|d| d.1 > 0), "some keyframe was refined");
    assert!(s.refinements > 0);
    assert!(events.iter().all(|e| matches!(e, MapperEvent::Depth { .. })), "{events:?}");
    assert!(mesh.positions.iter().flatten().all(|v| v.is_finite()));
    // After the queue is drained the mesh has a surface, inside the volume. (The fixture network has
    // random weights, so where in the volume its surface lies says nothing about the wall.)
    assert!(!final_mesh.triangles.is_empty(), "nothing was fused into a mesh");
    let inside = |p: &[f32; 3]| (-1.55..1.55).contains(&p[0]) && (-1.25..1.25).contains(&p[1]) && (0.45..3.55).contains(&p[2]);
    assert!(final_mesh.positions.iter().all(inside), "a vertex outside the volume");
}

#[test]
fn results_on_request_and_bad_submissions() {
    let mut rng = Rng::fresh("results_on_request_and_bad_submissions");
    // This one fuses into voxel blocks (the other test into a dense grid).
    let blocks = BlockConfig { voxel_size: 0.04, truncation: 0.16, max_blocks: 2048 };
    let mut mapper = Mapper::new(weights(), refining(VolumeConfig::Blocks(blocks))).unwrap();
    let (k0, k1) = (keyframe(0, &mut rng), keyframe(1, &mut rng));
    mapper.submit(WindowSubmission { new_keyframes: vec![k0.clone()], window: vec![0] }).unwrap();
    let bad = |m: &mut Mapper, s: WindowSubmission, want: &str| {
        let err = m.submit(s).unwrap_err().to_string();
        assert!(err.contains(want), "{err} (expected '{want}')");
    };
    bad(&mut mapper, WindowSubmission { new_keyframes: vec![k0.clone()], window: vec![0] }, "submitted before");
    bad(&mut mapper, WindowSubmission { new_keyframes: vec![], window: vec![7, 0] }, "keyframe 7 is unknown");
    bad(&mut mapper, WindowSubmission { new_keyframes: vec![], window: vec![] }, "1 to 8");
    bad(&mut mapper, WindowSubmission { new_keyframes: vec![], window: vec![0, 0] }, "listed twice");
    let mut broken = k1.clone();
    broken.observations[0].depth_z = f32::NAN;
    bad(&mut mapper, WindowSubmission { new_keyframes: vec![broken], window: vec![0, 1] }, "keyframe 1 observation 0");
    // Still usable: the valid keyframe goes through and is refined with keyframe 0.
    mapper.submit(WindowSubmission { new_keyframes: vec![k1], window: vec![0, 1] }).unwrap();
    let report = {
        let m = mapper;
        let d = loop {
            if let Some(d) = m.depth(1).filter(|d| d.revision >= 1) {
                break d;
            }
            m.events().recv_timeout(std::time::Duration::from_secs(120)).expect("the mapper answers");
        };
        assert_eq!((d.intrinsics.width, d.intrinsics.height), (64, 48), "maps at the network resolution");
        assert_eq!(d.depth.len(), 64 * 48);
        assert!(d.depth.iter().all(|v| v.is_finite() && *v >= 0.0));
        assert!(d.uncertainty.iter().zip(&d.depth).all(|(u, v)| u.is_finite() && (*v == 0.0 || *u > 0.0)));
        let mesh = m.extract_mesh().unwrap();
        assert!(mesh.triangles.len() > 100, "{} triangles from the block volume", mesh.triangles.len());
        m.finish().unwrap()
    };
    assert_eq!(report.done, vec![(0, 1), (1, 1)]);
    assert_eq!(report.stats.windows_processed, 2);
}

/// The same windows, processed in the same order (flush after each), give byte-identical depth
/// maps and meshes in two mappers (two devices): no float atomics, fixed reduction orders. Which
/// windows a live mapper coalesces depends on timing, by design; this is the guarantee beneath it.
#[test]
fn the_same_input_gives_the_same_bytes() {
    let mut rng = Rng::fresh("the_same_input_gives_the_same_bytes");
    let keyframes: Vec<Keyframe> = (0..6).map(|i| keyframe(i, &mut rng)).collect();
    let run = || {
        let blocks = BlockConfig { voxel_size: 0.04, truncation: 0.16, max_blocks: 2048 };
        let mut mapper = Mapper::new(weights(), refining(VolumeConfig::Blocks(blocks))).unwrap();
        for kf in &keyframes {
            let window: Vec<u64> = (kf.id.saturating_sub(2)..=kf.id).collect();
            mapper.submit(WindowSubmission { new_keyframes: vec![kf.clone()], window }).unwrap();
            mapper.flush();
        }
        let depths: Vec<Vec<u32>> = (0..6).map(|id| mapper.depth(id).unwrap().depth.iter().map(|v| v.to_bits()).collect()).collect();
        let mesh = codemapping::fusion::ply::ply_bytes(&mapper.extract_mesh().unwrap());
        mapper.finish().unwrap();
        (depths, mesh)
    };
    let (a, b) = (run(), run());
    assert!(a.1.len() > 1000, "an empty mesh proves nothing");
    for (id, (x, y)) in a.0.iter().zip(&b.0).enumerate() {
        assert!(x == y, "keyframe {id}: depth bytes differ between runs");
    }
    assert!(a.1 == b.1, "mesh bytes differ between runs");
}

/// Submits `keyframes` one window each (the keyframe and its 2 predecessors), flushing after each.
/// At keyframe `fault_at`, `fault`: a GPU fault is injected into that window; otherwise that
/// window holds the keyframe alone (the fault-free reference: fused, not refined). Returns every
/// keyframe's depth bits (None once frozen), the mesh and the report.
fn run_with_fault(keyframes: &[Keyframe], options: MapperOptions, fault_at: u64, fault: bool) -> (Vec<Option<Vec<u32>>>, Mesh, MapperReport) {
    let mut mapper = Mapper::new(weights(), options).unwrap();
    for kf in keyframes {
        let mut window: Vec<u64> = (kf.id.saturating_sub(2)..=kf.id).collect();
        if kf.id == fault_at {
            if fault {
                mapper.inject_gpu_fault();
            } else {
                window = vec![fault_at];
            }
        }
        mapper.submit(WindowSubmission { new_keyframes: vec![kf.clone()], window }).unwrap();
        mapper.flush();
    }
    let depths = keyframes.iter().map(|kf| mapper.depth(kf.id).map(|d| d.depth.iter().map(|v| v.to_bits()).collect())).collect();
    let mesh = mapper.extract_mesh().unwrap();
    (depths, mesh, mapper.finish().unwrap())
}

/// A GPU fault in a window (injected after its new keyframe is fused, as a device loss would hit)
/// is reported; the mapper recreates its device, re-fuses every keyframe from its host copies and
/// goes on. Everything after is what a run without that window's refinement gives: the same depth
/// bytes (codes survive on the host), and the same mesh up to summation order.
#[test]
fn a_device_fault_is_reported_and_survived() {
    let mut rng = Rng::fresh("a_device_fault_is_reported_and_survived");
    let keyframes: Vec<Keyframe> = (0..6).map(|i| keyframe(i, &mut rng)).collect();
    let blocks = BlockConfig { voxel_size: 0.04, truncation: 0.16, max_blocks: 2048 };
    let run = |fault: bool| run_with_fault(&keyframes, refining(VolumeConfig::Blocks(blocks)), 3, fault);
    let (faulty, reference) = (run(true), run(false));
    assert!(faulty.0.iter().chain(&reference.0).all(Option::is_some), "every keyframe has depth (none is frozen)");
    let report = &faulty.2;
    assert_eq!(report.stats.windows_failed, 1, "{:?}", report.failures);
    let (newest, message) = &report.failures[0];
    assert_eq!(*newest, 3);
    assert!(message.contains("injected device fault") && message.contains("recreated") && message.contains("4 keyframes re-fused"), "{message}");
    assert!(report.failed.is_empty(), "keyframe 3 was fused before the fault");
    assert_eq!(report.done.len(), 6);
    for (id, (a, b)) in faulty.0.iter().zip(&reference.0).enumerate() {
        assert!(a == b, "keyframe {id}: depth differs from the fault-free reference");
    }
    let (ta, tb) = (faulty.1.triangles.len() as f64, reference.1.triangles.len() as f64);
    assert!(tb > 100.0 && (ta - tb).abs() <= 0.02 * tb, "mesh {ta} vs {tb} triangles");
}

/// Beyond `retained_keyframes`, the keyframes least recently in a window are frozen: their host
/// copies go (host memory stays bounded), their fused maps stay in the volume, the final report
/// still lists them, and a window naming one goes on without it.
#[test]
fn old_keyframes_are_frozen_and_host_memory_stays_bounded() {
    let mut rng = Rng::fresh("old_keyframes_are_frozen_and_host_memory_stays_bounded");
    let blocks = BlockConfig { voxel_size: 0.04, truncation: 0.16, max_blocks: 2048 };
    let options = MapperOptions { retained_keyframes: 8, ..refining(VolumeConfig::Blocks(blocks)) };
    let mut mapper = Mapper::new(weights(), options).unwrap();
    let mut one_keyframe_bytes = 0;
    for i in 0..24u64 {
        let window: Vec<u64> = (i.saturating_sub(3)..=i).collect();
        mapper.submit(WindowSubmission { new_keyframes: vec![keyframe(i, &mut rng)], window }).unwrap();
        mapper.flush();
        let s = mapper.stats();
        if i == 0 {
            one_keyframe_bytes = s.host_keyframe_bytes;
        }
        assert!(s.keyframes_retained <= 8, "after keyframe {i}: {s:?}");
        // At most 8 keyframes' copies, each with at most one extra map the snapshot holds.
        assert!(s.host_keyframe_bytes as f64 <= 8.0 * 1.25 * one_keyframe_bytes as f64, "after keyframe {i}: {s:?}");
        assert_eq!(s.keyframes_frozen + s.keyframes_retained, i + 1, "{s:?}");
    }
    let s = mapper.stats();
    assert!(s.keyframes_frozen >= 16 && s.host_snapshot_bytes > 0, "{s:?}");
    assert!(mapper.depth(0).is_none(), "a frozen keyframe's depth is no longer held");
    assert!(mapper.depth(23).is_some());
    let before = mapper.extract_mesh().unwrap();
    // A window naming a frozen keyframe: refined without it.
    let revision = mapper.depth(23).unwrap().revision;
    mapper.submit(WindowSubmission { new_keyframes: vec![], window: vec![0, 22, 23] }).unwrap();
    mapper.flush();
    assert_eq!(mapper.depth(23).unwrap().revision, revision + 1, "keyframe 23 was refined once more");
    let after = mapper.extract_mesh().unwrap();
    // The frozen keyframes' maps are still fused: the left end of the wall, seen only by the
    // first keyframes (the camera slides right 2 cm per keyframe), is still meshed.
    let min_x = |m: &Mesh| m.positions.iter().map(|p| p[0]).fold(f32::INFINITY, f32::min);
    assert!(after.triangles.len() > 100 && (min_x(&after) - min_x(&before)).abs() < 0.04, "{} vs {}", min_x(&after), min_x(&before));
    let report = mapper.finish().unwrap();
    assert_eq!(report.stats.frozen_window_members, 1, "{:?}", report.stats);
    assert_eq!(report.stats.windows_failed, 0, "{:?}", report.failures);
    let ids: Vec<u64> = report.done.iter().map(|d| d.0).collect();
    assert_eq!(ids, (0..24).collect::<Vec<_>>(), "every keyframe is accounted for, frozen ones too");
    assert!(report.done.iter().take(16).all(|d| d.1 >= 1), "frozen keyframes keep their last revision: {:?}", report.done);
}

/// A device fault after keyframes were frozen: the new device's volume starts from the host
/// snapshot (the frozen maps are gone from the host), the keyframes refined or added since are
/// re-fused, and the result matches a fault-free run up to summation order.
#[test]
fn a_device_fault_after_freezing_restores_the_snapshot() {
    let mut rng = Rng::fresh("a_device_fault_after_freezing_restores_the_snapshot");
    let keyframes: Vec<Keyframe> = (0..16).map(|i| keyframe(i, &mut rng)).collect();
    let blocks = BlockConfig { voxel_size: 0.04, truncation: 0.16, max_blocks: 2048 };
    let options = MapperOptions { retained_keyframes: 8, ..refining(VolumeConfig::Blocks(blocks)) };
    let run = |fault: bool| run_with_fault(&keyframes, options.clone(), 13, fault);
    let (faulty, reference) = (run(true), run(false));
    let report = &faulty.2;
    assert_eq!(report.stats.windows_failed, 1, "{:?}", report.failures);
    let message = &report.failures[0].1;
    // Frozen at keyframe 11 down to 6..=11; 10 and 11 refined since, 12 and 13 added since.
    assert!(message.contains("restored from its snapshot and 4 keyframes re-fused"), "{message}");
    assert!(report.stats.keyframes_frozen >= 6 && report.stats.keyframes_frozen == reference.2.stats.keyframes_frozen, "{:?}", report.stats);
    assert_eq!(report.done.len(), 16);
    assert!(faulty.0.iter().filter(|d| d.is_some()).count() >= 6);
    for (id, (a, b)) in faulty.0.iter().zip(&reference.0).enumerate() {
        assert!(a == b, "keyframe {id}: depth (or its being frozen) differs from the fault-free reference");
    }
    // Vertex by vertex: every vertex of one mesh has one of the other within 1 mm (summation
    // order only); a rebuild that lost the frozen maps moves the wall's left end by >= 1 voxel.
    let (a, b) = (&faulty.1, &reference.1);
    assert!(b.triangles.len() > 100);
    for (x, y) in [(a, b), (b, a)] {
        let far = x.positions.iter().filter(|p| y.positions.iter().all(|q| (0..3).map(|i| (p[i] - q[i]).powi(2)).sum::<f32>() > 1e-6)).count();
        assert!(far as f64 <= 0.005 * x.positions.len() as f64, "{far} of {} vertices have no counterpart within 1 mm", x.positions.len());
    }
}

#[test]
fn refinement_is_skipped_for_a_code_without_authority_unless_asked_for() {
    let fixture = |name: &str| Weights::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)).unwrap();
    // (weights, mode, refines): v2-like fixture (no per-pixel basis), v3 fixture (code_basis).
    let cases = [
        ("net_small.safetensors", Refinement::Auto, false),
        ("net_small.safetensors", Refinement::Always, true),
        ("net_small_v3.safetensors", Refinement::Auto, true),
        ("net_small_v3.safetensors", Refinement::Never, false),
    ];
    // The reprojection factor on (the window's defaults leave it off), so that matches are uploaded.
    let reprojection = GaussNewtonOptions { reprojection_weight: 1.0, ..GaussNewtonOptions::window() };
    for (name, mode, refines) in cases {
        let mut mapper = Mapper::new(fixture(name), MapperOptions { refinement: mode, gauss_newton: reprojection, ..options() }).unwrap();
        assert_eq!(mapper.refines(), refines, "{name} {mode:?}: {}", mapper.refinement_note());
        let auto_off = mode == Refinement::Auto && !refines;
        assert_eq!(mapper.refinement_note().contains("no per-pixel basis"), auto_off, "{}", mapper.refinement_note());
        let mut rng = Rng::fresh("refinement_is_skipped");
        for i in 0..3 {
            mapper.submit(WindowSubmission { new_keyframes: vec![keyframe(i, &mut rng)], window: (0..=i).collect() }).unwrap();
            mapper.flush();
        }
        let report = mapper.finish().unwrap();
        assert_eq!(report.stats.windows_processed, 3, "{name} {mode:?}: {:?}", report.failures);
        assert_eq!(report.stats.refinements > 0, refines, "{name} {mode:?}: {:?}", report.stats);
        // Windows [0, 1] and [0, 1, 2]: pairs (0,1), (1,0), then (1,2), (2,1) are new; the first
        // two are not uploaded again.
        assert_eq!(report.stats.pair_matches_uploaded, if refines { 4 } else { 0 }, "{name} {mode:?}: {:?}", report.stats);
        assert_eq!(report.done.len(), 3, "every keyframe has depth either way");
    }
    // With the window's defaults (no reprojection factor) it refines and uploads no matches.
    let mut mapper = Mapper::new(fixture("net_small_v3.safetensors"), options()).unwrap();
    let mut rng = Rng::fresh("refinement_is_skipped, defaults");
    for i in 0..3 {
        mapper.submit(WindowSubmission { new_keyframes: vec![keyframe(i, &mut rng)], window: (0..=i).collect() }).unwrap();
        mapper.flush();
    }
    let report = mapper.finish().unwrap();
    assert!(report.stats.refinements > 0 && report.stats.pair_matches_uploaded == 0, "{:?}", report.stats);
}

/// Once its keyframes are on the GPU, a window uploads none of their data: only the optimisation's
/// constants (per level that iterates: each pair's photometric and geometric factor and the stop
/// gate) and the TSDF's per-integration uniforms (one to remove a keyframe's map, one to
/// add the new one). It reads back the window's maps and codes in one download, and the block
/// volume's state once per map.
#[test]
fn a_window_of_cached_keyframes_uploads_nothing_and_reads_back_once() {
    let volume = VolumeConfig::Blocks(BlockConfig { voxel_size: 0.05, truncation: 0.15, max_blocks: 4096 });
    let mut mapper = Mapper::new(weights(), refining(volume)).unwrap();
    let mut rng = Rng::fresh("a_window_of_cached_keyframes");
    // Per level that iterates: each pair's photometric and geometric constants, each member's
    // point-factor constants (every keyframe here has points) and the stop gate. A level with no
    // iterations builds no system, so it uploads nothing.
    let levels = codemapping::optim::window::WINDOW_ITERATIONS.iter().filter(|&&n| n > 0).count() as u64;
    let window_constants = |members: u64| ((members - 1) * 2 * 2 + members + 1) * levels;
    let mut deltas = Vec::new();
    for i in 0..5u64 {
        let before = mapper.stats().transfers;
        mapper.submit(WindowSubmission { new_keyframes: vec![keyframe(i, &mut rng)], window: (i.saturating_sub(3)..=i).collect() }).unwrap();
        mapper.flush();
        deltas.push(mapper.stats().transfers - before);
    }
    // Window 0 holds one keyframe and is not refined: its input goes up, it is fused once, and
    // its map and code come back, then the volume's state.
    assert_eq!(deltas[0].downloads, 2, "{deltas:?}");
    let new_keyframe_uploads = deltas[0].uploads - 1;
    for (i, d) in deltas.iter().enumerate().skip(1) {
        let members = i.min(3) as u64 + 1;
        // The new keyframe: input and first fusion. Then the window: constants, every member's
        // map removed and added again; its new map, then the whole window's, read back.
        let uploads = new_keyframe_uploads + 1 + window_constants(members) + 2 * members;
        assert_eq!((d.uploads, d.downloads), (uploads, 2 + 1 + members), "window {i}: {deltas:?}");
    }
    // The last window again, all four keyframes cached: nothing of theirs crosses.
    let before = mapper.stats().transfers;
    mapper.submit(WindowSubmission { new_keyframes: vec![], window: (1..=4).collect() }).unwrap();
    mapper.flush();
    let d = mapper.stats().transfers - before;
    assert_eq!((d.uploads, d.downloads), (window_constants(4) + 2 * 4, 1 + 4), "{d:?}");
    let report = mapper.finish().unwrap();
    assert_eq!(report.stats.windows_processed, 6, "{:?}", report.failures);
    assert_eq!(report.stats.refinements, 2 + 3 + 4 + 4 + 4, "{:?}", report.stats);
}
