//! The GPU network-input kernel against its Rust reference, on fresh random images and points:
//! resize (area filter), proximity splatting with collisions (closest wins, ties to the lowest
//! index), points outside the image. Output poisoned first. Tolerance 1e-5 (f32 vs f64 filter sums).

mod common;

use codemapping::gpu::Shape;
use codemapping::keyframe::fill::InputFill;
use codemapping::keyframe::input::{network_input_ref, record_network_input, KeyframeUpload};
use codemapping::keyframe::{GrayImage, Observation};
use common::*;

fn random_case(rng: &mut Rng, sw: u32, sh: u32, n: usize) -> (GrayImage, Vec<Observation>) {
    let gray = GrayImage { width: sw, height: sh, data: rng.vec((sw * sh) as usize, 0.0, 1.0) };
    let mut obs: Vec<Observation> = (0..n)
        .map(|i| Observation {
            u: rng.uniform(-3.0, sw as f32 + 3.0),
            v: rng.uniform(-3.0, sh as f32 + 3.0),
            depth_z: rng.uniform(0.3, 8.0),
            reprojection_error_px: rng.uniform(0.0, 10.0),
            landmark_id: i as u64,
        })
        .collect();
    // Collisions: a point on top of another one, closer; and an exact tie in depth.
    if n >= 4 {
        let mut closer = obs[0];
        closer.depth_z *= 0.5;
        closer.reprojection_error_px = 0.25;
        obs.push(closer);
        let mut tie = obs[1];
        tie.reprojection_error_px = 7.0;
        obs.push(tie);
    }
    (gray, obs)
}

#[test]
fn network_input_matches_reference() {
    let ctx = ctx();
    let mut rng = Rng::fresh("network_input_matches_reference");
    for &(sw, sh, n, w, h) in &[(320u32, 240u32, 800usize, 256u32, 192u32), (97, 61, 300, 256, 192), (256, 192, 50, 256, 192), (33, 17, 0, 20, 12)] {
        let (gray, obs) = random_case(&mut rng, sw, sh, n);
        let (a, ar) = (rng.uniform(1.0, 3.0), rng.uniform(0.5, 2.0));
        for fill in [InputFill::Linear, InputFill::EdgeAware] {
            let kf = KeyframeUpload::new(ctx, &gray, &obs, w, h, fill).unwrap();
            for c in [4u32, 5] {
                let out = poisoned(Shape::new(1, c, h, w));
                let mut rec = ctx.recorder("test");
                record_network_input(ctx, &mut rec, &kf, a, ar, &out).unwrap();
                rec.submit();
                let got = out.download(ctx).unwrap();
                let want = network_input_ref(&gray, &obs, w, h, c, a, ar, fill).unwrap();
                let plane = (w * h) as usize;
                assert_close(&format!("gray {sw}x{sh} -> {w}x{h}"), &got[..plane], &want[..plane], 1e-5);
                assert_close(&format!("sparse channels {sw}x{sh}, {n} points"), &got[plane..4 * plane], &want[plane..4 * plane], 1e-6);
                if c == 5 {
                    // f32 proximity of the host fill vs the f64 reference.
                    assert_close(&format!("interpolation channel {sw}x{sh}, {n} points"), &got[4 * plane..], &want[4 * plane..], 1e-6);
                    let filled = want[4 * plane..].iter().filter(|&&p| p > 0.0).count();
                    assert_eq!(filled, if n > 0 { plane } else { 0 }, "the fill covers every pixel when a point lands");
                }
                let placed = want[3 * plane..4 * plane].iter().filter(|&&m| m == 1.0).count();
                if n > 0 {
                    assert!(placed > n / 2, "only {placed} of {n} points placed");
                } else {
                    assert_eq!(placed, 0);
                }
            }
        }
    }
}

/// The point count is read at run time: keyframes with new counts share the pipelines (a new one
/// costs more than a whole prediction on lavapipe), and each is still its reference.
#[test]
fn new_point_counts_compile_no_new_pipeline() {
    let ctx = ctx();
    let mut rng = Rng::fresh("new_point_counts_compile_no_new_pipeline");
    // A source size no other test uses, so that their pipelines do not count here.
    let (sw, sh, w, h) = (41u32, 23u32, 40u32, 24u32);
    let compiled = || ctx.pipelines.sources().iter().filter(|(key, _)| key.starts_with(&format!("network_input_{sw}x{sh}_"))).count();
    for n in [0usize, 1, 7, 120, 121, 500] {
        let (gray, obs) = random_case(&mut rng, sw, sh, n);
        let kf = KeyframeUpload::new(ctx, &gray, &obs, w, h, InputFill::Linear).unwrap();
        let out = poisoned(Shape::new(1, 5, h, w));
        let mut rec = ctx.recorder("test");
        record_network_input(ctx, &mut rec, &kf, 2.0, 1.0, &out).unwrap();
        rec.submit();
        let want = network_input_ref(&gray, &obs, w, h, 5, 2.0, 1.0, InputFill::Linear).unwrap();
        assert_close(&format!("network input, {} points", obs.len()), &out.download(ctx).unwrap(), &want, 1e-5);
        assert_eq!(compiled(), 4, "after {} points: one pipeline per entry point, whatever the count", obs.len());
    }
}

#[test]
fn closest_point_wins_a_pixel() {
    let ctx = ctx();
    let gray = GrayImage { width: 8, height: 8, data: vec![0.5; 64] };
    let obs = |d: f32, r: f32| Observation { u: 3.0, v: 4.0, depth_z: d, reprojection_error_px: r, landmark_id: 0 };
    let points = [obs(2.0, 1.0), obs(1.0, 3.0), obs(1.0, 9.0), obs(4.0, 0.0)];
    let kf = KeyframeUpload::new(ctx, &gray, &points, 8, 8, InputFill::Linear).unwrap();
    let out = poisoned(Shape::new(1, 4, 8, 8));
    let mut rec = ctx.recorder("test");
    record_network_input(ctx, &mut rec, &kf, 2.0, 1.0, &out).unwrap();
    rec.submit();
    let got = out.download(ctx).unwrap();
    let p = 4 * 8 + 3;
    assert!((got[64 + p] - 2.0 / 3.0).abs() < 1e-6, "proximity of depth 1 at a = 2");
    assert!((got[128 + p] - 0.25).abs() < 1e-6, "error proximity of the first depth-1 point (r = 3)");
    assert_eq!(got[192 + p], 1.0);
    assert_eq!(got[192..].iter().filter(|&&m| m == 1.0).count(), 1);
}

#[test]
fn bad_points_are_rejected() {
    let ctx = ctx();
    let gray = GrayImage { width: 4, height: 4, data: vec![0.5; 16] };
    for (d, r) in [(f32::NAN, 1.0), (-1.0, 1.0), (0.0, 1.0), (f32::INFINITY, 1.0), (1.0, -2.0), (1.0, f32::NAN)] {
        let o = Observation { u: 1.0, v: 1.0, depth_z: d, reprojection_error_px: r, landmark_id: 0 };
        let err = KeyframeUpload::new(ctx, &gray, &[o], 4, 4, InputFill::Linear).err().expect("invalid point accepted").to_string();
        assert!(err.contains("observation 0"), "{err}");
    }
}

/// The interpolation channel is linear in inverse depth inside the points' hull: points on a plane
/// whose inverse depth is affine in the pixel (any plane, seen by a pinhole camera) are reproduced.
#[test]
fn interpolation_channel_is_exact_on_a_plane() {
    let ctx = ctx();
    let (w, h) = (40u32, 30u32);
    let inv_depth = |x: f32, y: f32| 0.5 + 0.01 * x - 0.005 * y;
    let mut rng = Rng::fresh("interpolation_channel_is_exact_on_a_plane");
    let mut obs: Vec<Observation> = [(0.0, 0.0), (39.0, 0.0), (0.0, 29.0), (39.0, 29.0)]
        .iter()
        .map(|&(x, y)| (x, y))
        .chain((0..30).map(|_| (rng.uniform(0.0, 39.0).round(), rng.uniform(0.0, 29.0).round())))
        .enumerate()
        .map(|(i, (x, y))| Observation { u: x, v: y, depth_z: 1.0 / inv_depth(x, y), reprojection_error_px: 1.0, landmark_id: i as u64 })
        .collect();
    obs.dedup_by(|a, b| a.u == b.u && a.v == b.v);
    let gray = GrayImage { width: w, height: h, data: vec![0.5; (w * h) as usize] };
    let kf = KeyframeUpload::new(ctx, &gray, &obs, w, h, InputFill::Linear).unwrap();
    let out = poisoned(Shape::new(1, 5, h, w));
    let mut rec = ctx.recorder("test");
    record_network_input(ctx, &mut rec, &kf, 2.0, 1.0, &out).unwrap();
    rec.submit();
    let got = out.download(ctx).unwrap();
    let plane = (w * h) as usize;
    let want: Vec<f32> = (0..plane).map(|p| 2.0 / (1.0 / inv_depth((p % w as usize) as f32, (p / w as usize) as f32) + 2.0)).collect();
    assert_close("interpolated proximity of a plane", &got[4 * plane..], &want, 1e-5);
}

/// The edge-aware fill's path samples round without `f64::round` (a libm call on x86-64's baseline
/// target): the pixel must be `round().clamp()`'s for every value, halves, negatives, values past
/// the image and NaN included.
#[test]
fn the_fill_rounds_path_samples_as_f64_round_does() {
    use codemapping::keyframe::fill::round_into;
    let mut rng = Rng::fresh("the_fill_rounds_path_samples_as_f64_round_does");
    let max = 255.0;
    let mut values: Vec<f64> = vec![0.0, -0.0, 0.5, 1.5, 2.5, -0.5, -1.5, 254.5, 255.5, 300.0, -300.0, 0.49999999999999994, 1e300, -1e300, f64::NAN];
    values.extend((0..256).flat_map(|i| [i as f64 + 0.5, i as f64 + 0.5 - 1e-12, i as f64 - 1e-12]));
    values.extend((0..20000).map(|_| rng.uniform(-20.0, 280.0) as f64 + rng.uniform(0.0, 1.0) as f64 * 1e-3));
    for v in values {
        assert_eq!(round_into(v, max), v.round().clamp(0.0, max) as usize, "v = {v:e}");
    }
}
