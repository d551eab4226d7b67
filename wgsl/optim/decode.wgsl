// Depth at a code (the decoder is affine in it): p = p0 + sum_k J_k c_k, d = a / p - a, and 0 where
// p is outside (0, 1] (as proximity.wgsl's ToDepth). The code's depth without a second forward pass.
// PROXIMITY: writes p itself instead (what the window's factor kernels read, decoded once per system).
// Host-prepended constants: H, W, NC (code size), AVG_DEPTH (f32), PROXIMITY (bool), and decode_sum.wgsl.
// Layouts: p0_i [H, W]; jac_i [NC, H, W]; code_i [NC]; depth [H, W]. dispatch (ceil(H W / 256), 1, 1)
// folded into 2-D as fill.wgsl does.

@group(0) @binding(0) var<storage, read> p0_i: array<f32>;
@group(0) @binding(1) var<storage, read> jac_i: array<f32>;
@group(0) @binding(2) var<storage, read> code_i: array<f32>;
@group(0) @binding(3) var<storage, read_write> depth: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 256u + gid.x;
    if (i >= H * W) {
        return;
    }
    let p = prox_i(i);
    if (PROXIMITY) {
        depth[i] = p;
        return;
    }
    var d = 0.0;
    if (p > 0.0 && p <= 1.0) {
        d = AVG_DEPTH / p - AVG_DEPTH;
    }
    depth[i] = d;
}
