//! What the factor kernels share: the WGSL snippets they are assembled from (`assemble`: the decode
//! sum, the sample grid, the energy rule and `wgsl/optim/warp.wgsl`), and from the last the warp of
//! a pixel of keyframe i into keyframe j at a proximity, its derivative w.r.t. depth, the bilinear-
//! interior test and the robust weight; and the same in plain Rust (f64) for the references. Also
//! what every factor's host side shares: the per-pair constants ([`PairParams`]) and the sample
//! grid.

use std::sync::Arc;

use crate::gpu::{Constants, GpuContext, Kernel, Shape, Tensor};
use crate::keyframe::{Intrinsics, Pose};
use crate::{Error, Result};

const WARP_SRC: &str = include_str!("../../wgsl/optim/warp.wgsl");
const DECODE_SUM_SRC: &str = include_str!("../../wgsl/optim/decode_sum.wgsl");
const DECODED_SUM_SRC: &str = include_str!("../../wgsl/optim/decoded_sum.wgsl");
const IMAGE_J_SRC: &str = include_str!("../../wgsl/optim/image_j.wgsl");
const ENERGY_SRC: &str = include_str!("../../wgsl/optim/energy.wgsl");
pub(crate) const SAMPLE_GRID_SRC: &str = include_str!("../../wgsl/optim/sample_grid.wgsl");

/// The WGSL snippets a kernel is assembled from, prepended in this order.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Snippets {
    /// The pair uniform, the warp and the robust weight (`warp.wgsl`).
    pub warp: bool,
    /// The sample grid (`sample_grid.wgsl`).
    pub grid: bool,
    /// The decode sum `prox_<role>(pix)` for each keyframe role, "i" or "j" (`decode_sum.wgsl`).
    pub decoded: &'static [&'static str],
    /// The roles' `p0_<role>` bindings hold the proximity at the code already
    /// (`decode::record_decode_proximity`): `prox_<role>` reads it (`decoded_sum.wgsl`).
    pub current: bool,
    /// The bilinear sample of keyframe j's image level `img_j` (`image_j.wgsl`).
    pub image_j: bool,
    /// DSO's energy rule, `accepted_energy` (`energy.wgsl`).
    pub energy: bool,
}

/// The factor kernel `name` at `entry`, assembled from its `kernel` source and `snippets` and
/// specialised by `constants`. Kernels that read the proximity at the code (`snippets.current`) are
/// keyed `<name>_at_code`, since the pipeline key holds only the constants.
pub(crate) fn assembled_kernel(ctx: &GpuContext, name: &str, entry: &str, constants: Constants, kernel: &str, snippets: Snippets) -> Result<Arc<Kernel>> {
    let key = if snippets.current { format!("{name}_at_code") } else { name.to_string() };
    ctx.specialised_kernel(&key, entry, constants, || assemble(kernel, snippets))
}

/// A kernel's template: the snippets it uses, then the kernel (its constants come first, from
/// [`crate::gpu::Constants`]).
fn assemble(kernel: &str, snippets: Snippets) -> String {
    let mut src = String::new();
    if snippets.warp {
        src += WARP_SRC;
        src += "\n";
    }
    if snippets.grid {
        src += SAMPLE_GRID_SRC;
        src += "\n";
    }
    for role in snippets.decoded {
        src += &if snippets.current { DECODED_SUM_SRC } else { DECODE_SUM_SRC }.replace("_KF", &format!("_{role}"));
        src += "\n";
    }
    if snippets.image_j {
        src += IMAGE_J_SRC;
        src += "\n";
    }
    if snippets.energy {
        src += ENERGY_SRC;
        src += "\n";
    }
    src += kernel;
    src
}

/// The per-pair constants of the photometric kernel (its uniform `Pair`), built on the host in f64.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PairParams {
    /// `T_ji`: rotation rows with the translation in the 4th column.
    pub rt: [[f32; 4]; 3],
    /// fx, fy, cx, cy at the level.
    pub intrinsics: [f32; 4],
    pub avg_depth: f32,
    pub huber_delta: f32,
    /// The factor's weight (inverse variance of its residual), multiplied into the Huber weight.
    pub weight: f32,
    /// Pixel scale from level 0 to this level (`1 / 2^level`), for inputs given in level-0 pixels
    /// (the reprojection factor's keypoints).
    pub level_scale: f32,
}

impl PairParams {
    /// `t_wi`, `t_wj`: camera-to-world poses of the reference keyframe i and the other keyframe j;
    /// `k`: intrinsics at the level.
    pub fn new(t_wi: &Pose, t_wj: &Pose, k: &Intrinsics, avg_depth: f32, huber_delta: f32) -> Result<PairParams> {
        k.validate()?;
        for (name, v) in [("average depth", avg_depth), ("Huber delta", huber_delta)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::invalid(name, format!("{v} must be finite and > 0")));
            }
        }
        let t_ji = Pose::relative(t_wi, t_wj);
        let r = t_ji.rotation_matrix();
        let t = t_ji.translation();
        let mut rt = [[0.0f32; 4]; 3];
        for (row, out) in rt.iter_mut().enumerate() {
            let rr = r.row(row);
            *out = [rr.x as f32, rr.y as f32, rr.z as f32, t[row] as f32];
        }
        Ok(PairParams { rt, intrinsics: [k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32], avg_depth, huber_delta, weight: 1.0, level_scale: 1.0 })
    }

    /// The same with another factor weight.
    pub fn with_weight(self, weight: f32) -> Result<PairParams> {
        if !(weight.is_finite() && weight >= 0.0) {
            return Err(Error::invalid("factor weight", format!("{weight} must be finite and >= 0")));
        }
        Ok(PairParams { weight, ..self })
    }

    /// The same at pyramid level `level` (keypoint coordinates scaled by `1 / 2^level`).
    pub fn at_level(self, level: u32) -> PairParams {
        PairParams { level_scale: 0.5f32.powi(level as i32), ..self }
    }

    /// The uniform's 20 floats: three (R row, t) vec4s, intrinsics, (a, delta, weight, level scale).
    pub fn to_uniform(&self) -> [f32; 20] {
        let mut u = [0.0f32; 20];
        for r in 0..3 {
            u[4 * r..4 * r + 4].copy_from_slice(&self.rt[r]);
        }
        u[12..16].copy_from_slice(&self.intrinsics);
        u[16] = self.avg_depth;
        u[17] = self.huber_delta;
        u[18] = self.weight;
        u[19] = self.level_scale;
        u
    }

    pub fn upload(&self, ctx: &GpuContext) -> Result<Tensor> {
        Tensor::upload(ctx, Shape::new(1, 1, 1, 20), &self.to_uniform())
    }
}

/// Samples per row and column of the grid with spacing `step` on a `w x h` level.
pub fn sample_grid(h: u32, w: u32, step: u32) -> (u32, u32) {
    let step = step.max(1);
    ((w - step / 2).div_ceil(step), (h - step / 2).div_ceil(step))
}

/// The spacings [`sample_grid`] takes on an `h` x `w` level: 1 to the level's smaller side (beyond
/// it the grid's size would underflow). `what` names the factor in the error.
pub fn check_grid_step(what: &str, step: u32, h: u32, w: u32) -> Result<()> {
    if step == 0 || step > h.min(w) {
        return Err(Error::invalid(what, format!("{step} on a {w}x{h} level (1 to {})", h.min(w))));
    }
    Ok(())
}

/// [`warp_ref`]'s result.
pub struct WarpRef {
    /// The point in j's camera frame and its pixel.
    pub y: [f64; 3],
    pub uv: [f64; 2],
    /// d(pixel in j) / d(depth in i).
    pub duv_dd: [f64; 2],
    /// R_ji K^-1 (u, v, 1).
    pub r_ray: [f64; 3],
}

/// Warps pixel (u, v) of i at proximity `p` into j; `None` for a proximity outside (0, 1] or a
/// point behind j's camera.
pub fn warp_ref(pair: &PairParams, u: f64, v: f64, p: f64) -> Option<WarpRef> {
    let [fx, fy, cx, cy] = pair.intrinsics.map(|x| x as f64);
    let a = pair.avg_depth as f64;
    let rt = pair.rt.map(|r| r.map(|x| x as f64));
    if !(p > 0.0 && p <= 1.0) {
        return None;
    }
    let d = a / p - a;
    let ray = [(u - cx) / fx, (v - cy) / fy, 1.0];
    let r_ray: [f64; 3] = std::array::from_fn(|r| rt[r][0] * ray[0] + rt[r][1] * ray[1] + rt[r][2] * ray[2]);
    let y: [f64; 3] = std::array::from_fn(|r| d * r_ray[r] + rt[r][3]);
    if y[2] <= 1e-6 {
        return None;
    }
    let iz = 1.0 / y[2];
    Some(WarpRef {
        y,
        uv: [fx * y[0] * iz + cx, fy * y[1] * iz + cy],
        duv_dd: [fx * iz * (r_ray[0] - y[0] * iz * r_ray[2]), fy * iz * (r_ray[1] - y[1] * iz * r_ray[2])],
        r_ray,
    })
}

/// A sample of the factors' grid whose warp is valid ([`warped_grid_ref`]).
pub struct WarpedSample {
    /// Its level pixel in keyframe i, its proximity there and its warp into j.
    pub pix: usize,
    pub p: f64,
    pub warp: WarpRef,
}

/// The factor kernels' samples in plain Rust (f64), in raster order of the grid of spacing `step`
/// on an `h` x `w` level: keyframe i's proximity `p0 + J c` at each grid pixel, warped into j, and
/// `None` where the warp is not valid (proximity outside (0, 1], behind j, or outside j's bilinear
/// interior).
pub fn warped_grid_ref(p0: &[f32], jac: &[f32], code: &[f32], pair: &PairParams, h: usize, w: usize, step: usize) -> Vec<Option<WarpedSample>> {
    let (nc, hw) = (code.len(), h * w);
    let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
    let (sw, sh) = (sw as usize, sh as usize);
    let mut samples = Vec::with_capacity(sw * sh);
    for gy in 0..sh {
        for gx in 0..sw {
            let (u, v) = (step / 2 + gx * step, step / 2 + gy * step);
            let pix = v * w + u;
            let p = p0[pix] as f64 + (0..nc).map(|k| jac[k * hw + pix] as f64 * code[k] as f64).sum::<f64>();
            let warp = warp_ref(pair, u as f64, v as f64, p).filter(|wp| inside_ref(wp.uv, h, w));
            samples.push(warp.map(|warp| WarpedSample { pix, p, warp }));
        }
    }
    samples
}

/// `image_j.wgsl`'s bilinear sample of channel `c` of an `h` x `w` image level at (x, y), which
/// lies inside the bilinear interior.
pub fn bilinear_ref(img: &[f32], c: usize, h: usize, w: usize, x: f64, y: f64) -> f64 {
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let at = |yy: usize, xx: usize| img[c * h * w + yy * w + xx] as f64;
    let top = at(y0, x0) * (1.0 - fx) + at(y0, x0 + 1) * fx;
    let bot = at(y0 + 1, x0) * (1.0 - fx) + at(y0 + 1, x0 + 1) * fx;
    top * (1.0 - fy) + bot * fy
}

/// Whether a pixel lies inside the bilinear interior `[0, w-1) x [0, h-1)`.
pub fn inside_ref(uv: [f64; 2], h: usize, w: usize) -> bool {
    uv[0] >= 0.0 && uv[1] >= 0.0 && uv[0] < (w - 1) as f64 && uv[1] < (h - 1) as f64
}

/// Huber weight of a residual of magnitude `n`, times the factor weight.
pub fn robust_weight_ref(pair: &PairParams, n: f64) -> f32 {
    let delta = pair.huber_delta as f64;
    let huber = if n <= delta { 1.0 } else { delta / n };
    (huber * pair.weight as f64) as f32
}
