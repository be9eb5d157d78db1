//! ops against straightforward f64 implementations of the Hugging Face formulas.

#![allow(clippy::too_many_arguments, clippy::needless_range_loop)]

mod common;
use common::Rng;
use ftact_kernels::ops;
use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{Kernels, WType, WVec};
use ftact_quant::encode_all;

fn close(got: f32, want: f64, rel: f64, abs: f64) -> bool {
    got.is_finite() && (got as f64 - want).abs() <= abs + rel * want.abs()
}

#[test]
fn rmsnorm_matches_f64() {
    let mut rng = Rng(3);
    for wt in [WType::F32, WType::BF16, WType::F16] {
        let (m, d) = (5usize, 67usize);
        let x: Vec<f32> = rng.vec(m * d).iter().map(|v| v * 3.0).collect();
        let wv = rng.vec(d);
        let mut wb = vec![0u8; 1];
        encode_all(wt, &wv, &mut wb);
        let w = WVec { bytes: &wb[1..], wtype: wt, len: d };
        let eps = 1e-6f32;
        let mut out = vec![0.0f32; m * d];
        ops::rmsnorm(&x, w, eps, &mut out);
        for r in 0..m {
            let ms: f64 = x[r * d..(r + 1) * d].iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / d as f64;
            let inv = 1.0 / (ms + eps as f64).sqrt();
            for i in 0..d {
                let want = x[r * d + i] as f64 * inv * w.get(i) as f64;
                assert!(close(out[r * d + i], want, 1e-6, 1e-7), "{wt} [{r},{i}] {} vs {want}", out[r * d + i]);
            }
        }
    }
}

#[test]
fn add_bias_and_activations() {
    let b = [1.0f32, -2.0, 0.5];
    let mut bb = Vec::new();
    encode_all(WType::BF16, &b, &mut bb);
    let mut y = vec![0.0f32, 1.0, 2.0, 3.0, 4.0, 5.0];
    ops::add_bias(&mut y, WVec { bytes: &bb, wtype: WType::BF16, len: 3 });
    assert_eq!(y, vec![1.0, -1.0, 2.5, 4.0, 2.0, 5.5]);

    let xs: Vec<f32> = (-40..=40).map(|i| i as f32 * 0.37).collect();
    let (mut a, mut s, mut r, mut g) = (xs.clone(), xs.clone(), xs.clone(), xs.clone());
    let up: Vec<f32> = xs.iter().map(|v| 0.5 - v * 0.1).collect();
    ops::silu(&mut a);
    ops::sigmoid(&mut s);
    ops::relu(&mut r);
    ops::silu_mul(&mut g, &up);
    for i in 0..xs.len() {
        let x = xs[i] as f64;
        let sig = 1.0 / (1.0 + (-x).exp());
        assert!(close(a[i], x * sig, 1e-6, 1e-7), "silu({x})");
        assert!(close(s[i], sig, 1e-6, 1e-7), "sigmoid({x})");
        assert_eq!(r[i], xs[i].max(0.0));
        assert!(close(g[i], x * sig * up[i] as f64, 1e-6, 1e-7), "silu_mul({x})");
    }
}

#[test]
fn parallel_forms_equal_the_serial_ones() {
    let mut rng = Rng(8);
    for len in [5usize, 16 * 1024 - 1, 16 * 1024, 100_003] {
        let x: Vec<f32> = rng.vec(len).iter().map(|v| v * 8.0).collect();
        let up = rng.vec(len);
        for t in [1usize, 2, 3] {
            let pool = ThreadPool::new(t);
            let (mut a, mut b) = (x.clone(), x.clone());
            ops::silu_mul(&mut a, &up);
            ops::silu_mul_par(&pool, &mut b, &up, ops::silu_mul);
            assert_eq!(a, b, "silu_mul len {len} threads {t}");
            let (mut a, mut b) = (x.clone(), x.clone());
            ops::gelu_erf(&mut a);
            ops::map_par(&pool, &mut b, ops::gelu_erf);
            assert_eq!(a, b, "map_par(gelu_erf) len {len} threads {t}");
        }
    }
}

/// erf by its Maclaurin series (alternating), summed in f64 with enough terms; accurate to
/// ~1e-14 for |z| <= 3 (the largest term is ~1e3 there).
fn erf_taylor(z: f64) -> f64 {
    let mut sum = 0.0;
    let mut pow = z; // z^(2n+1) / n!
    for n in 0..200 {
        let t = pow / (2 * n + 1) as f64;
        sum += if n % 2 == 0 { t } else { -t };
        pow *= z * z / (n + 1) as f64;
    }
    sum * 2.0 / std::f64::consts::PI.sqrt()
}

#[test]
fn erf_and_gelu() {
    // Documented values (e.g. Abramowitz & Stegun table 7.1; match Python math.erf/erfc).
    for &(z, e) in &[(0.5, 0.5204998778130465), (1.0, 0.8427007929497149), (2.0, 0.9953222650189527)] {
        assert!((ops::erf(z) - e).abs() < 1e-15, "erf({z}) = {}", ops::erf(z));
        assert!((ops::erf(-z) + e).abs() < 1e-15);
    }
    for &(z, e) in &[(3.0, 2.2090496998585438e-05), (5.0, 1.5374597944280351e-12)] {
        assert!(((ops::erfc(z) - e) / e).abs() < 1e-13, "erfc({z}) = {}", ops::erfc(z));
    }
    for i in -300..=300 {
        let z = i as f64 * 0.01;
        let t = erf_taylor(z);
        assert!((ops::erf(z) - t).abs() < 1e-13, "erf({z}): {} vs series {t}", ops::erf(z));
    }
    // GELU against the erf identity, and the tanh form against its formula.
    let xs: Vec<f32> = (-120..=120).map(|i| i as f32 * 0.05).collect();
    let (mut ge, mut gt) = (xs.clone(), xs.clone());
    ops::gelu_erf(&mut ge);
    ops::gelu_tanh(&mut gt);
    for i in 0..xs.len() {
        let x = xs[i] as f64;
        let z = x / 2f64.sqrt();
        let want = if z.abs() <= 3.0 { 0.5 * x * (1.0 + erf_taylor(z)) } else { 0.5 * x * ops::erfc(-z) };
        assert!(close(ge[i], want, 2e-7, 1e-12), "gelu_erf({x}) = {} want {want}", ge[i]);
        let c = (2.0 / std::f64::consts::PI).sqrt();
        let wt = 0.5 * x * (1.0 + (c * (x + 0.044715 * x * x * x)).tanh());
        assert!(close(gt[i], wt, 2e-7, 1e-12), "gelu_tanh({x})");
    }
    let mut v = [0.0f32, 1.0, -1.0];
    ops::gelu_erf(&mut v);
    assert!((v[1] - 0.841_344_7).abs() < 1e-7 && (v[2] + 0.158_655_3).abs() < 1e-7, "{v:?}");
}

#[test]
fn exp_polynomials_against_libm() {
    // f32: within 2 ulp of the correctly rounded value over the unclamped range
    let mut worst = 0.0f64;
    for i in -873_300..=883_700 {
        let x = i as f32 * 1e-4;
        let want = (x as f64).exp();
        let got = ops::exp_f32(x) as f64;
        let ulp = (want as f32).abs() * f32::EPSILON;
        worst = worst.max((got - want).abs() / ulp as f64);
    }
    assert!(worst <= 2.0, "exp_f32: worst {worst} ulp");
    assert!(ops::exp_f32(f32::NAN).is_nan());
    assert_eq!(ops::exp_f32(0.0), 1.0);
    let (lo, hi) = (ops::exp_f32(-1e4), ops::exp_f32(1e4));
    assert!(lo > 0.0 && lo.is_normal() && lo < 1.3e-38 && hi.is_finite() && hi > 2.0e38, "clamped ends {lo} {hi}");
    // f64: within a few ulp (6e-16 relative) over the unclamped range
    let mut worst = 0.0f64;
    for i in -70_800..=70_899 {
        let x = i as f64 * 0.01 + 0.003_7;
        let want = x.exp();
        worst = worst.max(((ops::exp_f64(x) - want) / want).abs());
    }
    assert!(worst <= 6e-16, "exp_f64: worst relative error {worst:e}");
    assert!(ops::exp_f64(f64::NAN).is_nan());
}

#[test]
fn softmax_stable() {
    let mut x = vec![1000.0f32, 1001.0, 999.0, -1e30];
    ops::softmax(&mut x);
    let e = [(-1.0f64).exp(), 1.0, (-2.0f64).exp(), 0.0];
    let s: f64 = e.iter().sum();
    for i in 0..4 {
        assert!(close(x[i], e[i] / s, 1e-6, 1e-9), "{x:?}");
    }
    let mut one = [5.0f32];
    ops::softmax(&mut one);
    assert_eq!(one, [1.0]);
}

#[test]
fn rope_inv_freq_like_hf() {
    let mut f = vec![0.0f64; 64];
    ops::rope_inv_freq(128, 1_000_000.0, &mut f);
    assert_eq!(f[0], 1.0);
    for i in 0..64 {
        let e = (2 * i) as f32 / 128.0;
        let want = (1.0 / 1_000_000f64.powf(e as f64)) as f32 as f64;
        assert_eq!(f[i], want);
        assert_eq!(f[i] as f32 as f64, f[i], "stored value must be an f32");
    }
    assert!((f[1] - 1.0 / 1e6f64.powf(1.0 / 64.0)).abs() < 1e-7);
}

/// HF apply_multimodal_rotary_pos_emb in f64: cos/sin of cat(freqs, freqs), split by
/// mrope_section * 2, chunk j from axis j % 3; q*cos + rotate_half(q)*sin.
fn mrope_ref(x: &[f32], m: usize, nh: usize, hd: usize, pos: &[i64], sec: [usize; 3], inv: &[f64]) -> Vec<f64> {
    let half = hd / 2;
    let mut axis_of = Vec::new();
    for rep in 0..2 {
        let _ = rep;
        for (s, &len) in sec.iter().enumerate() {
            axis_of.extend(std::iter::repeat_n(s, len));
        }
    }
    assert_eq!(axis_of.len(), hd);
    let mut out = vec![0.0; x.len()];
    for r in 0..m {
        for h in 0..nh {
            let b = (r * nh + h) * hd;
            for d in 0..hd {
                let a = axis_of[d];
                let ang = pos[a * m + r] as f64 * inv[d % half];
                let rot = if d < half { -(x[b + d + half] as f64) } else { x[b + d - half] as f64 };
                out[b + d] = x[b + d] as f64 * ang.cos() + rot * ang.sin();
            }
        }
    }
    out
}

#[test]
fn mrope_matches_hf_formula() {
    let mut rng = Rng(11);
    for &(hd, sec) in &[(16usize, [2usize, 3, 3]), (128, [16, 24, 24]), (8, [4, 0, 0]), (12, [0, 6, 0])] {
        let (m, nh) = (7usize, 3usize);
        let mut inv = vec![0.0f64; hd / 2];
        ops::rope_inv_freq(hd, 10000.0, &mut inv);
        let pos: Vec<i64> = (0..3 * m).map(|i| ((i * 37) % 500) as i64 + (i / m) as i64 * 3).collect();
        let x = rng.vec(m * nh * hd);
        let want = mrope_ref(&x, m, nh, hd, &pos, sec, &inv);
        let mut got = x.clone();
        ops::mrope(&mut got, m, nh, hd, &pos, sec, &inv);
        for i in 0..got.len() {
            assert!((got[i] as f64 - want[i]).abs() < 1e-6, "hd={hd} sec={sec:?} [{i}] {} vs {}", got[i], want[i]);
        }
    }
}

/// The strided form (a column block of a fused buffer, positions with a row capacity beyond m)
/// rotates exactly what the contiguous form rotates and leaves the other columns alone.
#[test]
fn mrope_strided_matches_contiguous() {
    let mut rng = Rng(12);
    let (m, nh, hd, sec) = (5usize, 2usize, 16usize, [4usize, 4, 0]);
    let (stride, off, pos_stride) = (3 * nh * hd + 3, nh * hd + 1, m + 4);
    let mut inv = vec![0.0f64; hd / 2];
    ops::rope_inv_freq(hd, 10000.0, &mut inv);
    let pos_packed: Vec<i64> = (0..3 * m).map(|i| ((i * 29) % 97) as i64).collect();
    let mut pos = vec![-7i64; 3 * pos_stride];
    for a in 0..3 {
        pos[a * pos_stride..a * pos_stride + m].copy_from_slice(&pos_packed[a * m..(a + 1) * m]);
    }
    let fused = rng.vec(off + (m - 1) * stride + nh * hd + 5);
    let mut block: Vec<f32> = (0..m).flat_map(|r| fused[off + r * stride..off + r * stride + nh * hd].to_vec()).collect();
    ops::mrope(&mut block, m, nh, hd, &pos_packed, sec, &inv);
    let mut got = fused.clone();
    ops::mrope_strided(&mut got[off..], stride, m, nh, hd, &pos, pos_stride, sec, &inv);
    for i in 0..got.len() {
        let in_block = i >= off && (i - off) % stride < nh * hd && (i - off) / stride < m;
        let want = if in_block { block[(i - off) / stride * nh * hd + (i - off) % stride] } else { fused[i] };
        assert_eq!(got[i].to_bits(), want.to_bits(), "[{i}] (in block: {in_block})");
    }
    // the table form (one table of more rows than used, applied to the same block) is the same
    // bit for bit, and touches nothing outside the block
    let mut table = vec![f32::NAN; (m + 2) * hd];
    ops::mrope_table(m, hd, &pos, pos_stride, sec, &inv, &mut table);
    let mut tab = fused.clone();
    ops::mrope_apply(&mut tab[off..], stride, m, nh, hd, &table);
    assert!(tab.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "mrope_apply differs from mrope_strided");
    assert!(table[m * hd..].iter().all(|v| v.is_nan()), "mrope_table wrote past m rows");
}

fn attention_ref(q: &[f32], m: usize, nh: usize, kvh: usize, hd: usize, kc: &[f32], vc: &[f32], cap: usize, start: usize) -> Vec<f64> {
    let g = nh / kvh;
    let mut out = vec![0.0; m * nh * hd];
    for r in 0..m {
        for h in 0..nh {
            let kv = h / g;
            let len = start + r + 1;
            let qr = &q[(r * nh + h) * hd..][..hd];
            let s: Vec<f64> = (0..len).map(|p| (0..hd).map(|d| qr[d] as f64 * kc[(kv * cap + p) * hd + d] as f64).sum::<f64>() / (hd as f64).sqrt()).collect();
            let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|v| (v - mx).exp()).collect();
            let z: f64 = e.iter().sum();
            for d in 0..hd {
                out[(r * nh + h) * hd + d] = (0..len).map(|p| e[p] / z * vc[(kv * cap + p) * hd + d] as f64).sum();
            }
        }
    }
    out
}

#[test]
fn attention_matches_naive_gqa() {
    let mut rng = Rng(99);
    for &(nh, kvh) in &[(4usize, 4usize), (4, 2), (6, 2), (14, 2), (7, 1)] {
        for &hd in &[16usize, 13] {
            // m >= 8: Kernels::attention's matmul form (prefill), with and without cached rows
            for &(m, start) in &[(1usize, 0usize), (1, 9), (5, 0), (3, 4), (8, 20), (12, 0), (16, 9)] {
                let cap = 32;
                let q: Vec<f32> = rng.vec(m * nh * hd).iter().map(|v| v * 2.0).collect();
                let kc: Vec<f32> = rng.vec(kvh * cap * hd).iter().map(|v| v * 2.0).collect();
                let vc = rng.vec(kvh * cap * hd);
                let want = attention_ref(&q, m, nh, kvh, hd, &kc, &vc, cap, start);
                for t in [1usize, 3] {
                    let pool = ThreadPool::new(t);
                    let mut scores = vec![0.0f32; t * cap];
                    let mut out = vec![f32::NAN; m * nh * hd];
                    ops::attention(ops::attention_row, &pool, &q, m, nh, kvh, hd, &kc, &vc, cap, start, &mut scores, &mut out);
                    for i in 0..out.len() {
                        assert!(close(out[i], want[i], 1e-5, 1e-6), "nh={nh} kvh={kvh} hd={hd} m={m} start={start} t={t} [{i}] {} vs {}", out[i], want[i]);
                    }
                    let mut scratch = vec![f32::NAN; t * Kernels::attention_scratch(m, cap, hd)];
                    for (name, kern) in [("detected", Kernels::detect()), ("scalar", Kernels::scalar())] {
                        out.fill(f32::NAN);
                        kern.attention(&pool, &q, m, nh, kvh, hd, &kc, &vc, cap, start, &mut scratch, &mut out);
                        for i in 0..out.len() {
                            assert!(
                                close(out[i], want[i], 1e-5, 1e-6),
                                "{name} table: nh={nh} kvh={kvh} hd={hd} m={m} start={start} t={t} [{i}] {} vs {}",
                                out[i],
                                want[i]
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn attention_full_matches_naive() {
    let mut rng = Rng(11);
    for &(m, n, heads, hd, extra) in &[
        (1usize, 1usize, 1usize, 4usize, 0usize),
        (5, 7, 3, 8, 0),
        (9, 4, 2, 16, 5),
        (67, 6, 4, 8, 3),
        (40, 64, 2, 64, 0),
        (19, 6, 8, 64, 7),
        (33, 45, 3, 37, 2),
    ] {
        let w = heads * hd;
        let (qs, ks) = (w + extra, w + 2 * extra);
        let q: Vec<f32> = rng.vec(m * qs).iter().map(|v| v * 2.0).collect();
        let k: Vec<f32> = rng.vec(n * ks).iter().map(|v| v * 2.0).collect();
        let v = rng.vec(n * ks);
        for threads in [1usize, 3] {
            let pool = ThreadPool::new(threads);
            let mut scores = vec![0f32; threads * n.max(Kernels::attention_full_scratch(m, n, hd))];
            let mut out = vec![0f32; m * w];
            let mut out_d = vec![f32::NAN; m * w];
            ops::attention_full(&pool, &q, qs, m, &k, &v, ks, n, heads, hd, &mut scores, &mut out);
            // the matmul form, with the detected and the scalar kernel tables
            Kernels::detect().attention_full(&pool, &q, qs, m, &k, &v, ks, n, heads, hd, &mut scores, &mut out_d);
            let mut out_s = vec![f32::NAN; m * w];
            Kernels::scalar().attention_full(&pool, &q, qs, m, &k, &v, ks, n, heads, hd, &mut scores, &mut out_s);
            for r in 0..m {
                for h in 0..heads {
                    let s: Vec<f64> = (0..n)
                        .map(|p| (0..hd).map(|i| q[r * qs + h * hd + i] as f64 * k[p * ks + h * hd + i] as f64).sum::<f64>() / (hd as f64).sqrt())
                        .collect();
                    let mx = s.iter().cloned().fold(f64::MIN, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - mx).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for i in 0..hd {
                        let want: f64 = (0..n).map(|p| e[p] / z * v[p * ks + h * hd + i] as f64).sum();
                        let got = out[r * w + h * hd + i];
                        assert!(close(got, want, 1e-5, 1e-6), "m{m} n{n} h{h} [{r},{i}] {got} vs {want}");
                        let got = out_d[r * w + h * hd + i];
                        assert!(close(got, want, 1e-5, 1e-6), "detected: m{m} n{n} h{h} [{r},{i}] {got} vs {want}");
                        let got = out_s[r * w + h * hd + i];
                        assert!(close(got, want, 1e-5, 1e-6), "scalar table: m{m} n{n} h{h} [{r},{i}] {got} vs {want}");
                    }
                }
            }
        }
    }
}

#[test]
fn varnorm_is_timm_unbiased_uncentred() {
    let mut rng = Rng(5);
    let (m, d) = (4usize, 33usize);
    let x: Vec<f32> = rng.vec(m * d).iter().map(|v| v * 3.0 + 0.7).collect();
    let wv = rng.vec(d);
    let mut wb = Vec::new();
    encode_all(WType::F32, &wv, &mut wb);
    let w = WVec { bytes: &wb, wtype: WType::F32, len: d };
    let mut out = vec![0f32; m * d];
    ops::varnorm(&x, w, 1e-6, &mut out);
    for r in 0..m {
        let xr: Vec<f64> = x[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
        let mean = xr.iter().sum::<f64>() / d as f64;
        let var = xr.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (d as f64 - 1.0);
        for i in 0..d {
            // x is not centred: only the scale uses the variance
            let want = xr[i] / (var + 1e-6).sqrt() * wv[i] as f64;
            assert!(close(out[r * d + i], want, 1e-6, 1e-7), "[{r},{i}] {} vs {want}", out[r * d + i]);
        }
    }
}

/// Every element-wise table this CPU runs gives the baseline's bits: activations on lengths with
/// and without vector tails, over ordinary values, the exp clamps, the GELU erf tails, zeros,
/// subnormals and non-finite values; both norms on several widths and weight formats.
#[test]
fn elementwise_variants_are_bit_identical() {
    let mut rng = Rng(0xE1E);
    let base = ops::Elementwise::baseline();
    let variants = ops::Elementwise::variants();
    let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    for v in &variants {
        for len in [1usize, 7, 8, 9, 31, 64, 65, 1000] {
            let mut x: Vec<f32> = rng.vec(len).iter().map(|v| v * 12.0).collect();
            let specials = [0.0, -0.0, 1e-40, -3.6, 3.6, 90.0, -90.0, 1e30, f32::NAN, f32::INFINITY, f32::NEG_INFINITY];
            for (i, s) in specials.iter().enumerate() {
                if i < len {
                    x[(i * 7) % len] = *s;
                }
            }
            let up = rng.vec(len);
            type ActFn = fn(&mut [f32]);
            let acts: [(&str, ActFn, ActFn); 4] = [
                ("silu", base.silu, v.silu),
                ("sigmoid", base.sigmoid, v.sigmoid),
                ("gelu_erf", base.gelu_erf, v.gelu_erf),
                ("gelu_tanh", base.gelu_tanh, v.gelu_tanh),
            ];
            for (name, fb, fv) in acts {
                let (mut a, mut b) = (x.clone(), x.clone());
                fb(&mut a);
                fv(&mut b);
                assert!(same(&a, &b), "{} {name} len {len}", v.name);
            }
            let (mut a, mut b) = (x.clone(), x.clone());
            (base.silu_mul)(&mut a, &up);
            (v.silu_mul)(&mut b, &up);
            assert!(same(&a, &b), "{} silu_mul len {len}", v.name);
            let fin: Vec<f32> = x.iter().map(|v| if v.is_finite() { v.clamp(-80.0, 80.0) } else { 1.0 }).collect();
            let (mut a, mut b) = (fin.clone(), fin.clone());
            (base.softmax)(&mut a);
            (v.softmax)(&mut b);
            assert!(same(&a, &b), "{} softmax len {len}", v.name);
            for hd in [3usize, 64, 80] {
                let (q, k, vv) = (rng.vec(hd), rng.vec(len * hd), rng.vec(len * hd));
                let (mut sa, mut sb, mut oa, mut ob) = (vec![0f32; len], vec![0f32; len], vec![0f32; hd], vec![0f32; hd]);
                (base.attention_row)(&q, &k, &vv, 0.125, &mut sa, &mut oa);
                (v.attention_row)(&q, &k, &vv, 0.125, &mut sb, &mut ob);
                assert!(same(&oa, &ob) && same(&sa, &sb), "{} attention_row len {len} hd {hd}", v.name);
            }
        }
        for (d, wt) in [(1usize, WType::F32), (17, WType::BF16), (64, WType::F16), (896, WType::F32), (5000, WType::BF16)] {
            let m = 3;
            let x: Vec<f32> = rng.vec(m * d).iter().map(|v| v * 40.0).collect();
            let mut wb = Vec::new();
            encode_all(wt, &rng.vec(d), &mut wb);
            let w = WVec { bytes: &wb, wtype: wt, len: d };
            for (name, fb, fv) in [("rmsnorm", base.rmsnorm, v.rmsnorm), ("varnorm", base.varnorm, v.varnorm)] {
                let (mut a, mut b) = (vec![0f32; m * d], vec![0f32; m * d]);
                fb(&x, w, 1e-6, &mut a);
                fv(&x, w, 1e-6, &mut b);
                assert!(same(&a, &b), "{} {name} d {d} {wt}", v.name);
            }
        }
    }
    eprintln!("element-wise tables checked: {}", variants.iter().map(|v| v.name).collect::<Vec<_>>().join(", "));
}
