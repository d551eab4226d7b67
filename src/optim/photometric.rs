//! The photometric factor between two keyframes at one pyramid level: per-pixel residuals, Huber
//! weights and Jacobian rows w.r.t. the reference keyframe's code (`wgsl/optim/photometric.wgsl`),
//! the image level it samples (`wgsl/optim/sobel.wgsl`), and their plain-Rust references.

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

pub use super::warp::PairParams;
use super::warp::{assembled_kernel, bilinear_ref, check_grid_step, robust_weight_ref, sample_grid, warped_grid_ref, Snippets, WarpedSample};
use super::{check_factor_shapes, check_uncertainty, EnergyBindings, FactorOutputs};
pub use super::{Energies, EnergyRef};

const SOBEL_SRC: &str = include_str!("../../wgsl/optim/sobel.wgsl");
const PHOTOMETRIC_SRC: &str = include_str!("../../wgsl/optim/photometric.wgsl");

/// Records the image level `[1, 3, H, W]` = (I, dI/du, dI/dv) of a gray image `[1, 1, H, W]`.
pub fn record_image_level(ctx: &GpuContext, rec: &mut Recorder, gray: &Tensor, out: &Tensor) -> Result<()> {
    let s = gray.shape;
    if s.n != 1 || s.c != 1 || !gray.is_contiguous() || out.shape != Shape::new(1, 3, s.h, s.w) || !out.is_contiguous() {
        return Err(Error::invalid("image level", format!("{} -> {}, expected [1, 1, H, W] -> [1, 3, H, W]", s, out.shape)));
    }
    let constants = Constants { values: &[("H", s.h), ("W", s.w)], typed: &[] };
    let kernel = ctx.specialised_kernel("sobel", "main", constants, || SOBEL_SRC.to_string())?;
    rec.dispatch(&kernel, &[gray, out], [s.w.div_ceil(16), s.h.div_ceil(16), 1])
}

/// Plain-Rust reference of [`record_image_level`]: `[3, h, w]`.
pub fn image_level_ref(gray: &[f32], h: usize, w: usize) -> Vec<f32> {
    let at = |x: isize, y: isize| gray[(y.clamp(0, h as isize - 1) as usize) * w + x.clamp(0, w as isize - 1) as usize] as f64;
    let mut out = vec![0.0f32; 3 * h * w];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let gx = (at(x + 1, y - 1) + 2.0 * at(x + 1, y) + at(x + 1, y + 1)) - (at(x - 1, y - 1) + 2.0 * at(x - 1, y) + at(x - 1, y + 1));
            let gy = (at(x - 1, y + 1) + 2.0 * at(x, y + 1) + at(x + 1, y + 1)) - (at(x - 1, y - 1) + 2.0 * at(x, y - 1) + at(x + 1, y - 1));
            let p = y as usize * w + x as usize;
            out[p] = gray[p];
            out[h * w + p] = (gx / 8.0) as f32;
            out[2 * h * w + p] = (gy / 8.0) as f32;
        }
    }
    out
}

/// Records the photometric factor of keyframe i against j at one level: `img_i`, `img_j`
/// `[1, 3, H, W]` image levels, `p0` `[1, 1, H, W]`, `jac_i` `[NC, 1, H, W]`, `code_i` `NC` values,
/// `pair` from [`PairParams::upload`]; residuals on the pixel grid of spacing `step` (1: every
/// pixel; [`super::geometric::sample_grid`] gives the outputs' size), with the weights'
/// uncertainty term when `uncertainty` is given, and j's intensity mapped by the affine
/// `brightness` (2 values, alpha and beta, from `brightness::record_brightness_fit`) when given.
#[allow(clippy::too_many_arguments)]
pub fn record_photometric(
    ctx: &GpuContext,
    rec: &mut Recorder,
    img_i: &Tensor,
    img_j: &Tensor,
    p0: &Tensor,
    jac_i: &Tensor,
    code_i: &Tensor,
    pair: &Tensor,
    step: u32,
    uncertainty: Option<Uncertainty>,
    brightness: Option<&Tensor>,
    out: &FactorOutputs,
) -> Result<()> {
    record_photometric_as(ctx, rec, [img_i, img_j, p0, jac_i, code_i, pair], false, step, None, None, uncertainty, brightness, out)
}

/// The photometric weight's uncertainty term (`photometric.wgsl`'s UNCERTAINTY): keyframe i's
/// `[1, 1, H, W]` log Laplace scale of its proximity at this level, the image noise `sigma`
/// (intensity) it is weighed against, and the misregistration `pixels` (pose error, at this level).
#[derive(Clone, Copy)]
pub struct Uncertainty<'a> {
    pub log_b: &'a Tensor,
    pub sigma: f32,
    pub pixels: f32,
}

/// [`Uncertainty`] for the references: log b per pixel on the host.
#[derive(Clone, Copy, Debug)]
pub struct UncertaintyRef<'a> {
    pub log_b: &'a [f32],
    pub sigma: f32,
    pub pixels: f32,
}

/// Where a pair stands among the pairs of its keyframe that [`record_photometric_merged`] sums.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MergeStage {
    /// The keyframe's first pair (writes the sums) or a later one (adds to them).
    pub first: bool,
    /// Its last pair: also writes the reduction's inputs.
    pub last: bool,
}

/// [`record_photometric`] for one of the pairs of keyframe i, summed per sample with the others
/// (`photometric.wgsl`'s MERGE; `out.rows` holds at least 4 planes of the samples, whatever the
/// code size): after the `last` one, `out.res` = G / W, `out.wts` = W and the
/// first plane of `out.rows` D = C - G^2 / W, which
/// `normal_equations::record_normal_equations_gram` reduces to the sum of the pairs' systems.
/// With `energy` ([`Energies`]), DSO's rule: a sample not valid now counts its energy at the
/// accepted codes instead of nothing (see `photometric.wgsl`). With `uncertainty`, the weights
/// also divide by the residual's variance under keyframe i's depth uncertainty; with
/// `brightness`, the pair's affine brightness maps j's intensity. With `p0_at_code`, `p0` holds
/// keyframe i's proximity at `code_i` already (`decode::record_decode_proximity`), and the kernel
/// reads it instead of decoding it.
#[allow(clippy::too_many_arguments)]
pub fn record_photometric_merged(
    ctx: &GpuContext,
    rec: &mut Recorder,
    img_i: &Tensor,
    img_j: &Tensor,
    p0: &Tensor,
    jac_i: &Tensor,
    code_i: &Tensor,
    p0_at_code: bool,
    pair: &Tensor,
    step: u32,
    stage: MergeStage,
    energy: Option<Energies>,
    uncertainty: Option<Uncertainty>,
    brightness: Option<&Tensor>,
    out: &FactorOutputs,
) -> Result<()> {
    record_photometric_as(ctx, rec, [img_i, img_j, p0, jac_i, code_i, pair], p0_at_code, step, Some(stage), energy, uncertainty, brightness, out)
}

#[allow(clippy::too_many_arguments)]
fn record_photometric_as(
    ctx: &GpuContext,
    rec: &mut Recorder,
    inputs: [&Tensor; 6],
    p0_at_code: bool,
    step: u32,
    merge: Option<MergeStage>,
    energy: Option<Energies>,
    uncertainty: Option<Uncertainty>,
    brightness: Option<&Tensor>,
    out: &FactorOutputs,
) -> Result<()> {
    let [img_i, img_j, p0, jac_i, code_i, pair] = inputs;
    let (h, w) = (p0.shape.h, p0.shape.w);
    let nc = jac_i.shape.n;
    check_grid_step("photometric factor step", step, h, w)?;
    let (sw, sh) = sample_grid(h, w, step);
    let samples = (sw * sh) as usize;
    let expected = format!("a {w}x{h} level with {nc} code values");
    check_factor_shapes("photometric", &expected, &pair_input_checks([img_i, img_j, p0, jac_i, code_i, pair]))?;
    match merge {
        None => check_factor_shapes("photometric", &expected, &out.shape_checks(samples, nc as usize))?,
        // Merged, the rows hold the 4 planes D, W, G, C.
        Some(_) => check_factor_shapes(
            "photometric",
            &expected,
            &[("rows", out.rows.shape.numel() >= 4 * samples), ("residuals", out.res.shape.numel() == samples), ("weights", out.wts.shape.numel() == samples)],
        )?,
    }
    if h < 2 || w < 2 {
        return Err(Error::invalid("photometric factor", format!("level {w}x{h} is too small")));
    }
    if energy.is_some() && merge.is_none() {
        return Err(Error::invalid("photometric factor energies", "the energy rule needs merged pairs"));
    }
    let energy_bindings = EnergyBindings::new(ctx, "photometric", samples, energy)?;
    if let Some(Uncertainty { log_b, sigma, pixels }) = uncertainty {
        check_uncertainty("photometric", &[("log b", log_b)], sigma, h, w)?;
        if !(pixels.is_finite() && pixels >= 0.0) {
            return Err(Error::invalid("photometric misregistration", format!("{pixels} pixels must be finite and >= 0")));
        }
    }
    if brightness.is_some_and(|b| b.shape.numel() != 2) {
        return Err(Error::invalid("photometric factor brightness", format!("{} values, expected 2 (alpha, beta)", brightness.map_or(0, |b| b.shape.numel()))));
    }
    // Without the energy rule, the uncertainty term or the brightness their bindings are unread:
    // one-value stand-ins.
    let no_brightness;
    let brightness_t = match brightness {
        Some(b) => b,
        None => {
            no_brightness = Tensor::empty(ctx, Shape::new(1, 1, 1, 1));
            &no_brightness
        }
    };
    let no_log_b;
    let log_b = match uncertainty {
        Some(u) => u.log_b,
        None => {
            no_log_b = Tensor::empty(ctx, Shape::new(1, 1, 1, 1));
            &no_log_b
        }
    };
    let [e_lin, trial, state] = energy_bindings.tensors();
    let stage = merge.unwrap_or(MergeStage { first: true, last: true });
    let flags = [merge.is_some(), stage.first, stage.last, energy.is_some(), uncertainty.is_some(), brightness.is_some()].map(|b| b.to_string());
    let sigma2 = format!("{:?}f", uncertainty.map_or(1.0, |u| u.sigma * u.sigma));
    let pixel2 = format!("{:?}f", uncertainty.map_or(0.0, |u| u.pixels * u.pixels));
    let typed = [
        ("MERGE", "bool", flags[0].as_str()),
        ("FIRST", "bool", flags[1].as_str()),
        ("FINAL", "bool", flags[2].as_str()),
        ("KEEP_ENERGY", "bool", flags[3].as_str()),
        ("UNCERTAINTY", "bool", flags[4].as_str()),
        ("BRIGHTNESS", "bool", flags[5].as_str()),
        ("SIGMA2", "f32", sigma2.as_str()),
        ("PIXEL2", "f32", pixel2.as_str()),
    ];
    let constants = Constants { values: &[("H", h), ("W", w), ("NC", nc), ("STEP", step), ("SW", sw), ("SH", sh)], typed: &typed };
    let snippets = Snippets { warp: true, grid: true, decoded: &["i"], current: p0_at_code, image_j: true, energy: true };
    let kernel = assembled_kernel(ctx, "photometric", "main", constants, PHOTOMETRIC_SRC, snippets)?;
    rec.dispatch(
        &kernel,
        &[img_i, img_j, p0, jac_i, code_i, pair, out.rows, out.res, out.wts, e_lin, trial, state, log_b, brightness_t],
        [sw.div_ceil(16), sh.div_ceil(16), 1],
    )
}

/// The shape checks of a photometric pair's inputs at one level (img_i, img_j, p0, jac_i, code_i,
/// pair), shared by the factor and the brightness fit: p0 gives the level's size, jac_i the code's.
pub(super) fn pair_input_checks([img_i, img_j, p0, jac_i, code_i, pair]: [&Tensor; 6]) -> [(&'static str, bool); 5] {
    let (h, w, nc) = (p0.shape.h, p0.shape.w, jac_i.shape.n);
    [
        ("image i", img_i.shape == Shape::new(1, 3, h, w)),
        ("image j", img_j.shape == Shape::new(1, 3, h, w)),
        ("jacobian", jac_i.shape == Shape::new(nc, 1, h, w)),
        ("code", code_i.shape.numel() == nc as usize),
        ("pair parameters", pair.shape.numel() == 20),
    ]
}

/// Plain-Rust reference of [`record_photometric`] without the uncertainty term (f64 arithmetic):
/// `(rows, res, wts)`, one entry per sample of the grid of spacing `step` (with `step` 1, per pixel).
#[allow(clippy::too_many_arguments)]
pub fn photometric_ref(
    img_i: &[f32],
    img_j: &[f32],
    p0: &[f32],
    jac_i: &[f32],
    code_i: &[f32],
    pair: &PairParams,
    h: usize,
    w: usize,
    step: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    photometric_uncertain_ref(img_i, img_j, p0, jac_i, code_i, pair, None, None, h, w, step)
}

/// [`photometric_ref`] with the uncertainty term and the affine brightness `[alpha, beta]`.
#[allow(clippy::too_many_arguments)]
pub fn photometric_uncertain_ref(
    img_i: &[f32],
    img_j: &[f32],
    p0: &[f32],
    jac_i: &[f32],
    code_i: &[f32],
    pair: &PairParams,
    uncertainty: Option<UncertaintyRef>,
    brightness: Option<[f32; 2]>,
    h: usize,
    w: usize,
    step: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let nc = code_i.len();
    let samples = photometric_samples_ref(img_i, img_j, p0, jac_i, code_i, pair, uncertainty, brightness, h, w, step);
    let (mut rows, mut res, mut wts) = (vec![0.0f32; samples.len() * nc], vec![0.0f32; samples.len()], vec![0.0f32; samples.len()]);
    for (out, sample) in samples.iter().enumerate() {
        let Some(PhotometricSample { pix, s, e, w: wt }) = *sample else { continue };
        for k in 0..nc {
            rows[out * nc + k] = (s * jac_i[k * h * w + pix] as f64) as f32;
        }
        res[out] = e as f32;
        wts[out] = wt;
    }
    (rows, res, wts)
}

/// One valid sample of the photometric reference: its level pixel, de/dp, the residual and its weight.
#[derive(Clone, Copy, Debug)]
struct PhotometricSample {
    pix: usize,
    s: f64,
    e: f64,
    w: f32,
}

/// One pair of keyframe i for [`photometric_merged_ref`]: keyframe j's image level, the pair's
/// constants, the energy rule's state and the pair's affine brightness `[alpha, beta]`, if any.
#[derive(Clone, Copy, Debug)]
pub struct MergedPairRef<'a> {
    pub img_j: &'a [f32],
    pub pair: &'a PairParams,
    pub energy: EnergyRef<'a>,
    pub brightness: Option<[f32; 2]>,
}

/// Plain-Rust reference of [`record_photometric_merged`] over all the pairs of keyframe i:
/// `(d, res, wts)` per sample, as the last pair leaves them, and each pair's `trial` energies
/// (empty where the rule is off), with the uncertainty term when given.
#[allow(clippy::too_many_arguments)]
pub fn photometric_merged_ref(
    img_i: &[f32],
    pairs: &[MergedPairRef],
    p0: &[f32],
    jac_i: &[f32],
    code_i: &[f32],
    uncertainty: Option<UncertaintyRef>,
    h: usize,
    w: usize,
    step: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<Vec<f32>>) {
    let (sw, sh) = sample_grid(h as u32, w as u32, step as u32);
    let m = (sw * sh) as usize;
    let (mut sum_w, mut sum_g, mut sum_c) = (vec![0.0f64; m], vec![0.0f64; m], vec![0.0f64; m]);
    let mut trials = Vec::new();
    for MergedPairRef { img_j, pair, energy, brightness } in pairs {
        let mut trial = vec![0.0f32; if matches!(energy, EnergyRef::Off) { 0 } else { m }];
        for (r, sample) in photometric_samples_ref(img_i, img_j, p0, jac_i, code_i, pair, uncertainty, *brightness, h, w, step).iter().enumerate() {
            if !energy.in_set(r, sample.is_some()) {
                trial[r] = -1.0;
                continue;
            }
            let Some(PhotometricSample { s, e, w: wt, .. }) = *sample else {
                if let EnergyRef::Accepted(lin) = energy {
                    sum_c[r] += lin[r] as f64;
                    trial[r] = lin[r];
                }
                continue;
            };
            let wt = wt as f64;
            sum_w[r] += wt * s * s;
            sum_g[r] += wt * s * e;
            sum_c[r] += wt * e * e;
            if !trial.is_empty() {
                trial[r] = (wt * e * e) as f32;
            }
        }
        trials.push(trial);
    }
    let (mut d, mut res) = (vec![0.0f32; m], vec![0.0f32; m]);
    for r in 0..m {
        let g_over_w = if sum_w[r] > 0.0 { sum_g[r] / sum_w[r] } else { 0.0 };
        res[r] = g_over_w as f32;
        d[r] = (sum_c[r] - sum_g[r] * g_over_w) as f32;
    }
    (d, res, sum_w.iter().map(|&v| v as f32).collect(), trials)
}

/// The samples of the photometric reference, in raster order of the grid (`None`: not valid).
#[allow(clippy::too_many_arguments)]
fn photometric_samples_ref(
    img_i: &[f32],
    img_j: &[f32],
    p0: &[f32],
    jac_i: &[f32],
    code_i: &[f32],
    pair: &PairParams,
    uncertainty: Option<UncertaintyRef>,
    brightness: Option<[f32; 2]>,
    h: usize,
    w: usize,
    step: usize,
) -> Vec<Option<PhotometricSample>> {
    let [alpha, beta] = brightness.unwrap_or([1.0, 0.0]).map(|v| v as f64);
    let a = pair.avg_depth as f64;
    let bilinear = |c: usize, x: f64, y: f64| bilinear_ref(img_j, c, h, w, x, y);
    let sample = |&WarpedSample { pix, p, ref warp }: &WarpedSample| {
        let [u2, v2] = warp.uv;
        let e = img_i[pix] as f64 - (alpha * bilinear(0, u2, v2) + beta);
        let (gu, gv) = (alpha * bilinear(1, u2, v2), alpha * bilinear(2, u2, v2));
        let s = (gu * warp.duv_dd[0] + gv * warp.duv_dd[1]) * a / (p * p);
        let mut wt = robust_weight_ref(pair, e.abs());
        if let Some(UncertaintyRef { log_b, sigma, pixels }) = uncertainty {
            let (sb, sigma2, pixel2) = (s * (log_b[pix] as f64).exp(), sigma as f64 * sigma as f64, pixels as f64 * pixels as f64);
            wt = (wt as f64 * sigma2 / (sigma2 + 2.0 * sb * sb + pixel2 * (gu * gu + gv * gv))) as f32;
        }
        PhotometricSample { pix, s, e, w: wt }
    };
    warped_grid_ref(p0, jac_i, code_i, pair, h, w, step).iter().map(|g| g.as_ref().map(sample)).collect()
}
