// 2x2 box downsampling (pyramid level l -> l+1), NCHW f32, output (H/2, W/2) rounded down.
// With MASKED = true a sample <= 0 counts as missing (depth, proximity): the output is the mean of
// the valid samples of the 2x2 block, 0 when none is valid.
// Host-prepended constants: NC (= N * C), H, W (input), MASKED. dispatch (ceil(WO/16), ceil(HO/16), NC).

@group(0) @binding(0) var<storage, read> inp: array<f32>;
@group(0) @binding(1) var<storage, read_write> outp: array<f32>;

const HO: u32 = H / 2u;
const WO: u32 = W / 2u;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x = gid.x;
    let y = gid.y;
    if (x >= WO || y >= HO) {
        return;
    }
    let ib = gid.z * H * W + 2u * y * W + 2u * x;
    let s = vec4<f32>(inp[ib], inp[ib + 1u], inp[ib + W], inp[ib + W + 1u]);
    var v: f32;
    if (MASKED) {
        let valid = vec4<f32>(s > vec4<f32>(0.0));
        let count = dot(valid, vec4<f32>(1.0));
        v = select(0.0, dot(s, valid) / max(count, 1.0), count > 0.0);
    } else {
        v = 0.25 * (s.x + s.y + s.z + s.w);
    }
    outp[gid.z * HO * WO + y * WO + x] = v;
}
