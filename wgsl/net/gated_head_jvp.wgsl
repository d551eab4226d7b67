// The JVP of a gated 1x1 head over a bilinear x2 upsampling, in one pass:
//   out[n, 0, y, x] = sum_c WEIGHT[c] * gate[0, c, y, x] * up(u)[n, c, y, x]
// with `up` PyTorch's bilinear x2 (align_corners=False, as bilinear2x.wgsl) and `u` the
// low-resolution tangents (src/net/network.rs folds the head's weights and its inner 1x1 conv into
// the gate). It replaces the upsampling, the conv, the gating and the head conv of N
// full-resolution tangents, and writes only the Jacobian. Widths that are whole vec4s take
// gated_head_jvp_rows4.wgsl.
//
// Each invocation computes the 2x2 output block over low-resolution pixel (i, j) for 4 tangents:
// at x2 the block's four outputs all interpolate the 3x3 neighbourhood of (i, j) with weights
// 1/4 and 3/4, so it loads 9 values per tangent and channel instead of 16, and each gate value once
// for the 4 tangents (lavapipe's storage loads go lane by lane; they bound this kernel). The
// accumulators are named vec4s (x: top-left, y: top-right, z: bottom-left, w: bottom-right), since
// lavapipe runs array-held accumulators far slower.
// Host-prepended constants: N, C, H, W (of u; the output is 2H x 2W), G_COFF, G_CSTRIDE (the gate
// as a channel view). dispatch (ceil(W / 64), H, ceil(N / 4)).

@group(0) @binding(0) var<storage, read> u: array<f32>;
@group(0) @binding(1) var<storage, read> gate: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read_write> outp: array<f32>;

// Offsets of the 3x3 neighbourhood, clamped at the border (where PyTorch's source coordinate is
// clamped, the two weights fall on one value).
struct Neighbourhood {
    r0: u32,
    r1: u32,
    r2: u32,
    c0: u32,
    c1: u32,
    c2: u32,
}

// The 2x2 upsampled block of one plane of u starting at `base`.
fn block(base: u32, n: Neighbourhood) -> vec4<f32> {
    let a = vec3<f32>(u[base + n.r0 + n.c0], u[base + n.r0 + n.c1], u[base + n.r0 + n.c2]);
    let b = vec3<f32>(u[base + n.r1 + n.c0], u[base + n.r1 + n.c1], u[base + n.r1 + n.c2]);
    let c = vec3<f32>(u[base + n.r2 + n.c0], u[base + n.r2 + n.c1], u[base + n.r2 + n.c2]);
    // rows: top output row = mix(r0, r1, 3/4), bottom = mix(r1, r2, 1/4)
    let top = mix(a, b, vec3<f32>(0.75));
    let bot = mix(b, c, vec3<f32>(0.25));
    // columns: left output = mix(c0, c1, 3/4), right = mix(c1, c2, 1/4)
    return vec4<f32>(mix(top.x, top.y, 0.75), mix(top.y, top.z, 0.25), mix(bot.x, bot.y, 0.75), mix(bot.y, bot.z, 0.25));
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    let j = gid.y;
    if (i >= W || j >= H) {
        return;
    }
    let plane = H * W;
    let out_w = 2u * W;
    let out_plane = 4u * plane;
    let nb = Neighbourhood(
        (max(j, 1u) - 1u) * W, j * W, min(j + 1u, H - 1u) * W,
        max(i, 1u) - 1u, i, min(i + 1u, W - 1u),
    );
    // The block's four output pixels, and the 4 tangents (past N: the last one, not stored).
    let p00 = 2u * j * out_w + 2u * i;
    let p10 = p00 + out_w;
    let n0 = gid.z * 4u;
    let step = C * plane;
    let b0 = min(n0, N - 1u) * step;
    let b1 = min(n0 + 1u, N - 1u) * step;
    let b2 = min(n0 + 2u, N - 1u) * step;
    let b3 = min(n0 + 3u, N - 1u) * step;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var c = 0u; c < C; c++) {
        let gb = (G_COFF + c) * out_plane;
        let wg = weight[c] * vec4<f32>(gate[gb + p00], gate[gb + p00 + 1u], gate[gb + p10], gate[gb + p10 + 1u]);
        let cb = c * plane;
        acc0 = fma(wg, block(b0 + cb, nb), acc0);
        acc1 = fma(wg, block(b1 + cb, nb), acc1);
        acc2 = fma(wg, block(b2 + cb, nb), acc2);
        acc3 = fma(wg, block(b3 + cb, nb), acc3);
    }
    for (var k = 0u; k < 4u; k++) {
        let n = n0 + k;
        if (n >= N) {
            break;
        }
        var v = acc0;
        if (k == 1u) {
            v = acc1;
        } else if (k == 2u) {
            v = acc2;
        } else if (k == 3u) {
            v = acc3;
        }
        let o = n * out_plane;
        outp[o + p00] = v.x;
        outp[o + p00 + 1u] = v.y;
        outp[o + p10] = v.z;
        outp[o + p10 + 1u] = v.w;
    }
}
