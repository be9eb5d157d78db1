//! The step API: open a model directory, set the instruction, `plan` (frames → vision → VLM →
//! waypoints and plan memory), `act` (the sampler over the newest completed plan) and `step`
//! (plan, then act on it). Semantics are DESIGN §4's, which the C ABI exposes unchanged.
//!
//! Dual rate: one `plan` and one `act` may run at the same time (a planner thread and a control
//! thread). Plans are handed to `act` through a wait-free triple buffer (handoff.rs): neither
//! side ever waits for the other, `act` never sees a half-written plan, and each side's scratch
//! sits behind a `try_lock` that reports overlap as `Busy`.
//!
//! The planner's graph (vision, prefill, latents, spatial: ftact_model::plan) and the actor's
//! (the sampler over the action model: ftact_model::action) each run on their own executor
//! (exec/: the CPU one or the wgpu one, chosen by [`Options::backend`]); the engine only writes
//! inputs, runs stages and reads results, the same way on either. Everything a step touches is
//! allocated by [`Engine::open`].

use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, TryLockError};
use std::time::Instant;

use ftact_model::action::{ActGraph, PlanMemory};
use ftact_model::config::Activations;
use ftact_model::graph::{BufId, Graph};
use ftact_model::image::{Frame, Preprocessor};
use ftact_model::plan::{PlanGraph, Stages};
use ftact_model::prompt::{self, Grid};
use ftact_model::rng::Xoshiro256;
use ftact_model::tokenizer::{Scratch, Tokenizer};
use ftact_model::{Config, Model, ModelDir, ModelError, Result};

use crate::exec::cpu::{CpuExec, Ctx};
use crate::exec::Executor;
use crate::handoff::{Reader, TripleBuffer, Writer};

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
    /// q8_0 models: f32 activations in every matmul, whatever `quant.activations` says
    /// (`FTACT_FLAG_EXACT_ACTIVATIONS`, `--exact-activations`); other models ignore it
    pub exact_activations: bool,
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
        Options {
            plan_threads: 0,
            act_threads: 0,
            max_frame_width: 1920,
            max_frame_height: 1080,
            mlock: false,
            exact_activations: false,
            backend: Backend::Cpu,
            max_memory_bytes: 0,
        }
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
    /// What the q8_0 matmuls of a model of `c` compute with under these options:
    /// `quant.activations` (int8 by default for q8_0), f32 with `exact_activations`.
    pub fn activations(&self, c: &Config) -> Activations {
        if self.exact_activations {
            Activations::F32
        } else {
            c.activations()
        }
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

/// A graph compiled for the chosen backend.
pub type Exec = Box<dyn Executor>;

/// Compiles `g` on `backend`: the CPU executor with `threads` workers and its q8_0 matmuls on
/// `act`, or the wgpu one on a device context of its own (whose kernels keep every activation
/// in f32: `act` is a CPU arithmetic, README "Decisions").
pub fn compile<'a>(g: Graph<'a>, backend: Backend, threads: usize, act: Activations) -> Result<Box<dyn Executor + 'a>> {
    match backend {
        Backend::Cpu => Ok(Box::new(CpuExec::with_ctx(g, Ctx::new(threads).with_activations(act))?)),
        #[cfg(feature = "wgpu")]
        Backend::Wgpu => Ok(Box::new(crate::exec::wgpu::WgpuExec::new(g)?)),
        #[cfg(not(feature = "wgpu"))]
        Backend::Wgpu => Err(no_wgpu()),
    }
}

struct PlanSide {
    exec: Exec,
    graph: PlanGraph,
    reads: Vec<BufId>, // what the spatial stage reads back: the waypoints and the plan memory
    pre: Preprocessor,
    grids: Vec<Grid>, // the model resolution, once per image block
    prompt: Vec<i64>, // i64 [L] built by set_instruction_ids
    has_instruction: bool,
    instruction_ids: Vec<i64>, // i64 [max_instruction_tokens] what the last successful set_instruction tokenized
    pending_ids: Vec<i64>,     // i64 [max_instruction_tokens] what set_instruction is tokenizing
    text: Option<Scratch>,     // the tokenizer's buffers, with a tokenizer.json
    writer: Writer,
    next_seq: u64,
}

/// The actor's executor and graph (absent without an action model).
struct Actor {
    exec: Exec,
    graph: ActGraph,
    mem_seq: u64, // the plan whose memory the executor holds (0: none)
}

struct ActSide {
    run: Option<Actor>,
    noise: Vec<f32>,   // f32 [H, A] drawn from the seed
    ones: Vec<f32>,    // f32 [A]
    actions: Vec<f32>, // f32 [H, A] the act's result before it is checked and handed out
    reader: Reader,
}

type Hook = Box<dyn Fn(&'static str) + Send + Sync>;

/// An open model with everything a step needs.
pub struct Engine {
    // Field order is drop order: the executors' graphs and `model` borrow `md` and go first.
    planner: Mutex<PlanSide>,
    actor: Mutex<ActSide>,
    model: Model<'static>,
    plans: TripleBuffer<Slot>,
    /// bumped by every set_instruction_ids; a plan is current only for the generation it used
    instruction: AtomicU64,
    hook: Option<Hook>,
    scratch: usize,
    backend: Backend,
    md: Box<ModelDir>,
}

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

fn ms(t: Instant) -> f32 {
    t.elapsed().as_secs_f32() * 1e3
}

impl Engine {
    pub fn open(dir: &Path, opts: &Options) -> Result<Engine> {
        opts.check()?;
        if opts.backend == Backend::Wgpu && !HAS_WGPU {
            return Err(no_wgpu());
        }
        // Nothing sized by the configuration is allocated (or even mapped) before this check.
        let (config, tokenizer) = ModelDir::read_config(dir)?;
        let (pt, at) = ftact_model::budget::resolve_threads(opts.plan_threads, opts.act_threads);
        let text_bytes = match &tokenizer {
            Some(t) => instruction_text_capacity(t, &config)?,
            None => 0,
        };
        ftact_model::budget::engine_scratch(&config, pt, at, opts.max_frame_width, opts.max_frame_height, text_bytes)?.check(opts.memory_limit())?;
        let md = Box::new(ModelDir::with_config(dir, config, tokenizer)?);
        if opts.mlock {
            md.store.mlock()?;
        }
        let model: Model<'_> = md.model()?;
        // SAFETY: the views borrow the maps inside `*md`, which is boxed (never moves), lives in
        // the same Engine and is dropped after `model` and the executors' graphs (field order);
        // no view escapes `self`.
        let model: Model<'static> = unsafe { std::mem::transmute::<Model<'_>, Model<'static>>(model) };
        let c: &Config = &md.config;
        let f = &c.ftact;
        let (k, vc) = (f.plan.spatial_tokens, &c.vision);
        let n_img = c.n_images();
        let grids = vec![Grid { t: 1, h: f.image_height / vc.patch, w: f.image_width / vc.patch }; n_img];
        let pre = Preprocessor::new(opts.max_frame_width, opts.max_frame_height, f.image_height, f.image_width, vc.patch, vc.merge, vc.temporal_patch);
        let (mut pg_graph, graph) = PlanGraph::build(&model, &grids, c.max_prompt_len(), Stages::ENGINE)?;
        pg_graph.label_weights(|b| md.store.name_of(b));
        let act = opts.activations(c);
        let mut plan_exec = compile(pg_graph, opts.backend, opts.plan_threads, act)?;
        // The template's tokens before the first image block, prefilled once into the cache
        // rows every prefill then attends to (plan.rs; DESIGN §1.2).
        if let Some(pf) = &graph.prefix {
            graph.prefix_inputs(&model, plan_exec.as_mut());
            plan_exec.run(pf.stage, &graph.params, &[])?;
        }
        let mut reads = vec![graph.waypoints];
        reads.extend(graph.mem_k.iter().chain(&graph.mem_v));
        let (run, noise, ones, mems) = match (&f.action, &model.action) {
            (Some(a), Some(am)) => {
                let (mut ag, agraph) = am.build(a, k)?;
                ag.label_weights(|b| md.store.name_of(b));
                let mut exec = compile(ag, opts.backend, opts.act_threads.max(1), act)?;
                exec.run(agraph.tables, &[], &[])?;
                let mems = [PlanMemory::new(a, k), PlanMemory::new(a, k), PlanMemory::new(a, k)];
                (Some(Actor { exec, graph: agraph, mem_seq: 0 }), vec![0f32; a.horizon * a.action_dim], vec![1f32; a.action_dim], Some(mems))
            }
            _ => (None, Vec::new(), Vec::new(), None),
        };
        let [m0, m1, m2] = mems.map(|m| m.map(Some)).unwrap_or([None, None, None]);
        let mk =
            |mem: Option<PlanMemory>| Slot { seq: 0, instruction: 0, waypoints: vec![0.0; k * 6], mem, done: None, plan_ms: 0.0, times: StageTimes::default() };
        let slot_bytes = [&m0, &m1, &m2].iter().map(|m| m.as_ref().map_or(0, |m| m.bytes()) + 4 * k * 6).sum::<usize>();
        let (plans, writer, reader) = TripleBuffer::new([mk(m0), mk(m1), mk(m2)]);
        // Host scratch only (the wgpu backend's device buffers are not counted).
        let scratch = pre.bytes() + plan_exec.host_bytes() + run.as_ref().map_or(0, |r| r.exec.host_bytes()) + 8 * noise.len() + slot_bytes;
        let mut prompt = Vec::with_capacity(c.max_prompt_len());
        prompt.clear();
        // sized for the capacity the budget above counted
        let text = md.tokenizer.as_ref().map(|_| Scratch::new(text_bytes));
        let scratch = scratch + text.as_ref().map_or(0, |s| Scratch::bytes_for(s.max_bytes()).unwrap_or(0)) + 16 * f.max_instruction_tokens;
        let actions = vec![0f32; noise.len()];
        Ok(Engine {
            planner: Mutex::new(PlanSide {
                exec: plan_exec,
                graph,
                reads,
                pre,
                grids,
                prompt,
                has_instruction: false,
                instruction_ids: Vec::with_capacity(f.max_instruction_tokens),
                pending_ids: Vec::with_capacity(f.max_instruction_tokens),
                text,
                writer,
                next_seq: 1,
            }),
            actor: Mutex::new(ActSide { run, noise, ones, actions, reader }),
            model,
            plans,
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

    /// What runs the step: the kernel variants, or the GPU adapter.
    pub fn describe(&self) -> String {
        self.planner.try_lock().map(|p| p.exec.describe()).unwrap_or_default()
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

    fn hook(&self, stage: &'static str) {
        if let Some(h) = &self.hook {
            h(stage);
        }
    }

    /// Runs vision + VLM + plan into the planner's slot, without publishing it.
    fn plan_into_back(&self, p: &mut PlanSide, obs: &Observation) -> Result<()> {
        let t_start = Instant::now();
        let PlanSide { exec, graph, reads, pre, grids, prompt, writer, next_seq, .. } = p;
        let vision = graph.vision.as_ref().ok_or_else(|| ModelError::Unsupported { what: "the planner was built without its vision stage".into() })?;
        let t0 = Instant::now();
        let per = pre.patches() * pre.row_len();
        let pix = exec.f32_mut(vision.pixel_values);
        for (i, f) in obs.images.iter().enumerate() {
            pre.pixel_values(i, f, &mut pix[i * per..(i + 1) * per])?;
        }
        exec.run(vision.stage, &graph.params, &[])?;
        let vision_ms = ms(t0);
        self.hook("vision");
        let t0 = Instant::now();
        graph.inputs(&self.model, prompt, grids, exec.as_mut())?;
        exec.run(graph.prefill, &graph.params, &[])?;
        let prefill_ms = ms(t0);
        self.hook("prefill");
        let t0 = Instant::now();
        exec.run(graph.latents_stage, &graph.params, &[])?;
        let latents_ms = ms(t0);
        self.hook("latents");
        let t0 = Instant::now();
        exec.run(graph.spatial_stage, &graph.params, reads)?;
        let spatial_ms = ms(t0);
        self.hook("spatial");
        let slot = self.plans.back(writer);
        let k6 = slot.waypoints.len();
        let waypoints = &exec.f32(graph.waypoints)[..k6];
        if let Some(i) = waypoints.iter().position(|x| !x.is_finite()) {
            return Err(ModelError::Numeric { what: format!("waypoint value {i} is {}", waypoints[i]) });
        }
        if let Some(mem) = slot.mem.as_mut() {
            graph.read_memory(exec.as_ref(), mem);
            if mem.k.iter().chain(&mem.v).any(|x| !x.is_finite()) {
                return Err(ModelError::Numeric { what: "plan memory (projected plan KV) is not finite".into() });
            }
        }
        slot.waypoints.copy_from_slice(waypoints);
        slot.seq = *next_seq;
        slot.instruction = self.instruction.load(Ordering::Acquire);
        slot.times = StageTimes { vision_ms, prefill_ms, latents_ms, spatial_ms, action_ms: 0.0 };
        slot.plan_ms = ms(t_start);
        slot.done = Some(Instant::now());
        Ok(())
    }

    fn publish(&self, p: &mut PlanSide) {
        self.plans.publish(&mut p.writer);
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
        let slot = self.plans.front(&mut a.reader);
        Self::act_on(&self.md.config, &self.instruction, a.run.as_mut(), &mut a.noise, &a.ones, &mut a.actions, slot, obs, waypoints, actions)
    }

    #[allow(clippy::too_many_arguments)]
    fn act_on(
        c: &Config,
        instruction: &AtomicU64,
        run: Option<&mut Actor>,
        noise_buf: &mut [f32],
        ones: &[f32],
        out: &mut [f32],
        slot: &Slot,
        obs: &Observation,
        waypoints: &mut [f32],
        actions: &mut [f32],
    ) -> Result<ActInfo> {
        let t0 = Instant::now();
        if slot.seq == 0 {
            return Err(ModelError::NotReady { what: "no plan has completed yet".into() });
        }
        if slot.instruction != instruction.load(Ordering::Acquire) {
            return Err(ModelError::NotReady { what: "no plan has completed for the current instruction".into() });
        }
        let k = c.ftact.plan.spatial_tokens;
        let mut times = slot.times;
        if let (Some(cfg), Some(r), Some(mem)) = (&c.ftact.action, run, slot.mem.as_ref()) {
            let noise: &[f32] = match obs.noise {
                Some(n) => n,
                None => {
                    Xoshiro256::seeded(obs.seed).normals(noise_buf);
                    noise_buf
                }
            };
            let mask = obs.action_mask.unwrap_or(ones);
            let freq = match obs.ctrl_freq {
                Some(f) if f > 0.0 => f,
                _ => cfg.ctrl_freq,
            };
            if r.mem_seq != slot.seq {
                r.mem_seq = 0;
                r.graph.load_memory(r.exec.as_mut(), mem);
                r.mem_seq = slot.seq;
            }
            r.graph.inputs(r.exec.as_mut(), obs.state, mask, noise, freq);
            let reads = [r.graph.traj];
            r.exec.run(r.graph.stage, &[], &reads)?;
            r.graph.actions(r.exec.as_ref(), mask, out);
            if let Some(i) = out.iter().position(|x| !x.is_finite()) {
                return Err(ModelError::Numeric { what: format!("action value {i} is {}", out[i]) });
            }
            actions[..out.len()].copy_from_slice(out);
        }
        waypoints[..k * 6].copy_from_slice(&slot.waypoints);
        let act_ms = ms(t0);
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
        // The planner's slot is published only after the act on it succeeded; a failed step
        // leaves it to be planned again under the same sequence number, so the actor reloads
        // its memory rather than trusting the number.
        if let Some(r) = a.run.as_mut() {
            r.mem_seq = 0;
        }
        let slot = self.plans.back(&mut p.writer);
        let info = Self::act_on(&self.md.config, &self.instruction, a.run.as_mut(), &mut a.noise, &a.ones, &mut a.actions, slot, obs, waypoints, actions)?;
        self.publish(p);
        Ok(info)
    }
}
