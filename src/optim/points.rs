//! The point factor of one keyframe at one level (`wgsl/optim/points.wgsl`): at the keypoints of
//! the SLAM system's points, the keyframe's depth stays where its single-view prediction put it;
//! one residual per keypoint, a Jacobian w.r.t. the keyframe's code. With its plain-Rust reference.

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::Observation;
use crate::{Error, Result};

use super::warp::{assembled_kernel, inside_ref, robust_weight_ref, PairParams, Snippets};
use super::{check_factor_shapes, FactorOutputs};

const POINTS_SRC: &str = include_str!("../../wgsl/optim/points.wgsl");

/// The keypoint count a keyframe's keypoints are padded to a multiple of, so that the kernels
/// specialised on the count (this factor's and its reduction's) are compiled for a few sizes, not
/// once per keyframe.
pub const KEYPOINTS_PADDING: usize = 128;

/// Where padding keypoints lie: outside every level's image.
const PADDING_KEYPOINT: [f32; 2] = [-10.0, -10.0];

/// The factor's keypoints of a keyframe: `(u, v)` in level-0 pixels of each observation with a
/// finite pixel and a finite depth > 0 (a point the SLAM system has placed).
pub fn factor_keypoints(observations: &[Observation]) -> Vec<[f32; 2]> {
    observations.iter().filter(|o| o.depth_z.is_finite() && o.depth_z > 0.0 && o.u.is_finite() && o.v.is_finite()).map(|o| [o.u, o.v]).collect()
}

/// Uploads a keyframe's factor keypoints, padded with keypoints outside the image to a multiple
/// of [`KEYPOINTS_PADDING`]; `None` where it has none.
pub fn upload_keypoints(ctx: &GpuContext, keypoints: &[[f32; 2]]) -> Result<Option<Tensor>> {
    if let Some((i, p)) = keypoints.iter().enumerate().find(|(_, p)| p.iter().any(|v| !v.is_finite())) {
        return Err(Error::invalid(format!("factor keypoint {i}"), format!("{p:?} is not finite")));
    }
    if keypoints.is_empty() {
        return Ok(None);
    }
    let mut padded = keypoints.to_vec();
    padded.resize(keypoints.len().next_multiple_of(KEYPOINTS_PADDING), PADDING_KEYPOINT);
    let flat: Vec<f32> = padded.iter().flatten().copied().collect();
    Tensor::upload(ctx, Shape::new(1, 1, padded.len() as u32, 2), &flat).map(Some)
}

/// Records the point factor: `jac_i` `[NC, 1, H, W]`, `code_i`, `keypoints` from
/// [`upload_keypoints`] and `params` from [`PairParams::upload`] (the factor's Huber threshold,
/// weight and level scale; its pose is unused).
pub fn record_points(
    ctx: &GpuContext,
    rec: &mut Recorder,
    jac_i: &Tensor,
    code_i: &Tensor,
    keypoints: &Tensor,
    params: &Tensor,
    out: &FactorOutputs,
) -> Result<()> {
    let (h, w) = (jac_i.shape.h, jac_i.shape.w);
    let nc = jac_i.shape.n;
    if keypoints.shape.numel() % 2 != 0 || keypoints.shape.numel() == 0 {
        return Err(Error::invalid("factor keypoints", format!("{} values: 2 per keypoint expected", keypoints.shape.numel())));
    }
    let np = (keypoints.shape.numel() / 2) as u32;
    let checks =
        [("jacobian", jac_i.shape.c == 1 && jac_i.is_contiguous()), ("code", code_i.shape.numel() == nc as usize), ("parameters", params.shape.numel() == 20)];
    let expected = format!("{np} keypoints on a {w}x{h} level, {nc} code values");
    check_factor_shapes("point", &expected, &checks)?;
    check_factor_shapes("point", &expected, &out.shape_checks(np as usize, nc as usize))?;
    let constants = Constants { values: &[("H", h), ("W", w), ("NC", nc), ("NP", np)], typed: &[] };
    let snippets = Snippets { warp: true, ..Default::default() };
    let kernel = assembled_kernel(ctx, "points", "main", constants, POINTS_SRC, snippets)?;
    rec.dispatch(&kernel, &[jac_i, code_i, keypoints, params, out.rows, out.res, out.wts], [np.div_ceil(64), 1, 1])
}

/// Plain-Rust reference of [`record_points`] (f64 arithmetic): `(rows, res, wts)`.
pub fn points_ref(jac_i: &[f32], code_i: &[f32], keypoints: &[[f32; 2]], params: &PairParams, h: usize, w: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let nc = code_i.len();
    let hw = h * w;
    let n = keypoints.len();
    let (mut rows, mut res, mut wts) = (vec![0.0f32; n * nc], vec![0.0f32; n], vec![0.0f32; n]);
    let sc = params.level_scale as f64;
    for (m, kp) in keypoints.iter().enumerate() {
        let [u, v] = kp.map(|x| (x as f64 + 0.5) * sc - 0.5);
        if !inside_ref([u, v], h, w) {
            continue;
        }
        let (x0, y0) = (u.floor() as usize, v.floor() as usize);
        let (fu, fv) = (u - x0 as f64, v - y0 as f64);
        let i00 = y0 * w + x0;
        let mut r = 0.0;
        for k in 0..nc {
            let j = |pix: usize| jac_i[k * hw + pix] as f64;
            let jk = (j(i00) * (1.0 - fu) + j(i00 + 1) * fu) * (1.0 - fv) + (j(i00 + w) * (1.0 - fu) + j(i00 + w + 1) * fu) * fv;
            rows[m * nc + k] = jk as f32;
            r += jk * code_i[k] as f64;
        }
        res[m] = r as f32;
        wts[m] = robust_weight_ref(params, r.abs());
    }
    (rows, res, wts)
}
