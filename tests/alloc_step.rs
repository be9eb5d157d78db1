//! After the first step, nothing allocates on the heap: a counting global allocator watches a
//! planner thread (frames that need resizing) beside a control thread acting with both explicit
//! noise and seeded noise, and then full steps.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use ftact_model::image::{Frame, PixelFormat};
use ftact_runtime::engine::{Engine, Observation, Options};

#[path = "common/counting.rs"]
mod counting;
use counting::{ALLOCS, COUNTING};

#[global_allocator]
static GLOBAL: counting::Counting = counting::Counting;

#[test]
fn steps_allocate_nothing_after_the_first() {
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bf16_hub_cfg5_gqa3_2img_timmvar/model");
    let eng = Engine::open(&fx, &Options { plan_threads: 2, act_threads: 2, ..Options::default() }).unwrap();
    let c = eng.config().clone();
    let a = c.ftact.action.clone().unwrap();
    let (k6, ha) = (c.ftact.plan.spatial_tokens * 6, a.horizon * a.action_dim);
    // 320×200 BGRA frames with padded rows: every plan resizes them
    let (w, h) = (320usize, 200usize);
    let stride = w * 4 + 16;
    let img: Vec<u8> = (0..stride * h).map(|i| (i * 131 % 253) as u8).collect();
    let img2: Vec<u8> = img.iter().map(|&v| v ^ 0x5a).collect();
    let fr = vec![Frame { data: &img, width: w, height: h, stride, format: PixelFormat::Bgra8 }; c.n_images()];
    let fr2 = vec![Frame { data: &img2, width: w, height: h, stride, format: PixelFormat::Bgra8 }; c.n_images()];
    let state: Vec<f32> = (0..a.action_dim).map(|i| i as f32 * 0.1).collect();
    let noise: Vec<f32> = (0..ha).map(|i| (i as f32 * 0.37).sin()).collect();
    eng.set_instruction_ids(&[20, 21, 22]).unwrap();
    let (mut wp, mut ac) = (vec![0f32; k6], vec![0f32; ha]);
    let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: 9, ctrl_freq: None };
    eng.step(&obs, &mut wp, &mut ac).unwrap(); // warm-up
    let go = AtomicBool::new(false);
    let ready = AtomicUsize::new(0);
    std::thread::scope(|s| {
        s.spawn(|| {
            ready.fetch_add(1, Ordering::SeqCst);
            while !go.load(Ordering::SeqCst) {
                std::hint::spin_loop();
            }
            for i in 0..4 {
                let o = Observation { images: if i % 2 == 0 { &fr2 } else { &fr }, ..obs };
                eng.plan(&o).unwrap();
            }
        });
        while ready.load(Ordering::SeqCst) == 0 {
            std::hint::spin_loop();
        }
        COUNTING.store(true, Ordering::SeqCst);
        go.store(true, Ordering::SeqCst);
        for i in 0..6 {
            let o = if i % 2 == 0 { Observation { noise: Some(&noise), ..obs } } else { Observation { seed: i, ..obs } };
            eng.act(&o, &mut wp, &mut ac).unwrap();
        }
    });
    for i in 0..2 {
        eng.step(&Observation { seed: i, ..obs }, &mut wp, &mut ac).unwrap();
    }
    COUNTING.store(false, Ordering::SeqCst);
    let n = ALLOCS.load(Ordering::SeqCst);
    eprintln!("heap allocations during 4 plans beside 6 acts, then 2 steps: {n}");
    assert_eq!(n, 0);
}
