// Voxel-block TSDF integration (after tsdf_update.wgsl): blocks of 8 x 8 x 8 voxels allocated on the
// host; `blocks` lists the NBLOCKS blocks this depth map touches as (bx, by, bz, slot), and block
// slot s holds voxels [512 s, 512 s + 512), local (x, y, z) at (z * 8 + y) * 8 + x, in `voxels`
// (sum w * tsdf, sum w) and `colour` (sum w * intensity). Voxel coordinates
// are global: block * 8 + local, centre at (v + 0.5) * voxel (origin 0). One workgroup per listed
// block (dispatch folded into 2-D, 65535 per row), one invocation per (x, y) column of 8 voxels.
// Blocks are listed once, so updates are race-free and deterministic. The block count is the
// uniform's block_count (not a constant, so that one pipeline serves every count).

@group(0) @binding(4) var<storage, read_write> voxels: array<vec2<f32>>; // [slots, 512]
@group(0) @binding(5) var<storage, read_write> colour: array<f32>;       // [slots, 512]
@group(0) @binding(6) var<storage, read> blocks: array<vec4<i32>>;       // [block_count]

@compute @workgroup_size(8, 8, 1)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let b = wg.y * 65535u + wg.x;
    if (b >= u32(integ.block_count)) {
        return;
    }
    let block = blocks[b];
    let base = u32(block.w) * 512u;
    for (var z = 0u; z < 8u; z++) {
        let v = vec3<f32>(block.xyz * 8 + vec3<i32>(vec3<u32>(lid.x, lid.y, z)));
        let delta = voxel_update(v);
        if (delta.y != 0.0) {
            let i = base + (z * 8u + lid.y) * 8u + lid.x;
            voxels[i] = voxels[i] + delta.xy;
            colour[i] = colour[i] + delta.z;
        }
    }
}
