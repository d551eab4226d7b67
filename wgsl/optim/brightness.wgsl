// The photometric factor's affine brightness of a pair, I_i ~ alpha I_j(x') + beta, fitted on the
// samples the pair shares at keyframe i's current code (DSO's affine brightness; a camera's
// exposure and gain change between keyframes, and a residual in intensity cannot tell that from
// depth). The samples and their warp are photometric.wgsl's, on a grid of spacing STEP (the
// factor's, or coarser: the fit needs far fewer samples than the factor): valid where the
// proximity is in (0, 1] and the warp lands in front of j and inside its bilinear interior.
// Two entry points:
// - `sample`, one invocation per grid sample: samples_j[g] = I_j(x') (bilinear), -1 where not valid;
// - `fit`, one workgroup of 256 invocations striding over the samples: PASSES fits in turn, the
//   first with unit weights, each later one with the Cauchy weights 1 / (1 + (r / delta)^2) of the
//   residuals r = I_i - alpha I_j - beta of the fit before it (delta: the pair's Huber threshold),
//   so occlusions and specular spots do not pull the fit (Huber weights left a bias of 2-3% in
//   alpha with 5% of the pixels occluded). Each fit minimises sum w r^2 + PRIOR N (alpha - 1)^2
//   (N = sum w), whose solution is
//     alpha = (cov + PRIOR) / (var + PRIOR),  beta = mean_i - alpha mean_j
//   (weighted moments of I_j and I_i), so a pair with little texture keeps alpha near 1; alpha is
//   then clamped to [ALPHA_MIN, ALPHA_MAX]. Less than MIN_WEIGHT of weight: alpha 1, beta 0. The
//   sums are reduced in workgroup memory.
// Host-prepended constants: H, W, NC, STEP, SW, SH, PASSES, MIN_WEIGHT, PRIOR, ALPHA_MIN,
// ALPHA_MAX, and warp.wgsl, sample_grid.wgsl, decode_sum.wgsl for keyframe i, image_j.wgsl.
// Layouts: img_i, img_j [3, H, W] (channel 0: intensity); p0_i [H, W]; jac_i [NC, H, W];
// out [2] = (alpha, beta); samples_j [SH * SW]. dispatch: `sample` (ceil(SW / 16), ceil(SH / 16), 1),
// `fit` (1, 1, 1).

@group(0) @binding(0) var<storage, read> img_i: array<f32>;
@group(0) @binding(1) var<storage, read> img_j: array<f32>;
@group(0) @binding(2) var<storage, read> p0_i: array<f32>;
@group(0) @binding(3) var<storage, read> jac_i: array<f32>;
@group(0) @binding(4) var<storage, read> code_i: array<f32>;
@group(0) @binding(5) var<uniform> pair: Pair;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;
@group(0) @binding(7) var<storage, read_write> samples_j: array<f32>;

const WG: u32 = 256u;
// Sums of w, w x, w y, w x^2, w x y (x = I_j(x'), y = I_i(x)) per invocation, then reduced.
var<workgroup> sums: array<array<f32, 5>, WG>;
var<workgroup> fit_now: vec2<f32>;

@compute @workgroup_size(16, 16, 1)
fn sample(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= SW || gid.y >= SH) {
        return;
    }
    let uv = grid_pixel(gid.xy);
    let wp = warp(f32(uv.x), f32(uv.y), prox_i(uv.y * W + uv.x));
    var x = -1.0;
    if (wp.ok && inside(wp.uv)) {
        x = bilinear(0u, wp.uv.x, wp.uv.y);
    }
    samples_j[gid.y * SW + gid.x] = x;
}

@compute @workgroup_size(256, 1, 1)
fn fit(@builtin(local_invocation_index) lid: u32) {
    if (lid == 0u) {
        fit_now = vec2<f32>(1.0, 0.0);
    }
    workgroupBarrier();
    for (var fit_pass = 0u; fit_pass < PASSES; fit_pass++) {
        let alpha = fit_now.x;
        let beta = fit_now.y;
        // Named accumulators: lavapipe runs array-held ones much slower.
        var s0 = 0.0;
        var s1 = 0.0;
        var s2 = 0.0;
        var s3 = 0.0;
        var s4 = 0.0;
        for (var g = lid; g < SW * SH; g += WG) {
            let x = samples_j[g];
            if (x < 0.0) {
                continue;
            }
            let uv = grid_pixel(vec2<u32>(g % SW, g / SW));
            let y = img_i[uv.y * W + uv.x];
            var w = 1.0;
            if (fit_pass > 0u) {
                let r = (y - alpha * x - beta) / pair.huber_delta;
                w = 1.0 / (1.0 + r * r);
            }
            s0 += w;
            s1 += w * x;
            s2 += w * y;
            s3 += w * x * x;
            s4 += w * x * y;
        }
        sums[lid] = array<f32, 5>(s0, s1, s2, s3, s4);
        workgroupBarrier();
        for (var half = WG / 2u; half > 0u; half = half / 2u) {
            if (lid < half) {
                for (var k = 0u; k < 5u; k++) {
                    sums[lid][k] += sums[lid + half][k];
                }
            }
            workgroupBarrier();
        }
        if (lid == 0u) {
            let t = sums[0];
            if (t[0] < MIN_WEIGHT) {
                fit_now = vec2<f32>(1.0, 0.0);
            } else {
                let mx = t[1] / t[0];
                let my = t[2] / t[0];
                let var_x = max(t[3] / t[0] - mx * mx, 0.0);
                let cov = t[4] / t[0] - mx * my;
                let a = clamp((cov + PRIOR) / (var_x + PRIOR), ALPHA_MIN, ALPHA_MAX);
                fit_now = vec2<f32>(a, my - a * mx);
            }
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        out[0] = fit_now.x;
        out[1] = fit_now.y;
    }
}
