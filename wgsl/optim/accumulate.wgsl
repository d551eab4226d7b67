// Assembling the window's normal equations and applying the step, all on the GPU. The system
// buffers hold H (K x K, row-major) then g (K values), as normal_equations.wgsl leaves them.
// Entry points (host-prepended constants K: unknowns of the window, KB: unknowns of one keyframe,
// I0, J0: block offsets, PRIOR: f32 weight of the zero-code prior):
//   add_block:  total.H[I0.., J0..] += block.H (KB x KB); when I0 == J0 also total.g[I0..] += block.g
//               and total.cost += block.cost
//   add_pair_block: a factor coupling two keyframes, block (2 KB x 2 KB, unknowns [c_i, c_j]):
//               its rows/columns < KB go to I0.., the others to J0..; g likewise; cost added
//   add_prior:  total.H[d, d] += PRIOR, total.g[d] += PRIOR * code[d - I0]  for d in [I0, I0 + KB),
//               total.cost += PRIOR * |code|^2 (the prior's energy, so that step control sees it)
//   apply_step: code[d] += delta[I0 + d] when the solve succeeded (status delta[K] == 1)
// Each call is its own dispatch, in the order the host records them: the sums are deterministic.
// dispatch (ceil(KB * KB / 64), 1, 1).

@group(0) @binding(0) var<storage, read_write> total: array<f32>;
@group(0) @binding(1) var<storage, read> block: array<f32>;
@group(0) @binding(2) var<storage, read_write> code: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn add_block(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    if (e >= KB * KB) {
        return;
    }
    let r = e / KB;
    let c = e % KB;
    let t = (I0 + r) * K + J0 + c;
    total[t] = total[t] + block[e];
    if (I0 == J0 && c == 0u) {
        total[K * K + I0 + r] = total[K * K + I0 + r] + block[KB * KB + r];
    }
    if (I0 == J0 && e == 0u) {
        total[K * K + K] = total[K * K + K] + block[KB * KB + KB];
    }
}

fn pair_index(r: u32) -> u32 {
    return select(J0 + r - KB, I0 + r, r < KB);
}

// dispatch (ceil(4 KB * KB / 64), 1, 1).
@compute @workgroup_size(64, 1, 1)
fn add_pair_block(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    let n = 2u * KB;
    if (e >= n * n) {
        return;
    }
    let r = e / n;
    let c = e % n;
    let t = pair_index(r) * K + pair_index(c);
    total[t] = total[t] + block[e];
    if (c == 0u) {
        total[K * K + pair_index(r)] = total[K * K + pair_index(r)] + block[n * n + r];
    }
    if (e == 0u) {
        total[K * K + K] = total[K * K + K] + block[n * n + n];
    }
}

@compute @workgroup_size(64, 1, 1)
fn add_prior(@builtin(global_invocation_id) gid: vec3<u32>) {
    let d = gid.x;
    if (d >= KB) {
        return;
    }
    let t = (I0 + d) * K + I0 + d;
    total[t] = total[t] + PRIOR;
    total[K * K + I0 + d] = total[K * K + I0 + d] + PRIOR * code[d];
    if (d == 0u) {
        var sq = 0.0;
        for (var i = 0u; i < KB; i++) {
            sq += code[i] * code[i];
        }
        total[K * K + K] = total[K * K + K] + PRIOR * sq;
    }
}

// Here `block` is the solver's output: delta (K values) then its status.
@compute @workgroup_size(64, 1, 1)
fn apply_step(@builtin(global_invocation_id) gid: vec3<u32>) {
    let d = gid.x;
    if (d >= KB) {
        return;
    }
    if (block[K] == 1.0) {
        code[d] = code[d] + block[I0 + d];
    }
}
