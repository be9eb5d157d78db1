//! `Config`: config.json (Hugging Face Qwen2.5-VL, 4.x Hub style or 5.x style) and ftact.json
//! (DESIGN §2), parsed once when a model opens.
//!
//! config.json: text keys come from `text_config` when it exists, else from the top level; a key
//! present in both places with different values is an error (a checkpoint edited in one place
//! only would otherwise run with the other). Rope settings come from `rope_parameters` (5.x),
//! else from `rope_scaling` + `rope_theta` (4.x). ftact.json is strict: every field of the
//! DESIGN §2 table is read and anything else is refused.
//!
//! Hostile files: both are parsed with [`crate::json`] (a key repeated inside one object is
//! refused), every size and count is bounded by [`bounds`] (generous for real checkpoints: the
//! 3B's sizes ×16 or more) before anything derived from it is computed or allocated, sums and
//! products of file values use checked arithmetic, and numbers narrowed to f32 must stay
//! finite and, for epsilons, normal. After [`Config::parse`] succeeds, every product of two or
//! three configured sizes fits in a u64 many times over, which is what lets the accessors below
//! use plain arithmetic; the engine's memory budget ([`crate::budget`]) then decides whether
//! the model fits the machine.

use serde_json::{Map, Value};

use crate::error::{ModelError, Result};
pub use ftact_kernels::Activations;

const CFG: &str = "config.json";
const FT: &str = "ftact.json";

/// Upper bounds of every size and count a model directory may configure (README, "Bounds").
/// The Qwen2.5-VL-3B / RDT-1B values are in the comments; each bound is at least 16× them.
pub mod bounds {
    /// text `hidden_size` (3B: 2048); also vision `hidden_size` and `action.hidden_size`
    pub const HIDDEN: usize = 32768;
    /// `num_hidden_layers` (36), vision `depth` (32)
    pub const LAYERS: usize = 1024;
    /// attention heads of any tower (16; RDT 32)
    pub const HEADS: usize = 256;
    /// hidden_size / num_attention_heads (128)
    pub const HEAD_DIM: usize = 2048;
    /// `intermediate_size` of the decoder (11008) and the ViT (3420)
    pub const FFN: usize = 262144;
    /// `vocab_size` (151936)
    pub const VOCAB: usize = 1 << 22;
    /// vision `patch_size` (14)
    pub const PATCH: usize = 256;
    /// vision `spatial_merge_size` (2)
    pub const MERGE: usize = 16;
    /// vision `temporal_patch_size` (2)
    pub const TEMPORAL_PATCH: usize = 16;
    /// vision `window_size` (112)
    pub const WINDOW: usize = 8192;
    /// `image.height`, `image.width` (224 in the presets)
    pub const IMAGE_SIDE: usize = 8192;
    /// entries of `prompt.template` (21)
    pub const TEMPLATE: usize = 8192;
    /// image blocks (-1) in the template (1)
    pub const IMAGES: usize = 16;
    /// `prompt.max_instruction_tokens` (64)
    pub const INSTRUCTION_TOKENS: usize = 8192;
    /// bytes of `prompt.template_text` (Qwen2's chat template around one image: ~150)
    pub const TEMPLATE_TEXT_BYTES: usize = 1 << 16;
    /// the longest prompt: template text + max instruction + every image block (~340)
    pub const PROMPT_TOKENS: usize = 65536;
    /// `plan.latent_steps` (6)
    pub const LATENT_STEPS: usize = 256;
    /// `plan.spatial_tokens` (5)
    pub const SPATIAL_TOKENS: usize = 256;
    /// `plan.bridge_token_ids` (0)
    pub const BRIDGE_TOKENS: usize = 1024;
    /// `plan.waypoint_head.hidden` (1024)
    pub const WAYPOINT_HIDDEN: usize = 65536;
    /// `action.horizon` (64)
    pub const HORIZON: usize = 4096;
    /// `action.action_dim` (128)
    pub const ACTION_DIM: usize = 4096;
    /// `action.sampler.steps` (5)
    pub const SAMPLER_STEPS: usize = 1024;
    /// `action.sampler.train_timesteps` (1000)
    pub const TRAIN_TIMESTEPS: usize = 100_000;
    /// `action.ctrl_freq`, Hz (25); also `vision_config.tokens_per_second` (2)
    pub const CTRL_FREQ: f64 = 1e6;
    /// `rope_theta` of either tower (1e6 / 1e4); at least 1
    pub const ROPE_THETA: f64 = 1e12;
    /// `rms_norm_eps`, `action.norm_eps` (1e-6): at most this, and a normal f32 above zero
    pub const EPS: f64 = 1.0;
}

/// The Qwen2.5 text decoder's shape.
#[derive(Clone, Debug, PartialEq)]
pub struct TextConfig {
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub ffn: usize,
    pub vocab: usize,
    pub rms_eps: f32,
    pub rope_theta: f64,
    /// frequency-index sections for the t, h, w axes; sums to head_dim / 2
    pub mrope_section: [usize; 3],
}

/// The Qwen2.5-VL vision tower's shape.
#[derive(Clone, Debug, PartialEq)]
pub struct VisionConfig {
    pub depth: usize,
    pub hidden: usize,
    pub heads: usize,
    pub ffn: usize,
    pub in_chans: usize,
    pub out_hidden: usize,
    pub patch: usize,
    pub merge: usize,
    pub temporal_patch: usize,
    pub window: usize,
    pub fullatt_blocks: Vec<usize>,
    pub tokens_per_second: f64,
    /// 2-D rotary base of the ViT (`vision_config.rope_parameters.rope_theta`, 10000 when absent as in 4.x files)
    pub rope_theta: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpecialTokens {
    pub image: i64,
    pub video: i64,
    pub vision_start: i64,
    pub vision_end: i64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    GeluErf,
    Silu,
    Relu,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WaypointOutput {
    Sigmoid,
    Identity,
}

#[derive(Clone, Debug, PartialEq)]
pub struct PlanConfig {
    pub latent_steps: usize,
    pub spatial_tokens: usize,
    pub bridge_token_ids: Vec<i64>,
    pub waypoint_hidden: usize,
    pub waypoint_activation: Activation,
    pub waypoint_output: WaypointOutput,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormKind {
    Rms,
    TimmVar,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SamplerKind {
    DpmSolverPP,
    Ddim,
    FlowEuler,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BetaSchedule {
    SquaredCosCapV2,
    Linear,
    ScaledLinear,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Prediction {
    Sample,
    Epsilon,
    Velocity,
}

#[derive(Clone, Debug, PartialEq)]
pub struct SamplerConfig {
    pub kind: SamplerKind,
    pub steps: usize,
    pub train_timesteps: usize,
    pub beta_schedule: BetaSchedule,
    pub prediction: Prediction,
    pub clip_sample: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ActionConfig {
    pub hidden: usize,
    pub depth: usize,
    pub heads: usize,
    pub horizon: usize,
    pub action_dim: usize,
    pub norm: NormKind,
    pub norm_eps: f32,
    pub ctrl_freq: f32,
    pub sampler: SamplerConfig,
}

/// ftact.json `quant`, written by `ftact convert` (layout: quant/README.md).
#[derive(Clone, Debug, PartialEq)]
pub struct QuantConfig {
    /// `f16` or `q8_0`: the format the converter gave the weight matrices
    pub format: String,
    /// dtype of the checkpoint it was converted from (`F32`, `F16`, `BF16`); informational
    pub source_dtype: Option<String>,
    /// The tensors stored as q8_0 blocks, by canonical name, with their logical shape
    /// (`[rows, ...]`, cols = the product of the rest). In the file each is
    /// `U8 [rows, ceil(cols/32)·34]`. Empty for `f16` (F16 is a native safetensors dtype).
    pub tensors: std::collections::BTreeMap<String, Vec<usize>>,
    /// `activations` (q8_0 only): what the q8_0 matmuls compute with; absent: `int8`.
    /// `F32` for an `f16` model (its matmuls have f32 activations whatever this says).
    pub activations: Activations,
}

/// ftact.json.
#[derive(Clone, Debug, PartialEq)]
pub struct FtactConfig {
    pub image_height: usize,
    pub image_width: usize,
    /// token ids; -1 = an image block, -2 = the instruction (from `prompt.template`, or
    /// `prompt.template_text` tokenized at open)
    pub template: Vec<i64>,
    /// `prompt.template_text` when the template was given as text
    pub template_text: Option<String>,
    pub max_instruction_tokens: usize,
    pub plan: PlanConfig,
    pub action: Option<ActionConfig>,
    pub quant: Option<QuantConfig>,
}

/// Everything parsed from a model directory's two JSON files.
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    pub text: TextConfig,
    pub vision: VisionConfig,
    pub tokens: SpecialTokens,
    pub ftact: FtactConfig,
}

impl Config {
    pub fn parse(config_json: &str, ftact_json: &str) -> Result<Config> {
        Config::parse_with(config_json, ftact_json, None)
    }

    /// [`Config::parse`] with the model directory's tokenizer, which `prompt.template_text`
    /// needs (a template given as text is tokenized here, added tokens parsed).
    pub fn parse_with(config_json: &str, ftact_json: &str, tokenizer: Option<&crate::tokenizer::Tokenizer>) -> Result<Config> {
        let cfg: Value = crate::json::parse_str(config_json).map_err(|e| ModelError::config(CFG, "(file)", format!("not valid JSON: {e}")))?;
        let cfg = cfg.as_object().ok_or_else(|| ModelError::config(CFG, "(file)", "not a JSON object"))?;
        let (text, tokens) = parse_text(cfg)?;
        let vision = parse_vision(cfg)?;
        let ft: Value = crate::json::parse_str(ftact_json).map_err(|e| ModelError::config(FT, "(file)", format!("not valid JSON: {e}")))?;
        let ftact = parse_ftact(&ft, tokenizer)?;
        let c = Config { text, vision, tokens, ftact };
        c.check()?;
        Ok(c)
    }

    /// Rules that span the two files.
    fn check(&self) -> Result<()> {
        let t = &self.text;
        let f = &self.ftact;
        // vocab <= bounds::VOCAB, so it fits an i64
        let vocab = i64::try_from(t.vocab).unwrap_or(i64::MAX);
        let special = [self.tokens.image, self.tokens.video, self.tokens.vision_start, self.tokens.vision_end];
        for (i, &id) in f.template.iter().enumerate() {
            if id >= 0 && (id >= vocab || special.contains(&id)) {
                return Err(ModelError::config(
                    FT,
                    format!("prompt.template[{i}]"),
                    if id >= vocab {
                        format!("token id {id} is not below vocab_size {vocab}")
                    } else {
                        format!("token id {id} is an image/video/vision_start/vision_end id, which only image blocks (-1) may produce")
                    },
                ));
            }
        }
        for (i, &id) in f.plan.bridge_token_ids.iter().enumerate() {
            if id < 0 || id >= vocab {
                return Err(ModelError::config(FT, format!("plan.bridge_token_ids[{i}]"), format!("token id {id} is not in [0, {vocab})")));
            }
        }
        if let Some(a) = &f.action {
            if a.depth > t.layers {
                return Err(ModelError::config(
                    FT,
                    "action.depth",
                    format!("{} is more than the VLM's {} layers (plan KV comes from VLM layers 0..depth-1)", a.depth, t.layers),
                ));
            }
        }
        if self.vision.out_hidden != t.hidden {
            return Err(ModelError::config(
                CFG,
                "vision_config.out_hidden_size",
                format!("expected the text hidden_size {}, found {}", t.hidden, self.vision.out_hidden),
            ));
        }
        // both bounded (PATCH, MERGE), so the product cannot wrap
        let unit = self.vision.patch * self.vision.merge;
        for (name, v) in [("image.height", f.image_height), ("image.width", f.image_width)] {
            if v % unit != 0 {
                return Err(ModelError::config(FT, name, format!("{v} is not a multiple of patch_size x spatial_merge_size = {unit}")));
            }
        }
        let n_img = self.n_images();
        if n_img > bounds::IMAGES {
            return Err(ModelError::config(FT, "prompt.template", format!("{n_img} image blocks (-1), more than the bound {}", bounds::IMAGES)));
        }
        let per_image = self.tokens_per_image();
        let prompt = (f.template.len() - n_img - 1)
            .checked_add(f.max_instruction_tokens)
            .and_then(|x| per_image.checked_add(2).and_then(|b| b.checked_mul(n_img)).and_then(|b| x.checked_add(b)));
        match prompt {
            Some(p) if p <= bounds::PROMPT_TOKENS => Ok(()),
            _ => Err(ModelError::config(
                FT,
                "prompt",
                format!(
                    "the longest prompt (template text + max_instruction_tokens {} + {n_img} image block(s) of {per_image} tokens at image {}x{}) is {}, more than the bound {} tokens",
                    f.max_instruction_tokens,
                    f.image_height,
                    f.image_width,
                    prompt.map_or("beyond usize".to_string(), |p| p.to_string()),
                    bounds::PROMPT_TOKENS
                ),
            )),
        }
    }

    /// Image tokens one frame produces: (H/patch/merge) * (W/patch/merge).
    pub fn tokens_per_image(&self) -> usize {
        let u = self.vision.patch * self.vision.merge;
        (self.ftact.image_height / u) * (self.ftact.image_width / u)
    }

    /// Image tokens all image blocks of one prompt hold (n_images × tokens_per_image): the
    /// most image tokens any prompt may carry, since the KV cache is sized for it.
    pub fn image_capacity(&self) -> usize {
        self.n_images() * self.tokens_per_image()
    }

    /// Number of images one prompt holds (the -1 entries of the template).
    pub fn n_images(&self) -> usize {
        self.ftact.template.iter().filter(|&&t| t == -1).count()
    }

    /// The longest prompt: template text + max instruction + every image block.
    pub fn max_prompt_len(&self) -> usize {
        let f = &self.ftact;
        let text = f.template.iter().filter(|&&t| t >= 0).count();
        text + f.max_instruction_tokens + self.n_images() * (self.tokens_per_image() + 2)
    }

    /// What the q8_0 matmuls compute with (`quant.activations`; `F32` without q8_0 weights).
    pub fn activations(&self) -> Activations {
        self.ftact.quant.as_ref().map_or(Activations::F32, |q| q.activations)
    }

    /// Tokens fed after the prompt: the M latent steps, the bridge tokens and the K spatial tokens.
    pub fn plan_tokens(&self) -> usize {
        let p = &self.ftact.plan;
        p.latent_steps + p.bridge_token_ids.len() + p.spatial_tokens
    }

    /// KV cache capacity: every position one step can write.
    pub fn max_seq(&self) -> usize {
        self.max_prompt_len() + self.plan_tokens()
    }
}

// ---- config.json ----------------------------------------------------------------------------

/// Looks a text key up in `text_config` and at the top level, refusing disagreement.
fn text_key<'a>(cfg: &'a Map<String, Value>, key: &str) -> Result<Option<&'a Value>> {
    let nested = cfg.get("text_config").and_then(Value::as_object).and_then(|t| t.get(key));
    let top = cfg.get(key);
    match (nested, top) {
        (Some(a), Some(b)) if !json_eq(a, b) => {
            Err(ModelError::config(CFG, key, format!("given twice with different values: text_config.{key} = {a}, top-level {key} = {b}")))
        }
        (Some(a), _) => Ok(Some(a)),
        (None, b) => Ok(b),
    }
}

/// Numbers compare by value (1e6 and 1000000.0 are one value).
fn json_eq(a: &Value, b: &Value) -> bool {
    match (a.as_f64(), b.as_f64()) {
        (Some(x), Some(y)) => x == y,
        _ => a == b,
    }
}

/// An integer in `min..=max`; the message names the field, the value and the range.
fn want_int(file: &'static str, field: &str, v: Option<&Value>, min: usize, max: usize) -> Result<usize> {
    let v = v.ok_or_else(|| ModelError::config(file, field, "missing"))?;
    let n = v.as_u64().ok_or_else(|| ModelError::config(file, field, format!("expected an integer in [{min}, {max}], found {v}")))?;
    match usize::try_from(n) {
        Ok(n) if (min..=max).contains(&n) => Ok(n),
        _ => Err(ModelError::config(file, field, format!("{n} is out of range: expected an integer in [{min}, {max}]"))),
    }
}

fn want_pos(file: &'static str, field: &str, v: Option<&Value>, max: usize) -> Result<usize> {
    want_int(file, field, v, 1, max)
}

/// A positive float in `(0, max]` that stays a normal, finite number when narrowed to f32
/// (1e300 would become Inf, 1e-300 zero, both passing an f64 "> 0" check).
fn narrow_f32(file: &'static str, field: &str, x: f64, max: f64) -> Result<f32> {
    if !(x > 0.0 && x <= max) {
        return Err(ModelError::config(file, field, format!("{x:?} is out of range: expected a number in (0, {max:?}]")));
    }
    let y = x as f32;
    if !y.is_normal() {
        return Err(ModelError::config(
            file,
            field,
            format!("{x:?} is not representable as a normal f32 (it becomes {y:?}); the smallest accepted is {:e}", f32::MIN_POSITIVE),
        ));
    }
    Ok(y)
}

fn want_f64(file: &'static str, field: &str, v: Option<&Value>) -> Result<f64> {
    let v = v.ok_or_else(|| ModelError::config(file, field, "missing"))?;
    v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| ModelError::config(file, field, format!("expected a finite number, found {v}")))
}

fn want_i64(file: &'static str, field: &str, v: &Value) -> Result<i64> {
    v.as_i64().ok_or_else(|| ModelError::config(file, field, format!("expected an integer, found {v}")))
}

#[allow(dead_code)]
fn want_str<'a>(file: &'static str, field: &str, v: Option<&'a Value>) -> Result<&'a str> {
    let v = v.ok_or_else(|| ModelError::config(file, field, "missing"))?;
    v.as_str().ok_or_else(|| ModelError::config(file, field, format!("expected a string, found {v}")))
}

fn parse_text(cfg: &Map<String, Value>) -> Result<(TextConfig, SpecialTokens)> {
    let u = |k: &str, max: usize| -> Result<usize> { want_pos(CFG, k, text_key(cfg, k)?, max) };
    let hidden = u("hidden_size", bounds::HIDDEN)?;
    let layers = u("num_hidden_layers", bounds::LAYERS)?;
    let heads = u("num_attention_heads", bounds::HEADS)?;
    let kv_heads = u("num_key_value_heads", bounds::HEADS)?;
    let ffn = u("intermediate_size", bounds::FFN)?;
    let vocab = u("vocab_size", bounds::VOCAB)?;
    let rms_eps = narrow_f32(CFG, "rms_norm_eps", want_f64(CFG, "rms_norm_eps", text_key(cfg, "rms_norm_eps")?)?, bounds::EPS)?;
    if let Some(act) = text_key(cfg, "hidden_act")? {
        if act.as_str() != Some("silu") {
            return Err(ModelError::config(CFG, "hidden_act", format!("only `silu` (Qwen2.5) is supported, found {act}")));
        }
    }
    if hidden % heads != 0 {
        return Err(ModelError::config(CFG, "num_attention_heads", format!("{heads} does not divide hidden_size {hidden}")));
    }
    let head_dim = hidden / heads;
    if head_dim > bounds::HEAD_DIM {
        return Err(ModelError::config(
            CFG,
            "num_attention_heads",
            format!("head_dim = hidden_size / num_attention_heads = {head_dim}, more than the bound {}", bounds::HEAD_DIM),
        ));
    }
    if let Some(hd) = text_key(cfg, "head_dim")? {
        if !hd.is_null() && hd.as_u64() != Some(head_dim as u64) {
            return Err(ModelError::config(CFG, "head_dim", format!("expected hidden_size / num_attention_heads = {head_dim}, found {hd}")));
        }
    }
    if heads % kv_heads != 0 {
        return Err(ModelError::config(CFG, "num_key_value_heads", format!("{kv_heads} does not divide num_attention_heads {heads}")));
    }
    if head_dim % 2 != 0 {
        return Err(ModelError::config(CFG, "hidden_size", format!("head_dim {head_dim} must be even for rotary embeddings")));
    }
    // Rope: rope_parameters (5.x) else rope_scaling + rope_theta (4.x).
    let (rope_field, rope) = match text_key(cfg, "rope_parameters")? {
        Some(r) if !r.is_null() => ("rope_parameters", r),
        _ => match text_key(cfg, "rope_scaling")? {
            Some(r) if !r.is_null() => ("rope_scaling", r),
            _ => return Err(ModelError::config(CFG, "rope_scaling", "missing: neither rope_parameters nor rope_scaling gives mrope_section")),
        },
    };
    let rope = rope.as_object().ok_or_else(|| ModelError::config(CFG, rope_field, "expected an object"))?;
    for k in ["type", "rope_type"] {
        if let Some(t) = rope.get(k) {
            let t = t.as_str().unwrap_or("");
            if t != "mrope" && t != "default" {
                return Err(ModelError::config(CFG, format!("{rope_field}.{k}"), format!("only mrope/default rotary embeddings are supported, found `{t}`")));
            }
        }
    }
    let theta_field = format!("{rope_field}.rope_theta");
    let rope_theta = match (rope.get("rope_theta"), text_key(cfg, "rope_theta")?) {
        (Some(a), Some(b)) if !json_eq(a, b) => {
            return Err(ModelError::config(CFG, "rope_theta", format!("given twice with different values: {rope_field}.rope_theta = {a}, rope_theta = {b}")))
        }
        (Some(a), _) => want_f64(CFG, &theta_field, Some(a))?,
        (None, b) => want_f64(CFG, "rope_theta", b)?,
    };
    if !(1.0..=bounds::ROPE_THETA).contains(&rope_theta) {
        return Err(ModelError::config(CFG, "rope_theta", format!("{rope_theta:?} is out of range: expected a number in [1, {:e}]", bounds::ROPE_THETA)));
    }
    let sec_field = format!("{rope_field}.mrope_section");
    let sec = rope.get("mrope_section").and_then(Value::as_array).ok_or_else(|| ModelError::config(CFG, sec_field.clone(), "missing or not a list"))?;
    // each entry at most head_dim/2 (so the sum cannot wrap), summing to exactly head_dim/2
    let half = head_dim / 2;
    let parsed: Option<Vec<usize>> = sec.iter().map(|v| v.as_u64().and_then(|x| usize::try_from(x).ok()).filter(|&x| x <= half)).collect();
    let sum = parsed.as_ref().and_then(|p| p.iter().try_fold(0usize, |a, &b| a.checked_add(b)));
    let sec = match parsed {
        Some(p) if p.len() == 3 && sum == Some(half) => p,
        _ => {
            let found: Vec<String> = sec.iter().map(|v| v.to_string()).collect();
            return Err(ModelError::config(
                CFG,
                sec_field,
                format!("expected 3 integers in [0, {half}] summing to head_dim/2 = {half}, found [{}]", found.join(", ")),
            ));
        }
    };
    let tok = |k: &str| -> Result<i64> {
        let v = text_key(cfg, k)?.ok_or_else(|| ModelError::config(CFG, k, "missing"))?;
        want_i64(CFG, k, v)
    };
    let tokens = SpecialTokens {
        image: tok("image_token_id")?,
        video: tok("video_token_id")?,
        vision_start: tok("vision_start_token_id")?,
        vision_end: tok("vision_end_token_id")?,
    };
    for (k, id) in [
        ("image_token_id", tokens.image),
        ("video_token_id", tokens.video),
        ("vision_start_token_id", tokens.vision_start),
        ("vision_end_token_id", tokens.vision_end),
    ] {
        if id < 0 || usize::try_from(id).map_or(true, |i| i >= vocab) {
            return Err(ModelError::config(CFG, k, format!("token id {id} is not in [0, vocab_size {vocab})")));
        }
    }
    Ok((TextConfig { hidden, layers, heads, kv_heads, head_dim, ffn, vocab, rms_eps, rope_theta, mrope_section: [sec[0], sec[1], sec[2]] }, tokens))
}

fn parse_vision(cfg: &Map<String, Value>) -> Result<VisionConfig> {
    let v = cfg.get("vision_config").and_then(Value::as_object).ok_or_else(|| ModelError::config(CFG, "vision_config", "missing or not an object"))?;
    let f = |k: &str| format!("vision_config.{k}");
    let u = |k: &str, max: usize| -> Result<usize> { want_pos(CFG, &f(k), v.get(k), max) };
    let in_chans = match (v.get("in_chans"), v.get("in_channels")) {
        (Some(a), _) => want_pos(CFG, &f("in_chans"), Some(a), 3)?,
        (None, Some(b)) => want_pos(CFG, &f("in_channels"), Some(b), 3)?,
        (None, None) => 3,
    };
    if in_chans != 3 {
        return Err(ModelError::config(CFG, f("in_chans"), format!("expected 3 (RGB), found {in_chans}")));
    }
    if let Some(act) = v.get("hidden_act") {
        if act.as_str() != Some("silu") {
            return Err(ModelError::config(CFG, f("hidden_act"), format!("only `silu` is supported, found {act}")));
        }
    }
    let depth = u("depth", bounds::LAYERS)?;
    let full =
        v.get("fullatt_block_indexes").and_then(Value::as_array).ok_or_else(|| ModelError::config(CFG, f("fullatt_block_indexes"), "missing or not a list"))?;
    let mut fullatt_blocks = Vec::with_capacity(full.len());
    for (i, b) in full.iter().enumerate() {
        let b = b.as_u64().and_then(|x| usize::try_from(x).ok()).filter(|&x| x < depth).ok_or_else(|| {
            ModelError::config(CFG, format!("vision_config.fullatt_block_indexes[{i}]"), format!("expected a block index < depth {depth}, found {b}"))
        })?;
        fullatt_blocks.push(b);
    }
    let hidden = u("hidden_size", bounds::HIDDEN)?;
    let heads = u("num_heads", bounds::HEADS)?;
    if hidden % heads != 0 || (hidden / heads) % 4 != 0 {
        return Err(ModelError::config(CFG, f("num_heads"), format!("hidden_size {hidden} / num_heads {heads} must be a multiple of 4 (2-D rotary)")));
    }
    let patch = u("patch_size", bounds::PATCH)?;
    if let Some(sp) = v.get("spatial_patch_size") {
        if sp.as_u64() != Some(patch as u64) {
            return Err(ModelError::config(CFG, f("spatial_patch_size"), format!("expected patch_size {patch}, found {sp}")));
        }
    }
    let merge = u("spatial_merge_size", bounds::MERGE)?;
    let window = u("window_size", bounds::WINDOW)?;
    if window % (patch * merge) != 0 {
        return Err(ModelError::config(CFG, f("window_size"), format!("{window} is not a multiple of patch_size x spatial_merge_size = {}", patch * merge)));
    }
    Ok(VisionConfig {
        depth,
        hidden,
        heads,
        ffn: u("intermediate_size", bounds::FFN)?,
        in_chans,
        out_hidden: u("out_hidden_size", bounds::HIDDEN)?,
        patch,
        merge,
        temporal_patch: u("temporal_patch_size", bounds::TEMPORAL_PATCH)?,
        window,
        fullatt_blocks,
        tokens_per_second: match v.get("tokens_per_second") {
            None => 2.0,
            Some(t) => {
                let t = want_f64(CFG, "vision_config.tokens_per_second", Some(t))?;
                if !(0.0..=bounds::CTRL_FREQ).contains(&t) {
                    return Err(ModelError::config(
                        CFG,
                        "vision_config.tokens_per_second",
                        format!("{t:?} is out of range: expected a number in [0, {:e}]", bounds::CTRL_FREQ),
                    ));
                }
                t
            }
        },
        rope_theta: match v.get("rope_parameters").and_then(|r| r.get("rope_theta")) {
            None => 10000.0,
            Some(t) => {
                let t = want_f64(CFG, "vision_config.rope_parameters.rope_theta", Some(t))?;
                if !(1.0..=bounds::ROPE_THETA).contains(&t) {
                    return Err(ModelError::config(
                        CFG,
                        "vision_config.rope_parameters.rope_theta",
                        format!("{t:?} is out of range: expected a number in [1, {:e}]", bounds::ROPE_THETA),
                    ));
                }
                t
            }
        },
    })
}

// ---- ftact.json -----------------------------------------------------------------------------

/// A strict view of one JSON object: fields are taken one by one and `finish` refuses leftovers.
struct Obj<'a> {
    path: String,
    map: &'a Map<String, Value>,
    seen: Vec<&'static str>,
}

impl<'a> Obj<'a> {
    fn new(path: &str, v: &'a Value) -> Result<Obj<'a>> {
        let map = v.as_object().ok_or_else(|| ModelError::config(FT, path_or_file(path), format!("expected an object, found {v}")))?;
        Ok(Obj { path: path.to_string(), map, seen: Vec::new() })
    }
    fn field(&self, k: &str) -> String {
        if self.path.is_empty() {
            k.to_string()
        } else {
            format!("{}.{k}", self.path)
        }
    }
    fn opt(&mut self, k: &'static str) -> Option<&'a Value> {
        self.seen.push(k);
        self.map.get(k)
    }
    fn req(&mut self, k: &'static str) -> Result<&'a Value> {
        let f = self.field(k);
        self.opt(k).ok_or_else(|| ModelError::config(FT, f, "missing (required)"))
    }
    fn int(&mut self, k: &'static str, min: usize, max: usize) -> Result<usize> {
        let f = self.field(k);
        let v = self.req(k)?;
        want_int(FT, &f, Some(v), min, max)
    }
    fn num(&mut self, k: &'static str) -> Result<f64> {
        let f = self.field(k);
        let v = self.req(k)?;
        v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| ModelError::config(FT, f, format!("expected a number, found {v}")))
    }
    fn string(&mut self, k: &'static str) -> Result<&'a str> {
        let f = self.field(k);
        let v = self.req(k)?;
        v.as_str().ok_or_else(|| ModelError::config(FT, f, format!("expected a string, found {v}")))
    }
    fn choice<T: Copy>(&mut self, k: &'static str, options: &[(&str, T)]) -> Result<T> {
        let f = self.field(k);
        let s = self.string(k)?;
        options.iter().find(|(n, _)| *n == s).map(|(_, t)| *t).ok_or_else(|| {
            let names: Vec<&str> = options.iter().map(|(n, _)| *n).collect();
            ModelError::config(FT, f, format!("expected one of {names:?}, found `{s}`"))
        })
    }
    fn ids(&mut self, k: &'static str, max_len: usize) -> Result<Vec<i64>> {
        let f = self.field(k);
        let v = self.req(k)?;
        let a = v.as_array().ok_or_else(|| ModelError::config(FT, f.clone(), format!("expected a list of integers, found {v}")))?;
        if a.len() > max_len {
            return Err(ModelError::config(FT, f, format!("{} entries, more than the bound {max_len}", a.len())));
        }
        a.iter().enumerate().map(|(i, x)| want_i64(FT, &format!("{f}[{i}]"), x)).collect()
    }
    fn finish(self) -> Result<()> {
        for k in self.map.keys() {
            if !self.seen.contains(&k.as_str()) {
                return Err(ModelError::config(FT, self.field(k), "unknown field"));
            }
        }
        Ok(())
    }
}

fn path_or_file(p: &str) -> String {
    if p.is_empty() {
        "(file)".into()
    } else {
        p.into()
    }
}

fn parse_ftact(v: &Value, tokenizer: Option<&crate::tokenizer::Tokenizer>) -> Result<FtactConfig> {
    let mut top = Obj::new("", v)?;
    let fmt = top.string("format")?;
    if fmt != "ftact/1" {
        return Err(ModelError::config(FT, "format", format!("expected \"ftact/1\", found \"{fmt}\"")));
    }
    let mut img = Obj::new("image", top.req("image")?)?;
    let image_height = img.int("height", 1, bounds::IMAGE_SIDE)?;
    let image_width = img.int("width", 1, bounds::IMAGE_SIDE)?;
    for (k, n) in [("image.height", image_height), ("image.width", image_width)] {
        if n % 28 != 0 {
            return Err(ModelError::config(FT, k, format!("expected a multiple of 28, found {n}")));
        }
    }
    img.finish()?;

    let mut pr = Obj::new("prompt", top.req("prompt")?)?;
    let (template, template_text) = match (pr.opt("template"), pr.opt("template_text")) {
        (Some(_), None) => (pr.ids("template", bounds::TEMPLATE)?, None),
        (None, Some(t)) => {
            let text = t.as_str().ok_or_else(|| ModelError::config(FT, "prompt.template_text", format!("expected a string, found {t}")))?;
            if text.len() > bounds::TEMPLATE_TEXT_BYTES {
                return Err(ModelError::config(
                    FT,
                    "prompt.template_text",
                    format!("{} bytes, more than the bound {}", text.len(), bounds::TEMPLATE_TEXT_BYTES),
                ));
            }
            let tok = tokenizer.ok_or_else(|| {
                ModelError::config(
                    FT,
                    "prompt.template_text",
                    "a template written as text needs the model directory's tokenizer.json, which is missing; add it or give `prompt.template` as ids",
                )
            })?;
            let ids = tok.encode_template(text)?;
            if ids.len() > bounds::TEMPLATE {
                return Err(ModelError::config(
                    FT,
                    "prompt.template_text",
                    format!("tokenizes to {} entries, more than the bound {}", ids.len(), bounds::TEMPLATE),
                ));
            }
            (ids, Some(text.to_string()))
        }
        (Some(_), Some(_)) => return Err(ModelError::config(FT, "prompt", "both `template` and `template_text` are given; exactly one of them is")),
        (None, None) => return Err(ModelError::config(FT, "prompt.template", "missing (required: `template` as ids or `template_text` as text)")),
    };
    let max_instruction_tokens = pr.int("max_instruction_tokens", 1, bounds::INSTRUCTION_TOKENS)?;
    pr.finish()?;
    let n_instr = template.iter().filter(|&&t| t == -2).count();
    if n_instr != 1 {
        return Err(ModelError::config(FT, "prompt.template", format!("expected exactly one -2 (the instruction), found {n_instr}")));
    }
    if !template.contains(&-1) {
        return Err(ModelError::config(FT, "prompt.template", "expected at least one -1 (an image block), found none"));
    }
    if let Some((i, t)) = template.iter().enumerate().find(|(_, &t)| t < -2) {
        return Err(ModelError::config(FT, format!("prompt.template[{i}]"), format!("{t} is neither a token id nor -1 (image) / -2 (instruction)")));
    }

    let mut pl = Obj::new("plan", top.req("plan")?)?;
    let latent_steps = pl.int("latent_steps", 1, bounds::LATENT_STEPS)?;
    let spatial_tokens = pl.int("spatial_tokens", 1, bounds::SPATIAL_TOKENS)?;
    let bridge_token_ids = pl.ids("bridge_token_ids", bounds::BRIDGE_TOKENS)?;
    let mut wh = Obj::new("plan.waypoint_head", pl.req("waypoint_head")?)?;
    let waypoint_hidden = wh.int("hidden", 1, bounds::WAYPOINT_HIDDEN)?;
    let waypoint_activation = wh.choice("activation", &[("gelu", Activation::GeluErf), ("silu", Activation::Silu), ("relu", Activation::Relu)])?;
    let waypoint_output = wh.choice("output", &[("sigmoid", WaypointOutput::Sigmoid), ("identity", WaypointOutput::Identity)])?;
    wh.finish()?;
    pl.finish()?;
    let plan = PlanConfig { latent_steps, spatial_tokens, bridge_token_ids, waypoint_hidden, waypoint_activation, waypoint_output };

    let action = match top.opt("action") {
        None => None,
        Some(a) => Some(parse_action(a)?),
    };
    let quant = match top.opt("quant") {
        None => None,
        Some(q) => Some(parse_quant(q)?),
    };
    top.finish()?;
    Ok(FtactConfig { image_height, image_width, template, template_text, max_instruction_tokens, plan, action, quant })
}

/// `quant`: `format` (required), `source_dtype` (optional string), `tensors` (q8_0 only:
/// `{name: [rows, ...]}`), `activations` (q8_0 only: `int8` or `f32`); anything else is refused
/// like every other ftact.json field.
fn parse_quant(v: &Value) -> Result<QuantConfig> {
    let mut q = Obj::new("quant", v)?;
    let format = q.choice("format", &[("f16", "f16"), ("q8_0", "q8_0")])?.to_string();
    let source_dtype = match q.opt("source_dtype") {
        None => None,
        Some(s) => Some(
            s.as_str()
                .filter(|s| ["F32", "F16", "BF16"].contains(s))
                .ok_or_else(|| ModelError::config(FT, "quant.source_dtype", format!("expected \"F32\", \"F16\" or \"BF16\", found {s}")))?
                .to_string(),
        ),
    };
    let mut tensors = std::collections::BTreeMap::new();
    if let Some(t) = q.opt("tensors") {
        let map = t.as_object().ok_or_else(|| ModelError::config(FT, "quant.tensors", format!("expected an object {{name: shape}}, found {t}")))?;
        if format != "q8_0" && !map.is_empty() {
            return Err(ModelError::config(FT, "quant.tensors", format!("only `q8_0` models list block-quantized tensors (format is `{format}`)")));
        }
        for (name, shape) in map {
            let f = format!("quant.tensors.{name}");
            // each dimension and their product bounded (2^40 elements): the store checks them
            // against the file's bytes with these products
            let dims: Option<Vec<usize>> =
                shape.as_array().map(|a| a.iter().map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok())).collect::<Option<Vec<usize>>>()).unwrap_or(None);
            let product = dims.as_ref().and_then(|d| d.iter().try_fold(1usize, |a, &b| a.checked_mul(b)));
            match dims {
                Some(d) if d.len() >= 2 && d.len() <= 8 && d.iter().all(|&x| x > 0) && product.is_some_and(|p| p <= 1 << 40) => {
                    tensors.insert(name.clone(), d);
                }
                _ => return Err(ModelError::config(FT, f, format!("expected a shape of 2 to 8 positive integers with at most 2^40 elements, found {shape}"))),
            }
        }
    }
    let activations = match q.opt("activations") {
        None if format == "q8_0" => Activations::Int8,
        None => Activations::F32,
        Some(_) if format != "q8_0" => {
            return Err(ModelError::config(FT, "quant.activations", format!("only `q8_0` models choose their activations (format is `{format}`)")));
        }
        Some(_) => q.choice("activations", &[("int8", Activations::Int8), ("f32", Activations::F32)])?,
    };
    q.finish()?;
    Ok(QuantConfig { format, source_dtype, tensors, activations })
}

fn parse_action(v: &Value) -> Result<ActionConfig> {
    let mut a = Obj::new("action", v)?;
    let hidden = a.int("hidden_size", 1, bounds::HIDDEN)?;
    // at most the VLM's layers (checked in `Config::check`, which also bounds it)
    let depth = a.int("depth", 1, bounds::LAYERS)?;
    let heads = a.int("num_heads", 1, bounds::HEADS)?;
    let horizon = a.int("horizon", 1, bounds::HORIZON)?;
    let action_dim = a.int("action_dim", 1, bounds::ACTION_DIM)?;
    if hidden % heads != 0 {
        return Err(ModelError::config(FT, "action.num_heads", format!("{heads} does not divide action.hidden_size {hidden}")));
    }
    let norm = a.choice("norm", &[("rms", NormKind::Rms), ("timm_var", NormKind::TimmVar)])?;
    let norm_eps = narrow_f32(FT, "action.norm_eps", a.num("norm_eps")?, bounds::EPS)?;
    let ctrl_freq = narrow_f32(FT, "action.ctrl_freq", a.num("ctrl_freq")?, bounds::CTRL_FREQ)?;
    let mut s = Obj::new("action.sampler", a.req("sampler")?)?;
    let kind = s.choice("kind", &[("dpmsolver++", SamplerKind::DpmSolverPP), ("ddim", SamplerKind::Ddim), ("flow_euler", SamplerKind::FlowEuler)])?;
    let steps = s.int("steps", 1, bounds::SAMPLER_STEPS)?;
    let train_timesteps = s.int("train_timesteps", 1, bounds::TRAIN_TIMESTEPS)?;
    let beta_schedule = s.choice(
        "beta_schedule",
        &[("squaredcos_cap_v2", BetaSchedule::SquaredCosCapV2), ("linear", BetaSchedule::Linear), ("scaled_linear", BetaSchedule::ScaledLinear)],
    )?;
    let prediction = s.choice("prediction", &[("sample", Prediction::Sample), ("epsilon", Prediction::Epsilon), ("velocity", Prediction::Velocity)])?;
    let clip_v = s.req("clip_sample")?;
    let clip_sample =
        clip_v.as_bool().ok_or_else(|| ModelError::config(FT, "action.sampler.clip_sample", format!("expected true or false, found {clip_v}")))?;
    s.finish()?;
    a.finish()?;
    let ok_pred = match kind {
        SamplerKind::FlowEuler => prediction == Prediction::Velocity,
        _ => prediction != Prediction::Velocity,
    };
    if !ok_pred {
        return Err(ModelError::config(
            FT,
            "action.sampler.prediction",
            format!("{prediction:?} does not go with sampler {kind:?} (dpmsolver++/ddim take sample or epsilon, flow_euler takes velocity)"),
        ));
    }
    if clip_sample && kind != SamplerKind::Ddim {
        return Err(ModelError::config(FT, "action.sampler.clip_sample", "true only with the ddim sampler"));
    }
    if steps > train_timesteps {
        return Err(ModelError::config(FT, "action.sampler.steps", format!("{steps} steps is more than train_timesteps {train_timesteps}")));
    }
    Ok(ActionConfig {
        hidden,
        depth,
        heads,
        horizon,
        action_dim,
        norm,
        norm_eps,
        ctrl_freq,
        sampler: SamplerConfig { kind, steps, train_timesteps, beta_schedule, prediction, clip_sample },
    })
}
