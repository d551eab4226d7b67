// The network input (DESIGN.md), built on the GPU from a keyframe's uploaded data:
//   channel 0: gray, area-filtered from the source size SW x SH to W x H;
//   channel 1: sparse proximity a / (d + a) of the points, 0 where none;
//   channel 2: sparse reprojection-error proximity a_r / (r + a_r), 0 where none;
//   channel 3: validity (1 where a point is);
//   channel 4 (when C == 5): interpolation proximity a / (f + a) of the host-made fill f (metres,
//     0 = no point at all -> 0).
// Points (u, v, depth_z, reprojection_error_px) are in source pixels; a point lands on the output
// pixel nearest to ((u + 0.5) * W / SW - 0.5, (v + 0.5) * H / SH - 0.5). When several land on one
// pixel the closest (smallest depth) wins, ties to the lowest index: deterministic, integer atomics
// only. Entry points run in order: `gray_and_clear` (per output pixel), `closest_depth` and
// `lowest_index` (per point), `write_sparse` (per output pixel).
// Host-prepended constants: SW, SH, W, H, C (4 or 5), AVG_DEPTH, REPROJ_AVG (f32). The point count
// is the points buffer's length (at least one entry), read at run time: a keyframe with a new count
// must not compile a new pipeline.

@group(0) @binding(0) var<storage, read> gray: array<f32>;
@group(0) @binding(1) var<storage, read> points: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> keys: array<atomic<u32>>;   // [2, H, W]: depth bits, index
@group(0) @binding(3) var<storage, read> fill: array<f32>;                 // [H, W] metres
@group(0) @binding(4) var<storage, read_write> outp: array<f32>;           // [C, H, W]

const EMPTY: u32 = 0xffffffffu;

// Overlap of source pixel i with the footprint [a, b) (pixel-edge coordinates).
fn overlap(i: u32, a: f32, b: f32) -> f32 {
    return max(min(b, f32(i) + 1.0) - max(a, f32(i)), 0.0);
}

@compute @workgroup_size(16, 16, 1)
fn gray_and_clear(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x = gid.x;
    let y = gid.y;
    if (x >= W || y >= H) {
        return;
    }
    let rx = f32(SW) / f32(W);
    let ry = f32(SH) / f32(H);
    let ax = f32(x) * rx;
    let bx = f32(x + 1u) * rx;
    let ay = f32(y) * ry;
    let by = f32(y + 1u) * ry;
    let x0 = u32(floor(ax));
    let x1 = min(max(u32(ceil(bx)), x0 + 1u) - 1u, SW - 1u);
    let y0 = u32(floor(ay));
    let y1 = min(max(u32(ceil(by)), y0 + 1u) - 1u, SH - 1u);
    var acc = 0.0;
    var sum = 0.0;
    for (var sy = y0; sy <= y1; sy++) {
        let wy = overlap(sy, ay, by);
        for (var sx = x0; sx <= x1; sx++) {
            let wgt = wy * overlap(sx, ax, bx);
            acc += wgt * gray[sy * SW + sx];
            sum += wgt;
        }
    }
    let p = y * W + x;
    outp[p] = clamp(acc / sum, 0.0, 1.0);
    atomicStore(&keys[p], EMPTY);
    atomicStore(&keys[W * H + p], EMPTY);
}

// Output pixel of point i, or EMPTY when it falls outside or has no valid depth.
fn target_pixel(i: u32) -> u32 {
    let pt = points[i];
    // Nearest output pixel of (u + 0.5) * W / SW - 0.5 is floor((u + 0.5) * W / SW).
    let x = floor((pt.x + 0.5) * f32(W) / f32(SW));
    let y = floor((pt.y + 0.5) * f32(H) / f32(SH));
    if (!(x >= 0.0 && x < f32(W) && y >= 0.0 && y < f32(H) && pt.z > 0.0 && pt.z < 3.0e38)) {
        return EMPTY;
    }
    return u32(y) * W + u32(x);
}

@compute @workgroup_size(64, 1, 1)
fn closest_depth(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= arrayLength(&points)) {
        return;
    }
    let p = target_pixel(i);
    if (p != EMPTY) {
        // Positive floats order like their bit patterns.
        atomicMin(&keys[p], bitcast<u32>(points[i].z));
    }
}

@compute @workgroup_size(64, 1, 1)
fn lowest_index(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= arrayLength(&points)) {
        return;
    }
    let p = target_pixel(i);
    if (p != EMPTY && atomicLoad(&keys[p]) == bitcast<u32>(points[i].z)) {
        atomicMin(&keys[W * H + p], i);
    }
}

@compute @workgroup_size(16, 16, 1)
fn write_sparse(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x = gid.x;
    let y = gid.y;
    if (x >= W || y >= H) {
        return;
    }
    let p = y * W + x;
    let winner = atomicLoad(&keys[W * H + p]);
    var prox = 0.0;
    var err = 0.0;
    var valid = 0.0;
    if (winner != EMPTY) {
        let pt = points[winner];
        prox = AVG_DEPTH / (pt.z + AVG_DEPTH);
        err = REPROJ_AVG / (max(pt.w, 0.0) + REPROJ_AVG);
        valid = 1.0;
    }
    outp[W * H + p] = prox;
    outp[2u * W * H + p] = err;
    outp[3u * W * H + p] = valid;
    if (C == 5u) {
        let f = fill[p];
        outp[4u * W * H + p] = select(0.0, AVG_DEPTH / (f + AVG_DEPTH), f > 0.0);
    }
}
