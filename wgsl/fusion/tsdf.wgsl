// Dense-grid TSDF integration (after tsdf_update.wgsl): voxel (x, y, z) of NX x NY x NZ, centre at
// origin + (x + 0.5, y + 0.5, z + 0.5) * voxel, sums (sum w * tsdf, sum w) and, in its own
// buffer (so that each binding stays within the device's limit), sum w * intensity. One invocation per
// voxel, so updates are race-free and deterministic. Extra constants: NX, NY, NZ.

@group(0) @binding(4) var<storage, read_write> voxels: array<vec2<f32>>; // [NZ, NY, NX]
@group(0) @binding(5) var<storage, read_write> colour: array<f32>;       // [NZ, NY, NX]

@compute @workgroup_size(8, 8, 4)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= NX || gid.y >= NY || gid.z >= NZ) {
        return;
    }
    let delta = voxel_update(vec3<f32>(gid));
    if (delta.y != 0.0) {
        let i = (gid.z * NY + gid.y) * NX + gid.x;
        voxels[i] = voxels[i] + delta.xy;
        colour[i] = colour[i] + delta.z;
    }
}
