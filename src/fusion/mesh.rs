//! Mesh extraction from a downloaded TSDF grid by marching tetrahedra: each cube of 8 neighbouring
//! voxel centres is split into the 6 tetrahedra of its Kuhn triangulation (all share the diagonal
//! (0,0,0)-(1,1,1)), which is consistent across neighbouring cubes, so the surface is closed where
//! it is observed, and needs no 256-case table. Vertices lie on grid edges where the TSDF changes
//! sign (linear interpolation) and are shared between triangles; normals are the normalised TSDF
//! gradient (central differences), pointing from behind the surface towards free space.

use std::collections::HashMap;

use super::tsdf::TsdfGrid;

/// An indexed triangle mesh in world coordinates (metres).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    /// Counter-clockwise seen from the side the normals point to.
    pub triangles: Vec<[u32; 3]>,
}

/// Cube corner offsets, and the 6 Kuhn tetrahedra as corner indices (monotone paths 0 -> 6).
const CORNERS: [[u32; 3]; 8] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]];
const TETRAHEDRA: [[usize; 4]; 6] = [[0, 1, 2, 6], [0, 1, 5, 6], [0, 3, 2, 6], [0, 3, 7, 6], [0, 4, 7, 6], [0, 4, 5, 6]];

/// Extracts the zero level set of the voxels whose weight is above `min_weight`; cubes with any
/// corner at or below it are skipped (no surface is invented in unobserved space).
pub fn extract_mesh(grid: &TsdfGrid, min_weight: f32) -> Mesh {
    let c = grid.config;
    let [nx, ny, nz] = c.dims;
    let mut mesh = Mesh::default();
    if nx < 2 || ny < 2 || nz < 2 {
        return mesh;
    }
    let value = |x: u32, y: u32, z: u32| -> Option<f32> {
        let (t, w) = grid.value(x, y, z, min_weight);
        (w > min_weight).then_some(t)
    };
    let gradient = |x: u32, y: u32, z: u32| -> [f32; 3] {
        let p = [x, y, z];
        std::array::from_fn(|a| {
            let (mut lo, mut hi) = (p, p);
            lo[a] = p[a].saturating_sub(1);
            hi[a] = (p[a] + 1).min(c.dims[a] - 1);
            match (value(hi[0], hi[1], hi[2]), value(lo[0], lo[1], lo[2])) {
                (Some(h), Some(l)) if hi[a] > lo[a] => (h - l) / ((hi[a] - lo[a]) as f32 * c.voxel_size),
                _ => 0.0,
            }
        })
    };
    let mut vertex_of_edge: HashMap<(usize, usize), u32> = HashMap::new();
    for z in 0..nz - 1 {
        for y in 0..ny - 1 {
            for x in 0..nx - 1 {
                let mut corner = [(0usize, [0u32; 3], 0.0f32); 8];
                let mut observed = true;
                for (k, off) in CORNERS.iter().enumerate() {
                    let p = [x + off[0], y + off[1], z + off[2]];
                    match value(p[0], p[1], p[2]) {
                        Some(t) => corner[k] = (grid.index(p[0], p[1], p[2]), p, t),
                        None => observed = false,
                    }
                }
                if !observed {
                    continue;
                }
                let (any_in, any_out) = (corner.iter().any(|c| c.2 < 0.0), corner.iter().any(|c| c.2 >= 0.0));
                if !(any_in && any_out) {
                    continue;
                }
                for tet in TETRAHEDRA {
                    let v = tet.map(|k| corner[k]);
                    let inside: Vec<usize> = (0..4).filter(|&i| v[i].2 < 0.0).collect();
                    let outside: Vec<usize> = (0..4).filter(|&i| v[i].2 >= 0.0).collect();
                    if inside.is_empty() || outside.is_empty() {
                        continue;
                    }
                    let mut edge_vertex = |a: usize, b: usize| -> u32 {
                        let (ia, ib) = (v[a].0, v[b].0);
                        let key = (ia.min(ib), ia.max(ib));
                        *vertex_of_edge.entry(key).or_insert_with(|| {
                            let (pa, pb) = (v[a].1, v[b].1);
                            let (ta, tb) = (v[a].2, v[b].2);
                            let s = ta / (ta - tb);
                            let ca = c.voxel_centre(pa[0], pa[1], pa[2]);
                            let cb = c.voxel_centre(pb[0], pb[1], pb[2]);
                            let ga = gradient(pa[0], pa[1], pa[2]);
                            let gb = gradient(pb[0], pb[1], pb[2]);
                            let pos = std::array::from_fn(|i| ca[i] + s * (cb[i] - ca[i]));
                            let g: [f32; 3] = std::array::from_fn(|i| ga[i] + s * (gb[i] - ga[i]));
                            let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
                            mesh.positions.push(pos);
                            mesh.normals.push(if n > 0.0 { g.map(|x| x / n) } else { [0.0; 3] });
                            (mesh.positions.len() - 1) as u32
                        })
                    };
                    let tris: Vec<[u32; 3]> = match (inside.len(), outside.len()) {
                        (1, 3) => vec![[0, 1, 2].map(|k| edge_vertex(inside[0], outside[k]))],
                        (3, 1) => vec![[0, 1, 2].map(|k| edge_vertex(inside[k], outside[0]))],
                        _ => {
                            // Two in, two out: the quad (i0 o0) (i0 o1) (i1 o1) (i1 o0).
                            let q = [
                                edge_vertex(inside[0], outside[0]),
                                edge_vertex(inside[0], outside[1]),
                                edge_vertex(inside[1], outside[1]),
                                edge_vertex(inside[1], outside[0]),
                            ];
                            vec![[q[0], q[1], q[2]], [q[0], q[2], q[3]]]
                        }
                    };
                    // Orient each triangle so that its normal points from inside to outside.
                    let centroid = |ids: &[usize]| -> [f32; 3] {
                        let mut m = [0.0f32; 3];
                        for &i in ids {
                            let p = c.voxel_centre(v[i].1[0], v[i].1[1], v[i].1[2]);
                            for a in 0..3 {
                                m[a] += p[a] / ids.len() as f32;
                            }
                        }
                        m
                    };
                    let (ci, co) = (centroid(&inside), centroid(&outside));
                    let outward = [co[0] - ci[0], co[1] - ci[1], co[2] - ci[2]];
                    for t in tris {
                        if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                            continue;
                        }
                        let [a, b, cc] = t.map(|i| mesh.positions[i as usize]);
                        let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                        let e2 = [cc[0] - a[0], cc[1] - a[1], cc[2] - a[2]];
                        let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
                        let d = n[0] * outward[0] + n[1] * outward[1] + n[2] * outward[2];
                        mesh.triangles.push(if d >= 0.0 { t } else { [t[0], t[2], t[1]] });
                    }
                }
            }
        }
    }
    mesh
}
