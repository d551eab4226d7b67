//! Fusion: refined depth maps (and their gray images' intensity) into a global TSDF volume on the
//! GPU (`wgsl/fusion/tsdf.wgsl`), mesh extraction on the host (marching cubes), binary PLY export.
//!
//! A keyframe that is refined again is *replaced*: its earlier map is removed by integrating it
//! with sign -1 (the caller keeps the depth map and pose it fused, GPU-resident) and the new map
//! is added. The volume stores sums (sum w * tsdf, sum w, sum w * intensity), so removal is exact
//! up to rounding.
//! For that reason there is no running-average weight cap: a cap would make removal inexact.

pub mod blocks;
pub mod depth_weights;
pub mod marching;
pub mod mesh;
pub mod ply;
pub mod render;
pub mod tsdf;

pub use blocks::{BlockConfig, BlockVolume};
pub use depth_weights::{depth_weights_ref, record_depth_weights, DepthWeights};
pub use mesh::{extract_mesh, Mesh};
pub use ply::write_ply;
pub use tsdf::{integrate_ref, Sign, TsdfConfig, TsdfGrid, TsdfVolume};

/// Which volume to fuse into.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum VolumeConfig {
    /// A dense grid over a bounded box.
    Dense(TsdfConfig),
    /// Voxel blocks allocated on demand (any extent, memory grows with the observed surface).
    Blocks(BlockConfig),
}

impl VolumeConfig {
    pub fn validate(&self) -> crate::Result<()> {
        match self {
            VolumeConfig::Dense(c) => c.validate(),
            VolumeConfig::Blocks(c) => c.validate(),
        }
    }
}

/// A volume's contents on the host.
#[derive(Clone, Debug, PartialEq)]
pub enum VolumeSnapshot {
    Dense(TsdfGrid),
    Blocks(blocks::BlockGrid),
}

impl VolumeSnapshot {
    /// Host bytes held.
    pub fn bytes(&self) -> u64 {
        let sums = match self {
            VolumeSnapshot::Dense(g) => g.sums.len() + g.colour.len(),
            VolumeSnapshot::Blocks(g) => g.sums.len() + g.colour.len() + g.slots.len() * 8,
        };
        sums as u64 * 4
    }
}

/// A volume of either kind, behind one interface.
pub enum Volume {
    Dense(TsdfVolume),
    Blocks(BlockVolume),
}

impl Volume {
    pub fn new(ctx: &crate::gpu::GpuContext, config: VolumeConfig) -> crate::Result<Volume> {
        Ok(match config {
            VolumeConfig::Dense(c) => Volume::Dense(TsdfVolume::new(ctx, c)?),
            VolumeConfig::Blocks(c) => Volume::Blocks(BlockVolume::new(ctx, c)?),
        })
    }

    /// Records an integration or removal; `gray` is the image whose intensity is fused (same shape
    /// as `depth`). Call [`Volume::check`] after the submit: a block volume reports there a map it
    /// could not take.
    #[allow(clippy::too_many_arguments)]
    pub fn record_integrate(
        &mut self,
        ctx: &crate::gpu::GpuContext,
        rec: &mut crate::gpu::Recorder,
        depth: &crate::gpu::Tensor,
        weight: Option<&crate::gpu::Tensor>,
        gray: &crate::gpu::Tensor,
        k: &crate::keyframe::Intrinsics,
        t_wc: &crate::keyframe::Pose,
        sign: Sign,
    ) -> crate::Result<()> {
        match self {
            Volume::Dense(v) => v.record_integrate(ctx, rec, depth, weight, gray, k, t_wc, sign),
            Volume::Blocks(v) => v.record_integrate(ctx, rec, depth, weight, gray, k, t_wc, sign),
        }
    }

    /// After a submit of integrations: an error when the volume refused some of them (a full block
    /// pool; they changed no voxel). Waits for the GPU. A dense volume takes every map.
    pub fn check(&mut self, ctx: &crate::gpu::GpuContext) -> crate::Result<()> {
        match self {
            Volume::Dense(_) => Ok(()),
            Volume::Blocks(v) => v.check(ctx),
        }
    }

    /// A host copy of the volume ([`Volume::restore`] makes it a volume again, e.g. on a new
    /// device after a fault).
    pub fn snapshot(&self, ctx: &crate::gpu::GpuContext) -> crate::Result<VolumeSnapshot> {
        Ok(match self {
            Volume::Dense(v) => VolumeSnapshot::Dense(v.download(ctx)?),
            Volume::Blocks(v) => VolumeSnapshot::Blocks(v.download(ctx)?),
        })
    }

    /// A new volume of `config` holding `snapshot`, which must come from a volume of that kind.
    pub fn restore(ctx: &crate::gpu::GpuContext, config: VolumeConfig, snapshot: &VolumeSnapshot) -> crate::Result<Volume> {
        Ok(match (config, snapshot) {
            (VolumeConfig::Dense(c), VolumeSnapshot::Dense(g)) if g.config == c => Volume::Dense(TsdfVolume::restore(ctx, g)?),
            (VolumeConfig::Blocks(c), VolumeSnapshot::Blocks(g)) => Volume::Blocks(BlockVolume::restore(ctx, c, g)?),
            _ => return Err(crate::Error::invalid("TSDF snapshot", "was taken from a volume of another configuration")),
        })
    }

    /// Downloads the volume and extracts its mesh.
    pub fn mesh(&self, ctx: &crate::gpu::GpuContext, min_weight: f32) -> crate::Result<Mesh> {
        Ok(match self {
            Volume::Dense(v) => extract_mesh(&v.download(ctx)?, min_weight),
            Volume::Blocks(v) => extract_mesh(&v.download(ctx)?, min_weight),
        })
    }
}
