//! The model crate's one error type. Every variant names what was being read (file, tensor,
//! field) and, where it applies, what was expected and what was found, so that a message alone
//! tells a robot integrator which file to fix.

use std::fmt;
use std::path::PathBuf;

#[derive(Debug, Clone, PartialEq)]
pub enum ModelError {
    /// A file could not be opened, mapped or read.
    Io { path: PathBuf, what: String },
    /// A safetensors file is malformed (header, offsets, dtypes).
    SafeTensors { path: PathBuf, what: String },
    /// A tensor the model needs is not in any weight file.
    MissingTensor { name: String },
    /// A tensor exists but has the wrong shape.
    Shape { name: String, expected: Vec<usize>, found: Vec<usize> },
    /// A tensor exists but its dtype is not usable where it is used.
    DType { name: String, expected: String, found: String },
    /// config.json or ftact.json: a field is missing, malformed, unknown or out of range.
    Config { file: &'static str, field: String, what: String },
    /// An input of a step (ids, image tokens, state) breaks a rule.
    Input { what: String },
    /// An output buffer is smaller than the result.
    BufferTooSmall { what: &'static str, need: usize, found: usize },
    /// The call needs something that has not happened yet (an instruction, a completed plan).
    NotReady { what: String },
    /// Another call of the same kind is running on this engine.
    Busy { what: &'static str },
    /// A result is not finite; nothing was written.
    Numeric { what: String },
    /// The model needs something this build does not do.
    Unsupported { what: String },
    /// The selected backend cannot run: no device, the model does not fit it, or it failed.
    Backend { what: String },
}

impl ModelError {
    /// A [`ModelError::Config`]: `file`'s `field` (empty: the file as a whole) is wrong because `what`.
    pub fn config(file: &'static str, field: impl Into<String>, what: impl Into<String>) -> Self {
        ModelError::Config { file, field: field.into(), what: what.into() }
    }
    /// A [`ModelError::Input`]: a caller's input is refused because `what`.
    pub fn input(what: impl Into<String>) -> Self {
        ModelError::Input { what: what.into() }
    }
    /// A [`ModelError::SafeTensors`]: the weight file `path` is refused because `what`.
    pub fn st(path: &std::path::Path, what: impl Into<String>) -> Self {
        ModelError::SafeTensors { path: path.to_path_buf(), what: what.into() }
    }
}

impl fmt::Display for ModelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ModelError::Io { path, what } => write!(f, "{}: {}", path.display(), what),
            ModelError::SafeTensors { path, what } => write!(f, "{}: malformed safetensors: {}", path.display(), what),
            ModelError::MissingTensor { name } => write!(f, "missing tensor `{name}`"),
            ModelError::Shape { name, expected, found } => {
                write!(f, "tensor `{name}`: expected shape {expected:?}, found {found:?}")
            }
            ModelError::DType { name, expected, found } => {
                write!(f, "tensor `{name}`: expected dtype {expected}, found {found}")
            }
            ModelError::Config { file, field, what } => write!(f, "{file}: `{field}`: {what}"),
            ModelError::Input { what } => write!(f, "invalid input: {what}"),
            ModelError::BufferTooSmall { what, need, found } => write!(f, "{what}: buffer holds {found} floats, needs {need}"),
            ModelError::NotReady { what } => write!(f, "not ready: {what}"),
            ModelError::Busy { what } => write!(f, "busy: {what}"),
            ModelError::Numeric { what } => write!(f, "non-finite result: {what}"),
            ModelError::Unsupported { what } => write!(f, "unsupported: {what}"),
            ModelError::Backend { what } => write!(f, "backend: {what}"),
        }
    }
}

impl std::error::Error for ModelError {}

pub type Result<T> = std::result::Result<T, ModelError>;
