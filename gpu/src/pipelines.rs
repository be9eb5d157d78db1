//! WGSL sources, explicit bind-group layouts and the pipeline cache.
//!
//! A pipeline is identified by [`PipelineKey`] = (kernel, weight format, shape class). Every
//! pipeline the adapter can run is compiled by [`PipelineCache::build`] when the context is
//! created, inside a validation error scope, so a shader error surfaces at open as
//! [`GpuError::Shader`], never on the first step.
//!
//! Shader modules are composed from the per-family `.wgsl` files: a weight-reading kernel gets
//! one section of `weights.wgsl` (its format's decoder) prepended; `reduce.wgsl` supplies the
//! workgroup reductions. A file is split into sections at lines `//@section NAME`; the text
//! before the first marker is common to every variant.

use std::collections::HashMap;

use crate::block_on::block_on;
use crate::error::GpuError;
use crate::ops::Act;
use crate::WFormat;

const WEIGHTS: &str = include_str!("shaders/weights.wgsl");
const REDUCE: &str = include_str!("shaders/reduce.wgsl");
const MATMUL: &str = include_str!("shaders/matmul.wgsl");
const MATVEC: &str = include_str!("shaders/matvec.wgsl");
const NORM: &str = include_str!("shaders/norm.wgsl");
const ACT: &str = include_str!("shaders/act.wgsl");
const SOFTMAX: &str = include_str!("shaders/softmax.wgsl");
const ROPE: &str = include_str!("shaders/rope.wgsl");
const ATTENTION: &str = include_str!("shaders/attention.wgsl");
const KV: &str = include_str!("shaders/kv.wgsl");
const GATHER: &str = include_str!("shaders/gather.wgsl");
const SAMPLER: &str = include_str!("shaders/sampler.wgsl");

/// One compute entry point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// Tiled 64 × 64 matmul (many tokens).
    Matmul,
    /// One-to-eight-token matvec, workgroup-memory reduction.
    MatvecWorkgroup,
    /// One-to-eight-token matvec, subgroupAdd reduction (adapter feature SUBGROUP).
    MatvecSubgroup,
    RmsNorm,
    VarNorm,
    AddBias,
    Act(Act),
    SiluMul,
    Add,
    Softmax,
    Mrope,
    Attention,
    /// Block-diagonal non-causal attention: each query row attends to its segment of rows
    /// (a per-row (start, len) table; the ViT's windows / whole images in one dispatch).
    AttentionSegments,
    KvAppend,
    /// KV append with keys and values from two buffers (q/k/v projected separately).
    KvAppendSplit,
    KvExtract,
    /// dst[dst_off + i] = src[src_off + i] (contiguous f32 copy; src_off settable per step).
    Copy,
    /// dst[i, :] = src[idx[i], :] (row gather by a u32 index table; the window permutation).
    GatherRows,
    /// One diffusers scheduler update of the action sample (coefficients per planned step).
    SamplerStep,
    /// dst[r, :] = cat(x[r, :], mask): the action adaptor's input.
    AdaptorIn,
}

/// Cache key: the kernel, the weight format it decodes (None for kernels without weights) and
/// the shape class (`aligned`: k % 4 == 0, W read as 4-element groups — the `ALIGNED`
/// pipeline-overridable constant).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PipelineKey {
    pub kernel: Kernel,
    pub format: Option<WFormat>,
    pub aligned: bool,
}

#[derive(Clone, Copy)]
pub(crate) enum Bind {
    Uniform,
    Read,
    ReadWrite,
}

/// Binding signature of a kernel: (binding index, kind). Binding 0 is always the uniform
/// parameter block, binding 1 the weights where there are any.
pub(crate) fn signature(k: Kernel) -> &'static [(u32, Bind)] {
    use Bind::*;
    match k {
        Kernel::Matmul | Kernel::MatvecWorkgroup | Kernel::MatvecSubgroup | Kernel::RmsNorm | Kernel::VarNorm => {
            &[(0, Uniform), (1, Read), (2, Read), (3, ReadWrite)]
        }
        Kernel::AddBias => &[(0, Uniform), (1, Read), (2, ReadWrite)],
        Kernel::Act(_) | Kernel::Softmax => &[(0, Uniform), (2, ReadWrite)],
        Kernel::SiluMul | Kernel::Add => &[(0, Uniform), (2, ReadWrite), (3, Read)],
        Kernel::Mrope => &[(0, Uniform), (2, ReadWrite), (3, Read), (4, Read)],
        Kernel::Attention => &[(0, Uniform), (2, Read), (3, Read), (4, Read), (5, ReadWrite)],
        Kernel::AttentionSegments => &[(0, Uniform), (2, Read), (3, Read), (4, Read), (5, ReadWrite), (6, Read)],
        Kernel::GatherRows => &[(0, Uniform), (2, Read), (3, Read), (4, ReadWrite)],
        Kernel::SamplerStep | Kernel::AdaptorIn => &[(0, Uniform), (2, ReadWrite), (3, Read), (4, ReadWrite)],
        Kernel::KvAppend => &[(0, Uniform), (2, Read), (3, ReadWrite), (4, ReadWrite)],
        Kernel::KvAppendSplit => &[(0, Uniform), (2, Read), (3, ReadWrite), (4, ReadWrite), (7, Read)],
        Kernel::KvExtract | Kernel::Copy => &[(0, Uniform), (5, Read), (6, ReadWrite)],
    }
}

fn entry(k: Kernel) -> &'static str {
    match k {
        Kernel::Matmul => "matmul",
        Kernel::MatvecWorkgroup => "matvec_wg",
        Kernel::MatvecSubgroup => "matvec_sg",
        Kernel::RmsNorm => "rmsnorm",
        Kernel::VarNorm => "varnorm",
        Kernel::AddBias => "add_bias",
        Kernel::Act(a) => a.entry(),
        Kernel::SiluMul => "silu_mul",
        Kernel::Add => "add",
        Kernel::Softmax => "softmax",
        Kernel::Mrope => "mrope",
        Kernel::Attention => "attention",
        Kernel::AttentionSegments => "attention_seg",
        Kernel::KvAppend => "kv_append",
        Kernel::KvAppendSplit => "kv_append_split",
        Kernel::KvExtract => "kv_extract",
        Kernel::Copy => "copy_f32",
        Kernel::GatherRows => "gather_rows",
        Kernel::SamplerStep => "sampler_step",
        Kernel::AdaptorIn => "adaptor_in",
    }
}

/// The text of `file` before its first `//@section` marker plus the named section's body.
fn section(file: &str, name: Option<&str>) -> String {
    let mut parts = file.split("//@section ");
    let mut out = parts.next().unwrap_or("").to_string();
    if let Some(name) = name {
        for p in parts {
            let (head, body) = p.split_once('\n').unwrap_or((p, ""));
            if head.trim() == name {
                out.push_str(body);
            }
        }
    }
    out
}

fn format_section(f: WFormat) -> &'static str {
    match f {
        WFormat::F32 => "f32",
        WFormat::F16 => "f16",
        WFormat::BF16 => "bf16",
        WFormat::Q8_0 => "q8_0",
    }
}

/// Module identity: kernels sharing it share one compiled module.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug)]
enum ModuleId {
    Matmul(WFormat),
    MatvecWg(WFormat),
    MatvecSg(WFormat),
    Norm(WFormat),
    Act(WFormat),
    Softmax,
    Rope,
    Attention,
    Kv,
    Gather,
    Sampler,
}

fn module_id(key: &PipelineKey) -> ModuleId {
    let f = key.format.unwrap_or(WFormat::F32);
    match key.kernel {
        Kernel::Matmul => ModuleId::Matmul(f),
        Kernel::MatvecWorkgroup => ModuleId::MatvecWg(f),
        Kernel::MatvecSubgroup => ModuleId::MatvecSg(f),
        Kernel::RmsNorm | Kernel::VarNorm => ModuleId::Norm(f),
        Kernel::AddBias | Kernel::Act(_) | Kernel::SiluMul | Kernel::Add => ModuleId::Act(f),
        Kernel::Softmax => ModuleId::Softmax,
        Kernel::Mrope => ModuleId::Rope,
        Kernel::Attention | Kernel::AttentionSegments => ModuleId::Attention,
        Kernel::KvAppend | Kernel::KvAppendSplit | Kernel::KvExtract | Kernel::Copy => ModuleId::Kv,
        Kernel::GatherRows => ModuleId::Gather,
        Kernel::SamplerStep | Kernel::AdaptorIn => ModuleId::Sampler,
    }
}

fn module_source(id: ModuleId) -> String {
    let w = |f: WFormat| section(WEIGHTS, Some(format_section(f)));
    match id {
        ModuleId::Matmul(f) => w(f) + MATMUL,
        ModuleId::MatvecWg(f) => w(f) + &section(MATVEC, Some("workgroup")),
        ModuleId::MatvecSg(f) => w(f) + &section(MATVEC, Some("subgroup")),
        ModuleId::Norm(f) => w(f) + REDUCE + NORM,
        ModuleId::Act(f) => w(f) + ACT,
        ModuleId::Softmax => REDUCE.to_string() + SOFTMAX,
        ModuleId::Rope => ROPE.to_string(),
        ModuleId::Attention => ATTENTION.to_string(),
        ModuleId::Kv => KV.to_string(),
        ModuleId::Gather => GATHER.to_string(),
        ModuleId::Sampler => SAMPLER.to_string(),
    }
}

/// Every pipeline this adapter gets: all formats and both shape classes for the weight
/// kernels, the subgroup matvec only with SUBGROUP.
pub(crate) fn all_keys(subgroup: bool) -> Vec<PipelineKey> {
    let mut keys = Vec::new();
    let key = |kernel, format, aligned| PipelineKey { kernel, format, aligned };
    for f in WFormat::ALL {
        for aligned in [false, true] {
            keys.push(key(Kernel::Matmul, Some(f), aligned));
            keys.push(key(Kernel::MatvecWorkgroup, Some(f), aligned));
            if subgroup {
                keys.push(key(Kernel::MatvecSubgroup, Some(f), aligned));
            }
        }
        if f != WFormat::Q8_0 {
            for k in [Kernel::RmsNorm, Kernel::VarNorm, Kernel::AddBias] {
                keys.push(key(k, Some(f), false));
            }
        }
    }
    for a in Act::ALL {
        keys.push(key(Kernel::Act(a), None, false));
    }
    for k in [
        Kernel::SiluMul,
        Kernel::Add,
        Kernel::Softmax,
        Kernel::Mrope,
        Kernel::Attention,
        Kernel::AttentionSegments,
        Kernel::KvAppend,
        Kernel::KvAppendSplit,
        Kernel::KvExtract,
        Kernel::Copy,
        Kernel::GatherRows,
        Kernel::SamplerStep,
        Kernel::AdaptorIn,
    ] {
        keys.push(key(k, None, false));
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
        let mut modules: HashMap<ModuleId, wgpu::ShaderModule> = HashMap::new();
        let mut map = HashMap::new();
        for key in all_keys(subgroup) {
            let name = format!("{:?}/{}/{}", key.kernel, key.format.map_or("-", |f| f.name()), if key.aligned { "aligned" } else { "any" });
            let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
            let id = module_id(&key);
            let module = modules
                .entry(id)
                .or_insert_with(|| {
                    device.create_shader_module(wgpu::ShaderModuleDescriptor {
                        label: Some(&format!("{id:?}")),
                        source: wgpu::ShaderSource::Wgsl(module_source(id).into()),
                    })
                })
                .clone();
            let entries: Vec<wgpu::BindGroupLayoutEntry> = signature(key.kernel)
                .iter()
                .map(|&(binding, kind)| wgpu::BindGroupLayoutEntry {
                    binding,
                    visibility: wgpu::ShaderStages::COMPUTE,
                    ty: wgpu::BindingType::Buffer {
                        ty: match kind {
                            Bind::Uniform => wgpu::BufferBindingType::Uniform,
                            Bind::Read => wgpu::BufferBindingType::Storage { read_only: true },
                            Bind::ReadWrite => wgpu::BufferBindingType::Storage { read_only: false },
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
            let uses_aligned = matches!(key.kernel, Kernel::Matmul | Kernel::MatvecWorkgroup | Kernel::MatvecSubgroup);
            let constants: &[(&str, f64)] = if !uses_aligned {
                &[]
            } else if key.aligned {
                &[("ALIGNED", 1.0)]
            } else {
                &[("ALIGNED", 0.0)]
            };
            let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&name),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(entry(key.kernel)),
                compilation_options: wgpu::PipelineCompilationOptions { constants, zero_initialize_workgroup_memory: false },
                cache: None,
            });
            if let Some(e) = block_on(scope.pop()) {
                return Err(GpuError::Shader { pipeline: name, message: e.to_string() });
            }
            map.insert(key, CachedPipeline { pipeline, layout });
        }
        Ok(PipelineCache { map })
    }

    pub(crate) fn get(&self, key: &PipelineKey) -> Result<&CachedPipeline, GpuError> {
        self.map.get(key).ok_or_else(|| GpuError::Unsupported {
            what: format!("pipeline {:?} ({:?}, aligned {})", key.kernel, key.format, key.aligned),
            needs: if key.kernel == Kernel::MatvecSubgroup { "SUBGROUP" } else { "a pipeline of this format/shape class" },
        })
    }

    pub(crate) fn len(&self) -> usize {
        self.map.len()
    }
}
