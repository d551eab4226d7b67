//! The C ABI (`include/codemapping.h`): opaque handles, explicit buffer sizes, status codes with a
//! thread-local message. Every entry point catches panics, so none crosses the boundary, and
//! checks every pointer before use.

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use crate::fusion::{write_ply, BlockConfig, Mesh, TsdfConfig, VolumeConfig};
use crate::keyframe::{GrayImage, Intrinsics, Keyframe, Observation, Pose};
use crate::mapper::{Mapper, MapperOptions, Refinement, WindowSubmission};
use crate::net::{embedded_weights, Weights};
use crate::Error;

mod log;

pub use self::log::{cm_set_log_callback, CmLogCallback};

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CmStatus {
    Ok = 0,
    ErrInvalid = 1,
    ErrGpu = 2,
    ErrIo = 3,
    ErrWeights = 4,
    ErrNull = 5,
    ErrNotFound = 6,
    ErrBufferTooSmall = 7,
    ErrPanic = 8,
}

#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct CmOptions {
    pub volume_min: [f32; 3],
    pub volume_max: [f32; 3],
    pub voxel_size: f32,
    pub truncation_voxels: f32,
    pub queue_capacity: u32,
    pub max_blocks: u32,
    pub retained_keyframes: u32,
    pub refinement: u32,
    pub flip_average: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct CmObservation {
    pub u: f32,
    pub v: f32,
    pub depth_z: f32,
    pub reprojection_error_px: f32,
    pub landmark_id: u64,
}

#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct CmKeyframe {
    pub id: u64,
    pub timestamp: f64,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
    pub t_wc: [f64; 16],
    pub gray: *const f32,
    pub gray_len: usize,
    pub observations: *const CmObservation,
    pub num_observations: usize,
    pub covisible_ids: *const u64,
    pub covisible_weights: *const u32,
    pub num_covisible: usize,
}

/// The opaque handle.
pub struct CmMapper {
    mapper: Option<Mapper>,
    /// A mesh extracted by a call whose buffers were too small, for the next call.
    pending_mesh: Option<Mesh>,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(message: &str) {
    let c = CString::new(message.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// A failure: its status and message.
struct Fail(CmStatus, String);

impl From<Error> for Fail {
    fn from(e: Error) -> Fail {
        let status = match &e {
            Error::Invalid { .. } | Error::Dataset { .. } => CmStatus::ErrInvalid,
            Error::Gpu(_) => CmStatus::ErrGpu,
            Error::Io { .. } => CmStatus::ErrIo,
            Error::Weights { .. } => CmStatus::ErrWeights,
        };
        Fail(status, e.to_string())
    }
}

fn null(what: &str) -> Fail {
    Fail(CmStatus::ErrNull, format!("{what} is NULL"))
}

/// Runs `f`, turning errors and panics into a status and the thread's message.
fn guard(f: impl FnOnce() -> Result<(), Fail>) -> CmStatus {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => {
            set_error("");
            CmStatus::Ok
        }
        Ok(Err(Fail(status, message))) => {
            set_error(&message);
            status
        }
        Err(_) => {
            set_error("internal error (panic caught at the C boundary)");
            CmStatus::ErrPanic
        }
    }
}

/// A slice from a C pointer and length; NULL is allowed only for length 0.
unsafe fn slice<'a, T>(ptr: *const T, len: usize, what: &str) -> Result<&'a [T], Fail> {
    if len == 0 {
        return Ok(&[]);
    }
    if ptr.is_null() {
        return Err(null(what));
    }
    // SAFETY: the caller promises `len` readable values at `ptr` (header contract).
    Ok(unsafe { std::slice::from_raw_parts(ptr, len) })
}

unsafe fn handle<'a>(m: *mut CmMapper) -> Result<&'a mut CmMapper, Fail> {
    // SAFETY: a non-NULL handle comes from cm_mapper_create and is not yet destroyed.
    unsafe { m.as_mut() }.ok_or_else(|| null("mapper"))
}

fn mapper(h: &mut CmMapper) -> Result<&mut Mapper, Fail> {
    h.mapper.as_mut().ok_or_else(|| Fail(CmStatus::ErrInvalid, "the mapper has been shut down".into()))
}

/// A keyframe from its C description, validated.
unsafe fn keyframe(k: &CmKeyframe) -> Result<Keyframe, Fail> {
    let name = format!("keyframe {}", k.id);
    let pixels = k.width as usize * k.height as usize;
    if k.gray_len != pixels {
        return Err(Fail(CmStatus::ErrInvalid, format!("invalid {name}: gray has {} values for {}x{}", k.gray_len, k.width, k.height)));
    }
    let gray = unsafe { slice(k.gray, k.gray_len, &format!("{name} gray"))? };
    let obs = unsafe { slice(k.observations, k.num_observations, &format!("{name} observations"))? };
    let ids = unsafe { slice(k.covisible_ids, k.num_covisible, &format!("{name} covisible ids"))? };
    let weights = unsafe { slice(k.covisible_weights, k.num_covisible, &format!("{name} covisible weights"))? };
    let kf = Keyframe {
        id: k.id,
        timestamp: k.timestamp,
        intrinsics: Intrinsics { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy, width: k.width, height: k.height },
        pose: Pose::from_row_major(&k.t_wc).map_err(|e| Fail::from(e).with_prefix(&name))?,
        gray: GrayImage { width: k.width, height: k.height, data: gray.to_vec() },
        observations: obs
            .iter()
            .map(|o| Observation { u: o.u, v: o.v, depth_z: o.depth_z, reprojection_error_px: o.reprojection_error_px, landmark_id: o.landmark_id })
            .collect(),
        covisibility: ids.iter().copied().zip(weights.iter().copied()).collect(),
    };
    kf.validate()?;
    Ok(kf)
}

impl Fail {
    fn with_prefix(self, prefix: &str) -> Fail {
        Fail(self.0, format!("{prefix}: {}", self.1))
    }
}

/// See `include/codemapping.h`.
#[no_mangle]
pub extern "C" fn cm_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// See `include/codemapping.h`.
///
/// # Safety
/// Pointers as the header describes them.
#[no_mangle]
pub unsafe extern "C" fn cm_mapper_create(weights_path: *const c_char, options: *const CmOptions, out: *mut *mut CmMapper) -> CmStatus {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        // SAFETY: checked non-NULL; the caller's options struct.
        let o = unsafe { options.as_ref() }.ok_or_else(|| null("options"))?;
        let weights = if weights_path.is_null() {
            embedded_weights()?
        } else {
            // SAFETY: a NUL-terminated string by contract.
            let path = unsafe { CStr::from_ptr(weights_path) }.to_str().map_err(|_| Fail(CmStatus::ErrInvalid, "invalid weights path: not UTF-8".into()))?;
            Weights::load(&PathBuf::from(path))?
        };
        let volume = if o.max_blocks > 0 {
            if !(o.truncation_voxels >= 1.0) {
                return Err(Fail(CmStatus::ErrInvalid, format!("invalid truncation: {} voxels (>= 1)", o.truncation_voxels)));
            }
            VolumeConfig::Blocks(BlockConfig { voxel_size: o.voxel_size, truncation: o.truncation_voxels * o.voxel_size, max_blocks: o.max_blocks })
        } else {
            VolumeConfig::Dense(TsdfConfig::covering(o.volume_min, o.volume_max, o.voxel_size, o.truncation_voxels)?)
        };
        let mut mo = MapperOptions::new(volume);
        if o.queue_capacity > 0 {
            mo.queue_capacity = o.queue_capacity as usize;
        }
        if o.retained_keyframes > 0 {
            mo.retained_keyframes = o.retained_keyframes as usize;
        }
        mo.refinement = match o.refinement {
            0 => Refinement::Auto,
            1 => Refinement::Always,
            2 => Refinement::Never,
            r => return Err(Fail(CmStatus::ErrInvalid, format!("invalid refinement: {r} (0 auto, 1 always, 2 never)"))),
        };
        mo.flip_average = match o.flip_average {
            0 | 1 => true,
            2 => false,
            f => return Err(Fail(CmStatus::ErrInvalid, format!("invalid flip_average: {f} (0 default, 1 on, 2 off)"))),
        };
        let mapper = Mapper::new(weights, mo)?;
        let h = Box::new(CmMapper { mapper: Some(mapper), pending_mesh: None });
        // SAFETY: checked non-NULL.
        unsafe { *out = Box::into_raw(h) };
        Ok(())
    })
}

/// See `include/codemapping.h`.
///
/// # Safety
/// Pointers as the header describes them.
#[no_mangle]
pub unsafe extern "C" fn cm_submit_window(
    m: *mut CmMapper,
    new_keyframes: *const CmKeyframe,
    num_new: usize,
    window_ids: *const u64,
    window_len: usize,
    coalesced: *mut u32,
) -> CmStatus {
    guard(|| {
        let h = unsafe { handle(m)? };
        let kfs = unsafe { slice(new_keyframes, num_new, "new_keyframes")? };
        let new_keyframes = kfs.iter().map(|k| unsafe { keyframe(k) }).collect::<Result<Vec<_>, Fail>>()?;
        let window = unsafe { slice(window_ids, window_len, "window_ids")? }.to_vec();
        let n = mapper(h)?.submit(WindowSubmission { new_keyframes, window })?;
        if !coalesced.is_null() {
            // SAFETY: checked non-NULL.
            unsafe { *coalesced = n as u32 };
        }
        Ok(())
    })
}

/// See `include/codemapping.h`.
///
/// # Safety
/// `m` from cm_mapper_create.
#[no_mangle]
pub unsafe extern "C" fn cm_flush(m: *mut CmMapper) -> CmStatus {
    guard(|| {
        mapper(unsafe { handle(m)? })?.flush();
        Ok(())
    })
}

/// See `include/codemapping.h`.
///
/// # Safety
/// Pointers as the header describes them.
#[no_mangle]
pub unsafe extern "C" fn cm_get_depth(
    m: *mut CmMapper,
    id: u64,
    depth: *mut f32,
    uncertainty: *mut f32,
    capacity: usize,
    width: *mut u32,
    height: *mut u32,
    revision: *mut u32,
) -> CmStatus {
    guard(|| {
        if width.is_null() || height.is_null() || revision.is_null() {
            return Err(null("width, height or revision"));
        }
        if depth.is_null() {
            return Err(null("depth"));
        }
        let h = unsafe { handle(m)? };
        let d = mapper(h)?
            .depth(id)
            .ok_or_else(|| Fail(CmStatus::ErrNotFound, format!("keyframe {id} has no depth: not predicted yet, or frozen (retained_keyframes)")))?;
        // SAFETY: checked non-NULL.
        unsafe {
            *width = d.intrinsics.width;
            *height = d.intrinsics.height;
            *revision = d.revision;
        }
        if capacity < d.depth.len() {
            return Err(Fail(CmStatus::ErrBufferTooSmall, format!("depth buffer holds {capacity} values, {} needed", d.depth.len())));
        }
        // SAFETY: the caller gave `capacity` >= len writable values.
        unsafe {
            std::ptr::copy_nonoverlapping(d.depth.as_ptr(), depth, d.depth.len());
            if !uncertainty.is_null() {
                std::ptr::copy_nonoverlapping(d.uncertainty.as_ptr(), uncertainty, d.uncertainty.len());
            }
        }
        Ok(())
    })
}

/// See `include/codemapping.h`.
///
/// # Safety
/// Pointers as the header describes them.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn cm_extract_mesh(
    m: *mut CmMapper,
    positions: *mut f32,
    normals: *mut f32,
    vertex_capacity: usize,
    triangles: *mut u32,
    triangle_capacity: usize,
    num_vertices: *mut usize,
    num_triangles: *mut usize,
) -> CmStatus {
    guard(|| {
        if num_vertices.is_null() || num_triangles.is_null() {
            return Err(null("num_vertices or num_triangles"));
        }
        let h = unsafe { handle(m)? };
        let mesh = match h.pending_mesh.take() {
            Some(mesh) => mesh,
            None => mapper(h)?.extract_mesh()?,
        };
        let (nv, nt) = (mesh.positions.len(), mesh.triangles.len());
        // SAFETY: checked non-NULL.
        unsafe {
            *num_vertices = nv;
            *num_triangles = nt;
        }
        if vertex_capacity < nv || triangle_capacity < nt {
            h.pending_mesh = Some(mesh);
            return Err(Fail(
                CmStatus::ErrBufferTooSmall,
                format!("mesh has {nv} vertices and {nt} triangles; buffers hold {vertex_capacity} and {triangle_capacity}"),
            ));
        }
        if (nv > 0 && (positions.is_null() || normals.is_null())) || (nt > 0 && triangles.is_null()) {
            return Err(null("positions, normals or triangles"));
        }
        // SAFETY: capacities checked; [f32; 3] and [u32; 3] are contiguous.
        unsafe {
            std::ptr::copy_nonoverlapping(mesh.positions.as_ptr() as *const f32, positions, 3 * nv);
            std::ptr::copy_nonoverlapping(mesh.normals.as_ptr() as *const f32, normals, 3 * nv);
            std::ptr::copy_nonoverlapping(mesh.triangles.as_ptr() as *const u32, triangles, 3 * nt);
        }
        Ok(())
    })
}

/// See `include/codemapping.h`.
///
/// # Safety
/// Pointers as the header describes them.
#[no_mangle]
pub unsafe extern "C" fn cm_write_mesh_ply(m: *mut CmMapper, path: *const c_char, num_vertices: *mut usize, num_triangles: *mut usize) -> CmStatus {
    guard(|| {
        if path.is_null() {
            return Err(null("path"));
        }
        // SAFETY: a NUL-terminated string by contract.
        let path = unsafe { CStr::from_ptr(path) }.to_str().map_err(|_| Fail(CmStatus::ErrInvalid, "invalid path: not UTF-8".into()))?;
        let h = unsafe { handle(m)? };
        let mesh = mapper(h)?.extract_mesh()?;
        write_ply(&mesh, &PathBuf::from(path))?;
        // SAFETY: checked non-NULL before each write.
        unsafe {
            if !num_vertices.is_null() {
                *num_vertices = mesh.positions.len();
            }
            if !num_triangles.is_null() {
                *num_triangles = mesh.triangles.len();
            }
        }
        Ok(())
    })
}

/// See `include/codemapping.h`.
///
/// # Safety
/// `m` from cm_mapper_create, not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn cm_mapper_destroy(m: *mut CmMapper) {
    if m.is_null() {
        return;
    }
    let _ = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: created by Box::into_raw in cm_mapper_create.
        let mut h = unsafe { Box::from_raw(m) };
        if let Some(mapper) = h.mapper.take() {
            let _ = mapper.finish();
        }
    }));
}
