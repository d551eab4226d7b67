//! One level's Jacobian `J = dp/dc` of a prediction: dense, or deferred where nothing needs `J`
//! itself. v2's level 0 is such a level when the window does not iterate there: its JVP (the 32
//! tangents upsampled and gated at full resolution) is about half of the Jacobian's time, and the
//! window only ever needs `J c` there, to decode the refined code. A deferred level keeps what the
//! tangents read from the forward (the gates, about 2 MB for v2, where the dense `J` is 6 MB), and
//! `J c` is the network's JVP along the one direction `c` ([`crate::net::Network::record_code_product`]).

use crate::gpu::{Shape, Tensor};

/// `J = dp/dc` at one level, `[code_size, 1, H, W]` (one planar image per code dimension).
pub enum Jacobian {
    Dense(Tensor),
    Deferred(DeferredJacobian),
}

/// What a keyframe's varying tangents read from its forward pass, by node: the gate or factor of
/// each product, the gate of each gated conv, a code basis, and each gated head's folded gate.
#[derive(Clone)]
pub struct TangentGates {
    pub(crate) values: Vec<Option<Tensor>>,
    pub(crate) folded: Vec<Option<Tensor>>,
}

/// A level's Jacobian, not formed: the level's output node and the gates of one prediction, or
/// with the flip average of two (the plain one's, then the mirror image's, whose `J` is mirrored
/// back: `J = (J_a + flip(J_b)) / 2`). Only the network that made it can use it.
pub struct DeferredJacobian {
    pub(crate) node: usize,
    pub(crate) parts: Vec<TangentGates>,
    pub(crate) shape: Shape,
}

impl Jacobian {
    /// `[code_size, 1, H, W]`.
    pub fn shape(&self) -> Shape {
        match self {
            Jacobian::Dense(t) => t.shape,
            Jacobian::Deferred(d) => d.shape,
        }
    }

    /// The dense tensor, unless the level is deferred.
    pub fn dense(&self) -> Option<&Tensor> {
        match self {
            Jacobian::Dense(t) => Some(t),
            Jacobian::Deferred(_) => None,
        }
    }

    pub fn is_deferred(&self) -> bool {
        matches!(self, Jacobian::Deferred(_))
    }
}
