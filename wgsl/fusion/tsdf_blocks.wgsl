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
//   mark      one invocation per run of RUN pixels down a column: the blocks each pixel's truncation
//             band comes near (the rule of blocks.rs's touched_blocks_ref), each found or (adding)
//             put in the table, and listed once in `touched` (the entry's stamp is the frame number);
//   validate  one workgroup, adding: a listed block without a slot refuses the frame (the pool is full);
//   update    one workgroup per listed block (a loop over GROUPS workgroups), one invocation per
//             (x, y) column of 8 voxels, the shared voxel rule; nothing when the frame is refused.
// Listed blocks are distinct, so updates are race-free and deterministic. A refused frame changes
// no voxel; state[2] counts them and state[4] says why, until the host reads and clears them.
// state: [0] slots handed out (past MAX_BLOCKS: blocks that got none), [1] blocks this frame
// touches, [2] frames refused since the host last looked, [3] this frame is refused, [4] why
// (bits: 1 pool full, 2 outside the addressable range, 4 table full).
// Removing (sign -1) only looks blocks up: a block not in the table holds nothing of the map.
// Host-prepended constants: W, H, HAS_WEIGHT (tsdf_update.wgsl), MAX_BLOCKS, TABLE, GROUPS, RUN.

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

// The table key of block b, each coordinate in [-RANGE, RANGE): 10 bits per axis and OCCUPIED.
fn block_key(b: vec3<i32>) -> u32 {
    let e = vec3<u32>(b + vec3<i32>(RANGE));
    return OCCUPIED | (e.z << 20u) | (e.y << 10u) | e.x;
}

// Finds (or, adding, inserts) block b and lists it once for this frame.
fn visit(b: vec3<i32>) {
    if (any(b < vec3<i32>(-RANGE)) || any(b >= vec3<i32>(RANGE))) {
        if (adding()) {
            refuse(OUT_OF_RANGE);
        }
        return;
    }
    let key = block_key(b);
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

// A mark invocation takes RUN pixels down a column, and remembers the blocks it visited:
// neighbouring pixels mostly touch the same blocks, so a run visits the table about once per block
// instead of once per pixel and block (lavapipe runs the table's atomics lane by lane).
var<private> recent_lo: vec4<u32>;
var<private> recent_hi: vec4<u32>;
var<private> recent_next: u32;

// Visits block b unless this invocation did so among its last 8 distinct blocks.
fn visit_once(b: vec3<i32>) {
    let key = block_key(b);
    if (any(recent_lo == vec4<u32>(key)) || any(recent_hi == vec4<u32>(key))) {
        return;
    }
    visit(b);
    let slot = vec4<u32>(recent_next) == vec4<u32>(0u, 1u, 2u, 3u);
    let slot_hi = vec4<u32>(recent_next) == vec4<u32>(4u, 5u, 6u, 7u);
    recent_lo = select(recent_lo, vec4<u32>(key), slot);
    recent_hi = select(recent_hi, vec4<u32>(key), slot_hi);
    recent_next = (recent_next + 1u) & 7u;
}

// The interval of the segment's parameter t in which p0 + t step lies between lo and hi along one
// axis (the slab test's factor for that axis; empty as (1, 0) when the segment runs parallel to
// the slab outside it).
fn slab(p0: f32, step: f32, lo: f32, hi: f32) -> vec2<f32> {
    if (step == 0.0) {
        if (p0 < lo || p0 > hi) {
            return vec2<f32>(1.0, 0.0);
        }
        return vec2<f32>(0.0, 1.0);
    }
    let ta = (lo - p0) / step;
    let tb = (hi - p0) / step;
    return vec2<f32>(min(ta, tb), max(ta, tb));
}

// Each invocation marks a run of RUN pixels of one column (mark_pixel), its visits deduplicated.
@compute @workgroup_size(64, 1, 1)
fn mark(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= W) {
        return;
    }
    recent_lo = vec4<u32>(0u);
    recent_hi = vec4<u32>(0u);
    recent_next = 0u;
    let y0 = gid.y * RUN;
    for (var y = y0; y < min(y0 + RUN, H); y++) {
        mark_pixel(gid.x, y);
    }
}

// The blocks the truncation band of pixel (x, y) comes near: the segment of its ray from depth
// z0 = max(d - truncation, 1e-6) to z1 = d + truncation, widened by m = half a voxel plus the
// pixel's footprint at z1, so that every voxel whose centre falls on that pixel within the band is
// covered: block B is touched when the segment meets B's box grown by m on every side (a slab test
// over the candidates of the segment's grown bounding box, its factors computed once per plane,
// row and block of candidates).
fn mark_pixel(x: u32, y: u32) {
    let d = depth[y * W + x];
    if (!(d > 0.0 && d < 3.0e38)) {
        return;
    }
    let k = integ.intrinsics;
    let voxel = integ.origin_voxel.w;
    let block = 8.0 * voxel;
    let trunc = integ.truncation;
    // Camera centre and the pixel's ray (unit camera z) in the world: R_cw^T (dir - t_cw).
    let dir = vec3<f32>((f32(x) - k.z) / k.x, (f32(y) - k.w) / k.y, 1.0);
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
        let tz = slab(p0.z, step.z, f32(bz) * block - m, f32(bz + 1) * block + m);
        let in_z = max(0.0, tz.x);
        let out_z = min(1.0, tz.y);
        if (in_z > out_z) {
            continue;
        }
        for (var by = lo.y; by <= hi.y; by++) {
            let ty = slab(p0.y, step.y, f32(by) * block - m, f32(by + 1) * block + m);
            let in_y = max(in_z, ty.x);
            let out_y = min(out_z, ty.y);
            if (in_y > out_y) {
                continue;
            }
            for (var bx = lo.x; bx <= hi.x; bx++) {
                let tx = slab(p0.x, step.x, f32(bx) * block - m, f32(bx + 1) * block + m);
                if (max(in_y, tx.x) <= min(out_y, tx.y)) {
                    visit_once(vec3<i32>(bx, by, bz));
                }
            }
        }
    }
}

@compute @workgroup_size(64, 1, 1)
fn validate(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (!adding()) {
        return;
    }
    let n = atomicLoad(&state[1]);
    for (var i = gid.x; i < n; i += 64u) {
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
