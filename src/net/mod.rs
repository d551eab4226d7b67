//! The conditional VAE: layers (WGSL kernels + Rust references), the weights file and its
//! architecture graph, the network forward pass and its Jacobian w.r.t. the code.

pub mod graph;
pub mod layers;
pub mod network;
pub mod weights;

pub use graph::Architecture;
pub use network::{ForwardOutputs, Network, Prediction};
pub use weights::Weights;
