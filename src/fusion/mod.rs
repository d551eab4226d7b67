//! Fusion: refined depth maps into a global TSDF volume on the GPU (`wgsl/fusion/tsdf.wgsl`), mesh
//! extraction on the host (marching tetrahedra), binary PLY export.
//!
//! A keyframe that is refined again is *replaced*: its earlier map is removed by integrating it
//! with sign -1 (the caller keeps the depth map and pose it fused, GPU-resident) and the new map
//! is added. The volume stores sums (sum w * tsdf, sum w), so removal is exact up to rounding.
//! For that reason there is no running-average weight cap: a cap would make removal inexact.

pub mod mesh;
pub mod ply;
pub mod render;
pub mod tsdf;

pub use mesh::{extract_mesh, Mesh};
pub use ply::write_ply;
pub use tsdf::{integrate_ref, Sign, TsdfConfig, TsdfGrid, TsdfVolume};
