//! The Qwen2.5 text decoder (Hugging Face transformers `qwen2_5_vl` `Qwen2_5_VLTextModel`):
//! its weights (`model.*`) and its forward as graph ops: pre-norm blocks, q/k/v with bias and o
//! without, GQA, M-RoPE (rotate_half, sections from config), SwiGLU MLP, final RMSNorm. A
//! forward appends its keys and values to a cache of `cap` positions (post-RoPE keys, as HF
//! caches them) and attends causally over it, so the prefill, each latent step and the spatial
//! forward are the same ops at different cache starts.
//!
//! Row counts that depend on the prompt length may be run at their bound (graph.rs): rows past
//! the real prompt hold zero embeddings at position 0, their cache entries lie at positions
//! L and beyond, and every later forward overwrites those positions before a real row attends
//! to them (a forward of m rows at start s attends to positions below s + m only).

use ftact_kernels::{ops, WMat, WVec};

use crate::config::{NormKind, TextConfig};
use crate::error::Result;
use crate::graph::{BufId, Expr, Graph, Op, RopeId, StageId, Strided};
use crate::linear::Linear;
use crate::store::Store;

pub struct SelfAttn<'a> {
    pub q_proj: Linear<'a>, // [heads*hd, d] + bias
    pub k_proj: Linear<'a>, // [kv_heads*hd, d] + bias
    pub v_proj: Linear<'a>, // [kv_heads*hd, d] + bias
    pub o_proj: Linear<'a>, // [d, heads*hd], no bias
}

pub struct Mlp<'a> {
    pub gate_proj: Linear<'a>, // [ffn, d]
    pub up_proj: Linear<'a>,   // [ffn, d]
    pub down_proj: Linear<'a>, // [d, ffn]
}

pub struct DecoderLayer<'a> {
    pub self_attn: SelfAttn<'a>,
    pub mlp: Mlp<'a>,
    pub input_layernorm: WVec<'a>,          // [d]
    pub post_attention_layernorm: WVec<'a>, // [d]
}

/// `model.*` of the Hub checkpoint.
pub struct TextModel<'a> {
    pub embed_tokens: WMat<'a>, // [vocab, d]
    pub layers: Vec<DecoderLayer<'a>>,
    pub norm: WVec<'a>, // [d]
}

impl<'a> TextModel<'a> {
    pub fn load(st: &'a Store, c: &TextConfig) -> Result<TextModel<'a>> {
        let d = c.hidden;
        let (q, kv) = (c.heads * c.head_dim, c.kv_heads * c.head_dim);
        let mut layers = Vec::with_capacity(c.layers);
        for l in 0..c.layers {
            let p = format!("model.layers.{l}");
            layers.push(DecoderLayer {
                self_attn: SelfAttn {
                    q_proj: Linear::load(st, &format!("{p}.self_attn.q_proj"), q, d, true)?,
                    k_proj: Linear::load(st, &format!("{p}.self_attn.k_proj"), kv, d, true)?,
                    v_proj: Linear::load(st, &format!("{p}.self_attn.v_proj"), kv, d, true)?,
                    o_proj: Linear::load(st, &format!("{p}.self_attn.o_proj"), d, q, false)?,
                },
                mlp: Mlp {
                    gate_proj: Linear::load(st, &format!("{p}.mlp.gate_proj"), c.ffn, d, false)?,
                    up_proj: Linear::load(st, &format!("{p}.mlp.up_proj"), c.ffn, d, false)?,
                    down_proj: Linear::load(st, &format!("{p}.mlp.down_proj"), d, c.ffn, false)?,
                },
                input_layernorm: st.vec(&format!("{p}.input_layernorm.weight"), d)?,
                post_attention_layernorm: st.vec(&format!("{p}.post_attention_layernorm.weight"), d)?,
            });
        }
        Ok(TextModel { embed_tokens: st.mat("model.embed_tokens.weight", c.vocab, d)?, layers, norm: st.vec("model.norm.weight", d)? })
    }

    /// Widens the embedding row of `id` into `out` (f32 [d]). The caller has checked `id`.
    pub fn embed(&self, id: i64, out: &mut [f32]) {
        self.embed_tokens.row_into(id as usize, out);
    }
}

/// The decoder's buffers in a graph: activations for forwards of up to `max_m` rows and the
/// KV cache of `cap` positions.
#[derive(Clone)]
pub struct TextBufs {
    pub cap: usize,
    pub max_m: usize,
    pub x: BufId,       // f32 [max_m, d]  input embeddings, then the residual stream
    pub out: BufId,     // f32 [max_m, d]  post-norm hidden states of the last forward
    h: BufId,           // f32 [max_m, d]  normed input of a sub-block, o_proj / down_proj output
    q: BufId,           // f32 [max_m, heads*hd]
    pub k: BufId,       // f32 [max_m, kv_heads*hd] (post-RoPE)
    pub v: BufId,       // f32 [max_m, kv_heads*hd]
    att: BufId,         // f32 [max_m, heads*hd]
    gate: BufId,        // f32 [max_m, ffn]
    up: BufId,          // f32 [max_m, ffn]
    pub kc: Vec<BufId>, // per layer f32 [kv_heads, cap, hd]
    pub vc: Vec<BufId>, // per layer f32 [kv_heads, cap, hd]
    rope: RopeId,       // f64 [hd/2], positions < cap + 1
}

impl TextBufs {
    /// The same buffers with the forward's input (and residual stream) in `x` instead.
    pub fn with_input(&self, x: BufId) -> TextBufs {
        TextBufs { x, ..self.clone() }
    }

    pub fn new(g: &mut Graph, c: &TextConfig, cap: usize, max_m: usize) -> TextBufs {
        let (d, q, kv) = (c.hidden, c.heads * c.head_dim, c.kv_heads * c.head_dim);
        let mut inv_freq = vec![0f64; c.head_dim / 2];
        ops::rope_inv_freq(c.head_dim, c.rope_theta, &mut inv_freq);
        TextBufs {
            cap,
            max_m,
            x: g.buf("text.x", max_m * d),
            out: g.buf("text.out", max_m * d),
            h: g.buf("text.h", max_m * d),
            q: g.buf("text.q", max_m * q),
            k: g.buf("text.k", max_m * kv),
            v: g.buf("text.v", max_m * kv),
            att: g.buf("text.att", max_m * q),
            gate: g.buf("text.gate", max_m * c.ffn),
            up: g.buf("text.up", max_m * c.ffn),
            kc: (0..c.layers).map(|l| g.buf(format!("text.k_cache.{l}"), kv * cap)).collect(),
            vc: (0..c.layers).map(|l| g.buf(format!("text.v_cache.{l}"), kv * cap)).collect(),
            rope: g.rope(inv_freq, cap + 1),
        }
    }
}

/// Where a forward's post-RoPE keys and values of some rows go besides the cache: rows
/// `row0..row0 + rows` of layer l's k / v (f32 [rows, kv_heads*hd], head-major per token) into
/// `k[l]` / `v[l]`, for the layers l < k.len() (the plan KV of DESIGN §1).
pub struct KvTap<'t> {
    pub row0: usize,
    pub rows: usize,
    pub k: &'t [BufId],
    pub v: &'t [BufId],
}

impl<'a> TextModel<'a> {
    /// One causal forward of `rows` tokens whose input embeddings are in `b.x`, at cache
    /// positions start..start+rows with M-RoPE positions `pos` (i64 [3, pos_stride]): appends
    /// their K/V to the cache and leaves the post-norm hidden states in `b.out`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        g: &mut Graph<'a>,
        s: StageId,
        c: &TextConfig,
        b: &TextBufs,
        rows: Expr,
        pos: BufId,
        pos_stride: usize,
        start: Expr,
        tap: Option<KvTap>,
    ) {
        let (d, hd) = (c.hidden, c.head_dim);
        let nkv = c.kv_heads * hd;
        let (rd, rf) = (rows.times(d), rows.times(c.ffn));
        for (l, layer) in self.layers.iter().enumerate() {
            let a = &layer.self_attn;
            g.norm(s, NormKind::Rms, layer.input_layernorm, c.rms_eps, b.x, b.h, rows);
            g.linear(s, &a.q_proj, b.h, b.q, rows);
            g.linear(s, &a.k_proj, b.h, b.k, rows);
            g.linear(s, &a.v_proj, b.h, b.v, rows);
            for (x, heads) in [(b.q, c.heads), (b.k, c.kv_heads)] {
                let x = Strided { buf: x, off: 0, stride: heads * hd };
                g.op(s, Op::Rope { x, rows, heads, head_dim: hd, pos, pos_stride, sections: c.mrope_section, rope: b.rope });
            }
            g.op(s, Op::KvAppend { k: b.k, v: b.v, kc: b.kc[l], vc: b.vc[l], rows, kv_heads: c.kv_heads, head_dim: hd, cap: b.cap, start });
            if let Some(t) = &tap {
                if l < t.k.len() {
                    g.copy_c(s, b.k, t.row0 * nkv, t.k[l], 0, t.rows * nkv);
                    g.copy_c(s, b.v, t.row0 * nkv, t.v[l], 0, t.rows * nkv);
                }
            }
            g.op(
                s,
                Op::Attention { q: b.q, kc: b.kc[l], vc: b.vc[l], out: b.att, rows, heads: c.heads, kv_heads: c.kv_heads, head_dim: hd, cap: b.cap, start },
            );
            g.linear(s, &a.o_proj, b.att, b.h, rows);
            g.add(s, b.x, b.h, rd);
            let mlp = &layer.mlp;
            g.norm(s, NormKind::Rms, layer.post_attention_layernorm, c.rms_eps, b.x, b.h, rows);
            g.linear(s, &mlp.gate_proj, b.h, b.gate, rows);
            g.linear(s, &mlp.up_proj, b.h, b.up, rows);
            g.op(s, Op::SiluMul { gate: b.gate, up: b.up, len: rf });
            g.linear(s, &mlp.down_proj, b.gate, b.h, rows);
            g.add(s, b.x, b.h, rd);
        }
        g.norm(s, NormKind::Rms, self.norm, c.rms_eps, b.x, b.out, rows);
    }
}
