//! x86-64 matmul variants: AVX2+FMA (8 lanes, 4×3 tile) and AVX-512F (16 lanes, 6×4 tile).
//! Same algorithm as the scalar reference, see `mod.rs`; bf16 widens by zero-extend + shift
//! left 16, f16 by F16C `vcvtph2ps`, q8_0 by `vpmovsxbd` + `vcvtdq2ps` times the block scale
//! (q8_0 tiles: AVX2 4×2 / 1×4, AVX-512 4×4 / 1×8, sized for the extra scale registers).
//!
//! The q8_0 variants' int8-activation leaves (`Variant::int8`, `Activations::Int8`): `avx2`'s is
//! the integer dot tiles of `simd_q8_int!` for few rows (`vpsignb` sign trick: |w| as u8 times
//! sign(w)·x as i8 with `vpmaddubsw`, pairs summed by `vpmaddwd`; pair sums <= 2·128·127 never
//! saturate) and the packed integer driver (`simd_packed_i8!`, the same sign trick) from
//! `PACK_MIN_M_Q8` rows; `avx512` uses it too (AVX-512 has no `vpsignb`); `avx512vnni`
//! (`x86/vnni.rs`: offset weights feeding `vpdpbusd` on ymm, AVX512-VNNI + VL) for few rows, the
//! packed driver with `vpdpbusd` in place of the madd pair (`avx2::vnni512`) for many; `avxvnni`
//! (AVX-VNNI without AVX-512: Alder Lake, Zen 5 client parts) the AVX2 few-row tiles and the
//! packed driver with the VEX `vpdpbusd` (`avx2::avxvnni`).

use super::Variant;
use crate::WType;

mod vnni;

pub(super) fn push_variants(wtype: WType, v: &mut Vec<Variant>) {
    // F16C is required for every AVX2 variant (not only f16) because the generated tile code is
    // shared across weight types; every AVX2 CPU (Intel since Haswell, AMD since Excavator)
    // has F16C, so nothing is lost.
    let q8 = wtype == WType::Q8_0;
    if has_avx2() {
        v.push(Variant { name: "avx2", wtype, f: avx2::leaf(wtype), int8: q8.then_some(avx2::int8_leaf as super::MatmulFn) });
    }
    if q8 && has_avx2() && is_x86_feature_detected!("avxvnni") {
        v.push(Variant { name: "avxvnni", wtype, f: avx2::leaf(wtype), int8: Some(avx2::avxvnni_int8_leaf) });
    }
    if has_avx2() && is_x86_feature_detected!("avx512f") {
        // AVX-512F without VNNI: the integer leaf is the AVX2 one (AVX-512 has no `vpsignb`).
        v.push(Variant { name: "avx512", wtype, f: avx512::leaf(wtype), int8: q8.then_some(avx2::int8_leaf as super::MatmulFn) });
    }
    // Last: `Kernels::detect` takes the last one listed.
    if q8
        && has_avx2()
        && is_x86_feature_detected!("avx512f")
        && is_x86_feature_detected!("avx512bw")
        && is_x86_feature_detected!("avx512vl")
        && is_x86_feature_detected!("avx512vnni")
    {
        v.push(Variant { name: "avx512vnni", wtype, f: avx512::exact_q8, int8: Some(vnni::int8_leaf) });
    }
}

fn has_avx2() -> bool {
    is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") && is_x86_feature_detected!("f16c")
}

mod avx2 {
    use super::super::{simd_matmul, simd_matmul_q8, simd_packed, simd_packed_i8, simd_q8_int, MatmulFn, WT_BF16, WT_F16, WT_F32};
    use crate::WType;
    use core::arch::x86_64::*;

    type V = __m256;
    const L: usize = 8;
    // 12 accumulators + 3 widened W vectors + 1 x vector = the 16 ymm registers.
    const MR: usize = 4;
    const NR: usize = 3;
    const NR1: usize = 8;
    const KC: usize = 512;
    // the 5-row tile: 10 accumulators + 2 W vectors + 1 x
    const NR5: usize = 2;
    // q8_0: 8 accumulators + 2 scales + 2 W vectors + 1 x (m = 1: 4 + 4 + 4 + 1) of 16.
    const MRQ: usize = 4;
    const NRQ: usize = 2;
    const NRQ1: usize = 4;
    // q8_0's 5-row tile: 10 accumulators + 2 scales + 2 W vectors + 1 x
    const NRQ5: usize = 2;
    // Packed tile: 6 rows × 2 vectors = 12 accumulators + 2 panel vectors + 1 broadcast; the
    // panel (256 × 16 floats, 16 KiB) stays in L1.
    const PMR: usize = 6;
    const PNV: usize = 2;
    const PKC: usize = 256;

    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn zero() -> V {
        _mm256_setzero_ps()
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn storex(p: *mut f32, v: V) {
        unsafe { _mm256_storeu_ps(p, v) }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn bcast(p: *const f32) -> V {
        unsafe { _mm256_broadcast_ss(&*p) }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn add(a: V, b: V) -> V {
        _mm256_add_ps(a, b)
    }
    /// The packed driver transposes 8 × 8 blocks in registers (`transpose`).
    const TRANSPOSE: bool = true;
    /// 8 × 8 transpose: out[l] lane r = v[r] lane l.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn transpose(v: [V; 8]) -> [V; 8] {
        let t0 = _mm256_unpacklo_ps(v[0], v[1]);
        let t1 = _mm256_unpackhi_ps(v[0], v[1]);
        let t2 = _mm256_unpacklo_ps(v[2], v[3]);
        let t3 = _mm256_unpackhi_ps(v[2], v[3]);
        let t4 = _mm256_unpacklo_ps(v[4], v[5]);
        let t5 = _mm256_unpackhi_ps(v[4], v[5]);
        let t6 = _mm256_unpacklo_ps(v[6], v[7]);
        let t7 = _mm256_unpackhi_ps(v[6], v[7]);
        let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(s0, s4),
            _mm256_permute2f128_ps::<0x20>(s1, s5),
            _mm256_permute2f128_ps::<0x20>(s2, s6),
            _mm256_permute2f128_ps::<0x20>(s3, s7),
            _mm256_permute2f128_ps::<0x31>(s0, s4),
            _mm256_permute2f128_ps::<0x31>(s1, s5),
            _mm256_permute2f128_ps::<0x31>(s2, s6),
            _mm256_permute2f128_ps::<0x31>(s3, s7),
        ]
    }
    /// 8 int8 weights widened to f32.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn loadq(p: *const u8) -> V {
        unsafe { _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(p as *const __m128i))) }
    }
    /// The f16 scale at `p` in every lane.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn loadd(p: *const u8) -> V {
        unsafe {
            let bits = u16::from_le(core::ptr::read_unaligned(p as *const u16));
            _mm256_broadcastss_ps(_mm_cvtph_ps(_mm_cvtsi32_si128(bits as i32)))
        }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn mul(a: V, b: V) -> V {
        _mm256_mul_ps(a, b)
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn loadx(p: *const f32) -> V {
        unsafe { _mm256_loadu_ps(p) }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn loadw<const WT: u8>(p: *const u8) -> V {
        unsafe {
            match WT {
                WT_F32 => _mm256_loadu_ps(p as *const f32),
                WT_F16 => _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i)),
                _ => _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(_mm_loadu_si128(p as *const __m128i)))),
            }
        }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn fma(a: V, b: V, c: V) -> V {
        _mm256_fmadd_ps(a, b, c)
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn hsum(v: V) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps::<0b01>(s, s));
        _mm_cvtss_f32(s)
    }

    /// Sums of four vectors (AVX2 tiles are 3 wide, so only the m = 1 tile uses this).
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn hsum4(a: V, b: V, c: V, d: V) -> [f32; 4] {
        // hadd pairs within 128-bit halves, then fold the halves: [a, b, c, d].
        let ab = _mm256_hadd_ps(a, b);
        let cd = _mm256_hadd_ps(c, d);
        let abcd = _mm256_hadd_ps(ab, cd);
        let s = _mm_add_ps(_mm256_castps256_ps128(abcd), _mm256_extractf128_ps::<1>(abcd));
        let mut out = [0.0f32; 4];
        // SAFETY: out has room for 4 floats.
        unsafe { _mm_storeu_ps(out.as_mut_ptr(), s) };
        out
    }

    simd_matmul!("avx2,fma,f16c");
    simd_matmul_q8!("avx2,fma,f16c");
    simd_packed!("avx2,fma,f16c");

    // Integer-dot q8_0 tiles (the int8 leaf below PACK_MIN_M_Q8): 1 × 4 for m = 1, R × 2 above.
    const NI: usize = 2;
    const NI1: usize = 4;
    /// One block's 32 int8 weights and their absolute values (as u8; |-128| = 128 is right).
    type W8 = (__m256i, __m256i);
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn loadw8(p: *const u8) -> W8 {
        unsafe {
            let w = _mm256_loadu_si256(p as *const __m256i);
            (w, _mm256_sign_epi8(w, w))
        }
    }
    /// sign(w)·x as i8 (the activations are within ±127, so negating never overflows).
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn signed_x(w: W8, x: *const i8) -> __m256i {
        unsafe { _mm256_sign_epi8(_mm256_loadu_si256(x as *const __m256i), w.0) }
    }
    /// 8 int32 lanes summing to the exact dot of the block with 32 int8 activations.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn idot(w: W8, x: *const i8) -> __m256i {
        unsafe { _mm256_madd_epi16(_mm256_maddubs_epi16(w.1, signed_x(w, x)), _mm256_set1_epi16(1)) }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn cvt(v: __m256i) -> V {
        _mm256_cvtepi32_ps(v)
    }
    /// Software prefetch of the cache line holding `p` into all levels (never faults).
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn prefetch(p: *const u8) {
        _mm_prefetch::<_MM_HINT_T0>(p as *const i8)
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn splat(v: f32) -> V {
        _mm256_set1_ps(v)
    }
    simd_q8_int!("avx2,fma,f16c");

    // The packed integer tile: 4 rows × 2 vectors (16 W rows) = 8 int32 accumulators, 2 + 2
    // code / magnitude vectors, the x broadcast and the sign-trick temporaries.
    type VI = __m256i;
    const IMR: usize = 4;
    const INV: usize = 2;
    const NEEDS_ABS: bool = true;
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn izero() -> VI {
        _mm256_setzero_si256()
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn iload(p: *const i8) -> VI {
        unsafe { _mm256_loadu_si256(p as *const __m256i) }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn istore(p: *mut i8, v: VI) {
        unsafe { _mm256_storeu_si256(p as *mut __m256i, v) }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn ibcast4(p: *const i8) -> VI {
        unsafe { _mm256_set1_epi32(core::ptr::read_unaligned(p as *const i32)) }
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn iabs(v: VI) -> VI {
        _mm256_abs_epi8(v)
    }
    /// acc += Σ_t w[4l+t]·x[t] per lane l: |w| (u8) × sign(w)·x (i8) with `vpmaddubsw` (pair
    /// sums <= 2·128·127, never saturating: x is within ±127), pairs summed by `vpmaddwd`.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn idot4(acc: VI, xb: VI, w: VI, wa: VI) -> VI {
        _mm256_add_epi32(acc, _mm256_madd_epi16(_mm256_maddubs_epi16(wa, _mm256_sign_epi8(xb, w)), _mm256_set1_epi16(1)))
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    fn icvt(v: VI) -> V {
        _mm256_cvtepi32_ps(v)
    }
    /// [`quantize_x_block`](super::super::quantize_x_block) bit for bit, vectorized for whole
    /// blocks (the scalar one for a row's partial last block): integer max of the magnitude
    /// bits, the same scalar division and reciprocal, then x · (1/d) clamped to ±127 with NaN
    /// (0 · inf, only in blocks whose 1/d overflows) set to 0 as the cast does, converted with
    /// the default MXCSR rounding (nearest, ties to even) and packed with saturation (exact:
    /// every value is within ±127).
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    pub(super) fn quantize_block(x: &[f32], qs: &mut [i8; 32]) -> f32 {
        if x.len() != 32 {
            return super::super::quantize_x_block(x, qs);
        }
        // SAFETY: x holds 32 floats, qs 32 bytes.
        unsafe {
            let p = x.as_ptr();
            let v = [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8)), _mm256_loadu_ps(p.add(16)), _mm256_loadu_ps(p.add(24))];
            let mag = _mm256_set1_epi32(0x7fff_ffff);
            let m = |a: __m256| _mm256_and_si256(_mm256_castps_si256(a), mag);
            let a = _mm256_max_epu32(_mm256_max_epu32(m(v[0]), m(v[1])), _mm256_max_epu32(m(v[2]), m(v[3])));
            let h = _mm_max_epu32(_mm256_castsi256_si128(a), _mm256_extracti128_si256::<1>(a));
            let h = _mm_max_epu32(h, _mm_shuffle_epi32::<0b01_00_11_10>(h));
            let h = _mm_max_epu32(h, _mm_shuffle_epi32::<0b10_11_00_01>(h));
            let amax_bits = _mm_cvtsi128_si32(h) as u32;
            if amax_bits >= 0x7f80_0000 {
                *qs = [0; 32];
                return f32::NAN;
            }
            let d = f32::from_bits(amax_bits) / 127.0;
            let id = _mm256_set1_ps(if d != 0.0 { 1.0 / d } else { 0.0 });
            let (lo, hi) = (_mm256_set1_ps(-127.0), _mm256_set1_ps(127.0));
            let q = |a: __m256| {
                let s = _mm256_mul_ps(a, id);
                let s = _mm256_and_ps(s, _mm256_cmp_ps::<_CMP_ORD_Q>(s, s));
                _mm256_cvtps_epi32(_mm256_min_ps(hi, _mm256_max_ps(lo, s)))
            };
            // packs interleave the 128-bit lanes: dwords come out as blocks 0,2,4,6,1,3,5,7 of 4
            let b = _mm256_packs_epi16(_mm256_packs_epi32(q(v[0]), q(v[1])), _mm256_packs_epi32(q(v[2]), q(v[3])));
            let b = _mm256_permutevar8x32_epi32(b, _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7));
            _mm256_storeu_si256(qs.as_mut_ptr() as *mut __m256i, b);
            d
        }
    }
    simd_packed_i8!("avx2,fma,f16c");

    /// The packed integer driver with `vpdpbusd` (u8 × s8 groups of 4 summed into int32, no
    /// intermediate saturation) in place of `vpmaddubsw` + `vpmaddwd` + `vpaddd`: the same
    /// panels (|w| beside w), the same sign trick and exact int32 block dots, so the result is
    /// bit for bit the AVX2 driver's and the scalar reference's. `$feat` enables the VNNI flavour,
    /// `$dot` is its ymm intrinsic: AVX512-VNNI + VL (EVEX) or AVX-VNNI (VEX, Alder Lake, Zen 5).
    /// The tile stays the AVX2 one (4 × 2 vectors): it fits the 16 VEX registers, and no VNNI
    /// machine was at hand to tune a larger one on.
    macro_rules! vnni_packed {
        ($m:ident, $feat:literal, $dot:ident) => {
            pub(super) mod $m {
                use super::*;
                /// acc += Σ_t |w[4l+t]| · sign(w[4l+t])·x[t] per lane l, in one instruction.
                #[target_feature(enable = $feat)]
                #[inline]
                fn idot4(acc: VI, xb: VI, w: VI, wa: VI) -> VI {
                    $dot(acc, wa, _mm256_sign_epi8(xb, w))
                }
                simd_packed_i8!($feat);

                /// The packed `vpdpbusd` driver (the many-row int8 path of the VNNI variants).
                ///
                /// # Safety
                /// [`MatmulFn`] contract; a CPU with `$feat`.
                #[target_feature(enable = $feat)]
                pub(in super::super) unsafe fn packed_int8(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
                    unsafe { packed_i8(x, m, k, w, n, y, ldy) }
                }
            }
        };
    }
    vnni_packed!(vnni512, "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c", _mm256_dpbusd_epi32);
    vnni_packed!(avxvnni, "avxvnni,avx2,fma,f16c", _mm256_dpbusd_avx_epi32);

    // The `avxvnni` variant's: the AVX2 dot tiles for few rows, the VEX `vpdpbusd` packed driver.
    super::super::int8_leaf!(avxvnni_int8_leaf, "avxvnni,avx2,fma,f16c", driver_i8, avxvnni::packed_int8);

    super::super::int8_leaf!(int8_leaf, "avx2,fma,f16c", driver_i8, packed_i8);

    pub(super) fn leaf(w: WType) -> MatmulFn {
        match w {
            WType::F32 => driver::<WT_F32>,
            WType::F16 => driver::<WT_F16>,
            WType::BF16 => driver::<WT_BF16>,
            WType::Q8_0 => driver_q8,
        }
    }
}

mod avx512 {
    use super::super::{simd_matmul, simd_matmul_q8, simd_packed, MatmulFn, WT_BF16, WT_F16, WT_F32};
    use crate::WType;
    use core::arch::x86_64::*;

    type V = __m512;
    const L: usize = 16;
    // 24 accumulators + 4 widened W vectors + 1 x vector of the 32 zmm registers.
    const MR: usize = 6;
    const NR: usize = 4;
    const NR1: usize = 8;
    const KC: usize = 1024;
    const NR5: usize = 4; // 20 accumulators + 4 W vectors + 1 x
                          // q8_0: 16 accumulators + 4 scales + 4 W vectors + 1 x (m = 1: 8 + 8 + 8 + 1) of 32.
    const MRQ: usize = 4;
    const NRQ: usize = 4;
    const NRQ1: usize = 8;
    const NRQ5: usize = 4; // 20 accumulators + 4 scales + 4 W vectors + 1 x
                           // Packed tile: 12 rows × 2 vectors = 24 accumulators + 2 panel vectors + 1 broadcast of
                           // the 32 zmm; the panel (128 × 32 floats, 16 KiB) stays in L1.
    const PMR: usize = 12;
    const PNV: usize = 2;
    const PKC: usize = 256;

    #[target_feature(enable = "avx512f")]
    #[inline]
    fn zero() -> V {
        _mm512_setzero_ps()
    }
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn storex(p: *mut f32, v: V) {
        unsafe { _mm512_storeu_ps(p, v) }
    }
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn bcast(p: *const f32) -> V {
        unsafe { _mm512_set1_ps(*p) }
    }
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn add(a: V, b: V) -> V {
        _mm512_add_ps(a, b)
    }
    /// The packed driver packs element by element here (no 16 × 16 register transpose).
    const TRANSPOSE: bool = false;
    #[inline(always)]
    fn transpose(v: [V; L]) -> [V; L] {
        v
    }
    /// 16 int8 weights widened to f32.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn loadq(p: *const u8) -> V {
        unsafe { _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(p as *const __m128i))) }
    }
    /// The f16 scale at `p` in every lane (`vcvtph2ps` zmm is AVX-512F; no F16C needed).
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn loadd(p: *const u8) -> V {
        unsafe {
            let bits = u16::from_le(core::ptr::read_unaligned(p as *const u16));
            _mm512_cvtph_ps(_mm256_set1_epi16(bits as i16))
        }
    }
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn mul(a: V, b: V) -> V {
        _mm512_mul_ps(a, b)
    }
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn loadx(p: *const f32) -> V {
        unsafe { _mm512_loadu_ps(p) }
    }
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn loadw<const WT: u8>(p: *const u8) -> V {
        unsafe {
            match WT {
                WT_F32 => _mm512_loadu_ps(p as *const f32),
                WT_F16 => _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i)),
                _ => _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(_mm256_loadu_si256(p as *const __m256i)))),
            }
        }
    }
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn fma(a: V, b: V, c: V) -> V {
        _mm512_fmadd_ps(a, b, c)
    }
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn hsum(v: V) -> f32 {
        _mm512_reduce_add_ps(v)
    }

    /// Sums of four vectors: fold 512 → 128 bits for all four at once with lane shuffles,
    /// then a 4×4 horizontal add — 13 shuffles/adds instead of 4 × 8.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn hsum4(a: V, b: V, c: V, d: V) -> [f32; 4] {
        // [a.q0+a.q2, a.q1+a.q3, b.q0+b.q2, b.q1+b.q3]
        let ab = _mm512_add_ps(_mm512_shuffle_f32x4::<0x44>(a, b), _mm512_shuffle_f32x4::<0xEE>(a, b));
        let cd = _mm512_add_ps(_mm512_shuffle_f32x4::<0x44>(c, d), _mm512_shuffle_f32x4::<0xEE>(c, d));
        // 128-bit lane l holds 4 partial sums of input l (a, b, c, d)
        let t = _mm512_add_ps(_mm512_shuffle_f32x4::<0x88>(ab, cd), _mm512_shuffle_f32x4::<0xDD>(ab, cd));
        // within each lane: pairwise, then across pairs; every element of lane l = sum(l)
        let t = _mm512_add_ps(t, _mm512_permute_ps::<0xB1>(t));
        let t = _mm512_add_ps(t, _mm512_permute_ps::<0x4E>(t));
        // element 0 of each lane -> [sum a, sum b, sum c, sum d]
        let idx = _mm512_setr_epi32(0, 4, 8, 12, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0);
        let s = _mm512_castps512_ps128(_mm512_permutexvar_ps(idx, t));
        let mut out = [0.0f32; 4];
        // SAFETY: out has room for 4 floats.
        unsafe { _mm_storeu_ps(out.as_mut_ptr(), s) };
        out
    }

    simd_matmul!("avx512f");
    simd_matmul_q8!("avx512f");
    simd_packed!("avx512f");

    /// The exact q8_0 driver, the m > 4 path of `avx512vnni`.
    ///
    /// # Safety
    /// [`MatmulFn`] contract, AVX-512F CPU.
    #[target_feature(enable = "avx512f")]
    pub(crate) unsafe fn exact_q8(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
        unsafe { driver_q8(x, m, k, w, n, y, ldy) }
    }

    pub(super) fn leaf(w: WType) -> MatmulFn {
        match w {
            WType::F32 => driver::<WT_F32>,
            WType::F16 => driver::<WT_F16>,
            WType::BF16 => driver::<WT_BF16>,
            WType::Q8_0 => driver_q8,
        }
    }
}

#[cfg(test)]
pub(super) mod tests {
    /// Activation blocks for the vectorized quantizers' tests: `f(case, len, x)` for 4000 cases
    /// of every length 1..=32 (x zero past len): exact ties after scaling, subnormal and tiny
    /// blocks (whose 1/d overflows), huge magnitudes, zeros, uniform values, and a NaN / ±Inf
    /// in some.
    pub(in super::super) fn quantizer_cases(mut f: impl FnMut(usize, usize, &[f32; 32])) {
        let mut s = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for case in 0..4000 {
            let len = 1 + case % 32;
            let mut x = [0f32; 32];
            for v in x.iter_mut().take(len) {
                let r = next();
                *v = match case % 7 {
                    // exact ties after scaling: multiples of amax / 254
                    0 => ((r % 255) as f32 - 127.0) * 0.5,
                    1 => f32::from_bits((r as u32) & 0x80ff_ffff), // subnormal and tiny
                    2 => ((r >> 40) as f32 - 8e6) * 1e30,
                    3 => 0.0,
                    _ => ((r >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0,
                };
            }
            if case % 97 == 5 {
                x[(next() as usize) % len] = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY][case % 3];
            }
            f(case, len, &x);
        }
    }

    /// The AVX2 quantizer of the integer drivers is `quantize_x_block` bit for bit.
    #[test]
    fn avx2_quantizer_matches_the_scalar_reference() {
        if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") && is_x86_feature_detected!("f16c")) {
            return;
        }
        let mut full = 0;
        quantizer_cases(|case, len, x| {
            let (mut want, mut got) = ([0i8; 32], [0i8; 32]);
            let dw = super::super::quantize_x_block(&x[..len], &mut want);
            // SAFETY: the features were detected.
            let dg = unsafe { super::avx2::quantize_block(&x[..len], &mut got) };
            assert_eq!(dg.to_bits(), dw.to_bits(), "case {case} len {len}: scale");
            assert_eq!(got, want, "case {case} len {len}");
            full += usize::from(len == 32);
        });
        assert!(full >= 100, "{full} whole blocks");
    }
}
