// Damped Cholesky solve of the normal equations, on the GPU, one workgroup:
//   (H + LAMBDA diag(H) + MU I) delta = -g
// H and g come from normal_equations.wgsl (partial 0: H row-major, then g). The factor L is
// written into `work` (lower triangle, row-major K x K); `out` receives delta (K values) and a
// status word: 1.0 when the damped matrix is positive definite, 0.0 (and delta = 0) when not, so
// that the caller can raise the damping without reading anything back first.
// Host-prepended constants: K, LAMBDA, MU (f32). dispatch (1, 1, 1).

@group(0) @binding(0) var<storage, read> system: array<f32>;
@group(0) @binding(1) var<storage, read_write> work: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

var<workgroup> pivot_ok: u32;

fn damped(i: u32, j: u32) -> f32 {
    var a = system[i * K + j];
    if (i == j) {
        a = a + LAMBDA * a + MU;
    }
    return a;
}

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(local_invocation_index) lid: u32) {
    if (lid == 0u) {
        pivot_ok = 1u;
    }
    // Column-by-column (left-looking) factorisation; rows of a column in parallel.
    for (var j = 0u; j < K; j++) {
        workgroupBarrier();
        storageBarrier();
        if (lid == 0u) {
            var d = damped(j, j);
            for (var p = 0u; p < j; p++) {
                d = d - work[j * K + p] * work[j * K + p];
            }
            if (!(d > 0.0) || pivot_ok == 0u) {
                pivot_ok = 0u;
                d = 1.0;
            }
            work[j * K + j] = sqrt(d);
        }
        workgroupBarrier();
        storageBarrier();
        let ljj = work[j * K + j];
        for (var i = j + 1u + lid; i < K; i += 64u) {
            var s = damped(i, j);
            for (var p = 0u; p < j; p++) {
                s = s - work[i * K + p] * work[j * K + p];
            }
            work[i * K + j] = s / ljj;
        }
    }
    workgroupBarrier();
    storageBarrier();
    if (lid == 0u) {
        let ok = pivot_ok == 1u;
        // L y = -g (y stored in out), then L^T delta = y.
        for (var i = 0u; i < K; i++) {
            var s = -system[K * K + i];
            for (var p = 0u; p < i; p++) {
                s = s - work[i * K + p] * out[p];
            }
            out[i] = s / work[i * K + i];
        }
        for (var ii = 0u; ii < K; ii++) {
            let i = K - 1u - ii;
            var s = out[i];
            for (var p = i + 1u; p < K; p++) {
                s = s - work[p * K + i] * out[p];
            }
            out[i] = select(0.0, s / work[i * K + i], ok);
        }
        out[K] = select(0.0, 1.0, ok);
    }
}
