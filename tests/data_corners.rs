//! FAST-9 corners with non-maximum suppression.

use std::path::Path;

use codemapping::data::corners::{detect_fast, fast9_scores, DEFAULT_FAST_THRESHOLD};
use codemapping::data::resize::to_network_resolution;
use codemapping::data::{Dataset, DatasetKind, DatasetOptions};
use codemapping::keyframe::GrayImage;

fn square() -> GrayImage {
    let mut img = GrayImage::filled(40, 40, 0.2);
    for y in 15..25 {
        for x in 15..25 {
            img.data[y * 40 + x] = 0.8;
        }
    }
    img
}

#[test]
fn square_corners_only() {
    let img = square();
    let corners = detect_fast(&img, 0.1);
    assert!(corners.len() >= 4, "{corners:?}");
    let square_corners = [(15.0, 15.0), (24.0, 15.0), (15.0, 24.0), (24.0, 24.0)];
    for c in &corners {
        let near = square_corners.iter().any(|(x, y)| (c.x as f64 - x).abs() <= 2.0 && (c.y as f64 - y).abs() <= 2.0);
        assert!(near, "corner away from the square's corners: {c:?}");
        assert!(c.score > 0.1 && c.score <= 0.6 + 1e-6);
    }
    for (x, y) in square_corners {
        assert!(corners.iter().any(|c| (c.x as f64 - x).abs() <= 2.0 && (c.y as f64 - y).abs() <= 2.0));
    }
    // Strongest first, and no two survivors are 8-neighbours.
    for w in corners.windows(2) {
        assert!(w[0].score >= w[1].score);
    }
    for a in &corners {
        for b in &corners {
            if a != b {
                assert!((a.x as i32 - b.x as i32).abs() > 1 || (a.y as i32 - b.y as i32).abs() > 1);
            }
        }
    }
}

#[test]
fn score_is_the_largest_threshold() {
    let img = square();
    let scores = fast9_scores(&img, 0.0);
    let (i, best) = scores.iter().enumerate().fold((0, 0.0f32), |acc, (i, s)| if *s > acc.1 { (i, *s) } else { acc });
    assert!(best > 0.0);
    // Just below its score the pixel is a corner, at its score it is not.
    assert!(fast9_scores(&img, best - 1e-4)[i] > 0.0);
    assert_eq!(fast9_scores(&img, best)[i], 0.0);
    // Flat images have none; borders are never corners.
    assert!(detect_fast(&GrayImage::filled(30, 30, 0.5), 0.0).is_empty());
    for (i, s) in scores.iter().enumerate() {
        let (x, y) = (i % 40, i / 40);
        if x < 3 || y < 3 || x >= 37 || y >= 37 {
            assert_eq!(*s, 0.0);
        }
    }
}

#[test]
fn enough_corners_on_the_sample() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy");
    let ds = Dataset::open(DatasetKind::Tum, &root, &DatasetOptions::default()).unwrap();
    let f = to_network_resolution(&ds.frame(0).unwrap()).unwrap();
    let corners = detect_fast(&f.gray, DEFAULT_FAST_THRESHOLD);
    assert!(corners.len() >= 1000, "{} corners", corners.len());
}
