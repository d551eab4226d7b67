//! A small Bowyer-Watson Delaunay triangulation with exact predicates.
//!
//! Points are snapped to a 1/16-pixel grid and the in-circle and orientation tests are evaluated
//! exactly in i128, so grid-aligned (cocircular, collinear) corner sets cannot break it; an f64
//! circumcircle filter decides the clear cases first. The O(n^2) insertion is fine for the ~1000
//! points of one frame.

/// Fixed-point grid: coordinates are multiplied by this and rounded.
const SNAP: f64 = 16.0;

fn orient(a: [i64; 2], b: [i64; 2], c: [i64; 2]) -> i128 {
    let (ax, ay) = (a[0] as i128, a[1] as i128);
    let (bx, by) = (b[0] as i128, b[1] as i128);
    let (cx, cy) = (c[0] as i128, c[1] as i128);
    (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
}

/// Positive when `d` is strictly inside the circumcircle of the counter-clockwise triangle `a b c`
/// (counter-clockwise in a y-up sense: `orient > 0`).
fn in_circle(a: [i64; 2], b: [i64; 2], c: [i64; 2], d: [i64; 2]) -> i128 {
    let r = |p: [i64; 2]| {
        let x = p[0] as i128 - d[0] as i128;
        let y = p[1] as i128 - d[1] as i128;
        (x, y, x * x + y * y)
    };
    let (ax, ay, al) = r(a);
    let (bx, by, bl) = r(b);
    let (cx, cy, cl) = r(c);
    ax * (by * cl - bl * cy) - ay * (bx * cl - bl * cx) + al * (bx * cy - by * cx)
}

#[derive(Clone, Copy)]
struct Tri {
    v: [usize; 3],
    /// Circumcentre and squared radius in f64 (filter only).
    cx: f64,
    cy: f64,
    r2: f64,
}

fn make_tri(pts: &[[i64; 2]], v: [usize; 3]) -> Tri {
    let [a, b, c] = v.map(|i| [pts[i][0] as f64, pts[i][1] as f64]);
    let d = 2.0 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]));
    let (a2, b2, c2) = (a[0] * a[0] + a[1] * a[1], b[0] * b[0] + b[1] * b[1], c[0] * c[0] + c[1] * c[1]);
    let cx = (a2 * (b[1] - c[1]) + b2 * (c[1] - a[1]) + c2 * (a[1] - b[1])) / d;
    let cy = (a2 * (c[0] - b[0]) + b2 * (a[0] - c[0]) + c2 * (b[0] - a[0])) / d;
    let r2 = (a[0] - cx).powi(2) + (a[1] - cy).powi(2);
    Tri { v, cx, cy, r2 }
}

/// Delaunay triangles of `points` (pixel coordinates) as index triples into `points`.
/// Duplicate points (after 1/16-px snapping) are used once; fewer than 3 distinct non-collinear points
/// give no triangles.
pub fn triangulate(points: &[[f64; 2]]) -> Vec<[usize; 3]> {
    // Snap, drop non-finite points and duplicates (keep the first).
    let mut pts: Vec<[i64; 2]> = Vec::with_capacity(points.len() + 3);
    let mut original: Vec<usize> = Vec::with_capacity(points.len());
    let mut seen = std::collections::HashSet::new();
    for (i, p) in points.iter().enumerate() {
        if !(p[0].is_finite() && p[1].is_finite()) || p[0].abs() > 1e8 || p[1].abs() > 1e8 {
            continue;
        }
        let q = [(p[0] * SNAP).round() as i64, (p[1] * SNAP).round() as i64];
        if seen.insert(q) {
            pts.push(q);
            original.push(i);
        }
    }
    let n = pts.len();
    if n < 3 {
        return Vec::new();
    }
    let (mut lo, mut hi) = ([i64::MAX; 2], [i64::MIN; 2]);
    for p in &pts {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    // A super-triangle far enough out that its vertices barely bend the hull.
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1);
    let m = span * 1000;
    let (mx, my) = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2);
    pts.push([mx - 2 * m, my - m]);
    pts.push([mx + 2 * m, my - m]);
    pts.push([mx, my + 2 * m]);
    let mut tris = vec![make_tri(&pts, [n, n + 1, n + 2])];

    let mut bad: Vec<usize> = Vec::new();
    let mut edges: Vec<(usize, usize)> = Vec::new();
    for pi in 0..n {
        let p = pts[pi];
        let (px, py) = (p[0] as f64, p[1] as f64);
        bad.clear();
        for (ti, t) in tris.iter().enumerate() {
            let d2 = (px - t.cx).powi(2) + (py - t.cy).powi(2);
            let margin = 1e-9 * (t.r2 + d2) + 1e-6;
            let inside = if d2 < t.r2 - margin {
                true
            } else if d2 > t.r2 + margin {
                false
            } else {
                in_circle(pts[t.v[0]], pts[t.v[1]], pts[t.v[2]], p) > 0
            };
            if inside {
                bad.push(ti);
            }
        }
        // Cavity boundary: edges of bad triangles that no other bad triangle shares (reversed).
        edges.clear();
        for &ti in &bad {
            let v = tris[ti].v;
            for e in [(v[0], v[1]), (v[1], v[2]), (v[2], v[0])] {
                if let Some(k) = edges.iter().position(|&(a, b)| a == e.1 && b == e.0) {
                    edges.swap_remove(k);
                } else {
                    edges.push(e);
                }
            }
        }
        // Remove bad triangles (highest index first so swap_remove keeps the rest valid).
        bad.sort_unstable_by(|a, b| b.cmp(a));
        for &ti in &bad {
            tris.swap_remove(ti);
        }
        for &(a, b) in &edges {
            // Boundary edges keep the cavity's orientation, so (a, b, p) is counter-clockwise.
            if orient(pts[a], pts[b], p) > 0 {
                tris.push(make_tri(&pts, [a, b, pi]));
            }
        }
    }
    tris.iter().filter(|t| t.v.iter().all(|&v| v < n)).map(|t| t.v.map(|v| original[v])).collect()
}
