//! Executors: what runs a model's graph (ftact_model::graph). Each one maps ops to kernels and
//! never names a tensor or an architecture: `cpu` (the SIMD kernels of ftact-kernels on a
//! thread pool, one arena sized when the graph is compiled) and, with the `wgpu` feature,
//! `wgpu` (the WGSL kernels of ftact-gpu, one submission per stage). The engine holds one for
//! the planner and one for the actor behind [`Executor`].

pub mod cpu;
#[cfg(feature = "wgpu")]
pub mod wgpu;

use ftact_model::graph::{BufId, HostIo, StageId};
use ftact_model::Result;

/// A compiled graph, ready to run its stages.
pub trait Executor: HostIo + Send {
    /// Runs stage `s` with the parameter values `params` (checked against their bounds before
    /// any op). Inputs written through [`HostIo`] since the last run are used; afterwards the
    /// buffers in `reads` (host_read) hold the stage's results for [`HostIo::f32`]. No
    /// allocation.
    fn run(&mut self, s: StageId, params: &[usize], reads: &[BufId]) -> Result<()>;
    /// What runs the graph (kernel variants, or the adapter).
    fn describe(&self) -> String;
    /// Host bytes the executor allocated for the graph (activations, caches, scratch).
    fn host_bytes(&self) -> usize;
}
