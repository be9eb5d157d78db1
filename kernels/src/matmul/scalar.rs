//! Scalar reference matmul: the plain triple loop, f32 accumulation in k order, weights
//! decoded with `ftact_quant`'s scalar decoders. Every SIMD variant is tested against it (and
//! it against an f64 loop). Also the fallback on CPUs without a SIMD variant.

use crate::WType;

/// # Safety
/// [`super::MatmulFn`] contract.
unsafe fn matmul_any(wt: WType, x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
    let rb = wt.row_bytes(k); // bytes per W row (q8_0: whole blocks)
                              // SAFETY: the caller guarantees these extents.
    let (x, w) = unsafe { (std::slice::from_raw_parts(x, m * k), std::slice::from_raw_parts(w, n * rb)) };
    for i in 0..m {
        let xr = &x[i * k..(i + 1) * k];
        for j in 0..n {
            let wr = &w[j * rb..(j + 1) * rb];
            let mut s = 0.0f32;
            for (p, &xv) in xr.iter().enumerate() {
                s += xv * wt.get(wr, p);
            }
            // SAFETY: i < m, j < n <= ldy.
            unsafe { *y.add(i * ldy + j) = s };
        }
    }
}

/// # Safety
/// [`super::MatmulFn`] contract.
pub(super) unsafe fn matmul_f32(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
    unsafe { matmul_any(WType::F32, x, m, k, w, n, y, ldy) }
}
/// # Safety
/// [`super::MatmulFn`] contract.
pub(super) unsafe fn matmul_f16(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
    unsafe { matmul_any(WType::F16, x, m, k, w, n, y, ldy) }
}
/// # Safety
/// [`super::MatmulFn`] contract.
pub(super) unsafe fn matmul_bf16(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
    unsafe { matmul_any(WType::BF16, x, m, k, w, n, y, ldy) }
}
/// # Safety
/// [`super::MatmulFn`] contract.
pub(super) unsafe fn matmul_q8_0(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
    unsafe { matmul_any(WType::Q8_0, x, m, k, w, n, y, ldy) }
}

/// Scalar reference of the int8-activation q8_0 leaves, for every m: each x row quantized per
/// 32-block ([`super::quantize_x_block`]), exact int32 dot per block, then
/// `y += (d_w · d_x) · isum` in f32 in block order (as llama.cpp's `ggml_vec_dot_q8_0_q8_0`),
/// y starting from 0. Also the scalar table's int8 leaf: one quantized block on the stack, y is
/// the accumulator (nothing allocated).
///
/// # Safety
/// [`super::MatmulFn`] contract.
pub(super) unsafe fn matmul_q8_0_i8(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
    use super::{QB, QK};
    let rb = WType::Q8_0.row_bytes(k);
    let nb = k.div_ceil(QK);
    // SAFETY: the caller guarantees these extents.
    let (x, w) = unsafe { (std::slice::from_raw_parts(x, m * k), std::slice::from_raw_parts(w, n * rb)) };
    let mut qs = [0i8; 32];
    for i in 0..m {
        // SAFETY: i < m, columns < n <= ldy.
        let yr = unsafe { std::slice::from_raw_parts_mut(y.add(i * ldy), n) };
        yr.fill(0.0);
        let xr = &x[i * k..(i + 1) * k];
        for b in 0..nb {
            let dx = super::quantize_x_block(&xr[b * QK..((b + 1) * QK).min(k)], &mut qs);
            for (j, yj) in yr.iter_mut().enumerate() {
                let blk = &w[j * rb + b * QB..j * rb + (b + 1) * QB];
                let dw = half::f16::from_bits(u16::from_le_bytes([blk[0], blk[1]])).to_f32();
                let isum: i32 = (0..QK).map(|p| blk[2 + p] as i8 as i32 * qs[p] as i32).sum();
                *yj += (dw * dx) * isum as f32;
            }
        }
    }
}
