// Sparse geometric factor between keyframes i and j at one level (DESIGN.md): on a fixed grid of
// pixels x of i (every STEP pixels, starting at STEP / 2), the proximity of the warped point must
// agree with keyframe j's proximity where it lands:
//   p_i = p0_i(x) + J_i(x) c_i,  d = a/p_i - a,  Y = R_ji d K^-1 (x, 1) + t_ji,  x' = pi(Y),
//   r = a / (Y_z + a) - p_j(x'),  p_j = p0_j + J_j c_j sampled bilinearly at x'.
// It couples both codes: row = [dr/dc_i, dr/dc_j] (2 NC values), weight = factor weight x Huber min(1, delta/|r|).
// Invalid samples (proximity outside (0, 1], behind the camera, outside the valid border) get
// r = 0, w = 0, a zero row.
// KEEP_ENERGY (DSO's rule, as photometric.wgsl's): the samples are those valid at the level's
// first system (state[3] == 0, step_control.wgsl). One of them that is not valid now keeps its
// energy at the accepted codes, e_lin, as a constant (r = sqrt(e_lin), w = 1, a zero row), so that
// no step lowers the cost by moving samples out of the image or the proximity range; one outside
// the set gets r = 0, w = 0 even where it is valid now. Every sample writes its energy now (w r^2,
// or e_lin; -1 outside the set) to `trial`; when step control kept the last step (state[2] == 1)
// the energies of that step, still in `trial`, first become e_lin.
// UNCERTAINTY: the weight also divides by the residual's variance under the network's depth
// uncertainty, relative to a proximity noise SIGMA2:
//   w *= SIGMA2 / (SIGMA2 + 2 (si b_i)^2 + 2 b_j^2),
// with si = dr/dp_i, b_i = exp(logb_i) at x and b_j = exp(logb_j) bilinear at x' (Laplace scales of
// the two proximities, variance 2 b^2 each). The codes cannot explain either map's own error there,
// so where the network is unsure (depth edges, far surfaces) the factor asks less agreement.
// Host-prepended constants: H, W, NC, STEP, SW, SH (samples per row / column), KEEP_ENERGY,
// UNCERTAINTY (bool), SIGMA2 (f32), and warp.wgsl (the uniform `pair`, the warp), sample_grid.wgsl,
// decode_sum.wgsl for keyframes i and j, and energy.wgsl (`accepted_energy`).
// dispatch (ceil(SW / 16), ceil(SH / 16), 1).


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
@group(0) @binding(10) var<storage, read_write> e_lin: array<f32>;
@group(0) @binding(11) var<storage, read_write> trial: array<f32>;
@group(0) @binding(12) var<storage, read> state: array<f32>;
@group(0) @binding(13) var<storage, read> logb_i: array<f32>;
@group(0) @binding(14) var<storage, read> logb_j: array<f32>;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= SW || gid.y >= SH) {
        return;
    }
    let s = gid.y * SW + gid.x;
    let uv = grid_pixel(gid.xy);
    let u = uv.x;
    let v = uv.y;
    let pix = v * W + u;
    let p = prox_i(pix);
    let wp = warp(f32(u), f32(v), p);
    var valid = wp.ok && inside(wp.uv);
    var r = 0.0;
    var w = 0.0;
    var si = 0.0;
    var sj = 0.0;
    var i00 = 0u;
    var fu = 0.0;
    var fv = 0.0;
    if (valid) {
        let x0 = u32(floor(wp.uv.x));
        let y0 = u32(floor(wp.uv.y));
        fu = wp.uv.x - f32(x0);
        fv = wp.uv.y - f32(y0);
        i00 = y0 * W + x0;
        let q00 = prox_j(i00);
        let q01 = prox_j(i00 + 1u);
        let q10 = prox_j(i00 + W);
        let q11 = prox_j(i00 + W + 1u);
        let pj = mix(mix(q00, q01, fu), mix(q10, q11, fu), fv);
        // The bilinear interpolant's own derivatives, so the Jacobian is exact for it.
        let dpj = vec2<f32>(mix(q01 - q00, q11 - q10, fv), mix(q10 - q00, q11 - q01, fu));
        valid = pj > 0.0 && pj <= 1.0;
        if (valid) {
            let a = pair.avg_depth;
            r = a / (wp.y.z + a) - pj;
            let dr_dd = -a / ((wp.y.z + a) * (wp.y.z + a)) * wp.r_ray.z - dot(dpj, wp.duv_dd);
            si = dr_dd * (-a / (p * p));
            sj = -1.0;
            w = robust_weight(abs(r));
            if (UNCERTAINTY) {
                let bi = exp(logb_i[pix]);
                let bj = mix(mix(exp(logb_j[i00]), exp(logb_j[i00 + 1u]), fu), mix(exp(logb_j[i00 + W]), exp(logb_j[i00 + W + 1u]), fu), fv);
                w *= SIGMA2 / (SIGMA2 + 2.0 * (si * bi) * (si * bi) + 2.0 * bj * bj);
            }
        }
    }
    if (KEEP_ENERGY) {
        let lin = accepted_energy(s, valid);
        if (lin < 0.0) {
            // Outside the level's set: no row, no energy.
            valid = false;
            si = 0.0;
            r = 0.0;
            w = 0.0;
            trial[s] = -1.0;
        } else if (!valid) {
            r = sqrt(lin);
            w = 1.0;
            trial[s] = lin;
        } else {
            trial[s] = w * r * r;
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
