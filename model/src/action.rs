//! The RDT-1B-style action model's weights (`action.*`, DESIGN §1.3; names as
//! thu-ml/RoboticsDiffusionTransformer so RDT weights import by renaming). Opening a model with
//! an `action` section checks every tensor here.
//!
//! Forward (DESIGN §1.3): the state token and the H action rows go through `state_adaptor`; the
//! sequence `[t_emb, freq_emb, s, a_1..a_H] + x_pos_embed` runs through the blocks (q/k-normed
//! self-attention, cross-attention to the projected plan KV of the matching VLM layer followed
//! by the state token, GELU(tanh) FFN) and the final layer; the sampler turns that prediction
//! into the next sample. The plan part of each block's memory is prepared once per plan
//! ([`PlanMemory`]); everything an act touches lives in [`ActionState`], allocated at open.

use ftact_kernels::{ops, WVec};

use crate::config::{ActionConfig, NormKind, SamplerConfig, TextConfig};
use crate::error::Result;
use crate::linear::{Ctx, Linear};
use crate::plan::KvProj;
use crate::sampler::Sampler;
use crate::store::Store;

/// `mlp.0` → SiLU → `mlp.2` over a 256-wide sinusoid.
pub struct Embedder<'a> {
    pub mlp0: Linear<'a>, // [D, 256] + bias
    pub mlp2: Linear<'a>, // [D, D] + bias
}

pub struct SelfAttn<'a> {
    pub qkv: Linear<'a>,  // [3D, D] + bias, rows [q | k | v]
    pub proj: Linear<'a>, // [D, D] + bias
    pub q_norm: WVec<'a>, // [D/heads]
    pub k_norm: WVec<'a>, // [D/heads]
}

pub struct CrossAttn<'a> {
    pub q: Linear<'a>,    // [D, D] + bias
    pub kv: Linear<'a>,   // [2D, D] + bias, rows [k | v] (the state token's key and value)
    pub proj: Linear<'a>, // [D, D] + bias
    pub q_norm: WVec<'a>, // [D/heads]
    pub k_norm: WVec<'a>, // [D/heads]
}

pub struct Ffn<'a> {
    pub fc1: Linear<'a>, // [D, D] + bias
    pub fc2: Linear<'a>, // [D, D] + bias
}

pub struct Block<'a> {
    pub norm1: WVec<'a>, // [D]
    pub attn: SelfAttn<'a>,
    pub norm2: WVec<'a>, // [D]
    pub cross_attn: CrossAttn<'a>,
    pub norm3: WVec<'a>, // [D]
    pub ffn: Ffn<'a>,
}

pub struct FinalLayer<'a> {
    pub norm_final: WVec<'a>, // [D]
    pub fc1: Linear<'a>,      // `ffn_final.fc1`: [D, D] + bias
    pub fc2: Linear<'a>,      // `ffn_final.fc2`: [A, D] + bias
}

/// `action.model.*`
pub struct Rdt<'a> {
    pub t_embedder: Embedder<'a>,
    pub freq_embedder: Embedder<'a>,
    pub x_pos_embed: WVec<'a>, // stored [1, H+3, D], viewed flat as [(H+3)·D]
    pub blocks: Vec<Block<'a>>,
    pub final_layer: FinalLayer<'a>,
}

/// `action.*`
pub struct ActionModel<'a> {
    pub model: Rdt<'a>,
    pub state_adaptor: [Linear<'a>; 3], // `.0` [D, 2A], `.2` [D, D], `.4` [D, D], all + bias
}

impl<'a> ActionModel<'a> {
    pub fn load(st: &'a Store, c: &ActionConfig) -> Result<ActionModel<'a>> {
        let (d, a, hd) = (c.hidden, c.action_dim, c.hidden / c.heads);
        let emb = |p: &str| -> Result<Embedder<'a>> {
            Ok(Embedder { mlp0: Linear::load(st, &format!("{p}.mlp.0"), d, 256, true)?, mlp2: Linear::load(st, &format!("{p}.mlp.2"), d, d, true)? })
        };
        let pos = st.mat_nd("action.model.x_pos_embed", &[1, c.horizon + 3, d])?;
        let x_pos_embed = WVec { bytes: pos.bytes, wtype: pos.wtype, len: (c.horizon + 3) * d };
        let mut blocks = Vec::with_capacity(c.depth);
        for b in 0..c.depth {
            let p = format!("action.model.blocks.{b}");
            let l = |s: &str, o: usize, i: usize| Linear::load(st, &format!("{p}.{s}"), o, i, true);
            let v = |s: &str, n: usize| st.vec(&format!("{p}.{s}.weight"), n);
            blocks.push(Block {
                norm1: v("norm1", d)?,
                attn: SelfAttn { qkv: l("attn.qkv", 3 * d, d)?, proj: l("attn.proj", d, d)?, q_norm: v("attn.q_norm", hd)?, k_norm: v("attn.k_norm", hd)? },
                norm2: v("norm2", d)?,
                cross_attn: CrossAttn {
                    q: l("cross_attn.q", d, d)?,
                    kv: l("cross_attn.kv", 2 * d, d)?,
                    proj: l("cross_attn.proj", d, d)?,
                    q_norm: v("cross_attn.q_norm", hd)?,
                    k_norm: v("cross_attn.k_norm", hd)?,
                },
                norm3: v("norm3", d)?,
                ffn: Ffn { fc1: l("ffn.fc1", d, d)?, fc2: l("ffn.fc2", d, d)? },
            });
        }
        let final_layer = FinalLayer {
            norm_final: st.vec("action.model.final_layer.norm_final.weight", d)?,
            fc1: Linear::load(st, "action.model.final_layer.ffn_final.fc1", d, d, true)?,
            fc2: Linear::load(st, "action.model.final_layer.ffn_final.fc2", a, d, true)?,
        };
        Ok(ActionModel {
            model: Rdt { t_embedder: emb("action.model.t_embedder")?, freq_embedder: emb("action.model.freq_embedder")?, x_pos_embed, blocks, final_layer },
            state_adaptor: [
                Linear::load(st, "action.state_adaptor.0", d, 2 * a, true)?,
                Linear::load(st, "action.state_adaptor.2", d, d, true)?,
                Linear::load(st, "action.state_adaptor.4", d, d, true)?,
            ],
        })
    }
}

/// The action model's norms (norm1/2/3, the q/k norms, norm_final) per `action.norm`.
fn norm(kind: NormKind, eps: f32, x: &[f32], w: WVec, out: &mut [f32]) {
    match kind {
        NormKind::Rms => ops::rmsnorm(x, w, eps, out),
        NormKind::TimmVar => ops::varnorm(x, w, eps, out),
    }
}

/// Linear → GELU(tanh) → Linear → GELU(tanh) → Linear over `m` rows of `cat(x, mask)`.
fn adaptor(ctx: &Ctx, l: &[Linear; 3], x: &[f32], m: usize, h1: &mut [f32], h2: &mut [f32], out: &mut [f32]) {
    let d = l[0].out_features();
    l[0].forward(ctx, x, m, h1);
    ops::gelu_tanh(&mut h1[..m * d]);
    l[1].forward(ctx, h1, m, h2);
    ops::gelu_tanh(&mut h2[..m * d]);
    l[2].forward(ctx, h2, m, out);
}

/// cat(cos(t·f), sin(t·f)), f_i = exp(−ln(10000)·i/128), i < 128; computed in f64.
pub(crate) fn sinusoid(t: f64, out: &mut [f32] /* f32 [256] */) {
    let half = out.len() / 2;
    for i in 0..half {
        let f = (-(10000f64).ln() * i as f64 / half as f64).exp();
        out[i] = (t * f).cos() as f32;
        out[half + i] = (t * f).sin() as f32;
    }
}

/// The plan conditioning of every block, prepared once per plan: the K plan tokens' keys
/// (`plan.kv_proj.k`, then block b's `cross_attn.k_norm`) and values (`plan.kv_proj.v`).
pub struct PlanMemory {
    pub k: Vec<f32>, // f32 [N, K, D] (k-normed)
    pub v: Vec<f32>, // f32 [N, K, D]
    flat: Vec<f32>,  // f32 [K, kv_heads*hd] one layer's cached K or V, head-major per token
    raw: Vec<f32>,   // f32 [K, D]
}

impl PlanMemory {
    pub fn new(a: &ActionConfig, t: &TextConfig, k: usize) -> PlanMemory {
        let d = a.hidden;
        PlanMemory { k: vec![0.0; a.depth * k * d], v: vec![0.0; a.depth * k * d], flat: vec![0.0; k * t.kv_heads * t.head_dim], raw: vec![0.0; k * d] }
    }

    pub fn bytes(&self) -> usize {
        4 * (self.k.len() + self.v.len() + self.flat.len() + self.raw.len())
    }
}

/// Scratch of one act, sized at open for the model's horizon, depth and sampler.
pub struct ActionState {
    pub sampler: Sampler,
    seq: usize,
    x: Vec<f32>,          // f32 [H+3, D] token stream
    nrm: Vec<f32>,        // f32 [H+3, D]
    qkv: Vec<f32>,        // f32 [H+3, 3D]
    q: Vec<f32>,          // f32 [H+3, D]
    k: Vec<f32>,          // f32 [H+3, D]
    v: Vec<f32>,          // f32 [H+3, D]
    att: Vec<f32>,        // f32 [H+3, D]
    tmp: Vec<f32>,        // f32 [H+3, D]
    ff: Vec<f32>,         // f32 [H+3, D]
    ad_in: Vec<f32>,      // f32 [H, 2A] cat(x_i, mask)
    ad1: Vec<f32>,        // f32 [H, D]
    ad2: Vec<f32>,        // f32 [H, D]
    s_in: Vec<f32>,       // f32 [2A] cat(state, mask)
    s: Vec<f32>,          // f32 [D] the state token
    freq_tok: Vec<f32>,   // f32 [D]
    sin: Vec<f32>,        // f32 [256]
    emb1: Vec<f32>,       // f32 [D]
    state_kv: Vec<f32>,   // f32 [N, 2D] per block: the state token's key (k-normed) then value
    kvtmp: Vec<f32>,      // f32 [2D]
    mem_k: Vec<f32>,      // f32 [K+1, D] one block's memory keys
    mem_v: Vec<f32>,      // f32 [K+1, D]
    out: Vec<f32>,        // f32 [H, A] the model's prediction
    pub sample: Vec<f32>, // f32 [H, A] the current sample
    /// f32 [S+1, H, A]: the sample before each step and after the last (before the mask)
    pub sampler_x: Vec<f32>,
    /// f32 [H, A]: the final sample × mask
    pub actions: Vec<f32>,
    scores: Vec<f32>, // f32 [threads, max(H+3, K+1)]
}

impl ActionState {
    pub fn new(a: &ActionConfig, sampler: &SamplerConfig, k: usize, threads: usize) -> Result<ActionState> {
        let (d, h, ad) = (a.hidden, a.horizon, a.action_dim);
        let seq = h + 3;
        let sampler = Sampler::new(sampler, h * ad)?;
        let steps = sampler.steps();
        Ok(ActionState {
            sampler,
            seq,
            x: vec![0.0; seq * d],
            nrm: vec![0.0; seq * d],
            qkv: vec![0.0; seq * 3 * d],
            q: vec![0.0; seq * d],
            k: vec![0.0; seq * d],
            v: vec![0.0; seq * d],
            att: vec![0.0; seq * d],
            tmp: vec![0.0; seq * d],
            ff: vec![0.0; seq * d],
            ad_in: vec![0.0; h * 2 * ad],
            ad1: vec![0.0; h * d],
            ad2: vec![0.0; h * d],
            s_in: vec![0.0; 2 * ad],
            s: vec![0.0; d],
            freq_tok: vec![0.0; d],
            sin: vec![0.0; 256],
            emb1: vec![0.0; d],
            state_kv: vec![0.0; a.depth * 2 * d],
            kvtmp: vec![0.0; 2 * d],
            mem_k: vec![0.0; (k + 1) * d],
            mem_v: vec![0.0; (k + 1) * d],
            out: vec![0.0; h * ad],
            sample: vec![0.0; h * ad],
            sampler_x: vec![0.0; (steps + 1) * h * ad],
            actions: vec![0.0; h * ad],
            scores: vec![0.0; threads.max(1) * seq.max(k + 1)],
        })
    }

    pub fn bytes(&self) -> usize {
        let f = [
            &self.x,
            &self.nrm,
            &self.qkv,
            &self.q,
            &self.k,
            &self.v,
            &self.att,
            &self.tmp,
            &self.ff,
            &self.ad_in,
            &self.ad1,
            &self.ad2,
            &self.s_in,
            &self.s,
            &self.freq_tok,
            &self.sin,
            &self.emb1,
            &self.state_kv,
            &self.kvtmp,
            &self.mem_k,
            &self.mem_v,
            &self.out,
            &self.sample,
            &self.sampler_x,
            &self.actions,
            &self.scores,
        ];
        4 * f.iter().map(|v| v.len()).sum::<usize>() + self.sampler.bytes()
    }
}

impl ActionModel<'_> {
    /// Projects a plan's KV (f32 [N, 2, kv_heads, K, hd]) into every block's memory.
    #[allow(clippy::too_many_arguments)] // the weights, both configs, K, the input and the output
    pub fn plan_memory(&self, ctx: &Ctx, kv_proj: &KvProj, a: &ActionConfig, t: &TextConfig, k: usize, plan_kv: &[f32], mem: &mut PlanMemory) {
        let (d, hd_a) = (a.hidden, a.hidden / a.heads);
        let (kvh, hd) = (t.kv_heads, t.head_dim);
        let w = kvh * hd;
        for b in 0..a.depth {
            for (kind, proj) in [(0usize, &kv_proj.k), (1, &kv_proj.v)] {
                // token j: the kv_heads × hd values of layer b, head-major (k_proj's output order)
                for j in 0..k {
                    for h in 0..kvh {
                        let src = (((b * 2 + kind) * kvh + h) * k + j) * hd;
                        mem.flat[j * w + h * hd..j * w + (h + 1) * hd].copy_from_slice(&plan_kv[src..src + hd]);
                    }
                }
                let dst = &mut (if kind == 0 { &mut mem.k } else { &mut mem.v })[b * k * d..(b + 1) * k * d];
                if kind == 0 {
                    proj.forward(ctx, &mem.flat, k, &mut mem.raw);
                    norm(a.norm, a.norm_eps, &mem.raw, self.model.blocks[b].cross_attn.k_norm, dst);
                    let _ = hd_a;
                } else {
                    proj.forward(ctx, &mem.flat, k, dst);
                }
            }
        }
    }

    /// One act: samples an action chunk from `noise` (f32 [H, A]) conditioned on the plan memory,
    /// the robot state (f32 [A]) and mask (f32 [A]); results in `st.actions`, every
    /// intermediate sample in `st.sampler_x`.
    #[allow(clippy::too_many_arguments)]
    pub fn act(
        &self,
        ctx: &Ctx,
        a: &ActionConfig,
        k: usize,
        st: &mut ActionState,
        mem: &PlanMemory,
        state: &[f32],
        mask: &[f32],
        noise: &[f32],
        ctrl_freq: f32,
    ) {
        let (d, h, ad, heads) = (a.hidden, a.horizon, a.action_dim, a.heads);
        let hd = d / heads;
        let seq = st.seq;
        let m = &self.model;

        // The state token and each block's state key/value: fixed for the whole act.
        st.s_in[..ad].copy_from_slice(state);
        st.s_in[ad..].copy_from_slice(mask);
        adaptor(ctx, &self.state_adaptor, &st.s_in, 1, &mut st.ad1, &mut st.ad2, &mut st.s);
        for (b, blk) in m.blocks.iter().enumerate() {
            blk.cross_attn.kv.forward(ctx, &st.s, 1, &mut st.kvtmp);
            let dst = &mut st.state_kv[b * 2 * d..(b + 1) * 2 * d];
            norm(a.norm, a.norm_eps, &st.kvtmp[..d], blk.cross_attn.k_norm, &mut dst[..d]);
            dst[d..].copy_from_slice(&st.kvtmp[d..]);
        }
        sinusoid(ctrl_freq as f64, &mut st.sin);
        m.freq_embedder.mlp0.forward(ctx, &st.sin, 1, &mut st.emb1);
        ops::silu(&mut st.emb1);
        m.freq_embedder.mlp2.forward(ctx, &st.emb1, 1, &mut st.freq_tok);

        st.sample.copy_from_slice(noise);
        st.sampler.reset();
        let steps = st.sampler.steps();
        let chunk = h * ad;
        for i in 0..steps {
            st.sampler_x[i * chunk..(i + 1) * chunk].copy_from_slice(&st.sample);
            // tokens: [t_emb, freq_emb, s, a_1..a_H] + x_pos_embed
            sinusoid(st.sampler.timestep(i), &mut st.sin);
            m.t_embedder.mlp0.forward(ctx, &st.sin, 1, &mut st.emb1);
            ops::silu(&mut st.emb1);
            m.t_embedder.mlp2.forward(ctx, &st.emb1, 1, &mut st.x[..d]);
            st.x[d..2 * d].copy_from_slice(&st.freq_tok);
            st.x[2 * d..3 * d].copy_from_slice(&st.s);
            for r in 0..h {
                st.ad_in[r * 2 * ad..r * 2 * ad + ad].copy_from_slice(&st.sample[r * ad..(r + 1) * ad]);
                st.ad_in[r * 2 * ad + ad..(r + 1) * 2 * ad].copy_from_slice(mask);
            }
            adaptor(ctx, &self.state_adaptor, &st.ad_in, h, &mut st.ad1, &mut st.ad2, &mut st.x[3 * d..]);
            for r in 0..seq {
                for c in 0..d {
                    st.x[r * d + c] += m.x_pos_embed.get(r * d + c);
                }
            }
            for (b, blk) in m.blocks.iter().enumerate() {
                // self-attention with per-head q/k norms
                norm(a.norm, a.norm_eps, &st.x, blk.norm1, &mut st.nrm);
                blk.attn.qkv.forward(ctx, &st.nrm, seq, &mut st.qkv);
                for r in 0..seq {
                    let row = &st.qkv[r * 3 * d..(r + 1) * 3 * d];
                    st.tmp[r * d..(r + 1) * d].copy_from_slice(&row[..d]);
                    st.ff[r * d..(r + 1) * d].copy_from_slice(&row[d..2 * d]);
                    st.v[r * d..(r + 1) * d].copy_from_slice(&row[2 * d..]);
                }
                norm(a.norm, a.norm_eps, &st.tmp, blk.attn.q_norm, &mut st.q);
                norm(a.norm, a.norm_eps, &st.ff, blk.attn.k_norm, &mut st.k);
                ops::attention_full(&ctx.pool, &st.q, d, seq, &st.k, &st.v, d, seq, heads, hd, &mut st.scores, &mut st.att);
                blk.attn.proj.forward(ctx, &st.att, seq, &mut st.tmp);
                ops::add_into(&mut st.x, &st.tmp);

                // cross-attention: K plan tokens then the state token
                norm(a.norm, a.norm_eps, &st.x, blk.norm2, &mut st.nrm);
                blk.cross_attn.q.forward(ctx, &st.nrm, seq, &mut st.tmp);
                norm(a.norm, a.norm_eps, &st.tmp, blk.cross_attn.q_norm, &mut st.q);
                st.mem_k[..k * d].copy_from_slice(&mem.k[b * k * d..(b + 1) * k * d]);
                st.mem_v[..k * d].copy_from_slice(&mem.v[b * k * d..(b + 1) * k * d]);
                let skv = &st.state_kv[b * 2 * d..(b + 1) * 2 * d];
                st.mem_k[k * d..].copy_from_slice(&skv[..d]);
                st.mem_v[k * d..].copy_from_slice(&skv[d..]);
                ops::attention_full(&ctx.pool, &st.q, d, seq, &st.mem_k, &st.mem_v, d, k + 1, heads, hd, &mut st.scores, &mut st.att);
                blk.cross_attn.proj.forward(ctx, &st.att, seq, &mut st.tmp);
                ops::add_into(&mut st.x, &st.tmp);

                // FFN
                norm(a.norm, a.norm_eps, &st.x, blk.norm3, &mut st.nrm);
                blk.ffn.fc1.forward(ctx, &st.nrm, seq, &mut st.ff);
                ops::gelu_tanh(&mut st.ff);
                blk.ffn.fc2.forward(ctx, &st.ff, seq, &mut st.tmp);
                ops::add_into(&mut st.x, &st.tmp);
            }
            let fl = &m.final_layer;
            norm(a.norm, a.norm_eps, &st.x[3 * d..], fl.norm_final, &mut st.nrm[..h * d]);
            fl.fc1.forward(ctx, &st.nrm, h, &mut st.ff);
            ops::gelu_tanh(&mut st.ff[..h * d]);
            fl.fc2.forward(ctx, &st.ff, h, &mut st.out);
            st.sampler.step(i, &st.out, &mut st.sample);
        }
        st.sampler_x[steps * chunk..].copy_from_slice(&st.sample);
        for (row, x) in st.actions[..h * ad].chunks_exact_mut(ad).zip(st.sample.chunks_exact(ad)) {
            for ((y, &v), &m) in row.iter_mut().zip(x).zip(mask) {
                *y = v * m;
            }
        }
    }
}
