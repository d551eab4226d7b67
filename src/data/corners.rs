//! FAST-9 corners (Rosten & Drummond) with 3x3 non-maximum suppression, strongest first.

use crate::keyframe::GrayImage;

/// The 16 pixels of the Bresenham circle of radius 3, in order around the circle.
const CIRCLE: [(i32, i32); 16] =
    [(0, -3), (1, -3), (2, -2), (3, -1), (3, 0), (3, 1), (2, 2), (1, 3), (0, 3), (-1, 3), (-2, 2), (-3, 1), (-3, 0), (-3, -1), (-2, -2), (-1, -3)];

/// Contiguous arc length of FAST-9.
const ARC: usize = 9;

/// Default detection threshold, in gray units ([0, 1]): 2/255, low so that 1000 corners are found on
/// textured 256x192 images (TUM fr1/rpy: at least 1112 with valid depth in every frame; at 4/255 a
/// sixth of its frames fall short). The N strongest are kept, so a low threshold only adds candidates.
pub const DEFAULT_FAST_THRESHOLD: f32 = 2.0 / 255.0;

/// A detected corner at pixel `(x, y)` with its FAST score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Corner {
    pub x: u32,
    pub y: u32,
    /// The largest threshold at which the pixel is still a FAST-9 corner (gray units).
    pub score: f32,
}

/// FAST-9 score of every pixel: the largest `t` such that 9 contiguous circle pixels are all brighter
/// than centre + t, or all darker than centre - t; 0 where that `t` is not above `threshold` and within
/// 3 pixels of the border.
pub fn fast9_scores(img: &GrayImage, threshold: f32) -> Vec<f32> {
    let (w, h) = (img.width as i32, img.height as i32);
    let mut scores = vec![0.0f32; img.data.len()];
    if w < 7 || h < 7 {
        return scores;
    }
    let offsets: Vec<isize> = CIRCLE.iter().map(|(dx, dy)| (dy * w + dx) as isize).collect();
    let data = &img.data;
    let mut d = [0.0f32; 16];
    for y in 3..h - 3 {
        for x in 3..w - 3 {
            let c = (y * w + x) as usize;
            let p = data[c];
            // Quick rejection: any 9-arc holds at least 2 of the 4 compass pixels (0, 4, 8, 12).
            let compass = [0usize, 4, 8, 12].map(|k| data[(c as isize + offsets[k]) as usize] - p);
            let bright = compass.iter().filter(|v| **v > threshold).count();
            let dark = compass.iter().filter(|v| **v < -threshold).count();
            if bright < 2 && dark < 2 {
                continue;
            }
            for k in 0..16 {
                d[k] = data[(c as isize + offsets[k]) as usize] - p;
            }
            let mut best = 0.0f32;
            for start in 0..16 {
                let mut min_b = f32::INFINITY;
                let mut min_d = f32::INFINITY;
                for k in 0..ARC {
                    let v = d[(start + k) % 16];
                    min_b = min_b.min(v);
                    min_d = min_d.min(-v);
                }
                best = best.max(min_b).max(min_d);
            }
            if best > threshold {
                scores[c] = best;
            }
        }
    }
    scores
}

/// FAST-9 corners after 3x3 non-maximum suppression, strongest first (ties in scan order).
/// A plateau of equal scores keeps its first pixel in scan order.
pub fn detect_fast(img: &GrayImage, threshold: f32) -> Vec<Corner> {
    let scores = fast9_scores(img, threshold);
    let (w, h) = (img.width as i32, img.height as i32);
    let mut corners = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let s = scores[(y * w + x) as usize];
            if s <= 0.0 {
                continue;
            }
            let mut is_max = true;
            'nb: for dy in -1..=1 {
                for dx in -1..=1 {
                    if dx == 0 && dy == 0 {
                        continue;
                    }
                    let (nx, ny) = (x + dx, y + dy);
                    if nx < 0 || ny < 0 || nx >= w || ny >= h {
                        continue;
                    }
                    let n = scores[(ny * w + nx) as usize];
                    let earlier = dy < 0 || (dy == 0 && dx < 0);
                    if n > s || (earlier && n == s) {
                        is_max = false;
                        break 'nb;
                    }
                }
            }
            if is_max {
                corners.push(Corner { x: x as u32, y: y as u32, score: s });
            }
        }
    }
    // Stable sort: equal scores stay in scan order.
    corners.sort_by(|a, b| b.score.total_cmp(&a.score));
    corners
}
