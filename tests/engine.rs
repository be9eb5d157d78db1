//! The step API's contract (DESIGN §4 semantics): readiness, argument checks that leave outputs
//! and the published plan untouched, determinism, and the dual-rate plan/act hand-off.

mod common;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};

use ftact_model::error::ModelError;
use ftact_model::image::{Frame, PixelFormat};
use ftact_model::store;
use ftact_runtime::engine::{Engine, Observation, Options};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

struct Fx {
    eng: Engine,
    frames: Vec<Vec<u8>>, // model-resolution RGB frames from the fixture
    h: usize,
    w: usize,
    instr: Vec<i64>,
    state: Vec<f32>,
    k6: usize,
    ha: usize,
}

fn open(name: &str, threads: usize) -> Fx {
    let fx = fixture(name);
    let eng = Engine::open(&fx.join("model"), &Options { plan_threads: threads, act_threads: threads, ..Options::default() }).unwrap();
    let inp = store::open_file(&fx.join("inputs.safetensors")).unwrap();
    let (shape, px) = inp.read_u8("image").unwrap().unwrap();
    let (n, h, w) = if shape.len() == 3 { (1, shape[0], shape[1]) } else { (shape[0], shape[1], shape[2]) };
    let frames = (0..n).map(|i| px[i * h * w * 3..(i + 1) * h * w * 3].to_vec()).collect();
    let (_, instr) = inp.read_i64("instruction_ids").unwrap().unwrap();
    let (_, state) = inp.read_f32("state").unwrap().unwrap();
    let c = eng.config();
    let a = c.ftact.action.as_ref().unwrap();
    let (k6, ha) = (c.ftact.plan.spatial_tokens * 6, a.horizon * a.action_dim);
    Fx { eng, frames, h, w, instr, state, k6, ha }
}

impl Fx {
    fn frames<'a>(&self, imgs: &'a [Vec<u8>]) -> Vec<Frame<'a>> {
        imgs.iter().map(|d| Frame { data: d, width: self.w, height: self.h, stride: 0, format: PixelFormat::Rgb8 }).collect()
    }
    /// the fixture's frames with every pixel value changed (a different scene)
    fn other(&self) -> Vec<Vec<u8>> {
        self.frames.iter().map(|f| f.iter().map(|&v| 255 - v).collect()).collect()
    }
}

const NAME: &str = "f32_hub_cfg4_gqa2_1img";

#[test]
fn readiness_rules() {
    let f = open(NAME, 1);
    let fr = f.frames(&f.frames);
    let obs = Observation { images: &fr, state: &f.state, action_mask: None, noise: None, seed: 1, ctrl_freq: None };
    let (mut wp, mut ac) = (vec![7f32; f.k6], vec![7f32; f.ha]);
    assert!(matches!(f.eng.plan(&obs), Err(ModelError::NotReady { .. })), "plan before any instruction");
    assert!(matches!(f.eng.act(&obs, &mut wp, &mut ac), Err(ModelError::NotReady { .. })), "act before any plan");
    f.eng.set_instruction_ids(&f.instr).unwrap();
    assert!(matches!(f.eng.act(&obs, &mut wp, &mut ac), Err(ModelError::NotReady { .. })));
    f.eng.plan(&obs).unwrap();
    let i1 = f.eng.act(&obs, &mut wp, &mut ac).unwrap();
    assert_eq!(i1.plan_seq, 1);
    // a new instruction invalidates the published plan until a plan for it completes
    f.eng.set_instruction_ids(&f.instr[..1]).unwrap();
    let (mut wp2, mut ac2) = (vec![7f32; f.k6], vec![7f32; f.ha]);
    assert!(matches!(f.eng.act(&obs, &mut wp2, &mut ac2), Err(ModelError::NotReady { .. })));
    assert!(wp2.iter().chain(&ac2).all(|&v| v == 7.0), "outputs written on failure");
    f.eng.plan(&obs).unwrap();
    assert_eq!(f.eng.act(&obs, &mut wp2, &mut ac2).unwrap().plan_seq, 2);
}

#[test]
fn bad_arguments_leave_outputs_and_plan_untouched() {
    let f = open(NAME, 1);
    let fr = f.frames(&f.frames);
    f.eng.set_instruction_ids(&f.instr).unwrap();
    let good = Observation { images: &fr, state: &f.state, action_mask: None, noise: None, seed: 3, ctrl_freq: None };
    let (mut wp0, mut ac0) = (vec![0f32; f.k6], vec![0f32; f.ha]);
    f.eng.step(&good, &mut wp0, &mut ac0).unwrap();
    let nan_state: Vec<f32> = f.state.iter().enumerate().map(|(i, &v)| if i == 1 { f32::NAN } else { v }).collect();
    let short_state = &f.state[1..];
    let inf_mask = vec![f32::INFINITY; f.state.len()];
    let short_noise = vec![0f32; f.ha - 1];
    let nan_noise = vec![f32::NAN; f.ha];
    let small = vec![0u8; 10];
    let tiny = [Frame { data: &small, width: 2, height: 2, stride: 0, format: PixelFormat::Rgb8 }];
    let two: Vec<Frame> = fr.iter().chain(fr.iter()).copied().collect();
    let cases: Vec<(Observation, usize, usize, &str)> = vec![
        (Observation { state: &nan_state, ..good }, f.k6, f.ha, "state[1] is NaN"),
        (Observation { state: short_state, ..good }, f.k6, f.ha, "state has"),
        (Observation { action_mask: Some(&inf_mask), ..good }, f.k6, f.ha, "action_mask[0] is inf"),
        (Observation { noise: Some(&short_noise), ..good }, f.k6, f.ha, "noise has"),
        (Observation { noise: Some(&nan_noise), ..good }, f.k6, f.ha, "noise[0] is NaN"),
        (Observation { ctrl_freq: Some(f32::NAN), ..good }, f.k6, f.ha, "ctrl_freq"),
        (good, f.k6 - 1, f.ha, "waypoints: buffer holds"),
        (good, f.k6, f.ha - 1, "actions: buffer holds"),
        (Observation { images: &tiny, ..good }, f.k6, f.ha, "frame 0"),
        (Observation { images: &two, ..good }, f.k6, f.ha, "2 images given"),
    ];
    for (obs, nw, na, needle) in cases {
        for call in ["step", "act"] {
            if call == "act" && (needle.starts_with("frame") || needle.contains("images given")) {
                continue; // act does not read frames
            }
            let (mut wp, mut ac) = (vec![7f32; nw], vec![7f32; na]);
            let r = if call == "step" { f.eng.step(&obs, &mut wp, &mut ac) } else { f.eng.act(&obs, &mut wp, &mut ac) };
            let e = r.expect_err(needle).to_string();
            assert!(e.contains(needle), "{call}: `{e}` does not mention `{needle}`");
            assert!(wp.iter().chain(&ac).all(|&v| v == 7.0), "{call}: outputs written on failure ({needle})");
        }
    }
    // the published plan is still the first one, and gives the same result
    let (mut wp, mut ac) = (vec![0f32; f.k6], vec![0f32; f.ha]);
    let info = f.eng.act(&good, &mut wp, &mut ac).unwrap();
    assert_eq!(info.plan_seq, 1);
    assert_eq!((wp, ac), (wp0, ac0));
}

#[test]
fn same_inputs_same_bits_and_seed_matters() {
    let f = open(NAME, 2);
    let g = open(NAME, 1);
    let fr = f.frames(&f.frames);
    for e in [&f.eng, &g.eng] {
        e.set_instruction_ids(&f.instr).unwrap();
    }
    let obs = Observation { images: &fr, state: &f.state, action_mask: None, noise: None, seed: 42, ctrl_freq: None };
    let run = |e: &Engine, o: &Observation| {
        let (mut wp, mut ac) = (vec![0f32; f.k6], vec![0f32; f.ha]);
        e.step(o, &mut wp, &mut ac).unwrap();
        (wp, ac)
    };
    let a = run(&f.eng, &obs);
    assert_eq!(a, run(&f.eng, &obs), "same engine, same inputs");
    assert_eq!(a, run(&g.eng, &obs), "1 thread vs 2 threads");
    let b = run(&f.eng, &Observation { seed: 43, ..obs });
    assert_eq!(a.0, b.0, "waypoints do not depend on the seed");
    assert_ne!(a.1, b.1, "actions depend on the seed");
    // seed 42 equals the DESIGN §1.4 noise passed explicitly
    let a_cfg = f.eng.config().ftact.action.clone().unwrap();
    let mut noise = vec![0f32; a_cfg.horizon * a_cfg.action_dim];
    ftact_model::rng::Xoshiro256::seeded(42).normals(&mut noise);
    assert_eq!(a, run(&f.eng, &Observation { noise: Some(&noise), ..obs }));
    // ctrl_freq override changes the actions; 0 means the default
    let c = run(&f.eng, &Observation { ctrl_freq: Some(a_cfg.ctrl_freq * 2.0), ..obs });
    assert_ne!(a.1, c.1);
    assert_eq!(a, run(&f.eng, &Observation { ctrl_freq: Some(0.0), ..obs }));
}

#[test]
fn dual_rate_plan_beside_act() {
    let f = open(NAME, 1);
    let fa = f.frames.clone();
    let fb = f.other();
    f.eng.set_instruction_ids(&f.instr).unwrap();
    let noise: Vec<f32> = (0..f.ha).map(|i| ((i * 7919) % 13) as f32 / 6.5 - 1.0).collect();
    // reference results of each plan, one after the other
    let reference = |imgs: &[Vec<u8>]| {
        let fr = f.frames(imgs);
        let obs = Observation { images: &fr, state: &f.state, action_mask: None, noise: Some(&noise), seed: 0, ctrl_freq: None };
        let (mut wp, mut ac) = (vec![0f32; f.k6], vec![0f32; f.ha]);
        f.eng.step(&obs, &mut wp, &mut ac).unwrap();
        (wp, ac)
    };
    let ra = reference(&fa);
    let rb = reference(&fb);
    assert_ne!(ra, rb, "the two frames must give different plans");
    let stop = AtomicBool::new(false);
    let plans = AtomicU64::new(0);
    std::thread::scope(|s| {
        s.spawn(|| {
            for i in 0..8 {
                let imgs = if i % 2 == 0 { &fa } else { &fb };
                let fr = f.frames(imgs);
                let obs = Observation { images: &fr, state: &f.state, action_mask: None, noise: None, seed: 0, ctrl_freq: None };
                f.eng.plan(&obs).unwrap();
                plans.fetch_add(1, Ordering::SeqCst);
            }
            stop.store(true, Ordering::SeqCst);
        });
        let fr = f.frames(&fa);
        let obs = Observation { images: &fr, state: &f.state, action_mask: None, noise: Some(&noise), seed: 0, ctrl_freq: None };
        let (mut last, mut acts, mut seen_a, mut seen_b) = (0u64, 0, false, false);
        while !stop.load(Ordering::SeqCst) || acts < 4 {
            let (mut wp, mut ac) = (vec![0f32; f.k6], vec![0f32; f.ha]);
            let info = f.eng.act(&obs, &mut wp, &mut ac).unwrap();
            assert!(info.plan_seq >= last, "plan_seq went back from {last} to {}", info.plan_seq);
            last = info.plan_seq;
            let got = (wp, ac);
            if got == ra {
                seen_a = true;
            } else if got == rb {
                seen_b = true;
            } else {
                panic!("act {acts} (plan {}) equals neither plan's result bit for bit", info.plan_seq);
            }
            acts += 1;
        }
        eprintln!("{acts} acts beside {} plans; saw plan A: {seen_a}, plan B: {seen_b}; last plan_seq {last}", plans.load(Ordering::SeqCst));
    });
}

#[test]
fn acts_complete_while_a_plan_is_parked() {
    let mut f = open(NAME, 1);
    let (park_tx, park_rx) = mpsc::channel::<()>();
    let (parked_tx, parked_rx) = mpsc::channel::<()>();
    let armed = Arc::new(AtomicBool::new(false));
    let park_rx = Mutex::new(park_rx);
    let parked_tx = Mutex::new(parked_tx);
    let a2 = armed.clone();
    f.eng.set_stage_hook(Some(Box::new(move |stage| {
        if stage == "latents" && a2.load(Ordering::SeqCst) {
            parked_tx.lock().unwrap().send(()).unwrap();
            park_rx.lock().unwrap().recv().unwrap(); // held here until the test releases it
        }
    })));
    let fb = f.other();
    f.eng.set_instruction_ids(&f.instr).unwrap();
    let fr = f.frames(&f.frames);
    let obs = Observation { images: &fr, state: &f.state, action_mask: None, noise: None, seed: 5, ctrl_freq: None };
    f.eng.plan(&obs).unwrap();
    armed.store(true, Ordering::SeqCst);
    std::thread::scope(|s| {
        let h = s.spawn(|| {
            let frb = f.frames(&fb);
            f.eng.plan(&Observation { images: &frb, ..obs }).unwrap();
        });
        parked_rx.recv().unwrap(); // the second plan is now parked after its latent steps
        for _ in 0..3 {
            let (mut wp, mut ac) = (vec![0f32; f.k6], vec![0f32; f.ha]);
            let info = f.eng.act(&obs, &mut wp, &mut ac).unwrap();
            assert_eq!(info.plan_seq, 1, "act must use the completed plan, not the parked one");
        }
        // a second plan on the same engine meanwhile is the caller's error: Busy, not a wait
        assert!(matches!(f.eng.plan(&obs), Err(ModelError::Busy { .. })));
        park_tx.send(()).unwrap();
        h.join().unwrap();
    });
    let (mut wp, mut ac) = (vec![0f32; f.k6], vec![0f32; f.ha]);
    assert_eq!(f.eng.act(&obs, &mut wp, &mut ac).unwrap().plan_seq, 2);
}

/// Overwrites every value of one F32 tensor of a single-file model with `v`.
fn poison(model: &Path, tensor: &str, v: f32) {
    let p = model.join("model.safetensors");
    let mut b = std::fs::read(&p).unwrap();
    let hlen = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let h: serde_json::Value = serde_json::from_slice(&b[8..8 + hlen]).unwrap();
    let o = h[tensor]["data_offsets"].as_array().unwrap();
    let (s, e) = (o[0].as_u64().unwrap() as usize, o[1].as_u64().unwrap() as usize);
    for c in b[8 + hlen + s..8 + hlen + e].chunks_exact_mut(4) {
        c.copy_from_slice(&v.to_le_bytes());
    }
    std::fs::write(&p, b).unwrap();
}

#[test]
fn non_finite_results_are_an_error_and_never_written() {
    for (tensor, stage) in [("plan.waypoint_head.fc2.bias", "plan"), ("action.model.final_layer.ffn_final.fc2.bias", "act")] {
        let d = common::tiny_model("poison", ftact_quant::WType::F32);
        poison(&d, tensor, f32::NAN);
        let eng = Engine::open(&d, &Options::default()).unwrap();
        eng.set_instruction_ids(&[20, 21]).unwrap();
        let img = vec![100u8; 56 * 56 * 3];
        let fr = [Frame { data: &img, width: 56, height: 56, stride: 0, format: PixelFormat::Rgb8 }];
        let state = vec![0f32; 7];
        let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: 0, ctrl_freq: None };
        let (mut wp, mut ac) = (vec![7f32; 30], vec![7f32; 56]);
        let e = eng.step(&obs, &mut wp, &mut ac).unwrap_err();
        assert!(matches!(e, ModelError::Numeric { .. }), "{stage}: {e}");
        assert!(wp.iter().chain(&ac).all(|&v| v == 7.0), "{stage}: outputs written");
        if stage == "act" {
            // the plan itself is fine; the failed step did not publish it, so act is not ready
            assert!(matches!(eng.act(&obs, &mut wp, &mut ac), Err(ModelError::NotReady { .. })));
            eng.plan(&obs).unwrap();
            assert!(matches!(eng.act(&obs, &mut wp, &mut ac), Err(ModelError::Numeric { .. })));
            assert!(wp.iter().chain(&ac).all(|&v| v == 7.0));
        } else {
            assert!(matches!(eng.plan(&obs), Err(ModelError::Numeric { .. })));
        }
    }
}
