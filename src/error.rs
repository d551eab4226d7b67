//! One error type for the whole crate. Every variant names the input at fault and what is wrong,
//! so that a user (or a C caller, through its message) can fix the input without reading code.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No GPU adapter, device creation failed, or the device was lost.
    #[error("GPU: {0}")]
    Gpu(String),

    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },

    /// A weights file is malformed, truncated, or does not match the architecture it declares.
    #[error("weights {what}: {problem}")]
    Weights { what: String, problem: String },

    /// A caller-supplied value (image, depth, pose, observation, shape, option) is invalid.
    #[error("invalid {input}: {problem}")]
    Invalid { input: String, problem: String },

    /// A dataset folder or file is missing or malformed.
    #[error("dataset {path}: {problem}")]
    Dataset { path: PathBuf, problem: String },
}

impl Error {
    pub fn invalid(input: impl Into<String>, problem: impl Into<String>) -> Self {
        Error::Invalid { input: input.into(), problem: problem.into() }
    }
    pub fn weights(what: impl Into<String>, problem: impl Into<String>) -> Self {
        Error::Weights { what: what.into(), problem: problem.into() }
    }
    pub fn dataset(path: impl Into<PathBuf>, problem: impl Into<String>) -> Self {
        Error::Dataset { path: path.into(), problem: problem.into() }
    }
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
