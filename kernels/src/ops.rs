//! Elementwise ops, normalization, rotary embedding and attention of the Qwen2.5-VL decoder
//! (and the activations the ViT and the action model need), following Hugging Face
//! transformers `qwen2_5_vl` (Qwen2RMSNorm, apply_multimodal_rotary_pos_emb with rotate_half,
//! eager causal GQA attention) and `activations.py` (GELU erf / tanh).
//!
//! Portable Rust, no intrinsics: these are O(m·d) next to the O(m·d²) matmuls, but at the
//! profile's scale (issue 14: norms, activations and the softmax were a third of the vision
//! tower and the action model) they must vectorize. So every hot loop is branch-free and
//! written with independent partial sums, which LLVM vectorizes at the baseline ISA:
//! exp is a polynomial with Cody–Waite range reduction (`exp_f32`, `exp_f64`) instead of a libm
//! call per element, weight vectors are decoded once per call, and the statistics of the norms
//! stay in f64 (partial sums). Single-threaded unless noted. Buffers are documented as
//! `dtype [shape]`, row-major (kernels/README.md).

use crate::pool::ThreadPool;
use crate::{SyncPtr, WVec};

/// Widest row whose weight vector the norms decode once per call onto the stack (the 3B text
/// width is 2048; wider rows decode per row).
const NORM_STACK: usize = 4096;

/// Sum of `f(v)` over `x` in f64 with 8 independent partial sums (vectorizable).
#[inline(always)]
fn sum_f64(x: &[f32], f: impl Fn(f64) -> f64) -> f64 {
    let mut acc = [0.0f64; 8];
    let c = x.chunks_exact(8);
    let r = c.remainder();
    for ch in c {
        for l in 0..8 {
            acc[l] += f(ch[l] as f64);
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for &v in r {
        s += f(v as f64);
    }
    s
}

/// out[r] = x[r] · scale(x[r]) · w for each row of width d = w.len, with the weight decoded
/// once (rows up to [`NORM_STACK`]).
#[inline(always)]
fn scale_rows(x: &[f32], w: WVec, out: &mut [f32], scale: impl Fn(&[f32]) -> f32) {
    let d = w.len;
    let mut wbuf = [0.0f32; NORM_STACK];
    let once = d <= NORM_STACK;
    if once {
        for (i, t) in wbuf[..d].iter_mut().enumerate() {
            *t = w.get(i);
        }
    }
    for (xr, or) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let inv = scale(xr);
        if once {
            for ((o, &v), &wv) in or.iter_mut().zip(xr).zip(&wbuf[..d]) {
                *o = (v * inv) * wv;
            }
        } else {
            for (i, (o, &v)) in or.iter_mut().zip(xr).enumerate() {
                *o = (v * inv) * w.get(i);
            }
        }
    }
}

/// out[r] = x[r] * rsqrt(mean(x[r]^2) + eps) * w for each row of width d = w.len
/// (HF Qwen2RMSNorm: f32 compute, the weight multiplies the normalized row).
/// The mean of squares is accumulated in f64: it is one value per row and avoids the
/// summation-order differences an f32 sum would have against the f64 reference.
#[inline(always)]
pub fn rmsnorm(x: &[f32] /* f32 [m, d] */, w: WVec, eps: f32, out: &mut [f32] /* f32 [m, d] */) {
    let d = w.len;
    if d == 0 {
        return;
    }
    debug_assert!(x.len().is_multiple_of(d) && out.len() >= x.len());
    scale_rows(x, w, out, |xr| {
        let ss = sum_f64(xr, |v| v * v);
        (1.0 / (ss / d as f64 + eps as f64).sqrt()) as f32
    });
}

/// y[r, :] += b (bias add; rows of width b.len).
pub fn add_bias(y: &mut [f32] /* f32 [m, n] */, b: WVec) {
    let n = b.len;
    if n == 0 {
        return;
    }
    // Decode the bias once per chunk of 64 (not once per row: a per-element decode of a bf16 or
    // q8_0 vector for each of m rows cost as much as the add), then add it to every row.
    let mut buf = [0.0f32; 64];
    let mut j0 = 0;
    while j0 < n {
        let j1 = (j0 + 64).min(n);
        for (j, t) in (j0..j1).zip(buf.iter_mut()) {
            *t = b.get(j);
        }
        for row in y.chunks_exact_mut(n) {
            for (v, t) in row[j0..j1].iter_mut().zip(&buf) {
                *v += *t;
            }
        }
        j0 = j1;
    }
}

/// inv_freq[i] = 1 / theta^(2i / head_dim), i < head_dim/2, reproducing HF's rounding:
/// HF builds the exponent in float32 (`torch.arange(0, dim, 2, dtype=torch.int64).float() / dim`)
/// and keeps inv_freq as a float32 buffer, which the float64 reference later casts to float64.
/// So: exponent in f32, `1 / theta^e` in f64, rounded to f32, stored widened back to f64.
pub fn rope_inv_freq(head_dim: usize, theta: f64, inv_freq: &mut [f64] /* f64 [head_dim/2] */) {
    for (i, f) in inv_freq.iter_mut().take(head_dim / 2).enumerate() {
        let e = (2 * i) as f32 / head_dim as f32;
        *f = ((1.0 / theta.powf(e as f64)) as f32) as f64;
    }
}

/// Multimodal RoPE (rotate_half convention) in place on x: f32 [m, n_heads, head_dim].
/// Frequency index i < head_dim/2 belongs to section s (consecutive ranges of lengths
/// `sections`, summing to head_dim/2) and rotates by pos[s*m + r] (pos: i64 [3, m]) for row r.
/// This is HF's `apply_multimodal_rotary_pos_emb`: cos/sin of `cat(freqs, freqs)` split by
/// `mrope_section * 2`, chunk j taken from axis j % 3 — dims i and i + head_dim/2 share a freq.
/// angle = pos * inv_freq[i] in f64 (the reference precision), cos/sin rounded to f32, and the
/// rotation itself in f32 as HF does on f32 activations. 1-D RoPE: sections = [head_dim/2, 0, 0].
pub fn mrope(
    x: &mut [f32], /* f32 [m, n_heads, head_dim] */
    m: usize,
    n_heads: usize,
    head_dim: usize,
    pos: &[i64], /* i64 [3, m] */
    sections: [usize; 3],
    inv_freq: &[f64], /* f64 [head_dim/2] */
) {
    mrope_strided(x, n_heads * head_dim, m, n_heads, head_dim, pos, m, sections, inv_freq);
}

/// [`mrope`] over rows `stride` floats apart (the q or k column block of a fused qkv buffer:
/// row r starts at x[r·stride]) with positions i64 [3, pos_stride] (row r of axis s at
/// pos[s·pos_stride + r]; pos_stride >= m).
#[allow(clippy::too_many_arguments)]
pub fn mrope_strided(
    x: &mut [f32], /* f32 [m, stride], heads in the first n_heads*head_dim of each row */
    stride: usize,
    m: usize,
    n_heads: usize,
    head_dim: usize,
    pos: &[i64], /* i64 [3, pos_stride] */
    pos_stride: usize,
    sections: [usize; 3],
    inv_freq: &[f64], /* f64 [head_dim/2] */
) {
    let half = head_dim / 2;
    debug_assert!(sections.iter().sum::<usize>() == half, "mrope sections {sections:?} must sum to head_dim/2 = {half}");
    debug_assert!(m == 0 || (x.len() >= (m - 1) * stride + n_heads * head_dim && pos.len() >= 2 * pos_stride + m && pos_stride >= m));
    debug_assert!(inv_freq.len() >= half);
    for r in 0..m {
        let mut i = 0;
        for (s, &len) in sections.iter().enumerate() {
            let p = if len > 0 { pos[s * pos_stride + r] as f64 } else { 0.0 };
            for (fi, &f) in inv_freq.iter().enumerate().take((i + len).min(half)).skip(i) {
                let (cos, sin) = rope_angle(p, f);
                rotate(x, r * stride, n_heads, head_dim, fi, cos, sin);
            }
            i += len;
        }
    }
}

/// cos and sin of the angle pos · inv_freq (in f64, the reference's precision), rounded to f32.
#[inline]
fn rope_angle(p: f64, inv_freq: f64) -> (f32, f32) {
    let a = p * inv_freq;
    (a.cos() as f32, a.sin() as f32)
}

/// Rotates the pair (fi, fi + head_dim/2) of every head of the row at x[base..] in f32.
#[inline]
fn rotate(x: &mut [f32], base: usize, n_heads: usize, head_dim: usize, fi: usize, cos: f32, sin: f32) {
    let half = head_dim / 2;
    for h in 0..n_heads {
        let b = base + h * head_dim;
        let (x1, x2) = (x[b + fi], x[b + fi + half]);
        x[b + fi] = x1 * cos - x2 * sin;
        x[b + fi + half] = x2 * cos + x1 * sin;
    }
}

/// The cos / sin table of [`mrope_strided`] for its first m rows: table f32 [m, 2, head_dim/2]
/// (each row's cosines, then its sines), the values it computes, so that [`mrope_apply`] with
/// the table gives its result bit for bit. Every q and k of every layer of a stage rotates by the
/// same positions: one table serves them all (the CPU executor caches it per stage run) instead
/// of a libm sin and cos per row, frequency and op.
pub fn mrope_table(
    m: usize,
    head_dim: usize,
    pos: &[i64], /* i64 [3, pos_stride] */
    pos_stride: usize,
    sections: [usize; 3],
    inv_freq: &[f64],
    table: &mut [f32],
) {
    let half = head_dim / 2;
    debug_assert!(sections.iter().sum::<usize>() == half && table.len() >= m * head_dim && inv_freq.len() >= half);
    for r in 0..m {
        let mut i = 0;
        for (s, &len) in sections.iter().enumerate() {
            let p = if len > 0 { pos[s * pos_stride + r] as f64 } else { 0.0 };
            for fi in i..(i + len).min(half) {
                let (cos, sin) = rope_angle(p, inv_freq[fi]);
                table[r * head_dim + fi] = cos;
                table[r * head_dim + half + fi] = sin;
            }
            i += len;
        }
    }
}

/// [`mrope_strided`] with the angles from a [`mrope_table`] of at least m rows.
pub fn mrope_apply(
    x: &mut [f32], /* f32 [m, stride] */
    stride: usize,
    m: usize,
    n_heads: usize,
    head_dim: usize,
    table: &[f32], /* f32 [>= m, 2, head_dim/2] */
) {
    let half = head_dim / 2;
    debug_assert!(m == 0 || (x.len() >= (m - 1) * stride + n_heads * head_dim && table.len() >= m * head_dim));
    for r in 0..m {
        let (cos, sin) = table[r * head_dim..(r + 1) * head_dim].split_at(half);
        for h in 0..n_heads {
            let (x1, x2) = x[r * stride + h * head_dim..r * stride + (h + 1) * head_dim].split_at_mut(half);
            // contiguous in the frequency: vectorizes (the per-element arithmetic is rotate's)
            for fi in 0..half {
                let (a, b) = (x1[fi], x2[fi]);
                x1[fi] = a * cos[fi] - b * sin[fi];
                x2[fi] = b * cos[fi] + a * sin[fi];
            }
        }
    }
}

/// e^x in f32, branch-free (vectorizes): n = round(x·log2 e) by the 1.5·2^23 trick,
/// r = x − n·ln 2 in two parts (Cody–Waite), e^r by its Taylor polynomial to r^7 (|r| ≤ ln2/2:
/// truncation < 4e-9 relative), times 2^n through the exponent bits. x is clamped to
/// [−87.33, 88.37] (the result stays normal: 1.2e-38 at the bottom instead of a subnormal or 0,
/// 2.4e38 at the top instead of +inf); NaN stays NaN. Within 2 ulp (tests/ops.rs).
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75; // ln 2 with its low 12 mantissa bits zero: n·LN2_HI is exact
    const LN2_LO: f32 = 1.428_606_8e-6;
    const MAGIC: f32 = 12_582_912.0; // 1.5 · 2^23: adding it rounds to an integer
    let x = x.clamp(-87.33, 88.37);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // The low mantissa bits of t hold n in [-126, 127] (two's complement): 2^n = (n + 127) << 23,
    // integer ops only (an `as i32` cast would not vectorize). A NaN x gives a NaN p.
    p * f32::from_bits(t.to_bits().wrapping_sub(MAGIC.to_bits()).wrapping_add(127) << 23)
}

/// e^x in f64, branch-free: as [`exp_f32`] with the 1.5·2^52 rounding trick and the Taylor
/// polynomial to r^13 (truncation < 1e-17 relative); x clamped to [−708, 709]. For the
/// activations the reference computes in f64 (GELU tanh) at f64-like accuracy.
#[inline(always)]
pub fn exp_f64(x: f64) -> f64 {
    const LN2_HI: f64 = 0.693_147_180_369_123_8; // ln 2, low mantissa bits zero
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    const MAGIC: f64 = 6_755_399_441_055_744.0; // 1.5 · 2^52
    let x = x.clamp(-708.0, 709.0);
    let t = x * std::f64::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 6_227_020_800.0;
    for c in [
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
    // the low bits of t hold n (two's complement, |n| < 2^31): 2^n = (n + 1023) << 52
    let nb = t.to_bits().wrapping_sub(MAGIC.to_bits()).wrapping_add(1023) << 52;
    p * f64::from_bits(nb)
}

/// Elements below which the `*_par` forms run on the calling thread only (waking the pool costs
/// more than 16k elements of exp).
const PAR_MIN: usize = 16 * 1024;

/// Runs `f(lo, hi)` for one contiguous chunk [lo, hi) of 0..len per pool thread (on the caller
/// alone below [`PAR_MIN`] elements or with one thread); the chunks are disjoint and cover 0..len.
fn par_chunks(pool: &ThreadPool, len: usize, f: &(dyn Fn(usize, usize) + Sync)) {
    let t = pool.n_threads().max(1);
    if len < PAR_MIN || t == 1 {
        return f(0, len);
    }
    pool.run(t, &|c, _| f(len * c / t, len * (c + 1) / t));
}

/// `f` over contiguous chunks of `x`, one per pool thread (`x.len() < PAR_MIN`: on the caller).
pub fn map_par(pool: &ThreadPool, x: &mut [f32], f: fn(&mut [f32])) {
    let xp = SyncPtr(x.as_mut_ptr());
    // SAFETY: par_chunks hands out disjoint ranges inside x, which stays borrowed until the
    // pool has joined.
    par_chunks(pool, x.len(), &|lo, hi| f(unsafe { std::slice::from_raw_parts_mut(xp.get().add(lo), hi - lo) }));
}

/// `f` (a [`silu_mul`]) over contiguous chunks, one per pool thread.
pub fn silu_mul_par(pool: &ThreadPool, gate: &mut [f32], up: &[f32], f: fn(&mut [f32], &[f32])) {
    assert!(up.len() >= gate.len(), "silu_mul_par: up shorter than gate");
    let gp = SyncPtr(gate.as_mut_ptr());
    // SAFETY: as in `map_par` (up is only read).
    par_chunks(pool, gate.len(), &|lo, hi| f(unsafe { std::slice::from_raw_parts_mut(gp.get().add(lo), hi - lo) }, &up[lo..hi]));
}

/// The element-wise ops and norms the executors run, resolved once per CPU
/// ([`Elementwise::detect`]): the portable functions of this module, or the same bodies compiled
/// with AVX2 + FMA enabled (twice the vector width of the x86-64 baseline's SSE2). Rust never
/// contracts `a · b + c` into an FMA and LLVM does not reassociate float sums, so both give the
/// same bits (test `elementwise_variants_are_bit_identical`).
#[derive(Clone, Copy, Debug)]
pub struct Elementwise {
    pub name: &'static str,
    pub silu: fn(&mut [f32]),
    pub sigmoid: fn(&mut [f32]),
    pub gelu_erf: fn(&mut [f32]),
    pub gelu_tanh: fn(&mut [f32]),
    pub silu_mul: fn(&mut [f32], &[f32]),
    pub rmsnorm: fn(&[f32], WVec, f32, &mut [f32]),
    pub varnorm: fn(&[f32], WVec, f32, &mut [f32]),
    pub softmax: fn(&mut [f32]),
    pub attention_row: AttentionRowFn,
}

impl Elementwise {
    /// The portable functions (the reference of the others).
    pub fn baseline() -> Elementwise {
        Elementwise { name: "baseline", silu, sigmoid, gelu_erf, gelu_tanh, silu_mul, rmsnorm, varnorm, softmax, attention_row }
    }

    /// Every table this CPU can run, the baseline first.
    pub fn variants() -> Vec<Elementwise> {
        #[cfg_attr(not(target_arch = "x86_64"), allow(unused_mut))]
        let mut v = vec![Elementwise::baseline()];
        // (aarch64: NEON is the baseline, and nothing wider is detected)
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: both features were detected.
            v.push(unsafe { avx2::table() });
        }
        v
    }

    /// The widest table this CPU can run.
    pub fn detect() -> Elementwise {
        Elementwise::variants().pop().unwrap_or_else(Elementwise::baseline)
    }
}

/// The module's bodies compiled with AVX2 + FMA (inlined into these leaves).
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Elementwise, WVec};

    #[target_feature(enable = "avx2,fma")]
    fn silu(x: &mut [f32]) {
        super::silu(x)
    }
    #[target_feature(enable = "avx2,fma")]
    fn sigmoid(x: &mut [f32]) {
        super::sigmoid(x)
    }
    #[target_feature(enable = "avx2,fma")]
    fn gelu_erf(x: &mut [f32]) {
        super::gelu_erf(x)
    }
    #[target_feature(enable = "avx2,fma")]
    fn gelu_tanh(x: &mut [f32]) {
        super::gelu_tanh(x)
    }
    #[target_feature(enable = "avx2,fma")]
    fn silu_mul(gate: &mut [f32], up: &[f32]) {
        super::silu_mul(gate, up)
    }
    #[target_feature(enable = "avx2,fma")]
    fn rmsnorm(x: &[f32], w: WVec, eps: f32, out: &mut [f32]) {
        super::rmsnorm(x, w, eps, out)
    }
    #[target_feature(enable = "avx2,fma")]
    fn varnorm(x: &[f32], w: WVec, eps: f32, out: &mut [f32]) {
        super::varnorm(x, w, eps, out)
    }
    #[target_feature(enable = "avx2,fma")]
    fn softmax(x: &mut [f32]) {
        super::softmax(x)
    }
    #[target_feature(enable = "avx2,fma")]
    fn attention_row(q: &[f32], k: &[f32], v: &[f32], scale: f32, s: &mut [f32], o: &mut [f32]) {
        super::attention_row(q, k, v, scale, s, o)
    }

    /// # Safety
    /// The CPU has AVX2 and FMA (the functions of the table assume them).
    pub(super) unsafe fn table() -> Elementwise {
        // SAFETY (every closure): the caller guarantees AVX2 and FMA.
        Elementwise {
            name: "avx2",
            silu: |x| unsafe { silu(x) },
            sigmoid: |x| unsafe { sigmoid(x) },
            gelu_erf: |x| unsafe { gelu_erf(x) },
            gelu_tanh: |x| unsafe { gelu_tanh(x) },
            silu_mul: |g, u| unsafe { silu_mul(g, u) },
            rmsnorm: |x, w, e, o| unsafe { rmsnorm(x, w, e, o) },
            varnorm: |x, w, e, o| unsafe { varnorm(x, w, e, o) },
            softmax: |x| unsafe { softmax(x) },
            attention_row: |q, k, v, c, s, o| unsafe { attention_row(q, k, v, c, s, o) },
        }
    }
}

/// gate[i] = silu(gate[i]) * up[i] (SwiGLU; silu(x) = x / (1 + exp(-x))).
#[inline(always)]
pub fn silu_mul(gate: &mut [f32] /* f32 [len] */, up: &[f32] /* f32 [len] */) {
    debug_assert!(up.len() >= gate.len());
    for (g, &u) in gate.iter_mut().zip(up) {
        *g = *g / (1.0 + exp_f32(-*g)) * u;
    }
}

/// silu(x) = x / (1 + exp(-x)) in place.
#[inline(always)]
pub fn silu(x: &mut [f32]) {
    for v in x {
        *v = *v / (1.0 + exp_f32(-*v));
    }
}

/// sigmoid(x) = 1 / (1 + exp(-x)) in place.
#[inline(always)]
pub fn sigmoid(x: &mut [f32]) {
    for v in x {
        *v = 1.0 / (1.0 + exp_f32(-*v));
    }
}

/// relu(x) = max(x, 0) in place (NaN stays NaN, as torch).
pub fn relu(x: &mut [f32]) {
    for v in x {
        if *v < 0.0 {
            *v = 0.0;
        }
    }
}

/// GELU, exact form (HF "gelu", torch `approximate='none'`): x·Φ(x) = x/2 · erfc(-x/√2),
/// computed in f64. Written with erfc so the negative tail keeps its relative accuracy instead
/// of cancelling in 1 + erf.
///
/// For |x/√2| < 2.5 (all but the far tails) erfc(-x/√2) = 1 ± erf(|x|/√2) by [`erf`]'s series,
/// which has no branch, so the loop vectorizes (a data-dependent loop and libm's exp cost ~30 ns
/// per element, 4 ms of the `small` vision merger). The tails take [`erfc`] from a saved copy of
/// the chunk.
#[inline(always)]
pub fn gelu_erf(x: &mut [f32]) {
    use std::f64::consts::FRAC_1_SQRT_2;
    const CHUNK: usize = 64;
    for chunk in x.chunks_mut(CHUNK) {
        let mut orig = [0f32; CHUNK];
        orig[..chunk.len()].copy_from_slice(chunk);
        for v in chunk.iter_mut() {
            let t = *v as f64;
            let e = erf_series((t * FRAC_1_SQRT_2).abs().min(ERF_SERIES_MAX));
            let c = if t >= 0.0 { 1.0 + e } else { 1.0 - e };
            *v = (0.5 * t * c) as f32;
        }
        for (v, &o) in chunk.iter_mut().zip(&orig) {
            let t = o as f64;
            // also NaN (incomparable)
            if (t * FRAC_1_SQRT_2).abs().partial_cmp(&ERF_SERIES_MAX) != Some(std::cmp::Ordering::Less) {
                *v = (0.5 * t * erfc(-t * FRAC_1_SQRT_2)) as f32;
            }
        }
    }
}

/// Where [`erf`] leaves its series for the continued fraction.
const ERF_SERIES_MAX: f64 = 2.5;
/// Terms of [`erf`]'s series past the first that reach 1e-17 of the sum for every x below
/// [`ERF_SERIES_MAX`] (38 at 2.5).
const ERF_TERMS: usize = 40;
/// The series' term ratios' divisors as reciprocals: 1 / (2n + 1), n = 1 ..= [`ERF_TERMS`].
const ERF_RECIP: [f64; ERF_TERMS] = {
    let mut r = [0.0; ERF_TERMS];
    let mut n = 0;
    while n < ERF_TERMS {
        r[n] = 1.0 / (2 * n + 3) as f64;
        n += 1;
    }
    r
};

/// GELU, tanh approximation (HF "gelu_pytorch_tanh", torch `approximate='tanh'`):
/// x/2 · (1 + tanh(√(2/π) · (x + 0.044715 x³))), computed in f64.
/// As x/2 · (1 + tanh u) = x / (1 + e^{-2u}), with [`exp_f64`] (vectorizes; no cancellation in
/// the negative tail).
#[inline(always)]
pub fn gelu_tanh(x: &mut [f32]) {
    const C: f64 = 0.797_884_560_802_865_4; // sqrt(2/pi)
    for v in x {
        let t = *v as f64;
        *v = (t / (1.0 + exp_f64(-2.0 * C * (t + 0.044715 * t * t * t)))) as f32;
    }
}

/// erf(x) in f64 (relative error ~1e-15): for |x| < 2.5 the all-positive series
/// erf(x) = 2/√π · e^{-x²} · Σ 2ⁿ x^{2n+1} / (2n+1)!! (Abramowitz & Stegun 7.1.6; no
/// cancellation), beyond that 1 − erfc(x) from the continued fraction.
pub fn erf(x: f64) -> f64 {
    if x.is_nan() {
        return x;
    }
    let a = x.abs();
    let r = if a < ERF_SERIES_MAX { erf_series(a) } else { 1.0 - erfc_cf(a) };
    r.copysign(x)
}

/// erfc(x) = 1 − erf(x) in f64, accurate in relative terms also in the far positive tail.
pub fn erfc(x: f64) -> f64 {
    if x.is_nan() {
        return x;
    }
    if x < 0.0 {
        2.0 - erfc(-x)
    } else if x < ERF_SERIES_MAX {
        1.0 - erf_series(x)
    } else {
        erfc_cf(x)
    }
}

/// A&S 7.1.6 for 0 ≤ x < [`ERF_SERIES_MAX`]: erf(x) = 2/√π · e^{-x²} · Σ 2ⁿ x^{2n+1} / (2n+1)!!,
/// always [`ERF_TERMS`] terms past the first (the ones past convergence are below 1e-17 of the
/// sum) with [`exp_f64`], branch-free so that [`gelu_erf`]'s loop vectorizes.
#[inline(always)]
fn erf_series(x: f64) -> f64 {
    let x2 = 2.0 * x * x;
    let (mut term, mut sum) = (x, x);
    for r in ERF_RECIP {
        term *= x2 * r;
        sum += term;
    }
    std::f64::consts::FRAC_2_SQRT_PI * exp_f64(-x * x) * sum
}

/// Laplace continued fraction erfc(x) = e^{-x²}/√π · 1/(x + (1/2)/(x + 1/(x + (3/2)/(x + …)))),
/// x ≥ 2.5, evaluated bottom-up; 40 levels give full f64 precision there.
fn erfc_cf(x: f64) -> f64 {
    let mut f = x;
    for n in (1..=40).rev() {
        f = x + (n as f64 * 0.5) / f;
    }
    (-x * x).exp() / (std::f64::consts::PI.sqrt() * f)
}

/// Numerically stable softmax in place (max-subtracted). An empty slice is left alone.
#[inline(always)]
pub fn softmax(x: &mut [f32]) {
    let mx = x.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    for v in x.iter_mut() {
        *v = exp_f32(*v - mx);
    }
    let mut acc = [0.0f32; 8];
    let c = x.chunks_exact(8);
    let mut sum = c.remainder().iter().sum::<f32>();
    for ch in c {
        for l in 0..8 {
            acc[l] += ch[l];
        }
    }
    sum += ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    let inv = 1.0 / sum;
    for v in x.iter_mut() {
        *v *= inv;
    }
}

/// Dot product with 8 independent partial sums (vectorizable without fast-math).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// One query row of [`attention`] over `s.len()` keys: s = q·kᵀ·scale (k, v: rows of `o.len()`
/// floats), softmax, o = s·v.
///
/// Both products are blocked for registers with [`dot`]'s and the plain loop's arithmetic
/// unchanged: the scores 8 keys at a time (8 lane sums each, then `dot`'s pairing and tail), the
/// output 64 columns at a time summed over the keys in order (a per-key axpy loaded and stored
/// all of o for every key).
#[inline(always)]
pub fn attention_row(q: &[f32], k: &[f32], v: &[f32], scale: f32, s: &mut [f32], o: &mut [f32]) {
    let (hd, len) = (o.len(), s.len());
    let h8 = hd / 8 * 8;
    let mut p = 0;
    while p + 8 <= len {
        let mut acc = [[0f32; 8]; 8]; // [key, lane]
        for c in (0..h8).step_by(8) {
            let qc = &q[c..c + 8];
            for (j, aj) in acc.iter_mut().enumerate() {
                let kr = &k[(p + j) * hd + c..][..8];
                for l in 0..8 {
                    aj[l] += qc[l] * kr[l];
                }
            }
        }
        for (j, a) in acc.iter().enumerate() {
            let mut t = ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]));
            for c in h8..hd {
                t += q[c] * k[(p + j) * hd + c];
            }
            s[p + j] = t * scale;
        }
        p += 8;
    }
    for (pp, sv) in s.iter_mut().enumerate().skip(p) {
        *sv = dot(q, &k[pp * hd..][..hd]) * scale;
    }
    softmax(s);
    // 64 columns at a time: 8 independent accumulators of 8 (one chain of adds over the keys
    // per 8 columns would wait on the add latency at every key)
    let mut c0 = 0;
    while c0 + 64 <= h8 {
        let mut acc = [[0f32; 8]; 8];
        for (pp, &w) in s.iter().enumerate() {
            let vr = &v[pp * hd + c0..][..64];
            for (ch, a) in acc.iter_mut().enumerate() {
                for l in 0..8 {
                    a[l] += w * vr[ch * 8 + l];
                }
            }
        }
        for (ch, a) in acc.iter().enumerate() {
            o[c0 + ch * 8..c0 + ch * 8 + 8].copy_from_slice(a);
        }
        c0 += 64;
    }
    for c in (c0..h8).step_by(8) {
        let mut acc = [0f32; 8];
        for (pp, &w) in s.iter().enumerate() {
            let vr = &v[pp * hd + c..][..8];
            for l in 0..8 {
                acc[l] += w * vr[l];
            }
        }
        o[c..c + 8].copy_from_slice(&acc);
    }
    for c in h8..hd {
        let mut a = 0.0;
        for (pp, &w) in s.iter().enumerate() {
            a += w * v[pp * hd + c];
        }
        o[c] = a;
    }
}

/// An [`attention_row`] (`Elementwise::attention_row`).
pub type AttentionRowFn = fn(&[f32], &[f32], &[f32], f32, &mut [f32], &mut [f32]);

/// Causal GQA attention of m query rows over one layer's KV cache, parallel over (head, row)
/// on the pool (HF eager attention: softmax(q·kᵀ·scale) · v, scale = 1/√head_dim, f32).
/// q: f32 [m, n_heads, head_dim] (already RoPE'd); k_cache, v_cache: f32 [kv_heads, cap, head_dim];
/// query row r sits at cache position start + r and attends to positions 0..=start+r.
/// Head h uses kv head h / (n_heads / kv_heads). scores: scratch f32 [pool.n_threads(), cap].
/// out: f32 [m, n_heads * head_dim]. `row` is the per-row body: [`attention_row`], or an
/// [`Elementwise`] table's build of it.
pub fn attention(
    row: AttentionRowFn,
    pool: &ThreadPool,
    q: &[f32],
    m: usize,
    n_heads: usize,
    kv_heads: usize,
    head_dim: usize,
    k_cache: &[f32],
    v_cache: &[f32],
    cap: usize,
    start: usize,
    scores: &mut [f32],
    out: &mut [f32],
) {
    if m == 0 || n_heads == 0 {
        return;
    }
    // Hard checks: the tasks below write through raw pointers, so these guard memory safety.
    assert!(kv_heads > 0 && n_heads.is_multiple_of(kv_heads), "attention: n_heads {n_heads} not a multiple of kv_heads {kv_heads}");
    assert!(start + m <= cap, "attention: rows up to position {} exceed cache capacity {cap}", start + m);
    assert!(q.len() >= m * n_heads * head_dim && out.len() >= m * n_heads * head_dim);
    assert!(k_cache.len() >= kv_heads * cap * head_dim && v_cache.len() >= kv_heads * cap * head_dim);
    assert!(scores.len() >= pool.n_threads() * cap, "attention: scores scratch must be [n_threads, cap]");
    let group = n_heads / kv_heads;
    let scale = 1.0 / (head_dim as f32).sqrt();
    let sp = SyncPtr(scores.as_mut_ptr());
    let op = SyncPtr(out.as_mut_ptr());
    // Head-major task order: consecutive tasks share a KV head, which stays in cache.
    let task = |t: usize, thread: usize| {
        let (h, r) = (t / m, t % m);
        let kvh = h / group;
        let len = start + r + 1;
        // SAFETY: row `thread` of the scratch is used by one thread at a time (a thread runs one
        // task at a time), and out[r, h, :] belongs to exactly one task; bounds checked above.
        let (s, o) = unsafe {
            (
                std::slice::from_raw_parts_mut(sp.get().add(thread * cap), len),
                std::slice::from_raw_parts_mut(op.get().add((r * n_heads + h) * head_dim), head_dim),
            )
        };
        let qr = &q[(r * n_heads + h) * head_dim..][..head_dim];
        let kb = &k_cache[kvh * cap * head_dim..(kvh * cap + len) * head_dim];
        let vb = &v_cache[kvh * cap * head_dim..(kvh * cap + len) * head_dim];
        row(qr, kb, vb, scale, s, o);
    };
    pool.run(n_heads * m, &task);
}

/// Non-causal multi-head attention (ViT windows, the action model's self- and cross-attention):
/// every query row attends to all n key rows. q: f32 [m, heads, hd]; k, v: f32 [n, heads, hd]
/// (row strides `q_stride`, `kv_stride` floats, so q/k/v may be column blocks of a fused qkv
/// buffer); out: f32 [m, heads*hd]. Parallel over (head, row) on the pool; scores: scratch
/// f32 [pool.n_threads(), n]. scale = 1/√hd.
#[allow(clippy::too_many_arguments)]
pub fn attention_full(
    pool: &ThreadPool,
    q: &[f32],
    q_stride: usize,
    m: usize,
    k: &[f32],
    v: &[f32],
    kv_stride: usize,
    n: usize,
    heads: usize,
    hd: usize,
    scores: &mut [f32],
    out: &mut [f32],
) {
    if m == 0 || n == 0 || heads == 0 {
        return;
    }
    let width = heads * hd;
    // Hard checks: the tasks below write through raw pointers.
    assert_full_extents(q, q_stride, m, k, v, kv_stride, n, width, out);
    assert!(scores.len() >= pool.n_threads() * n, "attention_full: scores scratch must be [n_threads, n]");
    let scale = 1.0 / (hd as f32).sqrt();
    let sp = SyncPtr(scores.as_mut_ptr());
    let op = SyncPtr(out.as_mut_ptr());
    let task = |t: usize, thread: usize| {
        let (h, r) = (t / m, t % m);
        // SAFETY: scratch row `thread` is used by one task at a time; out[r, h, :] belongs to
        // exactly one task; bounds checked above.
        let (s, o) =
            unsafe { (std::slice::from_raw_parts_mut(sp.get().add(thread * n), n), std::slice::from_raw_parts_mut(op.get().add(r * width + h * hd), hd)) };
        let qr = &q[r * q_stride + h * hd..][..hd];
        for (p, sv) in s.iter_mut().enumerate() {
            *sv = dot(qr, &k[p * kv_stride + h * hd..][..hd]) * scale;
        }
        softmax(s);
        o.iter_mut().for_each(|x| *x = 0.0);
        for (p, &pw) in s.iter().enumerate() {
            for (ov, &vv) in o.iter_mut().zip(&v[p * kv_stride + h * hd..][..hd]) {
                *ov += pw * vv;
            }
        }
    };
    pool.run(heads * m, &task);
}

/// The extents every form of [`attention_full`] writes through raw pointers within (m ≥ 1, n ≥ 1).
#[allow(clippy::too_many_arguments)]
pub(crate) fn assert_full_extents(q: &[f32], q_stride: usize, m: usize, k: &[f32], v: &[f32], kv_stride: usize, n: usize, width: usize, out: &[f32]) {
    assert!(q_stride >= width && kv_stride >= width, "attention_full: strides smaller than heads*hd");
    assert!(q.len() >= (m - 1) * q_stride + width && out.len() >= m * width);
    assert!(k.len() >= (n - 1) * kv_stride + width && v.len() >= (n - 1) * kv_stride + width);
}

/// timm ≤ 1.0.12's RmsNorm without apex, as RDT-1B runs it: out = x · rsqrt(var(x) + eps) · w with
/// the unbiased variance and x not centred (DESIGN §1.3 `timm_var`). Rows of width d = w.len;
/// statistics in f64.
#[inline(always)]
pub fn varnorm(x: &[f32] /* f32 [m, d] */, w: WVec, eps: f32, out: &mut [f32] /* f32 [m, d] */) {
    let d = w.len;
    if d == 0 {
        return;
    }
    scale_rows(x, w, out, |xr| {
        let mean = sum_f64(xr, |v| v) / d as f64;
        let var = if d > 1 { sum_f64(xr, |v| (v - mean) * (v - mean)) / (d - 1) as f64 } else { 0.0 };
        (1.0 / (var + eps as f64).sqrt()) as f32
    });
}

/// Residual add: x[i] += y[i] over the shorter of the two (the blocks' `x += f(x)`).
pub fn add_into(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += b;
    }
}
