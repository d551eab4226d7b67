//! Compute pipelines cached by specialisation key, and the recorder that puts a stage's dispatches
//! into one command encoder and one submit.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::{Error, Result};

use super::{GpuContext, Tensor};

/// A compiled compute kernel: one WGSL source (already specialised), entry point `main`, bind group 0
/// holding storage buffers at bindings 0..n in the order the kernel declares them.
pub struct Kernel {
    pub key: String,
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    pub bindings: u32,
}

/// Pipelines keyed by `kernel name + specialisation`; each is compiled once per context.
#[derive(Default)]
pub struct PipelineCache {
    kernels: Mutex<HashMap<String, Arc<Kernel>>>,
}

impl PipelineCache {
    pub fn len(&self) -> usize {
        self.kernels.lock().unwrap().len()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl GpuContext {
    /// The kernel for `key`, compiling `source()` the first time the key is seen.
    pub fn kernel(&self, key: &str, source: impl FnOnce() -> String) -> Result<Arc<Kernel>> {
        if let Some(k) = self.pipelines.kernels.lock().unwrap().get(key) {
            return Ok(k.clone());
        }
        let source = source();
        let bindings = count_bindings(&source);
        // Validate with naga first: a bad generated kernel must be a clear error, not a wgpu panic.
        validate_wgsl(key, &source)?;
        let module = self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(key),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let pipeline = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(key),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        let layout = pipeline.get_bind_group_layout(0);
        let kernel = Arc::new(Kernel { key: key.to_string(), pipeline, layout, bindings });
        self.pipelines.kernels.lock().unwrap().insert(key.to_string(), kernel.clone());
        Ok(kernel)
    }

    /// Starts recording a stage.
    pub fn recorder(&self, label: &str) -> Recorder<'_> {
        Recorder {
            ctx: self,
            encoder: self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) }),
            dispatches: 0,
            profiler: None,
        }
    }
}

/// Number of `@binding(` declarations in a source (all kernels use group 0 only).
fn count_bindings(source: &str) -> u32 {
    source.matches("@binding(").count() as u32
}

/// Parses and validates WGSL with naga (the same front end wgpu uses).
pub fn validate_wgsl(name: &str, source: &str) -> Result<naga::Module> {
    let module = naga::front::wgsl::parse_str(source)
        .map_err(|e| Error::Gpu(format!("kernel {name}: WGSL parse error: {}", e.emit_to_string(source))))?;
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
        .validate(&module)
        .map_err(|e| Error::Gpu(format!("kernel {name}: WGSL validation error: {e:?}")))?;
    Ok(module)
}

/// Records the dispatches of one stage into one encoder; [`Recorder::submit`] submits them at once.
pub struct Recorder<'a> {
    ctx: &'a GpuContext,
    encoder: wgpu::CommandEncoder,
    dispatches: usize,
    profiler: Option<&'a mut super::profile::Profiler>,
}

impl<'a> Recorder<'a> {
    /// Attaches a profiler: each dispatch then gets timestamp queries around it.
    pub fn with_profiler(mut self, profiler: &'a mut super::profile::Profiler) -> Self {
        self.profiler = Some(profiler);
        self
    }

    /// Records one dispatch of `kernel` over `workgroups`, binding `buffers` at 0..n.
    pub fn dispatch(&mut self, kernel: &Kernel, buffers: &[&Tensor], workgroups: [u32; 3]) -> Result<()> {
        if buffers.len() as u32 != kernel.bindings {
            return Err(Error::Gpu(format!(
                "kernel {} takes {} buffers, {} given",
                kernel.key,
                kernel.bindings,
                buffers.len()
            )));
        }
        let max = self.ctx.limits.max_compute_workgroups_per_dimension;
        if workgroups.iter().any(|&g| g > max) {
            return Err(Error::Gpu(format!("kernel {}: {workgroups:?} workgroups exceed the limit {max}", kernel.key)));
        }
        if workgroups.contains(&0) {
            return Ok(());
        }
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, t)| wgpu::BindGroupEntry { binding: i as u32, resource: t.buffer().as_entire_binding() })
            .collect();
        let bind_group = self.ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(&kernel.key),
            layout: &kernel.layout,
            entries: &entries,
        });
        let timestamp_writes = self.profiler.as_mut().and_then(|p| p.next_pass(&kernel.key));
        let mut pass = self.encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(&kernel.key),
            timestamp_writes,
        });
        pass.set_pipeline(&kernel.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(workgroups[0], workgroups[1], workgroups[2]);
        drop(pass);
        self.dispatches += 1;
        Ok(())
    }

    pub fn dispatches(&self) -> usize {
        self.dispatches
    }

    /// Submits everything recorded, as one submit.
    pub fn submit(mut self) -> wgpu::SubmissionIndex {
        if let Some(p) = self.profiler.as_mut() {
            p.resolve(&mut self.encoder);
        }
        self.ctx.queue.submit([self.encoder.finish()])
    }
}
