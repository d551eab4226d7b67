//! Soak: a long synthetic stream of keyframes through the Mapper (embedded weights, 256x192,
//! voxel blocks), bounded in time, sampling host and GPU memory. Ignored by `cargo test`; run on
//! demand (benches/RESULTS.md has a run):
//!
//! ```text
//! CODEMAPPING_SOAK_SECONDS=900 CODEMAPPING_SOAK_CSV=soak.csv cargo test --test soak -- --ignored --nocapture
//! ```
//!
//! `CODEMAPPING_SOAK_RETAINED` (default 24) sets [`MapperOptions::retained_keyframes`] low, so that
//! keyframes start being frozen within minutes on lavapipe.
//!
//! The camera circles inside a textured box room (one turn per [`TURN`] keyframes), so the
//! observed volume stops growing after the first turn. The producer submits each keyframe with
//! the window of its 3 predecessors as soon as the mapper has at most one window pending (the
//! mapper's own rate). Checked at the end: every keyframe is accounted for, GPU buffers stop being
//! created after the first turn, the pool's free bytes stay bounded, the TSDF block count grows
//! only with the observed volume, and host memory is flat: the retained keyframes' copies stop
//! growing once the retention limit is reached, and so does the process's RSS (DEVELOPERS.md,
//! "Mapper").

use std::io::Write;
use std::time::{Duration, Instant};

use codemapping::fusion::{BlockConfig, VolumeConfig};
use codemapping::keyframe::{GrayImage, Intrinsics, Keyframe, Observation, Pose};
use codemapping::mapper::{Mapper, MapperOptions, MapperStats, WindowSubmission};
use glam::{DQuat, DVec3};

/// Keyframes per turn of the camera.
const TURN: u64 = 48;
const ROOM: DVec3 = DVec3::new(2.0, 1.2, 2.0); // half extents (m)

fn env_number(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// Host memory from /proc/self/status: (VmRSS, VmHWM) in MiB.
fn rss_mib() -> (f64, f64) {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let field = |name: &str| {
        status.lines().find(|l| l.starts_with(name)).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0) / 1024.0
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn texture(p: DVec3) -> f32 {
    let v = 0.5 + 0.2 * (7.0 * p.x + 3.0 * p.y).sin() * (5.0 * p.z - 2.0 * p.y).cos() + 0.15 * (13.0 * (p.x + p.z)).sin() + 0.1 * (11.0 * p.y).cos();
    v.clamp(0.0, 1.0) as f32
}

/// Distance along `d` from `o` (inside the room) to its wall.
fn to_wall(o: DVec3, d: DVec3) -> f64 {
    let mut t = f64::INFINITY;
    for a in 0..3 {
        if d[a].abs() > 1e-12 {
            let bound = if d[a] > 0.0 { ROOM[a] } else { -ROOM[a] };
            t = t.min((bound - o[a]) / d[a]);
        }
    }
    t
}

/// Landmarks: a fixed grid of points on the room's six walls.
fn landmarks() -> Vec<DVec3> {
    let mut points = Vec::new();
    let step = 0.12;
    for a in 0..3 {
        let (b, c) = ((a + 1) % 3, (a + 2) % 3);
        for sign in [-1.0, 1.0] {
            let nb = (2.0 * ROOM[b] / step) as i32;
            let nc = (2.0 * ROOM[c] / step) as i32;
            for i in 0..nb {
                for j in 0..nc {
                    let mut p = DVec3::ZERO;
                    p[a] = sign * ROOM[a];
                    p[b] = -ROOM[b] + (i as f64 + 0.5) * step;
                    p[c] = -ROOM[c] + (j as f64 + 0.5) * step;
                    points.push(p);
                }
            }
        }
    }
    points
}

/// Keyframe `i`: camera on a circle of 0.4 m, turning once per [`TURN`] keyframes, looking
/// outwards and slightly up and down; gray rendered from the walls' texture, observations the
/// landmarks in view (a convex room hides nothing).
fn keyframe(i: u64, landmarks: &[DVec3]) -> Keyframe {
    let (w, h) = (256u32, 192u32);
    let k = Intrinsics::new(200.0, 200.0, 127.5, 95.5, w, h).unwrap();
    let angle = std::f64::consts::TAU * (i % TURN) as f64 / TURN as f64;
    let centre = DVec3::new(0.4 * angle.cos(), 0.1 * (3.0 * angle).sin(), 0.4 * angle.sin());
    let rotation = DQuat::from_rotation_y(-angle) * DQuat::from_rotation_x(0.15 * (2.0 * angle).sin());
    let pose = Pose::from_quat_translation(rotation, centre).unwrap();
    let r = pose.rotation_matrix();
    let mut data = Vec::with_capacity((w * h) as usize);
    for v in 0..h {
        for u in 0..w {
            let d = r * k.backproject(u as f64, v as f64, 1.0);
            data.push(texture(centre + d * to_wall(centre, d)));
        }
    }
    let inverse = pose.inverse();
    let observations = landmarks
        .iter()
        .enumerate()
        .filter_map(|(id, p)| {
            let pc = inverse.transform_point(*p);
            let uv = k.project(pc)?;
            (pc.z > 0.2 && k.contains(uv.x, uv.y)).then(|| Observation {
                u: uv.x as f32,
                v: uv.y as f32,
                depth_z: pc.z as f32,
                reprojection_error_px: 1.0,
                landmark_id: id as u64,
            })
        })
        .collect();
    let covisibility = (i.saturating_sub(3)..i).map(|j| (j, 100)).collect();
    Keyframe { id: i, timestamp: i as f64 / 10.0, intrinsics: k, pose, gray: GrayImage { width: w, height: h, data }, observations, covisibility }
}

fn pending(s: &MapperStats) -> u64 {
    s.windows_submitted - s.windows_processed - s.windows_coalesced - s.windows_failed
}

#[test]
#[ignore = "long: run on demand (see the module docs)"]
fn soak() {
    std::env::set_var("XDG_RUNTIME_DIR", "/tmp");
    let seconds = env_number("CODEMAPPING_SOAK_SECONDS", 120.0);
    let max_keyframes = env_number("CODEMAPPING_SOAK_KEYFRAMES", 10_000.0) as u64;
    let csv_path = std::env::var("CODEMAPPING_SOAK_CSV").unwrap_or_else(|_| std::env::temp_dir().join("codemapping-soak.csv").display().to_string());
    let mut csv = std::fs::File::create(&csv_path).unwrap();
    writeln!(csv, "elapsed_s,keyframes,windows_processed,windows_coalesced,windows_failed,rss_mib,hwm_mib,gpu_buffers_created,gpu_pool_free_mib,tsdf_blocks,host_keyframe_mib,keyframes_retained,keyframes_frozen,host_snapshot_mib").unwrap();

    let landmarks = landmarks();
    let volume = VolumeConfig::Blocks(BlockConfig { voxel_size: 0.04, truncation: 0.16, max_blocks: 32768 });
    let retained = env_number("CODEMAPPING_SOAK_RETAINED", 24.0) as usize;
    // Refinement on: the soak is about the refining mapper (the fixture's code has no per-pixel basis).
    let options = MapperOptions { retained_keyframes: retained, refinement: codemapping::mapper::Refinement::Always, ..MapperOptions::new(volume) };
    let mut mapper = Mapper::new(codemapping::net::embedded_weights().unwrap(), options).unwrap();
    let start = Instant::now();
    let mut samples: Vec<(u64, f64, MapperStats)> = Vec::new();
    let mut sample = |n: u64, mapper: &Mapper, csv: &mut std::fs::File| {
        let s = mapper.stats();
        let (rss, hwm) = rss_mib();
        let mib = |b: u64| b as f64 / (1 << 20) as f64;
        writeln!(
            csv,
            "{:.1},{n},{},{},{},{rss:.1},{hwm:.1},{},{:.2},{},{:.2},{},{},{:.2}",
            start.elapsed().as_secs_f64(),
            s.windows_processed,
            s.windows_coalesced,
            s.windows_failed,
            s.gpu_buffers_created,
            mib(s.gpu_pool_free_bytes),
            s.tsdf_blocks,
            mib(s.host_keyframe_bytes),
            s.keyframes_retained,
            s.keyframes_frozen,
            mib(s.host_snapshot_bytes)
        )
        .unwrap();
        csv.flush().unwrap();
        eprintln!(
            "{:.0} s: {n} keyframes, RSS {rss:.0} MiB (peak {hwm:.0}), {} GPU buffers, pool free {:.1} MiB, {} blocks, host copies {:.1} MiB",
            start.elapsed().as_secs_f64(),
            s.gpu_buffers_created,
            mib(s.gpu_pool_free_bytes),
            s.tsdf_blocks,
            mib(s.host_keyframe_bytes)
        );
        samples.push((n, rss, s));
    };

    let mut n = 0u64;
    while n < max_keyframes && start.elapsed() < Duration::from_secs_f64(seconds) {
        let kf = keyframe(n, &landmarks);
        let window: Vec<u64> = (n.saturating_sub(3)..=n).collect();
        mapper.submit(WindowSubmission { new_keyframes: vec![kf], window }).unwrap();
        n += 1;
        // At the mapper's rate: at most one window waiting behind the one in progress.
        while pending(&mapper.stats()) > 1 {
            std::thread::sleep(Duration::from_millis(5));
        }
        if n % 8 == 0 {
            mapper.flush();
            sample(n, &mapper, &mut csv);
        }
    }
    mapper.flush();
    sample(n, &mapper, &mut csv);
    let report = mapper.finish().unwrap();
    let elapsed = start.elapsed().as_secs_f64();
    let (_, hwm) = rss_mib();
    eprintln!("soak: {n} keyframes in {elapsed:.0} s ({:.2} s each), peak RSS {hwm:.0} MiB, CSV {csv_path}", elapsed / n as f64);
    eprintln!("soak: {:?}", report.stats);

    // Every keyframe is accounted for.
    let ids: Vec<u64> = report.done.iter().map(|d| d.0).collect();
    assert_eq!(ids, (0..n).collect::<Vec<_>>(), "every keyframe has depth");
    assert!(report.failed.is_empty() && report.failures.is_empty(), "{:?}", report.failures);
    let s = &report.stats;
    assert_eq!(s.keyframes_submitted, n);
    assert_eq!(s.windows_processed + s.windows_coalesced, n, "{s:?}");

    // Memory, from a quarter turn after the first (all shapes seen, the room observed once, and
    // the windows that straddle the two turns done) on.
    let Some(warm) = samples.iter().find(|(k, ..)| *k >= TURN + TURN / 4) else {
        eprintln!("soak: fewer than {} keyframes, no memory check", TURN + TURN / 4);
        return;
    };
    let last = samples.last().unwrap();
    assert_eq!(last.2.gpu_buffers_created, warm.2.gpu_buffers_created, "GPU buffers created after warm-up");
    assert!(samples.iter().all(|(_, _, st)| st.gpu_pool_free_bytes <= 512 << 20), "the pool's free bytes stay bounded");
    assert!(
        last.2.tsdf_blocks as f64 <= warm.2.tsdf_blocks as f64 * 1.10 + 64.0,
        "TSDF blocks {} after the first turn, {} at the end",
        warm.2.tsdf_blocks,
        last.2.tsdf_blocks
    );
    // Host: the retention limit is reached before the warm-up ends (it must be below TURN), so the
    // copies never exceed their peak before it, and RSS stays within allocator noise of it.
    assert!(retained < TURN as usize, "CODEMAPPING_SOAK_RETAINED {retained} must be below {TURN}");
    let peak = |range: &[(u64, f64, MapperStats)]| range.iter().map(|(_, _, st)| st.host_keyframe_bytes).max().unwrap_or(0);
    let split = samples.iter().position(|(k, ..)| *k >= warm.0).expect("warm is a sample");
    let (copies_before, copies_after) = (peak(&samples[..=split]), peak(&samples[split..]));
    let rss_growth = samples[split..].iter().map(|(_, rss, _)| rss - warm.1).fold(f64::MIN, f64::max);
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    eprintln!(
        "soak: after warm-up (keyframe {}), over {} keyframes: RSS at most +{rss_growth:.1} MiB; host copies peak {:.1} MiB before, {:.1} MiB after; {} frozen",
        warm.0,
        n - warm.0,
        mib(copies_before),
        mib(copies_after),
        last.2.keyframes_frozen
    );
    assert!(last.2.keyframes_retained as usize <= retained && last.2.keyframes_frozen > 0, "{:?}", last.2);
    assert!(copies_after as f64 <= 1.05 * copies_before as f64, "host copies grew after warm-up: {} -> {} bytes", copies_before, copies_after);
    assert!(rss_growth <= 48.0, "RSS grew {rss_growth:.1} MiB after warm-up");
}
