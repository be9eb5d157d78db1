//! `ftact eval`: a model judged on the task the demo policy is trained for (issue 15). It draws
//! N tabletop scenes (offline/src/scene.rs) from seeds S, S+1, …, steps the engine on each
//! 640×480 frame with the scene's own instruction and the gripper's start as the state (as
//! `ftact demo` does), and compares with the scene's ground truth:
//!
//! - final-waypoint error: the distance of the last single-arm waypoint to where the task ends
//!   (the last ground-truth waypoint: the named block for pick and move, its new place for
//!   "next to", the pushing gripper's end for a push), in pixels of the frame and as a fraction
//!   of its width;
//! - success: that waypoint lies on the target block's footprint placed there
//!   (`Scene::on_target`: the block's square, its side and angle);
//! - action error: the mean absolute difference of the action chunk from the ground-truth
//!   chunk (`Scene::actions`), over its horizon × action_dim values.
//!
//! The training scenes of tools/train use seeds from 1,000,000 on; eval's default seeds 0.. are
//! never among them.

use std::path::PathBuf;

use ftact_model::image::{Frame, PixelFormat};
use ftact_offline::scene::{Kind, Scene};
use ftact_runtime::engine::{Backend, Engine, Observation, Options};

use crate::demo::{final_waypoint, last_waypoint, scene_frame, scene_state, SCENE_HEIGHT as HEIGHT, SCENE_WIDTH as WIDTH};
use crate::outln;
use crate::stdout::Fail;

pub struct EvalArgs {
    pub model: PathBuf,
    pub scenes: u64,
    pub seed: u64,
    pub threads: usize,
    pub backend: Backend,
    /// q8_0 models: f32 activations (`Options::exact_activations`)
    pub exact_activations: bool,
    pub json: bool,
}

/// Per-kind and overall counts.
#[derive(Default, Clone)]
struct Tally {
    n: usize,
    ok: usize,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

pub fn eval(e: EvalArgs) -> Result<(), Fail> {
    let opts = Options { plan_threads: e.threads, act_threads: e.threads, backend: e.backend, exact_activations: e.exact_activations, ..Options::default() };
    if !e.model.join(ftact_model::tokenizer::TOKENIZER_JSON).exists() {
        return Err(Fail::Run(format!("{}: no {}; eval gives the scenes' instructions as text", e.model.display(), ftact_model::tokenizer::TOKENIZER_JSON)));
    }
    let eng = Engine::open(&e.model, &opts)?;
    let c = eng.config().clone();
    if c.n_images() != 1 {
        return Err(Fail::Run(format!("{}: the template has {} image blocks; eval draws one frame per scene (1 expected)", e.model.display(), c.n_images())));
    }
    let (h, a) = c.ftact.action.as_ref().map_or((0, 0), |a| (a.horizon, a.action_dim));
    let mut wp = vec![0f32; c.ftact.plan.spatial_tokens * 6]; // f32 [K, 6]
    let mut act = vec![0f32; h * a]; // f32 [horizon, action_dim]
    let mut state = vec![0f32; a]; // f32 [action_dim]
    let kinds = Kind::ALL;
    let mut per_kind = vec![Tally::default(); kinds.len()];
    let (mut err_px, mut err_w, mut act_err, mut ms) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut ok = 0usize;
    let mut failed = Vec::new(); // (seed, kind, px, final waypoint, where the task ends) of each scene missed
    for i in 0..e.scenes {
        let s = e.seed.checked_add(i).ok_or_else(|| format!("--seed {} + {i} passes {}", e.seed, u64::MAX))?;
        let sc = Scene::generate(s);
        let task = sc.task(s).ok_or_else(|| format!("scene {s}: no block could be placed"))?;
        let truth = sc.waypoints(&task).ok_or_else(|| format!("scene {s}: the task has no path"))?;
        let img = scene_frame(&sc)?;
        eng.set_instruction(&task.instruction).map_err(|err| format!("scene {s}: instruction {:?}: {err}", task.instruction))?;
        scene_state(&sc, &mut state);
        let fr = [Frame { data: &img.data, width: img.width, height: img.height, stride: 0, format: PixelFormat::Rgb8 }];
        let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: s, ctrl_freq: None };
        let info = eng.step(&obs, &mut wp, &mut act)?;
        ms.push(f64::from(info.plan_ms + info.act_ms));
        let (d, hit) = final_waypoint(&sc, &task, &truth, &wp);
        err_px.push(d);
        err_w.push(d / WIDTH as f64);
        ok += usize::from(hit);
        if !hit {
            failed.push((s, task.kind, d, last_waypoint(&wp), truth[truth.len() - 1]));
        }
        let k = kinds.iter().position(|&k| k == task.kind).unwrap_or(0);
        per_kind[k].n += 1;
        per_kind[k].ok += usize::from(hit);
        if h > 0 {
            let gt = sc.actions(&task, h, a).ok_or_else(|| format!("scene {s}: the task has no action chunk"))?;
            act_err.push(act.iter().zip(&gt).map(|(x, y)| f64::from((x - y).abs())).sum::<f64>() / act.len().max(1) as f64);
        }
    }
    let n = e.scenes as usize;
    let mean = |v: &[f64]| if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 };
    let success = ok as f64 / n.max(1) as f64;
    let (mean_px, mean_act, mean_ms) = (mean(&err_px), mean(&act_err), mean(&ms));
    let (med_px, med_w) = (median(&mut err_px), median(&mut err_w));
    let wtype = eng.describe();
    if e.json {
        let kinds_j: serde_json::Map<String, serde_json::Value> = kinds
            .iter()
            .zip(&per_kind)
            .map(|(k, t)| (k.name().to_string(), serde_json::json!({"scenes": t.n, "success": if t.n > 0 { t.ok as f64 / t.n as f64 } else { f64::NAN }})))
            .collect();
        let j = serde_json::json!({
            "model": e.model.display().to_string(),
            "engine": wtype,
            "scenes": n,
            "seeds": [e.seed, e.seed + e.scenes.saturating_sub(1)],
            "frame": [WIDTH, HEIGHT],
            "success": success,
            "final_error_px": {"median": med_px, "mean": mean_px},
            "final_error_frac_width": {"median": med_w},
            "action_mae": if h > 0 { serde_json::json!(mean_act) } else { serde_json::Value::Null },
            "step_ms_mean": mean_ms,
            "kinds": kinds_j,
            "failed": failed.iter().map(|&(s, k, d, p, t)| serde_json::json!({"seed": s, "kind": k.name(), "error_px": d, "final_waypoint": p, "task_end": t})).collect::<Vec<_>>(),
        });
        return outln!("{j}");
    }
    outln!("{} on {n} scenes (seeds {}..={}, {WIDTH}x{HEIGHT}); {wtype}", e.model.display(), e.seed, e.seed + e.scenes.saturating_sub(1))?;
    outln!("success (final waypoint on the target): {:.1}% ({ok}/{n})", 100.0 * success)?;
    outln!("final-waypoint error: median {med_px:.1} px ({:.2}% of the width), mean {mean_px:.1} px", 100.0 * med_w)?;
    if h > 0 {
        outln!("action error: mean |a - ground truth| {mean_act:.4} over [{h} x {a}] per chunk")?;
    }
    for (k, t) in kinds.iter().zip(&per_kind) {
        if t.n > 0 {
            outln!("  {:<10} {:>5} scenes, success {:5.1}%", k.name(), t.n, 100.0 * t.ok as f64 / t.n as f64)?;
        }
    }
    outln!("step: mean {mean_ms:.1} ms")
}
