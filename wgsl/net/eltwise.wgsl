// Element-wise ops on NCHW f32 channel views: OP 0 = copy, 1 = relu, 2 = sigmoid, 3 = multiply by a
// second tensor (gating). The second tensor has NB batch items: NB = N, or NB = 1 (broadcast over
// the batch, as when gating the 32 code tangents by one gate).
// Host-prepended: `alias V` (vec4<f32> when H*W % 4 == 0, else f32), HWV (= H*W in units of V),
// OP, N, C, NB, A_COFF/A_CSTRIDE, B_COFF/B_CSTRIDE, OUT_COFF/OUT_CSTRIDE.
// One invocation per V; dispatch (ceil(HWV / 256), C, N).

@group(0) @binding(0) var<storage, read> a: array<V>;
@group(0) @binding(1) var<storage, read> b: array<V>;
@group(0) @binding(2) var<storage, read_write> outp: array<V>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= HWV) {
        return;
    }
    let c = gid.y;
    let n = gid.z;
    let v = a[(n * A_CSTRIDE + A_COFF + c) * HWV + i];
    var r: V;
    switch OP {
        case 1u: { r = max(v, V(0.0)); }
        case 2u: { r = 1.0 / (1.0 + exp(-v)); }
        case 3u: {
            let nb = select(n, 0u, NB == 1u);
            r = v * b[(nb * B_CSTRIDE + B_COFF + c) * HWV + i];
        }
        default: { r = v; }
    }
    outp[(n * OUT_CSTRIDE + OUT_COFF + c) * HWV + i] = r;
}
