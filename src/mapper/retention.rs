//! Retention: what the worker keeps of each keyframe on the host, freezing the keyframes least
//! recently in a window once the limit is reached, and rebuilding the device from the host's
//! copies after a GPU fault.

use std::sync::Arc;

use crate::fusion::{Sign, Volume};
use crate::gpu::{GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::Keyframe;
use crate::Result;

use super::{lock, Shared, Worker};

/// A keyframe as the worker holds it: at the network resolution.
pub(super) struct Record {
    pub(super) keyframe: Keyframe,
    /// The depth map currently fused and its per-pixel weights, if any (removed before its
    /// replacement is added; the pose is the keyframe's).
    pub(super) fused: Option<Arc<FusedMap>>,
    /// This keyframe's map as the volume snapshot holds it (the same `Arc` as `fused` until the
    /// keyframe is refined after the snapshot).
    pub(super) in_snapshot: Option<Arc<FusedMap>>,
    /// The last window it was in (counting windows processed); the oldest are frozen first.
    pub(super) last_window: u64,
    pub(super) revision: u32,
    /// The code as last refined (a host copy: a keyframe predicted again after an eviction or a
    /// device rebuild continues from it, not from zero).
    pub(super) code: Option<Vec<f32>>,
}

pub(super) struct FusedMap {
    pub(super) depth: Vec<f32>,
    pub(super) weight: Option<Vec<f32>>,
}

/// A fused map on the device, as the volume was given it: fusing it again with sign -1 removes it.
#[derive(Clone)]
pub(super) struct GpuMap {
    pub(super) depth: Tensor,
    pub(super) weight: Option<Tensor>,
}

impl GpuMap {
    /// Records the map's integration (or removal) as `kf` saw it, with `gray` (`kf`'s image on the
    /// device) for the volume's intensity.
    pub(super) fn record_fusion(&self, ctx: &GpuContext, volume: &mut Volume, rec: &mut Recorder, gray: &Tensor, kf: &Keyframe, sign: Sign) -> Result<()> {
        volume.record_integrate(ctx, rec, &self.depth, self.weight.as_ref(), gray, &kf.intrinsics, &kf.pose, sign)
    }
}

impl FusedMap {
    /// The host copy back on the device (after an eviction from the GPU cache or a device rebuild).
    /// Keep it until the submit of the fusion that reads it: a dropped upload goes back to the
    /// buffer pool, and a later output of the same size could take and overwrite it first.
    pub(super) fn upload(&self, ctx: &GpuContext, kf: &Keyframe) -> Result<GpuMap> {
        let k = kf.intrinsics;
        let shape = Shape::new(1, 1, k.height, k.width);
        let depth = Tensor::upload(ctx, shape, &self.depth)?;
        let weight = self.weight.as_ref().map(|w| Tensor::upload(ctx, shape, w)).transpose()?;
        Ok(GpuMap { depth, weight })
    }

    pub(super) fn bytes(&self) -> u64 {
        (self.depth.len() + self.weight.as_ref().map_or(0, Vec::len)) as u64 * 4
    }
}

pub(super) fn same_map(a: &Option<Arc<FusedMap>>, b: &Option<Arc<FusedMap>>) -> bool {
    match (a, b) {
        (Some(a), Some(b)) => Arc::ptr_eq(a, b),
        (None, None) => true,
        _ => false,
    }
}

impl Worker {
    /// After a GPU fault: a new device, network and volume. The volume starts from the host
    /// snapshot (if keyframes were frozen) and every retained keyframe whose fused map differs
    /// from the snapshot's is re-fused from the host's copy (in id order), so the map is what it
    /// was before the faulty window. Cached predictions are dropped (keyframes are predicted
    /// again when needed). Returns how many keyframes were re-fused.
    pub(super) fn rebuild(&mut self) -> Result<usize> {
        let ctx = GpuContext::new()?;
        let net = super::mapper_network(&ctx, &self.weights, &self.options)?;
        let mut volume = match &self.snapshot {
            Some(snapshot) => Volume::restore(&ctx, self.options.volume, snapshot)?,
            None => Volume::new(&ctx, self.options.volume)?,
        };
        let mut ids: Vec<u64> = self.records.iter().filter(|(_, r)| !same_map(&r.fused, &r.in_snapshot)).map(|(id, _)| *id).collect();
        ids.sort_unstable();
        for id in &ids {
            let r = &self.records[id];
            let mut rec = ctx.recorder("mapper re-fusion");
            let k = r.keyframe.intrinsics;
            let gray = Tensor::upload(&ctx, Shape::new(1, 1, k.height, k.width), &r.keyframe.gray.data)?;
            // Held until the submit (`FusedMap::upload`).
            let mut uploads = Vec::new();
            for (map, sign) in [(&r.in_snapshot, Sign::Remove), (&r.fused, Sign::Add)] {
                if let Some(map) = map {
                    let on_gpu = map.upload(&ctx, &r.keyframe)?;
                    on_gpu.record_fusion(&ctx, &mut volume, &mut rec, &gray, &r.keyframe, sign)?;
                    uploads.push(on_gpu);
                }
            }
            rec.try_submit()?;
            volume.check(&ctx)?;
        }
        self.on_gpu.clear();
        self.fused_on_gpu.clear();
        self.matches.clear();
        self.lru.clear();
        self.earlier_transfers = self.earlier_transfers + self.ctx.transfers.snapshot();
        (self.ctx, self.net, self.volume) = (ctx, net, volume);
        Ok(ids.len())
    }

    /// Beyond the retention limit, freezes the keyframes least recently in a window (never one
    /// of `window`) down to three quarters of the limit, so that the snapshot (one download of
    /// the volume) is taken once per quarter-limit keyframes. The snapshot comes first: if it
    /// fails, nothing is dropped.
    pub(super) fn freeze_old_keyframes(&mut self, window: &[u64], shared: &Shared) -> Result<()> {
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
            self.drop_from_gpu(id);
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
}
