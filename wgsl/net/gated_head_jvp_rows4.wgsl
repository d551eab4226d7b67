// gated_head_jvp.wgsl for tangents whose rows are whole vec4s (W % 4 == 0: every level of the
// network), in one pass:
//   out[n, 0, y, x] = sum_c WEIGHT[c] * gate[0, c, y, x] * up(u)[n, c, y, x]
// with `up` PyTorch's bilinear x2 (align_corners=False) and `u` the low-resolution tangents (the
// network folds the head's weights and inner 1x1 conv into the gate, src/net/network.rs).
//
// Each invocation computes the 2 x 8 output block over low-resolution pixels (4 q .. 4 q + 3, j) for
// 4 tangents. Its rows interpolate low-resolution rows j - 1, j, j + 1 (weights 3/4 and 1/4), and
// each row's 6 columns 4 q - 1 .. 4 q + 4 come from one vec4 and the neighbouring vec4s' edge
// components: 9 vec4 loads per tangent and channel for 16 outputs, where gated_head_jvp.wgsl makes
// 36 scalar loads for 4 (lavapipe's storage loads go lane by lane and bound this kernel). The gate
// and the output are read and written as vec4s too. The 8 outputs of a row are kept as its even
// and odd pixels (two named vec4s each; lavapipe runs array-held accumulators far slower).
// Host-prepended constants: N, C, H, W (of u, W % 4 == 0; the output is 2H x 2W), G_COFF,
// G_CSTRIDE (the gate as a channel view, whose offset is a multiple of 4 floats since 2W is).
// dispatch (ceil(W / 64), ceil(H / 4), ceil(N / 4)).

@group(0) @binding(0) var<storage, read> u: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> gate: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read_write> outp: array<vec4<f32>>;

const W4: u32 = W / 4u;

// One low-resolution row's 6 columns: the one left of the vec4, the vec4, the one right of it
// (clamped at the border, where PyTorch's source coordinate is clamped).
struct Row {
    l: f32,
    m: vec4<f32>,
    r: f32,
}

// vec4 index `q` of a row starting at vec4 `row`; `first` / `last`: the strip touches the border.
fn load_row(row: u32, q: u32, first: bool, last: bool) -> Row {
    let m = u[row + q];
    let l = select(u[row + max(q, 1u) - 1u].w, m.x, first);
    let r = select(u[row + min(q + 1u, W4 - 1u)].x, m.w, last);
    return Row(l, m, r);
}

fn mix_rows(a: Row, b: Row, t: f32) -> Row {
    return Row(mix(a.l, b.l, t), mix(a.m, b.m, vec4<f32>(t)), mix(a.r, b.r, t));
}

// A row's upsampled 8 columns: even (2k) = mix(v[k-1], v[k], 3/4), odd (2k+1) = mix(v[k], v[k+1], 1/4).
fn even(v: Row) -> vec4<f32> {
    return mix(vec4<f32>(v.l, v.m.x, v.m.y, v.m.z), v.m, vec4<f32>(0.75));
}
fn odd(v: Row) -> vec4<f32> {
    return mix(v.m, vec4<f32>(v.m.y, v.m.z, v.m.w, v.r), vec4<f32>(0.25));
}

// The 2 x 8 upsampled block of one plane (vec4 `base`): top even, top odd, bottom even, bottom odd.
struct Block {
    te: vec4<f32>,
    to: vec4<f32>,
    be: vec4<f32>,
    bo: vec4<f32>,
}

fn block(base: u32, r0: u32, r1: u32, r2: u32, q: u32, first: bool, last: bool) -> Block {
    let a = load_row(base + r0, q, first, last);
    let b = load_row(base + r1, q, first, last);
    let c = load_row(base + r2, q, first, last);
    let top = mix_rows(a, b, 0.75);
    let bot = mix_rows(b, c, 0.25);
    return Block(even(top), odd(top), even(bot), odd(bot));
}

@compute @workgroup_size(16, 4, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let q = gid.x;
    let j = gid.y;
    if (q >= W4 || j >= H) {
        return;
    }
    let first = q == 0u;
    let last = q + 1u == W4;
    let plane4 = H * W4;
    let r0 = (max(j, 1u) - 1u) * W4;
    let r1 = j * W4;
    let r2 = min(j + 1u, H - 1u) * W4;
    // The block's two output rows start at vec4 o00 and o10 (2 vec4s each).
    let out_w4 = 2u * W4;
    let out_plane4 = 4u * plane4;
    let o00 = 2u * j * out_w4 + 2u * q;
    let o10 = o00 + out_w4;
    // The 4 tangents (past N: the last one, not stored).
    let n0 = gid.z * 4u;
    let step = C * plane4;
    let b0 = min(n0, N - 1u) * step;
    let b1 = min(n0 + 1u, N - 1u) * step;
    let b2 = min(n0 + 2u, N - 1u) * step;
    let b3 = min(n0 + 3u, N - 1u) * step;
    var te0 = vec4<f32>(0.0);
    var to0 = vec4<f32>(0.0);
    var be0 = vec4<f32>(0.0);
    var bo0 = vec4<f32>(0.0);
    var te1 = vec4<f32>(0.0);
    var to1 = vec4<f32>(0.0);
    var be1 = vec4<f32>(0.0);
    var bo1 = vec4<f32>(0.0);
    var te2 = vec4<f32>(0.0);
    var to2 = vec4<f32>(0.0);
    var be2 = vec4<f32>(0.0);
    var bo2 = vec4<f32>(0.0);
    var te3 = vec4<f32>(0.0);
    var to3 = vec4<f32>(0.0);
    var be3 = vec4<f32>(0.0);
    var bo3 = vec4<f32>(0.0);
    for (var c = 0u; c < C; c++) {
        let gb = (G_COFF + c) * out_plane4;
        let wc = weight[c];
        let t0 = gate[gb + o00];
        let t1 = gate[gb + o00 + 1u];
        let d0 = gate[gb + o10];
        let d1 = gate[gb + o10 + 1u];
        let gte = wc * vec4<f32>(t0.x, t0.z, t1.x, t1.z);
        let gto = wc * vec4<f32>(t0.y, t0.w, t1.y, t1.w);
        let gbe = wc * vec4<f32>(d0.x, d0.z, d1.x, d1.z);
        let gbo = wc * vec4<f32>(d0.y, d0.w, d1.y, d1.w);
        let cb = c * plane4;
        let k0 = block(b0 + cb, r0, r1, r2, q, first, last);
        te0 = fma(gte, k0.te, te0);
        to0 = fma(gto, k0.to, to0);
        be0 = fma(gbe, k0.be, be0);
        bo0 = fma(gbo, k0.bo, bo0);
        let k1 = block(b1 + cb, r0, r1, r2, q, first, last);
        te1 = fma(gte, k1.te, te1);
        to1 = fma(gto, k1.to, to1);
        be1 = fma(gbe, k1.be, be1);
        bo1 = fma(gbo, k1.bo, bo1);
        let k2 = block(b2 + cb, r0, r1, r2, q, first, last);
        te2 = fma(gte, k2.te, te2);
        to2 = fma(gto, k2.to, to2);
        be2 = fma(gbe, k2.be, be2);
        bo2 = fma(gbo, k2.bo, bo2);
        let k3 = block(b3 + cb, r0, r1, r2, q, first, last);
        te3 = fma(gte, k3.te, te3);
        to3 = fma(gto, k3.to, to3);
        be3 = fma(gbe, k3.be, be3);
        bo3 = fma(gbo, k3.bo, bo3);
    }
    for (var k = 0u; k < 4u; k++) {
        let n = n0 + k;
        if (n >= N) {
            break;
        }
        var b = Block(te0, to0, be0, bo0);
        if (k == 1u) {
            b = Block(te1, to1, be1, bo1);
        } else if (k == 2u) {
            b = Block(te2, to2, be2, bo2);
        } else if (k == 3u) {
            b = Block(te3, to3, be3, bo3);
        }
        // Even and odd pixels back into row order.
        let o = n * out_plane4;
        outp[o + o00] = vec4<f32>(b.te.x, b.to.x, b.te.y, b.to.y);
        outp[o + o00 + 1u] = vec4<f32>(b.te.z, b.to.z, b.te.w, b.to.w);
        outp[o + o10] = vec4<f32>(b.be.x, b.bo.x, b.be.y, b.bo.y);
        outp[o + o10 + 1u] = vec4<f32>(b.be.z, b.bo.z, b.be.w, b.bo.w);
    }
}
