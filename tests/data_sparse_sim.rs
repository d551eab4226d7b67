//! Simulated sparse SLAM: the reprojection-error sampler against scipy's exponnorm, the geometry of
//! the perturbation, reproducibility, and landmark association.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use codemapping::data::resize::to_network_resolution;
use codemapping::data::rng::Rng;
use codemapping::data::sparse_sim::{
    camera_centres, choose_virtual_centre, perturb_along_line, sample_exponnorm, sample_reprojection_error, simulate_frame, simulate_keyframes, EXPONNORM_K,
    EXPONNORM_LOC, EXPONNORM_SCALE,
};
use codemapping::data::{Dataset, DatasetKind, DatasetOptions, Frame, NoiseMode, SimConfig};
use codemapping::keyframe::{Intrinsics, Pose};
use glam::{DQuat, DVec3};

fn sample() -> Dataset {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tum_fr1_rpy");
    Dataset::open(DatasetKind::Tum, &root, &DatasetOptions::default()).unwrap()
}

fn small_frame(ds: &Dataset, i: usize) -> Frame {
    to_network_resolution(&ds.frame(i).unwrap()).unwrap()
}

/// Standard normal CDF (erf by Abramowitz & Stegun 7.1.26, error < 1.5e-7).
fn phi(x: f64) -> f64 {
    let z = x / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.3275911 * z.abs());
    let poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))));
    let erf = 1.0 - poly * (-z * z).exp();
    0.5 * (1.0 + if z >= 0.0 { erf } else { -erf })
}

/// scipy.stats.exponnorm(K, loc, scale).cdf.
fn exponnorm_cdf(x: f64) -> f64 {
    let k = EXPONNORM_K;
    let z = (x - EXPONNORM_LOC) / EXPONNORM_SCALE;
    phi(z) - (1.0 / (2.0 * k * k) - z / k).exp() * phi(z - 1.0 / k)
}

#[test]
fn sampler_matches_exponnorm() {
    let mut rng = Rng::new(42);
    let n = 200_000;
    let mut xs: Vec<f64> = (0..n).map(|_| sample_exponnorm(&mut rng)).collect();
    let mean = xs.iter().sum::<f64>() / n as f64;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    // Mean loc + scale*K = 1.302 px; variance scale^2 (1 + K^2) = 0.783.
    let expected_mean = EXPONNORM_LOC + EXPONNORM_SCALE * EXPONNORM_K;
    let expected_var = EXPONNORM_SCALE.powi(2) * (1.0 + EXPONNORM_K.powi(2));
    assert!((mean - expected_mean).abs() < 0.01, "mean {mean} vs {expected_mean}");
    assert!((var / expected_var - 1.0).abs() < 0.03, "variance {var} vs {expected_var}");
    // Quantiles: the analytic CDF at the empirical p-quantile is p.
    xs.sort_by(f64::total_cmp);
    for p in [0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99] {
        let q = xs[(p * n as f64) as usize];
        assert!((exponnorm_cdf(q) - p).abs() < 0.004, "p {p}: quantile {q}, cdf {}", exponnorm_cdf(q));
    }
    // Median of scipy's exponnorm(4.31, 0.44, 0.20) is 1.0606 (bisection on the CDF; P(r < 0) = 0.1 %).
    let median = xs[n / 2];
    assert!((exponnorm_cdf(1.0606) - 0.5).abs() < 1e-3);
    assert!((median - 1.0606).abs() < 0.01, "median {median}");

    let mut rng = Rng::new(7);
    assert!((0..10_000).all(|_| sample_reprojection_error(&mut rng) > 0.0));
}

#[test]
fn rng_is_reproducible_and_streams_differ() {
    let a: Vec<u64> = (0..5)
        .map({
            let mut r = Rng::new(1);
            move |_| r.next_u64()
        })
        .collect();
    let b: Vec<u64> = (0..5)
        .map({
            let mut r = Rng::new(1);
            move |_| r.next_u64()
        })
        .collect();
    assert_eq!(a, b);
    assert_ne!(Rng::for_stream(1, 0).next_u64(), Rng::for_stream(1, 1).next_u64());
    assert_ne!(Rng::for_stream(1, 0).next_u64(), Rng::for_stream(2, 0).next_u64());
    let mut r = Rng::new(3);
    let u: Vec<f64> = (0..10_000).map(|_| r.uniform()).collect();
    assert!(u.iter().all(|x| (0.0..1.0).contains(x)));
    assert!((u.iter().sum::<f64>() / 1e4 - 0.5).abs() < 0.02);
}

#[test]
fn perturbation_reprojects_exactly_r_pixels_away_on_the_line() {
    let k = Intrinsics::new(206.92, 206.6, 127.44, 101.82, 256, 192).unwrap();
    let mut rng = Rng::new(5);
    let mut checked = 0;
    for trial in 0..4000 {
        let u = rng.uniform_range(0.0, 255.0);
        let v = rng.uniform_range(0.0, 191.0);
        let x = k.backproject(u, v, rng.uniform_range(0.4, 6.0));
        // Half synthetic image-plane centres, half general offsets (a real virtual frame).
        let dist = rng.uniform_range(0.5, 2.0);
        let centre = if trial % 2 == 0 {
            let a = rng.uniform_range(0.0, std::f64::consts::TAU);
            DVec3::new(dist * a.cos(), dist * a.sin(), 0.0)
        } else {
            DVec3::new(rng.normal(), rng.normal(), rng.normal()).normalize() * dist
        };
        let r = sample_reprojection_error(&mut rng);
        for towards in [true, false] {
            let Some(m) = perturb_along_line(&k, x, centre, r, towards) else {
                // Towards an image-plane centre is always possible.
                assert!(!(towards && trial % 2 == 0), "towards image-plane centre failed");
                continue;
            };
            let p0 = k.project(x).unwrap();
            let p1 = k.project(m).unwrap();
            assert!(((p1 - p0).length() - r).abs() < 1e-4, "reprojection {} vs r {r}", (p1 - p0).length());
            // On the line through x and the centre, on the near (towards) or far side of x.
            let along = (m - centre).cross(x - centre).length() / ((x - centre).length().powi(2));
            assert!(along < 1e-9);
            let closer = (m - centre).length() < (x - centre).length();
            assert_eq!(closer, towards);
            // The virtual camera sees the moved point on the same ray (that is what "along the line" keeps).
            assert!((m - centre).normalize().dot((x - centre).normalize()) > 1.0 - 1e-12);
            checked += 1;
        }
    }
    assert!(checked > 6000, "{checked}");
    // r = 0 leaves the point in place.
    let x = DVec3::new(0.1, 0.2, 1.0);
    let m = perturb_along_line(&k, x, DVec3::new(1.0, 0.0, 0.0), 0.0, true).unwrap();
    assert!((m - x).length() < 1e-12);
}

#[test]
fn virtual_keyframe_choice() {
    let here = Pose::from_quat_translation(DQuat::from_rotation_y(0.4), DVec3::new(1.0, 0.0, 0.0)).unwrap();
    let centres = [DVec3::new(1.1, 0.0, 0.0), DVec3::new(2.0, 0.0, 0.0), DVec3::new(4.5, 0.0, 0.0)];
    let mut rng = Rng::new(0);
    for _ in 0..20 {
        let (c, which) = choose_virtual_centre(&here, &centres, 0.5, 2.0, &mut rng);
        assert_eq!(which, Some(1));
        assert_eq!(c, centres[1]);
    }
    // None in range: synthetic, 0.5-2 m away, in the reference image plane (camera z = 0).
    for _ in 0..200 {
        let (c, which) = choose_virtual_centre(&here, &centres[..1], 0.5, 2.0, &mut rng);
        assert_eq!(which, None);
        let cam = here.inverse().transform_point(c);
        assert!(cam.z.abs() < 1e-12);
        let d = cam.length();
        assert!((0.5..=2.0).contains(&d), "{d}");
    }
}

#[test]
fn simulated_frame_errors_are_the_samples() {
    let ds = sample();
    let f = small_frame(&ds, 0);
    let centres = camera_centres(&ds.poses());
    let config = SimConfig { seed: 11, ..SimConfig::default() };
    let sim = simulate_frame(&f, &centres, &config).unwrap();
    assert_eq!(sim.points.len(), 1000);
    // The sample barely translates: the virtual keyframe is synthetic, every point uses it.
    assert_eq!(sim.virtual_frame, None);
    assert_eq!(sim.synthetic_fallbacks, 0);
    let c = f.pose.inverse().transform_point(sim.virtual_centre_world.unwrap());
    let k = f.intrinsics;
    let mut sum_r = 0.0;
    for p in &sim.points {
        assert!(p.sensor_depth > 0.0 && p.depth > 0.0 && p.error_px > 0.0);
        assert_eq!(f.depth.get(p.u as u32, p.v as u32), p.sensor_depth);
        // Rebuild the moved point from its depth on the line to the centre; it reprojects r px away.
        let x = k.backproject(p.u as f64, p.v as f64, p.sensor_depth as f64);
        let t = (p.depth as f64 - x.z) / (c.z - x.z);
        let m = x + t * (c - x);
        let px = k.project(m).unwrap();
        let dist = ((px.x - p.u as f64).powi(2) + (px.y - p.v as f64).powi(2)).sqrt();
        assert!((dist - p.error_px as f64).abs() < 1e-4, "{dist} vs {}", p.error_px);
        sum_r += p.error_px as f64;
    }
    let mean_r = sum_r / sim.points.len() as f64;
    assert!((mean_r - 1.302).abs() < 0.1, "mean r {mean_r}");
    // Depth errors of the moved points are centimetres, not metres (DESIGN.md: MAE ~2 cm).
    let mae: f64 = sim.points.iter().map(|p| (p.depth - p.sensor_depth).abs() as f64).sum::<f64>() / 1000.0;
    assert!(mae > 0.002 && mae < 0.08, "sparse MAE {mae}");
    // Strongest first.
    for w in sim.points.windows(2) {
        assert!(w[0].score >= w[1].score);
    }
}

#[test]
fn simulation_is_seeded_and_reproducible() {
    let ds = sample();
    let f = small_frame(&ds, 5);
    let centres = camera_centres(&ds.poses());
    let cfg = SimConfig { seed: 3, max_points: 300, ..SimConfig::default() };
    let a = simulate_frame(&f, &centres, &cfg).unwrap();
    let b = simulate_frame(&f, &centres, &cfg).unwrap();
    assert_eq!(a, b);
    let c = simulate_frame(&f, &centres, &SimConfig { seed: 4, ..cfg.clone() }).unwrap();
    assert_ne!(a.points, c.points);
    assert_eq!(a.points.len(), 300);
    // Same corners whatever the seed; only the noise differs.
    assert!(a.points.iter().zip(&c.points).all(|(p, q)| p.u == q.u && p.v == q.v && p.sensor_depth == q.sensor_depth));

    let none = simulate_frame(&f, &centres, &SimConfig { noise: NoiseMode::None, ..cfg }).unwrap();
    assert!(none.points.iter().all(|p| p.depth == p.sensor_depth && p.error_px == 0.0));
    assert_eq!(none.virtual_centre_world, None);
}

#[test]
fn landmarks_are_shared_between_keyframes() {
    let ds = sample();
    let frames: Vec<Frame> = [0, 2, 4, 6].iter().map(|i| small_frame(&ds, *i)).collect();
    let centres = camera_centres(&ds.poses());
    for noise in [NoiseMode::None, NoiseMode::Paper] {
        let cfg = SimConfig { noise, max_points: 500, ..SimConfig::default() };
        let kfs = simulate_keyframes(&frames, &centres, &cfg).unwrap();
        assert_eq!(kfs.len(), 4);
        let mut count: HashMap<u64, usize> = HashMap::new();
        for kf in &kfs {
            kf.validate().unwrap();
            let ids: HashSet<u64> = kf.observations.iter().map(|o| o.landmark_id).collect();
            assert_eq!(ids.len(), kf.observations.len(), "one observation per landmark per keyframe");
            for id in ids {
                *count.entry(id).or_default() += 1;
            }
        }
        let total: usize = kfs.iter().map(|k| k.observations.len()).sum();
        let shared = kfs.iter().flat_map(|k| &k.observations).filter(|o| count[&o.landmark_id] >= 2).count();
        assert!(shared as f64 > 0.3 * total as f64, "{shared} of {total} observations matched");
        for kf in &kfs {
            for o in &kf.observations {
                if count[&o.landmark_id] == 1 {
                    assert_eq!(o.reprojection_error_px, 10.0);
                } else if noise == NoiseMode::None {
                    assert_eq!(o.reprojection_error_px, 0.0);
                } else {
                    assert!(o.reprojection_error_px > 0.0 && o.reprojection_error_px < 10.0);
                }
            }
        }
        // Covisibility = shared landmark counts, symmetric.
        for a in &kfs {
            for &(other, n) in &a.covisibility {
                let b = kfs.iter().find(|k| k.id == other).unwrap();
                let ia: HashSet<u64> = a.observations.iter().map(|o| o.landmark_id).collect();
                let shared_ab = b.observations.iter().filter(|o| ia.contains(&o.landmark_id)).count() as u32;
                assert_eq!(n, shared_ab);
                assert!(b.covisibility.contains(&(a.id, n)));
            }
        }
        // Without noise, matched observations are the same surface point (within the depth tolerance).
        if noise == NoiseMode::None {
            let mut world: HashMap<u64, DVec3> = HashMap::new();
            for kf in &kfs {
                for o in &kf.observations {
                    let p = kf.pose.transform_point(kf.intrinsics.backproject(o.u as f64, o.v as f64, o.depth_z as f64));
                    if let Some(q) = world.get(&o.landmark_id) {
                        assert!((p - *q).length() < 0.1 * o.depth_z as f64 + 0.02, "landmark {} apart by {}", o.landmark_id, (p - *q).length());
                    } else {
                        world.insert(o.landmark_id, p);
                    }
                }
            }
        }
    }
}

#[test]
fn inconsistent_frame_is_an_error_not_a_panic() {
    let ds = sample();
    let mut f = small_frame(&ds, 0);
    f.depth = codemapping::keyframe::DepthImage::filled(100, 100, 1.0);
    let e = simulate_frame(&f, &[], &SimConfig::default()).unwrap_err().to_string();
    assert!(e.contains("inconsistent sizes"), "{e}");
}

#[test]
fn outliers_have_large_errors_and_the_depth_errors_they_imply() {
    use codemapping::data::sparse_sim::{SimulatedPoint, OUTLIER_ERROR_PX};
    let ds = sample();
    let f = small_frame(&ds, 0);
    let centres = camera_centres(&ds.poses());
    let plain = SimConfig { seed: 11, ..SimConfig::default() };
    // Outlier fraction 0 is the simulator as it was: the same random stream, the same points.
    let zero = simulate_frame(&f, &centres, &SimConfig { outlier_fraction: 0.0, ..plain.clone() }).unwrap();
    assert_eq!(zero.points, simulate_frame(&f, &centres, &plain).unwrap().points);

    let sim = simulate_frame(&f, &centres, &SimConfig { outlier_fraction: 0.3, ..plain.clone() }).unwrap();
    let (outliers, inliers): (Vec<&SimulatedPoint>, Vec<&SimulatedPoint>) = sim.points.iter().partition(|p| p.error_px as f64 >= OUTLIER_ERROR_PX.0);
    let share = outliers.len() as f64 / sim.points.len() as f64;
    // 30% drawn, plus the paper distribution's own tail above 4 px (under 2%).
    assert!((0.26..0.36).contains(&share), "outlier share {share}");
    assert!(outliers.iter().all(|p| p.error_px as f64 <= OUTLIER_ERROR_PX.1));
    let mean_depth_error = |ps: &[&SimulatedPoint]| ps.iter().map(|p| (p.depth - p.sensor_depth).abs() as f64).sum::<f64>() / ps.len() as f64;
    let (out_err, in_err) = (mean_depth_error(&outliers), mean_depth_error(&inliers));
    assert!(out_err > 4.0 * in_err, "outliers' depth error {out_err} m, inliers' {in_err} m");
    let bad = simulate_frame(&f, &centres, &SimConfig { outlier_fraction: 1.5, ..plain }).unwrap_err().to_string();
    assert!(bad.contains("simulator settings"), "{bad}");
}
