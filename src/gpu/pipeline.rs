//! Compute pipelines cached by specialisation key, and the recorder that puts a stage's dispatches
//! into one command encoder and one submit.

use std::collections::HashMap;
use std::fmt::Write;
use std::sync::{Arc, Mutex};

use crate::{Error, Result};

use super::{GpuContext, Tensor};

/// A compiled compute kernel: one WGSL source (already specialised), one entry point, bind group 0
/// holding storage or uniform buffers at bindings 0..n.
pub struct Kernel {
    pub key: String,
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    pub bindings: u32,
    /// The specialised WGSL source it was compiled from.
    pub source: String,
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
    /// `(key, specialised source)` of every kernel compiled so far, sorted by key.
    pub fn sources(&self) -> Vec<(String, String)> {
        let mut v: Vec<_> = self.kernels.lock().unwrap().values().map(|k| (k.key.clone(), k.source.clone())).collect();
        v.sort();
        v
    }
}

/// The constants a kernel is specialised by, prepended to its template as `const` declarations:
/// `values` (u32) and `typed` (`(name, type, value)`, e.g. `("PRIOR", "f32", "1.0f")`). The
/// pipeline's cache key is derived from them, so two variants share a pipeline exactly when their
/// constants agree.
#[derive(Clone, Copy, Debug, Default)]
pub struct Constants<'a> {
    pub values: &'a [(&'a str, u32)],
    pub typed: &'a [(&'a str, &'a str, &'a str)],
}

impl Constants<'_> {
    /// `name` followed by every constant (`sobel_H192_W256`, `proximity_LEN49152_TO_PROXIMITY=true`).
    pub fn key(&self, name: &str) -> String {
        let mut key = name.to_string();
        for (c, v) in self.values {
            write!(key, "_{c}{v}").unwrap();
        }
        for (c, _, v) in self.typed {
            write!(key, "_{c}={v}").unwrap();
        }
        key
    }

    /// The declarations followed by `template`.
    pub fn source(&self, template: &str) -> String {
        let mut src = String::new();
        for (c, ty, v) in self.typed {
            writeln!(src, "const {c}: {ty} = {v};").unwrap();
        }
        src + &with_constants(template, self.values)
    }
}

impl GpuContext {
    /// The kernel `name` specialised by `constants` (entry point `entry`); `template()` is the
    /// kernel's WGSL (with any snippets), asked for only the first time these constants are seen.
    pub fn specialised_kernel(&self, name: &str, entry: &str, constants: Constants, template: impl FnOnce() -> String) -> Result<Arc<Kernel>> {
        self.kernel_entry(&constants.key(name), entry, || constants.source(&template()))
    }

    /// The kernel for `key` (entry point `main`), compiling `source()` the first time the key is seen.
    pub fn kernel(&self, key: &str, source: impl FnOnce() -> String) -> Result<Arc<Kernel>> {
        self.kernel_entry(key, "main", source)
    }

    /// The kernel for `key` at entry point `entry`. The bind group layout is built from every
    /// buffer binding the module declares (not just those the entry point uses), so the entry
    /// points of one module share one binding list.
    pub fn kernel_entry(&self, key: &str, entry: &str, source: impl FnOnce() -> String) -> Result<Arc<Kernel>> {
        let full_key = format!("{key}@{entry}");
        if let Some(k) = self.pipelines.kernels.lock().unwrap().get(&full_key) {
            return Ok(k.clone());
        }
        let source = source();
        // Validate with naga first: a bad generated kernel must be a clear error, not a wgpu panic.
        let module_ir = validate_wgsl(key, &source)?;
        let mut entries = Vec::new();
        for (_, var) in module_ir.global_variables.iter() {
            let Some(binding) = &var.binding else { continue };
            let ty = match var.space {
                naga::AddressSpace::Storage { access } => wgpu::BufferBindingType::Storage { read_only: !access.contains(naga::StorageAccess::STORE) },
                naga::AddressSpace::Uniform => wgpu::BufferBindingType::Uniform,
                _ => continue,
            };
            if binding.group != 0 {
                return Err(Error::Gpu(format!("kernel {key}: only bind group 0 is supported")));
            }
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: binding.binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer { ty, has_dynamic_offset: false, min_binding_size: None },
                count: None,
            });
        }
        entries.sort_by_key(|e| e.binding);
        if entries.iter().enumerate().any(|(i, e)| e.binding != i as u32) {
            return Err(Error::Gpu(format!("kernel {key}: bindings must be numbered 0..n")));
        }
        let bindings = entries.len() as u32;
        // naga accepts what the device may still refuse (a workgroup larger than its limits, too
        // much workgroup memory): such a kernel is an error naming it, never a panic.
        let (layout, pipeline) = self.scoped(&format!("kernel {full_key}: pipeline creation failed"), || {
            let layout = self.device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(key), entries: &entries });
            let pipeline_layout = self.device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(key),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            let module =
                self.device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(key), source: wgpu::ShaderSource::Wgsl(source.as_str().into()) });
            let pipeline = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&full_key),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            });
            (layout, pipeline)
        })?;
        let kernel = Arc::new(Kernel { key: full_key.clone(), pipeline, layout, bindings, source });
        self.pipelines.kernels.lock().unwrap().insert(full_key, kernel.clone());
        Ok(kernel)
    }

    /// Starts recording a stage.
    pub fn recorder(&self, label: &str) -> Recorder<'_> {
        Recorder {
            ctx: self,
            pass: None,
            encoder: self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) }),
            dispatches: 0,
            profiler: None,
            gate: None,
        }
    }
}

/// Prepends `const NAME: u32 = v;` lines to a kernel template.
pub fn with_constants(template: &str, constants: &[(&str, u32)]) -> String {
    let mut src = String::new();
    for (name, v) in constants {
        writeln!(src, "const {name}: u32 = {v}u;").unwrap();
    }
    src.push_str(template);
    src
}

/// Parses and validates WGSL with naga (the same front end wgpu uses).
pub fn validate_wgsl(name: &str, source: &str) -> Result<naga::Module> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| Error::Gpu(format!("kernel {name}: WGSL parse error: {}", e.emit_to_string(source))))?;
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
        .validate(&module)
        .map_err(|e| Error::Gpu(format!("kernel {name}: WGSL validation error: {e:?}")))?;
    Ok(module)
}

/// A buffer bound to a kernel: the whole buffer behind a tensor, or a byte range of it.
pub struct Binding<'t> {
    pub tensor: &'t Tensor,
    pub range: Option<(u64, u64)>,
}

impl<'t> Binding<'t> {
    pub fn whole(tensor: &'t Tensor) -> Self {
        Binding { tensor, range: None }
    }
    /// `size` bytes from byte `offset`.
    pub fn range(tensor: &'t Tensor, offset: u64, size: u64) -> Self {
        Binding { tensor, range: Some((offset, size)) }
    }
}

/// Records the dispatches of one stage into one encoder; [`Recorder::submit`] submits them at once.
pub struct Recorder<'a> {
    ctx: &'a GpuContext,
    /// The compute pass every dispatch goes into (one per recorder: on lavapipe a pass per dispatch
    /// cost ~50 us more per dispatch, benches/RESULTS.md "session 35"). Profiled dispatches get a
    /// pass each instead, since timestamps are written at pass boundaries. Declared before the
    /// encoder, so that a recorder dropped unsubmitted ends its pass first.
    pass: Option<wgpu::ComputePass<'static>>,
    encoder: wgpu::CommandEncoder,
    dispatches: usize,
    profiler: Option<&'a mut super::profile::Profiler>,
    /// The open dispatch gate, if any (`gpu::gate`).
    gate: Option<super::gate::DispatchGate>,
}

impl<'a> Recorder<'a> {
    /// Attaches a profiler: each dispatch then gets timestamp queries around it.
    pub fn with_profiler(mut self, profiler: &'a mut super::profile::Profiler) -> Self {
        self.profiler = Some(profiler);
        self
    }

    /// Opens `gate`: the dispatches recorded from here until [`Recorder::close_gate`] (or the
    /// submit) are gated, as many as it has slots for; later ones are recorded ungated.
    pub fn open_gate(&mut self, gate: super::gate::DispatchGate) -> Result<()> {
        if self.gate.is_some() {
            return Err(Error::invalid("dispatch gate", "a gate is already open on this recorder"));
        }
        self.gate = Some(gate);
        Ok(())
    }

    /// Closes the open gate (if any): writes its slots' nominal counts, which land before this
    /// recorder's commands run (one upload). Later dispatches are not gated.
    pub fn close_gate(&mut self) -> Result<()> {
        match self.gate.take() {
            Some(gate) => gate.slots.write_bytes(self.ctx, bytemuck::cast_slice(&gate.initial_words())),
            None => Ok(()),
        }
    }

    /// The open gate's buffer (for the gate check kernel).
    pub fn gate_slots(&self) -> Option<Tensor> {
        self.gate.as_ref().map(|g| g.slots.clone())
    }

    /// Records one dispatch of `kernel` over `workgroups`, binding `buffers` (whole) at 0..n.
    pub fn dispatch(&mut self, kernel: &Kernel, buffers: &[&Tensor], workgroups: [u32; 3]) -> Result<()> {
        let bindings: Vec<Binding> = buffers.iter().map(|t| Binding::whole(t)).collect();
        self.dispatch_bindings(kernel, &bindings, workgroups)
    }

    /// [`Recorder::dispatch`], never gated (the gate check itself).
    pub fn dispatch_ungated(&mut self, kernel: &Kernel, buffers: &[&Tensor], workgroups: [u32; 3]) -> Result<()> {
        let bindings: Vec<Binding> = buffers.iter().map(|t| Binding::whole(t)).collect();
        self.dispatch_with(kernel, &bindings, workgroups, false)
    }

    /// [`Recorder::dispatch`] with buffer ranges.
    pub fn dispatch_bindings(&mut self, kernel: &Kernel, buffers: &[Binding], workgroups: [u32; 3]) -> Result<()> {
        self.dispatch_with(kernel, buffers, workgroups, true)
    }

    fn dispatch_with(&mut self, kernel: &Kernel, buffers: &[Binding], workgroups: [u32; 3], gated: bool) -> Result<()> {
        if buffers.len() as u32 != kernel.bindings {
            return Err(Error::Gpu(format!("kernel {} takes {} buffers, {} given", kernel.key, kernel.bindings, buffers.len())));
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
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: match b.range {
                    None => b.tensor.buffer().as_entire_binding(),
                    Some((offset, size)) => {
                        wgpu::BindingResource::Buffer(wgpu::BufferBinding { buffer: b.tensor.buffer(), offset, size: std::num::NonZeroU64::new(size) })
                    }
                },
            })
            .collect();
        // A binding the device refuses (too large for its limits, misaligned range) is an error.
        let bind_group = self.ctx.scoped(&format!("kernel {}: binding its buffers failed", kernel.key), || {
            self.ctx.device.create_bind_group(&wgpu::BindGroupDescriptor { label: Some(&kernel.key), layout: &kernel.layout, entries: &entries })
        })?;
        let mut own_pass = None;
        let pass = match self.profiler.as_mut() {
            Some(profiler) => {
                let timestamp_writes = profiler.next_pass(&kernel.key);
                own_pass.insert(self.encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some(&kernel.key), timestamp_writes }).forget_lifetime())
            }
            None => self.pass.get_or_insert_with(|| self.encoder.begin_compute_pass(&wgpu::ComputePassDescriptor::default()).forget_lifetime()),
        };
        pass.set_pipeline(&kernel.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        match self.gate.as_mut().filter(|g| gated && (g.nominal.len() as u32) < g.capacity) {
            Some(gate) => {
                pass.dispatch_workgroups_indirect(gate.slots.buffer(), 12 * gate.nominal.len() as u64);
                gate.nominal.push(workgroups);
            }
            None => pass.dispatch_workgroups(workgroups[0], workgroups[1], workgroups[2]),
        }
        drop(own_pass);
        self.dispatches += 1;
        Ok(())
    }

    pub fn dispatches(&self) -> usize {
        self.dispatches
    }

    /// Submits everything recorded, as one submit. A GPU error in it is kept by the context and
    /// returned by the next fallible call (a download, `wait`, `check_errors`); use
    /// [`Recorder::try_submit`] to get it here.
    pub fn submit(self) -> wgpu::SubmissionIndex {
        let ctx = self.ctx;
        let (index, error) = self.submit_inner();
        if let Some(e) = error {
            ctx.uncaptured_push(e);
        }
        index
    }

    /// [`Recorder::submit`], returning a GPU error of the encoding or the submit as `Err`.
    pub fn try_submit(self) -> Result<wgpu::SubmissionIndex> {
        match self.submit_inner() {
            (index, None) => Ok(index),
            (_, Some(e)) => Err(Error::Gpu(e)),
        }
    }

    fn submit_inner(mut self) -> (wgpu::SubmissionIndex, Option<String>) {
        let gate_error = self.close_gate().err().map(|e| e.to_string());
        // The encoder stays locked while its pass is open.
        drop(self.pass.take());
        if let Some(p) = self.profiler.as_mut() {
            p.resolve(&mut self.encoder);
        }
        let label = format!("submit of {} dispatches", self.dispatches);
        let (ctx, encoder) = (self.ctx, self.encoder);
        let mut index = None;
        let result = ctx.scoped(&label, || index = Some(ctx.queue.submit([encoder.finish()])));
        let message = result.err().map(|e| match e {
            Error::Gpu(m) => m,
            other => other.to_string(),
        });
        (index.expect("the closure ran"), gate_error.or(message))
    }
}
