//! The CPU executor: runs a graph's ops with ftact-kernels (run-time dispatched SIMD matmuls,
//! the scalar reference ops) on a persistent thread pool. Compiling a graph allocates one
//! arena for all its buffers (f32 and i64), the attention score rows of the widest attention
//! for every pool thread and the samplers' state; a run allocates nothing.
//!
//! Aliasing: ops are handed slices of the arena. `Graph::validate` (run at compile) guarantees
//! that an op never reads and writes the same buffer except through one `&mut` (in-place ops),
//! and buffers are disjoint ranges of the arena, so the slices one op receives never overlap;
//! [`Arena::r`] / [`Arena::w`] are the only `unsafe` here.
//!
//! Rotary tables: every q and k of a stage rotates by the same positions, so the first `Rope` op
//! of a stage run with a given (frequencies, positions) pair computes the cos / sin table
//! ([`ops::mrope_table`], sized at compile for the largest row count) and the others reuse it
//! ([`ops::mrope_apply`]: the same values bit for bit). Valid because no op writes an i64 buffer
//! (the arena has no i64 write access inside a run): positions change only through the host,
//! between runs.
//!
//! Profiling: with `FTACT_PROFILE_OPS` set in the environment when a graph is compiled, every
//! op is timed (per stage and op kind; matmuls by row count, with their GFLOP/s) and the totals
//! are printed to stderr when the executor is dropped. Off, it costs one branch per run.

use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{ops, Kernels};
use ftact_model::config::NormKind;
use ftact_model::graph::{Act, BufId, DType, Graph, HostIo, Init, Op, RopeId, StageId, Strided, Weight, WeightId};
use ftact_model::sampler::Sampler;
use ftact_model::{ModelError, Result};

use super::Executor;

/// Compute resources: the resolved kernel table and the worker pool.
pub struct Ctx {
    pub kernels: Kernels,
    pub pool: ThreadPool,
}

impl Ctx {
    /// `threads` workers (0: one per core).
    pub fn new(threads: usize) -> Ctx {
        Ctx { kernels: Kernels::detect(), pool: ThreadPool::new(threads) }
    }

    /// The same with the q8_0 matmuls on `act`.
    pub fn with_activations(self, act: ftact_kernels::Activations) -> Ctx {
        Ctx { kernels: self.kernels.with_activations(act), ..self }
    }
}

/// Every buffer of a graph in two allocations.
struct Arena {
    f: Vec<f32>,                    // f32 buffers back to back
    i: Vec<i64>,                    // i64 buffers back to back
    at: Vec<(DType, usize, usize)>, // per buffer: element type, offset, length
}

impl Arena {
    /// Buffer `b` to read.
    #[inline]
    fn r(&self, b: BufId) -> &[f32] {
        let (_, o, n) = self.at[b.0 as usize];
        &self.f[o..o + n]
    }
    /// Buffer `b` to write while other buffers of the same op are read.
    #[inline]
    #[allow(clippy::mut_from_ref)]
    fn w(&self, b: BufId) -> &mut [f32] {
        let (_, o, n) = self.at[b.0 as usize];
        assert!(o + n <= self.f.len());
        // SAFETY: in range (checked above); see the module header: within one op a written
        // buffer is never read or written through another slice (Graph::validate, run at
        // compile), buffers are disjoint ranges, and no slice outlives the op that asked for it.
        unsafe { std::slice::from_raw_parts_mut(self.f.as_ptr().add(o) as *mut f32, n) }
    }
    fn ri(&self, b: BufId) -> &[i64] {
        let (_, o, n) = self.at[b.0 as usize];
        &self.i[o..o + n]
    }
    fn strided(&self, s: &Strided) -> &[f32] {
        &self.r(s.buf)[s.off..]
    }
}

/// What makes two Rope ops rotate by the same angles: frequencies, positions buffer and stride,
/// M-RoPE sections, head_dim.
type RopeKey = (RopeId, BufId, usize, [usize; 3], usize);

/// The cos / sin table of the Rope ops that share a [`RopeKey`] (module header).
struct RopeTab {
    key: RopeKey,
    run: u64,        // the stage run it was computed in (0: never)
    rows: usize,     // rows computed in that run
    table: Vec<f32>, // f32 [largest rows of its ops, 2, head_dim/2] (cos, then sin)
}

/// What ops write besides the arena.
struct Scratch {
    scores: Vec<f32>, // f32 [threads, widest attention's scratch] (a score row, or Q_h, K_h, Vᵀ and S)
    samplers: Vec<Sampler>,
    ropes: Vec<RopeTab>,
    run: u64, // stage runs so far
}

/// A graph compiled for the CPU.
pub struct CpuExec<'a> {
    g: Graph<'a>,
    ctx: Ctx,
    arena: Arena,
    sc: Scratch,
    /// with FTACT_PROFILE_OPS: per stage × op kind (calls, seconds, matmul flops)
    prof: Option<Vec<(u64, f64, f64)>>,
}

/// Op kinds of the profile; matmuls split by row count (decode, tens of rows, many).
const KINDS: [&str; 17] = [
    "linear m=1",
    "linear m=2..31",
    "linear m>=32",
    "norm",
    "rope",
    "kv_append",
    "attention (cache)",
    "attention (full)",
    "attention (segments)",
    "add",
    "add_weight",
    "activation",
    "silu_mul",
    "copy",
    "gather_rows",
    "adaptor_in",
    "sampler_step",
];

/// The profile bucket of `op` and its matmul flops.
fn kind(g: &Graph, op: &Op, params: &[usize]) -> (usize, f64) {
    match op {
        Op::Linear { w, rows, .. } => {
            let m = rows.eval(params);
            let (n, k) = match g.weights[w.0 as usize] {
                Weight::Mat(wm) => (wm.rows, wm.cols),
                Weight::Vec(_) => (0, 0),
            };
            (
                if m <= 1 {
                    0
                } else if m < 32 {
                    1
                } else {
                    2
                },
                2.0 * (m * n * k) as f64,
            )
        }
        Op::Norm { .. } => (3, 0.0),
        Op::Rope { .. } => (4, 0.0),
        Op::KvAppend { .. } => (5, 0.0),
        Op::Attention { .. } => (6, 0.0),
        Op::AttentionFull { .. } => (7, 0.0),
        Op::AttentionSegments { .. } => (8, 0.0),
        Op::Add { .. } => (9, 0.0),
        Op::AddWeight { .. } => (10, 0.0),
        Op::Act { .. } => (11, 0.0),
        Op::SiluMul { .. } => (12, 0.0),
        Op::Copy { .. } => (13, 0.0),
        Op::GatherRows { .. } => (14, 0.0),
        Op::AdaptorIn { .. } => (15, 0.0),
        Op::SamplerStep { .. } => (16, 0.0),
    }
}

impl Drop for CpuExec<'_> {
    fn drop(&mut self) {
        let Some(p) = &self.prof else { return };
        let mut out = String::from("ftact op profile (CPU executor):\n");
        for (si, st) in self.g.stages.iter().enumerate() {
            let rows = &p[si * KINDS.len()..(si + 1) * KINDS.len()];
            let total: f64 = rows.iter().map(|r| r.1).sum();
            if total == 0.0 {
                continue;
            }
            out += &format!("  stage {:<10} {:>10.1} ms\n", st.name, total * 1e3);
            for (k, &(n, t, fl)) in rows.iter().enumerate() {
                if n > 0 {
                    let gf = if fl > 0.0 { format!("{:>8.1} GFLOP/s", fl / t / 1e9) } else { String::new() };
                    out += &format!("    {:<22} {:>8} calls {:>10.2} ms {:>5.1}% {gf}\n", KINDS[k], n, t * 1e3, 100.0 * t / total);
                }
            }
        }
        eprint!("{out}");
    }
}

impl<'a> CpuExec<'a> {
    /// Validates `g` and allocates everything its stages use, on `threads` workers.
    pub fn new(g: Graph<'a>, threads: usize) -> Result<CpuExec<'a>> {
        CpuExec::with_ctx(g, Ctx::new(threads))
    }

    /// [`CpuExec::new`] on given kernels and pool (tests pin the scalar reference kernels).
    pub fn with_ctx(mut g: Graph<'a>, ctx: Ctx) -> Result<CpuExec<'a>> {
        g.validate()?;
        let (nf, ni) = g.elements();
        let mut f = Vec::new();
        let mut i = Vec::new();
        f.try_reserve_exact(nf).map_err(|_| ModelError::Unsupported { what: format!("cpu executor: {nf} f32 activations do not fit in memory") })?;
        i.try_reserve_exact(ni).map_err(|_| ModelError::Unsupported { what: format!("cpu executor: {ni} positions do not fit in memory") })?;
        let mut at = Vec::with_capacity(g.bufs.len());
        for b in &g.bufs {
            match (b.dtype, &b.init) {
                (DType::F32, init) => {
                    at.push((DType::F32, f.len(), b.len));
                    match init {
                        Init::F32(v) => f.extend_from_slice(v),
                        _ => f.resize(f.len() + b.len, 0.0),
                    }
                }
                (DType::I64, init) => {
                    at.push((DType::I64, i.len(), b.len));
                    match init {
                        Init::I64(v) => i.extend_from_slice(v),
                        _ => i.resize(i.len() + b.len, 0),
                    }
                }
            }
        }
        let mut widest = 0usize; // scratch floats per thread of the widest attention
        for st in &g.stages {
            for op in &st.ops {
                widest = widest.max(match op {
                    Op::Attention { cap, rows, head_dim, .. } => Kernels::attention_scratch(rows.max, *cap, *head_dim),
                    Op::AttentionFull { m, n, head_dim, .. } => Kernels::attention_full_scratch(*m, *n, *head_dim),
                    Op::AttentionSegments { segs, head_dim, .. } => {
                        g.segs[segs.0 as usize].iter().map(|s| Kernels::attention_full_scratch(s.len, s.len, *head_dim)).max().unwrap_or(0)
                    }
                    _ => 0,
                });
            }
        }
        let scores = vec![0f32; ctx.pool.n_threads().max(1) * widest];
        let samplers = std::mem::take(&mut g.samplers);
        let mut ropes: Vec<RopeTab> = Vec::new();
        for op in g.stages.iter().flat_map(|st| &st.ops) {
            if let Op::Rope { rows, head_dim, pos, pos_stride, sections, rope, .. } = *op {
                let need = rows.max * head_dim;
                let key = (rope, pos, pos_stride, sections, head_dim);
                match ropes.iter_mut().find(|t| t.key == key) {
                    Some(t) if t.table.len() < need => t.table.resize(need, 0.0),
                    Some(_) => {}
                    None => ropes.push(RopeTab { key, run: 0, rows: 0, table: vec![0.0; need] }),
                }
            }
        }
        let prof = std::env::var_os("FTACT_PROFILE_OPS").map(|_| vec![(0u64, 0f64, 0f64); g.stages.len() * KINDS.len()]);
        Ok(CpuExec { g, ctx, arena: Arena { f, i, at }, sc: Scratch { scores, samplers, ropes, run: 0 }, prof })
    }

    pub fn ctx(&self) -> &Ctx {
        &self.ctx
    }
}

/// One op (the graph was validated at compile: weights have the kinds and buffers the extents
/// the op needs).
fn exec(g: &Graph, ctx: &Ctx, a: &Arena, sc: &mut Scratch, op: &Op, params: &[usize]) {
    {
        let scores = &mut sc.scores[..];
        let ew = ctx.kernels.elementwise();
        let mat = |w: WeightId| match g.weights[w.0 as usize] {
            Weight::Mat(m) => m,
            Weight::Vec(_) => unreachable!("validated: a matrix"),
        };
        let vec = |w: WeightId| match g.weights[w.0 as usize] {
            Weight::Vec(v) => v,
            Weight::Mat(_) => unreachable!("validated: a vector"),
        };
        match op {
            Op::Linear { w, b, x, y, rows } => {
                let (wm, m) = (mat(*w), rows.eval(params));
                let y = &mut a.w(*y)[..m * wm.rows];
                ctx.kernels.matmul(&ctx.pool, &a.r(*x)[..m * wm.cols], m, wm, y);
                if let Some(b) = b {
                    ops::add_bias(y, vec(*b));
                }
            }
            Op::Norm { kind, w, eps, x, out, rows } => {
                let (wv, m) = (vec(*w), rows.eval(params));
                let n = m * wv.len;
                match kind {
                    NormKind::Rms => (ew.rmsnorm)(&a.r(*x)[..n], wv, *eps, &mut a.w(*out)[..n]),
                    NormKind::TimmVar => (ew.varnorm)(&a.r(*x)[..n], wv, *eps, &mut a.w(*out)[..n]),
                }
            }
            Op::Rope { x, rows, heads, head_dim, pos, pos_stride, sections, rope } => {
                let m = rows.eval(params);
                let key = (*rope, *pos, *pos_stride, *sections, *head_dim);
                let xs = &mut a.w(x.buf)[x.off..];
                match sc.ropes.iter_mut().find(|t| t.key == key) {
                    Some(t) => {
                        if t.run != sc.run || t.rows < m {
                            let inv = &g.ropes[rope.0 as usize].inv_freq;
                            ops::mrope_table(m, *head_dim, a.ri(*pos), *pos_stride, *sections, inv, &mut t.table);
                            (t.run, t.rows) = (sc.run, m);
                        }
                        ops::mrope_apply(xs, x.stride, m, *heads, *head_dim, &t.table);
                    }
                    // unreachable: compile made a table for every Rope op
                    None => ops::mrope_strided(xs, x.stride, m, *heads, *head_dim, a.ri(*pos), *pos_stride, *sections, &g.ropes[rope.0 as usize].inv_freq),
                }
            }
            Op::KvAppend { k, v, kc, vc, rows, kv_heads, head_dim, cap, start } => {
                let (m, s0, hd) = (rows.eval(params), start.eval(params), *head_dim);
                let (kr, vr, kcw, vcw) = (a.r(*k), a.r(*v), a.w(*kc), a.w(*vc));
                // k, v: [m, kv_heads, hd] → cache [kv_heads, cap, hd]
                for r in 0..m {
                    for h in 0..*kv_heads {
                        let src = (r * kv_heads + h) * hd;
                        let dst = (h * cap + s0 + r) * hd;
                        kcw[dst..dst + hd].copy_from_slice(&kr[src..src + hd]);
                        vcw[dst..dst + hd].copy_from_slice(&vr[src..src + hd]);
                    }
                }
            }
            Op::Attention { q, kc, vc, out, rows, heads, kv_heads, head_dim, cap, start } => {
                let (m, s0) = (rows.eval(params), start.eval(params));
                let w = heads * head_dim;
                ctx.kernels.attention(
                    &ctx.pool,
                    &a.r(*q)[..m * w],
                    m,
                    *heads,
                    *kv_heads,
                    *head_dim,
                    a.r(*kc),
                    a.r(*vc),
                    *cap,
                    s0,
                    scores,
                    &mut a.w(*out)[..m * w],
                );
            }
            Op::AttentionFull { q, k, v, out, m, n, heads, head_dim } => {
                ctx.kernels.attention_full(
                    &ctx.pool,
                    a.strided(q),
                    q.stride,
                    *m,
                    a.strided(k),
                    a.strided(v),
                    k.stride,
                    *n,
                    *heads,
                    *head_dim,
                    scores,
                    a.w(*out),
                );
            }
            Op::AttentionSegments { q, k, v, out, heads, head_dim, segs, .. } => {
                let w = heads * head_dim;
                let (qs, ks, vs, o) = (a.strided(q), a.strided(k), a.strided(v), a.w(*out));
                for sg in &g.segs[segs.0 as usize] {
                    let (s0, n) = (sg.start, sg.len);
                    ctx.kernels.attention_full(
                        &ctx.pool,
                        &qs[s0 * q.stride..],
                        q.stride,
                        n,
                        &ks[s0 * k.stride..],
                        &vs[s0 * v.stride..],
                        k.stride,
                        n,
                        *heads,
                        *head_dim,
                        scores,
                        &mut o[s0 * w..(s0 + n) * w],
                    );
                }
            }
            Op::Add { y, x, len } => {
                let n = len.eval(params);
                ops::add_into(&mut a.w(*y)[..n], &a.r(*x)[..n]);
            }
            Op::AddWeight { y, w } => {
                let wv = vec(*w);
                for (i, yv) in a.w(*y)[..wv.len].iter_mut().enumerate() {
                    *yv += wv.get(i);
                }
            }
            Op::Act { act, x, len } => {
                let x = &mut a.w(*x)[..len.eval(params)];
                let f: fn(&mut [f32]) = match act {
                    Act::Silu => ew.silu,
                    Act::Sigmoid => ew.sigmoid,
                    Act::Relu => ops::relu,
                    Act::GeluErf => ew.gelu_erf,
                    Act::GeluTanh => ew.gelu_tanh,
                };
                ops::map_par(&ctx.pool, x, f);
            }
            Op::SiluMul { gate, up, len } => {
                let n = len.eval(params);
                ops::silu_mul_par(&ctx.pool, &mut a.w(*gate)[..n], &a.r(*up)[..n], ew.silu_mul);
            }
            Op::Copy { src, src_off, dst, dst_off, len } => {
                let (so, d0) = (src_off.eval(params), dst_off.eval(params));
                a.w(*dst)[d0..d0 + len].copy_from_slice(&a.r(*src)[so..so + len]);
            }
            Op::GatherRows { src, dst, idx, width } => {
                let (s, d) = (a.r(*src), a.w(*dst));
                for (i, &j) in g.indices[idx.0 as usize].iter().enumerate() {
                    d[i * width..(i + 1) * width].copy_from_slice(&s[j * width..(j + 1) * width]);
                }
            }
            Op::AdaptorIn { x, mask, mask_off, dst, rows, width } => {
                let (xs, ms, d) = (a.r(*x), &a.r(*mask)[*mask_off..mask_off + width], a.w(*dst));
                for r in 0..*rows {
                    d[r * 2 * width..r * 2 * width + width].copy_from_slice(&xs[r * width..(r + 1) * width]);
                    d[r * 2 * width + width..(r + 1) * 2 * width].copy_from_slice(ms);
                }
            }
            Op::SamplerStep { sampler, step, x, out, .. } => {
                let s = &mut sc.samplers[sampler.0 as usize];
                if *step == 0 {
                    s.reset();
                }
                let n = s.len();
                s.step(*step, &a.r(*out)[..n], &mut a.w(*x)[..n]);
            }
        }
    }
}

impl HostIo for CpuExec<'_> {
    fn f32_mut(&mut self, b: BufId) -> &mut [f32] {
        let (_, o, n) = self.arena.at[b.0 as usize];
        &mut self.arena.f[o..o + n]
    }
    fn i64_mut(&mut self, b: BufId) -> &mut [i64] {
        let (_, o, n) = self.arena.at[b.0 as usize];
        &mut self.arena.i[o..o + n]
    }
    fn f32(&self, b: BufId) -> &[f32] {
        self.arena.r(b)
    }
}

impl Executor for CpuExec<'_> {
    fn run(&mut self, s: StageId, params: &[usize], _reads: &[BufId]) -> Result<()> {
        self.g.check_params(params)?;
        let st = self.g.stages.get(s.0 as usize).ok_or_else(|| ModelError::input(format!("no stage {}", s.0)))?;
        self.sc.run += 1;
        match &mut self.prof {
            None => {
                for op in &st.ops {
                    exec(&self.g, &self.ctx, &self.arena, &mut self.sc, op, params);
                }
            }
            Some(p) => {
                for op in &st.ops {
                    let t = std::time::Instant::now();
                    exec(&self.g, &self.ctx, &self.arena, &mut self.sc, op, params);
                    let (k, fl) = kind(&self.g, op, params);
                    let e = &mut p[s.0 as usize * KINDS.len() + k];
                    *e = (e.0 + 1, e.1 + t.elapsed().as_secs_f64(), e.2 + fl);
                }
            }
        }
        Ok(())
    }
    fn describe(&self) -> String {
        self.ctx.kernels.describe()
    }
    fn host_bytes(&self) -> usize {
        let ropes = self.sc.ropes.iter().map(|t| 4 * t.table.len()).sum::<usize>();
        4 * self.arena.f.len() + 8 * self.arena.i.len() + 4 * self.sc.scores.len() + self.sc.samplers.iter().map(|s| s.bytes()).sum::<usize>() + ropes
    }
}
