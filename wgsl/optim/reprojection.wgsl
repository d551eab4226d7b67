// Reprojection factor between keyframes i and j at one level: for each matched keypoint (the same
// landmark observed in both), keyframe i's depth at its keypoint, warped into j, must land on its
// keypoint in j:
//   p = bilinear(p0_i + J_i c_i) at x_i,  d = a/p - a,  Y = R_ji d K^-1 (x_i, 1) + t_ji,
//   r = pi(Y) - x_j  (2 residuals, pixels of this level),
//   dr/dc_i = dpi/dY . R_ji K^-1 (x_i, 1) . (-a/p^2) . bilinear(J_i) at x_i,
// one Huber weight min(1, delta / |r|) (on the 2-D error) x factor weight for both residuals.
// Matches are given in level-0 pixels (u_i, v_i, u_j, v_j) and scaled to this level by
// u_l = (u + 0.5) s - 0.5 with s = pair.level_scale. Matches whose keypoint in i is outside the
// bilinear interior, whose proximity is invalid or whose warp lands behind the camera get zero
// rows, residuals and weights. Host-prepended constants: H, W, NC, NM (matches), warp.wgsl and
// decode_sum.wgsl for keyframe i.
// Layouts: matches [NM, 4]; rows [2 NM, NC]; res, wts [2 NM]. dispatch (ceil(NM / 64), 1, 1).


@group(0) @binding(0) var<storage, read> p0_i: array<f32>;
@group(0) @binding(1) var<storage, read> jac_i: array<f32>;
@group(0) @binding(2) var<storage, read> code_i: array<f32>;
@group(0) @binding(3) var<storage, read> matches: array<vec4<f32>>;
@group(0) @binding(4) var<uniform> pair: Pair;
@group(0) @binding(5) var<storage, read_write> rows: array<f32>;
@group(0) @binding(6) var<storage, read_write> res: array<f32>;
@group(0) @binding(7) var<storage, read_write> wts: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let m = gid.x;
    if (m >= NM) {
        return;
    }
    let sc = pair.level_scale;
    let mt = matches[m];
    let ui = (mt.x + 0.5) * sc - 0.5;
    let vi = (mt.y + 0.5) * sc - 0.5;
    let uvj = (mt.zw + 0.5) * sc - 0.5;
    var valid = inside(vec2<f32>(ui, vi));
    var s = vec2<f32>(0.0);
    var r = vec2<f32>(0.0);
    var w = 0.0;
    var i00 = 0u;
    var fu = 0.0;
    var fv = 0.0;
    if (valid) {
        let x0 = u32(floor(ui));
        let y0 = u32(floor(vi));
        fu = ui - f32(x0);
        fv = vi - f32(y0);
        i00 = y0 * W + x0;
        let p = mix(mix(prox_i(i00), prox_i(i00 + 1u), fu), mix(prox_i(i00 + W), prox_i(i00 + W + 1u), fu), fv);
        let wp = warp(ui, vi, p);
        valid = wp.ok;
        if (valid) {
            r = wp.uv - uvj;
            s = wp.duv_dd * (-pair.avg_depth / (p * p));
            w = robust_weight(length(r));
        }
    }
    for (var k = 0u; k < NC; k++) {
        var jk = 0.0;
        if (valid) {
            let b = k * H * W + i00;
            jk = mix(mix(jac_i[b], jac_i[b + 1u], fu), mix(jac_i[b + W], jac_i[b + W + 1u], fu), fv);
        }
        rows[(2u * m) * NC + k] = s.x * jk;
        rows[(2u * m + 1u) * NC + k] = s.y * jk;
    }
    res[2u * m] = r.x;
    res[2u * m + 1u] = r.y;
    wts[2u * m] = w;
    wts[2u * m + 1u] = w;
}
