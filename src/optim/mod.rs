//! Multi-view code optimisation (DESIGN.md, "Multi-view optimisation"): the photometric,
//! reprojection and sparse-geometric factors between window keyframes, the point factor at each
//! keyframe's SLAM keypoints, the photometric factor's affine brightness per pair, the
//! deterministic normal-equation reduction, the damped Cholesky solve and the Gauss-Newton loop
//! with its step control, all on the GPU; `window` builds a keyframe's GPU data once and refines
//! a window.

pub mod brightness;
pub mod decode;
pub mod gauss_newton;
pub mod geometric;
pub mod normal_equations;
pub mod photometric;
pub mod points;
pub mod reprojection;
pub mod warp;
pub mod window;

use crate::gpu::{GpuContext, Shape, Tensor};
use crate::{Error, Result};

/// A factor kernel's outputs, one entry per residual in a fixed order: the Jacobian rows
/// (`[residuals, unknowns]`), the residuals and their weights (robust x factor weight; 0 marks an
/// invalid residual, whose row is zero too). They feed `normal_equations` directly.
pub struct FactorOutputs<'a> {
    pub rows: &'a Tensor,
    pub res: &'a Tensor,
    pub wts: &'a Tensor,
}

impl FactorOutputs<'_> {
    /// Shape checks of the outputs for `residuals` rows of `unknowns` values, as used by
    /// [`check_factor_shapes`].
    pub(crate) fn shape_checks(&self, residuals: usize, unknowns: usize) -> [(&'static str, bool); 3] {
        [
            ("rows", self.rows.shape.numel() == residuals * unknowns),
            ("residuals", self.res.shape.numel() == residuals),
            ("weights", self.wts.shape.numel() == residuals),
        ]
    }
}

/// The buffers of DSO's rule for one pair of a factor (`photometric::record_photometric_merged`,
/// `geometric::record_geometric`): `e_lin` and `trial`, one value per sample (`e_lin` zero before
/// the first system), and the step-control state, whose value 2 says whether the last step was
/// kept and value 3 counts the level's systems.
#[derive(Clone, Copy)]
pub struct Energies<'a> {
    pub e_lin: &'a Tensor,
    pub trial: &'a Tensor,
    pub state: &'a Tensor,
}

impl Energies<'_> {
    /// The error naming `factor` when the buffers do not hold one value per sample of `samples`.
    pub(crate) fn check(&self, factor: &str, samples: usize) -> Result<()> {
        let (lin, trial, state) = (self.e_lin.shape.numel(), self.trial.shape.numel(), self.state.shape.numel());
        if lin != samples || trial != samples || state < 4 {
            return Err(Error::invalid(format!("{factor} factor energies"), format!("{lin} and {trial} values for {samples} samples, a state of {state}")));
        }
        Ok(())
    }
}

/// What a factor kernel binds for DSO's rule (`energy.wgsl`): the rule's buffers, or, with the rule
/// off, one-value stand-ins that the kernel does not read.
pub(crate) enum EnergyBindings<'a> {
    Rule(Energies<'a>),
    Off([Tensor; 3]),
}

impl<'a> EnergyBindings<'a> {
    /// The bindings of `energy` for `factor`'s `samples`, checked (see [`Energies::check`]).
    pub(crate) fn new(ctx: &GpuContext, factor: &str, samples: usize, energy: Option<Energies<'a>>) -> Result<EnergyBindings<'a>> {
        match energy {
            Some(e) => {
                e.check(factor, samples)?;
                Ok(EnergyBindings::Rule(e))
            }
            None => Ok(EnergyBindings::Off([0, 1, 2].map(|_| Tensor::empty(ctx, Shape::new(1, 1, 1, 1))))),
        }
    }

    /// `[e_lin, trial, state]`, in the kernels' binding order.
    pub(crate) fn tensors(&self) -> [&Tensor; 3] {
        match self {
            EnergyBindings::Rule(e) => [e.e_lin, e.trial, e.state],
            EnergyBindings::Off(t) => [&t[0], &t[1], &t[2]],
        }
    }
}

/// The energy rule's state for one pair in the factors' references (`photometric_merged_ref`,
/// `geometric_kept_ref`).
#[derive(Clone, Copy, Debug)]
pub enum EnergyRef<'a> {
    /// The rule is off.
    Off,
    /// The level's first system: the set is the samples valid now.
    FirstSystem,
    /// The accepted energies the kernel uses (-1 outside the level's set).
    Accepted(&'a [f32]),
}

impl EnergyRef<'_> {
    /// Whether sample `s` is in the level's set: every sample with the rule off, those valid now
    /// at the first system, those with an accepted energy >= 0 after it.
    pub fn in_set(&self, s: usize, valid_now: bool) -> bool {
        match self {
            EnergyRef::Off => true,
            EnergyRef::FirstSystem => valid_now,
            EnergyRef::Accepted(lin) => lin[s] >= 0.0,
        }
    }
}

/// An uncertainty term's inputs of factor `factor`: each named log-b map holds one value per pixel
/// of the `w x h` level, and the noise `sigma` is finite and > 0.
pub(crate) fn check_uncertainty(factor: &str, log_b: &[(&str, &Tensor)], sigma: f32, h: u32, w: u32) -> Result<()> {
    if let Some((name, t)) = log_b.iter().find(|(_, t)| t.shape.numel() != (h * w) as usize) {
        return Err(Error::invalid(format!("{factor} factor uncertainty"), format!("{name} has shape {}, expected [1, 1, {h}, {w}] like the level", t.shape)));
    }
    if !(sigma.is_finite() && sigma > 0.0) {
        return Err(Error::invalid(format!("{factor} uncertainty sigma"), format!("{sigma} must be finite and > 0")));
    }
    Ok(())
}

/// The error for the first failed `(input, ok)` check of factor `factor`, naming the input and the
/// sizes it should match (`expected`).
pub(crate) fn check_factor_shapes(factor: &str, expected: &str, checks: &[(&str, bool)]) -> Result<()> {
    match checks.iter().find(|(_, ok)| !ok) {
        Some((what, _)) => Err(Error::invalid(format!("{factor} factor {what}"), format!("does not match {expected}"))),
        None => Ok(()),
    }
}
