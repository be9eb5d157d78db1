//! The plan (DESIGN §1): prefill the prompt, M latent steps that feed each post-norm hidden state
//! back as the next input embedding, one causal forward of the bridge tokens and the K spatial
//! tokens, the waypoint MLP, and the plan KV of VLM layers 0..N-1 at the spatial positions.
//! Everything after prefill reuses the KV cache; nothing here allocates once `PlanState` exists.

use ftact_kernels::{ops, WMat};

use crate::config::{Activation, Config, WaypointOutput};
use crate::error::{ModelError, Result};
use crate::linear::{Ctx, Linear};
use crate::prompt::{self, Grid};
use crate::store::Store;
use crate::text::{TextModel, TextState};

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

/// Scratch and results of one plan, sized when the engine opens.
pub struct PlanState {
    pub text: TextState,
    pub ids: Vec<i64>,       // i64 [L]   the prompt of the last plan (capacity: the longest prompt)
    pub pos: Vec<i64>,       // i64 [3, L] its M-RoPE positions (axis-major)
    step_pos: Vec<i64>,      // i64 [3, bridge+K] positions of the tokens fed after prefill
    pub latents: Vec<f32>,   // f32 [M, d]  z_1..z_M
    pub spatial: Vec<f32>,   // f32 [K, d]
    wp_hidden: Vec<f32>,     // f32 [K, h]
    pub waypoints: Vec<f32>, // f32 [K, 6]
    pub plan_kv: Vec<f32>,   // f32 [N, 2, kv_heads, K, hd]
    /// P: the largest prefill position over the three axes
    pub max_pos: i64,
}

impl PlanState {
    /// Sized for the longest prompt the model's template allows.
    pub fn new(c: &Config, threads: usize) -> PlanState {
        PlanState::with_prompt_capacity(c, c.max_prompt_len(), threads)
    }

    /// Sized for prompts of up to `max_prompt` tokens (the trace tool takes any `input_ids`).
    pub fn with_prompt_capacity(c: &Config, max_prompt: usize, threads: usize) -> PlanState {
        let t = &c.text;
        let p = &c.ftact.plan;
        let tail = p.bridge_token_ids.len() + p.spatial_tokens;
        let n = c.ftact.action.as_ref().map_or(0, |a| a.depth);
        PlanState {
            text: TextState::new(t, max_prompt + c.plan_tokens(), max_prompt.max(tail), threads),
            ids: Vec::with_capacity(max_prompt),
            pos: vec![0; 3 * max_prompt],
            step_pos: vec![0; 3 * tail],
            latents: vec![0.0; p.latent_steps * t.hidden],
            spatial: vec![0.0; p.spatial_tokens * t.hidden],
            wp_hidden: vec![0.0; p.spatial_tokens * p.waypoint_hidden],
            waypoints: vec![0.0; p.spatial_tokens * 6],
            plan_kv: vec![0.0; n * 2 * t.kv_heads * p.spatial_tokens * t.head_dim],
            max_pos: 0,
        }
    }

    pub fn bytes(&self) -> usize {
        self.text.bytes()
            + 8 * (self.ids.capacity() + self.pos.len() + self.step_pos.len())
            + 4 * (self.latents.len() + self.spatial.len() + self.wp_hidden.len() + self.waypoints.len() + self.plan_kv.len())
    }

    /// The prompt length of the last plan.
    pub fn prompt_len(&self) -> usize {
        self.ids.len()
    }
}

/// Receives named intermediates as they are produced (the trace) and stage boundaries (test
/// hooks); the control path passes none.
pub trait Recorder {
    fn f32(&mut self, _name: &str, _shape: &[usize], _data: &[f32]) {}
    /// Called after each stage ("prefill", "latents", "spatial").
    fn stage(&mut self, _name: &'static str) {}
}

/// Wall time of the plan's stages, in milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlanTimes {
    pub prefill_ms: f32,
    pub latents_ms: f32,
    /// bridge + spatial forward, waypoint MLP and plan-KV extraction
    pub spatial_ms: f32,
}

fn ms(t: std::time::Instant) -> f32 {
    t.elapsed().as_secs_f32() * 1e3
}

/// Runs the plan on a prompt already in `st.ids` (checked against `grids`) and the image tokens
/// `image_embeds` (f32 [n_img_tokens, d], in prompt order).
#[allow(clippy::too_many_arguments)] // weights, config, context, scratch, grids, tokens, recorder
pub fn run(
    text: &TextModel,
    plan: &PlanWeights,
    cfg: &Config,
    ctx: &Ctx,
    st: &mut PlanState,
    grids: &[Grid],
    image_embeds: &[f32],
    mut rec: Option<&mut dyn Recorder>,
) -> Result<PlanTimes> {
    let mut times = PlanTimes::default();
    let c = &cfg.text;
    let d = c.hidden;
    let pc = &cfg.ftact.plan;
    prompt::check_input_ids(cfg, &st.ids, grids, st.pos.len() / 3)?;
    let n_img_tokens: usize = grids.iter().map(|g| g.tokens(cfg.vision.merge)).sum();
    if image_embeds.len() != n_img_tokens * d {
        return Err(ModelError::input(format!(
            "the prompt's <|image_pad|> tokens need {n_img_tokens} image token rows of width {d}, found {} values ({} rows)",
            image_embeds.len(),
            image_embeds.len() as f64 / d as f64
        )));
    }
    let l = st.ids.len();
    if l > st.text.max_m {
        return Err(ModelError::input(format!("prompt of {l} tokens exceeds the {} this engine was sized for", st.text.max_m)));
    }

    // Prefill.
    let t0 = std::time::Instant::now();
    let mut img_row = 0;
    for (i, &id) in st.ids.iter().enumerate() {
        let dst = &mut st.text.x[i * d..(i + 1) * d];
        if id == cfg.tokens.image {
            dst.copy_from_slice(&image_embeds[img_row * d..(img_row + 1) * d]);
            img_row += 1;
        } else {
            text.embed(id, dst);
        }
    }
    st.max_pos = prompt::rope_index(cfg, &st.ids, grids, &mut st.pos[..3 * l]);
    text.forward(ctx, c, &mut st.text, l, &st.pos[..3 * l], 0);
    times.prefill_ms = ms(t0);
    if let Some(r) = rec.as_deref_mut() {
        r.f32("prefill_hidden", &[l, d], &st.text.out[..l * d]);
        r.stage("prefill");
    }
    let t0 = std::time::Instant::now();

    // Latent steps: z_1 is the last prefill row; feeding z_m gives z_{m+1}.
    let m_steps = pc.latent_steps;
    st.latents[..d].copy_from_slice(&st.text.out[(l - 1) * d..l * d]);
    for m in 0..m_steps {
        let p = st.max_pos + 1 + m as i64;
        st.text.x[..d].copy_from_slice(&st.latents[m * d..(m + 1) * d]);
        text.forward(ctx, c, &mut st.text, 1, &[p, p, p], l + m);
        if m + 1 < m_steps {
            st.latents[(m + 1) * d..(m + 2) * d].copy_from_slice(&st.text.out[..d]);
        }
    }

    times.latents_ms = ms(t0);
    if let Some(r) = rec.as_deref_mut() {
        r.stage("latents");
    }
    let t0 = std::time::Instant::now();

    // Bridge tokens then the spatial tokens, in one forward.
    let nb = pc.bridge_token_ids.len();
    let k = pc.spatial_tokens;
    let tail = nb + k;
    for (j, &id) in pc.bridge_token_ids.iter().enumerate() {
        text.embed(id, &mut st.text.x[j * d..(j + 1) * d]);
    }
    for j in 0..k {
        plan.spatial_tokens.row_into(j, &mut st.text.x[(nb + j) * d..(nb + j + 1) * d]);
    }
    for j in 0..tail {
        let p = st.max_pos + 1 + (m_steps + j) as i64;
        for a in 0..3 {
            st.step_pos[a * tail + j] = p;
        }
    }
    let start = l + m_steps;
    text.forward(ctx, c, &mut st.text, tail, &st.step_pos[..3 * tail], start);
    st.spatial.copy_from_slice(&st.text.out[nb * d..tail * d]);

    // Waypoint MLP.
    let wh = &plan.waypoint_head;
    wh.fc1.forward(ctx, &st.spatial, k, &mut st.wp_hidden);
    match pc.waypoint_activation {
        Activation::GeluErf => ops::gelu_erf(&mut st.wp_hidden),
        Activation::Silu => ops::silu(&mut st.wp_hidden),
        Activation::Relu => ops::relu(&mut st.wp_hidden),
    }
    wh.fc2.forward(ctx, &st.wp_hidden, k, &mut st.waypoints);
    if pc.waypoint_output == WaypointOutput::Sigmoid {
        ops::sigmoid(&mut st.waypoints);
    }

    // Plan KV: [N, 2, kv_heads, K, hd] from the cache at the spatial positions.
    let hd = c.head_dim;
    let n_layers = st.plan_kv.len() / (2 * c.kv_heads * k * hd).max(1);
    let spatial0 = start + nb;
    for layer in 0..n_layers {
        for h in 0..c.kv_heads {
            for j in 0..k {
                let kdst = (((layer * 2) * c.kv_heads + h) * k + j) * hd;
                let vdst = (((layer * 2 + 1) * c.kv_heads + h) * k + j) * hd;
                st.plan_kv[kdst..kdst + hd].copy_from_slice(st.text.cached_k(c, layer, h, spatial0 + j));
                st.plan_kv[vdst..vdst + hd].copy_from_slice(st.text.cached_v(c, layer, h, spatial0 + j));
            }
        }
    }
    times.spatial_ms = ms(t0);
    if let Some(r) = &mut rec {
        r.stage("spatial");
    }
    Ok(times)
}
