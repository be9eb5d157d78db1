//! ftact's file-format layer, under the model: how a model directory's files are read and
//! written, knowing nothing of the model that uses them.
//!
//! - [`files`]: regular-file-only, never-blocking, size-bounded reads; outputs through an
//!   exclusive temporary renamed over the destination ([`files::PartialFile`],
//!   [`files::PartialDir`], [`files::write_atomic`]);
//! - [`json`]: strict JSON (RFC 8259 as serde_json parses it, duplicate keys refused);
//! - [`store`]: memory-mapped safetensors files (one, or the shards of an index) with zero-copy
//!   tensor views, the q8_0 check, `mlock`, and [`store::Store::name_of`] (a view's bytes back
//!   to its tensor's name);
//! - [`st_write`] (cargo feature `writer`, off by default): the streaming safetensors writer of
//!   the tools that write model directories (ftact-offline); libftact does not link it;
//! - [`error`]: [`StoreError`], the one error type of all of them.
//!
//! The model crate re-exports `files`, `json` and `store` under its own name
//! (`ftact_model::store`, …) and wraps a [`StoreError`] as `ModelError::Store`.

pub mod error;
pub mod files;
pub mod json;
#[cfg(feature = "writer")]
pub mod st_write;
pub mod store;

pub use error::{Result, StoreError};
