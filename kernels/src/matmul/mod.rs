//! Matrix multiplication y = x · Wᵀ against borrowed weights (f32 / f16 / bf16 / q8_0 bytes,
//! any alignment), as PyTorch's `F.linear(x, W)` without bias.
//!
//! q8_0 (`simd_matmul_q8!`) uses the same dot-product tiles: each 32-weight block is widened
//! int8 → f32 in registers and multiplied by its f16 scale, which gives exactly the dequantized
//! weight `f16(d)·q` (an 8-bit × 11-bit product is exact in f32), so every variant computes the
//! f32 product with the format's own grid and nothing else: activations stay f32 (no second
//! quantization error, no activation buffer). The integer-dot q8_0 variants (`simd_q8_int!`:
//! every q8_0 variant's `int8` leaf, `Activations::Int8`) instead quantize the activations to int8
//! per 32-block and multiply with exact int32 block dots (`simd_q8_int!` for few rows,
//! `simd_packed_i8!` for many). See `kernels/README.md` for the trade-off and the measured accuracy.
//!
//! Design: a dot-product micro-kernel that needs no packing. Both x [m, k] and W [n, k] are
//! contiguous along k, so a register tile of R rows of x × C rows of W keeps R·C vector
//! accumulators, streams both operands along k with unaligned loads (W widened to f32 in
//! registers), and reduces each accumulator horizontally once at the end. For large m the
//! k dimension is blocked (KC) so the x tile stays in L1, and W rows are blocked (NC) so a
//! W block stays in L2 while all x row tiles pass over it; partial sums over k blocks are
//! accumulated in y. For m ≤ R there is no reuse to exploit and W is streamed exactly once.
//! The scalar variant (`scalar.rs`) is the reference all SIMD variants are tested against.

use crate::WType;

#[cfg(target_arch = "aarch64")]
mod neon;
mod packed;
mod packed_i8;
mod scalar;
#[cfg(target_arch = "x86_64")]
mod x86;

/// Leaf signature shared by every variant: `y[i*ldy + j] = sum_p x[i*k + p] * W[j, p]` for
/// i < m, j < n. x: f32 [m, k] (row stride k); w: W bytes [n, k] of the variant's weight type,
/// row stride `wtype.row_bytes(k)` bytes, any alignment; y: f32 rows of stride `ldy >= n`, only columns < n are
/// written.
///
/// # Safety
/// The pointers must be valid for those extents; the caller must run the variant only on a
/// CPU that [`variants`] listed it for.
pub type MatmulFn = unsafe fn(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize);

/// One implementation of [`MatmulFn`] for one weight type.
#[derive(Clone, Copy, Debug)]
pub struct Variant {
    pub name: &'static str,
    pub wtype: WType,
    /// The exact leaf: f32 activations, the weights widened (or dequantized) exactly.
    pub f: MatmulFn,
    /// q8_0 only (`None` for the other types): the int8-activation leaf, for every m. Each
    /// activation row is quantized per 32-block ([`quantize_x_block`]) and multiplied with exact
    /// int32 block dots; the result equals [`q8_0_int8_reference`] up to f32 summation order
    /// (bit for bit in the packed drivers, m >= [`PACK_MIN_M_Q8`]).
    pub int8: Option<MatmulFn>,
}

/// The scalar reference for `wtype`.
pub fn scalar_variant(wtype: WType) -> Variant {
    let f: MatmulFn = match wtype {
        WType::F32 => scalar::matmul_f32,
        WType::F16 => scalar::matmul_f16,
        WType::BF16 => scalar::matmul_bf16,
        WType::Q8_0 => scalar::matmul_q8_0,
    };
    let int8 = if wtype == WType::Q8_0 { Some(scalar::matmul_q8_0_i8 as MatmulFn) } else { None };
    Variant { name: "scalar", wtype, f, int8 }
}

/// The scalar reference of the int8-activation q8_0 leaves as a variant of its own (`f` is
/// that leaf): activations quantized per 32-block with [`quantize_x_block`], exact int32 dot
/// per block, `y += (d_w · d_x) · isum` in f32 in block order.
pub fn q8_0_int8_reference() -> Variant {
    Variant { name: "scalar_i8", wtype: WType::Q8_0, f: scalar::matmul_q8_0_i8, int8: Some(scalar::matmul_q8_0_i8) }
}

/// The arithmetic of the matmuls with q8_0 weights (DESIGN §2 `quant.activations`); the other
/// weight types always keep f32 activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activations {
    /// Each input row quantized per 32-block to int8 with an f32 scale ([`quantize_x_block`]),
    /// int32 block dots: the default of q8_0 models.
    Int8,
    /// f32 activations against the exactly dequantized weights.
    F32,
}

impl Activations {
    /// The ftact.json spelling (`int8`, `f32`).
    pub fn name(self) -> &'static str {
        match self {
            Activations::Int8 => "int8",
            Activations::F32 => "f32",
        }
    }
}

/// Quantizes up to 32 activations (`x.len() <= 32`; missing ones are zero: the padded last
/// block) to int8 as llama.cpp's `quantize_row_q8_0` does for the activation side: `amax = max|x|`,
/// `d = amax / 127`, `q = round(x · (1/d))` (0 when d = 0), except that the scale stays f32 (not
/// rounded to f16) and rounding is to nearest-even (the SIMD conversion's rounding; ties only move
/// q by one step either way). Returns d; a NaN or ±Inf in the block returns d = NaN (so the dot
/// products with this block are NaN, as the f32 path would propagate them) with q = 0.
/// The one quantizer of every integer variant and of the reference, so they agree bit for bit.
#[inline(always)]
pub fn quantize_x_block(x: &[f32], qs: &mut [i8; 32]) -> f32 {
    // max |x| on the bit patterns: for non-negative floats integer order is float order, and
    // NaN / Inf patterns (>= 0x7f80_0000) are above every finite one (a float max would drop NaN).
    let mut amax_bits = 0u32;
    for &v in x {
        amax_bits = amax_bits.max(v.to_bits() & 0x7fff_ffff);
    }
    if amax_bits >= 0x7f80_0000 {
        *qs = [0; 32];
        return f32::NAN;
    }
    let d = f32::from_bits(amax_bits) / 127.0;
    let id = if d != 0.0 { 1.0 / d } else { 0.0 };
    for (p, q) in qs.iter_mut().enumerate() {
        // |x · id| <= 127 (+ rounding) for every block whose 1/d is finite; a block so tiny
        // that 1/d overflows gives ±inf (NaN for its zeros, cast to 0), clamped to ±127: never
        // -128, whose negation (the AVX2 sign trick) would overflow.
        *q = if p < x.len() { (x[p] * id).round_ties_even().clamp(-127.0, 127.0) as i8 } else { 0 };
    }
    d
}

/// Blocks per k chunk and x row of the integer variants' stack activation buffer: 128 · 32 = 4096
/// activations for each of `QXR` rows, or `QXR · QXB` blocks (16384 activations) for a single
/// row; longer rows are processed chunk by chunk (y accumulated).
pub(crate) const QXB: usize = 128;
/// x rows quantized together (one register-tile height).
pub(crate) const QXR: usize = 4;
/// Software prefetch distance (bytes ahead in each row stream) of the integer variants' m = 1
/// streams.
pub(crate) const STREAM_PREFETCH: usize = 1024;

/// Stack buffer of the integer variants: `QXR` rows × `QXB` quantized blocks.
#[repr(C, align(64))]
pub(crate) struct XQuant {
    pub(crate) qs: [[i8; 32]; QXR * QXB],
    pub(crate) d: [f32; QXR * QXB],
}

/// All variants this CPU can run for `wtype`, scalar first, widest last.
pub fn variants(wtype: WType) -> Vec<Variant> {
    let mut v = vec![scalar_variant(wtype)];
    #[cfg(target_arch = "x86_64")]
    x86::push_variants(wtype, &mut v);
    #[cfg(target_arch = "aarch64")]
    neon::push_variants(wtype, &mut v);
    v
}

/// Weight type as a const-generic tag (const generics cannot take an enum on stable).
pub(crate) const WT_F32: u8 = 0;
pub(crate) const WT_F16: u8 = 1;
pub(crate) const WT_BF16: u8 = 2;
/// q8_0 (only the packed driver takes it as a tag; the dot-product tiles have their own code).
pub(crate) const WT_Q8: u8 = 3;

/// Rows of x from which every variant's exact path uses the packed outer-product driver
/// (`packed.rs`) instead of the dot-product tiles, for f32 / f16 / bf16 weights: below it the W
/// panel copy is not amortized (kernels/README.md, "Speed").
pub const PACK_MIN_M: usize = 32;
/// The same for q8_0, whose dot-product tile widens every weight once per 4 x rows.
pub const PACK_MIN_M_Q8: usize = 16;

/// [`PACK_MIN_M`] or [`PACK_MIN_M_Q8`] for `wtype`.
pub const fn pack_min_m(wtype: WType) -> usize {
    match wtype {
        WType::Q8_0 => PACK_MIN_M_Q8,
        _ => PACK_MIN_M,
    }
}

/// y[i, j] = 0 for i < m, j < n (the k = 0 product of every driver).
///
/// # Safety
/// `y` must be valid for m rows of n floats, `ldy` apart.
#[inline(always)]
pub(crate) unsafe fn zero_y(m: usize, n: usize, y: *mut f32, ldy: usize) {
    for i in 0..m {
        // SAFETY: row i is valid for n floats (the caller's contract).
        unsafe { std::ptr::write_bytes(y.add(i * ldy), 0, n) };
    }
}

/// Scalar decode of element `i` of a raw weight pointer, for the k tails of the SIMD tiles.
///
/// # Safety
/// `w` must be valid for element `i`.
#[inline(always)]
pub(crate) unsafe fn wscalar<const WT: u8>(w: *const u8, i: usize) -> f32 {
    match WT {
        WT_F32 => f32::from_bits(u32::from_le(std::ptr::read_unaligned(w.add(4 * i) as *const u32))),
        WT_F16 => half::f16::from_bits(u16::from_le(std::ptr::read_unaligned(w.add(2 * i) as *const u16))).to_f32(),
        _ => f32::from_bits((u16::from_le(std::ptr::read_unaligned(w.add(2 * i) as *const u16)) as u32) << 16),
    }
}

/// Bytes per weight element of the tag.
#[inline(always)]
pub(crate) const fn wsize(wt: u8) -> usize {
    if wt == WT_F32 {
        4
    } else {
        2
    }
}

/// Budget (bytes) of the W block kept in L2 while the x row tiles pass over it.
pub(crate) const L2_BLOCK: usize = 256 * 1024;

/// Generates, inside an ISA module, the register tile and the blocked driver from the module's
/// primitives: `V` (vector type), `L` (f32 lanes), `MR`/`NR` (tile rows of x / of W),
/// `NR1` (W rows of the single-x-row tile used by decode), `KC` (k block for m > MR) and the
/// `#[target_feature]` functions `zero`, `loadx`, `loadw::<WT>`, `fma`, `hsum`, `hsum4`.
/// Every generated function carries the same `#[target_feature]` so the primitives inline.
macro_rules! simd_matmul {
    ($feat:literal) => {
        /// Register tile: y[i, j] (+)= sum_{p<kc} x[i*ldx + p] * W[j*ldw + p], i < R, j < C.
        #[target_feature(enable = $feat)]
        unsafe fn tile<const R: usize, const C: usize, const WT: u8>(
            x: *const f32,
            ldx: usize,
            w: *const u8,
            ldw: usize,
            kc: usize,
            y: *mut f32,
            ys: usize,
            ldy: usize,
            accumulate: bool,
        ) {
            let ws = $crate::matmul::wsize(WT);
            let mut acc = [[zero(); C]; R];
            let mut p = 0;
            while p + L <= kc {
                let mut wv = [zero(); C];
                for j in 0..C {
                    wv[j] = loadw::<WT>(w.add((j * ldw + p) * ws));
                }
                for i in 0..R {
                    let xv = loadx(x.add(i * ldx + p));
                    for j in 0..C {
                        acc[i][j] = fma(xv, wv[j], acc[i][j]);
                    }
                }
                p += L;
            }
            // Constant-bound loops only: they unroll fully, so `acc` lives in registers
            // (a runtime index anywhere would force the whole array onto the stack).
            for i in 0..R {
                // Four accumulators at a time through a transpose-style reduction (far fewer
                // shuffles than four separate horizontal sums), then the rest one by one.
                for jq in 0..C / 4 {
                    let j = 4 * jq;
                    let s4 = hsum4(acc[i][j], acc[i][j + 1], acc[i][j + 2], acc[i][j + 3]);
                    for jj in 0..4 {
                        finish::<WT>(s4[jj], x.add(i * ldx), w.add((j + jj) * ldw * ws), p, kc, y.add(i * ldy + (j + jj) * ys), accumulate);
                    }
                }
                for j in (C / 4) * 4..C {
                    finish::<WT>(hsum(acc[i][j]), x.add(i * ldx), w.add(j * ldw * ws), p, kc, y.add(i * ldy + j * ys), accumulate);
                }
            }
            /// Adds the scalar k tail [p, kc) (same decode as the reference) and stores.
            #[inline(always)]
            unsafe fn finish<const WT: u8>(mut s: f32, x: *const f32, w: *const u8, p: usize, kc: usize, y: *mut f32, accumulate: bool) {
                for q in p..kc {
                    s += *x.add(q) * $crate::matmul::wscalar::<WT>(w, q);
                }
                if accumulate {
                    *y += s;
                } else {
                    *y = s;
                }
            }
        }

        /// R rows of x against W rows [j0, j1): full C-wide tiles, then single-row tiles.
        #[target_feature(enable = $feat)]
        unsafe fn row_strip<const R: usize, const C: usize, const WT: u8>(
            x: *const f32,
            ldx: usize,
            k: usize,
            w: *const u8,
            j0: usize,
            j1: usize,
            kb: usize,
            kc: usize,
            y: *mut f32,
            ldy: usize,
            accumulate: bool,
        ) {
            let ws = $crate::matmul::wsize(WT);
            let mut j = j0;
            while j + C <= j1 {
                tile::<R, C, WT>(x, ldx, w.add((j * k + kb) * ws), k, kc, y.add(j), 1, ldy, accumulate);
                j += C;
            }
            while j < j1 {
                tile::<R, 1, WT>(x, ldx, w.add((j * k + kb) * ws), k, kc, y.add(j), 1, ldy, accumulate);
                j += 1;
            }
        }

        /// m = 1 against the n W rows as C long streams: tile rows `r + t · (n / C)` (t < C),
        /// so each stream walks consecutive rows (a few long sequential streams for the hardware
        /// prefetcher, as in `simd_q8_int!`), then the remaining rows.
        #[target_feature(enable = $feat)]
        unsafe fn streams<const C: usize, const WT: u8>(x: *const f32, k: usize, w: *const u8, n: usize, y: *mut f32) {
            let ws = $crate::matmul::wsize(WT);
            let step = n / C;
            for r in 0..step {
                tile::<1, C, WT>(x, k, w.add(r * k * ws), step * k, k, y.add(r), step, 0, false);
            }
            let mut j = C * step;
            while j < n {
                tile::<1, 1, WT>(x, k, w.add(j * k * ws), k, k, y.add(j), 1, 0, false);
                j += 1;
            }
        }

        /// Blocked driver with the [`MatmulFn`] contract.
        #[target_feature(enable = $feat)]
        unsafe fn driver<const WT: u8>(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
            if k == 0 {
                return $crate::matmul::zero_y(m, n, y, ldy);
            }
            if m == 1 {
                return streams::<NR1, WT>(x, k, w, n, y);
            }
            if m >= $crate::matmul::PACK_MIN_M {
                return packed::<WT>(x, m, k, w, n, y, ldy);
            }
            let ws = $crate::matmul::wsize(WT);
            // Few rows: no reuse of W to block for, stream it once with the whole k.
            let kc_max = if m <= MR { k } else { KC };
            // Packed x tile on the stack (no heap): MR rows of KC floats, XLD apart.
            const XLD: usize = KC + 16;
            let pack = m > MR;
            // 64-byte aligned so packed x loads never split a cache line.
            // room for the 5-row tile too (see below)
            const XR: usize = if MR > 5 { MR } else { 5 };
            #[repr(C, align(64))]
            struct XTile([f32; XR * XLD]);
            let mut xbuf = XTile([0.0f32; XR * XLD]);
            let xbuf = &mut xbuf.0;
            let mut kb = 0;
            while kb < k {
                let kc = kc_max.min(k - kb);
                let accumulate = kb > 0;
                let nc = ($crate::matmul::L2_BLOCK / (kc * ws)).max(NR) / NR * NR;
                let mut jb = 0;
                while jb < n {
                    let je = (jb + nc).min(n);
                    let mut i = 0;
                    while i < m {
                        // A 5-row remainder runs as one 5-row tile (`NR5` W rows wide) instead
                        // of MR + 1 rows: W is then widened once, not twice (m = 5 is the
                        // spatial forward's K tokens).
                        let r = if m - i == 5 { 5 } else { MR.min(m - i) };
                        let (xp, ldx) = if pack {
                            // Copy the x tile to rows XPAD floats apart: x rows k floats apart
                            // (k*4 often a multiple of 4 KiB) would all land in the same L1
                            // sets as the W rows and evict each other between W tiles.
                            for ii in 0..r {
                                std::ptr::copy_nonoverlapping(x.add((i + ii) * k + kb), xbuf.as_mut_ptr().add(ii * XLD), kc);
                            }
                            (xbuf.as_ptr(), XLD)
                        } else {
                            (x.add(i * k + kb), k)
                        };
                        let yp = y.add(i * ldy);
                        match r {
                            1 => row_strip::<1, NR1, WT>(xp, ldx, k, w, jb, je, kb, kc, yp, ldy, accumulate),
                            2 => row_strip::<2, NR, WT>(xp, ldx, k, w, jb, je, kb, kc, yp, ldy, accumulate),
                            3 => row_strip::<3, NR, WT>(xp, ldx, k, w, jb, je, kb, kc, yp, ldy, accumulate),
                            4 => row_strip::<4, NR, WT>(xp, ldx, k, w, jb, je, kb, kc, yp, ldy, accumulate),
                            5 => row_strip::<5, NR5, WT>(xp, ldx, k, w, jb, je, kb, kc, yp, ldy, accumulate),
                            _ => row_strip::<MR, NR, WT>(xp, ldx, k, w, jb, je, kb, kc, yp, ldy, accumulate),
                        }
                        i += r;
                    }
                    jb = je;
                }
                kb += kc;
            }
        }
    };
}
pub(crate) use simd_matmul;

/// Bytes of a q8_0 block / weights per block (see `ftact_quant::BlockQ8_0`).
pub(crate) const QB: usize = ftact_quant::BLOCK_Q8_0_BYTES;
pub(crate) const QK: usize = ftact_quant::QK8_0;

/// Scalar decode of weight `q` of a q8_0 row starting at `w` (k tails of the q8_0 tiles).
///
/// # Safety
/// `w` must be valid for the block holding weight `q`.
#[inline(always)]
pub(crate) unsafe fn q8_scalar(w: *const u8, q: usize) -> f32 {
    unsafe {
        let b = w.add((q / QK) * QB);
        let d = half::f16::from_bits(u16::from_le(std::ptr::read_unaligned(b as *const u16))).to_f32();
        d * (*b.add(2 + q % QK) as i8) as f32
    }
}

/// Generates the q8_0 tile and driver inside an ISA module, from the primitives of
/// `simd_matmul!` plus `loadq` (L int8 → f32 lanes), `loadd` (the block's f16 scale broadcast
/// to all lanes) and `mul`, with the module's `MRQ`/`NRQ` (tile), `NRQ1` (m = 1 tile) and `KC`
/// (a multiple of 32, so k blocks never split a q8_0 block).
///
/// Per block: C scales are loaded once, each of the 32/L W vectors is widened and scaled once
/// and reused by all R x rows; registers: R·C accumulators + C scales + C W vectors + 1 x.
macro_rules! simd_matmul_q8 {
    ($feat:literal) => {
        /// y[i, j] (+)= sum_{p<kc} x[i*ldx + p] * W_j[p], i < R, j < C; `w` points at the
        /// current block of W row 0, W rows `ldw` bytes apart; kc is a multiple of 32 except
        /// at the end of k (the partial last block is finished in scalar).
        #[target_feature(enable = $feat)]
        unsafe fn tile_q8<const R: usize, const C: usize>(
            x: *const f32,
            ldx: usize,
            w: *const u8,
            ldw: usize,
            kc: usize,
            y: *mut f32,
            ldy: usize,
            accumulate: bool,
        ) {
            use $crate::matmul::{QB, QK};
            let nfull = kc / QK;
            let mut acc = [[zero(); C]; R];
            for b in 0..nfull {
                let mut d = [zero(); C];
                for j in 0..C {
                    d[j] = loadd(w.add(j * ldw + b * QB));
                }
                for v in 0..QK / L {
                    let mut wv = [zero(); C];
                    for j in 0..C {
                        wv[j] = mul(loadq(w.add(j * ldw + b * QB + 2 + v * L)), d[j]);
                    }
                    for i in 0..R {
                        let xv = loadx(x.add(i * ldx + b * QK + v * L));
                        for j in 0..C {
                            acc[i][j] = fma(xv, wv[j], acc[i][j]);
                        }
                    }
                }
            }
            let p = nfull * QK;
            for i in 0..R {
                for jq in 0..C / 4 {
                    let j = 4 * jq;
                    let s4 = hsum4(acc[i][j], acc[i][j + 1], acc[i][j + 2], acc[i][j + 3]);
                    for jj in 0..4 {
                        finish_q8(s4[jj], x.add(i * ldx), w.add((j + jj) * ldw), p, kc, y.add(i * ldy + j + jj), accumulate);
                    }
                }
                for j in (C / 4) * 4..C {
                    finish_q8(hsum(acc[i][j]), x.add(i * ldx), w.add(j * ldw), p, kc, y.add(i * ldy + j), accumulate);
                }
            }
            /// Adds the scalar tail [p, kc) (the reference decode) and stores.
            #[inline(always)]
            unsafe fn finish_q8(mut s: f32, x: *const f32, w: *const u8, p: usize, kc: usize, y: *mut f32, accumulate: bool) {
                for q in p..kc {
                    s += *x.add(q) * $crate::matmul::q8_scalar(w, q);
                }
                if accumulate {
                    *y += s;
                } else {
                    *y = s;
                }
            }
        }

        /// R rows of x against W rows [j0, j1) at k block `kb` (a multiple of 32).
        #[target_feature(enable = $feat)]
        unsafe fn row_strip_q8<const R: usize, const C: usize>(
            x: *const f32,
            ldx: usize,
            w: *const u8,
            ldw: usize,
            j0: usize,
            j1: usize,
            kb: usize,
            kc: usize,
            y: *mut f32,
            ldy: usize,
            accumulate: bool,
        ) {
            let off = (kb / $crate::matmul::QK) * $crate::matmul::QB;
            let mut j = j0;
            while j + C <= j1 {
                tile_q8::<R, C>(x, ldx, w.add(j * ldw + off), ldw, kc, y.add(j), ldy, accumulate);
                j += C;
            }
            while j < j1 {
                tile_q8::<R, 1>(x, ldx, w.add(j * ldw + off), ldw, kc, y.add(j), ldy, accumulate);
                j += 1;
            }
        }

        /// Blocked q8_0 driver with the [`MatmulFn`] contract (same blocking as `driver`).
        #[target_feature(enable = $feat)]
        unsafe fn driver_q8(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
            if k == 0 {
                return $crate::matmul::zero_y(m, n, y, ldy);
            }
            if m >= $crate::matmul::PACK_MIN_M_Q8 {
                return packed::<{ $crate::matmul::WT_Q8 }>(x, m, k, w, n, y, ldy);
            }
            let ldw = $crate::WType::Q8_0.row_bytes(k);
            let kc_max = if m <= MRQ { k } else { KC };
            const XLD: usize = KC + 16;
            let pack = m > MRQ;
            const XR: usize = if MRQ > 5 { MRQ } else { 5 };
            #[repr(C, align(64))]
            struct XTile([f32; XR * XLD]);
            // Packed x tile on the stack (no heap), as in `driver`.
            let mut xbuf = XTile([0.0f32; XR * XLD]);
            let xbuf = &mut xbuf.0;
            let mut kb = 0;
            while kb < k {
                let kc = kc_max.min(k - kb);
                let accumulate = kb > 0;
                let kbytes = kc.div_ceil($crate::matmul::QK) * $crate::matmul::QB;
                let nc = ($crate::matmul::L2_BLOCK / kbytes).max(NRQ) / NRQ * NRQ;
                let mut jb = 0;
                while jb < n {
                    let je = (jb + nc).min(n);
                    let mut i = 0;
                    while i < m {
                        let r = if m - i == 5 { 5 } else { MRQ.min(m - i) }; // as in `driver`
                        let (xp, ldx) = if pack {
                            for ii in 0..r {
                                std::ptr::copy_nonoverlapping(x.add((i + ii) * k + kb), xbuf.as_mut_ptr().add(ii * XLD), kc);
                            }
                            (xbuf.as_ptr(), XLD)
                        } else {
                            (x.add(i * k + kb), k)
                        };
                        let yp = y.add(i * ldy);
                        match r {
                            1 => row_strip_q8::<1, NRQ1>(xp, ldx, w, ldw, jb, je, kb, kc, yp, ldy, accumulate),
                            2 => row_strip_q8::<2, NRQ>(xp, ldx, w, ldw, jb, je, kb, kc, yp, ldy, accumulate),
                            3 => row_strip_q8::<3, NRQ>(xp, ldx, w, ldw, jb, je, kb, kc, yp, ldy, accumulate),
                            5 => row_strip_q8::<5, NRQ5>(xp, ldx, w, ldw, jb, je, kb, kc, yp, ldy, accumulate),
                            _ => row_strip_q8::<MRQ, NRQ>(xp, ldx, w, ldw, jb, je, kb, kc, yp, ldy, accumulate),
                        }
                        i += r;
                    }
                    jb = je;
                }
                kb += kc;
            }
        }
    };
}
pub(crate) use packed::simd_packed;
pub(crate) use packed_i8::simd_packed_i8;
pub(crate) use simd_matmul_q8;

/// Generates, inside an ISA module, `$name`: the int8-activation q8_0 leaf (the [`MatmulFn`]
/// contract) compiled with `$feat`, which runs `$few` (the integer dot tiles) below
/// [`PACK_MIN_M_Q8`] rows and `$many` (a packed integer driver) from there. Every ISA's leaf is
/// this dispatch; only the two drivers differ.
macro_rules! int8_leaf {
    ($name:ident, $feat:literal, $few:path, $many:path) => {
        /// The int8-activation q8_0 leaf: the integer dot tiles for few rows, the packed driver
        /// from [`PACK_MIN_M_Q8`]($crate::matmul::PACK_MIN_M_Q8) rows.
        ///
        /// # Safety
        /// [`MatmulFn`]($crate::matmul::MatmulFn) contract; a CPU with the features of `$feat`.
        #[target_feature(enable = $feat)]
        pub(super) unsafe fn $name(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
            unsafe {
                if m >= $crate::matmul::PACK_MIN_M_Q8 {
                    $many(x, m, k, w, n, y, ldy)
                } else {
                    $few(x, m, k, w, n, y, ldy)
                }
            }
        }
    };
}
pub(crate) use int8_leaf;

/// Generates the integer-dot q8_0 tile and driver inside an ISA module from `zero`, `fma`,
/// `hsum`, `mul`, `loadd` (f16 scale broadcast) of `simd_matmul!` plus `quantize_block` (bit for
/// bit [`quantize_x_block`]), `prefetch`, `W8` / `loadw8` (one
/// 32-byte block of int8 weights, prepared once for all x rows), `idot` (int32 lanes whose sum is
/// the exact dot of a weight block with 32 int8 activations), `cvt` (int32 → f32 lanes) and
/// `splat`; `NI`/`NI1` W rows per tile (m > 1 / m = 1). The ISA module's int8 leaf uses it for
/// m < [`PACK_MIN_M_Q8`] (decode and the few-row forwards) and the packed integer driver above.
///
/// Per (x row i, W row j, block b): `acc[i][j] += cvt(idot) · (d_w[j,b] · d_x[i,b])` in f32
/// lanes; one horizontal sum per (i, j) at the end.
macro_rules! simd_q8_int {
    ($feat:literal) => {
        /// y[i, j] (+)= sum over `nb` blocks of x row i (quantized: `xq.qs/d[i*QXB + b]`) with
        /// W row j (`w` at the chunk's first block of W row 0, rows `ldw` bytes apart).
        #[target_feature(enable = $feat)]
        unsafe fn tile_i8<const R: usize, const C: usize>(
            xq: &$crate::matmul::XQuant,
            nb: usize,
            w: *const u8,
            ldw: usize,
            pf: usize,
            y: *mut f32,
            ys: usize,
            ldy: usize,
            accumulate: bool,
        ) {
            use $crate::matmul::{QB, QXB};
            let mut acc = [[zero(); C]; R];
            for b in 0..nb {
                let mut wv = [loadw8(w.add(b * QB + 2)); C];
                let mut dw = [zero(); C];
                // Software prefetch `pf` bytes ahead in each of the C row streams (the next
                // tile of adjacent rows, or further along a long stream): without it the m = 1
                // product reached ~0.4 of triad. Prefetches past the end of W are harmless.
                for j in 0..C {
                    prefetch(w.add(j * ldw + b * QB + pf));
                }
                for j in 0..C {
                    wv[j] = loadw8(w.add(j * ldw + b * QB + 2));
                    dw[j] = loadd(w.add(j * ldw + b * QB));
                }
                for i in 0..R {
                    let xp = xq.qs[i * QXB + b].as_ptr();
                    let dx = splat(xq.d[i * QXB + b]);
                    for j in 0..C {
                        acc[i][j] = fma(cvt(idot(wv[j], xp)), mul(dw[j], dx), acc[i][j]);
                    }
                }
            }
            for i in 0..R {
                for j in 0..C {
                    let s = hsum(acc[i][j]);
                    let yp = y.add(i * ldy + j * ys);
                    if accumulate {
                        *yp += s;
                    } else {
                        *yp = s;
                    }
                }
            }
        }

        /// R x rows against the n W rows: tiles of C adjacent rows, then single rows.
        #[target_feature(enable = $feat)]
        unsafe fn row_strip_i8<const R: usize, const C: usize>(
            xq: &$crate::matmul::XQuant,
            nb: usize,
            w: *const u8,
            ldw: usize,
            n: usize,
            y: *mut f32,
            ldy: usize,
            accumulate: bool,
        ) {
            let mut j = 0;
            while j + C <= n {
                tile_i8::<R, C>(xq, nb, w.add(j * ldw), ldw, C * ldw, y.add(j), 1, ldy, accumulate);
                j += C;
            }
            while j < n {
                tile_i8::<R, 1>(xq, nb, w.add(j * ldw), ldw, ldw, y.add(j), 1, ldy, accumulate);
                j += 1;
            }
        }

        /// m = 1 against the n W rows as C long streams: tile rows `r + t · (n / C)` (t < C)
        /// for r < n / C, so each stream walks consecutive rows — a few long sequential streams
        /// the hardware prefetcher follows, where tiles of adjacent short rows (2 KiB at
        /// k = 2048) end every stream after one row (~0.75 of triad) — then the remaining rows.
        #[target_feature(enable = $feat)]
        unsafe fn streams_i8<const C: usize>(xq: &$crate::matmul::XQuant, nb: usize, w: *const u8, ldw: usize, n: usize, y: *mut f32, accumulate: bool) {
            let step = n / C;
            for r in 0..step {
                tile_i8::<1, C>(xq, nb, w.add(r * ldw), step * ldw, $crate::matmul::STREAM_PREFETCH, y.add(r), step, 0, accumulate);
            }
            for j in C * step..n {
                tile_i8::<1, 1>(xq, nb, w.add(j * ldw), ldw, $crate::matmul::STREAM_PREFETCH, y.add(j), 1, 0, accumulate);
            }
        }

        /// Integer-dot q8_0 driver with the [`MatmulFn`] contract, for any m. x rows are
        /// quantized `QXR` at a time, k in chunks of `QXB` blocks, into a stack buffer; W is
        /// streamed once per row group.
        #[target_feature(enable = $feat)]
        pub(crate) unsafe fn driver_i8(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
            use $crate::matmul::{QB, QK, QXB, QXR};
            if k == 0 {
                return $crate::matmul::zero_y(m, n, y, ldy);
            }
            let ldw = $crate::WType::Q8_0.row_bytes(k);
            let nbk = k.div_ceil(QK);
            let mut xq = $crate::matmul::XQuant { qs: [[0i8; 32]; QXR * QXB], d: [0.0f32; QXR * QXB] };
            let mut i0 = 0;
            while i0 < m {
                let r = QXR.min(m - i0);
                // Blocks per row and k chunk: the whole buffer for one row (whole rows up to
                // 16384 weights, so the m = 1 streams never jump between chunks), QXB for more.
                let cap = if r == 1 { QXR * QXB } else { QXB };
                let mut cb = 0;
                while cb < nbk {
                    let nb = cap.min(nbk - cb);
                    for i in 0..r {
                        let xr = core::slice::from_raw_parts(x.add((i0 + i) * k), k);
                        for b in 0..nb {
                            let p0 = (cb + b) * QK;
                            let xs = &xr[p0..(p0 + QK).min(k)];
                            xq.d[i * cap + b] = quantize_block(xs, &mut xq.qs[i * cap + b]);
                        }
                    }
                    let wp = w.add(cb * QB);
                    let yp = y.add(i0 * ldy);
                    let acc = cb > 0;
                    match r {
                        1 => streams_i8::<NI1>(&xq, nb, wp, ldw, n, yp, acc),
                        2 => row_strip_i8::<2, NI>(&xq, nb, wp, ldw, n, yp, ldy, acc),
                        3 => row_strip_i8::<3, NI>(&xq, nb, wp, ldw, n, yp, ldy, acc),
                        _ => row_strip_i8::<4, NI>(&xq, nb, wp, ldw, n, yp, ldy, acc),
                    }
                    cb += nb;
                }
                i0 += r;
            }
        }
    };
}
pub(crate) use simd_q8_int;
