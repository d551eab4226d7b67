// Voxel-block TSDF integration (after tsdf_update.wgsl), with the blocks found and allocated on the
// GPU (DEVELOPERS.md, "Fusion"). Blocks of 8 x 8 x 8 voxels live in a pool; block slot s holds
// voxels [512 s, 512 s + 512), local (x, y, z) at (z * 8 + y) * 8 + x, in `voxels` (sum w * tsdf,
// sum w) and `colour` (sum w * intensity). Voxel coordinates are global: block * 8 + local, centre
// at (v + 0.5) * voxel (origin 0).
//
// An open-addressing hash table of TABLE entries (a power of two, linear probing) maps block
// coordinates to slots. A key packs the block's coordinates, each in [-RANGE, RANGE), 10 bits per
// axis, with the OCCUPIED bit; 0 is an empty entry. Keys are only ever added, by compare-exchange,
// so a probe sequence never breaks. The invocation whose compare-exchange puts a key in takes the
// next slot from state[0] and writes it, plus one, to `slots` (0: no slot, the pool was full).
//
// One integration is four dispatches, in order:
//   begin     clears the frame's touched count and refusal;
//   mark      one invocation per pixel: the blocks the pixel's truncation band comes near (the rule
//             of blocks.rs's touched_blocks_ref), each found or (adding) put in the table, and
//             listed once in `touched` (the entry's stamp is the frame number);
//   validate  adding: a listed block without a slot refuses the frame (the pool is full);
//   update    one workgroup per listed block (a loop over GROUPS workgroups), one invocation per
//             (x, y) column of 8 voxels, the shared voxel rule; nothing when the frame is refused.
// Listed blocks are distinct, so updates are race-free and deterministic. A refused frame changes
// no voxel; state[2] counts them and state[4] says why, until the host reads and clears them.
// state: [0] slots handed out (past MAX_BLOCKS: blocks that got none), [1] blocks this frame
// touches, [2] frames refused since the host last looked, [3] this frame is refused, [4] why
// (bits: 1 pool full, 2 outside the addressable range, 4 table full).
// Removing (sign -1) only looks blocks up: a block not in the table holds nothing of the map.
// Host-prepended constants: W, H, HAS_WEIGHT (tsdf_update.wgsl), MAX_BLOCKS, TABLE, GROUPS.

@group(0) @binding(4) var<storage, read_write> voxels: array<vec2<f32>>;   // [MAX_BLOCKS, 512]
@group(0) @binding(5) var<storage, read_write> colour: array<f32>;         // [MAX_BLOCKS, 512]
@group(0) @binding(6) var<storage, read_write> keys: array<atomic<u32>>;   // [TABLE]
@group(0) @binding(7) var<storage, read_write> slots: array<u32>;          // [TABLE] slot + 1, 0: none
@group(0) @binding(8) var<storage, read_write> stamps: array<atomic<u32>>; // [TABLE] last frame listed
@group(0) @binding(9) var<storage, read_write> touched: array<u32>;        // [TABLE] entries listed
@group(0) @binding(10) var<storage, read_write> state: array<atomic<u32>>; // [8]

const OCCUPIED: u32 = 0x40000000u;
const RANGE: i32 = 512;
const POOL_FULL: u32 = 1u;
const OUT_OF_RANGE: u32 = 2u;
const TABLE_FULL: u32 = 4u;

fn refuse(reason: u32) {
    atomicStore(&state[3], 1u);
    atomicOr(&state[4], reason);
}

fn adding() -> bool {
    return integ.sign > 0.0;
}

// Mixes the key's bits so that neighbouring blocks spread over the table (lowbias32).
fn hash(key: u32) -> u32 {
    var x = key;
    x ^= x >> 16u;
    x *= 0x7feb352du;
    x ^= x >> 15u;
    x *= 0x846ca68bu;
    x ^= x >> 16u;
    return x;
}

@compute @workgroup_size(1, 1, 1)
fn begin() {
    atomicStore(&state[1], 0u);
    atomicStore(&state[3], 0u);
}

// Finds (or, adding, inserts) block b and lists it once for this frame.
fn visit(b: vec3<i32>) {
    if (any(b < vec3<i32>(-RANGE)) || any(b >= vec3<i32>(RANGE))) {
        if (adding()) {
            refuse(OUT_OF_RANGE);
        }
        return;
    }
    let e = vec3<u32>(b + vec3<i32>(RANGE));
    let key = OCCUPIED | (e.z << 20u) | (e.y << 10u) | e.x;
    var h = hash(key) & (TABLE - 1u);
    var probes = 0u;
    // Bounded: every entry probed once, plus a retry for each spurious compare-exchange failure.
    for (var tries = 0u; tries < 2u * TABLE; tries++) {
        if (probes == TABLE) {
            break;
        }
        let k = atomicLoad(&keys[h]);
        if (k == key) {
            list(h);
            return;
        }
        if (k == 0u) {
            if (!adding()) {
                return;
            }
            let r = atomicCompareExchangeWeak(&keys[h], 0u, key);
            if (r.exchanged) {
                let slot = atomicAdd(&state[0], 1u);
                slots[h] = select(0u, slot + 1u, slot < MAX_BLOCKS);
                list(h);
                return;
            }
            if (r.old_value == key) {
                list(h);
                return;
            }
            if (r.old_value == 0u) {
                continue; // spurious failure: the same entry again
            }
        }
        h = (h + 1u) & (TABLE - 1u);
        probes++;
    }
    if (adding()) {
        refuse(TABLE_FULL);
    }
}

// Lists table entry h for this frame, unless an earlier visit did.
fn list(h: u32) {
    if (atomicLoad(&stamps[h]) == integ.frame || atomicExchange(&stamps[h], integ.frame) == integ.frame) {
        return;
    }
    // At most TABLE entries are listed: each once per frame.
    touched[atomicAdd(&state[1], 1u)] = h;
}

// The blocks the truncation band of pixel (u, v) comes near: the segment of its ray from depth
// z0 = max(d - truncation, 1e-6) to z1 = d + truncation, widened by m = half a voxel plus the
// pixel's footprint at z1, so that every voxel whose centre falls on that pixel within the band is
// covered: block B is touched when the segment meets B's box grown by m on every side (a slab test
// over the candidates of the segment's grown bounding box).
@compute @workgroup_size(16, 16, 1)
fn mark(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= W || gid.y >= H) {
        return;
    }
    let d = depth[gid.y * W + gid.x];
    if (!(d > 0.0 && d < 3.0e38)) {
        return;
    }
    let k = integ.intrinsics;
    let voxel = integ.origin_voxel.w;
    let block = 8.0 * voxel;
    let trunc = integ.truncation;
    // Camera centre and the pixel's ray (unit camera z) in the world: R_cw^T (dir - t_cw).
    let dir = vec3<f32>((f32(gid.x) - k.z) / k.x, (f32(gid.y) - k.w) / k.y, 1.0);
    let ray = dir.x * integ.r0.xyz + dir.y * integ.r1.xyz + dir.z * integ.r2.xyz;
    let centre = -(integ.r0.w * integ.r0.xyz + integ.r1.w * integ.r1.xyz + integ.r2.w * integ.r2.xyz);
    let z0 = max(d - trunc, 1e-6);
    let z1 = d + trunc;
    let p0 = centre + z0 * ray;
    let p1 = centre + z1 * ray;
    let m = 0.5 * voxel + 0.71 / min(k.x, k.y) * z1;
    let lo_f = floor((min(p0, p1) - vec3<f32>(m)) / block);
    let hi_f = floor((max(p0, p1) + vec3<f32>(m)) / block);
    // Beyond the addressable range (and before an integer conversion could saturate).
    if (any(lo_f < vec3<f32>(f32(-RANGE))) || any(hi_f >= vec3<f32>(f32(RANGE)))) {
        if (adding()) {
            refuse(OUT_OF_RANGE);
        }
        return;
    }
    let lo = vec3<i32>(lo_f);
    let hi = vec3<i32>(hi_f);
    let step = p1 - p0;
    for (var bz = lo.z; bz <= hi.z; bz++) {
        for (var by = lo.y; by <= hi.y; by++) {
            for (var bx = lo.x; bx <= hi.x; bx++) {
                let b = vec3<i32>(bx, by, bz);
                if (segment_meets_box(p0, step, vec3<f32>(b) * block - vec3<f32>(m), vec3<f32>(b + vec3<i32>(1)) * block + vec3<f32>(m))) {
                    visit(b);
                }
            }
        }
    }
}

// Whether p0 + t step, t in [0, 1], meets the box [lo, hi] (slab test).
fn segment_meets_box(p0: vec3<f32>, step: vec3<f32>, lo: vec3<f32>, hi: vec3<f32>) -> bool {
    var t_in = 0.0;
    var t_out = 1.0;
    for (var a = 0u; a < 3u; a++) {
        if (step[a] == 0.0) {
            if (p0[a] < lo[a] || p0[a] > hi[a]) {
                return false;
            }
        } else {
            let ta = (lo[a] - p0[a]) / step[a];
            let tb = (hi[a] - p0[a]) / step[a];
            t_in = max(t_in, min(ta, tb));
            t_out = min(t_out, max(ta, tb));
        }
    }
    return t_in <= t_out;
}

@compute @workgroup_size(64, 1, 1)
fn validate(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (!adding()) {
        return;
    }
    let n = atomicLoad(&state[1]);
    for (var i = gid.x; i < n; i += 64u * GROUPS) {
        if (slots[touched[i]] == 0u) {
            refuse(POOL_FULL);
        }
    }
}

@compute @workgroup_size(8, 8, 1)
fn update(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    if (atomicLoad(&state[3]) != 0u) {
        if (wg.x == 0u && lid.x == 0u && lid.y == 0u) {
            atomicAdd(&state[2], 1u);
        }
        return;
    }
    let n = atomicLoad(&state[1]);
    for (var i = wg.x; i < n; i += GROUPS) {
        let h = touched[i];
        let slot = slots[h];
        if (slot == 0u) {
            continue; // removing: a block that never got a slot holds nothing
        }
        let key = atomicLoad(&keys[h]);
        let b = vec3<i32>(vec3<u32>(key & 1023u, (key >> 10u) & 1023u, (key >> 20u) & 1023u)) - vec3<i32>(RANGE);
        let base = (slot - 1u) * 512u;
        for (var z = 0u; z < 8u; z++) {
            let v = vec3<f32>(b * 8 + vec3<i32>(vec3<u32>(lid.x, lid.y, z)));
            let delta = voxel_update(v);
            if (delta.y != 0.0) {
                let j = base + (z * 8u + lid.y) * 8u + lid.x;
                voxels[j] = voxels[j] + delta.xy;
                colour[j] = colour[j] + delta.z;
            }
        }
    }
}
