// Per-pixel code basis (architecture v3): y(x) = sum_k code[k] * basis[k](x), one output channel,
// for every batch item n (basis [N, K, H, W], code [N, K]). The sum runs over k in order, in f32.
// Host-prepended: `alias V` (vec4<f32> when H*W % 4 == 0, else f32), HWV (= H*W in units of V), K,
// B_COFF/B_CSTRIDE (the basis may be a channel view), OUT_COFF/OUT_CSTRIDE (so may the output).
// One invocation per V; dispatch (ceil(HWV / 256), 1, N).

@group(0) @binding(0) var<storage, read> basis: array<V>;
@group(0) @binding(1) var<storage, read> code: array<f32>;
@group(0) @binding(2) var<storage, read_write> outp: array<V>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= HWV) {
        return;
    }
    let n = gid.z;
    var acc = V(0.0);
    for (var k = 0u; k < K; k++) {
        acc += code[n * K + k] * basis[(n * B_CSTRIDE + B_COFF + k) * HWV + i];
    }
    outp[(n * OUT_CSTRIDE + OUT_COFF) * HWV + i] = acc;
}
