//! Keyframes as a sparse SLAM system hands them over (DESIGN.md, "Sparse SLAM interface"): CPU types
//! and their validation. The network-input construction (resize, proximity, splatting) lives on the GPU.

pub mod input;
pub mod types;

pub use types::*;
