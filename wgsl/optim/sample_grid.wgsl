// The factor kernels' sample grid, prepended by the host: SW x SH samples, every STEP level pixels,
// starting at STEP / 2 (STEP = 1: every pixel). Sample g lies at level pixel grid_pixel(g).
fn grid_pixel(g: vec2<u32>) -> vec2<u32> {
    return vec2<u32>(STEP / 2u + g.x * STEP, STEP / 2u + g.y * STEP);
}
