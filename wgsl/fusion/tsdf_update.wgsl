// The TSDF update of one voxel (DEVELOPERS.md, "Fusion"), shared by the dense grid (tsdf.wgsl) and
// the voxel-block volume (tsdf_blocks.wgsl), which are appended to this file. For a voxel centre
// (world): X = R_cw centre + t_cw; nothing when X_z <= 0; pixel = nearest to pi(X); nothing when
// outside, when the depth there is not > 0 and finite, or when the weight is 0; sdf = d - X_z;
// nothing when sdf < -truncation (occluded); tsdf = min(sdf / truncation, 1); the sums change by
// sign * (w * tsdf, w, w * intensity), sign = +1 to integrate, -1 to remove the same map again
// (intensity: the gray image at that pixel, 0 where not finite). Intensity follows the same sum
// rule as the distance so that removal stays exact.
// Host-prepended constants: W, H, HAS_WEIGHT (0/1) and the kernel's own.

struct Integration {
    // World-to-camera rotation rows, translation in w.
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    // fx, fy, cx, cy of the depth map.
    intrinsics: vec4<f32>,
    // Grid origin (world, metres), voxel size.
    origin_voxel: vec4<f32>,
    // Metres.
    truncation: f32,
    // +1 integrates, -1 removes the same map again.
    sign: f32,
    // The integration's number (tsdf_blocks.wgsl's stamps; never 0).
    frame: u32,
    unused: f32,
}

@group(0) @binding(0) var<storage, read> depth: array<f32>;     // [H, W] metres
@group(0) @binding(1) var<storage, read> weight: array<f32>;    // [H, W] (read when HAS_WEIGHT == 1)
@group(0) @binding(2) var<uniform> integ: Integration;
@group(0) @binding(3) var<storage, read> gray: array<f32>;      // [H, W] in [0, 1]

// The change of voxel v's sums (v in voxel units from the origin): (w * tsdf, w, w * intensity),
// (0, 0, 0) when it is not updated.
fn voxel_update(v: vec3<f32>) -> vec3<f32> {
    let centre = integ.origin_voxel.xyz + (v + vec3<f32>(0.5)) * integ.origin_voxel.w;
    let pc = vec4<f32>(centre, 1.0);
    let x = vec3<f32>(dot(integ.r0, pc), dot(integ.r1, pc), dot(integ.r2, pc));
    if (x.z <= 0.0) {
        return vec3<f32>(0.0);
    }
    let k = integ.intrinsics;
    let u = round(k.x * x.x / x.z + k.z);
    let vv = round(k.y * x.y / x.z + k.w);
    if (!(u >= 0.0 && vv >= 0.0 && u < f32(W) && vv < f32(H))) {
        return vec3<f32>(0.0);
    }
    let pix = u32(vv) * W + u32(u);
    let d = depth[pix];
    if (!(d > 0.0 && d < 3.0e38)) {
        return vec3<f32>(0.0);
    }
    var w = 1.0;
    if (HAS_WEIGHT == 1u) {
        w = weight[pix];
    }
    if (!(w > 0.0 && w < 3.0e38)) {
        return vec3<f32>(0.0);
    }
    let truncation = integ.truncation;
    let sdf = d - x.z;
    if (sdf < -truncation) {
        return vec3<f32>(0.0);
    }
    let tsdf = min(sdf / truncation, 1.0);
    var intensity = gray[pix];
    if (!(abs(intensity) < 3.0e38)) {
        intensity = 0.0;
    }
    return integ.sign * vec3<f32>(w * tsdf, w, w * intensity);
}
