//! The step's plan stages (prefill, latent steps, spatial tokens + waypoints + plan KV) and the
//! action sampler on the wgpu backend (`ftact_model::wgpu_backend`) next to the CPU model,
//! measured in the same run on the same inputs: a fixture model (default
//! tests/fixtures/f32_hub_cfg4_gqa2_1img) or any model directory with a trace-style inputs file.
//!
//! Then the whole step through the engine, `Backend::Cpu` next to `Backend::Wgpu` on the same
//! model and a synthetic frame per camera, per stage as `ActInfo::stages` reports it (vision
//! included; the wgpu times include the read-backs the engine does: image tokens, waypoints,
//! plan memory).
//!
//! `cargo bench -p ftact-benches --bench gpu_step [-- MODEL_DIR [INPUTS.safetensors]]` (a model
//! directory alone: the engine table only; `tools/device/bench_3b.sh` runs it on the 3b preset)
//! (FTACT_BENCH_THREADS: CPU threads, default 2). Prints "SKIPPED: no GPU adapter" without one.

use ftact_benches::median;
use std::path::PathBuf;
use std::time::Instant;

use ftact_model::action::{ActionState, PlanMemory};
use ftact_model::linear::Ctx;
use ftact_model::plan::{self, PlanState};
use ftact_model::prompt::Grid;
use ftact_model::wgpu_backend::{self, GpuStep};
use ftact_model::{store, ModelDir};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/f32_hub_cfg4_gqa2_1img");
    let threads: usize = std::env::var("FTACT_BENCH_THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(2);
    let (model_dir, inputs) = match args.as_slice() {
        [m, i, ..] => (PathBuf::from(m), PathBuf::from(i)),
        // a model directory alone (e.g. a synthesized 3b preset): the engine table only
        [m] => return engine_stages(std::path::Path::new(m), threads, 3),
        _ => (root.join("model"), root.join("trace_embeds.safetensors")),
    };
    let md = ModelDir::open(&model_dir).expect("model");
    let model = md.model().expect("weights");
    let cfg = &md.config;
    let inp = store::open_file(&inputs).expect("inputs");
    let (_, ids) = inp.read_i64("input_ids").expect("input_ids").expect("input_ids");
    let (_, ve) = inp.read_f32("vision_embeds").expect("vision_embeds").expect("vision_embeds");
    let (_, g) = inp.read_i64("image_grid_thw").expect("grid").expect("grid");
    let grids: Vec<Grid> = g.chunks_exact(3).map(|r| Grid { t: r[0] as usize, h: r[1] as usize, w: r[2] as usize }).collect();
    let a = cfg.ftact.action.as_ref().expect("a model with an action section");
    let (h, ad) = (a.horizon, a.action_dim);
    let state = vec![0.1f32; ad];
    let mask = vec![1.0f32; ad];
    let mut noise = vec![0f32; h * ad];
    ftact_model::rng::Xoshiro256::seeded(7).normals(&mut noise);
    let iters = 10;

    // CPU
    let ctx = Ctx::new(threads);
    let mut st = PlanState::with_prompt_capacity(cfg, ids.len().max(cfg.max_prompt_len()), threads);
    st.ids.extend_from_slice(&ids);
    let k = cfg.ftact.plan.spatial_tokens;
    let (am, kv) = (model.action.as_ref().expect("action"), model.plan.kv_proj.as_ref().expect("kv_proj"));
    let mut mem = PlanMemory::new(a, &cfg.text, k);
    let mut ast = ActionState::new(a, &a.sampler, k, threads).expect("action state");
    let mut cpu = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    for _ in 0..iters {
        let t = plan::run(&model.text, &model.plan, cfg, &ctx, &mut st, &grids, &ve, None).expect("plan");
        let t0 = Instant::now();
        am.plan_memory(&ctx, kv, a, &cfg.text, k, &st.plan_kv, &mut mem);
        let pm = t0.elapsed().as_secs_f64() * 1e3;
        let t0 = Instant::now();
        am.act(&ctx, a, k, &mut ast, &mem, &state, &mask, &noise, a.ctrl_freq);
        cpu[0].push(t.prefill_ms as f64);
        cpu[1].push(t.latents_ms as f64);
        cpu[2].push(t.spatial_ms as f64 + pm);
        cpu[3].push(t0.elapsed().as_secs_f64() * 1e3);
    }

    // GPU
    let gctx = match wgpu_backend::context() {
        Ok(c) => c,
        Err(e) => return println!("SKIPPED: no GPU adapter ({e})"),
    };
    let adapter = gctx.report().to_string();
    let t0 = Instant::now();
    let mut gs = GpuStep::new(gctx, &model, ids.len().max(cfg.max_prompt_len())).expect("gpu step");
    let open_ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut gpu = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    for i in 0..iters + 1 {
        let t = gs.plan(&model, &ids, &grids, &ve, None).expect("gpu plan");
        let act_ms = gs.act(&state, &mask, &noise, a.ctrl_freq).expect("gpu act");
        if i == 0 {
            continue; // warm-up
        }
        gpu[0].push(t.prefill_ms as f64);
        gpu[1].push(t.latents_ms as f64);
        gpu[2].push(t.spatial_ms as f64);
        gpu[3].push(act_ms as f64);
    }
    let diff = gs.actions.iter().zip(&ast.actions).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    println!("model {} (prompt {} tokens), CPU {threads} threads ({}), GPU {adapter}", model_dir.display(), ids.len(), ctx.kernels.describe());
    println!("GPU open (weights upload + planning): {open_ms:.1} ms; max |actions GPU - CPU| = {diff:.2e}");
    println!("{:<34} {:>10} {:>10}", "stage (median of 10)", "CPU ms", "wgpu ms");
    let names = ["prefill", "latent steps", "spatial + waypoints + plan KV/memory", "act (sampler, all steps)"];
    let (mut tc, mut tg) = (0.0, 0.0);
    for i in 0..4 {
        let (c, g) = (median(cpu[i].clone()), median(gpu[i].clone()));
        tc += c;
        tg += g;
        println!("{:<34} {c:>10.2} {g:>10.2}", names[i]);
    }
    println!("{:<34} {tc:>10.2} {tg:>10.2}", "step (without vision)");
    engine_stages(&model_dir, threads, iters);
}

/// The engine's step on both backends, per stage (median of `iters` after one warm-up step).
fn engine_stages(dir: &std::path::Path, threads: usize, iters: usize) {
    use ftact_model::engine::{Backend, Engine, Observation, Options};
    use ftact_model::image::{Frame, PixelFormat};
    let mut rows: Vec<[f64; 6]> = Vec::new();
    let mut desc = Vec::new();
    for backend in [Backend::Cpu, Backend::Wgpu] {
        let t0 = Instant::now();
        let eng = match Engine::open(dir, &Options { plan_threads: threads, act_threads: threads, backend, ..Options::default() }) {
            Ok(e) => e,
            Err(e) => return println!("engine on {backend:?}: {e}"),
        };
        desc.push(format!("{backend:?}: open {:.0} ms, {}", t0.elapsed().as_secs_f64() * 1e3, eng.describe()));
        let c = eng.config().clone();
        let (w, h) = (c.ftact.image_width, c.ftact.image_height);
        let img: Vec<u8> = (0..w * h * 3).map(|i| (i * 131 % 253) as u8).collect();
        let fr = vec![Frame { data: &img, width: w, height: h, stride: 0, format: PixelFormat::Rgb8 }; c.n_images()];
        let (hz, ad) = c.ftact.action.as_ref().map_or((0, 0), |a| (a.horizon, a.action_dim));
        let state = vec![0.1f32; ad];
        let (mut wp, mut ac) = (vec![0f32; c.ftact.plan.spatial_tokens * 6], vec![0f32; hz * ad]);
        eng.set_instruction_ids(&[20, 21, 22]).expect("instruction");
        let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: 3, ctrl_freq: None };
        let mut v: [Vec<f64>; 6] = Default::default();
        for i in 0..iters + 1 {
            let info = eng.step(&obs, &mut wp, &mut ac).expect("step");
            if i == 0 {
                continue;
            }
            let t = info.stages;
            for (k, x) in [t.vision_ms, t.prefill_ms, t.latents_ms, t.spatial_ms, t.action_ms, info.plan_ms + info.act_ms].into_iter().enumerate() {
                v[k].push(x as f64);
            }
        }
        rows.push(v.map(median));
    }
    println!("\nengine step, {} ({})", dir.display(), desc.join("; "));
    println!("{:<34} {:>10} {:>10}", "stage (median)", "CPU ms", "wgpu ms");
    for (k, name) in ["vision", "prefill", "latent steps", "spatial + waypoints + plan memory", "act (sampler, all steps)", "step"].iter().enumerate() {
        println!("{name:<34} {:>10.2} {:>10.2}", rows[0][k], rows[1][k]);
    }
}
