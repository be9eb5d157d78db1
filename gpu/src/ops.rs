//! The op constructors (`GpuContext::*_op`) and the tables they read (RoPE, segment, index).
//! Each checks every extent against the buffers, fills its kernel's parameter struct
//! ([`crate::params`]) by field name, and plans one [`Op`] through the kernel's table entry:
//! pipeline, bind group (buffers in the entry's binding order) and uniform block, created once.

use std::mem::offset_of;

use crate::buffers::{GpuBuffer, GpuWeight};
use crate::context::GpuContext;
use crate::error::GpuError;
use crate::kernels::{Kernel, VECTOR_WTYPES};
use crate::op::{Op, StartSlot};
use crate::params::{
    AdaptorParams, AttentionParams, CopyParams, ElementwiseParams, GatherParams, KvAppendParams, KvExtractParams, MatmulParams, NormParams, ParamBlock,
    RopeParams, SamplerParams, SoftmaxParams,
};
use crate::pipelines::PipelineKey;

/// The coefficients of one planned sampler step (`GpuContext::sampler_step_op`, formulas in
/// `shaders/sampler.wgsl`): kind 0 dpmsolver++ first order, 1 second order, 2 DDIM (eta 0),
/// 3 flow Euler; `eps`: the model predicts epsilon; `clip`: clamp the x0 prediction to ±1 (DDIM);
/// `c`: the six coefficients (f64, rounded to f32 for the shader).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SamplerStep {
    pub kind: u32,
    pub eps: bool,
    pub clip: bool,
    pub c: [f64; 6],
}

/// Unary activations (in place).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Act {
    Silu,
    Sigmoid,
    Relu,
    /// GELU, exact (erf) form.
    GeluErf,
    /// GELU, tanh approximation.
    GeluTanh,
}

impl Act {
    pub const ALL: [Act; 5] = [Act::Silu, Act::Sigmoid, Act::Relu, Act::GeluErf, Act::GeluTanh];

    fn kernel(self) -> Kernel {
        match self {
            Act::Silu => Kernel::Silu,
            Act::Sigmoid => Kernel::Sigmoid,
            Act::Relu => Kernel::Relu,
            Act::GeluErf => Kernel::GeluErf,
            Act::GeluTanh => Kernel::GeluTanh,
        }
    }
}

/// Which matmul kernel an op uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MatmulKernel {
    /// Matvec (subgroup where available) for m ≤ 8, tiled above.
    Auto,
    Tiled,
    MatvecWorkgroup,
    MatvecSubgroup,
}

/// Shape of a causal attention over one layer's KV cache.
#[derive(Clone, Copy, Debug)]
pub struct AttentionShape {
    /// Query rows (tokens) of the step.
    pub m: usize,
    pub n_heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    /// Cache capacity (positions) of k_cache / v_cache [kv_heads, cap, head_dim].
    pub cap: usize,
}

/// Operands of a non-causal attention (element offsets and row strides in floats, so q, k, v
/// may be column blocks of one fused qkv buffer, like `ops::attention_full`).
#[derive(Clone, Copy, Debug)]
pub struct AttentionFull<'a> {
    pub q: &'a GpuBuffer,
    pub q_off: usize,
    pub q_stride: usize,
    pub m: usize,
    pub k: &'a GpuBuffer,
    pub k_off: usize,
    pub v: &'a GpuBuffer,
    pub v_off: usize,
    pub kv_stride: usize,
    pub n: usize,
    pub heads: usize,
    pub head_dim: usize,
}

/// A cos/sin table for RoPE: [npos, half, 2] f32, built on the CPU at setup exactly as
/// `ops::mrope` computes its angles (f64 product, rounded to f32).
#[derive(Clone, Debug)]
pub struct RopeTable {
    pub(crate) buf: GpuBuffer,
    pub half: usize,
    pub npos: usize,
}

/// A row-index table for [`GpuContext::gather_rows_op`]: u32 `[rows]` on the device, built on the
/// CPU at setup (the ViT's window permutation and its inverse).
#[derive(Clone, Debug)]
pub struct IndexTable {
    pub(crate) buf: GpuBuffer,
    /// Entries (destination rows of a gather).
    pub rows: usize,
    /// 1 + the largest entry: the source needs at least this many rows.
    pub src_rows: usize,
}

/// Segments of rows for [`GpuContext::attention_segments_op`]: consecutive runs that partition
/// 0..rows, stored per row as u32 [rows, 2] = (start, len) of the run holding the row.
#[derive(Clone, Debug)]
pub struct SegmentTable {
    pub(crate) buf: GpuBuffer,
    /// Rows covered (= query rows of the attention).
    pub rows: usize,
    /// Number of segments.
    pub segments: usize,
    /// Length of the longest segment.
    pub longest: usize,
}

fn need(op: &'static str, what: &str, have: usize, want: usize) -> Result<(), GpuError> {
    if have < want {
        return Err(GpuError::shape(op, what, format!(">= {want} elements"), have));
    }
    Ok(())
}

fn fits_u32(op: &'static str, what: &str, v: usize) -> Result<u32, GpuError> {
    u32::try_from(v).map_err(|_| GpuError::shape(op, what, "< 2^32", v))
}

fn distinct(op: &'static str, a: &GpuBuffer, b: &GpuBuffer, what: &str) -> Result<(), GpuError> {
    if a.buf == b.buf {
        return Err(GpuError::shape(op, what, "distinct buffers", "the same buffer"));
    }
    Ok(())
}

fn vector(op: &'static str, w: &GpuWeight) -> Result<usize, GpuError> {
    if w.rows != 1 || !VECTOR_WTYPES.contains(&w.wtype) {
        let types: Vec<&str> = VECTOR_WTYPES.iter().map(|t| t.name()).collect();
        return Err(GpuError::shape(op, "weight vector", format!("a {} vector (rows = 1)", types.join("/")), format!("{} [{}, {}]", w.wtype, w.rows, w.cols)));
    }
    Ok(w.cols)
}

/// A buffer an op binds: the device buffer and the id of the context that made it.
trait Bound {
    fn buffer(&self) -> &wgpu::Buffer;
    fn ctx(&self) -> u64;
}

impl Bound for GpuBuffer {
    fn buffer(&self) -> &wgpu::Buffer {
        &self.buf
    }
    fn ctx(&self) -> u64 {
        self.ctx
    }
}

impl Bound for GpuWeight {
    fn buffer(&self) -> &wgpu::Buffer {
        &self.buf
    }
    fn ctx(&self) -> u64 {
        self.ctx
    }
}

impl GpuContext {
    fn groups_linear(&self, op: &'static str, g: usize) -> Result<[u32; 3], GpuError> {
        let maxd = self.limits.max_compute_workgroups_per_dimension as usize;
        let x = g.clamp(1, maxd);
        let y = g.div_ceil(maxd).max(1);
        if y > maxd {
            return Err(GpuError::shape(op, "workgroups", format!("<= {}", maxd * maxd), g));
        }
        Ok([x as u32, y as u32, 1])
    }

    /// Plans `key`'s pipeline with the parameter block `params` (the struct the kernel's table
    /// entry names), `bindings` in the entry's binding order after the block, and an optional
    /// per-step field. Refuses buffers of another context.
    fn plan<P: ParamBlock>(&self, key: PipelineKey, params: &P, bindings: &[&dyn Bound], groups: [u32; 3], start: Option<StartSlot>) -> Result<Op, GpuError> {
        let info = key.kernel.info();
        // the op constructors and the table agree (every constructor runs in the tests)
        if P::LAYOUT.name != info.params.name || bindings.len() + 1 != info.binds.len() {
            let names: Vec<&str> = info.binds[1..].iter().map(|b| b.name).collect();
            return Err(GpuError::shape(
                info.entry,
                "parameter block / bindings",
                format!("{} and the buffers {} (the kernel table)", info.params.name, names.join(", ")),
                format!("{} and {} buffers", P::LAYOUT.name, bindings.len()),
            ));
        }
        if let Some(s) = start {
            if !P::LAYOUT.fields.iter().any(|f| f.offset == s.offset && f.size == 4) {
                return Err(GpuError::shape(info.entry, "start field", format!("a u32 field of {}", P::LAYOUT.name), format!("byte offset {}", s.offset)));
            }
            fits_u32(info.entry, "largest start", s.max_start)?;
        }
        if bindings.iter().any(|b| b.ctx() != self.id) {
            return Err(GpuError::shape(info.entry, "buffers", "buffers and weights of this context", "one of another context"));
        }
        let cached = self.pipelines.get(&key)?;
        let (pbuf, bg) = self.scoped("op planning", || {
            let pbuf = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(info.params.name),
                size: std::mem::size_of::<P>() as u64,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.queue.write_buffer(&pbuf, 0, bytemuck::bytes_of(params));
            let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: pbuf.as_entire_binding() }];
            for (bind, b) in info.binds[1..].iter().zip(bindings) {
                entries.push(wgpu::BindGroupEntry { binding: bind.slot, resource: b.buffer().as_entire_binding() });
            }
            let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor { label: Some(info.entry), layout: &cached.layout, entries: &entries });
            (pbuf, bg)
        })?;
        Ok(Op { kernel: key.kernel, pipeline: cached.pipeline.clone(), bind_group: bg, params: pbuf, queue: self.queue.clone(), groups, start, ctx: self.id })
    }

    /// y[m, n] = x[m, k] · Wᵀ (W = `w` [n, k]); y fully overwritten. Matvec for m ≤ 8, tiled
    /// above.
    pub fn matmul_op(&self, w: &GpuWeight, x: &GpuBuffer, y: &GpuBuffer, m: usize) -> Result<Op, GpuError> {
        self.matmul_op_with(MatmulKernel::Auto, w, x, y, m)
    }

    /// [`GpuContext::matmul_op`] with an explicit kernel (tests, benchmarks).
    pub fn matmul_op_with(&self, kernel: MatmulKernel, w: &GpuWeight, x: &GpuBuffer, y: &GpuBuffer, m: usize) -> Result<Op, GpuError> {
        const OP: &str = "matmul";
        let (n, k) = (w.rows, w.cols);
        need(OP, "x [m, k]", x.len, m * k)?;
        need(OP, "y [m, n]", y.len, m * n)?;
        distinct(OP, x, y, "x and y")?;
        fits_u32(OP, "m * k", m * k)?;
        fits_u32(OP, "m * n", m * n)?;
        let p = MatmulParams { m: fits_u32(OP, "m", m)?, n: fits_u32(OP, "n", n)?, k: fits_u32(OP, "k", k)?, pad: 0 };
        let kernel = match kernel {
            MatmulKernel::Auto if m <= 8 => {
                if self.has_subgroup() {
                    Kernel::MatvecSubgroup
                } else {
                    Kernel::MatvecWorkgroup
                }
            }
            MatmulKernel::Auto | MatmulKernel::Tiled => Kernel::Matmul,
            MatmulKernel::MatvecWorkgroup => Kernel::MatvecWorkgroup,
            MatmulKernel::MatvecSubgroup => Kernel::MatvecSubgroup,
        };
        let maxd = self.limits.max_compute_workgroups_per_dimension as usize;
        let groups = if kernel == Kernel::Matmul {
            let g = [n.div_ceil(64).max(1), m.div_ceil(64).max(1), 1];
            if g[0] > maxd || g[1] > maxd {
                return Err(GpuError::shape(OP, "tiles", format!("<= {maxd} per dimension"), format!("{g:?}")));
            }
            [g[0] as u32, g[1] as u32, 1]
        } else {
            let mut g = self.groups_linear(OP, n)?;
            g[2] = m.div_ceil(8).max(1) as u32;
            g
        };
        let key = PipelineKey { kernel, wtype: Some(w.wtype), aligned: k % 4 == 0 };
        self.plan(key, &p, &[w, x, y], groups, None)
    }

    fn norm_op(&self, kernel: Kernel, x: &GpuBuffer, w: &GpuWeight, eps: f32, out: &GpuBuffer, m: usize) -> Result<Op, GpuError> {
        const OP: &str = "norm";
        let d = vector(OP, w)?;
        need(OP, "x [m, d]", x.len, m * d)?;
        need(OP, "out [m, d]", out.len, m * d)?;
        distinct(OP, x, out, "x and out")?;
        let key = PipelineKey { kernel, wtype: Some(w.wtype), aligned: false };
        let groups = self.groups_linear(OP, m)?;
        let p = NormParams { d: fits_u32(OP, "d", d)?, m: fits_u32(OP, "m", m)?, eps, pad: 0 };
        self.plan(key, &p, &[w, x, out], groups, None)
    }

    /// out[m, d] = RMSNorm(x[m, d]) · w (d = w's length; x and out distinct).
    pub fn rmsnorm_op(&self, x: &GpuBuffer, w: &GpuWeight, eps: f32, out: &GpuBuffer, m: usize) -> Result<Op, GpuError> {
        self.norm_op(Kernel::RmsNorm, x, w, eps, out, m)
    }

    /// out[m, d] = x · rsqrt(var(x) + eps) · w (timm ≤ 1.0.12 RmsNorm, `ops::varnorm`).
    pub fn varnorm_op(&self, x: &GpuBuffer, w: &GpuWeight, eps: f32, out: &GpuBuffer, m: usize) -> Result<Op, GpuError> {
        self.norm_op(Kernel::VarNorm, x, w, eps, out, m)
    }

    /// An `act.wgsl` kernel over `len` elements (`n`: the bias length of add_bias).
    fn elementwise(&self, op: &'static str, key: PipelineKey, len: usize, n: u32, bufs: &[&dyn Bound]) -> Result<Op, GpuError> {
        let groups = self.groups_linear(op, len.div_ceil(256))?;
        self.plan(key, &ElementwiseParams { len: fits_u32(op, "len", len)?, n, pad0: 0, pad1: 0 }, bufs, groups, None)
    }

    /// y[m, n] += b (n = b's length).
    pub fn add_bias_op(&self, y: &GpuBuffer, b: &GpuWeight, m: usize) -> Result<Op, GpuError> {
        const OP: &str = "add_bias";
        let n = vector(OP, b)?;
        need(OP, "y [m, n]", y.len, m * n)?;
        let key = PipelineKey { kernel: Kernel::AddBias, wtype: Some(b.wtype), aligned: false };
        self.elementwise(OP, key, m * n, fits_u32(OP, "n", n)?, &[b, y])
    }

    /// x[..len] = act(x) in place.
    pub fn act_op(&self, act: Act, x: &GpuBuffer, len: usize) -> Result<Op, GpuError> {
        need("act", "x", x.len, len)?;
        self.elementwise("act", PipelineKey::plain(act.kernel()), len, 0, &[x])
    }

    /// gate[..len] = silu(gate) · up (SwiGLU).
    pub fn silu_mul_op(&self, gate: &GpuBuffer, up: &GpuBuffer, len: usize) -> Result<Op, GpuError> {
        const OP: &str = "silu_mul";
        need(OP, "gate", gate.len, len)?;
        need(OP, "up", up.len, len)?;
        distinct(OP, gate, up, "gate and up")?;
        self.elementwise(OP, PipelineKey::plain(Kernel::SiluMul), len, 0, &[gate, up])
    }

    /// y[..len] += x (residual).
    pub fn add_op(&self, y: &GpuBuffer, x: &GpuBuffer, len: usize) -> Result<Op, GpuError> {
        const OP: &str = "add";
        need(OP, "y", y.len, len)?;
        need(OP, "x", x.len, len)?;
        distinct(OP, y, x, "y and x")?;
        self.elementwise(OP, PipelineKey::plain(Kernel::Add), len, 0, &[y, x])
    }

    /// Softmax of each row of x [rows, n] in place.
    pub fn softmax_op(&self, x: &GpuBuffer, rows: usize, n: usize) -> Result<Op, GpuError> {
        const OP: &str = "softmax";
        need(OP, "x [rows, n]", x.len, rows * n)?;
        let groups = self.groups_linear(OP, rows)?;
        let p = SoftmaxParams { n: fits_u32(OP, "n", n)?, rows: fits_u32(OP, "rows", rows)?, pad0: 0, pad1: 0 };
        self.plan(PipelineKey::plain(Kernel::Softmax), &p, &[x], groups, None)
    }

    /// The RoPE cos/sin table for positions 0..npos (setup): angle = `p · inv_freq[i]` in f64,
    /// cos/sin rounded to f32, as `ops::mrope`. inv_freq: f64 [head_dim / 2] (`ops::rope_inv_freq`).
    pub fn rope_table(&self, inv_freq: &[f64], npos: usize) -> Result<RopeTable, GpuError> {
        let half = inv_freq.len();
        let mut t = Vec::with_capacity(npos * half * 2);
        for p in 0..npos {
            for &f in inv_freq {
                let a = p as f64 * f;
                t.push(a.cos() as f32);
                t.push(a.sin() as f32);
            }
        }
        Ok(RopeTable { buf: self.tensor_from("rope table", &t)?, half, npos })
    }

    /// M-RoPE in place on x [m, heads, head_dim]; pos: i32 [3, m] (written per step);
    /// sections sum to head_dim / 2 (1-D RoPE: [head_dim / 2, 0, 0]).
    // one op launch: its buffers, offsets and sizes
    #[allow(clippy::too_many_arguments)]
    pub fn mrope_op(
        &self,
        x: &GpuBuffer,
        m: usize,
        heads: usize,
        head_dim: usize,
        pos: &GpuBuffer,
        sections: [usize; 3],
        table: &RopeTable,
    ) -> Result<Op, GpuError> {
        self.mrope_strided_op(x, 0, heads * head_dim, m, heads, head_dim, pos, sections, table)
    }

    /// [`GpuContext::mrope_op`] on rows that start at x[off + r * stride] (f32 elements), so the
    /// q or k column block of a fused qkv [m, 3 * heads * head_dim] is rotated in place
    /// (off = 0 or heads * head_dim, stride = 3 * heads * head_dim). The ViT's 2-D rotary
    /// (`ops::mrope` with sections [hd/4, hd/4, 0], pos = (row, col, 0), inv_freq = cat(f, f))
    /// is this op with a table built from that inv_freq.
    #[allow(clippy::too_many_arguments)]
    pub fn mrope_strided_op(
        &self,
        x: &GpuBuffer,
        off: usize,
        stride: usize,
        m: usize,
        heads: usize,
        head_dim: usize,
        pos: &GpuBuffer,
        sections: [usize; 3],
        table: &RopeTable,
    ) -> Result<Op, GpuError> {
        const OP: &str = "mrope";
        let half = head_dim / 2;
        if sections.iter().sum::<usize>() != half || !head_dim.is_multiple_of(2) || table.half != half {
            return Err(GpuError::shape(
                OP,
                "sections / table",
                format!("even head_dim, sections summing to {half}, a table of {half} frequencies"),
                format!("head_dim {head_dim}, sections {sections:?}, table {}", table.half),
            ));
        }
        let width = heads * head_dim;
        if m == 0 || stride < width {
            return Err(GpuError::shape(OP, "rows / stride", format!("m > 0, stride >= heads * head_dim = {width}"), format!("m {m}, stride {stride}")));
        }
        need(OP, "x [m, stride]", x.len, off + (m - 1) * stride + width)?;
        need(OP, "pos [3, m]", pos.len, 3 * m)?;
        fits_u32(OP, "x extent", off + (m - 1) * stride + width)?;
        let groups = self.groups_linear(OP, (m * heads * half).div_ceil(256))?;
        let p = RopeParams {
            m: fits_u32(OP, "m", m)?,
            heads: fits_u32(OP, "heads", heads)?,
            hd: fits_u32(OP, "head_dim", head_dim)?,
            npos: fits_u32(OP, "table positions", table.npos)?,
            s0: fits_u32(OP, "sections[0]", sections[0])?,
            s1: fits_u32(OP, "sections[1]", sections[1])?,
            off: fits_u32(OP, "off", off)?,
            stride: fits_u32(OP, "stride", stride)?,
        };
        self.plan(PipelineKey::plain(Kernel::Mrope), &p, &[x, pos, &table.buf], groups, None)
    }

    /// Causal GQA attention of `s.m` query rows over one layer's KV cache (`ops::attention`):
    /// q [m, n_heads, hd] (RoPE'd), caches [kv_heads, cap, hd], row r at position start + r;
    /// out [m, n_heads * hd]. `start` can be changed per step with [`Op::set_start`].
    pub fn attention_op(
        &self,
        q: &GpuBuffer,
        k_cache: &GpuBuffer,
        v_cache: &GpuBuffer,
        out: &GpuBuffer,
        s: AttentionShape,
        start: usize,
    ) -> Result<Op, GpuError> {
        const OP: &str = "attention";
        let AttentionShape { m, n_heads, kv_heads, head_dim: hd, cap } = s;
        if kv_heads == 0 || n_heads % kv_heads != 0 || hd == 0 || hd > 256 || m == 0 || m > cap || start + m > cap {
            return Err(GpuError::shape(OP, "shape", "n_heads % kv_heads == 0, 0 < head_dim <= 256, 0 < start + m <= cap", format!("{s:?}, start {start}")));
        }
        need(OP, "q", q.len, m * n_heads * hd)?;
        need(OP, "k_cache", k_cache.len, kv_heads * cap * hd)?;
        need(OP, "v_cache", v_cache.len, kv_heads * cap * hd)?;
        need(OP, "out", out.len, m * n_heads * hd)?;
        for b in [q, k_cache, v_cache] {
            distinct(OP, b, out, "inputs and out")?;
        }
        let groups = self.groups_linear(OP, n_heads * m)?;
        let width = fits_u32(OP, "n_heads * head_dim", n_heads * hd)?;
        let p = AttentionParams {
            m: fits_u32(OP, "m", m)?,
            n_heads: fits_u32(OP, "n_heads", n_heads)?,
            group: fits_u32(OP, "n_heads / kv_heads", n_heads / kv_heads)?,
            hd: hd as u32, // <= 256
            causal: 1,
            start: fits_u32(OP, "start", start)?,
            n_kv: 0,
            q_off: 0,
            q_stride: width,
            k_off: 0,
            v_off: 0,
            kv_head_stride: fits_u32(OP, "cap * hd", cap * hd)?,
            kv_row_stride: hd as u32,
            out_stride: width,
            scale: 1.0 / (hd as f32).sqrt(),
            pad: 0,
        };
        let start = StartSlot { offset: offset_of!(AttentionParams, start), max_start: cap - m };
        self.plan(PipelineKey::plain(Kernel::Attention), &p, &[q, k_cache, v_cache, out], groups, Some(start))
    }

    /// Checks a non-causal attention's operands (keys up to row `n_rows`) and builds its
    /// parameter block (`attention.wgsl`'s Params, causal = 0).
    fn attention_full_params(&self, op: &'static str, a: &AttentionFull<'_>, n_rows: usize, out: &GpuBuffer) -> Result<AttentionParams, GpuError> {
        let width = a.heads * a.head_dim;
        if a.m == 0 || a.n == 0 || a.heads == 0 || a.head_dim == 0 || a.head_dim > 256 || a.q_stride < width || a.kv_stride < width {
            return Err(GpuError::shape(
                op,
                "shape",
                "m, n, heads > 0, 0 < head_dim <= 256, strides >= heads * head_dim",
                format!("m {} n {} heads {} hd {} q_stride {} kv_stride {}", a.m, a.n, a.heads, a.head_dim, a.q_stride, a.kv_stride),
            ));
        }
        need(op, "q", a.q.len, a.q_off + (a.m - 1) * a.q_stride + width)?;
        need(op, "k", a.k.len, a.k_off + (n_rows - 1) * a.kv_stride + width)?;
        need(op, "v", a.v.len, a.v_off + (n_rows - 1) * a.kv_stride + width)?;
        need(op, "out", out.len, a.m * width)?;
        for b in [a.q, a.k, a.v] {
            distinct(op, b, out, "inputs and out")?;
        }
        for (what, v) in [
            ("q extent", a.q_off + (a.m - 1) * a.q_stride + width),
            ("k extent", a.k_off + (n_rows - 1) * a.kv_stride + width),
            ("v extent", a.v_off + (n_rows - 1) * a.kv_stride + width),
            ("out extent", a.m * width),
        ] {
            fits_u32(op, what, v)?;
        }
        // every value below is bounded by one of the extents just checked
        let hd = a.head_dim as u32;
        Ok(AttentionParams {
            m: a.m as u32,
            n_heads: a.heads as u32,
            group: 1,
            hd,
            causal: 0,
            start: 0,
            n_kv: fits_u32(op, "n", a.n)?,
            q_off: a.q_off as u32,
            q_stride: a.q_stride as u32,
            k_off: a.k_off as u32,
            v_off: a.v_off as u32,
            kv_head_stride: hd,
            kv_row_stride: a.kv_stride as u32,
            out_stride: width as u32,
            scale: 1.0 / (a.head_dim as f32).sqrt(),
            pad: 0,
        })
    }

    /// Non-causal attention (`ops::attention_full`): out [m, heads * hd].
    pub fn attention_full_op(&self, a: AttentionFull<'_>, out: &GpuBuffer) -> Result<Op, GpuError> {
        const OP: &str = "attention_full";
        let p = self.attention_full_params(OP, &a, a.n.max(1), out)?;
        let groups = self.groups_linear(OP, a.heads * a.m)?;
        self.plan(PipelineKey::plain(Kernel::Attention), &p, &[a.q, a.k, a.v, out], groups, None)
    }

    /// The segment table of `segments` = [(start, len)], consecutive runs partitioning
    /// 0..rows in order (setup): the windows of the ViT in window order, or its images.
    pub fn segment_table(&self, segments: &[(usize, usize)], rows: usize) -> Result<SegmentTable, GpuError> {
        const OP: &str = "segment_table";
        let mut next = 0usize;
        let mut per_row = Vec::with_capacity(2 * rows);
        let mut longest = 0;
        for (i, &(start, len)) in segments.iter().enumerate() {
            if start != next || len == 0 || start + len > rows {
                return Err(GpuError::shape(
                    OP,
                    format!("segment {i}"),
                    format!("start {next}, 0 < len, start + len <= rows {rows}"),
                    format!("start {start}, len {len}"),
                ));
            }
            let (s32, l32) = (fits_u32(OP, "start", start)?, fits_u32(OP, "len", len)?);
            for _ in 0..len {
                per_row.push(s32 as i32);
                per_row.push(l32 as i32);
            }
            longest = longest.max(len);
            next = start + len;
        }
        if next != rows || rows == 0 {
            return Err(GpuError::shape(OP, "rows covered", format!("segments covering all {rows} rows (rows > 0)"), next));
        }
        let buf = self.tensor("segment table", 2 * rows)?;
        self.write_i32(&buf, &per_row)?;
        Ok(SegmentTable { buf, rows, segments: segments.len(), longest })
    }

    /// Block-diagonal non-causal attention in one dispatch: query row r (r < `a.m` =
    /// `table.rows`) attends to the key/value rows of its segment only — for each segment,
    /// `ops::attention_full` over the segment's rows of q, k and v (offsets and strides as
    /// [`GpuContext::attention_full_op`]; `a.n` = key rows present, >= `table.rows`).
    /// out [m, heads * hd].
    pub fn attention_segments_op(&self, a: AttentionFull<'_>, table: &SegmentTable, out: &GpuBuffer) -> Result<Op, GpuError> {
        const OP: &str = "attention_segments";
        if table.rows != a.m || a.n < table.rows {
            return Err(GpuError::shape(
                OP,
                "segment table",
                format!("a table of m = {} rows, n >= m", a.m),
                format!("a table of {} rows, n = {}", table.rows, a.n),
            ));
        }
        let p = self.attention_full_params(OP, &a, table.rows, out)?;
        let groups = self.groups_linear(OP, a.heads * a.m)?;
        self.plan(PipelineKey::plain(Kernel::AttentionSegments), &p, &[a.q, a.k, a.v, out, &table.buf], groups, None)
    }

    /// Appends m rows of new keys / values to the caches at positions start.. (per step via
    /// [`Op::set_start`]): key row r, head g is `src[k_off + r * src_stride + g * hd ..][..hd]`
    /// (values at v_off), so the fused qkv output can be the source.
    // one op launch: its buffers, offsets and sizes
    #[allow(clippy::too_many_arguments)]
    pub fn kv_append_op(
        &self,
        src: &GpuBuffer,
        k_off: usize,
        v_off: usize,
        src_stride: usize,
        m: usize,
        k_cache: &GpuBuffer,
        v_cache: &GpuBuffer,
        kv_heads: usize,
        head_dim: usize,
        cap: usize,
        start: usize,
    ) -> Result<Op, GpuError> {
        const OP: &str = "kv_append";
        distinct(OP, src, k_cache, "src and k_cache")?;
        distinct(OP, src, v_cache, "src and v_cache")?;
        let (p, groups, slot) = self.kv_append_params(OP, (src, src), k_off, v_off, src_stride, m, (k_cache, v_cache), kv_heads, head_dim, cap, start)?;
        self.plan(PipelineKey::plain(Kernel::KvAppend), &p, &[src, k_cache, v_cache], groups, Some(slot))
    }

    /// [`GpuContext::kv_append_op`] with keys from `k_src` and values from `v_src` (same
    /// row stride; keys at k_off, values at v_off), for separately projected k and v.
    // one op launch: its buffers, offsets and sizes
    #[allow(clippy::too_many_arguments)]
    pub fn kv_append_split_op(
        &self,
        k_src: &GpuBuffer,
        v_src: &GpuBuffer,
        k_off: usize,
        v_off: usize,
        src_stride: usize,
        m: usize,
        k_cache: &GpuBuffer,
        v_cache: &GpuBuffer,
        kv_heads: usize,
        head_dim: usize,
        cap: usize,
        start: usize,
    ) -> Result<Op, GpuError> {
        const OP: &str = "kv_append_split";
        for s in [k_src, v_src] {
            distinct(OP, s, k_cache, "sources and k_cache")?;
            distinct(OP, s, v_cache, "sources and v_cache")?;
        }
        let (p, groups, slot) = self.kv_append_params(OP, (k_src, v_src), k_off, v_off, src_stride, m, (k_cache, v_cache), kv_heads, head_dim, cap, start)?;
        self.plan(PipelineKey::plain(Kernel::KvAppendSplit), &p, &[k_src, k_cache, v_cache, v_src], groups, Some(slot))
    }

    /// The checks and parameter block of both KV appends (sources: keys, values).
    // the appends' own argument lists, sources and caches paired
    #[allow(clippy::too_many_arguments)]
    fn kv_append_params(
        &self,
        op: &'static str,
        (k_src, v_src): (&GpuBuffer, &GpuBuffer),
        k_off: usize,
        v_off: usize,
        src_stride: usize,
        m: usize,
        (k_cache, v_cache): (&GpuBuffer, &GpuBuffer),
        kv_heads: usize,
        head_dim: usize,
        cap: usize,
        start: usize,
    ) -> Result<(KvAppendParams, [u32; 3], StartSlot), GpuError> {
        let row = kv_heads * head_dim;
        if m == 0 || start + m > cap || src_stride < row {
            return Err(GpuError::shape(
                op,
                "rows",
                format!("0 < start + m <= cap {cap}, src_stride >= {row}"),
                format!("start {start} m {m} src_stride {src_stride}"),
            ));
        }
        let (k_what, v_what) = if std::ptr::eq(k_src, v_src) { ("src (keys)", "src (values)") } else { ("k_src", "v_src") };
        need(op, k_what, k_src.len, k_off + (m - 1) * src_stride + row)?;
        need(op, v_what, v_src.len, v_off + (m - 1) * src_stride + row)?;
        need(op, "k_cache", k_cache.len, kv_heads * cap * head_dim)?;
        need(op, "v_cache", v_cache.len, kv_heads * cap * head_dim)?;
        distinct(op, k_cache, v_cache, "k_cache and v_cache")?;
        let groups = self.groups_linear(op, (m * row).div_ceil(256))?;
        // the cache and source extents bound every value (buffers are < 2^32 bytes)
        let p = KvAppendParams {
            m: fits_u32(op, "m", m)?,
            kvh: fits_u32(op, "kv_heads", kv_heads)?,
            hd: fits_u32(op, "head_dim", head_dim)?,
            cap: fits_u32(op, "cap", cap)?,
            start: fits_u32(op, "start", start)?,
            src_stride: fits_u32(op, "src_stride", src_stride)?,
            k_off: fits_u32(op, "k_off", k_off)?,
            v_off: fits_u32(op, "v_off", v_off)?,
        };
        Ok((p, groups, StartSlot { offset: offset_of!(KvAppendParams, start), max_start: cap - m }))
    }

    /// Plan-KV extraction: cache positions pos0 .. pos0 + count of one cache
    /// [kv_heads, cap, hd], each flattened head-major, to out[out_off + i * kv_heads * hd ..].
    /// [`Op::set_start`] changes pos0 per step (up to cap − count).
    // one op launch: its buffers, offsets and sizes
    #[allow(clippy::too_many_arguments)]
    pub fn kv_extract_op(
        &self,
        cache: &GpuBuffer,
        kv_heads: usize,
        head_dim: usize,
        cap: usize,
        pos0: usize,
        count: usize,
        out: &GpuBuffer,
        out_off: usize,
    ) -> Result<Op, GpuError> {
        const OP: &str = "kv_extract";
        let row = kv_heads * head_dim;
        if count == 0 || pos0 + count > cap {
            return Err(GpuError::shape(OP, "positions", format!("0 < pos0 + count <= cap {cap}"), format!("pos0 {pos0} count {count}")));
        }
        need(OP, "cache", cache.len, kv_heads * cap * head_dim)?;
        need(OP, "out", out.len, out_off + count * row)?;
        distinct(OP, cache, out, "cache and out")?;
        let groups = self.groups_linear(OP, (count * row).div_ceil(256))?;
        let p = KvExtractParams {
            count: fits_u32(OP, "count", count)?,
            kvh: fits_u32(OP, "kv_heads", kv_heads)?,
            hd: fits_u32(OP, "head_dim", head_dim)?,
            cap: fits_u32(OP, "cap", cap)?,
            pos0: fits_u32(OP, "pos0", pos0)?,
            out_off: fits_u32(OP, "out_off", out_off)?,
            pad0: 0,
            pad1: 0,
        };
        let slot = StartSlot { offset: offset_of!(KvExtractParams, pos0), max_start: cap - count };
        self.plan(PipelineKey::plain(Kernel::KvExtract), &p, &[cache, out], groups, Some(slot))
    }

    /// One action-sampler update in place on `x` (f32 `[len]`) from the model output `out`
    /// (f32 `[len]`) and the dpmsolver++ history `hist` (f32 `[len]`: the last x0 prediction; read
    /// and written by the dpmsolver++ kinds only), with the coefficients of one planned step
    /// (`sampler.wgsl`).
    pub fn sampler_step_op(&self, x: &GpuBuffer, out: &GpuBuffer, hist: &GpuBuffer, len: usize, step: SamplerStep) -> Result<Op, GpuError> {
        const OP: &str = "sampler_step";
        need(OP, "x", x.len, len)?;
        need(OP, "out", out.len, len)?;
        need(OP, "hist", hist.len, len)?;
        distinct(OP, x, out, "x and out")?;
        distinct(OP, x, hist, "x and hist")?;
        distinct(OP, out, hist, "out and hist")?;
        if step.kind > 3 || step.c.iter().any(|c| !c.is_finite()) {
            return Err(GpuError::shape(OP, "step", "kind 0..=3 with finite coefficients", format!("kind {} coefficients {:?}", step.kind, step.c)));
        }
        let groups = self.groups_linear(OP, len.div_ceil(256))?;
        let mut c = [[0f32; 4]; 2];
        for (i, &v) in step.c.iter().enumerate() {
            c[i / 4][i % 4] = v as f32;
        }
        let p = SamplerParams { len: fits_u32(OP, "len", len)?, kind: step.kind, flags: step.eps as u32 | (step.clip as u32) << 1, pad: 0, c };
        self.plan(PipelineKey::plain(Kernel::SamplerStep), &p, &[x, out, hist], groups, None)
    }

    /// `dst[r, :] = cat(x[r, :], mask)` for r < rows: x f32 `[rows, a]`, the mask f32 `[a]` at
    /// `mask[mask_off..]`, dst f32 [rows, 2a] (the action adaptor's input).
    pub fn adaptor_in_op(&self, x: &GpuBuffer, mask: &GpuBuffer, mask_off: usize, dst: &GpuBuffer, rows: usize, a: usize) -> Result<Op, GpuError> {
        const OP: &str = "adaptor_in";
        need(OP, "x [rows, a]", x.len, rows * a)?;
        need(OP, "mask [a]", mask.len, mask_off + a)?;
        need(OP, "dst [rows, 2a]", dst.len, rows * 2 * a)?;
        distinct(OP, x, dst, "x and dst")?;
        distinct(OP, mask, dst, "mask and dst")?;
        distinct(OP, x, mask, "x and mask")?;
        let len = rows * 2 * a;
        let groups = self.groups_linear(OP, len.div_ceil(256))?;
        let p = AdaptorParams { len: fits_u32(OP, "len", len)?, mask_off: fits_u32(OP, "mask_off", mask_off)?, a: fits_u32(OP, "a", a)?, pad: 0 };
        self.plan(PipelineKey::plain(Kernel::AdaptorIn), &p, &[dst, x, mask], groups, None)
    }

    /// dst[dst_off .. dst_off + len] = src[src_off .. src_off + len] (f32, src and dst
    /// distinct). [`Op::set_start`] changes src_off per step (up to src.len − len).
    pub fn copy_op(&self, src: &GpuBuffer, src_off: usize, dst: &GpuBuffer, dst_off: usize, len: usize) -> Result<Op, GpuError> {
        self.copy(src, src_off, dst, dst_off, len, false)
    }

    /// [`GpuContext::copy_op`] whose [`Op::set_start`] changes dst_off instead (up to
    /// dst.len − len): rows copied to a position known only per step (image tokens into the
    /// prompt).
    pub fn copy_to_op(&self, src: &GpuBuffer, src_off: usize, dst: &GpuBuffer, dst_off: usize, len: usize) -> Result<Op, GpuError> {
        self.copy(src, src_off, dst, dst_off, len, true)
    }

    fn copy(&self, src: &GpuBuffer, src_off: usize, dst: &GpuBuffer, dst_off: usize, len: usize, settable_dst: bool) -> Result<Op, GpuError> {
        const OP: &str = "copy";
        if len == 0 {
            return Err(GpuError::shape(OP, "len", "> 0", "0"));
        }
        need(OP, "src", src.len, src_off + len)?;
        need(OP, "dst", dst.len, dst_off + len)?;
        distinct(OP, src, dst, "src and dst")?;
        let groups = self.groups_linear(OP, len.div_ceil(256))?;
        let p = CopyParams { len: fits_u32(OP, "len", len)?, src_off: fits_u32(OP, "src_off", src_off)?, dst_off: fits_u32(OP, "dst_off", dst_off)?, pad: 0 };
        let slot = if settable_dst {
            StartSlot { offset: offset_of!(CopyParams, dst_off), max_start: dst.len - len }
        } else {
            StartSlot { offset: offset_of!(CopyParams, src_off), max_start: src.len - len }
        };
        self.plan(PipelineKey::plain(Kernel::Copy), &p, &[src, dst], groups, Some(slot))
    }

    /// The index table of `idx` (setup): entry i is the source row of destination row i.
    pub fn index_table(&self, idx: &[usize]) -> Result<IndexTable, GpuError> {
        const OP: &str = "index_table";
        if idx.is_empty() {
            return Err(GpuError::shape(OP, "entries", "> 0", "0"));
        }
        let words = idx
            .iter()
            .map(|&i| if i > i32::MAX as usize { Err(GpuError::shape(OP, "index", format!("<= {}", i32::MAX), i)) } else { Ok(i as i32) })
            .collect::<Result<Vec<i32>, GpuError>>()?;
        let buf = self.tensor("index table", idx.len())?;
        self.write_i32(&buf, &words)?;
        Ok(IndexTable { buf, rows: idx.len(), src_rows: idx.iter().max().map_or(0, |&m| m + 1) })
    }

    /// `dst[i, :] = src[idx[i], :]` for the `table.rows` rows of the table, rows of `width` f32
    /// (src [≥ table.src_rows, width], dst [≥ table.rows, width], distinct).
    pub fn gather_rows_op(&self, src: &GpuBuffer, table: &IndexTable, width: usize, dst: &GpuBuffer) -> Result<Op, GpuError> {
        const OP: &str = "gather_rows";
        if width == 0 {
            return Err(GpuError::shape(OP, "width", "> 0", "0"));
        }
        need(OP, "src [src_rows, width]", src.len, table.src_rows * width)?;
        need(OP, "dst [rows, width]", dst.len, table.rows * width)?;
        distinct(OP, src, dst, "src and dst")?;
        fits_u32(OP, "src_rows * width", table.src_rows * width)?;
        let len = table.rows * width;
        fits_u32(OP, "rows * width", len)?;
        let groups = self.groups_linear(OP, len.div_ceil(256))?;
        let p = GatherParams { rows: fits_u32(OP, "rows", table.rows)?, width: fits_u32(OP, "width", width)?, pad0: 0, pad1: 0 };
        self.plan(PipelineKey::plain(Kernel::GatherRows), &p, &[src, &table.buf, dst], groups, None)
    }
}
