//! ftact's GPU backend, foundation layer: a wgpu device/context ([`GpuContext`]), buffers
//! ([`GpuBuffer`], [`GpuWeight`], [`Readback`]), a pipeline cache compiled when the context is
//! created, and hand-written WGSL kernels for every op family of the step (matmul / matvec over
//! f32, f16, bf16 and q8_0 weights, RMSNorm / var-norm, M-RoPE (also strided, in place on a fused
//! qkv), activations, softmax, causal, non-causal and block-diagonal (segment-table) attention,
//! KV-cache append, plan-KV extraction, the row gather of the ViT's window permutation and the
//! action sampler's update). Weight types are `ftact_quant`'s [`WType`] (re-exported here), the
//! one enum the CPU kernels and the model use; a type without a GPU kernel is refused at upload.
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
//!
//! # Modules, in dependency order (each uses only those above it)
//! - `error` ([`GpuError`]), `block_on`: leaves.
//! - `params`: the `#[repr(C)]` uniform parameter structs, one per WGSL `struct Params` layout.
//! - `kernels`: the kernel table — one `KernelInfo` per `Kernel` (shader file and section,
//!   entry point, bindings, weight types, shape class, parameter layout) — and module
//!   composition; the tests that hold WGSL and Rust in step.
//! - `pipelines`: the pipeline cache built from the table.
//! - `buffers` ([`GpuBuffer`], [`GpuWeight`], [`Readback`]) and `op` ([`Op`]: a planned
//!   dispatch, [`Op::set_start`]).
//! - `context` ([`GpuContext`]: device, uploads, writes, readbacks, submission).
//! - `ops`: the `GpuContext::*_op` constructors and the RoPE / segment / index tables.

mod block_on;
mod buffers;
mod context;
mod error;
mod kernels;
mod op;
mod ops;
mod params;
mod pipelines;

#[doc(hidden)]
pub mod testing;

pub use buffers::{GpuBuffer, GpuWeight, Readback};
pub use context::{AdapterReport, GpuContext};
pub use error::GpuError;
pub use ftact_quant::WType;
pub use op::Op;
pub use ops::{Act, AttentionFull, AttentionShape, IndexTable, MatmulKernel, RopeTable, SamplerStep, SegmentTable};
