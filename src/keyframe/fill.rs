//! Classical depth completion of sparse points on the CPU: the points alone, nearest-neighbour fill, and
//! piecewise-linear fill over a Delaunay triangulation (in depth or in inverse depth, which is exact on
//! planes), with nearest-neighbour fill outside the points' convex hull. The network's input channel is
//! the inverse-depth fill ([`linear_fill`]); `eval` reports the same fills as baselines.
//! Each returns a dense depth map (row-major, metres, 0 = no prediction).

use super::delaunay::triangulate;
use super::Observation;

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
    let pts = usable(points, width, height);
    let mut out = vec![0.0f32; width as usize * height as usize];
    if pts.is_empty() {
        return out;
    }
    const CELL: f64 = 8.0;
    let gw = (width as f64 / CELL).ceil() as i64 + 1;
    let gh = (height as f64 / CELL).ceil() as i64 + 1;
    let mut grid: Vec<Vec<usize>> = vec![Vec::new(); (gw * gh) as usize];
    let cell_of = |x: f64, y: f64| {
        (
            ((x + 0.5) / CELL).floor().clamp(0.0, (gw - 1) as f64) as i64,
            ((y + 0.5) / CELL).floor().clamp(0.0, (gh - 1) as f64) as i64,
        )
    };
    for (i, p) in pts.iter().enumerate() {
        let (cx, cy) = cell_of(p.u as f64, p.v as f64);
        grid[(cy * gw + cx) as usize].push(i);
    }
    for y in 0..height {
        for x in 0..width {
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
    out
}

/// Piecewise-linear fill over the Delaunay triangulation of the points (in inverse depth when
/// `inverse_depth`), nearest-neighbour fill outside the convex hull.
pub fn linear_fill(
    points: &[SparsePoint],
    width: u32,
    height: u32,
    inverse_depth: bool,
) -> Vec<f32> {
    let pts = usable(points, width, height);
    let mut out = vec![0.0f32; width as usize * height as usize];
    let xy: Vec<[f64; 2]> = pts.iter().map(|p| [p.u as f64, p.v as f64]).collect();
    let value = |d: f32| {
        if inverse_depth {
            1.0 / d as f64
        } else {
            d as f64
        }
    };
    for t in triangulate(&xy) {
        let [a, b, c] = t.map(|i| xy[i]);
        let [va, vb, vc] = t.map(|i| value(pts[i].depth));
        let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        if area.abs() < 1e-12 {
            continue;
        }
        let x0 = a[0].min(b[0]).min(c[0]).ceil().max(0.0) as u32;
        let x1 = (a[0].max(b[0]).max(c[0]).floor() as i64).min(width as i64 - 1);
        let y0 = a[1].min(b[1]).min(c[1]).ceil().max(0.0) as u32;
        let y1 = (a[1].max(b[1]).max(c[1]).floor() as i64).min(height as i64 - 1);
        if x1 < 0 || y1 < 0 {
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
                let v = wa * va + wb * vb + wc * vc;
                let d = if inverse_depth { 1.0 / v } else { v };
                out[(y * width + x) as usize] = d as f32;
            }
        }
    }
    // Outside the hull: nearest neighbour.
    if out.contains(&0.0) {
        let nn = nearest_fill(&pts, width, height);
        for (o, n) in out.iter_mut().zip(nn) {
            if *o == 0.0 {
                *o = n;
            }
        }
    }
    out
}
