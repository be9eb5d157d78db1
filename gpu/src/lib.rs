//! ftact's GPU backend, foundation layer: a wgpu device/context ([`GpuContext`]), buffers
//! ([`GpuBuffer`], [`GpuWeight`], [`Readback`]), a pipeline cache compiled when the context is
//! created, and hand-written WGSL kernels for every op family of the step (matmul / matvec over
//! f32, f16, bf16 and q8_0 weights, RMSNorm / var-norm, M-RoPE (also strided, in place on a fused
//! qkv), activations, softmax, causal, non-causal and block-diagonal (segment-table) attention,
//! KV-cache append, plan-KV extraction and the row gather of the ViT's window permutation).
//!
//! # Plan once, run many
//! Everything a step needs is created at setup: buffers ([`GpuContext::tensor`],
//! [`GpuContext::upload_weight`]), ops (`GpuContext::*_op`, each owning its pipeline handle,
//! bind group and uniform parameter block, shapes checked against the buffers' sizes there) and
//! readback staging buffers ([`GpuContext::readback`]). A step then only calls
//! [`GpuContext::write`] for its inputs, [`Op::set_start`] for the sequence position, and
//! [`GpuContext::run`] / [`GpuContext::run_and_read`] with a slice of planned ops: one command
//! encoder, one compute pass, one submit. `run` takes `&Op`s and has no path to create a
//! buffer, bind group or pipeline — the only constructors are the setup functions — so the type
//! system guarantees a step creates none (wgpu itself still allocates its command buffer).
//!
//! Dimension order is the CPU kernels' (kernels/README.md): row-major, last dim contiguous,
//! linear weights `[n, k]`, `y = x · Wᵀ`, KV cache `[kv_heads, cap, head_dim]`.

mod block_on;
mod context;
mod error;
mod ops;
mod pipelines;

pub use context::{AdapterReport, GpuBuffer, GpuContext, GpuWeight, Readback};
pub use error::GpuError;
pub use ops::{Act, AttentionFull, AttentionShape, IndexTable, MatmulKernel, Op, RopeTable, SamplerStep, SegmentTable};
pub use pipelines::{Kernel, PipelineKey};

/// Storage format of weights on the GPU: the raw little-endian bytes of the model file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum WFormat {
    F32,
    F16,
    BF16,
    /// Per row, ceil(k / 32) blocks of 32 input weights: { f16 scale, 32 × i8 } = 34 bytes,
    /// the last block zero-padded (`ftact_quant::Q8_0Format`); value = scale · q.
    Q8_0,
}

impl WFormat {
    pub const ALL: [WFormat; 4] = [WFormat::F32, WFormat::F16, WFormat::BF16, WFormat::Q8_0];

    /// Name as in the model files / `ftact_quant::WType::name()` ("F32", "F16", "BF16", "Q8_0").
    pub fn name(self) -> &'static str {
        match self {
            WFormat::F32 => "F32",
            WFormat::F16 => "F16",
            WFormat::BF16 => "BF16",
            WFormat::Q8_0 => "Q8_0",
        }
    }

    /// Inverse of [`WFormat::name`] (case-insensitive), so the engine maps its weight type by
    /// name without this crate depending on the CPU crates.
    pub fn from_name(s: &str) -> Option<WFormat> {
        WFormat::ALL.into_iter().find(|f| f.name().eq_ignore_ascii_case(s))
    }

    /// Bytes of a row-major [rows, cols] matrix (None on overflow).
    pub fn matrix_bytes(self, rows: usize, cols: usize) -> Option<usize> {
        match self {
            WFormat::F32 => rows.checked_mul(cols)?.checked_mul(4),
            WFormat::F16 | WFormat::BF16 => rows.checked_mul(cols)?.checked_mul(2),
            WFormat::Q8_0 => rows.checked_mul(cols.div_ceil(32))?.checked_mul(34),
        }
    }
}

impl std::fmt::Display for WFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
