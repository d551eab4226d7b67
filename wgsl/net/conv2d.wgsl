// 2-D convolution (kernel KxK, stride S, zero padding K/2) with fused bias and activation.
// Template: src/net/layers/conv2d.rs prepends the shape constants and expands the ///-markers into
// unrolled code with named variables (lavapipe runs array-held accumulators ~30x slower).
//
// Layout: NCHW f32. The input is channels [IN_COFF, IN_COFF + CIN) of a buffer holding IN_CSTRIDE
// channels per batch item; the output likewise (OUT_COFF, OUT_CSTRIDE): concatenation is free.
// Weights are packed on the host as vec4 over 4 consecutive output channels:
//   wts[(g * CIN + ci) * KK + tap] = w[4g .. 4g+3][ci][tap]   (zero beyond COUT)
// Each invocation computes PX pixels along x, ROWS rows and 4 output channels; 8x8 workgroups;
// dispatch (ceil(WO / (8 PX)), ceil(HO / (8 ROWS)), N * GROUPS).

///INPUT_DECL
@group(0) @binding(1) var<storage, read> wts: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> bias: array<vec4<f32>>;
///OUTPUT_DECL

///STAGING_DECL

fn activate(v: vec4<f32>) -> vec4<f32> {
///ACTIVATION
}

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let g = wg.z % GROUPS;
    let n = wg.z / GROUPS;
    let wbase = g * CIN * KK;
///STAGING_LOAD
    let x0 = (wg.x * 8u + lid.x) * PX;
    let y0 = (wg.y * 8u + lid.y) * ROWS;
    if (x0 >= WO || y0 >= HO) {
        return;
    }
    // Input rows and columns this tile touches: clamped indices and validity, outside the channel loop.
///GEOMETRY
///ACCUMULATORS
    let in_batch = (n * IN_CSTRIDE + IN_COFF) * H * W;
    for (var ci = 0u; ci < CIN; ci++) {
///CHANNEL_BASE
///BODY
    }
    let bv = bias[g];
    let out_batch = (n * OUT_CSTRIDE + OUT_COFF + g * 4u) * HO * WO;
///STORE
}
