//! After warm-up, frame preprocessing (with a resize), the vision encoder and the plan path
//! (the planner's graph on the CPU executor: every stage) allocate nothing on the heap: a
//! counting global allocator watches later runs, on one thread and on three.

mod common;

use std::path::Path;
use std::sync::atomic::Ordering;

use ftact_model::graph::HostIo;
use ftact_model::image::{Frame, PixelFormat, Preprocessor};
use ftact_model::plan::{PlanGraph, Stages};
use ftact_model::prompt::{self, Grid};
use ftact_model::store;
use ftact_model::ModelDir;
use ftact_runtime::exec::cpu::CpuExec;
use ftact_runtime::exec::Executor;

#[path = "common/counting.rs"]
mod counting;
use counting::{ALLOCS, COUNTING};

#[global_allocator]
static GLOBAL: counting::Counting = counting::Counting;

#[test]
fn vision_and_plan_allocate_nothing_after_warm_up() {
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bf16_hub_cfg5_gqa3_2img_timmvar");
    let md = ModelDir::open(&fx.join("model")).unwrap();
    let model = md.model().unwrap();
    let cfg = &md.config;
    let inp = store::open_file(&fx.join("inputs.safetensors")).unwrap();
    let (_, mut pv) = inp.read_f32("pixel_values").unwrap().unwrap();
    let (_, g) = inp.read_i64("image_grid_thw").unwrap().unwrap();
    let (_, instr) = inp.read_i64("instruction_ids").unwrap().unwrap();
    let grids: Vec<Grid> = g.chunks(3).map(|r| Grid { t: r[0] as usize, h: r[1] as usize, w: r[2] as usize }).collect();
    for threads in [1, 3] {
        let (g, mut pg) = PlanGraph::build(&model, &grids, cfg.max_prompt_len(), Stages::ENGINE).unwrap();
        let mut ex = CpuExec::new(g, threads).unwrap();
        // as the engine does at open: the template's prefix, prefilled once
        let pf = pg.prefix.as_ref().expect("the fixture's template has tokens before its image");
        pg.prefix_inputs(&model, &mut ex);
        ex.run(pf.stage, &pg.params, &[]).unwrap();
        let v = pg.vision.as_ref().unwrap();
        let (vstage, vpix) = (v.stage, v.pixel_values);
        let stages = [pg.prefill, pg.latents_stage, pg.spatial_stage];
        let mut ids = Vec::with_capacity(cfg.max_prompt_len());
        let mut first = Vec::new();
        let vc = &cfg.vision;
        let (oh, ow) = (cfg.ftact.image_height, cfg.ftact.image_width);
        let mut pre = Preprocessor::new(1920, 1080, oh, ow, vc.patch, vc.merge, vc.temporal_patch);
        let per = pre.patches() * pre.row_len();
        // a BGRA frame of another size, with padded rows: resize + format conversion + stride
        let (fw, fh) = (150usize, 97usize);
        let stride = fw * 4 + 12;
        let bgra: Vec<u8> = (0..stride * fh).map(|i| (i * 31 % 251) as u8).collect();
        let frame = Frame { data: &bgra, width: fw, height: fh, stride, format: PixelFormat::Bgra8 };
        for run in 0..3 {
            COUNTING.store(run > 0, Ordering::SeqCst);
            for i in 0..grids.len() {
                pre.pixel_values(i, &frame, &mut pv[i * per..(i + 1) * per]).unwrap();
            }
            ex.f32_mut(vpix).copy_from_slice(&pv);
            ex.run(vstage, &pg.params, &[]).unwrap();
            prompt::build(cfg, &instr, &grids, &mut ids).unwrap();
            pg.inputs(&model, &ids, &grids, &mut ex).unwrap();
            for s in stages {
                ex.run(s, &pg.params, &[]).unwrap();
            }
            COUNTING.store(false, Ordering::SeqCst);
            let wp = ex.f32(pg.waypoints)[..cfg.ftact.plan.spatial_tokens * 6].to_vec();
            if run == 0 {
                first = wp;
            } else {
                assert_eq!(first, wp, "runs differ");
            }
        }
        let n = ALLOCS.swap(0, Ordering::SeqCst);
        eprintln!("{threads} thread(s): {n} heap allocations in 2 warm runs of preprocess + vision + plan");
        assert_eq!(n, 0);
    }
}
