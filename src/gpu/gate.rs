//! Dispatch gates (`wgsl/common/gate.wgsl`): a loop recorded in full that stops on the GPU.
//!
//! While a gate is open on a [`Recorder`], its dispatches are indirect: each reads its workgroup
//! counts from a slot of the gate's buffer. [`record_gate_check`] dispatches a kernel that keeps
//! the slots at their nominal counts while a flag in a state buffer is 0, and zeroes them once it
//! is set, so that every gated dispatch after it runs no workgroup. The Gauss-Newton uses this to
//! stop the iterations that no longer lower the cost, with nothing read back.

use crate::{Error, Result};

use super::common::flat_workgroups;
use super::{Constants, GpuContext, Recorder, Shape, Tensor};

const GATE_SRC: &str = include_str!("../../wgsl/common/gate.wgsl");

/// The slots of one gate: `capacity` dispatches, in the order they are recorded.
pub struct DispatchGate {
    /// `[active: capacity x 3 | nominal: capacity x 3]` u32 workgroup counts.
    pub(crate) slots: Tensor,
    pub(crate) capacity: u32,
    /// Nominal counts of the dispatches recorded so far.
    pub(crate) nominal: Vec<[u32; 3]>,
}

impl DispatchGate {
    /// A gate for at most `capacity` dispatches (dispatches beyond it are recorded ungated).
    pub fn new(ctx: &GpuContext, capacity: u32) -> Result<DispatchGate> {
        if capacity == 0 {
            return Err(Error::invalid("dispatch gate", "capacity must be at least 1 dispatch"));
        }
        let words = 2 * 3 * capacity;
        Ok(DispatchGate { slots: Tensor::fresh(ctx, Shape::new(1, 1, 1, words)), capacity, nominal: Vec::new() })
    }

    /// The bytes the gate's buffer starts from: every slot active at its nominal counts (unused
    /// slots zero), in both halves.
    pub(crate) fn initial_words(&self) -> Vec<u32> {
        let mut half: Vec<u32> = self.nominal.iter().flatten().copied().collect();
        half.resize(3 * self.capacity as usize, 0);
        let mut words = half.clone();
        words.extend_from_slice(&half);
        words
    }
}

/// Records the gate check on `rec`'s open gate: from here on its gated dispatches run while
/// `state[flag]` is 0 and run no workgroup once it is not. The check itself is not gated.
pub fn record_gate_check(ctx: &GpuContext, rec: &mut Recorder, state: &Tensor, flag: u32) -> Result<()> {
    if flag as usize >= state.shape.numel() {
        return Err(Error::invalid("dispatch gate flag", format!("index {flag} in a state of {} values", state.shape.numel())));
    }
    let Some(slots) = rec.gate_slots() else {
        return Err(Error::invalid("dispatch gate", "no gate is open on this recorder"));
    };
    let words = (slots.shape.numel() / 2) as u32;
    let constants = Constants { values: &[("WORDS", words), ("FLAG", flag)], typed: &[] };
    let kernel = ctx.specialised_kernel("gate", "main", constants, || GATE_SRC.to_string())?;
    rec.dispatch_ungated(&kernel, &[state, &slots], flat_workgroups(words))
}

/// Plain-Rust reference of the gate check: the active half after it, from the nominal half.
pub fn gate_check_ref(nominal: &[u32], flag: f32) -> Vec<u32> {
    nominal.iter().map(|&n| if flag != 0.0 { 0 } else { n }).collect()
}
