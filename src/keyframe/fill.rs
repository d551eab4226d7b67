//! Classical depth completion of sparse points on the CPU: the points alone, nearest-neighbour fill, and
//! piecewise-linear fill over a Delaunay triangulation (in depth or in inverse depth, which is exact on
//! planes), with nearest-neighbour fill outside the points' convex hull, and the edge-aware fill
//! ([`edge_aware_fill`]): the inverse-depth fill, except inside triangles that span a depth jump, where
//! each pixel takes mostly the depth of the vertices it reaches without crossing an image edge.
//! The network's input channel is one of the two inverse-depth fills ([`InputFill`]); `eval` reports
//! the same fills as baselines. Each returns a dense depth map (row-major, metres, 0 = no prediction).

use super::delaunay::triangulate;
use super::Observation;
use crate::{Error, Result};

/// A sparse point at pixel `(u, v)` with depth (m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SparsePoint {
    pub u: f32,
    pub v: f32,
    pub depth: f32,
}

impl SparsePoint {
    /// The points of a SLAM system's observations (pixel and camera-z depth).
    pub fn of_observations(observations: &[Observation]) -> Vec<SparsePoint> {
        observations.iter().map(|o| SparsePoint { u: o.u, v: o.v, depth: o.depth_z }).collect()
    }
}

pub(crate) fn usable(points: &[SparsePoint], width: u32, height: u32) -> Vec<SparsePoint> {
    points
        .iter()
        .copied()
        .filter(|p| {
            p.depth.is_finite()
                && p.depth > 0.0
                && p.u.is_finite()
                && p.v.is_finite()
                && p.u.round() >= 0.0
                && p.v.round() >= 0.0
                && (p.u.round() as u32) < width
                && (p.v.round() as u32) < height
        })
        .collect()
}

/// Depth at each point's (rounded) pixel; where several points share a pixel the first wins.
pub fn sparse_map(points: &[SparsePoint], width: u32, height: u32) -> Vec<f32> {
    let mut out = vec![0.0f32; width as usize * height as usize];
    for p in usable(points, width, height) {
        let i = p.v.round() as usize * width as usize + p.u.round() as usize;
        if out[i] == 0.0 {
            out[i] = p.depth;
        }
    }
    out
}

/// Nearest-neighbour fill (Euclidean distance from pixel centre to point; ties: earlier point).
/// Exact, with points bucketed on a coarse grid searched in growing rings.
pub fn nearest_fill(points: &[SparsePoint], width: u32, height: u32) -> Vec<f32> {
    let mut out = vec![0.0f32; width as usize * height as usize];
    nearest_fill_zeros(points, width, height, &mut out);
    out
}

/// [`nearest_fill`] of the pixels of `out` that are 0 (the others are left as they are).
fn nearest_fill_zeros(points: &[SparsePoint], width: u32, height: u32, out: &mut [f32]) {
    let pts = usable(points, width, height);
    if pts.is_empty() {
        return;
    }
    const CELL: f64 = 8.0;
    let gw = (width as f64 / CELL).ceil() as i64 + 1;
    let gh = (height as f64 / CELL).ceil() as i64 + 1;
    let mut grid: Vec<Vec<usize>> = vec![Vec::new(); (gw * gh) as usize];
    let cell_of =
        |x: f64, y: f64| (((x + 0.5) / CELL).floor().clamp(0.0, (gw - 1) as f64) as i64, ((y + 0.5) / CELL).floor().clamp(0.0, (gh - 1) as f64) as i64);
    for (i, p) in pts.iter().enumerate() {
        let (cx, cy) = cell_of(p.u as f64, p.v as f64);
        grid[(cy * gw + cx) as usize].push(i);
    }
    for y in 0..height {
        for x in 0..width {
            if out[(y * width + x) as usize] != 0.0 {
                continue;
            }
            let (px, py) = (x as f64, y as f64);
            let (cx, cy) = cell_of(px, py);
            let mut best = (f64::INFINITY, usize::MAX);
            let mut ring = 0i64;
            loop {
                // Points in ring k are at least (k - 1) * CELL away; stop once that beats the best.
                let min_dist = ((ring - 1).max(0) as f64) * CELL;
                if best.1 != usize::MAX && min_dist * min_dist > best.0 {
                    break;
                }
                if ring > gw.max(gh) {
                    break;
                }
                for gy in cy - ring..=cy + ring {
                    for gx in cx - ring..=cx + ring {
                        let on_ring = (gy - cy).abs() == ring || (gx - cx).abs() == ring;
                        if !on_ring || gx < 0 || gy < 0 || gx >= gw || gy >= gh {
                            continue;
                        }
                        for &i in &grid[(gy * gw + gx) as usize] {
                            let p = &pts[i];
                            let d2 = (p.u as f64 - px).powi(2) + (p.v as f64 - py).powi(2);
                            if d2 < best.0 || (d2 == best.0 && i < best.1) {
                                best = (d2, i);
                            }
                        }
                    }
                }
                ring += 1;
            }
            out[(y * width + x) as usize] = pts[best.1].depth;
        }
    }
}

/// The fill of a network's interpolation input channel (weights metadata `input_fill`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InputFill {
    /// [`linear_fill`] in inverse depth (what every network so far was trained on).
    Linear,
    /// [`edge_aware_fill`].
    EdgeAware,
}

impl InputFill {
    pub fn name(self) -> &'static str {
        match self {
            InputFill::Linear => "linear",
            InputFill::EdgeAware => "edge_aware",
        }
    }

    pub fn parse(s: &str) -> Option<InputFill> {
        match s {
            "linear" => Some(InputFill::Linear),
            "edge_aware" => Some(InputFill::EdgeAware),
            _ => None,
        }
    }
}

// The edge-aware rule's constants, chosen on training data only (tum_fr3_cabinet and HoloLens
// office, eval's protocol at 1000 and 200 points; MODEL_CARD "Session 17").
/// A triangle spans a depth jump when its vertices' depths differ by more than this ratio.
pub const EDGE_AWARE_JUMP_RATIO: f64 = 1.3;
/// Triangles with a longer side (pixels) keep the linear fill: across large triangles an image
/// edge is as likely texture as a contour, and the linear guess errs less when wrong.
pub const EDGE_AWARE_MAX_SIDE: f64 = 28.0;
/// Gray samples, about one per pixel, along the segment from a pixel to a vertex (at most).
pub const EDGE_AWARE_SAMPLES: u32 = 16;
/// Gray steps up to this size (gray in [0, 1]) are texture and noise, and cost nothing.
pub const EDGE_AWARE_STEP_FLOOR: f64 = 0.03;
/// Scale of the crossing cost: a vertex behind an edge 0.1 stronger than the cheapest vertex's
/// weighs e^-1 as much.
pub const EDGE_AWARE_TAU: f64 = 0.1;

/// Piecewise-linear fill over the Delaunay triangulation of the points (in inverse depth when
/// `inverse_depth`), nearest-neighbour fill outside the convex hull.
pub fn linear_fill(points: &[SparsePoint], width: u32, height: u32, inverse_depth: bool) -> Vec<f32> {
    triangle_fill(points, width, height, inverse_depth, None)
}

/// The inverse-depth [`linear_fill`], except in triangles whose vertex depths differ by more than
/// [`EDGE_AWARE_JUMP_RATIO`] and whose sides are at most [`EDGE_AWARE_MAX_SIDE`]. There a pixel
/// blends its vertices' inverse depths with weights `max(barycentric, 1e-3) * exp(-(c_k - min c) /
/// EDGE_AWARE_TAU)`, where `c_k` sums the steps of `gray` (`width * height`, in [0, 1]) above
/// [`EDGE_AWARE_STEP_FLOOR`] along the straight segment from the pixel to vertex `k`: a pixel takes
/// the depth of the vertices it reaches without crossing an image edge, as the depth of an
/// occluding contour follows the contour in the image.
pub fn edge_aware_fill(points: &[SparsePoint], gray: &[f32], width: u32, height: u32) -> Result<Vec<f32>> {
    if gray.len() != width as usize * height as usize {
        return Err(Error::invalid("edge-aware fill", format!("guide image has {} pixels, expected {width}x{height}", gray.len())));
    }
    if let Some(i) = gray.iter().position(|g| !g.is_finite()) {
        return Err(Error::invalid("edge-aware fill", format!("guide pixel {i} is {}", gray[i])));
    }
    Ok(triangle_fill(points, width, height, true, Some(gray)))
}

/// `v.round().clamp(0.0, max) as usize`, bit for bit, without `f64::round`: on x86-64's baseline
/// target (no SSE4.1) that is a libm call, and the edge-aware fill makes two per path sample (most
/// of its time). Truncation toward zero is exact here, and any `v` below 0 ends at 0 either way.
pub fn round_into(v: f64, max: f64) -> usize {
    let truncated = v as i64 as f64;
    let rounded = if v - truncated >= 0.5 { truncated + 1.0 } else { truncated };
    rounded.clamp(0.0, max) as usize
}

/// Sum of the gray steps above [`EDGE_AWARE_STEP_FLOOR`] from pixel `(x, y)` to `(vx, vy)`: one
/// sample per pixel of distance, at most [`EDGE_AWARE_SAMPLES`], each at the nearest pixel.
fn crossing_cost(gray: &[f32], width: u32, height: u32, x: f64, y: f64, vx: f64, vy: f64) -> f64 {
    let steps = (vx - x).hypot(vy - y).ceil().clamp(1.0, EDGE_AWARE_SAMPLES as f64);
    let at = |t: f64| {
        let sx = round_into(x + t * (vx - x), width as f64 - 1.0);
        let sy = round_into(y + t * (vy - y), height as f64 - 1.0);
        gray[sy * width as usize + sx] as f64
    };
    let mut prev = at(0.0);
    let mut cost = 0.0;
    for i in 1..=steps as u32 {
        let v = at(i as f64 / steps);
        cost += ((v - prev).abs() - EDGE_AWARE_STEP_FLOOR).max(0.0);
        prev = v;
    }
    cost
}

fn triangle_fill(points: &[SparsePoint], width: u32, height: u32, inverse_depth: bool, guide: Option<&[f32]>) -> Vec<f32> {
    let pts = usable(points, width, height);
    let mut out = vec![0.0f32; width as usize * height as usize];
    if out.is_empty() {
        return out;
    }
    let xy: Vec<[f64; 2]> = pts.iter().map(|p| [p.u as f64, p.v as f64]).collect();
    let triangles = triangulate(&xy);
    // Bands of rows on the host's cores (the edge-aware fill's paths are most of the work). Each band
    // rasterises every triangle's rows inside it, in the same order: the result does not depend on
    // the band count.
    let bands = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 4).min(height as usize);
    let rows_per_band = (height as usize).div_ceil(bands) as u32;
    std::thread::scope(|scope| {
        for (i, band) in out.chunks_mut((rows_per_band * width) as usize).enumerate() {
            let (pts, xy, triangles) = (&pts, &xy, &triangles);
            let y_begin = i as u32 * rows_per_band;
            let y_end = y_begin + (band.len() / width as usize) as u32;
            scope.spawn(move || raster_rows(pts, xy, triangles, width, height, inverse_depth, guide, y_begin, y_end, band));
        }
    });
    // Outside the hull: nearest neighbour.
    nearest_fill_zeros(&pts, width, height, &mut out);
    out
}

/// Rows `y_begin..y_end` of [`triangle_fill`] into `band` (those rows, row-major).
#[allow(clippy::too_many_arguments)]
fn raster_rows(
    pts: &[SparsePoint],
    xy: &[[f64; 2]],
    triangles: &[[usize; 3]],
    width: u32,
    height: u32,
    inverse_depth: bool,
    guide: Option<&[f32]>,
    y_begin: u32,
    y_end: u32,
    band: &mut [f32],
) {
    let value = |d: f32| {
        if inverse_depth {
            1.0 / d as f64
        } else {
            d as f64
        }
    };
    for &t in triangles {
        let [a, b, c] = t.map(|i| xy[i]);
        let [va, vb, vc] = t.map(|i| value(pts[i].depth));
        let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        if area.abs() < 1e-12 {
            continue;
        }
        let guide = guide.filter(|_| {
            let depths = t.map(|i| pts[i].depth as f64);
            let spans_jump = depths.iter().cloned().fold(f64::MIN, f64::max) > EDGE_AWARE_JUMP_RATIO * depths.iter().cloned().fold(f64::MAX, f64::min);
            let longest_side = [(a, b), (b, c), (c, a)].iter().map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1])).fold(0.0, f64::max);
            spans_jump && longest_side <= EDGE_AWARE_MAX_SIDE
        });
        let x0 = a[0].min(b[0]).min(c[0]).ceil().max(0.0) as u32;
        let x1 = (a[0].max(b[0]).max(c[0]).floor() as i64).min(width as i64 - 1);
        let y0 = (a[1].min(b[1]).min(c[1]).ceil().max(0.0) as u32).max(y_begin);
        let y1 = (a[1].max(b[1]).max(c[1]).floor() as i64).min(y_end as i64 - 1);
        if x1 < 0 || y1 < y0 as i64 {
            continue;
        }
        for y in y0..=y1 as u32 {
            for x in x0..=x1 as u32 {
                let (px, py) = (x as f64, y as f64);
                // Barycentric weights; pixels on an edge belong to both triangles (same value).
                let wa = ((b[0] - px) * (c[1] - py) - (b[1] - py) * (c[0] - px)) / area;
                let wb = ((c[0] - px) * (a[1] - py) - (c[1] - py) * (a[0] - px)) / area;
                let wc = 1.0 - wa - wb;
                const EPS: f64 = -1e-9;
                if wa < EPS || wb < EPS || wc < EPS {
                    continue;
                }
                let v = match guide {
                    None => wa * va + wb * vb + wc * vc,
                    Some(gray) => {
                        let cost = [a, b, c].map(|v| crossing_cost(gray, width, height, px, py, v[0], v[1]));
                        let cheapest = cost[0].min(cost[1]).min(cost[2]);
                        let bary = [wa, wb, wc];
                        let w: [f64; 3] = std::array::from_fn(|k| bary[k].max(1e-3) * (-(cost[k] - cheapest) / EDGE_AWARE_TAU).exp());
                        (w[0] * va + w[1] * vb + w[2] * vc) / (w[0] + w[1] + w[2])
                    }
                };
                let d = if inverse_depth { 1.0 / v } else { v };
                band[((y - y_begin) * width + x) as usize] = d as f32;
            }
        }
    }
}
