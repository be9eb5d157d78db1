//! Every matmul variant this CPU can run, called directly, against the scalar reference, which
//! is itself checked against an f64 loop; then `Kernels::matmul` through the pool.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

mod common;
use common::Rng;
use ftact_kernels::matmul::{q8_0_int8_reference, quantize_x_block, variants, Variant};
use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{Activations, Kernels, WMat, WType};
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

/// Reference of the integer-dot q8_0 path, in f64 from exact integers: per x row i and W row j,
/// (value, sum of |products| for the f32 tolerance, bound on |value - exact f32-activation result|).
/// value = sum_b d_w[b]·d_x[b]·isum_b with isum_b the exact integer dot of the weights' int8 with
/// the activations quantized by `quantize_x_block`. The int8-activation bound: per block
/// |x - d_x·q| <= d_x/2 + |x|·2^-22 (round to nearest, plus the f32 rounding of x·(1/d_x)), so
/// |value - exact| <= sum_b sum_{p in b} |w_p| · (d_x[b]/2 + |x_p|·2^-22).
fn int_reference(x: &[f32], m: usize, k: usize, wb: &[u8], n: usize) -> Vec<(f64, f64, f64)> {
    let wt = WType::Q8_0;
    let rb = wt.row_bytes(k);
    let nb = k.div_ceil(32);
    let mut out = Vec::with_capacity(m * n);
    for i in 0..m {
        let xr = &x[i * k..(i + 1) * k];
        let (mut qs, mut dx) = (vec![[0i8; 32]; nb], vec![0f32; nb]);
        for b in 0..nb {
            dx[b] = quantize_x_block(&xr[b * 32..(b * 32 + 32).min(k)], &mut qs[b]);
        }
        for j in 0..n {
            let wr = &wb[j * rb..(j + 1) * rb];
            let (mut s, mut a, mut bound) = (0f64, 0f64, 0f64);
            for b in 0..nb {
                let blk = &wr[b * 34..(b + 1) * 34];
                let dw = half::f16::from_bits(u16::from_le_bytes([blk[0], blk[1]])).to_f32() as f64;
                let isum: i64 = (0..32).map(|p| blk[2 + p] as i8 as i64 * qs[b][p] as i64).sum();
                // the kernels sum partial int32 lanes in f32: the tolerance scales with the
                // sum of |products|, not with |isum| (lanes may cancel)
                let iabs: i64 = (0..32).map(|p| (blk[2 + p] as i8 as i64 * qs[b][p] as i64).abs()).sum();
                s += dw * dx[b] as f64 * isum as f64;
                a += (dw * dx[b] as f64).abs() * iabs as f64;
                for p in b * 32..(b * 32 + 32).min(k) {
                    let w = wt.get(wr, p).abs() as f64;
                    bound += w * (dx[b] as f64 / 2.0 + xr[p].abs() as f64 * 2f64.powi(-22));
                }
            }
            out.push((s, a, bound));
        }
    }
    out
}

/// Worst |deviation from the exact result| / int8-activation bound seen by `check_int_variant`
/// (f32 bits; printed at the end of the tests that use it).
static WORST_BOUND_RATIO: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);

/// The int8 leaf of a q8_0 variant: against the exact-integer reference `ri` within the f32
/// summation tolerance, and against the exact f32-activation reference `r` within the
/// int8-activation bound (+ the f32 tolerance).
fn check_int_variant(v: &Variant, x: &[f32], m: usize, k: usize, wb: &[u8], n: usize, ldy: usize, r: &[(f64, f64)], ri: &[(f64, f64, f64)]) {
    let mut y = vec![SENTINEL; m * ldy];
    let f = v.int8.expect("a q8_0 variant has an int8 leaf");
    // SAFETY: buffers sized for the contract; the variant was listed for this CPU.
    unsafe { f(x.as_ptr(), m, k, wb.as_ptr(), n, y.as_mut_ptr(), ldy) };
    for i in 0..m {
        for j in 0..ldy {
            let got = y[i * ldy + j];
            if j >= n {
                assert_eq!(got, SENTINEL, "{} {}: wrote padding y[{i},{j}] (m={m} k={k} n={n} ldy={ldy})", v.name, v.wtype);
                continue;
            }
            let (want, a, bound) = ri[i * n + j];
            let d = (got as f64 - want).abs();
            assert!(
                got.is_finite() && d <= tol(k, a),
                "{} int8 path: y[{i},{j}] = {got}, int reference {want} (diff {d:e}, tol {:e}) m={m} k={k} n={n}",
                v.name,
                tol(k, a)
            );
            let (exact, ea) = r[i * n + j];
            let de = (got as f64 - exact).abs();
            let lim = bound + tol(k, ea) + tol(k, a);
            assert!(de <= lim, "{} int8 path: y[{i},{j}] = {got}, exact {exact} (diff {de:e} > int8 bound {lim:e}) m={m} k={k} n={n}", v.name);
            if bound > 0.0 {
                WORST_BOUND_RATIO.fetch_max(((de / bound) as f32).to_bits(), std::sync::atomic::Ordering::Relaxed);
            }
        }
    }
}

/// Every q8_0 variant to check: the listed ones plus the scalar integer reference.
fn with_int_reference(wt: WType, mut vs: Vec<Variant>) -> Vec<Variant> {
    if wt == WType::Q8_0 {
        vs.push(q8_0_int8_reference());
    }
    vs
}

/// Runs `v`'s exact leaf on the shape (not for `scalar_i8`, whose `f` is its int8 leaf) and,
/// for q8_0, its int8 leaf through `check_int_variant`.
fn check_any(v: &Variant, x: &[f32], m: usize, k: usize, wb: &[u8], n: usize, ldy: usize, r: &[(f64, f64)], ri: &Option<Vec<(f64, f64, f64)>>) {
    if v.name != "scalar_i8" {
        check_variant(v, x, m, k, wb, n, ldy, r);
    }
    if v.int8.is_some() {
        check_int_variant(v, x, m, k, wb, n, ldy, r, ri.as_ref().expect("q8_0 int reference"));
    }
}

fn int_ref_for(wt: WType, x: &[f32], m: usize, k: usize, wb: &[u8], n: usize) -> Option<Vec<(f64, f64, f64)>> {
    (wt == WType::Q8_0).then(|| int_reference(x, m, k, wb, n))
}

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
                v.name,
                v.wtype,
                tol(k, a)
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
        // 5 / 13: the 5-row tile alone and after 4-row tiles; 16 / 32: the packed driver's
        // thresholds (q8_0 / other types); 45: a packed m tail on
        // every ISA (AVX2 6-row, AVX-512 12-row, NEON 8-row tiles)
        for &m in &[1usize, 2, 3, 5, 13, 16, 32, 45, 64] {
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
                    let ri = int_ref_for(wt, &x, m, k, wb, n);
                    let ldy = if (m + n) % 2 == 0 { n } else { n + 3 };
                    for v in &with_int_reference(wt, vs.clone()) {
                        check_any(v, &x, m, k, wb, n, ldy, &r, &ri);
                    }
                }
            }
        }
    }
    eprintln!("matmul variants run: {}", ran.join("; "));
    eprintln!(
        "q8_0 int8-activation path: worst |y - exact| / bound = {:.3} (bound: sum_b sum_p |w_p|·(d_x[b]/2 + |x_p|·2^-22))",
        f32::from_bits(WORST_BOUND_RATIO.load(std::sync::atomic::Ordering::Relaxed))
    );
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
            if wt == WType::Q8_0
                && is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
                && is_x86_feature_detected!("f16c")
                && is_x86_feature_detected!("avx512vnni")
                && is_x86_feature_detected!("avx512bw")
                && is_x86_feature_detected!("avx512vl")
            {
                assert!(names.contains(&"avx512vnni"), "{wt}: {names:?}");
            }
            if wt == WType::Q8_0
                && is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
                && is_x86_feature_detected!("f16c")
                && is_x86_feature_detected!("avxvnni")
            {
                assert!(names.contains(&"avxvnni"), "{wt}: {names:?}");
            }
        }
        #[cfg(target_arch = "aarch64")]
        if wt == WType::Q8_0 && std::arch::is_aarch64_feature_detected!("dotprod") {
            assert!(names.contains(&"neon_dotprod"), "{wt}: {names:?}");
            if std::arch::is_aarch64_feature_detected!("i8mm") {
                assert_eq!(names.last(), Some(&"neon_i8mm"), "{wt}: {names:?}");
            }
        }
        let _ = &names;
        // exactly the q8_0 variants have an int8-activation leaf
        assert!(variants(wt).iter().all(|v| v.int8.is_some() == (wt == WType::Q8_0)), "{wt}: int8 leaves");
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
        let ri = int_ref_for(wt, &x, m, k, wb, n);
        for v in with_int_reference(wt, variants(wt)) {
            check_any(&v, &x, m, k, wb, n, n + 1, &r, &ri);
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
        let ri = int_ref_for(wt, &x, m, k, wb, n);
        for v in with_int_reference(wt, variants(wt)) {
            check_any(&v, &x, m, k, wb, n, n, &r, &ri);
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
        for act in [Activations::Int8, Activations::F32] {
            let kern = Kernels::detect().with_activations(act);
            let leaf = kern.matmul_leaf(wt);
            let v = kern.matmul_variant(wt);
            // the table runs the int8 leaf exactly for q8_0 in int8 mode
            let want_leaf = if wt == WType::Q8_0 && act == Activations::Int8 { v.int8.unwrap() } else { v.f };
            assert!(std::ptr::fn_addr_eq(leaf, want_leaf), "{wt} {act:?}: wrong leaf");
            // m = 16 / 40 / 256: the packed drivers, split into row chunks at 2-3 threads
            for &(m, k, n) in &[(1usize, 300usize, 257usize), (3, 64, 5), (37, 129, 100), (256, 64, 40), (9, 17, 1), (2, 5, 2000), (16, 96, 8), (40, 320, 9)] {
                let x = rng.vec(m * k);
                let wv = rng.vec(n * k);
                let buf = encode_at(wt, &wv, k, 1);
                let w = WMat { bytes: &buf[1..], wtype: wt, rows: n, cols: k };
                let mut direct = vec![0.0f32; m * n];
                // SAFETY: sizes match the contract.
                unsafe { leaf(x.as_ptr(), m, k, w.bytes.as_ptr(), n, direct.as_mut_ptr(), n) };
                for t in [1usize, 2, 3] {
                    let pool = ThreadPool::new(t);
                    let mut y = vec![f32::NAN; m * n];
                    kern.matmul(&pool, &x, m, w, &mut y);
                    // Same leaf on disjoint rectangles, k never split: bitwise equal.
                    assert_eq!(y, direct, "{wt} {act:?} m={m} k={k} n={n} threads={t}");
                }
                // and the scalar table agrees within tolerance (int8: with the int reference)
                let pool = ThreadPool::new(2);
                let mut ys = vec![0.0f32; m * n];
                Kernels::scalar().with_activations(act).matmul(&pool, &x, m, w, &mut ys);
                if wt == WType::Q8_0 && act == Activations::Int8 {
                    let ri = int_reference(&x, m, k, w.bytes, n);
                    for (i, (&a, &(b, s, _))) in ys.iter().zip(&ri).enumerate() {
                        assert!((a as f64 - b).abs() <= tol(k, s), "scalar int8 table elem {i}: {a} vs {b}");
                    }
                } else {
                    let r = reference(&x, m, k, w.bytes, wt, n);
                    for (i, (&a, &(b, s))) in ys.iter().zip(&r).enumerate() {
                        assert!((a as f64 - b).abs() <= tol(k, s), "scalar table {wt} {act:?} elem {i}: {a} vs {b}");
                    }
                }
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
    // k multiples of 32 far beyond L2 (11008: the 3B down_proj; 16448: more blocks than one
    // activation chunk), the 3B vision FFN width 3420
    // and the patch embed 1176 (padded last block), odd n, m = 1 and odd m, odd byte offsets.
    let mut rng = Rng(0x51_0A_D5);
    let wt = WType::Q8_0;
    let vs = variants(wt);
    for &(m, k, n) in &[
        (1usize, 11008usize, 301usize),
        (3, 11008, 33),
        (1, 3420, 67),
        (7, 3420, 9),
        (13, 1176, 33),
        (1, 2048, 1025),
        (9, 2080, 5),
        (1, 16448, 17),
        (2, 4128, 9),
    ] {
        let x = rng.vec(m * k);
        let wv = rng.vec(n * k);
        let off = 1 + (m + n) % 3;
        let buf = encode_at(wt, &wv, k, off);
        let wb = &buf[off..];
        assert_eq!(wb.len(), n * k.div_ceil(32) * 34);
        let r = reference(&x, m, k, wb, wt, n);
        let ri = int_ref_for(wt, &x, m, k, wb, n);
        for v in &with_int_reference(wt, vs.clone()) {
            check_any(v, &x, m, k, wb, n, n + (m % 2), &r, &ri);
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

/// Integer-valued blocks on power-of-two scales, each block holding a ±127 (so d = 2^e exactly
/// for weights and activations): the activation quantization is lossless and every f32 product
/// and partial sum is an exact integer multiple of the scales, so every integer-dot variant must
/// agree *bit for bit* with the scalar integer reference and with the exact f32 path — this pins
/// the int32 block dots and the quantizer, independently of summation order.
#[test]
fn q8_0_int8_variants_bit_exact_on_the_grid() {
    let mut rng = Rng(0xB17_E4AC7);
    let wt = WType::Q8_0;
    let ints = |len: usize, scale: f32, rng: &mut Rng| -> Vec<f32> {
        let mut v: Vec<f32> = (0..len).map(|_| (rng.f32() * 127.0).round() * scale).collect();
        for b in (0..len).step_by(32) {
            v[b] = if rng.f32() < 0.0 { -127.0 } else { 127.0 } * scale;
        }
        v
    };
    let ivs: Vec<Variant> = with_int_reference(wt, variants(wt));
    let exact = variants(wt)[0];
    for &(m, k, n) in &[
        (1usize, 32usize, 7usize),
        (1, 1024, 33),
        (2, 96, 9),
        (3, 320, 5),
        (4, 1024, 17),
        (1, 4160, 3),
        (1, 16416, 9),
        (1, 96, 8),
        (1, 352, 23),
        // the packed integer drivers (m >= PACK_MIN_M_Q8): row / column / k-chunk tails
        (16, 96, 9),
        (20, 320, 37),
        (45, 1024, 17),
        (33, 4160, 70),
        (64, 288, 130),
    ] {
        let x = ints(m * k, 0.03125, &mut rng); // 2^-5
        let wv = ints(n * k, 0.0078125, &mut rng); // 2^-7
        let buf = encode_at(wt, &wv, k, 1);
        let wb = &buf[1..];
        let mut want = vec![0f32; m * n];
        // SAFETY: sizes match the contract.
        unsafe { (exact.f)(x.as_ptr(), m, k, wb.as_ptr(), n, want.as_mut_ptr(), n) };
        for v in &ivs {
            let mut y = vec![f32::NAN; m * n];
            // SAFETY: sizes match the contract; the variant was listed for this CPU.
            unsafe { (v.int8.unwrap())(x.as_ptr(), m, k, wb.as_ptr(), n, y.as_mut_ptr(), n) };
            assert_eq!(y, want, "{} m={m} k={k} n={n}", v.name);
        }
    }
    eprintln!("q8_0 int8 variants bit-exact on the grid: {}", ivs.iter().map(|v| v.name).collect::<Vec<_>>().join(", "));
}

/// A NaN or Inf activation must not be lost by the activation quantization: the rows it touches
/// come out NaN (the f32 path gives NaN or ±Inf); other rows are unaffected.
#[test]
fn q8_0_int8_variants_propagate_non_finite() {
    let wt = WType::Q8_0;
    let mut rng = Rng(77);
    let (k, n) = (100usize, 5usize);
    let wv = rng.vec(n * k);
    let buf = encode_at(wt, &wv, k, 0);
    // m = 20: the packed integer drivers
    for (m, bad) in [2usize, 20].into_iter().flat_map(|m| [f32::NAN, f32::INFINITY, f32::NEG_INFINITY].map(|b| (m, b))) {
        let mut x = rng.vec(m * k);
        x[k + 70] = bad; // row 1, padded last-but-one block
        for v in with_int_reference(wt, variants(wt)).iter() {
            let mut y = vec![0f32; m * n];
            // SAFETY: sizes match the contract; the variant was listed for this CPU.
            unsafe { (v.int8.unwrap())(x.as_ptr(), m, k, buf.as_ptr(), n, y.as_mut_ptr(), n) };
            assert!(y[..n].iter().all(|v| v.is_finite()), "{} m={m}: row 0 {:?}", v.name, &y[..n]);
            assert!(y[n..2 * n].iter().all(|v| v.is_nan()), "{} m={m} {bad}: row 1 {:?}", v.name, &y[n..2 * n]);
            assert!(y[2 * n..].iter().all(|v| v.is_finite()), "{} m={m}: rows 2.. {:?}", v.name, &y[2 * n..]);
        }
    }
}

/// The packed integer drivers (m >= PACK_MIN_M_Q8) perform the scalar int8 reference's
/// operations in its order: bit for bit equal on random data (tails of rows, columns, k chunks
/// and the padded last block; NaN-free), through every variant's int8 leaf.
#[test]
fn q8_0_packed_int8_is_bit_exact_with_the_reference() {
    let wt = WType::Q8_0;
    let mut rng = Rng(0x001A_7E57);
    let reference = q8_0_int8_reference();
    let mut ran = 0;
    for &m in &[ftact_kernels::matmul::PACK_MIN_M_Q8, 19, 45, 130] {
        for &k in &[32usize, 100, 256, 300, 1176, 2100] {
            for &n in &[1usize, 15, 16, 17, 70] {
                let x = rng.vec(m * k);
                let wv = rng.vec(n * k);
                let off = 1 + (m + k + n) % 3;
                let buf = encode_at(wt, &wv, k, off);
                let wb = &buf[off..];
                let ldy = n + (m % 3);
                let mut want = vec![SENTINEL; m * ldy];
                // SAFETY: sizes match the contract.
                unsafe { (reference.f)(x.as_ptr(), m, k, wb.as_ptr(), n, want.as_mut_ptr(), ldy) };
                for v in variants(wt) {
                    let mut y = vec![SENTINEL; m * ldy];
                    // SAFETY: sizes match the contract; the variant was listed for this CPU.
                    unsafe { (v.int8.unwrap())(x.as_ptr(), m, k, wb.as_ptr(), n, y.as_mut_ptr(), ldy) };
                    let same = y.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "{} m={m} k={k} n={n} ldy={ldy}: differs from scalar_i8", v.name);
                    ran += 1;
                }
            }
        }
    }
    eprintln!("packed int8 bit-exact: {ran} runs");
}
