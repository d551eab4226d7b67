// Fully connected layer: y[n, o] = b[o] + sum_i w[o, i] x[n, i] (PyTorch F.linear), f32.
// Host-prepended constants: N, IN, OUT. One invocation per (o, n); dispatch (ceil(OUT / 64), N, 1).

@group(0) @binding(0) var<storage, read> inp: array<f32>;
@group(0) @binding(1) var<storage, read> wts: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> outp: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let o = gid.x;
    let n = gid.y;
    if (o >= OUT) {
        return;
    }
    var acc = bias[o];
    // IN as the compiler cannot see it (a binding is never empty): unrolled, this loop took
    // lavapipe's LLVM 16x as long to compile (conv2d.wgsl).
    let in_end = select(IN, 0u, arrayLength(&inp) == 0u);
    for (var i = 0u; i < in_end; i++) {
        acc = fma(wts[o * IN + i], inp[n * IN + i], acc);
    }
    outp[n * OUT + o] = acc;
}
