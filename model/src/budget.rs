//! The memory budget: an upper bound of the host scratch [`crate::engine::Engine::open`]
//! allocates (KV cache, activations of every stage, frame resizing, sampler and hand-off
//! buffers), computed from the configuration and the open options with checked arithmetic
//! BEFORE anything is allocated, and compared with the caller's limit (`Options::max_memory_bytes`,
//! default half of physical memory). A configuration that would not fit is refused with the
//! parts listed, instead of aborting the host on a failed allocation.
//!
//! The terms mirror the `*State::new` constructors (text.rs, plan.rs, vision.rs, action.rs,
//! image.rs); `tests/hostile_config.rs` checks on every preset and fixture that the engine's
//! reported scratch never exceeds this bound and stays close to it. Mapped weights are not
//! counted: they are the page cache's, not the heap's.

use crate::config::Config;
use crate::error::{ModelError, Result};

/// One term of the bound, in bytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Part {
    pub name: &'static str,
    pub bytes: u64,
}

/// The bound and its terms.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Budget {
    pub parts: Vec<Part>,
    pub total: u64,
}

/// Checked u64 arithmetic over usize inputs; `None` on overflow.
fn mul(xs: &[usize]) -> Option<u64> {
    xs.iter().try_fold(1u64, |a, &b| a.checked_mul(u64::try_from(b).ok()?))
}
fn sum(xs: &[Option<u64>]) -> Option<u64> {
    xs.iter().try_fold(0u64, |a, &b| a.checked_add(b?))
}

/// Resolved pool sizes (0 = one per core for the planner, as `ThreadPool::new`).
pub fn resolve_threads(plan_threads: usize, act_threads: usize) -> (usize, usize) {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    (if plan_threads == 0 { cores } else { plan_threads }, act_threads.max(1))
}

/// The bound for a CPU engine over `c` with these pools and frame limits.
/// `text_bytes`: the longest instruction text the tokenizer's buffers hold (0 without
/// tokenizer.json; `Tokenizer::text_capacity`).
pub fn engine_scratch(c: &Config, plan_threads: usize, act_threads: usize, max_frame_w: usize, max_frame_h: usize, text_bytes: usize) -> Result<Budget> {
    let overflow = |name: &'static str| ModelError::Unsupported { what: format!("the scratch for {name} overflows a 64-bit byte count") };
    let t = &c.text;
    let v = &c.vision;
    let f = &c.ftact;
    let p = &f.plan;
    let (d, hd) = (t.hidden, t.head_dim);
    let q = t.heads * hd;
    let kv = t.kv_heads * hd;
    let mut parts = Vec::new();
    let mut add = |name: &'static str, bytes: Option<u64>| -> Result<()> {
        parts.push(Part { name, bytes: bytes.ok_or_else(|| overflow(name))? });
        Ok(())
    };

    // text decoder: KV cache over every position one step writes, activations for the
    // longest forward (the prompt, or the bridge + spatial tail), per-thread score rows
    let max_prompt = c.max_prompt_len();
    let cap = c.max_seq();
    let tail = p.bridge_token_ids.len() + p.spatial_tokens;
    let max_m = max_prompt.max(tail);
    add("text KV cache", mul(&[2, t.layers, kv, cap, 4]))?;
    add(
        "text activations",
        sum(&[
            mul(&[max_m, 3 * d + 2 * q + 2 * kv + 2 * t.ffn, 4]),
            // per thread: the attention's score row, or Q_h, V_gᵀ and S of the matmul form
            // (ftact_kernels::Kernels::attention_scratch)
            mul(&[plan_threads, cap, 4]),
            mul(&[plan_threads, max_m, hd, 4]),
            mul(&[plan_threads, hd, cap, 4]),
            mul(&[plan_threads, max_m, cap, 4]),
            mul(&[hd, 4]),
        ]),
    )?;
    let n_act_layers = f.action.as_ref().map_or(0, |a| a.depth);
    add(
        "plan buffers",
        sum(&[
            mul(&[8, 4 * max_prompt + 3 * tail]),
            mul(&[4, p.latent_steps + p.spatial_tokens, d]),
            mul(&[4, p.spatial_tokens, p.waypoint_hidden + 6]),
            mul(&[4, n_act_layers, 2, kv, p.spatial_tokens]),
        ]),
    )?;

    // vision tower over every image of the template at the model resolution
    let n_img = c.n_images();
    let per_image = (f.image_height / v.patch) * (f.image_width / v.patch);
    let n = per_image * n_img; // bounded sizes: cannot wrap (config::bounds)
    let cells = n / (v.merge * v.merge);
    let ch = v.hidden;
    add(
        "vision activations",
        sum(&[
            mul(&[4, n, 9 * ch + 2 * v.ffn]),
            mul(&[4, cells, 8 * ch + v.out_hidden]),
            // per thread: the attention's Q, K, Vᵀ and scores of the widest (full) segment
            // (ftact_kernels::Kernels::attention_full_scratch)
            mul(&[4, plan_threads, per_image, 3 * (ch / v.heads.max(1)) + per_image]),
            mul(&[8, 8 * cells + 3 * n + ch]),
        ]),
    )?;
    add("image tokens", mul(&[4, cells, d]))?;
    // the CPU executor's cos / sin tables (runtime/src/exec/cpu.rs): one per positions buffer of
    // the text stages (prefix, prefill, latents, spatial) and the vision tower's
    add("rotary tables", sum(&[mul(&[4, 4, max_m, hd]), mul(&[4, n, ch / v.heads.max(1)])]))?;
    add("pixel values", mul(&[4, n, 3 * v.temporal_patch * v.patch * v.patch]))?;

    // frame resizing: intermediate between the passes, one row of sums, the resized frame,
    // and the coefficient tables of both axes (taps grow with the downscale factor)
    let (oh, ow) = (f.image_height, f.image_width);
    let (mw, mh) = (max_frame_w.max(ow), max_frame_h.max(oh));
    let taps = |inp: usize, out: usize| 2 * (2 * inp).div_ceil(out.max(1)).max(2) + 3;
    add(
        "frame resizing",
        sum(&[
            mul(&[3, (mh * ow).max(oh * mw)]),
            mul(&[12, mw]),
            mul(&[3, oh, ow]),
            mul(&[ow, 16 + 4 * taps(mw, ow)]),
            mul(&[oh, 16 + 4 * taps(mh, oh)]),
            mul(&[8, taps(mw, ow) + taps(mh, oh)]),
        ]),
    )?;

    // action model: activations of the H+3 tokens, the adaptor, the sampler history, the plan
    // memory of the three hand-off slots, noise and mask
    if let Some(a) = &f.action {
        let (ad, h, da) = (a.hidden, a.horizon, a.action_dim);
        let seq = h + 3;
        let k = p.spatial_tokens;
        add(
            "action activations",
            sum(&[
                mul(&[4, seq, 9 * ad]),
                mul(&[4, h, 2 * da + 2 * ad]),
                mul(&[4, 2 * da + 8 * ad + 256 + 2 * (k + 1) * ad]),
                mul(&[4, a.depth, 2 * ad]),
                mul(&[4, a.sampler.steps + 4, h, da]),
                // the timestep tokens of every sampler step and their embedder's hidden layer
                mul(&[4, 2, a.sampler.steps, ad]),
                // per thread: Q, K, Vᵀ and scores of the self- (seq keys) or cross-attention
                // (k + 1 keys), whichever has more keys
                mul(&[4, act_threads, seq, ad / a.heads.max(1)]),
                mul(&[8, act_threads, seq.max(k + 1), ad / a.heads.max(1)]),
                mul(&[4, act_threads, seq, seq.max(k + 1)]),
                mul(&[8, 8, a.sampler.train_timesteps + a.sampler.steps + 2]),
            ]),
        )?;
        add("plan memory (3 slots)", mul(&[3, 4, 2 * a.depth * k * ad + k * kv + k * ad]))?;
        add("noise and mask", mul(&[4, h * da + da]))?;
    }
    add("hand-off slots", mul(&[3, 4, p.spatial_tokens, 6]))?;
    if text_bytes > 0 {
        let ids = mul(&[16, f.max_instruction_tokens]);
        add("tokenizer buffers", crate::tokenizer::Scratch::bytes_for(text_bytes).and_then(|b| sum(&[u64::try_from(b).ok(), ids])))?;
    }

    let total = parts.iter().try_fold(0u64, |s, x| s.checked_add(x.bytes)).ok_or_else(|| overflow("the whole engine"))?;
    Ok(Budget { parts, total })
}

impl Budget {
    /// Refuses a budget over `limit`, listing the largest terms.
    pub fn check(&self, limit: u64) -> Result<()> {
        if self.total <= limit {
            return Ok(());
        }
        let mut parts = self.parts.clone();
        parts.sort_by_key(|p| std::cmp::Reverse(p.bytes));
        let top: Vec<String> = parts.iter().take(3).map(|p| format!("{} {:.1} MiB", p.name, p.bytes as f64 / (1u64 << 20) as f64)).collect();
        Err(ModelError::Unsupported {
            what: format!(
                "the engine would allocate {} bytes of scratch ({}), more than the memory limit of {limit} bytes (Options::max_memory_bytes / ftact_options.max_memory_mib; 0 = half of physical memory)",
                self.total,
                top.join(", ")
            ),
        })
    }
}
