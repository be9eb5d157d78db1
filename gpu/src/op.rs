//! One planned dispatch ([`Op`]): its pipeline, bind group and uniform parameter block, created
//! once by a `GpuContext::*_op` constructor (`ops.rs`) and recorded by `GpuContext::run*`
//! (`context.rs`) without creating anything.

use crate::error::GpuError;
use crate::kernels::Kernel;

/// The parameter-block field an op lets [`Op::set_start`] change per step: its byte offset in
/// the op's parameter struct (`std::mem::offset_of!`, a u32 field) and the largest value
/// allowed.
#[derive(Clone, Copy, Debug)]
pub(crate) struct StartSlot {
    pub(crate) offset: usize,
    pub(crate) max_start: usize,
}

/// One planned dispatch. Created only by `GpuContext::*_op` (setup); recorded by
/// [`crate::GpuContext::run`] without creating anything.
#[derive(Debug)]
pub struct Op {
    pub(crate) kernel: Kernel,
    pub(crate) pipeline: wgpu::ComputePipeline,
    pub(crate) bind_group: wgpu::BindGroup,
    pub(crate) params: wgpu::Buffer,
    pub(crate) queue: wgpu::Queue,
    pub(crate) groups: [u32; 3],
    pub(crate) start: Option<StartSlot>,
    /// Id of the context that planned it.
    pub(crate) ctx: u64,
}

impl Op {
    /// Sets the sequence position of the first query row (attention over the KV cache), of
    /// the first appended row (KV append) or extracted position (plan-KV extraction), or the
    /// source (`copy_op`) / destination (`copy_to_op`) offset of a copy, for the next run — the
    /// one parameter that changes from step to step. Checked against the cache capacity (the
    /// buffer's length for a copy).
    pub fn set_start(&self, start: usize) -> Result<(), GpuError> {
        let slot = self.start.ok_or_else(|| {
            GpuError::shape(
                "set_start",
                format!("op {}", self.kernel.info().entry),
                "an attention, KV-append, KV-extract or copy op",
                "an op without a start position",
            )
        })?;
        if start > slot.max_start {
            return Err(GpuError::shape("set_start", format!("{} start", self.kernel.info().entry), format!("<= {}", slot.max_start), start));
        }
        // max_start was checked to fit a u32 when the op was planned
        self.queue.write_buffer(&self.params, slot.offset as u64, &(start as u32).to_le_bytes());
        Ok(())
    }

    pub(crate) fn record(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.groups[0], self.groups[1], self.groups[2]);
    }
}
