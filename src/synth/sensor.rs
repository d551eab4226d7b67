//! Camera and depth-sensor models applied to a ray-cast frame on the host: exposure, gamma, blur
//! and noise for the gray image; optional Kinect-like or RealSense-like degradations for the depth.

use crate::data::rng::Rng;

/// One frame's random camera settings.
#[derive(Clone, Copy, Debug)]
pub struct CameraResponse {
    /// Multiplies the auto exposure (which maps the 95th radiance percentile to 0.85).
    pub exposure: f32,
    pub gamma: f32,
    /// Gaussian blur sigma in pixels (0 = none): defocus and motion.
    pub blur_sigma: f32,
    /// Read noise (constant) and shot noise (grows with sqrt of the signal), in [0, 1] units.
    pub read_noise: f32,
    pub shot_noise: f32,
}

impl CameraResponse {
    pub fn random(rng: &mut Rng) -> Self {
        CameraResponse {
            exposure: rng.uniform_range(0.6, 1.4) as f32,
            gamma: rng.uniform_range(1.8, 2.4) as f32,
            blur_sigma: if rng.uniform() < 0.3 { 0.0 } else { rng.uniform_range(0.3, 1.2) as f32 },
            read_noise: rng.uniform_range(0.002, 0.012) as f32,
            shot_noise: rng.uniform_range(0.0, 0.02) as f32,
        }
    }
}

/// Separable Gaussian blur with clamped borders (a no-op for sigma < 0.1).
pub fn gaussian_blur(v: &[f32], w: usize, h: usize, sigma: f32) -> Vec<f32> {
    if sigma < 0.1 {
        return v.to_vec();
    }
    let r = (3.0 * sigma).ceil() as i64;
    let kernel: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let norm: f32 = kernel.iter().sum();
    let pass = |src: &[f32], horizontal: bool| {
        let mut dst = vec![0.0; src.len()];
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let mut acc = 0.0;
                for (k, wk) in kernel.iter().enumerate() {
                    let o = k as i64 - r;
                    let (sx, sy) = if horizontal { ((x + o).clamp(0, w as i64 - 1), y) } else { (x, (y + o).clamp(0, h as i64 - 1)) };
                    acc += wk * src[(sy * w as i64 + sx) as usize];
                }
                dst[(y * w as i64 + x) as usize] = acc / norm;
            }
        }
        dst
    };
    pass(&pass(v, true), false)
}

/// Gray image in [0, 1] (8-bit steps) from linear radiance, auto-exposed ([`auto_exposure_gain`]).
pub fn develop(radiance: &[f32], w: usize, h: usize, response: &CameraResponse, rng: &mut Rng) -> Vec<f32> {
    develop_at_gain(radiance, w, h, response, auto_exposure_gain(radiance, response), rng)
}

/// The gain that maps the 95th radiance percentile to 0.85, times the response's exposure.
pub fn auto_exposure_gain(radiance: &[f32], response: &CameraResponse) -> f32 {
    let mut sorted: Vec<f32> = radiance.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let p95 = sorted.get(sorted.len() * 95 / 100).copied().unwrap_or(1.0).max(1e-6);
    0.85 / p95 * response.exposure
}

/// [`develop`] at a given gain (a camera whose exposure is held, as for a steady-camera scene).
pub fn develop_at_gain(radiance: &[f32], w: usize, h: usize, response: &CameraResponse, gain: f32, rng: &mut Rng) -> Vec<f32> {
    let toned: Vec<f32> = radiance.iter().map(|&r| (r * gain).clamp(0.0, 1.0).powf(1.0 / response.gamma)).collect();
    let blurred = gaussian_blur(&toned, w, h, response.blur_sigma);
    blurred
        .iter()
        .map(|&v| {
            let noisy = v + response.read_noise * rng.normal() as f32 + response.shot_noise * v.sqrt() * rng.normal() as f32;
            (noisy.clamp(0.0, 1.0) * 255.0).round() / 255.0
        })
        .collect()
}

/// Kinect v1-like depth degradations (Khoshelham & Elberink 2012; Nguyen et al. 2012).
#[derive(Clone, Copy, Debug)]
pub struct KinectModel {
    /// Below this |cos| of the incidence angle the return is lost.
    pub grazing_cos: f32,
    /// Probability that a pixel on the far side of a depth edge is lost.
    pub edge_dropout: f32,
    pub max_range_m: f32,
}

impl KinectModel {
    pub fn random(rng: &mut Rng) -> Self {
        KinectModel {
            grazing_cos: rng.uniform_range(0.08, 0.2) as f32,
            edge_dropout: rng.uniform_range(0.3, 0.8) as f32,
            max_range_m: rng.uniform_range(5.0, 8.0) as f32,
        }
    }

    /// Degrades `depth` (0 = none) in place, given the |cos| of incidence per pixel.
    pub fn degrade(&self, depth: &mut [f32], cos_incidence: &[f32], w: usize, h: usize, rng: &mut Rng) {
        let exact = depth.to_vec();
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let d = exact[i];
                if d <= 0.0 {
                    continue;
                }
                // Far side of a depth discontinuity: the projector's shadow and mixed pixels.
                let nearer_neighbour = [(0i64, -1i64), (0, 1), (-1, 0), (1, 0)].iter().any(|&(dx, dy)| {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h && {
                        let n = exact[ny as usize * w + nx as usize];
                        n > 0.0 && n < d * 0.96
                    }
                });
                let lost = cos_incidence[i] < self.grazing_cos || d > self.max_range_m || (nearer_neighbour && (rng.uniform() as f32) < self.edge_dropout);
                if lost {
                    depth[i] = 0.0;
                    continue;
                }
                // Axial noise growing with distance, then the disparity quantisation (1/8 px steps:
                // a depth step of 2.85e-3 d^2 m).
                let sigma = 0.0012 + 0.0019 * (d - 0.4) * (d - 0.4);
                let noisy = (d + sigma * rng.normal() as f32).max(0.05);
                let step = 2.85e-3f32;
                depth[i] = 1.0 / (((1.0 / noisy) / step).round().max(1.0) * step);
            }
        }
    }
}

/// Intel RealSense D400-like active-stereo depth (Keselman et al. 2017; Ahn et al. 2019), aligned
/// to the left imager: the right imager's occlusion shadow left of every foreground edge, depth
/// noise growing with d^2 from the sub-pixel disparity error (half of it shared by 4x4-pixel
/// blocks, as the stereo matcher's windows correlate it), and speckle holes where matching fails.
#[derive(Clone, Copy, Debug)]
pub struct RealSenseModel {
    /// Distance from the left to the right imager (m), along the camera's +x.
    pub baseline_m: f32,
    /// RMS disparity error (pixels of the image the model runs on).
    pub disparity_sigma_px: f32,
    /// Probability per pixel that a speckle hole (radius 1-2 px) is centred there.
    pub speckle_probability: f32,
    pub max_range_m: f32,
}

impl RealSenseModel {
    /// D435-like: 50 mm baseline, 0.05-0.15 px disparity RMS (Intel's spec: < 2% at 2 m).
    pub fn random(rng: &mut Rng) -> Self {
        RealSenseModel {
            baseline_m: rng.uniform_range(0.045, 0.055) as f32,
            disparity_sigma_px: rng.uniform_range(0.05, 0.15) as f32,
            speckle_probability: rng.uniform_range(0.001, 0.006) as f32,
            max_range_m: rng.uniform_range(4.0, 8.0) as f32,
        }
    }

    /// The depth noise's standard deviation (m) at depth `d` for focal length `fx` (pixels).
    pub fn depth_sigma(&self, d: f32, fx: f32) -> f32 {
        d * d * self.disparity_sigma_px / (fx * self.baseline_m)
    }

    /// Degrades `depth` (row-major `w` x `h`, m, 0 = none) in place; `fx` in pixels.
    pub fn degrade(&self, depth: &mut [f32], fx: f32, w: usize, h: usize, rng: &mut Rng) {
        let exact = depth.to_vec();
        let fb = fx * self.baseline_m;
        // The right imager sees a point of pixel x at x - disparity: a point is in the shadow when a
        // nearer one to its right lands at or left of it there.
        for y in 0..h {
            let mut leftmost_right_view = f32::INFINITY;
            for x in (0..w).rev() {
                let d = exact[y * w + x];
                if d <= 0.0 {
                    continue;
                }
                let at = x as f32 - fb / d;
                if leftmost_right_view < at {
                    depth[y * w + x] = 0.0;
                }
                leftmost_right_view = leftmost_right_view.min(at);
            }
        }
        let (bw, bh) = (w.div_ceil(4), h.div_ceil(4));
        let block_noise: Vec<f32> = (0..bw * bh).map(|_| rng.normal() as f32).collect();
        let mut holes = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let d = depth[i];
                if (rng.uniform() as f32) < self.speckle_probability {
                    holes.push((x, y, if rng.coin() { 1usize } else { 2 }));
                }
                if d <= 0.0 {
                    continue;
                }
                if d > self.max_range_m {
                    depth[i] = 0.0;
                    continue;
                }
                let e = std::f32::consts::FRAC_1_SQRT_2 * (block_noise[(y / 4) * bw + x / 4] + rng.normal() as f32);
                let disparity = fb / d + self.disparity_sigma_px * e;
                depth[i] = if disparity > 0.0 { fb / disparity } else { 0.0 };
            }
        }
        for (cx, cy, r) in holes {
            for y in cy.saturating_sub(r)..(cy + r + 1).min(h) {
                for x in cx.saturating_sub(r)..(cx + r + 1).min(w) {
                    let (dx, dy) = (x as i64 - cx as i64, y as i64 - cy as i64);
                    if dx * dx + dy * dy <= (r * r) as i64 {
                        depth[y * w + x] = 0.0;
                    }
                }
            }
        }
    }
}
