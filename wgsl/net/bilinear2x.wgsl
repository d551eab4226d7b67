// PyTorch's bilinear x2 upsampling (F.interpolate, align_corners=False) at output pixel (x, y) of
// an H x W input: the source coordinate (x + 0.5) / 2 - 0.5, clamped at 0 as PyTorch does, its
// four neighbours and the weights between them. Prepended by the host to upsample2x.wgsl, whose
// constants H and W it uses.

struct Taps {
    x0: u32,
    x1: u32,
    y0: u32,
    y1: u32,
    fx: f32,
    fy: f32,
}

fn bilinear2x_taps(x: u32, y: u32) -> Taps {
    let sx = max(f32(x) * 0.5 - 0.25, 0.0);
    let sy = max(f32(y) * 0.5 - 0.25, 0.0);
    let x0 = u32(sx);
    let y0 = u32(sy);
    return Taps(x0, min(x0 + 1u, W - 1u), y0, min(y0 + 1u, H - 1u), sx - f32(x0), sy - f32(y0));
}
