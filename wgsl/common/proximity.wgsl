// Proximity parametrisation (DESIGN.md): p = a / (d + a), d = a / p - a.
// TO_PROXIMITY = true: depth -> proximity, invalid depth (<= 0 or not finite) -> 0.
// TO_PROXIMITY = false: proximity -> depth, p outside (0, 1] -> 0 (invalid).
// Host-prepended constants: LEN, TO_PROXIMITY, AVG_DEPTH (f32). dispatch (ceil(LEN / 256), 1, 1)
// folded into 2-D as fill.wgsl does.

@group(0) @binding(0) var<storage, read> inp: array<f32>;
@group(0) @binding(1) var<storage, read_write> outp: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 256u + gid.x;
    if (i >= LEN) {
        return;
    }
    let v = inp[i];
    var r = 0.0;
    if (TO_PROXIMITY) {
        // v == v rejects NaN; the upper bound rejects +inf.
        if (v > 0.0 && v < 3.0e38) {
            r = AVG_DEPTH / (v + AVG_DEPTH);
        }
    } else if (v > 0.0 && v <= 1.0) {
        r = AVG_DEPTH / v - AVG_DEPTH;
    }
    outp[i] = r;
}
