//! Classical baselines: Delaunay triangulation, nearest and linear fills, and the dataset evaluation.

mod common;

use std::path::Path;

use codemapping::data::rng::Rng;
use codemapping::data::{Dataset, DatasetKind, DatasetOptions, NoiseMode};
use codemapping::eval::baselines::{edge_aware_fill, linear_fill, nearest_fill, sparse_map};
use codemapping::eval::delaunay::{triangulate, triangulate_by_scan};
use codemapping::eval::{evaluate_baselines, SparsePoint};

fn area2(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Convex hull area (monotone chain).
fn hull_area(points: &[[f64; 2]]) -> f64 {
    let mut p = points.to_vec();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    let mut hull: Vec<[f64; 2]> = Vec::new();
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for q in iter {
            while hull.len() >= start + 2 && area2(hull[hull.len() - 2], hull[hull.len() - 1], *q) <= 0.0 {
                hull.pop();
            }
            hull.push(*q);
        }
        hull.pop();
    }
    let mut a = 0.0;
    for i in 0..hull.len() {
        let (p, q) = (hull[i], hull[(i + 1) % hull.len()]);
        a += p[0] * q[1] - q[0] * p[1];
    }
    a.abs() / 2.0
}

fn check_delaunay(points: &[[f64; 2]]) -> Vec<[usize; 3]> {
    let tris = triangulate(points);
    let mut total = 0.0;
    for t in &tris {
        let [a, b, c] = t.map(|i| points[i]);
        let ar = area2(a, b, c);
        assert!(ar > 0.0, "triangles are counter-clockwise and non-degenerate");
        total += ar / 2.0;
        // Empty circumcircle (in-circle determinant, exact for these small integer coordinates).
        for (i, d) in points.iter().enumerate() {
            if t.contains(&i) {
                continue;
            }
            let r = |p: [f64; 2]| (p[0] - d[0], p[1] - d[1], (p[0] - d[0]).powi(2) + (p[1] - d[1]).powi(2));
            let (ax, ay, al) = r(a);
            let (bx, by, bl) = r(b);
            let (cx, cy, cl) = r(c);
            let det = ax * (by * cl - bl * cy) - ay * (bx * cl - bl * cx) + al * (bx * cy - by * cx);
            assert!(det <= 0.0, "point {i} inside the circumcircle of {t:?}");
        }
    }
    // The triangles tile the convex hull.
    assert!((total - hull_area(points)).abs() < 1e-6 * hull_area(points).max(1.0), "area {total} vs hull {}", hull_area(points));
    tris
}

#[test]
fn delaunay_random_points() {
    let mut rng = Rng::new(9);
    let pts: Vec<[f64; 2]> = (0..300).map(|_| [rng.below(256) as f64, rng.below(192) as f64]).collect();
    check_delaunay(&pts);
}

#[test]
fn delaunay_grid_points_cocircular_and_collinear() {
    // A 10x8 grid: every cell is cocircular, the hull is collinear runs. 2n - 2 - h triangles.
    let pts: Vec<[f64; 2]> = (0..80).map(|i| [(i % 10) as f64 * 3.0, (i / 10) as f64 * 3.0]).collect();
    let tris = check_delaunay(&pts);
    assert_eq!(tris.len(), 2 * 80 - 2 - 32);
    // Duplicates and too few points.
    let mut dup = pts.clone();
    dup.extend_from_slice(&pts[..10]);
    assert_eq!(triangulate(&dup).len(), tris.len());
    assert!(triangulate(&pts[..2]).is_empty());
    assert!(triangulate(&[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]).is_empty());
}

/// The cavity search finds the triangles the full scan finds, so the triangulations are the same
/// triangles in the same order (the fills' pixels on shared edges depend on it): random points at
/// 1/16 px, in raster order (as the network input lists them), clustered, on a grid (cocircular),
/// with duplicates, and few.
#[test]
fn delaunay_cavity_search_gives_the_scans_triangles_in_order() {
    // The tests' fresh seed (printed; CODEMAPPING_TEST_SEED replays it) drives the point sampler.
    let seed = common::Rng::fresh("delaunay_cavity_search_gives_the_scans_triangles_in_order").next_u64();
    let mut rng = Rng::new(seed);
    let mut at = |n: usize, w: u64, h: u64| -> Vec<[f64; 2]> { (0..n).map(|_| [rng.below(w * 16) as f64 / 16.0, rng.below(h * 16) as f64 / 16.0]).collect() };
    let random = at(1000, 256, 192);
    let mut raster: Vec<[f64; 2]> = at(800, 256, 192).into_iter().map(|p| [p[0].round(), p[1].round()]).collect();
    raster.sort_by(|a, b| a[1].total_cmp(&b[1]).then(a[0].total_cmp(&b[0])));
    let mut clustered: Vec<[f64; 2]> = at(400, 8, 6).into_iter().map(|p| [p[0] + 100.0, p[1] + 50.0]).collect();
    clustered.extend(at(60, 256, 192));
    let grid: Vec<[f64; 2]> = (0..600).map(|i| [(i % 30) as f64 * 4.0, (i / 30) as f64 * 4.0]).collect();
    let mut duplicates = at(300, 64, 48);
    duplicates.extend_from_within(..150);
    let mut sets = vec![random, raster, clustered, grid, duplicates];
    sets.extend((3..12).map(|n| at(n, 32, 24)));
    for (i, points) in sets.iter().enumerate() {
        let (fast, scan) = (triangulate(points), triangulate_by_scan(points));
        assert!(i >= 5 || scan.len() > points.len() / 2, "set {i} (seed {seed}) has triangles");
        assert_eq!(fast, scan, "set {i} ({} points, seed {seed})", points.len());
    }
}

fn random_points(rng: &mut Rng, n: usize, depth: impl Fn(f64, f64) -> f64) -> Vec<SparsePoint> {
    (0..n)
        .map(|_| {
            let (u, v) = (rng.below(64) as f64, rng.below(48) as f64);
            SparsePoint { u: u as f32, v: v as f32, depth: depth(u, v) as f32 }
        })
        .collect()
}

#[test]
fn linear_fills_are_exact_on_planes() {
    let mut rng = Rng::new(1);
    // Inverse depth affine in (u, v): a 3D plane seen by a pinhole camera.
    let inv = |u: f64, v: f64| 1.0 / (0.5 + 0.004 * u - 0.003 * v);
    let pts = random_points(&mut rng, 60, inv);
    let pred = linear_fill(&pts, 64, 48, true);
    let xy: Vec<[f64; 2]> = pts.iter().map(|p| [p.u as f64, p.v as f64]).collect();
    let tris = triangulate(&xy);
    let mut inside = 0;
    for y in 0..48 {
        for x in 0..64 {
            let (px, py) = (x as f64, y as f64);
            let in_hull = tris.iter().any(|t| {
                let [a, b, c] = t.map(|i| xy[i]);
                area2(a, b, [px, py]) >= 0.0 && area2(b, c, [px, py]) >= 0.0 && area2(c, a, [px, py]) >= 0.0
            });
            let d = pred[y * 64 + x];
            assert!(d > 0.0, "every pixel filled");
            if in_hull {
                inside += 1;
                assert!((d as f64 / inv(px, py) - 1.0).abs() < 1e-5, "({x},{y}) {d} vs {}", inv(px, py));
            }
        }
    }
    assert!(inside > 64 * 48 / 2);

    // Depth affine in (u, v) with the depth-linear variant.
    let lin = |u: f64, v: f64| 1.0 + 0.01 * u + 0.02 * v;
    let pts = random_points(&mut rng, 60, lin);
    let pred = linear_fill(&pts, 64, 48, false);
    let xy: Vec<[f64; 2]> = pts.iter().map(|p| [p.u as f64, p.v as f64]).collect();
    for t in triangulate(&xy) {
        let [a, b, c] = t.map(|i| xy[i]);
        let (cx, cy) = (((a[0] + b[0] + c[0]) / 3.0).round(), ((a[1] + b[1] + c[1]) / 3.0).round());
        if area2(a, b, [cx, cy]) > 0.0 && area2(b, c, [cx, cy]) > 0.0 && area2(c, a, [cx, cy]) > 0.0 {
            let d = pred[cy as usize * 64 + cx as usize] as f64;
            assert!((d - lin(cx, cy)).abs() < 1e-5);
        }
    }
}

#[test]
fn edge_aware_fill_is_the_linear_fill_without_depth_jumps() {
    // Depth within 10% over the image (no triangle spans a jump): whatever the image, the linear fill.
    let mut rng = Rng::new(3);
    let gray: Vec<f32> = (0..64 * 48).map(|_| rng.below(1000) as f32 / 1000.0).collect();
    let pts = random_points(&mut rng, 60, |u, v| 2.0 + 0.002 * u + 0.001 * v);
    assert_eq!(edge_aware_fill(&pts, &gray, 64, 48).unwrap(), linear_fill(&pts, 64, 48, true));
}

#[test]
fn edge_aware_fill_follows_the_image_edge_at_a_depth_jump() {
    // A near surface (1 m, gray 0.2) left of a vertical contour, a far one (3 m, gray 0.8) right of
    // it, at x = 30.5 where the image edge is too. Points on both sides, none within 3 px of the
    // contour: the linear fill ramps across the gap, the edge-aware fill keeps each side's depth.
    let (w, h) = (64u32, 48u32);
    let depth = |x: f64| if x <= 30.0 { 1.0 } else { 3.0 };
    let gray: Vec<f32> = (0..w * h).map(|i| if (i % w) as f64 <= 30.0 { 0.2 } else { 0.8 }).collect();
    let mut rng = Rng::new(4);
    let pts: Vec<SparsePoint> = random_points(&mut rng, 400, |u, _| depth(u)).into_iter().filter(|p| (p.u as f64 - 30.5).abs() > 3.0).collect();
    let linear = linear_fill(&pts, w, h, true);
    let edge_aware = edge_aware_fill(&pts, &gray, w, h).unwrap();
    let (mut err_linear, mut err_edge_aware, mut n) = (0.0f64, 0.0f64, 0);
    for y in 8..40 {
        for x in 27..=34 {
            let i = (y * w + x) as usize;
            let truth = depth(x as f64);
            err_linear += (linear[i] as f64 - truth).abs();
            err_edge_aware += (edge_aware[i] as f64 - truth).abs();
            n += 1;
        }
    }
    let (err_linear, err_edge_aware) = (err_linear / n as f64, err_edge_aware / n as f64);
    assert!(err_linear > 0.3, "the gap is wide enough for the linear fill to ramp: {err_linear}");
    assert!(err_edge_aware < 0.1 * err_linear, "edge-aware {err_edge_aware} m against linear {err_linear} m");
    // Away from the contour both fills are exact.
    for y in 8..40 {
        for x in [5u32, 58] {
            let i = (y * w + x) as usize;
            assert!((edge_aware[i] as f64 - depth(x as f64)).abs() < 1e-5 && (linear[i] as f64 - depth(x as f64)).abs() < 1e-5);
        }
    }
}

#[test]
fn edge_aware_fill_needs_a_guide_of_the_fill_size() {
    let pts = [SparsePoint { u: 1.0, v: 1.0, depth: 1.0 }];
    let err = edge_aware_fill(&pts, &[0.5; 12], 4, 4).err().expect("a 12-pixel guide for 4x4 accepted").to_string();
    assert!(err.contains("guide image") && err.contains("4x4"), "{err}");
}

#[test]
fn nearest_fill_matches_brute_force() {
    let mut rng = Rng::new(2);
    let pts = random_points(&mut rng, 40, |u, v| 1.0 + u + 100.0 * v);
    let pred = nearest_fill(&pts, 64, 48);
    for y in 0..48 {
        for x in 0..64 {
            let mut best = (f64::INFINITY, 0usize);
            for (i, p) in pts.iter().enumerate() {
                let d2 = (p.u as f64 - x as f64).powi(2) + (p.v as f64 - y as f64).powi(2);
                if d2 < best.0 {
                    best = (d2, i);
                }
            }
            // Ties may pick either equidistant point: compare distances, not indices.
            let got = pts.iter().find(|p| p.depth == pred[y * 64 + x]).unwrap();
            let dg = (got.u as f64 - x as f64).powi(2) + (got.v as f64 - y as f64).powi(2);
            assert_eq!(dg, best.0, "pixel ({x},{y})");
        }
    }
    assert!(nearest_fill(&[], 4, 4).iter().all(|d| *d == 0.0));
}

#[test]
fn sparse_map_places_points() {
    let pts = [
        SparsePoint { u: 1.0, v: 2.0, depth: 3.0 },
        SparsePoint { u: 1.2, v: 1.8, depth: 9.0 }, // same pixel: the first wins
        SparsePoint { u: 3.0, v: 0.0, depth: 1.0 },
        SparsePoint { u: 9.0, v: 0.0, depth: 1.0 }, // outside
        SparsePoint { u: 0.0, v: 0.0, depth: f32::NAN },
    ];
    let m = sparse_map(&pts, 4, 3);
    let mut expected = vec![0.0; 12];
    expected[2 * 4 + 1] = 3.0;
    expected[3] = 1.0;
    assert_eq!(m, expected);
}

#[test]
fn evaluates_the_sample() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy");
    let ds = Dataset::open(DatasetKind::Tum, &root, &DatasetOptions::default()).unwrap();
    let report = evaluate_baselines(&ds, Some(12), 1000, NoiseMode::Paper, 0).unwrap();
    assert_eq!(report.frames, 12);
    assert_eq!(report.mean_points, 1000.0);
    let sparse = report.method("sparse").unwrap();
    let interp = report.method("interp").unwrap();
    let nearest = report.method("nearest").unwrap();
    // Sparse points: about 2 % of the pixels, centimetre errors; fills cover everything.
    assert!(sparse.coverage > 0.015 && sparse.coverage < 0.03, "{}", sparse.coverage);
    assert!(sparse.mae > 0.005 && sparse.mae < 0.06, "{}", sparse.mae);
    assert_eq!(interp.coverage, 1.0);
    assert!(interp.mae > 0.02 && interp.mae < 0.2, "{}", interp.mae);
    assert!(interp.mae <= nearest.mae);
    assert!(interp.delta1 > 0.8);

    // The error anatomy: the classes partition the pixels, no point lies outside its own hull,
    // and interpolation errs most at depth edges and least on smooth near surfaces.
    use codemapping::eval::PixelClass;
    for (name, m) in &report.methods {
        let classes = m.classes.unwrap_or_else(|| panic!("{name} has no classes"));
        assert_eq!(classes.iter().map(|c| c.pixels).sum::<u64>(), m.valid_pixels, "{name}");
    }
    assert_eq!(sparse.class(PixelClass::OutsideHull).unwrap().covered_pixels, 0);
    let class_mae = |c| interp.class(c).unwrap().mae.unwrap();
    assert!(class_mae(PixelClass::Edge) > 2.0 * class_mae(PixelClass::Smooth), "{:?}", interp.classes);

    let j = report.to_json();
    assert_eq!(j["dataset"], "tum");
    assert_eq!(j["frames"], 12);
    assert_eq!(j["noise"], "paper");
    assert_eq!(j["points"], 1000);
    for name in ["sparse", "interp"] {
        for key in ["mae", "rmse", "absrel", "delta1", "coverage"] {
            assert!(j["methods"][name][key].is_number(), "{name}.{key}");
        }
        for class in ["edge", "outside_hull", "far", "smooth"] {
            assert!(j["methods"][name]["classes"][class]["pixels"].is_u64(), "{name}.classes.{class}");
        }
    }

    // Reproducible, and sensor depth makes the sparse points exact.
    let again = evaluate_baselines(&ds, Some(12), 1000, NoiseMode::Paper, 0).unwrap();
    assert_eq!(again, report);
    let none = evaluate_baselines(&ds, Some(4), 200, NoiseMode::None, 0).unwrap();
    assert_eq!(none.method("sparse").unwrap().mae, 0.0);
    assert_eq!(none.to_json()["noise"], "none");
}

/// The uncertainty gate keeps the network where its uncertainty is at most the given share of its
/// depth (the boundary included) and takes the fill elsewhere, also where the network has no depth.
#[test]
fn the_uncertainty_gate_falls_back_to_the_fill_where_the_network_is_unsure() {
    use codemapping::eval::network::uncertainty_gate;
    let depth = [2.0, 2.0, 2.0, 0.0];
    let sigma = [0.1, 0.2, 0.5, 0.0];
    let fill = [1.0, 1.5, 3.0, 4.0];
    assert_eq!(uncertainty_gate(&depth, &sigma, &fill, 0.1), vec![2.0, 2.0, 3.0, 4.0]);
    assert_eq!(uncertainty_gate(&depth, &sigma, &fill, 0.01), vec![1.0, 1.5, 3.0, 4.0]);
    assert_eq!(uncertainty_gate(&depth, &sigma, &fill, 1.0), vec![2.0, 2.0, 2.0, 4.0]);
}
