//! The step API: open a model directory, set the instruction, `plan` (frames → vision → VLM →
//! waypoints and plan memory), `act` (the sampler over the newest completed plan) and `step`
//! (plan, then act on it). Semantics are DESIGN §4's, which the C ABI exposes unchanged.
//!
//! Dual rate: one `plan` and one `act` may run at the same time (a planner thread and a control
//! thread). Plans are handed to `act` through a wait-free triple buffer: the planner fills the
//! slot it owns and swaps it into the middle; `act` swaps the middle into its own slot only when
//! a fresh one is there. Neither side ever waits for the other, `act` never sees a half-written
//! plan, and each side's scratch sits behind a `try_lock` that reports overlap as `Busy`.
//! Everything a step touches is allocated by [`Engine::open`].

use std::cell::UnsafeCell;
use std::path::Path;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard, TryLockError};
use std::time::Instant;

use crate::action::{ActionState, PlanMemory};
use crate::error::{ModelError, Result};
use crate::image::{Frame, Preprocessor};
use crate::linear::Ctx;
use crate::plan::{self, PlanState, Recorder};
use crate::prompt::{self, Grid};
use crate::rng::Xoshiro256;
use crate::tokenizer::{Scratch, Tokenizer};
use crate::vision::VisionState;
#[cfg(feature = "wgpu")]
use crate::wgpu_backend::{self, GpuAct, GpuStep};
#[cfg(feature = "wgpu")]
use crate::wgpu_vision::GpuVision;
use crate::{Config, Model, ModelDir};

/// Where a step runs (the C ABI's `FTACT_BACKEND_*`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backend {
    /// the CPU kernels (run-time dispatched SIMD)
    #[default]
    Cpu,
    /// wgpu (Vulkan / Metal / DX12): the planner and the actor each get their own device
    /// context, so an act is never queued behind a running plan's GPU work. Present in every
    /// build; one without the `wgpu` feature refuses it at [`Engine::open`] ([`no_wgpu`]).
    Wgpu,
}

/// Whether this build has the wgpu backend (the `wgpu` feature).
pub const HAS_WGPU: bool = cfg!(feature = "wgpu");

/// The error of [`Backend::Wgpu`] in a build without the `wgpu` feature.
pub fn no_wgpu() -> ModelError {
    ModelError::Backend { what: "FTACT_BACKEND_WGPU: this build of ftact has no wgpu backend (built without the `wgpu` feature); use the CPU backend".into() }
}

/// Open options (the C ABI's `ftact_options`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Options {
    /// threads of the planner's pool; 0: one per core
    pub plan_threads: usize,
    /// threads of the actor's pool; 0: act runs on the calling thread only
    pub act_threads: usize,
    /// largest input frame; frames beyond it are refused (resize scratch is sized from it)
    pub max_frame_width: usize,
    pub max_frame_height: usize,
    /// lock the mapped weights in RAM; open fails if it cannot
    pub mlock: bool,
    pub backend: Backend,
    /// the most bytes of scratch (activations, KV cache, frame and sampler buffers) the engine
    /// may allocate at open; 0: [`default_memory_limit`] (half of physical memory). Checked
    /// against an upper bound computed from the configuration before anything is allocated.
    pub max_memory_bytes: u64,
}

/// Largest thread count of either pool (`plan_threads`, `act_threads`).
pub const MAX_THREADS: usize = 256;
/// Largest `max_frame_width` / `max_frame_height` (a 16K frame).
pub const MAX_FRAME_SIDE: usize = 16384;

impl Default for Options {
    fn default() -> Options {
        Options { plan_threads: 0, act_threads: 0, max_frame_width: 1920, max_frame_height: 1080, mlock: false, backend: Backend::Cpu, max_memory_bytes: 0 }
    }
}

/// Half of physical memory (sysconf), or 4 GiB where the OS does not say.
pub fn default_memory_limit() -> u64 {
    // SAFETY: sysconf has no preconditions
    let (pages, page) = unsafe { (libc::sysconf(libc::_SC_PHYS_PAGES), libc::sysconf(libc::_SC_PAGESIZE)) };
    match (u64::try_from(pages), u64::try_from(page)) {
        (Ok(n), Ok(p)) if n > 0 && p > 0 => n.saturating_mul(p) / 2,
        _ => 4 << 30,
    }
}

impl Options {
    /// Every bound on a caller's options, before anything is allocated.
    pub fn check(&self) -> Result<()> {
        for (name, v, max) in [
            ("plan_threads", self.plan_threads, MAX_THREADS),
            ("act_threads", self.act_threads, MAX_THREADS),
            ("max_frame_width", self.max_frame_width, MAX_FRAME_SIDE),
            ("max_frame_height", self.max_frame_height, MAX_FRAME_SIDE),
        ] {
            if v > max {
                return Err(ModelError::Input { what: format!("options.{name} = {v} is more than the bound {max}") });
            }
        }
        for (name, v) in [("max_frame_width", self.max_frame_width), ("max_frame_height", self.max_frame_height)] {
            if v == 0 {
                return Err(ModelError::Input { what: format!("options.{name} = 0; the largest input frame must be at least 1 pixel") });
            }
        }
        Ok(())
    }
    /// The memory limit in force (`max_memory_bytes`, or the default).
    pub fn memory_limit(&self) -> u64 {
        if self.max_memory_bytes == 0 {
            default_memory_limit()
        } else {
            self.max_memory_bytes
        }
    }
}

/// What one plan or act reads.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    /// one frame per image block of the template, in order (read by plan)
    pub images: &'a [Frame<'a>],
    /// f32 [action_dim] (read by act)
    pub state: &'a [f32],
    /// f32 [action_dim]; None: all ones
    pub action_mask: Option<&'a [f32]>,
    /// f32 [horizon, action_dim]; None: drawn from `seed` (DESIGN §1.4)
    pub noise: Option<&'a [f32]>,
    pub seed: u64,
    /// Hz; None: the model's `action.ctrl_freq`
    pub ctrl_freq: Option<f32>,
}

/// Per-stage wall time in milliseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    pub vision_ms: f32,
    pub prefill_ms: f32,
    pub latents_ms: f32,
    pub spatial_ms: f32,
    pub action_ms: f32,
}

/// What an act reports besides its outputs.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ActInfo {
    /// which plan the actions used (1, 2, ...)
    pub plan_seq: u64,
    /// time since that plan completed
    pub plan_age_ms: f32,
    /// that plan's duration
    pub plan_ms: f32,
    pub act_ms: f32,
    /// the plan's stages and this act's action stage
    pub stages: StageTimes,
}

/// One published plan.
struct Slot {
    seq: u64,                // 0: empty
    instruction: u64,        // the instruction generation it was planned for
    waypoints: Vec<f32>,     // f32 [K, 6]
    mem: Option<PlanMemory>, // projected plan KV, with an action model
    done: Option<Instant>,
    plan_ms: f32,
    times: StageTimes,
}

/// What runs a plan: the CPU model's scratch, or the wgpu step (only what the backend uses is
/// allocated).
#[allow(clippy::large_enum_variant)] // one per engine, built once at open: a Box would save nothing
enum Planner {
    Cpu {
        vision: VisionState,
        plan: PlanState,
        embeds: Vec<f32>, // f32 [n_img_tokens, d]
    },
    /// vision tower, text decoder, plan and plan memory on one device context; the image tokens
    /// stay on the device
    #[cfg(feature = "wgpu")]
    Wgpu { step: GpuStep, vision: GpuVision },
}

/// What runs an act (absent without an action model).
#[allow(clippy::large_enum_variant)] // one per engine, built once at open: a Box would save nothing
enum Actor {
    Cpu(ActionState),
    /// the action model on its own device context; `seq`: the plan whose memory it holds (0: none)
    #[cfg(feature = "wgpu")]
    Wgpu {
        act: GpuAct,
        seq: u64,
    },
}

struct PlanSide {
    ctx: Ctx,
    pre: Preprocessor,
    run: Planner,
    pixel_values: Vec<f32>, // f32 [n_images * patches, 1176]
    grids: Vec<Grid>,       // the model resolution, once per image block
    prompt: Vec<i64>,       // i64 [L] built by set_instruction_ids
    has_instruction: bool,
    instruction_ids: Vec<i64>, // i64 [max_instruction_tokens] what the last successful set_instruction tokenized
    pending_ids: Vec<i64>,     // i64 [max_instruction_tokens] what set_instruction is tokenizing
    text: Option<Scratch>,     // the tokenizer's buffers, with a tokenizer.json
    back: usize,               // the slot the planner owns
    next_seq: u64,
}

struct ActSide {
    ctx: Ctx,
    run: Option<Actor>,
    noise: Vec<f32>, // f32 [H, A] drawn from the seed
    ones: Vec<f32>,  // f32 [A]
    front: usize,    // the slot the actor owns
}

const FRESH: usize = 4;

type Hook = Box<dyn Fn(&'static str) + Send + Sync>;

/// An open model with everything a step needs.
pub struct Engine {
    // Field order is drop order: `model` borrows `md` and goes first.
    model: Model<'static>,
    planner: Mutex<PlanSide>,
    actor: Mutex<ActSide>,
    slots: [UnsafeCell<Slot>; 3],
    /// the middle slot's index, | FRESH when the planner put a plan there the actor has not taken
    middle: AtomicUsize,
    /// bumped by every set_instruction_ids; a plan is current only for the generation it used
    instruction: AtomicU64,
    hook: Option<Hook>,
    scratch: usize,
    backend: Backend,
    md: Box<ModelDir>,
}

// SAFETY: `slots` are shared by the triple-buffer protocol: slot `back` is touched only under
// the planner lock, slot `front` only under the actor lock, the middle slot by nobody; indices
// change hands through the `middle` atomic with acquire/release ordering. Everything else is
// Sync on its own (Mutex, atomics, immutable model views into a map that outlives them).
unsafe impl Sync for Engine {}
unsafe impl Send for Engine {}

fn lock<'a, T>(m: &'a Mutex<T>, what: &'static str) -> Result<MutexGuard<'a, T>> {
    match m.try_lock() {
        Ok(g) => Ok(g),
        // A panic inside an earlier call leaves scratch that is rebuilt by the next call, never
        // reused half-written: every call overwrites what it reads first.
        Err(TryLockError::Poisoned(p)) => Ok(p.into_inner()),
        Err(TryLockError::WouldBlock) => Err(ModelError::Busy { what }),
    }
}

/// The longest instruction text the engine's tokenizer buffers hold (see
/// [`Tokenizer::text_capacity`]).
fn instruction_text_capacity(t: &Tokenizer, c: &Config) -> Result<usize> {
    t.text_capacity(c.ftact.max_instruction_tokens).ok_or_else(|| ModelError::Unsupported { what: "the instruction text buffers overflow a byte count".into() })
}

fn finite(what: &str, v: &[f32]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(ModelError::Input { what: format!("{what}[{i}] is {} (must be finite)", v[i]) }),
    }
}

struct HookRec<'a>(&'a Option<Hook>);

impl Recorder for HookRec<'_> {
    fn stage(&mut self, name: &'static str) {
        if let Some(h) = self.0 {
            h(name);
        }
    }
}

impl Engine {
    pub fn open(dir: &Path, opts: &Options) -> Result<Engine> {
        opts.check()?;
        if opts.backend == Backend::Wgpu && !HAS_WGPU {
            return Err(no_wgpu());
        }
        // Nothing sized by the configuration is allocated (or even mapped) before this check.
        let (config, tokenizer) = ModelDir::read_config(dir)?;
        let (pt, at) = crate::budget::resolve_threads(opts.plan_threads, opts.act_threads);
        let text_bytes = match &tokenizer {
            Some(t) => instruction_text_capacity(t, &config)?,
            None => 0,
        };
        crate::budget::engine_scratch(&config, pt, at, opts.max_frame_width, opts.max_frame_height, text_bytes)?.check(opts.memory_limit())?;
        let md = Box::new(ModelDir::with_config(dir, config, tokenizer)?);
        if opts.mlock {
            md.store.mlock()?;
        }
        let model: Model<'_> = md.model()?;
        // SAFETY: the views borrow the maps inside `*md`, which is boxed (never moves), lives in
        // the same Engine and is dropped after `model` (field order); no view escapes `self`.
        let model: Model<'static> = unsafe { std::mem::transmute::<Model<'_>, Model<'static>>(model) };
        let c: &Config = &md.config;
        let f = &c.ftact;
        let (k, vc) = (f.plan.spatial_tokens, &c.vision);
        let plan_ctx = Ctx::new(opts.plan_threads);
        let act_ctx = Ctx::new(opts.act_threads.max(1));
        let n_img = c.n_images();
        let grids = vec![Grid { t: 1, h: f.image_height / vc.patch, w: f.image_width / vc.patch }; n_img];
        let pre = Preprocessor::new(opts.max_frame_width, opts.max_frame_height, f.image_height, f.image_width, vc.patch, vc.merge, vc.temporal_patch);
        let pixel_values = vec![0f32; n_img * pre.patches() * pre.row_len()];
        #[cfg(feature = "wgpu")]
        let no_dev = |e: wgpu_backend::GpuError| ModelError::Backend { what: format!("FTACT_BACKEND_WGPU: {e}") };
        let run = match opts.backend {
            Backend::Cpu => {
                let vision = VisionState::new(vc, &grids, plan_ctx.pool.n_threads())?;
                let embeds = vec![0f32; vision.tokens() * c.text.hidden];
                Planner::Cpu { plan: PlanState::new(c, plan_ctx.pool.n_threads()), vision, embeds }
            }
            #[cfg(not(feature = "wgpu"))]
            Backend::Wgpu => return Err(no_wgpu()),
            #[cfg(feature = "wgpu")]
            Backend::Wgpu => {
                let ctx = wgpu_backend::context().map_err(no_dev)?;
                let vision = GpuVision::new(&ctx, &model.vision, vc, &grids)?;
                let tokens: Vec<usize> = grids.iter().map(|g| g.tokens(vc.merge)).collect();
                Planner::Wgpu { step: GpuStep::new_plan_with_vision(ctx, &model, c.max_prompt_len(), vision.output(), &tokens)?, vision }
            }
        };
        let (actor, noise, ones, mems) = match &f.action {
            Some(a) => {
                let actor = match opts.backend {
                    Backend::Cpu => Actor::Cpu(ActionState::new(a, &a.sampler, k, act_ctx.pool.n_threads())?),
                    #[cfg(not(feature = "wgpu"))]
                    Backend::Wgpu => return Err(no_wgpu()),
                    #[cfg(feature = "wgpu")]
                    Backend::Wgpu => Actor::Wgpu { act: GpuAct::new(wgpu_backend::context().map_err(no_dev)?, &model)?, seq: 0 },
                };
                let mems = [PlanMemory::new(a, &c.text, k), PlanMemory::new(a, &c.text, k), PlanMemory::new(a, &c.text, k)];
                (Some(actor), vec![0f32; a.horizon * a.action_dim], vec![1f32; a.action_dim], Some(mems))
            }
            None => (None, Vec::new(), Vec::new(), None),
        };
        let mut mems = mems.map(|m| m.map(Some)).unwrap_or([None, None, None]);
        let mk = |mem: Option<PlanMemory>| {
            UnsafeCell::new(Slot { seq: 0, instruction: 0, waypoints: vec![0.0; k * 6], mem, done: None, plan_ms: 0.0, times: StageTimes::default() })
        };
        let slots = [mk(mems[0].take()), mk(mems[1].take()), mk(mems[2].take())];
        // Host scratch only (the wgpu backend's device buffers are not counted).
        let scratch = pre.bytes()
            + match &run {
                Planner::Cpu { vision, plan, embeds } => vision.bytes() + plan.bytes() + 4 * embeds.len(),
                #[cfg(feature = "wgpu")]
                Planner::Wgpu { .. } => 0,
            }
            + 4 * (pixel_values.len() + noise.len())
            + match &actor {
                Some(Actor::Cpu(st)) => st.bytes(),
                _ => 0,
            }
            + slots.iter().map(|s| unsafe { &*s.get() }.mem.as_ref().map_or(0, |m| m.bytes()) + 4 * k * 6).sum::<usize>();
        let mut prompt = Vec::with_capacity(c.max_prompt_len());
        prompt.clear();
        // sized for the capacity the budget above counted
        let text = md.tokenizer.as_ref().map(|_| Scratch::new(text_bytes));
        let scratch = scratch + text.as_ref().map_or(0, |s| Scratch::bytes_for(s.max_bytes()).unwrap_or(0)) + 16 * f.max_instruction_tokens;
        Ok(Engine {
            model,
            planner: Mutex::new(PlanSide {
                ctx: plan_ctx,
                pre,
                run,
                pixel_values,
                grids,
                prompt,
                has_instruction: false,
                instruction_ids: Vec::with_capacity(f.max_instruction_tokens),
                pending_ids: Vec::with_capacity(f.max_instruction_tokens),
                text,
                back: 0,
                next_seq: 1,
            }),
            actor: Mutex::new(ActSide { ctx: act_ctx, run: actor, noise, ones, front: 2 }),
            slots,
            middle: AtomicUsize::new(1),
            instruction: AtomicU64::new(0),
            hook: None,
            scratch,
            backend: opts.backend,
            md,
        })
    }

    pub fn config(&self) -> &Config {
        &self.md.config
    }

    /// Bytes of scratch allocated at open (activations, KV cache, sampler and hand-off buffers).
    pub fn scratch_bytes(&self) -> usize {
        self.scratch
    }

    /// The kernel variants in use.
    pub fn describe(&self) -> String {
        self.actor
            .try_lock()
            .map(|a| match &a.run {
                #[cfg(feature = "wgpu")]
                Some(Actor::Wgpu { act: g, .. }) => {
                    let r = g.context().report();
                    format!(
                        "wgpu {} ({}, {}); preprocessing and the embedding gather on the CPU: {}",
                        r.name,
                        r.backend,
                        r.device_type,
                        a.ctx.kernels.describe()
                    )
                }
                _ => a.ctx.kernels.describe(),
            })
            .unwrap_or_default()
    }

    /// The backend the engine was opened with.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Test hook: called with the stage name after "vision", "prefill", "latents", "spatial".
    /// A hook that blocks parks the plan there (the dual-rate tests use it).
    pub fn set_stage_hook(&mut self, hook: Option<Hook>) {
        self.hook = hook;
    }

    /// Sets the instruction (token ids); the published plan is no longer current until a plan
    /// for this instruction completes.
    pub fn set_instruction_ids(&self, ids: &[i64]) -> Result<()> {
        let mut p = lock(&self.planner, "a plan is running on this engine")?;
        let p = &mut *p;
        let c = &self.md.config;
        prompt::build(c, ids, &p.grids, &mut p.prompt)?;
        p.instruction_ids.clear();
        p.has_instruction = true;
        self.instruction.fetch_add(1, Ordering::AcqRel);
        Ok(())
    }

    /// Sets the instruction as text, tokenized with the model directory's tokenizer.json (no
    /// allocation). Empty text, text holding an added token's text (`<|im_start|>`, ...) and
    /// text past `max_instruction_tokens` tokens are refused, and the previous instruction stays
    /// in force; without tokenizer.json this is `Unsupported`.
    pub fn set_instruction(&self, text: &str) -> Result<()> {
        let tok = self.md.tokenizer.as_ref().ok_or_else(|| ModelError::Unsupported {
            what: format!(
                "{} has no tokenizer.json, so instructions must be given as token ids (set_instruction_ids); add the checkpoint's tokenizer.json to use text",
                self.md.dir.display()
            ),
        })?;
        let max = self.md.config.ftact.max_instruction_tokens;
        let mut p = lock(&self.planner, "a plan is running on this engine")?;
        let p = &mut *p;
        let Some(s) = p.text.as_mut() else { return Err(ModelError::Unsupported { what: "no tokenizer buffers".into() }) };
        let ids = &mut p.pending_ids;
        tok.encode_instruction(text, max, s, ids)?;
        prompt::build(&self.md.config, ids, &p.grids, &mut p.prompt)?;
        std::mem::swap(&mut p.instruction_ids, &mut p.pending_ids);
        p.has_instruction = true;
        self.instruction.fetch_add(1, Ordering::AcqRel);
        Ok(())
    }

    /// The tokenizer of the model directory, if it has a tokenizer.json.
    pub fn tokenizer(&self) -> Option<&Tokenizer> {
        self.md.tokenizer.as_ref()
    }

    /// The ids the last successful [`Engine::set_instruction`] produced (empty after ids were set).
    pub fn instruction_ids(&self) -> Result<Vec<i64>> {
        Ok(lock(&self.planner, "a plan is running on this engine")?.instruction_ids.clone())
    }

    /// Checks an observation's act inputs and output sizes.
    fn check_act(&self, obs: &Observation, waypoints: &[f32], actions: &[f32]) -> Result<()> {
        let f = &self.md.config.ftact;
        let k6 = f.plan.spatial_tokens * 6;
        if waypoints.len() < k6 {
            return Err(ModelError::BufferTooSmall { what: "waypoints", need: k6, found: waypoints.len() });
        }
        if let Some(a) = &f.action {
            let (ad, ha) = (a.action_dim, a.horizon * a.action_dim);
            if actions.len() < ha {
                return Err(ModelError::BufferTooSmall { what: "actions", need: ha, found: actions.len() });
            }
            if obs.state.len() != ad {
                return Err(ModelError::input(format!("state has {} values, the model's action_dim is {ad}", obs.state.len())));
            }
            finite("state", obs.state)?;
            if let Some(m) = obs.action_mask {
                if m.len() != ad {
                    return Err(ModelError::input(format!("action_mask has {} values, the model's action_dim is {ad}", m.len())));
                }
                finite("action_mask", m)?;
            }
            if let Some(n) = obs.noise {
                if n.len() != ha {
                    return Err(ModelError::input(format!("noise has {} values, needs horizon x action_dim = {ha}", n.len())));
                }
                finite("noise", n)?;
            }
            if let Some(fq) = obs.ctrl_freq {
                if !(fq.is_finite() && fq >= 0.0) {
                    return Err(ModelError::input(format!("ctrl_freq {fq} must be a finite frequency in Hz (0: the model's default)")));
                }
            }
        }
        Ok(())
    }

    /// Checks the frames of an observation.
    fn check_frames(&self, p: &PlanSide, obs: &Observation) -> Result<()> {
        let n = self.md.config.n_images();
        if obs.images.len() != n {
            return Err(ModelError::input(format!("{} images given, the model's template takes {n}", obs.images.len())));
        }
        for (i, f) in obs.images.iter().enumerate() {
            p.pre.validate(i, f)?;
        }
        Ok(())
    }

    /// Runs vision + VLM + plan into the planner's slot, without publishing it.
    fn plan_into_back(&self, p: &mut PlanSide, obs: &Observation) -> Result<()> {
        let t_start = Instant::now();
        let c = &self.md.config;
        let m = &self.model;
        let per = p.pre.patches() * p.pre.row_len();
        let t0 = Instant::now();
        for (i, f) in obs.images.iter().enumerate() {
            p.pre.pixel_values(i, f, &mut p.pixel_values[i * per..(i + 1) * per])?;
        }
        match &mut p.run {
            // one submit; waited for only so that the stage times stay apart
            #[cfg(feature = "wgpu")]
            Planner::Wgpu { step, vision } => {
                vision.run(step.context(), &p.pixel_values)?;
                step.context().wait().map_err(|e| ModelError::Backend { what: format!("wgpu vision: {e}") })?;
            }
            Planner::Cpu { vision, embeds, .. } => m.vision.forward(&p.ctx, &c.vision, vision, &p.pixel_values, embeds)?,
        }
        let vision_ms = t0.elapsed().as_secs_f32() * 1e3;
        if let Some(h) = &self.hook {
            h("vision");
        }
        let mut rec = HookRec(&self.hook);
        // SAFETY: slot `back` belongs to the planner, whose lock the caller holds.
        let slot = unsafe { &mut *self.slots[p.back].get() };
        let (pt, waypoints): (_, &[f32]) = match &mut p.run {
            #[cfg(feature = "wgpu")]
            Planner::Wgpu { step, .. } => {
                // The recorder makes the GPU plan read the prefill states back: only with a hook.
                let r: Option<&mut dyn Recorder> = if self.hook.is_some() { Some(&mut rec) } else { None };
                let pt = step.plan_device_vision(m, &p.prompt, &p.grids, r)?;
                if let Some(mem) = slot.mem.as_mut() {
                    step.read_memory(mem)?;
                }
                (pt, &step.waypoints)
            }
            Planner::Cpu { plan: st, embeds, .. } => {
                st.ids.clear();
                st.ids.extend_from_slice(&p.prompt);
                let pt = plan::run(&m.text, &m.plan, c, &p.ctx, st, &p.grids, embeds, Some(&mut rec))?;
                if let (Some(am), Some(kv), Some(a), Some(mem)) = (&m.action, &m.plan.kv_proj, &c.ftact.action, slot.mem.as_mut()) {
                    am.plan_memory(&p.ctx, kv, a, &c.text, c.ftact.plan.spatial_tokens, &st.plan_kv, mem);
                }
                (pt, &st.waypoints)
            }
        };
        if let Some(i) = waypoints.iter().position(|x| !x.is_finite()) {
            return Err(ModelError::Numeric { what: format!("waypoint value {i} is {}", waypoints[i]) });
        }
        if let Some(mem) = &slot.mem {
            if mem.k.iter().chain(&mem.v).any(|x| !x.is_finite()) {
                return Err(ModelError::Numeric { what: "plan memory (projected plan KV) is not finite".into() });
            }
        }
        slot.waypoints.copy_from_slice(waypoints);
        slot.seq = p.next_seq;
        slot.instruction = self.instruction.load(Ordering::Acquire);
        slot.times = StageTimes { vision_ms, prefill_ms: pt.prefill_ms, latents_ms: pt.latents_ms, spatial_ms: pt.spatial_ms, action_ms: 0.0 };
        slot.plan_ms = t_start.elapsed().as_secs_f32() * 1e3;
        slot.done = Some(Instant::now());
        Ok(())
    }

    fn publish(&self, p: &mut PlanSide) {
        let prev = self.middle.swap(p.back | FRESH, Ordering::AcqRel);
        p.back = prev & 3;
        p.next_seq += 1;
    }

    /// Vision + VLM + plan on the observation's frames; publishes the plan for `act`.
    pub fn plan(&self, obs: &Observation) -> Result<()> {
        let mut g = lock(&self.planner, "another plan or step is running on this engine")?;
        let p = &mut *g;
        if !p.has_instruction {
            return Err(ModelError::NotReady { what: "no instruction has been set".into() });
        }
        self.check_frames(p, obs)?;
        self.plan_into_back(p, obs)?;
        self.publish(p);
        Ok(())
    }

    /// Samples an action chunk on the newest completed plan; writes that plan's waypoints
    /// (f32 [K, 6]) and the actions (f32 [H, A]) only on success.
    pub fn act(&self, obs: &Observation, waypoints: &mut [f32], actions: &mut [f32]) -> Result<ActInfo> {
        let mut g = lock(&self.actor, "another act or step is running on this engine")?;
        let a = &mut *g;
        self.check_act(obs, waypoints, actions)?;
        if self.middle.load(Ordering::Acquire) & FRESH != 0 {
            let prev = self.middle.swap(a.front, Ordering::AcqRel);
            a.front = prev & 3;
        }
        // SAFETY: slot `front` belongs to the actor, whose lock we hold.
        let slot = unsafe { &*self.slots[a.front].get() };
        self.act_on(a, slot, obs, waypoints, actions)
    }

    fn act_on(&self, a: &mut ActSide, slot: &Slot, obs: &Observation, waypoints: &mut [f32], actions: &mut [f32]) -> Result<ActInfo> {
        let t0 = Instant::now();
        if slot.seq == 0 {
            return Err(ModelError::NotReady { what: "no plan has completed yet".into() });
        }
        if slot.instruction != self.instruction.load(Ordering::Acquire) {
            return Err(ModelError::NotReady { what: "no plan has completed for the current instruction".into() });
        }
        let c = &self.md.config;
        let k = c.ftact.plan.spatial_tokens;
        let mut times = slot.times;
        if let (Some(am), Some(cfg), Some(run), Some(mem)) = (&self.model.action, &c.ftact.action, a.run.as_mut(), slot.mem.as_ref()) {
            let noise: &[f32] = match obs.noise {
                Some(n) => n,
                None => {
                    Xoshiro256::seeded(obs.seed).normals(&mut a.noise);
                    &a.noise
                }
            };
            let mask = obs.action_mask.unwrap_or(&a.ones);
            let freq = match obs.ctrl_freq {
                Some(f) if f > 0.0 => f,
                _ => cfg.ctrl_freq,
            };
            let out: &[f32] = match run {
                #[cfg(feature = "wgpu")]
                Actor::Wgpu { act, seq } => {
                    if *seq != slot.seq {
                        *seq = 0;
                        act.load_memory(mem)?;
                        *seq = slot.seq;
                    }
                    act.act(obs.state, mask, noise, freq)?;
                    &act.actions
                }
                Actor::Cpu(st) => {
                    am.act(&a.ctx, cfg, k, st, mem, obs.state, mask, noise, freq);
                    &st.actions
                }
            };
            if let Some(i) = out.iter().position(|x| !x.is_finite()) {
                return Err(ModelError::Numeric { what: format!("action value {i} is {}", out[i]) });
            }
            actions[..out.len()].copy_from_slice(out);
        }
        waypoints[..k * 6].copy_from_slice(&slot.waypoints);
        let act_ms = t0.elapsed().as_secs_f32() * 1e3;
        times.action_ms = act_ms;
        Ok(ActInfo {
            plan_seq: slot.seq,
            plan_age_ms: slot.done.map_or(0.0, |d| d.elapsed().as_secs_f32() * 1e3),
            plan_ms: slot.plan_ms,
            act_ms,
            stages: times,
        })
    }

    /// Plan, then act on that plan. Every argument is checked before anything runs; when the
    /// step fails the published plan is unchanged.
    pub fn step(&self, obs: &Observation, waypoints: &mut [f32], actions: &mut [f32]) -> Result<ActInfo> {
        let mut pg = lock(&self.planner, "a plan or step is running on this engine")?;
        let mut ag = lock(&self.actor, "an act or step is running on this engine")?;
        let (p, a) = (&mut *pg, &mut *ag);
        if !p.has_instruction {
            return Err(ModelError::NotReady { what: "no instruction has been set".into() });
        }
        self.check_frames(p, obs)?;
        self.check_act(obs, waypoints, actions)?;
        self.plan_into_back(p, obs)?;
        // SAFETY: slot `back` belongs to the planner, whose lock we hold; it is published only
        // after the act on it succeeded.
        let slot = unsafe { &*self.slots[p.back].get() };
        let info = self.act_on(a, slot, obs, waypoints, actions)?;
        self.publish(p);
        Ok(info)
    }
}
