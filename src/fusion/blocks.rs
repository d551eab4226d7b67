//! The voxel-block TSDF volume (`wgsl/fusion/tsdf_blocks.wgsl`): blocks of 8^3 voxels allocated on
//! demand, for scenes larger than a dense grid allows. The GPU finds the blocks a depth map's
//! truncation band touches, gives new ones slots in one pool through a hash table, and updates
//! exactly those blocks with the dense kernel's per-voxel rule (`tsdf_update.wgsl`): an integration
//! is one recording with no host search and no readback. Free space far in front of a surface is not
//! stored (as in voxel hashing); near surfaces the values equal the dense grid's.
//!
//! A depth map the volume cannot take (its pool is full, or it reaches beyond the ±512 blocks the
//! table addresses around the origin) changes no voxel; [`BlockVolume::check`] reads that back after
//! the submit and returns it as an error naming how many maps were refused and why.

use std::collections::{HashMap, HashSet};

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
/// Block coordinates the table addresses, per axis: [-RANGE, RANGE).
pub const RANGE: i64 = 512;
const OCCUPIED: u32 = 0x4000_0000;
/// Pixels of a column one mark invocation takes.
const MARK_RUN: u32 = 8;
/// Workgroups of the update loop over the listed blocks.
const GROUPS: u32 = 64;
/// Words of the kernels' `state` (tsdf_blocks.wgsl).
const STATE_WORDS: usize = 8;
const POOL_FULL: u32 = 1;
const OUT_OF_RANGE: u32 = 2;
const TABLE_FULL: u32 = 4;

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
        if self.max_blocks == 0 || self.max_blocks > 1 << 24 {
            return Err(Error::invalid("TSDF block pool", format!("max_blocks {} must be in [1, 2^24]", self.max_blocks)));
        }
        Ok(())
    }

    /// The dense-kernel configuration whose voxel grid coincides with the blocks' (origin 0).
    fn as_dense(&self) -> TsdfConfig {
        TsdfConfig { origin: [0.0; 3], dims: [1, 1, 1], voxel_size: self.voxel_size, truncation: self.truncation }
    }

    /// Entries of the hash table: a power of two with room for twice the pool, so probes stay short.
    pub fn table_size(&self) -> u32 {
        (2 * self.max_blocks).next_power_of_two().max(1024)
    }
}

/// The block volume on the GPU: the pool and the hash table that maps block coordinates to its slots.
pub struct BlockVolume {
    pub config: BlockConfig,
    /// `[max_blocks * 512]` (sum w * tsdf, sum w) pairs.
    pub pool: Tensor,
    /// `[max_blocks * 512]` sums w * intensity, voxel for voxel beside `pool`.
    pub colour: Tensor,
    /// `[table]` packed block coordinates ([`block_key`]), 0 for an empty entry.
    pub keys: Tensor,
    /// `[table]` the entry's pool slot + 1, 0 for none.
    pub slots: Tensor,
    /// `[table]` the number of the last integration that listed the entry.
    stamps: Tensor,
    /// `[table]` the entries the latest integration listed (scratch).
    pub touched: Tensor,
    /// `[8]` the kernels' counters and flags (tsdf_blocks.wgsl).
    state: Tensor,
    /// Integrations recorded, the stamp of the next one.
    frame: u32,
    /// Blocks allocated, as of the last [`BlockVolume::check`] or download.
    allocated: usize,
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
        let table = config.table_size();
        let vector = |n: u32| Tensor::empty(ctx, Shape::new(1, 1, 1, n));
        let volume = BlockVolume {
            config,
            pool: Tensor::empty(ctx, Shape::new(1, 1, config.max_blocks, 2 * BLOCK_VOXELS as u32)),
            colour: Tensor::empty(ctx, Shape::new(1, 1, config.max_blocks, BLOCK_VOXELS as u32)),
            keys: vector(table),
            slots: vector(table),
            stamps: vector(table),
            touched: vector(table),
            state: vector(STATE_WORDS as u32),
            frame: 0,
            allocated: 0,
        };
        let mut rec = ctx.recorder("tsdf blocks clear");
        for t in [&volume.pool, &volume.colour, &volume.keys, &volume.slots, &volume.stamps, &volume.state] {
            record_fill(ctx, &mut rec, t, 0.0)?;
        }
        rec.submit();
        Ok(volume)
    }

    /// Blocks allocated, as of the last [`BlockVolume::check`].
    pub fn allocated(&self) -> usize {
        self.allocated
    }

    /// Records the integration (or removal) of `depth` (`[1, 1, H, W]`) seen with intrinsics `k`
    /// from `t_wc`, optional per-pixel weights, and the gray image fused beside the distance. The
    /// blocks the map touches are found and, when adding, allocated on the GPU. A map the volume
    /// cannot take changes nothing; [`BlockVolume::check`] reports it after the submit.
    #[allow(clippy::too_many_arguments)]
    pub fn record_integrate(
        &mut self,
        ctx: &GpuContext,
        rec: &mut Recorder,
        depth: &Tensor,
        weight: Option<&Tensor>,
        gray: &Tensor,
        k: &Intrinsics,
        t_wc: &Pose,
        sign: Sign,
    ) -> Result<()> {
        check_integration_inputs(depth, weight, gray, k, t_wc)?;
        let s = depth.shape;
        let c = self.config;
        let constants = Constants {
            values: &[
                ("W", s.w),
                ("H", s.h),
                ("HAS_WEIGHT", weight.is_some() as u32),
                ("MAX_BLOCKS", c.max_blocks),
                ("TABLE", c.table_size()),
                ("GROUPS", GROUPS),
                ("RUN", MARK_RUN),
            ],
            typed: &[],
        };
        let kernel = |entry: &str| ctx.specialised_kernel("tsdf_blocks", entry, constants, || tsdf_source(SRC));
        // Stamps hold the frame that listed an entry; 0 is the table's initial value.
        self.frame = self.frame.checked_add(1).unwrap_or(1);
        let mut uniform = integration_uniform(&c.as_dense(), k, t_wc, sign);
        uniform[22] = f32::from_bits(self.frame);
        let params = Tensor::upload(ctx, Shape::new(1, 1, 1, 24), &uniform)?;
        let buffers =
            [depth, weight.unwrap_or(depth), &params, gray, &self.pool, &self.colour, &self.keys, &self.slots, &self.stamps, &self.touched, &self.state];
        for (entry, workgroups) in
            [("begin", [1, 1, 1]), ("mark", [s.w.div_ceil(64), s.h.div_ceil(MARK_RUN), 1]), ("validate", [1, 1, 1]), ("update", [GROUPS, 1, 1])]
        {
            let kernel = kernel(entry)?;
            rec.dispatch(&kernel, &buffers, workgroups)?;
        }
        Ok(())
    }

    /// Reads the volume's counters back (waiting for the work submitted so far): updates
    /// [`BlockVolume::allocated`], and returns an error when depth maps integrated since the last
    /// check were refused. A refused map changed no voxel (it may have reserved empty blocks).
    pub fn check(&mut self, ctx: &GpuContext) -> Result<()> {
        let state: Vec<u32> = self.state.download(ctx)?.iter().map(|v| v.to_bits()).collect();
        let max = self.config.max_blocks as usize;
        self.allocated = (state[0] as usize).min(max);
        let (refused, why) = (state[2], state[4]);
        if refused == 0 {
            return Ok(());
        }
        let mut cleared = state.clone();
        cleared[2] = 0;
        cleared[4] = 0;
        self.state.write(ctx, bytemuck::cast_slice(&cleared))?;
        let mut reasons = Vec::new();
        if why & POOL_FULL != 0 {
            let wanted = (state[0] as usize).saturating_sub(max);
            reasons.push(format!("full: all {max} blocks are allocated and at least {wanted} more were needed; raise max_blocks or the voxel size"));
        }
        if why & OUT_OF_RANGE != 0 {
            let extent = RANGE as f32 * BLOCK as f32 * self.config.voxel_size;
            reasons.push(format!("a depth map reaches beyond the {RANGE} blocks ({extent} m) the volume addresses from the origin along each axis; raise the voxel size or cut far depth"));
        }
        if why & TABLE_FULL != 0 {
            reasons.push(format!("full: its table of {} entries holds no more blocks", self.config.table_size()));
        }
        Err(Error::invalid("TSDF block pool", format!("{refused} depth map(s) since the last check were not fused (no voxel changed): {}", reasons.join("; "))))
    }

    /// Downloads the allocated blocks (only the used part of the pool crosses the bus).
    pub fn download(&self, ctx: &GpuContext) -> Result<BlockGrid> {
        let bits = |t: &Tensor| -> Result<Vec<u32>> { Ok(t.download(ctx)?.iter().map(|v| v.to_bits()).collect()) };
        let (keys, slot_plus_one) = (bits(&self.keys)?, bits(&self.slots)?);
        let slots: HashMap<[i64; 3], u32> =
            keys.iter().zip(&slot_plus_one).filter(|(&k, &s)| k != 0 && s != 0).map(|(&k, &s)| (block_of_key(k), s - 1)).collect();
        let n = slots.len();
        let sums = self.pool.download_prefix(ctx, n * BLOCK_VOXELS * 2)?;
        let colour = self.colour.download_prefix(ctx, n * BLOCK_VOXELS)?;
        Ok(BlockGrid { voxel_size: self.config.voxel_size, slots, sums, colour })
    }

    /// A new volume holding `grid` (a [`BlockVolume::download`] of a volume with this
    /// configuration's voxel size): its blocks keep their slots, the rest of the pool is empty.
    pub fn restore(ctx: &GpuContext, config: BlockConfig, grid: &BlockGrid) -> Result<BlockVolume> {
        let n = grid.slots.len();
        let slots_dense = grid.slots.values().all(|&s| (s as usize) < n) && grid.slots.values().collect::<HashSet<_>>().len() == n;
        let sizes_match = grid.sums.len() == n * BLOCK_VOXELS * 2 && grid.colour.len() == n * BLOCK_VOXELS;
        let in_range = grid.slots.keys().all(|b| b.iter().all(|c| (-RANGE..RANGE).contains(c)));
        if grid.voxel_size != config.voxel_size || n > config.max_blocks as usize || !sizes_match || !slots_dense || !in_range {
            return Err(Error::invalid(
                "TSDF block snapshot",
                format!(
                    "{n} blocks of {} m voxels ({} sums) do not fit a pool of {} blocks of {} m",
                    grid.voxel_size,
                    grid.sums.len(),
                    config.max_blocks,
                    config.voxel_size
                ),
            ));
        }
        let mut volume = BlockVolume::new(ctx, config)?;
        let table = config.table_size() as usize;
        let (mut keys, mut slots) = (vec![0u32; table], vec![0u32; table]);
        for (b, &slot) in &grid.slots {
            let key = block_key(*b);
            let mut h = (table_hash(key) as usize) & (table - 1);
            while keys[h] != 0 {
                h = (h + 1) & (table - 1);
            }
            keys[h] = key;
            slots[h] = slot + 1;
        }
        volume.keys.write(ctx, bytemuck::cast_slice(&keys))?;
        volume.slots.write(ctx, bytemuck::cast_slice(&slots))?;
        let mut state = [0u32; STATE_WORDS];
        state[0] = n as u32;
        volume.state.write(ctx, bytemuck::cast_slice(&state))?;
        volume.pool.write_prefix(ctx, &grid.sums)?;
        volume.colour.write_prefix(ctx, &grid.colour)?;
        volume.allocated = n;
        Ok(volume)
    }
}

/// The table key of block `b` (each coordinate in [-RANGE, RANGE)): 10 bits per axis and the
/// occupied bit, as the kernel packs it.
pub fn block_key(b: [i64; 3]) -> u32 {
    let e = b.map(|c| (c + RANGE) as u32);
    OCCUPIED | (e[2] << 20) | (e[1] << 10) | e[0]
}

fn block_of_key(key: u32) -> [i64; 3] {
    [0, 10, 20].map(|shift| ((key >> shift) & 1023) as i64 - RANGE)
}

/// The kernel's table hash (lowbias32).
fn table_hash(key: u32) -> u32 {
    let mut x = key;
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// Plain reference of the mark kernel: the blocks `depth` seen from `t_wc` touches within its
/// truncation band, sorted, in the kernel's f32 arithmetic on the same uniform values. For every
/// valid pixel, the segment of its ray from depth `max(d - truncation, 1e-6)` to `d + truncation`,
/// widened by half a voxel plus the pixel's footprint at the far end, so that every voxel whose
/// centre falls on that pixel within the band is covered. `Err` holds the blocks found when some
/// pixel's band lies outside the addressable range (the kernel refuses such a map).
pub fn touched_blocks_ref(config: &BlockConfig, depth: &[f32], k: &Intrinsics, t_wc: &Pose) -> std::result::Result<Vec<[i64; 3]>, Vec<[i64; 3]>> {
    let u = integration_uniform(&config.as_dense(), k, t_wc, Sign::Add);
    let row = |r: usize| [u[4 * r], u[4 * r + 1], u[4 * r + 2]];
    let (r0, r1, r2) = (row(0), row(1), row(2));
    let (t0, t1, t2) = (u[3], u[7], u[11]);
    let [fx, fy, cx, cy] = [u[12], u[13], u[14], u[15]];
    let (voxel, trunc) = (u[19], u[20]);
    let block = 8.0 * voxel;
    let centre: [f32; 3] = std::array::from_fn(|a| -(t0 * r0[a] + t1 * r1[a] + t2 * r2[a]));
    let mut set = HashSet::new();
    let mut outside = false;
    for v in 0..k.height {
        for x_pix in 0..k.width {
            let d = depth[(v * k.width + x_pix) as usize];
            if !(d > 0.0 && d < 3.0e38) {
                continue;
            }
            let dir = [(x_pix as f32 - cx) / fx, (v as f32 - cy) / fy, 1.0f32];
            let ray: [f32; 3] = std::array::from_fn(|a| dir[0] * r0[a] + dir[1] * r1[a] + dir[2] * r2[a]);
            let (z0, z1) = ((d - trunc).max(1e-6), d + trunc);
            let p0: [f32; 3] = std::array::from_fn(|a| centre[a] + z0 * ray[a]);
            let p1: [f32; 3] = std::array::from_fn(|a| centre[a] + z1 * ray[a]);
            let m = 0.5 * voxel + 0.71 / fx.min(fy) * z1;
            let lo: [f32; 3] = std::array::from_fn(|a| ((p0[a].min(p1[a]) - m) / block).floor());
            let hi: [f32; 3] = std::array::from_fn(|a| ((p0[a].max(p1[a]) + m) / block).floor());
            if lo.iter().any(|&c| c < -(RANGE as f32)) || hi.iter().any(|&c| c >= RANGE as f32) {
                outside = true;
                continue;
            }
            let step: [f32; 3] = std::array::from_fn(|a| p1[a] - p0[a]);
            for bz in lo[2] as i64..=hi[2] as i64 {
                for by in lo[1] as i64..=hi[1] as i64 {
                    for bx in lo[0] as i64..=hi[0] as i64 {
                        let b = [bx, by, bz];
                        let box_lo = b.map(|c| c as f32 * block - m);
                        let box_hi = b.map(|c| (c + 1) as f32 * block + m);
                        if segment_meets_box(p0, step, box_lo, box_hi) {
                            set.insert(b);
                        }
                    }
                }
            }
        }
    }
    let mut out: Vec<[i64; 3]> = set.into_iter().collect();
    out.sort_unstable();
    if outside {
        Err(out)
    } else {
        Ok(out)
    }
}

/// Whether `p0 + t step`, t in [0, 1], meets the box [lo, hi] (the kernel's slab test).
fn segment_meets_box(p0: [f32; 3], step: [f32; 3], lo: [f32; 3], hi: [f32; 3]) -> bool {
    let (mut t_in, mut t_out) = (0.0f32, 1.0f32);
    for a in 0..3 {
        if step[a] == 0.0 {
            if p0[a] < lo[a] || p0[a] > hi[a] {
                return false;
            }
        } else {
            let (ta, tb) = ((lo[a] - p0[a]) / step[a], (hi[a] - p0[a]) / step[a]);
            t_in = t_in.max(ta.min(tb));
            t_out = t_out.min(ta.max(tb));
        }
    }
    t_in <= t_out
}

/// The block volume on the host.
#[derive(Clone, Debug)]
pub struct BlockGrid {
    pub voxel_size: f32,
    pub slots: HashMap<[i64; 3], u32>,
    /// `sums[2 (512 slot + local)]`, `+ 1`: (sum w * tsdf, sum w).
    pub sums: Vec<f32>,
    /// `colour[512 slot + local]`: sum w * intensity.
    pub colour: Vec<f32>,
}

/// Equal when the same blocks hold the same sums, whichever slots they have (the GPU hands slots out
/// in the order its invocations arrive).
impl PartialEq for BlockGrid {
    fn eq(&self, other: &BlockGrid) -> bool {
        fn block(g: &BlockGrid, slot: u32) -> (&[f32], &[f32]) {
            let s = slot as usize;
            (&g.sums[2 * BLOCK_VOXELS * s..2 * BLOCK_VOXELS * (s + 1)], &g.colour[BLOCK_VOXELS * s..BLOCK_VOXELS * (s + 1)])
        }
        self.voxel_size == other.voxel_size
            && self.slots.len() == other.slots.len()
            && self.slots.iter().all(|(b, &s)| other.slots.get(b).is_some_and(|&t| block(self, s) == block(other, t)))
    }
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
