//! `ftact demo` (the README's main job) and `ftact run` (one real step on a user's model and
//! frame). Both go through the engine's step API, as a controller would. Everything they print
//! goes through `crate::stdout` (a closed stdout ends them quietly); frames are read (bounded,
//! src/png_io.rs) before the model is opened.

use std::path::{Path, PathBuf};

use ftact_model::image::{Frame, PixelFormat};
use ftact_model::tokenizer::TOKENIZER_JSON;
use ftact_runtime::engine::{Backend, Engine, Observation, Options};

use ftact_offline::scene::{Scene, Task};

use crate::outln;
use crate::png_io::{self, FrameLimit, Rgb};
use crate::stdout::Fail;

/// The frame limit of `opts` (the engine refuses larger frames; the PNG reader refuses them
/// before decoding).
fn limit(opts: &Options) -> FrameLimit {
    FrameLimit { width: opts.max_frame_width, height: opts.max_frame_height }
}

/// The built-in frame: the scene of `seed` (offline/src/scene.rs) at 640×480, so the demo
/// exercises the resize like a camera frame.
pub fn scene_frame(sc: &Scene) -> Result<Rgb, Fail> {
    let (width, height) = (SCENE_WIDTH, SCENE_HEIGHT);
    let data = sc.render(width, height).ok_or_else(|| format!("scene {}: a {width}x{height} frame", sc.seed))?;
    Ok(Rgb { width, height, data })
}

/// The size the built-in scenes are drawn at (the demo's and `ftact eval`'s frames).
pub const SCENE_WIDTH: usize = 640;
pub const SCENE_HEIGHT: usize = 480;

/// The robot state on a scene, as the demo policy was trained with it: the gripper's start
/// (frame x, y), height 0, gripper open; further channels 0. `state`: f32 [action_dim].
pub fn scene_state(sc: &Scene, state: &mut [f32]) {
    let g = sc.project(sc.gripper);
    state.fill(0.0);
    for (s, v) in state.iter_mut().zip([g[0], g[1], 0.0, 1.0]) {
        *s = v;
    }
}

/// The last single-arm waypoint (x, y) of `wp`: f32 [K, 6].
pub fn last_waypoint(wp: &[f32]) -> [f32; 2] {
    let last = &wp[wp.len() - 6..];
    [last[0], last[1]]
}

/// The last single-arm waypoint of `wp` (f32 [K, 6]) against where `task` ends (the last of
/// `truth`): its distance in pixels of the scene frame, and whether it is on the target
/// (`Scene::on_target`).
pub fn final_waypoint(sc: &Scene, task: &Task, truth: &[[f32; 2]], wp: &[f32]) -> (f64, bool) {
    let last = last_waypoint(wp);
    let end = truth[truth.len() - 1];
    let (dx, dy) = (f64::from(last[0] - end[0]) * SCENE_WIDTH as f64, f64::from(last[1] - end[1]) * SCENE_HEIGHT as f64);
    ((dx * dx + dy * dy).sqrt(), sc.on_target(task, last).unwrap_or(false))
}

/// The scene's own task's instruction, or, when the model's tokenizer makes it longer than
/// `prompt.max_instruction_tokens` (a truncated test vocabulary does), the first of the scene's
/// next 64 task draws that fits; the first one if none does (the engine then says why).
fn fitting_task(eng: &Engine, sc: &Scene, own: &Task) -> String {
    let fits = |t: &str| eng.set_instruction(t).is_ok();
    if fits(&own.instruction) {
        return own.instruction.clone();
    }
    (1..=64u64).filter_map(|i| sc.task(sc.seed.wrapping_add(i))).map(|t| t.instruction).find(|t| fits(t)).unwrap_or_else(|| own.instruction.clone())
}

/// A seed for a new scene when none is given: the clock's nanoseconds (printed, so that
/// `--scene N` draws the same one again).
fn new_scene_seed() -> u64 {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
    t.as_secs().wrapping_mul(1_000_000_007) ^ u64::from(t.subsec_nanos())
}

fn cache_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("FTACT_CACHE") {
        return PathBuf::from(d);
    }
    if let Some(d) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(d).join("ftact");
    }
    match std::env::var_os("HOME") {
        Some(h) => PathBuf::from(h).join(".cache/ftact"),
        None => std::env::temp_dir().join("ftact-cache"),
    }
}

fn frames<'a>(imgs: &'a [Rgb]) -> Vec<Frame<'a>> {
    imgs.iter().map(|i| Frame { data: &i.data, width: i.width, height: i.height, stride: 0, format: PixelFormat::Rgb8 }).collect()
}

fn summary(actions: &[f32], h: usize, a: usize) -> String {
    let mut s = format!("action chunk [{h} x {a}]:\n");
    let (mn, mx) = actions.iter().fold((f32::MAX, f32::MIN), |(l, u), &v| (l.min(v), u.max(v)));
    let mean = actions.iter().sum::<f32>() / actions.len().max(1) as f32;
    s += &format!("  min {mn:.4}  max {mx:.4}  mean {mean:.4}\n");
    for r in [0, h / 2, h - 1] {
        let row: Vec<String> = actions[r * a..(r + 1) * a].iter().take(8).map(|v| format!("{v:7.3}")).collect();
        s += &format!("  row {r:3}: {}{}\n", row.join(" "), if a > 8 { " ..." } else { "" });
    }
    s
}

/// The demo's instruction for a frame of the user's (`--image`) when none is given and the model
/// has a tokenizer.json; on the built-in scene the default is the scene's own task.
pub const DEFAULT_INSTRUCTION: &str = "pick up the red block";

/// An instruction as given on the command line.
pub enum Instruction {
    /// `--instruction TEXT`, tokenized by the model directory's tokenizer.json
    Text(String),
    /// `--instruction-ids IDS`
    Ids(Vec<i64>),
}

/// Refuses text for a model directory without tokenizer.json, before the model is opened.
fn check_tokenizer(dir: &Path, note: &str) -> Result<(), Fail> {
    match std::fs::symlink_metadata(dir.join(TOKENIZER_JSON)) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(Fail::Run(format!(
            "--instruction: {} has no {TOKENIZER_JSON}, so the text cannot be turned into token ids; give --instruction-ids, or add the checkpoint's {TOKENIZER_JSON} (and tokenizer_config.json) to the model directory{note}",
            dir.display()
        ))),
        _ => Ok(()),
    }
}

/// Sets `instr` on the engine (text through the engine's tokenizer, with its rules); returns
/// the ids it became.
fn set_instruction(eng: &Engine, instr: &Instruction) -> Result<Vec<i64>, Fail> {
    match instr {
        Instruction::Text(t) => {
            eng.set_instruction(t)?;
            Ok(eng.instruction_ids()?)
        }
        Instruction::Ids(ids) => {
            eng.set_instruction_ids(ids)?;
            Ok(ids.clone())
        }
    }
}

/// `instruction: "..."` (for text) and `instruction ids: [...]`.
fn print_instruction(instr: &Instruction, ids: &[i64]) -> Result<(), Fail> {
    if let Instruction::Text(t) = instr {
        outln!("instruction: {t:?}")?;
    }
    outln!("instruction ids: {ids:?}")
}

/// What `ftact demo` runs: the model, the frame, the instruction (None: the default text with a
/// tokenizer, illustrative ids without), how often and where.
pub struct DemoArgs {
    pub preset: String,
    pub model: Option<PathBuf>,
    pub image: Option<PathBuf>,
    /// the built-in scene's seed (None: a new scene); unused with `image`
    pub scene: Option<u64>,
    pub instruction: Option<Instruction>,
    pub steps: usize,
    pub threads: usize,
    pub backend: Backend,
    /// q8_0 models: f32 activations (`Options::exact_activations`)
    pub exact_activations: bool,
    pub out: PathBuf,
}

pub fn demo(d: DemoArgs) -> Result<(), Fail> {
    let DemoArgs { preset, model, image, scene, instruction, steps, threads, backend, exact_activations, out } = d;
    let (preset, out) = (preset.as_str(), out.as_path());
    let opts = Options { plan_threads: threads, act_threads: threads, backend, exact_activations, ..Options::default() };
    let (img, sc) = match image {
        Some(p) => (png_io::read_rgb(&p, limit(&opts))?, None),
        None => {
            let sc = Scene::generate(scene.unwrap_or_else(new_scene_seed));
            (scene_frame(&sc)?, Some(sc))
        }
    };
    // the scene's own task: the default instruction, and the ground truth of an instruction text
    let own = match &sc {
        Some(sc) => Some(sc.task(sc.seed).ok_or_else(|| format!("scene {}: no block could be placed", sc.seed))?),
        None => None,
    };
    // a cache synthesized by an older ftact has no tokenizer.json
    let stale = if model.is_none() { " (a cache from an older ftact: remove it and the demo synthesizes it again, with the tokenizer)" } else { "" };
    let random = model.is_none() && preset != "demo";
    let dir = match model {
        Some(d) => d,
        None if preset == "demo" => {
            let base = cache_dir();
            let d = base.join(crate::presets::DEMO.dir_name());
            if !d.join("ftact.json").exists() {
                outln!("writing the trained demo policy (q8_0, presets/demo) into {} — once", d.display())?;
                std::fs::create_dir_all(&base).map_err(|e| format!("{}: {e}", base.display()))?;
                crate::presets::DEMO.write(&d)?;
            }
            crate::check_input_dir("the demo cache", &d)?;
            d
        }
        None => {
            let d = cache_dir().join(format!("{preset}-bf16"));
            if !d.join("ftact.json").exists() {
                outln!("synthesizing the `{preset}` model (random bf16 weights) into {} — once", d.display())?;
                crate::synth(preset, &d, 0, ftact_quant::WType::BF16)?;
            }
            // the cache is a model directory like any other: regular files only
            crate::check_input_dir("the demo cache", &d)?;
            d
        }
    };
    if let Some(Instruction::Text(_)) = &instruction {
        check_tokenizer(&dir, stale)?;
    }
    let t0 = std::time::Instant::now();
    let eng = Engine::open(&dir, &opts)?;
    let c = eng.config().clone();
    outln!("opened {} in {:.0} ms ({:.1} MB scratch; {})", dir.display(), t0.elapsed().as_secs_f64() * 1e3, eng.scratch_bytes() as f64 / 1e6, eng.describe())?;
    let imgs: Vec<Rgb> = (0..c.n_images()).map(|_| Rgb { width: img.width, height: img.height, data: img.data.clone() }).collect();
    let fr = frames(&imgs);
    let instruction = match instruction {
        Some(i) => i,
        None if eng.tokenizer().is_some() => Instruction::Text(match (&sc, &own) {
            (Some(sc), Some(t)) => fitting_task(&eng, sc, t),
            _ => DEFAULT_INSTRUCTION.into(),
        }),
        None => {
            // illustrative ids: ordinary text ids, below the vocabulary and outside the vision ids
            let t = &c.tokens;
            let ids = (20..c.text.vocab as i64)
                .filter(|&i| ![t.image, t.video, t.vision_start, t.vision_end].contains(&i))
                .step_by(7)
                .take(5.min(c.ftact.max_instruction_tokens))
                .collect();
            outln!("{} has no {TOKENIZER_JSON}: illustrative instruction ids instead of text{stale}", dir.display())?;
            Instruction::Ids(ids)
        }
    };
    let ids = set_instruction(&eng, &instruction)?;
    if let Some(sc) = &sc {
        let names: Vec<&str> = (0..sc.blocks.len()).map(|b| sc.color_name(b)).collect();
        outln!("scene {} (`--scene {}` draws it again): {} blocks ({})", sc.seed, sc.seed, names.len(), names.join(", "))?;
    }
    print_instruction(&instruction, &ids)?;
    // the task the instruction names on the built-in scene, if it names one of its blocks
    let task: Option<Task> = match (&sc, &instruction) {
        (Some(sc), Instruction::Text(t)) => sc.parse(t),
        (Some(_), Instruction::Ids(_)) => None,
        (None, _) => None,
    };
    if sc.is_some() && task.is_none() {
        outln!("the instruction names no block of this scene: no ground truth to compare with")?;
    }
    let (h, a) = c.ftact.action.as_ref().map_or((0, 0), |a| (a.horizon, a.action_dim));
    // the robot state: on the scene, the gripper's start as the demo policy was trained with it
    // (frame x, y, height 0, gripper open; the rest 0); on a frame of the user's, zeros
    let mut state = vec![0f32; a];
    if let Some(sc) = &sc {
        scene_state(sc, &mut state);
    }
    let mut wp = vec![0f32; c.ftact.plan.spatial_tokens * 6];
    let mut act = vec![0f32; h * a];
    outln!("frame {}x{} -> {}x{}; {} step(s)", img.width, img.height, c.ftact.image_width, c.ftact.image_height, steps)?;
    outln!("{:>4} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}", "step", "vision", "prefill", "latents", "spatial", "action", "total ms")?;
    for s in 0..steps.max(1) {
        let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: s as u64, ctrl_freq: None };
        let info = eng.step(&obs, &mut wp, &mut act)?;
        let t = info.stages;
        outln!(
            "{:>4} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            s + 1,
            t.vision_ms,
            t.prefill_ms,
            t.latents_ms,
            t.spatial_ms,
            t.action_ms,
            info.plan_ms + info.act_ms
        )?;
    }
    outln!("waypoints (x, y single arm | x, y left | x, y right; normalised, origin top-left):")?;
    for w in wp.chunks_exact(6) {
        outln!("  {:7.4} {:7.4} | {:7.4} {:7.4} | {:7.4} {:7.4}", w[0], w[1], w[2], w[3], w[4], w[5])?;
    }
    if h > 0 {
        crate::stdout::print(&summary(&act, h, a))?;
    }
    let mut overlay = img;
    if let (Some(sc), Some(task)) = (&sc, &task) {
        if let Some(truth) = sc.waypoints(task) {
            let pts: Vec<String> = truth.iter().map(|p| format!("({:.3}, {:.3})", p[0], p[1])).collect();
            outln!("ground truth for {:?} on the {} block: {}", task.kind, sc.color_name(task.target), pts.join(" "))?;
            // the mean distance of the single-arm waypoints to it, in frame units
            let err = wp.chunks_exact(6).zip(&truth).map(|(w, t)| ((w[0] - t[0]).powi(2) + (w[1] - t[1]).powi(2)).sqrt()).sum::<f32>() / truth.len() as f32;
            let note = if random { "; this preset's weights are random, so they land anywhere" } else { "" };
            outln!("waypoint error: mean {err:.3} of the frame (0 is on the path{note})")?;
            let (px, hit) = final_waypoint(sc, task, &truth, &wp);
            outln!("final waypoint: {px:.1} px from where the task ends, {} the target", if hit { "on" } else { "off" })?;
            let b = &sc.blocks[task.target];
            png_io::draw_target(&mut overlay, sc.project([b.u, b.v]), b.size * 0.75, &truth);
        }
    }
    png_io::draw_waypoints(&mut overlay, &wp);
    png_io::write_rgb(out, &overlay)?;
    let drawn = if task.is_some() { "waypoints, the target and its ground-truth path (white)" } else { "waypoints" };
    outln!("wrote {} ({drawn} drawn on the frame)", out.display())
}

pub struct RunArgs {
    pub model: PathBuf,
    pub images: Vec<PathBuf>,
    pub instruction: Instruction,
    /// the robot state, action_dim values (None: zeros)
    pub state: Option<Vec<f32>>,
    pub seed: u64,
    pub overlay: Option<PathBuf>,
    pub json: bool,
    pub threads: usize,
    pub backend: Backend,
    /// q8_0 models: f32 activations (`Options::exact_activations`)
    pub exact_activations: bool,
}

pub fn run(r: RunArgs) -> Result<(), Fail> {
    let opts = Options { plan_threads: r.threads, act_threads: r.threads, backend: r.backend, exact_activations: r.exact_activations, ..Options::default() };
    let imgs: Vec<Rgb> = r.images.iter().map(|p| png_io::read_rgb(p, limit(&opts))).collect::<Result<_, _>>()?;
    if let Instruction::Text(_) = &r.instruction {
        check_tokenizer(&r.model, "")?;
    }
    let eng = Engine::open(&r.model, &opts)?;
    let c = eng.config().clone();
    let fr = frames(&imgs);
    let ids = set_instruction(&eng, &r.instruction)?;
    let (h, a) = c.ftact.action.as_ref().map_or((0, 0), |a| (a.horizon, a.action_dim));
    let mut wp = vec![0f32; c.ftact.plan.spatial_tokens * 6];
    let mut act = vec![0f32; h * a];
    let state = r.state.clone().unwrap_or_else(|| vec![0.0; a]);
    let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: r.seed, ctrl_freq: None };
    let info = eng.step(&obs, &mut wp, &mut act)?;
    // the overlay first: a reader that closes stdout early still gets it
    if let (Some(p), Some(first)) = (&r.overlay, imgs.first()) {
        let mut o = Rgb { width: first.width, height: first.height, data: first.data.clone() };
        png_io::draw_waypoints(&mut o, &wp);
        png_io::write_rgb(p, &o)?;
    }
    if r.json {
        let rows = |v: &[f32], w: usize| -> Vec<Vec<f32>> { v.chunks_exact(w.max(1)).map(|c| c.to_vec()).collect() };
        let t = info.stages;
        let text = match &r.instruction {
            Instruction::Text(t) => Some(t.as_str()),
            Instruction::Ids(_) => None,
        };
        let j = serde_json::json!({
            "instruction": text,
            "instruction_ids": ids,
            "waypoints": rows(&wp, 6),
            "actions": rows(&act, a),
            "plan_seq": info.plan_seq,
            "ms": {"vision": t.vision_ms, "prefill": t.prefill_ms, "latents": t.latents_ms, "spatial": t.spatial_ms,
                   "action": t.action_ms, "plan": info.plan_ms, "act": info.act_ms},
        });
        outln!("{j}")?;
    } else {
        if let Instruction::Text(_) = &r.instruction {
            print_instruction(&r.instruction, &ids)?;
        }
        outln!("waypoints:")?;
        for w in wp.chunks_exact(6) {
            outln!("  {:7.4} {:7.4} | {:7.4} {:7.4} | {:7.4} {:7.4}", w[0], w[1], w[2], w[3], w[4], w[5])?;
        }
        if h > 0 {
            crate::stdout::print(&summary(&act, h, a))?;
        }
        outln!("plan {:.1} ms, act {:.1} ms", info.plan_ms, info.act_ms)?;
    }
    Ok(())
}
