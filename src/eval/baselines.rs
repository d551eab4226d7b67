//! The classical baselines of `codemapping eval` (the fills of [`crate::keyframe::fill`]): the points
//! alone (`sparse`), nearest-neighbour fill, piecewise-linear fill in depth or in inverse depth, and
//! the edge-aware fill in inverse depth, guided by the gray image.

pub(crate) use crate::keyframe::fill::usable;
pub use crate::keyframe::fill::{edge_aware_fill, linear_fill, nearest_fill, sparse_map, SparsePoint};
use crate::Result;

/// The classical methods.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Baseline {
    /// Depth at the points' pixels only.
    Sparse,
    /// Each pixel takes the nearest point's depth.
    Nearest,
    /// Barycentric interpolation of depth in the Delaunay triangles; nearest outside the hull.
    LinearDepth,
    /// Barycentric interpolation of inverse depth (exact on planes); nearest outside the hull.
    LinearInverseDepth,
    /// [`LinearInverseDepth`](Baseline::LinearInverseDepth), but in triangles that span a depth
    /// jump each pixel takes the depth of the vertices it reaches without crossing an image edge.
    EdgeAware,
}

impl Baseline {
    /// All of them.
    pub const ALL: [Baseline; 5] = [Baseline::Sparse, Baseline::Nearest, Baseline::LinearDepth, Baseline::LinearInverseDepth, Baseline::EdgeAware];

    /// The report name.
    pub fn name(&self) -> &'static str {
        match self {
            Baseline::Sparse => "sparse",
            Baseline::Nearest => "nearest",
            Baseline::LinearDepth => "linear_depth",
            Baseline::LinearInverseDepth => "linear_inverse_depth",
            Baseline::EdgeAware => "edge_aware",
        }
    }

    /// The dense (or, for `Sparse`, sparse) prediction at `width` x `height`; `gray` (the same
    /// size, in [0, 1]) guides the edge-aware fill.
    pub fn predict(&self, points: &[SparsePoint], gray: &[f32], width: u32, height: u32) -> Result<Vec<f32>> {
        Ok(match self {
            Baseline::Sparse => sparse_map(points, width, height),
            Baseline::Nearest => nearest_fill(points, width, height),
            Baseline::LinearDepth => linear_fill(points, width, height, false),
            Baseline::LinearInverseDepth => linear_fill(points, width, height, true),
            Baseline::EdgeAware => edge_aware_fill(points, gray, width, height)?,
        })
    }
}

/// The method reported as `interp`: the best classical one on TUM fr1/rpy (see [`crate::eval`]).
pub const INTERP_BASELINE: Baseline = Baseline::LinearInverseDepth;
