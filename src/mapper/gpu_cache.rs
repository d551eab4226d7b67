//! The worker's GPU cache, for up to `MapperOptions::gpu_keyframes` keyframes (least recently
//! used evicted first): each one's network input, prediction and pyramid (only the zero-code
//! prediction when the mapper does not refine), built once, and the map it last fused; and the
//! landmark matches of pairs of them, uploaded once.

use crate::gpu::Tensor;
use crate::optim::window::{consecutive_pairs, upload_matches_of, KeyframeOnGpu};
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
        // A mapper that does not refine needs no Jacobian and no pyramid: half the GPU time.
        let on_gpu = if self.refines {
            KeyframeOnGpu::prepare(&self.ctx, &mut rec, &self.net, kf, &self.options.iterations)?
        } else {
            KeyframeOnGpu::prepare_for_fusion(&self.ctx, &mut rec, &self.net, kf)?
        };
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
            let evict = self.lru[pos];
            self.drop_from_gpu(evict);
        }
        Ok(())
    }

    /// Drops a keyframe's GPU data, its fused map's device copy and the matches of its pairs.
    pub(super) fn drop_from_gpu(&mut self, id: u64) {
        self.on_gpu.remove(&id);
        self.fused_on_gpu.remove(&id);
        self.lru.retain(|&k| k != id);
        self.matches.retain(|&(i, j), _| i != id && j != id);
    }

    /// The landmark matches of the window's consecutive pairs, each uploaded the first time the
    /// pair is in a window while both keyframes are on the GPU.
    pub(super) fn pair_matches(&mut self, window: &[u64], shared: &Shared) -> Result<Vec<Option<Tensor>>> {
        consecutive_pairs(window.len())
            .into_iter()
            .map(|(i, j)| {
                let key = (window[i], window[j]);
                if let Some(m) = self.matches.get(&key) {
                    return Ok(m.clone());
                }
                let tensor = upload_matches_of(&self.ctx, &self.records[&key.0].keyframe, &self.records[&key.1].keyframe)?;
                lock(&shared.stats).pair_matches_uploaded += tensor.is_some() as u64;
                self.matches.insert(key, tensor.clone());
                Ok(tensor)
            })
            .collect()
    }
}
