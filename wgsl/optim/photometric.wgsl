// Photometric factor between keyframes i and j at one pyramid level (DESIGN.md, "Multi-view
// optimisation"), per pixel x of keyframe i on a grid with spacing STEP starting at STEP / 2
// (STEP = 1: every pixel):
//   p = p0_i(x) + J_i(x) c_i,  d = a/p - a,  Y = R_ji d K^-1 (x, 1) + t_ji,  x' = pi(Y),
//   e = I_i(x) - I_j(x')  (bilinear),  de/dc_i = -(grad I_j(x') . dpi/dY . R_ji K^-1 (x, 1)) (-a/p^2) J_i(x)
// with weight w = factor weight x Huber min(1, delta / |e|). Pixels whose proximity is outside (0, 1], whose warp
// lands behind the camera or outside the valid border of I_j (bilinear neighbours inside) get
// e = 0, w = 0 and a zero row: the residual vector keeps one entry per grid sample, in raster order.
// MERGE (the pairs of one keyframe i, which share its Jacobian, summed per sample so that one
// reduction serves them all): rows then holds the planes [D | W | G | C] of the SW SH samples, with
// W = sum w s^2, G = sum w s e, C = sum w e^2 over the pairs (s = de/dp, so the rows would be s J_i):
// the FIRST pair writes W, G, C, later ones add to them, and the FINAL one writes res = G / W
// (0 where W = 0), wts = W and D = C - G^2 / W (C where W = 0): the inputs of
// normal_equations.wgsl's gram flavour, whose system is the sum of the pairs' systems.
// KEEP_ENERGY (MERGE only; DSO's rule): the samples are those valid at the level's first system
// (state[3] == 0, step_control.wgsl), fixed for the level, so that the cost compares like with
// like. One of them that is not valid now keeps the energy it had at the accepted codes, e_lin, as
// a constant in C (no row): no step lowers the cost by pushing samples out of the image or the
// proximity range. Every sample writes its energy now (w e^2, or e_lin; -1 for a sample outside
// the set) to `trial`; when step control kept the last step (state[2] == 1) the energies of that
// step, still in `trial`, first become e_lin.
// UNCERTAINTY: the weight also divides by the residual's variance relative to the image noise
// SIGMA2: w *= SIGMA2 / (SIGMA2 + 2 (s b)^2 + PIXEL2 |grad I_j(x')|^2), with b = exp(logb_i) the
// Laplace scale of keyframe i's proximity (variance 2 b^2) and PIXEL2 the variance of a
// misregistration in pixels (pose error). The code cannot explain each pixel's own depth error, nor
// the fixed poses' error, so both are noise to the code's estimate: a pixel's information w s^2 is
// then at most SIGMA2 / (2 b^2), and no few steep-gradient pixels steer the code (with PIXEL2 it is
// DSO's gradient-dependent weight).
// BRIGHTNESS: j's intensity is modelled as alpha I_j + beta (brightness.wgsl fits them per pair),
// so e = I_i(x) - (alpha I_j(x') + beta), and the gradient in de/dc_i and in the misregistration
// term is the modelled image's, alpha grad I_j.
// Host-prepended constants: H, W, NC (code size), STEP, SW, SH (samples per row / column), MERGE,
// FIRST, FINAL, KEEP_ENERGY, UNCERTAINTY, BRIGHTNESS (bool), SIGMA2, PIXEL2 (f32), and warp.wgsl
// (the uniform `pair`, the warp), sample_grid.wgsl, decode_sum.wgsl for keyframe i, image_j.wgsl
// (`bilinear`) and energy.wgsl (`accepted_energy`).
// Layouts: img_i, img_j [3, H, W] = (I, dI/du, dI/dv) from sobel.wgsl; p0_i, logb_i [H, W]; jac_i
// [NC, H, W]; rows [SH * SW, NC]; res, wts [SH * SW]; brightness [2] = (alpha, beta).
// dispatch (ceil(SW / 16), ceil(SH / 16), 1).


@group(0) @binding(0) var<storage, read> img_i: array<f32>;
@group(0) @binding(1) var<storage, read> img_j: array<f32>;
@group(0) @binding(2) var<storage, read> p0_i: array<f32>;
@group(0) @binding(3) var<storage, read> jac_i: array<f32>;
@group(0) @binding(4) var<storage, read> code_i: array<f32>;
@group(0) @binding(5) var<uniform> pair: Pair;
@group(0) @binding(6) var<storage, read_write> rows: array<f32>;
@group(0) @binding(7) var<storage, read_write> res: array<f32>;
@group(0) @binding(8) var<storage, read_write> wts: array<f32>;
@group(0) @binding(9) var<storage, read_write> e_lin: array<f32>;
@group(0) @binding(10) var<storage, read_write> trial: array<f32>;
@group(0) @binding(11) var<storage, read> state: array<f32>;
@group(0) @binding(12) var<storage, read> logb_i: array<f32>;
@group(0) @binding(13) var<storage, read> brightness: array<f32>;

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= SW || gid.y >= SH) {
        return;
    }
    let s_out = gid.y * SW + gid.x;
    let uv = grid_pixel(gid.xy);
    let u = uv.x;
    let v = uv.y;
    let pix = v * W + u;
    let p = prox_i(pix);
    let wp = warp(f32(u), f32(v), p);
    let valid = wp.ok && inside(wp.uv);
    var e = 0.0;
    var w = 0.0;
    var s = 0.0;
    if (valid) {
        var alpha = 1.0;
        var beta = 0.0;
        if (BRIGHTNESS) {
            alpha = brightness[0];
            beta = brightness[1];
        }
        e = img_i[pix] - (alpha * bilinear(0u, wp.uv.x, wp.uv.y) + beta);
        let grad = alpha * vec2<f32>(bilinear(1u, wp.uv.x, wp.uv.y), bilinear(2u, wp.uv.x, wp.uv.y));
        // de/dp = -(grad . dx'/dd) . dd/dp, dd/dp = -a / p^2
        s = dot(grad, wp.duv_dd) * pair.avg_depth / (p * p);
        w = robust_weight(abs(e));
        if (UNCERTAINTY) {
            let sb = s * exp(logb_i[pix]);
            w *= SIGMA2 / (SIGMA2 + 2.0 * sb * sb + PIXEL2 * dot(grad, grad));
        }
    }
    if (MERGE) {
        let m = SW * SH;
        var sum_w = w * s * s;
        var sum_g = w * s * e;
        var sum_c = w * e * e;
        if (KEEP_ENERGY) {
            let lin = accepted_energy(s_out, valid);
            if (lin < 0.0) {
                // Outside the level's set: no row, no energy.
                sum_w = 0.0;
                sum_g = 0.0;
                sum_c = 0.0;
                trial[s_out] = -1.0;
            } else {
                if (!valid) {
                    sum_c = lin;
                }
                trial[s_out] = sum_c;
            }
        }
        if (!FIRST) {
            sum_w += rows[m + s_out];
            sum_g += rows[2u * m + s_out];
            sum_c += rows[3u * m + s_out];
        }
        if (FINAL) {
            var r = 0.0;
            var d = sum_c;
            if (sum_w > 0.0) {
                r = sum_g / sum_w;
                d = sum_c - sum_g * r;
            }
            rows[s_out] = d;
            res[s_out] = r;
            wts[s_out] = sum_w;
        } else {
            rows[m + s_out] = sum_w;
            rows[2u * m + s_out] = sum_g;
            rows[3u * m + s_out] = sum_c;
        }
        return;
    }
    for (var k = 0u; k < NC; k++) {
        rows[s_out * NC + k] = s * jac_i[k * H * W + pix];
    }
    res[s_out] = e;
    wts[s_out] = w;
}
