//! Device tensors, the buffer pool they are recycled from, and the host<->device transfer counter.
//!
//! Layout: every tensor is f32 `NCHW`, W fastest, in a storage buffer. A tensor may be a *channel
//! view* into a larger buffer: channels `[channel_offset, channel_offset + c)` of a buffer that holds
//! `channel_stride` channels per batch item. This is how concatenation works without copies:
//! producers write straight into their slice of the concatenated buffer.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use crate::{Error, Result};

use super::GpuContext;

/// Counts every host<->device transfer made through this crate. Later stages prove that
/// keyframe data stays on the GPU by reading this before and after their work.
#[derive(Default, Debug)]
pub struct TransferCounter {
    uploads: AtomicU64,
    upload_bytes: AtomicU64,
    downloads: AtomicU64,
    download_bytes: AtomicU64,
}

/// A snapshot of [`TransferCounter`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Transfers {
    pub uploads: u64,
    pub upload_bytes: u64,
    pub downloads: u64,
    pub download_bytes: u64,
}

impl TransferCounter {
    pub fn snapshot(&self) -> Transfers {
        Transfers {
            uploads: self.uploads.load(Ordering::Relaxed),
            upload_bytes: self.upload_bytes.load(Ordering::Relaxed),
            downloads: self.downloads.load(Ordering::Relaxed),
            download_bytes: self.download_bytes.load(Ordering::Relaxed),
        }
    }
    fn count_upload(&self, bytes: u64) {
        self.uploads.fetch_add(1, Ordering::Relaxed);
        self.upload_bytes.fetch_add(bytes, Ordering::Relaxed);
    }
    fn count_download(&self, bytes: u64) {
        self.downloads.fetch_add(1, Ordering::Relaxed);
        self.download_bytes.fetch_add(bytes, Ordering::Relaxed);
    }
}

impl std::ops::Add for Transfers {
    type Output = Transfers;
    fn add(self, o: Transfers) -> Transfers {
        Transfers {
            uploads: self.uploads + o.uploads,
            upload_bytes: self.upload_bytes + o.upload_bytes,
            downloads: self.downloads + o.downloads,
            download_bytes: self.download_bytes + o.download_bytes,
        }
    }
}

impl std::ops::Sub for Transfers {
    type Output = Transfers;
    fn sub(self, o: Transfers) -> Transfers {
        Transfers {
            uploads: self.uploads - o.uploads,
            upload_bytes: self.upload_bytes - o.upload_bytes,
            downloads: self.downloads - o.downloads,
            download_bytes: self.download_bytes - o.download_bytes,
        }
    }
}

/// Storage buffers recycled by exact size: a network runs the same shapes every keyframe, so after
/// the first keyframe no buffer is allocated.
///
/// Only sizes that kernel outputs have asked for are kept, at most [`POOL_PER_SIZE`] free buffers
/// of each: uploads (which never take a pooled buffer) come in sizes of their own (point and match
/// lists vary per keyframe) and would otherwise pile up for ever, as would the surplus of uploaded
/// depth maps over the outputs of that size. Dropping a buffer is safe while a recorded command
/// still uses it (wgpu keeps it alive until that work is done).
///
/// Free buffers are kept per thread: a buffer dropped while a recording that uses it is not yet
/// submitted must not serve another thread's recording, which may submit first and keep it, as the
/// first recording's commands would then overwrite it when they run. One thread's recordings
/// submit in order, so its own later outputs may take it.
#[derive(Default)]
pub struct BufferPool {
    free: Mutex<HashMap<(std::thread::ThreadId, u64), Vec<wgpu::Buffer>>>,
    /// Sizes requested by [`Tensor::empty`].
    wanted: Mutex<std::collections::HashSet<u64>>,
    allocated: AtomicU64,
    /// Buffers created because no free one of the size was in the pool (uploads not counted).
    grown: AtomicU64,
}

/// Free buffers kept per size (more than a network keeps alive at once of any one shape).
pub const POOL_PER_SIZE: usize = 64;

impl BufferPool {
    fn take(&self, device: &wgpu::Device, bytes: u64) -> wgpu::Buffer {
        self.wanted.lock().unwrap().insert(bytes);
        if let Some(buf) = self.free.lock().unwrap().get_mut(&(std::thread::current().id(), bytes)).and_then(|v| v.pop()) {
            return buf;
        }
        self.grown.fetch_add(1, Ordering::Relaxed);
        self.new_buffer(device, bytes, false)
    }

    fn new_buffer(&self, device: &wgpu::Device, bytes: u64, mapped: bool) -> wgpu::Buffer {
        self.allocated.fetch_add(1, Ordering::Relaxed);
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("tensor"),
            size: bytes,
            // UNIFORM too: conv weights are read through uniform bindings; INDIRECT: dispatch
            // gates (`gpu::gate`) hold workgroup counts.
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::UNIFORM
                | wgpu::BufferUsages::INDIRECT
                | wgpu::BufferUsages::COPY_SRC
                | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: mapped,
        })
    }
    fn give_back(&self, buf: wgpu::Buffer) {
        if !self.wanted.lock().unwrap().contains(&buf.size()) {
            return; // dropped: no kernel output of this size
        }
        let mut free = self.free.lock().unwrap();
        let list = free.entry((std::thread::current().id(), buf.size())).or_default();
        if list.len() < POOL_PER_SIZE {
            list.push(buf);
        }
    }
    /// Buffers created for kernel outputs because the pool had none free of the size: flat once
    /// every shape has been seen (uploads, which always make a buffer, are not counted).
    pub fn grown(&self) -> u64 {
        self.grown.load(Ordering::Relaxed)
    }
    /// Buffers and bytes held free in the pool now.
    pub fn free(&self) -> (usize, u64) {
        let free = self.free.lock().unwrap();
        (free.values().map(Vec::len).sum(), free.iter().map(|((_, size), v)| size * v.len() as u64).sum())
    }
    /// How many buffers were ever created (not recycled).
    pub fn allocated(&self) -> u64 {
        self.allocated.load(Ordering::Relaxed)
    }
}

/// A buffer that goes back to its pool when the last tensor using it drops.
pub struct PooledBuffer {
    buffer: Option<wgpu::Buffer>,
    pool: Arc<BufferPool>,
}

impl PooledBuffer {
    pub fn buffer(&self) -> &wgpu::Buffer {
        self.buffer.as_ref().expect("buffer present until drop")
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if let Some(b) = self.buffer.take() {
            self.pool.give_back(b);
        }
    }
}

/// Shape of an `NCHW` tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Shape {
    pub n: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
}

impl Shape {
    pub const fn new(n: u32, c: u32, h: u32, w: u32) -> Self {
        Shape { n, c, h, w }
    }
    pub fn numel(&self) -> usize {
        self.n as usize * self.c as usize * self.h as usize * self.w as usize
    }
    pub fn hw(&self) -> usize {
        self.h as usize * self.w as usize
    }
}

impl std::fmt::Display for Shape {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "[{}, {}, {}, {}]", self.n, self.c, self.h, self.w)
    }
}

/// A tensor on the device (see the module docs for the layout).
#[derive(Clone)]
pub struct Tensor {
    storage: Arc<PooledBuffer>,
    pub shape: Shape,
    /// First channel of this tensor within its buffer.
    pub channel_offset: u32,
    /// Channels per batch item in the buffer (= `shape.c` unless this is a channel view).
    pub channel_stride: u32,
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor {}", self.shape)?;
        if !self.is_contiguous() {
            write!(f, " (channels {}.. of {})", self.channel_offset, self.channel_stride)?;
        }
        Ok(())
    }
}

impl Tensor {
    /// A new tensor with undefined contents, from the pool.
    pub fn empty(ctx: &GpuContext, shape: Shape) -> Tensor {
        // Zero-sized buffers are not allowed; keep at least one element.
        let bytes = (shape.numel().max(1) * 4) as u64;
        let buffer = ctx.pool.take(&ctx.device, bytes);
        Tensor { storage: Arc::new(PooledBuffer { buffer: Some(buffer), pool: ctx.pool.clone() }), shape, channel_offset: 0, channel_stride: shape.c }
    }

    /// A new tensor (undefined contents) in a buffer made for it, never one from the pool: for a
    /// buffer the queue writes after dispatches that read it are recorded (a pooled buffer may
    /// still serve recorded dispatches as something else).
    pub(crate) fn fresh(ctx: &GpuContext, shape: Shape) -> Tensor {
        let bytes = (shape.numel().max(1) * 4) as u64;
        let buffer = ctx.pool.new_buffer(&ctx.device, bytes, false);
        Tensor { storage: Arc::new(PooledBuffer { buffer: Some(buffer), pool: ctx.pool.clone() }), shape, channel_offset: 0, channel_stride: shape.c }
    }

    /// Uploads host data (`NCHW`, W fastest) into a new buffer. Counted as one upload.
    ///
    /// The buffer is created holding the data, never taken from the pool: a pooled buffer may
    /// still be read by dispatches recorded but not yet submitted, and a queued write would land
    /// before them. (When dropped, the buffer joins the pool for kernel outputs.)
    pub fn upload(ctx: &GpuContext, shape: Shape, data: &[f32]) -> Result<Tensor> {
        if data.len() != shape.numel() {
            return Err(Error::invalid("tensor upload", format!("{} values for shape {} ({} values)", data.len(), shape, shape.numel())));
        }
        let bytes = (shape.numel().max(1) * 4) as u64;
        let buffer = ctx.pool.new_buffer(&ctx.device, bytes, true);
        {
            let mut view = buffer.slice(..).get_mapped_range_mut().map_err(|e| Error::Gpu(format!("upload: {e}")))?;
            view.slice(..data.len() * 4).copy_from_slice(bytemuck::cast_slice(data));
        }
        buffer.unmap();
        ctx.transfers.count_upload((data.len() * 4) as u64);
        Ok(Tensor { storage: Arc::new(PooledBuffer { buffer: Some(buffer), pool: ctx.pool.clone() }), shape, channel_offset: 0, channel_stride: shape.c })
    }

    /// Overwrites the whole tensor with host data. Counted as one upload. The write happens before
    /// the next submit's commands (wgpu's `write_buffer`): do not overwrite a tensor that dispatches
    /// recorded but not yet submitted still read.
    pub fn write(&self, ctx: &GpuContext, data: &[f32]) -> Result<()> {
        if data.len() != self.shape.numel() {
            return Err(Error::invalid("tensor upload", format!("{} values for shape {} ({} values)", data.len(), self.shape, self.shape.numel())));
        }
        if !self.is_contiguous() {
            return Err(Error::invalid("tensor upload", "cannot upload into a channel view"));
        }
        self.write_prefix(ctx, data)
    }

    /// A view of channels `[first, first + count)` of this tensor.
    pub fn channels(&self, first: u32, count: u32) -> Tensor {
        assert!(first + count <= self.shape.c, "channel view out of range");
        Tensor {
            storage: self.storage.clone(),
            shape: Shape { c: count, ..self.shape },
            channel_offset: self.channel_offset + first,
            channel_stride: self.channel_stride,
        }
    }

    /// The same buffer seen with another shape of the same size (contiguous tensors only).
    pub fn reshaped(&self, shape: Shape) -> Result<Tensor> {
        if !self.is_contiguous() || shape.numel() != self.shape.numel() {
            return Err(Error::invalid("reshape", format!("cannot view {} as {}", self.shape, shape)));
        }
        Ok(Tensor { storage: self.storage.clone(), shape, channel_offset: 0, channel_stride: shape.c })
    }

    pub fn is_contiguous(&self) -> bool {
        self.channel_offset == 0 && self.channel_stride == self.shape.c
    }

    pub fn buffer(&self) -> &wgpu::Buffer {
        self.storage.buffer()
    }

    /// Overwrites the first `data.len()` values of a contiguous tensor (e.g. the used part of a
    /// pool); the rest is unchanged. Counted as one upload; ordering as [`Tensor::write`].
    pub fn write_prefix(&self, ctx: &GpuContext, data: &[f32]) -> Result<()> {
        if data.len() > self.shape.numel() || !self.is_contiguous() {
            return Err(Error::invalid("tensor upload", format!("{} values into a tensor of shape {}", data.len(), self.shape)));
        }
        self.write_bytes(ctx, bytemuck::cast_slice(data))
    }

    /// [`Tensor::write_prefix`] of raw 32-bit words (integer buffers such as dispatch gates).
    pub(crate) fn write_bytes(&self, ctx: &GpuContext, bytes: &[u8]) -> Result<()> {
        if bytes.len() as u64 > self.buffer().size() || !self.is_contiguous() || bytes.len() % 4 != 0 {
            return Err(Error::invalid("tensor upload", format!("{} bytes into a tensor of shape {}", bytes.len(), self.shape)));
        }
        ctx.queue.write_buffer(self.buffer(), 0, bytes);
        ctx.transfers.count_upload(bytes.len() as u64);
        Ok(())
    }

    /// Downloads the first `len` values of a contiguous tensor (only those cross the bus).
    /// Blocks until the GPU is done. Counted as one download.
    pub fn download_prefix(&self, ctx: &GpuContext, len: usize) -> Result<Vec<f32>> {
        if len > self.shape.numel() || !self.is_contiguous() {
            return Err(Error::invalid("tensor download", format!("{len} values from a tensor of shape {}", self.shape)));
        }
        let mut values = self.download_values(ctx, len as u64 * 4)?;
        values.truncate(len);
        Ok(values)
    }

    /// Downloads the tensor (`NCHW`, W fastest). Blocks until the GPU is done. Counted as one download.
    pub fn download(&self, ctx: &GpuContext) -> Result<Vec<f32>> {
        let full_bytes = (self.shape.n as u64) * (self.channel_stride as u64) * (self.shape.hw() as u64) * 4;
        let all = self.download_values(ctx, full_bytes)?;
        if self.is_contiguous() {
            let mut all = all;
            all.truncate(self.shape.numel());
            return Ok(all);
        }
        let hw = self.shape.hw();
        let mut out = Vec::with_capacity(self.shape.numel());
        for n in 0..self.shape.n as usize {
            let base = (n * self.channel_stride as usize + self.channel_offset as usize) * hw;
            out.extend_from_slice(&all[base..base + self.shape.c as usize * hw]);
        }
        Ok(out)
    }

    /// Downloads several contiguous tensors with one copy, one submit and one wait: counted as
    /// one download (their bytes summed). What a mapper reads back of a window.
    pub fn download_all(ctx: &GpuContext, tensors: &[&Tensor]) -> Result<Vec<Vec<f32>>> {
        if let Some(t) = tensors.iter().find(|t| !t.is_contiguous()) {
            return Err(Error::invalid("tensor download", format!("a channel view of shape {} (download_all takes contiguous tensors)", t.shape)));
        }
        let sizes: Vec<u64> = tensors.iter().map(|t| t.shape.numel() as u64 * 4).collect();
        let all = download_ranges(ctx, &tensors.iter().zip(&sizes).map(|(t, &b)| (t.buffer(), b)).collect::<Vec<_>>())?;
        let mut out = Vec::with_capacity(tensors.len());
        let mut at = 0;
        for &bytes in &sizes {
            let n = (bytes / 4) as usize;
            out.push(all[at..at + n].to_vec());
            at += n;
        }
        Ok(out)
    }

    /// The buffer's first `full_bytes` (a multiple of 4) as values; counts the download.
    fn download_values(&self, ctx: &GpuContext, full_bytes: u64) -> Result<Vec<f32>> {
        download_ranges(ctx, &[(self.buffer(), full_bytes)])
    }
}

/// The first `bytes` (a multiple of 4) of each buffer as values, concatenated, in one wait;
/// counts one download.
fn download_ranges(ctx: &GpuContext, ranges: &[(&wgpu::Buffer, u64)]) -> Result<Vec<f32>> {
    // What was recorded before may have failed; its output is not worth reading.
    ctx.check_errors("GPU work before a download")?;
    let bytes = ctx.read_back("download", ranges)?;
    ctx.transfers.count_download(bytes.len() as u64);
    Ok(bytemuck::pod_collect_to_vec(&bytes))
}
