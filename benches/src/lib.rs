//! Shared helpers for the benchmarks: the median of repeated timings and the STREAM-triad
//! bandwidth every memory-bound figure is reported against.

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
