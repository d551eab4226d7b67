// Bilinear x2 upsampling (PyTorch F.interpolate, align_corners=False) of an input of even width,
// NCHW f32, the output rows written as vec4s. Host-prepended constants: N, C, H, W (input), the
// channel views IN_COFF/IN_CSTRIDE, OUT_COFF/OUT_CSTRIDE (the output's per-channel plane, 4 H W, is
// whole vec4s since W is even).

@group(0) @binding(0) var<storage, read> inp: array<f32>;
@group(0) @binding(1) var<storage, read_write> outp: array<vec4<f32>>;

// Bilinear, even W: one invocation per 2 input pixels (2i, 2i + 1) of input row j writes the 4x2
// output block over them (two vec4s). At x2 all 8 outputs interpolate the 3x4 input neighbourhood
// with weights 1/4 and 3/4, so it loads 12 values instead of 32 (lavapipe's loads go lane by
// lane). Where PyTorch clamps the source coordinate, the clamped neighbour repeats a value and the
// two weights fall on it. dispatch (ceil(W / 2 / 16), ceil(H / 16), N * C).
@compute @workgroup_size(16, 16, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x * 2u;
    let j = gid.y;
    if (i >= W || j >= H) {
        return;
    }
    let n = gid.z / C;
    let c = gid.z % C;
    let ib = (n * IN_CSTRIDE + IN_COFF + c) * H * W;
    let ob = (n * OUT_CSTRIDE + OUT_COFF + c) * 4u * H * W;
    let c0 = max(i, 1u) - 1u;
    let c3 = min(i + 2u, W - 1u);
    let r0 = ib + (max(j, 1u) - 1u) * W;
    let r1 = ib + j * W;
    let r2 = ib + min(j + 1u, H - 1u) * W;
    let a = vec4<f32>(inp[r0 + c0], inp[r0 + i], inp[r0 + i + 1u], inp[r0 + c3]);
    let b = vec4<f32>(inp[r1 + c0], inp[r1 + i], inp[r1 + i + 1u], inp[r1 + c3]);
    let d = vec4<f32>(inp[r2 + c0], inp[r2 + i], inp[r2 + i + 1u], inp[r2 + c3]);
    // output rows 2j (mix(j - 1, j, 3/4)) and 2j + 1 (mix(j, j + 1, 1/4))
    let top = mix(a, b, vec4<f32>(0.75));
    let bot = mix(b, d, vec4<f32>(0.25));
    // output columns 2i .. 2i + 3: mix(c0, i, 3/4), mix(i, i + 1, 1/4), mix(i, i + 1, 3/4), mix(i + 1, c3, 1/4)
    let lo = vec4<f32>(0.75, 0.25, 0.75, 0.25);
    let row = ob + 2u * j * 2u * W + 2u * i;
    outp[row / 4u] = mix(vec4<f32>(top.x, top.y, top.y, top.z), vec4<f32>(top.y, top.z, top.z, top.w), lo);
    outp[(row + 2u * W) / 4u] = mix(vec4<f32>(bot.x, bot.y, bot.y, bot.z), vec4<f32>(bot.y, bot.z, bot.z, bot.w), lo);
}
