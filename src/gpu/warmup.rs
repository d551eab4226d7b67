//! Compiling kernels before their first use. Lavapipe compiles a kernel with LLVM when it is first
//! dispatched, and Mesa keeps the machine code in its disk cache (`~/.cache/mesa_shader_cache_db`, or
//! `MESA_SHADER_CACHE_DIR`): a machine's first keyframe waits minutes for the network's kernels,
//! later runs seconds (benches/RESULTS.md, session 32). [`compile_in_parallel`] compiles a set of
//! kernels on one context per worker, each dispatched once over scratch buffers, so that the cache
//! holds them before a mapper needs them; with the cache off it only costs time.

use std::sync::atomic::{AtomicUsize, Ordering};

use super::{GpuContext, Shape, Tensor};
use crate::{Error, Result};

/// Values in each scratch buffer: 64 KiB, the smallest uniform binding limit wgpu allows, so that
/// one size serves every storage and uniform binding of a kernel.
const SCRATCH_VALUES: u32 = 16384;

/// Compiles each `(key@entry, source)` (as [`super::PipelineCache::sources`] lists a context's
/// kernels) on one of `workers` new contexts (threads), dispatching it
/// once (one workgroup, zeroed scratch buffers) so that the driver compiles it completely.
/// `progress(done, total)` is called after each. A kernel that fails is an error naming it.
pub fn compile_in_parallel(kernels: &[(String, String)], workers: usize, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<()> {
    for (key, _) in kernels {
        if key.rsplit_once('@').is_none() {
            return Err(Error::invalid("kernel to compile", format!("{key}: expected a key ending in @entry")));
        }
    }
    let workers = workers.clamp(1, kernels.len().max(1));
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..workers)
            .map(|_| {
                scope.spawn(|| -> Result<()> {
                    let ctx = GpuContext::new()?;
                    loop {
                        let i = next.fetch_add(1, Ordering::Relaxed);
                        let Some((full_key, source)) = kernels.get(i) else { return Ok(()) };
                        let (key, entry) = full_key.rsplit_once('@').expect("checked above");
                        let kernel = ctx.kernel_entry(key, entry, || source.clone())?;
                        let scratch: Vec<Tensor> = (0..kernel.bindings).map(|_| Tensor::empty(&ctx, Shape::new(1, 1, 1, SCRATCH_VALUES))).collect();
                        let mut rec = ctx.recorder("warm-up");
                        rec.dispatch(&kernel, &scratch.iter().collect::<Vec<_>>(), [1, 1, 1])?;
                        rec.try_submit()?;
                        ctx.wait().map_err(|e| Error::Gpu(format!("kernel {full_key}: {e}")))?;
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1, kernels.len());
                    }
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(Error::Gpu("a warm-up worker panicked".into())))).collect::<Result<Vec<()>>>()
    })?;
    Ok(())
}
