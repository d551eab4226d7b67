//! The classical baselines of `codemapping eval` (the fills of [`crate::keyframe::fill`]): the points
//! alone (`sparse`), nearest-neighbour fill, and piecewise-linear fill in depth or in inverse depth.

pub(crate) use crate::keyframe::fill::usable;
pub use crate::keyframe::fill::{linear_fill, nearest_fill, sparse_map, SparsePoint};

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
}

impl Baseline {
    /// All of them.
    pub const ALL: [Baseline; 4] = [
        Baseline::Sparse,
        Baseline::Nearest,
        Baseline::LinearDepth,
        Baseline::LinearInverseDepth,
    ];

    /// The report name.
    pub fn name(&self) -> &'static str {
        match self {
            Baseline::Sparse => "sparse",
            Baseline::Nearest => "nearest",
            Baseline::LinearDepth => "linear_depth",
            Baseline::LinearInverseDepth => "linear_inverse_depth",
        }
    }

    /// The dense (or, for `Sparse`, sparse) prediction at `width` x `height`.
    pub fn predict(&self, points: &[SparsePoint], width: u32, height: u32) -> Vec<f32> {
        match self {
            Baseline::Sparse => sparse_map(points, width, height),
            Baseline::Nearest => nearest_fill(points, width, height),
            Baseline::LinearDepth => linear_fill(points, width, height, false),
            Baseline::LinearInverseDepth => linear_fill(points, width, height, true),
        }
    }
}

/// The method reported as `interp`: the best classical one on TUM fr1/rpy (see [`crate::eval`]).
pub const INTERP_BASELINE: Baseline = Baseline::LinearInverseDepth;

