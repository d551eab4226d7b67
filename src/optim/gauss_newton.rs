//! Gauss-Newton on the codes of a keyframe window with poses fixed, entirely on the GPU: per
//! iteration, each keyframe's photometric factors (its pairs, summed per pixel since they share
//! its Jacobian) are evaluated, reduced to its 32 x 32 block and added into the window's system,
//! and each pair's sparse geometric factor (coupling both codes) to its 64 x 64
//! block; the zero-code prior is added; the damped system is solved and the step applied
//! to the codes. Nothing is read back. Kernels: `wgsl/optim/accumulate.wgsl` plus the factor,
//! reduction and solve kernels of this stage.
//!
//! Matched keypoints add the reprojection factor (32 x 32 block).
//!
//! Levenberg-Marquardt step control keeps only steps that lower the window's cost, and stops the
//! iterations once a step no longer changes it (a dispatch gate, `gpu::gate`, so still nothing
//! is read back). The window stage above this file chooses the keyframes and runs the pyramid's
//! levels in turn.

use crate::gpu::common::record_fill;
use crate::gpu::{record_gate_check, Constants, DispatchGate, GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::{Intrinsics, Pose};
use crate::{Error, Result};

use super::brightness::record_brightness_fit;
use super::decode::record_decode_proximity;
use super::geometric::{record_geometric, GeometricInputs, GeometricUncertainty};
use super::normal_equations::{record_damped_solve, record_normal_equations, record_normal_equations_gram, system_shape};
use super::photometric::{record_photometric_merged, Energies, MergeStage, Uncertainty};
use super::points::record_points;
use super::reprojection::record_reprojection;
use super::warp::{check_grid_step, sample_grid, PairParams};
use super::FactorOutputs;

const ACCUMULATE_SRC: &str = include_str!("../../wgsl/optim/accumulate.wgsl");
const STEP_CONTROL_SRC: &str = include_str!("../../wgsl/optim/step_control.wgsl");

/// Values in the summary [`record_gauss_newton`] returns: accepted cost, lambda, last step
/// accepted (1/0), systems built, steps accepted, steps rejected, first cost, stopped (1/0),
/// steps rejected since the last accepted one.
pub const SUMMARY_LEN: u32 = 9;
/// Index of the summary's stop flag.
pub const SUMMARY_STOPPED: u32 = 7;

/// The default [`GaussNewtonOptions::stop_tolerance`].
pub const DEFAULT_STOP_TOLERANCE: f32 = 1e-4;

/// With a stop tolerance, a level also stops after this many steps undone in a row (damping 1,
/// 10, 100, ...): the linearised cost has stopped predicting the real one, and more damping only
/// shrinks the step that fails.
pub const STOP_AFTER_UNDONE: u32 = 2;

/// One keyframe of the window at one pyramid level, on the device.
pub struct KeyframeLevel<'a> {
    pub pose: Pose,
    /// Intrinsics at this level.
    pub intrinsics: Intrinsics,
    /// `[1, 3, H, W]` image level (see `photometric::record_image_level`).
    pub image: &'a Tensor,
    /// `[1, 1, H, W]` zero-code proximity and `[NC, 1, H, W]` its Jacobian.
    pub prox0: &'a Tensor,
    pub jacobian: &'a Tensor,
    /// The keyframe's code (`NC` values), updated in place.
    pub code: &'a Tensor,
    /// `[1, 1, H, W]` the log Laplace scale of `prox0` (the network's uncertainty), needed by
    /// [`GaussNewtonOptions::photometric_uncertainty`].
    pub log_b: Option<&'a Tensor>,
    /// The keypoints of the keyframe's SLAM points for the point factor
    /// (`points::upload_keypoints`), if any.
    pub keypoints: Option<&'a Tensor>,
}

/// A factor pair of the window: keyframe i's pixels (and keypoints) against keyframe j.
#[derive(Clone, Copy)]
pub struct WindowPair<'a> {
    pub i: usize,
    pub j: usize,
    /// Matched keypoints for the reprojection factor (from `reprojection::upload_matches`).
    pub matches: Option<&'a Tensor>,
}

/// A factor's per-residual outputs and its reduced block, reused by every iteration.
struct FactorBuffers {
    rows: Tensor,
    res: Tensor,
    wts: Tensor,
    block: Tensor,
}

impl FactorBuffers {
    fn new(ctx: &GpuContext, residuals: u32, unknowns: u32, rows_per_partial: u32) -> FactorBuffers {
        FactorBuffers::with_row_width(ctx, residuals, unknowns, unknowns, rows_per_partial)
    }
    /// Rows of `row_width` values, for a system of `unknowns`.
    fn with_row_width(ctx: &GpuContext, residuals: u32, row_width: u32, unknowns: u32, rows_per_partial: u32) -> FactorBuffers {
        FactorBuffers {
            rows: Tensor::empty(ctx, Shape::new(1, 1, residuals, row_width)),
            res: Tensor::empty(ctx, Shape::new(1, 1, 1, residuals)),
            wts: Tensor::empty(ctx, Shape::new(1, 1, 1, residuals)),
            block: Tensor::empty(ctx, system_shape(residuals, unknowns, rows_per_partial)),
        }
    }
    fn outputs(&self) -> FactorOutputs<'_> {
        FactorOutputs { rows: &self.rows, res: &self.res, wts: &self.wts }
    }
}

/// Options of [`record_gauss_newton`].
#[derive(Clone, Copy, Debug)]
pub struct GaussNewtonOptions {
    pub iterations: u32,
    /// Huber threshold of the photometric residual (intensity units).
    pub huber_delta: f32,
    /// Weight of the zero-code prior `|c|^2 / 2`.
    pub prior: f32,
    /// Levenberg-Marquardt damping `lambda diag(H) + mu I`: `lambda` is the initial value (divided by
    /// 10 after an accepted step, multiplied by 10, to at least 1, after a rejected one: a smaller
    /// lambda barely changes the step, so retrying with it only repeats the rejected one).
    pub lambda: f32,
    pub mu: f32,
    /// Proximity constant `a`.
    pub avg_depth: f32,
    /// Rows per partial sum in the reduction.
    pub rows_per_partial: u32,
    /// Weight of the photometric factor (1 / variance of the intensity residual).
    pub photometric_weight: f32,
    /// Photometric residuals on a pixel grid of this spacing (1: every pixel). The window
    /// optimisation (`window::record_optimise_window`) applies it at level 0 only, where
    /// the factor and its reduction cost the most; coarser levels use every pixel.
    pub photometric_step: u32,
    /// The sparse geometric factor: grid spacing in pixels (`None`: not used), weight (1 / variance
    /// of the proximity residual) and Huber threshold (proximity units).
    pub geometric_step: Option<u32>,
    pub geometric_weight: f32,
    pub geometric_huber: f32,
    /// The geometric weight's uncertainty term: the proximity noise against which each sample's
    /// residual variance under both keyframes' depth uncertainty is weighed (`geometric.wgsl`'s
    /// UNCERTAINTY; the keyframes need `log_b`). `None`: off.
    pub geometric_uncertainty: Option<f32>,
    /// The reprojection factor (pairs with matches): weight (1 / variance in pixels^2; 0: not
    /// used, nothing recorded) and Huber threshold (pixels of this level).
    pub reprojection_weight: f32,
    pub reprojection_huber: f32,
    /// The point factor (keyframes with keypoints: the depth at the SLAM points stays at the
    /// single-view prediction): weight (0: not used, nothing recorded) and Huber threshold
    /// (proximity units).
    pub point_weight: f32,
    pub point_huber: f32,
    /// The pyramid level the keyframes are at (keypoints are scaled from level 0).
    pub level: u32,
    /// Stop the iterations once a step changes the cost by at most this fraction of it, or after
    /// [`STOP_AFTER_UNDONE`] steps undone in a row (the rest are recorded but run no workgroup);
    /// `None`: run every iteration.
    pub stop_tolerance: Option<f32>,
    /// DSO's rule for the photometric and geometric factors: a sample that leaves the image or the
    /// valid proximity range keeps its energy at the accepted codes, so that no step lowers the
    /// cost by dropping samples (`false`: such a sample costs nothing).
    pub keep_out_of_bounds_energy: bool,
    /// The photometric weight's uncertainty term: the image noise (intensity) against which each
    /// pixel's residual variance under the network's depth uncertainty is weighed
    /// (`photometric.wgsl`'s UNCERTAINTY; the keyframes need `log_b`). `None`: off.
    pub photometric_uncertainty: Option<f32>,
    /// With the uncertainty term: the misregistration (level-0 pixels) the fixed poses' error
    /// causes, weighed through the image gradient.
    pub photometric_misregistration: f32,
    /// An affine brightness per photometric pair (`I_i ~ alpha I_j + beta`), fitted on the pair's
    /// shared samples at the codes given, before the first system, and held for these
    /// iterations (`brightness.wgsl`): exposure changes between keyframes are not read as depth.
    pub photometric_brightness: bool,
}

/// The window's photometric noise model by default ([`GaussNewtonOptions::window`]): image noise
/// (intensity) and the fixed poses' misregistration (level-0 pixels). Measured in
/// weights_tools/MODEL_CARD.md, "Session 12"; the noise re-chosen with no level-0 iterations
/// (0.02 -> 0.08: the validation sets gain, tum_fr3_cabinet 0.9879 -> 0.9866 and the rendered
/// scenes 0.9913 -> 0.9777 of the single view), "Session 30".
pub const WINDOW_PHOTOMETRIC_NOISE: f32 = 0.08;
pub const WINDOW_MISREGISTRATION: f32 = 1.0;

/// The window's point factor by default ([`GaussNewtonOptions::window`]): weight and Huber
/// threshold (proximity). Measured in weights_tools/MODEL_CARD.md, "Session 15".
pub const WINDOW_POINT_WEIGHT: f32 = 100.0;
pub const WINDOW_POINT_HUBER: f32 = 0.01;

/// The window's zero-code prior weight by default ([`GaussNewtonOptions::window`]). On rendered
/// scenes a weaker prior (0.3) gains more, but on real images (tum_fr3_cabinet, the real ORB-SLAM3
/// keyframes) it makes the window's depth worse (weights_tools/MODEL_CARD.md, "Session 22").
pub const WINDOW_PRIOR: f32 = 1.0;

impl GaussNewtonOptions {
    /// What the mapper, `eval --multiview` and the benchmark window run: the photometric factor
    /// with its uncertainty term and brightness, the sparse geometric factor on every 8th pixel,
    /// the point factor at the keyframes' SLAM points, the prior [`WINDOW_PRIOR`], and no reprojection factor: on
    /// real ORB-SLAM3 keyframes and rendered scenes it made depth worse wherever it was measured
    /// (weights_tools/MODEL_CARD.md, "Session 13"; a weight of 0 skips its kernels).
    pub fn window() -> GaussNewtonOptions {
        GaussNewtonOptions {
            geometric_step: Some(8),
            prior: WINDOW_PRIOR,
            reprojection_weight: 0.0,
            photometric_uncertainty: Some(WINDOW_PHOTOMETRIC_NOISE),
            photometric_misregistration: WINDOW_MISREGISTRATION,
            photometric_brightness: true,
            point_weight: WINDOW_POINT_WEIGHT,
            point_huber: WINDOW_POINT_HUBER,
            ..Default::default()
        }
    }
}

impl Default for GaussNewtonOptions {
    fn default() -> Self {
        GaussNewtonOptions {
            iterations: 10,
            huber_delta: 0.02,
            prior: 1.0,
            lambda: 0.0,
            mu: 1e-3,
            avg_depth: 2.0,
            rows_per_partial: 256,
            photometric_weight: 1.0,
            photometric_step: 1,
            geometric_step: None,
            geometric_weight: 1.0,
            geometric_huber: 0.05,
            geometric_uncertainty: None,
            reprojection_weight: 1.0,
            reprojection_huber: 2.0,
            point_weight: 0.0,
            point_huber: WINDOW_POINT_HUBER,
            level: 0,
            stop_tolerance: Some(DEFAULT_STOP_TOLERANCE),
            keep_out_of_bounds_energy: true,
            photometric_uncertainty: None,
            photometric_misregistration: 0.0,
            photometric_brightness: false,
        }
    }
}

/// DSO's rule's buffers for one pair of `samples`: the accepted energies (zero) and the trial ones.
fn energy_buffers(ctx: &GpuContext, rec: &mut Recorder, samples: u32) -> Result<(Tensor, Tensor)> {
    let (e_lin, trial) = (Tensor::empty(ctx, Shape::new(1, 1, 1, samples)), Tensor::empty(ctx, Shape::new(1, 1, 1, samples)));
    record_fill(ctx, rec, &e_lin, 0.0)?;
    Ok((e_lin, trial))
}

fn accumulate_kernel(ctx: &GpuContext, entry: &str, k: u32, kb: u32, i0: u32, j0: u32, prior: f32) -> Result<std::sync::Arc<crate::gpu::Kernel>> {
    let p = format!("{prior:?}f");
    let constants = Constants { values: &[("K", k), ("KB", kb), ("I0", i0), ("J0", j0)], typed: &[("PRIOR", "f32", &p)] };
    ctx.specialised_kernel("accumulate", entry, constants, || ACCUMULATE_SRC.to_string())
}

/// Plain-Rust reference of `step_control.wgsl`'s `decide`: updates `state` ([`SUMMARY_LEN`]
/// values) and `accepted` from the system `total` (`k * k + k + 1` values, its cost last).
pub fn step_decision_ref(state: &mut [f32], accepted: &mut [f32], total: &[f32], lambda0: f32, stop_tolerance: Option<f32>) {
    let cost = total[total.len() - 1];
    let first = state[3] == 0.0;
    let previous = state[0];
    let ok = first || (cost <= previous && cost.is_finite() && cost.abs() < 3.0e38);
    let mut lambda = if first { lambda0 } else { state[1] };
    if ok {
        state[0] = cost;
        lambda *= 0.1;
        state[4] += 1.0;
        accepted.copy_from_slice(total);
    } else {
        lambda = (lambda * 10.0).max(1.0);
        state[5] += 1.0;
    }
    if first {
        state[6] = cost;
    }
    state[8] = if ok { 0.0 } else { state[8] + 1.0 };
    if let Some(tol) = stop_tolerance.filter(|_| !first) {
        let undone_in_a_row = state[8] >= STOP_AFTER_UNDONE as f32;
        if (!cost.is_nan() && (cost - previous).abs() <= tol * previous.abs()) || lambda > 1e10 || undone_in_a_row {
            state[SUMMARY_STOPPED as usize] = 1.0;
        }
    }
    state[1] = lambda;
    state[2] = if ok { 1.0 } else { 0.0 };
    state[3] += 1.0;
}

/// The step-control kernel `entry` for `k` window unknowns of `kb` per keyframe.
fn step_control_kernel(
    ctx: &GpuContext,
    entry: &str,
    k: u32,
    kb: u32,
    lambda0: f32,
    stop_tolerance: Option<f32>,
) -> Result<std::sync::Arc<crate::gpu::Kernel>> {
    if let Some(t) = stop_tolerance.filter(|t| !(t.is_finite() && *t >= 0.0)) {
        return Err(Error::invalid("stop tolerance", format!("{t} must be finite and >= 0")));
    }
    let (l, t) = (format!("{lambda0:?}f"), format!("{:?}f", stop_tolerance.unwrap_or(-1.0)));
    let constants =
        Constants { values: &[("K", k), ("KB", kb), ("STOP_AFTER_UNDONE", STOP_AFTER_UNDONE)], typed: &[("LAMBDA0", "f32", &l), ("TOL", "f32", &t)] };
    ctx.specialised_kernel("step_control", entry, constants, || STEP_CONTROL_SRC.to_string())
}

/// Records `decide` alone on `total` (a window of `k` unknowns), updating `state` and `accepted`
/// as [`step_decision_ref`] does; for tests of the kernel.
#[allow(clippy::too_many_arguments)]
pub fn record_step_decision(
    ctx: &GpuContext,
    rec: &mut Recorder,
    total: &Tensor,
    accepted: &Tensor,
    state: &Tensor,
    k: u32,
    lambda0: f32,
    stop_tolerance: Option<f32>,
) -> Result<()> {
    let len = (k * k + k + 1) as usize;
    if total.shape.numel() != len || accepted.shape.numel() != len || state.shape.numel() != SUMMARY_LEN as usize {
        return Err(Error::invalid("step decision", format!("{k} unknowns need systems of {len} values and a state of {SUMMARY_LEN}")));
    }
    let decide = step_control_kernel(ctx, "decide", k, k, lambda0, stop_tolerance)?;
    // decide reads only the systems and the state; the codes are bound for the shared layout.
    let unused = Tensor::empty(ctx, Shape::new(1, 1, 1, k));
    rec.dispatch(&decide, &[total, accepted, state, &unused, &unused, &unused], [1, 1, 1])
}

/// Records `options.iterations` Levenberg-Marquardt iterations over the factors of `pairs`:
/// photometric, sparse geometric when `options.geometric_step` is set, reprojection for pairs
/// with matches, and the zero-code prior. Every step is checked: the system is rebuilt at the new
/// codes and a step that raises the cost is undone, with more damping (`step_control.wgsl`), so
/// the codes left behind never cost more than the ones given. Returns the summary tensor
/// ([`SUMMARY_LEN`] values; nothing is read back unless the caller downloads it).
pub fn record_gauss_newton(
    ctx: &GpuContext,
    rec: &mut Recorder,
    keyframes: &[KeyframeLevel],
    pairs: &[WindowPair],
    options: &GaussNewtonOptions,
) -> Result<Tensor> {
    let n = keyframes.len() as u32;
    if n == 0 || pairs.is_empty() {
        return Err(Error::invalid("window", format!("{n} keyframes and {} pairs: needs at least one of each", pairs.len())));
    }
    let nc = keyframes[0].jacobian.shape.n;
    let (h, w) = (keyframes[0].prox0.shape.h, keyframes[0].prox0.shape.w);
    for (i, kf) in keyframes.iter().enumerate() {
        if kf.jacobian.shape.n != nc || kf.prox0.shape.h != h || kf.prox0.shape.w != w || kf.code.shape.numel() != nc as usize {
            return Err(Error::invalid(format!("window keyframe {i}"), "level size or code size differs from keyframe 0"));
        }
    }
    for &WindowPair { i, j, .. } in pairs {
        if i >= n as usize || j >= n as usize || i == j {
            return Err(Error::invalid("window pair", format!("({i}, {j}) with {n} keyframes")));
        }
    }
    let k = n * nc;
    // Per-pair constants and buffers: built once, reused by every iteration.
    let params_for = |p: &WindowPair, delta: f32, weight: f32| -> Result<Tensor> {
        let (a, b) = (&keyframes[p.i], &keyframes[p.j]);
        PairParams::new(&a.pose, &b.pose, &a.intrinsics, options.avg_depth, delta)?.with_weight(weight)?.at_level(options.level).upload(ctx)
    };
    // Before the grids are sized: a spacing beyond the level would underflow them.
    check_grid_step("photometric factor step", options.photometric_step, h, w)?;
    if let Some(step) = options.geometric_step {
        check_grid_step("geometric factor step", step, h, w)?;
    }
    let rows_per_partial = options.rows_per_partial;
    let (psw, psh) = sample_grid(h, w, options.photometric_step);
    // Merged per keyframe: the rows hold the 4 per-sample planes D, W, G, C, not Jacobian rows.
    let photometric = FactorBuffers::with_row_width(ctx, psw * psh, 4, nc, rows_per_partial);
    let photometric_params: Vec<Tensor> = pairs.iter().map(|p| params_for(p, options.huber_delta, options.photometric_weight)).collect::<Result<_>>()?;
    // Each keyframe's photometric pairs, in pair order: summed per sample, reduced once.
    let photometric_groups: Vec<(usize, Vec<usize>)> =
        (0..keyframes.len()).map(|i| (i, (0..pairs.len()).filter(|&p| pairs[p].i == i).collect::<Vec<_>>())).filter(|(_, ps)| !ps.is_empty()).collect();
    // Each keyframe's uncertainty term, the same in every pass (misregistration in this level's pixels).
    let uncertainties: Vec<Option<Uncertainty>> = keyframes
        .iter()
        .enumerate()
        .map(|(i, kf)| match (options.photometric_uncertainty, kf.log_b) {
            (Some(sigma), Some(log_b)) => Ok(Some(Uncertainty { log_b, sigma, pixels: options.photometric_misregistration / (1u32 << options.level) as f32 })),
            (Some(_), None) => Err(Error::invalid("photometric uncertainty", format!("keyframe {i} has no log b"))),
            (None, _) => Ok(None),
        })
        .collect::<Result<_>>()?;
    let geometric = match options.geometric_step {
        Some(step) => {
            let (sw, sh) = sample_grid(h, w, step);
            let params: Vec<Tensor> = pairs.iter().map(|p| params_for(p, options.geometric_huber, options.geometric_weight)).collect::<Result<_>>()?;
            // DSO's rule: per pair, each sample's energy at the accepted codes and at the current ones.
            let energies: Vec<(Tensor, Tensor)> =
                if options.keep_out_of_bounds_energy { pairs.iter().map(|_| energy_buffers(ctx, rec, sw * sh)).collect::<Result<_>>()? } else { Vec::new() };
            // Each pair's uncertainty term, the same in every pass.
            let uncertainties: Vec<Option<GeometricUncertainty>> = pairs
                .iter()
                .map(|p| match (options.geometric_uncertainty, keyframes[p.i].log_b, keyframes[p.j].log_b) {
                    (Some(sigma), Some(log_b_i), Some(log_b_j)) => Ok(Some(GeometricUncertainty { log_b_i, log_b_j, sigma })),
                    (Some(_), _, _) => Err(Error::invalid("geometric uncertainty", format!("pair ({}, {}) has a keyframe without log b", p.i, p.j))),
                    (None, _, _) => Ok(None),
                })
                .collect::<Result<_>>()?;
            Some((step, params, energies, uncertainties, FactorBuffers::new(ctx, sw * sh, 2 * nc, rows_per_partial)))
        }
        None => None,
    };
    // Reprojection: per pair with matches (sizes differ by pair).
    let reprojection: Vec<Option<(Tensor, FactorBuffers)>> = pairs
        .iter()
        .map(|p| -> Result<_> {
            let Some(m) = p.matches.filter(|_| options.reprojection_weight > 0.0) else { return Ok(None) };
            let residuals = 2 * (m.shape.numel() / 4) as u32;
            let params = params_for(p, options.reprojection_huber, options.reprojection_weight)?;
            Ok(Some((params, FactorBuffers::new(ctx, residuals, nc, rows_per_partial))))
        })
        .collect::<Result<_>>()?;
    // The point factor: per keyframe with keypoints.
    let point_factors: Vec<Option<(Tensor, FactorBuffers)>> = keyframes
        .iter()
        .map(|kf| -> Result<_> {
            let Some(keypoints) = kf.keypoints.filter(|_| options.point_weight > 0.0) else { return Ok(None) };
            let params = PairParams::new(&kf.pose, &kf.pose, &kf.intrinsics, options.avg_depth, options.point_huber)?
                .with_weight(options.point_weight)?
                .at_level(options.level)
                .upload(ctx)?;
            Ok(Some((params, FactorBuffers::new(ctx, (keypoints.shape.numel() / 2) as u32, nc, rows_per_partial))))
        })
        .collect::<Result<_>>()?;
    // H, g and the cost of the whole window.
    let total = Tensor::empty(ctx, Shape::new(1, 1, 1, k * k + k + 1));
    let step = Tensor::empty(ctx, Shape::new(1, 1, 1, k + 1));
    let groups = |count: u32| [count.div_ceil(64), 1, 1];
    // Reduces a factor's buffers and adds the block at keyframes (i, j) (i == j: one code).
    // Adds a reduced block at keyframes (i, j) (i == j: one code) into the window's system.
    let add_block = |rec: &mut Recorder, f: &FactorBuffers, i: usize, j: usize, code: &Tensor| -> Result<()> {
        let (entry, count) = if i == j { ("add_block", nc * nc) } else { ("add_pair_block", 4 * nc * nc) };
        let add = accumulate_kernel(ctx, entry, k, nc, i as u32 * nc, j as u32 * nc, options.prior)?;
        rec.dispatch(&add, &[&total, &f.block, code], groups(count))
    };
    let reduce_and_add = |rec: &mut Recorder, f: &FactorBuffers, i: usize, j: usize, code: &Tensor| -> Result<()> {
        let unknowns = if i == j { nc } else { 2 * nc };
        record_normal_equations(ctx, rec, &f.rows, &f.res, &f.wts, unknowns, rows_per_partial, &f.block)?;
        add_block(rec, f, i, j, code)
    };

    // Levenberg-Marquardt step control (step_control.wgsl): the accepted system and codes, the
    // damped copy that is solved, and the state (summary) the caller may read.
    let len = k * k + k + 1;
    let accepted = Tensor::empty(ctx, Shape::new(1, 1, 1, len));
    let damped = Tensor::empty(ctx, Shape::new(1, 1, 1, len));
    let summary = Tensor::empty(ctx, Shape::new(1, 1, 1, SUMMARY_LEN));
    record_fill(ctx, rec, &summary, 0.0)?;
    // DSO's rule: per pair, each sample's energy at the accepted codes and at the current ones.
    let energies: Vec<(Tensor, Tensor)> =
        if options.keep_out_of_bounds_energy { pairs.iter().map(|_| energy_buffers(ctx, rec, psw * psh)).collect::<Result<_>>()? } else { Vec::new() };
    // Each keyframe's proximity at its current code, decoded once per system: the photometric,
    // brightness and geometric kernels read it instead of decoding it per pair and sample.
    let at_code: Vec<Tensor> = keyframes.iter().map(|kf| Tensor::empty(ctx, kf.prox0.shape)).collect();
    let decode_all = |rec: &mut Recorder| -> Result<()> {
        for (kf, p) in keyframes.iter().zip(&at_code) {
            record_decode_proximity(ctx, rec, kf.prox0, kf.jacobian, kf.code, p)?;
        }
        Ok(())
    };
    // Each photometric pair's brightness, fitted once in the first pass, at the codes given: held
    // for the level, so that every system's cost is the same function of the codes.
    let brightness: Vec<Tensor> =
        if options.photometric_brightness { pairs.iter().map(|_| Tensor::empty(ctx, Shape::new(1, 1, 1, 2))).collect() } else { Vec::new() };
    let code_acc: Vec<Tensor> = keyframes.iter().map(|_| Tensor::empty(ctx, Shape::new(1, nc, 1, 1))).collect();
    let control = |entry: &str| step_control_kernel(ctx, entry, k, nc, options.lambda, options.stop_tolerance);
    let (decide, keep_code, damp) = (control("decide")?, control("keep_code")?, control("damp")?);

    // Each pass builds the system at the current codes and decides on the last step; all but the
    // last pass then solve and step (so `iterations` steps, each checked). With a stop tolerance,
    // the passes after the first are gated: once decide sets the stop flag, the gate check closes
    // every dispatch that follows, and the codes stay the accepted ones. The first pass's dispatch
    // count (with the brightness fits, which later passes lack) bounds the gate's.
    let mut pass_dispatches = 0;
    for pass in 0..=options.iterations {
        if pass == 1 && options.stop_tolerance.is_some() {
            rec.open_gate(DispatchGate::new(ctx, pass_dispatches * options.iterations)?)?;
        }
        let pass_start = rec.dispatches();
        record_fill(ctx, rec, &total, 0.0)?;
        decode_all(rec)?;
        if pass == 0 {
            for ((p, params), out) in pairs.iter().zip(&photometric_params).zip(&brightness) {
                let (a, b) = (&keyframes[p.i], &keyframes[p.j]);
                record_brightness_fit(ctx, rec, a.image, b.image, &at_code[p.i], a.jacobian, a.code, true, params, options.photometric_step, out)?;
            }
        }
        for (i, group) in &photometric_groups {
            let a = &keyframes[*i];
            for (n, &p) in group.iter().enumerate() {
                let stage = MergeStage { first: n == 0, last: n + 1 == group.len() };
                let b = &keyframes[pairs[p].j];
                let (step, params) = (options.photometric_step, &photometric_params[p]);
                let energy = energies.get(p).map(|(e_lin, trial)| Energies { e_lin, trial, state: &summary });
                let bright = brightness.get(p);
                record_photometric_merged(
                    ctx,
                    rec,
                    a.image,
                    b.image,
                    &at_code[*i],
                    a.jacobian,
                    a.code,
                    true,
                    params,
                    step,
                    stage,
                    energy,
                    uncertainties[*i],
                    bright,
                    &photometric.outputs(),
                )?;
            }
            let f = &photometric;
            record_normal_equations_gram(ctx, rec, a.jacobian, &f.res, &f.wts, &f.rows, options.photometric_step, rows_per_partial, &f.block)?;
            add_block(rec, f, *i, *i, a.code)?;
        }
        if let Some((grid_step, params, energies, uncertainties, buffers)) = &geometric {
            for (n, (p, params)) in pairs.iter().zip(params).enumerate() {
                let (a, b) = (&keyframes[p.i], &keyframes[p.j]);
                let (p0_i, p0_j) = (&at_code[p.i], &at_code[p.j]);
                let inp = GeometricInputs { p0_i, jac_i: a.jacobian, code_i: a.code, p0_j, jac_j: b.jacobian, code_j: b.code, p0_at_code: true };
                let energy = energies.get(n).map(|(e_lin, trial)| Energies { e_lin, trial, state: &summary });
                record_geometric(ctx, rec, &inp, params, *grid_step, energy, uncertainties[n], &buffers.outputs())?;
                reduce_and_add(rec, buffers, p.i, p.j, a.code)?;
            }
        }
        for (p, r) in pairs.iter().zip(&reprojection) {
            let (Some(matches), Some((params, buffers))) = (p.matches, r) else { continue };
            let a = &keyframes[p.i];
            record_reprojection(ctx, rec, a.prox0, a.jacobian, a.code, matches, params, &buffers.outputs())?;
            reduce_and_add(rec, buffers, p.i, p.i, a.code)?;
        }
        for (i, (kf, f)) in keyframes.iter().zip(&point_factors).enumerate() {
            let (Some(keypoints), Some((params, buffers))) = (kf.keypoints, f) else { continue };
            record_points(ctx, rec, kf.jacobian, kf.code, keypoints, params, &buffers.outputs())?;
            reduce_and_add(rec, buffers, i, i, kf.code)?;
        }
        for (i, kf) in keyframes.iter().enumerate() {
            let prior = accumulate_kernel(ctx, "add_prior", k, nc, i as u32 * nc, i as u32 * nc, options.prior)?;
            rec.dispatch(&prior, &[&total, &step, kf.code], groups(nc))?;
        }
        let first = keyframes[0].code;
        rec.dispatch(&decide, &[&total, &accepted, &summary, first, &code_acc[0], &damped], [1, 1, 1])?;
        for (kf, acc) in keyframes.iter().zip(&code_acc) {
            rec.dispatch(&keep_code, &[&total, &accepted, &summary, kf.code, acc, &damped], groups(nc))?;
        }
        if pass >= 1 && options.stop_tolerance.is_some() {
            record_gate_check(ctx, rec, &summary, SUMMARY_STOPPED)?;
        }
        if pass == options.iterations {
            break;
        }
        rec.dispatch(&damp, &[&total, &accepted, &summary, first, &code_acc[0], &damped], groups(len))?;
        record_damped_solve(ctx, rec, &damped, k, 0.0, options.mu, &step)?;
        for (i, kf) in keyframes.iter().enumerate() {
            let apply = accumulate_kernel(ctx, "apply_step", k, nc, i as u32 * nc, i as u32 * nc, options.prior)?;
            rec.dispatch(&apply, &[&total, &step, kf.code], groups(nc))?;
        }
        if pass == 0 {
            pass_dispatches = (rec.dispatches() - pass_start) as u32;
        }
    }
    rec.close_gate()?;
    Ok(summary)
}
