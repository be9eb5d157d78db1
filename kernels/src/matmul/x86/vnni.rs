//! `avx512vnni`: the int8-activation q8_0 leaf for AVX512-VNNI + VL CPUs (activations quantized
//! to int8 per 32-block), for m < `PACK_MIN_M_Q8`, built to keep the decode matrix-vector
//! product at the memory-bandwidth limit; more rows take the packed integer driver with
//! `vpdpbusd` (`avx2::vnni512`, the AVX2 panels and tile with the VNNI dot).
//!
//! Same arithmetic as the scalar reference `matmul_q8_0_i8` (the same quantizer, exact int32
//! block dots, one f32 scale `d_w · d_x` per block; only the f32 summation order differs):
//! - `vpdpbusd` multiplies u8 × s8, so the weights are offset to u8 (`w ^ 0x80` = w + 128) with
//!   one xor and the offset's contribution `128 · Σq` is cancelled by starting each dot from
//!   `-16 · Σq` in all 8 lanes of the block (2 ALU ops per block; the sign trick takes 3);
//! - two blocks per zmm operation; the f16 weight scales are gathered 8 blocks at a time and
//!   spread over the zmm halves by a permute (a scalar f16 decode per block cost as much as the
//!   block's dot product);
//! - m = 1 (the decode shape that matters) reads W as [`STREAMS`] long linear streams: the rows
//!   of a register tile are `n / STREAMS` apart, so each stream walks consecutive rows and the
//!   hardware prefetcher sees a few long sequential streams, as with the f32 kernel's long
//!   rows. A tile of adjacent short rows (2 KiB at k = 2048) gave it C streams that end every
//!   tile and reached ~0.75 of STREAM triad; one single stream is latency-bound on one core.
//!   Rows are whole (up to `QXR · QXB` blocks) so streams never jump between k chunks.

// Register-tile loops index several const-size arrays with one constant-bound counter; they unroll
// fully so the arrays stay in registers (iterator chains would obscure that).
#![allow(clippy::needless_range_loop)]

use super::super::{QB, QK, QXB, QXR, STREAM_PREFETCH as PD};
use core::arch::x86_64::*;

/// m = 1: concurrent row streams per register tile.
const STREAMS: usize = 8;
/// m = 2..4: W rows per register tile (R × 4 accumulators).
const NV: usize = 4;
/// Activation blocks the scratch holds (one row of up to 16384 activations at m = 1).
const CAP: usize = QXR * QXB;

/// Stack scratch of one driver call: the quantized activations (`CAP` blocks: one row at m = 1,
/// `QXB` per row for m = 2..4; one spare block so a pair load at the last block stays inside)
/// and the per-tile scale products of m = 2..4.
#[repr(C, align(64))]
struct Scratch {
    qs: [[i8; 32]; CAP + 1], // i8 [rows, blocks, 32] quantized activations
    d: [f32; CAP + 8],       // f32 [rows, blocks] activation scales (NaN: non-finite block)
    nc: [[i32; 8]; CAP + 1], // i32 [rows, blocks, 8] -16 · Σq in each lane: cancels the weight offset
    sc: [f32; 16 * QXB],     // f32 [R, C, QXB] d_w · d_x of the current m = 2..4 tile (R·C <= 16)
}

/// The int8-activation q8_0 leaf (the [`MatmulFn`](super::super::MatmulFn) contract), for any m.
///
/// # Safety
/// [`MatmulFn`](super::super::MatmulFn) contract; AVX512F + BW + VL + VNNI and AVX2 + FMA + F16C CPU.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
pub(crate) unsafe fn int8_leaf(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
    unsafe {
        // Many rows: the packed driver with `vpdpbusd` on ymm (bit for bit the scalar
        // reference's, as on every other ISA).
        if m >= super::super::PACK_MIN_M_Q8 {
            return super::avx2::vnni512::packed_int8(x, m, k, w, n, y, ldy);
        }
        if k == 0 {
            return super::super::zero_y(m, n, y, ldy);
        }
        let ldw = crate::WType::Q8_0.row_bytes(k);
        let nbk = k.div_ceil(QK);
        let mut s = Scratch { qs: [[0; 32]; CAP + 1], d: [0.0; CAP + 8], nc: [[0; 8]; CAP + 1], sc: [0.0; 16 * QXB] };
        let mut i0 = 0;
        while i0 < m {
            let r = QXR.min(m - i0);
            // Blocks per row and k chunk: all of the scratch for one row, QXB each for more.
            let cap = if r == 1 { CAP } else { QXB };
            let mut cb = 0;
            while cb < nbk {
                let nb = cap.min(nbk - cb);
                for i in 0..r {
                    for b in 0..nb {
                        let p0 = (cb + b) * QK;
                        let t = i * cap + b;
                        s.d[t] = quantize(x.add((i0 + i) * k + p0), QK.min(k - p0), &mut s.qs[t], &mut s.nc[t]);
                    }
                }
                let (wp, yp, acc) = (w.add(cb * QB), y.add(i0 * ldy), cb > 0);
                match r {
                    1 => streams1(&s, nb, wp, ldw, n, yp, acc),
                    2 => strip::<2, NV>(&mut s, nb, wp, ldw, n, yp, ldy, acc),
                    3 => strip::<3, NV>(&mut s, nb, wp, ldw, n, yp, ldy, acc),
                    _ => strip::<4, NV>(&mut s, nb, wp, ldw, n, yp, ldy, acc),
                }
                cb += nb;
            }
            i0 += r;
        }
    }
}

/// [`quantize_x_block`](super::super::quantize_x_block) of the `1 <= len <= 32` activations at `x`, vectorized (the same result bit
/// for bit: integer max of the magnitude bits, IEEE division and reciprocal, round to nearest
/// even), plus the offset cancellation `nc = -16 · Σq` in all lanes. Returns the scale.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn quantize(x: *const f32, len: usize, qs: &mut [i8; 32], nc: &mut [i32; 8]) -> f32 {
    unsafe {
        let bits = |l: usize| if l >= 16 { 0xffff } else { ((1u32 << l) - 1) as u16 };
        let (m0, m1) = (bits(len), bits(len.saturating_sub(16)));
        let v0 = _mm512_maskz_loadu_ps(m0, x);
        let v1 = _mm512_maskz_loadu_ps(m1, x.add(16));
        let mag = _mm512_set1_epi32(0x7fff_ffff);
        let a = _mm512_max_epu32(_mm512_and_si512(_mm512_castps_si512(v0), mag), _mm512_and_si512(_mm512_castps_si512(v1), mag));
        let amax_bits = _mm512_reduce_max_epu32(a);
        if amax_bits >= 0x7f80_0000 {
            *qs = [0; 32];
            *nc = [0; 8];
            return f32::NAN;
        }
        let d = f32::from_bits(amax_bits) / 127.0;
        let id = _mm512_set1_ps(if d != 0.0 { 1.0 / d } else { 0.0 });
        // `quantize_x_block`'s clamp to [-127, 127] (reached only when 1/d overflows for tiny
        // blocks), NaN (0 · inf) kept so that it converts to 0x8000_0000, whose low byte is 0
        // like the cast's; default MXCSR rounding is to nearest, ties to even.
        let (lo, hi) = (_mm512_set1_ps(-127.0), _mm512_set1_ps(127.0));
        let sat = |v: __m512| _mm512_cvtps_epi32(_mm512_min_ps(hi, _mm512_max_ps(lo, _mm512_mul_ps(v, id))));
        let (q0, q1) = (sat(v0), sat(v1));
        _mm_storeu_si128(qs.as_mut_ptr() as *mut __m128i, _mm512_cvtepi32_epi8(q0));
        _mm_storeu_si128(qs.as_mut_ptr().add(16) as *mut __m128i, _mm512_cvtepi32_epi8(q1));
        let sum = _mm512_reduce_add_epi32(_mm512_add_epi32(q0, q1));
        _mm256_storeu_si256(nc.as_mut_ptr() as *mut __m256i, _mm256_set1_epi32(-16 * sum));
        d
    }
}

/// m = 1: rows `r + t · (n / STREAMS)` (t < STREAMS) per tile for r < n / STREAMS, then the
/// remaining rows one at a time.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn streams1(s: &Scratch, nb: usize, w: *const u8, ldw: usize, n: usize, y: *mut f32, accumulate: bool) {
    unsafe {
        let step = n / STREAMS;
        for r in 0..step {
            tile1::<STREAMS>(s, nb, w.add(r * ldw), step * ldw, y.add(r), step, accumulate);
        }
        for j in STREAMS * step..n {
            tile1::<1>(s, nb, w.add(j * ldw), 0, y.add(j), 0, accumulate);
        }
    }
}

/// y[t · ystep] (+)= Σ_b (d_w[t,b] · d_x[b]) · Σ_p w[t,b,p] · q[b,p] over `nb` blocks for the
/// C W rows at `w + t · wstep`.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn tile1<const C: usize>(s: &Scratch, nb: usize, w: *const u8, wstep: usize, y: *mut f32, ystep: usize, accumulate: bool) {
    unsafe {
        let idx = _mm256_setr_epi32(0, 34, 68, 102, 136, 170, 204, 238);
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let off = _mm512_set1_epi8(-128);
        // Lane selectors spreading the scales of pair u (blocks 2u, 2u + 1 of a group of 8)
        // over the two zmm halves.
        let pick = [0i32, 1, 2, 3].map(|u| {
            let (a, b) = (2 * u, 2 * u + 1);
            _mm512_setr_epi32(a, a, a, a, a, a, a, a, b, b, b, b, b, b, b, b)
        });
        let mut acc = [_mm512_setzero_ps(); C];
        let mut b0 = 0;
        while b0 < nb {
            let g8 = (nb - b0).min(8);
            let gmask = _mm256_cmpgt_epi32(_mm256_set1_epi32(g8 as i32), lane);
            let dx = _mm256_loadu_ps(s.d.as_ptr().add(b0));
            let mut sc = [_mm512_setzero_ps(); C];
            for t in 0..C {
                // Masked: lanes past nb read nothing (the gather never touches memory past W).
                let g = _mm256_mask_i32gather_epi32::<1>(_mm256_setzero_si256(), w.add(t * wstep + b0 * QB) as *const i32, idx, gmask);
                sc[t] = _mm512_castps256_ps512(_mm256_mul_ps(_mm256_cvtph_ps(_mm256_cvtepi32_epi16(g)), dx));
            }
            for u in 0..4 {
                let b = b0 + 2 * u;
                if b >= nb {
                    break;
                }
                let pair = b + 2 <= nb;
                // The second block's lanes are skipped for a lone last block.
                let k: __mmask16 = if pair { 0xffff } else { 0x00ff };
                let xv = _mm512_load_si512(s.qs[b].as_ptr() as *const __m512i);
                let nc = _mm512_load_si512(s.nc[b].as_ptr() as *const __m512i);
                for t in 0..C {
                    let p = w.add(t * wstep + b * QB);
                    _mm_prefetch::<_MM_HINT_T0>(p.add(PD) as *const i8);
                    let lo = _mm512_zextsi256_si512(_mm256_loadu_si256(p.add(2) as *const __m256i));
                    let wv = if pair { _mm512_inserti64x4::<1>(lo, _mm256_loadu_si256(p.add(QB + 2) as *const __m256i)) } else { lo };
                    let dot = _mm512_dpbusd_epi32(nc, _mm512_xor_si512(wv, off), xv);
                    acc[t] = _mm512_mask3_fmadd_ps(_mm512_cvtepi32_ps(dot), _mm512_permutexvar_ps(pick[u], sc[t]), acc[t], k);
                }
            }
            b0 += 8;
        }
        for t in 0..C {
            let sum = _mm512_reduce_add_ps(acc[t]);
            let yp = y.add(t * ystep);
            if accumulate {
                *yp += sum;
            } else {
                *yp = sum;
            }
        }
    }
}

/// R x rows against all n W rows: C-row tiles, then single-row tiles.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn strip<const R: usize, const C: usize>(s: &mut Scratch, nb: usize, w: *const u8, ldw: usize, n: usize, y: *mut f32, ldy: usize, acc: bool) {
    unsafe {
        let mut j = 0;
        while j + C <= n {
            tile::<R, C>(s, nb, w.add(j * ldw), ldw, y.add(j), ldy, acc);
            j += C;
        }
        while j < n {
            tile::<R, 1>(s, nb, w.add(j * ldw), ldw, y.add(j), ldy, acc);
            j += 1;
        }
    }
}

/// m = 2..4: y[i, j] (+)= Σ_b (d_w[j,b] · d_x[i,b]) · Σ_p w[j,b,p] · q[i,b,p] over `nb` blocks,
/// i < R, j < C; `w` at the chunk's first block of W row 0, rows `ldw` bytes apart; activation
/// rows `QXB` blocks apart in the scratch.
#[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma,f16c")]
unsafe fn tile<const R: usize, const C: usize>(s: &mut Scratch, nb: usize, w: *const u8, ldw: usize, y: *mut f32, ldy: usize, accumulate: bool) {
    unsafe {
        // Scale products of the tile, 8 blocks at a time (gathered as in `tile1`).
        let idx = _mm256_setr_epi32(0, 34, 68, 102, 136, 170, 204, 238);
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mut b0 = 0;
        while b0 < nb {
            let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32((nb - b0) as i32), lane);
            for j in 0..C {
                let g = _mm256_mask_i32gather_epi32::<1>(_mm256_setzero_si256(), w.add(j * ldw + b0 * QB) as *const i32, idx, mask);
                let dw = _mm256_cvtph_ps(_mm256_cvtepi32_epi16(g));
                for i in 0..R {
                    let dx = _mm256_loadu_ps(s.d.as_ptr().add(i * QXB + b0));
                    _mm256_storeu_ps(s.sc.as_mut_ptr().add((i * C + j) * QXB + b0), _mm256_mul_ps(dw, dx));
                }
            }
            b0 += 8;
        }
        let off = _mm256_set1_epi8(-128);
        let mut acc = [[_mm256_setzero_ps(); C]; R];
        for b in 0..nb {
            // One tile ahead (the same block of the next C rows).
            for j in 0..C {
                _mm_prefetch::<_MM_HINT_T0>(w.add((j + C) * ldw + b * QB) as *const i8);
            }
            let mut xv = [_mm256_setzero_si256(); R];
            let mut nc = [_mm256_setzero_si256(); R];
            for i in 0..R {
                xv[i] = _mm256_load_si256(s.qs[i * QXB + b].as_ptr() as *const __m256i);
                nc[i] = _mm256_load_si256(s.nc[i * QXB + b].as_ptr() as *const __m256i);
            }
            for j in 0..C {
                let wv = _mm256_xor_si256(_mm256_loadu_si256(w.add(j * ldw + b * QB + 2) as *const __m256i), off);
                for i in 0..R {
                    let dot = _mm256_dpbusd_epi32(nc[i], wv, xv[i]);
                    let sv = _mm256_set1_ps(s.sc[(i * C + j) * QXB + b]);
                    acc[i][j] = _mm256_fmadd_ps(_mm256_cvtepi32_ps(dot), sv, acc[i][j]);
                }
            }
        }
        for i in 0..R {
            for j in 0..C {
                let v = acc[i][j];
                let h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
                let h = _mm_add_ps(h, _mm_movehl_ps(h, h));
                let h = _mm_add_ss(h, _mm_shuffle_ps::<0b01>(h, h));
                let yp = y.add(i * ldy + j);
                let sum = _mm_cvtss_f32(h);
                if accumulate {
                    *yp += sum;
                } else {
                    *yp = sum;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    /// The vectorized quantizer is the scalar `quantize_x_block` bit for bit, on every block
    /// length, ties, tiny / huge magnitudes, zeros and non-finite values.
    #[test]
    fn quantize_matches_the_scalar_reference() {
        if !(is_x86_feature_detected!("avx512f")
            && is_x86_feature_detected!("avx512bw")
            && is_x86_feature_detected!("avx512vl")
            && is_x86_feature_detected!("avx512vnni")
            && is_x86_feature_detected!("avx2")
            && is_x86_feature_detected!("fma")
            && is_x86_feature_detected!("f16c"))
        {
            return;
        }
        super::super::tests::quantizer_cases(|case, len, x| {
            let mut want = [0i8; 32];
            let dw = super::super::super::quantize_x_block(&x[..len], &mut want);
            let (mut got, mut nc) = ([0i8; 32], [0i32; 8]);
            // SAFETY: the features were detected; x holds 32 floats.
            let dg = unsafe { super::quantize(x.as_ptr(), len, &mut got, &mut nc) };
            assert_eq!(dg.to_bits(), dw.to_bits(), "case {case} len {len}: scale");
            assert_eq!(got, want, "case {case} len {len}");
            assert_eq!(nc, [-16 * want.iter().map(|&q| q as i32).sum::<i32>(); 8], "case {case}");
        });
    }
}
