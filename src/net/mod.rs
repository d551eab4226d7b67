//! The conditional VAE: layers (WGSL kernels + Rust references), the weights file and its
//! architecture graph, the network forward pass and its Jacobian w.r.t. the code.

pub mod graph;
pub mod jacobian;
pub mod layers;
pub mod network;
pub mod weights;

pub use graph::Architecture;
pub use jacobian::{DeferredJacobian, Jacobian, TangentGates};
pub use network::{ForwardOutputs, Network, Prediction};
pub use weights::Weights;

/// The default weights, embedded in the library so that the CLI, the demo and the C ABI work with
/// no file (weights_tools/MODEL_CARD.md describes them).
pub const EMBEDDED_WEIGHTS: &[u8] = include_bytes!("../../assets/weights/codemapping_v2.safetensors");
/// One line saying what [`EMBEDDED_WEIGHTS`] are.
pub const EMBEDDED_WEIGHTS_NOTE: &str =
    "embedded v2 weights (edge-aware interpolation channel + residual heads; real data + 1450 rendered scenes, weights_tools/MODEL_CARD.md)";

/// [`EMBEDDED_WEIGHTS`], loaded.
pub fn embedded_weights() -> crate::Result<Weights> {
    Weights::from_bytes(EMBEDDED_WEIGHTS, "embedded weights")
}
