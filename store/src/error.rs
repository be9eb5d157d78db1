//! The store's one error type. Every variant names the file or the tensor it is about and, where
//! it applies, what was expected and what was found; an error caused by the OS (a failed open,
//! map, read or write) or by the JSON parser keeps that error as its [`source`](Error::source).
//!
//! `StoreError` is `Clone + PartialEq` (the model's error wraps it and is both): a cause is held
//! in an [`Arc`] and two causes compare equal when they say the same (for an I/O error: the same
//! kind and message; for a JSON error: the same category, position and message).

use std::error::Error;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A cause shared between clones of an error.
#[derive(Debug)]
pub struct Shared<E>(pub Arc<E>);

impl<E> Clone for Shared<E> {
    fn clone(&self) -> Self {
        Shared(Arc::clone(&self.0))
    }
}

impl<E> std::ops::Deref for Shared<E> {
    type Target = E;
    fn deref(&self) -> &E {
        &self.0
    }
}

impl<E: fmt::Display> fmt::Display for Shared<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

impl PartialEq for Shared<std::io::Error> {
    fn eq(&self, o: &Self) -> bool {
        self.0.kind() == o.0.kind() && self.0.to_string() == o.0.to_string()
    }
}

impl PartialEq for Shared<serde_json::Error> {
    fn eq(&self, o: &Self) -> bool {
        (self.0.classify(), self.0.line(), self.0.column()) == (o.0.classify(), o.0.line(), o.0.column()) && self.0.to_string() == o.0.to_string()
    }
}

/// The OS error of a failed file operation.
pub type IoCause = Shared<std::io::Error>;
/// The JSON parser's error.
pub type JsonCause = Shared<serde_json::Error>;

#[derive(Debug, Clone, PartialEq)]
pub enum StoreError {
    /// The OS refused an operation on `path` (open, stat, map, read, write, rename, mlock, list).
    /// `what` is the message after the path: the OS error's text, with the operation where the
    /// message names it ("mlock failed: …").
    Io { path: PathBuf, what: String, source: IoCause },
    /// `path` is not a regular file (or a symlink to one), so it is not read: `found` says what
    /// it is ("a FIFO", "a directory", …).
    NotRegular { path: PathBuf, found: &'static str },
    /// `path` holds `size` bytes, more than the `limit` for a file of its role.
    TooLarge { path: PathBuf, size: u64, limit: u64 },
    /// `path` is refused for another reason than an OS error (not UTF-8, an output destination
    /// that is a link or a device, a model directory without weights, a writer misused).
    File { path: PathBuf, what: String },
    /// A safetensors file or a shard index is malformed (header, offsets, dtypes, q8_0 blocks).
    /// `source`: the JSON parser's error when the header or the index is not JSON.
    SafeTensors { path: PathBuf, what: String, source: Option<JsonCause> },
    /// Text refused by the strict JSON parser ([`crate::json`]); it knows no file, its caller
    /// names one.
    Json { source: JsonCause },
    /// A tensor asked for is not in any mapped file.
    MissingTensor { name: String },
    /// A tensor exists but has another shape than the one asked for.
    Shape { name: String, expected: Vec<usize>, found: Vec<usize> },
    /// A tensor exists but its dtype is not usable where it is asked for.
    DType { name: String, expected: String, found: String },
    /// Reading tensor `name` into memory needs `values` values, more than can be allocated.
    Alloc { name: String, values: usize },
    /// The safetensors writer was handed declarations it cannot write (a size that overflows,
    /// a name declared twice).
    Declaration { what: String },
}

impl StoreError {
    /// A [`StoreError::Io`] whose message is the OS error's own text.
    pub fn io(path: &Path, e: std::io::Error) -> Self {
        StoreError::Io { path: path.to_path_buf(), what: e.to_string(), source: Shared(Arc::new(e)) }
    }
    /// A [`StoreError::Io`] whose message is `what(&e)` (the operation and the OS error's text).
    pub fn io_with(path: &Path, e: std::io::Error, what: impl FnOnce(&std::io::Error) -> String) -> Self {
        StoreError::Io { path: path.to_path_buf(), what: what(&e), source: Shared(Arc::new(e)) }
    }
    /// A [`StoreError::File`]: `path` is refused because `what`.
    pub fn file(path: &Path, what: impl Into<String>) -> Self {
        StoreError::File { path: path.to_path_buf(), what: what.into() }
    }
    /// A [`StoreError::SafeTensors`] without a cause: the file `path` is refused because `what`.
    pub fn st(path: &Path, what: impl Into<String>) -> Self {
        StoreError::SafeTensors { path: path.to_path_buf(), what: what.into(), source: None }
    }
    /// The file or directory the error is about, if it names one.
    pub fn path(&self) -> Option<&Path> {
        match self {
            StoreError::Io { path, .. }
            | StoreError::NotRegular { path, .. }
            | StoreError::TooLarge { path, .. }
            | StoreError::File { path, .. }
            | StoreError::SafeTensors { path, .. } => Some(path),
            _ => None,
        }
    }
}

impl fmt::Display for StoreError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StoreError::Io { path, what, .. } | StoreError::File { path, what } => write!(f, "{}: {what}", path.display()),
            StoreError::NotRegular { path, found } => write!(f, "{}: is {found}; only regular files (or symlinks to them) are read", path.display()),
            StoreError::TooLarge { path, size, limit } => write!(f, "{}: is {size} bytes; the limit for this file is {limit} bytes", path.display()),
            StoreError::SafeTensors { path, what, .. } => write!(f, "{}: malformed safetensors: {what}", path.display()),
            StoreError::Json { source } => source.fmt(f),
            StoreError::MissingTensor { name } => write!(f, "missing tensor `{name}`"),
            StoreError::Shape { name, expected, found } => write!(f, "tensor `{name}`: expected shape {expected:?}, found {found:?}"),
            StoreError::DType { name, expected, found } => write!(f, "tensor `{name}`: expected dtype {expected}, found {found}"),
            StoreError::Alloc { name, values } => write!(f, "invalid input: tensor `{name}`: cannot allocate {values} values to read it"),
            StoreError::Declaration { what } => write!(f, "invalid input: {what}"),
        }
    }
}

impl Error for StoreError {
    fn source(&self) -> Option<&(dyn Error + 'static)> {
        match self {
            StoreError::Io { source, .. } => Some(&*source.0),
            StoreError::SafeTensors { source: Some(source), .. } | StoreError::Json { source } => Some(&*source.0),
            _ => None,
        }
    }
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn causes_are_chained_and_compared_by_what_they_say() {
        let e = StoreError::io(Path::new("/x"), std::io::Error::from(std::io::ErrorKind::NotFound));
        let src = e.source().expect("an io source");
        assert_eq!(src.downcast_ref::<std::io::Error>().map(|e| e.kind()), Some(std::io::ErrorKind::NotFound));
        assert_eq!(e.to_string(), format!("/x: {src}"));
        assert_eq!(e.clone(), e);
        assert_ne!(e, StoreError::io(Path::new("/x"), std::io::Error::from(std::io::ErrorKind::PermissionDenied)));
        let j = crate::json::parse_str("{").unwrap_err();
        assert!(j.source().is_some_and(|s| s.is::<serde_json::Error>()), "{j:?}");
        assert_eq!(j, crate::json::parse_str("{").unwrap_err());
        assert_ne!(j, crate::json::parse_str("[").unwrap_err());
        assert!(StoreError::MissingTensor { name: "a".into() }.source().is_none());
    }
}
