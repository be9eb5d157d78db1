//! One step with every named intermediate (DESIGN §3), on either executor: the planner's and
//! the actor's graphs are built for the given grids and prompt, their stages run in order, and
//! after each stage the buffers its taps name are read (ftact_model::graph::Tap). The same code
//! path serves the CPU and the wgpu backend; `ftact trace` (src/trace.rs) checks the inputs
//! file and writes what this returns.

use ftact_model::action::PlanMemory;
use ftact_model::config::Activations;
use ftact_model::graph::{BufId, Graph, HostIo, StageId, Tap};
use ftact_model::plan::{PlanGraph, Stages};
use ftact_model::prompt::Grid;
use ftact_model::{Model, ModelError, Result};

use crate::engine::{compile, Backend};
use crate::exec::Executor;

/// Where the image tokens come from.
pub enum Images {
    /// pixel_values f32 [patches, 3·T·p·p] (processor order): the vision tower runs
    Pixels(Vec<f32>),
    /// vision_embeds f32 [n_img_tokens, d]: the vision tower is skipped
    Tokens(Vec<f32>),
}

/// The act's inputs: state and mask f32 [A], noise f32 [H, A].
pub struct ActInputs {
    pub state: Vec<f32>,
    pub mask: Vec<f32>,
    pub noise: Vec<f32>,
}

/// What a trace produced.
pub struct Traced {
    /// (name, shape, values) of every tap, in the order the stages ran
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    /// i64 [3, L] the prompt's M-RoPE positions
    pub positions: Vec<i64>,
    /// f64 [S] the sampler's timesteps (with an action model)
    pub timesteps: Vec<f64>,
    /// f32 [H, A] the final sample × mask (with an action model)
    pub actions: Option<Vec<f32>>,
    /// the executor's description (kernels, or the adapter)
    pub describe: String,
}

impl Traced {
    /// The traced tensor `name`.
    pub fn get(&self, name: &str) -> Option<&(String, Vec<usize>, Vec<f32>)> {
        self.tensors.iter().find(|t| t.0 == name)
    }
}

/// The taps of every stage, kept before the executor takes the graph.
fn taps(g: &Graph) -> Vec<Vec<Tap>> {
    g.stages.iter().map(|s| s.taps.clone()).collect()
}

/// Runs stage `s` reading back its taps (and `extra`), and records the taps.
fn run_tapped(
    exec: &mut dyn Executor,
    taps: &[Vec<Tap>],
    s: StageId,
    params: &[usize],
    extra: &[BufId],
    out: &mut Vec<(String, Vec<usize>, Vec<f32>)>,
) -> Result<()> {
    let t = &taps[s.0 as usize];
    let reads: Vec<BufId> = t.iter().map(|t| t.buf).chain(extra.iter().copied()).collect();
    exec.run(s, params, &reads)?;
    for tap in t {
        let shape: Vec<usize> = tap.shape.iter().map(|e| e.eval(params)).collect();
        let n: usize = shape.iter().product();
        out.push((tap.name.to_string(), shape, exec.f32(tap.buf)[..n].to_vec()));
    }
    Ok(())
}

/// The plan (and, with an action model and `act`, the act) for prompt `ids` holding images of
/// `grids`, on `backend` with `threads` CPU workers, the q8_0 matmuls on `acts`.
// One call per trace; the arguments are the step's inputs and the executor's three choices.
#[allow(clippy::too_many_arguments)]
pub fn run(
    model: &Model,
    backend: Backend,
    threads: usize,
    acts: Activations,
    grids: &[Grid],
    ids: &[i64],
    images: Images,
    act: Option<ActInputs>,
) -> Result<Traced> {
    let cfg = model.cfg;
    // sized for the template's longest prompt, which bounds this one (the caller checked)
    let max_prompt = cfg.max_prompt_len().max(ids.len());
    let (mut g, mut pg) = PlanGraph::build(model, grids, max_prompt, Stages { vision: matches!(images, Images::Pixels(_)), plan_kv: true, prefix: false })?;
    g.label_weights(|b| model.store.name_of(b));
    let ptaps = taps(&g);
    let mut exec = compile(g, backend, threads, acts)?;
    let mut out = Vec::new();
    match (&images, &pg.vision) {
        (Images::Pixels(pv), Some(v)) => {
            let dst = exec.f32_mut(v.pixel_values);
            if pv.len() != dst.len() {
                return Err(ModelError::input(format!("pixel_values: the image grids need {} values, found {}", dst.len(), pv.len())));
            }
            dst.copy_from_slice(pv);
            run_tapped(exec.as_mut(), &ptaps, v.stage, &pg.params, &[], &mut out)?;
        }
        (Images::Tokens(t), None) => {
            let dst = exec.f32_mut(pg.image_tokens);
            if t.len() != dst.len() {
                return Err(ModelError::input(format!(
                    "the prompt's <|image_pad|> tokens need {} image token rows of width {}, found {} values",
                    dst.len() / cfg.text.hidden,
                    cfg.text.hidden,
                    t.len()
                )));
            }
            dst.copy_from_slice(t);
        }
        _ => return Err(ModelError::input("trace: the image source and the planner's vision stage disagree")),
    }
    pg.inputs(model, ids, grids, exec.as_mut())?;
    let mem_bufs: Vec<BufId> = pg.mem_k.iter().chain(&pg.mem_v).copied().collect();
    for s in [pg.prefill, pg.latents_stage] {
        run_tapped(exec.as_mut(), &ptaps, s, &pg.params, &[], &mut out)?;
    }
    run_tapped(exec.as_mut(), &ptaps, pg.spatial_stage, &pg.params, &mem_bufs, &mut out)?;
    let mut traced = Traced { tensors: Vec::new(), positions: pg.positions().to_vec(), timesteps: Vec::new(), actions: None, describe: exec.describe() };
    if let (Some(s), Some(a), Some(am), Some(inp)) = (pg.plan_kv_stage, &cfg.ftact.action, &model.action, act) {
        run_tapped(exec.as_mut(), &ptaps, s, &pg.params, &[], &mut out)?;
        let k = cfg.ftact.plan.spatial_tokens;
        let mut mem = PlanMemory::new(a, k);
        pg.read_memory(exec.as_ref(), &mut mem);
        let (mut ag, mut agraph) = am.build(a, k)?;
        ag.label_weights(|b| model.store.name_of(b));
        let ataps = taps(&ag);
        let mut aexec = compile(ag, backend, threads, acts)?;
        aexec.run(agraph.tables, &[], &[])?;
        agraph.load_memory(aexec.as_mut(), &mem);
        agraph.inputs(aexec.as_mut(), &inp.state, &inp.mask, &inp.noise, a.ctrl_freq);
        run_tapped(aexec.as_mut(), &ataps, agraph.stage, &[], &[agraph.traj], &mut out)?;
        let mut actions = vec![0f32; a.horizon * a.action_dim];
        agraph.actions(aexec.as_ref() as &dyn HostIo, &inp.mask, &mut actions);
        traced.timesteps = agraph.timesteps().to_vec();
        traced.actions = Some(actions);
    }
    traced.tensors = out;
    Ok(traced)
}
