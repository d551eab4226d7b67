// Levenberg-Marquardt step control on the GPU, so that a window's iterations need no readback.
// Per iteration, after the system at the current codes is in `total` (H, g, cost, as
// accumulate.wgsl leaves it, the prior's cost included):
//   decide:    accept when this is the first system or its cost is not above the accepted one:
//              accepted <- total, lambda <- lambda / 10; else reject: lambda <- max(10 lambda, 1)
//              (the codes go back to the accepted ones, and the accepted system is solved again with
//              more damping: at least H's diagonal doubled, as a smaller lambda would nearly repeat
//              the rejected step). Then the stop rule: once a step has changed the cost by at most
//              TOL of the accepted cost (kept or undone), or the damping has grown past 1e10 so
//              that steps vanish, or STOP_AFTER_UNDONE steps in a row were undone, state[7] <- 1,
//              and the gate check (gate.wgsl) closes the level's remaining dispatches. TOL < 0:
//              never stop. One workgroup.
//   keep_code: per keyframe: accepted: code_acc <- code; rejected: code <- code_acc.
//   damp:      damped <- accepted with H's diagonal times (1 + lambda), for cholesky.wgsl.
// State: [0] accepted cost, [1] lambda, [2] 1 if this iteration accepted, [3] systems seen,
// [4] accepted, [5] rejected, [6] first cost, [7] 1 once stopped, [8] rejected since the last
// accepted. Host-prepended constants: K (window unknowns), KB (one keyframe's), STOP_AFTER_UNDONE,
// LAMBDA0 and TOL (f32: initial lambda, stop tolerance).

@group(0) @binding(0) var<storage, read> total: array<f32>;
@group(0) @binding(1) var<storage, read_write> accepted: array<f32>;
@group(0) @binding(2) var<storage, read_write> state: array<f32>;
@group(0) @binding(3) var<storage, read_write> code: array<f32>;
@group(0) @binding(4) var<storage, read_write> code_acc: array<f32>;
@group(0) @binding(5) var<storage, read_write> damped: array<f32>;

var<workgroup> accept: u32;

@compute @workgroup_size(64, 1, 1)
fn decide(@builtin(local_invocation_index) lid: u32) {
    let len = K * K + K + 1u;
    if (lid == 0u) {
        let cost = total[len - 1u];
        let first = state[3] == 0.0;
        let previous = state[0];
        var ok = first || cost <= state[0];
        // A non-finite cost is never accepted (unless nothing else exists yet).
        if (!(cost == cost && abs(cost) < 3.0e38) && !first) {
            ok = false;
        }
        var lambda = select(state[1], LAMBDA0, first);
        if (ok) {
            state[0] = cost;
            lambda = lambda * 0.1;
            state[4] = state[4] + 1.0;
        } else {
            lambda = max(lambda * 10.0, 1.0);
            state[5] = state[5] + 1.0;
        }
        if (first) {
            state[6] = cost;
        }
        state[8] = select(state[8] + 1.0, 0.0, ok);
        let undone_in_a_row = state[8] >= f32(STOP_AFTER_UNDONE);
        if (!first && TOL >= 0.0 && ((cost == cost && abs(cost - previous) <= TOL * abs(previous)) || lambda > 1.0e10 || undone_in_a_row)) {
            state[7] = 1.0;
        }
        state[1] = lambda;
        state[2] = select(0.0, 1.0, ok);
        state[3] = state[3] + 1.0;
        accept = select(0u, 1u, ok);
    }
    workgroupBarrier();
    if (workgroupUniformLoad(&accept) == 1u) {
        for (var e = lid; e < len; e += 64u) {
            accepted[e] = total[e];
        }
    }
}

@compute @workgroup_size(64, 1, 1)
fn keep_code(@builtin(global_invocation_id) gid: vec3<u32>) {
    let d = gid.x;
    if (d >= KB) {
        return;
    }
    if (state[2] == 1.0) {
        code_acc[d] = code[d];
    } else {
        code[d] = code_acc[d];
    }
}

@compute @workgroup_size(64, 1, 1)
fn damp(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    if (e >= K * K + K + 1u) {
        return;
    }
    var v = accepted[e];
    if (e < K * K && e / K == e % K) {
        v = v * (1.0 + state[1]);
    }
    damped[e] = v;
}
