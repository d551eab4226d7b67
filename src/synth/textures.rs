//! Surface textures: procedural (value-noise fBm, stripes, tiles, blotches, flat) and crops of real
//! gray images (the training sequences' frames; never the evaluation sequence's).

use std::path::{Path, PathBuf};

use crate::data::image_io::load_gray;
use crate::data::rng::Rng;
use crate::keyframe::GrayImage;
use crate::{Error, Result};

use super::scene::Textures;

/// Texels per side of every texture.
pub const TEXTURE_SIZE: u32 = 128;

/// A smooth random field on a periodic lattice of `cells` per side (so the texture tiles).
fn value_noise(rng: &mut Rng, size: u32, cells: u32) -> Vec<f32> {
    let lattice: Vec<f32> = (0..cells * cells).map(|_| rng.uniform() as f32).collect();
    let at = |x: u32, y: u32| lattice[((y % cells) * cells + (x % cells)) as usize];
    let smooth = |t: f32| t * t * (3.0 - 2.0 * t);
    let mut out = vec![0.0; (size * size) as usize];
    for y in 0..size {
        for x in 0..size {
            let (u, v) = (x as f32 * cells as f32 / size as f32, y as f32 * cells as f32 / size as f32);
            let (x0, y0) = (u.floor() as u32, v.floor() as u32);
            let (fx, fy) = (smooth(u.fract()), smooth(v.fract()));
            let top = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
            let bottom = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
            out[(y * size + x) as usize] = top * (1.0 - fy) + bottom * fy;
        }
    }
    out
}

fn fbm(rng: &mut Rng, size: u32) -> Vec<f32> {
    let mut cells = 2 + rng.below(6) as u32;
    let octaves = 2 + rng.below(4);
    let gain = rng.uniform_range(0.35, 0.7) as f32;
    let mut out = vec![0.0; (size * size) as usize];
    let mut amp = 1.0;
    for _ in 0..octaves {
        for (o, n) in out.iter_mut().zip(value_noise(rng, size, cells.min(size))) {
            *o += amp * n;
        }
        amp *= gain;
        cells *= 2;
    }
    out
}

/// Stretches values to mean `mean` and standard deviation `contrast`, clamped to [0, 1].
fn normalise(v: &mut [f32], mean: f32, contrast: f32) {
    let n = v.len() as f32;
    let m = v.iter().sum::<f32>() / n;
    let sd = (v.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / n).sqrt().max(1e-6);
    for x in v.iter_mut() {
        *x = (mean + (*x - m) / sd * contrast).clamp(0.0, 1.0);
    }
}

/// One procedural texture.
pub fn procedural_texture(rng: &mut Rng, size: u32) -> Vec<f32> {
    let n = (size * size) as usize;
    let mut t = match rng.below(6) {
        // Flat: untextured paint (the photometric factor's hard case).
        0 => vec![0.5; n],
        1 | 2 => fbm(rng, size),
        3 => {
            // Stripes (wood grain, blinds), warped by noise; an integer count per period keeps it tiling.
            let k = (1 + rng.below(12)) as f32;
            let warp = fbm(rng, size);
            let depth = rng.uniform_range(0.0, 3.0) as f32;
            (0..n)
                .map(|i| {
                    let y = (i as u32 / size) as f32 / size as f32;
                    (std::f32::consts::TAU * k * y + depth * warp[i]).sin()
                })
                .collect()
        }
        4 => {
            // Tiles with grout lines.
            let tiles = 1 + rng.below(6) as u32;
            let grout = rng.uniform_range(0.02, 0.08) as f32;
            let shades: Vec<f32> = (0..tiles * tiles).map(|_| rng.uniform_range(0.4, 0.6) as f32).collect();
            let noise = fbm(rng, size);
            (0..n)
                .map(|i| {
                    let (x, y) = ((i as u32 % size) as f32 / size as f32 * tiles as f32, (i as u32 / size) as f32 / size as f32 * tiles as f32);
                    let edge = x.fract().min(1.0 - x.fract()).min(y.fract()).min(1.0 - y.fract());
                    let shade = shades[(y as u32 * tiles + x as u32) as usize];
                    if edge < grout {
                        0.15
                    } else {
                        shade + 0.05 * noise[i]
                    }
                })
                .collect()
        }
        _ => {
            // Blotches: thresholded noise (posters, stains, patterned fabric).
            let noise = fbm(rng, size);
            let mut sorted = noise.clone();
            sorted.sort_by(f32::total_cmp);
            let cut = sorted[n / 2];
            noise.iter().map(|&v| if v > cut { 0.8 } else { 0.3 }).collect()
        }
    };
    let mean = rng.uniform_range(0.3, 0.7) as f32;
    let contrast = if t.iter().all(|&v| v == t[0]) { 0.0 } else { rng.uniform_range(0.05, 0.25) as f32 };
    normalise(&mut t, mean, contrast);
    t
}

/// Gray images (PNG) under the texture folders: `*.gray.png` / `*.color.png` frames and TUM `rgb/`
/// images; depth images are never picked.
pub fn find_texture_images(folders: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    for folder in folders {
        if !folder.is_dir() {
            return Err(Error::dataset(folder, "texture folder not found"));
        }
        let before = found.len();
        collect_images(folder, &mut found, 0)?;
        if found.len() == before {
            return Err(Error::dataset(folder, "no gray or colour PNG frames in it (nor in its subfolders)"));
        }
    }
    found.sort();
    Ok(found)
}

fn collect_images(dir: &Path, found: &mut Vec<PathBuf>, depth: u32) -> Result<()> {
    if depth > 3 {
        return Ok(());
    }
    let entries = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    for entry in entries {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        if path.is_dir() {
            if name != "depth" {
                collect_images(&path, found, depth + 1)?;
            }
        } else if name.ends_with(".gray.png") || name.ends_with(".color.png") || (name.ends_with(".png") && dir.ends_with("rgb")) {
            found.push(path);
        }
    }
    Ok(())
}

/// `count` random square crops of random images, resampled to `size` and contrast-normalised.
pub fn image_crops(rng: &mut Rng, images: &[PathBuf], count: usize, size: u32) -> Result<Vec<Vec<f32>>> {
    let mut crops = Vec::with_capacity(count);
    if images.is_empty() {
        return Ok(crops);
    }
    for _ in 0..count {
        let img = load_gray(&images[rng.below(images.len() as u64) as usize])?;
        crops.push(crop(rng, &img, size));
    }
    Ok(crops)
}

fn crop(rng: &mut Rng, img: &GrayImage, size: u32) -> Vec<f32> {
    let side = (rng.uniform_range(0.15, 0.5) * img.width.min(img.height) as f64).max(8.0) as u32;
    let side = side.min(img.width.min(img.height));
    let x0 = rng.below((img.width - side + 1) as u64) as u32;
    let y0 = rng.below((img.height - side + 1) as u64) as u32;
    // Nearest resampling of the crop, then mirrored at the border halves so the texture tiles
    // without a seam.
    let mut t = vec![0.0; (size * size) as usize];
    for y in 0..size {
        for x in 0..size {
            let fold = |c: u32| {
                let c2 = 2 * c;
                if c2 < size {
                    c2
                } else {
                    2 * size - 1 - c2
                }
            };
            let (sx, sy) = (fold(x) * side / size, fold(y) * side / size);
            t[(y * size + x) as usize] = img.get(x0 + sx.min(side - 1), y0 + sy.min(side - 1));
        }
    }
    let mean = rng.uniform_range(0.35, 0.65) as f32;
    let contrast = rng.uniform_range(0.08, 0.25) as f32;
    normalise(&mut t, mean, contrast);
    t
}

/// A scene's texture set: `count` textures, about half image crops when `crops` has any.
pub fn texture_set(rng: &mut Rng, crops: &[Vec<f32>], count: u32) -> Textures {
    let size = TEXTURE_SIZE;
    let mut data = Vec::with_capacity((count * size * size) as usize);
    for _ in 0..count {
        if !crops.is_empty() && rng.coin() {
            data.extend_from_slice(&crops[rng.below(crops.len() as u64) as usize]);
        } else {
            data.extend(procedural_texture(rng, size));
        }
    }
    Textures { count, size, data }
}
