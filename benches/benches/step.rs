//! The full control step and each stage (vision, prefill, latent steps, spatial tokens, action
//! sampler) for the `small` and `3b` presets with bf16 weights (as checkpoints ship), next to the
//! kernel roofline measured in the same run: faer's f32 matmul (compute) and a STREAM-triad
//! bandwidth (memory), so a figure reads as a fraction of what the machine can do.
//!
//! `cargo bench -p ftact-benches --bench step [-- small|3b] [--dtype bf16|q8_0|f16] [--backend cpu|wgpu]
//! [--reps N] [--exact-activations]` (FTACT_BENCH_THREADS overrides the thread count; `--dtype` may
//! be repeated; `--exact-activations`: q8_0 with f32 activations).
//! Random weights are synthesized once under target/bench-models (3b: ~10 GB in bf16). The same
//! command on two commits is how a change is shown not to lose speed (median per stage). Each
//! run also prints the step's latency distribution (p50, p99, max over the `--reps` steps).

use ftact_benches::{median, quantile, read_bw, triad};
use std::path::PathBuf;
use std::time::Instant;

use ftact_model::image::{Frame, PixelFormat};
use ftact_model::Config;
use ftact_quant::WType;
use ftact_runtime::engine::{Backend, Engine, Observation, Options};

fn faer_gflops(threads: usize) -> f64 {
    let (m, k, n) = (256, 2048, 2048);
    let a = faer::Mat::<f32>::from_fn(m, k, |i, j| ((i + j) % 7) as f32 * 0.1);
    let b = faer::Mat::<f32>::from_fn(k, n, |i, j| ((i * 3 + j) % 5) as f32 * 0.1);
    let mut c = faer::Mat::<f32>::zeros(m, n);
    let par = if threads == 1 { faer::Par::Seq } else { faer::Par::rayon(threads) };
    let mut t = Vec::new();
    for _ in 0..5 {
        let t0 = Instant::now();
        faer::linalg::matmul::matmul(c.as_mut(), faer::Accum::Replace, a.as_ref(), b.as_ref(), 1.0f32, par);
        t.push(t0.elapsed().as_secs_f64());
    }
    2.0 * (m * k * n) as f64 / median(t) / 1e9
}

const PRESETS: &[(&str, &str, &str)] = &[
    ("small", include_str!("../../presets/small/config.json"), include_str!("../../presets/small/ftact.json")),
    ("3b", include_str!("../../presets/3b/config.json"), include_str!("../../presets/3b/ftact.json")),
];

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mut only, mut dtypes, mut backend, mut reps_arg) = (Vec::new(), Vec::new(), Backend::Cpu, None::<usize>);
    let mut exact_activations = false;
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--exact-activations" => exact_activations = true,
            "--dtype" => dtypes.push(it.next().expect("--dtype bf16|q8_0|f16").clone()),
            "--backend" => {
                backend = match it.next().map(String::as_str) {
                    Some("wgpu") => Backend::Wgpu,
                    Some("cpu") => Backend::Cpu,
                    o => panic!("--backend cpu|wgpu, found {o:?}"),
                }
            }
            "--reps" => reps_arg = Some(it.next().and_then(|s| s.parse().ok()).expect("--reps N")),
            s if s.starts_with('-') => {} // cargo bench's own flags (--bench)
            s => only.push(s.to_string()),
        }
    }
    if dtypes.is_empty() {
        dtypes.push("bf16".into());
    }
    let threads = std::env::var("FTACT_BENCH_THREADS").ok().and_then(|s| s.parse().ok()).unwrap_or(0);
    let t = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
    let bw = triad(t, 128 << 20);
    let rd = read_bw(t, 512 << 20);
    let gf = faer_gflops(t);
    println!("machine, {t} thread(s): STREAM triad {bw:.1} GB/s; faer f32 matmul 256x2048x2048 {gf:.1} GFLOP/s; read {rd:.1} GB/s");
    for (name, cj, fj) in PRESETS {
        if !only.is_empty() && !only.iter().any(|o| o == name) {
            continue;
        }
        for dtype in &dtypes {
            let cfg = Config::parse(cj, fj).expect("preset");
            let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../target/bench-models/{name}-{dtype}"));
            if !dir.join("ftact.json").exists() {
                eprintln!("writing random {name} weights ({dtype}) to {} ...", dir.display());
                std::fs::create_dir_all(&dir).expect("dir");
                match dtype.as_str() {
                    "bf16" => {
                        ftact_offline::synth::write_weights(&cfg, &dir, 1, WType::BF16, |_, _| {}).expect("synth");
                        std::fs::write(dir.join("config.json"), cj).expect("write");
                        std::fs::write(dir.join("ftact.json"), fj).expect("write");
                    }
                    t => {
                        let target = ftact_offline::convert::Target::parse(t).expect("--dtype bf16|q8_0|f16");
                        ftact_offline::convert::synth_converted(&cfg, cj, fj, &dir, 1, target, |_, _| {}).expect("synth");
                    }
                }
            }
            let opts = Options { plan_threads: t, act_threads: t, backend, exact_activations, ..Options::default() };
            let eng = Engine::open(&dir, &opts).expect("open");
            let acts = opts.activations(eng.config()).name();
            let c = eng.config();
            let a = c.ftact.action.as_ref().expect("action");
            let (w, h) = (640usize, 480usize);
            let img: Vec<u8> = (0..w * h * 3).map(|i| ((i * 2654435761usize) >> 11) as u8).collect();
            let fr = vec![Frame { data: &img, width: w, height: h, stride: 0, format: PixelFormat::Rgb8 }; c.n_images()];
            let state = vec![0.1f32; a.action_dim];
            eng.set_instruction_ids(&[40, 41, 42, 43, 44, 45, 46, 47]).expect("instruction");
            let (mut wp, mut ac) = (vec![0f32; c.ftact.plan.spatial_tokens * 6], vec![0f32; a.horizon * a.action_dim]);
            let reps = reps_arg.unwrap_or(if *name == "3b" { 2 } else { 4 });
            let mut rows: Vec<[f64; 7]> = Vec::new();
            for r in 0..=reps {
                let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: r as u64, ctrl_freq: None };
                let t0 = Instant::now();
                let info = eng.step(&obs, &mut wp, &mut ac).expect("step");
                let total = t0.elapsed().as_secs_f64() * 1e3;
                let s = info.stages;
                if r > 0 {
                    rows.push([
                        s.vision_ms as f64,
                        s.prefill_ms as f64,
                        s.latents_ms as f64,
                        s.spatial_ms as f64,
                        s.action_ms as f64,
                        info.plan_ms as f64,
                        total,
                    ]);
                }
            }
            let med = |i: usize| median(rows.iter().map(|r| r[i]).collect());
            println!(
            "{name:>6}: 640x480 frame, {dtype} weights, {acts} activations, {backend:?}, {} scratch MB | vision {:.1} | prefill {:.1} | latents {:.1} | spatial {:.1} | action {:.1} | plan {:.1} | step {:.1} ms",
            eng.scratch_bytes() / 1_000_000,
            med(0),
            med(1),
            med(2),
            med(3),
            med(4),
            med(5),
            med(6)
        );
            // The step's latency distribution (ask for `--reps 100` to read a p99).
            let steps: Vec<f64> = rows.iter().map(|r| r[6]).collect();
            let (p50, p99) = (quantile(steps.clone(), 0.5), quantile(steps.clone(), 0.99));
            let max = steps.iter().cloned().fold(0.0, f64::max);
            println!("        step latency over {} steps: p50 {p50:.1}, p99 {p99:.1}, max {max:.1} ms (p99/p50 {:.3})", steps.len(), p99 / p50);
            // The latent steps stream every text weight once per token: a bandwidth-bound stage,
            // counted in the bytes this format stores per weight (q8_0: 34 per 32-block).
            let t = &c.text;
            let text_params = t.layers * (t.hidden * (t.heads + 2 * t.kv_heads) * t.head_dim + t.heads * t.head_dim * t.hidden + 3 * t.hidden * t.ffn);
            let bytes_per_weight = match dtype.as_str() {
                "f32" => 4.0,
                "q8_0" => 34.0 / 32.0,
                _ => 2.0,
            };
            let gbs = c.ftact.plan.latent_steps as f64 * text_params as f64 * bytes_per_weight / (med(2) * 1e-3) / 1e9;
            println!("        latent steps stream {gbs:.1} GB/s of {dtype} weights = {:.2} of triad, {:.2} of read", gbs / bw, gbs / rd);
        }
    }
}
