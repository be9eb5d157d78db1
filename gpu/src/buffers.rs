//! Device buffers: f32 / i32 tensors ([`GpuBuffer`]), uploaded weights ([`GpuWeight`]) and
//! planned readbacks ([`Readback`]). Created only by [`crate::GpuContext`]; each carries the
//! id of the context that made it, so another context's is refused instead of aliased.

use std::sync::atomic::AtomicU8;
use std::sync::Arc;

use ftact_quant::WType;

/// An f32 (or i32) device buffer of `len` 4-byte elements: activations, KV caches, positions.
#[derive(Clone, Debug)]
pub struct GpuBuffer {
    pub(crate) buf: wgpu::Buffer,
    pub(crate) len: usize,
    /// [`crate::GpuContext`] id of the context that created it.
    pub(crate) ctx: u64,
}

impl GpuBuffer {
    /// Length in 4-byte elements.
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// A weight matrix [rows, cols] (or vector: rows = 1) uploaded once, in its storage type
/// (the raw little-endian bytes of the model file).
#[derive(Clone, Debug)]
pub struct GpuWeight {
    pub(crate) buf: wgpu::Buffer,
    pub wtype: WType,
    pub rows: usize,
    pub cols: usize,
    /// [`crate::GpuContext`] id of the context that uploaded it.
    pub(crate) ctx: u64,
}

impl GpuWeight {
    /// Bytes of device memory the weight occupies.
    pub fn bytes(&self) -> u64 {
        self.buf.size()
    }
}

/// A staging buffer planned at setup for reading one device buffer back.
#[derive(Debug)]
pub struct Readback {
    pub(crate) src: wgpu::Buffer,
    pub(crate) staging: wgpu::Buffer,
    pub(crate) len: usize,
    /// [`Readback::PENDING`], [`Readback::MAPPED`] or [`Readback::FAILED`]; written by the map
    /// callback.
    pub(crate) state: Arc<AtomicU8>,
    /// [`crate::GpuContext`] id of the context that planned it.
    pub(crate) ctx: u64,
}

impl Readback {
    pub(crate) const PENDING: u8 = 0;
    pub(crate) const MAPPED: u8 = 1;
    pub(crate) const FAILED: u8 = 2;

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}
