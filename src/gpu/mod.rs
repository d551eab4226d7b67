//! The GPU runtime: headless context and adapter choice, device tensors and their buffer pool,
//! the transfer counter, pipelines cached per specialisation, one-submit recorders, profiling,
//! and the small kernels every stage shares.

pub mod common;
pub mod context;
pub mod pipeline;
pub mod profile;
pub mod tensor;

pub use context::{GpuContext, ADAPTER_ENV};
pub use pipeline::{validate_wgsl, Constants, with_constants, Binding, Kernel, PipelineCache, Recorder};
pub use profile::Profiler;
pub use tensor::{Shape, Tensor, TransferCounter, Transfers};
