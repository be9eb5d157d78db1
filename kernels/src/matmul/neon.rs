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

use super::{simd_matmul, simd_matmul_q8, simd_packed, MatmulFn, Variant, WT_BF16, WT_F16, WT_F32};
use crate::WType;
use core::arch::aarch64::*;

pub(super) fn push_variants(wtype: WType, v: &mut Vec<Variant>) {
    if std::arch::is_aarch64_feature_detected!("neon") {
        // Without dotprod (ARMv8.0-8.1 cores) the int8 leaf is the scalar reference's.
        let q8 = wtype == WType::Q8_0;
        v.push(Variant { name: "neon", wtype, f: leaf(wtype), int8: q8.then_some(super::scalar_variant(wtype).int8).flatten() });
        if q8 && std::arch::is_aarch64_feature_detected!("dotprod") {
            v.push(Variant { name: "neon_dotprod", wtype, f: driver_q8, int8: Some(dotprod::int8_leaf) });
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

    /// The int8-activation q8_0 leaf: the `sdot` tiles for few rows, the packed integer driver
    /// from [`PACK_MIN_M_Q8`](super::super::PACK_MIN_M_Q8) rows.
    ///
    /// # Safety
    /// [`MatmulFn`](super::super::MatmulFn) contract; a CPU with NEON and dotprod.
    #[target_feature(enable = "neon,dotprod")]
    pub(super) unsafe fn int8_leaf(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
        unsafe {
            if m >= super::super::PACK_MIN_M_Q8 {
                packed_i8(x, m, k, w, n, y, ldy)
            } else {
                driver_i8(x, m, k, w, n, y, ldy)
            }
        }
    }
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
