// Point factor of keyframe i at one level: at the keypoints of the SLAM system's points, the
// depth stays where the single-view prediction (code 0) put it:
//   r = bilinear(p0_i + J_i c_i) - bilinear(p0_i) = sum_k c_k bilinear(J_k) at x,
//   dr/dc_i = bilinear(J_i) at x,
// with weight Huber min(1, delta / |r|) x factor weight (proximity units). The network saw these
// points (its sparse-depth input), so its code-0 depth there already carries what the SLAM system
// measured; a code the photometric factor moves under pose error should not move it. (Holding the
// depth to the points' own depths instead fits their noise: weights_tools/MODEL_CARD.md,
// "Session 15".) Keypoints come in level-0 pixels and are scaled to this level by
// u_l = (u + 0.5) s - 0.5 with s = pair.level_scale (the pair's pose is unused); one outside the
// bilinear interior gets a zero row, residual and weight.
// Host-prepended constants: H, W, NC, NP (keypoints), and warp.wgsl (the uniform `pair`, `inside`,
// `robust_weight`).
// Layouts: jac_i [NC, H, W]; keypoints [NP] (u, v); rows [NP, NC]; res, wts [NP].
// dispatch (ceil(NP / 64), 1, 1).


@group(0) @binding(0) var<storage, read> jac_i: array<f32>;
@group(0) @binding(1) var<storage, read> code_i: array<f32>;
@group(0) @binding(2) var<storage, read> keypoints: array<vec2<f32>>;
@group(0) @binding(3) var<uniform> pair: Pair;
@group(0) @binding(4) var<storage, read_write> rows: array<f32>;
@group(0) @binding(5) var<storage, read_write> res: array<f32>;
@group(0) @binding(6) var<storage, read_write> wts: array<f32>;

@compute @workgroup_size(64, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n = gid.x;
    if (n >= NP) {
        return;
    }
    let uv = (keypoints[n] + 0.5) * pair.level_scale - 0.5;
    let valid = inside(uv);
    var i00 = 0u;
    var fu = 0.0;
    var fv = 0.0;
    if (valid) {
        let x0 = u32(floor(uv.x));
        let y0 = u32(floor(uv.y));
        fu = uv.x - f32(x0);
        fv = uv.y - f32(y0);
        i00 = y0 * W + x0;
    }
    var r = 0.0;
    for (var k = 0u; k < NC; k++) {
        var jk = 0.0;
        if (valid) {
            let b = k * H * W + i00;
            jk = mix(mix(jac_i[b], jac_i[b + 1u], fu), mix(jac_i[b + W], jac_i[b + W + 1u], fu), fv);
        }
        rows[n * NC + k] = jk;
        r += jk * code_i[k];
    }
    res[n] = r;
    wts[n] = select(0.0, robust_weight(abs(r)), valid);
}
