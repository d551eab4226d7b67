//! The 256 cases of marching cubes (Lorensen and Cline), built once from the cube's six faces
//! rather than typed in as the classic table: on each face, seen from outside, every run of inside
//! corners (TSDF < 0) is cut off by one segment from the edge where the run begins to the edge
//! where it ends. So a face with two diagonal inside corners always separates them (the rule
//! depends only on the face's own corners, which the neighbouring cube shares: no cracks), every
//! crossed edge begins one segment and ends another, and the segments link into closed loops.
//! Each loop of n edges is cut into n - 2 triangles, as in the classic table, by diagonals that
//! never join two edges of one face: such a diagonal would lie in the face, where the neighbouring
//! cube may draw the same edge, and the surface would stop being a manifold.

use std::sync::OnceLock;

/// Cube corner offsets (x, y, z) in the usual marching-cubes order.
pub const CORNERS: [[i64; 3]; 8] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]];

/// The 12 edges as (lower corner, upper corner): each runs along +x, +y or +z from its first corner.
pub const EDGES: [[usize; 2]; 12] = [[0, 1], [1, 2], [3, 2], [0, 3], [4, 5], [5, 6], [7, 6], [4, 7], [0, 4], [1, 5], [2, 6], [3, 7]];

/// The faces: four corners in cyclic order (either way round) and the outward normal.
const FACES: [([usize; 4], [i64; 3]); 6] = [
    ([0, 1, 2, 3], [0, 0, -1]),
    ([4, 5, 6, 7], [0, 0, 1]),
    ([0, 1, 5, 4], [0, -1, 0]),
    ([3, 2, 6, 7], [0, 1, 0]),
    ([0, 3, 7, 4], [-1, 0, 0]),
    ([1, 2, 6, 5], [1, 0, 0]),
];

/// Case `mask` (bit i set when corner i is inside, TSDF < 0): its triangles as edge indices,
/// counter-clockwise seen from outside (the side the TSDF is positive on).
pub fn triangles(mask: u8) -> &'static [[u8; 3]] {
    static CASES: OnceLock<Vec<Vec<[u8; 3]>>> = OnceLock::new();
    &CASES.get_or_init(|| (0..=255u8).map(case_triangles).collect())[mask as usize]
}

/// Index of the edge between corners `a` and `b`.
fn edge(a: usize, b: usize) -> usize {
    EDGES.iter().position(|e| (e[0] == a && e[1] == b) || (e[0] == b && e[1] == a)).expect("corners of one edge")
}

/// The face's corners counter-clockwise seen from outside.
fn counter_clockwise((corners, normal): ([usize; 4], [i64; 3])) -> [usize; 4] {
    let p = corners.map(|c| CORNERS[c]);
    let (u, v) = (std::array::from_fn::<i64, 3, _>(|a| p[1][a] - p[0][a]), std::array::from_fn::<i64, 3, _>(|a| p[2][a] - p[1][a]));
    let cross = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    let outward = cross[0] * normal[0] + cross[1] * normal[1] + cross[2] * normal[2] > 0;
    if outward {
        corners
    } else {
        [corners[3], corners[2], corners[1], corners[0]]
    }
}

fn case_triangles(mask: u8) -> Vec<[u8; 3]> {
    let inside = |c: usize| (mask >> c) & 1 == 1;
    // next[e]: the edge whose crossing follows edge e's on its loop.
    let mut next: [Option<usize>; 12] = [None; 12];
    for face in FACES {
        let c = counter_clockwise(face);
        for k in 0..4 {
            let before = c[(k + 3) % 4];
            if !inside(c[k]) || inside(before) {
                continue;
            }
            // A run of inside corners begins at c[k]; it ends before the next outside corner.
            let mut j = k;
            while inside(c[(j + 1) % 4]) {
                j = (j + 1) % 4;
            }
            next[edge(before, c[k])] = Some(edge(c[j], c[(j + 1) % 4]));
        }
    }
    let mut out = Vec::new();
    let mut done = [false; 12];
    for start in 0..12 {
        if done[start] || next[start].is_none() {
            continue;
        }
        let mut ring = vec![start];
        done[start] = true;
        let mut e = next[start].expect("checked");
        while e != start {
            ring.push(e);
            done[e] = true;
            e = next[e].expect("every crossed edge begins a segment");
        }
        out.extend(triangulate(&ring, 0, ring.len() - 1).expect("every loop has a triangulation without face diagonals"));
    }
    out
}

/// Whether edges `a` and `b` lie on a common face of the cube (share a corner, or are opposite
/// edges of one face).
fn on_one_face(a: usize, b: usize) -> bool {
    FACES.iter().any(|(corners, _)| [a, b].iter().all(|&e| EDGES[e].iter().all(|c| corners.contains(c))))
}

/// Triangles of the part of `ring` from position `i` to `j` (i < j; the chord i-j is already
/// drawn), each in the ring's order so that it keeps the loop's orientation; `None` when every
/// way needs a diagonal within a face.
fn triangulate(ring: &[usize], i: usize, j: usize) -> Option<Vec<[u8; 3]>> {
    if j <= i + 1 {
        return Some(Vec::new());
    }
    let n = ring.len();
    let chord = |a: usize, b: usize| b == a + 1 || (a == 0 && b == n - 1) || !on_one_face(ring[a], ring[b]);
    (i + 1..j).filter(|&k| chord(i, k) && chord(k, j)).find_map(|k| {
        let mut tris = triangulate(ring, i, k)?;
        tris.push([ring[i] as u8, ring[k] as u8, ring[j] as u8]);
        tris.extend(triangulate(ring, k, j)?);
        Some(tris)
    })
}
