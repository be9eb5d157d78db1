//! Planned ops: each owns its pipeline, bind group and uniform parameter block, created once
//! by a `GpuContext::*_op` constructor after checking every extent against the buffers.

use crate::context::{GpuBuffer, GpuContext, GpuWeight};
use crate::error::GpuError;
use crate::pipelines::{signature, Kernel, PipelineKey};
use crate::WFormat;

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
    pub(crate) fn entry(self) -> &'static str {
        match self {
            Act::Silu => "silu",
            Act::Sigmoid => "sigmoid",
            Act::Relu => "relu",
            Act::GeluErf => "gelu_erf",
            Act::GeluTanh => "gelu_tanh",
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

/// A row-index table for [`GpuContext::gather_rows_op`]: u32 [rows] on the device, built on the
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

#[derive(Clone, Copy, Debug)]
struct StartSlot {
    word: u64,
    max_start: usize,
}

/// One planned dispatch. Created only by `GpuContext::*_op` (setup); recorded by
/// [`GpuContext::run`] without creating anything.
#[derive(Debug)]
pub struct Op {
    kernel: Kernel,
    pipeline: wgpu::ComputePipeline,
    bind_group: wgpu::BindGroup,
    params: wgpu::Buffer,
    queue: wgpu::Queue,
    groups: [u32; 3],
    start: Option<StartSlot>,
    ctx: u64,
}

impl Op {
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Workgroups dispatched.
    pub fn groups(&self) -> [u32; 3] {
        self.groups
    }

    /// Sets the sequence position of the first query row (attention over the KV cache), of
    /// the first appended row (KV append) or extracted position (plan-KV extraction), or the
    /// source offset of a copy, for the next run — the one parameter that changes from step
    /// to step. Checked against the cache capacity (the source length for a copy).
    pub fn set_start(&self, start: usize) -> Result<(), GpuError> {
        let slot = self.start.ok_or(GpuError::shape(
            "set_start",
            format!("{:?}", self.kernel),
            "an attention, KV-append, KV-extract or copy op",
            "an op without a start position",
        ))?;
        if start > slot.max_start {
            return Err(GpuError::shape("set_start", "start + rows", format!("start <= {}", slot.max_start), start));
        }
        self.queue.write_buffer(&self.params, slot.word * 4, &(start as u32).to_le_bytes());
        Ok(())
    }

    /// Id of the context that planned it.
    pub(crate) fn ctx(&self) -> u64 {
        self.ctx
    }

    pub(crate) fn record(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.dispatch_workgroups(self.groups[0], self.groups[1], self.groups[2]);
    }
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
    if w.rows != 1 || w.format == WFormat::Q8_0 {
        return Err(GpuError::shape(op, "weight vector", "an F32/F16/BF16 vector (rows = 1)", format!("{} [{}, {}]", w.format, w.rows, w.cols)));
    }
    Ok(w.cols)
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

    fn plan(&self, key: PipelineKey, params: &[u32], bindings: &[&wgpu::Buffer], groups: [u32; 3], start: Option<StartSlot>) -> Result<Op, GpuError> {
        let cached = self.pipelines.get(&key)?;
        let sig = signature(key.kernel);
        debug_assert_eq!(sig.len(), bindings.len() + 1);
        let mut words = params.to_vec();
        words.resize(params.len().div_ceil(4).max(1) * 4, 0);
        let (pbuf, bg) = self.scoped("op planning", || {
            let pbuf = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size: words.len() as u64 * 4,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            self.queue.write_buffer(&pbuf, 0, bytemuck::cast_slice(&words));
            let mut entries = vec![wgpu::BindGroupEntry { binding: 0, resource: pbuf.as_entire_binding() }];
            for (&(binding, _), b) in sig[1..].iter().zip(bindings) {
                entries.push(wgpu::BindGroupEntry { binding, resource: b.as_entire_binding() });
            }
            let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &cached.layout, entries: &entries });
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
        let (m32, n32, k32) = (fits_u32(OP, "m", m)?, fits_u32(OP, "n", n)?, fits_u32(OP, "k", k)?);
        fits_u32(OP, "m * k", m * k)?;
        fits_u32(OP, "m * n", m * n)?;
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
        let key = PipelineKey { kernel, format: Some(w.format), aligned: k % 4 == 0 };
        self.plan(key, &[m32, n32, k32, 0], &[&w.buf, &x.buf, &y.buf], groups, None)
    }

    fn norm_op(&self, kernel: Kernel, x: &GpuBuffer, w: &GpuWeight, eps: f32, out: &GpuBuffer, m: usize) -> Result<Op, GpuError> {
        const OP: &str = "norm";
        let d = vector(OP, w)?;
        need(OP, "x [m, d]", x.len, m * d)?;
        need(OP, "out [m, d]", out.len, m * d)?;
        distinct(OP, x, out, "x and out")?;
        let key = PipelineKey { kernel, format: Some(w.format), aligned: false };
        let groups = self.groups_linear(OP, m)?;
        self.plan(key, &[fits_u32(OP, "d", d)?, fits_u32(OP, "m", m)?, eps.to_bits(), 0], &[&w.buf, &x.buf, &out.buf], groups, None)
    }

    /// out[m, d] = RMSNorm(x[m, d]) · w (d = w's length; x and out distinct).
    pub fn rmsnorm_op(&self, x: &GpuBuffer, w: &GpuWeight, eps: f32, out: &GpuBuffer, m: usize) -> Result<Op, GpuError> {
        self.norm_op(Kernel::RmsNorm, x, w, eps, out, m)
    }

    /// out[m, d] = x · rsqrt(var(x) + eps) · w (timm ≤ 1.0.12 RmsNorm, `ops::varnorm`).
    pub fn varnorm_op(&self, x: &GpuBuffer, w: &GpuWeight, eps: f32, out: &GpuBuffer, m: usize) -> Result<Op, GpuError> {
        self.norm_op(Kernel::VarNorm, x, w, eps, out, m)
    }

    fn elementwise(&self, op: &'static str, key: PipelineKey, len: usize, n: u32, bufs: &[&wgpu::Buffer]) -> Result<Op, GpuError> {
        let groups = self.groups_linear(op, len.div_ceil(256))?;
        self.plan(key, &[fits_u32(op, "len", len)?, n, 0, 0], bufs, groups, None)
    }

    /// y[m, n] += b (n = b's length).
    pub fn add_bias_op(&self, y: &GpuBuffer, b: &GpuWeight, m: usize) -> Result<Op, GpuError> {
        const OP: &str = "add_bias";
        let n = vector(OP, b)?;
        need(OP, "y [m, n]", y.len, m * n)?;
        let key = PipelineKey { kernel: Kernel::AddBias, format: Some(b.format), aligned: false };
        self.elementwise(OP, key, m * n, fits_u32(OP, "n", n)?, &[&b.buf, &y.buf])
    }

    /// x[..len] = act(x) in place.
    pub fn act_op(&self, act: Act, x: &GpuBuffer, len: usize) -> Result<Op, GpuError> {
        need("act", "x", x.len, len)?;
        self.elementwise("act", PipelineKey { kernel: Kernel::Act(act), format: None, aligned: false }, len, 0, &[&x.buf])
    }

    /// gate[..len] = silu(gate) · up (SwiGLU).
    pub fn silu_mul_op(&self, gate: &GpuBuffer, up: &GpuBuffer, len: usize) -> Result<Op, GpuError> {
        const OP: &str = "silu_mul";
        need(OP, "gate", gate.len, len)?;
        need(OP, "up", up.len, len)?;
        distinct(OP, gate, up, "gate and up")?;
        self.elementwise(OP, PipelineKey { kernel: Kernel::SiluMul, format: None, aligned: false }, len, 0, &[&gate.buf, &up.buf])
    }

    /// y[..len] += x (residual).
    pub fn add_op(&self, y: &GpuBuffer, x: &GpuBuffer, len: usize) -> Result<Op, GpuError> {
        const OP: &str = "add";
        need(OP, "y", y.len, len)?;
        need(OP, "x", x.len, len)?;
        distinct(OP, y, x, "y and x")?;
        self.elementwise(OP, PipelineKey { kernel: Kernel::Add, format: None, aligned: false }, len, 0, &[&y.buf, &x.buf])
    }

    /// Softmax of each row of x [rows, n] in place.
    pub fn softmax_op(&self, x: &GpuBuffer, rows: usize, n: usize) -> Result<Op, GpuError> {
        const OP: &str = "softmax";
        need(OP, "x [rows, n]", x.len, rows * n)?;
        let groups = self.groups_linear(OP, rows)?;
        self.plan(
            PipelineKey { kernel: Kernel::Softmax, format: None, aligned: false },
            &[fits_u32(OP, "n", n)?, fits_u32(OP, "rows", rows)?],
            &[&x.buf],
            groups,
            None,
        )
    }

    /// The RoPE cos/sin table for positions 0..npos (setup): angle = p · inv_freq[i] in f64,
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
    // one op launch: its buffers, offsets and sizes (typed parameter structs come with issue 13's graph)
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
        let p = [m, heads, head_dim, table.npos, sections[0], sections[1], off, stride].map(|v| v as u32);
        self.plan(PipelineKey { kernel: Kernel::Mrope, format: None, aligned: false }, &p, &[&x.buf, &pos.buf, &table.buf.buf], groups, None)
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
        let p = [
            m as u32,
            n_heads as u32,
            (n_heads / kv_heads) as u32,
            hd as u32,
            1,
            start as u32,
            0,
            0,
            (n_heads * hd) as u32,
            0,
            0,
            fits_u32(OP, "cap * hd", cap * hd)?,
            hd as u32,
            (n_heads * hd) as u32,
            (1.0 / (hd as f32).sqrt()).to_bits(),
            0,
        ];
        self.plan(
            PipelineKey { kernel: Kernel::Attention, format: None, aligned: false },
            &p,
            &[&q.buf, &k_cache.buf, &v_cache.buf, &out.buf],
            groups,
            Some(StartSlot { word: 5, max_start: cap - m }),
        )
    }

    /// Checks a non-causal attention's operands (keys up to row `n_rows`) and builds its
    /// parameter block (`attention.wgsl`'s Params).
    fn attention_full_params(&self, op: &'static str, a: &AttentionFull<'_>, n_rows: usize, out: &GpuBuffer) -> Result<Vec<u32>, GpuError> {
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
        let p = [a.m, a.heads, 1, a.head_dim, 0, 0, a.n, a.q_off, a.q_stride, a.k_off, a.v_off, a.head_dim, a.kv_stride, width].map(|v| v as u32);
        let mut p = p.to_vec();
        p.push((1.0 / (a.head_dim as f32).sqrt()).to_bits());
        p.push(0);
        Ok(p)
    }

    /// Non-causal attention (`ops::attention_full`): out [m, heads * hd].
    pub fn attention_full_op(&self, a: AttentionFull<'_>, out: &GpuBuffer) -> Result<Op, GpuError> {
        const OP: &str = "attention_full";
        let p = self.attention_full_params(OP, &a, a.n.max(1), out)?;
        let groups = self.groups_linear(OP, a.heads * a.m)?;
        self.plan(PipelineKey { kernel: Kernel::Attention, format: None, aligned: false }, &p, &[&a.q.buf, &a.k.buf, &a.v.buf, &out.buf], groups, None)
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
        self.plan(
            PipelineKey { kernel: Kernel::AttentionSegments, format: None, aligned: false },
            &p,
            &[&a.q.buf, &a.k.buf, &a.v.buf, &out.buf, &table.buf.buf],
            groups,
            None,
        )
    }

    /// Appends m rows of new keys / values to the caches at positions start.. (per step via
    /// [`Op::set_start`]): key row r, head g is src[k_off + r * src_stride + g * hd ..][..hd]
    /// (values at v_off), so the fused qkv output can be the source.
    // one op launch: its buffers, offsets and sizes (typed parameter structs come with issue 13's graph)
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
        let row = kv_heads * head_dim;
        if m == 0 || start + m > cap || src_stride < row {
            return Err(GpuError::shape(
                OP,
                "rows",
                format!("0 < start + m <= cap {cap}, src_stride >= {row}"),
                format!("start {start} m {m} src_stride {src_stride}"),
            ));
        }
        need(OP, "src (keys)", src.len, k_off + (m - 1) * src_stride + row)?;
        need(OP, "src (values)", src.len, v_off + (m - 1) * src_stride + row)?;
        need(OP, "k_cache", k_cache.len, kv_heads * cap * head_dim)?;
        need(OP, "v_cache", v_cache.len, kv_heads * cap * head_dim)?;
        distinct(OP, k_cache, v_cache, "k_cache and v_cache")?;
        distinct(OP, src, k_cache, "src and k_cache")?;
        distinct(OP, src, v_cache, "src and v_cache")?;
        let groups = self.groups_linear(OP, (m * row).div_ceil(256))?;
        let p = [m, kv_heads, head_dim, cap, start, src_stride, k_off, v_off].map(|v| v as u32);
        self.plan(
            PipelineKey { kernel: Kernel::KvAppend, format: None, aligned: false },
            &p,
            &[&src.buf, &k_cache.buf, &v_cache.buf],
            groups,
            Some(StartSlot { word: 4, max_start: cap - m }),
        )
    }

    /// Plan-KV extraction: cache positions pos0 .. pos0 + count of one cache
    /// [kv_heads, cap, hd], each flattened head-major, to out[out_off + i * kv_heads * hd ..].
    /// [`Op::set_start`] changes pos0 per step (up to cap − count).
    // one op launch: its buffers, offsets and sizes (typed parameter structs come with issue 13's graph)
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
        let p = [count, kv_heads, head_dim, cap, pos0, 0, out_off, 0].map(|v| v as u32);
        self.plan(
            PipelineKey { kernel: Kernel::KvExtract, format: None, aligned: false },
            &p,
            &[&cache.buf, &out.buf],
            groups,
            Some(StartSlot { word: 4, max_start: cap - count }),
        )
    }

    /// [`GpuContext::kv_append_op`] with keys from `k_src` and values from `v_src` (same
    /// row stride; keys at k_off, values at v_off), for separately projected k and v.
    // one op launch: its buffers, offsets and sizes (typed parameter structs come with issue 13's graph)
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
        let row = kv_heads * head_dim;
        if m == 0 || start + m > cap || src_stride < row {
            return Err(GpuError::shape(
                OP,
                "rows",
                format!("0 < start + m <= cap {cap}, src_stride >= {row}"),
                format!("start {start} m {m} src_stride {src_stride}"),
            ));
        }
        need(OP, "k_src", k_src.len, k_off + (m - 1) * src_stride + row)?;
        need(OP, "v_src", v_src.len, v_off + (m - 1) * src_stride + row)?;
        need(OP, "k_cache", k_cache.len, kv_heads * cap * head_dim)?;
        need(OP, "v_cache", v_cache.len, kv_heads * cap * head_dim)?;
        distinct(OP, k_cache, v_cache, "k_cache and v_cache")?;
        for s in [k_src, v_src] {
            distinct(OP, s, k_cache, "sources and k_cache")?;
            distinct(OP, s, v_cache, "sources and v_cache")?;
        }
        let groups = self.groups_linear(OP, (m * row).div_ceil(256))?;
        let p = [m, kv_heads, head_dim, cap, start, src_stride, k_off, v_off].map(|v| v as u32);
        self.plan(
            PipelineKey { kernel: Kernel::KvAppendSplit, format: None, aligned: false },
            &p,
            &[&k_src.buf, &k_cache.buf, &v_cache.buf, &v_src.buf],
            groups,
            Some(StartSlot { word: 4, max_start: cap - m }),
        )
    }

    /// One action-sampler update in place on `x` (f32 [len]) from the model output `out`
    /// (f32 [len]) and the dpmsolver++ history `hist` (f32 [len]: the last x0 prediction; read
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
        let mut p = vec![fits_u32(OP, "len", len)?, step.kind, step.eps as u32 | (step.clip as u32) << 1, 0];
        p.extend(step.c.iter().map(|&c| (c as f32).to_bits()));
        p.extend([0, 0]);
        let key = PipelineKey { kernel: Kernel::SamplerStep, format: None, aligned: false };
        self.plan(key, &p, &[&x.buf, &out.buf, &hist.buf], groups, None)
    }

    /// dst[r, :] = cat(x[r, :], mask) for r < rows: x f32 [rows, a], the mask f32 [a] at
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
        let mut p = [0u32; 12];
        p[0] = fits_u32(OP, "len", len)?;
        p[1] = fits_u32(OP, "mask_off", mask_off)?;
        p[3] = fits_u32(OP, "a", a)?;
        let key = PipelineKey { kernel: Kernel::AdaptorIn, format: None, aligned: false };
        self.plan(key, &p, &[&dst.buf, &x.buf, &mask.buf], groups, None)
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
        let p = [len, 0, 0, 0, src_off, 0, dst_off, 0].map(|v| v as u32);
        self.plan(
            PipelineKey { kernel: Kernel::Copy, format: None, aligned: false },
            &p,
            &[&src.buf, &dst.buf],
            groups,
            Some(if settable_dst { StartSlot { word: 6, max_start: dst.len - len } } else { StartSlot { word: 4, max_start: src.len - len } }),
        )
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

    /// dst[i, :] = src[idx[i], :] for the `table.rows` rows of the table, rows of `width` f32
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
        let groups = self.groups_linear(OP, len.div_ceil(256))?;
        self.plan(
            PipelineKey { kernel: Kernel::GatherRows, format: None, aligned: false },
            &[fits_u32(OP, "rows", table.rows)?, fits_u32(OP, "width", width)?, fits_u32(OP, "rows * width", len)?, 0],
            &[&src.buf, &table.buf.buf, &dst.buf],
            groups,
            None,
        )
    }
}
