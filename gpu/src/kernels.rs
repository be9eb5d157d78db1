//! The kernel table: everything the crate knows about each compute entry point, in one entry.
//!
//! [`KERNELS`] holds one [`KernelInfo`] per [`Kernel`], in the enum's order (a compile-time
//! assertion checks that `KERNELS[k as usize].kernel == k` for every entry, so the table is
//! complete and indexable). An entry names the kernel's WGSL file (`include_str!`), the section
//! of it and the shared files it is composed with, its entry point, its bind-group layout
//! (slot, name in the shader, access), the weight types it decodes (one pipeline per type,
//! with that type's section of `weights.wgsl` prepended), whether it has the `ALIGNED` shape
//! class, whether it needs SUBGROUP, and the layout of its uniform parameter block
//! ([`crate::params`]). The pipeline cache, the op planner and the tests all read this table;
//! adding a kernel is one enum variant and one entry (plus its op constructor).
//!
//! Shader modules are composed from the per-family `.wgsl` files: a weight-reading kernel gets
//! one section of `weights.wgsl` (its type's decoder, the section named as
//! `WType::name()`) prepended, then the entry's `prelude` files (`reduce.wgsl`: the workgroup
//! reductions), then the text of its own file before the first `//@section NAME` line plus the
//! section the entry names.

use ftact_quant::WType;

use crate::params::{
    AdaptorParams, AttentionParams, CopyParams, ElementwiseParams, GatherParams, KvAppendParams, KvExtractParams, Layout, MatmulParams, NormParams, ParamBlock,
    RopeParams, SamplerParams, SoftmaxParams,
};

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

/// Weight types the matmul / matvec kernels decode (weight matrices).
pub(crate) const MATRIX_WTYPES: &[WType] = &[WType::F32, WType::F16, WType::BF16, WType::Q8_0];
/// Weight types the vector-reading kernels decode (norm weights, biases): element formats only.
pub(crate) const VECTOR_WTYPES: &[WType] = &[WType::F32, WType::F16, WType::BF16];

/// One compute entry point: the index of [`KERNELS`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub(crate) enum Kernel {
    /// Tiled 64 × 64 matmul (many tokens).
    Matmul,
    /// One-to-eight-token matvec, workgroup-memory reduction.
    MatvecWorkgroup,
    /// One-to-eight-token matvec, subgroupAdd reduction (adapter feature SUBGROUP).
    MatvecSubgroup,
    RmsNorm,
    VarNorm,
    AddBias,
    Silu,
    Sigmoid,
    Relu,
    GeluErf,
    GeluTanh,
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
    /// dst[dst_off + i] = src[src_off + i] (contiguous f32 copy).
    Copy,
    /// dst[i, :] = src[idx[i], :] (row gather by a u32 index table; the window permutation).
    GatherRows,
    /// One diffusers scheduler update of the action sample (coefficients per planned step).
    SamplerStep,
    /// dst[r, :] = cat(x[r, :], mask): the action adaptor's input.
    AdaptorIn,
}

impl Kernel {
    /// Its table entry.
    pub(crate) fn info(self) -> &'static KernelInfo {
        &KERNELS[self as usize]
    }
}

/// How a kernel accesses one binding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Access {
    /// `var<uniform>`: the parameter block (binding 0).
    Uniform,
    /// `var<storage, read>`
    Read,
    /// `var<storage, read_write>`
    ReadWrite,
}

/// One binding of a kernel's bind group: slot, the variable's name in the shader, access.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Binding {
    pub(crate) slot: u32,
    pub(crate) name: &'static str,
    pub(crate) access: Access,
}

/// The parameter block, binding 0 of every kernel.
const P: Binding = Binding { slot: 0, name: "p", access: Access::Uniform };
/// The weights (raw words), binding 1 of every weight-reading kernel.
const W: Binding = Binding { slot: 1, name: "w", access: Access::Read };
const fn r(slot: u32, name: &'static str) -> Binding {
    Binding { slot, name, access: Access::Read }
}
const fn rw(slot: u32, name: &'static str) -> Binding {
    Binding { slot, name, access: Access::ReadWrite }
}

/// Everything about one kernel (see the module header).
#[derive(Debug)]
pub(crate) struct KernelInfo {
    pub(crate) kernel: Kernel,
    /// Entry point (`fn` name) in the composed module; also the pipeline's label.
    pub(crate) entry: &'static str,
    /// The family's `.wgsl` file.
    pub(crate) shader: &'static str,
    /// The section of `shader` appended to its common text (None: the common text only).
    pub(crate) section: Option<&'static str>,
    /// Files composed between the weight decoder and `shader`.
    pub(crate) prelude: &'static [&'static str],
    /// Weight types decoded from binding 1 (one pipeline each); empty: no weights.
    pub(crate) wtypes: &'static [WType],
    /// Reads W in 4-element groups where k % 4 == 0: the `ALIGNED` override constant, one
    /// pipeline per shape class.
    pub(crate) aligned: bool,
    /// Compiled and usable only where the adapter has SUBGROUP.
    pub(crate) subgroup: bool,
    /// The bind-group layout in slot order; an op passes its buffers in this order after the
    /// parameter block.
    pub(crate) binds: &'static [Binding],
    /// Layout of the parameter block (the shader's `struct Params`).
    pub(crate) params: Layout,
}

/// An entry with the common defaults (no weights, no shape classes, no section, no prelude).
const fn k(kernel: Kernel, entry: &'static str, shader: &'static str, binds: &'static [Binding], params: Layout) -> KernelInfo {
    KernelInfo { kernel, entry, shader, section: None, prelude: &[], wtypes: &[], aligned: false, subgroup: false, binds, params }
}

const MATMUL_BINDS: &[Binding] = &[P, W, r(2, "x"), rw(3, "y")];
const NORM_BINDS: &[Binding] = &[P, W, r(2, "x"), rw(3, "out")];
const UNARY_BINDS: &[Binding] = &[P, rw(2, "x")];
const BINARY_BINDS: &[Binding] = &[P, rw(2, "x"), r(3, "y")];

/// The kernel table, indexed by [`Kernel`].
pub(crate) const KERNELS: [KernelInfo; 24] = [
    KernelInfo { wtypes: MATRIX_WTYPES, aligned: true, ..k(Kernel::Matmul, "matmul", MATMUL, MATMUL_BINDS, MatmulParams::LAYOUT) },
    KernelInfo {
        section: Some("workgroup"),
        wtypes: MATRIX_WTYPES,
        aligned: true,
        ..k(Kernel::MatvecWorkgroup, "matvec_wg", MATVEC, MATMUL_BINDS, MatmulParams::LAYOUT)
    },
    KernelInfo {
        section: Some("subgroup"),
        wtypes: MATRIX_WTYPES,
        aligned: true,
        subgroup: true,
        ..k(Kernel::MatvecSubgroup, "matvec_sg", MATVEC, MATMUL_BINDS, MatmulParams::LAYOUT)
    },
    KernelInfo { prelude: &[REDUCE], wtypes: VECTOR_WTYPES, ..k(Kernel::RmsNorm, "rmsnorm", NORM, NORM_BINDS, NormParams::LAYOUT) },
    KernelInfo { prelude: &[REDUCE], wtypes: VECTOR_WTYPES, ..k(Kernel::VarNorm, "varnorm", NORM, NORM_BINDS, NormParams::LAYOUT) },
    KernelInfo { section: Some("bias"), wtypes: VECTOR_WTYPES, ..k(Kernel::AddBias, "add_bias", ACT, &[P, W, rw(2, "x")], ElementwiseParams::LAYOUT) },
    k(Kernel::Silu, "silu", ACT, UNARY_BINDS, ElementwiseParams::LAYOUT),
    k(Kernel::Sigmoid, "sigmoid", ACT, UNARY_BINDS, ElementwiseParams::LAYOUT),
    k(Kernel::Relu, "relu", ACT, UNARY_BINDS, ElementwiseParams::LAYOUT),
    k(Kernel::GeluErf, "gelu_erf", ACT, UNARY_BINDS, ElementwiseParams::LAYOUT),
    k(Kernel::GeluTanh, "gelu_tanh", ACT, UNARY_BINDS, ElementwiseParams::LAYOUT),
    k(Kernel::SiluMul, "silu_mul", ACT, BINARY_BINDS, ElementwiseParams::LAYOUT),
    k(Kernel::Add, "add", ACT, BINARY_BINDS, ElementwiseParams::LAYOUT),
    KernelInfo { prelude: &[REDUCE], ..k(Kernel::Softmax, "softmax", SOFTMAX, UNARY_BINDS, SoftmaxParams::LAYOUT) },
    k(Kernel::Mrope, "mrope", ROPE, &[P, rw(2, "x"), r(3, "pos"), r(4, "table")], RopeParams::LAYOUT),
    k(Kernel::Attention, "attention", ATTENTION, &[P, r(2, "q"), r(3, "kc"), r(4, "vc"), rw(5, "out")], AttentionParams::LAYOUT),
    k(Kernel::AttentionSegments, "attention_seg", ATTENTION, &[P, r(2, "q"), r(3, "kc"), r(4, "vc"), rw(5, "out"), r(6, "seg")], AttentionParams::LAYOUT),
    KernelInfo { section: Some("append"), ..k(Kernel::KvAppend, "kv_append", KV, &[P, r(2, "src"), rw(3, "kcache"), rw(4, "vcache")], KvAppendParams::LAYOUT) },
    KernelInfo {
        section: Some("append"),
        ..k(Kernel::KvAppendSplit, "kv_append_split", KV, &[P, r(2, "src"), rw(3, "kcache"), rw(4, "vcache"), r(5, "vsrc")], KvAppendParams::LAYOUT)
    },
    KernelInfo { section: Some("extract"), ..k(Kernel::KvExtract, "kv_extract", KV, &[P, r(2, "cache"), rw(3, "out")], KvExtractParams::LAYOUT) },
    KernelInfo { section: Some("copy"), ..k(Kernel::Copy, "copy_f32", KV, &[P, r(2, "src"), rw(3, "dst")], CopyParams::LAYOUT) },
    k(Kernel::GatherRows, "gather_rows", GATHER, &[P, r(2, "src"), r(3, "idx"), rw(4, "dst")], GatherParams::LAYOUT),
    KernelInfo { section: Some("step"), ..k(Kernel::SamplerStep, "sampler_step", SAMPLER, &[P, rw(2, "x"), r(3, "m"), rw(4, "h")], SamplerParams::LAYOUT) },
    KernelInfo { section: Some("adaptor"), ..k(Kernel::AdaptorIn, "adaptor_in", SAMPLER, &[P, rw(2, "dst"), r(3, "x"), r(4, "mask")], AdaptorParams::LAYOUT) },
];

// The table is in the enum's order and every entry's bindings start with the parameter block,
// followed by the weights exactly when it decodes weights.
const _: () = {
    let mut i = 0;
    while i < KERNELS.len() {
        let e = &KERNELS[i];
        assert!(e.kernel as usize == i, "KERNELS is indexed by Kernel: entries in the enum's order");
        assert!(e.binds[0].slot == 0 && matches!(e.binds[0].access, Access::Uniform), "binding 0 is the parameter block");
        let (binds_weights, reads_weights) = (e.binds.len() > 1 && e.binds[1].slot == 1, !e.wtypes.is_empty());
        assert!(binds_weights == reads_weights, "binding 1 is the weights, present exactly for weight types");
        assert!(!e.aligned || !e.wtypes.is_empty(), "the shape class is a weight-reading kernel's");
        i += 1;
    }
};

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

impl KernelInfo {
    /// The WGSL module of this kernel decoding `wtype` (None for kernels without weights).
    pub(crate) fn source(&self, wtype: Option<WType>) -> String {
        let mut s = wtype.map(|t| section(WEIGHTS, Some(t.name()))).unwrap_or_default();
        for p in self.prelude {
            s.push_str(p);
        }
        s + &section(self.shader, self.section)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Field;

    /// (size, alignment) of a WGSL type as the uniform address space lays it out (the types the
    /// parameter blocks use).
    fn wgsl_type(ty: &str) -> Result<(usize, usize), String> {
        let ty = ty.trim();
        match ty {
            "u32" | "i32" | "f32" => return Ok((4, 4)),
            _ => {}
        }
        if let Some(inner) = ty.strip_prefix("vec4<").and_then(|t| t.strip_suffix('>')) {
            let (s, _) = wgsl_type(inner)?;
            return Ok((4 * s, 4 * s));
        }
        if let Some(inner) = ty.strip_prefix("vec2<").and_then(|t| t.strip_suffix('>')) {
            let (s, _) = wgsl_type(inner)?;
            return Ok((2 * s, 2 * s));
        }
        if let Some(inner) = ty.strip_prefix("array<").and_then(|t| t.strip_suffix('>')) {
            let (elem, n) = inner.rsplit_once(',').ok_or(format!("array without a length: {ty}"))?;
            let (s, a) = wgsl_type(elem)?;
            let n: usize = n.trim().trim_end_matches('u').parse().map_err(|_| format!("array length of {ty}"))?;
            let stride = s.div_ceil(a) * a;
            if stride % 16 != 0 {
                return Err(format!("{ty}: a uniform array's stride must be a multiple of 16"));
            }
            return Ok((stride * n, a.max(16)));
        }
        Err(format!("unknown WGSL type `{ty}`"))
    }

    /// Splits at the commas outside `<…>`.
    fn top_level_split(s: &str) -> Vec<&str> {
        let (mut depth, mut start, mut out) = (0i32, 0, Vec::new());
        for (i, c) in s.char_indices() {
            match c {
                '<' => depth += 1,
                '>' => depth -= 1,
                ',' if depth == 0 => {
                    out.push(&s[start..i]);
                    start = i + 1;
                }
                _ => {}
            }
        }
        out.push(&s[start..]);
        out.into_iter().filter(|f| !f.trim().is_empty()).collect()
    }

    /// (name, byte offset, size) of each field.
    type Fields = Vec<(String, usize, usize)>;

    /// The fields and size of the one `struct Params` of a WGSL source.
    fn wgsl_params(src: &str) -> Result<(Fields, usize), String> {
        let n = src.matches("struct Params").count();
        if n != 1 {
            return Err(format!("{n} `struct Params` declarations"));
        }
        let at = src.find("struct Params").ok_or("no struct Params")?;
        let body = &src[at..];
        let open = body.find('{').ok_or("struct Params without {")?;
        let close = body.find('}').ok_or("struct Params without }")?;
        let (mut fields, mut off, mut align) = (Vec::new(), 0usize, 1usize);
        for f in top_level_split(&body[open + 1..close]) {
            let (name, ty) = f.split_once(':').ok_or(format!("field `{f}`"))?;
            let (s, a) = wgsl_type(ty)?;
            off = off.div_ceil(a) * a;
            fields.push((name.trim().to_string(), off, s));
            off += s;
            align = align.max(a);
        }
        Ok((fields, off.div_ceil(align) * align))
    }

    /// Err naming the first difference between the Rust layout and the WGSL struct.
    fn compare(layout: &Layout, src: &str) -> Result<(), String> {
        let (fields, size) = wgsl_params(src)?;
        let rust: Fields = layout.fields.iter().map(|&Field { name, offset, size }| (name.to_string(), offset, size)).collect();
        if rust != fields {
            return Err(format!("{}: Rust fields {rust:?}, WGSL fields {fields:?}", layout.name));
        }
        if layout.size != size || size % 16 != 0 {
            return Err(format!("{}: Rust size {}, WGSL size {size} (a uniform block is a multiple of 16)", layout.name, layout.size));
        }
        Ok(())
    }

    fn sources(e: &KernelInfo) -> Vec<String> {
        if e.wtypes.is_empty() {
            vec![e.source(None)]
        } else {
            e.wtypes.iter().map(|&t| e.source(Some(t))).collect()
        }
    }

    #[test]
    fn every_params_struct_matches_its_shader() {
        for e in &KERNELS {
            for src in sources(e) {
                if let Err(m) = compare(&e.params, &src) {
                    panic!("kernel {:?} ({}): {m}", e.kernel, e.entry);
                }
            }
        }
    }

    #[test]
    fn the_layout_check_sees_a_change_on_either_side() {
        let src = Kernel::Attention.info().source(None);
        let layout = AttentionParams::LAYOUT;
        assert!(compare(&layout, &src).is_ok());
        // a renamed, a retyped, a dropped and an added field in the shader
        for bad in [
            src.replacen("start: u32", "pos: u32", 1),
            src.replacen("scale: f32", "scale: vec2<f32>", 1),
            src.replacen("pad: u32,", "", 1),
            src.replacen("pad: u32,", "pad: u32, extra: u32,", 1),
        ] {
            assert_ne!(bad, src);
            assert!(compare(&layout, &bad).is_err(), "not caught:\n{bad}");
        }
        // the Rust side: another struct's layout, a reordered field list
        assert!(compare(&KvAppendParams::LAYOUT, &src).is_err());
        let mut fields = AttentionParams::LAYOUT.fields.to_vec();
        fields.swap(0, 1);
        let swapped = Layout { fields: Box::leak(fields.into_boxed_slice()), ..layout };
        assert!(compare(&swapped, &src).is_err());
        // the sampler's vec4 array: 16-byte aligned, 32 bytes
        assert_eq!(wgsl_type("array<vec4<f32>, 2>"), Ok((32, 16)));
        assert!(wgsl_type("array<f32, 8>").is_err(), "a uniform array of f32 has stride 4");
    }

    #[test]
    fn every_binding_and_entry_is_declared_in_its_shader() {
        for e in &KERNELS {
            for src in sources(e) {
                assert!(src.contains(&format!("fn {}(", e.entry)), "{:?}: no entry point {}", e.kernel, e.entry);
                for b in e.binds {
                    let var = match b.access {
                        Access::Uniform => "var<uniform>",
                        Access::Read => "var<storage, read>",
                        Access::ReadWrite => "var<storage, read_write>",
                    };
                    let decl = format!("@group(0) @binding({}) {var} {}:", b.slot, b.name);
                    assert!(src.contains(&decl), "{:?} ({}): `{decl}` not in its shader", e.kernel, e.entry);
                }
            }
        }
    }

    #[test]
    fn every_named_section_exists() {
        let has = |file: &str, name: &str| file.lines().any(|l| l.strip_prefix("//@section ").is_some_and(|h| h.trim() == name));
        for e in &KERNELS {
            if let Some(s) = e.section {
                assert!(has(e.shader, s), "{:?}: no section {s}", e.kernel);
            }
            for t in e.wtypes {
                assert!(has(WEIGHTS, t.name()), "weights.wgsl has no decoder section {}", t.name());
            }
        }
    }
}
