//! The wgpu executor: runs a graph's ops with the WGSL kernels of ftact-gpu, one submission per
//! stage. The CPU executor (exec/cpu.rs) is the reference for what every op computes; this one
//! only maps ops to the `GpuContext::*_op` constructors and never names a tensor or an
//! architecture.
//!
//! # Plan once, run many
//! [`WgpuExec::with_context`] validates the graph and creates everything at open: every weight
//! uploaded once (then waited for, so that a model that does not fit the device is refused
//! there, not at the first run), a device buffer per graph buffer (constants uploaded; i64
//! buffers, the positions, become i32 buffers, their values checked to fit), the rotary,
//! segment and index tables, every op of every stage, a [`Readback`] per `host_read` buffer and
//! the host mirrors of the `host_write` and `host_read` buffers. A run allocates nothing on the
//! host: it checks the parameters, uploads the mirrors written since the last run, sets the
//! parameter-dependent starts of the planned ops, submits the stage's ops in one submission with
//! the readbacks asked for, and waits for the device in every case (stage times measure work
//! done, not work queued).
//!
//! # Parameters
//! An op whose extents depend on a per-call parameter (graph.rs: `Expr` = a·p + b) is planned
//! once and adjusted per run:
//! - a row count or element count (`Linear`/`Norm`/`Rope`/`KvAppend`/`Attention` rows, `Add`/
//!   `Act`/`SiluMul` lengths) is planned at its bound [`Expr::max`]: the rows past the real count
//!   are computed too and never read by a real row (graph.rs, arch/text.rs: padded prompt rows
//!   hold zero embeddings at position 0, causal attention keeps them out of every real row, and
//!   their cache entries are overwritten before anything attends to them);
//! - a cache start (`KvAppend`, `Attention`) or a copy offset (`Copy`'s source or destination) is
//!   the planned op's settable start ([`ftact_gpu::Op::set_start`]), set from its `Expr` before
//!   each run (written only when the value changed).
//!
//! Ops with nothing to do (no rows, an empty index table) are not planned.
//!
//! What the kernels cannot express is refused at open with [`ModelError::Unsupported`] naming
//! the stage and the op, never run approximately: a `Copy` whose source and destination offsets
//! both depend on parameters (a copy has one settable offset), `Rope` whose positions are laid
//! out with a stride other than its (planned) row count, `AttentionFull`/`AttentionSegments`
//! with different key and value row strides, segment lists that do not partition the rows,
//! aliasing the GPU kernels forbid beyond what `Graph::validate` checks (e.g. a KV append whose
//! keys come from the value cache), `host_read` i64 buffers, and any extent the device limits
//! refuse (those as [`ModelError::Backend`]).
//!
//! # Host buffers
//! [`HostIo::f32_mut`] / [`HostIo::i64_mut`] hand out the host mirror of a buffer and mark it
//! written; the next run uploads it whole. So after `f32_mut` the host owns the whole buffer:
//! values it did not write are the mirror's (its last write or readback), not what ops left on
//! the device. [`HostIo::f32`] is the mirror as of the last run that read the buffer back (or the
//! host's own last write). Buffers that are neither `host_write` nor `host_read` have no mirror
//! (empty slices).

use std::collections::HashMap;
use std::sync::Arc;

use ftact_gpu::{AttentionShape, GpuBuffer, GpuWeight, IndexTable, Readback, RopeTable, SegmentTable};
/// Re-exported so that users of this executor (the CLI, tests) need no direct ftact-gpu dependency.
pub use ftact_gpu::{GpuContext, GpuError};
use ftact_model::config::NormKind;
use ftact_model::graph::{self, BufId, DType, Expr, Graph, HostIo, Init, Op, StageId, Strided, Weight};
use ftact_model::{ModelError, Result};

use super::Executor;

/// Readbacks per submission; a run reading more buffers adds one copy-only submission per
/// further chunk (the slots live on the stack, so a run allocates nothing).
const READ_CHUNK: usize = 64;
/// `host_of` entry of a buffer without a host mirror.
const NO_MIRROR: u32 = u32::MAX;

/// A GPU error at open or run: the op's shape refused (Unsupported), or the device (Backend).
fn gerr(e: GpuError) -> ModelError {
    match e {
        GpuError::Shape { .. } | GpuError::Unsupported { .. } => ModelError::Unsupported { what: format!("wgpu executor: {e}") },
        _ => ModelError::device("wgpu executor", e),
    }
}

/// The host side of a `host_write` / `host_read` buffer.
enum Mirror {
    F32 {
        v: Vec<f32>,
        /// host_read: the staging buffer planned at open
        rb: Option<Readback>,
    },
    /// positions: the host's i64 values and the i32 words uploaded from them
    I64 { v: Vec<i64>, words: Vec<i32> },
}

struct HostBuf {
    buf: BufId,
    /// written through HostIo since the last run: uploaded by the next
    dirty: bool,
    m: Mirror,
}

/// A planned op's settable start and the expression it follows.
struct Start {
    op: usize,
    expr: Expr,
    /// the value last written (usize::MAX: none yet)
    last: usize,
}

/// One stage's planned ops.
struct StagePlan {
    ops: Vec<ftact_gpu::Op>,
    starts: Vec<Start>,
}

/// A graph compiled for a wgpu device.
pub struct WgpuExec<'a> {
    g: Graph<'a>,
    ctx: Arc<GpuContext>,
    /// per graph buffer (i64 ones as i32 words)
    bufs: Vec<GpuBuffer>,
    /// per graph weight (the planned ops' bind groups hold them too)
    _weights: Vec<GpuWeight>,
    stages: Vec<StagePlan>,
    host: Vec<HostBuf>,
    /// per graph buffer: its index in `host`, or NO_MIRROR
    host_of: Vec<u32>,
    /// the filler of unused readback slots (length 0: never copied)
    dummy: Readback,
}

/// What planning needs besides the context: the device buffers, weights and tables.
struct Planner<'p, 'a> {
    ctx: &'p GpuContext,
    g: &'p Graph<'a>,
    bufs: &'p [GpuBuffer],
    weights: &'p [GpuWeight],
    ropes: &'p [RopeTable],
    /// per segment list and row count (built when an op first uses it)
    segs: HashMap<(u16, usize), SegmentTable>,
    /// per index table (None: empty)
    idx: &'p [Option<IndexTable>],
}

fn unsupported(what: impl Into<String>) -> ModelError {
    ModelError::Unsupported { what: what.into() }
}

impl Planner<'_, '_> {
    fn b(&self, b: BufId) -> &GpuBuffer {
        &self.bufs[b.0 as usize]
    }
    fn w(&self, w: graph::WeightId) -> &GpuWeight {
        &self.weights[w.0 as usize]
    }

    /// The GPU ops of one graph op, each with the parameter expression of its settable start.
    fn op(&mut self, op: &Op, out: &mut Vec<(ftact_gpu::Op, Option<Expr>)>) -> Result<()> {
        let ctx = self.ctx;
        // a settable start is planned at 0 (always in range: validate checked start.max + rows.max
        // against the capacity) and set before every run; a constant one is planned as it is
        let start = |e: &Expr| if e.is_const() { (e.b as usize, None) } else { (0, Some(*e)) };
        match op {
            Op::Linear { w, b, x, y, rows } => {
                let m = rows.max;
                if m > 0 {
                    out.push((ctx.matmul_op(self.w(*w), self.b(*x), self.b(*y), m).map_err(gerr)?, None));
                    if let Some(b) = b {
                        out.push((ctx.add_bias_op(self.b(*y), self.w(*b), m).map_err(gerr)?, None));
                    }
                }
            }
            Op::Norm { kind, w, eps, x, out: o, rows } => {
                if rows.max > 0 {
                    let (x, w, o) = (self.b(*x), self.w(*w), self.b(*o));
                    let op = match kind {
                        NormKind::Rms => ctx.rmsnorm_op(x, w, *eps, o, rows.max),
                        NormKind::TimmVar => ctx.varnorm_op(x, w, *eps, o, rows.max),
                    };
                    out.push((op.map_err(gerr)?, None));
                }
            }
            Op::Rope { x, rows, heads, head_dim, pos, pos_stride, sections, rope } => {
                let m = rows.max;
                if m > 0 {
                    if *pos_stride != m {
                        return Err(unsupported(format!(
                            "positions laid out [3, pos_stride = {pos_stride}]; the GPU kernel reads them as [3, rows] with rows = {m} (planned at the row bound)"
                        )));
                    }
                    let t = &self.ropes[rope.0 as usize];
                    out.push((ctx.mrope_strided_op(self.b(x.buf), x.off, x.stride, m, *heads, *head_dim, self.b(*pos), *sections, t).map_err(gerr)?, None));
                }
            }
            Op::KvAppend { k, v, kc, vc, rows, kv_heads, head_dim, cap, start: s } => {
                let m = rows.max;
                if m > 0 {
                    let (s0, e) = start(s);
                    let (k, v, kc, vc) = (self.b(*k), self.b(*v), self.b(*kc), self.b(*vc));
                    out.push((ctx.kv_append_split_op(k, v, 0, 0, kv_heads * head_dim, m, kc, vc, *kv_heads, *head_dim, *cap, s0).map_err(gerr)?, e));
                }
            }
            Op::Attention { q, kc, vc, out: o, rows, heads, kv_heads, head_dim, cap, start: s } => {
                let m = rows.max;
                if m > 0 {
                    let (s0, e) = start(s);
                    let shape = AttentionShape { m, n_heads: *heads, kv_heads: *kv_heads, head_dim: *head_dim, cap: *cap };
                    out.push((ctx.attention_op(self.b(*q), self.b(*kc), self.b(*vc), self.b(*o), shape, s0).map_err(gerr)?, e));
                }
            }
            Op::AttentionFull { q, k, v, out: o, m, n, heads, head_dim } => {
                if *m > 0 && *n > 0 {
                    let a = self.full(q, k, v, *m, *n, *heads, *head_dim)?;
                    out.push((ctx.attention_full_op(a, self.b(*o)).map_err(gerr)?, None));
                }
            }
            Op::AttentionSegments { q, k, v, out: o, rows, heads, head_dim, segs } => {
                if *rows > 0 {
                    let key = (segs.0, *rows);
                    if !self.segs.contains_key(&key) {
                        // empty segments attend to nothing; the rest must partition 0..rows
                        let list: Vec<(usize, usize)> = self.g.segs[segs.0 as usize].iter().filter(|s| s.len > 0).map(|s| (s.start, s.len)).collect();
                        let t = ctx
                            .segment_table(&list, *rows)
                            .map_err(|e| unsupported(format!("segment list {}: {e} (the GPU kernel needs consecutive segments covering every row)", segs.0)))?;
                        self.segs.insert(key, t);
                    }
                    let a = self.full(q, k, v, *rows, *rows, *heads, *head_dim)?;
                    out.push((ctx.attention_segments_op(a, &self.segs[&key], self.b(*o)).map_err(gerr)?, None));
                }
            }
            Op::Add { y, x, len } => {
                if len.max > 0 {
                    out.push((ctx.add_op(self.b(*y), self.b(*x), len.max).map_err(gerr)?, None));
                }
            }
            Op::AddWeight { y, w } => {
                // y[..w.len] += w: one "row" of the weight's whole length
                if self.w(*w).cols > 0 {
                    out.push((ctx.add_bias_op(self.b(*y), self.w(*w), 1).map_err(gerr)?, None));
                }
            }
            Op::Act { act, x, len } => {
                if len.max > 0 {
                    let a = match act {
                        graph::Act::Silu => ftact_gpu::Act::Silu,
                        graph::Act::Sigmoid => ftact_gpu::Act::Sigmoid,
                        graph::Act::Relu => ftact_gpu::Act::Relu,
                        graph::Act::GeluErf => ftact_gpu::Act::GeluErf,
                        graph::Act::GeluTanh => ftact_gpu::Act::GeluTanh,
                    };
                    out.push((ctx.act_op(a, self.b(*x), len.max).map_err(gerr)?, None));
                }
            }
            Op::SiluMul { gate, up, len } => {
                if len.max > 0 {
                    out.push((ctx.silu_mul_op(self.b(*gate), self.b(*up), len.max).map_err(gerr)?, None));
                }
            }
            Op::Copy { src, src_off, dst, dst_off, len } => {
                if *len > 0 {
                    let (s, d) = (self.b(*src), self.b(*dst));
                    let planned = match (src_off.is_const(), dst_off.is_const()) {
                        (true, true) => (ctx.copy_op(s, src_off.b as usize, d, dst_off.b as usize, *len), None),
                        (false, true) => (ctx.copy_op(s, 0, d, dst_off.b as usize, *len), Some(*src_off)),
                        (true, false) => (ctx.copy_to_op(s, src_off.b as usize, d, 0, *len), Some(*dst_off)),
                        (false, false) => {
                            return Err(unsupported("source and destination offsets both depend on parameters; a GPU copy has one settable offset"));
                        }
                    };
                    out.push((planned.0.map_err(gerr)?, planned.1));
                }
            }
            Op::GatherRows { src, dst, idx, width } => {
                // an empty table gathers nothing
                if let (Some(t), true) = (&self.idx[idx.0 as usize], *width > 0) {
                    out.push((ctx.gather_rows_op(self.b(*src), t, *width, self.b(*dst)).map_err(gerr)?, None));
                }
            }
            Op::AdaptorIn { x, mask, mask_off, dst, rows, width } => {
                if rows * width > 0 {
                    out.push((ctx.adaptor_in_op(self.b(*x), self.b(*mask), *mask_off, self.b(*dst), *rows, *width).map_err(gerr)?, None));
                }
            }
            Op::SamplerStep { sampler, step, x, out: o, hist } => {
                let s = &self.g.samplers[sampler.0 as usize];
                let (kind, eps, clip, c) = s.device_step(*step);
                let st = ftact_gpu::SamplerStep { kind, eps, clip, c };
                out.push((ctx.sampler_step_op(self.b(*x), self.b(*o), self.b(*hist), s.len(), st).map_err(gerr)?, None));
            }
        }
        Ok(())
    }

    /// A non-causal attention's operands (one row stride for keys and values on the GPU).
    #[allow(clippy::too_many_arguments)]
    fn full<'s>(&'s self, q: &Strided, k: &Strided, v: &Strided, m: usize, n: usize, heads: usize, head_dim: usize) -> Result<ftact_gpu::AttentionFull<'s>> {
        if k.stride != v.stride {
            return Err(unsupported(format!("key rows {} and value rows {} floats apart; the GPU kernel takes one key/value row stride", k.stride, v.stride)));
        }
        Ok(ftact_gpu::AttentionFull {
            q: self.b(q.buf),
            q_off: q.off,
            q_stride: q.stride,
            m,
            k: self.b(k.buf),
            k_off: k.off,
            v: self.b(v.buf),
            v_off: v.off,
            kv_stride: k.stride,
            n,
            heads,
            head_dim,
        })
    }
}

/// i64 values as the device's i32 words (positions), or the first that does not fit.
fn to_i32(v: &[i64], out: &mut [i32]) -> std::result::Result<(), (usize, i64)> {
    for (i, (w, &x)) in out.iter_mut().zip(v).enumerate() {
        *w = i32::try_from(x).map_err(|_| (i, x))?;
    }
    Ok(())
}

impl<'a> WgpuExec<'a> {
    /// Opens the best adapter on a device context of its own (`GpuContext::new`) and compiles
    /// `g` on it. No adapter (or no device) is [`ModelError::Backend`], saying so.
    pub fn new(g: Graph<'a>) -> Result<WgpuExec<'a>> {
        // GpuError::NoAdapter says "no GPU adapter found (backends tried: ...)" and how to get one
        let ctx = GpuContext::new().map_err(|e| ModelError::device("FTACT_BACKEND_WGPU (the wgpu executor)", e))?;
        WgpuExec::with_context(Arc::new(ctx), g)
    }

    /// Compiles `g` on `ctx` (which other executors may share): validates it, uploads its
    /// weights and constants, creates every buffer, table, planned op, readback and host mirror,
    /// and waits for the uploads (see the module header).
    pub fn with_context(ctx: Arc<GpuContext>, g: Graph<'a>) -> Result<WgpuExec<'a>> {
        g.validate()?;
        for b in &g.bufs {
            if b.host_read && b.dtype == DType::I64 {
                return Err(unsupported(format!("wgpu executor: buffer `{}` is an i64 buffer read back by the host (only f32 buffers are read back)", b.name)));
            }
        }
        let mut weights = Vec::with_capacity(g.weights.len());
        for (i, w) in g.weights.iter().enumerate() {
            let (wtype, kind) = match w {
                Weight::Mat(m) => (m.wtype, "matrix"),
                Weight::Vec(v) => (v.wtype, "vector"),
            };
            let label = g.labels.get(i).cloned().unwrap_or_else(|| format!("weight {i}"));
            let gw = match w {
                Weight::Mat(m) => ctx.upload_weight(&label, m.bytes, m.wtype, m.rows, m.cols),
                Weight::Vec(v) => ctx.upload_vector(&label, v.bytes, v.wtype, v.len),
            };
            weights.push(gw.map_err(|e| match e {
                e @ ftact_gpu::GpuError::WeightType { .. } => unsupported(format!("wgpu executor: {e} ({label}, a {} {kind})", wtype.name())),
                e => gerr(e),
            })?);
        }
        let mut bufs = Vec::with_capacity(g.bufs.len());
        for b in &g.bufs {
            let t = ctx.tensor(&b.name, b.len.max(1)).map_err(gerr)?;
            match (b.dtype, &b.init) {
                (DType::F32, Init::F32(v)) => ctx.write(&t, v).map_err(gerr)?,
                (DType::I64, Init::I64(v)) => {
                    let mut w = vec![0i32; v.len()];
                    to_i32(v, &mut w)
                        .map_err(|(i, x)| unsupported(format!("wgpu executor: constant `{}`[{i}] = {x} does not fit the device's i32 positions", b.name)))?;
                    ctx.write_i32(&t, &w).map_err(gerr)?;
                }
                // zero-initialised (a mismatched init is zero, as on the CPU)
                _ => {}
            }
            bufs.push(t);
        }
        let ropes = g.ropes.iter().map(|r| ctx.rope_table(&r.inv_freq, r.max_pos)).collect::<std::result::Result<Vec<_>, _>>().map_err(gerr)?;
        let idx = g
            .indices
            .iter()
            .map(|ix| if ix.is_empty() { Ok(None) } else { ctx.index_table(ix).map(Some) })
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(gerr)?;
        let mut stages = Vec::with_capacity(g.stages.len());
        {
            let mut p = Planner { ctx: &ctx, g: &g, bufs: &bufs, weights: &weights, ropes: &ropes, segs: HashMap::new(), idx: &idx };
            let mut planned = Vec::new();
            for st in &g.stages {
                let mut plan = StagePlan { ops: Vec::with_capacity(st.ops.len()), starts: Vec::new() };
                for (i, op) in st.ops.iter().enumerate() {
                    planned.clear();
                    p.op(op, &mut planned).map_err(|e| {
                        let at = |what: String| format!("wgpu executor: stage `{}` op {i} ({op:?}): {what}", st.name);
                        match e {
                            ModelError::Unsupported { what } => ModelError::Unsupported { what: at(what) },
                            ModelError::Backend { what } => ModelError::Backend { what: at(what) },
                            e => e,
                        }
                    })?;
                    for (gop, expr) in planned.drain(..) {
                        if let Some(expr) = expr {
                            plan.starts.push(Start { op: plan.ops.len(), expr, last: usize::MAX });
                        }
                        plan.ops.push(gop);
                    }
                }
                stages.push(plan);
            }
        }
        let mut host = Vec::new();
        let mut host_of = vec![NO_MIRROR; g.bufs.len()];
        for (i, b) in g.bufs.iter().enumerate() {
            if !(b.host_write || b.host_read) {
                continue;
            }
            let m = match b.dtype {
                DType::F32 => {
                    let v = match &b.init {
                        Init::F32(v) => v.clone(),
                        _ => vec![0.0; b.len],
                    };
                    let rb = if b.host_read { Some(ctx.readback(&bufs[i], b.len).map_err(gerr)?) } else { None };
                    Mirror::F32 { v, rb }
                }
                DType::I64 => {
                    let v = match &b.init {
                        Init::I64(v) => v.clone(),
                        _ => vec![0; b.len],
                    };
                    Mirror::I64 { words: vec![0; v.len()], v }
                }
            };
            host_of[i] = host.len() as u32;
            host.push(HostBuf { buf: BufId(i as u32), dirty: false, m });
        }
        let dummy = ctx.readback(&ctx.tensor("readback slot filler", 1).map_err(gerr)?, 0).map_err(gerr)?;
        // The uploads are queued: wait for them, so that a model that does not fit the device
        // (out of memory, any device error) is refused here, not at the first run.
        ctx.wait().map_err(|e| {
            let mb = weights.iter().map(|w| w.bytes()).sum::<u64>() as f64 / 1e6;
            ModelError::Backend {
                what: format!("wgpu executor: uploading {mb:.1} MB of weights to {} failed (does the model fit the device?): {e}", ctx.report().name),
            }
        })?;
        Ok(WgpuExec { g, ctx, bufs, _weights: weights, stages, host, host_of, dummy })
    }

    /// The device context (shared with whoever else holds it).
    pub fn context(&self) -> &Arc<GpuContext> {
        &self.ctx
    }

    /// The host mirror of buffer `b`, if it has one.
    fn mirror(&self, b: BufId) -> Option<&Mirror> {
        match self.host_of.get(b.0 as usize) {
            Some(&i) if i != NO_MIRROR => Some(&self.host[i as usize].m),
            _ => None,
        }
    }

    /// The mirror of `b` when it holds `dtype` values, marked written (uploaded by the next run).
    fn written(&mut self, b: BufId, dtype: DType) -> Option<&mut Mirror> {
        let h = &mut self.host[*self.host_of.get(b.0 as usize).filter(|&&i| i != NO_MIRROR)? as usize];
        let f32 = matches!(h.m, Mirror::F32 { .. });
        if f32 != (dtype == DType::F32) {
            return None;
        }
        h.dirty = true;
        Some(&mut h.m)
    }

    /// Uploads every mirror written since the last run.
    fn upload(&mut self) -> Result<()> {
        for h in self.host.iter_mut().filter(|h| h.dirty) {
            let dev = &self.bufs[h.buf.0 as usize];
            match &mut h.m {
                Mirror::F32 { v, .. } => self.ctx.write(dev, v).map_err(gerr)?,
                Mirror::I64 { v, words } => {
                    if let Err((i, x)) = to_i32(v, words) {
                        let name = &self.g.bufs[h.buf.0 as usize].name;
                        return Err(ModelError::input(format!("wgpu executor: `{name}`[{i}] = {x} does not fit the device's i32 positions")));
                    }
                    self.ctx.write_i32(dev, words).map_err(gerr)?;
                }
            }
            h.dirty = false;
        }
        Ok(())
    }
}

impl HostIo for WgpuExec<'_> {
    fn f32_mut(&mut self, b: BufId) -> &mut [f32] {
        match self.written(b, DType::F32) {
            Some(Mirror::F32 { v, .. }) => v,
            _ => &mut [],
        }
    }
    fn i64_mut(&mut self, b: BufId) -> &mut [i64] {
        match self.written(b, DType::I64) {
            Some(Mirror::I64 { v, .. }) => v,
            _ => &mut [],
        }
    }
    fn f32(&self, b: BufId) -> &[f32] {
        match self.mirror(b) {
            Some(Mirror::F32 { v, .. }) => v,
            _ => &[],
        }
    }
}

impl Executor for WgpuExec<'_> {
    fn run(&mut self, s: StageId, params: &[usize], reads: &[BufId]) -> Result<()> {
        self.g.check_params(params)?;
        let si = s.0 as usize;
        if si >= self.stages.len() {
            return Err(ModelError::input(format!("no stage {si}")));
        }
        for &b in reads {
            if !matches!(self.mirror(b), Some(Mirror::F32 { rb: Some(_), .. })) {
                let name = self.g.bufs.get(b.0 as usize).map_or("?", |b| b.name.as_str());
                return Err(ModelError::input(format!("wgpu executor: buffer {} (`{name}`) is read back but the graph does not mark it host_read", b.0)));
            }
        }
        self.upload()?;
        let WgpuExec { ctx, stages, host, dummy, .. } = self;
        let StagePlan { ops, starts } = &mut stages[si];
        for st in starts.iter_mut() {
            let v = st.expr.eval(params);
            if v != st.last {
                ops[st.op].set_start(v).map_err(|e| ModelError::input(format!("wgpu executor: {e}")))?;
                st.last = v;
            }
        }
        // One submission with the stage's ops and (up to READ_CHUNK of) its readbacks.
        let dummy: &Readback = dummy;
        let mut slots: [(&Readback, &mut [f32]); READ_CHUNK] = std::array::from_fn(|_| (dummy, &mut [][..]));
        let (mut n, mut sent) = (0usize, false);
        for h in host.iter_mut() {
            let Mirror::F32 { v, rb: Some(rb) } = &mut h.m else { continue };
            if !reads.contains(&h.buf) {
                continue;
            }
            slots[n] = (&*rb, &mut v[..]);
            n += 1;
            if n == READ_CHUNK {
                let list = if sent { &ops[..0] } else { &ops[..] };
                ctx.run_list_and_read(list, &mut slots[..n]).map_err(gerr)?;
                (n, sent) = (0, true);
            }
        }
        if n > 0 || !sent {
            let list = if sent { &ops[..0] } else { &ops[..] };
            ctx.run_list_and_read(list, &mut slots[..n]).map_err(gerr)?;
            if n == 0 {
                // nothing read back: the submission was not waited for
                ctx.wait().map_err(gerr)?;
            }
        }
        Ok(())
    }

    fn describe(&self) -> String {
        let r = self.ctx.report();
        format!("wgpu {} ({}, {})", r.name, r.backend, r.device_type)
    }

    fn host_bytes(&self) -> usize {
        self.host
            .iter()
            .map(|h| match &h.m {
                Mirror::F32 { v, .. } => 4 * v.capacity(),
                Mirror::I64 { v, words } => 8 * v.capacity() + 4 * words.capacity(),
            })
            .sum()
    }
}
