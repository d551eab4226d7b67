//! The conditional VAE: layers, the network built from the weights' metadata, its Jacobian.

pub mod layers;
