// Dispatch gate: lets a loop recorded in full (Levenberg-Marquardt's iterations) stop on the GPU,
// without a readback. Gated dispatches read their workgroup counts from `slots`' first half; the
// second half holds each one's nominal counts. While state[FLAG] is 0 this copies the nominal
// counts into the first half, and once it is not it writes zeros there, so every gated dispatch
// recorded after this one runs no workgroup.
// Host-prepended constants: WORDS (3 per slot), FLAG.
// dispatch (ceil(WORDS / 256 / 64), 64, 1) folded into 2-D, as fill.wgsl.

@group(0) @binding(0) var<storage, read> state: array<f32>;
@group(0) @binding(1) var<storage, read_write> slots: array<u32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.y * nwg.x * 256u + gid.x;
    if (e < WORDS) {
        slots[e] = select(slots[WORDS + e], 0u, state[FLAG] != 0.0);
    }
}
