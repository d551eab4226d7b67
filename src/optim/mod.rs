//! Multi-view code optimisation (DESIGN.md, "Multi-view optimisation"). So far: the deterministic
//! normal-equation reduction and the damped Cholesky solve, on the GPU. Window selection, the
//! photometric / reprojection / geometric factors and the Gauss-Newton loop come next (issue
//! [optimisation]).

pub mod gauss_newton;
pub mod geometric;
pub mod normal_equations;
pub mod photometric;
pub mod reprojection;
