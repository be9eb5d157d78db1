//! Parity of the vision tower's graph (`VisionModel::build`, model/src/arch/vision.rs) on the wgpu
//! executor with the same graph on the CPU executor: every model fixture (its `pixel_values` and grids), the
//! fixture models converted to q8_0 and f16, and random models with several images of
//! different grids (padded windows, whole-image segments longer than one 128-row attention
//! chunk, an odd head count). Bound: relative L2 ≤ 1e-5 for the whole output and for every
//! image token, against the CPU forward on the scalar reference kernels and on the detected
//! kernels, both with exact f32 activations for q8_0 (the GPU's arithmetic). The fixtures' float64
//! reference (`vision_embeds.f64`) is printed beside them.
//!
//! Without a GPU adapter the tests print `SKIPPED: no GPU adapter` and pass — unless
//! `FTACT_REQUIRE_GPU=1`, where they fail.

mod common;

use std::path::Path;

use common::*;
use ftact_gpu::GpuContext;
use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{Activations, Kernels};
use ftact_model::config::VisionConfig;
use ftact_model::graph::Graph;
use ftact_model::prompt::Grid;
use ftact_model::vision::VisionModel;
use ftact_model::{store, Config, ModelDir};
use ftact_quant::WType;
use ftact_runtime::exec::cpu::{CpuExec, Ctx};
use ftact_runtime::exec::wgpu::WgpuExec;
use ftact_runtime::exec::Executor;

const TOL: f64 = 1e-5;

fn f64s(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// (whole, worst row) relative L2 of `got` vs `want`, rows of `d`.
fn errs(got: &[f32], want: &[f32], d: usize) -> (f64, f64) {
    let (g, w) = (f64s(got), f64s(want));
    let worst = g.chunks(d).zip(w.chunks(d)).map(|(a, b)| rel_l2(a, b)).fold(0.0, f64::max);
    (rel_l2(&g, &w), worst)
}

/// The vision stage's image tokens for `pv` on executor `ex` (compiled from the graph of `io`).
fn run_vision(ex: &mut dyn Executor, io: &ftact_model::vision::VisionIo, pv: &[f32]) -> Vec<f32> {
    ex.f32_mut(io.pixel_values).copy_from_slice(pv);
    ex.run(io.stage, &[], &[io.tokens]).unwrap_or_else(|e| panic!("{e}"));
    let n = ex.f32(io.tokens).len();
    ex.f32(io.tokens)[..n].to_vec()
}

fn cpu_forward(kernels: Kernels, vision: &VisionModel, c: &VisionConfig, grids: &[Grid], pv: &[f32]) -> Vec<f32> {
    let mut g = Graph::new();
    let io = vision.build(&mut g, c, grids).unwrap_or_else(|e| panic!("{e}"));
    let mut ex = CpuExec::with_ctx(g, Ctx { kernels, pool: ThreadPool::new(2) }).unwrap_or_else(|e| panic!("{e}"));
    run_vision(&mut ex, &io, pv)
}

/// Runs the vision graph for `grids` on the wgpu executor on two frame sets (`pv`, then a
/// perturbed copy, so nothing may carry over between runs) and checks each against the CPU
/// executor. Returns the failures; prints the figures.
fn check_model(label: &str, gpu: &std::sync::Arc<GpuContext>, md: &ModelDir, grids: &[Grid], pv: &[f32], reference: Option<&[f64]>) -> Vec<String> {
    let model = md.model().unwrap_or_else(|e| panic!("{label}: {e}"));
    let c = &md.config.vision;
    let t0 = std::time::Instant::now();
    let mut g = Graph::new();
    let io = model.vision.build(&mut g, c, grids).unwrap_or_else(|e| panic!("{label}: build: {e}"));
    let n_ops = g.stages[io.stage.0 as usize].ops.len();
    let mut vis = WgpuExec::with_context(gpu.clone(), g).unwrap_or_else(|e| panic!("{label}: WgpuExec: {e}"));
    let plan_ms = t0.elapsed().as_secs_f64() * 1e3;
    let d = c.out_hidden;
    let mut failures = Vec::new();
    let pv2: Vec<f32> = pv.iter().enumerate().map(|(i, &x)| -0.75 * x + 0.01 * ((i % 97) as f32 - 48.0) / 48.0).collect();
    // The GPU keeps every activation in f32 (wgpu executor: int8 activations are a CPU
    // arithmetic), so it is compared with the CPU's exact q8_0 path.
    let exact = |k: Kernels| k.with_activations(Activations::F32);
    for (run, input) in [pv, &pv2[..]].into_iter().enumerate() {
        let t0 = std::time::Instant::now();
        let got = run_vision(&mut vis, &io, input);
        let gpu_ms = t0.elapsed().as_secs_f64() * 1e3;
        for (kname, k) in [("scalar", exact(Kernels::scalar())), ("detected", exact(Kernels::detect()))] {
            let want = cpu_forward(k, &model.vision, c, grids, input);
            let (whole, worst) = errs(&got, &want, d);
            eprintln!("  {label:<44} run {run} vs CPU {kname:<8}: rel L2 {whole:.2e}, worst token {worst:.2e}");
            if !(whole <= TOL && worst <= TOL) {
                failures.push(format!("{label} run {run} vs CPU {kname}: rel L2 {whole:.3e}, worst token {worst:.3e} (tolerance {TOL:e})"));
            }
        }
        if let (0, Some(r)) = (run, reference) {
            eprintln!(
                "  {label:<44} run 0 vs float64 reference: rel L2 {:.2e} (GPU {gpu_ms:.1} ms, {n_ops} ops, planned in {plan_ms:.0} ms)",
                rel_l2(&f64s(&got), r),
            );
        }
    }
    failures
}

fn fixture_inputs(fx: &Path) -> (Vec<Grid>, Vec<f32>, Vec<f64>) {
    let inp = store::open_file(&fx.join("inputs.safetensors")).unwrap();
    let (_, pv) = inp.read_f32("pixel_values").unwrap().unwrap();
    let (_, g) = inp.read_i64("image_grid_thw").unwrap().unwrap();
    let grids = g.chunks(3).map(|r| Grid { t: r[0] as usize, h: r[1] as usize, w: r[2] as usize }).collect();
    let reference = read_f64(&fx.join("expected.safetensors")).remove("vision_embeds.f64").expect("vision_embeds.f64");
    (grids, pv, reference)
}

#[test]
fn gpu_vision_matches_the_cpu_forward_on_every_fixture() {
    let Some(gpu) = gpu_context() else { return };
    let mut all = Vec::new();
    for fx in model_fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let (grids, pv, reference) = fixture_inputs(&fx);
        let md = ModelDir::open(&fx.join("model")).unwrap();
        all.extend(check_model(&name, &gpu, &md, &grids, &pv, Some(&reference)));
    }
    assert!(all.is_empty(), "GPU vision parity failures:\n{}", all.join("\n"));
}

#[test]
fn gpu_vision_matches_the_cpu_forward_on_converted_models() {
    use ftact_offline::convert::{self, Target};
    let Some(gpu) = gpu_context() else { return };
    let mut all = Vec::new();
    for fx in model_fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let (grids, pv, _) = fixture_inputs(&fx);
        let dir = scratch(&format!("gpu-vision-{name}"));
        for t in [Target::Q8_0, Target::F16] {
            let out = dir.join(t.name());
            convert::convert(&fx.join("model"), &out, t, |_, _| {}).unwrap_or_else(|e| panic!("{name}: convert {}: {e}", t.name()));
            let md = ModelDir::open(&out).unwrap();
            all.extend(check_model(&format!("{name} {}", t.name()), &gpu, &md, &grids, &pv, None));
        }
    }
    assert!(all.is_empty(), "GPU vision parity failures (converted):\n{}", all.join("\n"));
}

/// A random model of the tiny preset with the vision tower edited: `hidden`/`heads`, window
/// 56 (2 × 2 merged cells per window), three blocks with full attention in block 1.
fn synth_model(name: &str, hidden: usize, heads: usize, wtype: WType) -> ModelDir {
    let d = scratch(name);
    let mut cfg: serde_json::Value = serde_json::from_str(TINY_CONFIG).unwrap();
    let v = cfg["vision_config"].as_object_mut().unwrap();
    v.insert("hidden_size".into(), hidden.into());
    v.insert("num_heads".into(), heads.into());
    v.insert("intermediate_size".into(), (hidden * 3 / 2 + 1).into());
    v.insert("depth".into(), 3.into());
    v.insert("window_size".into(), 56.into());
    v.insert("fullatt_block_indexes".into(), serde_json::json!([1]));
    let text = serde_json::to_string_pretty(&cfg).unwrap();
    let c = Config::parse(&text, TINY_FTACT).unwrap_or_else(|e| panic!("{e}"));
    ftact_offline::synth::write_weights(&c, &d, 11, wtype, |_, _| {}).unwrap();
    std::fs::write(d.join("config.json"), &text).unwrap();
    std::fs::write(d.join("ftact.json"), TINY_FTACT).unwrap();
    ModelDir::open(&d).unwrap()
}

#[test]
fn gpu_vision_several_images_of_different_grids() {
    let Some(gpu) = gpu_context() else { return };
    // grids (patches): 6 x 10 (windows padded on both axes), 4 x 4 (exactly one window:
    // the divisible case pads a whole empty window), 16 x 14 (224 patches: a whole-image
    // segment over two attention chunks), 2 x 2 (a single merge unit)
    let grids = [Grid { t: 1, h: 6, w: 10 }, Grid { t: 1, h: 4, w: 4 }, Grid { t: 1, h: 16, w: 14 }, Grid { t: 1, h: 2, w: 2 }];
    let n: usize = grids.iter().map(|g| g.h * g.w).sum();
    let mut all = Vec::new();
    // (hidden, heads): hd 16; 5 heads of 12 (odd head count, hidden 60); hd 80 (the 3b ViT's)
    for (hidden, heads, wtype) in [(32usize, 2usize, WType::F32), (60, 5, WType::F32), (60, 5, WType::BF16), (160, 2, WType::F16)] {
        let md = synth_model(&format!("gpu-vision-synth-{hidden}-{heads}-{}", wtype.name()), hidden, heads, wtype);
        let pv: Vec<f32> = (0..n * 1176).map(|i| (((i * 7919) % 2003) as f32 / 1001.5 - 1.0) * 1.8).collect();
        all.extend(check_model(&format!("synth c={hidden} heads={heads} {} 4 images", wtype.name()), &gpu, &md, &grids, &pv, None));
        // the same model planned for one image of another grid
        let one = [Grid { t: 1, h: 8, w: 12 }];
        all.extend(check_model(&format!("synth c={hidden} heads={heads} {} 1 image", wtype.name()), &gpu, &md, &one, &pv[..96 * 1176], None));
    }
    assert!(all.is_empty(), "GPU vision parity failures (synthetic):\n{}", all.join("\n"));
}

#[test]
fn vision_graph_refuses_bad_grids() {
    let fx = model_fixtures().remove(0);
    let md = ModelDir::open(&fx.join("model")).unwrap();
    let model = md.model().unwrap();
    let c = &md.config.vision;
    let e = model.vision.build(&mut Graph::new(), c, &[Grid { t: 1, h: 3, w: 4 }]).err().expect("odd grid");
    assert!(e.to_string().contains("spatial_merge_size"), "{e}");
    let e = model.vision.build(&mut Graph::new(), c, &[]).err().expect("no grid");
    assert!(e.to_string().contains("no image grids"), "{e}");
    let mut g = Graph::new();
    let io = model.vision.build(&mut g, c, &[Grid { t: 1, h: 4, w: 4 }]).unwrap();
    assert_eq!((io.n, io.n_tokens), (16, 4));
    assert_eq!(g.len(io.pixel_values), 16 * 1176);
}
