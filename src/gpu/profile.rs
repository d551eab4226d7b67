//! Per-kernel GPU timings from timestamp queries (used by `codemapping bench --profile`).

use crate::Result;

use super::GpuContext;

/// Collects a begin/end timestamp around each dispatch of a recorder.
pub struct Profiler {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    capacity: u32,
    labels: Vec<String>,
    period_ns: f32,
}

impl Profiler {
    /// `None` when the device cannot write timestamps. Dispatches beyond `max_dispatches` (at most
    /// 2048: wgpu's limit of 4096 queries per set) are not timed.
    pub fn new(ctx: &GpuContext, max_dispatches: u32) -> Option<Profiler> {
        if !ctx.features.contains(wgpu::Features::TIMESTAMP_QUERY) {
            return None;
        }
        let max_dispatches = max_dispatches.clamp(1, 2048);
        let count = max_dispatches * 2;
        let queries = ctx.device.create_query_set(&wgpu::QuerySetDescriptor { label: Some("profiler"), ty: wgpu::QueryType::Timestamp, count });
        let resolve = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("profiler resolve"),
            size: count as u64 * 8,
            usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        Some(Profiler { queries, resolve, capacity: max_dispatches, labels: Vec::new(), period_ns: ctx.queue.get_timestamp_period() })
    }

    pub(crate) fn next_pass(&mut self, label: &str) -> Option<wgpu::ComputePassTimestampWrites<'_>> {
        let i = self.labels.len() as u32;
        if i >= self.capacity {
            return None;
        }
        self.labels.push(label.to_string());
        Some(wgpu::ComputePassTimestampWrites {
            query_set: &self.queries,
            beginning_of_pass_write_index: Some(2 * i),
            end_of_pass_write_index: Some(2 * i + 1),
        })
    }

    pub(crate) fn resolve(&mut self, encoder: &mut wgpu::CommandEncoder) {
        let n = self.labels.len() as u32 * 2;
        if n > 0 {
            encoder.resolve_query_set(&self.queries, 0..n, &self.resolve, 0);
        }
    }

    /// After the recorder was submitted: (kernel key, milliseconds) per dispatch, in order.
    pub fn read(&mut self, ctx: &GpuContext) -> Result<Vec<(String, f64)>> {
        let n = self.labels.len() as u64 * 2;
        if n == 0 {
            return Ok(Vec::new());
        }
        let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(&ctx.read_back("profiler", &[(&self.resolve, n * 8)])?);
        let out = self
            .labels
            .drain(..)
            .enumerate()
            .map(|(i, l)| {
                let dt = ticks[2 * i + 1].saturating_sub(ticks[2 * i]);
                (l, dt as f64 * self.period_ns as f64 / 1e6)
            })
            .collect();
        Ok(out)
    }
}
