// 2-D convolution (kernel KxK, stride S, zero padding K/2) with fused bias and activation.
// Template: src/net/layers/conv2d.rs prepends the shape constants and expands the ///-markers into
// unrolled code with named variables (lavapipe runs array-held accumulators ~30x slower).
//
// Layout: NCHW f32. The input is channels [IN_COFF, IN_COFF + CIN) of a buffer holding IN_CSTRIDE
// channels per batch item; the output likewise (OUT_COFF, OUT_CSTRIDE): concatenation is free.
// Each invocation computes PX pixels along x, ROWS rows and 4 NV output channels (NV vec4
// accumulators per pixel); 8x8 workgroups; one dispatch covers GROUPS channel groups (a chunk):
// dispatch (ceil(WO / (8 PX)), ceil(HO / (8 ROWS)), N * GROUPS), first group G0.
// Weights and bias are uniform buffers: every invocation of a workgroup reads the same weight, and
// lavapipe turns a uniform-buffer load at a workgroup-uniform offset into one load + broadcast
// (storage and workgroup-memory loads go lane by lane). Weights packed on the host per group g:
//   wts[g_local * GSTRIDE + (ci * KK + tap) * NV + v] = w[4 NV g + 4v .. +3][ci][tap]  (0 beyond COUT)
//   bias[g * NV + v] = b[4 NV g + 4v .. +3]
//
// With UP_CIN > 0 (3x3, stride 1) the first UP_CIN input channels are the nearest x2 upsampling of
// a low-resolution source `up` (UH x UW, a channel view UP_COFF/UP_CSTRIDE), read at its own
// resolution: each output pixel's 3x3 window covers 2x2 source pixels, so the conv over them is a
// 2x2 conv whose weights depend on the pixel's parity (PX and ROWS are even, so a tile's parities
// are fixed). Weights per group: the other channels' 3x3 taps at ((ci - CI_BEGIN) * KK + tap) * NV,
// then from UP_WBASE the upsampled channels' (ci * 16 + parity * 4 + tap) * NV, each tap the sum of
// the 3x3 weights that fall on one source pixel. The upsampled tensor is never written.
//
// With a bilinear input (3x3, stride 1, PX a multiple of 8) `inp` holds the low-resolution source
// [N, CIN, H/2, W/2] of a bilinear x2 upsampling (PyTorch's, align_corners=False; SW4 vec4s per
// source row), and each tile interpolates the fine rows and columns it needs as it loads them
// (src/net/layers/conv2d.rs, bilinear_input_code): the upsampled tensor is never written.
//
// Gated (JVPs of `head(conv(x) * gate)`): each output is multiplied by the gate `gt` (the same
// for every batch item; channels from G_COFF of a [1, C, HO, WO] buffer) before it is stored, and
// with a head the sum over channels c of hw[c] * output_c goes to `hout` [N, 1, HO, WO] (all
// output channels in one group then), so neither the product nor the head is a pass of its own.

///INPUT_DECL
@group(0) @binding(1) var<uniform> wts: array<vec4<f32>, WLEN>;
@group(0) @binding(2) var<uniform> bias: array<vec4<f32>, BLEN>;
///OUTPUT_DECL
///UP_DECL
///GATE_DECL

fn activate(v: vec4<f32>) -> vec4<f32> {
///ACTIVATION
}

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let gl = wg.z % GROUPS;
    let g = G0 + gl;
    let n = wg.z / GROUPS;
    let wbase = gl * GSTRIDE;
    let x0 = (wg.x * 8u + lid.x) * PX;
    let y0 = (wg.y * 8u + lid.y) * ROWS;
    if (x0 >= WO || y0 >= HO) {
        return;
    }
    // Input rows and columns this tile touches: clamped indices and validity, outside the channel loop.
///GEOMETRY
///ACCUMULATORS
    let in_batch = (n * IN_CSTRIDE + IN_COFF) * H * W;
    // CIN as the compiler cannot see it (a binding is never empty), so that it keeps the loop: fully
    // unrolled over the channels, the tile's body took lavapipe's LLVM twice as long to compile
    // (a minute for the largest conv, once per machine and driver).
    let cin_end = select(CIN, 0u, arrayLength(&inp) == 0u);
    for (var ci = CI_BEGIN; ci < cin_end; ci++) {
///CHANNEL_BASE
///BODY
    }
///UP_LOOP
    let out_batch = (n * OUT_CSTRIDE + OUT_COFF + g * 4u * NV) * HO * WO;
///STORE
}
