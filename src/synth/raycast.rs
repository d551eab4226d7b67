//! The ray-casting kernel (`wgsl/synth/raycast.wgsl`) and its plain-Rust reference, rule for rule.
//!
//! Output per frame, planar `[4, H, W]`: depth (camera z, metres; 0 = no hit), linear radiance,
//! |cos| of the incidence angle, and the index of the primitive hit (-1 = none).

use glam::Vec3;

use crate::gpu::{Constants, GpuContext, Recorder, Shape, Tensor};
use crate::keyframe::{Intrinsics, Pose};
use crate::{Error, Result};

use super::scene::{PrimitiveKind, Scene, Textures};

const RAYCAST_SRC: &str = include_str!("../../wgsl/synth/raycast.wgsl");

/// Output channels of the ray caster.
pub const RAYCAST_CHANNELS: u32 = 4;

/// A scene's primitives, lights and textures on the device (uploaded once, cast from many poses).
pub struct SceneOnGpu {
    primitives: Tensor,
    lights: Tensor,
    textures: Tensor,
    primitive_count: u32,
    light_count: u32,
    ambient: f32,
    texture_size: u32,
}

impl SceneOnGpu {
    pub fn upload(ctx: &GpuContext, scene: &Scene, textures: &Textures) -> Result<SceneOnGpu> {
        scene.validate(textures)?;
        let prims = scene.primitive_buffer();
        let lights: Vec<f32> = scene.lights.iter().flat_map(|l| [l.position.x, l.position.y, l.position.z, l.intensity]).collect();
        let lights = if lights.is_empty() { vec![0.0; 4] } else { lights };
        Ok(SceneOnGpu {
            primitives: Tensor::upload(ctx, Shape::new(1, 1, 1, prims.len() as u32), &prims)?,
            lights: Tensor::upload(ctx, Shape::new(1, 1, 1, lights.len() as u32), &lights)?,
            textures: Tensor::upload(ctx, Shape::new(1, textures.count, textures.size, textures.size), &textures.data)?,
            primitive_count: scene.primitives.len() as u32,
            light_count: scene.lights.len() as u32,
            ambient: scene.ambient,
            texture_size: textures.size,
        })
    }
}

/// The 20 floats of the kernel's `frame` buffer.
fn frame_buffer(scene_counts: (u32, u32, f32), k: &Intrinsics, t_wc: &Pose) -> Vec<f32> {
    let r = t_wc.rotation_matrix().transpose().to_cols_array(); // columns of R^T = rows of R
    let t = t_wc.translation();
    let mut f = vec![scene_counts.0 as f32, scene_counts.1 as f32, scene_counts.2, 0.0];
    f.extend([k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32]);
    f.extend(r.iter().map(|&v| v as f32));
    f.extend([t.x as f32, t.y as f32, t.z as f32]);
    f
}

/// Records one ray-cast frame from camera `t_wc` (camera-to-world) with intrinsics `k` into `out`
/// (`[1, 4, k.height, k.width]`).
pub fn record_raycast(ctx: &GpuContext, rec: &mut Recorder, scene: &SceneOnGpu, k: &Intrinsics, t_wc: &Pose, out: &Tensor) -> Result<()> {
    let want = Shape::new(1, RAYCAST_CHANNELS, k.height, k.width);
    if out.shape != want || !out.is_contiguous() {
        return Err(Error::invalid("ray-cast output", format!("{} (expected contiguous {want})", out.shape)));
    }
    let (w, h, s) = (k.width, k.height, scene.texture_size);
    let constants = Constants { values: &[("W", w), ("H", h), ("TEX_SIZE", s)], typed: &[] };
    let kernel = ctx.specialised_kernel("raycast", "main", constants, || RAYCAST_SRC.to_string())?;
    let frame = frame_buffer((scene.primitive_count, scene.light_count, scene.ambient), k, t_wc);
    let frame = Tensor::upload(ctx, Shape::new(1, 1, 1, frame.len() as u32), &frame)?;
    rec.dispatch(&kernel, &[&scene.primitives, &scene.lights, &scene.textures, &frame, out], [w.div_ceil(8), h.div_ceil(8), 1])
}

/// Ray-casts one frame now and downloads it (`[4, H, W]` planar).
pub fn raycast(ctx: &GpuContext, scene: &SceneOnGpu, k: &Intrinsics, t_wc: &Pose) -> Result<Vec<f32>> {
    let out = Tensor::empty(ctx, Shape::new(1, RAYCAST_CHANNELS, k.height, k.width));
    let mut rec = ctx.recorder("synth raycast");
    record_raycast(ctx, &mut rec, scene, k, t_wc, &out)?;
    rec.submit();
    out.download(ctx)
}

// ---- Plain-Rust reference ---------------------------------------------------------------------

const EPS: f32 = 1e-4;
const FAR: f32 = 1e30;

fn safe_dir(d: Vec3) -> Vec3 {
    let fix = |v: f32| {
        if v.abs() < 1e-12 {
            if v >= 0.0 {
                1e-12
            } else {
                -1e-12
            }
        } else {
            v
        }
    };
    Vec3::new(fix(d.x), fix(d.y), fix(d.z))
}

/// WGSL `sign`: 0 at 0.
fn sign(v: f32) -> f32 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// Distance along `d` (local frame) to the surface and its local normal, as the kernel's `intersect`.
fn intersect(kind: PrimitiveKind, h: Vec3, o: Vec3, d: Vec3) -> Option<(f32, Vec3)> {
    match kind {
        PrimitiveKind::Room | PrimitiveKind::Box => {
            let dd = safe_dir(d);
            let t1 = (-h - o) / dd;
            let t2 = (h - o) / dd;
            let tn = t1.min(t2);
            let tf = t1.max(t2);
            let t_near = tn.x.max(tn.y).max(tn.z);
            let t_far = tf.x.min(tf.y).min(tf.z);
            if t_near > t_far {
                return None;
            }
            if kind == PrimitiveKind::Box {
                if t_near <= EPS {
                    return None;
                }
                let n = if tn.x >= tn.y && tn.x >= tn.z {
                    Vec3::new(-sign(dd.x), 0.0, 0.0)
                } else if tn.y >= tn.z {
                    Vec3::new(0.0, -sign(dd.y), 0.0)
                } else {
                    Vec3::new(0.0, 0.0, -sign(dd.z))
                };
                return Some((t_near, n));
            }
            if t_far <= EPS {
                return None;
            }
            let n = if tf.x <= tf.y && tf.x <= tf.z {
                Vec3::new(-sign(dd.x), 0.0, 0.0)
            } else if tf.y <= tf.z {
                Vec3::new(0.0, -sign(dd.y), 0.0)
            } else {
                Vec3::new(0.0, 0.0, -sign(dd.z))
            };
            Some((t_far, n))
        }
        PrimitiveKind::Cylinder => {
            let (r, hh) = (h.x, h.y);
            let mut best: Option<(f32, Vec3)> = None;
            let a = d.x * d.x + d.z * d.z;
            if a > 1e-20 {
                let b = o.x * d.x + o.z * d.z;
                let c = o.x * o.x + o.z * o.z - r * r;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    let y = o.y + t * d.y;
                    if t > EPS && y.abs() <= hh {
                        best = Some((t, Vec3::new(o.x + t * d.x, 0.0, o.z + t * d.z) / r));
                    }
                }
            }
            if d.y.abs() > 1e-20 {
                let cap = if d.y > 0.0 { -hh } else { hh };
                let t = (cap - o.y) / d.y;
                let x = o.x + t * d.x;
                let z = o.z + t * d.z;
                if t > EPS && t < best.map_or(FAR, |b| b.0) && x * x + z * z <= r * r {
                    best = Some((t, Vec3::new(0.0, sign(cap), 0.0)));
                }
            }
            best
        }
        PrimitiveKind::Sphere => {
            let r = h.x;
            let a = d.dot(d);
            let b = o.dot(d);
            let c = o.dot(o) - r * r;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return None;
            }
            let t = (-b - disc.sqrt()) / a;
            if t <= EPS {
                return None;
            }
            Some((t, (o + t * d) / r))
        }
    }
}

/// The nearest hit of the ray `o + t d` (world frame): (t, primitive, local point, local normal).
pub fn nearest_hit(scene: &Scene, o: Vec3, d: Vec3) -> Option<(f32, usize, Vec3, Vec3)> {
    let mut best: Option<(f32, usize, Vec3, Vec3)> = None;
    for (i, p) in scene.primitives.iter().enumerate() {
        let lo = p.to_local(o - p.centre);
        let ld = p.to_local(d);
        if let Some((t, n)) = intersect(p.kind, p.half_extents, lo, ld) {
            if t < best.map_or(FAR, |b| b.0) {
                best = Some((t, i, lo + t * ld, n));
            }
        }
    }
    best
}

fn occluded(scene: &Scene, o: Vec3, d: Vec3) -> bool {
    scene
        .primitives
        .iter()
        .filter(|p| p.kind != PrimitiveKind::Room)
        .any(|p| intersect(p.kind, p.half_extents, p.to_local(o - p.centre), p.to_local(d)).is_some_and(|(t, _)| t < 1.0))
}

fn surface_uv(kind: PrimitiveKind, p: Vec3, n: Vec3, h: Vec3) -> (f32, f32) {
    match kind {
        PrimitiveKind::Room | PrimitiveKind::Box => {
            let an = n.abs();
            if an.x >= an.y && an.x >= an.z {
                (p.z, p.y)
            } else if an.y >= an.z {
                (p.x, p.z)
            } else {
                (p.x, p.y)
            }
        }
        PrimitiveKind::Cylinder if n.y.abs() > 0.5 => (p.x, p.z),
        _ => (p.z.atan2(p.x) * h.x, p.y),
    }
}

fn sample_texture(textures: &Textures, tex: u32, u: f32, v: f32) -> f32 {
    let s = textures.size as i32;
    let texel = |x: i32, y: i32| {
        let (xi, yi) = (x.rem_euclid(s), y.rem_euclid(s));
        textures.data[((tex as i32 * s + yi) * s + xi) as usize]
    };
    let (fx, fy) = (u.floor(), v.floor());
    let (ax, ay) = (u - fx, v - fy);
    let (x, y) = (fx as i32, fy as i32);
    let mix = |a: f32, b: f32, t: f32| a * (1.0 - t) + b * t;
    let top = mix(texel(x, y), texel(x + 1, y), ax);
    let bottom = mix(texel(x, y + 1), texel(x + 1, y + 1), ax);
    mix(top, bottom, ay)
}

/// Plain-Rust reference of [`record_raycast`]: the same `[4, H, W]` planes.
pub fn raycast_ref(scene: &Scene, textures: &Textures, k: &Intrinsics, t_wc: &Pose) -> Vec<f32> {
    let (w, h) = (k.width as usize, k.height as usize);
    let plane = w * h;
    let mut out = vec![0.0f32; 4 * plane];
    let r = t_wc.rotation_matrix().as_mat3();
    let origin = t_wc.translation().as_vec3();
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
    for y in 0..h {
        for x in 0..w {
            let px = y * w + x;
            let dc = Vec3::new((x as f32 - cx) / fx, (y as f32 - cy) / fy, 1.0);
            let dir = Vec3::new(r.row(0).dot(dc), r.row(1).dot(dc), r.row(2).dot(dc));
            let Some((t, i, local_p, local_n)) = nearest_hit(scene, origin, dir) else {
                out[3 * plane + px] = -1.0;
                continue;
            };
            let p = &scene.primitives[i];
            let normal = p.to_world(local_n).normalize();
            let point = origin + t * dir;
            let cos_incidence = normal.dot(dir.normalize()).abs();
            let mut shade = scene.ambient;
            let lifted = point + normal * 1e-3;
            for l in &scene.lights {
                let to_light = l.position - lifted;
                let dist2 = to_light.dot(to_light);
                let lambert = normal.dot(to_light) / dist2.sqrt();
                if lambert > 0.0 && !occluded(scene, lifted, to_light) {
                    shade += l.intensity * lambert / dist2;
                }
            }
            let (u, v) = surface_uv(p.kind, local_p, local_n, p.half_extents);
            let s = textures.size as f32;
            let albedo = p.albedo * sample_texture(textures, p.texture, u / p.texture_scale * s, v / p.texture_scale * s);
            out[px] = t;
            out[plane + px] = albedo * shade;
            out[2 * plane + px] = cos_incidence;
            out[3 * plane + px] = i as f32;
        }
    }
    out
}
