// Prepended by the host to the kernels that sample keyframe j's image level img_j [3, H, W]
// (photometric.wgsl, brightness.wgsl): bilinear sample of channel `c` at (x, y), which lies inside
// [0, W-1) x [0, H-1).
fn bilinear(c: u32, x: f32, y: f32) -> f32 {
    let x0 = u32(floor(x));
    let y0 = u32(floor(y));
    let fx = x - f32(x0);
    let fy = y - f32(y0);
    let i = c * H * W + y0 * W + x0;
    let top = mix(img_j[i], img_j[i + 1u], fx);
    let bot = mix(img_j[i + W], img_j[i + W + 1u], fx);
    return mix(top, bot, fy);
}
