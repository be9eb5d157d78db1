//! matmul benchmark at Qwen2.5-VL-3B text-decoder shapes (k = 2048 hidden; n = 2048 for q/o,
//! n = 11008 for gate/up), prefill m = 256 and decode m = 1, f32, bf16, f16 and q8_0 weights
//! (q8_0 with f32 and with int8 activations; each next to faer's f32 product of the same shape; max|diff| against faer includes the
//! weight format's rounding).
//! ftact (`Kernels::detect()`, `ThreadPool` of T threads) is compared with faer 0.24's
//! `matmul` on the same f32 product in the same run (faer has no bf16 input; the bf16 rows are
//! compared with faer on the f32 weights, i.e. what using faer would cost).
//! Other shapes: `cargo bench -p ftact-benches --bench matmul -- 5x896x4864 80x896x896` (MxKxN).
//! T = available cores, or env FTACT_BENCH_THREADS. Reported: median of the reps, GFLOP/s.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{Activations, Kernels, WMat, WType};
use std::time::{Duration, Instant};

/// Median time of `reps` runs after one warm-up; `reps` shrinks for slow cases to bound runtime.
fn time_median(mut f: impl FnMut()) -> Duration {
    let t0 = Instant::now();
    f();
    let once = t0.elapsed();
    let reps = if once > Duration::from_millis(200) {
        3
    } else if once > Duration::from_millis(20) {
        7
    } else {
        25
    };
    let mut ts: Vec<Duration> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .collect();
    ts.sort();
    ts[reps / 2]
}

fn fill(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn main() {
    let t = std::env::var("FTACT_BENCH_THREADS")
        .ok()
        .and_then(|s| s.parse::<usize>().ok())
        .filter(|&t| t > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1));
    let kern = Kernels::detect();
    let pool = ThreadPool::new(t);
    let par = if t == 1 { Par::Seq } else { Par::rayon(t) };
    println!("ftact {} | threads T = {t} | faer 0.24 {:?}", kern.describe(), par);
    println!("{:>6} {:>6} {:>6} {:>9} | {:>12} {:>12} | {:>7} | {:>9}", "m", "k", "n", "W/acts", "ftact GF/s", "faer GF/s", "ratio", "max|diff|");
    // Shapes from the command line (`MxKxN` each, e.g. a model's own layers), else the 3B ones.
    let mut shapes: Vec<(usize, usize, usize)> = Vec::new();
    for a in std::env::args().skip(1).filter(|a| !a.starts_with("--")) {
        let d: Vec<usize> = a.split('x').filter_map(|s| s.parse().ok()).collect();
        match d[..] {
            [m, k, n] if m > 0 && k > 0 && n > 0 && m * k <= 1 << 26 && n * k <= 1 << 28 => shapes.push((m, k, n)),
            _ => {
                eprintln!("matmul bench: shape {a:?} is not MxKxN with every side > 0 (m·k <= 2^26, n·k <= 2^28)");
                std::process::exit(2);
            }
        }
    }
    if shapes.is_empty() {
        shapes = [(256usize, 2048usize), (256, 11008), (1, 2048), (1, 11008)].iter().map(|&(m, n)| (m, 2048, n)).collect();
    }
    for (m, k, n) in shapes {
        let x = fill(m * k, 1 + m as u64);
        let wf = fill(n * k, 7 + n as u64);
        let mut y_faer = vec![0.0f32; m * n];
        let faer_t = time_median(|| {
            let xm = MatRef::from_row_major_slice(&x, m, k);
            // Wᵀ [k, n] viewed column-major over W's rows: no copy.
            let wt = MatRef::from_column_major_slice(&wf, k, n);
            let ym = MatMut::from_row_major_slice_mut(&mut y_faer, m, n);
            matmul(ym, Accum::Replace, xm, wt, 1.0f32, par);
        });
        // q8_0 twice: f32 activations (exact) and int8 activations (the default)
        let cases = [
            (WType::F32, Activations::F32),
            (WType::BF16, Activations::F32),
            (WType::F16, Activations::F32),
            (WType::Q8_0, Activations::F32),
            (WType::Q8_0, Activations::Int8),
        ];
        for (wtype, act) in cases {
            // row by row: a q8_0 row with k % 32 != 0 ends in a zero-padded block of its own
            let mut wb = Vec::new();
            for row in wf.chunks_exact(k) {
                ftact_quant::encode_all(wtype, row, &mut wb);
            }
            let w = WMat { bytes: &wb, wtype, rows: n, cols: k };
            let mut y = vec![0.0f32; m * n];
            let kern = kern.with_activations(act);
            let ft = time_median(|| kern.matmul(&pool, &x, m, w, &mut y));
            // (a NaN in y, e.g. a refused shape, shows as NaN: f32::max would drop it)
            let diff = y.iter().zip(&y_faer).map(|(a, b)| (a - b).abs()).fold(0.0f32, |m, d| if d.is_nan() || m.is_nan() { f32::NAN } else { m.max(d) });
            let flop = 2.0 * (m * n * k) as f64;
            let (gf, gfr) = (flop / ft.as_secs_f64() / 1e9, flop / faer_t.as_secs_f64() / 1e9);
            let name = if wtype == WType::Q8_0 { format!("q8_0/{}", act.name()) } else { wtype.name().to_string() };
            println!("{m:>6} {k:>6} {n:>6} {name:>9} | {gf:>12.1} {gfr:>12.1} | {:>7.2} | {diff:>9.2e}", gf / gfr);
        }
    }
}
