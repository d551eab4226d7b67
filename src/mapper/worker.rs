//! The mapper's worker thread: it owns the GPU, runs one command at a time (a window or a
//! request), and turns a failed window into an event instead of an error.

use std::collections::{HashMap, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::mpsc::Sender;
use std::sync::Arc;

use crate::fusion::{record_depth_weights, DepthWeights, Mesh, Sign, Volume, VolumeSnapshot};
use crate::gpu::{GpuContext, Tensor, Transfers};
use crate::keyframe::Keyframe;
use crate::net::{Network, Weights};
use crate::optim::gauss_newton::GaussNewtonOptions;
use crate::optim::window::{consecutive_pairs, refine_window, KeyframeOnGpu};
use crate::{Error, Result};

use super::retention::{same_map, FusedMap, GpuMap, Record};
use super::{lock, KeyframeDepth, MapperEvent, MapperOptions, Request, Shared, WindowSubmission};

pub(super) struct Worker {
    pub(super) ctx: GpuContext,
    pub(super) net: Network,
    pub(super) volume: Volume,
    /// Kept to rebuild the network on a new device after a GPU fault.
    pub(super) weights: Weights,
    pub(super) options: MapperOptions,
    /// Why the GPU is unusable (a fault the device could not be recreated after).
    pub(super) broken: Option<String>,
    pub(super) records: HashMap<u64, Record>,
    /// The volume as it was when keyframes were last frozen (None: nothing frozen yet).
    pub(super) snapshot: Option<VolumeSnapshot>,
    /// Windows started so far (the clock of `Record::last_window`).
    pub(super) windows_started: u64,
    /// GPU-resident predictions, least recently used first.
    pub(super) on_gpu: HashMap<u64, KeyframeOnGpu>,
    /// The device copy of the map each keyframe in `on_gpu` last fused (its `Record::fused`), so
    /// that replacing it uploads nothing. Missing after an eviction: the host copy is uploaded.
    pub(super) fused_on_gpu: HashMap<u64, GpuMap>,
    /// The landmark matches of keyframe pairs (i, j) both on the GPU, uploaded once (None: none).
    pub(super) matches: HashMap<(u64, u64), Option<Tensor>>,
    pub(super) lru: VecDeque<u64>,
    /// Whether windows are refined ([`super::Refinement::decide`]).
    pub(super) refines: bool,
    /// Transfers of the devices replaced after faults (`ctx` counts its own).
    pub(super) earlier_transfers: Transfers,
}

enum Command {
    Window(WindowSubmission),
    Request(Request),
}

impl Worker {
    /// `refines`: the mapper's [`Refinement::decide`] for these weights.
    pub(super) fn new(weights: &Weights, options: MapperOptions, refines: bool) -> Result<Worker> {
        let ctx = GpuContext::new()?;
        let net = super::mapper_network(&ctx, weights, &options)?;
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
            fused_on_gpu: HashMap::new(),
            matches: HashMap::new(),
            lru: VecDeque::new(),
            earlier_transfers: Transfers::default(),
        })
    }

    pub(super) fn run(&mut self, shared: &Shared, events: &Sender<MapperEvent>) {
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
                let mesh = catch_unwind(AssertUnwindSafe(|| self.mesh())).unwrap_or_else(|_| Err(Error::Gpu("mesh extraction panicked".into())));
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
                    Err(Error::Gpu(why)) if self.broken.is_none() => {
                        match self.rebuild().inspect(|n| log::warn!("codemapping mapper: GPU fault ({why}); device recreated, {n} keyframes re-fused")) {
                            Ok(n) if self.snapshot.is_some() => {
                                Err(Error::Gpu(format!("{why}; the device was recreated, the volume restored from its snapshot and {n} keyframes re-fused")))
                            }
                            Ok(n) => Err(Error::Gpu(format!("{why}; the device was recreated and {n} keyframes re-fused"))),
                            Err(e) => {
                                self.broken = Some(e.to_string());
                                Err(Error::Gpu(format!("{why}; recreating the device failed: {e}")))
                            }
                        }
                    }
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
    pub(super) fn record_memory(&self, shared: &Shared) {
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
        stats.transfers = self.earlier_transfers + self.ctx.transfers.snapshot();
    }

    fn mesh(&self) -> Result<Mesh> {
        self.volume.mesh(&self.ctx, self.options.mesh_min_weight)
    }

    /// A new keyframe: held at the network resolution, predicted, fused at code 0.
    fn add_keyframe(&mut self, kf: &Keyframe, window: &[u64], shared: &Shared, events: &Sender<MapperEvent>) -> Result<()> {
        let input = self.net.input_shape();
        let record =
            Record { keyframe: kf.resized(input.w, input.h)?, fused: None, in_snapshot: None, last_window: self.windows_started, revision: 0, code: None };
        self.records.insert(kf.id, record);
        self.ensure_on_gpu(kf.id, window, shared)?;
        let map = self.decode(&[kf.id])?.pop().expect("one map");
        self.publish(kf.id, map, shared, events)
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
        // Matches only feed the reprojection factor (off in the window's defaults).
        let match_tensors = if self.options.gauss_newton.reprojection_weight > 0.0 {
            self.pair_matches(window, shared)?
        } else {
            vec![None; consecutive_pairs(window.len()).len()]
        };
        let matches: Vec<Option<&Tensor>> = match_tensors.iter().map(|m| m.as_ref()).collect();
        let members: Vec<&KeyframeOnGpu> = window.iter().map(|id| &self.on_gpu[id]).collect();
        let gn = GaussNewtonOptions { avg_depth: self.net.avg_depth, ..self.options.gauss_newton };
        refine_window(&self.ctx, &members, &matches, &self.options.iterations, &gn)?;
        let maps = self.decode(window)?;
        for (&id, mut map) in window.iter().zip(maps) {
            self.records.get_mut(&id).expect("window keyframes are recorded").code = Some(std::mem::take(&mut map.code));
            self.publish(id, map, shared, events)?;
        }
        lock(&shared.stats).refinements += window.len() as u64;
        Ok(())
    }

    /// Keyframes on the GPU decoded at their current codes and made ready for fusion there; their
    /// maps and codes come back to the host in one download.
    fn decode(&self, ids: &[u64]) -> Result<Vec<DecodedMap>> {
        let a = self.net.avg_depth;
        let weighted = self.options.uncertainty_weight.is_some();
        let mut rec = self.ctx.recorder("mapper decode");
        let mut maps = Vec::new();
        for id in ids {
            let k = &self.on_gpu[id];
            let depth = k.record_depth(&self.ctx, &mut rec, &self.net)?;
            let fusion = DepthWeights::empty(&self.ctx, &depth);
            record_depth_weights(
                &self.ctx,
                &mut rec,
                &depth,
                &k.prediction.log_b[0],
                a,
                self.options.max_fusion_depth,
                self.options.uncertainty_weight,
                &fusion,
            )?;
            maps.push((depth, fusion, k.code.clone()));
        }
        rec.try_submit()?;
        // The weights cross only when they are not all 1 (without an uncertainty weight).
        let tensors: Vec<&Tensor> = maps
            .iter()
            .flat_map(|(depth, f, code)| [Some(depth), Some(&f.uncertainty), Some(&f.fused_depth), weighted.then_some(&f.weight), Some(code)])
            .flatten()
            .collect();
        let mut host = Tensor::download_all(&self.ctx, &tensors)?.into_iter();
        let mut next = || host.next().expect("one host copy per tensor");
        Ok(maps
            .into_iter()
            .map(|(_, f, _)| {
                let (depth, uncertainty, fused_depth) = (next(), next(), next());
                let weight = weighted.then(&mut next);
                DecodedMap {
                    depth,
                    uncertainty,
                    fused: FusedMap { depth: fused_depth, weight },
                    on_gpu: GpuMap { depth: f.fused_depth, weight: weighted.then_some(f.weight) },
                    code: next(),
                }
            })
            .collect())
    }

    /// Replaces the keyframe's fused map with `map` and publishes it. The keyframe is on the GPU.
    fn publish(&mut self, id: u64, map: DecodedMap, shared: &Shared, events: &Sender<MapperEvent>) -> Result<()> {
        let DecodedMap { depth, uncertainty, fused, on_gpu, .. } = map;
        let fused = Arc::new(fused);
        let record = self.records.get_mut(&id).expect("published keyframes are recorded");
        let (k, pose) = (record.keyframe.intrinsics, record.keyframe.pose);
        let gray = &self.on_gpu[&id].gray;
        let old = match (self.fused_on_gpu.get(&id), &record.fused) {
            (Some(old), _) => Some(old.clone()),
            (None, Some(old)) => Some(old.upload(&self.ctx, &record.keyframe)?),
            (None, None) => None,
        };
        // Removal and addition in one submit: on an error before the submit neither lands, and
        // the record keeps describing the volume.
        let mut rec = self.ctx.recorder("mapper fusion");
        if let Some(old) = &old {
            old.record_fusion(&self.ctx, &mut self.volume, &mut rec, gray, &record.keyframe, Sign::Remove)?;
        }
        on_gpu.record_fusion(&self.ctx, &mut self.volume, &mut rec, gray, &record.keyframe, Sign::Add)?;
        rec.try_submit()?;
        if let Err(refused) = self.volume.check(&self.ctx) {
            // The new map changed nothing but the old one was removed: it goes back (its blocks
            // exist, so the volume takes it), and the record still describes the volume.
            if let Some(old) = &old {
                let mut rec = self.ctx.recorder("mapper fusion, old map back");
                old.record_fusion(&self.ctx, &mut self.volume, &mut rec, gray, &record.keyframe, Sign::Add)?;
                rec.try_submit()?;
                if self.volume.check(&self.ctx).is_err() {
                    record.fused = None;
                    self.fused_on_gpu.remove(&id);
                    return Err(refused);
                }
                self.fused_on_gpu.insert(id, old.clone());
            }
            return Err(refused);
        }
        let revision = if record.fused.is_some() { record.revision + 1 } else { 0 };
        record.fused = Some(fused);
        record.revision = revision;
        self.fused_on_gpu.insert(id, on_gpu);
        let result = KeyframeDepth { id, revision, intrinsics: k, pose, depth, uncertainty };
        lock(&shared.latest).insert(id, Arc::new(result));
        let _ = events.send(MapperEvent::Depth { id, revision });
        Ok(())
    }
}

/// A keyframe's depth at its current code: what is published (depth and uncertainty in metres),
/// the map fused (host and device copies of the same values) and the code.
struct DecodedMap {
    depth: Vec<f32>,
    uncertainty: Vec<f32>,
    fused: FusedMap,
    on_gpu: GpuMap,
    code: Vec<f32>,
}
