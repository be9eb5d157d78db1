//! The pipeline cache: every pipeline of the kernel table, compiled once.
//!
//! A pipeline is identified by [`PipelineKey`] = (kernel, weight type, shape class). The keys
//! come from the table ([`crate::kernels::KERNELS`]): one per weight type a kernel decodes, both
//! shape classes where it has `ALIGNED`, the SUBGROUP kernels only where the adapter has the
//! feature. Every pipeline is compiled by [`PipelineCache::build`] when the context is created,
//! inside a validation error scope, so a shader error surfaces at open as
//! [`GpuError::Shader`], never on the first step. Kernels whose composed source is the same
//! share one shader module.

use std::collections::HashMap;
use std::sync::Arc;

use ftact_quant::WType;

use crate::block_on::block_on;
use crate::error::GpuError;
use crate::kernels::{Access, Kernel, KERNELS};

/// Cache key: the kernel, the weight type it decodes (None for kernels without weights) and
/// the shape class (`aligned`: k % 4 == 0, W read as 4-element groups — the `ALIGNED`
/// pipeline-overridable constant; false for kernels without it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) struct PipelineKey {
    pub(crate) kernel: Kernel,
    pub(crate) wtype: Option<WType>,
    pub(crate) aligned: bool,
}

impl PipelineKey {
    /// `kernel` without weights or shape class.
    pub(crate) fn plain(kernel: Kernel) -> PipelineKey {
        PipelineKey { kernel, wtype: None, aligned: false }
    }

    /// "entry/TYPE/class": the pipeline's label.
    fn label(&self) -> String {
        format!("{}/{}/{}", self.kernel.info().entry, self.wtype.map_or("-", |t| t.name()), if self.aligned { "aligned" } else { "any" })
    }
}

/// Every pipeline this adapter gets.
pub(crate) fn all_keys(subgroup: bool) -> Vec<PipelineKey> {
    let mut keys = Vec::new();
    for e in KERNELS.iter().filter(|e| subgroup || !e.subgroup) {
        let wtypes: Vec<Option<WType>> = if e.wtypes.is_empty() { vec![None] } else { e.wtypes.iter().copied().map(Some).collect() };
        for wtype in wtypes {
            for aligned in if e.aligned { &[false, true][..] } else { &[false][..] } {
                keys.push(PipelineKey { kernel: e.kernel, wtype, aligned: *aligned });
            }
        }
    }
    keys
}

pub(crate) struct CachedPipeline {
    pub(crate) pipeline: wgpu::ComputePipeline,
    pub(crate) layout: wgpu::BindGroupLayout,
}

/// All compute pipelines, created once.
pub(crate) struct PipelineCache {
    map: HashMap<PipelineKey, CachedPipeline>,
}

impl PipelineCache {
    pub(crate) fn build(device: &wgpu::Device, subgroup: bool) -> Result<PipelineCache, GpuError> {
        let mut modules: HashMap<String, wgpu::ShaderModule> = HashMap::new();
        let mut map = HashMap::new();
        for key in all_keys(subgroup) {
            let info = key.kernel.info();
            let name = key.label();
            let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
            let source = info.source(key.wtype);
            let module = modules
                .entry(source)
                .or_insert_with_key(|src| {
                    device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(&name), source: wgpu::ShaderSource::Wgsl(src.clone().into()) })
                })
                .clone();
            let entries: Vec<wgpu::BindGroupLayoutEntry> = info
                .binds
                .iter()
                .map(|b| wgpu::BindGroupLayoutEntry {
                    binding: b.slot,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: match b.access {
                            Access::Uniform => wgpu::BufferBindingType::Uniform,
                            Access::Read => wgpu::BufferBindingType::Storage { read_only: true },
                            Access::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
                        },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                })
                .collect();
            let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(&name), entries: &entries });
            let pl =
                device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor { label: Some(&name), bind_group_layouts: &[Some(&layout)], immediate_size: 0 });
            let constants: &[(&str, f64)] = match (info.aligned, key.aligned) {
                (false, _) => &[],
                (true, true) => &[("ALIGNED", 1.0)],
                (true, false) => &[("ALIGNED", 0.0)],
            };
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&name),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(info.entry),
                compilation_options: wgpu::PipelineCompilationOptions { constants, zero_initialize_workgroup_memory: false },
                cache: None,
            });
            if let Some(e) = block_on(scope.pop()) {
                return Err(GpuError::Shader { pipeline: name, source: Arc::new(e) });
            }
            map.insert(key, CachedPipeline { pipeline, layout });
        }
        Ok(PipelineCache { map })
    }

    pub(crate) fn get(&self, key: &PipelineKey) -> Result<&CachedPipeline, GpuError> {
        self.map.get(key).ok_or_else(|| {
            let info = key.kernel.info();
            let needs = if info.subgroup {
                "the adapter feature SUBGROUP"
            } else if key.wtype.is_some_and(|t| !info.wtypes.contains(&t)) {
                "a weight type this kernel decodes"
            } else {
                "a pipeline of this weight type / shape class"
            };
            GpuError::Unsupported { what: format!("pipeline {}", key.label()), needs }
        })
    }

    pub(crate) fn len(&self) -> usize {
        self.map.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_cover_the_table() {
        let (without, with) = (all_keys(false), all_keys(true));
        // 3 matrix kernels × 4 types × 2 classes, 3 vector kernels × 3 types, 18 plain kernels
        assert_eq!(with.len(), 24 + 9 + 18);
        assert_eq!(without.len(), with.len() - 8);
        for e in &KERNELS {
            assert!(with.iter().any(|k| k.kernel == e.kernel), "{:?} has no pipeline", e.kernel);
        }
        let mut dedup = with.clone();
        dedup.sort_by_key(|k| k.label());
        dedup.dedup();
        assert_eq!(dedup.len(), with.len());
    }
}
