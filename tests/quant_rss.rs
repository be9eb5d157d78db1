//! A q8_0 model stays file-backed: after opening the `small` preset converted to q8_0 and running
//! one full step, the process's anonymous resident memory (`/proc/self/smaps_rollup`
//! `Anonymous:`) has grown by no more than the engine's scratch (`Engine::scratch_bytes()`) plus
//! a small slack — the ~0.6 GB of weights are never copied, dequantized or repacked into the
//! heap. One test in its own binary, so no other test's memory is counted. Linux only.

use std::path::PathBuf;
use std::time::Instant;

use ftact_model::image::{Frame, PixelFormat};
use ftact_model::Config;
use ftact_offline::convert::{self, Target};
use ftact_runtime::engine::{Engine, Observation, Options};

/// Slack for thread stacks, allocator arenas and the small Vecs of the model views.
const SLACK: usize = 16 << 20;

fn anon_bytes() -> usize {
    let s = std::fs::read_to_string("/proc/self/smaps_rollup").expect("/proc/self/smaps_rollup");
    let line = s.lines().find(|l| l.starts_with("Anonymous:")).expect("Anonymous: line");
    line.split_whitespace().nth(1).and_then(|v| v.parse::<usize>().ok()).expect("kB value") * 1024
}

#[test]
fn q8_0_weights_stay_file_backed() {
    let (c, f) = (include_str!("../presets/small/config.json"), include_str!("../presets/small/ftact.json"));
    let cfg = Config::parse(c, f).unwrap();
    // Synthesized once (≈0.6 GB) and reused by later runs.
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("quant-small-q8_0");
    if !dir.join("ftact.json").exists() {
        let _ = std::fs::remove_dir_all(&dir);
        convert::synth_converted(&cfg, c, f, &dir, 3, Target::Q8_0, |_, _| {}).unwrap();
    }
    let before = anon_bytes();
    let t0 = Instant::now();
    let eng = Engine::open(&dir, &Options { plan_threads: 2, act_threads: 1, ..Options::default() }).unwrap();
    let open_ms = t0.elapsed().as_secs_f64() * 1e3;
    let after_open = anon_bytes();
    let a = cfg.ftact.action.clone().unwrap();
    let (w, h) = (cfg.ftact.image_width, cfg.ftact.image_height);
    let img: Vec<u8> = (0..w * h * 3).map(|i| (i * 131 % 253) as u8).collect();
    let fr = vec![Frame { data: &img, width: w, height: h, stride: 0, format: PixelFormat::Rgb8 }; cfg.n_images()];
    let state = vec![0.1f32; a.action_dim];
    eng.set_instruction_ids(&[20, 21, 22]).unwrap();
    let (mut wp, mut ac) = (vec![0f32; cfg.ftact.plan.spatial_tokens * 6], vec![0f32; a.horizon * a.action_dim]);
    let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: 1, ctrl_freq: None };
    let t1 = Instant::now();
    eng.step(&obs, &mut wp, &mut ac).unwrap();
    let step_ms = t1.elapsed().as_secs_f64() * 1e3;
    let after_step = anon_bytes();
    let mapped = std::fs::metadata(dir.join("model.safetensors")).unwrap().len() as f64;
    let scratch = eng.scratch_bytes();
    let grown = after_step.saturating_sub(before);
    eprintln!(
        "small q8_0 ({:.0} MB file, {}): open {open_ms:.0} ms, first step {step_ms:.0} ms; anonymous RSS +{:.1} MB after open, +{:.1} MB after the first step; scratch {:.1} MB (+{:.0} MB slack allowed)",
        mapped / 1e6,
        eng.describe(),
        after_open.saturating_sub(before) as f64 / 1e6,
        grown as f64 / 1e6,
        scratch as f64 / 1e6,
        SLACK as f64 / 1e6
    );
    assert!(ac.iter().all(|v| v.is_finite()));
    assert!(grown <= scratch + SLACK, "anonymous memory grew by {grown} bytes > scratch {scratch} + slack {SLACK}");
}
