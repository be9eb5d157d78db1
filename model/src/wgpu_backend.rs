//! The step on the GPU (issue 7) through `ftact-gpu`: the text decoder and the plan (prefill
//! with M-RoPE over a device KV cache, the M latent one-token forwards feeding the post-norm
//! hidden state back on the device, bridge + spatial tokens in one forward, the waypoint MLP,
//! plan-KV extraction and its projection into every action block's memory) and the RDT action
//! model with its sampler (DESIGN §1.3, §1.4): the scheduler update of every step runs on the
//! device too (`sampler.wgsl`, coefficients from [`Sampler::device_step`]), so a whole act is one
//! submission that reads back only the trajectory [S+1, H, A].
//!
//! The vision encoder is `crate::wgpu_vision` (planned by the caller on this step's context, its
//! image tokens passed to [`GpuStep::plan`]). What is not on the GPU: the embedding gather (rows
//! are widened on the host from the mmap and uploaded), the M-RoPE position computation
//! (`prompt::rope_index`, integers) and the sinusoids of t (all steps, at open) and ctrl_freq
//! (256 floats computed in f64 on the host, as the CPU model does).
//!
//! Plan once, run many: [`GpuStep::new`] uploads every weight, creates every buffer (activations,
//! the KV cache, the plan memory, sampler I/O), plans every op (pipelines come from the context's
//! cache; bind groups and parameter blocks are created here) and every readback. A plan / act
//! only writes inputs, sets the per-step start positions of already planned ops
//! ([`ftact_gpu::Op::set_start`]) and submits: prefill, latents, spatial stage (one submit each),
//! the act prelude, then one submit per sampler step.
//!
//! Prompt length: ops are planned for `rows` prefill rows. A shorter prompt (L ≤ rows) is padded
//! with zero embeddings at position 0: causal attention keeps the pads out of every real row, and
//! the pads' cache entries at positions ≥ L are overwritten by the latent and spatial forwards
//! before anything attends to them. Every op whose offset depends on L (attention and KV append
//! of the latent/spatial forwards, the z_1 copy, plan-KV extraction) gets it through `set_start`.

use std::time::Instant;

use ftact_gpu::{Act, AttentionFull, AttentionShape, GpuBuffer, GpuWeight, Op, Readback, RopeTable, WFormat};
/// Re-exported so that users of this module (the CLI, tests) need no direct ftact-gpu dependency.
pub use ftact_gpu::{GpuContext, GpuError, SamplerStep};
use ftact_kernels::{ops, WMat, WVec};

use crate::action::PlanMemory;
use crate::config::{ActionConfig, Activation, Config, NormKind, WaypointOutput};
use crate::error::{ModelError, Result};
use crate::linear::Linear;
use crate::plan::{PlanTimes, Recorder};
use crate::prompt::{self, Grid};
use crate::sampler::Sampler;
use crate::Model;

/// Opens the GPU (best adapter; see `GpuContext::new`). Kept separate from [`GpuStep::new`] so
/// a caller can tell "no adapter" ([`GpuError::NoAdapter`]) from a model problem.
pub fn context() -> std::result::Result<GpuContext, GpuError> {
    GpuContext::new()
}

pub(crate) fn gerr(e: GpuError) -> ModelError {
    ModelError::Backend { what: format!("wgpu: {e}") }
}

/// `.g()`: a GPU result as a model result.
pub(crate) trait G<T> {
    fn g(self) -> Result<T>;
}
impl<T> G<T> for std::result::Result<T, GpuError> {
    fn g(self) -> Result<T> {
        self.map_err(gerr)
    }
}

pub(crate) fn wformat(name: &str, wtype: ftact_kernels::WType) -> Result<WFormat> {
    WFormat::from_name(wtype.name()).ok_or_else(|| ModelError::Unsupported { what: format!("wgpu backend: `{name}` has weight type {}", wtype.name()) })
}

/// Rows r0..r1 of a matrix view (fused weights split into their parts).
fn rows<'a>(w: WMat<'a>, r0: usize, r1: usize) -> WMat<'a> {
    let rb = w.wtype.row_bytes(w.cols);
    WMat { bytes: &w.bytes[r0 * rb..r1 * rb], wtype: w.wtype, rows: r1 - r0, cols: w.cols }
}

/// Elements e0..e1 of a vector view (element formats only; vectors are never q8_0).
fn elems<'a>(v: WVec<'a>, e0: usize, e1: usize) -> WVec<'a> {
    let s = v.wtype.row_bytes(1);
    WVec { bytes: &v.bytes[e0 * s..e1 * s], wtype: v.wtype, len: e1 - e0 }
}

use crate::action::sinusoid;

/// Uploads weights and plans ops into one list; keeps every weight alive.
pub(crate) struct Builder<'c> {
    pub(crate) ctx: &'c GpuContext,
    pub(crate) weights: Vec<GpuWeight>,
}

impl Builder<'_> {
    pub(crate) fn mat(&mut self, name: &str, w: WMat) -> Result<usize> {
        let f = wformat(name, w.wtype)?;
        let g = self.ctx.upload_weight(name, w.bytes, f, w.rows, w.cols).g()?;
        self.weights.push(g);
        Ok(self.weights.len() - 1)
    }
    pub(crate) fn vec(&mut self, name: &str, v: WVec) -> Result<usize> {
        let f = wformat(name, v.wtype)?;
        let g = self.ctx.upload_vector(name, v.bytes, f, v.len).g()?;
        self.weights.push(g);
        Ok(self.weights.len() - 1)
    }
    /// A Linear as (weight, bias) handles.
    pub(crate) fn lin(&mut self, name: &str, l: &Linear) -> Result<(usize, Option<usize>)> {
        let w = self.mat(&format!("{name}.weight"), l.weight)?;
        let b = match l.bias {
            Some(b) => Some(self.vec(&format!("{name}.bias"), b)?),
            None => None,
        };
        Ok((w, b))
    }
    pub(crate) fn tensor(&self, label: &str, len: usize) -> Result<GpuBuffer> {
        self.ctx.tensor(label, len.max(1)).g()
    }
    /// y[m, n] = x · Wᵀ (+ b)
    pub(crate) fn linear(&self, ops: &mut Vec<Op>, l: (usize, Option<usize>), x: &GpuBuffer, y: &GpuBuffer, m: usize) -> Result<()> {
        ops.push(self.ctx.matmul_op(&self.weights[l.0], x, y, m).g()?);
        if let Some(b) = l.1 {
            ops.push(self.ctx.add_bias_op(y, &self.weights[b], m).g()?);
        }
        Ok(())
    }
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn norm(&self, ops: &mut Vec<Op>, kind: NormKind, x: &GpuBuffer, w: usize, eps: f32, out: &GpuBuffer, m: usize) -> Result<()> {
        let w = &self.weights[w];
        ops.push(
            match kind {
                NormKind::Rms => self.ctx.rmsnorm_op(x, w, eps, out, m),
                NormKind::TimmVar => self.ctx.varnorm_op(x, w, eps, out, m),
            }
            .g()?,
        );
        Ok(())
    }
}

/// One text decoder layer's weights (handles into `Builder::weights`).
struct GLayer {
    ln1: usize,
    ln2: usize,
    q: (usize, Option<usize>),
    k: (usize, Option<usize>),
    v: (usize, Option<usize>),
    o: (usize, Option<usize>),
    gate: (usize, Option<usize>),
    up: (usize, Option<usize>),
    down: (usize, Option<usize>),
}

/// The decoder's device buffers, shared by the prefill, latent and spatial forwards.
struct TextBufs {
    x: GpuBuffer,       // f32 [rows, d]  input embeddings, then the residual stream
    out: GpuBuffer,     // f32 [rows, d]  post-norm hidden states of the last forward
    h: GpuBuffer,       // f32 [rows, d]  normed input of a sub-block / o_proj, down_proj output
    q: GpuBuffer,       // f32 [rows, heads*hd]
    k: GpuBuffer,       // f32 [rows, kv_heads*hd]
    v: GpuBuffer,       // f32 [rows, kv_heads*hd]
    att: GpuBuffer,     // f32 [rows, heads*hd]
    gate: GpuBuffer,    // f32 [rows, ffn]
    up: GpuBuffer,      // f32 [rows, ffn]
    kc: Vec<GpuBuffer>, // per layer f32 [kv_heads, cap, hd] (post-RoPE keys)
    vc: Vec<GpuBuffer>, // per layer f32 [kv_heads, cap, hd]
    table: RopeTable,   // f32 [npos, hd/2, 2]
}

/// A planned op whose start is `a·L + b` for a prompt of L tokens.
#[derive(Clone, Copy)]
struct Rule {
    op: usize,
    a: i64,
    b: i64,
}

struct Stage {
    ops: Vec<Op>,
    rules: Vec<Rule>,
}

impl Stage {
    fn new() -> Stage {
        Stage { ops: Vec::new(), rules: Vec::new() }
    }
    /// Registers the last pushed op as L-dependent.
    fn rule(&mut self, a: i64, b: i64) {
        self.rules.push(Rule { op: self.ops.len() - 1, a, b });
    }
    fn set(&self, l: usize) -> Result<()> {
        for r in &self.rules {
            let s = r.a * l as i64 + r.b;
            let s = usize::try_from(s).map_err(|_| ModelError::input(format!("wgpu backend: start position {s} for a prompt of {l} tokens")))?;
            self.ops[r.op].set_start(s).g()?;
        }
        Ok(())
    }
}

/// Plans one causal forward of `m` tokens (inputs in `b.x[..m*d]`, positions in `pos` i32
/// [3, m]) at cache start `start0` (planning value), `start` = a·L + b per step when `rule`.
#[allow(clippy::too_many_arguments)]
fn text_forward(
    bld: &Builder,
    cfg: &Config,
    layers: &[GLayer],
    norm: usize,
    b: &TextBufs,
    cap: usize,
    st: &mut Stage,
    m: usize,
    pos: &GpuBuffer,
    start0: usize,
    rule: Option<(i64, i64)>,
) -> Result<()> {
    let c = &cfg.text;
    let (d, hd) = (c.hidden, c.head_dim);
    let nkv = c.kv_heads * hd;
    let ctx = bld.ctx;
    for (l, ly) in layers.iter().enumerate() {
        st.ops.push(ctx.rmsnorm_op(&b.x, &bld.weights[ly.ln1], c.rms_eps, &b.h, m).g()?);
        bld.linear(&mut st.ops, ly.q, &b.h, &b.q, m)?;
        bld.linear(&mut st.ops, ly.k, &b.h, &b.k, m)?;
        bld.linear(&mut st.ops, ly.v, &b.h, &b.v, m)?;
        st.ops.push(ctx.mrope_op(&b.q, m, c.heads, hd, pos, c.mrope_section, &b.table).g()?);
        st.ops.push(ctx.mrope_op(&b.k, m, c.kv_heads, hd, pos, c.mrope_section, &b.table).g()?);
        st.ops.push(ctx.kv_append_split_op(&b.k, &b.v, 0, 0, nkv, m, &b.kc[l], &b.vc[l], c.kv_heads, hd, cap, start0).g()?);
        if let Some((ra, rb)) = rule {
            st.rule(ra, rb);
        }
        let shape = AttentionShape { m, n_heads: c.heads, kv_heads: c.kv_heads, head_dim: hd, cap };
        st.ops.push(ctx.attention_op(&b.q, &b.kc[l], &b.vc[l], &b.att, shape, start0).g()?);
        if let Some((ra, rb)) = rule {
            st.rule(ra, rb);
        }
        bld.linear(&mut st.ops, ly.o, &b.att, &b.h, m)?;
        st.ops.push(ctx.add_op(&b.x, &b.h, m * d).g()?);
        st.ops.push(ctx.rmsnorm_op(&b.x, &bld.weights[ly.ln2], c.rms_eps, &b.h, m).g()?);
        bld.linear(&mut st.ops, ly.gate, &b.h, &b.gate, m)?;
        bld.linear(&mut st.ops, ly.up, &b.h, &b.up, m)?;
        st.ops.push(ctx.silu_mul_op(&b.gate, &b.up, m * c.ffn).g()?);
        bld.linear(&mut st.ops, ly.down, &b.gate, &b.h, m)?;
        st.ops.push(ctx.add_op(&b.x, &b.h, m * d).g()?);
    }
    st.ops.push(ctx.rmsnorm_op(&b.x, &bld.weights[norm], c.rms_eps, &b.out, m).g()?);
    Ok(())
}

/// The plan memory on the device: per action block, the keys (k-normed) and values the
/// cross-attention reads — the K plan tokens, then the state token (written by each act's
/// prelude).
struct MemBufs {
    k: Vec<GpuBuffer>, // per block f32 [K+1, D]
    v: Vec<GpuBuffer>, // per block f32 [K+1, D]
}

fn mem_bufs(bld: &Builder, a: &ActionConfig, k: usize) -> Result<MemBufs> {
    let t = |l: &str| bld.tensor(l, (k + 1) * a.hidden);
    Ok(MemBufs { k: (0..a.depth).map(|_| t("memory keys")).collect::<Result<_>>()?, v: (0..a.depth).map(|_| t("memory values")).collect::<Result<_>>()? })
}

/// Plans the plan-memory projection (`ActionModel::plan_memory`) into `spatial`: per block b,
/// `plan.kv_proj` of the cached plan KV of VLM layer b (`flat[2b]` keys, `flat[2b+1]` values,
/// f32 [K, kv_heads*hd]), the keys normed per head with the block's cross-attention k_norm.
fn plan_memory_ops(bld: &mut Builder, model: &Model, a: &ActionConfig, k: usize, flat: &[GpuBuffer], mem: &MemBufs, spatial: &mut Stage) -> Result<()> {
    let (Some(am), Some(kvp)) = (&model.action, &model.plan.kv_proj) else {
        return Err(ModelError::Unsupported { what: "wgpu backend: plan memory without an action model and plan.kv_proj".into() });
    };
    let kvk = bld.lin("plan.kv_proj.k", &kvp.k)?;
    let kvv = bld.lin("plan.kv_proj.v", &kvp.v)?;
    let rawk = bld.tensor("plan keys (raw)", k * a.hidden)?; // f32 [K, D]
    for (bi, blk) in am.model.blocks.iter().enumerate() {
        let ckn = bld.vec(&format!("action.model.blocks.{bi}.cross_attn.k_norm.weight"), blk.cross_attn.k_norm)?;
        bld.linear(&mut spatial.ops, kvk, &flat[2 * bi], &rawk, k)?;
        bld.norm(&mut spatial.ops, a.norm, &rawk, ckn, a.norm_eps, &mem.k[bi], k * a.heads)?;
        bld.linear(&mut spatial.ops, kvv, &flat[2 * bi + 1], &mem.v[bi], k)?;
    }
    Ok(())
}

/// Uploads the action model and plans the act: the prelude (state token, its key / value into
/// row K of each block's memory, the freq token) and one model evaluation per sampler step.
fn build_act(bld: &mut Builder, model: &Model, a: &ActionConfig, k: usize, mem: &MemBufs) -> Result<ActGpu> {
    let Some(am) = &model.action else {
        return Err(ModelError::Unsupported { what: "wgpu backend: the model has no action model".into() });
    };
    let (da, h, ad, heads) = (a.hidden, a.horizon, a.action_dim, a.heads);
    let hda = da / heads;
    let seq = h + 3;
    let (nk, eps) = (a.norm, a.norm_eps);
    let ctx = bld.ctx;
    let t = |l: &str, n: usize| ctx.tensor(l, n.max(1)).g();
    let x = t("act x", seq * da)?; // f32 [H+3, D] token stream
    let nrm = t("act nrm", seq * da)?; // f32 [H+3, D]
    let qt = t("act q (raw)", seq * da)?; // f32 [H+3, D]
    let kt = t("act k (raw)", seq * da)?; // f32 [H+3, D]
    let q = t("act q", seq * da)?; // f32 [H+3, D] (q-normed)
    let kk = t("act k", seq * da)?; // f32 [H+3, D] (k-normed)
    let v = t("act v", seq * da)?; // f32 [H+3, D]
    let att = t("act att", seq * da)?; // f32 [H+3, D]
    let tmp = t("act tmp", seq * da)?; // f32 [H+3, D]
    let ff = t("act ff", seq * da)?; // f32 [H+3, D]
    let xh = t("act x (last H)", h * da)?; // f32 [H, D]
    let a1 = t("adaptor h1", h * da)?; // f32 [H, D]
    let a2 = t("adaptor h2", h * da)?; // f32 [H, D]
    let adout = t("adaptor out", h * da)?; // f32 [H, D]
    let s = t("state token", da)?; // f32 [D]
    let e1 = t("embedder hidden", da)?; // f32 [D]
    let tbuf = t("t token", da)?; // f32 [D]
    let freq_tok = t("freq token", da)?; // f32 [D]
    let kvtmp = t("state kv", 2 * da)?; // f32 [2D]
    let skn = t("state key (normed)", da)?; // f32 [D]
    let outb = t("act out", h * ad)?; // f32 [H, A]
    let sin_f = t("sin ctrl_freq", 256)?;
    let sin_t = t("sin t", 256)?;
    let s_in = t("state in", 2 * ad)?;
    let ad_in = t("adaptor in", h * 2 * ad)?;
    let m = &am.model;
    let sa: Vec<(usize, Option<usize>)> = (0..3).map(|i| bld.lin(&format!("action.state_adaptor.{}", 2 * i), &am.state_adaptor[i])).collect::<Result<_>>()?;
    let mut prelude = Vec::new();
    let mut step = Vec::new();
    // the state token
    bld.linear(&mut prelude, sa[0], &s_in, &a1, 1)?;
    prelude.push(ctx.act_op(Act::GeluTanh, &a1, da).g()?);
    bld.linear(&mut prelude, sa[1], &a1, &a2, 1)?;
    prelude.push(ctx.act_op(Act::GeluTanh, &a2, da).g()?);
    bld.linear(&mut prelude, sa[2], &a2, &s, 1)?;
    // the freq token
    let f0 = bld.lin("action.model.freq_embedder.mlp.0", &m.freq_embedder.mlp0)?;
    let f2 = bld.lin("action.model.freq_embedder.mlp.2", &m.freq_embedder.mlp2)?;
    bld.linear(&mut prelude, f0, &sin_f, &e1, 1)?;
    prelude.push(ctx.act_op(Act::Silu, &e1, da).g()?);
    bld.linear(&mut prelude, f2, &e1, &freq_tok, 1)?;
    // t token, the H action tokens, the sequence
    let t0 = bld.lin("action.model.t_embedder.mlp.0", &m.t_embedder.mlp0)?;
    let t2 = bld.lin("action.model.t_embedder.mlp.2", &m.t_embedder.mlp2)?;
    bld.linear(&mut step, t0, &sin_t, &e1, 1)?;
    step.push(ctx.act_op(Act::Silu, &e1, da).g()?);
    bld.linear(&mut step, t2, &e1, &tbuf, 1)?;
    bld.linear(&mut step, sa[0], &ad_in, &a1, h)?;
    step.push(ctx.act_op(Act::GeluTanh, &a1, h * da).g()?);
    bld.linear(&mut step, sa[1], &a1, &a2, h)?;
    step.push(ctx.act_op(Act::GeluTanh, &a2, h * da).g()?);
    bld.linear(&mut step, sa[2], &a2, &adout, h)?;
    step.push(ctx.copy_op(&tbuf, 0, &x, 0, da).g()?);
    step.push(ctx.copy_op(&freq_tok, 0, &x, da, da).g()?);
    step.push(ctx.copy_op(&s, 0, &x, 2 * da, da).g()?);
    step.push(ctx.copy_op(&adout, 0, &x, 3 * da, h * da).g()?);
    let pe = bld.vec("action.model.x_pos_embed", m.x_pos_embed)?;
    step.push(ctx.add_bias_op(&x, &bld.weights[pe], 1).g()?);
    for (bi, blk) in m.blocks.iter().enumerate() {
        let p = format!("action.model.blocks.{bi}");
        let n1 = bld.vec(&format!("{p}.norm1.weight"), blk.norm1)?;
        let n2 = bld.vec(&format!("{p}.norm2.weight"), blk.norm2)?;
        let n3 = bld.vec(&format!("{p}.norm3.weight"), blk.norm3)?;
        let qkv = &blk.attn.qkv;
        let part = |i: usize| Linear { weight: rows_of(qkv.weight, i, da), bias: qkv.bias.map(|b| elems(b, i * da, (i + 1) * da)) };
        let wq = bld.lin(&format!("{p}.attn.qkv[q]"), &part(0))?;
        let wk = bld.lin(&format!("{p}.attn.qkv[k]"), &part(1))?;
        let wv = bld.lin(&format!("{p}.attn.qkv[v]"), &part(2))?;
        let aqn = bld.vec(&format!("{p}.attn.q_norm.weight"), blk.attn.q_norm)?;
        let akn = bld.vec(&format!("{p}.attn.k_norm.weight"), blk.attn.k_norm)?;
        let proj = bld.lin(&format!("{p}.attn.proj"), &blk.attn.proj)?;
        let cq = bld.lin(&format!("{p}.cross_attn.q"), &blk.cross_attn.q)?;
        let ckv = bld.lin(&format!("{p}.cross_attn.kv"), &blk.cross_attn.kv)?;
        let cproj = bld.lin(&format!("{p}.cross_attn.proj"), &blk.cross_attn.proj)?;
        let cqn = bld.vec(&format!("{p}.cross_attn.q_norm.weight"), blk.cross_attn.q_norm)?;
        let ckn = bld.vec(&format!("{p}.cross_attn.k_norm.weight"), blk.cross_attn.k_norm)?;
        let fc1 = bld.lin(&format!("{p}.ffn.fc1"), &blk.ffn.fc1)?;
        let fc2 = bld.lin(&format!("{p}.ffn.fc2"), &blk.ffn.fc2)?;
        let (memk, memv) = (&mem.k[bi], &mem.v[bi]);
        // state token's key / value (act prelude)
        bld.linear(&mut prelude, ckv, &s, &kvtmp, 1)?;
        bld.norm(&mut prelude, nk, &kvtmp, ckn, eps, &skn, heads)?;
        prelude.push(ctx.copy_op(&skn, 0, memk, k * da, da).g()?);
        prelude.push(ctx.copy_op(&kvtmp, da, memv, k * da, da).g()?);
        // self-attention with per-head q/k norms
        bld.norm(&mut step, nk, &x, n1, eps, &nrm, seq)?;
        bld.linear(&mut step, wq, &nrm, &qt, seq)?;
        bld.linear(&mut step, wk, &nrm, &kt, seq)?;
        bld.linear(&mut step, wv, &nrm, &v, seq)?;
        bld.norm(&mut step, nk, &qt, aqn, eps, &q, seq * heads)?;
        bld.norm(&mut step, nk, &kt, akn, eps, &kk, seq * heads)?;
        #[allow(clippy::too_many_arguments)]
        fn full<'b>(q: &'b GpuBuffer, kb: &'b GpuBuffer, vb: &'b GpuBuffer, seq: usize, da: usize, n: usize, heads: usize, hda: usize) -> AttentionFull<'b> {
            AttentionFull { q, q_off: 0, q_stride: da, m: seq, k: kb, k_off: 0, v: vb, v_off: 0, kv_stride: da, n, heads, head_dim: hda }
        }
        step.push(ctx.attention_full_op(full(&q, &kk, &v, seq, da, seq, heads, hda), &att).g()?);
        bld.linear(&mut step, proj, &att, &tmp, seq)?;
        step.push(ctx.add_op(&x, &tmp, seq * da).g()?);
        // cross-attention to the K plan tokens + the state token
        bld.norm(&mut step, nk, &x, n2, eps, &nrm, seq)?;
        bld.linear(&mut step, cq, &nrm, &qt, seq)?;
        bld.norm(&mut step, nk, &qt, cqn, eps, &q, seq * heads)?;
        step.push(ctx.attention_full_op(full(&q, memk, memv, seq, da, k + 1, heads, hda), &att).g()?);
        bld.linear(&mut step, cproj, &att, &tmp, seq)?;
        step.push(ctx.add_op(&x, &tmp, seq * da).g()?);
        // FFN
        bld.norm(&mut step, nk, &x, n3, eps, &nrm, seq)?;
        bld.linear(&mut step, fc1, &nrm, &ff, seq)?;
        step.push(ctx.act_op(Act::GeluTanh, &ff, seq * da).g()?);
        bld.linear(&mut step, fc2, &ff, &tmp, seq)?;
        step.push(ctx.add_op(&x, &tmp, seq * da).g()?);
    }
    let fl = &m.final_layer;
    let nf = bld.vec("action.model.final_layer.norm_final.weight", fl.norm_final)?;
    let ff1 = bld.lin("action.model.final_layer.ffn_final.fc1", &fl.fc1)?;
    let ff2 = bld.lin("action.model.final_layer.ffn_final.fc2", &fl.fc2)?;
    step.push(ctx.copy_op(&x, 3 * da, &xh, 0, h * da).g()?);
    bld.norm(&mut step, nk, &xh, nf, eps, &nrm, h)?;
    bld.linear(&mut step, ff1, &nrm, &ff, h)?;
    step.push(ctx.act_op(Act::GeluTanh, &ff, h * da).g()?);
    bld.linear(&mut step, ff2, &ff, &outb, h)?;
    // The sampler on the device: per step i, the t sinusoid (precomputed), the trajectory row,
    // the adaptor input, the model, then the scheduler update — the whole act in one submit.
    let sampler = Sampler::new(&a.sampler, h * ad)?;
    let steps = sampler.steps();
    let chunk = h * ad;
    let mut sin_host = vec![0f32; steps * 256];
    for i in 0..steps {
        sinusoid(sampler.timestep(i), &mut sin_host[i * 256..(i + 1) * 256]);
    }
    let sin_all = ctx.tensor_from("sin t (all steps)", &sin_host).g()?; // f32 [S, 256]
    let xs = t("sample", chunk)?; // f32 [H, A]
    let hist = t("x0 history", chunk)?; // f32 [H, A]
    let traj = t("sampler_x", (steps + 1) * chunk)?; // f32 [S+1, H, A]
    let mut pre = Vec::with_capacity(steps);
    let mut post = Vec::with_capacity(steps);
    for i in 0..steps {
        pre.push(vec![
            ctx.copy_op(&sin_all, i * 256, &sin_t, 0, 256).g()?,
            ctx.copy_op(&xs, 0, &traj, i * chunk, chunk).g()?,
            ctx.adaptor_in_op(&xs, &s_in, ad, &ad_in, h, ad).g()?,
        ]);
        let (kind, eps, clip, c) = sampler.device_step(i);
        post.push(ctx.sampler_step_op(&xs, &outb, &hist, chunk, SamplerStep { kind, eps, clip, c }).g()?);
    }
    let fin = vec![ctx.copy_op(&xs, 0, &traj, steps * chunk, chunk).g()?];
    Ok(ActGpu {
        sampler,
        rb_traj: ctx.readback(&traj, (steps + 1) * chunk).g()?,
        sin_f,
        s_in,
        xs,
        prelude,
        pre,
        step,
        post,
        fin,
        sin_host: vec![0.0; 256],
        s_in_host: vec![0.0; 2 * ad],
        chunk,
    })
}

/// The action model's device side (present with an `action` section).
struct ActGpu {
    sampler: Sampler,  // timesteps and step count (the update itself runs on the device)
    sin_f: GpuBuffer,  // f32 [256]  sinusoid(ctrl_freq)
    s_in: GpuBuffer,   // f32 [2A]   cat(state, mask)
    xs: GpuBuffer,     // f32 [H, A] the sample: the noise in, the actions (unmasked) out
    prelude: Vec<Op>,  // state token, its per-block key/value, freq token
    pre: Vec<Vec<Op>>, // per step: sin_t ← its row, sampler_x[i] ← x, adaptor input
    step: Vec<Op>,     // one model evaluation: [H+3] tokens → out [H, A]
    post: Vec<Op>,     // per step: the scheduler update of x (and the x0 history)
    fin: Vec<Op>,      // sampler_x[S] ← x
    rb_traj: Readback, // sampler_x f32 [S+1, H, A]
    // host side
    sin_host: Vec<f32>,  // f32 [256]
    s_in_host: Vec<f32>, // f32 [2A]
    chunk: usize,        // H·A
}

/// Everything of the step on the GPU, built once by [`GpuStep::new`].
/// Buffers that only planned ops use are not fields: an op's bind group keeps them alive.
pub struct GpuStep {
    ctx: GpuContext,
    _weights: Vec<GpuWeight>,
    d: usize,
    /// prefill rows planned (the longest prompt)
    rows: usize,
    npos: usize,
    m_steps: usize,
    nb: usize,
    k: usize,
    n_kv_layers: usize,
    kvh: usize,
    hd: usize,
    text: TextBufs,
    pos_pre: GpuBuffer,      // i32 [3, rows]
    pos_lat: Vec<GpuBuffer>, // per latent step i32 [3]
    pos_tail: GpuBuffer,     // i32 [3, nb + K]
    prefill: Stage,
    /// image copies at the front of `prefill` (device vision tower), one per image
    n_img_copies: usize,
    latents: Stage,
    spatial: Stage,
    rb_prefill: Readback,
    rb_latents: Readback,
    rb_spatial: Readback,
    rb_wp: Readback,
    rb_flat: Vec<Readback>,
    act: Option<ActGpu>,
    /// readbacks of the plan memory (with an action model): K rows of keys, of values per block
    rb_mem: Vec<[Readback; 2]>,
    // host inputs / results
    x_host: Vec<f32>,        // f32 [rows, d]
    pos_i32: Vec<i32>,       // i32 [3, rows]
    tail_pos_host: Vec<i32>, // i32 [3, nb + K]
    /// f32 [L, d] post-norm prefill hidden states (read back only when recording)
    pub prefill_hidden: Vec<f32>,
    pub latents_out: Vec<f32>, // f32 [M, d]
    pub spatial_out: Vec<f32>, // f32 [K, d]
    pub waypoints: Vec<f32>,   // f32 [K, 6]
    /// f32 [N, 2, kv_heads, K, hd] (the trace's layout)
    pub plan_kv: Vec<f32>,
    flat_host: Vec<f32>, // f32 [N, 2, K, kv_heads*hd] the plan KV as cached
    mem_host: Vec<f32>,  // f32 [N, 2, K, D] the plan memory (keys, values per block)
    /// f32 [S+1, H, A]
    pub sampler_x: Vec<f32>,
    /// f32 [H, A]
    pub actions: Vec<f32>,
    /// i64 [3, L] positions of the last plan, P
    pub pos: Vec<i64>,
    pub max_pos: i64,
}

impl GpuStep {
    /// Uploads `model`'s weights (except the embedding table and the vision tower) to `ctx` and
    /// plans every op for prompts of up to `rows` tokens: the plan and, with an action model,
    /// the act on the same device (the trace).
    pub fn new(ctx: GpuContext, model: &Model, rows: usize) -> Result<GpuStep> {
        GpuStep::build(ctx, model, rows, true, None)
    }

    /// The plan side only (the engine's planner): everything up to the plan memory, which
    /// [`GpuStep::read_memory`] reads back for a [`GpuAct`] on another device context.
    pub fn new_plan(ctx: GpuContext, model: &Model, rows: usize) -> Result<GpuStep> {
        GpuStep::build(ctx, model, rows, false, None)
    }

    /// [`GpuStep::new_plan`] fed by a vision tower on the same context: `vision_out` is its
    /// output (f32 [tokens, d], images in order, `tokens[i]` rows for image i), copied into the
    /// prompt's image rows on the device by [`GpuStep::plan_device_vision`].
    pub fn new_plan_with_vision(ctx: GpuContext, model: &Model, rows: usize, vision_out: &GpuBuffer, tokens: &[usize]) -> Result<GpuStep> {
        GpuStep::build(ctx, model, rows, false, Some((vision_out, tokens)))
    }

    fn build(ctx: GpuContext, model: &Model, rows: usize, with_act: bool, vision: Option<(&GpuBuffer, &[usize])>) -> Result<GpuStep> {
        let cfg = model.cfg;
        let c = &cfg.text;
        let pc = &cfg.ftact.plan;
        let (d, hd, kvh) = (c.hidden, c.head_dim, c.kv_heads);
        let (nq, nkv) = (c.heads * hd, kvh * hd);
        let (m_steps, nb, k) = (pc.latent_steps, pc.bridge_token_ids.len(), pc.spatial_tokens);
        let tail = nb + k;
        let rows = rows.max(1);
        let cap = rows + m_steps + tail;
        let mx = rows.max(tail);
        let npos = cap + 1;
        let mut bld = Builder { ctx: &ctx, weights: Vec::new() };

        // Text weights.
        let mut layers = Vec::with_capacity(c.layers);
        for (l, ly) in model.text.layers.iter().enumerate() {
            let p = format!("model.layers.{l}");
            let a = &ly.self_attn;
            layers.push(GLayer {
                ln1: bld.vec(&format!("{p}.input_layernorm.weight"), ly.input_layernorm)?,
                ln2: bld.vec(&format!("{p}.post_attention_layernorm.weight"), ly.post_attention_layernorm)?,
                q: bld.lin(&format!("{p}.self_attn.q_proj"), &a.q_proj)?,
                k: bld.lin(&format!("{p}.self_attn.k_proj"), &a.k_proj)?,
                v: bld.lin(&format!("{p}.self_attn.v_proj"), &a.v_proj)?,
                o: bld.lin(&format!("{p}.self_attn.o_proj"), &a.o_proj)?,
                gate: bld.lin(&format!("{p}.mlp.gate_proj"), &ly.mlp.gate_proj)?,
                up: bld.lin(&format!("{p}.mlp.up_proj"), &ly.mlp.up_proj)?,
                down: bld.lin(&format!("{p}.mlp.down_proj"), &ly.mlp.down_proj)?,
            });
        }
        let norm = bld.vec("model.norm.weight", model.text.norm)?;
        let mut inv_freq = vec![0f64; hd / 2];
        ops::rope_inv_freq(hd, c.rope_theta, &mut inv_freq);
        let text = TextBufs {
            x: bld.tensor("x", mx * d)?,
            out: bld.tensor("out", mx * d)?,
            h: bld.tensor("h", mx * d)?,
            q: bld.tensor("q", mx * nq)?,
            k: bld.tensor("k", mx * nkv)?,
            v: bld.tensor("v", mx * nkv)?,
            att: bld.tensor("att", mx * nq)?,
            gate: bld.tensor("gate", mx * c.ffn)?,
            up: bld.tensor("up", mx * c.ffn)?,
            kc: (0..c.layers).map(|_| bld.tensor("k_cache", kvh * cap * hd)).collect::<Result<_>>()?,
            vc: (0..c.layers).map(|_| bld.tensor("v_cache", kvh * cap * hd)).collect::<Result<_>>()?,
            table: ctx.rope_table(&inv_freq, npos).g()?,
        };
        let pos_pre = bld.tensor("pos prefill", 3 * rows)?;
        let pos_lat: Vec<GpuBuffer> = (0..m_steps).map(|_| bld.tensor("pos latent", 3)).collect::<Result<_>>()?;
        let pos_tail = bld.tensor("pos tail", 3 * tail)?;
        let latents_buf = bld.tensor("latents", m_steps * d)?;
        let spatial_buf = bld.tensor("spatial", k * d)?;
        let wp_hidden = bld.tensor("waypoint hidden", k * pc.waypoint_hidden)?;
        let wp_buf = bld.tensor("waypoints", k * 6)?;

        // The bridge token embeddings and the spatial tokens are fixed: written once.
        let mut tail_host = vec![0f32; tail * d];
        for (j, &id) in pc.bridge_token_ids.iter().enumerate() {
            model.text.embed(id, &mut tail_host[j * d..(j + 1) * d]);
        }
        for j in 0..k {
            model.plan.spatial_tokens.row_into(j, &mut tail_host[(nb + j) * d..(nb + j + 1) * d]);
        }
        let tail_in = ctx.tensor_from("tail input", &tail_host).g()?; // f32 [nb + K, d]

        // Prefill: rows tokens at 0.
        let mut prefill = Stage::new();
        // Image tokens from the device vision tower: one copy per image, into the prompt rows
        // found per step (`plan_device_vision` sets each op's destination).
        let mut n_img_copies = 0;
        if let Some((vout, tokens)) = vision {
            let mut off = 0;
            for &n in tokens {
                prefill.ops.push(ctx.copy_to_op(vout, off * d, &text.x, 0, n * d).g()?);
                off += n;
            }
            n_img_copies = tokens.len();
        }
        text_forward(&bld, cfg, &layers, norm, &text, cap, &mut prefill, rows, &pos_pre, 0, None)?;

        // Latents: z_1 = out[L-1]; each forward's output row is z_{m+1}.
        let mut latents = Stage::new();
        if m_steps > 0 {
            latents.ops.push(ctx.copy_op(&text.out, (rows - 1) * d, &latents_buf, 0, d).g()?);
            latents.rule(d as i64, -(d as i64));
            latents.ops.push(ctx.copy_op(&text.out, (rows - 1) * d, &text.x, 0, d).g()?);
            latents.rule(d as i64, -(d as i64));
        }
        for (m, pos) in pos_lat.iter().enumerate() {
            text_forward(&bld, cfg, &layers, norm, &text, cap, &mut latents, 1, pos, rows + m, Some((1, m as i64)))?;
            if m + 1 < m_steps {
                latents.ops.push(ctx.copy_op(&text.out, 0, &latents_buf, (m + 1) * d, d).g()?);
                latents.ops.push(ctx.copy_op(&text.out, 0, &text.x, 0, d).g()?);
            }
        }

        // Spatial stage: bridge + spatial tokens, waypoint MLP, plan KV (+ its projection).
        let mut spatial = Stage::new();
        spatial.ops.push(ctx.copy_op(&tail_in, 0, &text.x, 0, tail * d).g()?);
        text_forward(&bld, cfg, &layers, norm, &text, cap, &mut spatial, tail, &pos_tail, rows + m_steps, Some((1, m_steps as i64)))?;
        spatial.ops.push(ctx.copy_op(&text.out, nb * d, &spatial_buf, 0, k * d).g()?);
        let wh = &model.plan.waypoint_head;
        let fc1 = bld.lin("plan.waypoint_head.fc1", &wh.fc1)?;
        let fc2 = bld.lin("plan.waypoint_head.fc2", &wh.fc2)?;
        bld.linear(&mut spatial.ops, fc1, &spatial_buf, &wp_hidden, k)?;
        let act = match pc.waypoint_activation {
            Activation::GeluErf => Act::GeluErf,
            Activation::Silu => Act::Silu,
            Activation::Relu => Act::Relu,
        };
        spatial.ops.push(ctx.act_op(act, &wp_hidden, k * pc.waypoint_hidden).g()?);
        bld.linear(&mut spatial.ops, fc2, &wp_hidden, &wp_buf, k)?;
        if pc.waypoint_output == WaypointOutput::Sigmoid {
            spatial.ops.push(ctx.act_op(Act::Sigmoid, &wp_buf, k * 6).g()?);
        }
        let n_kv_layers = cfg.ftact.action.as_ref().map_or(0, |a| a.depth);
        let spatial0 = (rows + m_steps + nb) as i64;
        let mut flat = Vec::with_capacity(2 * n_kv_layers);
        for b in 0..n_kv_layers {
            for cache in [&text.kc[b], &text.vc[b]] {
                let f = bld.tensor("plan kv (flat)", k * nkv)?;
                spatial.ops.push(ctx.kv_extract_op(cache, kvh, hd, cap, spatial0 as usize, k, &f, 0).g()?);
                spatial.rule(1, (m_steps + nb) as i64);
                flat.push(f);
            }
        }

        // Plan memory (projected in the spatial stage) and, with `with_act`, the action model.
        let (mem, act) = match (&cfg.ftact.action, &model.action, &model.plan.kv_proj) {
            (Some(a), Some(_), Some(_)) => {
                let mem = mem_bufs(&bld, a, k)?;
                plan_memory_ops(&mut bld, model, a, k, &flat, &mem, &mut spatial)?;
                let act = if with_act { Some(build_act(&mut bld, model, a, k, &mem)?) } else { None };
                (Some(mem), act)
            }
            _ => (None, None),
        };
        let (sx_len, act_len) = act.as_ref().map_or((0, 0), |a| ((a.sampler.steps() + 1) * a.chunk, a.chunk));
        let rb_mem = match (&mem, &cfg.ftact.action) {
            (Some(mb), Some(a)) => {
                mb.k.iter()
                    .zip(&mb.v)
                    .map(|(kb, vb)| Ok([ctx.readback(kb, k * a.hidden).g()?, ctx.readback(vb, k * a.hidden).g()?]))
                    .collect::<Result<Vec<_>>>()?
            }
            _ => Vec::new(),
        };
        let rb_mem_len = 2 * rb_mem.len() * k * cfg.ftact.action.as_ref().map_or(0, |a| a.hidden);
        let rb_flat = flat.iter().map(|f| ctx.readback(f, k * nkv)).collect::<std::result::Result<Vec<_>, _>>().g()?;
        uploaded(&ctx, &bld.weights)?;
        Ok(GpuStep {
            rb_prefill: ctx.readback(&text.out, rows * d).g()?,
            rb_latents: ctx.readback(&latents_buf, m_steps * d).g()?,
            rb_spatial: ctx.readback(&spatial_buf, k * d).g()?,
            rb_wp: ctx.readback(&wp_buf, k * 6).g()?,
            rb_flat,
            _weights: bld.weights,
            ctx,
            d,
            rows,
            npos,
            m_steps,
            nb,
            k,
            n_kv_layers,
            kvh,
            hd,
            text,
            pos_pre,
            pos_lat,
            pos_tail,
            prefill,
            n_img_copies,
            latents,
            spatial,
            act,
            rb_mem,
            x_host: vec![0.0; rows * d],
            pos_i32: vec![0; 3 * rows],
            tail_pos_host: vec![0; 3 * tail],
            prefill_hidden: Vec::with_capacity(rows * d),
            latents_out: vec![0.0; m_steps * d],
            spatial_out: vec![0.0; k * d],
            waypoints: vec![0.0; k * 6],
            plan_kv: vec![0.0; n_kv_layers * 2 * k * nkv],
            flat_host: vec![0.0; n_kv_layers * 2 * k * nkv],
            mem_host: vec![0.0; rb_mem_len],
            sampler_x: vec![0.0; sx_len],
            actions: vec![0.0; act_len],
            pos: Vec::with_capacity(3 * rows),
            max_pos: 0,
        })
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Prompt rows the ops were planned for.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The sampler of the action model (timesteps), if there is one.
    pub fn sampler(&self) -> Option<&Sampler> {
        self.act.as_ref().map(|a| &a.sampler)
    }

    /// The plan on the GPU for the prompt `ids` (checked against `grids`) and the image tokens
    /// `image_embeds` (f32 [n_img_tokens, d], prompt order): results in `latents_out`,
    /// `spatial_out`, `waypoints`, `plan_kv` (and, when `rec` is given, `prefill_hidden`); the
    /// plan memory of every action block stays on the device for [`GpuStep::act`].
    pub fn plan(&mut self, model: &Model, ids: &[i64], grids: &[Grid], image_embeds: &[f32], rec: Option<&mut dyn Recorder>) -> Result<PlanTimes> {
        if self.n_img_copies > 0 {
            return Err(ModelError::input("wgpu plan: this step takes its image tokens from the device vision tower (plan_device_vision)"));
        }
        self.plan_impl(model, ids, grids, Some(image_embeds), rec)
    }

    /// [`GpuStep::plan`] with the image tokens of the vision tower this step was planned with
    /// ([`GpuStep::new_plan_with_vision`]), run on the same context before this call: they are
    /// copied into the prompt's image rows on the device, in the prefill's submission.
    pub fn plan_device_vision(&mut self, model: &Model, ids: &[i64], grids: &[Grid], rec: Option<&mut dyn Recorder>) -> Result<PlanTimes> {
        if self.n_img_copies != grids.len() {
            return Err(ModelError::input(format!("wgpu plan: planned for {} images from the device vision tower, {} given", self.n_img_copies, grids.len())));
        }
        self.plan_impl(model, ids, grids, None, rec)
    }

    fn plan_impl(&mut self, model: &Model, ids: &[i64], grids: &[Grid], image_embeds: Option<&[f32]>, mut rec: Option<&mut dyn Recorder>) -> Result<PlanTimes> {
        let cfg = model.cfg;
        let d = self.d;
        let l = ids.len();
        prompt::check_input_ids(cfg, ids, grids, self.rows)?;
        if l == 0 || l > self.rows {
            return Err(ModelError::input(format!("prompt of {l} tokens: the wgpu backend was planned for 1..={} tokens", self.rows)));
        }
        let n_img: usize = grids.iter().map(|g| g.tokens(cfg.vision.merge)).sum();
        if let Some(e) = image_embeds {
            if e.len() != n_img * d {
                return Err(ModelError::input(format!(
                    "the prompt's <|image_pad|> tokens need {n_img} image token rows of width {d}, found {} values",
                    e.len()
                )));
            }
        }
        let mut times = PlanTimes::default();
        let t0 = Instant::now();
        // inputs: embeddings (pads zero; image rows zero when the device copies them), positions (pads 0)
        self.x_host.fill(0.0);
        let (mut img_row, mut block) = (0, 0);
        for (i, &id) in ids.iter().enumerate() {
            let dst = &mut self.x_host[i * d..(i + 1) * d];
            if id == cfg.tokens.image {
                match image_embeds {
                    Some(e) => dst.copy_from_slice(&e[img_row * d..(img_row + 1) * d]),
                    // the first row of an image's run: that image's copy lands here
                    None if i == 0 || ids[i - 1] != cfg.tokens.image => {
                        self.prefill.ops[block].set_start(i * d).g()?;
                        block += 1;
                    }
                    None => {}
                }
                img_row += 1;
            } else {
                model.text.embed(id, dst);
            }
        }
        if image_embeds.is_none() && block != self.n_img_copies {
            return Err(ModelError::input(format!("wgpu plan: the prompt has {block} image runs, the step was planned for {}", self.n_img_copies)));
        }
        self.pos.clear();
        self.pos.resize(3 * l, 0);
        let p = prompt::rope_index(cfg, ids, grids, &mut self.pos);
        self.max_pos = p;
        let after = (self.m_steps + self.nb + self.k) as i64;
        if p < 0 || p + after >= self.npos as i64 {
            return Err(ModelError::input(format!("wgpu backend: M-RoPE position {} outside the planned table of {}", p + after, self.npos)));
        }
        self.pos_i32.fill(0);
        for a in 0..3 {
            for i in 0..l {
                self.pos_i32[a * self.rows + i] = self.pos[a * l + i] as i32;
            }
        }
        self.ctx.write(&self.text.x, &self.x_host).g()?;
        self.ctx.write_i32(&self.pos_pre, &self.pos_i32).g()?;
        for (m, b) in self.pos_lat.iter().enumerate() {
            let q = (p + 1 + m as i64) as i32;
            self.ctx.write_i32(b, &[q, q, q]).g()?;
        }
        let tail = self.nb + self.k;
        let tp = &mut self.tail_pos_host;
        for j in 0..tail {
            let q = (p + 1 + (self.m_steps + j) as i64) as i32;
            for a in 0..3 {
                tp[a * tail + j] = q;
            }
        }
        self.ctx.write_i32(&self.pos_tail, tp).g()?;
        self.latents.set(l)?;
        self.spatial.set(l)?;

        // prefill
        if let Some(r) = rec.as_deref_mut() {
            self.prefill_hidden.resize(self.rows * d, 0.0);
            self.ctx.run_list_and_read(&self.prefill.ops, &mut [(&self.rb_prefill, &mut self.prefill_hidden[..])]).g()?;
            r.f32("prefill_hidden", &[l, d], &self.prefill_hidden[..l * d]);
            r.stage("prefill");
        } else {
            self.ctx.run_list(&self.prefill.ops).g()?;
            self.ctx.wait().g()?;
        }
        times.prefill_ms = ms(t0);
        let t0 = Instant::now();
        self.ctx.run_list_and_read(&self.latents.ops, &mut [(&self.rb_latents, &mut self.latents_out[..])]).g()?;
        times.latents_ms = ms(t0);
        if let Some(r) = rec.as_deref_mut() {
            r.stage("latents");
        }
        let t0 = Instant::now();
        // One submit: the spatial forward, the waypoints, the plan memory (read back for an
        // actor on another context) and, for a trace, the plan KV.
        {
            let per_flat = self.flat_host.len() / (2 * self.n_kv_layers).max(1);
            let per_mem = self.mem_host.len() / (2 * self.rb_mem.len()).max(1);
            let mut reads: Vec<(&Readback, &mut [f32])> = Vec::with_capacity(2 + self.rb_flat.len() + 2 * self.rb_mem.len());
            reads.push((&self.rb_spatial, &mut self.spatial_out[..]));
            reads.push((&self.rb_wp, &mut self.waypoints[..]));
            for (rb, out) in self.rb_mem.iter().flatten().zip(self.mem_host.chunks_mut(per_mem.max(1))) {
                reads.push((rb, out));
            }
            if rec.is_some() {
                for (rb, out) in self.rb_flat.iter().zip(self.flat_host.chunks_mut(per_flat.max(1))) {
                    reads.push((rb, out));
                }
            }
            self.ctx.run_list_and_read(&self.spatial.ops, &mut reads).g()?;
        }
        // plan KV (traces): [N, 2, kv_heads, K, hd] from the flat [K, kv_heads*hd] copies
        if rec.is_some() {
            let (k, kvh, hd) = (self.k, self.kvh, self.hd);
            let per_flat = k * kvh * hd;
            for b in 0..self.n_kv_layers {
                for kind in 0..2 {
                    let flat = &self.flat_host[(2 * b + kind) * per_flat..(2 * b + kind + 1) * per_flat];
                    for g in 0..kvh {
                        for j in 0..k {
                            let dst = (((b * 2 + kind) * kvh + g) * k + j) * hd;
                            let src = (j * kvh + g) * hd;
                            self.plan_kv[dst..dst + hd].copy_from_slice(&flat[src..src + hd]);
                        }
                    }
                }
            }
        }
        times.spatial_ms = ms(t0);
        if let Some(r) = rec {
            r.stage("spatial");
        }
        Ok(times)
    }

    /// Copies the plan memory of the last [`GpuStep::plan`] (read back in its spatial submit)
    /// into `mem` (keys and values of the K plan tokens per action block, f32 [N, K, D] each, as
    /// the CPU's `plan_memory`).
    pub fn read_memory(&self, mem: &mut PlanMemory) -> Result<()> {
        let n = self.rb_mem.len();
        if n == 0 || mem.k.len() * 2 != self.mem_host.len() || mem.k.len() != mem.v.len() {
            return Err(ModelError::input(format!(
                "wgpu read_memory: {n} planned blocks ({} values), memory of {} / {} values",
                self.mem_host.len(),
                mem.k.len(),
                mem.v.len()
            )));
        }
        let per = mem.k.len() / n;
        for b in 0..n {
            mem.k[b * per..(b + 1) * per].copy_from_slice(&self.mem_host[2 * b * per..(2 * b + 1) * per]);
            mem.v[b * per..(b + 1) * per].copy_from_slice(&self.mem_host[(2 * b + 1) * per..(2 * b + 2) * per]);
        }
        Ok(())
    }

    /// One act on the plan memory of the last [`GpuStep::plan`]: `noise` f32 [H, A], `state`
    /// and `mask` f32 [A]. Results in `sampler_x` and `actions`. Err(Unsupported) without an
    /// action model.
    pub fn act(&mut self, state: &[f32], mask: &[f32], noise: &[f32], ctrl_freq: f32) -> Result<f32> {
        let a = self.act.as_mut().ok_or_else(|| ModelError::Unsupported { what: "wgpu backend: no action model planned on this device".into() })?;
        run_act(&self.ctx, a, state, mask, noise, ctrl_freq, &mut self.sampler_x, &mut self.actions)
    }
}

/// The act on its own device context (the engine's actor): the action model's weights, the
/// plan memory loaded from the newest plan, and the planned act. Plans on another context never
/// hold up its submissions (DESIGN §4: act never waits on a running plan).
pub struct GpuAct {
    ctx: GpuContext,
    _weights: Vec<GpuWeight>,
    mem: MemBufs,
    act: ActGpu,
    kd: usize, // K·D: values per block of the loaded memory
    /// f32 [S+1, H, A]
    pub sampler_x: Vec<f32>,
    /// f32 [H, A]
    pub actions: Vec<f32>,
}

impl GpuAct {
    /// Uploads the action model to `ctx` and plans the act. Err(Unsupported) without one.
    pub fn new(ctx: GpuContext, model: &Model) -> Result<GpuAct> {
        let cfg = model.cfg;
        let (Some(a), Some(_)) = (&cfg.ftact.action, &model.action) else {
            return Err(ModelError::Unsupported { what: "wgpu backend: the model has no action model".into() });
        };
        let k = cfg.ftact.plan.spatial_tokens;
        let mut bld = Builder { ctx: &ctx, weights: Vec::new() };
        let mem = mem_bufs(&bld, a, k)?;
        let act = build_act(&mut bld, model, a, k, &mem)?;
        let chunk = act.chunk;
        let steps = act.sampler.steps();
        let weights = bld.weights;
        uploaded(&ctx, &weights)?;
        Ok(GpuAct { ctx, _weights: weights, mem, act, kd: k * a.hidden, sampler_x: vec![0.0; (steps + 1) * chunk], actions: vec![0.0; chunk] })
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Uploads a plan's memory (`PlanMemory` k / v, f32 [N, K, D]) into rows 0..K of every
    /// block's memory; queued before the next act's submissions.
    pub fn load_memory(&self, mem: &PlanMemory) -> Result<()> {
        let n = self.mem.k.len();
        if mem.k.len() != n * self.kd || mem.v.len() != n * self.kd {
            return Err(ModelError::input(format!("wgpu load_memory: {} / {} values, expected {n} blocks x {}", mem.k.len(), mem.v.len(), self.kd)));
        }
        for b in 0..n {
            self.ctx.write(&self.mem.k[b], &mem.k[b * self.kd..(b + 1) * self.kd]).g()?;
            self.ctx.write(&self.mem.v[b], &mem.v[b * self.kd..(b + 1) * self.kd]).g()?;
        }
        Ok(())
    }

    /// One act on the loaded memory: `noise` f32 [H, A], `state` and `mask` f32 [A]; results
    /// in `sampler_x` and `actions`. Returns the act's milliseconds.
    pub fn act(&mut self, state: &[f32], mask: &[f32], noise: &[f32], ctrl_freq: f32) -> Result<f32> {
        run_act(&self.ctx, &mut self.act, state, mask, noise, ctrl_freq, &mut self.sampler_x, &mut self.actions)
    }
}

/// The act's host loop: the prelude, then per sampler step the t sinusoid and adaptor input
/// up, one submission, the model output [H, A] back, and the CPU sampler update.
#[allow(clippy::too_many_arguments)]
fn run_act(
    ctx: &GpuContext,
    a: &mut ActGpu,
    state: &[f32],
    mask: &[f32],
    noise: &[f32],
    ctrl_freq: f32,
    sampler_x: &mut [f32],
    actions: &mut [f32],
) -> Result<f32> {
    let t0 = Instant::now();
    let ad = state.len();
    let chunk = a.chunk;
    if mask.len() != ad || noise.len() != chunk || a.s_in_host.len() != 2 * ad {
        return Err(ModelError::input(format!(
            "wgpu act: state/mask of {} / {} values, noise of {}; expected {} / {} / {chunk}",
            ad,
            mask.len(),
            noise.len(),
            a.s_in_host.len() / 2,
            a.s_in_host.len() / 2
        )));
    }
    a.s_in_host[..ad].copy_from_slice(state);
    a.s_in_host[ad..].copy_from_slice(mask);
    ctx.write(&a.s_in, &a.s_in_host).g()?;
    ctx.write(&a.xs, noise).g()?;
    sinusoid(ctrl_freq as f64, &mut a.sin_host);
    ctx.write(&a.sin_f, &a.sin_host).g()?;
    let steps = a.sampler.steps();
    let (pre, step, post) = (&a.pre, &a.step, &a.post);
    let ops = a.prelude.iter().chain((0..steps).flat_map(move |i| pre[i].iter().chain(step.iter()).chain(std::iter::once(&post[i])))).chain(a.fin.iter());
    ctx.run_iter_and_read(ops, &mut [(&a.rb_traj, &mut sampler_x[..(steps + 1) * chunk])]).g()?;
    let last = &sampler_x[steps * chunk..(steps + 1) * chunk];
    for (r, row) in last.chunks_exact(ad.max(1)).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            actions[r * ad + c] = v * mask[c];
        }
    }
    Ok(ms(t0))
}

/// Waits for the queued weight uploads, so that a model that does not fit the device (out of
/// memory, or any other device error while uploading) is refused at open, not at the first step.
pub(crate) fn uploaded(ctx: &GpuContext, weights: &[GpuWeight]) -> Result<()> {
    ctx.wait().map_err(|e| {
        let mb = weights.iter().map(|w| w.bytes()).sum::<u64>() as f64 / 1e6;
        ModelError::Backend { what: format!("wgpu: uploading {mb:.1} MB of weights to {} failed (does the model fit the device?): {e}", ctx.report().name) }
    })
}

fn rows_of(w: WMat, part: usize, n: usize) -> WMat {
    rows(w, part * n, (part + 1) * n)
}

fn ms(t: Instant) -> f32 {
    t.elapsed().as_secs_f32() * 1e3
}
