//! The photometric factor's affine brightness per pair (`wgsl/optim/brightness.wgsl`): keyframe
//! i's intensity modelled as `alpha I_j + beta` of keyframe j's, fitted on the samples the pair
//! shares, and its plain-Rust reference. The window fits it at the start of each level and the
//! photometric factor then uses it (`photometric.wgsl`'s BRIGHTNESS), so an exposure or gain change
//! between keyframes is not read as depth.

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::{Error, Result};

use super::check_factor_shapes;
use super::photometric::pair_input_checks;
use super::warp::{assembled_kernel, bilinear_ref, check_grid_step, sample_grid, warped_grid_ref, PairParams, Snippets};

const BRIGHTNESS_SRC: &str = include_str!("../../wgsl/optim/brightness.wgsl");

/// Fits in turn: least squares, then fits re-weighted by Cauchy weights at the pair's threshold.
pub const BRIGHTNESS_PASSES: u32 = 4;
/// The prior `PRIOR N (alpha - 1)^2` per unit of weight: against an image variance of ~0.02 it
/// moves alpha 0.5% toward 1 (1e-3 moved it 6% and cost the known-code recovery), and fully
/// where the shared samples have no texture.
pub const BRIGHTNESS_PRIOR: f32 = 1e-4;
/// Below this much weight (samples) the pair keeps alpha 1, beta 0.
pub const BRIGHTNESS_MIN_WEIGHT: f32 = 64.0;
/// The gain alpha is clamped to this range.
pub const BRIGHTNESS_ALPHA_RANGE: (f32, f32) = (0.5, 2.0);
/// The fit's grid is the factor's, or the next coarser spacing with at most this many samples: two
/// unknowns need far fewer than the factor's, and the fit's passes run in one workgroup.
pub const BRIGHTNESS_MAX_SAMPLES: u32 = 16384;

/// The spacing of the fit's sample grid on an `h` x `w` level whose factor grid has spacing `step`.
pub fn brightness_fit_step(step: u32, h: u32, w: u32) -> u32 {
    let mut s = step.max(1);
    while s < h.min(w) && {
        let (sw, sh) = sample_grid(h, w, s);
        sw * sh > BRIGHTNESS_MAX_SAMPLES
    } {
        s += 1;
    }
    s
}

/// Records the brightness fit of keyframe i against j at one level into `out` (2 values: alpha,
/// beta): `img_i`, `img_j` `[1, 3, H, W]` image levels, `p0` `[1, 1, H, W]`, `jac_i`
/// `[NC, 1, H, W]`, `code_i`, the photometric `pair` uniform (its Huber threshold weighs the
/// fit), for the photometric factor's sample grid of spacing `step` (the fit's is
/// [`brightness_fit_step`]). With `p0_at_code`, `p0` holds the proximity at `code_i` already.
#[allow(clippy::too_many_arguments)]
pub fn record_brightness_fit(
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
    out: &Tensor,
) -> Result<()> {
    let (h, w) = (p0.shape.h, p0.shape.w);
    let nc = jac_i.shape.n;
    check_grid_step("brightness fit step", step, h, w)?;
    let expected = format!("a {w}x{h} level with {nc} code values, 2 outputs");
    check_factor_shapes("brightness", &expected, &pair_input_checks([img_i, img_j, p0, jac_i, code_i, pair]))?;
    check_factor_shapes("brightness", &expected, &[("output", out.shape.numel() == 2)])?;
    if h < 2 || w < 2 {
        return Err(Error::invalid("brightness fit", format!("level {w}x{h} is too small")));
    }
    let step = brightness_fit_step(step, h, w);
    let (sw, sh) = sample_grid(h, w, step);
    let f = |v: f32| format!("{v:?}f");
    let (min_weight, prior, lo, hi) = (f(BRIGHTNESS_MIN_WEIGHT), f(BRIGHTNESS_PRIOR), f(BRIGHTNESS_ALPHA_RANGE.0), f(BRIGHTNESS_ALPHA_RANGE.1));
    let typed =
        [("MIN_WEIGHT", "f32", min_weight.as_str()), ("PRIOR", "f32", prior.as_str()), ("ALPHA_MIN", "f32", lo.as_str()), ("ALPHA_MAX", "f32", hi.as_str())];
    let values = [("H", h), ("W", w), ("NC", nc), ("STEP", step), ("SW", sw), ("SH", sh), ("PASSES", BRIGHTNESS_PASSES)];
    let constants = Constants { values: &values, typed: &typed };
    let snippets = Snippets { warp: true, grid: true, decoded: &["i"], current: p0_at_code, image_j: true, energy: false };
    let kernel = |entry| assembled_kernel(ctx, "brightness", entry, constants, BRIGHTNESS_SRC, snippets);
    let samples_j = Tensor::empty(ctx, Shape::new(1, 1, sh, sw));
    let buffers = [img_i, img_j, p0, jac_i, code_i, pair, out, &samples_j];
    let (sample, fit) = (kernel("sample")?, kernel("fit")?);
    rec.dispatch(&sample, &buffers, [sw.div_ceil(16), sh.div_ceil(16), 1])?;
    rec.dispatch(&fit, &buffers, [1, 1, 1])
}

/// Plain-Rust reference of [`record_brightness_fit`] (f64): `[alpha, beta]`.
#[allow(clippy::too_many_arguments)]
pub fn brightness_fit_ref(
    img_i: &[f32],
    img_j: &[f32],
    p0: &[f32],
    jac_i: &[f32],
    code_i: &[f32],
    pair: &PairParams,
    h: usize,
    w: usize,
    step: usize,
) -> [f32; 2] {
    let step = brightness_fit_step(step as u32, h as u32, w as u32) as usize;
    // (x, y) = (I_j at the warp, I_i) of every valid sample.
    let samples: Vec<(f64, f64)> = warped_grid_ref(p0, jac_i, code_i, pair, h, w, step)
        .into_iter()
        .flatten()
        .map(|g| (bilinear_ref(img_j, 0, h, w, g.warp.uv[0], g.warp.uv[1]), img_i[g.pix] as f64))
        .collect();
    let delta = pair.huber_delta as f64;
    let prior = BRIGHTNESS_PRIOR as f64;
    let (lo, hi) = (BRIGHTNESS_ALPHA_RANGE.0 as f64, BRIGHTNESS_ALPHA_RANGE.1 as f64);
    let (mut alpha, mut beta) = (1.0f64, 0.0f64);
    for pass in 0..BRIGHTNESS_PASSES {
        let mut t = [0.0f64; 5];
        for &(x, y) in &samples {
            let r = (y - alpha * x - beta) / delta;
            let wt = if pass == 0 { 1.0 } else { 1.0 / (1.0 + r * r) };
            for (sum, v) in t.iter_mut().zip([1.0, x, y, x * x, x * y]) {
                *sum += wt * v;
            }
        }
        if t[0] < BRIGHTNESS_MIN_WEIGHT as f64 {
            (alpha, beta) = (1.0, 0.0);
            continue;
        }
        let (mx, my) = (t[1] / t[0], t[2] / t[0]);
        let var_x = (t[3] / t[0] - mx * mx).max(0.0);
        let cov = t[4] / t[0] - mx * my;
        alpha = ((cov + prior) / (var_x + prior)).clamp(lo, hi);
        beta = my - alpha * mx;
    }
    [alpha as f32, beta as f32]
}
