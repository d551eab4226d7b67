//! Mesh extraction from a downloaded TSDF grid by marching cubes over the cubes of 8 neighbouring
//! voxel centres (`marching.rs` holds the 256 cases), with Open3D's rule for what is observed: a
//! cube is skipped when any corner is unobserved (weight not above `min_weight`; Open3D: weight 0).
//! Vertices lie on grid edges where the TSDF changes sign (linear interpolation) and are shared by
//! every triangle on that edge (one vertex per edge, an indexed mesh); normals are the normalised
//! TSDF gradient (central differences), pointing from behind the surface towards free space; the
//! intensity is interpolated along the edge like the position.

use std::collections::HashMap;

use super::marching::{triangles, CORNERS, EDGES};
use super::tsdf::TsdfGrid;

/// An indexed triangle mesh in world coordinates (metres).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    /// Per vertex: the fused gray intensity, in [0, 1] for images in [0, 1].
    pub intensity: Vec<f32>,
    /// Counter-clockwise seen from the side the normals point to.
    pub triangles: Vec<[u32; 3]>,
}

/// A TSDF sampled at integer voxel coordinates: what mesh extraction needs from a volume (the dense
/// grid and the voxel-block volume both provide it).
pub trait VoxelField {
    fn voxel_size(&self) -> f32;
    /// The TSDF at voxel `p` when it is observed (weight above `min_weight`).
    fn tsdf(&self, p: [i64; 3], min_weight: f32) -> Option<f32>;
    /// The fused intensity at voxel `p` (sum w * intensity / sum w; 0 where unobserved).
    fn intensity(&self, p: [i64; 3]) -> f32;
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

    fn intensity(&self, p: [i64; 3]) -> f32 {
        let d = self.config.dims;
        if (0..3).any(|a| p[a] < 0 || p[a] >= d[a] as i64) {
            return 0.0;
        }
        let i = self.index(p[0] as u32, p[1] as u32, p[2] as u32);
        let w = self.sums[2 * i + 1];
        if w > 0.0 {
            self.colour[i] / w
        } else {
            0.0
        }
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
    // A vertex per crossed grid edge, keyed by the edge's lower voxel and its axis.
    let mut vertex_of_edge: HashMap<([i64; 3], usize), u32> = HashMap::new();
    for origin in field.cube_origins() {
        let corner = |k: usize| std::array::from_fn::<i64, 3, _>(|a| origin[a] + CORNERS[k][a]);
        let mut tsdf = [0.0f32; 8];
        let mut mask = 0u8;
        let mut observed = true;
        for (k, t) in tsdf.iter_mut().enumerate() {
            match value(corner(k)) {
                Some(v) => {
                    *t = v;
                    mask |= ((v < 0.0) as u8) << k;
                }
                None => {
                    observed = false;
                    break;
                }
            }
        }
        if !observed || mask == 0 || mask == 255 {
            continue;
        }
        for tri in triangles(mask) {
            let ids = tri.map(|e| {
                let [a, b] = EDGES[e as usize];
                let (pa, pb) = (corner(a), corner(b));
                let axis = (0..3).find(|&i| pa[i] != pb[i]).expect("an edge spans one axis");
                *vertex_of_edge.entry((pa, axis)).or_insert_with(|| {
                    let (ta, tb) = (tsdf[a], tsdf[b]);
                    let s = ta / (ta - tb);
                    let (ca, cb) = (field.centre(pa), field.centre(pb));
                    let (ga, gb) = (gradient(pa), gradient(pb));
                    let g: [f32; 3] = std::array::from_fn(|i| ga[i] + s * (gb[i] - ga[i]));
                    let n = (g[0] * g[0] + g[1] * g[1] + g[2] * g[2]).sqrt();
                    let (ia, ib) = (field.intensity(pa), field.intensity(pb));
                    mesh.positions.push(std::array::from_fn(|i| ca[i] + s * (cb[i] - ca[i])));
                    mesh.normals.push(if n > 0.0 { g.map(|x| x / n) } else { [0.0; 3] });
                    mesh.intensity.push(ia + s * (ib - ia));
                    (mesh.positions.len() - 1) as u32
                })
            });
            mesh.triangles.push(ids);
        }
    }
    mesh
}
