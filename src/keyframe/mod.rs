//! Keyframes as a sparse SLAM system hands them over (DESIGN.md, "Sparse SLAM interface"): CPU types
//! and their validation, and the CPU geometry beneath every stage: the sparse-point fills (`fill`, over
//! `delaunay`) and the gray area resize (`resize`). The network-input construction (resize, proximity,
//! splatting) lives on the GPU.

pub mod delaunay;
pub mod fill;
pub mod input;
pub mod resize;
pub mod types;

pub use types::*;
