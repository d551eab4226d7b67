//! codemapping: a GPU-first dense mapper for sparse visual SLAM.
//!
//! Stages, one module each (see DEVELOPERS.md): `gpu` (context, tensors, kernels), `net` (the
//! conditional VAE and its Jacobian), `keyframe` (SLAM keyframe types, network input), `data`
//! (dataset readers, simulated sparse SLAM), `eval` (metrics, classical baselines), `optim`
//! (multi-view code optimisation), `fusion` (TSDF, meshes), `mapper` (the threaded pipeline), `synth`
//! (rendered training scenes), `ffi` (the C ABI).

pub mod bench;
pub mod data;
pub mod demo;
pub mod error;
pub mod eval;
pub mod ffi;
pub mod fusion;
pub mod gpu;
pub mod keyframe;
pub mod mapper;
pub mod net;
pub mod optim;
pub mod synth;

pub use error::{Error, Result};
