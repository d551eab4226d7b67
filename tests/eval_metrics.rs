//! Depth metrics against a hand computation.

use codemapping::eval::{depth_metrics, MetricSums};

#[test]
fn tiny_case_by_hand() {
    // gt: pixels 2 (0) and 4 (NaN) are invalid; pred: pixel 1 (0) and pixel 5 (NaN) are not covered.
    let gt = [1.0, 2.0, 0.0, 4.0, f32::NAN, 2.0];
    let pred = [1.5, 0.0, 3.0, 4.4, 1.0, f32::NAN];
    let m = depth_metrics(&pred, &gt).unwrap();
    // Valid gt: 0, 1, 3, 5 -> 4. Covered: 0 (|0.5|, rel 0.5, ratio 1.5) and 3 (|0.4|, rel 0.1, ratio 1.1).
    assert_eq!((m.valid_pixels, m.covered_pixels), (4, 2));
    assert!((m.mae - 0.45).abs() < 1e-6);
    assert!((m.rmse - ((0.25f64 + 0.16) / 2.0).sqrt()).abs() < 1e-6);
    assert!((m.absrel - 0.3).abs() < 1e-6);
    assert!((m.delta1 - 0.5).abs() < 1e-12);
    assert!((m.coverage - 0.5).abs() < 1e-12);

    let j = m.to_json();
    for key in ["mae", "rmse", "absrel", "delta1", "coverage"] {
        assert!(j[key].is_number(), "{key}");
    }
}

#[test]
fn delta_threshold_is_strict_and_symmetric() {
    let m = depth_metrics(&[1.25, 0.75, 1.24, 2.0 / 1.24], &[1.0, 1.0, 1.0, 2.0]).unwrap();
    // 1.25 is not < 1.25; 1/0.75 neither; 1.24 and gt/pred = 1.24 (prediction below gt) are.
    assert!((m.delta1 - 0.5).abs() < 1e-12);
}

#[test]
fn nothing_covered_gives_null_errors_and_zero_coverage() {
    let m = depth_metrics(&[0.0, 0.0], &[1.0, 2.0]).unwrap();
    assert_eq!(m.coverage, 0.0);
    assert!(m.mae.is_nan());
    assert!(m.to_json()["mae"].is_null());
    assert!(depth_metrics(&[1.0], &[1.0, 2.0]).is_err());
}

#[test]
fn aggregation_is_pixel_weighted() {
    // Frame A: 1 valid pixel, error 1. Frame B: 3 valid pixels, error 0. Pixel-weighted MAE = 1/4
    // (a mean of per-frame MAEs would say 1/2).
    let mut s = MetricSums::default();
    s.accumulate(&[2.0], &[1.0]).unwrap();
    s.accumulate(&[1.0, 1.0, 1.0], &[1.0, 1.0, 1.0]).unwrap();
    let m = s.metrics();
    assert!((m.mae - 0.25).abs() < 1e-12);
    assert!((m.rmse - 0.5).abs() < 1e-12);
    let mut a = MetricSums::default();
    a.accumulate(&[2.0], &[1.0]).unwrap();
    let mut b = MetricSums::default();
    b.accumulate(&[1.0, 1.0, 1.0], &[1.0, 1.0, 1.0]).unwrap();
    a.add(&b);
    assert_eq!(a, s);
}
