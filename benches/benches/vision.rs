//! Vision encoder of the `3b` preset (Qwen2.5-VL-3B's ViT: 1280 wide, 32 blocks) on one camera
//! frame: a 224×224 frame (no resize) and a 640×480 frame resized to 224×224, with bf16 weights
//! as the Hub checkpoint ships them. Reported next to faer's f32 matmul on the tower's dominant
//! shape (m = 256 patches, k = 1280, n = 3420) measured in the same run with the same threads,
//! as achieved GFLOP/s and their ratio.
//!
//! `cargo bench -p ftact-benches --bench vision` (FTACT_BENCH_THREADS overrides the thread count).
//! The random weights (1.3 GB) are written once under target/bench-models.

use ftact_benches::median;
use std::path::PathBuf;
use std::time::Instant;

use ftact_model::graph::{Graph, HostIo};
use ftact_model::image::{Frame, PixelFormat, Preprocessor};
use ftact_model::prompt::Grid;
use ftact_model::vision::VisionModel;
use ftact_model::{store, Config};
use ftact_quant::WType;
use ftact_runtime::exec::cpu::CpuExec;
use ftact_runtime::exec::Executor;

fn main() {
    let cfg = Config::parse(include_str!("../../presets/3b/config.json"), include_str!("../../presets/3b/ftact.json")).expect("3b preset");
    let threads = std::env::var("FTACT_BENCH_THREADS").ok().and_then(|s| s.parse().ok()).unwrap_or(0);
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/bench-models");
    std::fs::create_dir_all(&dir).expect("bench model dir");
    let path = dir.join("3b-visual-bf16.safetensors");
    if !path.exists() {
        eprintln!("writing random 3b vision weights to {} ...", path.display());
        ftact_offline::synth::write_filtered(&cfg, &path, 1, WType::BF16, |n| n.starts_with("visual."), |_, _| {}).expect("synth");
    }
    let st = store::open_file(&path).expect("open");
    let vis = VisionModel::load(&st, &cfg.vision).expect("load");
    let vc = &cfg.vision;
    let (oh, ow) = (cfg.ftact.image_height, cfg.ftact.image_width);
    let grid = Grid { t: 1, h: oh / vc.patch, w: ow / vc.patch };
    let mut g = Graph::new();
    let io = vis.build(&mut g, vc, &[grid]).expect("vision graph");
    let mut ex = CpuExec::new(g, threads).expect("compile");
    let t = ex.ctx().pool.n_threads();
    let mut pre = Preprocessor::new(1920, 1080, oh, ow, vc.patch, vc.merge, vc.temporal_patch);
    let n = io.n;

    // FLOPs of one forward: patch embed, per block qkv/proj/MLP + attention, merger.
    let (c, f, p) = (vc.hidden as f64, vc.ffn as f64, pre.row_len() as f64);
    let nn = n as f64;
    let per_block = 2.0 * nn * c * (3.0 * c + c + 3.0 * f);
    let flops = 2.0 * nn * p * c + vc.depth as f64 * per_block + 2.0 * (nn / 4.0) * (4.0 * c) * (4.0 * c + vc.out_hidden as f64);

    let frames: Vec<(&str, usize, usize)> = vec![("224x224 (no resize)", 224, 224), ("640x480 -> 224x224", 640, 480)];
    println!("vision encoder, 3b preset (bf16 weights), {t} thread(s), kernels: {}", ex.describe());
    println!("{:<22} {:>11} {:>11} {:>11} {:>9}", "frame", "preproc ms", "encoder ms", "total ms", "GFLOP/s");
    let mut enc_best = f64::MAX;
    for (name, w, h) in frames {
        let img: Vec<u8> = (0..w * h * 3).map(|i| ((i * 2654435761usize) >> 13) as u8).collect();
        let frame = Frame { data: &img, width: w, height: h, stride: 0, format: PixelFormat::Rgb8 };
        let (mut tp, mut te) = (Vec::new(), Vec::new());
        for rep in 0..4 {
            let t0 = Instant::now();
            pre.pixel_values(0, &frame, ex.f32_mut(io.pixel_values)).expect("preprocess");
            let t1 = Instant::now();
            ex.run(io.stage, &[], &[]).expect("forward");
            let t2 = Instant::now();
            if rep > 0 {
                tp.push((t1 - t0).as_secs_f64() * 1e3);
                te.push((t2 - t1).as_secs_f64() * 1e3);
            }
        }
        let (mp, me) = (median(tp), median(te));
        enc_best = enc_best.min(me);
        println!("{name:<22} {mp:>11.2} {me:>11.1} {:>11.1} {:>9.1}", mp + me, flops / (me * 1e-3) / 1e9);
    }

    // faer reference on the dominant shape, same threads.
    let (m, k, nf) = (n, vc.hidden, vc.ffn);
    let a = faer::Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j * 3) % 13) as f32 * 0.01);
    let b = faer::Mat::<f32>::from_fn(k, nf, |i, j| ((i * 5 + j) % 11) as f32 * 0.01);
    let mut cm = faer::Mat::<f32>::zeros(m, nf);
    let par = if t == 1 { faer::Par::Seq } else { faer::Par::rayon(t) };
    let mut times = Vec::new();
    for _ in 0..5 {
        let t0 = Instant::now();
        faer::linalg::matmul::matmul(cm.as_mut(), faer::Accum::Replace, a.as_ref(), b.as_ref(), 1.0f32, par);
        times.push(t0.elapsed().as_secs_f64());
    }
    let faer_gf = 2.0 * (m * k * nf) as f64 / median(times) / 1e9;
    let ours = flops / (enc_best * 1e-3) / 1e9;
    println!("faer f32 matmul {m}x{k}x{nf}: {faer_gf:.1} GFLOP/s; encoder / faer = {:.2}", ours / faer_gf);
}
