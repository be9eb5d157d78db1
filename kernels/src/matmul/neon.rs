//! aarch64 NEON matmul variant (4 lanes, 6×4 tile; NEON is part of the aarch64 baseline but
//! is still detected at run time for uniformity). Same algorithm as the scalar reference, see
//! `mod.rs`; bf16 widens with `ushll #16`, f16 with `fcvtl` (`vcvt_f32_f16`, stable since
//! Rust 1.94; the f16→f32 conversion is base ARMv8 and needs no FP16 extension).
//!
//! `neon_dotprod` (q8_0, where `is_aarch64_feature_detected!("dotprod")`): the int8-activation
//! leaf multiplies with `sdot` (signed × signed, 4 int32 lanes): the dot tiles of `simd_q8_int!`
//! for few rows, the packed integer driver (`simd_packed_i8!`) from `PACK_MIN_M_Q8` rows; plain
//! `neon` (no dotprod) takes the scalar reference's int8 leaf. `vdotq_s32` is still unstable in
//! Rust 1.95 (`stdarch_neon_dotprod`), so `sdot` is emitted by inline `asm!` in a function compiled
//! with `#[target_feature(enable = "neon,dotprod")]`.
//!
//! `neon_i8mm` (q8_0, dotprod and i8mm, ARMv8.6+): the same few-row `sdot` tiles, and from
//! `PACK_MIN_M_Q8` rows a packed driver on `smmla` (a 2×8 by 8×2 int8 matrix product into 2×2
//! int32 per instruction: twice `sdot`'s products), see `mod i8mm`.

use super::{simd_matmul, simd_matmul_q8, simd_packed, MatmulFn, Variant, WT_BF16, WT_F16, WT_F32};
use crate::WType;
use core::arch::aarch64::*;

pub(super) fn push_variants(wtype: WType, v: &mut Vec<Variant>) {
    if std::arch::is_aarch64_feature_detected!("neon") {
        // Without dotprod (ARMv8.0-8.1 cores) the int8 leaf is the scalar reference's.
        let q8 = wtype == WType::Q8_0;
        v.push(Variant { name: "neon", wtype, f: leaf(wtype), int8: super::scalar_variant(wtype).int8 });
        if q8 && std::arch::is_aarch64_feature_detected!("dotprod") {
            v.push(Variant { name: "neon_dotprod", wtype, f: driver_q8, int8: Some(dotprod::int8_leaf) });
            if std::arch::is_aarch64_feature_detected!("i8mm") {
                v.push(Variant { name: "neon_i8mm", wtype, f: driver_q8, int8: Some(i8mm::int8_leaf) });
            }
        }
    }
}

mod dotprod {
    use super::super::simd_q8_int;
    use super::*;
    const NI: usize = 4;
    const NI1: usize = 4;
    /// One block's 32 int8 weights.
    type W8 = (int8x16_t, int8x16_t);
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    unsafe fn loadw8(p: *const u8) -> W8 {
        unsafe { (core::ptr::read_unaligned(p as *const int8x16_t), core::ptr::read_unaligned(p.add(16) as *const int8x16_t)) }
    }
    /// `sdot acc.4s, a.16b, b.16b`: acc[l] += sum_{t<4} a[4l+t]·b[4l+t].
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    unsafe fn sdot(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
        let mut acc = acc;
        // SAFETY: register-only instruction of the dotprod extension, enabled on this function.
        unsafe {
            core::arch::asm!("sdot {acc:v}.4s, {a:v}.16b, {b:v}.16b", acc = inout(vreg) acc, a = in(vreg) a, b = in(vreg) b,
                options(pure, nomem, nostack, preserves_flags));
        }
        acc
    }
    /// 4 int32 lanes summing to the exact dot of the block with 32 int8 activations.
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    unsafe fn idot(w: W8, x: *const i8) -> int32x4_t {
        unsafe {
            let x0 = core::ptr::read_unaligned(x as *const int8x16_t);
            let x1 = core::ptr::read_unaligned(x.add(16) as *const int8x16_t);
            sdot(sdot(vdupq_n_s32(0), w.0, x0), w.1, x1)
        }
    }
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    fn cvt(v: int32x4_t) -> V {
        vcvtq_f32_s32(v)
    }
    /// `prfm pldl1keep` of the line holding `p` (a hint: never faults, any address).
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    fn prefetch(p: *const u8) {
        // SAFETY: a prefetch hint reads nothing architecturally and cannot fault.
        unsafe { core::arch::asm!("prfm pldl1keep, [{p}]", p = in(reg) p, options(nostack, readonly, preserves_flags)) }
    }
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    fn splat(v: f32) -> V {
        vdupq_n_f32(v)
    }
    /// The activation quantizer of the integer drivers: the scalar one.
    #[inline(always)]
    fn quantize_block(x: &[f32], qs: &mut [i8; 32]) -> f32 {
        super::super::quantize_x_block(x, qs)
    }
    simd_q8_int!("neon,dotprod");

    // The packed integer tile: 8 rows × 3 vectors (12 W rows) = 24 int32 accumulators, 3 code
    // vectors and the x broadcast of the 32 v registers; `sdot` is signed × signed, so the
    // panel needs no magnitudes.
    type VI = int32x4_t;
    const IMR: usize = 8;
    const INV: usize = 3;
    const NEEDS_ABS: bool = false;
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    fn izero() -> VI {
        vdupq_n_s32(0)
    }
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    unsafe fn iload(p: *const i8) -> VI {
        unsafe { core::ptr::read_unaligned(p as *const int32x4_t) }
    }
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    unsafe fn istore(p: *mut i8, v: VI) {
        unsafe { core::ptr::write_unaligned(p as *mut int32x4_t, v) }
    }
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    unsafe fn ibcast4(p: *const i8) -> VI {
        unsafe { vdupq_n_s32(core::ptr::read_unaligned(p as *const i32)) }
    }
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    fn iabs(v: VI) -> VI {
        v
    }
    /// acc += Σ_t w[4l+t]·x[t] per lane l (`sdot`; `wa` unused).
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    unsafe fn idot4(acc: VI, xb: VI, w: VI, _wa: VI) -> VI {
        unsafe { sdot(acc, vreinterpretq_s8_s32(w), vreinterpretq_s8_s32(xb)) }
    }
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    fn icvt(v: VI) -> V {
        vcvtq_f32_s32(v)
    }
    super::super::simd_packed_i8!("neon,dotprod");

    super::super::int8_leaf!(int8_leaf, "neon,dotprod", driver_i8, packed_i8);
}

/// The packed int8-activation driver on `smmla` (FEAT_I8MM). The scheme and the arithmetic are
/// `simd_packed_i8!`'s (x quantized once per call by [`super::quantize_x_block`], exact int32
/// block dots, then `y += (d_w · d_x) · isum` per 32-block in the reference's order, so the result
/// is bit for bit [`super::q8_0_int8_reference`]'s); only the operand layout differs, because
/// `smmla acc.4s, a.16b, b.16b` multiplies two rows of 8 bytes (a) by two rows of 8 bytes (b):
/// acc lanes += [a0·b0, a0·b1, a1·b0, a1·b1].
///
/// Layouts, per k chunk of `IKC` weights (8 blocks, 32 groups of 8):
/// - x: row pair p, group g at byte `(p · IKC/8 + g) · 16`: 8 codes of row 2p, then 8 of row
///   2p + 1 (zeros past the last row); scales f32 [IRS/2, 8, 4] = [d(2p), d(2p), d(2p+1), d(2p+1)].
/// - W panel of 12 rows: row pair q, group g at byte `(g · 6 + q) · 16`: 8 codes of W row 2q,
///   then 8 of row 2q + 1; scales f32 [8, 6, 4] = [d_w(2q), d_w(2q+1), d_w(2q), d_w(2q+1)].
///
/// So one `smmla` of x pair p and W pair q advances the 2×2 block of y at rows 2p, 2p+1 and
/// columns 2q, 2q+1, lanes in the order of the scale vectors' product. Tile: 4 x pairs × 6 W
/// pairs (8 rows × 12 columns) = 24 accumulators + 6 W vectors + 1 x vector of the 32 registers.
mod i8mm {
    use super::*;
    /// Weights per k chunk (8 q8_0 blocks).
    const IKC: usize = 256;
    /// 8-byte groups per k chunk.
    const G: usize = IKC / 8;
    /// x rows quantized together.
    const IRS: usize = 128;
    /// W row pairs per panel (12 rows).
    const NQ: usize = 6;
    /// Panels packed together (60 W rows), reused by every x tile of the super-block.
    const NPAN: usize = 5;
    /// x row pairs per tile (8 rows).
    const MP: usize = 4;

    #[repr(C, align(64))]
    struct Panel {
        q: [i8; G * NQ * 16], // i8 [G, NQ, 2, 8]
        d: [f32; 8 * NQ * 4], // f32 [8, NQ, 4]
    }

    #[repr(C, align(64))]
    struct XChunk {
        q: [i8; IRS * IKC],     // i8 [IRS/2, G, 2, 8]
        d: [f32; IRS / 2 * 32], // f32 [IRS/2, 8, 4]
    }

    /// `smmla acc.4s, a.16b, b.16b`.
    #[target_feature(enable = "neon,i8mm")]
    #[inline]
    unsafe fn smmla(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
        let mut acc = acc;
        // SAFETY: register-only instruction of the i8mm extension, enabled on this function.
        unsafe {
            core::arch::asm!("smmla {acc:v}.4s, {a:v}.16b, {b:v}.16b", acc = inout(vreg) acc, a = in(vreg) a, b = in(vreg) b,
                options(pure, nomem, nostack, preserves_flags));
        }
        acc
    }

    /// Packs `cols <= 2 · NQ` W rows (`w` at the chunk's first block of the first row, rows `ldw`
    /// bytes apart) over `nb <= 8` blocks; rows past cols and blocks past nb are 0.
    #[target_feature(enable = "neon,dotprod,i8mm")]
    unsafe fn pack(w: *const u8, ldw: usize, cols: usize, nb: usize, p: &mut Panel) {
        use super::super::QB;
        let q = p.q.as_mut_ptr();
        for c in 0..2 * NQ {
            let (pq, h) = (c / 2, c % 2);
            for b in 0..8 {
                let live = c < cols && b < nb;
                let blk = if live { w.add(c * ldw + b * QB) } else { core::ptr::null() };
                let d = if live { half::f16::from_bits(u16::from_le(core::ptr::read_unaligned(blk as *const u16))).to_f32() } else { 0.0 };
                p.d[(b * NQ + pq) * 4 + h] = d;
                p.d[(b * NQ + pq) * 4 + 2 + h] = d;
                for t in 0..4 {
                    let v = if live { core::ptr::read_unaligned(blk.add(2 + 8 * t) as *const u64) } else { 0 };
                    core::ptr::write_unaligned(q.add(((b * 4 + t) * NQ + pq) * 16 + 8 * h) as *mut u64, v);
                }
            }
        }
    }

    /// Tile: y rows [0, rows) (rows <= 2 · P) × columns [0, cols) over `nb` blocks of the
    /// panel, x pairs from `xp`; `first`: y starts from 0 (the first k chunk), else from its value.
    #[target_feature(enable = "neon,dotprod,i8mm")]
    unsafe fn micro<const P: usize>(xc: &XChunk, xp: usize, p: &Panel, nb: usize, y: *mut f32, ldy: usize, rows: usize, cols: usize, first: bool) {
        // f32 [P, NQ, 4]: the y tile in the accumulators' lane order
        let mut yt = [[0f32; 4]; MP * NQ];
        let at = |r: usize, c: usize| ((r / 2) * NQ + c / 2, (r % 2) * 2 + c % 2);
        if !first {
            for r in 0..rows {
                for c in 0..cols {
                    let (t, l) = at(r, c);
                    yt[t][l] = *y.add(r * ldy + c);
                }
            }
        }
        for b in 0..nb {
            let mut acc = [[vdupq_n_s32(0); NQ]; P];
            for t in 0..4 {
                let g = b * 4 + t;
                let mut wv = [vdupq_n_s8(0); NQ];
                for (q, v) in wv.iter_mut().enumerate() {
                    *v = core::ptr::read_unaligned(p.q.as_ptr().add((g * NQ + q) * 16) as *const int8x16_t);
                }
                for (i, a) in acc.iter_mut().enumerate() {
                    let xv = core::ptr::read_unaligned(xc.q.as_ptr().add(((xp + i) * G + g) * 16) as *const int8x16_t);
                    for q in 0..NQ {
                        a[q] = smmla(a[q], xv, wv[q]);
                    }
                }
            }
            // y += (d_w · d_x) · isum, the reference's three roundings in its order
            for (i, a) in acc.iter().enumerate() {
                let dx = core::ptr::read_unaligned(xc.d.as_ptr().add(((xp + i) * 8 + b) * 4) as *const float32x4_t);
                for q in 0..NQ {
                    let dw = core::ptr::read_unaligned(p.d.as_ptr().add((b * NQ + q) * 4) as *const float32x4_t);
                    let o = &mut yt[i * NQ + q];
                    let s = vmulq_f32(dw, dx);
                    let v = vaddq_f32(core::ptr::read_unaligned(o.as_ptr() as *const float32x4_t), vmulq_f32(s, vcvtq_f32_s32(a[q])));
                    core::ptr::write_unaligned(o.as_mut_ptr() as *mut float32x4_t, v);
                }
            }
        }
        for r in 0..rows {
            for c in 0..cols {
                let (t, l) = at(r, c);
                *y.add(r * ldy + c) = yt[t][l];
            }
        }
    }

    /// The packed `smmla` driver with the [`MatmulFn`] contract, any m.
    #[target_feature(enable = "neon,dotprod,i8mm")]
    unsafe fn packed_mmla(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
        use super::super::{QB, QK};
        if k == 0 {
            return super::super::zero_y(m, n, y, ldy);
        }
        let ldw = WType::Q8_0.row_bytes(k);
        let nbk = k.div_ceil(QK);
        let mut xc = XChunk { q: [0; IRS * IKC], d: [0.0; IRS / 2 * 32] };
        let mut panels = [const { Panel { q: [0; G * NQ * 16], d: [0.0; 8 * NQ * 4] } }; NPAN];
        let mut qs = [0i8; 32];
        let mut r0 = 0;
        while r0 < m {
            let rs = IRS.min(m - r0);
            let mut cb = 0;
            while cb < nbk {
                let nb = 8.min(nbk - cb);
                // rows rs.. of the last pair (odd rs) are zeros with scale 0
                for i in 0..rs.next_multiple_of(2) {
                    let (pp, h) = (i / 2, i % 2);
                    for b in 0..8 {
                        let d = if i < rs && b < nb {
                            let p0 = (cb + b) * QK;
                            let xr = core::slice::from_raw_parts(x.add((r0 + i) * k + p0), QK.min(k - p0));
                            super::super::quantize_x_block(xr, &mut qs)
                        } else {
                            qs = [0; 32];
                            0.0
                        };
                        xc.d[(pp * 8 + b) * 4 + 2 * h] = d;
                        xc.d[(pp * 8 + b) * 4 + 2 * h + 1] = d;
                        for t in 0..4 {
                            let v = core::ptr::read_unaligned(qs.as_ptr().add(8 * t) as *const u64);
                            core::ptr::write_unaligned(xc.q.as_mut_ptr().add((pp * G + b * 4 + t) * 16 + 8 * h) as *mut u64, v);
                        }
                    }
                }
                let first = cb == 0;
                let mut jb = 0;
                while jb < n {
                    let mut np = 0;
                    let mut j = jb;
                    while np < NPAN && j < n {
                        let cols = (2 * NQ).min(n - j);
                        pack(w.add(j * ldw + cb * QB), ldw, cols, nb, &mut panels[np]);
                        np += 1;
                        j += cols;
                    }
                    let je = j;
                    let mut i = 0;
                    while i < rs {
                        let rows = (2 * MP).min(rs - i);
                        let mut j = jb;
                        let mut q = 0;
                        while j < je {
                            let cols = (2 * NQ).min(je - j);
                            let (pp, yp) = (&panels[q], y.add((r0 + i) * ldy + j));
                            match rows.div_ceil(2) {
                                1 => micro::<1>(&xc, i / 2, pp, nb, yp, ldy, rows, cols, first),
                                2 => micro::<2>(&xc, i / 2, pp, nb, yp, ldy, rows, cols, first),
                                3 => micro::<3>(&xc, i / 2, pp, nb, yp, ldy, rows, cols, first),
                                _ => micro::<4>(&xc, i / 2, pp, nb, yp, ldy, rows, cols, first),
                            }
                            j += cols;
                            q += 1;
                        }
                        i += rows;
                    }
                    jb = je;
                }
                cb += nb;
            }
            r0 += rs;
        }
    }

    // `neon_dotprod`'s `sdot` tiles for few rows, the packed `smmla` driver for many.
    super::super::int8_leaf!(int8_leaf, "neon,dotprod,i8mm", super::dotprod::driver_i8, packed_mmla);
}

type V = float32x4_t;
const L: usize = 4;
// 24 accumulators + 4 widened W vectors + 1 x vector of the 32 v registers.
const MR: usize = 6;
const NR: usize = 4;
const NR1: usize = 8;
const KC: usize = 512;
const NR5: usize = 4; // 20 accumulators + 4 W vectors + 1 x
                      // q8_0: 16 accumulators + 4 scales + 4 W vectors + 1 x (m = 1: 8 + 8 + 8 + 1) of 32.
const MRQ: usize = 4;
const NRQ: usize = 4;
const NRQ1: usize = 8;
const NRQ5: usize = 4; // 20 accumulators + 4 scales + 4 W vectors + 1 x
                       // Packed tile: 8 rows × 3 vectors = 24 accumulators + 3 panel vectors + 1 broadcast of the 32
                       // v registers; the panel (256 × 12 floats, 12 KiB) stays in L1.
const PMR: usize = 8;
const PNV: usize = 3;
const PKC: usize = 256;

/// 4 int8 weights widened to f32 (`sxtl` twice, `scvtf`).
#[target_feature(enable = "neon")]
#[inline]
unsafe fn loadq(p: *const u8) -> V {
    unsafe {
        let b = core::ptr::read_unaligned(p as *const u32);
        vcvtq_f32_s32(vmovl_s16(vget_low_s16(vmovl_s8(vreinterpret_s8_u32(vdup_n_u32(b))))))
    }
}
/// The f16 scale at `p` in every lane (`fcvtl`, base ARMv8).
#[target_feature(enable = "neon")]
#[inline]
unsafe fn loadd(p: *const u8) -> V {
    unsafe {
        let bits = u16::from_le(core::ptr::read_unaligned(p as *const u16));
        vcvt_f32_f16(vreinterpret_f16_u16(vdup_n_u16(bits)))
    }
}
#[target_feature(enable = "neon")]
#[inline]
fn mul(a: V, b: V) -> V {
    vmulq_f32(a, b)
}

#[target_feature(enable = "neon")]
#[inline]
fn zero() -> V {
    vdupq_n_f32(0.0)
}
#[target_feature(enable = "neon")]
#[inline]
unsafe fn storex(p: *mut f32, v: V) {
    unsafe { core::ptr::write_unaligned(p as *mut float32x4_t, v) }
}
/// `ld1r`: one float in every lane.
#[target_feature(enable = "neon")]
#[inline]
unsafe fn bcast(p: *const f32) -> V {
    unsafe { vld1q_dup_f32(p) }
}
#[target_feature(enable = "neon")]
#[inline]
fn add(a: V, b: V) -> V {
    vaddq_f32(a, b)
}
/// The packed driver transposes 4 × 4 blocks in registers (`transpose`).
const TRANSPOSE: bool = true;
/// 4 × 4 transpose (`trn1`/`trn2` on 32- then 64-bit lanes): out[l] lane r = v[r] lane l.
#[target_feature(enable = "neon")]
#[inline]
fn transpose(v: [V; 4]) -> [V; 4] {
    let t0 = vtrn1q_f32(v[0], v[1]);
    let t1 = vtrn2q_f32(v[0], v[1]);
    let t2 = vtrn1q_f32(v[2], v[3]);
    let t3 = vtrn2q_f32(v[2], v[3]);
    let f = |a: V| vreinterpretq_f64_f32(a);
    let g = |a: float64x2_t| vreinterpretq_f32_f64(a);
    [g(vtrn1q_f64(f(t0), f(t2))), g(vtrn1q_f64(f(t1), f(t3))), g(vtrn2q_f64(f(t0), f(t2))), g(vtrn2q_f64(f(t1), f(t3)))]
}
#[target_feature(enable = "neon")]
#[inline]
unsafe fn loadx(p: *const f32) -> V {
    // read_unaligned: the pointer is not guaranteed to be 16-byte aligned (ld1 does not care).
    unsafe { core::ptr::read_unaligned(p as *const float32x4_t) }
}
#[target_feature(enable = "neon")]
#[inline]
unsafe fn loadw<const WT: u8>(p: *const u8) -> V {
    unsafe {
        match WT {
            WT_F32 => core::ptr::read_unaligned(p as *const float32x4_t),
            WT_F16 => vcvt_f32_f16(vreinterpret_f16_u16(core::ptr::read_unaligned(p as *const uint16x4_t))),
            _ => vreinterpretq_f32_u32(vshll_n_u16::<16>(core::ptr::read_unaligned(p as *const uint16x4_t))),
        }
    }
}
#[target_feature(enable = "neon")]
#[inline]
fn fma(a: V, b: V, c: V) -> V {
    vfmaq_f32(c, a, b)
}
#[target_feature(enable = "neon")]
#[inline]
fn hsum(v: V) -> f32 {
    vaddvq_f32(v)
}

/// Sums of four vectors with two levels of pairwise adds: [sum a, sum b, sum c, sum d].
#[target_feature(enable = "neon")]
#[inline]
fn hsum4(a: V, b: V, c: V, d: V) -> [f32; 4] {
    let s = vpaddq_f32(vpaddq_f32(a, b), vpaddq_f32(c, d));
    let mut out = [0.0f32; 4];
    // SAFETY: out has room for 4 floats.
    unsafe { vst1q_f32(out.as_mut_ptr(), s) };
    out
}

simd_matmul!("neon");
simd_matmul_q8!("neon");
simd_packed!("neon");

fn leaf(w: WType) -> MatmulFn {
    match w {
        WType::F32 => driver::<WT_F32>,
        WType::F16 => driver::<WT_F16>,
        WType::BF16 => driver::<WT_BF16>,
        WType::Q8_0 => driver_q8,
    }
}
