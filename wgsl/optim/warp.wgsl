// Shared by the factor kernels (photometric, geometric, reprojection), prepended by the host: the
// per-pair uniform and the warp of a pixel of keyframe i into keyframe j at a given proximity.
// Each factor kernel declares `@group(0) @binding(PAIR_BINDING) var<uniform> pair: Pair;`.

struct Pair {
    // Rotation R_ji, rows; translation t_ji in the w components.
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    // fx, fy, cx, cy at this level.
    intrinsics: vec4<f32>,
    // The proximity constant a.
    avg_depth: f32,
    huber_delta: f32,
    // The factor's weight (multiplies the Huber weight).
    weight: f32,
    // Pixel scale from level 0 to this level (the reprojection factor's keypoints).
    level_scale: f32,
}

struct Warp {
    // The point in j's camera frame and its pixel.
    y: vec3<f32>,
    uv: vec2<f32>,
    // d(pixel in j) / d(depth in i).
    duv_dd: vec2<f32>,
    // d(y) / d(depth in i) = R_ji K^-1 (u, v, 1).
    r_ray: vec3<f32>,
    // Proximity in (0, 1] and the point in front of j's camera.
    ok: bool,
}

// Warps pixel (u, v) of i, at proximity p, into j: d = a/p - a, y = R_ji d K^-1 (u, v, 1) + t_ji.
fn warp(u: f32, v: f32, p: f32) -> Warp {
    let a = pair.avg_depth;
    let fx = pair.intrinsics.x;
    let fy = pair.intrinsics.y;
    let cx = pair.intrinsics.z;
    let cy = pair.intrinsics.w;
    let ray = vec3<f32>((u - cx) / fx, (v - cy) / fy, 1.0);
    // mat3x3 takes columns: with R's rows as columns, ray * m = R ray.
    let r_ray = ray * mat3x3<f32>(pair.r0.xyz, pair.r1.xyz, pair.r2.xyz);
    let t = vec3<f32>(pair.r0.w, pair.r1.w, pair.r2.w);
    let d = a / p - a;
    let y = d * r_ray + t;
    var w: Warp;
    w.ok = p > 0.0 && p <= 1.0 && y.z > 1e-6;
    let iz = 1.0 / y.z;
    w.y = y;
    w.r_ray = r_ray;
    w.uv = vec2<f32>(fx * y.x * iz + cx, fy * y.y * iz + cy);
    w.duv_dd = vec2<f32>(fx * iz * (r_ray.x - y.x * iz * r_ray.z), fy * iz * (r_ray.y - y.y * iz * r_ray.z));
    return w;
}

// Whether a pixel lies inside the bilinear interior [0, W-1) x [0, H-1).
fn inside(uv: vec2<f32>) -> bool {
    return uv.x >= 0.0 && uv.y >= 0.0 && uv.x < f32(W - 1u) && uv.y < f32(H - 1u);
}

// Huber weight of a residual of magnitude n, times the factor weight.
fn robust_weight(n: f32) -> f32 {
    let delta = pair.huber_delta;
    return select(delta / n, 1.0, n <= delta) * pair.weight;
}
