//! Every matmul variant this CPU can run, called directly, against the scalar reference, which
//! is itself checked against an f64 loop; then `Kernels::matmul` through the pool.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

mod common;
use common::Rng;
use ftact_kernels::matmul::{variants, Variant};
use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{Kernels, WMat, WType};
use ftact_quant::encode_mat;

const WTYPES: [WType; 4] = ftact_kernels::ALL_WTYPES;

/// Weight bytes of the row-major [n, k] matrix `vals`, starting at byte `offset` of the
/// returned buffer (to test unaligned access); q8_0 rows are padded to whole blocks.
fn encode_at(wt: WType, vals: &[f32], k: usize, offset: usize) -> Vec<u8> {
    let mut b = vec![0xAAu8; offset];
    encode_mat(wt, vals, k, &mut b);
    b
}

/// f64 reference on the decoded weights: (value, sum |x*w| for the tolerance).
fn reference(x: &[f32], m: usize, k: usize, wb: &[u8], wt: WType, n: usize) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(m * n);
    let rb = wt.row_bytes(k);
    for i in 0..m {
        for j in 0..n {
            let (mut s, mut a) = (0.0f64, 0.0f64);
            for p in 0..k {
                let t = x[i * k + p] as f64 * wt.get(&wb[j * rb..], p) as f64;
                s += t;
                a += t.abs();
            }
            out.push((s, a));
        }
    }
    out
}

/// f32 accumulation of k products in any order: error grows ~ sqrt(k) ulps of sum|x*w|.
fn tol(k: usize, abs_sum: f64) -> f64 {
    5e-7 * (k as f64).sqrt().max(1.0) * abs_sum + 1e-30
}

const SENTINEL: f32 = -12345.5;

/// Run variant `v` directly with row stride `ldy` and check against `r`; also that the padding
/// columns n..ldy are untouched.
fn check_variant(v: &Variant, x: &[f32], m: usize, k: usize, wb: &[u8], n: usize, ldy: usize, r: &[(f64, f64)]) {
    let mut y = vec![SENTINEL; m * ldy];
    // SAFETY: buffers sized for the contract; the variant was listed for this CPU.
    unsafe { (v.f)(x.as_ptr(), m, k, wb.as_ptr(), n, y.as_mut_ptr(), ldy) };
    for i in 0..m {
        for j in 0..ldy {
            let got = y[i * ldy + j];
            if j >= n {
                assert_eq!(got, SENTINEL, "{} {}: wrote padding y[{i},{j}] (m={m} k={k} n={n} ldy={ldy})", v.name, v.wtype);
                continue;
            }
            let (want, a) = r[i * n + j];
            let d = (got as f64 - want).abs();
            assert!(
                got.is_finite() && d <= tol(k, a),
                "{} {}: y[{i},{j}] = {got}, want {want} (diff {d:e}, tol {:e}) m={m} k={k} n={n} ldy={ldy}",
                v.name, v.wtype, tol(k, a)
            );
        }
    }
}

#[test]
fn all_variants_edge_shapes() {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let mut ran = Vec::new();
    for wt in WTYPES {
        let vs = variants(wt);
        assert_eq!(vs[0].name, "scalar");
        ran.push(format!("{wt}: {}", vs.iter().map(|v| v.name).collect::<Vec<_>>().join(", ")));
        for &m in &[1usize, 2, 3, 5, 17, 64] {
            // q8_0 blocks are 32 wide: whole blocks (32, 64, 96, 1024) and padded rows
            for &k in &[1usize, 3, 7, 8, 15, 16, 17, 31, 32, 33, 64, 96, 100, 1000, 1024] {
                for &n in &[1usize, 2, 3, 5, 9, 16, 33, 130] {
                    let x = rng.vec(m * k);
                    let wv = rng.vec(n * k);
                    // odd byte offsets: the kernels must not assume any alignment
                    let off = 1 + (m + k + n) % 3;
                    let buf = encode_at(wt, &wv, k, off);
                    let wb = &buf[off..];
                    let r = reference(&x, m, k, wb, wt, n);
                    let ldy = if (m + n) % 2 == 0 { n } else { n + 3 };
                    for v in &vs {
                        check_variant(v, &x, m, k, wb, n, ldy, &r);
                    }
                }
            }
        }
    }
    eprintln!("matmul variants run: {}", ran.join("; "));
    // The variants the CPU supports must all be there (a dispatch bug would otherwise hide them).
    for wt in WTYPES {
        let names: Vec<&str> = variants(wt).iter().map(|v| v.name).collect();
        #[cfg(target_arch = "aarch64")]
        assert!(names.contains(&"neon"), "{wt}: {names:?}");
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") && is_x86_feature_detected!("f16c") {
                assert!(names.contains(&"avx2"), "{wt}: {names:?}");
            }
            if is_x86_feature_detected!("avx512f") {
                assert!(names.contains(&"avx512"), "{wt}: {names:?}");
            }
        }
        let _ = &names;
    }
}

#[test]
fn all_variants_larger_than_cache() {
    // 16 MB of f32 weights: exercises the k / n blocking and streaming from DRAM.
    let (m, k, n) = (4usize, 4096usize, 1024usize);
    let mut rng = Rng(42);
    let x = rng.vec(m * k);
    let wv = rng.vec(n * k);
    for wt in WTYPES {
        let buf = encode_at(wt, &wv, k, 1);
        let wb = &buf[1..];
        let r = reference(&x, m, k, wb, wt, n);
        for v in variants(wt) {
            check_variant(&v, &x, m, k, wb, n, n + 1, &r);
        }
    }
}

#[test]
fn all_variants_prefill_blocking() {
    // m > the register tile and k > the k block: exercises accumulation across k blocks.
    let (m, k, n) = (40usize, 2100usize, 70usize);
    let mut rng = Rng(7);
    let x = rng.vec(m * k);
    let wv = rng.vec(n * k);
    for wt in WTYPES {
        let buf = encode_at(wt, &wv, k, 3);
        let wb = &buf[3..];
        let r = reference(&x, m, k, wb, wt, n);
        for v in variants(wt) {
            check_variant(&v, &x, m, k, wb, n, n, &r);
        }
    }
}

#[test]
fn scalar_reference_is_checked() {
    // The checker must be able to fail: a deliberately wrong result is rejected.
    let r = [(1.0f64, 1.0f64)];
    assert!((1.001f64 - r[0].0).abs() > tol(1, r[0].1));
}

#[test]
fn kernels_matmul_through_pool() {
    let mut rng = Rng(1234);
    for wt in WTYPES {
        let best = Kernels::detect().matmul_variant(wt);
        for &(m, k, n) in &[(1usize, 300usize, 257usize), (3, 64, 5), (37, 129, 100), (256, 64, 40), (9, 17, 1), (2, 5, 2000)] {
            let x = rng.vec(m * k);
            let wv = rng.vec(n * k);
            let buf = encode_at(wt, &wv, k, 1);
            let w = WMat { bytes: &buf[1..], wtype: wt, rows: n, cols: k };
            let mut direct = vec![0.0f32; m * n];
            // SAFETY: sizes match the contract.
            unsafe { (best.f)(x.as_ptr(), m, k, w.bytes.as_ptr(), n, direct.as_mut_ptr(), n) };
            for t in [1usize, 2, 3] {
                let pool = ThreadPool::new(t);
                let mut y = vec![f32::NAN; m * n];
                Kernels::detect().matmul(&pool, &x, m, w, &mut y);
                // Same leaf on disjoint rectangles, k never split: bitwise equal.
                assert_eq!(y, direct, "{wt} m={m} k={k} n={n} threads={t}");
            }
            // and the scalar table agrees within tolerance
            let pool = ThreadPool::new(2);
            let mut ys = vec![0.0f32; m * n];
            Kernels::scalar().matmul(&pool, &x, m, w, &mut ys);
            let r = reference(&x, m, k, w.bytes, wt, n);
            for (i, (&a, &(b, s))) in ys.iter().zip(&r).enumerate() {
                assert!((a as f64 - b).abs() <= tol(k, s), "scalar table {wt} elem {i}: {a} vs {b}");
            }
        }
    }
    eprintln!("{}", Kernels::detect().describe());
}

#[test]
fn kernels_matmul_degenerate() {
    let pool = ThreadPool::new(2);
    let kern = Kernels::detect();
    // k = 0: y is all zeros
    let w = WMat { bytes: &[], wtype: WType::F32, rows: 3, cols: 0 };
    let mut y = vec![7.0f32; 6];
    kern.matmul(&pool, &[], 2, w, &mut y);
    assert_eq!(y, vec![0.0; 6]);
    // m = 0 / n = 0: nothing happens
    let mut e: Vec<f32> = vec![];
    kern.matmul(&pool, &[], 0, w, &mut e);
}

#[test]
fn q8_0_variants_long_rows_and_padding() {
    // k multiples of 32 far beyond L2 (11008: the 3B down_proj), the 3B vision FFN width 3420
    // and the patch embed 1176 (padded last block), odd n, m = 1 and odd m, odd byte offsets.
    let mut rng = Rng(0x51_0A_D5);
    let wt = WType::Q8_0;
    let vs = variants(wt);
    for &(m, k, n) in &[(1usize, 11008usize, 301usize), (3, 11008, 33), (1, 3420, 67), (7, 3420, 9), (13, 1176, 33), (1, 2048, 1025), (9, 2080, 5)] {
        let x = rng.vec(m * k);
        let wv = rng.vec(n * k);
        let off = 1 + (m + n) % 3;
        let buf = encode_at(wt, &wv, k, off);
        let wb = &buf[off..];
        assert_eq!(wb.len(), n * k.div_ceil(32) * 34);
        let r = reference(&x, m, k, wb, wt, n);
        for v in &vs {
            check_variant(v, &x, m, k, wb, n, n + (m % 2), &r);
        }
    }
    eprintln!("q8_0 long-row variants run: {}", vs.iter().map(|v| v.name).collect::<Vec<_>>().join(", "));
}

#[test]
fn row_into_every_format() {
    // The embedding gather: row r widened exactly as the scalar reference decodes it.
    let mut rng = Rng(99);
    for wt in WTYPES {
        for &(n, k) in &[(5usize, 64usize), (3, 40), (4, 7)] {
            let wv = rng.vec(n * k);
            let buf = encode_at(wt, &wv, k, 1);
            let w = WMat { bytes: &buf[1..], wtype: wt, rows: n, cols: k };
            let rb = wt.row_bytes(k);
            for r in 0..n {
                let mut out = vec![0f32; k];
                w.row_into(r, &mut out);
                for p in 0..k {
                    assert_eq!(out[p], wt.get(&w.bytes[r * rb..], p), "{wt} row {r} col {p}");
                    let tol = if wt == WType::Q8_0 { 1.0 / 127.0 } else { 1e-2 };
                    assert!((out[p] - wv[r * k + p]).abs() <= tol, "{wt} row {r} col {p}: {} vs {}", out[p], wv[r * k + p]);
                }
            }
        }
    }
}
