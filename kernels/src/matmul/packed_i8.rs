//! The many-row q8_0 matmul with int8 activations (m >= [`super::PACK_MIN_M_Q8`]: prefill, the
//! vision tower, the action model under `Activations::Int8`): the outer-product scheme of
//! `packed.rs` on integers. The activation rows are quantized per 32-block once per call (the
//! ISA's `quantize_block`: [`super::quantize_x_block`], the one quantizer of every int8 leaf, or
//! a vectorized copy of it bit for bit), the weights' int8 codes are copied (not widened; L rows
//! at a time through the ISA's register transpose) into stack panels, and the register tile
//! accumulates exact int32 block dots of 4-byte groups; per 32-block the f32 result is advanced
//! as `y += (d_w · d_x) · isum` — the scalar reference's operations in its order, so the result
//! is bit for bit [`super::q8_0_int8_reference`]'s (no FMA contraction, y starting from +0).
//!
//! Panel layout, per k chunk of `IKC` weights (8 blocks) and `PNRI = INV · L` W rows: group g
//! (weights 4g .. 4g + 4 of the chunk) of W row c at byte `(g · PNRI + c) · 4`, so one vector
//! load holds one group of L consecutive W rows, and one 4-byte broadcast of x row i's group g
//! pairs with it lane by lane (`idot4`: AVX2 `vpsignb` + `vpmaddubsw` + `vpmaddwd`, NEON `sdot`).
//! The block scales d_w sit beside it as f32 [8, PNRI].
//!
//! Loop nest: rows in super-blocks of `IRS`; per super-block and k chunk the x rows are
//! quantized into a stack buffer (`IRS · IKC` bytes), then per 64 W rows the panels are packed
//! and every x row tile runs over them, accumulating in y itself (a small stack tile only for
//! the last, narrower panel of a row). Stack: 36 KiB of x codes and scales, 34 KiB of panels
//! (AVX2, with |w|).

/// Generates, inside an ISA module, `packed_i8` (the [`super::MatmulFn`] contract for q8_0
/// weights with int8 activations, any m) from the module's f32 `V`, `L`, `zero`, `loadx`,
/// `storex`, `mul`, `add`, `splat`, `transpose` / `TRANSPOSE` (L × L, used when L divides 8),
/// `quantize_block` (bit for bit [`super::quantize_x_block`]) and its integer primitives: `VI` (L int32 lanes), `izero`,
/// `iload` (L·4 bytes), `istore`, `ibcast4` (4 bytes to every lane), `iabs` (lane bytes'
/// magnitudes, where `NEEDS_ABS`), `idot4(acc, xb, w, wa)` (acc += the dot of each lane's 4
/// bytes of w with xb's, wa = |w|), `icvt` (int32 → f32), and constants `IMR` (x rows per tile),
/// `INV` (W vectors per tile), `NEEDS_ABS` (the panel holds |w| too).
macro_rules! simd_packed_i8 {
    ($feat:literal) => {
        const PNRI: usize = INV * L;
        const PNBI: usize = 64 / PNRI;
        /// Weights per k chunk.
        const IKC: usize = 256;
        /// q8_0 blocks per k chunk.
        const NBC: usize = IKC / 32;
        /// x rows quantized together.
        const IRS: usize = 128;

        /// W rows [j0, j0 + PNRI) × one k chunk: int8 codes in 4-byte groups (see the module
        /// header), their magnitudes (`NEEDS_ABS`), the block scales.
        #[repr(C, align(64))]
        struct PanelI8 {
            q: [i8; IKC * PNRI],  // i8 [IKC/4, PNRI, 4]
            qa: [i8; IKC * PNRI], // i8 [IKC/4, PNRI, 4] |q| (unused without NEEDS_ABS)
            d: [f32; NBC * PNRI], // f32 [NBC, PNRI] d_w of each block
        }

        /// The quantized x rows of one super-block and k chunk.
        #[repr(C, align(64))]
        struct XChunk {
            q: [i8; IRS * IKC],  // i8 [IRS, IKC]
            d: [f32; IRS * NBC], // f32 [IRS, NBC] d_x (NaN: a non-finite block)
        }

        /// Packs `cols <= PNRI` W rows (`w` at the chunk's first block of the first row, rows
        /// `ldw` bytes apart) over `nb <= 8` blocks; rows [cols, PNRI) and blocks past nb are 0.
        #[target_feature(enable = $feat)]
        unsafe fn pack_i8(w: *const u8, ldw: usize, cols: usize, nb: usize, p: &mut PanelI8) {
            use $crate::matmul::QB;
            let q = p.q.as_mut_ptr() as *mut u32;
            let scale = |blk: *const u8| half::f16::from_bits(u16::from_le(std::ptr::read_unaligned(blk as *const u16))).to_f32();
            // Groups of L rows through the ISA's L × L register transpose of 32-bit lanes (pure
            // data movement, so any bit pattern passes unchanged): one block's 8 groups of 4
            // codes are 8 / L vectors per row, and each transposed vector is L consecutive rows
            // of one group, one store. The remaining rows and blocks go one group at a time.
            let mut full = 0;
            if TRANSPOSE && 8 % L == 0 {
                while full + L <= cols {
                    for b in 0..nb {
                        for h in 0..8 / L {
                            let mut v = [zero(); L];
                            for (r, vr) in v.iter_mut().enumerate() {
                                *vr = loadx(w.add((full + r) * ldw + b * QB + 2 + 4 * L * h) as *const f32);
                            }
                            for (l, t) in transpose(v).into_iter().enumerate() {
                                storex(q.add((b * 8 + h * L + l) * PNRI + full) as *mut f32, t);
                            }
                        }
                        for r in 0..L {
                            p.d[b * PNRI + full + r] = scale(w.add((full + r) * ldw + b * QB));
                        }
                    }
                    full += L;
                }
            }
            for c in 0..PNRI {
                for b in 0..NBC {
                    if c < full && b < nb {
                        continue;
                    }
                    // (no pointer is formed past the last row: it might lie outside W)
                    let blk = if c < cols && b < nb { Some(w.add(c * ldw + b * QB)) } else { None };
                    p.d[b * PNRI + c] = blk.map_or(0.0, scale);
                    for t in 0..8 {
                        *q.add((b * 8 + t) * PNRI + c) = blk.map_or(0, |blk| std::ptr::read_unaligned(blk.add(2 + 4 * t) as *const u32));
                    }
                }
            }
            if NEEDS_ABS {
                let mut o = 0;
                while o < IKC * PNRI {
                    istore(p.qa.as_mut_ptr().add(o), iabs(iload(p.q.as_ptr().add(o))));
                    o += 4 * L;
                }
            }
        }

        /// Tile: y[i, c] for i < R, c < cols over `nb` blocks of the panel, x rows of `xc`
        /// from `xr`; `first`: y starts from 0 (the first k chunk), else from its value.
        #[target_feature(enable = $feat)]
        unsafe fn micro_i8<const R: usize>(xc: &XChunk, xr: usize, p: &PanelI8, nb: usize, y: *mut f32, ldy: usize, cols: usize, first: bool) {
            // The y tile: y itself when the tile has all PNRI columns (rows ldy apart), else a
            // stack copy (rows PNRI apart) written back at the end. The first k chunk starts
            // from +0 as the reference does (+0 + -0 is +0, so the zeros must be there).
            #[repr(C, align(64))]
            struct YT([f32; 12 * PNRI]);
            let mut yt = core::mem::MaybeUninit::<YT>::uninit();
            let direct = cols == PNRI;
            let (yp, ld) = if direct { (y, ldy) } else { (yt.as_mut_ptr() as *mut f32, PNRI) };
            if first || !direct {
                for i in 0..R {
                    for v in 0..INV {
                        storex(yp.add(i * ld + v * L), zero());
                    }
                }
            }
            if !first && !direct {
                for i in 0..R {
                    for c in 0..cols {
                        *yp.add(i * PNRI + c) = *y.add(i * ldy + c);
                    }
                }
            }
            // An opaque trip count keeps LLVM from unrolling the 8 groups and interleaving
            // them, which hoisted 16 panel vectors per block and spilled them to the stack.
            let groups = core::hint::black_box(8usize);
            for b in 0..nb {
                let mut acc = [[izero(); INV]; R];
                for t in 0..groups {
                    let g = b * 8 + t;
                    let mut wv = [izero(); INV];
                    let mut wa = [izero(); INV];
                    for v in 0..INV {
                        wv[v] = iload(p.q.as_ptr().add((g * PNRI + v * L) * 4));
                        if NEEDS_ABS {
                            wa[v] = iload(p.qa.as_ptr().add((g * PNRI + v * L) * 4));
                        }
                    }
                    for i in 0..R {
                        let xb = ibcast4(xc.q.as_ptr().add((xr + i) * IKC + 4 * g));
                        for v in 0..INV {
                            acc[i][v] = idot4(acc[i][v], xb, wv[v], wa[v]);
                        }
                    }
                }
                // y += (d_w · d_x) · isum, the reference's three roundings in its order
                for i in 0..R {
                    let dx = splat(xc.d[(xr + i) * NBC + b]);
                    for v in 0..INV {
                        let s = mul(loadx(p.d.as_ptr().add(b * PNRI + v * L)), dx);
                        let o = yp.add(i * ld + v * L);
                        storex(o, add(loadx(o), mul(s, icvt(acc[i][v]))));
                    }
                }
            }
            if !direct {
                for i in 0..R {
                    for c in 0..cols {
                        *y.add(i * ldy + c) = *yp.add(i * PNRI + c);
                    }
                }
            }
        }

        /// The packed int8-activation q8_0 driver with the [`MatmulFn`] contract.
        #[target_feature(enable = $feat)]
        unsafe fn packed_i8(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
            use $crate::matmul::{QB, QK};
            const { assert!(IMR >= 1 && IMR <= 12 && PNBI >= 1) };
            if k == 0 {
                return $crate::matmul::zero_y(m, n, y, ldy);
            }
            let ldw = $crate::WType::Q8_0.row_bytes(k);
            let nbk = k.div_ceil(QK);
            let mut xc = XChunk { q: [0; IRS * IKC], d: [0.0; IRS * NBC] };
            let mut panels = [const { PanelI8 { q: [0; IKC * PNRI], qa: [0; IKC * PNRI], d: [0.0; NBC * PNRI] } }; PNBI];
            let mut r0 = 0;
            while r0 < m {
                let rs = IRS.min(m - r0);
                let mut cb = 0;
                while cb < nbk {
                    let nb = NBC.min(nbk - cb);
                    for i in 0..rs {
                        let xr = core::slice::from_raw_parts(x.add((r0 + i) * k), k);
                        for b in 0..nb {
                            let p0 = (cb + b) * QK;
                            let qs = &mut *(xc.q.as_mut_ptr().add(i * IKC + b * QK) as *mut [i8; 32]);
                            xc.d[i * NBC + b] = quantize_block(&xr[p0..(p0 + QK).min(k)], qs);
                        }
                    }
                    let first = cb == 0;
                    let mut jb = 0;
                    while jb < n {
                        let mut np = 0;
                        let mut j = jb;
                        while np < PNBI && j < n {
                            let cols = PNRI.min(n - j);
                            pack_i8(w.add(j * ldw + cb * QB), ldw, cols, nb, &mut panels[np]);
                            np += 1;
                            j += cols;
                        }
                        let je = j;
                        let mut i = 0;
                        while i < rs {
                            let r = IMR.min(rs - i);
                            let mut j = jb;
                            let mut q = 0;
                            while j < je {
                                let cols = PNRI.min(je - j);
                                let pp = &panels[q];
                                let yp = y.add((r0 + i) * ldy + j);
                                match r {
                                    1 => micro_i8::<1>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    2 => micro_i8::<2>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    3 => micro_i8::<3>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    4 => micro_i8::<4>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    5 => micro_i8::<5>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    6 => micro_i8::<6>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    7 => micro_i8::<7>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    8 => micro_i8::<8>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    9 => micro_i8::<9>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    10 => micro_i8::<10>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    11 => micro_i8::<11>(&xc, i, pp, nb, yp, ldy, cols, first),
                                    _ => micro_i8::<12>(&xc, i, pp, nb, yp, ldy, cols, first),
                                }
                                j += cols;
                                q += 1;
                            }
                            i += r;
                        }
                        jb = je;
                    }
                    cb += nb;
                }
                r0 += rs;
            }
        }
    };
}
pub(crate) use simd_packed_i8;
