// Horizontal flip, for the network's flip average: a prediction from the image and one from its
// mirror image, mirrored back, averaged (src/net/layers/flip.rs).
// Host-prepended: AVERAGE (0: out = flip(b); 1: out = 0.5 (a + flip(b))), N, C, H, W, and the
// channel views A_COFF/A_CSTRIDE, B_COFF/B_CSTRIDE, OUT_COFF/OUT_CSTRIDE of NCHW f32 buffers.
// One invocation per output value; dispatch (ceil(W / 64), H, N * C).

@group(0) @binding(0) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> b: array<f32>;
@group(0) @binding(2) var<storage, read_write> outp: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x = gid.x;
    let y = gid.y;
    if (x >= W || y >= H) {
        return;
    }
    let c = gid.z % C;
    let n = gid.z / C;
    let row = y * W;
    let mirrored = b[(n * B_CSTRIDE + B_COFF + c) * H * W + row + (W - 1u - x)];
    var r = mirrored;
    if (AVERAGE == 1u) {
        r = 0.5 * (a[(n * A_CSTRIDE + A_COFF + c) * H * W + row + x] + mirrored);
    }
    outp[(n * OUT_CSTRIDE + OUT_COFF + c) * H * W + row + x] = r;
}
