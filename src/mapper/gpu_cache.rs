//! The worker's GPU cache: each keyframe's network input, prediction and pyramid, built once and
//! kept for up to `MapperOptions::gpu_keyframes` keyframes, least recently used evicted first.

use crate::optim::window::KeyframeOnGpu;
use crate::{Error, Result};

use super::{lock, Shared, Worker};

impl Worker {
    /// Predicts `id` and builds its pyramid unless it is on the GPU; evicts the least recently
    /// used keyframes outside `keep` beyond the cache size.
    pub(super) fn ensure_on_gpu(&mut self, id: u64, keep: &[u64], shared: &Shared) -> Result<()> {
        self.lru.retain(|&k| k != id);
        self.lru.push_back(id);
        if self.on_gpu.contains_key(&id) {
            return Ok(());
        }
        let kf = &self.records.get(&id).ok_or_else(|| Error::invalid("window", format!("keyframe {id} is unknown")))?.keyframe;
        let mut rec = self.ctx.recorder("mapper keyframe");
        let on_gpu = KeyframeOnGpu::prepare(&self.ctx, &mut rec, &self.net, kf)?;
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
}
