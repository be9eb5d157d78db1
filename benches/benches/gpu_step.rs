//! The whole step through the engine, `Backend::Cpu` next to `Backend::Wgpu` on the same model
//! and a synthetic frame per camera, per stage as `ActInfo::stages` reports it (vision
//! included; the wgpu times include the read-backs the engine does: waypoints and plan memory,
//! the trajectory). Both backends run the same graphs (ftact_model::arch) on their executors.
//!
//! `cargo bench -p ftact-benches --bench gpu_step [-- MODEL_DIR]` (default: the fixture model
//! tests/fixtures/f32_hub_cfg4_gqa2_1img/model; `tools/device/bench_3b.sh` runs it on the 3b
//! preset) (FTACT_BENCH_THREADS: CPU threads, default 2). Prints the engine's error (no adapter)
//! for the wgpu row without one.

use ftact_benches::median;
use std::path::PathBuf;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let threads: usize = std::env::var("FTACT_BENCH_THREADS").ok().and_then(|t| t.parse().ok()).unwrap_or(2);
    let dir = match args.first() {
        Some(m) => PathBuf::from(m),
        None => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/f32_hub_cfg4_gqa2_1img/model"),
    };
    engine_stages(&dir, threads, 10);
}

/// The engine's step on both backends, per stage (median of `iters` after one warm-up step).
fn engine_stages(dir: &std::path::Path, threads: usize, iters: usize) {
    use ftact_model::image::{Frame, PixelFormat};
    use ftact_runtime::engine::{Backend, Engine, Observation, Options};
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
