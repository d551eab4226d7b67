//! The reprojection factor between two keyframes at one level (`wgsl/optim/reprojection.wgsl`):
//! matched keypoints (observations of the same landmark in both), keyframe i's depth at its
//! keypoint warped into j against the keypoint in j; two residuals per match, a Jacobian w.r.t.
//! code i. With its plain-Rust reference.

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::Observation;
use crate::{Error, Result};

use super::warp::{assembled_kernel, inside_ref, robust_weight_ref, warp_ref, PairParams, Snippets};
use super::{check_factor_shapes, FactorOutputs};

const REPROJECTION_SRC: &str = include_str!("../../wgsl/optim/reprojection.wgsl");

/// Matches between keyframes i and j: observations with the same landmark id, as
/// `(u_i, v_i, u_j, v_j)` in level-0 pixels, in the order of `obs_i`. A landmark seen twice in one
/// keyframe is ambiguous and left out.
pub fn matches_by_landmark(obs_i: &[Observation], obs_j: &[Observation]) -> Vec<[f32; 4]> {
    use std::collections::HashMap;
    let mut in_j: HashMap<u64, Option<&Observation>> = HashMap::new();
    for o in obs_j {
        in_j.entry(o.landmark_id).and_modify(|e| *e = None).or_insert(Some(o));
    }
    let mut count_i: HashMap<u64, u32> = HashMap::new();
    for o in obs_i {
        *count_i.entry(o.landmark_id).or_default() += 1;
    }
    obs_i
        .iter()
        .filter(|o| count_i[&o.landmark_id] == 1)
        .filter_map(|o| match in_j.get(&o.landmark_id) {
            Some(Some(q)) => Some([o.u, o.v, q.u, q.v]),
            _ => None,
        })
        .collect()
}

/// Uploads matches (at least one entry: an empty list becomes one invalid placeholder match).
pub fn upload_matches(ctx: &GpuContext, matches: &[[f32; 4]]) -> Result<Tensor> {
    if let Some((i, m)) = matches.iter().enumerate().find(|(_, m)| m.iter().any(|v| !v.is_finite())) {
        return Err(Error::invalid(format!("match {i}"), format!("{m:?} is not finite")));
    }
    let mut flat: Vec<f32> = matches.iter().flatten().copied().collect();
    if flat.is_empty() {
        flat = vec![-10.0; 4];
    }
    Tensor::upload(ctx, Shape::new(1, 1, 1, flat.len() as u32), &flat)
}

/// Records the reprojection factor: `p0_i` `[1, 1, H, W]`, `jac_i` `[NC, 1, H, W]`, `code_i`,
/// `matches` from [`upload_matches`], `pair` from [`PairParams::upload`] (with the level scale).
#[allow(clippy::too_many_arguments)]
pub fn record_reprojection(
    ctx: &GpuContext,
    rec: &mut Recorder,
    p0_i: &Tensor,
    jac_i: &Tensor,
    code_i: &Tensor,
    matches: &Tensor,
    pair: &Tensor,
    out: &FactorOutputs,
) -> Result<()> {
    let (h, w) = (p0_i.shape.h, p0_i.shape.w);
    let nc = jac_i.shape.n;
    if matches.shape.numel() % 4 != 0 || matches.shape.numel() == 0 {
        return Err(Error::invalid("reprojection matches", format!("{} values: 4 per match expected", matches.shape.numel())));
    }
    let nm = (matches.shape.numel() / 4) as u32;
    let n = 2 * nm as usize;
    let checks =
        [("jacobian", jac_i.shape == Shape::new(nc, 1, h, w)), ("code", code_i.shape.numel() == nc as usize), ("pair parameters", pair.shape.numel() == 20)];
    let expected = format!("{nm} matches on a {w}x{h} level, {nc} code values");
    check_factor_shapes("reprojection", &expected, &checks)?;
    check_factor_shapes("reprojection", &expected, &out.shape_checks(n, nc as usize))?;
    let constants = Constants { values: &[("H", h), ("W", w), ("NC", nc), ("NM", nm)], typed: &[] };
    let snippets = Snippets { warp: true, decoded: &["i"], ..Default::default() };
    let kernel = assembled_kernel(ctx, "reprojection", "main", constants, REPROJECTION_SRC, snippets)?;
    rec.dispatch(&kernel, &[p0_i, jac_i, code_i, matches, pair, out.rows, out.res, out.wts], [nm.div_ceil(64), 1, 1])
}

/// Plain-Rust reference of [`record_reprojection`] (f64 arithmetic): `(rows, res, wts)`.
#[allow(clippy::too_many_arguments)]
pub fn reprojection_ref(
    p0_i: &[f32],
    jac_i: &[f32],
    code_i: &[f32],
    matches: &[[f32; 4]],
    pair: &PairParams,
    h: usize,
    w: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let nc = code_i.len();
    let hw = h * w;
    let n = 2 * matches.len();
    let (mut rows, mut res, mut wts) = (vec![0.0f32; n * nc], vec![0.0f32; n], vec![0.0f32; n]);
    let (a, sc) = (pair.avg_depth as f64, pair.level_scale as f64);
    let prox = |pix: usize| p0_i[pix] as f64 + (0..nc).map(|k| jac_i[k * hw + pix] as f64 * code_i[k] as f64).sum::<f64>();
    for (m, mt) in matches.iter().enumerate() {
        let [ui, vi, uj, vj] = mt.map(|v| (v as f64 + 0.5) * sc - 0.5);
        if !inside_ref([ui, vi], h, w) {
            continue;
        }
        let (x0, y0) = (ui.floor() as usize, vi.floor() as usize);
        let (fu, fv) = (ui - x0 as f64, vi - y0 as f64);
        let i00 = y0 * w + x0;
        let bil = |f: &dyn Fn(usize) -> f64| (f(i00) * (1.0 - fu) + f(i00 + 1) * fu) * (1.0 - fv) + (f(i00 + w) * (1.0 - fu) + f(i00 + w + 1) * fu) * fv;
        let p = bil(&prox);
        let Some(wp) = warp_ref(pair, ui, vi, p) else { continue };
        let r = [wp.uv[0] - uj, wp.uv[1] - vj];
        let dd_dp = -a / (p * p);
        for k in 0..nc {
            let jk = bil(&|pix| jac_i[k * hw + pix] as f64);
            rows[2 * m * nc + k] = (wp.duv_dd[0] * dd_dp * jk) as f32;
            rows[(2 * m + 1) * nc + k] = (wp.duv_dd[1] * dd_dp * jk) as f32;
        }
        res[2 * m] = r[0] as f32;
        res[2 * m + 1] = r[1] as f32;
        wts[2 * m] = robust_weight_ref(pair, (r[0] * r[0] + r[1] * r[1]).sqrt());
        wts[2 * m + 1] = wts[2 * m];
    }
    (rows, res, wts)
}
