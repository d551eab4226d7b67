//! Camera and depth-sensor models applied to a ray-cast frame on the host: exposure, gamma, blur
//! and noise for the gray image; optional Kinect-like degradations for the depth.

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
