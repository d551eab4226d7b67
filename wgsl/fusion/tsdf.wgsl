// TSDF integration of one depth map into a dense voxel grid (DEVELOPERS.md, "Fusion").
// Voxel (x, y, z) has centre origin + (x + 0.5, y + 0.5, z + 0.5) * voxel and stores the sums
// (sum w * tsdf, sum w). Per voxel: X = R_cw centre + t_cw; skip when X_z <= 0; pixel = nearest to
// pi(X); skip when outside, when the depth there is not > 0 and finite, or when the weight is 0;
// sdf = d - X_z; skip when sdf < -truncation (occluded); tsdf = min(sdf / truncation, 1);
// sums += sign * (w * tsdf, w), sign = +1 to integrate, -1 to remove the same map again.
// One invocation per voxel, so updates are race-free and deterministic.
// Host-prepended constants: NX, NY, NZ, W, H, HAS_WEIGHT (0/1).

struct Integration {
    // World-to-camera rotation rows, translation in w.
    r0: vec4<f32>,
    r1: vec4<f32>,
    r2: vec4<f32>,
    // fx, fy, cx, cy of the depth map.
    intrinsics: vec4<f32>,
    // Grid origin (world, metres), voxel size.
    origin_voxel: vec4<f32>,
    // truncation (m), sign (+1 / -1), unused, unused.
    params: vec4<f32>,
}

@group(0) @binding(0) var<storage, read> depth: array<f32>;     // [H, W] metres
@group(0) @binding(1) var<storage, read> weight: array<f32>;    // [H, W] (read when HAS_WEIGHT == 1)
@group(0) @binding(2) var<uniform> integ: Integration;
@group(0) @binding(3) var<storage, read_write> voxels: array<vec2<f32>>; // [NZ, NY, NX]

@compute @workgroup_size(8, 8, 4)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= NX || gid.y >= NY || gid.z >= NZ) {
        return;
    }
    let voxel = integ.origin_voxel.w;
    let centre = integ.origin_voxel.xyz + (vec3<f32>(gid) + vec3<f32>(0.5)) * voxel;
    let pc = vec4<f32>(centre, 1.0);
    let x = vec3<f32>(dot(integ.r0, pc), dot(integ.r1, pc), dot(integ.r2, pc));
    if (x.z <= 0.0) {
        return;
    }
    let k = integ.intrinsics;
    let u = round(k.x * x.x / x.z + k.z);
    let v = round(k.y * x.y / x.z + k.w);
    if (!(u >= 0.0 && v >= 0.0 && u < f32(W) && v < f32(H))) {
        return;
    }
    let pix = u32(v) * W + u32(u);
    let d = depth[pix];
    if (!(d > 0.0 && d < 3.0e38)) {
        return;
    }
    var w = 1.0;
    if (HAS_WEIGHT == 1u) {
        w = weight[pix];
    }
    if (!(w > 0.0 && w < 3.0e38)) {
        return;
    }
    let truncation = integ.params.x;
    let sdf = d - x.z;
    if (sdf < -truncation) {
        return;
    }
    let tsdf = min(sdf / truncation, 1.0);
    let s = integ.params.y;
    let i = (gid.z * NY + gid.y) * NX + gid.x;
    voxels[i] = voxels[i] + s * vec2<f32>(w * tsdf, w);
}
