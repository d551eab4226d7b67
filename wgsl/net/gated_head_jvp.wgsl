// The JVP of a gated 1x1 head over a bilinear x2 upsampling, in one pass:
//   out[n, 0, y, x] = sum_c WEIGHT[c] * gate[0, c, y, x] * up(u)[n, c, y, x]
// with `up` PyTorch's bilinear x2 (align_corners=False; bilinear2x.wgsl) and `u` the
// low-resolution tangents after the head's inner 1x1 conv (a 1x1 conv commutes with the
// upsampling, so it runs on 4x fewer pixels). It replaces the upsampling, the conv, the gating and
// the head conv of N full-resolution tangents, and writes only the Jacobian.
// Host-prepended constants: N, C, H, W (of u; the output is 2H x 2W), G_COFF, G_CSTRIDE (the gate
// as a channel view), and bilinear2x.wgsl. dispatch (ceil(2W / 64), 2H, N).

@group(0) @binding(0) var<storage, read> u: array<f32>;
@group(0) @binding(1) var<storage, read> gate: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read_write> outp: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x = gid.x;
    let y = gid.y;
    let n = gid.z;
    if (x >= 2u * W || y >= 2u * H) {
        return;
    }
    let t = bilinear2x_taps(x, y);
    let plane = H * W;
    let out_plane = 4u * plane;
    let pixel = y * 2u * W + x;
    var acc = 0.0;
    for (var c = 0u; c < C; c++) {
        let ib = (n * C + c) * plane;
        let top = mix(u[ib + t.y0 * W + t.x0], u[ib + t.y0 * W + t.x1], t.fx);
        let bot = mix(u[ib + t.y1 * W + t.x0], u[ib + t.y1 * W + t.x1], t.fx);
        let g = gate[(G_COFF + c) * out_plane + pixel];
        acc = fma(weight[c] * g, mix(top, bot, t.fy), acc);
    }
    outp[n * out_plane + pixel] = acc;
}
