// A decoded depth map made ready for fusion, on the GPU, so that depth never leaves the device
// between prediction, refinement and fusion. Per pixel, from depth d (metres, 0 = invalid) and the
// network's log b (proximity units):
//   uncertainty = b (d + a)^2 / a            (b in metres; 0 where d is invalid)
//   fused depth = d where 0 < d <= MAX_DEPTH, else 0 (the volume skips 0)
//   weight      = 1 / (1 + (uncertainty / SIGMA0)^2) when WEIGHTED, else 1
// Host-prepended constants: LEN, AVG_DEPTH, MAX_DEPTH, SIGMA0 (f32), WEIGHTED (bool).
// dispatch flat_workgroups(LEN).

@group(0) @binding(0) var<storage, read> depth: array<f32>;
@group(0) @binding(1) var<storage, read> log_b: array<f32>;
@group(0) @binding(2) var<storage, read_write> uncertainty: array<f32>;
@group(0) @binding(3) var<storage, read_write> fused_depth: array<f32>;
@group(0) @binding(4) var<storage, read_write> weight: array<f32>;

@compute @workgroup_size(256, 1, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.y * nwg.x * 256u + gid.x;
    if (i >= LEN) {
        return;
    }
    let d = depth[i];
    var sigma = 0.0;
    if (d > 0.0) {
        sigma = exp(log_b[i]) * (d + AVG_DEPTH) * (d + AVG_DEPTH) / AVG_DEPTH;
    }
    uncertainty[i] = sigma;
    fused_depth[i] = select(0.0, d, d > 0.0 && d <= MAX_DEPTH);
    var w = 1.0;
    if (WEIGHTED) {
        let r = sigma / SIGMA0;
        w = 1.0 / (1.0 + r * r);
    }
    weight[i] = w;
}
