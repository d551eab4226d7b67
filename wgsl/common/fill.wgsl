// Fills a whole buffer with one value (zero-initialising, or poisoning outputs in tests).
// Host-prepended constants: LEN, VALUE_BITS (the f32 bit pattern, so NaN can be written).
// dispatch (ceil(LEN / 256 / 64), 64, 1) folded into 2-D to stay under the per-dimension limit.

@group(0) @binding(0) var<storage, read_write> outp: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 256u + gid.x;
    if (i < LEN) {
        outp[i] = bitcast<f32>(VALUE_BITS);
    }
}
