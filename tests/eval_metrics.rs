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
    assert!(depth_metrics(&[1.0], &[1.0, 2.0]).unwrap_err().to_string().contains("prediction has 1 pixels, ground truth 2"));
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

#[test]
fn pixel_classes_follow_the_design_rules_in_their_order() {
    use codemapping::eval::{classify, PixelClass, SparsePoint};
    // 24x20: 1 m left of x = 12, 2 m right of it (a 100% jump), 4 m (far) in rows 16 and below
    // of the left half; points span the square (3..=20, 3..=16).
    let (w, h) = (24u32, 20u32);
    let gt: Vec<f32> = (0..w * h)
        .map(|i| {
            let (x, y) = (i % w, i / w);
            if x >= 12 {
                2.0
            } else if y >= 16 {
                4.0
            } else {
                1.0
            }
        })
        .collect();
    let corners = [(3.0, 3.0), (20.0, 3.0), (20.0, 16.0), (3.0, 16.0), (10.0, 9.0)];
    let points: Vec<SparsePoint> = corners.iter().map(|&(u, v)| SparsePoint { u, v, depth: 1.0 }).collect();
    let classes = classify(&gt, w, h, &points);
    let at = |x: u32, y: u32| classes[(y * w + x) as usize];
    assert_eq!(at(0, 0), PixelClass::OutsideHull);
    assert_eq!(at(21, 10), PixelClass::OutsideHull, "right of the hull");
    assert_eq!(at(3, 3), PixelClass::Smooth, "a hull vertex is inside");
    assert_eq!(at(20, 16), PixelClass::Smooth, "a hull vertex, 8 px from the nearest jump");
    assert_eq!(at(5, 8), PixelClass::Smooth);
    // The jump between x = 11 and 12: x = 9..=14 are within 2 px of it, x = 8 and 15 are not.
    for x in 9..=14 {
        assert_eq!(at(x, 8), PixelClass::Edge, "x = {x}");
    }
    assert_eq!((at(8, 8), at(15, 8)), (PixelClass::Smooth, PixelClass::Smooth));
    // Row 16 at x = 5 is 4 m deep and borders the 1 m / 4 m jump: edge comes before far.
    assert_eq!(at(5, 16), PixelClass::Edge);
    // Far: beyond 3 m, away from any jump.
    let deep: Vec<f32> = vec![4.0; (w * h) as usize];
    assert_eq!(classify(&deep, w, h, &points)[(8 * w + 5) as usize], PixelClass::Far);
    // Holes (0 = no ground truth) are not jumps.
    let mut holes = vec![1.0f32; (w * h) as usize];
    holes[(8 * w + 8) as usize] = 0.0;
    assert_eq!(classify(&holes, w, h, &points)[(8 * w + 9) as usize], PixelClass::Smooth);
    // Points without area: every pixel is outside their hull.
    let line: Vec<SparsePoint> = (0..5).map(|i| SparsePoint { u: 3.0 + i as f32, v: 5.0, depth: 1.0 }).collect();
    assert!(classify(&gt, w, h, &line).iter().all(|c| *c == PixelClass::OutsideHull));
}

#[test]
fn class_metrics_partition_the_pixels_and_need_every_image_classified() {
    use codemapping::eval::PixelClass;
    let gt = [1.0, 1.0, 2.0, 2.0, 0.0];
    let pred = [1.5, 0.0, 2.0, 3.0, 1.0];
    let classes = [PixelClass::Edge, PixelClass::Edge, PixelClass::Far, PixelClass::Smooth, PixelClass::Smooth];
    let mut s = MetricSums::default();
    s.accumulate_classified(&pred, &gt, &classes).unwrap();
    let m = s.metrics();
    let plain = depth_metrics(&pred, &gt).unwrap();
    assert_eq!((m.mae, m.rmse, m.coverage), (plain.mae, plain.rmse, plain.coverage), "classes change nothing else");
    let edge = m.class(PixelClass::Edge).unwrap();
    assert_eq!((edge.pixels, edge.covered_pixels, edge.mae), (2, 1, Some(0.5)));
    assert_eq!(m.class(PixelClass::Smooth).unwrap().pixels, 1, "no ground truth, no pixel");
    let total: u64 = m.classes.unwrap().iter().map(|c| c.pixels).sum();
    assert_eq!(total, m.valid_pixels);
    assert_eq!(m.class(PixelClass::OutsideHull).unwrap().mae, None, "an empty class has no MAE");
    assert!(s.accumulate_classified(&pred, &gt, &classes[..4]).unwrap_err().to_string().contains("4 pixel classes"));
    // One image without classes: the classes would describe a subset, so none are reported.
    s.accumulate(&pred, &gt).unwrap();
    assert_eq!(s.metrics().classes, None);
    assert!(s.metrics().to_json().get("classes").is_none());
}
