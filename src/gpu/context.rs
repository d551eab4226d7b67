//! The headless GPU context: instance, adapter choice, device and queue.

use std::sync::{Arc, Mutex};

use crate::{Error, Result};

use super::pipeline::PipelineCache;
use super::tensor::{BufferPool, TransferCounter};

/// Environment variable naming the adapter to use: a case-insensitive substring of its name
/// (e.g. `llvmpipe`, `nvidia`). wgpu's own `WGPU_BACKEND` and `WGPU_POWER_PREF` are honoured too.
pub const ADAPTER_ENV: &str = "CODEMAPPING_ADAPTER";

/// Everything needed to run kernels: the device, its queue, the pipeline cache, the buffer pool
/// and the transfer counter. Cheap to clone (all shared).
#[derive(Clone)]
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    pub features: wgpu::Features,
    pub limits: wgpu::Limits,
    pub pipelines: Arc<PipelineCache>,
    pub pool: Arc<BufferPool>,
    pub transfers: Arc<TransferCounter>,
    /// GPU errors that no error scope caught (wgpu's default handler would panic on them), kept
    /// until [`GpuContext::check_errors`] returns the first as an `Err`.
    uncaptured: Arc<Mutex<Vec<String>>>,
}

impl GpuContext {
    /// Creates a context on the adapter chosen by [`ADAPTER_ENV`] when set, otherwise on the best
    /// one (discrete > integrated > virtual > CPU).
    pub fn new() -> Result<Self> {
        pollster::block_on(Self::new_async())
    }

    async fn new_async() -> Result<Self> {
        let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle();
        // The only indirect dispatches are the dispatch gates' (`gpu::gate`), whose workgroup
        // counts are host-checked values or zero, so wgpu's validation of indirect arguments (one
        // extra dispatch per indirect one) buys nothing. Kept on Windows, where D3D12 needs it for
        // `num_workgroups`; WGPU_VALIDATION_INDIRECT_CALL=1 turns it on anywhere.
        if !cfg!(windows) {
            descriptor.flags.remove(wgpu::InstanceFlags::VALIDATION_INDIRECT_CALL);
        }
        let instance = wgpu::Instance::new(descriptor.with_env());
        let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
        let adapters = instance.enumerate_adapters(backends).await;
        if adapters.is_empty() {
            return Err(Error::Gpu(no_adapter_message()));
        }
        let wanted = std::env::var(ADAPTER_ENV).ok().filter(|s| !s.is_empty());
        let adapter = choose_adapter(adapters, wanted.as_deref())?;
        let adapter_info = adapter.get_info();

        // Optional features we use when present; nothing here is required.
        let optional = wgpu::Features::TIMESTAMP_QUERY | wgpu::Features::SHADER_F16;
        let features = adapter.features() & optional;
        let limits = adapter.limits();
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("codemapping"),
                required_features: features,
                required_limits: limits.clone(),
                experimental_features: wgpu::ExperimentalFeatures::disabled(),
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .map_err(|e| Error::Gpu(format!("could not open device on '{}': {e}", adapter_info.name)))?;
        // wgpu's default reaction to an error outside an error scope is a panic on whatever thread
        // hit it; keep the message instead, for the next fallible call to return.
        let uncaptured = Arc::new(Mutex::new(Vec::new()));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            sink.lock().unwrap_or_else(|p| p.into_inner()).push(describe(&e));
        }));
        let ctx = GpuContext {
            device,
            queue,
            adapter_info,
            features,
            limits,
            pipelines: Arc::new(PipelineCache::default()),
            pool: Arc::new(BufferPool::default()),
            transfers: Arc::new(TransferCounter::default()),
            uncaptured,
        };
        if let Some(warning) = ctx.slow_driver_warning() {
            log::warn!("codemapping: {warning}");
        }
        Ok(ctx)
    }

    /// `Err` with the first GPU error reported since the last check (an error that no error scope
    /// caught, e.g. in a submit); the rest are counted in the message and dropped.
    pub fn check_errors(&self, what: &str) -> Result<()> {
        let mut errors = self.uncaptured.lock().unwrap_or_else(|p| p.into_inner());
        if errors.is_empty() {
            return Ok(());
        }
        let more = match errors.len() {
            1 => String::new(),
            n => format!(" (and {} more)", n - 1),
        };
        let first = errors.remove(0);
        errors.clear();
        Err(Error::Gpu(format!("{what}: {first}{more}")))
    }

    /// Keeps a GPU error for the next [`GpuContext::check_errors`].
    pub(crate) fn uncaptured_push(&self, message: String) {
        self.uncaptured.lock().unwrap_or_else(|p| p.into_inner()).push(message);
    }

    /// Runs `f` inside validation, out-of-memory and internal error scopes: a wgpu error it causes
    /// comes back as `Err` naming `what`, instead of going to the uncaptured-error handler.
    pub fn scoped<T>(&self, what: &str, f: impl FnOnce() -> T) -> Result<T> {
        let scopes =
            [wgpu::ErrorFilter::Validation, wgpu::ErrorFilter::OutOfMemory, wgpu::ErrorFilter::Internal].map(|filter| self.device.push_error_scope(filter));
        let value = f();
        // Popped innermost first; native wgpu resolves the futures at once.
        let mut first = None;
        for scope in scopes.into_iter().rev() {
            if let Some(e) = pollster::block_on(scope.pop()) {
                first.get_or_insert(e);
            }
        }
        match first {
            None => Ok(value),
            Some(e) => Err(Error::Gpu(format!("{what}: {}", describe(&e)))),
        }
    }

    /// A one-line description: adapter name, backend and device type.
    pub fn describe(&self) -> String {
        let i = &self.adapter_info;
        format!("{} ({:?}, {:?}, driver {} {})", i.name, i.backend, i.device_type, i.driver, i.driver_info)
    }

    /// A warning when the adapter is a lavapipe older than Mesa 24 on a CPU without AVX-512, where
    /// it ran our kernels 2-3x slower than Mesa 25 (benches/RESULTS.md); `None` otherwise.
    pub fn slow_driver_warning(&self) -> Option<String> {
        slow_driver_warning(&self.adapter_info.name, &self.adapter_info.driver_info, cpu_has_avx512())
    }

    /// Blocks until all submitted work is done.
    pub fn wait(&self) -> Result<()> {
        self.device.poll(wgpu::PollType::wait_indefinitely()).map(|_| ()).map_err(|e| Error::Gpu(format!("waiting for the device failed: {e}")))?;
        self.check_errors("GPU work")
    }

    /// The first `bytes` (a multiple of 4) of each buffer, concatenated, through one staging buffer,
    /// one submit and one wait. Not counted as a transfer: `Tensor`'s downloads count themselves,
    /// and the profiler's timestamps are not keyframe data. `what` names the reader in errors.
    pub(crate) fn read_back(&self, what: &str, ranges: &[(&wgpu::Buffer, u64)]) -> Result<Vec<u8>> {
        let total: u64 = ranges.iter().map(|r| r.1).sum();
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(what),
            size: total.max(4),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(what) });
        let mut at = 0;
        for &(buffer, bytes) in ranges.iter().filter(|r| r.1 > 0) {
            enc.copy_buffer_to_buffer(buffer, 0, &staging, at, bytes);
            at += bytes;
        }
        self.queue.submit([enc.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv().map_err(|_| Error::Gpu(format!("{what}: map callback never ran")))?.map_err(|e| Error::Gpu(format!("{what}: mapping failed: {e}")))?;
        let mut bytes = slice.get_mapped_range().map_err(|e| Error::Gpu(format!("{what}: {e}")))?.to_vec();
        staging.unmap();
        bytes.truncate(total as usize);
        Ok(bytes)
    }
}

/// A wgpu error on one line, with its description (its `Display` is only "Validation Error").
fn describe(e: &wgpu::Error) -> String {
    let text = match e {
        wgpu::Error::OutOfMemory { .. } => "out of GPU memory".to_string(),
        wgpu::Error::Validation { description, .. } => format!("validation error: {description}"),
        wgpu::Error::Internal { description, .. } => format!("internal error: {description}"),
    };
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

fn no_adapter_message() -> String {
    let mut msg = String::from("no GPU adapter found.");
    if cfg!(target_os = "linux") {
        msg.push_str(
            " On Linux without a GPU, install the Mesa software Vulkan driver (lavapipe): \
             `sudo apt-get install -y mesa-vulkan-drivers`.",
        );
    }
    if let Ok(b) = std::env::var("WGPU_BACKEND") {
        msg.push_str(&format!(" WGPU_BACKEND is set to '{b}': unset it to try every backend."));
    }
    msg
}

fn device_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 4,
        wgpu::DeviceType::IntegratedGpu => 3,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 1,
        wgpu::DeviceType::Other => 0,
    }
}

fn backend_rank(b: wgpu::Backend) -> u8 {
    // Prefer the native compute APIs over GL.
    match b {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 1,
        _ => 0,
    }
}

fn choose_adapter(adapters: Vec<wgpu::Adapter>, wanted: Option<&str>) -> Result<wgpu::Adapter> {
    if let Some(wanted) = wanted {
        let needle = wanted.to_lowercase();
        let names: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
        return adapters
            .into_iter()
            .find(|a| a.get_info().name.to_lowercase().contains(&needle))
            .ok_or_else(|| Error::Gpu(format!("{ADAPTER_ENV}='{wanted}' matches no adapter; available: {}", names.join(", "))));
    }
    let best = adapters
        .into_iter()
        .max_by_key(|a| {
            let i = a.get_info();
            (device_rank(i.device_type), backend_rank(i.backend))
        })
        .expect("adapters is not empty");
    Ok(best)
}

/// The Mesa release of a lavapipe adapter, from its driver string (e.g. "Mesa 25.0.7-2~bpo12+1
/// (LLVM 19.1.7)" gives `Some((25, 0))`).
pub fn mesa_version(driver_info: &str) -> Option<(u32, u32)> {
    let rest = &driver_info[driver_info.find("Mesa ")? + "Mesa ".len()..];
    let mut parts = rest.split(|c: char| !c.is_ascii_digit());
    let major = parts.next()?.parse().ok()?;
    let minor = parts.next()?.parse().ok()?;
    Some((major, minor))
}

/// Lavapipe releases before this one are the slow ones (on CPUs without AVX-512).
const FAST_LAVAPIPE_MESA: u32 = 24;

/// Whether this CPU has AVX-512F, with which Mesa 22's lavapipe is about as fast as Mesa 25's
/// (benches/RESULTS.md, 2026-12-16).
pub fn cpu_has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The host CPU, as a benchmark report names it: lavapipe runs every kernel on it, and the same
/// binary ran 2-3x slower on an AVX2-only EPYC than on one with AVX-512 (benches/RESULTS.md), while
/// the adapter's name and driver string read the same on both.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HostCpu {
    /// `/proc/cpuinfo`'s model name ("unknown" where it cannot be read).
    pub model: String,
    /// x86 family and model numbers, which tell CPUs with one model name apart (AMD EPYC family 25
    /// is Zen 3, family 26 Zen 5).
    pub family: Option<u32>,
    pub model_number: Option<u32>,
    /// Cores this process may use.
    pub cores: usize,
    pub avx512: bool,
}

impl HostCpu {
    /// One line, e.g. "AMD EPYC (family 25, model 1), 2 cores, AVX-512: no".
    pub fn describe(&self) -> String {
        let numbers = match (self.family, self.model_number) {
            (Some(f), Some(m)) => format!(" (family {f}, model {m})"),
            (Some(f), None) => format!(" (family {f})"),
            _ => String::new(),
        };
        let plural = if self.cores == 1 { "" } else { "s" };
        format!("{}{numbers}, {} core{plural}, AVX-512: {}", self.model, self.cores, if self.avx512 { "yes" } else { "no" })
    }
}

/// The model name, family and model numbers of the first processor in a `/proc/cpuinfo` text.
pub fn parse_cpuinfo(text: &str) -> (Option<String>, Option<u32>, Option<u32>) {
    let first = text.split("\n\n").next().unwrap_or("");
    let field = |key: &str| {
        first.lines().find_map(|line| {
            let (k, v) = line.split_once(':')?;
            (k.trim() == key).then(|| v.trim().to_string())
        })
    };
    let number = |key: &str| field(key).and_then(|v| v.parse().ok());
    (field("model name").filter(|m| !m.is_empty()), number("cpu family"), number("model"))
}

/// This machine's CPU ([`HostCpu`]).
pub fn host_cpu() -> HostCpu {
    let (model, family, model_number) = std::fs::read_to_string("/proc/cpuinfo").map(|t| parse_cpuinfo(&t)).unwrap_or((None, None, None));
    HostCpu {
        model: model.unwrap_or_else(|| "unknown".to_string()),
        family,
        model_number,
        cores: std::thread::available_parallelism().map_or(1, |n| n.get()),
        avx512: cpu_has_avx512(),
    }
}

/// See [`GpuContext::slow_driver_warning`]; the adapter's name and driver string, and whether the
/// CPU has AVX-512.
pub fn slow_driver_warning(adapter_name: &str, driver_info: &str, cpu_has_avx512: bool) -> Option<String> {
    if !adapter_name.contains("llvmpipe") || cpu_has_avx512 {
        return None;
    }
    let (major, minor) = mesa_version(driver_info)?;
    (major < FAST_LAVAPIPE_MESA).then(|| {
        format!(
            "lavapipe from Mesa {major}.{minor} on a CPU without AVX-512 ran codemapping's network 2-3x slower than \
             Mesa 25 (benches/RESULTS.md); on Debian 12, .ci/setup installs Mesa 25 from bookworm-backports"
        )
    })
}
