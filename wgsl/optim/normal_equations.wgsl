// Normal equations of a weighted least-squares problem, accumulated deterministically (no float
// atomics, a fixed summation order, identical bytes on every run):
//   H = sum_r w_r J_r^T J_r,   g = sum_r w_r J_r^T e_r
// for M residuals e_r with weights w_r and Jacobian rows J_r of K unknowns (K <= 4 * 64).
// Entry points, run in order:
//   `partial_sums`: workgroup t sums rows [t ROWS, (t+1) ROWS) in row order into partial t;
//   `tree_level`:   partial i (i < COUNT) += partial i + STRIDE (i + STRIDE < TOTAL), run with
//                   STRIDE = 1, 2, 4, ... as separate specialisations, so partial 0 ends up with the
//                   sum in a fixed pairwise order.
// Host-prepended constants: M, K, ROWS (rows per partial), PARTIALS, STRIDE (tree_level only).
// Layouts: jac [M, K] row-major; res, wts [M]; partials [PARTIALS, K * K + K] (H row-major, then g).

@group(0) @binding(0) var<storage, read> jac: array<f32>;
@group(0) @binding(1) var<storage, read> res: array<f32>;
@group(0) @binding(2) var<storage, read> wts: array<f32>;
@group(0) @binding(3) var<storage, read_write> partials: array<f32>;

const STRIDE_H: u32 = K * K + K;

// One invocation per entry of H (i, j) or of g (K * K + i); dispatch (ceil((K*K + K) / 64), PARTIALS, 1).
@compute @workgroup_size(64, 1, 1)
fn partial_sums(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    let t = gid.y;
    if (e >= STRIDE_H) {
        return;
    }
    let first = t * ROWS;
    let last = min(first + ROWS, M);
    var acc = 0.0;
    if (e < K * K) {
        let i = e / K;
        let j = e % K;
        for (var r = first; r < last; r++) {
            acc = fma(wts[r] * jac[r * K + i], jac[r * K + j], acc);
        }
    } else {
        let i = e - K * K;
        for (var r = first; r < last; r++) {
            acc = fma(wts[r] * jac[r * K + i], res[r], acc);
        }
    }
    partials[t * STRIDE_H + e] = acc;
}

// dispatch (ceil((K*K + K) / 64), ceil(PARTIALS / (2 STRIDE)), 1).
@compute @workgroup_size(64, 1, 1)
fn tree_level(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    let i = gid.y * 2u * STRIDE;
    if (e >= STRIDE_H || i + STRIDE >= PARTIALS) {
        return;
    }
    partials[i * STRIDE_H + e] = partials[i * STRIDE_H + e] + partials[(i + STRIDE) * STRIDE_H + e];
}
