//! What the factor kernels share (`wgsl/optim/warp.wgsl`, prepended to each): the warp of a pixel
//! of keyframe i into keyframe j at a proximity, its derivative w.r.t. depth, the bilinear-interior
//! test and the robust weight; and the same in plain Rust (f64) for the references.

use super::photometric::PairParams;

pub(crate) const WARP_SRC: &str = include_str!("../../wgsl/optim/warp.wgsl");

/// A factor kernel's source: the shared warp code, then the kernel, with its constants.
pub(crate) fn factor_source(kernel: &str, constants: &[(&str, u32)]) -> String {
    crate::gpu::with_constants(&format!("{WARP_SRC}\n{kernel}"), constants)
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
