// A level's gated 1x1 head in one pass (v2's decoder heads):
//   lin  = W_lin x + b_lin              (LIN_1X1 == 1: a 1x1 conv of x, CX channels; else x is lin)
//   gate = sigmoid(W_gate y + b_gate)   (y: CY channels)
//   h    = lin * gate                   (C channels, C a multiple of 4)
//   prox = w_h . h + w_base . base + b  (base: K channels; one output channel)
//   side = w_side . y + b_side          (SIDE == 1: a second 1x1 head over y, v2's log b)
// It replaces the gate's conv, the product, the copy into the head's concat and the head's conv
// (and, with LIN_1X1, the inner conv), and their passes over the level's pixels. It writes the
// gate (the Jacobian reads it), h when WRITE_H == 1 (another node reads it) and prox.
// One invocation per V of pixels (`alias V`: vec4<f32>, 4 pixels, when HW % 4 == 0, else f32),
// since lavapipe loads storage buffers lane by lane: each channel's value at the invocation's
// pixels is one load. Accumulators are named per channel, and the channel loops are unrolled by
// the host (///LIN, ///GATE, ///STORE, ///BASE). The weights are one uniform array (uniform loads
// at a uniform address are one load and a broadcast) of NV vec4s holding, in order: W_lin (C x CX,
// row-major) and b_lin (C), with LIN_1X1; W_gate (C x CY) and b_gate (C); w_side (CY) and b_side,
// with SIDE; w_h (C), w_base (K), b.
// Batch 1; every tensor may be a channel view. Host-prepended: `alias V`, HWV (= HW in units of
// V), C, CX, CY, K, NV, LIN_1X1, WRITE_H, SIDE, and each view's first channel X_COFF, Y_COFF,
// BASE_COFF, GATE_COFF, H_COFF, PROX_COFF, SIDE_COFF. dispatch (ceil(HWV / 64), 1, 1).

@group(0) @binding(0) var<storage, read> x: array<V>;
@group(0) @binding(1) var<storage, read> y: array<V>;
// read_write though only read: base may share a buffer with h (the head's concat), which wgpu
// allows only when both bindings are writable.
@group(0) @binding(2) var<storage, read_write> base: array<V>;
@group(0) @binding(3) var<uniform> wv: array<vec4<f32>, NV>;
@group(0) @binding(4) var<storage, read_write> gate_out: array<V>;
@group(0) @binding(5) var<storage, read_write> h_out: array<V>;
@group(0) @binding(6) var<storage, read_write> prox_out: array<V>;
@group(0) @binding(7) var<storage, read_write> side_out: array<V>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let p = gid.x;
    if (p >= HWV) {
        return;
    }
///LIN
///GATE
///STORE
///BASE
    prox_out[PROX_COFF * HWV + p] = prox;
}
