//! GPU matmul / matvec throughput on the present adapter next to the CPU kernel in the same run,
//! at Qwen2.5-VL-3B shapes (k = 2048, n = 2048 / 11008, m = 1 and 256), every weight format.
//! `cargo bench -p ftact-gpu --bench gpu_matmul`; FTACT_BENCH_THREADS sets the CPU threads.
//! GB/s counts weights + x + y once per matmul.

use std::time::Instant;

use ftact_gpu::{GpuContext, GpuError, MatmulKernel};
use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{Kernels, WMat, WType};

/// Seconds per call of `f`, repeated until ~0.4 s have passed (at least twice, after one warm-up).
fn time(mut f: impl FnMut()) -> f64 {
    f();
    let t0 = Instant::now();
    let mut n = 0;
    while n < 2 || (t0.elapsed().as_secs_f64() < 0.4 && n < 200) {
        f();
        n += 1;
    }
    t0.elapsed().as_secs_f64() / n as f64
}

fn main() {
    let ctx = match GpuContext::new() {
        Ok(c) => c,
        Err(e @ GpuError::NoAdapter { .. }) => {
            println!("SKIPPED: no GPU adapter ({e})");
            return;
        }
        Err(e) => panic!("{e}"),
    };
    let threads =
        std::env::var("FTACT_BENCH_THREADS").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let pool = ThreadPool::new(threads);
    let cpu = Kernels::detect();
    println!("adapter: {}", ctx.report());
    println!("cpu: {} threads, {}", threads, cpu.describe());
    println!(
        "{:<6} {:>4} {:>6} {:>5} {:<16} {:>10} {:>9} {:>8} | {:>10} {:>9} {:>8}",
        "format", "m", "n", "k", "gpu kernel", "gpu ms", "GFLOP/s", "GB/s", "cpu ms", "GFLOP/s", "GB/s"
    );
    let k = 2048;
    for f in [WType::F32, WType::F16, WType::BF16, WType::Q8_0] {
        for n in [2048usize, 11008] {
            let wf: Vec<f32> = (0..n * k).map(|i| ((i * 2654435761usize) % 1000) as f32 / 1000.0 - 0.5).collect();
            let mut bytes = Vec::new();
            ftact_quant::encode_mat(f, &wf, k, &mut bytes);
            drop(wf);
            let w = ctx.upload_weight("w", &bytes, f, n, k).unwrap();
            for m in [1usize, 256] {
                let x: Vec<f32> = (0..m * k).map(|i| (i % 17) as f32 / 17.0).collect();
                let xb = ctx.tensor_from("x", &x).unwrap();
                let yb = ctx.tensor("y", m * n).unwrap();
                let flop = 2.0 * (m * n * k) as f64;
                let bytes_moved = (bytes.len() + 4 * (m * k + m * n)) as f64;
                let mut y = vec![0.0f32; m * n];
                let tc = time(|| cpu.matmul(&pool, &x, m, WMat { bytes: &bytes, wtype: f, rows: n, cols: k }, &mut y));
                let mut kernels = vec![MatmulKernel::Tiled];
                if m <= 8 {
                    kernels = vec![MatmulKernel::MatvecWorkgroup];
                    if ctx.has_subgroup() {
                        kernels.push(MatmulKernel::MatvecSubgroup);
                    }
                }
                for kern in kernels {
                    let op = ctx.matmul_op_with(kern, &w, &xb, &yb, m).unwrap();
                    // 4 dispatches per submission, as a step records many ops before one submit
                    let tg = time(|| {
                        ctx.run(&[&op, &op, &op, &op]).unwrap();
                        ctx.wait().unwrap();
                    }) / 4.0;
                    println!(
                        "{:<6} {:>4} {:>6} {:>5} {:<16} {:>10.3} {:>9.1} {:>8.1} | {:>10.3} {:>9.1} {:>8.1}",
                        f.name(),
                        m,
                        n,
                        k,
                        format!("{kern:?}"),
                        tg * 1e3,
                        flop / tg / 1e9,
                        bytes_moved / tg / 1e9,
                        tc * 1e3,
                        flop / tc / 1e9,
                        bytes_moved / tc / 1e9
                    );
                }
            }
        }
    }
}
