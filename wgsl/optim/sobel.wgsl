// A keyframe image level for the photometric factor: [3, H, W] = (I, dI/du, dI/dv), the gradients
// by the Sobel operator divided by 8 (a central-difference estimate, intensity per pixel),
// replicated borders.
// Host-prepended constants: H, W. dispatch (ceil(W / 16), ceil(H / 16), 1).

@group(0) @binding(0) var<storage, read> img: array<f32>;
@group(0) @binding(1) var<storage, read_write> grad: array<f32>;  // [3, H, W]

fn at(x: i32, y: i32) -> f32 {
    let cx = u32(clamp(x, 0, i32(W) - 1));
    let cy = u32(clamp(y, 0, i32(H) - 1));
    return img[cy * W + cx];
}

@compute @workgroup_size(16, 16, 1)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    if (gid.x >= W || gid.y >= H) {
        return;
    }
    let x = i32(gid.x);
    let y = i32(gid.y);
    let gx = (at(x + 1, y - 1) + 2.0 * at(x + 1, y) + at(x + 1, y + 1)) - (at(x - 1, y - 1) + 2.0 * at(x - 1, y) + at(x - 1, y + 1));
    let gy = (at(x - 1, y + 1) + 2.0 * at(x, y + 1) + at(x + 1, y + 1)) - (at(x - 1, y - 1) + 2.0 * at(x, y - 1) + at(x + 1, y - 1));
    let p = gid.y * W + gid.x;
    grad[p] = img[p];
    grad[H * W + p] = gx / 8.0;
    grad[2u * H * W + p] = gy / 8.0;
}
