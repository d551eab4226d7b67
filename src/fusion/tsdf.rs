//! The dense TSDF volume: GPU integration kernel and its plain-Rust reference.

use crate::gpu::common::record_fill;
use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::{Intrinsics, Pose};
use crate::{Error, Result};

const UPDATE_SRC: &str = include_str!("../../wgsl/fusion/tsdf_update.wgsl");
const SRC: &str = include_str!("../../wgsl/fusion/tsdf.wgsl");

/// A TSDF kernel's template: the shared voxel update, then the kernel.
pub(crate) fn tsdf_source(kernel: &str) -> String {
    format!("{UPDATE_SRC}\n{kernel}")
}

/// A bounded, axis-aligned voxel grid in world coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TsdfConfig {
    /// World position of the grid's minimum corner (m).
    pub origin: [f32; 3],
    /// Voxels along x, y, z.
    pub dims: [u32; 3],
    /// Edge length of a voxel (m).
    pub voxel_size: f32,
    /// Truncation distance (m); at least one voxel.
    pub truncation: f32,
}

impl TsdfConfig {
    /// The grid covering `[min, max]` (world, metres) with voxels of `voxel_size` and a truncation
    /// of `truncation_voxels` voxels.
    pub fn covering(min: [f32; 3], max: [f32; 3], voxel_size: f32, truncation_voxels: f32) -> Result<TsdfConfig> {
        if !(voxel_size.is_finite() && voxel_size > 0.0) {
            return Err(Error::invalid("voxel size", format!("{voxel_size} must be finite and > 0")));
        }
        let mut dims = [0u32; 3];
        for a in 0..3 {
            let extent = max[a] - min[a];
            if !(extent.is_finite() && extent > 0.0) {
                return Err(Error::invalid("TSDF bounds", format!("axis {a}: [{}, {}] is empty or not finite", min[a], max[a])));
            }
            dims[a] = (extent / voxel_size).ceil().max(1.0) as u32;
        }
        let config = TsdfConfig { origin: min, dims, voxel_size, truncation: truncation_voxels * voxel_size };
        config.validate()?;
        Ok(config)
    }

    pub fn num_voxels(&self) -> u64 {
        self.dims.iter().map(|&d| d as u64).product()
    }

    pub fn validate(&self) -> Result<()> {
        if !self.origin.iter().all(|v| v.is_finite()) {
            return Err(Error::invalid("TSDF origin", format!("{:?} is not finite", self.origin)));
        }
        if !(self.voxel_size.is_finite() && self.voxel_size > 0.0) {
            return Err(Error::invalid("voxel size", format!("{} must be finite and > 0", self.voxel_size)));
        }
        if !(self.truncation.is_finite() && self.truncation >= self.voxel_size) {
            return Err(Error::invalid("truncation", format!("{} m must be finite and at least one voxel ({} m)", self.truncation, self.voxel_size)));
        }
        if self.dims.iter().any(|&d| d == 0) {
            return Err(Error::invalid("TSDF dimensions", format!("{:?} has a zero axis", self.dims)));
        }
        Ok(())
    }

    /// Centre of voxel (x, y, z) in world coordinates.
    pub fn voxel_centre(&self, x: u32, y: u32, z: u32) -> [f32; 3] {
        let c = [x, y, z];
        std::array::from_fn(|a| self.origin[a] + (c[a] as f32 + 0.5) * self.voxel_size)
    }
}

/// Integrate (+1) or remove (-1) a depth map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sign {
    Add,
    Remove,
}

impl Sign {
    fn value(self) -> f32 {
        match self {
            Sign::Add => 1.0,
            Sign::Remove => -1.0,
        }
    }
}

/// The 24 floats of the kernels' `Integration` uniform.
pub(crate) fn integration_uniform(config: &TsdfConfig, k: &Intrinsics, t_wc: &Pose, sign: Sign) -> [f32; 24] {
    let t_cw = t_wc.inverse();
    let r = t_cw.rotation_matrix();
    let t = t_cw.translation();
    let mut u = [0.0f32; 24];
    for row in 0..3 {
        let rr = r.row(row);
        u[4 * row..4 * row + 4].copy_from_slice(&[rr.x as f32, rr.y as f32, rr.z as f32, t[row] as f32]);
    }
    u[12..16].copy_from_slice(&[k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32]);
    u[16..19].copy_from_slice(&config.origin);
    u[19] = config.voxel_size;
    u[20] = config.truncation;
    u[21] = sign.value();
    u
}

/// The volume on the GPU: `[NZ, NY, NX]` voxels of (sum w * tsdf, sum w), x fastest, and beside
/// them sum w * intensity (its own buffer, so that each binding stays within the device's limit).
pub struct TsdfVolume {
    pub config: TsdfConfig,
    pub voxels: Tensor,
    pub colour: Tensor,
}

impl TsdfVolume {
    /// An empty volume (all sums 0). Fails when the grid exceeds the adapter's largest storage
    /// binding (lavapipe: 128 MiB, 16 M voxels).
    pub fn new(ctx: &GpuContext, config: TsdfConfig) -> Result<TsdfVolume> {
        config.validate()?;
        let bytes = config.num_voxels() * 8;
        let limit = ctx.device.limits().max_storage_buffer_binding_size as u64;
        if bytes > limit || config.num_voxels() * 2 > u32::MAX as u64 {
            return Err(Error::invalid(
                "TSDF dimensions",
                format!(
                    "{:?} voxels need {} MiB, over this adapter's {} MiB binding limit: use larger voxels or smaller bounds",
                    config.dims,
                    bytes >> 20,
                    limit >> 20
                ),
            ));
        }
        let [nx, ny, nz] = config.dims;
        let voxels = Tensor::empty(ctx, Shape::new(1, nz, ny, 2 * nx));
        let colour = Tensor::empty(ctx, Shape::new(1, nz, ny, nx));
        fill(ctx, &[&voxels, &colour])?;
        Ok(TsdfVolume { config, voxels, colour })
    }

    /// Records the integration (or removal) of `depth` `[1, 1, H, W]` (metres, 0 = invalid) seen with
    /// intrinsics `k` from camera-to-world pose `t_wc`, with optional per-pixel weights
    /// `[1, 1, H, W]` (>= 0; e.g. from the predicted uncertainty), else weight 1, and the gray image
    /// `[1, 1, H, W]` (in [0, 1]) whose intensity is fused beside the distance.
    #[allow(clippy::too_many_arguments)]
    pub fn record_integrate(
        &self,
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
        let [nx, ny, nz] = self.config.dims;
        let has_weight = weight.is_some() as u32;
        let constants = Constants { values: &[("NX", nx), ("NY", ny), ("NZ", nz), ("W", s.w), ("H", s.h), ("HAS_WEIGHT", has_weight)], typed: &[] };
        let kernel = ctx.specialised_kernel("tsdf", "main", constants, || tsdf_source(SRC))?;
        let params = Tensor::upload(ctx, Shape::new(1, 1, 1, 24), &integration_uniform(&self.config, k, t_wc, sign))?;
        let buffers = [depth, weight.unwrap_or(depth), &params, gray, &self.voxels, &self.colour];
        rec.dispatch(&kernel, &buffers, [nx.div_ceil(8), ny.div_ceil(8), nz.div_ceil(4)])
    }

    /// Downloads the sums.
    pub fn download(&self, ctx: &GpuContext) -> Result<TsdfGrid> {
        Ok(TsdfGrid { config: self.config, sums: self.voxels.download(ctx)?, colour: self.colour.download(ctx)? })
    }

    /// A new volume holding `grid` (a [`TsdfVolume::download`]).
    pub fn restore(ctx: &GpuContext, grid: &TsdfGrid) -> Result<TsdfVolume> {
        let volume = TsdfVolume::new(ctx, grid.config)?;
        volume.voxels.write(ctx, &grid.sums)?;
        volume.colour.write(ctx, &grid.colour)?;
        Ok(volume)
    }

    /// Resets every voxel to empty.
    pub fn clear(&self, ctx: &GpuContext) -> Result<()> {
        fill(ctx, &[&self.voxels, &self.colour])
    }
}

/// The checks both volumes make on an integration's inputs: a valid camera, a contiguous
/// `[1, 1, H, W]` depth map of the intrinsics' size, weights and gray image of the same shape.
pub(crate) fn check_integration_inputs(depth: &Tensor, weight: Option<&Tensor>, gray: &Tensor, k: &Intrinsics, t_wc: &Pose) -> Result<()> {
    k.validate()?;
    t_wc.validate()?;
    let s = depth.shape;
    if s.n != 1 || s.c != 1 || !depth.is_contiguous() || (s.w, s.h) != (k.width, k.height) {
        return Err(Error::invalid("depth map", format!("shape {s}, expected a contiguous [1, 1, {}, {}] matching the intrinsics", k.height, k.width)));
    }
    if let Some(w) = weight {
        if w.shape != s || !w.is_contiguous() {
            return Err(Error::invalid("fusion weights", format!("shape {}, expected {s} like the depth map", w.shape)));
        }
    }
    if gray.shape != s || !gray.is_contiguous() {
        return Err(Error::invalid("fusion gray image", format!("shape {}, expected {s} like the depth map", gray.shape)));
    }
    Ok(())
}

fn fill(ctx: &GpuContext, tensors: &[&Tensor]) -> Result<()> {
    let mut rec = ctx.recorder("tsdf clear");
    for t in tensors {
        record_fill(ctx, &mut rec, t, 0.0)?;
    }
    rec.submit();
    Ok(())
}

/// The volume on the host: `sums[2 i]` = sum w * tsdf, `sums[2 i + 1]` = sum w,
/// `colour[i]` = sum w * intensity, voxel `i = (z * NY + y) * NX + x`.
#[derive(Clone, Debug, PartialEq)]
pub struct TsdfGrid {
    pub config: TsdfConfig,
    pub sums: Vec<f32>,
    pub colour: Vec<f32>,
}

impl TsdfGrid {
    pub fn empty(config: TsdfConfig) -> TsdfGrid {
        let n = config.num_voxels() as usize;
        TsdfGrid { config, sums: vec![0.0; 2 * n], colour: vec![0.0; n] }
    }

    pub fn index(&self, x: u32, y: u32, z: u32) -> usize {
        let [nx, ny, _] = self.config.dims;
        ((z as usize * ny as usize) + y as usize) * nx as usize + x as usize
    }

    /// (tsdf, weight) of a voxel; tsdf is 0 where the weight is not above `min_weight`.
    pub fn value(&self, x: u32, y: u32, z: u32, min_weight: f32) -> (f32, f32) {
        let i = self.index(x, y, z);
        let (sw, w) = (self.sums[2 * i], self.sums[2 * i + 1]);
        if w > min_weight {
            (sw / w, w)
        } else {
            (0.0, w)
        }
    }
}

/// Plain-Rust reference of [`TsdfVolume::record_integrate`]: the kernel's rules and f32
/// arithmetic on the same uniform values (so that voxels projecting onto a pixel boundary round
/// alike); `depth`, `weight`, `gray` are `k.width * k.height` values.
pub fn integrate_ref(grid: &mut TsdfGrid, depth: &[f32], weight: Option<&[f32]>, gray: &[f32], k: &Intrinsics, t_wc: &Pose, sign: Sign) {
    let c = grid.config;
    let u = integration_uniform(&c, k, t_wc, sign);
    let row = |r: usize, p: [f32; 3]| u[4 * r] * p[0] + u[4 * r + 1] * p[1] + u[4 * r + 2] * p[2] + u[4 * r + 3];
    let [fx, fy, cx, cy] = [u[12], u[13], u[14], u[15]];
    let (w, h) = (k.width as usize, k.height as usize);
    for z in 0..c.dims[2] {
        for y in 0..c.dims[1] {
            for x in 0..c.dims[0] {
                let centre = c.voxel_centre(x, y, z);
                let p = [row(0, centre), row(1, centre), row(2, centre)];
                if p[2] <= 0.0 {
                    continue;
                }
                let pu = (fx * p[0] / p[2] + cx).round();
                let pv = (fy * p[1] / p[2] + cy).round();
                if !(pu >= 0.0 && pv >= 0.0 && pu < w as f32 && pv < h as f32) {
                    continue;
                }
                let pix = pv as usize * w + pu as usize;
                let d = depth[pix];
                if !(d > 0.0 && d.is_finite()) {
                    continue;
                }
                let wt = weight.map_or(1.0, |ws| ws[pix]);
                if !(wt > 0.0 && wt.is_finite()) {
                    continue;
                }
                let sdf = d - p[2];
                if sdf < -c.truncation {
                    continue;
                }
                let tsdf = (sdf / c.truncation).min(1.0);
                let intensity = if gray[pix].is_finite() { gray[pix] } else { 0.0 };
                let i = grid.index(x, y, z);
                grid.sums[2 * i] += sign.value() * wt * tsdf;
                grid.sums[2 * i + 1] += sign.value() * wt;
                grid.colour[i] += sign.value() * wt * intensity;
            }
        }
    }
}
