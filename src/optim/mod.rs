//! Multi-view code optimisation (DESIGN.md, "Multi-view optimisation"). So far: the deterministic
//! normal-equation reduction and the damped Cholesky solve, on the GPU. Window selection, the
//! photometric / reprojection / geometric factors and the Gauss-Newton loop come next (issue
//! [optimisation]).

pub mod gauss_newton;
pub mod geometric;
pub mod normal_equations;
pub mod photometric;
pub mod reprojection;
pub mod warp;
pub mod window;

use crate::gpu::Tensor;

/// A factor kernel's outputs, one entry per residual in a fixed order: the Jacobian rows
/// (`[residuals, unknowns]`), the residuals and their weights (robust x factor weight; 0 marks an
/// invalid residual, whose row is zero too). They feed `normal_equations` directly.
pub struct FactorOutputs<'a> {
    pub rows: &'a Tensor,
    pub res: &'a Tensor,
    pub wts: &'a Tensor,
}
