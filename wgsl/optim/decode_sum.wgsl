// The decoder is affine in the code, so a keyframe's proximity at level pixel `pix` is
// p0 + sum_k J_k c_k. Prepended by the host once per keyframe role of a kernel: `_KF` becomes `_i`
// or `_j`, naming the function and the kernel's bindings p0_KF [H, W], jac_KF [NC, H, W], code_KF [NC].
fn prox_KF(pix: u32) -> f32 {
    var p = p0_KF[pix];
    for (var k = 0u; k < NC; k++) {
        p = fma(jac_KF[k * H * W + pix], code_KF[k], p);
    }
    return p;
}
