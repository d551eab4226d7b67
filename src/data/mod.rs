//! Dataset readers (TUM RGB-D, 7-Scenes/ScanNet layout), resizing to the network resolution,
//! FAST corners and the simulated sparse SLAM that stands in for ORB-SLAM3.

pub mod corners;
pub mod dataset;
pub mod image_io;
mod open;
pub mod provenance;
pub mod resize;
pub mod rng;
pub mod seven_scenes;
pub mod shards;
pub mod slam;
pub mod sparse_sim;
pub mod tum;

pub use dataset::{select_keyframes, CameraPreset, Dataset, DatasetKind, DatasetOptions, Frame, FrameFiles, IntrinsicsSource, KeyframeSelection};
pub use sparse_sim::{NoiseMode, SimConfig};
