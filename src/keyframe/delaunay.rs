//! A small Bowyer-Watson Delaunay triangulation with exact predicates.
//!
//! Points are snapped to a 1/16-pixel grid and the in-circle and orientation tests are evaluated
//! exactly in i128, so grid-aligned (cocircular, collinear) corner sets cannot break it; an f64
//! circumcircle filter decides the clear cases first. Each insertion walks from the newest
//! triangle to the one holding the point and grows the cavity (the triangles whose circumcircle
//! holds it) through their neighbours: the same triangles as testing every triangle
//! ([`triangulate_by_scan`], the reference), kept in the same order, since the cavity is connected.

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

/// Whether `p` is strictly inside the circumcircle of `t`.
#[inline(always)]
fn in_conflict(pts: &[[i64; 2]], t: &Tri, p: [i64; 2]) -> bool {
    let (px, py) = (p[0] as f64, p[1] as f64);
    let d2 = (px - t.cx).powi(2) + (py - t.cy).powi(2);
    let margin = 1e-9 * (t.r2 + d2) + 1e-6;
    if d2 < t.r2 - margin {
        true
    } else if d2 > t.r2 + margin {
        false
    } else {
        in_circle(pts[t.v[0]], pts[t.v[1]], pts[t.v[2]], p) > 0
    }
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
    bowyer_watson(points, true)
}

/// [`triangulate`] with every triangle tested at every insertion (O(n^2)): the reference that the
/// cavity search must match triangle for triangle, in the same order.
pub fn triangulate_by_scan(points: &[[f64; 2]]) -> Vec<[usize; 3]> {
    bowyer_watson(points, false)
}

/// No neighbour: the super-triangle's outer edges.
const NONE: usize = usize::MAX;

/// The slot of the triangle holding `p`, by a visibility walk from slot `start` over the
/// counter-clockwise triangles' neighbours (`nb[t][i]` across edge `v[i] -> v[i + 1]`); `None` if
/// the walk does not end within one step per triangle.
fn walk(pts: &[[i64; 2]], tris: &[Tri], nb: &[[usize; 3]], start: usize, p: [i64; 2]) -> Option<usize> {
    let mut t = start;
    for _ in 0..=tris.len() {
        let v = tris[t].v;
        match (0..3).find(|&i| orient(pts[v[i]], pts[v[(i + 1) % 3]], p) < 0) {
            None => return Some(t),
            Some(i) if nb[t][i] != NONE => t = nb[t][i],
            Some(_) => return None,
        }
    }
    None
}

fn bowyer_watson(points: &[[f64; 2]], search_cavity: bool) -> Vec<[usize; 3]> {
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
    // Neighbours per slot, kept through the same `swap_remove`s and pushes as `tris`. If a cavity
    // boundary edge ever makes no triangle (p on its line) or a link is not found, they are
    // dropped and every later insertion scans.
    let mut nb: Option<Vec<[usize; 3]>> = search_cavity.then(|| vec![[NONE; 3]]);
    let mut visited: Vec<usize> = Vec::new();

    let mut bad: Vec<usize> = Vec::new();
    let mut queue: Vec<usize> = Vec::new();
    // Cavity boundary edges (a, b) and the triangle outside each (NONE when there is none).
    let mut edges: Vec<(usize, usize, usize)> = Vec::new();
    for pi in 0..n {
        let p = pts[pi];
        bad.clear();
        let start = nb.as_ref().and_then(|nb| walk(&pts, &tris, nb, tris.len() - 1, p)).filter(|&t| in_conflict(&pts, &tris[t], p));
        match (nb.as_ref(), start) {
            (Some(nb), Some(start)) => {
                // The cavity is connected: grow it from the holding triangle, then list it in slot
                // order, as the scan does.
                visited.resize(tris.len(), usize::MAX);
                visited[start] = pi;
                queue.clear();
                queue.push(start);
                while let Some(t) = queue.pop() {
                    bad.push(t);
                    for &u in &nb[t] {
                        if u != NONE && visited[u] != pi {
                            visited[u] = pi;
                            if in_conflict(&pts, &tris[u], p) {
                                queue.push(u);
                            }
                        }
                    }
                }
                bad.sort_unstable();
            }
            _ => {
                for (ti, t) in tris.iter().enumerate() {
                    if in_conflict(&pts, t, p) {
                        bad.push(ti);
                    }
                }
            }
        }
        // Cavity boundary: edges of bad triangles that no other bad triangle shares (reversed).
        edges.clear();
        for &ti in &bad {
            let v = tris[ti].v;
            for i in 0..3 {
                let (a, b) = (v[i], v[(i + 1) % 3]);
                if let Some(k) = edges.iter().position(|&(ea, eb, _)| ea == b && eb == a) {
                    edges.swap_remove(k);
                } else {
                    edges.push((a, b, nb.as_ref().map_or(NONE, |nb| nb[ti][i])));
                }
            }
        }
        // Remove bad triangles (highest index first so swap_remove keeps the rest valid).
        bad.sort_unstable_by(|a, b| b.cmp(a));
        for &ti in &bad {
            tris.swap_remove(ti);
            if let Some(nb) = nb.as_mut() {
                // The last triangle (never bad: the higher bad ones are gone) moves to slot ti.
                let last = nb.len() - 1;
                nb.swap_remove(ti);
                if ti != last {
                    // Its references across the cavity's boundary may name removed slots (even
                    // past the end); the new triangles overwrite them below.
                    for u in nb[ti] {
                        if u < nb.len() && u != ti {
                            nb[u].iter_mut().filter(|w| **w == last).for_each(|w| *w = ti);
                        }
                    }
                    edges.iter_mut().filter(|e| e.2 == last).for_each(|e| e.2 = ti);
                }
            }
        }
        let first_new = tris.len();
        let mut linked = true;
        for &(a, b, outside) in &edges {
            // Boundary edges keep the cavity's orientation, so (a, b, p) is counter-clockwise.
            if orient(pts[a], pts[b], p) > 0 {
                tris.push(make_tri(&pts, [a, b, pi]));
                if let Some(nb) = nb.as_mut() {
                    let s = nb.len();
                    nb.push([outside, NONE, NONE]);
                    if outside != NONE {
                        let w = tris[outside].v;
                        match (0..3).find(|&i| w[i] == b && w[(i + 1) % 3] == a) {
                            Some(i) => nb[outside][i] = s,
                            None => linked = false,
                        }
                    }
                }
            }
        }
        // The fan around p: (a, b, p)'s edge b -> p meets (b, c, p), its edge p -> a meets (x, a, p).
        if let Some(fan) = nb.as_mut() {
            let mut whole = linked && tris.len() - first_new == edges.len();
            for s in first_new..tris.len() {
                let [a, b, _] = tris[s].v;
                let next = (first_new..tris.len()).find(|&u| tris[u].v[0] == b);
                let prev = (first_new..tris.len()).find(|&u| tris[u].v[1] == a);
                whole &= next.is_some() && prev.is_some();
                fan[s][1] = next.unwrap_or(NONE);
                fan[s][2] = prev.unwrap_or(NONE);
            }
            if !whole {
                nb = None;
            }
        }
    }
    tris.iter().filter(|t| t.v.iter().all(|&v| v < n)).map(|t| t.v.map(|v| original[v])).collect()
}
