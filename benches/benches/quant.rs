//! Quantized weights: (1) matrix-vector (m = 1: latent steps, action sampler) at Qwen2.5-VL-3B
//! shapes with f16 and q8_0 weights, reported as effective GB/s of weights streamed next to a
//! STREAM-triad bandwidth measured in the same run with the same threads (the ratio is the
//! figure that matters: target ≥ 0.8; both are the best of 5 passes, STREAM's convention); (2) the many-token matmul (m = 256: prefill, vision) in
//! GOP/s next to the f32 kernel; (3) the `3b` preset in q8_0: open() time and anonymous RSS
//! (`/proc/self/smaps_rollup`) after open and after the first step, next to the engine's scratch.
//!
//! `cargo bench -p ftact-benches --bench quant [-- kernels|3b]` (default both);
//! FTACT_BENCH_THREADS sets T. The 3b q8_0 model (5.3 GB) is synthesized once under
//! target/bench-models/3b-q8_0 straight in q8_0 (`convert::synth_converted`: no 20 GB f32 file).

use ftact_benches::{median, triad};
use std::path::PathBuf;
use std::time::Instant;

use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{Kernels, WMat, WType};
use ftact_model::image::{Frame, PixelFormat};
use ftact_model::Config;
use ftact_offline::convert::{self, Target};
use ftact_runtime::engine::{Engine, Observation, Options};

/// Buffers far beyond any cache (the VM reports a 480 MiB L3): 3 × 512 MB for the triad,
/// ≥ 1 GB of weight copies cycled through for the matrix-vector products.
const TRIAD_FLOATS: usize = 128 << 20;
const STREAM_BYTES: usize = 1 << 30;

fn fill(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn anon_mb() -> f64 {
    std::fs::read_to_string("/proc/self/smaps_rollup")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("Anonymous:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()))
        .map_or(f64::NAN, |kb| kb * 1024.0 / 1e6)
}

fn kernels(t: usize) {
    let kern = Kernels::detect();
    let pool = ThreadPool::new(t);
    let bw = triad(t, TRIAD_FLOATS);
    println!("ftact {} | threads T = {t} | STREAM triad {bw:.1} GB/s", kern.describe());
    println!("\nmatrix-vector (m = 1), weights streamed from DRAM (copies cycled over {} MB):", STREAM_BYTES >> 20);
    println!("{:>6} {:>6} {:>5} | {:>9} {:>10} | {:>8}", "k", "n", "W", "us/call", "W GB/s", "/ triad");
    for &(n, k) in &[(2048usize, 2048usize), (11008, 2048), (2048, 11008)] {
        let wf = fill(n * k, 7 + n as u64);
        let x = fill(k, 3);
        for wtype in [WType::F32, WType::BF16, WType::F16, WType::Q8_0] {
            let mut one = Vec::new();
            ftact_quant::encode_mat(wtype, &wf, k, &mut one);
            let copies = STREAM_BYTES.div_ceil(one.len()).max(2);
            let mut all = Vec::with_capacity(one.len() * copies);
            for _ in 0..copies {
                all.extend_from_slice(&one);
            }
            let mut y = vec![0f32; n];
            // Best of 5 passes after a warm-up, as STREAM (and `triad`) report the best rate: on
            // a shared machine a pass can lose a third of its bandwidth to a neighbour.
            let mut s = f64::INFINITY;
            for rep in 0..6 {
                let t0 = Instant::now();
                for c in 0..copies {
                    let w = WMat { bytes: &all[c * one.len()..(c + 1) * one.len()], wtype, rows: n, cols: k };
                    kern.matmul(&pool, &x, 1, w, &mut y);
                }
                if rep > 0 {
                    s = s.min(t0.elapsed().as_secs_f64() / copies as f64);
                }
            }
            std::hint::black_box(&y);
            let gbs = one.len() as f64 / s / 1e9;
            println!("{k:>6} {n:>6} {:>5} | {:>9.1} {gbs:>10.1} | {:>8.2}", wtype.name(), s * 1e6, gbs / bw);
        }
    }
    println!("\nmany-token matmul (m = 256):");
    println!("{:>6} {:>6} {:>6} {:>5} | {:>8} {:>8}", "m", "k", "n", "W", "GOP/s", "/ f32");
    let m = 256;
    for &(n, k) in &[(2048usize, 2048usize), (11008, 2048)] {
        let wf = fill(n * k, 11 + n as u64);
        let x = fill(m * k, 5);
        let mut f32_gops = f64::NAN;
        for wtype in [WType::F32, WType::F16, WType::Q8_0] {
            let mut wb = Vec::new();
            ftact_quant::encode_mat(wtype, &wf, k, &mut wb);
            let w = WMat { bytes: &wb, wtype, rows: n, cols: k };
            let mut y = vec![0f32; m * n];
            kern.matmul(&pool, &x, m, w, &mut y);
            let ts: Vec<f64> = (0..5)
                .map(|_| {
                    let t0 = Instant::now();
                    kern.matmul(&pool, &x, m, w, &mut y);
                    t0.elapsed().as_secs_f64()
                })
                .collect();
            let gops = 2.0 * (m * n * k) as f64 / median(ts) / 1e9;
            if wtype == WType::F32 {
                f32_gops = gops;
            }
            println!("{m:>6} {k:>6} {n:>6} {:>5} | {gops:>8.1} {:>8.2}", wtype.name(), gops / f32_gops);
        }
    }
}

fn three_b(t: usize) {
    let (c, f) = (include_str!("../../presets/3b/config.json"), include_str!("../../presets/3b/ftact.json"));
    let cfg = match Config::parse(c, f) {
        Ok(cfg) => cfg,
        Err(e) => return println!("3b preset: {e}"),
    };
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/bench-models/3b-q8_0");
    if !dir.join("ftact.json").exists() {
        println!("\nsynthesizing the 3b preset in q8_0 under {} (once) ...", dir.display());
        let t0 = Instant::now();
        let _ = std::fs::remove_dir_all(&dir);
        if let Err(e) = convert::synth_converted(&cfg, c, f, &dir, 0, Target::Q8_0, |_, _| {}) {
            return println!("synthesis failed: {e}");
        }
        println!("  done in {:.0} s", t0.elapsed().as_secs_f64());
    }
    let file = std::fs::metadata(dir.join("model.safetensors")).map_or(0, |m| m.len());
    let f32b = convert::manifest_bytes(&cfg, WType::F32, None);
    let before = anon_mb();
    let t0 = Instant::now();
    let eng = match Engine::open(&dir, &Options { plan_threads: t, act_threads: 1, ..Options::default() }) {
        Ok(e) => e,
        Err(e) => return println!("open failed: {e}"),
    };
    let open_s = t0.elapsed().as_secs_f64();
    let after_open = anon_mb();
    let Some(a) = cfg.ftact.action.clone() else { return };
    let (w, h) = (cfg.ftact.image_width, cfg.ftact.image_height);
    let img: Vec<u8> = (0..w * h * 3).map(|i| (i * 131 % 253) as u8).collect();
    let fr = vec![Frame { data: &img, width: w, height: h, stride: 0, format: PixelFormat::Rgb8 }; cfg.n_images()];
    let state = vec![0.1f32; a.action_dim];
    let _ = eng.set_instruction_ids(&[20, 21, 22]);
    let (mut wp, mut ac) = (vec![0f32; cfg.ftact.plan.spatial_tokens * 6], vec![0f32; a.horizon * a.action_dim]);
    let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: 1, ctrl_freq: None };
    let t1 = Instant::now();
    if let Err(e) = eng.step(&obs, &mut wp, &mut ac) {
        return println!("step failed: {e}");
    }
    let step_s = t1.elapsed().as_secs_f64();
    let after_step = anon_mb();
    let t2 = Instant::now();
    let _ = eng.act(&obs, &mut wp, &mut ac);
    let act_ms = t2.elapsed().as_secs_f64() * 1e3;
    let scratch = eng.scratch_bytes() as f64 / 1e6;
    println!("\n3b preset, q8_0 ({}):", eng.describe());
    println!("  file {:.2} GB = {:.1}% of f32 ({:.2} GB)", file as f64 / 1e9, 100.0 * file as f64 / f32b as f64, f32b as f64 / 1e9);
    println!("  open {:.2} s (maps the file, checks every q8_0 scale: pre-faults the weights)", open_s);
    println!("  first step {step_s:.2} s, then act {act_ms:.0} ms (T = {t})");
    println!(
        "  anonymous RSS: +{:.1} MB after open, +{:.1} MB after the first step; engine scratch {scratch:.1} MB (excess {:.1} MB)",
        after_open - before,
        after_step - before,
        after_step - before - scratch
    );
}

fn main() {
    let t = std::env::var("FTACT_BENCH_THREADS")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
        .filter(|&t| t > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let which: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let all = which.is_empty();
    if all || which.iter().any(|w| w == "kernels") {
        kernels(t);
    }
    if all || which.iter().any(|w| w == "3b") {
        three_b(t);
    }
}
