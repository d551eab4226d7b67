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
const CORNERS: [[i64; 3]; 8] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]];
const TETRAHEDRA: [[usize; 4]; 6] = [[0, 1, 2, 6], [0, 1, 5, 6], [0, 3, 2, 6], [0, 3, 7, 6], [0, 4, 7, 6], [0, 4, 5, 6]];

/// A TSDF sampled at integer voxel coordinates: what mesh extraction needs from a volume (the dense
/// grid and the voxel-block volume both provide it).
pub trait VoxelField {
    fn voxel_size(&self) -> f32;
    /// The TSDF at voxel `p` when it is observed (weight above `min_weight`).
    fn tsdf(&self, p: [i64; 3], min_weight: f32) -> Option<f32>;
    /// World position of voxel `p`'s centre.
    fn centre(&self, p: [i64; 3]) -> [f32; 3];
    /// The voxels that may be the first corner of a surface cube, in a fixed order.
    fn cube_origins(&self) -> Box<dyn Iterator<Item = [i64; 3]> + '_>;
}

impl VoxelField for TsdfGrid {
    fn voxel_size(&self) -> f32 {
        self.config.voxel_size
    }

    fn tsdf(&self, p: [i64; 3], min_weight: f32) -> Option<f32> {
        let d = self.config.dims;
        if (0..3).any(|a| p[a] < 0 || p[a] >= d[a] as i64) {
            return None;
        }
        let (t, w) = self.value(p[0] as u32, p[1] as u32, p[2] as u32, min_weight);
        (w > min_weight).then_some(t)
    }

    fn centre(&self, p: [i64; 3]) -> [f32; 3] {
        std::array::from_fn(|a| self.config.origin[a] + (p[a] as f32 + 0.5) * self.config.voxel_size)
    }

    fn cube_origins(&self) -> Box<dyn Iterator<Item = [i64; 3]> + '_> {
        let [nx, ny, nz] = self.config.dims.map(|d| d as i64);
        Box::new((0..nz - 1).flat_map(move |z| (0..ny - 1).flat_map(move |y| (0..nx - 1).map(move |x| [x, y, z]))))
    }
}

/// Extracts the zero level set of the voxels whose weight is above `min_weight`; cubes with any
/// corner at or below it are skipped (no surface is invented in unobserved space).
pub fn extract_mesh(field: &impl VoxelField, min_weight: f32) -> Mesh {
    let voxel = field.voxel_size();
    let value = |p: [i64; 3]| field.tsdf(p, min_weight);
    let gradient = |p: [i64; 3]| -> [f32; 3] {
        std::array::from_fn(|a| {
            let (mut lo, mut hi) = (p, p);
            lo[a] -= 1;
            hi[a] += 1;
            match (value(hi), value(lo), value(p)) {
                (Some(h), Some(l), _) => (h - l) / (2.0 * voxel),
                (Some(h), None, Some(c)) => (h - c) / voxel,
                (None, Some(l), Some(c)) => (c - l) / voxel,
                _ => 0.0,
            }
        })
    };
    let mut mesh = Mesh::default();
    let mut vertex_of_edge: HashMap<([i64; 3], [i64; 3]), u32> = HashMap::new();
    for origin in field.cube_origins() {
        let mut corner = [([0i64; 3], 0.0f32); 8];
        let mut observed = true;
        for (k, off) in CORNERS.iter().enumerate() {
            let p = [origin[0] + off[0], origin[1] + off[1], origin[2] + off[2]];
            match value(p) {
                Some(t) => corner[k] = (p, t),
                None => {
                    observed = false;
                    break;
                }
            }
        }
        if !observed || !(corner.iter().any(|c| c.1 < 0.0) && corner.iter().any(|c| c.1 >= 0.0)) {
            continue;
        }
        for tet in TETRAHEDRA {
            let v = tet.map(|k| corner[k]);
            let inside: Vec<usize> = (0..4).filter(|&i| v[i].1 < 0.0).collect();
            let outside: Vec<usize> = (0..4).filter(|&i| v[i].1 >= 0.0).collect();
            if inside.is_empty() || outside.is_empty() {
                continue;
            }
            let mut edge_vertex = |a: usize, b: usize| -> u32 {
                let (pa, pb) = (v[a].0, v[b].0);
                let key = if pa < pb { (pa, pb) } else { (pb, pa) };
                *vertex_of_edge.entry(key).or_insert_with(|| {
                    let (ta, tb) = (v[a].1, v[b].1);
                    let s = ta / (ta - tb);
                    let (ca, cb) = (field.centre(pa), field.centre(pb));
                    let (ga, gb) = (gradient(pa), gradient(pb));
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
                    let p = field.centre(v[i].0);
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
    mesh
}
