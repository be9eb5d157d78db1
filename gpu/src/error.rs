//! The GPU backend's one error type (as `ModelError` is the model crate's): each variant names what
//! was being done and carries what was expected and what was found; a variant that wraps a lower
//! error (wgpu's) keeps it as its [`std::error::Error::source`].
//!
//! `Display` includes the lower error's message as well (callers format errors with `{e}` into
//! their own messages, so it must not be lost there); a chain printer that also walks
//! `source()` shows it twice.

use std::error::Error;
use std::fmt;
use std::sync::Arc;

use ftact_quant::WType;

/// A lower-level error kept as a [`GpuError`]'s source (shared, so `GpuError` stays `Clone`).
pub type Source = Arc<dyn Error + Send + Sync + 'static>;

/// Every failure of the GPU backend.
#[derive(Debug, Clone)]
pub enum GpuError {
    /// No GPU adapter (not even a software one such as llvmpipe) was found on the backends
    /// tried. `driver_output`: what the GPU stack wrote to stderr meanwhile (captured).
    NoAdapter { backends: String, source: Source, driver_output: String },
    /// The adapter refused the device with the requested features / limits.
    RequestDevice { requested: String, source: Source, driver_output: String },
    /// A WGSL module or compute pipeline failed validation at context creation.
    Shader { pipeline: String, source: Source },
    /// A buffer or parameter does not match the op's shape.
    Shape { op: &'static str, what: String, expected: String, found: String },
    /// A weight of a type the GPU has no kernel for (`what`: the weight's label and use).
    WeightType { what: String, found: WType, supported: &'static [WType] },
    /// A buffer exceeds what the device allows: `bytes` found, at most `limit` expected.
    TooLarge { what: String, bytes: u64, limit: u64 },
    /// The op needs something the adapter or the pipeline cache lacks (`needs`: what was
    /// expected; `what`: the pipeline asked for).
    Unsupported { what: String, needs: &'static str },
    /// An error reported by the device after setup (validation, out of memory, lost device, a
    /// failed poll).
    Device { during: &'static str, source: Source },
    /// Reading back failed: a staging buffer expected mapped after the wait was `found` in
    /// another state (with wgpu's error where it gave one).
    Map { found: String, source: Option<Source> },
}

impl GpuError {
    /// [`GpuError::Shape`]: op `op`'s `what` was expected to be `expected` and is `found`.
    pub(crate) fn shape(op: &'static str, what: impl Into<String>, expected: impl Into<String>, found: impl ToString) -> GpuError {
        GpuError::Shape { op, what: what.into(), expected: expected.into(), found: found.to_string() }
    }
}

/// Appends the GPU stack's captured output (when there was any).
fn with_driver_output(f: &mut fmt::Formatter<'_>, captured: &str) -> fmt::Result {
    if captured.is_empty() {
        Ok(())
    } else {
        write!(f, " (the GPU stack wrote: {captured})")
    }
}

fn names(types: &[WType]) -> String {
    types.iter().map(|t| t.name()).collect::<Vec<_>>().join(", ")
}

impl fmt::Display for GpuError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GpuError::NoAdapter { backends, source, driver_output } => {
                write!(f, "no GPU adapter found (backends tried: {backends}): {source}")?;
                with_driver_output(f, driver_output)?;
                write!(f, ". On Linux without a GPU install a software Vulkan driver: apt-get install -y mesa-vulkan-drivers libvulkan1")
            }
            GpuError::RequestDevice { requested, source, driver_output } => {
                write!(f, "GPU device request failed (requested {requested}): {source}")?;
                with_driver_output(f, driver_output)
            }
            GpuError::Shader { pipeline, source } => write!(f, "GPU pipeline {pipeline} failed validation: {source}"),
            GpuError::Shape { op, what, expected, found } => write!(f, "GPU op {op}: {what}: expected {expected}, found {found}"),
            GpuError::WeightType { what, found, supported } => {
                write!(f, "GPU weight {what}: weight type {found} has no GPU kernel (supported: {})", names(supported))
            }
            GpuError::TooLarge { what, bytes, limit } => {
                write!(f, "{what}: {bytes} bytes exceed the device limit of {limit} bytes")
            }
            GpuError::Unsupported { what, needs } => write!(f, "{what} needs {needs}, which this adapter / cache lacks"),
            GpuError::Device { during, source } => write!(f, "GPU device error during {during}: {source}"),
            GpuError::Map { found, source } => {
                write!(f, "GPU readback failed: expected the staging buffer mapped after the wait, found {found}")?;
                match source {
                    Some(s) => write!(f, ": {s}"),
                    None => Ok(()),
                }
            }
        }
    }
}

impl Error for GpuError {
    fn source(&self) -> Option<&(dyn Error + 'static)> {
        match self {
            GpuError::NoAdapter { source, .. } | GpuError::RequestDevice { source, .. } | GpuError::Shader { source, .. } | GpuError::Device { source, .. } => {
                Some(source.as_ref())
            }
            GpuError::Map { source, .. } => source.as_ref().map(|s| s.as_ref() as &(dyn Error + 'static)),
            GpuError::Shape { .. } | GpuError::WeightType { .. } | GpuError::TooLarge { .. } | GpuError::Unsupported { .. } => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrapped_errors_are_the_source_and_in_the_message() {
        let e = GpuError::Device { during: "run", source: Arc::new(wgpu::BufferAsyncError) };
        assert!(e.source().is_some_and(|s| s.to_string() == wgpu::BufferAsyncError.to_string()));
        assert!(e.to_string().contains("during run: Error occurred when trying to async map a buffer"), "{e}");
        let m = GpuError::Map { found: "pending".into(), source: None };
        assert!(m.source().is_none());
        let w = GpuError::WeightType { what: "`weight 3` (matrix)".into(), found: WType::Q8_0, supported: &[WType::F32, WType::F16] };
        assert_eq!(w.to_string(), "GPU weight `weight 3` (matrix): weight type Q8_0 has no GPU kernel (supported: F32, F16)");
        assert!(w.source().is_none());
    }

    #[test]
    fn captured_output_goes_into_the_message() {
        let src: Source = Arc::new(wgpu::BufferAsyncError);
        let e = GpuError::NoAdapter { backends: "VULKAN".into(), source: src.clone(), driver_output: String::new() };
        assert!(!e.to_string().contains("GPU stack wrote"), "{e}");
        let e = GpuError::NoAdapter { backends: "VULKAN".into(), source: src, driver_output: "error: XDG_RUNTIME_DIR".into() };
        assert!(e.to_string().contains("buffer (the GPU stack wrote: error: XDG_RUNTIME_DIR). On Linux"), "{e}");
    }
}
