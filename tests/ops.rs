//! Every network op's WGSL kernel against its plain-Rust reference, on fresh random inputs, at odd
//! and even sizes, with the output poisoned (NaN) before the kernel runs.
//! Tolerance: 1e-5 relative to the output's max (f32 accumulation vs the f64 reference).

mod common;

use codemapping::gpu::common::{downsample2x_ref, proximity_ref, record_downsample2x, record_proximity, Proximity};
use codemapping::gpu::{Shape, Tensor};
use codemapping::net::layers::*;
use common::*;

const TOL: f64 = 1e-5;

#[allow(clippy::too_many_arguments)]
fn check_conv(rng: &mut Rng, n: u32, cin: u32, h: u32, w: u32, cout: u32, k: u32, stride: u32, act: Activation) {
    let ctx = ctx();
    let x = rng.vec((n * cin * h * w) as usize, -1.0, 1.0);
    let wt = rng.vec((cout * cin * k * k) as usize, -0.5, 0.5);
    let b = rng.vec(cout as usize, -0.5, 0.5);
    let input = Tensor::upload(ctx, Shape::new(n, cin, h, w), &x).unwrap();
    let weights = ConvWeights::upload(ctx, &wt, Some(&b), cout, cin, k).unwrap();
    let (ho, wo) = conv2d::out_size(h, w, k, stride);
    let out = poisoned(Shape::new(n, cout, ho, wo));
    let mut rec = ctx.recorder("test");
    record_conv2d(ctx, &mut rec, &input, &weights, stride, act, &out).unwrap();
    rec.submit();
    let got = out.download(ctx).unwrap();
    let want = conv2d_ref(&x, n as usize, cin as usize, h as usize, w as usize, &wt, Some(&b), cout as usize, k as usize, stride as usize, act);
    assert_close(&format!("conv n{n} ci{cin} {h}x{w} co{cout} k{k} s{stride} {act:?}"), &got, &want, TOL);
}

#[test]
fn conv2d_matches_reference() {
    let mut rng = Rng::fresh("conv2d_matches_reference");
    for &(n, cin, h, w, cout, k, s, act) in &[
        (1, 4, 24, 32, 16, 3, 1, Activation::Relu),
        (1, 5, 13, 7, 3, 3, 1, Activation::None),
        (2, 3, 11, 9, 6, 3, 2, Activation::Sigmoid),
        (1, 16, 48, 64, 24, 3, 2, Activation::Relu),
        (1, 7, 17, 70, 5, 3, 1, Activation::Relu),
        (3, 8, 9, 11, 4, 1, 1, Activation::None),
        (1, 13, 10, 67, 1, 1, 1, Activation::Sigmoid),
        (1, 2, 1, 1, 4, 3, 1, Activation::None),
        (1, 3, 5, 5, 2, 1, 2, Activation::None),
        // vec4 row loads with 8-pixel tiles (W % 4 == 0, wide outputs), stride 1 and 2, 3x3 and 1x1.
        (1, 3, 7, 128, 5, 3, 2, Activation::Relu),
        (2, 4, 5, 64, 4, 3, 1, Activation::None),
        (1, 6, 3, 72, 7, 1, 1, Activation::Sigmoid),
        (1, 5, 9, 132, 3, 1, 2, Activation::None),
    ] {
        check_conv(&mut rng, n, cin, h, w, cout, k, s, act);
    }
}

/// The gated conv (`conv(x) * gate`, and a 1x1 head's sum over the gated channels) against its
/// reference, and the reference against the unfused conv and product; the gate a channel view,
/// scalar and vec4 stores, 3x3 and 1x1, batches, outputs poisoned.
#[test]
fn gated_conv2d_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("gated_conv2d_matches_reference");
    for &(n, cin, h, w, cout, k, stride, head) in &[
        (4u32, 8u32, 12u32, 16u32, 8u32, 3u32, 1u32, true),
        (3, 5, 7, 9, 6, 3, 1, true),
        (2, 3, 10, 64, 4, 1, 1, true),
        (1, 4, 9, 20, 12, 3, 2, false),
        (5, 8, 6, 8, 8, 3, 1, false),
    ] {
        let x = rng.vec((n * cin * h * w) as usize, -1.0, 1.0);
        let wt = rng.vec((cout * cin * k * k) as usize, -0.5, 0.5);
        let (ho, wo) = conv2d::out_size(h, w, k, stride);
        let plane = (ho * wo) as usize;
        let gate = rng.vec(cout as usize * plane, 0.0, 1.0);
        let hw = rng.vec(cout as usize, -1.0, 1.0);
        let (want, want_head) =
            conv2d_gated_ref(&x, n as usize, cin as usize, h as usize, w as usize, &wt, cout as usize, k as usize, stride as usize, &gate, &hw);
        let plain = conv2d_ref(&x, n as usize, cin as usize, h as usize, w as usize, &wt, None, cout as usize, k as usize, stride as usize, Activation::None);
        let unfused: Vec<f32> = plain.iter().enumerate().map(|(i, v)| v * gate[i % (cout as usize * plane)]).collect();
        assert_close("gated conv reference vs conv then product", &want, &unfused, 1e-6);
        // The gate at channels [2, 2 + cout) of cout + 3.
        let mut big = rng.vec((cout as usize + 3) * plane, 0.0, 1.0);
        big[2 * plane..(2 + cout as usize) * plane].copy_from_slice(&gate);
        let big_t = Tensor::upload(ctx, Shape::new(1, cout + 3, ho, wo), &big).unwrap();
        let input = Tensor::upload(ctx, Shape::new(n, cin, h, w), &x).unwrap();
        let weights = ConvWeights::upload(ctx, &wt, None, cout, cin, k).unwrap();
        let hw_t = Tensor::upload(ctx, Shape::new(1, cout, 1, 1), &hw).unwrap();
        let out = poisoned(Shape::new(n, cout, ho, wo));
        let head_out = poisoned(Shape::new(n, 1, ho, wo));
        let g = ConvGate { gate: &big_t.channels(2, cout), head: head.then_some((&hw_t, &head_out)) };
        let mut rec = ctx.recorder("test");
        record_conv2d_gated(ctx, &mut rec, &input, &weights, stride, Activation::None, &g, &out).unwrap();
        rec.submit();
        let what = format!("gated conv n{n} ci{cin} {h}x{w} co{cout} k{k} s{stride}");
        assert_close(&what, &out.download(ctx).unwrap(), &want, TOL);
        if head {
            assert_close(&format!("{what} head"), &head_out.download(ctx).unwrap(), &want_head, TOL);
        }
    }
    // A head over more channels than one group holds is refused, naming the input.
    let input = Tensor::upload(ctx, Shape::new(1, 2, 4, 4), &[0.0; 32]).unwrap();
    let weights = ConvWeights::upload(ctx, &[0.0; 24 * 2], None, 24, 2, 1).unwrap();
    let gate = Tensor::upload(ctx, Shape::new(1, 24, 4, 4), &[0.0; 24 * 16]).unwrap();
    let hw = Tensor::upload(ctx, Shape::new(1, 24, 1, 1), &[0.0; 24]).unwrap();
    let (out, head_out) = (poisoned(Shape::new(1, 24, 4, 4)), poisoned(Shape::new(1, 1, 4, 4)));
    let mut rec = ctx.recorder("test");
    let e = record_conv2d_gated(ctx, &mut rec, &input, &weights, 1, Activation::None, &ConvGate { gate: &gate, head: Some((&hw, &head_out)) }, &out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("conv2d gated head") && e.contains("24 output channels"), "{e}");
}

/// The gated conv over the bilinear x2 upsampling of a low-resolution source, interpolated as it
/// loads (`record_conv2d_gated_bilinear`; the source a channel view), against the reference conv
/// of the upsampled source:
/// tiles whose first row is even and odd, partial row and column tiles, the image's borders, one
/// and several channel groups, with and without the head; outputs poisoned.
#[test]
fn gated_conv2d_over_a_bilinear_source_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("gated_conv2d_over_a_bilinear_source_matches_reference");
    for &(n, cin, h, w, cout, head) in &[
        (3u32, 8u32, 12u32, 64u32, 8u32, true),
        (2, 5, 10, 128, 6, true),
        (1, 4, 6, 64, 12, false),
        (2, 3, 2, 192, 4, true),
        (1, 2, 8, 8, 4, true),
        (2, 8, 14, 40, 8, true),
    ] {
        let (sh, sw) = (h / 2, w / 2);
        let source = rng.vec((n * cin * sh * sw) as usize, -1.0, 1.0);
        let up = upsample2x_ref(&source, n as usize, cin as usize, sh as usize, sw as usize, Upsample::Bilinear);
        let wt = rng.vec((cout * cin * 9) as usize, -0.5, 0.5);
        let plane = (h * w) as usize;
        let gate = rng.vec(cout as usize * plane, 0.0, 1.0);
        let hw = rng.vec(cout as usize, -1.0, 1.0);
        let (want, want_head) = conv2d_gated_ref(&up, n as usize, cin as usize, h as usize, w as usize, &wt, cout as usize, 3, 1, &gate, &hw);
        // The source at channels [1, 1 + cin) of cin + 2, the others NaN: the kernel must not read them.
        let splane = (cin * sh * sw) as usize;
        let mut padded = vec![f32::NAN; n as usize * (splane + 2 * (sh * sw) as usize)];
        for i in 0..n as usize {
            let dst = i * (splane + 2 * (sh * sw) as usize) + (sh * sw) as usize;
            padded[dst..dst + splane].copy_from_slice(&source[i * splane..(i + 1) * splane]);
        }
        let source_t = Tensor::upload(ctx, Shape::new(n, cin + 2, sh, sw), &padded).unwrap().channels(1, cin);
        let gate_t = Tensor::upload(ctx, Shape::new(1, cout, h, w), &gate).unwrap();
        let weights = ConvWeights::upload(ctx, &wt, None, cout, cin, 3).unwrap();
        let hw_t = Tensor::upload(ctx, Shape::new(1, cout, 1, 1), &hw).unwrap();
        let out = poisoned(Shape::new(n, cout, h, w));
        let head_out = poisoned(Shape::new(n, 1, h, w));
        let g = ConvGate { gate: &gate_t, head: head.then_some((&hw_t, &head_out)) };
        let mut rec = ctx.recorder("test");
        record_conv2d_gated_bilinear(ctx, &mut rec, &source_t, &weights, Activation::None, &g, &out).unwrap();
        rec.submit();
        let what = format!("gated conv over a bilinear source n{n} ci{cin} {h}x{w} co{cout}");
        assert_close(&what, &out.download(ctx).unwrap(), &want, TOL);
        if head {
            assert_close(&format!("{what} head"), &head_out.download(ctx).unwrap(), &want_head, TOL);
        }
    }
    // A width the kernel's tiles cannot cover is refused, naming the input.
    let source = Tensor::upload(ctx, Shape::new(1, 2, 4, 6), &[0.0; 48]).unwrap();
    let weights = ConvWeights::upload(ctx, &[0.0; 4 * 2 * 9], None, 4, 2, 3).unwrap();
    let gate = Tensor::upload(ctx, Shape::new(1, 4, 8, 12), &[0.0; 4 * 96]).unwrap();
    let out = poisoned(Shape::new(1, 4, 8, 12));
    let e = record_conv2d_gated_bilinear(ctx, &mut ctx.recorder("test"), &source, &weights, Activation::None, &ConvGate { gate: &gate, head: None }, &out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bilinear source") && e.contains("multiple of 8"), "{e}");
}

/// The conv over `[upsample2x(A, Nearest), B]` that reads A at its own resolution, against the
/// reference conv of the upsampled concatenation. A is a channel view; the input's A channels are
/// left NaN (the kernel must not read them), and so is the output before the kernel runs.
#[test]
fn conv2d_over_an_upsampled_source_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("conv2d_over_an_upsampled_source_matches_reference");
    // (n, up channels, other channels, H, W, cout): vec4 and scalar row loads, 8-, 4- and 2-pixel
    // tiles, 4- and 8-row tiles, partial tiles, one and several channel groups.
    for &(n, up, other, h, w, cout, act) in &[
        (1u32, 3u32, 2u32, 6u32, 8u32, 5u32, Activation::Relu),
        (2, 5, 4, 10, 14, 8, Activation::None),
        (1, 24, 16, 20, 72, 16, Activation::Relu),
        (1, 4, 3, 2, 2, 3, Activation::Sigmoid),
        (1, 7, 5, 14, 36, 24, Activation::Relu),
        (1, 3, 2, 196, 16, 4, Activation::Relu),
    ] {
        let cin = up + other;
        let (lh, lw) = (h / 2, w / 2);
        // A: channels 1..1+up of a (up + 2)-channel low-resolution buffer.
        let a = rng.vec((n * up * lh * lw) as usize, -1.0, 1.0);
        let mut a_buf = vec![f32::NAN; (n * (up + 2) * lh * lw) as usize];
        let b = rng.vec((n * other * h * w) as usize, -1.0, 1.0);
        let mut input = vec![f32::NAN; (n * cin * h * w) as usize];
        let (lplane, plane) = ((lh * lw) as usize, (h * w) as usize);
        for i in 0..n as usize {
            let dst = (i * (up as usize + 2) + 1) * lplane;
            a_buf[dst..dst + up as usize * lplane].copy_from_slice(&a[i * up as usize * lplane..(i + 1) * up as usize * lplane]);
            let dst = (i * cin as usize + up as usize) * plane;
            input[dst..dst + other as usize * plane].copy_from_slice(&b[i * other as usize * plane..(i + 1) * other as usize * plane]);
        }
        let wt = rng.vec((cout * cin * 9) as usize, -0.5, 0.5);
        let bias = rng.vec(cout as usize, -0.5, 0.5);
        let weights = ConvWeights::upload_upsampled(ctx, &wt, Some(&bias), cout, cin, up).unwrap();
        let input_t = Tensor::upload(ctx, Shape::new(n, cin, h, w), &input).unwrap();
        let a_t = Tensor::upload(ctx, Shape::new(n, up + 2, lh, lw), &a_buf).unwrap();
        // The reference: upsample A, concatenate, convolve.
        let a_up = upsample2x_ref(&a, n as usize, up as usize, lh as usize, lw as usize, Upsample::Nearest);
        let mut cat = Vec::with_capacity(input.len());
        for i in 0..n as usize {
            cat.extend_from_slice(&a_up[i * up as usize * plane..(i + 1) * up as usize * plane]);
            cat.extend_from_slice(&b[i * other as usize * plane..(i + 1) * other as usize * plane]);
        }
        let want = conv2d_ref(&cat, n as usize, cin as usize, h as usize, w as usize, &wt, Some(&bias), cout as usize, 3, 1, act);
        // The default tile, and 16 pixels x 4 rows (two vec4 source loads per row, partial tiles).
        for tile in [None, Some((16, 4))] {
            let out = poisoned(Shape::new(n, cout, h, w));
            let mut rec = ctx.recorder("test");
            record_conv2d_upsampled_tiled(ctx, &mut rec, &input_t, &a_t.channels(1, up), &weights, act, &out, tile).unwrap();
            rec.submit();
            assert_close(&format!("upsampled conv n{n} up{up}+{other} {h}x{w} co{cout} tile {tile:?}"), &out.download(ctx).unwrap(), &want, TOL);
        }
    }
    // Bad input: a source of the wrong size, weights not packed for a source, an odd tile.
    let weights = ConvWeights::upload_upsampled(ctx, &rng.vec(4 * 3 * 9, -0.5, 0.5), None, 4, 3, 2).unwrap();
    let input = Tensor::upload(ctx, Shape::new(1, 3, 4, 4), &[0.0; 48]).unwrap();
    let out = poisoned(Shape::new(1, 4, 4, 4));
    let mut rec = ctx.recorder("test");
    let wrong = Tensor::upload(ctx, Shape::new(1, 2, 4, 4), &[0.0; 32]).unwrap();
    let e = record_conv2d_upsampled(ctx, &mut rec, &input, &wrong, &weights, Activation::None, &out).unwrap_err().to_string();
    assert!(e.contains("conv2d upsampled source") && e.contains("needs [1, 2, 2, 2]"), "{e}");
    let e = record_conv2d(ctx, &mut rec, &input, &weights, 1, Activation::None, &out).unwrap_err().to_string();
    assert!(e.contains("record_conv2d_upsampled"), "{e}");
    let plain = ConvWeights::upload(ctx, &rng.vec(4 * 3 * 9, -0.5, 0.5), None, 4, 3, 3).unwrap();
    let source = Tensor::upload(ctx, Shape::new(1, 2, 2, 2), &[0.0; 8]).unwrap();
    let e = record_conv2d_upsampled(ctx, &mut rec, &input, &source, &plain, Activation::None, &out).unwrap_err().to_string();
    assert!(e.contains("not packed"), "{e}");
    let e = record_conv2d_upsampled_tiled(ctx, &mut rec, &input, &source, &weights, Activation::None, &out, Some((3, 2))).unwrap_err().to_string();
    assert!(e.contains("conv2d upsampled tile") && e.contains("3 x 2"), "{e}");
}

#[test]
fn conv2d_reads_and_writes_channel_views() {
    // Input: channels 2..7 of a 9-channel buffer; output: channels 3..7 of an 8-channel buffer.
    let ctx = ctx();
    let mut rng = Rng::fresh("conv2d_reads_and_writes_channel_views");
    let (n, h, w) = (2u32, 9u32, 13u32);
    let big = rng.vec((n * 9 * h * w) as usize, -1.0, 1.0);
    let big_t = Tensor::upload(ctx, Shape::new(n, 9, h, w), &big).unwrap();
    let input = big_t.channels(2, 5);
    let wt = rng.vec(4 * 5 * 9, -0.5, 0.5);
    let b = rng.vec(4, -0.5, 0.5);
    let weights = ConvWeights::upload(ctx, &wt, Some(&b), 4, 5, 3).unwrap();
    let out_big = poisoned(Shape::new(n, 8, h, w));
    let mut rec = ctx.recorder("test");
    record_conv2d(ctx, &mut rec, &input, &weights, 1, Activation::Relu, &out_big.channels(3, 4)).unwrap();
    rec.submit();
    let all = out_big.download(ctx).unwrap();
    let hw = (h * w) as usize;
    let mut x = Vec::new();
    for b in 0..n as usize {
        x.extend_from_slice(&big[(b * 9 + 2) * hw..(b * 9 + 7) * hw]);
    }
    let want = conv2d_ref(&x, n as usize, 5, h as usize, w as usize, &wt, Some(&b), 4, 3, 1, Activation::Relu);
    for b in 0..n as usize {
        let got = &all[(b * 8 + 3) * hw..(b * 8 + 7) * hw];
        assert_close("conv into view", got, &want[b * 4 * hw..(b + 1) * 4 * hw], TOL);
        // Channels outside the view stay untouched (still NaN).
        assert!(all[(b * 8) * hw..(b * 8 + 3) * hw].iter().all(|v| v.is_nan()));
        assert!(all[(b * 8 + 7) * hw..(b * 8 + 8) * hw].iter().all(|v| v.is_nan()));
    }
}

#[test]
fn upsample2x_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("upsample2x_matches_reference");
    for &(n, c, h, w) in &[(1u32, 3u32, 6u32, 8u32), (2, 2, 5, 7), (1, 1, 1, 1), (1, 4, 3, 9), (1, 1, 1, 2), (2, 3, 17, 40)] {
        for mode in [Upsample::Nearest, Upsample::Bilinear] {
            let x = rng.vec((n * c * h * w) as usize, -1.0, 1.0);
            let input = Tensor::upload(ctx, Shape::new(n, c, h, w), &x).unwrap();
            let out = poisoned(Shape::new(n, c, 2 * h, 2 * w));
            let mut rec = ctx.recorder("test");
            record_upsample2x(ctx, &mut rec, &input, mode, &out).unwrap();
            rec.submit();
            let want = upsample2x_ref(&x, n as usize, c as usize, h as usize, w as usize, mode);
            assert_close(&format!("upsample {mode:?} {n}x{c}x{h}x{w}"), &out.download(ctx).unwrap(), &want, TOL);
        }
    }
}

/// The fused JVP of a gated head against its reference, and against the unfused ops it replaces
/// (upsampling, then gate, then the head's weighted sum) at full resolution; the gate also as a
/// channel view.
#[test]
fn gated_head_jvp_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("gated_head_jvp_matches_reference");
    // Widths that are not a multiple of 4 take gated_head_jvp.wgsl, the others its vec4-row
    // variant (W = 4: one strip touching both borders).
    for (n, c, h, w) in
        [(1u32, 1u32, 1u32, 1u32), (3, 8, 5, 7), (2, 3, 4, 9), (5, 4, 3, 70), (32, 8, 6, 8), (1, 1, 1, 4), (3, 3, 5, 4), (6, 8, 7, 12), (2, 5, 9, 72)]
    {
        let (plane, out_plane) = ((h * w) as usize, (4 * h * w) as usize);
        let u = rng.vec(n as usize * c as usize * plane, -1.0, 1.0);
        let gate = rng.vec(c as usize * out_plane, 0.0, 1.0);
        let weight = rng.vec(c as usize, -2.0, 2.0);
        let want = gated_head_jvp_ref(&u, &gate, &weight, n as usize, c as usize, h as usize, w as usize);
        // The unfused composition, from the existing references.
        let up = upsample2x_ref(&u, n as usize, c as usize, h as usize, w as usize, Upsample::Bilinear);
        let unfused: Vec<f32> = (0..n as usize * out_plane)
            .map(|i| {
                let (b, p) = (i / out_plane, i % out_plane);
                (0..c as usize).map(|k| weight[k] as f64 * gate[k * out_plane + p] as f64 * up[(b * c as usize + k) * out_plane + p] as f64).sum::<f64>() as f32
            })
            .collect();
        assert_close("gated head reference vs the unfused ops", &want, &unfused, 1e-6);
        // The gate at channels [1, 1 + c) of c + 2.
        let mut big = rng.vec((c as usize + 2) * out_plane, 0.0, 1.0);
        big[out_plane..(1 + c as usize) * out_plane].copy_from_slice(&gate);
        let (u_t, gate_t, big_t) = (
            Tensor::upload(ctx, Shape::new(n, c, h, w), &u).unwrap(),
            Tensor::upload(ctx, Shape::new(1, c, 2 * h, 2 * w), &gate).unwrap(),
            Tensor::upload(ctx, Shape::new(1, c + 2, 2 * h, 2 * w), &big).unwrap(),
        );
        let weight_t = Tensor::upload(ctx, Shape::new(1, c, 1, 1), &weight).unwrap();
        for (what, g) in [("contiguous gate", gate_t.clone()), ("gate view", big_t.channels(1, c))] {
            let out = poisoned(Shape::new(n, 1, 2 * h, 2 * w));
            let mut rec = ctx.recorder("test");
            record_gated_head_jvp(ctx, &mut rec, &u_t, &g, &weight_t, &out).unwrap();
            rec.submit();
            assert_close(&format!("gated head {what} {n}x{c}x{h}x{w}"), &out.download(ctx).unwrap(), &want, TOL);
        }
    }
    let u_t = Tensor::upload(ctx, Shape::new(1, 2, 2, 2), &[0.0; 8]).unwrap();
    let gate_t = Tensor::upload(ctx, Shape::new(1, 2, 2, 2), &[0.0; 8]).unwrap();
    let weight_t = Tensor::upload(ctx, Shape::new(1, 2, 1, 1), &[0.0; 2]).unwrap();
    let mut rec = ctx.recorder("test");
    let e = record_gated_head_jvp(ctx, &mut rec, &u_t, &gate_t, &weight_t, &poisoned(Shape::new(1, 1, 4, 4))).unwrap_err().to_string();
    assert!(e.contains("gated head gate") && e.contains("need [1, 2, 4, 4]"), "{e}");
}

/// The fused gated head against its reference, and the reference against the unfused ops (1x1
/// convs, sigmoid, product, concat, head conv, side head); the inner conv fused or read, h
/// written or not, with and without the side head, every input and output a channel view of a
/// larger buffer, outputs poisoned (and nothing outside them written).
#[test]
fn gated_head_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("gated_head_matches_reference");
    // (C, CX of the fused inner conv or None, CY, K, H, W, write h, side head)
    let cases = [
        (8u32, Some(24u32), 16u32, 5u32, 7u32, 9u32, false, true),
        (8, None, 32, 1, 6, 8, true, true),
        (4, Some(3), 2, 2, 1, 1, true, false),
        (8, None, 24, 3, 5, 70, false, false),
    ];
    for (c, cx, cy, k, h, w, write_h, with_side) in cases {
        let hw = (h * w) as usize;
        let lin_in = cx.unwrap_or(c);
        let x = rng.vec(lin_in as usize * hw, -1.0, 1.0);
        let y = rng.vec(cy as usize * hw, -1.0, 1.0);
        let base = rng.vec(k as usize * hw, -1.0, 1.0);
        let (lw, lb) = (rng.vec((c * lin_in) as usize, -0.5, 0.5), rng.vec(c as usize, -0.5, 0.5));
        let (gw, gb) = (rng.vec((c * cy) as usize, -0.5, 0.5), rng.vec(c as usize, -0.5, 0.5));
        let (sw, sb) = (rng.vec(cy as usize, -0.5, 0.5), rng.vec(1, -0.5, 0.5));
        let head = rng.vec((c + k) as usize, -1.0, 1.0);
        let head_bias = rng.uniform(-0.5, 0.5);
        let (head_h, head_base) = head.split_at(c as usize);
        let params = GatedHeadParams {
            channels: c,
            lin: cx.map(|inputs| Conv1x1 { weight: &lw, bias: &lb, inputs }),
            gate: Conv1x1 { weight: &gw, bias: &gb, inputs: cy },
            head_h,
            head_base,
            head_bias,
            side: with_side.then(|| Conv1x1 { weight: &sw, bias: &sb, inputs: cy }),
        };
        let want = gated_head_ref(&x, &y, &base, &params, hw);

        // The unfused composition, from the existing references.
        let (hh, ww) = (h as usize, w as usize);
        let lin_out = match cx {
            Some(_) => conv2d_ref(&x, 1, lin_in as usize, hh, ww, &lw, Some(&lb), c as usize, 1, 1, Activation::None),
            None => x.clone(),
        };
        let gate_ref = conv2d_ref(&y, 1, cy as usize, hh, ww, &gw, Some(&gb), c as usize, 1, 1, Activation::Sigmoid);
        let h_ref = eltwise_ref(Eltwise::Mul, &lin_out, Some(&gate_ref), 1);
        let res: Vec<f32> = h_ref.iter().chain(&base).copied().collect();
        let prox_ref = conv2d_ref(&res, 1, (c + k) as usize, hh, ww, &head, Some(&[head_bias]), 1, 1, 1, Activation::None);
        assert_close("gated head reference: gate vs the unfused ops", &want.gate, &gate_ref, 1e-6);
        assert_close("gated head reference: h vs the unfused ops", &want.h, &h_ref, 1e-6);
        assert_close("gated head reference: prox vs the unfused ops", &want.prox, &prox_ref, 1e-5);
        if with_side {
            let side_ref = conv2d_ref(&y, 1, cy as usize, hh, ww, &sw, Some(&sb), 1, 1, 1, Activation::None);
            assert_close("gated head reference: side head vs its conv", &want.side, &side_ref, 1e-6);
        }

        // Inputs at channel 2 of buffers with 3 extra channels; outputs likewise, poisoned.
        let view_of = |data: &[f32], channels: u32| -> Tensor {
            let mut big = rng_fill(channels + 3, hw);
            big[2 * hw..(2 + channels as usize) * hw].copy_from_slice(data);
            Tensor::upload(ctx, Shape::new(1, channels + 3, h, w), &big).unwrap().channels(2, channels)
        };
        let (x_t, y_t, base_t) = (view_of(&x, lin_in), view_of(&y, cy), view_of(&base, k));
        let weights = GatedHeadWeights::upload(ctx, &params).unwrap();
        let (gate_big, h_big, prox_big, side_big) =
            (poisoned(Shape::new(1, c + 3, h, w)), poisoned(Shape::new(1, c + 3, h, w)), poisoned(Shape::new(1, 4, h, w)), poisoned(Shape::new(1, 2, h, w)));
        let (gate_t, h_t, prox_t, side_t) = (gate_big.channels(2, c), h_big.channels(1, c), prox_big.channels(3, 1), side_big.channels(1, 1));
        let outputs = GatedHeadOutputs { gate: &gate_t, h: write_h.then_some(&h_t), prox: &prox_t, side: with_side.then_some(&side_t) };
        let mut rec = ctx.recorder("test");
        record_gated_head(ctx, &mut rec, &x_t, &y_t, &base_t, &weights, &outputs).unwrap();
        rec.submit();
        let case = format!("C {c} CX {cx:?} CY {cy} K {k} {h}x{w} h written {write_h} side head {with_side}");
        let plane = |t: &Tensor, from: usize, channels: usize| t.download(ctx).unwrap()[from * hw..(from + channels) * hw].to_vec();
        assert_close(&format!("gated head gate, {case}"), &plane(&gate_big, 2, c as usize), &want.gate, TOL);
        assert_close(&format!("gated head prox, {case}"), &plane(&prox_big, 3, 1), &want.prox, TOL);
        if write_h {
            assert_close(&format!("gated head h, {case}"), &plane(&h_big, 1, c as usize), &want.h, TOL);
        } else {
            assert!(h_big.download(ctx).unwrap().iter().all(|v| v.is_nan()), "{case}: h written though not asked for");
        }
        if with_side {
            assert_close(&format!("gated head side head, {case}"), &plane(&side_big, 1, 1), &want.side, TOL);
            assert!(plane(&side_big, 0, 1).iter().all(|v| v.is_nan()), "{case}: side head written outside its view");
        }
        assert!(plane(&prox_big, 0, 3).iter().all(|v| v.is_nan()), "{case}: prox written outside its view");
        assert!(plane(&gate_big, 0, 2).iter().chain(&plane(&gate_big, 2 + c as usize, 1)).all(|v| v.is_nan()), "{case}: gate written outside its view");
    }
    // Bad shapes and weights are errors that name them.
    let bad = Tensor::upload(ctx, Shape::new(1, 8, 2, 2), &[0.0; 32]).unwrap();
    let (w64, b8, h8) = ([0.0f32; 64], [0.0f32; 8], [0.0f32; 8]);
    let conv8 = || Conv1x1 { weight: &w64, bias: &b8, inputs: 8 };
    let params = GatedHeadParams { channels: 8, lin: Some(conv8()), gate: conv8(), head_h: &h8, head_base: &[1.0], head_bias: 0.0, side: None };
    let weights = GatedHeadWeights::upload(ctx, &params).unwrap();
    let prox = poisoned(Shape::new(1, 1, 2, 3));
    let mut rec = ctx.recorder("test");
    let outputs = GatedHeadOutputs { gate: &bad, h: None, prox: &prox, side: None };
    let e = record_gated_head(ctx, &mut rec, &bad, &bad, &bad.channels(0, 1), &weights, &outputs).unwrap_err().to_string();
    assert!(e.contains("gated head input") && e.contains("expected [1, 8, 2, 3]"), "{e}");
    let prox = poisoned(Shape::new(1, 1, 2, 2));
    let outputs = GatedHeadOutputs { gate: &bad, h: None, prox: &prox, side: Some(&prox) };
    let e = record_gated_head(ctx, &mut rec, &bad, &bad, &bad.channels(0, 1), &weights, &outputs).unwrap_err().to_string();
    assert!(e.contains("side output"), "{e}");
    let e = GatedHeadWeights::upload(ctx, &GatedHeadParams { channels: 6, lin: None, ..params }).err().expect("6 channels").to_string();
    assert!(e.contains("multiple of 4"), "{e}");
    let params = GatedHeadParams { channels: 8, lin: None, gate: conv8(), head_h: &h8, head_base: &[], head_bias: 0.0, side: None };
    let e = GatedHeadWeights::upload(ctx, &params).err().expect("no base").to_string();
    assert!(e.contains("base"), "{e}");
    let side = Conv1x1 { weight: &w64[..4], bias: &b8[..1], inputs: 4 };
    let e = GatedHeadWeights::upload(ctx, &GatedHeadParams { head_base: &[1.0], side: Some(side), ..params }).err().expect("side inputs").to_string();
    assert!(e.contains("side head") && e.contains("the gate reads 8"), "{e}");
}

/// Random values for a buffer of `channels` planes of `hw` pixels (the parts views leave out).
fn rng_fill(channels: u32, hw: usize) -> Vec<f32> {
    Rng::fresh("rng_fill").vec(channels as usize * hw, -9.0, 9.0)
}

#[test]
fn linear_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("linear_matches_reference");
    for &(n, i, o) in &[(1u32, 32u32, 96u32), (4, 32, 1536), (3, 7, 5)] {
        let x = rng.vec((n * i) as usize, -1.0, 1.0);
        let wt = rng.vec((o * i) as usize, -0.5, 0.5);
        let b = rng.vec(o as usize, -0.5, 0.5);
        let input = Tensor::upload(ctx, Shape::new(n, 1, 1, i), &x).unwrap();
        let weights = LinearWeights::upload(ctx, &wt, Some(&b), o, i).unwrap();
        let out = poisoned(Shape::new(n, 1, 1, o));
        let mut rec = ctx.recorder("test");
        record_linear(ctx, &mut rec, &input, &weights, &out).unwrap();
        rec.submit();
        let want = linear_ref(&x, n as usize, &wt, Some(&b), o as usize, i as usize);
        assert_close(&format!("linear {n}x{i}->{o}"), &out.download(ctx).unwrap(), &want, TOL);
    }
}

#[test]
fn eltwise_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("eltwise_matches_reference");
    // H*W = 63 runs the scalar kernel, 32 the vec4 one.
    for s in [Shape::new(3, 5, 7, 9), Shape::new(2, 3, 4, 8)] {
        let a = rng.vec(s.numel(), -3.0, 3.0);
        let a_t = Tensor::upload(ctx, s, &a).unwrap();
        for op in [Eltwise::Copy, Eltwise::Act(Activation::Relu), Eltwise::Act(Activation::Sigmoid)] {
            let out = poisoned(s);
            let mut rec = ctx.recorder("test");
            record_eltwise(ctx, &mut rec, op, &a_t, None, &out).unwrap();
            rec.submit();
            assert_close(&format!("{op:?} {s}"), &out.download(ctx).unwrap(), &eltwise_ref(op, &a, None, 1), TOL);
        }
        for nb in [1u32, s.n] {
            let bs = Shape::new(nb, s.c, s.h, s.w);
            let b = rng.vec(bs.numel(), -2.0, 2.0);
            let b_t = Tensor::upload(ctx, bs, &b).unwrap();
            let out = poisoned(s);
            let mut rec = ctx.recorder("test");
            record_eltwise(ctx, &mut rec, Eltwise::Mul, &a_t, Some(&b_t), &out).unwrap();
            rec.submit();
            let want = eltwise_ref(Eltwise::Mul, &a, Some(&b), nb as usize);
            assert_close(&format!("mul nb={nb} {s}"), &out.download(ctx).unwrap(), &want, TOL);
        }
    }
}

/// The flip kernel's two modes against the reference, at odd and even widths, with `b` and the
/// output as channel views of larger buffers.
#[test]
fn flip_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("flip_matches_reference");
    for s in [Shape::new(1, 5, 7, 9), Shape::new(32, 1, 6, 8), Shape::new(2, 3, 1, 1), Shape::new(1, 1, 3, 70)] {
        let plane = (s.h * s.w) as usize;
        let a = rng.vec(s.numel(), -3.0, 3.0);
        let a_t = Tensor::upload(ctx, s, &a).unwrap();
        // b: channels [1, 1 + C) of C + 2.
        let big = rng.vec((s.n * (s.c + 2)) as usize * plane, -3.0, 3.0);
        let big_t = Tensor::upload(ctx, Shape::new(s.n, s.c + 2, s.h, s.w), &big).unwrap();
        let b: Vec<f32> = (0..s.n as usize).flat_map(|n| big[(n * (s.c as usize + 2) + 1) * plane..][..s.c as usize * plane].to_vec()).collect();
        let b_t = big_t.channels(1, s.c);
        for average in [false, true] {
            let out_big = poisoned(Shape::new(s.n, s.c + 1, s.h, s.w));
            let out = out_big.channels(1, s.c);
            let mut rec = ctx.recorder("test");
            if average {
                record_flip_average(ctx, &mut rec, &a_t, &b_t, &out).unwrap();
            } else {
                record_flip_x(ctx, &mut rec, &b_t, &out).unwrap();
            }
            rec.submit();
            let got_big = out_big.download(ctx).unwrap();
            let got: Vec<f32> = (0..s.n as usize).flat_map(|n| got_big[(n * (s.c as usize + 1) + 1) * plane..][..s.c as usize * plane].to_vec()).collect();
            assert_close(&format!("flip average={average} {s}"), &got, &flip_ref(&a, &b, s.w as usize, average), TOL);
        }
    }
    // Mismatched shapes are refused, naming the operand.
    let (x, y) = (poisoned(Shape::new(1, 1, 4, 4)), poisoned(Shape::new(1, 1, 4, 5)));
    let err = record_flip_average(ctx, &mut ctx.recorder("test"), &x, &y, &x).unwrap_err().to_string();
    assert!(err.contains("flipped operand"), "{err}");
}

#[test]
fn concat_by_channel_offsets() {
    // Two producers write into their slices of one buffer; the result equals torch.cat.
    let ctx = ctx();
    let mut rng = Rng::fresh("concat_by_channel_offsets");
    let (n, h, w) = (2u32, 5u32, 6u32);
    let a = rng.vec((n * 3 * h * w) as usize, -1.0, 1.0);
    let b = rng.vec((n * 4 * h * w) as usize, -1.0, 1.0);
    let a_t = Tensor::upload(ctx, Shape::new(n, 3, h, w), &a).unwrap();
    let b_t = Tensor::upload(ctx, Shape::new(n, 4, h, w), &b).unwrap();
    let cat = poisoned(Shape::new(n, 7, h, w));
    let mut rec = ctx.recorder("test");
    record_eltwise(ctx, &mut rec, Eltwise::Copy, &a_t, None, &cat.channels(0, 3)).unwrap();
    record_eltwise(ctx, &mut rec, Eltwise::Act(Activation::None), &b_t, None, &cat.channels(3, 4)).unwrap();
    rec.submit();
    let hw = (h * w) as usize;
    let mut want = Vec::new();
    for i in 0..n as usize {
        want.extend_from_slice(&a[i * 3 * hw..(i + 1) * 3 * hw]);
        want.extend_from_slice(&b[i * 4 * hw..(i + 1) * 4 * hw]);
    }
    assert_close("concat", &cat.download(ctx).unwrap(), &want, 0.0);
}

#[test]
fn code_basis_matches_reference() {
    // Contiguous tensors at an odd plane (scalar kernel) and an even one (vec4), batch 1 and 2; then
    // the basis and the output as channel views inside larger buffers (how v3's graph places them).
    let ctx = ctx();
    let mut rng = Rng::fresh("code_basis_matches_reference");
    for (n, k, h, w) in [(1u32, 32u32, 7u32, 5u32), (2, 32, 12, 16), (2, 3, 4, 6)] {
        let hw = (h * w) as usize;
        let basis = rng.vec((n * k) as usize * hw, -2.0, 2.0);
        let code = rng.vec((n * k) as usize, -1.5, 1.5);
        let want = code_basis_ref(&basis, &code, n as usize, k as usize, hw);
        let basis_t = Tensor::upload(ctx, Shape::new(n, k, h, w), &basis).unwrap();
        let code_t = Tensor::upload(ctx, Shape::new(n, k, 1, 1), &code).unwrap();
        let out = poisoned(Shape::new(n, 1, h, w));
        let mut rec = ctx.recorder("test");
        record_code_basis(ctx, &mut rec, &basis_t, &code_t, &out).unwrap();
        rec.submit();
        assert_close(&format!("code basis {n}x{k}x{h}x{w}"), &out.download(ctx).unwrap(), &want, TOL);

        // Views: the basis at channels [2, 2 + k) of k + 3, the output at channel 1 of 3.
        let mut big = rng.vec((n * (k + 3)) as usize * hw, -2.0, 2.0);
        for b in 0..n as usize {
            let dst = (b * (k as usize + 3) + 2) * hw;
            big[dst..dst + k as usize * hw].copy_from_slice(&basis[b * k as usize * hw..(b + 1) * k as usize * hw]);
        }
        let big_t = Tensor::upload(ctx, Shape::new(n, k + 3, h, w), &big).unwrap();
        let out_big = poisoned(Shape::new(n, 3, h, w));
        let mut rec = ctx.recorder("test");
        record_code_basis(ctx, &mut rec, &big_t.channels(2, k), &code_t, &out_big.channels(1, 1)).unwrap();
        rec.submit();
        let got = out_big.download(ctx).unwrap();
        let got_view: Vec<f32> = (0..n as usize).flat_map(|b| got[(b * 3 + 1) * hw..(b * 3 + 2) * hw].to_vec()).collect();
        assert_close(&format!("code basis views {n}x{k}x{h}x{w}"), &got_view, &want, TOL);
        // The neighbouring channels of the output were not written: still NaN.
        assert!(got[..hw].iter().all(|v| v.is_nan()), "code basis wrote outside its output view");
    }
    // A code of the wrong size is an error, not a read past the end.
    let basis_t = Tensor::upload(ctx, Shape::new(1, 4, 2, 2), &[0.0; 16]).unwrap();
    let code_t = Tensor::upload(ctx, Shape::new(1, 3, 1, 1), &[0.0; 3]).unwrap();
    let mut rec = ctx.recorder("test");
    let e = record_code_basis(ctx, &mut rec, &basis_t, &code_t, &poisoned(Shape::new(1, 1, 2, 2))).unwrap_err().to_string();
    assert!(e.contains("code basis code"), "{e}");
}

#[test]
fn downsample2x_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("downsample2x_matches_reference");
    for &(nc, h, w) in &[(1u32, 192u32, 256u32), (3, 7, 9), (2, 2, 2)] {
        for masked in [false, true] {
            // Some samples invalid (<= 0) for the masked variant.
            let x: Vec<f32> = (0..nc * h * w)
                .map(|_| {
                    let v = rng.uniform(-0.3, 1.0);
                    if masked && v < 0.0 {
                        0.0
                    } else {
                        v
                    }
                })
                .collect();
            let input = Tensor::upload(ctx, Shape::new(1, nc, h, w), &x).unwrap();
            let out = poisoned(Shape::new(1, nc, h / 2, w / 2));
            let mut rec = ctx.recorder("test");
            record_downsample2x(ctx, &mut rec, &input, masked, &out).unwrap();
            rec.submit();
            let want = downsample2x_ref(&x, nc as usize, h as usize, w as usize, masked);
            assert_close(&format!("downsample {nc}x{h}x{w} masked={masked}"), &out.download(ctx).unwrap(), &want, TOL);
        }
    }
}

#[test]
fn proximity_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("proximity_matches_reference");
    let mut depth = rng.vec(1000, 0.1, 10.0);
    depth[0] = 0.0;
    depth[1] = -1.0;
    depth[2] = f32::NAN;
    depth[3] = f32::INFINITY;
    let s = Shape::new(1, 1, 1, depth.len() as u32);
    let d_t = Tensor::upload(ctx, s, &depth).unwrap();
    let p_t = poisoned(s);
    let back = poisoned(s);
    let a = rng.uniform(0.5, 4.0);
    let mut rec = ctx.recorder("test");
    record_proximity(ctx, &mut rec, &d_t, Proximity::FromDepth, a, &p_t).unwrap();
    record_proximity(ctx, &mut rec, &p_t, Proximity::ToDepth, a, &back).unwrap();
    rec.submit();
    let p = p_t.download(ctx).unwrap();
    let want: Vec<f32> = depth.iter().map(|&d| proximity_ref(d, Proximity::FromDepth, a)).collect();
    assert_close("depth->proximity", &p, &want, TOL);
    assert_eq!(&p[..4], &[0.0; 4], "invalid depth must map to proximity 0");
    let want_back: Vec<f32> = p.iter().map(|&v| proximity_ref(v, Proximity::ToDepth, a)).collect();
    assert_close("proximity->depth", &back.download(ctx).unwrap(), &want_back, TOL);
    // Round trip on valid depth.
    let d2 = back.download(ctx).unwrap();
    for i in 4..depth.len() {
        assert!((d2[i] - depth[i]).abs() <= 1e-4 * depth[i].max(1.0), "round trip {} -> {}", depth[i], d2[i]);
    }
}
