//! Binary little-endian PLY (positions, normals, gray vertex colours, triangles), as Open3D and
//! MeshLab read it.

use std::io::Write;
use std::path::Path;

use super::mesh::Mesh;
use crate::{Error, Result};

/// The PLY bytes of `mesh`.
pub fn ply_bytes(mesh: &Mesh) -> Vec<u8> {
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by codemapping\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property float nx\nproperty float ny\nproperty float nz\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        mesh.positions.len(),
        mesh.triangles.len()
    );
    let mut out = Vec::with_capacity(header.len() + mesh.positions.len() * 27 + mesh.triangles.len() * 13);
    out.extend_from_slice(header.as_bytes());
    for (i, (p, n)) in mesh.positions.iter().zip(&mesh.normals).enumerate() {
        for v in p.iter().chain(n) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        // Gray as 8-bit RGB; a mesh without intensities (built by hand) is written mid-gray.
        let g = (mesh.intensity.get(i).copied().unwrap_or(0.5).clamp(0.0, 1.0) * 255.0).round() as u8;
        out.extend_from_slice(&[g, g, g]);
    }
    for t in &mesh.triangles {
        out.push(3);
        for &i in t {
            out.extend_from_slice(&(i as i32).to_le_bytes());
        }
    }
    out
}

/// Writes `mesh` to `path` as binary PLY.
pub fn write_ply(mesh: &Mesh, path: &Path) -> Result<()> {
    let write = || -> std::io::Result<()> {
        let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
        f.write_all(&ply_bytes(mesh))?;
        f.flush()
    };
    write().map_err(|e| Error::io(path, e))
}
