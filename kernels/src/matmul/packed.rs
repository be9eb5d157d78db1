//! The many-row matmul (m >= [`super::pack_min_m`]: prefill, the vision tower, the action
//! model): W panels widened to f32 and packed k-major on the stack, then an outer-product
//! register tile, as in GotoBLAS / BLIS (Goto & van de Geijn, "Anatomy of high-performance
//! matrix multiplication", 2008) and the `gemm` crate's f32 kernels.
//!
//! The dot-product tiles of `simd_matmul!` need no packing but load an x vector and a W vector
//! for every few FMAs and reduce every accumulator horizontally; once there are enough x rows to
//! amortize a copy, the outer product is cheaper: per k step a tile of `PMR` x rows × `PNV`
//! vectors of W columns loads `PNV` panel vectors and `PMR` broadcast scalars for
//! `PMR · PNV` FMAs, and never reduces.
//!
//! Loop nest, per k block of `PKC` (a multiple of 32, so q8_0 blocks are never split):
//! for each panel of `PNR = PNV · L` W rows, pack W[j0 .. j0 + PNR, kb .. kb + kc] as
//! `panel[p · PNR + c]` (f32, widened from the weight type exactly as the dot-product tiles do:
//! f16 / bf16 conversion, q8_0 `f16(d) · q`; columns past n are zero), then run every x row
//! tile over the panel (x rows read in place: a row tile's kc floats per row stream from L2).
//! y is stored at the first k block and accumulated at the others. Each W element is converted
//! once per k block and reused by all m rows. Panels are packed `PNB` at a time (64 W rows,
//! a 64 KiB block that stays in L2) so that each x row tile (`PMR · kc` floats, L1) is reused
//! against 64 columns before the next one is read. Nothing is allocated: the block lives on the
//! stack of the leaf call (64 KiB: the calling thread needs that much stack, a fraction of any
//! default thread stack; 128 KiB blocks measured no faster).
//!
//! Packing: groups of L rows × L k-steps go through a register transpose (`transpose`, AVX2
//! 8 × 8, NEON 4 × 4), one vector store per panel row; the rest (and every AVX-512 pack) per
//! element. Measured against the dot-product tiles in `kernels/README.md` ("Speed").
//!
//! The summation order differs from the reference only in the blocking over k (f32 throughout).

/// Generates, inside an ISA module, `packed::<WT>` (the [`super::MatmulFn`] contract for any
/// m; W of tag `WT`, `WT_Q8` for q8_0) from the module's `V`, `L`, `zero`, `loadx`, `storex`,
/// `bcast`, `add`, `fma`, `loadw::<WT>`, `loadq`, `loadd`, `mul` and constants `PMR` (x rows
/// per tile, at most 12), `PNV` (W vectors per tile) and `PKC` (k block, a multiple of 32).
macro_rules! simd_packed {
    ($feat:literal) => {
        const PNR: usize = PNV * L;
        const PNB: usize = 64 / PNR;

        /// W rows [j0, j0 + PNR) × k [kb, kb + kc) widened to f32, k-major (`p · PNR + c`).
        #[repr(C, align(64))]
        struct Panel([f32; PKC * PNR]);

        /// Packs `cols <= PNR` W rows (`w` at the first, rows `ldw` bytes apart) over
        /// k [kb, kb + kc) into `panel`; columns [cols, PNR) are zero.
        #[target_feature(enable = $feat)]
        unsafe fn pack<const WT: u8>(w: *const u8, ldw: usize, cols: usize, kb: usize, kc: usize, panel: &mut Panel) {
            #[repr(C, align(64))]
            struct Lanes([f32; L]);
            let mut t = Lanes([0.0; L]);
            let pp = panel.0.as_mut_ptr();
            // Groups of L rows × L k-steps through a register transpose (one vector store per
            // panel row instead of L scalar ones), where the ISA has one; the rest per element.
            let mut c0 = 0;
            if TRANSPOSE {
                let ltail = if WT == $crate::matmul::WT_Q8 { kc / $crate::matmul::QK * $crate::matmul::QK } else { kc / L * L };
                while c0 + L <= cols {
                    let mut p = 0;
                    // q8_0: the L rows' block scales, loaded once per block (kb + p is a block
                    // start whenever p is a multiple of 32: kb is).
                    let mut d = [zero(); L];
                    while p < ltail {
                        let mut v = [zero(); L];
                        for r in 0..L {
                            let row = w.add((c0 + r) * ldw);
                            v[r] = if WT == $crate::matmul::WT_Q8 {
                                use $crate::matmul::{QB, QK};
                                let b = row.add(((kb + p) / QK) * QB);
                                if p % QK == 0 {
                                    d[r] = loadd(b);
                                }
                                mul(loadq(b.add(2 + (kb + p) % QK)), d[r])
                            } else {
                                loadw::<WT>(row.add((kb + p) * $crate::matmul::wsize(WT)))
                            };
                        }
                        let v = transpose(v);
                        for l in 0..L {
                            storex(pp.add((p + l) * PNR + c0), v[l]);
                        }
                        p += L;
                    }
                    // the k tail of these rows, per element
                    for c in c0..c0 + L {
                        let row = w.add(c * ldw);
                        for p in ltail..kc {
                            *pp.add(p * PNR + c) =
                                if WT == $crate::matmul::WT_Q8 { $crate::matmul::q8_scalar(row, kb + p) } else { $crate::matmul::wscalar::<WT>(row, kb + p) };
                        }
                    }
                    c0 += L;
                }
            }
            for c in c0..cols {
                let row = w.add(c * ldw);
                let mut p = 0;
                if WT == $crate::matmul::WT_Q8 {
                    use $crate::matmul::{QB, QK};
                    // kb is a multiple of 32; whole blocks, then the scalar tail of the last one.
                    while p + QK <= kc {
                        let b = row.add(((kb + p) / QK) * QB);
                        let d = loadd(b);
                        for v in 0..QK / L {
                            storex(t.0.as_mut_ptr(), mul(loadq(b.add(2 + v * L)), d));
                            for l in 0..L {
                                *pp.add((p + v * L + l) * PNR + c) = t.0[l];
                            }
                        }
                        p += QK;
                    }
                    while p < kc {
                        *pp.add(p * PNR + c) = $crate::matmul::q8_scalar(row, kb + p);
                        p += 1;
                    }
                } else {
                    let ws = $crate::matmul::wsize(WT);
                    while p + L <= kc {
                        storex(t.0.as_mut_ptr(), loadw::<WT>(row.add((kb + p) * ws)));
                        for l in 0..L {
                            *pp.add((p + l) * PNR + c) = t.0[l];
                        }
                        p += L;
                    }
                    while p < kc {
                        *pp.add(p * PNR + c) = $crate::matmul::wscalar::<WT>(row, kb + p);
                        p += 1;
                    }
                }
            }
            if cols < PNR {
                for p in 0..kc {
                    for c in cols..PNR {
                        *pp.add(p * PNR + c) = 0.0;
                    }
                }
            }
        }

        /// y[i, c] (+)= sum_{p<kc} x[i*ldx + p] · panel[p, c] for i < R, c < cols.
        #[target_feature(enable = $feat)]
        unsafe fn micro<const R: usize>(x: *const f32, ldx: usize, panel: *const f32, kc: usize, y: *mut f32, ldy: usize, cols: usize, accumulate: bool) {
            let mut acc = [[zero(); PNV]; R];
            for p in 0..kc {
                let mut b = [zero(); PNV];
                for v in 0..PNV {
                    b[v] = loadx(panel.add(p * PNR + v * L));
                }
                for i in 0..R {
                    let a = bcast(x.add(i * ldx + p));
                    for v in 0..PNV {
                        acc[i][v] = fma(a, b[v], acc[i][v]);
                    }
                }
            }
            if cols == PNR {
                for i in 0..R {
                    for v in 0..PNV {
                        let yp = y.add(i * ldy + v * L);
                        storex(yp, if accumulate { add(loadx(yp), acc[i][v]) } else { acc[i][v] });
                    }
                }
            } else {
                #[repr(C, align(64))]
                struct Row([f32; PNR]);
                let mut t = Row([0.0; PNR]);
                for i in 0..R {
                    for v in 0..PNV {
                        storex(t.0.as_mut_ptr().add(v * L), acc[i][v]);
                    }
                    for c in 0..cols {
                        let yp = y.add(i * ldy + c);
                        *yp = if accumulate { *yp + t.0[c] } else { t.0[c] };
                    }
                }
            }
        }

        /// The packed driver with the [`MatmulFn`] contract, W of tag `WT`.
        #[target_feature(enable = $feat)]
        unsafe fn packed<const WT: u8>(x: *const f32, m: usize, k: usize, w: *const u8, n: usize, y: *mut f32, ldy: usize) {
            const { assert!(PMR >= 1 && PMR <= 12 && PKC % 32 == 0) };
            if k == 0 {
                return $crate::matmul::zero_y(m, n, y, ldy);
            }
            let ldw = if WT == $crate::matmul::WT_Q8 { $crate::WType::Q8_0.row_bytes(k) } else { k * $crate::matmul::wsize(WT) };
            let mut wblock = [const { Panel([0.0; PKC * PNR]) }; PNB];
            let mut kb = 0;
            while kb < k {
                let kc = PKC.min(k - kb);
                let accumulate = kb > 0;
                let mut jb = 0;
                while jb < n {
                    let mut np = 0;
                    let mut j = jb;
                    while np < PNB && j < n {
                        let cols = PNR.min(n - j);
                        pack::<WT>(w.add(j * ldw), ldw, cols, kb, kc, &mut wblock[np]);
                        np += 1;
                        j += cols;
                    }
                    let je = j;
                    let mut i = 0;
                    while i < m {
                        let r = PMR.min(m - i);
                        let xp = x.add(i * k + kb);
                        let mut j = jb;
                        let mut q = 0;
                        while j < je {
                            let cols = PNR.min(je - j);
                            let pp = wblock[q].0.as_ptr();
                            let yp = y.add(i * ldy + j);
                            match r {
                                1 => micro::<1>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                2 => micro::<2>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                3 => micro::<3>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                4 => micro::<4>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                5 => micro::<5>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                6 => micro::<6>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                7 => micro::<7>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                8 => micro::<8>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                9 => micro::<9>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                10 => micro::<10>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                11 => micro::<11>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                                _ => micro::<12>(xp, k, pp, kc, yp, ldy, cols, accumulate),
                            }
                            j += cols;
                            q += 1;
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
pub(crate) use simd_packed;
