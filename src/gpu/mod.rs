//! The GPU runtime: headless context and adapter choice, device tensors and their buffer pool,
//! the transfer counter, pipelines cached per specialisation, one-submit recorders with dispatch
//! gates, profiling, and the small kernels every stage shares.

pub mod common;
pub mod context;
pub mod gate;
pub mod pipeline;
pub mod profile;
pub mod tensor;
pub mod warmup;

pub use context::{GpuContext, ADAPTER_ENV};
pub use gate::{record_gate_check, DispatchGate};
pub use pipeline::{validate_wgsl, with_constants, Binding, Constants, Kernel, PipelineCache, Recorder};
pub use profile::Profiler;
pub use tensor::{Shape, Tensor, TransferCounter, Transfers};
