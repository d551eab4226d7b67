//! Resizing to the network resolution: area filter for gray, nearest valid sample for depth.

use std::path::Path;

use codemapping::data::resize::{resize_depth_nearest_valid, resize_gray_area, to_network_resolution};
use codemapping::data::{Dataset, DatasetKind, DatasetOptions};
use codemapping::keyframe::{DepthImage, GrayImage};

fn ramp(w: u32, h: u32) -> GrayImage {
    let data = (0..w * h).map(|i| ((i % w) as f32 * 3.0 + (i / w) as f32) / (3.0 * w as f32 + h as f32)).collect();
    GrayImage::new(w, h, data).unwrap()
}

#[test]
fn area_filter_halving_is_the_2x2_box() {
    let img = ramp(8, 6);
    let half = resize_gray_area(&img, 4, 3).unwrap();
    for y in 0..3 {
        for x in 0..4 {
            let box_mean = (img.get(2 * x, 2 * y) + img.get(2 * x + 1, 2 * y) + img.get(2 * x, 2 * y + 1) + img.get(2 * x + 1, 2 * y + 1)) / 4.0;
            assert!((half.get(x, y) - box_mean).abs() < 1e-6);
        }
    }
}

#[test]
fn area_filter_keeps_mean_and_linear_ramps() {
    // 320x240 -> 256x192 (ratio 1.25): the overall mean is preserved, and a linear ramp stays linear
    // with the pixel-centre mapping x_in = (x_out + 0.5) * 1.25 - 0.5 (up to the staircase of the
    // pixelated input: at most 0.1 px here, where a quarter-pixel offset would show 0.25).
    let (w, h) = (320u32, 240u32);
    let data: Vec<f32> = (0..w * h).map(|i| (i % w) as f32 / (w - 1) as f32).collect();
    let img = GrayImage::new(w, h, data).unwrap();
    let out = resize_gray_area(&img, 256, 192).unwrap();
    let mean_in: f64 = img.data.iter().map(|v| *v as f64).sum::<f64>() / img.data.len() as f64;
    let mean_out: f64 = out.data.iter().map(|v| *v as f64).sum::<f64>() / out.data.len() as f64;
    assert!((mean_in - mean_out).abs() < 1e-6);
    for x in 0..256u32 {
        let x_in = (x as f64 + 0.5) * 1.25 - 0.5;
        let expected = x_in / (w - 1) as f64;
        assert!((out.get(x, 100) as f64 - expected).abs() * (w - 1) as f64 <= 0.1 + 1e-4, "x {x}");
    }
}

#[test]
fn depth_takes_nearest_valid_sample_never_a_blend() {
    // Two surfaces (1 m and 3 m) and holes; every output is one of the input values or 0.
    let (w, h) = (20u32, 10u32);
    let mut data = vec![0.0f32; (w * h) as usize];
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            data[i] = if (x + y) % 7 == 0 {
                0.0
            } else if x < 9 {
                1.0
            } else {
                3.0
            };
        }
    }
    let img = DepthImage::new(w, h, data).unwrap();
    let out = resize_depth_nearest_valid(&img, 16, 8).unwrap();
    assert!(out.data.iter().all(|d| *d == 0.0 || *d == 1.0 || *d == 3.0));
    assert!(out.data.iter().filter(|d| **d > 0.0).count() >= 120, "few holes survive");

    // All-invalid footprint gives 0; a single valid sample in the footprint is taken even off-centre.
    let mut sparse = DepthImage::filled(4, 4, 0.0);
    sparse.data[5] = 2.0; // (1, 1), in the top-left 2x2 block
    let half = resize_depth_nearest_valid(&sparse, 2, 2).unwrap();
    assert_eq!(half.data, vec![2.0, 0.0, 0.0, 0.0]);

    // Identity size is the identity.
    assert_eq!(resize_depth_nearest_valid(&img, w, h).unwrap(), img);
}

#[test]
fn sample_frame_to_network_resolution() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy");
    let ds = Dataset::open(DatasetKind::Tum, &root, &DatasetOptions::default()).unwrap();
    let f = ds.frame(0).unwrap();
    let s = to_network_resolution(&f).unwrap();
    assert_eq!((s.gray.width, s.gray.height, s.depth.width, s.depth.height), (256, 192, 256, 192));
    assert_eq!((s.intrinsics.width, s.intrinsics.height), (256, 192));
    assert!((s.intrinsics.fx - f.intrinsics.fx * 0.8).abs() < 1e-9);
    assert!((s.intrinsics.cx - ((f.intrinsics.cx + 0.5) * 0.8 - 0.5)).abs() < 1e-9);
    // Depth values are input values (nearest valid sample).
    let mut input: Vec<u32> = f.depth.data.iter().map(|d| d.to_bits()).collect();
    input.sort_unstable();
    assert!(s.depth.data.iter().all(|d| input.binary_search(&d.to_bits()).is_ok()));
    let valid_in = f.depth.valid_count() as f64 / f.depth.data.len() as f64;
    let valid_out = s.depth.valid_count() as f64 / s.depth.data.len() as f64;
    assert!(valid_out >= valid_in - 0.01, "{valid_in} -> {valid_out}");
}
