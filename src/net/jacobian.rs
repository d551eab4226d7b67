//! One level's Jacobian `J = dp/dc` of a prediction: dense, or deferred where the level ends in a
//! gated head and nothing needs `J` itself. v2's level 0 is such a level: its JVP (the 32 tangents
//! upsampled and gated at full resolution) is about half of the Jacobian's time, and a window that
//! does not iterate at level 0 only ever needs `J c` there, to decode the refined code. A deferred
//! level keeps the head's low-resolution tangents `U` and folded gate `G` (`J = jvp(U, G)`,
//! [`record_gated_head_jvp`]); since the JVP is linear in `U`, `J c = jvp(sum_k c_k U_k, G)` is a
//! 1-tangent JVP.

use crate::gpu::common::record_fill;
use crate::gpu::{GpuContext, Recorder, Shape, Tensor};
use crate::optim::decode::record_decode_proximity;
use crate::{Error, Result};

use super::layers::{record_flip_average, record_gated_head_jvp};

/// `J = dp/dc` at one level, `[code_size, 1, H, W]` (one planar image per code dimension).
pub enum Jacobian {
    Dense(Tensor),
    Deferred(DeferredJacobian),
}

/// A gated head's JVP, not run: `J = sum_c weight_c gate_c up(tangents_c)`.
#[derive(Clone)]
pub struct GatedHeadFactors {
    /// `U`, `[code_size, C, H/2, W/2]`, contiguous.
    pub tangents: Tensor,
    /// `G`, `[1, C, H, W]`.
    pub gate: Tensor,
    /// `[C]`.
    pub weight: Tensor,
}

/// A level's Jacobian as its gated head's factors: one, or with the flip average two (the plain
/// prediction's, then the mirrored one's, in mirrored coordinates: `J = (J_a + flip(J_b)) / 2`).
pub struct DeferredJacobian {
    parts: Vec<GatedHeadFactors>,
    shape: Shape,
    /// `[1]` = 1: the code of `J c` seen as a 1-dimensional Jacobian.
    unit: Tensor,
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

    /// Records the dense `J` (a dense level: itself, no work); a deferred level's expansion is
    /// bit for bit what the dense prediction computes.
    pub fn record_dense(&self, ctx: &GpuContext, rec: &mut Recorder) -> Result<Tensor> {
        let d = match self {
            Jacobian::Dense(t) => return Ok(t.clone()),
            Jacobian::Deferred(d) => d,
        };
        let parts = d
            .parts
            .iter()
            .map(|p| {
                let out = Tensor::empty(ctx, d.shape);
                record_gated_head_jvp(ctx, rec, &p.tangents, &p.gate, &p.weight, &out)?;
                Ok(out)
            })
            .collect::<Result<Vec<Tensor>>>()?;
        d.record_average(ctx, rec, parts)
    }

    /// Records `J c` for a `[1, code_size]` code: `[1, 1, H, W]` with the code's product, and the
    /// `[1]` code that decodes it (`p0 + (J c) 1`), so that callers decode a deferred level with
    /// the dense levels' kernel. `None` for a dense level (decode it with `J` and `code`).
    pub fn record_code_product(&self, ctx: &GpuContext, rec: &mut Recorder, code: &Tensor) -> Result<Option<(Tensor, Tensor)>> {
        let Jacobian::Deferred(d) = self else { return Ok(None) };
        if code.shape.numel() != d.shape.n as usize {
            return Err(Error::invalid("code", format!("{} values for a Jacobian of {} code dimensions", code.shape.numel(), d.shape.n)));
        }
        let parts = d
            .parts
            .iter()
            .map(|p| {
                // sum_k c_k U_k, with the planes of U's channels seen as one tall image.
                let s = p.tangents.shape;
                let tall = Shape::new(1, 1, s.c * s.h, s.w);
                let zeros = Tensor::empty(ctx, tall);
                record_fill(ctx, rec, &zeros, 0.0)?;
                let combined = Tensor::empty(ctx, tall);
                record_decode_proximity(ctx, rec, &zeros, &p.tangents.reshaped(Shape::new(s.n, 1, s.c * s.h, s.w))?, code, &combined)?;
                let out = Tensor::empty(ctx, Shape { n: 1, ..d.shape });
                record_gated_head_jvp(ctx, rec, &combined.reshaped(Shape::new(1, s.c, s.h, s.w))?, &p.gate, &p.weight, &out)?;
                Ok(out)
            })
            .collect::<Result<Vec<Tensor>>>()?;
        Ok(Some((d.record_average(ctx, rec, parts)?, d.unit.clone())))
    }
}

impl DeferredJacobian {
    /// One gated head's factors; `unit` a `[1]` tensor holding 1.
    pub fn new(factors: GatedHeadFactors, unit: Tensor) -> Result<DeferredJacobian> {
        let (u, g) = (factors.tangents.shape, factors.gate.shape);
        if !factors.tangents.is_contiguous() || g != Shape::new(1, u.c, 2 * u.h, 2 * u.w) || unit.shape.numel() != 1 {
            return Err(Error::invalid(
                "deferred Jacobian",
                format!("tangents {u}, gate {g}, unit {}: expected [N, C, H, W] contiguous, [1, C, 2H, 2W], [1]", unit.shape),
            ));
        }
        Ok(DeferredJacobian { shape: Shape::new(u.n, 1, g.h, g.w), parts: vec![factors], unit })
    }

    /// The flip average of `self` (the plain prediction's) and `mirrored`.
    pub fn flip_average(self, mirrored: DeferredJacobian) -> Result<DeferredJacobian> {
        if self.parts.len() != 1 || mirrored.parts.len() != 1 || self.shape != mirrored.shape {
            return Err(Error::invalid("deferred Jacobian", "the flip average takes two single-prediction Jacobians of one shape"));
        }
        Ok(DeferredJacobian { parts: [self.parts, mirrored.parts].concat(), ..self })
    }

    /// The parts' JVPs combined as the prediction combines them.
    fn record_average(&self, ctx: &GpuContext, rec: &mut Recorder, mut parts: Vec<Tensor>) -> Result<Tensor> {
        if parts.len() == 1 {
            return Ok(parts.remove(0));
        }
        let out = Tensor::empty(ctx, parts[0].shape);
        record_flip_average(ctx, rec, &parts[0], &parts[1], &out)?;
        Ok(out)
    }
}
