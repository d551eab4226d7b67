//! Loading a `.safetensors` weights file: its metadata (architecture, constants) and its tensors as
//! f32 on the host. Every failure names the file or tensor and what is wrong.

use std::collections::HashMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use crate::keyframe::fill::InputFill;
use crate::{Error, Result};

use super::graph::{Architecture, Op};

/// The only metadata format version this runtime reads.
pub const FORMAT_VERSION: &str = "1";

/// A host-side tensor read from the file.
#[derive(Clone, Debug)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    /// The dtype stored in the file (the runtime computes in f32 either way).
    pub stored_dtype: Dtype,
}

/// A parsed weights file.
#[derive(Clone, Debug)]
pub struct Weights {
    pub arch: Architecture,
    /// Proximity constant `a` (metres).
    pub avg_depth: f32,
    /// Constant `a_r` of the reprojection-error channel `a_r / (r + a_r)` (pixels).
    pub reproj_avg_px: f32,
    /// The fill of the interpolation input channel the network runs with (metadata `input_fill`:
    /// `linear`, the reading when absent, or `edge_aware`): its training shards' fill, or one chosen
    /// by evaluation (`weights_tools/set_input_fill.py`).
    pub input_fill: InputFill,
    pub code_size: u32,
    pub input_width: u32,
    pub input_height: u32,
    pub tensors: HashMap<String, HostTensor>,
    pub metadata: HashMap<String, String>,
}

impl Weights {
    pub fn load(path: &Path) -> Result<Weights> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Weights::from_bytes(&bytes, &path.display().to_string())
    }

    /// Parses a weights file held in memory; `name` is used in error messages.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Weights> {
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| Error::weights(name, format!("not a valid safetensors file (truncated or corrupt?): {e}")))?;
        let metadata = header.metadata().clone().unwrap_or_default();
        let st = SafeTensors::deserialize(bytes).map_err(|e| Error::weights(name, format!("not a valid safetensors file (truncated or corrupt?): {e}")))?;

        let meta = |key: &str| -> Result<&String> { metadata.get(key).ok_or_else(|| Error::weights(name, format!("metadata key '{key}' is missing"))) };
        let version = meta("codemapping.version")?;
        if version != FORMAT_VERSION {
            return Err(Error::weights(name, format!("codemapping.version is '{version}', this runtime reads '{FORMAT_VERSION}'")));
        }
        let number = |key: &str| -> Result<f64> {
            let s = meta(key)?;
            s.trim().parse::<f64>().map_err(|_| Error::weights(name, format!("metadata '{key}' = '{s}' is not a number")))
        };
        let avg_depth = number("avg_depth")? as f32;
        if !(avg_depth.is_finite() && avg_depth > 0.0) {
            return Err(Error::weights(name, format!("avg_depth = {avg_depth} must be finite and > 0")));
        }
        let reproj_avg_px = match metadata.get("reproj_avg_px") {
            Some(_) => number("reproj_avg_px")? as f32,
            None => 1.0,
        };
        let input_fill = match metadata.get("input_fill") {
            None => InputFill::Linear,
            Some(v) => {
                InputFill::parse(v.trim()).ok_or_else(|| Error::weights(name, format!("metadata 'input_fill' = '{v}' is not 'linear' or 'edge_aware'")))?
            }
        };
        let code_size = number("code_size")? as u32;
        let input_width = number("input_width")? as u32;
        let input_height = number("input_height")? as u32;
        let arch = Architecture::parse(meta("codemapping.arch")?).map_err(|e| match e {
            Error::Weights { what, problem } => Error::weights(format!("{name}: {what}"), problem),
            other => other,
        })?;
        if arch.code_size != code_size || arch.input_width != input_width || arch.input_height != input_height {
            return Err(Error::weights(
                name,
                format!(
                    "metadata says code {code_size}, input {input_width}x{input_height}, but the architecture says code {}, input {}x{}",
                    arch.code_size, arch.input_width, arch.input_height
                ),
            ));
        }

        let mut tensors = HashMap::new();
        for (tname, view) in st.tensors() {
            if tname.starts_with("fixture.") {
                // Test fixtures ride along in the same file; the runtime does not need them.
                continue;
            }
            tensors.insert(tname.clone(), to_host(name, &tname, &view)?);
        }
        let weights = Weights { arch, avg_depth, reproj_avg_px, input_fill, code_size, input_width, input_height, tensors, metadata };
        weights.check_tensors().map_err(|e| match e {
            Error::Weights { what, problem } => Error::weights(format!("{name}: {what}"), problem),
            other => other,
        })?;
        Ok(weights)
    }

    /// Every tensor the architecture names is present with the shape its node needs.
    fn check_tensors(&self) -> Result<()> {
        for node in &self.arch.nodes {
            let input = || self.arch.shape_of(node.inputs[0]);
            match &node.op {
                Op::Conv2d { out_channels, kernel, weight, bias, .. } => {
                    let (co, ci, k) = (*out_channels as usize, input().c as usize, *kernel as usize);
                    self.tensor(weight, &[co, ci, k, k])?;
                    if let Some(b) = bias {
                        self.tensor(b, &[co])?;
                    }
                }
                Op::Linear { out_features, weight, bias } => {
                    self.tensor(weight, &[*out_features as usize, input().numel()])?;
                    if let Some(b) = bias {
                        self.tensor(b, &[*out_features as usize])?;
                    }
                }
                Op::Constant { weight } => {
                    let s = node.shape;
                    self.tensor(weight, &[s.c as usize, s.h as usize, s.w as usize])?;
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// A tensor by name, checked against the expected shape.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<&HostTensor> {
        let t = self.tensors.get(name).ok_or_else(|| Error::weights(name, "tensor is missing from the weights file"))?;
        if t.shape != shape {
            return Err(Error::weights(name, format!("shape {:?}, the architecture needs {:?}", t.shape, shape)));
        }
        Ok(t)
    }
}

/// Reads any tensor of a safetensors file (fixtures included) as f32.
pub fn read_tensor_f32(st: &SafeTensors, file: &str, name: &str) -> Result<HostTensor> {
    let view = st.tensor(name).map_err(|e| Error::weights(format!("{file}: {name}"), e.to_string()))?;
    to_host(file, name, &view)
}

fn to_host(file: &str, name: &str, view: &safetensors::tensor::TensorView) -> Result<HostTensor> {
    let bytes = view.data();
    let data: Vec<f32> = match view.dtype() {
        Dtype::F32 => bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        Dtype::F16 => bytes.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        Dtype::BF16 => bytes.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        other => {
            return Err(Error::weights(format!("{file}: {name}"), format!("dtype {other:?} is not supported (F32, F16, BF16)")));
        }
    };
    if let Some(bad) = data.iter().position(|v| !v.is_finite()) {
        return Err(Error::weights(format!("{file}: {name}"), format!("value {} at index {bad} is not finite", data[bad])));
    }
    Ok(HostTensor { shape: view.shape().to_vec(), data, stored_dtype: view.dtype() })
}
