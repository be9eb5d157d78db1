//! aarch64 NEON matmul variant (4 lanes, 6×4 tile; NEON is part of the aarch64 baseline but
//! is still detected at run time for uniformity). Same algorithm as the scalar reference, see
//! `mod.rs`; bf16 widens with `ushll #16`, f16 with `fcvtl` (`vcvt_f32_f16`, stable since
//! Rust 1.94; the f16→f32 conversion is base ARMv8 and needs no FP16 extension).

use super::{simd_matmul, simd_matmul_q8, MatmulFn, Variant, WT_BF16, WT_F16, WT_F32};
use crate::WType;
use core::arch::aarch64::*;

pub(super) fn push_variants(wtype: WType, v: &mut Vec<Variant>) {
    if std::arch::is_aarch64_feature_detected!("neon") {
        v.push(Variant { name: "neon", wtype, f: leaf(wtype) });
    }
}

type V = float32x4_t;
const L: usize = 4;
// 24 accumulators + 4 widened W vectors + 1 x vector of the 32 v registers.
const MR: usize = 6;
const NR: usize = 4;
const NR1: usize = 8;
const KC: usize = 512;
// q8_0: 16 accumulators + 4 scales + 4 W vectors + 1 x (m = 1: 8 + 8 + 8 + 1) of 32.
const MRQ: usize = 4;
const NRQ: usize = 4;
const NRQ1: usize = 8;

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

fn leaf(w: WType) -> MatmulFn {
    match w {
        WType::F32 => driver::<WT_F32>,
        WType::F16 => driver::<WT_F16>,
        WType::BF16 => driver::<WT_BF16>,
        WType::Q8_0 => driver_q8,
    }
}
