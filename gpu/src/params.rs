//! The uniform parameter blocks (binding 0 of every kernel), one `#[repr(C)]` struct per WGSL
//! `struct Params` layout.
//!
//! Each struct mirrors the `struct Params { … }` its shader declares: the same field names in the
//! same order, padding as named fields, every field 4 bytes (u32 / i32 / f32) except the
//! sampler's `c: array<vec4<f32>, 2>`, and a size that is a multiple of 16 bytes (a uniform
//! buffer's requirement; checked at compile time). The structs are `bytemuck::Pod`, so an op
//! uploads `bytemuck::bytes_of(&params)` as its block, and a per-step field is addressed by
//! `std::mem::offset_of!` (the op's [`crate::op::StartSlot`]).
//!
//! The [`params!`] macro that declares them also records each field's name, byte offset and size
//! in [`ParamBlock::LAYOUT`]; the kernel table names the layout each kernel reads, and a unit
//! test in `kernels.rs` parses the `struct Params` of every composed shader and compares it with
//! that layout field by field, so a change on either side fails the tests.

/// One field of a parameter block: name, byte offset, size in bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Field {
    pub(crate) name: &'static str,
    pub(crate) offset: usize,
    pub(crate) size: usize,
}

/// The layout of a parameter struct as the WGSL side must declare it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Layout {
    /// The Rust struct's name (for messages and the op's kernel/parameter check).
    pub(crate) name: &'static str,
    pub(crate) size: usize,
    pub(crate) fields: &'static [Field],
}

/// A uniform parameter block: plain old data with its recorded layout.
pub(crate) trait ParamBlock: bytemuck::Pod {
    const LAYOUT: Layout;
}

/// Declares a parameter struct (`#[repr(C)]`, Pod, all fields `pub(crate)`) and its
/// [`ParamBlock::LAYOUT`] from one field list; asserts at compile time that its size is a
/// multiple of 16 bytes.
macro_rules! params {
    ($(#[$meta:meta])* $name:ident { $($(#[$fmeta:meta])* $field:ident: $ty:ty),+ $(,)? }) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
        pub(crate) struct $name {
            $($(#[$fmeta])* pub(crate) $field: $ty),+
        }

        impl ParamBlock for $name {
            const LAYOUT: Layout = Layout {
                name: stringify!($name),
                size: std::mem::size_of::<$name>(),
                fields: &[$(Field { name: stringify!($field), offset: std::mem::offset_of!($name, $field), size: std::mem::size_of::<$ty>() }),+],
            };
        }

        const _: () = assert!(std::mem::size_of::<$name>() % 16 == 0, "a uniform block is a multiple of 16 bytes");
    };
}

params! {
    /// `matmul.wgsl`, `matvec.wgsl`: y[m, n] = x[m, k] · Wᵀ.
    MatmulParams { m: u32, n: u32, k: u32, pad: u32 }
}

params! {
    /// `norm.wgsl` (rmsnorm, varnorm): m rows of width d.
    NormParams { d: u32, m: u32, eps: f32, pad: u32 }
}

params! {
    /// `act.wgsl`: `len` elements; `n` the bias length (add_bias only, 0 otherwise).
    ElementwiseParams { len: u32, n: u32, pad0: u32, pad1: u32 }
}

params! {
    /// `softmax.wgsl`: rows of n.
    SoftmaxParams { n: u32, rows: u32, pad0: u32, pad1: u32 }
}

params! {
    /// `rope.wgsl`: m rows of heads × hd at x[off + r · stride], a table of npos positions,
    /// sections s0, s1 (s2 = hd/2 − s0 − s1).
    RopeParams { m: u32, heads: u32, hd: u32, npos: u32, s0: u32, s1: u32, off: u32, stride: u32 }
}

params! {
    /// `attention.wgsl` (attention, attention_seg): element offsets and strides in floats;
    /// `start` is the per-step position of the first query row (causal).
    AttentionParams {
        m: u32,
        n_heads: u32,
        group: u32,
        hd: u32,
        causal: u32,
        start: u32,
        n_kv: u32,
        q_off: u32,
        q_stride: u32,
        k_off: u32,
        v_off: u32,
        kv_head_stride: u32,
        kv_row_stride: u32,
        out_stride: u32,
        scale: f32,
        pad: u32,
    }
}

params! {
    /// `kv.wgsl` section `append` (kv_append, kv_append_split): m rows to cache positions
    /// start.. (per step).
    KvAppendParams { m: u32, kvh: u32, hd: u32, cap: u32, start: u32, src_stride: u32, k_off: u32, v_off: u32 }
}

params! {
    /// `kv.wgsl` section `extract`: cache positions pos0 .. pos0 + count (pos0 per step).
    KvExtractParams { count: u32, kvh: u32, hd: u32, cap: u32, pos0: u32, out_off: u32, pad0: u32, pad1: u32 }
}

params! {
    /// `kv.wgsl` section `copy`: len floats from src_off to dst_off (either per step).
    CopyParams { len: u32, src_off: u32, dst_off: u32, pad: u32 }
}

params! {
    /// `gather.wgsl`: rows of width floats.
    GatherParams { rows: u32, width: u32, pad0: u32, pad1: u32 }
}

params! {
    /// `sampler.wgsl` section `step`: one scheduler update; flags bit 0 epsilon prediction,
    /// bit 1 clip_sample; `c` the six coefficients (f32; two unused).
    SamplerParams { len: u32, kind: u32, flags: u32, pad: u32, c: [[f32; 4]; 2] }
}

params! {
    /// `sampler.wgsl` section `adaptor`: dst [len / 2a, 2a], the mask at mask_off.
    AdaptorParams { len: u32, mask_off: u32, a: u32, pad: u32 }
}
