//! The mapper: a dense-mapping thread beside a SLAM system (DEVELOPERS.md, "Mapper").
//!
//! The SLAM side calls [`Mapper::submit`] with a [`WindowSubmission`]: the keyframes it has not sent
//! before and the window to refine (by id, in time order). `submit` validates and enqueues, and never
//! waits for the GPU: when the bounded queue is full, the oldest pending window is dropped (counted
//! in [`MapperStats::windows_coalesced`]) and its new keyframes move into the incoming submission,
//! so no keyframe is lost. The worker thread owns the GPU. Per keyframe, once: the network's
//! prediction, its image pyramid, and fusion of the zero-code depth into the TSDF volume. Per
//! window: the multi-view code optimisation, then each member's depth is re-fused (its previous
//! map removed, the refined one added). Results are read with [`Mapper::depth`] and announced
//! on [`Mapper::events`]. [`Mapper::finish`] drains the queue and reports every keyframe.
//!
//! Keyframes are held at the network resolution: gray area-resized, intrinsics and observations
//! scaled. Depth maps handed back are at that resolution, with those intrinsics.
//!
//! Host memory is bounded by [`MapperOptions::retained_keyframes`]: beyond it, the keyframes
//! least recently in a window are *frozen*. Their fused maps stay in the volume, but their host
//! copies (image, fused map, code, latest depth) are dropped, so they are never refined again and
//! [`Mapper::depth`] no longer has them. Before freezing, the worker takes a host snapshot of the
//! volume, from which a device-fault rebuild starts (the frozen maps are not needed again).

use std::collections::{HashMap, HashSet, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use crate::fusion::{Mesh, Sign, Volume, VolumeConfig, VolumeSnapshot};
use crate::gpu::common::uncertainty_in_metres;
use crate::gpu::{GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::input::{record_network_input, KeyframeUpload};
use crate::keyframe::{Intrinsics, Keyframe, Pose};
use crate::net::{Network, Weights};
use crate::optim::decode::record_decode_depth;
use crate::optim::gauss_newton::GaussNewtonOptions;
use crate::optim::reprojection::{matches_by_landmark, upload_matches};
use crate::optim::window::{consecutive_pairs, record_optimise_window, KeyframeOnGpu};
use crate::{Error, Result};

/// Largest window accepted (the optimisation's normal equations grow with its square).
pub const MAX_WINDOW: usize = 8;

/// Settings of a [`Mapper`].
#[derive(Clone, Debug)]
pub struct MapperOptions {
    /// The fusion volume.
    pub volume: VolumeConfig,
    /// Pending windows before the oldest is coalesced away (>= 1).
    pub queue_capacity: usize,
    /// Keyframes whose prediction (J, pyramids: ~9 MB each at 256x192) stays on the GPU; an evicted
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
    /// Parses `auto`, `on` or `off` (the CLI's `--refine`).
    pub fn parse(s: &str) -> Result<Refinement> {
        match s {
            "auto" => Ok(Refinement::Auto),
            "on" => Ok(Refinement::Always),
            "off" => Ok(Refinement::Never),
            other => Err(Error::invalid("--refine", format!("'{other}' is not auto, on or off"))),
        }
    }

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
            iterations: vec![4, 8, 15],
            gauss_newton: GaussNewtonOptions { geometric_step: Some(8), prior: 1.0, ..Default::default() },
            max_fusion_depth: 4.0,
            mesh_min_weight: 0.5,
            uncertainty_weight: None,
            retained_keyframes: 128,
            refinement: Refinement::Auto,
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

/// A keyframe as the worker holds it: at the network resolution.
struct Record {
    keyframe: Keyframe,
    /// The depth map currently fused and its per-pixel weights, if any (removed before its
    /// replacement is added; the pose is the keyframe's).
    fused: Option<Arc<FusedMap>>,
    /// This keyframe's map as the volume snapshot holds it (the same `Arc` as `fused` until the
    /// keyframe is refined after the snapshot).
    in_snapshot: Option<Arc<FusedMap>>,
    /// The last window it was in (counting windows processed); the oldest are frozen first.
    last_window: u64,
    revision: u32,
    /// The code as last refined (a host copy: a keyframe predicted again after an eviction or a
    /// device rebuild continues from it, not from zero).
    code: Option<Vec<f32>>,
}

struct FusedMap {
    depth: Vec<f32>,
    weight: Option<Vec<f32>>,
}

impl FusedMap {
    /// Records the map's integration (or removal) as `kf` saw it; returns the uploaded tensors,
    /// which must live until the submit.
    fn record_fusion(&self, ctx: &GpuContext, volume: &mut Volume, rec: &mut Recorder, kf: &Keyframe, sign: Sign) -> Result<(Tensor, Option<Tensor>, Tensor)> {
        let k = kf.intrinsics;
        let shape = Shape::new(1, 1, k.height, k.width);
        let depth = Tensor::upload(ctx, shape, &self.depth)?;
        let weight = self.weight.as_ref().map(|w| Tensor::upload(ctx, shape, w)).transpose()?;
        // The keyframe's own gray image (network resolution, as the map): its intensity is fused too.
        let gray = Tensor::upload(ctx, shape, &kf.gray.data)?;
        volume.record_integrate(ctx, rec, &depth, &self.depth, weight.as_ref(), &gray, &k, &kf.pose, sign)?;
        Ok((depth, weight, gray))
    }

    fn bytes(&self) -> u64 {
        (self.depth.len() + self.weight.as_ref().map_or(0, Vec::len)) as u64 * 4
    }
}

fn same_map(a: &Option<Arc<FusedMap>>, b: &Option<Arc<FusedMap>>) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => Arc::ptr_eq(a, b),
        (None, None) => true,
        _ => false,
    }
}

struct Worker {
    ctx: GpuContext,
    net: Network,
    volume: Volume,
    /// Kept to rebuild the network on a new device after a GPU fault.
    weights: Weights,
    options: MapperOptions,
    /// Why the GPU is unusable (a fault the device could not be recreated after).
    broken: Option<String>,
    records: HashMap<u64, Record>,
    /// The volume as it was when keyframes were last frozen (None: nothing frozen yet).
    snapshot: Option<VolumeSnapshot>,
    /// Windows started so far (the clock of `Record::last_window`).
    windows_started: u64,
    /// GPU-resident predictions, least recently used first.
    on_gpu: HashMap<u64, KeyframeOnGpu>,
    lru: VecDeque<u64>,
    /// Whether windows are refined ([`Refinement::decide`]).
    refines: bool,
}

enum Command {
    Window(WindowSubmission),
    Request(Request),
}

impl Worker {
    /// `refines`: the mapper's [`Refinement::decide`] for these weights.
    fn new(weights: &Weights, options: MapperOptions, refines: bool) -> Result<Worker> {
        let ctx = GpuContext::new()?;
        let net = Network::new(&ctx, weights)?;
        let volume = Volume::new(&ctx, options.volume)?;
        Ok(Worker {
            refines,
            ctx,
            net,
            volume,
            weights: weights.clone(),
            options,
            broken: None,
            records: HashMap::new(),
            snapshot: None,
            windows_started: 0,
            on_gpu: HashMap::new(),
            lru: VecDeque::new(),
        })
    }

    /// After a GPU fault: a new device, network and volume. The volume starts from the host
    /// snapshot (if keyframes were frozen) and every retained keyframe whose fused map differs
    /// from the snapshot's is re-fused from the host's copy (in id order), so the map is what it
    /// was before the faulty window. Cached predictions are dropped (keyframes are predicted
    /// again when needed). Returns how many keyframes were re-fused.
    fn rebuild(&mut self) -> Result<usize> {
        let ctx = GpuContext::new()?;
        let net = Network::new(&ctx, &self.weights)?;
        let mut volume = match &self.snapshot {
            Some(snapshot) => Volume::restore(&ctx, self.options.volume, snapshot)?,
            None => Volume::new(&ctx, self.options.volume)?,
        };
        let mut ids: Vec<u64> = self.records.iter().filter(|(_, r)| !same_map(&r.fused, &r.in_snapshot)).map(|(id, _)| *id).collect();
        ids.sort_unstable();
        for id in &ids {
            let r = &self.records[id];
            let mut rec = ctx.recorder("mapper re-fusion");
            let mut uploads = Vec::new();
            if let Some(old) = &r.in_snapshot {
                uploads.push(old.record_fusion(&ctx, &mut volume, &mut rec, &r.keyframe, Sign::Remove)?);
            }
            if let Some(map) = &r.fused {
                uploads.push(map.record_fusion(&ctx, &mut volume, &mut rec, &r.keyframe, Sign::Add)?);
            }
            rec.try_submit()?;
        }
        self.on_gpu.clear();
        self.lru.clear();
        (self.ctx, self.net, self.volume) = (ctx, net, volume);
        Ok(ids.len())
    }

    fn run(&mut self, shared: &Shared, events: &Sender<MapperEvent>) {
        loop {
            let command = {
                let mut queue = lock(&shared.queue);
                loop {
                    if let Some(r) = queue.requests.pop_front() {
                        queue.busy = true;
                        break Some(Command::Request(r));
                    }
                    if let Some(w) = queue.windows.pop_front() {
                        queue.busy = true;
                        break Some(Command::Window(w));
                    }
                    if queue.shutdown {
                        break None;
                    }
                    queue = shared.wake.wait(queue).unwrap_or_else(|e| e.into_inner());
                }
            };
            let Some(command) = command else {
                shared.idle.notify_all();
                return;
            };
            self.execute(command, shared, events);
            self.record_memory(shared);
            lock(&shared.queue).busy = false;
            shared.idle.notify_all();
        }
    }

    /// Runs one command; a failed window is counted and announced, never propagated.
    fn execute(&mut self, command: Command, shared: &Shared, events: &Sender<MapperEvent>) {
        match command {
            Command::Request(Request::Mesh(reply)) => {
                let mesh = catch_unwind(AssertUnwindSafe(|| self.mesh()))
                    .unwrap_or_else(|_| Err(Error::Gpu("mesh extraction panicked".into())));
                let _ = reply.send(mesh);
            }
            Command::Window(w) => {
                self.windows_started += 1;
                let newest = *w.window.last().expect("windows are not empty");
                let outcome = match &self.broken {
                    Some(why) => Err(Error::Gpu(format!("the GPU is unusable since an earlier fault: {why}"))),
                    None => catch_unwind(AssertUnwindSafe(|| {
                        if shared.inject_fault.swap(false, std::sync::atomic::Ordering::SeqCst) {
                            // Test hook: a fault after the window's new keyframes are fused.
                            for kf in &w.new_keyframes {
                                self.add_keyframe(kf, &w.window, shared, events)?;
                            }
                            return Err(Error::Gpu("injected device fault".into()));
                        }
                        self.process(&w, shared, events)
                    }))
                    .unwrap_or_else(|_| Err(Error::Gpu("window processing panicked".into()))),
                };
                // A GPU fault (device lost, out of memory, a panic inside wgpu) may leave the
                // device and the volume in any state: start over on a new device from the host's
                // copies. If that fails too, every later window is refused with the reason.
                let outcome = match outcome {
                    Err(Error::Gpu(why)) if self.broken.is_none() => match self.rebuild().inspect(|n| log::warn!("codemapping mapper: GPU fault ({why}); device recreated, {n} keyframes re-fused")) {
                        Ok(n) if self.snapshot.is_some() => Err(Error::Gpu(format!("{why}; the device was recreated, the volume restored from its snapshot and {n} keyframes re-fused"))),
                        Ok(n) => Err(Error::Gpu(format!("{why}; the device was recreated and {n} keyframes re-fused"))),
                        Err(e) => {
                            self.broken = Some(e.to_string());
                            Err(Error::Gpu(format!("{why}; recreating the device failed: {e}")))
                        }
                    },
                    other => other,
                };
                match outcome {
                    Ok(()) => lock(&shared.stats).windows_processed += 1,
                    Err(e) => {
                        lock(&shared.stats).windows_failed += 1;
                        let unpredicted = w.new_keyframes.iter().map(|k| k.id).filter(|id| !self.records.get(id).is_some_and(|r| r.fused.is_some()));
                        lock(&shared.failed).extend(unpredicted);
                        lock(&shared.failures).push((newest, e.to_string()));
                        let _ = events.send(MapperEvent::WindowFailed { newest, message: e.to_string() });
                    }
                }
            }
        }
    }

    /// Updates the memory figures of [`MapperStats`].
    fn record_memory(&self, shared: &Shared) {
        let f = std::mem::size_of::<f32>() as u64;
        let mut host = 0u64;
        for r in self.records.values() {
            host += r.keyframe.gray.data.len() as u64 * f + r.keyframe.observations.len() as u64 * std::mem::size_of::<crate::keyframe::Observation>() as u64;
            host += r.fused.as_ref().map_or(0, |m| m.bytes());
            if !same_map(&r.fused, &r.in_snapshot) {
                host += r.in_snapshot.as_ref().map_or(0, |m| m.bytes());
            }
            host += r.code.as_ref().map_or(0, Vec::len) as u64 * f;
        }
        host += lock(&shared.latest).values().map(|d| (d.depth.len() + d.uncertainty.len()) as u64 * f).sum::<u64>();
        let mut stats = lock(&shared.stats);
        stats.gpu_buffers_created = self.ctx.pool.grown();
        stats.gpu_pool_free_bytes = self.ctx.pool.free().1;
        stats.tsdf_blocks = match &self.volume {
            Volume::Blocks(b) => b.allocated() as u64,
            Volume::Dense(_) => 0,
        };
        stats.keyframes_retained = self.records.len() as u64;
        stats.host_keyframe_bytes = host;
        stats.host_snapshot_bytes = self.snapshot.as_ref().map_or(0, VolumeSnapshot::bytes);
    }

    fn mesh(&self) -> Result<Mesh> {
        self.volume.mesh(&self.ctx, self.options.mesh_min_weight)
    }

    /// A new keyframe: held at the network resolution, predicted, fused at code 0.
    fn add_keyframe(&mut self, kf: &Keyframe, window: &[u64], shared: &Shared, events: &Sender<MapperEvent>) -> Result<()> {
        let input = self.net.input_shape();
        let record = Record { keyframe: kf.resized(input.w, input.h)?, fused: None, in_snapshot: None, last_window: self.windows_started, revision: 0, code: None };
        self.records.insert(kf.id, record);
        self.ensure_on_gpu(kf.id, window, shared)?;
        let depth = self.decode(&[kf.id])?.pop().expect("one map");
        self.publish(kf.id, depth, shared, events)
    }

    fn process(&mut self, w: &WindowSubmission, shared: &Shared, events: &Sender<MapperEvent>) -> Result<()> {
        for kf in &w.new_keyframes {
            self.add_keyframe(kf, &w.window, shared, events)?;
        }
        // Frozen keyframes cannot be refined: the window goes on without them.
        let window: Vec<u64> = {
            let frozen = lock(&shared.frozen);
            w.window.iter().copied().filter(|id| !frozen.contains_key(id)).collect()
        };
        lock(&shared.stats).frozen_window_members += (w.window.len() - window.len()) as u64;
        for id in &window {
            if let Some(r) = self.records.get_mut(id) {
                r.last_window = self.windows_started;
            }
        }
        if window.len() >= 2 && self.refines {
            self.refine(&window, shared, events)?;
        }
        self.freeze_old_keyframes(&window, shared)
    }

    /// Optimises the codes of `window` (at least 2 retained keyframes) and re-fuses its maps.
    fn refine(&mut self, window: &[u64], shared: &Shared, events: &Sender<MapperEvent>) -> Result<()> {
        for &id in window {
            self.ensure_on_gpu(id, window, shared)?;
        }
        let members: Vec<&KeyframeOnGpu> = window.iter().map(|id| &self.on_gpu[id]).collect();
        let pairs = consecutive_pairs(members.len());
        let match_tensors: Vec<Option<Tensor>> = pairs
            .iter()
            .map(|&(i, j)| {
                let m = matches_by_landmark(&self.records[&window[i]].keyframe.observations, &self.records[&window[j]].keyframe.observations);
                if m.is_empty() { Ok(None) } else { upload_matches(&self.ctx, &m).map(Some) }
            })
            .collect::<Result<_>>()?;
        let matches: Vec<Option<&Tensor>> = match_tensors.iter().map(|m| m.as_ref()).collect();
        let gn = GaussNewtonOptions { avg_depth: self.net.avg_depth, ..self.options.gauss_newton };
        let mut rec = self.ctx.recorder("mapper window");
        record_optimise_window(&self.ctx, &mut rec, &members, &pairs, &matches, &self.options.iterations, &gn)?;
        rec.try_submit()?;
        let depths = self.decode(window)?;
        for (&id, depth) in window.iter().zip(depths) {
            let code = self.on_gpu[&id].code.download(&self.ctx)?;
            self.records.get_mut(&id).expect("window keyframes are recorded").code = Some(code);
            self.publish(id, depth, shared, events)?;
        }
        lock(&shared.stats).refinements += window.len() as u64;
        Ok(())
    }

    /// Beyond the retention limit, freezes the keyframes least recently in a window (never one
    /// of `window`) down to three quarters of the limit, so that the snapshot (one download of
    /// the volume) is taken once per quarter-limit keyframes. The snapshot comes first: if it
    /// fails, nothing is dropped.
    fn freeze_old_keyframes(&mut self, window: &[u64], shared: &Shared) -> Result<()> {
        let limit = self.options.retained_keyframes;
        if self.records.len() <= limit {
            return Ok(());
        }
        let keep = limit - limit / 4;
        let mut oldest: Vec<(u64, u64)> = self.records.iter().filter(|(id, _)| !window.contains(id)).map(|(id, r)| (r.last_window, *id)).collect();
        oldest.sort_unstable();
        oldest.truncate(self.records.len().saturating_sub(keep));
        let snapshot = self.volume.snapshot(&self.ctx)?;
        // The same lock order as `Mapper::finish`: latest, then frozen.
        let mut latest = lock(&shared.latest);
        let mut frozen = lock(&shared.frozen);
        for &(_, id) in &oldest {
            let record = self.records.remove(&id).expect("listed from the records");
            self.on_gpu.remove(&id);
            self.lru.retain(|&k| k != id);
            latest.remove(&id);
            // A keyframe whose prediction failed is already listed as failed.
            if record.fused.is_some() {
                frozen.insert(id, record.revision);
            }
        }
        for r in self.records.values_mut() {
            r.in_snapshot = r.fused.clone();
        }
        self.snapshot = Some(snapshot);
        drop((latest, frozen));
        lock(&shared.stats).keyframes_frozen += oldest.len() as u64;
        Ok(())
    }

    /// Predicts `id` and builds its pyramid unless it is on the GPU; evicts the least recently
    /// used keyframes outside `keep` beyond the cache size.
    fn ensure_on_gpu(&mut self, id: u64, keep: &[u64], shared: &Shared) -> Result<()> {
        self.lru.retain(|&k| k != id);
        self.lru.push_back(id);
        if self.on_gpu.contains_key(&id) {
            return Ok(());
        }
        let kf = &self.records.get(&id).ok_or_else(|| Error::invalid("window", format!("keyframe {id} is unknown")))?.keyframe;
        let input = Tensor::empty(&self.ctx, self.net.input_shape());
        let upload = KeyframeUpload::new(&self.ctx, &kf.gray, &kf.observations, input.shape.w, input.shape.h)?;
        let mut rec = self.ctx.recorder("mapper keyframe");
        record_network_input(&self.ctx, &mut rec, &upload, self.net.avg_depth, self.net.reproj_avg_px, &input)?;
        let prediction = self.net.record_predict(&self.ctx, &mut rec, &input)?;
        // The pyramid is built from the gray image the input kernel was given: one upload of it.
        let on_gpu = KeyframeOnGpu::record(&self.ctx, &mut rec, kf.pose, kf.intrinsics, &upload.gray, prediction)?;
        rec.try_submit()?;
        if let Some(code) = &self.records[&id].code {
            on_gpu.code.write(&self.ctx, code)?;
        }
        let repredicted = self.records[&id].fused.is_some();
        self.on_gpu.insert(id, on_gpu);
        {
            let mut stats = lock(&shared.stats);
            stats.keyframes_predicted += !repredicted as u64;
            stats.keyframes_repredicted += repredicted as u64;
        }
        while self.on_gpu.len() > self.options.gpu_keyframes {
            let Some(pos) = self.lru.iter().position(|k| !keep.contains(k) && *k != id) else { break };
            let evict = self.lru.remove(pos).expect("position is valid");
            self.on_gpu.remove(&evict);
        }
        Ok(())
    }

    /// Level-0 depth and uncertainty (metres) of keyframes on the GPU at their current codes.
    fn decode(&self, ids: &[u64]) -> Result<Vec<(Vec<f32>, Vec<f32>)>> {
        let a = self.net.avg_depth;
        let mut rec = self.ctx.recorder("mapper decode");
        let mut maps = Vec::new();
        for id in ids {
            let k = &self.on_gpu[id];
            let p0 = &k.prediction.prox0[0];
            let depth = Tensor::empty(&self.ctx, p0.shape);
            record_decode_depth(&self.ctx, &mut rec, p0, &k.prediction.jacobian[0], &k.code, a, &depth)?;
            maps.push((depth, k.prediction.log_b[0].clone()));
        }
        rec.try_submit()?;
        maps.iter()
            .map(|(d, lb)| {
                let depth = d.download(&self.ctx)?;
                let log_b = lb.download(&self.ctx)?;
                let sigma = uncertainty_in_metres(&depth, &log_b, a);
                Ok((depth, sigma))
            })
            .collect()
    }

    /// Replaces the keyframe's fused map with `depth` and publishes it.
    fn publish(&mut self, id: u64, (depth, uncertainty): (Vec<f32>, Vec<f32>), shared: &Shared, events: &Sender<MapperEvent>) -> Result<()> {
        let max = self.options.max_fusion_depth;
        let map = Arc::new(FusedMap {
            depth: depth.iter().map(|&d| if d > 0.0 && d <= max { d } else { 0.0 }).collect(),
            weight: self.options.uncertainty_weight.map(|s0| uncertainty.iter().map(|&s| 1.0 / (1.0 + (s / s0) * (s / s0))).collect()),
        });
        let record = self.records.get_mut(&id).expect("published keyframes are recorded");
        let (k, pose) = (record.keyframe.intrinsics, record.keyframe.pose);
        // Removal and addition in one submit: either both land or (on an error before the
        // submit) neither does, and the record keeps describing the volume.
        let mut rec = self.ctx.recorder("mapper fusion");
        let mut uploads = Vec::new();
        if let Some(old) = &record.fused {
            uploads.push(old.record_fusion(&self.ctx, &mut self.volume, &mut rec, &record.keyframe, Sign::Remove)?);
        }
        uploads.push(map.record_fusion(&self.ctx, &mut self.volume, &mut rec, &record.keyframe, Sign::Add)?);
        rec.try_submit()?;
        drop(uploads);
        let revision = if record.fused.is_some() { record.revision + 1 } else { 0 };
        record.fused = Some(map);
        record.revision = revision;
        let result = KeyframeDepth { id, revision, intrinsics: k, pose, depth, uncertainty };
        lock(&shared.latest).insert(id, Arc::new(result));
        let _ = events.send(MapperEvent::Depth { id, revision });
        Ok(())
    }
}
