//! tests/alloc_step.rs on a converted model: after the first step, q8_0 and f16 models allocate
//! nothing on the heap either (the q8_0 kernels keep everything in registers and on the stack).

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;

use ftact_model::image::{Frame, PixelFormat};
use ftact_offline::convert::{self, Target};
use ftact_runtime::engine::{Engine, Observation, Options};

#[path = "common/counting.rs"]
mod counting;
use counting::{ALLOCS, COUNTING};

#[global_allocator]
static GLOBAL: counting::Counting = counting::Counting;

#[test]
fn quantized_steps_allocate_nothing_after_the_first() {
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bf16_hub_cfg5_gqa3_2img_timmvar/model");
    for t in [Target::Q8_0, Target::F16] {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("quant-alloc-{}-{}", t.name(), std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        convert::convert(&fx, &dir, t, |_, _| {}).unwrap();
        let eng = Engine::open(&dir, &Options { plan_threads: 2, act_threads: 2, ..Options::default() }).unwrap();
        let c = eng.config().clone();
        let a = c.ftact.action.clone().unwrap();
        let (w, h) = (320usize, 200usize);
        let img: Vec<u8> = (0..w * h * 3).map(|i| (i * 131 % 253) as u8).collect();
        let fr = vec![Frame { data: &img, width: w, height: h, stride: 0, format: PixelFormat::Rgb8 }; c.n_images()];
        let state: Vec<f32> = (0..a.action_dim).map(|i| i as f32 * 0.1).collect();
        eng.set_instruction_ids(&[20, 21, 22]).unwrap();
        let (mut wp, mut ac) = (vec![0f32; c.ftact.plan.spatial_tokens * 6], vec![0f32; a.horizon * a.action_dim]);
        let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: 9, ctrl_freq: None };
        eng.step(&obs, &mut wp, &mut ac).unwrap(); // warm-up
        ALLOCS.store(0, Ordering::SeqCst);
        COUNTING.store(true, Ordering::SeqCst);
        for i in 0..3 {
            eng.step(&Observation { seed: i, ..obs }, &mut wp, &mut ac).unwrap();
        }
        COUNTING.store(false, Ordering::SeqCst);
        let n = ALLOCS.load(Ordering::SeqCst);
        eprintln!("{}: heap allocations during 3 steps after the first: {n} ({})", t.name(), eng.describe());
        assert_eq!(n, 0, "{}", t.name());
        drop(eng);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
