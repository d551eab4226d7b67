// Normal equations of a weighted least-squares problem, accumulated deterministically (no float
// atomics, a fixed summation order, identical bytes on every run):
//   H = sum_r w_r J_r^T J_r,   g = sum_r w_r J_r^T e_r,   cost = sum_r w_r e_r^2
// for M residuals e_r with weights w_r and Jacobian rows J_r of K unknowns. Each invocation owns
// one 8 x 8 block of H on or above the diagonal (HB = ceil(K / 8) blocks per side, HBLOCKS of them);
// a diagonal block also sums its 8 values of g, and block 0 the cost.
// Entry points, run in order:
//   `partial_sums`: invocation (block, t) sums rows [t ROWS, (t+1) ROWS) in row order into partial t;
//   `tree`:         one invocation per entry sums its column of partials pairwise, in place:
//                   partial i += partial i + s for s = 1, 2, 4, ... (i a multiple of 2 s), so
//                   partial 0 ends up with the sum in a fixed pairwise order, in one dispatch.
// or, for the gram flavour with column loads and K <= 32, `whole_triangle` then `packed_tree`
// (below): the same sums in the same order, so the same bytes.
// Template: src/optim/normal_equations.rs prepends M, K, HB, HBLOCKS, ROWS, PARTIALS, GROUPS_X,
// WHOLE_GROUPS_X and
// expands the ///-markers into unrolled code (named accumulators) and picks the loads: llvmpipe
// loads storage lane by lane, so where rows allow it a vec4 load takes four values at the cost of
// one (a row's 8 block columns as two vec4s, or one column of 4 consecutive gram rows). Either way
// each accumulator sums its rows in row order, so every flavour gives the same bytes.
// Layouts: jac [M, K] row-major; res, wts [M]; partials [PARTIALS + 1, K * K + K + 1]: per
// partial H row-major, g, cost (one row more than partials, so that `whole_triangle`'s packed
// partials fit after row 0).
// Gram flavour (the photometric pairs of one keyframe, photometric.wgsl's MERGE): the rows are the
// keyframe's Jacobian itself, read planar (jac [K, PLANE] at the level pixel of sample r on the
// grid of sample_grid.wgsl, SW samples per row, level width LEVEL_W), res = G / W, wts = W, and
// the cost gains extra[r] = C - G^2 / W per row, so that H = sum W J J^T, g = sum G J and cost =
// sum C.

@group(0) @binding(0) var<storage, read> jac: array<///JAC_TYPE>;
@group(0) @binding(1) var<storage, read> res: array<f32>;
@group(0) @binding(2) var<storage, read> wts: array<f32>;
@group(0) @binding(3) var<storage, read_write> partials: array<f32>;
///GRAM_DECL

const ENTRIES: u32 = K * K + K + 1u;

// Writes H[i][j] and its mirror (i, j < K), g[i] (j == K) or the cost (i == j == K) into partial t.
fn store(t: u32, i: u32, j: u32, v: f32) {
    let base = t * ENTRIES;
    if (i < K && j < K) {
        partials[base + i * K + j] = v;
        partials[base + j * K + i] = v;
    } else if (i < K && j == K) {
        partials[base + K * K + i] = v;
    } else if (i == K && j == K) {
        partials[base + K * K + K] = v;
    }
}

///COLUMN_FN
// One invocation per (block, partial), block-major, so that the lanes of a SIMD group mostly share
// a block and take the same side of the diagonal branch (llvmpipe runs both sides of a divergent
// branch). A diagonal block loads its 8 columns once and sums the 36 products on or above the
// diagonal. Dispatch (GROUPS_X, ceil(HBLOCKS PARTIALS / 64 / GROUPS_X), 1).
@compute @workgroup_size(64, 1, 1)
fn partial_sums(@builtin(global_invocation_id) gid: vec3<u32>) {
    let flat = gid.y * GROUPS_X * 64u + gid.x;
    if (flat >= HBLOCKS * PARTIALS) {
        return;
    }
    let t = flat % PARTIALS;
    var b = flat / PARTIALS;
    var bi = 0u;
    while (b >= HB - bi) {
        b -= HB - bi;
        bi += 1u;
    }
    let bj = bi + b;
    let i0 = bi * 8u;
    let j0 = bj * 8u;
    let first = t * ROWS;
    let last = min(first + ROWS, M);
    if (bi == bj) {
///DIAG_ACCUMULATORS
///DIAG_LOOP
///DIAG_STORE
    } else {
///OFF_ACCUMULATORS
///OFF_LOOP
///OFF_STORE
    }
}

// dispatch (ceil(ENTRIES / 64), 1, 1).
@compute @workgroup_size(64, 1, 1)
fn tree(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    if (e >= ENTRIES) {
        return;
    }
    for (var s = 1u; s < PARTIALS; s *= 2u) {
        for (var i = 0u; i + s < PARTIALS; i += 2u * s) {
            partials[i * ENTRIES + e] = partials[i * ENTRIES + e] + partials[(i + s) * ENTRIES + e];
        }
    }
}

// The upper triangle of H row by row, then g, then the cost: `whole_triangle`'s entries.
const PACKED: u32 = K * (K + 1u) / 2u + K + 1u;

// The gram flavour with column loads and K <= 32 runs this instead of `partial_sums`: one
// invocation per partial t owns every entry of H on or above the diagonal, g and the cost, so each
// Jacobian value is loaded once (8 x 8 blocks load it once per block it falls in, and lavapipe's
// lane-by-lane loads cost more than the FMAs). Each entry takes the same products in the same row
// order as in `partial_sums`. It writes packed entry e of partial t to partials[ENTRIES + e *
// PARTIALS + t], from a private array in a loop: several hundred stores written out take
// lavapipe's LLVM minutes to compile. 8 invocations per workgroup, so that a few partials still
// spread over the cores. Dispatch (WHOLE_GROUPS_X, ceil(PARTIALS / 8 / WHOLE_GROUPS_X), 1).
@compute @workgroup_size(8, 1, 1)
fn whole_triangle(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = gid.y * WHOLE_GROUPS_X * 8u + gid.x;
    if (t >= PARTIALS) {
        return;
    }
    let first = t * ROWS;
    let last = min(first + ROWS, M);
///WHOLE_BODY
}

// After `whole_triangle`: one invocation per packed entry sums its partials pairwise in place, as
// `tree` does (the same pairs in the same order), and writes the sum to row 0 as `partial_sums` and
// `tree` leave it: H (both halves), g, cost. Row 0 and the packed partials do not overlap.
// Dispatch (ceil(PACKED / 64), 1, 1).
@compute @workgroup_size(64, 1, 1)
fn packed_tree(@builtin(global_invocation_id) gid: vec3<u32>) {
    let e = gid.x;
    if (e >= PACKED) {
        return;
    }
    let column = ENTRIES + e * PARTIALS;
    for (var s = 1u; s < PARTIALS; s *= 2u) {
        for (var i = 0u; i + s < PARTIALS; i += 2u * s) {
            partials[column + i] = partials[column + i] + partials[column + i + s];
        }
    }
    let v = partials[column];
    let triangle = K * (K + 1u) / 2u;
    if (e < triangle) {
        var a = 0u;
        var rest = e;
        while (rest >= K - a) {
            rest -= K - a;
            a += 1u;
        }
        store(0u, a, a + rest, v);
    } else if (e < triangle + K) {
        store(0u, e - triangle, K, v);
    } else {
        store(0u, K, K, v);
    }
}
