//! The few-step samplers (model/src/sampler.rs) against diffusers 0.42 in float64, and the seeded
//! generator (model/src/rng.rs) against an independent numpy implementation of DESIGN §1.4; both
//! references are in tests/fixtures/samplers, from tools/reference/gen_samplers.py.
//!
//! Sampler parity: every case runs diffusers' scheduler on a fixed x_0 with the model function
//! `f32(mix·x_j + scale·tanh(0.7·x_j + 0.001·t·cos(j)) + bias·sin(j))`, which this test computes
//! the same way (f64, rounded to f32 as the action model's outputs are); every intermediate sample
//! must be within relative L2 1e-5 and the timesteps exact.
//!
//! The device sampler (`sampler.wgsl`'s `sampler_step`, f32 arithmetic, the coefficients of
//! `Sampler::device_step`) runs the same cases on the GPU (llvmpipe in CI) against the same
//! references and tolerance (f32 arithmetic with x − σ·m evaluated as (x − m) + (1 − σ)·m: the
//! direct form loses up to 2.6e-4 to cancellation in the near-noise epsilon cases).
//!
//! The generator is single-threaded, so "every thread count" holds trivially: a sampler run and
//! the noise it starts from depend only on (config, seed), never on threads.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ftact_model::config::{BetaSchedule, Prediction, SamplerConfig, SamplerKind};
use ftact_model::rng::Xoshiro256;
use ftact_model::sampler::Sampler;
use ftact_model::ModelError;
use serde_json::Value;

const TOL: f64 = 1e-5;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/samplers")
}

/// A tensor of the fixture: shape and f64 values (F64 or F32), or the raw F32 bits.
struct T {
    shape: Vec<usize>,
    f64s: Vec<f64>,
    f32_bits: Option<Vec<u32>>,
}

/// A small safetensors reader for F64 and F32 tensors (the model store reads F32 only).
fn load(path: &Path) -> BTreeMap<String, T> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e} (run tools/reference/gen_samplers.py)", path.display()));
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let h: Value = serde_json::from_slice(&b[8..8 + n]).expect("safetensors header");
    let data = &b[8 + n..];
    let mut out = BTreeMap::new();
    for (k, v) in h.as_object().unwrap() {
        if k == "__metadata__" {
            continue;
        }
        let shape: Vec<usize> = v["shape"].as_array().unwrap().iter().map(|d| d.as_u64().unwrap() as usize).collect();
        let o = v["data_offsets"].as_array().unwrap();
        let bytes = &data[o[0].as_u64().unwrap() as usize..o[1].as_u64().unwrap() as usize];
        let t = match v["dtype"].as_str().unwrap() {
            "F64" => T { shape, f64s: bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(), f32_bits: None },
            "F32" => {
                let bits: Vec<u32> = bytes.chunks_exact(4).map(|c| u32::from_le_bytes(c.try_into().unwrap())).collect();
                T { shape, f64s: bits.iter().map(|&u| f32::from_bits(u) as f64).collect(), f32_bits: Some(bits) }
            }
            d => panic!("{k}: unexpected dtype {d}"),
        };
        out.insert(k.clone(), t);
    }
    out
}

fn meta() -> Value {
    let p = dir().join("cases.json");
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).expect("cases.json")
}

fn cfg_of(c: &Value) -> SamplerConfig {
    SamplerConfig {
        kind: match c["kind"].as_str().unwrap() {
            "dpmsolver++" => SamplerKind::DpmSolverPP,
            "ddim" => SamplerKind::Ddim,
            "flow_euler" => SamplerKind::FlowEuler,
            k => panic!("kind {k}"),
        },
        steps: c["steps"].as_u64().unwrap() as usize,
        train_timesteps: c["train_timesteps"].as_u64().unwrap() as usize,
        beta_schedule: match c["beta_schedule"].as_str().unwrap() {
            "squaredcos_cap_v2" => BetaSchedule::SquaredCosCapV2,
            "linear" => BetaSchedule::Linear,
            "scaled_linear" => BetaSchedule::ScaledLinear,
            b => panic!("beta_schedule {b}"),
        },
        prediction: match c["prediction"].as_str().unwrap() {
            "sample" => Prediction::Sample,
            "epsilon" => Prediction::Epsilon,
            "velocity" => Prediction::Velocity,
            p => panic!("prediction {p}"),
        },
        clip_sample: c["clip_sample"].as_bool().unwrap(),
    }
}

/// (mix, scale, bias) of the model function.
#[derive(Clone, Copy)]
struct Fun {
    mix: f64,
    scale: f64,
    bias: f64,
}

/// The generator's model function (gen_samplers.py `model_fn`), f64 then f32.
fn model_fn(x: &[f32], t: f64, f: Fun, out: &mut [f32]) {
    for (j, (o, &xv)) in out.iter_mut().zip(x).enumerate() {
        let jf = j as f64;
        let xv = xv as f64;
        *o = (f.mix * xv + f.scale * (0.7 * xv + 0.001 * t * jf.cos()).tanh() + f.bias * jf.sin()) as f32;
    }
}

fn rel_l2(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y) * (x as f64 - y)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den.max(1e-300)).sqrt()
}

/// Runs a sampler from x0 with the model function; returns every intermediate sample [S+1][len].
/// `forget_history` calls reset() before every step (so every dpmsolver++ step is first order).
fn run(s: &mut Sampler, x0: &[f32], f: Fun, forget_history: bool) -> Vec<Vec<f32>> {
    let mut x = x0.to_vec();
    let mut m = vec![0f32; x.len()];
    let mut rows = vec![x.clone()];
    s.reset();
    for i in 0..s.steps() {
        model_fn(&x, s.timestep(i), f, &mut m);
        if forget_history {
            s.reset();
        }
        s.step(i, &m, &mut x);
        rows.push(x.clone());
    }
    rows
}

struct Case {
    name: String,
    c: Value,
    f: Fun,
    x: Vec<f64>, // f64 [S+1, len]
    ts: Vec<f64>,
}

fn cases() -> (usize, Vec<Case>) {
    let m = meta();
    let t = load(&dir().join("expected.safetensors"));
    let len = m["len"].as_u64().unwrap() as usize;
    let mut out = Vec::new();
    for c in m["cases"].as_array().unwrap() {
        let name = c["name"].as_str().unwrap().to_string();
        let x = &t[&format!("{name}.sampler_x")];
        let s = c["steps"].as_u64().unwrap() as usize;
        assert_eq!(x.shape, vec![s + 1, len], "{name}");
        out.push(Case {
            name: name.clone(),
            c: c.clone(),
            f: Fun { mix: c["mix"].as_f64().unwrap(), scale: c["scale"].as_f64().unwrap(), bias: c["bias"].as_f64().unwrap() },
            x: x.f64s.clone(),
            ts: t[&format!("{name}.sampler_timesteps")].f64s.clone(),
        });
    }
    (len, out)
}

#[test]
fn samplers_match_diffusers_step_for_step() {
    let (len, cases) = cases();
    assert!(cases.len() >= 40, "{} cases", cases.len());
    let mut worst_all = 0f64;
    let mut failed = Vec::new();
    for k in &cases {
        let cfg = cfg_of(&k.c);
        let mut s = Sampler::new(&cfg, len).unwrap_or_else(|e| panic!("{}: {e}", k.name));
        assert_eq!(s.steps(), cfg.steps, "{}", k.name);
        assert_eq!(s.timesteps(), &k.ts[..], "{}: timesteps", k.name);
        let x0: Vec<f32> = k.x[..len].iter().map(|&v| v as f32).collect();
        assert!(x0.iter().zip(&k.x[..len]).all(|(&a, &b)| a as f64 == b), "x_0 is f32-exact");
        let rows = run(&mut s, &x0, k.f, false);
        let mut worst = (0f64, 0usize);
        for (i, r) in rows.iter().enumerate().skip(1) {
            let e = rel_l2(r, &k.x[i * len..(i + 1) * len]);
            assert!(e.is_finite(), "{} step {i}: {e}", k.name);
            if e > worst.0 {
                worst = (e, i);
            }
        }
        println!("{:38} worst rel L2 {:.2e} (sample {} of {})", k.name, worst.0, worst.1, cfg.steps);
        if worst.0 > TOL {
            failed.push(format!("{}: intermediate sample {} off by rel L2 {:.3e} > {TOL}", k.name, worst.1, worst.0));
        }
        worst_all = worst_all.max(worst.0);
        // a second run after reset() gives the same bits (history cleared, nothing carried over)
        let again = run(&mut s, &x0, k.f, false);
        assert!(rows.iter().flatten().zip(again.iter().flatten()).all(|(a, b)| a.to_bits() == b.to_bits()), "{}: rerun differs", k.name);
    }
    println!("worst over all cases: {worst_all:.2e}");
    assert!(failed.is_empty(), "{}", failed.join("\n"));
}

#[test]
fn device_sampler_matches_diffusers_step_for_step() {
    use ftact_gpu::SamplerStep;
    let Some(ctx) = common::gpu_context() else { return };
    let (len, cases) = cases();
    let t = |l: &str| ctx.tensor(l, len).unwrap();
    let (x, out) = (t("x"), t("out"));
    let hist = ctx.tensor("hist", len).unwrap();
    let rb = ctx.readback(&x, len).unwrap();
    let mut failed = Vec::new();
    let mut worst_all = 0f64;
    for k in &cases {
        let cfg = cfg_of(&k.c);
        let s = Sampler::new(&cfg, len).unwrap_or_else(|e| panic!("{}: {e}", k.name));
        let ops: Vec<_> = (0..s.steps())
            .map(|i| {
                let (kind, eps, clip, c) = s.device_step(i);
                ctx.sampler_step_op(&x, &out, &hist, len, SamplerStep { kind, eps, clip, c }).unwrap()
            })
            .collect();
        let mut xh: Vec<f32> = k.x[..len].iter().map(|&v| v as f32).collect();
        let mut m = vec![0f32; len];
        ctx.write(&x, &xh).unwrap();
        let mut worst = (0f64, 0usize);
        for (i, op) in ops.iter().enumerate() {
            model_fn(&xh, s.timestep(i), k.f, &mut m);
            ctx.write(&out, &m).unwrap();
            ctx.run_and_read(&[op], &mut [(&rb, &mut xh[..])]).unwrap();
            let e = rel_l2(&xh, &k.x[(i + 1) * len..(i + 2) * len]);
            if e.is_nan() || e > worst.0 {
                worst = (e, i + 1);
            }
        }
        println!("{:38} device: worst rel L2 {:.2e} (sample {} of {})", k.name, worst.0, worst.1, cfg.steps);
        if worst.0.is_nan() || worst.0 > TOL {
            failed.push(format!("{}: device sample {} off by rel L2 {:.3e} > {TOL}", k.name, worst.1, worst.0));
        }
        worst_all = worst_all.max(worst.0);
    }
    println!("device sampler, worst over all {} cases: {worst_all:.2e}", cases.len());
    assert!(failed.is_empty(), "{}", failed.join("\n"));
}

#[test]
fn named_schedules_are_exact() {
    let rdt = SamplerConfig {
        kind: SamplerKind::DpmSolverPP,
        steps: 5,
        train_timesteps: 1000,
        beta_schedule: BetaSchedule::SquaredCosCapV2,
        prediction: Prediction::Sample,
        clip_sample: false,
    };
    assert_eq!(Sampler::new(&rdt, 8).unwrap().timesteps(), &[999.0, 799.0, 599.0, 400.0, 200.0]);
    let dit = SamplerConfig { kind: SamplerKind::Ddim, steps: 8, train_timesteps: 100, prediction: Prediction::Epsilon, clip_sample: true, ..rdt.clone() };
    assert_eq!(Sampler::new(&dit, 8).unwrap().timesteps(), &[84.0, 72.0, 60.0, 48.0, 36.0, 24.0, 12.0, 0.0]);
    let flow = SamplerConfig { kind: SamplerKind::FlowEuler, steps: 3, train_timesteps: 1000, prediction: Prediction::Velocity, ..rdt };
    // σ = [1, f32(0.5005), f32(0.001)]: fed as f32(σ·1000)
    assert_eq!(Sampler::new(&flow, 8).unwrap().timesteps(), &[1000.0, (0.5005f32 * 1000.0) as f64, (0.001f32 * 1000.0) as f64]);
    // the fixture agrees (gen_samplers.py asserts the same lists against diffusers)
    let (_, cases) = cases();
    let ts = |n: &str| cases.iter().find(|c| c.name == n).unwrap_or_else(|| panic!("{n}")).ts.clone();
    assert_eq!(ts("dpm_sample_cos_T1000_S5"), vec![999.0, 799.0, 599.0, 400.0, 200.0]);
    assert_eq!(ts("ddim_epsilon_cos_T100_S8_clip"), vec![84.0, 72.0, 60.0, 48.0, 36.0, 24.0, 12.0, 0.0]);
}

/// The parity test can fail: dropping the second-order update (reset before every step) or the
/// DDIM clip takes some intermediate sample well outside the tolerance.
#[test]
fn parity_is_sensitive_to_order_and_clipping() {
    let (len, cases) = cases();
    let mut order_checked = 0;
    let mut clip_checked = 0;
    for k in &cases {
        let mut cfg = cfg_of(&k.c);
        let x0: Vec<f32> = k.x[..len].iter().map(|&v| v as f32).collect();
        let worst = |rows: &[Vec<f32>]| (1..rows.len()).map(|i| rel_l2(&rows[i], &k.x[i * len..(i + 1) * len])).fold(0f64, f64::max);
        // An ε model with mix = 0 drives x to ~1e4 under squaredcos_cap_v2 (x0 = (x − σε)/α with
        // α ≈ 5e-5 at t = 999), where the second-order term is below the tolerance; the
        // `nearnoise` cases cover ε with that schedule instead.
        let blind = cfg.prediction == Prediction::Epsilon && cfg.beta_schedule == BetaSchedule::SquaredCosCapV2 && k.f.mix == 0.0;
        if cfg.kind == SamplerKind::DpmSolverPP && cfg.steps >= 4 && !blind {
            let mut s = Sampler::new(&cfg, len).unwrap();
            let e = worst(&run(&mut s, &x0, k.f, true));
            println!("{:40} first-order-only: worst rel L2 {e:.2e}", k.name);
            assert!(e > 1e3 * TOL, "{}: first-order-only run stays within {e:.2e}", k.name);
            order_checked += 1;
        }
        if cfg.clip_sample {
            let clipped: u64 = k.c["clipped"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).sum();
            assert!(clipped > 0, "{}: the fixture's clip never fired", k.name);
            cfg.clip_sample = false;
            let mut s = Sampler::new(&cfg, len).unwrap();
            let e = worst(&run(&mut s, &x0, k.f, false));
            println!("{:40} without clip: worst rel L2 {e:.2e}", k.name);
            assert!(e > 1e3 * TOL, "{}: unclipped run stays within {e:.2e} ({clipped} clipped elements)", k.name);
            clip_checked += 1;
        }
    }
    assert!(order_checked >= 12 && clip_checked >= 4, "{order_checked} / {clip_checked}");
}

#[test]
fn seeded_generator_matches_independent_implementation() {
    let m = meta();
    let t = load(&dir().join("expected.safetensors"));
    let seeds: Vec<u64> = m["rng_seeds"].as_array().unwrap().iter().map(|v| v.as_u64().expect("u64 seed")).collect();
    assert_eq!(seeds, vec![0, 1, 42, u64::MAX]);
    let counts: Vec<usize> = m["rng_counts"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    assert_eq!(counts, vec![1, 7, 64 * 128]);
    for (k, &seed) in seeds.iter().enumerate() {
        for &n in &counts {
            let want = t[&format!("rng.seed{k}.n{n}")].f32_bits.clone().expect("F32");
            assert_eq!(want.len(), n);
            let mut got = vec![0f32; n];
            Xoshiro256::seeded(seed).normals(&mut got);
            let bad = got.iter().zip(&want).position(|(g, w)| g.to_bits() != *w);
            assert!(bad.is_none(), "seed {seed} count {n}: element {:?} differs", bad.map(|i| (i, got[i], f32::from_bits(want[i]))));
            // same seed, same bits, every time
            let mut again = vec![0f32; n];
            Xoshiro256::seeded(seed).normals(&mut again);
            assert!(got.iter().zip(&again).all(|(a, b)| a.to_bits() == b.to_bits()));
        }
    }
    // sanity: the 8192 normals of seed 42 look standard normal
    let v = &t["rng.seed2.n8192"].f64s;
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / v.len() as f64;
    assert!(mean.abs() < 0.05 && (var - 1.0).abs() < 0.05, "mean {mean} var {var}");
}

fn field_of(r: Result<Sampler, ModelError>) -> (String, String) {
    match r {
        Err(e @ ModelError::Config { .. }) => {
            let msg = e.to_string();
            let ModelError::Config { field, .. } = e else { unreachable!() };
            (field, msg)
        }
        Err(e) => panic!("expected a config error, got {e}"),
        Ok(_) => panic!("expected an error"),
    }
}

#[test]
fn unusable_configs_are_clear_errors() {
    let base = SamplerConfig {
        kind: SamplerKind::DpmSolverPP,
        steps: 5,
        train_timesteps: 1000,
        beta_schedule: BetaSchedule::SquaredCosCapV2,
        prediction: Prediction::Sample,
        clip_sample: false,
    };
    let flow = SamplerConfig { kind: SamplerKind::FlowEuler, prediction: Prediction::Velocity, ..base.clone() };
    let ddim = SamplerConfig { kind: SamplerKind::Ddim, ..base.clone() };
    for c in [&base, &ddim, &flow] {
        let (f, msg) = field_of(Sampler::new(&SamplerConfig { steps: 0, ..c.clone() }, 16));
        assert_eq!(f, "action.sampler.steps", "{msg}");
        assert!(msg.contains("action.sampler.steps") && msg.contains("0 steps"), "{msg}");
        let (f, _) = field_of(Sampler::new(&SamplerConfig { train_timesteps: 0, ..c.clone() }, 16));
        assert_eq!(f, "action.sampler.train_timesteps");
    }
    for c in [&base, &ddim] {
        let (f, msg) = field_of(Sampler::new(&SamplerConfig { steps: 1001, ..c.clone() }, 16));
        assert_eq!(f, "action.sampler.steps", "{msg}");
        assert!(msg.contains("1001") && msg.contains("1000"), "{msg}");
    }
    // dpmsolver++'s linspace spacing repeats a timestep with steps == train_timesteps
    let (f, msg) = field_of(Sampler::new(&SamplerConfig { steps: 10, train_timesteps: 10, ..base.clone() }, 16));
    assert_eq!(f, "action.sampler.steps", "{msg}");
    assert!(Sampler::new(&SamplerConfig { steps: 9, train_timesteps: 10, ..base.clone() }, 16).is_ok());
    assert!(Sampler::new(&SamplerConfig { steps: 10, train_timesteps: 10, ..ddim.clone() }, 16).is_ok());
    assert!(Sampler::new(&SamplerConfig { steps: 1, train_timesteps: 1, ..base.clone() }, 16).is_ok());
    // prediction / clip combinations the samplers cannot run
    let (f, _) = field_of(Sampler::new(&SamplerConfig { prediction: Prediction::Velocity, ..base.clone() }, 16));
    assert_eq!(f, "action.sampler.prediction");
    let (f, _) = field_of(Sampler::new(&SamplerConfig { prediction: Prediction::Epsilon, ..flow.clone() }, 16));
    assert_eq!(f, "action.sampler.prediction");
    let (f, _) = field_of(Sampler::new(&SamplerConfig { clip_sample: true, ..base.clone() }, 16));
    assert_eq!(f, "action.sampler.clip_sample");
    let (f, _) = field_of(Sampler::new(&SamplerConfig { train_timesteps: usize::MAX, steps: 5, ..flow.clone() }, 16));
    assert_eq!(f, "action.sampler.train_timesteps");
    match Sampler::new(&base, 0) {
        Err(ModelError::Input { what }) => assert!(what.contains("empty"), "{what}"),
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("len 0 accepted"),
    }
}

#[test]
fn no_allocation_needed_after_new() {
    // bytes() covers the tables and the f64 history: [len] f64 for dpmsolver++, none otherwise
    let c = SamplerConfig {
        kind: SamplerKind::DpmSolverPP,
        steps: 5,
        train_timesteps: 1000,
        beta_schedule: BetaSchedule::SquaredCosCapV2,
        prediction: Prediction::Sample,
        clip_sample: false,
    };
    let s = Sampler::new(&c, 64 * 128).unwrap();
    assert!(s.bytes() >= 64 * 128 * 8 + 5 * 8, "{}", s.bytes());
    let d = Sampler::new(&SamplerConfig { kind: SamplerKind::Ddim, ..c }, 64 * 128).unwrap();
    assert!(d.bytes() < 1024, "{}", d.bytes());
}
