//! The mapper: a dense-mapping thread beside a SLAM system (DEVELOPERS.md, "Mapper").
//!
//! The SLAM side calls [`Mapper::submit`] with a [`WindowSubmission`]: the keyframes it has not sent
//! before and the window to refine (by id, in time order). `submit` validates and enqueues, and never
//! waits for the GPU: when the bounded queue is full, the oldest pending window is dropped (counted
//! in [`MapperStats::windows_coalesced`]) and its new keyframes move into the incoming submission,
//! so no keyframe is lost. The worker thread owns the GPU. Per keyframe, once: the network's
//! prediction, its image pyramid, and fusion of the zero-code depth into the TSDF volume. Per
//! window: the multi-view code optimisation, then each member's depth is re-fused (its previous
//! map removed, the refined one added). Depth stays on the GPU from the prediction to the volume;
//! what comes back to the host is the result, once per window ([`MapperStats::transfers`]).
//! Results are read with [`Mapper::depth`] and announced on [`Mapper::events`].
//! [`Mapper::finish`] drains the queue and reports every keyframe.
//!
//! Keyframes are held at the network resolution: gray area-resized, intrinsics and observations
//! scaled. Depth maps handed back are at that resolution, with those intrinsics.
//!
//! Host memory is bounded by [`MapperOptions::retained_keyframes`]: beyond it, the keyframes
//! least recently in a window are *frozen*. Their fused maps stay in the volume, but their host
//! copies (image, fused map, code, latest depth) are dropped, so they are never refined again and
//! [`Mapper::depth`] no longer has them. Before freezing, the worker takes a host snapshot of the
//! volume, from which a device-fault rebuild starts (the frozen maps are not needed again).
//!
//! This file holds the API and the queue; `worker.rs` the worker thread, `gpu_cache.rs` the
//! keyframes it keeps on the GPU, `retention.rs` freezing and the device-fault rebuild.

use std::collections::{HashMap, HashSet, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use crate::fusion::{Mesh, VolumeConfig};
use crate::gpu::{GpuContext, Transfers};
use crate::keyframe::{Intrinsics, Keyframe, Pose};
use crate::net::{Network, Weights};
use crate::optim::gauss_newton::GaussNewtonOptions;
use crate::{Error, Result};

mod gpu_cache;
mod retention;
mod worker;

use worker::Worker;

/// Largest window accepted (the optimisation's normal equations grow with its square).
pub const MAX_WINDOW: usize = 8;

/// Settings of a [`Mapper`].
#[derive(Clone, Debug)]
pub struct MapperOptions {
    /// The fusion volume.
    pub volume: VolumeConfig,
    /// Pending windows before the oldest is coalesced away (>= 1).
    pub queue_capacity: usize,
    /// Keyframes whose prediction (J, pyramids, fused map: ~9 MB each at 256x192) stays on the GPU; an evicted
    /// keyframe that shows up in a later window is predicted again (counted).
    pub gpu_keyframes: usize,
    /// Gauss-Newton iterations per level, fine to coarse.
    pub iterations: Vec<u32>,
    pub gauss_newton: GaussNewtonOptions,
    /// Depth beyond this (m) is not fused (far predictions are the least reliable).
    pub max_fusion_depth: f32,
    /// Voxels with at most this fusion weight are empty for mesh extraction.
    pub mesh_min_weight: f32,
    /// Weight each fused pixel by its predicted uncertainty sigma (m): `1 / (1 + (sigma / s0)^2)`
    /// with `s0` this value; `None`: weight 1. (Not measured yet: off by default.)
    pub uncertainty_weight: Option<f32>,
    /// Keyframes whose host copies are kept (~0.8 MB each at 256x192) and so can still be refined
    /// (>= [`MAX_WINDOW`]). Beyond it, the least recently windowed quarter of this number is frozen
    /// at once (module docs); `usize::MAX`: never freeze.
    pub retained_keyframes: usize,
    /// Whether windows refine their codes; see [`Refinement`].
    pub refinement: Refinement,
    /// Predict each keyframe from its image and from its mirror image, and average
    /// ([`Network::flip_average`]): 0.2-0.6% lower depth error on TUM fr1/rpy (1.2-1.6% on the
    /// validation sets), at twice the network's time per keyframe (weights_tools/MODEL_CARD.md,
    /// session 23).
    pub flip_average: bool,
}

/// The worker's network for `weights`, set up as `options` ask.
fn mapper_network(ctx: &GpuContext, weights: &Weights, options: &MapperOptions) -> Result<Network> {
    let mut net = Network::new(ctx, weights)?;
    net.flip_average = options.flip_average;
    Ok(net)
}

/// Whether the mapper refines each window's codes, or only predicts and fuses (a window of one
/// keyframe is never refined).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Refinement {
    /// Refine when the weights' code has per-pixel authority over depth ([`code_has_authority`]).
    /// The shipped v2 weights have not: their code reaches full resolution through a 16x12 grid,
    /// and refinement changes their depth by 0.0% at ~2 s a window (weights_tools/MODEL_CARD.md).
    #[default]
    Auto,
    Always,
    Never,
}

impl Refinement {
    /// Whether windows are refined with these weights, and why, in words.
    pub fn decide(self, arch: &crate::net::Architecture) -> (bool, &'static str) {
        match self {
            Refinement::Always => (true, "on (asked for)"),
            Refinement::Never => (false, "off (asked for)"),
            Refinement::Auto if code_has_authority(arch) => (true, "on (auto: the code has a per-pixel basis)"),
            Refinement::Auto => (
                false,
                "off (auto: these weights' code has no per-pixel basis; for the shipped v2 weights refining \
                 changed depth by 0.0%, weights_tools/MODEL_CARD.md; --refine on forces it)",
            ),
        }
    }
}

/// Whether the code reaches every pixel of the depth directly: the architecture has a per-pixel
/// code basis (`code_basis`), as v3 does. v2's code goes through a linear layer to a 16x12 grid
/// and is upsampled, so one code moves full-resolution depth only smoothly and very little.
pub fn code_has_authority(arch: &crate::net::Architecture) -> bool {
    arch.nodes.iter().any(|n| matches!(n.op, crate::net::graph::Op::CodeBasis))
}

impl MapperOptions {
    /// Defaults around a given volume.
    pub fn new(volume: VolumeConfig) -> MapperOptions {
        MapperOptions {
            volume,
            queue_capacity: 2,
            gpu_keyframes: 16,
            iterations: crate::optim::window::WINDOW_ITERATIONS.to_vec(),
            gauss_newton: GaussNewtonOptions::window(),
            max_fusion_depth: 4.0,
            mesh_min_weight: 0.5,
            uncertainty_weight: None,
            retained_keyframes: 128,
            refinement: Refinement::Auto,
            flip_average: true,
        }
    }

    fn validate(&self) -> Result<()> {
        self.volume.validate()?;
        if self.queue_capacity == 0 || self.gpu_keyframes < MAX_WINDOW || self.retained_keyframes < MAX_WINDOW {
            return Err(Error::invalid(
                "mapper options",
                format!(
                    "queue capacity {} (>= 1), GPU keyframes {} (>= {MAX_WINDOW}), retained keyframes {} (>= {MAX_WINDOW})",
                    self.queue_capacity, self.gpu_keyframes, self.retained_keyframes
                ),
            ));
        }
        if self.gauss_newton.photometric_step == 0 || self.gauss_newton.geometric_step == Some(0) {
            return Err(Error::invalid("mapper options", "photometric and geometric steps must be at least 1 pixel"));
        }
        if let Some(t) = self.gauss_newton.stop_tolerance.filter(|t| !(t.is_finite() && *t >= 0.0)) {
            return Err(Error::invalid("mapper options", format!("stop tolerance {t} must be finite and >= 0")));
        }
        let gn = &self.gauss_newton;
        if gn.photometric_uncertainty.is_some_and(|s| !(s.is_finite() && s > 0.0))
            || !(gn.photometric_misregistration.is_finite() && gn.photometric_misregistration >= 0.0)
        {
            return Err(Error::invalid(
                "mapper options",
                format!(
                    "photometric uncertainty {:?} must be finite and > 0, misregistration {} pixels finite and >= 0",
                    gn.photometric_uncertainty, gn.photometric_misregistration
                ),
            ));
        }
        if !(self.max_fusion_depth > 0.0 && self.mesh_min_weight >= 0.0) {
            return Err(Error::invalid("mapper options", "max fusion depth must be > 0 and mesh min weight >= 0"));
        }
        if let Some(s0) = self.uncertainty_weight {
            if !(s0.is_finite() && s0 > 0.0) {
                return Err(Error::invalid("mapper options", format!("uncertainty weight scale {s0} must be finite and > 0")));
            }
        }
        Ok(())
    }
}

/// What the SLAM side hands over for one window.
#[derive(Clone, Debug, Default)]
pub struct WindowSubmission {
    /// Keyframes not submitted before (full data; any image size, as long as it matches its
    /// intrinsics).
    pub new_keyframes: Vec<Keyframe>,
    /// The window in time order, newest last: ids submitted now or earlier; consecutive entries
    /// are paired by the factors (`optim::window::select_window` gives this order). One id:
    /// prediction and fusion only.
    pub window: Vec<u64>,
}

/// A keyframe's latest depth.
#[derive(Clone, Debug)]
pub struct KeyframeDepth {
    pub id: u64,
    /// 0 for the single-view prediction, +1 per refinement.
    pub revision: u32,
    /// Intrinsics of the maps (the network resolution).
    pub intrinsics: Intrinsics,
    pub pose: Pose,
    /// Metres, row-major, 0 = invalid.
    pub depth: Vec<f32>,
    /// The network's Laplace scale b converted to metres (`b_p a / p^2`), per pixel.
    pub uncertainty: Vec<f32>,
}

/// What the worker announces.
#[derive(Clone, Debug, PartialEq)]
pub enum MapperEvent {
    /// New depth for a keyframe ([`Mapper::depth`] has it).
    Depth { id: u64, revision: u32 },
    /// A window failed; its keyframes that were never predicted are listed in the final report.
    WindowFailed { newest: u64, message: String },
}

/// Counters, all since creation.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct MapperStats {
    pub windows_submitted: u64,
    pub windows_processed: u64,
    pub windows_coalesced: u64,
    pub windows_failed: u64,
    pub keyframes_submitted: u64,
    pub keyframes_predicted: u64,
    /// Predictions made again for keyframes evicted from the GPU cache.
    pub keyframes_repredicted: u64,
    pub refinements: u64,
    /// Landmark match lists uploaded for the reprojection factor: once per keyframe pair while
    /// both keyframes stay on the GPU, however many windows share the pair.
    pub pair_matches_uploaded: u64,
    /// Keyframes frozen beyond [`MapperOptions::retained_keyframes`].
    pub keyframes_frozen: u64,
    /// Window entries left out because that keyframe was frozen.
    pub frozen_window_members: u64,
    /// Memory after the last command: GPU buffers the pool had to create for kernel outputs (it
    /// grows only while new shapes appear; uploads are not counted), free buffers' bytes held by
    /// the pool, TSDF voxel blocks in use (0 for a dense grid), keyframes retained on the host,
    /// host bytes of their copies (gray, observations, fused depth and weights, the map the
    /// snapshot holds where it differs, code, and the latest depth + uncertainty handed out), and
    /// host bytes of the volume snapshot.
    pub gpu_buffers_created: u64,
    pub gpu_pool_free_bytes: u64,
    pub tsdf_blocks: u64,
    pub keyframes_retained: u64,
    pub host_keyframe_bytes: u64,
    pub host_snapshot_bytes: u64,
    /// Host<->device transfers of the worker (over every device it used). Once a keyframe is on
    /// the GPU, a window uploads nothing of it; it downloads the window's maps and codes once, and
    /// the block volume's state once per map fused.
    pub transfers: Transfers,
}

/// [`Mapper::finish`]'s account of every keyframe submitted.
#[derive(Clone, Debug)]
pub struct MapperReport {
    pub stats: MapperStats,
    /// Keyframes with depth (frozen ones included), and their last revision.
    pub done: Vec<(u64, u32)>,
    /// Keyframes submitted whose window failed before they were predicted.
    pub failed: Vec<u64>,
    /// Every failed window: its newest keyframe and the error.
    pub failures: Vec<(u64, String)>,
}

enum Request {
    Mesh(Sender<Result<Mesh>>),
}

#[derive(Default)]
struct Queue {
    windows: VecDeque<WindowSubmission>,
    requests: VecDeque<Request>,
    shutdown: bool,
    /// The worker is processing a command.
    busy: bool,
}

#[derive(Default)]
struct Shared {
    queue: Mutex<Queue>,
    wake: Condvar,
    /// Signalled whenever the worker finishes a command.
    idle: Condvar,
    latest: Mutex<HashMap<u64, Arc<KeyframeDepth>>>,
    /// Frozen keyframes and their last revision (12 bytes each: what is kept of them).
    frozen: Mutex<HashMap<u64, u32>>,
    stats: Mutex<MapperStats>,
    failed: Mutex<Vec<u64>>,
    failures: Mutex<Vec<(u64, String)>>,
    /// Test hook ([`Mapper::inject_gpu_fault`]).
    inject_fault: std::sync::atomic::AtomicBool,
}

/// The mapper handle (the SLAM side).
pub struct Mapper {
    shared: Arc<Shared>,
    worker: Option<JoinHandle<()>>,
    events: Receiver<MapperEvent>,
    /// Ids submitted so far (the submit side's own record, so validation takes no lock).
    known: HashSet<u64>,
    capacity: usize,
    /// Whether windows are refined, and why ([`Refinement::decide`]).
    refinement: (bool, &'static str),
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic inside the worker is caught per window, so poisoning only follows a bug elsewhere;
    // the data behind the lock stays consistent (every update is a single assignment or push).
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Mapper {
    /// Starts the worker thread: it creates the GPU context and the network from `weights`;
    /// failures (no adapter, bad weights, a volume too large) are returned here.
    pub fn new(weights: Weights, options: MapperOptions) -> Result<Mapper> {
        options.validate()?;
        let capacity = options.queue_capacity;
        let refinement = options.refinement.decide(&weights.arch);
        log::info!("codemapping mapper: refinement {}", refinement.1);
        let shared = Arc::new(Shared::default());
        let (events_tx, events) = channel();
        let (ready_tx, ready_rx) = channel::<Result<()>>();
        let worker_shared = shared.clone();
        let worker = std::thread::Builder::new()
            .name("codemapping-mapper".into())
            .spawn(move || {
                let state = catch_unwind(AssertUnwindSafe(|| Worker::new(&weights, options, refinement.0)))
                    .unwrap_or_else(|_| Err(Error::Gpu("mapper start-up panicked".into())));
                match state {
                    Ok(mut w) => {
                        // The figures of an idle mapper, from the start (the network is uploaded).
                        w.record_memory(&worker_shared);
                        let _ = ready_tx.send(Ok(()));
                        w.run(&worker_shared, &events_tx);
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| Error::Gpu(format!("cannot start the mapper thread: {e}")))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Mapper { shared, worker: Some(worker), events, known: HashSet::new(), capacity, refinement }),
            Ok(Err(e)) => {
                let _ = worker.join();
                Err(e)
            }
            Err(_) => Err(Error::Gpu("the mapper thread stopped during start-up".into())),
        }
    }

    /// Whether windows of two or more keyframes refine their codes ([`MapperOptions::refinement`]).
    pub fn refines(&self) -> bool {
        self.refinement.0
    }

    /// [`Mapper::refines`] in words, with the reason (for a log or the demo's summary).
    pub fn refinement_note(&self) -> &'static str {
        self.refinement.1
    }

    /// Validates and enqueues a window; never waits for the worker. Returns how many pending
    /// windows this call coalesced away (0 or 1).
    pub fn submit(&mut self, submission: WindowSubmission) -> Result<usize> {
        self.validate(&submission)?;
        let new_ids: Vec<u64> = submission.new_keyframes.iter().map(|k| k.id).collect();
        let mut queue = lock(&self.shared.queue);
        if queue.shutdown {
            return Err(Error::invalid("window", "the mapper is shutting down"));
        }
        let mut submission = submission;
        let mut coalesced = 0;
        while queue.windows.len() >= self.capacity {
            // The dropped window's new keyframes move to the next window in line (the oldest one
            // that may refer to them), ahead of that window's own.
            let dropped = queue.windows.pop_front().expect("queue is not empty");
            let next = queue.windows.front_mut().unwrap_or(&mut submission);
            let own = std::mem::replace(&mut next.new_keyframes, dropped.new_keyframes);
            next.new_keyframes.extend(own);
            coalesced += 1;
        }
        queue.windows.push_back(submission);
        drop(queue);
        self.known.extend(new_ids.iter().copied());
        {
            let mut stats = lock(&self.shared.stats);
            stats.windows_submitted += 1;
            stats.windows_coalesced += coalesced as u64;
            stats.keyframes_submitted += new_ids.len() as u64;
        }
        if coalesced > 0 {
            log::debug!("codemapping mapper: behind; {coalesced} pending window coalesced into the newest");
        }
        self.shared.wake.notify_one();
        Ok(coalesced)
    }

    fn validate(&self, s: &WindowSubmission) -> Result<()> {
        let mut fresh = HashSet::new();
        for kf in &s.new_keyframes {
            kf.validate()?;
            // Without a single sparse point the prediction has no metric scale (its interpolation
            // channel is empty) and would be fused as garbage.
            if kf.observations.is_empty() {
                return Err(Error::invalid(format!("keyframe {}", kf.id), "has no observations: at least one sparse point is needed"));
            }
            if self.known.contains(&kf.id) || !fresh.insert(kf.id) {
                return Err(Error::invalid(format!("keyframe {}", kf.id), "was submitted before (ids must be unique)"));
            }
        }
        if s.window.is_empty() || s.window.len() > MAX_WINDOW {
            return Err(Error::invalid("window", format!("{} keyframes, expected 1 to {MAX_WINDOW}", s.window.len())));
        }
        let mut seen = HashSet::new();
        for id in &s.window {
            if !seen.insert(*id) {
                return Err(Error::invalid("window", format!("keyframe {id} is listed twice")));
            }
            if !self.known.contains(id) && !fresh.contains(id) {
                return Err(Error::invalid("window", format!("keyframe {id} is unknown (never submitted)")));
            }
        }
        Ok(())
    }

    /// Test hook: the next window processed fails with a GPU fault after its new keyframes are
    /// fused, as a device loss would (the mapper then recreates its device).
    #[doc(hidden)]
    pub fn inject_gpu_fault(&self) {
        self.shared.inject_fault.store(true, std::sync::atomic::Ordering::SeqCst);
    }

    /// The latest depth of a keyframe, once the worker has predicted it, until it is frozen
    /// ([`MapperOptions::retained_keyframes`]; keep the `Arc` to hold on to it).
    pub fn depth(&self, id: u64) -> Option<Arc<KeyframeDepth>> {
        lock(&self.shared.latest).get(&id).cloned()
    }

    /// Announcements from the worker (new depth, failed windows).
    pub fn events(&self) -> &Receiver<MapperEvent> {
        &self.events
    }

    pub fn stats(&self) -> MapperStats {
        lock(&self.shared.stats).clone()
    }

    /// The mesh of the volume as fused so far; waits for the window in progress.
    pub fn extract_mesh(&self) -> Result<Mesh> {
        let (tx, rx) = channel();
        lock(&self.shared.queue).requests.push_back(Request::Mesh(tx));
        self.shared.wake.notify_one();
        loop {
            match rx.recv_timeout(std::time::Duration::from_millis(200)) {
                Ok(mesh) => return mesh,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) if self.worker.as_ref().is_some_and(|w| !w.is_finished()) => continue,
                Err(_) => return Err(Error::Gpu("the mapper thread has stopped".into())),
            }
        }
    }

    /// Waits until every window submitted so far is processed (offline use, tests); real-time
    /// callers never need it.
    pub fn flush(&self) {
        let mut queue = lock(&self.shared.queue);
        while (!queue.windows.is_empty() || !queue.requests.is_empty() || queue.busy) && self.worker.as_ref().is_some_and(|w| !w.is_finished()) {
            // A timeout, so that a worker that died without signalling cannot hang the caller.
            queue = self.shared.idle.wait_timeout(queue, std::time::Duration::from_millis(200)).unwrap_or_else(|e| e.into_inner()).0;
        }
    }

    /// Processes every pending window, stops the worker and accounts for every keyframe.
    pub fn finish(mut self) -> Result<MapperReport> {
        self.stop()?;
        let latest = lock(&self.shared.latest);
        let mut done: Vec<(u64, u32)> = latest.values().map(|d| (d.id, d.revision)).collect();
        done.extend(lock(&self.shared.frozen).iter().map(|(&id, &revision)| (id, revision)));
        done.sort_unstable();
        let mut failed = lock(&self.shared.failed).clone();
        failed.sort_unstable();
        let failures = lock(&self.shared.failures).clone();
        Ok(MapperReport { stats: lock(&self.shared.stats).clone(), done, failed, failures })
    }

    fn stop(&mut self) -> Result<()> {
        lock(&self.shared.queue).shutdown = true;
        self.shared.wake.notify_all();
        match self.worker.take() {
            Some(w) => w.join().map_err(|_| Error::Gpu("the mapper thread panicked".into())),
            None => Ok(()),
        }
    }
}

impl Drop for Mapper {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}
