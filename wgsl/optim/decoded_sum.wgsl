// decode_sum.wgsl's prox_KF when the kernel's p0_KF binding already holds the keyframe's proximity
// at its code (decode.wgsl's PROXIMITY output, once per system): one load instead of NC + 1.
fn prox_KF(pix: u32) -> f32 {
    return p0_KF[pix];
}
