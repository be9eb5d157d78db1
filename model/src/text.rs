//! The Qwen2.5 text decoder (Hugging Face transformers `qwen2_5_vl` `Qwen2_5_VLTextModel`):
//! pre-norm blocks, q/k/v with bias and o without, GQA, M-RoPE (rotate_half, sections from
//! config), SwiGLU MLP, final RMSNorm. The forward pass writes K/V into a cache allocated once
//! for the longest sequence the model can see and allocates nothing.

use ftact_kernels::{ops, WMat, WVec};

use crate::config::TextConfig;
use crate::error::Result;
use crate::linear::{Ctx, Linear};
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

/// Activations and the KV cache of the text decoder, sized once for `cap` positions and
/// forwards of at most `max_m` tokens.
pub struct TextState {
    pub cap: usize,
    pub max_m: usize,
    pub k_cache: Vec<f32>, // f32 [layers, kv_heads, cap, hd] (post-RoPE keys, as HF caches them)
    pub v_cache: Vec<f32>, // f32 [layers, kv_heads, cap, hd]
    pub x: Vec<f32>,       // f32 [max_m, d]  input embeddings, then the residual stream
    pub out: Vec<f32>,     // f32 [max_m, d]  post-norm hidden states of the last forward
    h: Vec<f32>,           // f32 [max_m, d]  normed input of a sub-block
    q: Vec<f32>,           // f32 [max_m, heads*hd]
    k: Vec<f32>,           // f32 [max_m, kv_heads*hd]
    v: Vec<f32>,           // f32 [max_m, kv_heads*hd]
    att: Vec<f32>,         // f32 [max_m, heads*hd]
    gate: Vec<f32>,        // f32 [max_m, ffn]
    up: Vec<f32>,          // f32 [max_m, ffn]
    scores: Vec<f32>,      // f32 [threads, cap]
    inv_freq: Vec<f64>,    // f64 [hd/2]
}

impl TextState {
    pub fn new(c: &TextConfig, cap: usize, max_m: usize, threads: usize) -> TextState {
        let (d, q, kv) = (c.hidden, c.heads * c.head_dim, c.kv_heads * c.head_dim);
        let mut inv_freq = vec![0f64; c.head_dim / 2];
        ops::rope_inv_freq(c.head_dim, c.rope_theta, &mut inv_freq);
        TextState {
            cap,
            max_m,
            k_cache: vec![0.0; c.layers * kv * cap],
            v_cache: vec![0.0; c.layers * kv * cap],
            x: vec![0.0; max_m * d],
            out: vec![0.0; max_m * d],
            h: vec![0.0; max_m * d],
            q: vec![0.0; max_m * q],
            k: vec![0.0; max_m * kv],
            v: vec![0.0; max_m * kv],
            att: vec![0.0; max_m * q],
            gate: vec![0.0; max_m * c.ffn],
            up: vec![0.0; max_m * c.ffn],
            scores: vec![0.0; threads.max(1) * cap],
            inv_freq,
        }
    }

    /// Bytes of scratch this state holds (reported by the engine).
    pub fn bytes(&self) -> usize {
        4 * (self.k_cache.len()
            + self.v_cache.len()
            + self.x.len()
            + self.out.len()
            + self.h.len()
            + self.q.len()
            + self.k.len()
            + self.v.len()
            + self.att.len()
            + self.gate.len()
            + self.up.len()
            + self.scores.len())
            + 8 * self.inv_freq.len()
    }

    /// Cached key of layer `l`, kv head `h`, position `p`: f32 [hd].
    pub fn cached_k(&self, c: &TextConfig, l: usize, h: usize, p: usize) -> &[f32] {
        let o = ((l * c.kv_heads + h) * self.cap + p) * c.head_dim;
        &self.k_cache[o..o + c.head_dim]
    }

    pub fn cached_v(&self, c: &TextConfig, l: usize, h: usize, p: usize) -> &[f32] {
        let o = ((l * c.kv_heads + h) * self.cap + p) * c.head_dim;
        &self.v_cache[o..o + c.head_dim]
    }
}

impl TextModel<'_> {
    /// One causal forward of `m` tokens whose input embeddings are in `st.x[..m*d]`, at cache
    /// positions `start..start+m` with M-RoPE positions `pos` (i64 [3, m]). Writes their K/V into
    /// the cache and the post-norm hidden states into `st.out[..m*d]`. The caller guarantees
    /// `m <= st.max_m` and `start + m <= st.cap`.
    pub fn forward(&self, ctx: &Ctx, c: &TextConfig, st: &mut TextState, m: usize, pos: &[i64], start: usize) {
        debug_assert!(m <= st.max_m && start + m <= st.cap && pos.len() == 3 * m);
        let (d, hd) = (c.hidden, c.head_dim);
        let (nq, nkv) = (c.heads * hd, c.kv_heads * hd);
        let cap = st.cap;
        for (l, layer) in self.layers.iter().enumerate() {
            let a = &layer.self_attn;
            ops::rmsnorm(&st.x[..m * d], layer.input_layernorm, c.rms_eps, &mut st.h[..m * d]);
            a.q_proj.forward(ctx, &st.h, m, &mut st.q);
            a.k_proj.forward(ctx, &st.h, m, &mut st.k);
            a.v_proj.forward(ctx, &st.h, m, &mut st.v);
            ops::mrope(&mut st.q[..m * nq], m, c.heads, hd, pos, c.mrope_section, &st.inv_freq);
            ops::mrope(&mut st.k[..m * nkv], m, c.kv_heads, hd, pos, c.mrope_section, &st.inv_freq);
            // k, v: [m, kv_heads, hd] → cache layer l: [kv_heads, cap, hd]
            let layer_off = l * nkv * cap;
            for r in 0..m {
                for h in 0..c.kv_heads {
                    let src = (r * c.kv_heads + h) * hd;
                    let dst = layer_off + (h * cap + start + r) * hd;
                    st.k_cache[dst..dst + hd].copy_from_slice(&st.k[src..src + hd]);
                    st.v_cache[dst..dst + hd].copy_from_slice(&st.v[src..src + hd]);
                }
            }
            let kc = &st.k_cache[layer_off..layer_off + nkv * cap];
            let vc = &st.v_cache[layer_off..layer_off + nkv * cap];
            ops::attention(&ctx.pool, &st.q[..m * nq], m, c.heads, c.kv_heads, hd, kc, vc, cap, start, &mut st.scores, &mut st.att[..m * nq]);
            a.o_proj.forward(ctx, &st.att, m, &mut st.h);
            ops::add_into(&mut st.x[..m * d], &st.h[..m * d]);

            let mlp = &layer.mlp;
            ops::rmsnorm(&st.x[..m * d], layer.post_attention_layernorm, c.rms_eps, &mut st.h[..m * d]);
            mlp.gate_proj.forward(ctx, &st.h, m, &mut st.gate);
            mlp.up_proj.forward(ctx, &st.h, m, &mut st.up);
            ops::silu_mul(&mut st.gate[..m * c.ffn], &st.up[..m * c.ffn]);
            mlp.down_proj.forward(ctx, &st.gate, m, &mut st.h);
            ops::add_into(&mut st.x[..m * d], &st.h[..m * d]);
        }
        ops::rmsnorm(&st.x[..m * d], self.norm, c.rms_eps, &mut st.out[..m * d]);
    }
}
