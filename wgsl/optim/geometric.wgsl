// Sparse geometric factor between keyframes i and j at one level (DESIGN.md): on a fixed grid of
// pixels x of i (every STEP pixels, starting at STEP / 2), the proximity of the warped point must
// agree with keyframe j's proximity where it lands:
//   p_i = p0_i(x) + J_i(x) c_i,  d = a/p_i - a,  Y = R_ji d K^-1 (x, 1) + t_ji,  x' = pi(Y),
//   r = a / (Y_z + a) - p_j(x'),  p_j = p0_j + J_j c_j sampled bilinearly at x'.
// It couples both codes: row = [dr/dc_i, dr/dc_j] (2 NC values), weight = factor weight x Huber min(1, delta/|r|).
// Invalid samples (proximity outside (0, 1], behind the camera, outside the valid border) get
// r = 0, w = 0, a zero row. Host-prepended constants: H, W, NC, STEP, SW, SH (samples per row /
// column). Per-pair parameters: the uniform `pair` of photometric.wgsl (avg_depth a, delta).
// dispatch (ceil(SW / 16), ceil(SH / 16), 1).

struct Pair {
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    intrinsics: vec4<f32>,
    params: vec4<f32>,
}

@group(0) @binding(0) var<storage, read> p0_i: array<f32>;
@group(0) @binding(1) var<storage, read> jac_i: array<f32>;
@group(0) @binding(2) var<storage, read> code_i: array<f32>;
@group(0) @binding(3) var<storage, read> p0_j: array<f32>;
@group(0) @binding(4) var<storage, read> jac_j: array<f32>;
@group(0) @binding(5) var<storage, read> code_j: array<f32>;
@group(0) @binding(6) var<uniform> pair: Pair;
@group(0) @binding(7) var<storage, read_write> rows: array<f32>;
@group(0) @binding(8) var<storage, read_write> res: array<f32>;
@group(0) @binding(9) var<storage, read_write> wts: array<f32>;

fn prox_j(pix: u32) -> f32 {
    var p = p0_j[pix];
    for (var k = 0u; k < NC; k++) {
        p = fma(jac_j[k * H * W + pix], code_j[k], p);
    }
    return p;
}

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= SW || gid.y >= SH) {
        return;
    }
    let s = gid.y * SW + gid.x;
    let u = STEP / 2u + gid.x * STEP;
    let v = STEP / 2u + gid.y * STEP;
    let pix = v * W + u;
    var p = p0_i[pix];
    for (var k = 0u; k < NC; k++) {
        p = fma(jac_i[k * H * W + pix], code_i[k], p);
    }
    let a = pair.params.x;
    let fx = pair.intrinsics.x;
    let fy = pair.intrinsics.y;
    let cx = pair.intrinsics.z;
    let cy = pair.intrinsics.w;
    let ray = vec3<f32>((f32(u) - cx) / fx, (f32(v) - cy) / fy, 1.0);
    let r_ray = ray * mat3x3<f32>(pair.r0.xyz, pair.r1.xyz, pair.r2.xyz);
    let t = vec3<f32>(pair.r0.w, pair.r1.w, pair.r2.w);
    var valid = p > 0.0 && p <= 1.0;
    let d = a / p - a;
    let y = d * r_ray + t;
    valid = valid && y.z > 1e-6;
    let u2 = fx * y.x / y.z + cx;
    let v2 = fy * y.y / y.z + cy;
    valid = valid && u2 >= 0.0 && v2 >= 0.0 && u2 < f32(W - 1u) && v2 < f32(H - 1u);
    var r = 0.0;
    var w = 0.0;
    var si = 0.0;
    var sj = 0.0;
    var i00 = 0u;
    var fu = 0.0;
    var fv = 0.0;
    if (valid) {
        let x0 = u32(floor(u2));
        let y0 = u32(floor(v2));
        fu = u2 - f32(x0);
        fv = v2 - f32(y0);
        i00 = y0 * W + x0;
        let q00 = prox_j(i00);
        let q01 = prox_j(i00 + 1u);
        let q10 = prox_j(i00 + W);
        let q11 = prox_j(i00 + W + 1u);
        let pj = mix(mix(q00, q01, fu), mix(q10, q11, fu), fv);
        // The bilinear interpolant's own derivatives, so the Jacobian is exact for it.
        let dpj_du = mix(q01 - q00, q11 - q10, fv);
        let dpj_dv = mix(q10 - q00, q11 - q01, fu);
        valid = pj > 0.0 && pj <= 1.0;
        if (valid) {
            let warped = a / (y.z + a);
            r = warped - pj;
            let iz = 1.0 / y.z;
            let du = fx * iz * (r_ray.x - y.x * iz * r_ray.z);
            let dv = fy * iz * (r_ray.y - y.y * iz * r_ray.z);
            let dr_dd = -a / ((y.z + a) * (y.z + a)) * r_ray.z - (dpj_du * du + dpj_dv * dv);
            si = dr_dd * (-a / (p * p));
            sj = -1.0;
            let delta = pair.params.y;
            w = select(delta / abs(r), 1.0, abs(r) <= delta) * pair.params.z;
        } else {
            r = 0.0;
        }
    }
    for (var k = 0u; k < NC; k++) {
        rows[s * 2u * NC + k] = si * jac_i[k * H * W + pix];
        var jj = 0.0;
        if (valid) {
            let b = k * H * W + i00;
            jj = mix(mix(jac_j[b], jac_j[b + 1u], fu), mix(jac_j[b + W], jac_j[b + W + 1u], fu), fv);
        }
        rows[s * 2u * NC + NC + k] = sj * jj;
    }
    res[s] = r;
    wts[s] = w;
}
