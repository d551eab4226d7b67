// x2 upsampling, nearest or bilinear (PyTorch F.interpolate, align_corners=False), NCHW f32.
// Host-prepended: constants N, C, H, W (input), BILINEAR (bool), LANES (output pixels per
// invocation: 4 when the input width is even, so that output rows are whole vec4s and each
// invocation writes one vec4 -- lavapipe stores lane by lane, wide stores are cheaper -- else 1),
// `alias V` (vec4<f32> or f32), the channel views IN_COFF/IN_CSTRIDE, OUT_COFF/OUT_CSTRIDE; and
// the ///STORE line, and bilinear2x.wgsl. dispatch (ceil(2W / LANES / 16), ceil(2H / 16), N * C).
// Bilinear with an even input width runs upsample2x_bilinear_block.wgsl instead.

@group(0) @binding(0) var<storage, read> inp: array<f32>;
@group(0) @binding(1) var<storage, read_write> outp: array<V>;

fn sample(ib: u32, x: u32, y: u32) -> f32 {
    if (BILINEAR) {
        let t = bilinear2x_taps(x, y);
        let top = mix(inp[ib + t.y0 * W + t.x0], inp[ib + t.y0 * W + t.x1], t.fx);
        let bot = mix(inp[ib + t.y1 * W + t.x0], inp[ib + t.y1 * W + t.x1], t.fx);
        return mix(top, bot, t.fy);
    }
    return inp[ib + (y / 2u) * W + x / 2u];
}

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x = gid.x * LANES;
    let y = gid.y;
    if (x >= 2u * W || y >= 2u * H) {
        return;
    }
    let n = gid.z / C;
    let c = gid.z % C;
    let ib = (n * IN_CSTRIDE + IN_COFF + c) * H * W;
    let ob = (n * OUT_CSTRIDE + OUT_COFF + c) * 4u * H * W;
///STORE
}
