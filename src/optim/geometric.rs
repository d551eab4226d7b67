//! The sparse geometric factor between two keyframes at one level (`wgsl/optim/geometric.wgsl`):
//! on a fixed grid of pixels of keyframe i, the proximity of the warped point against keyframe j's
//! proximity where it lands; residual, Huber weight and a Jacobian row over both codes, with DSO's
//! energy rule optional. With its plain-Rust references.

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::Result;

use super::warp::{assembled_kernel, robust_weight_ref, warped_grid_ref, PairParams, Snippets, WarpedSample};
pub use super::warp::{check_grid_step, sample_grid};
use super::{check_factor_shapes, check_uncertainty, Energies, EnergyBindings, EnergyRef, FactorOutputs};

const GEOMETRIC_SRC: &str = include_str!("../../wgsl/optim/geometric.wgsl");

/// The two keyframes' proximity, Jacobian and code at one level.
pub struct GeometricInputs<'a> {
    pub p0_i: &'a Tensor,
    pub jac_i: &'a Tensor,
    pub code_i: &'a Tensor,
    pub p0_j: &'a Tensor,
    pub jac_j: &'a Tensor,
    pub code_j: &'a Tensor,
    /// `p0_i` and `p0_j` hold the proximity at the codes already (`decode::record_decode_proximity`):
    /// the kernel reads them instead of decoding them.
    pub p0_at_code: bool,
}

/// The geometric weight's uncertainty term (`geometric.wgsl`'s UNCERTAINTY): both keyframes'
/// `[1, 1, H, W]` log Laplace scales of their proximity at this level, and the proximity noise
/// `sigma` they are weighed against.
#[derive(Clone, Copy)]
pub struct GeometricUncertainty<'a> {
    pub log_b_i: &'a Tensor,
    pub log_b_j: &'a Tensor,
    pub sigma: f32,
}

/// [`GeometricUncertainty`] for the references: log b per pixel on the host.
#[derive(Clone, Copy, Debug)]
pub struct GeometricUncertaintyRef<'a> {
    pub log_b_i: &'a [f32],
    pub log_b_j: &'a [f32],
    pub sigma: f32,
}

/// Records the geometric factor of the pair (`pair` from [`PairParams::upload`], T_ji and keyframe
/// i's intrinsics; both keyframes share the level size) on a grid with spacing `step`. With
/// `energy` ([`Energies`]), DSO's rule: a sample of the level's set that is not valid now keeps its
/// energy at the accepted codes (see `geometric.wgsl`). With `uncertainty`, the weights also divide
/// by the residual's variance under both keyframes' depth uncertainty.
#[allow(clippy::too_many_arguments)]
pub fn record_geometric(
    ctx: &GpuContext,
    rec: &mut Recorder,
    inp: &GeometricInputs,
    pair: &Tensor,
    step: u32,
    energy: Option<Energies>,
    uncertainty: Option<GeometricUncertainty>,
    out: &FactorOutputs,
) -> Result<()> {
    let (h, w) = (inp.p0_i.shape.h, inp.p0_i.shape.w);
    let nc = inp.jac_i.shape.n;
    check_grid_step("geometric factor step", step, h, w)?;
    let (sw, sh) = sample_grid(h, w, step);
    let samples = (sw * sh) as usize;
    let checks = [
        ("proximity j", inp.p0_j.shape == inp.p0_i.shape),
        ("jacobian i", inp.jac_i.shape == Shape::new(nc, 1, h, w)),
        ("jacobian j", inp.jac_j.shape == Shape::new(nc, 1, h, w)),
        ("codes", inp.code_i.shape.numel() == nc as usize && inp.code_j.shape.numel() == nc as usize),
        ("pair parameters", pair.shape.numel() == 20),
    ];
    let expected = format!("a {w}x{h} level, {nc} code values, {samples} samples");
    check_factor_shapes("geometric", &expected, &checks)?;
    check_factor_shapes("geometric", &expected, &out.shape_checks(samples, 2 * nc as usize))?;
    if let Some(GeometricUncertainty { log_b_i, log_b_j, sigma }) = uncertainty {
        check_uncertainty("geometric", &[("log b of i", log_b_i), ("log b of j", log_b_j)], sigma, h, w)?;
    }
    let energy_bindings = EnergyBindings::new(ctx, "geometric", samples, energy)?;
    let [e_lin, trial, state] = energy_bindings.tensors();
    // Without the uncertainty term its bindings are unread: a one-value stand-in.
    let no_log_b;
    let (log_b_i, log_b_j) = match uncertainty {
        Some(u) => (u.log_b_i, u.log_b_j),
        None => {
            no_log_b = Tensor::empty(ctx, Shape::new(1, 1, 1, 1));
            (&no_log_b, &no_log_b)
        }
    };
    let (keep, with_uncertainty) = (energy.is_some().to_string(), uncertainty.is_some().to_string());
    let sigma2 = format!("{:?}f", uncertainty.map_or(1.0, |u| u.sigma * u.sigma));
    let typed = [("KEEP_ENERGY", "bool", keep.as_str()), ("UNCERTAINTY", "bool", with_uncertainty.as_str()), ("SIGMA2", "f32", sigma2.as_str())];
    let constants = Constants { values: &[("H", h), ("W", w), ("NC", nc), ("STEP", step), ("SW", sw), ("SH", sh)], typed: &typed };
    let snippets = Snippets { warp: true, grid: true, decoded: &["i", "j"], current: inp.p0_at_code, image_j: false, energy: true };
    let kernel = assembled_kernel(ctx, "geometric", "main", constants, GEOMETRIC_SRC, snippets)?;
    let b = [inp.p0_i, inp.jac_i, inp.code_i, inp.p0_j, inp.jac_j, inp.code_j, pair, out.rows, out.res, out.wts, e_lin, trial, state, log_b_i, log_b_j];
    rec.dispatch(&kernel, &b, [sw.div_ceil(16), sh.div_ceil(16), 1])
}

/// Plain-Rust reference of [`record_geometric`] without the energy rule (f64 arithmetic):
/// `(rows, res, wts)`.
#[allow(clippy::too_many_arguments)]
pub fn geometric_ref(
    p0_i: &[f32],
    jac_i: &[f32],
    code_i: &[f32],
    p0_j: &[f32],
    jac_j: &[f32],
    code_j: &[f32],
    pair: &PairParams,
    h: usize,
    w: usize,
    step: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (rows, res, wts, _) = geometric_kept_ref(p0_i, jac_i, code_i, p0_j, jac_j, code_j, pair, h, w, step, EnergyRef::Off, None);
    (rows, res, wts)
}

/// Plain-Rust reference of [`record_geometric`] with the energy rule in state `energy` and the
/// uncertainty term when given: `(rows, res, wts, trial)`, `trial` empty where the rule is off.
#[allow(clippy::too_many_arguments)]
pub fn geometric_kept_ref(
    p0_i: &[f32],
    jac_i: &[f32],
    code_i: &[f32],
    p0_j: &[f32],
    jac_j: &[f32],
    code_j: &[f32],
    pair: &PairParams,
    h: usize,
    w: usize,
    step: usize,
    energy: EnergyRef,
    uncertainty: Option<GeometricUncertaintyRef>,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let nc = code_i.len();
    let hw = h * w;
    let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
    let (sw, sh) = (sw as usize, sh as usize);
    let (mut rows, mut res, mut wts) = (vec![0.0f32; sw * sh * 2 * nc], vec![0.0f32; sw * sh], vec![0.0f32; sw * sh]);
    let a = pair.avg_depth as f64;
    let prox = |p0: &[f32], jac: &[f32], code: &[f32], pix: usize| p0[pix] as f64 + (0..nc).map(|k| jac[k * hw + pix] as f64 * code[k] as f64).sum::<f64>();
    let samples = warped_grid_ref(p0_i, jac_i, code_i, pair, h, w, step);
    let mut trial = vec![0.0f32; if matches!(energy, EnergyRef::Off) { 0 } else { samples.len() }];
    for (s, sample) in samples.into_iter().enumerate() {
        let valid = sample.and_then(|WarpedSample { pix, p, warp: wp }| {
            let [u2, v2] = wp.uv;
            let (x0, y0) = (u2.floor() as usize, v2.floor() as usize);
            let (fu, fv) = (u2 - x0 as f64, v2 - y0 as f64);
            let i00 = y0 * w + x0;
            let q = [i00, i00 + 1, i00 + w, i00 + w + 1].map(|i| prox(p0_j, jac_j, code_j, i));
            let pj = (q[0] * (1.0 - fu) + q[1] * fu) * (1.0 - fv) + (q[2] * (1.0 - fu) + q[3] * fu) * fv;
            (pj > 0.0 && pj <= 1.0).then_some((pix, p, wp, i00, fu, fv, q, pj))
        });
        if !energy.in_set(s, valid.is_some()) {
            trial[s] = -1.0;
            continue;
        }
        let Some((pix, p, wp, i00, fu, fv, q, pj)) = valid else {
            // In the set but not valid now: the accepted energy as a constant, w r^2 = e_lin.
            if let EnergyRef::Accepted(lin) = energy {
                res[s] = lin[s].sqrt();
                wts[s] = 1.0;
                trial[s] = lin[s];
            }
            continue;
        };
        let dpj_du = (q[1] - q[0]) * (1.0 - fv) + (q[3] - q[2]) * fv;
        let dpj_dv = (q[2] - q[0]) * (1.0 - fu) + (q[3] - q[1]) * fu;
        let yz = wp.y[2];
        let r = a / (yz + a) - pj;
        let dr_dd = -a / ((yz + a) * (yz + a)) * wp.r_ray[2] - (dpj_du * wp.duv_dd[0] + dpj_dv * wp.duv_dd[1]);
        let si = dr_dd * (-a / (p * p));
        for k in 0..nc {
            rows[s * 2 * nc + k] = (si * jac_i[k * hw + pix] as f64) as f32;
            let b = k * hw + i00;
            let jj =
                (jac_j[b] as f64 * (1.0 - fu) + jac_j[b + 1] as f64 * fu) * (1.0 - fv) + (jac_j[b + w] as f64 * (1.0 - fu) + jac_j[b + w + 1] as f64 * fu) * fv;
            rows[s * 2 * nc + nc + k] = -jj as f32;
        }
        res[s] = r as f32;
        let mut wt = robust_weight_ref(pair, r.abs()) as f64;
        if let Some(GeometricUncertaintyRef { log_b_i, log_b_j, sigma }) = uncertainty {
            let bi = (log_b_i[pix] as f64).exp();
            let b = |i: usize| (log_b_j[i] as f64).exp();
            let bj = (b(i00) * (1.0 - fu) + b(i00 + 1) * fu) * (1.0 - fv) + (b(i00 + w) * (1.0 - fu) + b(i00 + w + 1) * fu) * fv;
            let s2 = (sigma as f64).powi(2);
            wt *= s2 / (s2 + 2.0 * (si * bi).powi(2) + 2.0 * bj * bj);
        }
        wts[s] = wt as f32;
        if !trial.is_empty() {
            trial[s] = (wts[s] as f64 * r * r) as f32;
        }
    }
    (rows, res, wts, trial)
}
