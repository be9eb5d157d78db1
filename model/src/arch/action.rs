//! The RDT-1B-style action model's weights (`action.*`, DESIGN §1.3; names as
//! thu-ml/RoboticsDiffusionTransformer so RDT weights import by renaming). Opening a model with
//! an `action` section checks every tensor here.
//!
//! Forward (DESIGN §1.3), the actor's graph: the state token and the H action rows go through
//! `state_adaptor`; the sequence `[t_emb, freq_emb, s, a_1..a_H] + x_pos_embed` runs through the
//! blocks (q/k-normed self-attention, cross-attention to the projected plan KV of the matching
//! VLM layer followed by the state token, GELU(tanh) FFN) and the final layer; the sampler turns
//! that prediction into the next sample. Stage `act_tables`, run once after compiling: the t
//! tokens of all S sampler steps (`t_embedder` on the fixed schedule's sinusoids, one batched
//! MLP). Stage `act`, every act: the prelude (state token, its key and value in row K of every
//! block's memory, the ctrl_freq token), then per sampler step its t token copied in, the adaptor
//! input, the model and the scheduler update, with every sample kept in the trajectory. The plan
//! part of each block's memory (rows 0..K) is the planner's output ([`PlanMemory`],
//! arch/plan.rs), loaded when a new plan is taken.

use ftact_kernels::WVec;

use crate::config::ActionConfig;
use crate::error::{ModelError, Result};
use crate::graph::{Act, BufId, Expr, Graph, HostIo, Op, SamplerId, StageId, Strided};
use crate::linear::Linear;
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
}

impl PlanMemory {
    pub fn new(a: &ActionConfig, k: usize) -> PlanMemory {
        let d = a.hidden;
        PlanMemory { k: vec![0.0; a.depth * k * d], v: vec![0.0; a.depth * k * d] }
    }

    pub fn bytes(&self) -> usize {
        4 * (self.k.len() + self.v.len())
    }
}

/// The actor graph's buffers the host side touches.
pub struct ActGraph {
    /// Run once after compiling, before the first `stage`: the timestep tokens.
    pub tables: StageId,
    pub stage: StageId,
    s_in: BufId,            // f32 [2A] cat(state, mask)
    xs: BufId,              // f32 [H, A] the sample: the noise in
    sin_f: BufId,           // f32 [256] sinusoid(ctrl_freq)
    mem_k: Vec<BufId>,      // per block f32 [K+1, D]: the plan's keys, then the state token's
    mem_v: Vec<BufId>,      // per block f32 [K+1, D]
    pub traj: BufId,        // f32 [S+1, H, A] the sample before each step and after the last
    pub sampler: SamplerId, //
    timesteps: Vec<f64>,    // f64 [S]
    sin: Vec<f32>,          // f32 [256] host scratch
    kd: usize,              // K·D
    chunk: usize,           // H·A
}

/// `rows r0..r1` of a fused linear layer (its weight rows and bias elements), zero-copy.
fn part<'a>(l: &Linear<'a>, i: usize, n: usize) -> Linear<'a> {
    let w = l.weight;
    let rb = w.wtype.row_bytes(w.cols);
    let weight = ftact_kernels::WMat { bytes: &w.bytes[i * n * rb..(i + 1) * n * rb], wtype: w.wtype, rows: n, cols: w.cols };
    let bias = l.bias.map(|b| {
        let s = b.wtype.row_bytes(1);
        WVec { bytes: &b.bytes[i * n * s..(i + 1) * n * s], wtype: b.wtype, len: n }
    });
    Linear { weight, bias }
}

impl<'a> ActionModel<'a> {
    /// The actor's graph for K plan tokens.
    pub fn build(&self, a: &ActionConfig, k: usize) -> Result<(Graph<'a>, ActGraph)> {
        let (d, h, ad, heads) = (a.hidden, a.horizon, a.action_dim, a.heads);
        if heads == 0 || d % heads != 0 {
            return Err(ModelError::Unsupported { what: format!("action: hidden {d} is not a multiple of heads {heads}") });
        }
        let hd = d / heads;
        let seq = h + 3;
        let (nk, eps) = (a.norm, a.norm_eps);
        let sampler = Sampler::new(&a.sampler, h * ad)?;
        let steps = sampler.steps();
        let chunk = h * ad;
        let timesteps = sampler.timesteps().to_vec();
        let mut g = Graph::new();
        let t = |g: &mut Graph<'a>, name: &str, n: usize| g.buf(format!("act.{name}"), n);
        let x = t(&mut g, "x", seq * d); // token stream
        let nrm = t(&mut g, "normed", seq * d);
        let qt = t(&mut g, "q_raw", seq * d);
        let kt = t(&mut g, "k_raw", seq * d);
        let q = t(&mut g, "q", seq * d); // q-normed
        let kk = t(&mut g, "k", seq * d); // k-normed
        let v = t(&mut g, "v", seq * d);
        let att = t(&mut g, "att", seq * d);
        let tmp = t(&mut g, "tmp", seq * d);
        let ff = t(&mut g, "ff", seq * d);
        let xh = t(&mut g, "x_actions", h * d); // the last H tokens
        let a1 = t(&mut g, "adaptor_h1", h * d);
        let a2 = t(&mut g, "adaptor_h2", h * d);
        let adout = t(&mut g, "adaptor_out", h * d);
        let st = t(&mut g, "state_token", d);
        let e1 = t(&mut g, "embedder_hidden", d);
        // the timestep tokens of all S steps and their embedder's hidden layer (the tables stage)
        let t_all = t(&mut g, "t_tokens", steps * d);
        let e1_all = t(&mut g, "t_embedder_hidden", steps * d);
        let ft = t(&mut g, "freq_token", d);
        let kvtmp = t(&mut g, "state_kv", 2 * d);
        let skn = t(&mut g, "state_key", d); // k-normed
        let out = t(&mut g, "model_out", chunk); // [H, A]
        let ad_in = t(&mut g, "adaptor_in", h * 2 * ad);
        let hist = t(&mut g, "x0_history", chunk);
        let traj = t(&mut g, "sampler_x", (steps + 1) * chunk);
        let s_in = g.input("act.state_in", 2 * ad);
        let xs = g.input("act.sample", chunk);
        let sin_f = g.input("act.sin_ctrl_freq", 256);
        let mem_k: Vec<BufId> = (0..a.depth).map(|b| g.input(format!("act.memory_k.{b}"), (k + 1) * d)).collect();
        let mem_v: Vec<BufId> = (0..a.depth).map(|b| g.input(format!("act.memory_v.{b}"), (k + 1) * d)).collect();
        let mut sin_host = vec![0f32; steps * 256];
        for i in 0..steps {
            sinusoid(sampler.timestep(i), &mut sin_host[i * 256..(i + 1) * 256]);
        }
        let sin_all = g.constant("act.sin_t_all_steps", sin_host); // f32 [S, 256]
        let sid = g.sampler(sampler);
        let m = &self.model;
        // The timestep tokens depend on the weights and the fixed schedule only: the tables
        // stage computes all S in one batched MLP, once (`ActGraph::tables`), and every act
        // copies them in.
        let tab = g.stage("act_tables");
        g.linear(tab, &m.t_embedder.mlp0, sin_all, e1_all, Expr::c(steps));
        g.act(tab, Act::Silu, e1_all, Expr::c(steps * d));
        g.linear(tab, &m.t_embedder.mlp2, e1_all, t_all, Expr::c(steps));
        let s = g.stage("act");
        let sa = &self.state_adaptor;
        let c1 = Expr::c(1);
        // Linear → GELU(tanh) → Linear → GELU(tanh) → Linear over `rows` rows
        let adaptor = |g: &mut Graph<'a>, inp: BufId, rows: usize, dst: BufId| {
            g.linear(s, &sa[0], inp, a1, Expr::c(rows));
            g.act(s, Act::GeluTanh, a1, Expr::c(rows * d));
            g.linear(s, &sa[1], a1, a2, Expr::c(rows));
            g.act(s, Act::GeluTanh, a2, Expr::c(rows * d));
            g.linear(s, &sa[2], a2, dst, Expr::c(rows));
        };
        // the prelude: the state token, its key / value in every block's memory, the freq token
        adaptor(&mut g, s_in, 1, st);
        for (b, blk) in m.blocks.iter().enumerate() {
            g.linear(s, &blk.cross_attn.kv, st, kvtmp, c1);
            g.norm(s, nk, blk.cross_attn.k_norm, eps, kvtmp, skn, Expr::c(heads));
            g.copy_c(s, skn, 0, mem_k[b], k * d, d);
            g.copy_c(s, kvtmp, d, mem_v[b], k * d, d);
        }
        g.linear(s, &m.freq_embedder.mlp0, sin_f, e1, c1);
        g.act(s, Act::Silu, e1, Expr::c(d));
        g.linear(s, &m.freq_embedder.mlp2, e1, ft, c1);
        let full = |q: BufId, kb: BufId, vb: BufId, n: usize| Op::AttentionFull {
            q: Strided { buf: q, off: 0, stride: d },
            k: Strided { buf: kb, off: 0, stride: d },
            v: Strided { buf: vb, off: 0, stride: d },
            out: att,
            m: seq,
            n,
            heads,
            head_dim: hd,
        };
        let (rs, rh) = (Expr::c(seq), Expr::c(h));
        for i in 0..steps {
            g.copy_c(s, xs, 0, traj, i * chunk, chunk);
            g.op(s, Op::AdaptorIn { x: xs, mask: s_in, mask_off: ad, dst: ad_in, rows: h, width: ad });
            // tokens: [t_emb, freq_emb, s, a_1..a_H] + x_pos_embed
            adaptor(&mut g, ad_in, h, adout);
            g.copy_c(s, t_all, i * d, x, 0, d);
            g.copy_c(s, ft, 0, x, d, d);
            g.copy_c(s, st, 0, x, 2 * d, d);
            g.copy_c(s, adout, 0, x, 3 * d, h * d);
            let pe = g.vec(m.x_pos_embed);
            g.op(s, Op::AddWeight { y: x, w: pe });
            for (b, blk) in m.blocks.iter().enumerate() {
                // self-attention with per-head q/k norms
                g.norm(s, nk, blk.norm1, eps, x, nrm, rs);
                g.linear(s, &part(&blk.attn.qkv, 0, d), nrm, qt, rs);
                g.linear(s, &part(&blk.attn.qkv, 1, d), nrm, kt, rs);
                g.linear(s, &part(&blk.attn.qkv, 2, d), nrm, v, rs);
                g.norm(s, nk, blk.attn.q_norm, eps, qt, q, Expr::c(seq * heads));
                g.norm(s, nk, blk.attn.k_norm, eps, kt, kk, Expr::c(seq * heads));
                g.op(s, full(q, kk, v, seq));
                g.linear(s, &blk.attn.proj, att, tmp, rs);
                g.add(s, x, tmp, Expr::c(seq * d));
                // cross-attention: K plan tokens, then the state token
                g.norm(s, nk, blk.norm2, eps, x, nrm, rs);
                g.linear(s, &blk.cross_attn.q, nrm, qt, rs);
                g.norm(s, nk, blk.cross_attn.q_norm, eps, qt, q, Expr::c(seq * heads));
                g.op(s, full(q, mem_k[b], mem_v[b], k + 1));
                g.linear(s, &blk.cross_attn.proj, att, tmp, rs);
                g.add(s, x, tmp, Expr::c(seq * d));
                // FFN
                g.norm(s, nk, blk.norm3, eps, x, nrm, rs);
                g.linear(s, &blk.ffn.fc1, nrm, ff, rs);
                g.act(s, Act::GeluTanh, ff, Expr::c(seq * d));
                g.linear(s, &blk.ffn.fc2, ff, tmp, rs);
                g.add(s, x, tmp, Expr::c(seq * d));
            }
            let fl = &m.final_layer;
            g.copy_c(s, x, 3 * d, xh, 0, h * d);
            g.norm(s, nk, fl.norm_final, eps, xh, nrm, rh);
            g.linear(s, &fl.fc1, nrm, ff, rh);
            g.act(s, Act::GeluTanh, ff, Expr::c(h * d));
            g.linear(s, &fl.fc2, ff, out, rh);
            g.op(s, Op::SamplerStep { sampler: sid, step: i, x: xs, out, hist });
        }
        g.copy_c(s, xs, 0, traj, steps * chunk, chunk);
        g.tap(s, "sampler_x", traj, vec![Expr::c(steps + 1), Expr::c(h), Expr::c(ad)]);
        g.validate()?;
        let ag = ActGraph { tables: tab, stage: s, s_in, xs, sin_f, mem_k, mem_v, traj, sampler: sid, timesteps, sin: vec![0.0; 256], kd: k * d, chunk };
        Ok((g, ag))
    }
}

impl ActGraph {
    /// Writes a plan's memory (f32 [N, K, D] keys and values) into rows 0..K of every block's
    /// memory.
    pub fn load_memory(&self, io: &mut dyn HostIo, mem: &PlanMemory) {
        let kd = self.kd;
        for (b, (&kb, &vb)) in self.mem_k.iter().zip(&self.mem_v).enumerate() {
            io.f32_mut(kb)[..kd].copy_from_slice(&mem.k[b * kd..(b + 1) * kd]);
            io.f32_mut(vb)[..kd].copy_from_slice(&mem.v[b * kd..(b + 1) * kd]);
        }
    }

    /// Writes an act's inputs: the robot state and mask (f32 [A] each), the initial noise
    /// (f32 [H, A]) and the control frequency (Hz).
    pub fn inputs(&mut self, io: &mut dyn HostIo, state: &[f32], mask: &[f32], noise: &[f32], ctrl_freq: f32) {
        let s_in = io.f32_mut(self.s_in);
        let ad = state.len();
        s_in[..ad].copy_from_slice(state);
        s_in[ad..2 * ad].copy_from_slice(mask);
        io.f32_mut(self.xs)[..self.chunk].copy_from_slice(noise);
        sinusoid(ctrl_freq as f64, &mut self.sin);
        io.f32_mut(self.sin_f).copy_from_slice(&self.sin);
    }

    /// The trajectory of the last act: f32 [S+1, H, A].
    pub fn sampler_x<'i>(&self, io: &'i dyn HostIo) -> &'i [f32] {
        &io.f32(self.traj)[..(self.timesteps.len() + 1) * self.chunk]
    }

    /// The actions of the last act: the final sample × mask, into `out` f32 [H, A].
    pub fn actions(&self, io: &dyn HostIo, mask: &[f32], out: &mut [f32]) {
        let s = self.timesteps.len();
        let last = &io.f32(self.traj)[s * self.chunk..(s + 1) * self.chunk];
        for (row, x) in out[..self.chunk].chunks_exact_mut(mask.len().max(1)).zip(last.chunks_exact(mask.len().max(1))) {
            for ((y, &v), &m) in row.iter_mut().zip(x).zip(mask) {
                *y = v * m;
            }
        }
    }

    /// The sampler's timesteps (f64 [S]).
    pub fn timesteps(&self) -> &[f64] {
        &self.timesteps
    }
}
