//! The model crate's one error type. Every variant names what was being read (file, tensor,
//! field) and, where it applies, what was expected and what was found, so that a message alone
//! tells a robot integrator which file to fix.
//!
//! What the file-format layer refuses (a weight file that cannot be opened or mapped, a
//! malformed safetensors header, a missing tensor, a JSON file that is not JSON, ...) arrives
//! as [`ModelError::Store`], the [`StoreError`] itself: its message unchanged, its cause (the OS
//! error, the JSON parser's error) still reachable through [`std::error::Error::source`].

use std::fmt;
use std::path::PathBuf;

pub use ftact_store::StoreError;

#[derive(Debug, Clone, PartialEq)]
pub enum ModelError {
    /// The file-format layer refused a file or a tensor (`ftact-store`): I/O, safetensors
    /// layout, strict JSON, a tensor missing or of the wrong shape or dtype. `source()` is the
    /// [`StoreError`].
    Store(StoreError),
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
    /// The device layer failed (`what`: where, in the engine's words); `source()` is the device
    /// layer's own error (ftact-gpu's `GpuError`, with wgpu's error below it). Reported as a
    /// backend failure (FTACT_E_BACKEND).
    Device { what: String, source: Cause },
}

/// A lower layer's error, shared so that [`ModelError`] stays `Clone`; compared by message.
#[derive(Clone, Debug)]
pub struct Cause(pub std::sync::Arc<dyn std::error::Error + Send + Sync>);

impl PartialEq for Cause {
    fn eq(&self, o: &Self) -> bool {
        self.0.to_string() == o.0.to_string()
    }
}

impl ModelError {
    /// A [`ModelError::Device`]: `what` failed because of `e`.
    pub fn device(what: impl Into<String>, e: impl std::error::Error + Send + Sync + 'static) -> Self {
        ModelError::Device { what: what.into(), source: Cause(std::sync::Arc::new(e)) }
    }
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
            ModelError::Store(e) => e.fmt(f),
            ModelError::Device { what, source } => write!(f, "backend: {what}: {}", source.0),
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

impl std::error::Error for ModelError {
    /// The [`StoreError`] of [`ModelError::Store`]; the other variants are the model's own
    /// refusals and have no underlying cause.
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ModelError::Store(e) => Some(e),
            ModelError::Device { source, .. } => Some(&*source.0),
            ModelError::Io { .. }
            | ModelError::SafeTensors { .. }
            | ModelError::MissingTensor { .. }
            | ModelError::Shape { .. }
            | ModelError::DType { .. }
            | ModelError::Config { .. }
            | ModelError::Input { .. }
            | ModelError::BufferTooSmall { .. }
            | ModelError::NotReady { .. }
            | ModelError::Busy { .. }
            | ModelError::Numeric { .. }
            | ModelError::Unsupported { .. }
            | ModelError::Backend { .. } => None,
        }
    }
}

impl From<StoreError> for ModelError {
    fn from(e: StoreError) -> Self {
        ModelError::Store(e)
    }
}

pub type Result<T> = std::result::Result<T, ModelError>;

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error;

    #[test]
    fn store_errors_keep_their_message_and_their_cause() {
        let missing = std::env::temp_dir().join(format!("ftact-model-error-missing-{}", std::process::id()));
        let se = ftact_store::store::open_dir(&missing).err().unwrap();
        let me: ModelError = se.clone().into();
        assert_eq!(me.to_string(), se.to_string(), "the message is the store's, unchanged");
        assert_eq!(me, ModelError::Store(se.clone()));
        assert_eq!(me.clone(), me);
        let src = me.source().and_then(|s| s.downcast_ref::<StoreError>()).expect("source() is the StoreError");
        assert_eq!(*src, se);
        assert!(src.source().is_some_and(|s| s.is::<std::io::Error>()), "and its cause the OS error: {src:?}");
        let json: ModelError = ftact_store::json::parse_str("{\"a\": 1, \"a\": 2}").unwrap_err().into();
        assert!(json.to_string().contains("duplicate key `a`"), "{json}");
        assert!(json.source().and_then(|s| s.source()).is_some_and(|s| s.is::<serde_json::Error>()));
        assert!(ModelError::input("x").source().is_none());
    }

    #[test]
    fn device_errors_chain_the_device_layers_error() {
        let e = ModelError::device("wgpu executor", std::io::Error::other("device lost"));
        assert_eq!(e.to_string(), "backend: wgpu executor: device lost");
        assert!(e.source().is_some_and(|s| s.is::<std::io::Error>()), "{e:?}");
        assert_eq!(e.clone(), e);
        assert_ne!(e, ModelError::device("wgpu executor", std::io::Error::other("out of memory")));
    }
}
