//! The voxel-block TSDF volume (`wgsl/fusion/tsdf_blocks.wgsl`): blocks of 8^3 voxels allocated on
//! demand, for scenes larger than a dense grid allows. The host finds the blocks a depth map's
//! truncation band touches and gives them slots in one GPU pool; the kernel updates exactly those
//! blocks with the dense kernel's per-voxel rule (`tsdf_update.wgsl`). Free space far in front of
//! a surface is not stored (as in voxel hashing); near surfaces the values equal the dense grid's.

use std::collections::{HashMap, HashSet};
use std::hash::{BuildHasherDefault, Hasher};

use glam::DVec3;

use super::mesh::VoxelField;
use super::tsdf::{check_integration_inputs, integration_uniform, tsdf_source, Sign, TsdfConfig};
use crate::gpu::common::record_fill;
use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::{Intrinsics, Pose};
use crate::{Error, Result};

const SRC: &str = include_str!("../../wgsl/fusion/tsdf_blocks.wgsl");

/// Voxels per block edge.
pub const BLOCK: i64 = 8;
const BLOCK_VOXELS: usize = 512;

/// Settings of a [`BlockVolume`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BlockConfig {
    pub voxel_size: f32,
    /// Truncation distance (m), at least one voxel.
    pub truncation: f32,
    /// Pool size in blocks (4 KiB each); at most the adapter's largest binding.
    pub max_blocks: u32,
}

impl BlockConfig {
    pub fn validate(&self) -> Result<()> {
        if !(self.voxel_size.is_finite() && self.voxel_size > 0.0) {
            return Err(Error::invalid("voxel size", format!("{} must be finite and > 0", self.voxel_size)));
        }
        if !(self.truncation.is_finite() && self.truncation >= self.voxel_size) {
            return Err(Error::invalid("truncation", format!("{} m must be finite and at least one voxel ({} m)", self.truncation, self.voxel_size)));
        }
        if self.max_blocks == 0 {
            return Err(Error::invalid("TSDF block pool", "max_blocks must be at least 1"));
        }
        Ok(())
    }

    /// The dense-kernel configuration whose voxel grid coincides with the blocks' (origin 0).
    fn as_dense(&self) -> TsdfConfig {
        TsdfConfig { origin: [0.0; 3], dims: [1, 1, 1], voxel_size: self.voxel_size, truncation: self.truncation }
    }
}

/// The block volume on the GPU, with its block table on the host.
pub struct BlockVolume {
    pub config: BlockConfig,
    /// `[max_blocks * 512]` (sum w * tsdf, sum w) pairs.
    pub pool: Tensor,
    /// `[max_blocks * 512]` sums w * intensity, voxel for voxel beside `pool`.
    pub colour: Tensor,
    slots: HashMap<[i64; 3], u32>,
}

impl BlockVolume {
    pub fn new(ctx: &GpuContext, config: BlockConfig) -> Result<BlockVolume> {
        config.validate()?;
        let bytes = config.max_blocks as u64 * BLOCK_VOXELS as u64 * 8;
        let limit = ctx.device.limits().max_storage_buffer_binding_size as u64;
        if bytes > limit {
            return Err(Error::invalid(
                "TSDF block pool",
                format!("{} blocks need {} MiB, over this adapter's {} MiB binding limit", config.max_blocks, bytes >> 20, limit >> 20),
            ));
        }
        let pool = Tensor::empty(ctx, Shape::new(1, 1, config.max_blocks, 2 * BLOCK_VOXELS as u32));
        let colour = Tensor::empty(ctx, Shape::new(1, 1, config.max_blocks, BLOCK_VOXELS as u32));
        let mut rec = ctx.recorder("tsdf blocks clear");
        record_fill(ctx, &mut rec, &pool, 0.0)?;
        record_fill(ctx, &mut rec, &colour, 0.0)?;
        rec.submit();
        Ok(BlockVolume { config, pool, colour, slots: HashMap::new() })
    }

    /// Blocks allocated so far.
    pub fn allocated(&self) -> usize {
        self.slots.len()
    }

    /// Records the integration (or removal) of `depth` (`[1, 1, H, W]` on the GPU, and the same
    /// values on the host, from which the touched blocks are found) seen with intrinsics `k` from
    /// `t_wc`, optional per-pixel weights, and the gray image fused beside the distance. New blocks
    /// are allocated when adding; a full pool is an error that changes nothing.
    #[allow(clippy::too_many_arguments)]
    pub fn record_integrate(
        &mut self,
        ctx: &GpuContext,
        rec: &mut Recorder,
        depth: &Tensor,
        depth_host: &[f32],
        weight: Option<&Tensor>,
        gray: &Tensor,
        k: &Intrinsics,
        t_wc: &Pose,
        sign: Sign,
    ) -> Result<()> {
        check_integration_inputs(depth, weight, gray, k, t_wc)?;
        let s = depth.shape;
        if depth_host.len() != s.hw() {
            return Err(Error::invalid("depth map", format!("{} host values for the {}x{} map on the device", depth_host.len(), s.w, s.h)));
        }
        let touched = touched_blocks(&self.config, depth_host, k, t_wc);
        let new: Vec<[i64; 3]> = touched.iter().filter(|b| !self.slots.contains_key(*b)).copied().collect();
        let listed: Vec<[i64; 3]> = match sign {
            Sign::Add => {
                if self.slots.len() + new.len() > self.config.max_blocks as usize {
                    return Err(Error::invalid(
                        "TSDF block pool",
                        format!("full: {} blocks allocated, {} more needed, {} available; raise max_blocks or the voxel size", self.slots.len(), new.len(), self.config.max_blocks),
                    ));
                }
                for b in &new {
                    let slot = self.slots.len() as u32;
                    self.slots.insert(*b, slot);
                }
                touched
            }
            // A map removed again touches the blocks it was added to; unallocated ones hold nothing.
            Sign::Remove => touched.into_iter().filter(|b| self.slots.contains_key(b)).collect(),
        };
        if listed.is_empty() {
            return Ok(());
        }
        let table: Vec<i32> = listed.iter().flat_map(|b| [b[0] as i32, b[1] as i32, b[2] as i32, self.slots[b] as i32]).collect();
        let table = Tensor::upload(ctx, Shape::new(1, 1, listed.len() as u32, 4), bytemuck::cast_slice(&table))?;
        let n = listed.len() as u32;
        let has_weight = weight.is_some() as u32;
        let constants = Constants { values: &[("W", s.w), ("H", s.h), ("HAS_WEIGHT", has_weight)], typed: &[] };
        let kernel = ctx.specialised_kernel("tsdf_blocks", "main", constants, || tsdf_source(SRC))?;
        let mut uniform = integration_uniform(&self.config.as_dense(), k, t_wc, sign);
        uniform[22] = n as f32; // exact: pools hold far fewer than 2^24 blocks
        let params = Tensor::upload(ctx, Shape::new(1, 1, 1, 24), &uniform)?;
        let buffers = [depth, weight.unwrap_or(depth), &params, gray, &self.pool, &self.colour, &table];
        rec.dispatch(&kernel, &buffers, [n.min(65535), n.div_ceil(65535), 1])
    }

    /// Downloads the allocated blocks (only the used part of the pool crosses the bus).
    pub fn download(&self, ctx: &GpuContext) -> Result<BlockGrid> {
        let sums = self.pool.download_prefix(ctx, self.slots.len() * BLOCK_VOXELS * 2)?;
        let colour = self.colour.download_prefix(ctx, self.slots.len() * BLOCK_VOXELS)?;
        Ok(BlockGrid { voxel_size: self.config.voxel_size, slots: self.slots.clone(), sums, colour })
    }

    /// A new volume holding `grid` (a [`BlockVolume::download`] of a volume with this
    /// configuration's voxel size): its blocks keep their slots, the rest of the pool is empty.
    pub fn restore(ctx: &GpuContext, config: BlockConfig, grid: &BlockGrid) -> Result<BlockVolume> {
        let n = grid.slots.len();
        let slots_dense = grid.slots.values().all(|&s| (s as usize) < n) && grid.slots.values().collect::<HashSet<_>>().len() == n;
        let sizes_match = grid.sums.len() == n * BLOCK_VOXELS * 2 && grid.colour.len() == n * BLOCK_VOXELS;
        if grid.voxel_size != config.voxel_size || n > config.max_blocks as usize || !sizes_match || !slots_dense {
            return Err(Error::invalid(
                "TSDF block snapshot",
                format!("{n} blocks of {} m voxels ({} sums) do not fit a pool of {} blocks of {} m", grid.voxel_size, grid.sums.len(), config.max_blocks, config.voxel_size),
            ));
        }
        let mut volume = BlockVolume::new(ctx, config)?;
        volume.pool.write_prefix(ctx, &grid.sums)?;
        volume.colour.write_prefix(ctx, &grid.colour)?;
        volume.slots = grid.slots.clone();
        Ok(volume)
    }
}

/// The blocks `depth` seen from `t_wc` touches within its truncation band, sorted: for every valid
/// pixel, points along its ray from `d - truncation` to `d + truncation` at most one voxel apart,
/// each widened by half a voxel plus the pixel's footprint, so that every voxel whose centre falls
/// on that pixel within the band is covered. Neighbouring pixels and samples name the same few blocks
/// over and over: a small direct-mapped table of recent keys skips those before the hash set (the
/// result is [`touched_blocks_ref`]'s exactly).
pub fn touched_blocks(config: &BlockConfig, depth: &[f32], k: &Intrinsics, t_wc: &Pose) -> Vec<[i64; 3]> {
    const RECENT: usize = 4096;
    let mut recent = vec![[i64::MIN; 3]; RECENT];
    let mut set: HashSet<[i64; 3], BuildHasherDefault<BlockHasher>> = HashSet::default();
    for_each_candidate_block(config, depth, k, t_wc, |b| {
        let slot = (b[0].wrapping_mul(73_856_093) ^ b[1].wrapping_mul(19_349_663) ^ b[2].wrapping_mul(83_492_791)) as usize % RECENT;
        if recent[slot] != b {
            recent[slot] = b;
            set.insert(b);
        }
    });
    let mut out: Vec<[i64; 3]> = set.into_iter().collect();
    out.sort_unstable();
    out
}

/// Plain reference of [`touched_blocks`]: every candidate block into a standard hash set.
pub fn touched_blocks_ref(config: &BlockConfig, depth: &[f32], k: &Intrinsics, t_wc: &Pose) -> Vec<[i64; 3]> {
    let mut set = std::collections::HashSet::new();
    for_each_candidate_block(config, depth, k, t_wc, |b| {
        set.insert(b);
    });
    let mut out: Vec<[i64; 3]> = set.into_iter().collect();
    out.sort_unstable();
    out
}

/// Calls `visit` with every block the sampled truncation band of every valid pixel overlaps (with
/// repeats).
fn for_each_candidate_block(config: &BlockConfig, depth: &[f32], k: &Intrinsics, t_wc: &Pose, mut visit: impl FnMut([i64; 3])) {
    let (voxel, trunc) = (config.voxel_size as f64, config.truncation as f64);
    let block = voxel * BLOCK as f64;
    let steps = (2.0 * trunc / voxel).ceil().max(1.0) as usize;
    let (rotation, centre) = (t_wc.rotation_matrix(), t_wc.translation());
    for v in 0..k.height {
        for u in 0..k.width {
            let d = depth[(v * k.width + u) as usize] as f64;
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            // World ray of the pixel with unit camera z: a point at depth z is centre + z * ray.
            let ray = rotation * k.backproject(u as f64, v as f64, 1.0);
            for i in 0..=steps {
                let z = (d - trunc + 2.0 * trunc * i as f64 / steps as f64).max(1e-6);
                let x: DVec3 = centre + z * ray;
                let margin = 0.5 * voxel + 0.71 * z / k.fx.min(k.fy);
                let lo = ((x - DVec3::splat(margin)) / block).floor();
                let hi = ((x + DVec3::splat(margin)) / block).floor();
                for bz in lo.z as i64..=hi.z as i64 {
                    for by in lo.y as i64..=hi.y as i64 {
                        for bx in lo.x as i64..=hi.x as i64 {
                            visit([bx, by, bz]);
                        }
                    }
                }
            }
        }
    }
}

/// A fast hash for block coordinates (the std SipHash dominated the block search): multiply-xor
/// mixing of each coordinate, as FxHash does. Not DoS-resistant, which block keys need not be.
#[derive(Default)]
struct BlockHasher(u64);

impl Hasher for BlockHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_i64(&mut self, v: i64) {
        self.write_u64(v as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

/// The block volume on the host.
#[derive(Clone, Debug, PartialEq)]
pub struct BlockGrid {
    pub voxel_size: f32,
    pub slots: HashMap<[i64; 3], u32>,
    /// `sums[2 (512 slot + local)]`, `+ 1`: (sum w * tsdf, sum w).
    pub sums: Vec<f32>,
    /// `colour[512 slot + local]`: sum w * intensity.
    pub colour: Vec<f32>,
}

impl BlockGrid {
    /// Index of global voxel `p` in the pool, when its block is allocated.
    fn voxel_index(&self, p: [i64; 3]) -> Option<usize> {
        let b = p.map(|c| c.div_euclid(BLOCK));
        let l = p.map(|c| c.rem_euclid(BLOCK) as usize);
        let slot = *self.slots.get(&b)? as usize;
        Some(slot * BLOCK_VOXELS + (l[2] * 8 + l[1]) * 8 + l[0])
    }

    /// (sum w * tsdf, sum w) of global voxel `p`, when its block is allocated.
    pub fn sums_at(&self, p: [i64; 3]) -> Option<(f32, f32)> {
        let i = self.voxel_index(p)?;
        Some((self.sums[2 * i], self.sums[2 * i + 1]))
    }

    /// Sum w * intensity of global voxel `p`, when its block is allocated.
    pub fn colour_at(&self, p: [i64; 3]) -> Option<f32> {
        Some(self.colour[self.voxel_index(p)?])
    }
}

impl VoxelField for BlockGrid {
    fn voxel_size(&self) -> f32 {
        self.voxel_size
    }

    fn tsdf(&self, p: [i64; 3], min_weight: f32) -> Option<f32> {
        let (sw, w) = self.sums_at(p)?;
        (w > min_weight).then(|| sw / w)
    }

    fn intensity(&self, p: [i64; 3]) -> f32 {
        match (self.sums_at(p), self.colour_at(p)) {
            (Some((_, w)), Some(c)) if w > 0.0 => c / w,
            _ => 0.0,
        }
    }

    fn centre(&self, p: [i64; 3]) -> [f32; 3] {
        p.map(|c| (c as f32 + 0.5) * self.voxel_size)
    }

    fn cube_origins(&self) -> Box<dyn Iterator<Item = [i64; 3]> + '_> {
        let mut blocks: Vec<[i64; 3]> = self.slots.keys().copied().collect();
        blocks.sort_unstable();
        Box::new(blocks.into_iter().flat_map(|b| {
            (0..BLOCK).flat_map(move |z| (0..BLOCK).flat_map(move |y| (0..BLOCK).map(move |x| [b[0] * BLOCK + x, b[1] * BLOCK + y, b[2] * BLOCK + z])))
        }))
    }
}
