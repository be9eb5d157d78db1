//! The plan (DESIGN §1) as the planner's graph: the vision tower (arch/vision.rs), prefill of
//! the prompt, M latent steps that feed each post-norm hidden state back as the next input
//! embedding, one causal forward of the bridge tokens and the K spatial tokens, the waypoint
//! MLP, and the plan memory: the plan KV of VLM layers 0..N-1 at the spatial positions through
//! `plan.kv_proj` (keys normed with each action block's cross-attention k_norm), which the
//! actor's cross-attention reads (arch/action.rs). Everything after prefill reuses the KV cache.
//!
//! Stages: `vision`, `prefill`, `latents`, `spatial` (with the waypoints and the plan memory)
//! and, for traces only, `plan_kv` (the cached plan KV in DESIGN §3's layout). Per-call
//! parameters: the prompt length L and the first row of each image's tokens in the prompt.
//!
//! With [`Stages::prefix`] the template's tokens before the first image block (DESIGN §1.2: they
//! do not depend on the frame; with the instruction after the image, as in Qwen's chat template,
//! they are constants of the template) get their own `prefix` stage, which the engine runs once
//! at open: `prefill` then runs only the rows from the first image block on, at cache position
//! P0, attending to the prefix's cached keys and values. Nothing else writes cache rows < P0.
//! The host side ([`PlanGraph::inputs`]) gathers the embedding rows of the prompt from the
//! mapped table and computes the M-RoPE positions; nothing there allocates.

use ftact_kernels::WMat;

use crate::action::{ActionModel, PlanMemory};
use crate::config::{Activation, Config, WaypointOutput};
use crate::error::{ModelError, Result};
use crate::graph::{Act, BufId, Expr, Graph, HostIo, ParamId, StageId};
use crate::linear::Linear;
use crate::prompt::{self, Grid};
use crate::store::Store;
use crate::text::{KvTap, TextBufs};
use crate::vision::VisionIo;
use crate::Model;

pub struct WaypointHead<'a> {
    pub fc1: Linear<'a>, // [h, d] + bias
    pub fc2: Linear<'a>, // [6, h] + bias
}

/// `plan.kv_proj.{k,v}`: VLM K/V rows (kv_heads·head_dim, head-major) to the action width D.
pub struct KvProj<'a> {
    pub k: Linear<'a>, // [D, kv_heads*hd] + bias
    pub v: Linear<'a>, // [D, kv_heads*hd] + bias
}

/// `plan.*`
pub struct PlanWeights<'a> {
    pub spatial_tokens: WMat<'a>, // [K, d]
    pub waypoint_head: WaypointHead<'a>,
    /// present exactly when the model has an action model (D is its width)
    pub kv_proj: Option<KvProj<'a>>,
}

impl<'a> PlanWeights<'a> {
    pub fn load(st: &'a Store, c: &Config) -> Result<PlanWeights<'a>> {
        let (d, p) = (c.text.hidden, &c.ftact.plan);
        let kv = c.text.kv_heads * c.text.head_dim;
        let kv_proj = match &c.ftact.action {
            Some(a) => Some(KvProj { k: Linear::load(st, "plan.kv_proj.k", a.hidden, kv, true)?, v: Linear::load(st, "plan.kv_proj.v", a.hidden, kv, true)? }),
            None => None,
        };
        Ok(PlanWeights {
            spatial_tokens: st.mat("plan.spatial_tokens", p.spatial_tokens, d)?,
            waypoint_head: WaypointHead {
                fc1: Linear::load(st, "plan.waypoint_head.fc1", p.waypoint_hidden, d, true)?,
                fc2: Linear::load(st, "plan.waypoint_head.fc2", 6, p.waypoint_hidden, true)?,
            },
            kv_proj,
        })
    }
}

/// Which optional stages a planner graph has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stages {
    /// the vision tower (else the caller writes `image_tokens`)
    pub vision: bool,
    /// the trace-only `plan_kv` stage and its buffer (with an action model)
    pub plan_kv: bool,
    /// a `prefix` stage for the template's tokens before the first image block, prefilled once
    /// (when the template has such tokens and no instruction among them; else one prefill)
    pub prefix: bool,
}

impl Stages {
    /// What the engine runs: the vision tower, the prefix prefilled once, no trace stage.
    pub const ENGINE: Stages = Stages { vision: true, plan_kv: false, prefix: true };
}

/// The prefix stage of a planner graph (see the module header).
pub struct Prefix {
    pub stage: StageId,
    ids: Vec<i64>, // i64 [P0] the template's ids before the first image block
    x: BufId,      // f32 [P0, d] their embeddings (host-written), then the prefix's residual stream
    pos: BufId,    // i64 [3, P0] their M-RoPE positions (text before any image: t = h = w = index)
}

/// The planner graph's buffers, stages and parameters the host side touches.
pub struct PlanGraph {
    pub vision: Option<VisionIo>,
    pub prefill: StageId,
    pub latents_stage: StageId,
    pub spatial_stage: StageId,
    /// trace only: the cached plan KV into `plan_kv` (with an action model)
    pub plan_kv_stage: Option<StageId>,
    /// the prefix stage, when the graph has one (run it after [`PlanGraph::prefix_inputs`])
    pub prefix: Option<Prefix>,
    /// f32 [n_img_tokens, d]: the vision tower's output, or written by the caller without one
    pub image_tokens: BufId,
    pub waypoints: BufId,  // f32 [K, 6]
    pub mem_k: Vec<BufId>, // per action block f32 [K, D] (k-normed)
    pub mem_v: Vec<BufId>, // per action block f32 [K, D]
    x: BufId,              // f32 [rows, d] the prompt's embeddings (host-written; image rows copied in)
    pos_pre: BufId,        // i64 [3, rows - P0] the positions of the rows prefill runs
    pos_lat: Vec<BufId>,   // per latent step i64 [3]
    pos_tail: BufId,       // i64 [3, bridge + K]
    p_len: ParamId,
    p_img: Vec<ParamId>,
    grids: Vec<Grid>,
    rows: usize, // the longest prompt
    cap: usize,  // KV positions
    /// i64 [3, rows]: the M-RoPE positions of the last prompt (axis-major, [3, L] packed)
    pos: Vec<i64>,
    tail_pos: Vec<i64>, // i64 [3, bridge + K]
    /// parameter values for the last prompt (indexed by ParamId)
    pub params: Vec<usize>,
    /// P: the largest prefill position of the last prompt
    pub max_pos: i64,
    len: usize, // L of the last prompt
}

impl PlanGraph {
    /// The planner's graph for prompts of up to `max_prompt` tokens holding images of `grids`,
    /// with the optional `stages`.
    pub fn build<'a>(model: &Model<'a>, grids: &[Grid], max_prompt: usize, stages: Stages) -> Result<(Graph<'a>, PlanGraph)> {
        let cfg = model.cfg;
        let (c, pc) = (&cfg.text, &cfg.ftact.plan);
        let d = c.hidden;
        let (m_steps, nb, k) = (pc.latent_steps, pc.bridge_token_ids.len(), pc.spatial_tokens);
        let tail = nb + k;
        let rows = max_prompt;
        let cap = rows + cfg.plan_tokens();
        if rows == 0 || m_steps == 0 || k == 0 {
            return Err(ModelError::Unsupported { what: format!("plan: {rows} prompt rows, {m_steps} latent steps, {k} spatial tokens") });
        }
        let mut g = Graph::new();
        let vio = if stages.vision { Some(model.vision.build(&mut g, &cfg.vision, grids)?) } else { None };
        let merge = cfg.vision.merge;
        let tok: Vec<usize> = grids.iter().map(|g| g.tokens(merge)).collect();
        let n_tok: usize = tok.iter().sum();
        let image_tokens = match &vio {
            Some(v) => v.tokens,
            None => g.input("plan.image_tokens", n_tok * d),
        };
        // P0: template entries before the first image block, if they hold no instruction
        let first_img = cfg.ftact.template.iter().position(|&t| t == -1).unwrap_or(0);
        let p0 = if stages.prefix && first_img > 0 && first_img < rows && !cfg.ftact.template[..first_img].contains(&-2) { first_img } else { 0 };
        let p_len = g.param("prompt length", p0 + 1, rows);
        let p_img: Vec<ParamId> = tok.iter().map(|&t| g.param("image token row", p0, rows.saturating_sub(t).max(p0))).collect();
        let tb = TextBufs::new(&mut g, c, cap, rows.max(tail));
        let x = g.writable(tb.x);
        let pos_pre = g.input_i64("plan.pos_prefill", 3 * (rows - p0));
        let pos_lat: Vec<BufId> = (0..m_steps).map(|m| g.input_i64(format!("plan.pos_latent.{m}"), 3)).collect();
        let pos_tail = g.input_i64("plan.pos_tail", 3 * tail);
        let latents = g.buf("plan.latents", m_steps * d);
        let spatial = g.buf("plan.spatial", k * d);
        let mut tail_in = vec![0f32; tail * d]; // the bridge tokens' embeddings, then the spatial tokens
        for (j, &id) in pc.bridge_token_ids.iter().enumerate() {
            model.text.embed(id, &mut tail_in[j * d..(j + 1) * d]);
        }
        for j in 0..k {
            model.plan.spatial_tokens.row_into(j, &mut tail_in[(nb + j) * d..(nb + j + 1) * d]);
        }
        let tail_in = g.constant("plan.tail_embeddings", tail_in);
        let p0i = p0 as i64;
        // the rows prefill runs: the whole prompt, or the rows from P0 on (x row 0 = prompt row P0)
        let len = g.expr(p_len, 1, -p0i)?;

        let prefix = if p0 > 0 {
            let st = g.stage("prefix");
            let px = g.buf("text.x_prefix", p0 * d);
            let px = g.writable(px);
            let ppos = g.input_i64("plan.pos_prefix", 3 * p0);
            model.text.forward(&mut g, st, c, &tb.with_input(px), Expr::c(p0), ppos, p0, Expr::c(0), None);
            Some(Prefix { stage: st, ids: cfg.ftact.template[..p0].to_vec(), x: px, pos: ppos })
        } else {
            None
        };

        // prefill: image tokens into their rows, then one forward of the prompt (after P0)
        let pre = g.stage("prefill");
        let mut t0 = 0;
        for (j, &t) in tok.iter().enumerate() {
            let dst = g.expr(p_img[j], d as i64, -p0i * d as i64)?;
            g.copy(pre, image_tokens, Expr::c(t0 * d), x, dst, t * d);
            t0 += t;
        }
        model.text.forward(&mut g, pre, c, &tb, len, pos_pre, rows - p0, Expr::c(p0), None);
        if p0 == 0 {
            g.tap(pre, "prefill_hidden", tb.out, vec![len, Expr::c(d)]);
        }

        // latent steps: z_1 is the last prefill row; feeding z_m gives z_{m+1}
        let lat = g.stage("latents");
        let last = g.expr(p_len, d as i64, -(((p0 + 1) * d) as i64))?;
        g.copy(lat, tb.out, last, latents, Expr::c(0), d);
        for (m, &pos) in pos_lat.iter().enumerate() {
            g.copy_c(lat, latents, m * d, x, 0, d);
            let start = g.expr(p_len, 1, m as i64)?;
            model.text.forward(&mut g, lat, c, &tb, Expr::c(1), pos, 1, start, None);
            if m + 1 < m_steps {
                g.copy_c(lat, tb.out, 0, latents, (m + 1) * d, d);
            }
        }
        g.tap(lat, "latents", latents, vec![Expr::c(m_steps), Expr::c(d)]);

        // bridge + spatial tokens in one forward, the waypoint MLP, the plan memory
        let sp = g.stage("spatial");
        let n_kv = cfg.ftact.action.as_ref().map_or(0, |a| a.depth);
        let kvw = c.kv_heads * c.head_dim;
        let flat_k: Vec<BufId> = (0..n_kv).map(|b| g.buf(format!("plan.kv_k.{b}"), k * kvw)).collect();
        let flat_v: Vec<BufId> = (0..n_kv).map(|b| g.buf(format!("plan.kv_v.{b}"), k * kvw)).collect();
        g.copy_c(sp, tail_in, 0, x, 0, tail * d);
        let start = g.expr(p_len, 1, m_steps as i64)?;
        let tap = KvTap { row0: nb, rows: k, k: &flat_k, v: &flat_v };
        model.text.forward(&mut g, sp, c, &tb, Expr::c(tail), pos_tail, tail, start, Some(tap));
        g.copy_c(sp, tb.out, nb * d, spatial, 0, k * d);
        g.tap(sp, "spatial_hidden", spatial, vec![Expr::c(k), Expr::c(d)]);
        let wh = &model.plan.waypoint_head;
        let hid = g.buf("plan.waypoint_hidden", k * pc.waypoint_hidden);
        let waypoints = g.buf("plan.waypoints", k * 6);
        g.linear(sp, &wh.fc1, spatial, hid, Expr::c(k));
        let act = match pc.waypoint_activation {
            Activation::GeluErf => Act::GeluErf,
            Activation::Silu => Act::Silu,
            Activation::Relu => Act::Relu,
        };
        g.act(sp, act, hid, Expr::c(k * pc.waypoint_hidden));
        g.linear(sp, &wh.fc2, hid, waypoints, Expr::c(k));
        if pc.waypoint_output == WaypointOutput::Sigmoid {
            g.act(sp, Act::Sigmoid, waypoints, Expr::c(k * 6));
        }
        g.tap(sp, "waypoints", waypoints, vec![Expr::c(k), Expr::c(6)]);
        let (mut mem_k, mut mem_v) = (Vec::new(), Vec::new());
        let mut plan_kv_stage = None;
        if let (Some(a), Some(am), Some(kvp)) = (&cfg.ftact.action, &model.action, &model.plan.kv_proj) {
            plan_memory(&mut g, sp, am, kvp, a, k, &flat_k, &flat_v, &mut mem_k, &mut mem_v);
        }
        if let (true, Some(_), Some(_)) = (stages.plan_kv, &model.action, &model.plan.kv_proj) {
            // trace only: [N, 2, kv_heads, K, hd] from the caches at the spatial positions
            let st = g.stage("plan_kv");
            let (kvh, hd) = (c.kv_heads, c.head_dim);
            let plan_kv = g.buf("plan.plan_kv", n_kv * 2 * kvh * k * hd);
            for b in 0..n_kv {
                for (kind, cache) in [(0usize, &tb.kc), (1, &tb.vc)] {
                    for h in 0..kvh {
                        let src = g.expr(p_len, hd as i64, ((h * cap + m_steps + nb) * hd) as i64)?;
                        g.copy(st, cache[b], src, plan_kv, Expr::c(((b * 2 + kind) * kvh + h) * k * hd), k * hd);
                    }
                }
            }
            g.tap(st, "plan_kv", plan_kv, [n_kv, 2, kvh, k, hd].map(Expr::c).to_vec());
            plan_kv_stage = Some(st);
        }
        g.read(waypoints);
        let pg = PlanGraph {
            vision: vio,
            prefill: pre,
            latents_stage: lat,
            spatial_stage: sp,
            plan_kv_stage,
            prefix,
            image_tokens,
            waypoints,
            mem_k,
            mem_v,
            x,
            pos_pre,
            pos_lat,
            pos_tail,
            params: g.params.iter().map(|p| p.min).collect(),
            p_len,
            p_img,
            grids: grids.to_vec(),
            rows,
            cap,
            pos: vec![0; 3 * rows],
            tail_pos: vec![0; 3 * tail],
            max_pos: 0,
            len: 0,
        };
        g.validate()?;
        Ok((g, pg))
    }

    /// Writes the inputs of a plan of prompt `ids` (checked against the graph's grids): the
    /// embedding rows (image rows zero: the graph copies the image tokens there), the M-RoPE
    /// positions of the prompt, the latent steps and the tail, and the parameters.
    pub fn inputs(&mut self, model: &Model, ids: &[i64], grids: &[Grid], io: &mut dyn HostIo) -> Result<()> {
        let cfg = model.cfg;
        let d = cfg.text.hidden;
        if grids != self.grids.as_slice() {
            return Err(ModelError::input(format!("plan: images of grids {grids:?}, the engine was sized for {:?}", self.grids)));
        }
        prompt::check_input_ids(cfg, ids, grids, self.rows)?;
        let l = ids.len();
        // prompt row i is x row i - p0: the prefix's rows are in the cache already
        let p0 = self.prefix.as_ref().map_or(0, |p| p.ids.len());
        if let Some(pf) = &self.prefix {
            if l <= p0 || ids[..p0] != pf.ids[..] {
                return Err(ModelError::input(format!("plan: the prompt does not start with the template's {p0} prefilled tokens")));
            }
        }
        let x = io.f32_mut(self.x);
        x[..self.rows * d].fill(0.0);
        let mut img = 0;
        for (i, &id) in ids.iter().enumerate().skip(p0) {
            if id == cfg.tokens.image {
                if i == 0 || ids[i - 1] != cfg.tokens.image {
                    self.params[self.p_img[img].0 as usize] = i;
                    img += 1;
                }
            } else {
                model.text.embed(id, &mut x[(i - p0) * d..(i - p0 + 1) * d]);
            }
        }
        let p = prompt::rope_index(cfg, ids, grids, &mut self.pos[..3 * l]);
        let pc = &cfg.ftact.plan;
        let (m_steps, tail) = (pc.latent_steps, pc.bridge_token_ids.len() + pc.spatial_tokens);
        // positions index a rotary table of cap + 1 entries (arch/text.rs)
        if p < 0 || p + (m_steps + tail) as i64 > self.cap as i64 {
            return Err(ModelError::input(format!("M-RoPE position {} outside 0..={}", p + (m_steps + tail) as i64, self.cap)));
        }
        let pre = io.i64_mut(self.pos_pre);
        pre.fill(0);
        for a in 0..3 {
            // the prefix's positions are 0..p0 on every axis ([`PlanGraph::prefix_inputs`])
            debug_assert!((0..p0).all(|i| self.pos[a * l + i] == i as i64));
            pre[a * (self.rows - p0)..a * (self.rows - p0) + l - p0].copy_from_slice(&self.pos[a * l + p0..(a + 1) * l]);
        }
        for (m, &b) in self.pos_lat.iter().enumerate() {
            io.i64_mut(b).fill(p + 1 + m as i64);
        }
        for j in 0..tail {
            let q = p + 1 + (m_steps + j) as i64;
            for a in 0..3 {
                self.tail_pos[a * tail + j] = q;
            }
        }
        io.i64_mut(self.pos_tail).copy_from_slice(&self.tail_pos);
        self.params[self.p_len.0 as usize] = l;
        self.max_pos = p;
        self.len = l;
        Ok(())
    }

    /// Writes the prefix stage's inputs (the embeddings of the template's tokens before the first
    /// image block and their positions 0..P0); run `prefix.stage` next. Without a prefix stage
    /// this does nothing.
    pub fn prefix_inputs(&self, model: &Model, io: &mut dyn HostIo) {
        let Some(pf) = &self.prefix else { return };
        let d = model.cfg.text.hidden;
        let p0 = pf.ids.len();
        let x = io.f32_mut(pf.x);
        for (i, &id) in pf.ids.iter().enumerate() {
            model.text.embed(id, &mut x[i * d..(i + 1) * d]);
        }
        // text before any image: the same M-RoPE rule as the whole prompt's (t = h = w = index)
        prompt::rope_index(model.cfg, &pf.ids, &[], &mut io.i64_mut(pf.pos)[..3 * p0]);
    }

    /// The M-RoPE positions of the last prompt: i64 [3, L].
    pub fn positions(&self) -> &[i64] {
        &self.pos[..3 * self.len]
    }

    /// The longest prompt the graph holds.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// The image grids the graph was built for.
    pub fn grids(&self) -> &[Grid] {
        &self.grids
    }

    /// Copies the plan memory of the last `spatial` stage into `mem` (f32 [N, K, D] each).
    pub fn read_memory(&self, io: &dyn HostIo, mem: &mut PlanMemory) {
        let per = mem.k.len() / self.mem_k.len().max(1);
        for (b, (&kb, &vb)) in self.mem_k.iter().zip(&self.mem_v).enumerate() {
            mem.k[b * per..(b + 1) * per].copy_from_slice(&io.f32(kb)[..per]);
            mem.v[b * per..(b + 1) * per].copy_from_slice(&io.f32(vb)[..per]);
        }
    }
}

/// The plan memory ops (DESIGN §1.3): per action block b, `plan.kv_proj` of the plan KV of VLM
/// layer b (f32 [K, kv_heads*hd]) into the block's memory, keys normed per head with the
/// block's cross-attention k_norm.
#[allow(clippy::too_many_arguments)]
fn plan_memory<'a>(
    g: &mut Graph<'a>,
    s: StageId,
    am: &ActionModel<'a>,
    kvp: &KvProj<'a>,
    a: &crate::config::ActionConfig,
    k: usize,
    flat_k: &[BufId],
    flat_v: &[BufId],
    mem_k: &mut Vec<BufId>,
    mem_v: &mut Vec<BufId>,
) {
    let d = a.hidden;
    let raw = g.buf("plan.memory_keys_raw", k * d);
    for (b, blk) in am.model.blocks.iter().enumerate() {
        let mk = g.buf(format!("plan.memory_k.{b}"), k * d);
        let mv = g.buf(format!("plan.memory_v.{b}"), k * d);
        g.linear(s, &kvp.k, flat_k[b], raw, Expr::c(k));
        g.norm(s, a.norm, blk.cross_attn.k_norm, a.norm_eps, raw, mk, Expr::c(k * a.heads));
        g.linear(s, &kvp.v, flat_v[b], mv, Expr::c(k));
        mem_k.push(g.read(mk));
        mem_v.push(g.read(mv));
    }
}
