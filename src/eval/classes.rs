//! The error anatomy of DESIGN.md: every ground-truth pixel falls in one of four disjoint classes,
//! assigned in this order, so that an evaluation shows where a method gains or loses.
//! - `outside_hull`: outside the sparse points' convex hull (extrapolation);
//! - `edge`: within 2 px (a 5x5 window) of a ground-truth depth jump of more than 10%;
//! - `far`: ground truth beyond 3 m;
//! - `smooth`: the rest.

use super::baselines::{usable, SparsePoint};
use crate::keyframe::is_valid_depth;

/// One pixel's class.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelClass {
    OutsideHull,
    Edge,
    Far,
    Smooth,
}

/// A jump between 4-neighbours larger than this fraction of the nearer depth makes an edge.
pub const EDGE_JUMP: f32 = 0.10;
/// Pixels within this many pixels (Chebyshev distance) of a jump are edge pixels.
pub const EDGE_RADIUS: i64 = 2;
/// Ground truth beyond this depth (m) is far.
pub const FAR_DEPTH: f32 = 3.0;

impl PixelClass {
    /// All of them, in report order.
    pub const ALL: [PixelClass; 4] = [PixelClass::Edge, PixelClass::OutsideHull, PixelClass::Far, PixelClass::Smooth];

    /// The report name.
    pub fn name(self) -> &'static str {
        match self {
            PixelClass::OutsideHull => "outside_hull",
            PixelClass::Edge => "edge",
            PixelClass::Far => "far",
            PixelClass::Smooth => "smooth",
        }
    }

    /// Its index in [`PixelClass::ALL`].
    pub fn index(self) -> usize {
        PixelClass::ALL.iter().position(|c| *c == self).expect("listed")
    }
}

/// The class of every pixel of a `width` x `height` ground truth (row-major, metres, 0 = invalid)
/// with these sparse points (points outside the image or without depth do not shape the hull).
/// Pixels without ground truth get a class too; metrics skip them.
pub fn classify(ground_truth: &[f32], width: u32, height: u32, points: &[SparsePoint]) -> Vec<PixelClass> {
    let (w, h) = (width as usize, height as usize);
    assert_eq!(ground_truth.len(), w * h, "ground truth of {width}x{height}");
    let hull = convex_hull(&usable(points, width, height).iter().map(|p| [p.u as f64, p.v as f64]).collect::<Vec<_>>());

    // Pixels on either side of a jump between valid 4-neighbours.
    let mut jump = vec![false; w * h];
    let is_jump = |a: f32, b: f32| is_valid_depth(a) && is_valid_depth(b) && (a - b).abs() > EDGE_JUMP * a.min(b);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if x + 1 < w && is_jump(ground_truth[i], ground_truth[i + 1]) {
                jump[i] = true;
                jump[i + 1] = true;
            }
            if y + 1 < h && is_jump(ground_truth[i], ground_truth[i + w]) {
                jump[i] = true;
                jump[i + w] = true;
            }
        }
    }
    let near_jump = |x: usize, y: usize| {
        let (x, y) = (x as i64, y as i64);
        (-EDGE_RADIUS..=EDGE_RADIUS).any(|dy| {
            (-EDGE_RADIUS..=EDGE_RADIUS).any(|dx| {
                let (nx, ny) = (x + dx, y + dy);
                nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h && jump[ny as usize * w + nx as usize]
            })
        })
    };

    let mut classes = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let class = if !inside_hull(&hull, x as f64, y as f64) {
                PixelClass::OutsideHull
            } else if near_jump(x, y) {
                PixelClass::Edge
            } else if ground_truth[y * w + x] > FAR_DEPTH {
                PixelClass::Far
            } else {
                PixelClass::Smooth
            };
            classes.push(class);
        }
    }
    classes
}

/// The convex hull, counter-clockwise in image coordinates' (x right, y down) cross-product
/// sense, without collinear points (Andrew's monotone chain). Fewer than 3 vertices when the
/// points span no area.
fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p = points.to_vec();
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let ordered: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for &q in ordered {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop(); // the last point of each chain starts the other
    }
    hull
}

/// Whether `(x, y)` lies inside or on the hull; nothing is inside a hull without area.
fn inside_hull(hull: &[[f64; 2]], x: f64, y: f64) -> bool {
    if hull.len() < 3 {
        return false;
    }
    (0..hull.len()).all(|i| {
        let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
        (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= -1e-9
    })
}
