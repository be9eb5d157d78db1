//! The GPU backend's one error type (as `ModelError` is the model crate's): each variant names what was
//! being done and carries what was expected and what was found.

use std::fmt;

/// Every failure of the GPU backend. Variants carry what was expected and what was found.
#[derive(Debug, Clone, PartialEq)]
pub enum GpuError {
    /// No GPU adapter (not even a software one such as llvmpipe) was found.
    NoAdapter { backends: String, detail: String },
    /// The adapter refused the device with the requested features / limits.
    RequestDevice { requested: String, detail: String },
    /// A WGSL module or compute pipeline failed validation at context creation.
    Shader { pipeline: String, message: String },
    /// A buffer or parameter does not match the op's shape.
    Shape { op: &'static str, what: String, expected: String, found: String },
    /// A buffer exceeds what the device allows.
    TooLarge { what: String, bytes: u64, limit: u64 },
    /// The op needs an adapter feature that is missing.
    Unsupported { what: String, needs: &'static str },
    /// An error reported by the device after setup (validation, out of memory, lost device).
    Device { during: &'static str, message: String },
    /// Mapping a readback buffer failed.
    Map { message: String },
}

impl GpuError {
    /// [`GpuError::Shape`]: op `op`'s `what` was expected to be `expected` and is `found`.
    pub(crate) fn shape(op: &'static str, what: impl Into<String>, expected: impl Into<String>, found: impl ToString) -> GpuError {
        GpuError::Shape { op, what: what.into(), expected: expected.into(), found: found.to_string() }
    }
}

impl fmt::Display for GpuError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GpuError::NoAdapter { backends, detail } => write!(
                f,
                "no GPU adapter found (backends tried: {backends}): {detail}. On Linux without a GPU install a \
                 software Vulkan driver: apt-get install -y mesa-vulkan-drivers libvulkan1"
            ),
            GpuError::RequestDevice { requested, detail } => write!(f, "GPU device request failed (requested {requested}): {detail}"),
            GpuError::Shader { pipeline, message } => write!(f, "GPU pipeline {pipeline} failed validation: {message}"),
            GpuError::Shape { op, what, expected, found } => write!(f, "GPU op {op}: {what}: expected {expected}, found {found}"),
            GpuError::TooLarge { what, bytes, limit } => {
                write!(f, "{what}: {bytes} bytes exceed the device limit of {limit} bytes")
            }
            GpuError::Unsupported { what, needs } => write!(f, "{what} needs the adapter feature {needs}, which this adapter lacks"),
            GpuError::Device { during, message } => write!(f, "GPU device error during {during}: {message}"),
            GpuError::Map { message } => write!(f, "GPU readback failed: {message}"),
        }
    }
}

impl std::error::Error for GpuError {}
