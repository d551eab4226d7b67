//! Procedural indoor scenes: a room (walls, floor, ceiling) furnished with boxes, tables, shelves,
//! cylinders, spheres and clutter at random poses; point lights; a textured material per primitive.
//! World frame: y up, floor at y = 0, the room centred on the y axis.

use glam::{Mat3, Vec3};

use crate::data::rng::Rng;
use crate::{Error, Result};

/// What a primitive is. Its local frame is centred on it; `half_extents` per kind below.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PrimitiveKind {
    /// A box seen from inside (half sizes x, y, z): the room.
    Room,
    /// A solid box (half sizes x, y, z).
    Box,
    /// A capped cylinder along local y (radius, half height, -).
    Cylinder,
    /// A sphere (radius, -, -).
    Sphere,
}

impl PrimitiveKind {
    fn code(self) -> f32 {
        match self {
            PrimitiveKind::Room => 0.0,
            PrimitiveKind::Box => 1.0,
            PrimitiveKind::Cylinder => 2.0,
            PrimitiveKind::Sphere => 3.0,
        }
    }
}

/// One textured primitive.
#[derive(Clone, Debug)]
pub struct Primitive {
    pub kind: PrimitiveKind,
    pub centre: Vec3,
    /// Local-to-world rotation (its columns are the local axes in the world frame).
    pub rotation: Mat3,
    pub half_extents: Vec3,
    /// Index into the scene's textures.
    pub texture: u32,
    /// Metres of surface one texture repeat covers.
    pub texture_scale: f32,
    /// Reflectance multiplying the texture, in (0, 1].
    pub albedo: f32,
}

impl Primitive {
    pub fn to_local(&self, v: Vec3) -> Vec3 {
        self.rotation.transpose() * v
    }
    pub fn to_world(&self, v: Vec3) -> Vec3 {
        self.rotation * v
    }

    /// Distance from world point `p` to the primitive's surface: exact for boxes, the room (from
    /// inside) and spheres; for cylinders the exact distance to the solid.
    pub fn distance(&self, p: Vec3) -> f32 {
        let q = self.to_local(p - self.centre);
        let h = self.half_extents;
        match self.kind {
            PrimitiveKind::Room => (h - q.abs()).min_element(),
            PrimitiveKind::Box => {
                let e = q.abs() - h;
                e.max(Vec3::ZERO).length() + e.max_element().min(0.0)
            }
            PrimitiveKind::Cylinder => {
                let radial = (q.x * q.x + q.z * q.z).sqrt() - h.x;
                let axial = q.y.abs() - h.y;
                let outside = (radial.max(0.0).powi(2) + axial.max(0.0).powi(2)).sqrt();
                outside + radial.max(axial).min(0.0)
            }
            PrimitiveKind::Sphere => q.length() - h.x,
        }
    }
}

/// A point light.
#[derive(Clone, Debug)]
pub struct Light {
    pub position: Vec3,
    pub intensity: f32,
}

/// A scene: primitive 0 is the room.
#[derive(Clone, Debug)]
pub struct Scene {
    pub primitives: Vec<Primitive>,
    pub lights: Vec<Light>,
    /// Radiance added everywhere (indirect light).
    pub ambient: f32,
}

/// Square gray textures, `[count, size, size]`, values in [0, 1].
#[derive(Clone, Debug)]
pub struct Textures {
    pub count: u32,
    pub size: u32,
    pub data: Vec<f32>,
}

/// Upper bound on primitives per scene (keeps the per-pixel loop bounded).
pub const MAX_PRIMITIVES: usize = 96;
/// Upper bound on lights per scene.
pub const MAX_LIGHTS: usize = 4;

impl Scene {
    /// Checks what the kernel relies on: finite values, positive sizes, rotations, texture indices.
    pub fn validate(&self, textures: &Textures) -> Result<()> {
        let bad = |what: String, why: String| Err(Error::invalid(what, why));
        if self.primitives.is_empty() || self.primitives.len() > MAX_PRIMITIVES {
            return bad("scene".into(), format!("{} primitives (1..={MAX_PRIMITIVES} allowed)", self.primitives.len()));
        }
        if self.lights.len() > MAX_LIGHTS {
            return bad("scene".into(), format!("{} lights (at most {MAX_LIGHTS})", self.lights.len()));
        }
        if textures.count == 0 || textures.size == 0 || textures.data.len() != (textures.count * textures.size * textures.size) as usize {
            return bad("scene textures".into(), format!("{} values for {} textures of {}^2", textures.data.len(), textures.count, textures.size));
        }
        if !(self.ambient.is_finite() && self.ambient >= 0.0) {
            return bad("scene ambient light".into(), format!("{} (must be finite and >= 0)", self.ambient));
        }
        for (i, p) in self.primitives.iter().enumerate() {
            let name = format!("scene primitive {i} ({:?})", p.kind);
            let rt_r = p.rotation.transpose() * p.rotation;
            if !p.centre.is_finite() || !p.rotation.is_finite() || (rt_r - Mat3::IDENTITY).abs().to_cols_array().iter().any(|&e| e > 1e-4) {
                return bad(name, "centre or rotation not finite, or the rotation not orthonormal".into());
            }
            let needed = match p.kind {
                PrimitiveKind::Room | PrimitiveKind::Box => 3,
                PrimitiveKind::Cylinder => 2,
                PrimitiveKind::Sphere => 1,
            };
            if p.half_extents.to_array()[..needed].iter().any(|&e| !(e.is_finite() && e > 0.0)) {
                return bad(name, format!("half extents {:?} must be finite and > 0", p.half_extents));
            }
            if p.texture >= textures.count || !(p.texture_scale.is_finite() && p.texture_scale > 0.0) || !(p.albedo.is_finite() && p.albedo >= 0.0) {
                return bad(name, format!("texture {} of {}, scale {}, albedo {}", p.texture, textures.count, p.texture_scale, p.albedo));
            }
        }
        for (i, l) in self.lights.iter().enumerate() {
            if !l.position.is_finite() || !(l.intensity.is_finite() && l.intensity >= 0.0) {
                return bad(format!("scene light {i}"), "position or intensity not finite, or intensity < 0".into());
            }
        }
        Ok(())
    }

    /// The kernel's primitive buffer: 24 floats (6 vec4) per primitive.
    pub fn primitive_buffer(&self) -> Vec<f32> {
        let mut b = Vec::with_capacity(24 * self.primitives.len());
        for p in &self.primitives {
            let (c, r, h) = (p.centre, p.rotation, p.half_extents);
            b.extend([p.kind.code(), p.texture as f32, p.texture_scale, p.albedo]);
            b.extend([c.x, c.y, c.z, 0.0]);
            // Rows of the world-to-local rotation R^T = the columns of R.
            for axis in [r.x_axis, r.y_axis, r.z_axis] {
                b.extend([axis.x, axis.y, axis.z, 0.0]);
            }
            b.extend([h.x, h.y, h.z, 0.0]);
        }
        b
    }

    /// Distance from `p` to the nearest surface (the room's walls included).
    pub fn clearance(&self, p: Vec3) -> f32 {
        self.primitives.iter().map(|q| q.distance(p)).fold(f32::INFINITY, f32::min)
    }

    /// The room (primitive 0): its half sizes.
    pub fn room_half_extents(&self) -> Vec3 {
        self.primitives[0].half_extents
    }
}

fn uniform(rng: &mut Rng, lo: f32, hi: f32) -> f32 {
    rng.uniform_range(lo as f64, hi as f64) as f32
}

fn yaw(angle: f32) -> Mat3 {
    Mat3::from_rotation_y(angle)
}

/// A uniformly random rotation (from a random unit quaternion).
fn random_rotation(rng: &mut Rng) -> Mat3 {
    let q = glam::Quat::from_xyzw(rng.normal() as f32, rng.normal() as f32, rng.normal() as f32, rng.normal() as f32 + 1e-6).normalize();
    Mat3::from_quat(q)
}

/// Builds scenes from a seeded generator.
struct Builder<'a> {
    rng: &'a mut Rng,
    textures: u32,
    primitives: Vec<Primitive>,
    half: Vec3,
}

impl Builder<'_> {
    fn material(&mut self) -> (u32, f32, f32) {
        let texture = self.rng.below(self.textures as u64) as u32;
        let scale = uniform(self.rng, 0.3, 2.5);
        let albedo = uniform(self.rng, 0.25, 1.0);
        (texture, scale, albedo)
    }

    fn push(&mut self, kind: PrimitiveKind, centre: Vec3, rotation: Mat3, half_extents: Vec3) {
        if self.primitives.len() >= MAX_PRIMITIVES {
            return;
        }
        let (texture, texture_scale, albedo) = self.material();
        self.primitives.push(Primitive { kind, centre, rotation, half_extents, texture, texture_scale, albedo });
    }

    /// A random floor position keeping `margin` from the walls.
    fn floor_spot(&mut self, margin: f32) -> (f32, f32) {
        let mx = (self.half.x - margin).max(0.05);
        let mz = (self.half.z - margin).max(0.05);
        (uniform(self.rng, -mx, mx), uniform(self.rng, -mz, mz))
    }

    /// A small object resting on a horizontal surface at height `y` around (x, z) within `spread`.
    fn clutter(&mut self, x: f32, y: f32, z: f32, spread: Vec3, rot: Mat3) {
        let off = rot * Vec3::new(uniform(self.rng, -spread.x, spread.x), 0.0, uniform(self.rng, -spread.z, spread.z));
        let s = uniform(self.rng, 0.03, 0.16);
        match self.rng.below(3) {
            0 => {
                let h = Vec3::new(s, uniform(self.rng, 0.02, 0.2), s * uniform(self.rng, 0.5, 1.5));
                let r = yaw(uniform(self.rng, 0.0, 6.3));
                self.push(PrimitiveKind::Box, Vec3::new(x, y + h.y, z) + off, r, h);
            }
            1 => {
                let hh = uniform(self.rng, 0.02, 0.15);
                self.push(PrimitiveKind::Cylinder, Vec3::new(x, y + hh, z) + off, Mat3::IDENTITY, Vec3::new(s * 0.6, hh, 0.0));
            }
            _ => self.push(PrimitiveKind::Sphere, Vec3::new(x, y + s, z) + off, Mat3::IDENTITY, Vec3::new(s, 0.0, 0.0)),
        }
    }

    fn cabinet(&mut self) {
        let h = Vec3::new(uniform(self.rng, 0.1, 0.75), uniform(self.rng, 0.1, 1.0), uniform(self.rng, 0.1, 0.75));
        let (x, z) = self.floor_spot(h.x.max(h.z));
        let r = yaw(uniform(self.rng, 0.0, 6.3));
        self.push(PrimitiveKind::Box, Vec3::new(x, h.y, z), r, h);
        if self.rng.coin() {
            self.clutter(x, 2.0 * h.y, z, h * 0.6, r);
        }
    }

    fn table(&mut self) {
        let top = Vec3::new(uniform(self.rng, 0.3, 0.9), uniform(self.rng, 0.01, 0.03), uniform(self.rng, 0.25, 0.5));
        let height = uniform(self.rng, 0.45, 0.95);
        let (x, z) = self.floor_spot(top.x.max(top.z));
        let r = yaw(uniform(self.rng, 0.0, 6.3));
        let y_top = height - top.y;
        self.push(PrimitiveKind::Box, Vec3::new(x, y_top, z), r, top);
        // Thin legs: boxes or cylinders.
        let round = self.rng.coin();
        let leg = uniform(self.rng, 0.012, 0.03);
        let leg_h = (y_top - top.y) * 0.5;
        for (sx, sz) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            let at = Vec3::new(x, leg_h, z) + r * Vec3::new(sx * (top.x - 2.0 * leg), 0.0, sz * (top.z - 2.0 * leg));
            if round {
                self.push(PrimitiveKind::Cylinder, at, Mat3::IDENTITY, Vec3::new(leg, leg_h, 0.0));
            } else {
                self.push(PrimitiveKind::Box, at, r, Vec3::new(leg, leg_h, leg));
            }
        }
        for _ in 0..self.rng.below(4) {
            self.clutter(x, height, z, top * 0.8, r);
        }
    }

    fn shelf(&mut self) {
        let half = Vec3::new(uniform(self.rng, 0.3, 0.8), uniform(self.rng, 0.4, 1.0), uniform(self.rng, 0.12, 0.25));
        let (x, z) = self.floor_spot(half.x.max(half.z));
        let r = yaw(uniform(self.rng, 0.0, 6.3));
        let side = uniform(self.rng, 0.008, 0.02);
        for s in [-1.0, 1.0] {
            self.push(PrimitiveKind::Box, Vec3::new(x, half.y, z) + r * Vec3::new(s * (half.x - side), 0.0, 0.0), r, Vec3::new(side, half.y, half.z));
        }
        let boards = 2 + self.rng.below(4) as u32;
        for b in 0..boards {
            let y = 2.0 * half.y * (b as f32 + 0.5) / boards as f32;
            self.push(PrimitiveKind::Box, Vec3::new(x, y, z), r, Vec3::new(half.x - 2.0 * side, side, half.z));
            if self.rng.coin() {
                self.clutter(x, y + side, z, Vec3::new(half.x * 0.7, 0.0, half.z * 0.5), r);
            }
        }
    }

    fn column(&mut self) {
        let room_h = 2.0 * self.half.y;
        let (radius, hh) = if self.rng.below(3) == 0 {
            (uniform(self.rng, 0.01, 0.04), uniform(self.rng, 0.4, room_h * 0.5))
        // a pole: thin structure
        } else {
            (uniform(self.rng, 0.05, 0.4), uniform(self.rng, 0.05, 0.75))
        };
        let (x, z) = self.floor_spot(radius);
        self.push(PrimitiveKind::Cylinder, Vec3::new(x, hh, z), Mat3::IDENTITY, Vec3::new(radius, hh, 0.0));
    }

    fn ball(&mut self) {
        let radius = uniform(self.rng, 0.08, 0.5);
        let (x, z) = self.floor_spot(radius);
        self.push(PrimitiveKind::Sphere, Vec3::new(x, radius, z), Mat3::IDENTITY, Vec3::new(radius, 0.0, 0.0));
    }

    /// Boxes and cylinders at arbitrary orientations, partly sunk into the floor or floating.
    fn tumbled(&mut self) {
        let r = random_rotation(self.rng);
        let (x, z) = self.floor_spot(0.3);
        let y = uniform(self.rng, 0.0, 2.0 * self.half.y - 0.3);
        if self.rng.coin() {
            let h = Vec3::new(uniform(self.rng, 0.03, 0.3), uniform(self.rng, 0.03, 0.3), uniform(self.rng, 0.01, 0.3));
            self.push(PrimitiveKind::Box, Vec3::new(x, y, z), r, h);
        } else {
            let h = Vec3::new(uniform(self.rng, 0.01, 0.15), uniform(self.rng, 0.05, 0.4), 0.0);
            self.push(PrimitiveKind::Cylinder, Vec3::new(x, y, z), r, h);
        }
    }
}

/// A random furnished room using textures `0..texture_count`.
pub fn random_scene(rng: &mut Rng, texture_count: u32) -> Scene {
    let half = Vec3::new(uniform(rng, 1.25, 4.0), uniform(rng, 1.2, 1.75), uniform(rng, 1.25, 4.0));
    let mut b = Builder { rng, textures: texture_count.max(1), primitives: Vec::new(), half };
    b.push(PrimitiveKind::Room, Vec3::new(0.0, half.y, 0.0), Mat3::IDENTITY, half);
    // Floor and ceiling as thin slabs with materials of their own (the room's texture is the walls').
    b.push(PrimitiveKind::Box, Vec3::new(0.0, 0.005, 0.0), Mat3::IDENTITY, Vec3::new(half.x, 0.005, half.z));
    b.push(PrimitiveKind::Box, Vec3::new(0.0, 2.0 * half.y - 0.005, 0.0), Mat3::IDENTITY, Vec3::new(half.x, 0.005, half.z));
    // Furniture density grows with the floor area.
    let area = 4.0 * half.x * half.z;
    let items = (area / 3.0).clamp(4.0, 16.0) as u64 + b.rng.below(5);
    for _ in 0..items {
        match b.rng.below(20) {
            0..=5 => b.cabinet(),
            6..=9 => b.table(),
            10..=12 => b.shelf(),
            13..=15 => b.column(),
            16..=17 => b.ball(),
            _ => b.tumbled(),
        }
    }
    let lights = (0..1 + b.rng.below(3))
        .map(|_| {
            let (x, z) = b.floor_spot(0.3);
            let y = 2.0 * half.y - uniform(b.rng, 0.15, 0.6);
            Light { position: Vec3::new(x, y, z), intensity: uniform(b.rng, 0.6, 2.0) * (half.y * 2.0).powi(2) }
        })
        .collect();
    let ambient = uniform(b.rng, 0.04, 0.3);
    Scene { primitives: b.primitives, lights, ambient }
}
