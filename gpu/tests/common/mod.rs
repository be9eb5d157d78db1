//! Shared test support: one GpuContext per test binary, the skip/require policy, tolerances.
#![allow(dead_code)]

use std::sync::OnceLock;

use ftact_gpu::GpuContext;

/// The shared context, or None (test skipped) when there is no adapter and
/// FTACT_REQUIRE_GPU is not 1 (`ftact_gpu::testing`). Any other error fails.
pub fn ctx() -> Option<&'static GpuContext> {
    static CTX: OnceLock<Option<std::sync::Arc<GpuContext>>> = OnceLock::new();
    CTX.get_or_init(ftact_gpu::testing::context).as_deref()
}

/// Deterministic values in [-1, 1) (xorshift).
pub fn rand_vec(seed: u64, n: usize) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Asserts |got - want| <= rel * scale[i] (+ a denormal floor) for every element, with the
/// first offenders in the message. `scale` is the sum of |terms| of each output.
pub fn check(what: &str, got: &[f32], want: &[f32], scale: &[f32], rel: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut bad = Vec::new();
    let mut worst = 0.0f32;
    for i in 0..want.len() {
        let tol = rel * scale[i] + 1e-30;
        let err = (got[i] - want[i]).abs();
        if err.is_nan() || err > tol {
            bad.push(i);
        }
        if scale[i] > 0.0 {
            worst = worst.max(err / scale[i]);
        }
    }
    if !bad.is_empty() {
        let show: Vec<String> = bad.iter().take(5).map(|&i| format!("[{i}] got {} want {} (scale {})", got[i], want[i], scale[i])).collect();
        panic!("{what}: {} of {} outputs outside rel {rel}: {}", bad.len(), want.len(), show.join("; "));
    }
    let _ = worst;
}
