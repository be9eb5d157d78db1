//! Shared helpers for the benchmarks: the median of repeated timings, the STREAM-triad
//! bandwidth every memory-bound figure is reported against, and the plain read bandwidth (the
//! ceiling of a stage that only reads its weights, such as a decode step).

use std::time::Instant;

/// The median of a set of timings.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// The `q`-quantile (0..=1, nearest rank) of a set of timings.
pub fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() as f64 * q).ceil() as usize).clamp(1, v.len().max(1)) - 1;
    v[i]
}

/// STREAM triad a = b + s·c over three arrays of `floats` f32 on `threads` threads; GB/s counted
/// as 3 arrays moved, best of 5. Size the arrays far beyond the last-level cache.
pub fn triad(threads: usize, floats: usize) -> f64 {
    let n = floats;
    let b = vec![1.0f32; n];
    let c = vec![2.0f32; n];
    let mut a = vec![0.0f32; n];
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t0 = Instant::now();
        std::thread::scope(|s| {
            let chunk = n.div_ceil(threads.max(1));
            for ((ac, bc), cc) in a.chunks_mut(chunk).zip(b.chunks(chunk)).zip(c.chunks(chunk)) {
                s.spawn(move || {
                    for ((x, y), z) in ac.iter_mut().zip(bc).zip(cc) {
                        *x = y + 3.0 * z;
                    }
                });
            }
        });
        best = best.min(t0.elapsed().as_secs_f64());
    }
    std::hint::black_box(&a);
    3.0 * (n * 4) as f64 / best / 1e9
}

/// Read-only bandwidth: a wrapping u64 sum over `bytes` bytes split over `threads` threads, GB/s
/// of bytes read, best of 5. A matrix-vector product only reads its weights, and on many
/// machines a pure read stream runs faster than triad (which also writes, and allocates the
/// written lines first), so this is the ceiling the decode figures are held against.
pub fn read_bw(threads: usize, bytes: usize) -> f64 {
    let v: Vec<u64> = (0..bytes / 8).map(|i| i as u64).collect();
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t0 = Instant::now();
        std::thread::scope(|s| {
            let chunk = v.len().div_ceil(threads.max(1)).max(1);
            for c in v.chunks(chunk) {
                s.spawn(move || {
                    // four independent sums: the loop is load-bound, not add-latency-bound
                    let mut a = [0u64; 4];
                    for q in c.chunks_exact(4) {
                        for (x, y) in a.iter_mut().zip(q) {
                            *x = x.wrapping_add(*y);
                        }
                    }
                    std::hint::black_box(a)
                });
            }
        });
        best = best.min(t0.elapsed().as_secs_f64());
    }
    (v.len() * 8) as f64 / best / 1e9
}
