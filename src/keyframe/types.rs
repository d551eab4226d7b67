//! CPU-side keyframe types: intrinsics, camera-to-world pose, images, sparse observations.
//!
//! Conventions (DESIGN.md): camera x right, y down, z forward; pixel centres at integer coordinates;
//! poses are `T_wc` in f64. Every `validate` returns a clear [`Error::Invalid`] and never panics.

use glam::{DMat3, DMat4, DQuat, DVec2, DVec3, DVec4};

use crate::{Error, Result};

/// Largest magnitude of a focal length or principal point (px) that validation accepts. Found by
/// fuzzing: a finite 1e306 passed validation, then resizing to the network resolution made it
/// infinite, after the mapper had accepted the keyframe.
pub const MAX_INTRINSIC: f64 = 1e12;

/// Pinhole intrinsics of an image of `width` x `height` pixels (pixel centres at integers).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl Intrinsics {
    /// Validated intrinsics.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64, width: u32, height: u32) -> Result<Self> {
        let k = Intrinsics { fx, fy, cx, cy, width, height };
        k.validate()?;
        Ok(k)
    }

    /// Focal lengths finite and > 0, principal point finite, sizes > 0, and every value within
    /// [`MAX_INTRINSIC`] (so that rescaling to any image size stays finite).
    pub fn validate(&self) -> Result<()> {
        if !(self.fx.is_finite() && self.fy.is_finite() && self.fx > 0.0 && self.fy > 0.0) {
            return Err(Error::invalid("intrinsics", format!("focal lengths must be finite and > 0, got fx {} fy {}", self.fx, self.fy)));
        }
        if !(self.cx.is_finite() && self.cy.is_finite()) {
            return Err(Error::invalid("intrinsics", format!("principal point must be finite, got cx {} cy {}", self.cx, self.cy)));
        }
        if [self.fx, self.fy, self.cx, self.cy].iter().any(|v| v.abs() > MAX_INTRINSIC) {
            return Err(Error::invalid(
                "intrinsics",
                format!("fx {} fy {} cx {} cy {}: values beyond {MAX_INTRINSIC:e} px are not a camera", self.fx, self.fy, self.cx, self.cy),
            ));
        }
        if self.width == 0 || self.height == 0 {
            return Err(Error::invalid("intrinsics", format!("image size must be > 0, got {}x{}", self.width, self.height)));
        }
        Ok(())
    }

    /// The intrinsics of the same camera after resizing the image to `width` x `height`:
    /// `f' = f*s`, `c' = (c + 0.5)*s - 0.5` per axis (pixel edges scale, centres sit half a pixel in).
    /// For `s = 1/2` this is the pyramid rule `c' = (c - 0.5)/2`.
    pub fn scaled_to(&self, width: u32, height: u32) -> Result<Self> {
        self.validate()?;
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Intrinsics::new(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height)
    }

    /// One pyramid level down (2x2 box downsampling): `f' = f/2`, `c' = (c - 0.5)/2`, sizes halved
    /// (rounded down, as a box filter drops an odd last row/column).
    pub fn half(&self) -> Result<Self> {
        Intrinsics::new(self.fx / 2.0, self.fy / 2.0, (self.cx - 0.5) / 2.0, (self.cy - 0.5) / 2.0, self.width / 2, self.height / 2)
    }

    /// Intrinsics of pyramid level `level` (0 = these).
    pub fn pyramid_level(&self, level: u32) -> Result<Self> {
        self.validate()?;
        let mut k = *self;
        for _ in 0..level {
            k = k.half()?;
        }
        Ok(k)
    }

    /// `pi(X)`: pixel of a camera-frame point, `None` behind (or on) the camera plane.
    pub fn project(&self, p: DVec3) -> Option<DVec2> {
        if p.z <= 0.0 || !p.is_finite() {
            return None;
        }
        Some(DVec2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// `pi^-1(x, d)`: the camera-frame point at pixel `(u, v)` with depth (camera z) `d`.
    pub fn backproject(&self, u: f64, v: f64, depth: f64) -> DVec3 {
        DVec3::new(depth * (u - self.cx) / self.fx, depth * (v - self.cy) / self.fy, depth)
    }

    /// Whether `(u, v)` lies on the image: within the pixel edges `[-0.5, size - 0.5]`.
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= -0.5 && v >= -0.5 && u <= self.width as f64 - 0.5 && v <= self.height as f64 - 0.5
    }
}

/// Tolerance on `|R^T R - I|` (max entry) and `|det R - 1|` for a rotation given as a matrix. The
/// 7-Scenes pose files (single-precision KinectFusion output) are off by up to 4e-4; the accepted
/// rotation is re-orthonormalised (through a unit quaternion).
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// A rigid camera-to-world transform `T_wc` in f64 (rotation as a unit quaternion + translation).
///
/// Fields are private so that every `Pose` is rigid; build one with [`Pose::from_matrix`],
/// [`Pose::from_row_major`] or [`Pose::from_quat_translation`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    rotation: DQuat,
    translation: DVec3,
}

impl Default for Pose {
    fn default() -> Self {
        Pose::IDENTITY
    }
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Pose = Pose { rotation: DQuat::IDENTITY, translation: DVec3::ZERO };

    /// From a 4x4 homogeneous matrix; checks finiteness, bottom row `0 0 0 1`, orthonormal rotation
    /// within [`ROTATION_TOLERANCE`] and `det R = +1` (no reflection).
    pub fn from_matrix(m: &DMat4) -> Result<Pose> {
        if !m.is_finite() {
            return Err(Error::invalid("pose", "matrix has NaN or infinite entries"));
        }
        let bottom = m.row(3);
        if (bottom - DVec4::new(0.0, 0.0, 0.0, 1.0)).abs().max_element() > ROTATION_TOLERANCE {
            return Err(Error::invalid("pose", format!("bottom row must be 0 0 0 1, got {} {} {} {}", bottom.x, bottom.y, bottom.z, bottom.w)));
        }
        let r = DMat3::from_mat4(*m);
        let rtr = r.transpose() * r;
        let mut off = 0.0_f64;
        for (i, col) in [rtr.x_axis, rtr.y_axis, rtr.z_axis].iter().enumerate() {
            let e = DVec3::AXES[i];
            off = off.max((*col - e).abs().max_element());
        }
        if off > ROTATION_TOLERANCE {
            return Err(Error::invalid("pose", format!("rotation is not orthonormal: max |R^T R - I| = {off:.3e} (tolerance {ROTATION_TOLERANCE:e})")));
        }
        let det = r.determinant();
        if (det - 1.0).abs() > ROTATION_TOLERANCE {
            return Err(Error::invalid("pose", format!("rotation determinant must be +1, got {det:.6} (a reflection or a scaled matrix)")));
        }
        Ok(Pose { rotation: DQuat::from_mat3(&r).normalize(), translation: m.w_axis.truncate() })
    }

    /// From 16 values in row-major order (as pose files write them).
    pub fn from_row_major(values: &[f64; 16]) -> Result<Pose> {
        Pose::from_matrix(&DMat4::from_cols_array(values).transpose())
    }

    /// From a rotation quaternion (normalised here; it must be finite and non-zero) and a translation.
    pub fn from_quat_translation(rotation: DQuat, translation: DVec3) -> Result<Pose> {
        if !rotation.is_finite() || !translation.is_finite() {
            return Err(Error::invalid("pose", "quaternion or translation has NaN or infinite values"));
        }
        let norm = rotation.length();
        if norm < 1e-9 {
            return Err(Error::invalid("pose", "quaternion has zero length"));
        }
        Ok(Pose { rotation: rotation / norm, translation })
    }

    /// Checks what the constructors guarantee (finite, unit quaternion); for keyframes built elsewhere.
    pub fn validate(&self) -> Result<()> {
        if !self.rotation.is_finite() || !self.translation.is_finite() {
            return Err(Error::invalid("pose", "NaN or infinite values"));
        }
        if (self.rotation.length() - 1.0).abs() > ROTATION_TOLERANCE {
            return Err(Error::invalid("pose", "rotation quaternion is not unit length"));
        }
        Ok(())
    }

    /// Rotation part (unit quaternion).
    pub fn rotation(&self) -> DQuat {
        self.rotation
    }

    /// Translation part (for `T_wc`: the camera centre in world coordinates).
    pub fn translation(&self) -> DVec3 {
        self.translation
    }

    /// Rotation as a 3x3 matrix.
    pub fn rotation_matrix(&self) -> DMat3 {
        DMat3::from_quat(self.rotation)
    }

    /// The 4x4 homogeneous matrix.
    pub fn matrix(&self) -> DMat4 {
        DMat4::from_rotation_translation(self.rotation, self.translation)
    }

    /// The 4x4 matrix in row-major order (for files and for f32 uploads).
    pub fn to_row_major(&self) -> [f64; 16] {
        self.matrix().transpose().to_cols_array()
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Pose {
        let r = self.rotation.conjugate();
        Pose { rotation: r, translation: -(r * self.translation) }
    }

    /// `self * other` (apply `other` first).
    pub fn compose(&self, other: &Pose) -> Pose {
        Pose { rotation: (self.rotation * other.rotation).normalize(), translation: self.rotation * other.translation + self.translation }
    }

    /// `T * p`.
    pub fn transform_point(&self, p: DVec3) -> DVec3 {
        self.rotation * p + self.translation
    }

    /// Relative transform from keyframe i to j: `T_ji = T_wj^-1 * T_wi` (DESIGN.md).
    pub fn relative(t_wi: &Pose, t_wj: &Pose) -> Pose {
        t_wj.inverse().compose(t_wi)
    }

    /// Interpolation at `s` in [0, 1]: linear in translation, slerp (shortest arc) in rotation.
    pub fn interpolate(&self, other: &Pose, s: f64) -> Pose {
        Pose { rotation: self.rotation.slerp(other.rotation, s).normalize(), translation: self.translation.lerp(other.translation, s) }
    }

    /// Distance between the two translations (camera centres for `T_wc`), metres.
    pub fn translation_distance(&self, other: &Pose) -> f64 {
        (self.translation - other.translation).length()
    }

    /// Angle of the relative rotation, degrees.
    pub fn rotation_angle_deg(&self, other: &Pose) -> f64 {
        let d = self.rotation.dot(other.rotation).abs().min(1.0);
        (2.0 * d.acos()).to_degrees()
    }
}

impl std::ops::Mul for Pose {
    type Output = Pose;
    fn mul(self, rhs: Pose) -> Pose {
        self.compose(&rhs)
    }
}

/// One sparse point of a keyframe: pixel `(u, v)` in the keyframe's image, the point's camera depth
/// `depth_z` (metres, > 0), its reprojection error (px; 10 px where no other keyframe matched it) and
/// the landmark it belongs to (matches between keyframes share a landmark id).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observation {
    pub u: f32,
    pub v: f32,
    pub depth_z: f32,
    pub reprojection_error_px: f32,
    pub landmark_id: u64,
}

/// A gray image, row-major, values in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct GrayImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl GrayImage {
    /// Validated gray image (size matches the data, values finite in [0, 1]).
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Result<Self> {
        let img = GrayImage { width, height, data };
        img.validate()?;
        Ok(img)
    }

    /// An image of one value.
    pub fn filled(width: u32, height: u32, value: f32) -> Self {
        GrayImage { width, height, data: vec![value; width as usize * height as usize] }
    }

    /// Pixel at column `x`, row `y` (panics out of range, like slice indexing).
    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// Checks size and values.
    pub fn validate(&self) -> Result<()> {
        check_len("gray image", self.width, self.height, self.data.len())?;
        if let Some(i) = self.data.iter().position(|v| !(v.is_finite() && (0.0..=1.0).contains(v))) {
            return Err(Error::invalid(
                "gray image",
                format!("pixel ({}, {}) is {}; values must be finite in [0, 1]", i % self.width as usize, i / self.width as usize, self.data[i]),
            ));
        }
        Ok(())
    }
}

/// Whether a depth value is a measurement or a prediction (finite and > 0; 0 marks none).
pub fn is_valid_depth(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// A depth image, row-major, metres (camera z); 0 marks no measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl DepthImage {
    /// Validated depth image (size matches the data, values finite and >= 0).
    pub fn new(width: u32, height: u32, data: Vec<f32>) -> Result<Self> {
        let img = DepthImage { width, height, data };
        img.validate()?;
        Ok(img)
    }

    /// An image of one value (0 = all invalid).
    pub fn filled(width: u32, height: u32, value: f32) -> Self {
        DepthImage { width, height, data: vec![value; width as usize * height as usize] }
    }

    /// Depth at column `x`, row `y` (panics out of range, like slice indexing).
    pub fn get(&self, x: u32, y: u32) -> f32 {
        self.data[y as usize * self.width as usize + x as usize]
    }

    /// Number of pixels with a measurement (> 0).
    pub fn valid_count(&self) -> usize {
        self.data.iter().filter(|d| **d > 0.0).count()
    }

    /// Checks size and values.
    pub fn validate(&self) -> Result<()> {
        check_len("depth image", self.width, self.height, self.data.len())?;
        if let Some(i) = self.data.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(Error::invalid(
                "depth image",
                format!(
                    "pixel ({}, {}) is {}; depths must be finite and >= 0 (0 = no measurement)",
                    i % self.width as usize,
                    i / self.width as usize,
                    self.data[i]
                ),
            ));
        }
        Ok(())
    }
}

fn check_len(what: &str, width: u32, height: u32, len: usize) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::invalid(what, format!("size must be > 0, got {width}x{height}")));
    }
    let expected = width as usize * height as usize;
    if len != expected {
        return Err(Error::invalid(what, format!("{width}x{height} needs {expected} values, got {len}")));
    }
    Ok(())
}

/// A keyframe as the sparse SLAM system hands it over (DESIGN.md, "Sparse SLAM interface").
#[derive(Clone, Debug, PartialEq)]
pub struct Keyframe {
    pub id: u64,
    /// Seconds (dataset clock).
    pub timestamp: f64,
    /// Intrinsics of `gray` (same size).
    pub intrinsics: Intrinsics,
    /// Camera-to-world `T_wc`.
    pub pose: Pose,
    pub gray: GrayImage,
    /// Sparse points, in `gray`'s pixel coordinates.
    pub observations: Vec<Observation>,
    /// `(other keyframe id, shared landmark count)`.
    pub covisibility: Vec<(u64, u32)>,
}

impl Keyframe {
    /// The keyframe at another image size: gray area-resized, intrinsics scaled, observations
    /// mapped to the new pixel centres (`u' = (u + 0.5) s - 0.5`).
    pub fn resized(&self, width: u32, height: u32) -> Result<Keyframe> {
        let (sx, sy) = (width as f32 / self.gray.width as f32, height as f32 / self.gray.height as f32);
        let observations = self.observations.iter().map(|o| Observation { u: (o.u + 0.5) * sx - 0.5, v: (o.v + 0.5) * sy - 0.5, ..*o }).collect();
        Ok(Keyframe {
            gray: super::resize::resize_gray_area(&self.gray, width, height)?,
            intrinsics: self.intrinsics.scaled_to(width, height)?,
            observations,
            ..self.clone()
        })
    }

    /// Checks everything the GPU side relies on; the error names the keyframe and the fault.
    pub fn validate(&self) -> Result<()> {
        let ctx = |e: Error| match e {
            Error::Invalid { input, problem } => Error::invalid(format!("keyframe {}: {input}", self.id), problem),
            other => other,
        };
        let name = format!("keyframe {}", self.id);
        if !self.timestamp.is_finite() {
            return Err(Error::invalid(name, format!("timestamp is {}", self.timestamp)));
        }
        self.intrinsics.validate().map_err(ctx)?;
        self.pose.validate().map_err(ctx)?;
        self.gray.validate().map_err(ctx)?;
        if self.gray.width != self.intrinsics.width || self.gray.height != self.intrinsics.height {
            return Err(Error::invalid(
                name,
                format!(
                    "gray image is {}x{} but the intrinsics are for {}x{}",
                    self.gray.width, self.gray.height, self.intrinsics.width, self.intrinsics.height
                ),
            ));
        }
        for (i, o) in self.observations.iter().enumerate() {
            let what = format!("keyframe {} observation {i} (landmark {})", self.id, o.landmark_id);
            if !(o.u.is_finite() && o.v.is_finite()) {
                return Err(Error::invalid(what, format!("pixel ({}, {}) is not finite", o.u, o.v)));
            }
            if !self.intrinsics.contains(o.u as f64, o.v as f64) {
                return Err(Error::invalid(
                    what,
                    format!("pixel ({}, {}) is outside the {}x{} image", o.u, o.v, self.intrinsics.width, self.intrinsics.height),
                ));
            }
            if !(o.depth_z.is_finite() && o.depth_z > 0.0) {
                return Err(Error::invalid(what, format!("depth_z is {}; it must be finite and > 0", o.depth_z)));
            }
            if !(o.reprojection_error_px.is_finite() && o.reprojection_error_px >= 0.0) {
                return Err(Error::invalid(what, format!("reprojection_error_px is {}; it must be finite and >= 0", o.reprojection_error_px)));
            }
        }
        for (other, _) in &self.covisibility {
            if *other == self.id {
                return Err(Error::invalid(name, "covisibility lists the keyframe itself"));
            }
        }
        Ok(())
    }
}
