//! A small CPU rasteriser for pictures of a mesh (the demo's `mesh.png`): pinhole projection,
//! z-buffer, Lambertian shading from the vertex normals with a headlight, times the fused vertex
//! intensity, both interpolated across each triangle. For looking at results, not for measurement.

use std::path::Path;

use image::{ImageBuffer, Rgb};

use super::mesh::Mesh;
use crate::keyframe::{Intrinsics, Pose};
use crate::{Error, Result};

/// RGB pixels (row-major, `3 * width * height`) of `mesh` seen by a camera with intrinsics `k` at
/// camera-to-world pose `t_wc`; background dark blue-gray. A mesh without intensities is drawn
/// as if every vertex were mid-gray.
pub fn render_mesh(mesh: &Mesh, k: &Intrinsics, t_wc: &Pose) -> Vec<u8> {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut rgb: Vec<u8> = std::iter::repeat_n([24u8, 28, 40], w * h).flatten().collect();
    let mut zbuf = vec![f32::INFINITY; w * h];
    let t_cw = t_wc.inverse();
    let cam: Vec<Option<[f64; 3]>> = mesh
        .positions
        .iter()
        .map(|p| {
            let c = t_cw.transform_point(glam::DVec3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            (c.z > 1e-3).then(|| [k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy, c.z])
        })
        .collect();
    let r = t_cw.rotation_matrix();
    // Per vertex: Lambert (headlight along the view direction to the vertex) times intensity.
    let brightness: Vec<f32> = mesh
        .positions
        .iter()
        .zip(&mesh.normals)
        .enumerate()
        .map(|(i, (p, n))| {
            let view = (t_cw.transform_point(glam::DVec3::from_array(p.map(|x| x as f64)))).normalize_or_zero();
            let nc = r * glam::DVec3::from_array(n.map(|x| x as f64));
            let lambert = (-nc.dot(view)).clamp(0.0, 1.0) as f32;
            let intensity = mesh.intensity.get(i).copied().unwrap_or(0.5).clamp(0.0, 1.0);
            (0.4 + 0.6 * lambert) * intensity
        })
        .collect();
    for t in &mesh.triangles {
        let Some(v) = t.iter().map(|&i| cam[i as usize]).collect::<Option<Vec<_>>>() else { continue };
        let area = (v[1][0] - v[0][0]) * (v[2][1] - v[0][1]) - (v[1][1] - v[0][1]) * (v[2][0] - v[0][0]);
        if area.abs() < 1e-12 {
            continue;
        }
        let shade = t.map(|i| brightness[i as usize]);
        let x0 = v.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
        let x1 = v.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max).ceil().min(w as f64 - 1.0);
        let y0 = v.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min).floor().max(0.0) as usize;
        let y1 = v.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max).ceil().min(h as f64 - 1.0);
        if x1 < 0.0 || y1 < 0.0 {
            continue;
        }
        for y in y0..=y1 as usize {
            for x in x0..=x1 as usize {
                let (px, py) = (x as f64, y as f64);
                let b0 = ((v[1][0] - px) * (v[2][1] - py) - (v[1][1] - py) * (v[2][0] - px)) / area;
                let b1 = ((v[2][0] - px) * (v[0][1] - py) - (v[2][1] - py) * (v[0][0] - px)) / area;
                let b2 = 1.0 - b0 - b1;
                if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                    continue;
                }
                let z = (b0 * v[0][2] + b1 * v[1][2] + b2 * v[2][2]) as f32;
                let i = y * w + x;
                if z < zbuf[i] {
                    zbuf[i] = z;
                    let b = b0 as f32 * shade[0] + b1 as f32 * shade[1] + b2 as f32 * shade[2];
                    let g = (b * 255.0).round().clamp(0.0, 255.0) as u8;
                    rgb[3 * i..3 * i + 3].copy_from_slice(&[g, g, g]);
                }
            }
        }
    }
    rgb
}

/// Writes [`render_mesh`] as a PNG.
pub fn save_mesh_png(path: &Path, mesh: &Mesh, k: &Intrinsics, t_wc: &Pose) -> Result<()> {
    let img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_raw(k.width, k.height, render_mesh(mesh, k, t_wc)).expect("buffer matches the size");
    img.save(path).map_err(|e| Error::io(path, std::io::Error::other(e)))
}
