//! PLACEHOLDER while the wgpu executor is written on branch wgpu-exec.
use ftact_model::graph::Graph;
use ftact_model::{ModelError, Result};

pub struct WgpuExec;

impl WgpuExec {
    pub fn new(_g: Graph<'_>) -> Result<Box<dyn super::Executor>> {
        Err(ModelError::Backend { what: "wgpu executor: not yet".into() })
    }
}
