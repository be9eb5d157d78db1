//! ftact's CPU kernels: a persistent thread pool, matrix multiplication against borrowed
//! (memory-mapped, unaligned, f32/f16/bf16 or q8_0-quantized) weights, and the elementwise /
//! attention ops of the Qwen2.5-VL decoder.
//!
//! Every SIMD path has a scalar twin that is the reference it is tested against. The best
//! variant for the running CPU is resolved once into [`Kernels`] (a table of function pointers);
//! no `target-cpu` flag is needed. Dimension-order conventions are in `kernels/README.md`.

// Kernel entry points take raw pointers plus every extent explicitly; bundling them in
// structs would only hide the contract.
#![allow(clippy::too_many_arguments)]

pub mod matmul;
pub mod ops;
pub mod pool;

pub use ftact_quant::WType;

pub use matmul::Activations;
use matmul::{MatmulFn, Variant};
use pool::ThreadPool;

/// Borrowed weight matrix, row-major [rows = out features n, cols = in features k];
/// `bytes.len() == rows * wtype.row_bytes(cols)` (q8_0: each row is `ceil(cols/32)` 34-byte
/// blocks, the last one zero-padded). The bytes may start at any alignment.
#[derive(Clone, Copy, Debug)]
pub struct WMat<'a> {
    pub bytes: &'a [u8],
    pub wtype: WType,
    pub rows: usize,
    pub cols: usize,
}

/// Borrowed weight vector (norm weights, biases) of `len` elements, any alignment.
#[derive(Clone, Copy, Debug)]
pub struct WVec<'a> {
    pub bytes: &'a [u8],
    pub wtype: WType,
    pub len: usize,
}

impl WVec<'_> {
    /// Element `i` widened to f32 (scalar; vectors are small next to the matrices). A q8_0
    /// vector is one row of blocks.
    #[inline]
    pub fn get(&self, i: usize) -> f32 {
        self.wtype.get(self.bytes, i)
    }
}

impl WMat<'_> {
    /// Widen row `r` into `out` (f32 [cols]); used for the embedding gather, so only the rows
    /// actually needed are ever converted.
    /// For q8_0 this dequantizes exactly the row's blocks (34 bytes per 32 weights).
    pub fn row_into(&self, r: usize, out: &mut [f32]) {
        debug_assert!(r < self.rows && out.len() >= self.cols);
        let rb = self.wtype.row_bytes(self.cols);
        self.wtype.decode_into(&self.bytes[r * rb..(r + 1) * rb], 0, &mut out[..self.cols]);
    }
}

/// Raw pointer that may cross threads. Used where several pool tasks write disjoint parts of
/// one output buffer; each use site documents why the parts are disjoint.
#[derive(Clone, Copy)]
pub(crate) struct SyncPtr<T>(pub(crate) *mut T);
// SAFETY: only ever dereferenced at disjoint offsets per task (see the use sites), and the
// pool joins all tasks before the borrowed buffer is released.
unsafe impl<T> Send for SyncPtr<T> {}
unsafe impl<T> Sync for SyncPtr<T> {}
impl<T> SyncPtr<T> {
    /// Accessor (instead of `.0`) so closures capture the whole Sync wrapper, not the raw field.
    #[inline]
    pub(crate) fn get(&self) -> *mut T {
        self.0
    }
}

/// Columns of one matmul task are a multiple of this, so every variant's register tile
/// (4 or 8 W rows; 3 on AVX2 leaves a short tail) divides most chunks.
const COL_GRANULE: usize = 8;

/// Query rows from which [`Kernels::attention`] runs the causal attention as matmuls.
pub const ATTN_MATMUL_MIN_M: usize = 8;

/// One head of both matmul attention forms: S = Q_h·Kᵀ·scale (q [m, hd], k [n, hd]), a softmax
/// per row — with `causal = Some(start)` over row r's prefix 0..=start+r, the rest zero — then
/// out[r·ldo ..][..hd] = S·V (vt = Vᵀ [hd, n]); s is scratch [m, n].
///
/// # Safety
/// `mm` must be an f32 [`MatmulFn`] listed for this CPU; `out` must be valid for m rows of hd
/// floats, `ldo` apart, that nothing else touches during the call.
#[allow(clippy::too_many_arguments)]
unsafe fn head_matmuls(
    mm: MatmulFn,
    softmax: fn(&mut [f32]),
    q: &[f32],
    m: usize,
    hd: usize,
    k: &[f32],
    n: usize,
    vt: &[f32],
    s: &mut [f32],
    scale: f32,
    causal: Option<usize>,
    out: *mut f32,
    ldo: usize,
) {
    assert!(q.len() >= m * hd && k.len() >= n * hd && vt.len() >= hd * n && s.len() >= m * n);
    // SAFETY: the extents are checked above; the leaf and `out` are the caller's (see # Safety).
    unsafe { mm(q.as_ptr(), m, hd, k.as_ptr() as *const u8, n, s.as_mut_ptr(), n) };
    for (r, row) in s[..m * n].chunks_exact_mut(n).enumerate() {
        let live = causal.map_or(n, |start| start + r + 1);
        let (live, masked) = row.split_at_mut(live);
        live.iter_mut().for_each(|x| *x *= scale);
        softmax(live);
        masked.iter_mut().for_each(|x| *x = 0.0);
    }
    // SAFETY: as above.
    unsafe { mm(s.as_ptr(), m, n, vt.as_ptr() as *const u8, hd, out, ldo) };
}

/// Table of kernel function pointers, resolved once at start-up.
#[derive(Clone, Copy, Debug)]
pub struct Kernels {
    /// Indexed by [`wtype_index`].
    mm: [Variant; 4],
    /// Which leaf the q8_0 matmuls run (the variant's `int8` or its exact `f`).
    act: Activations,
    /// The element-wise ops and norms.
    ew: ops::Elementwise,
}

#[inline]
fn wtype_index(w: WType) -> usize {
    match w {
        WType::F32 => 0,
        WType::F16 => 1,
        WType::BF16 => 2,
        WType::Q8_0 => 3,
    }
}

/// Every weight type the kernels take (tests iterate over it).
pub const ALL_WTYPES: [WType; 4] = [WType::F32, WType::F16, WType::BF16, WType::Q8_0];

impl Kernels {
    /// The best variant available on this CPU for each weight type (the last one listed by
    /// [`matmul::variants`], which orders them scalar first, widest last).
    /// q8_0 matmuls with int8 activations (the default of q8_0 models): see
    /// [`Kernels::with_activations`].
    pub fn detect() -> Kernels {
        Kernels {
            mm: ALL_WTYPES.map(|w| matmul::variants(w).pop().unwrap_or(matmul::scalar_variant(w))),
            act: Activations::Int8,
            ew: ops::Elementwise::detect(),
        }
    }

    /// The scalar reference kernels (q8_0 with int8 activations, as [`Kernels::detect`]).
    pub fn scalar() -> Kernels {
        Kernels { mm: ALL_WTYPES.map(matmul::scalar_variant), act: Activations::Int8, ew: ops::Elementwise::baseline() }
    }

    /// The same table with the q8_0 matmuls on `act` (f32 / f16 / bf16 weights always keep f32
    /// activations).
    pub fn with_activations(self, act: Activations) -> Kernels {
        Kernels { act, ..self }
    }

    /// What the q8_0 matmuls of this table run.
    pub fn activations(&self) -> Activations {
        self.act
    }

    /// E.g. "matmul f32=avx512 bf16=avx512 f16=avx512 q8_0=avx512vnni (int8 activations), ops avx2".
    pub fn describe(&self) -> String {
        let name = |w: WType| self.mm[wtype_index(w)].name;
        format!(
            "matmul f32={} bf16={} f16={} q8_0={} ({} activations), ops {}",
            name(WType::F32),
            name(WType::BF16),
            name(WType::F16),
            name(WType::Q8_0),
            self.act.name(),
            self.ew.name
        )
    }

    /// [`ops::attention_full`] (same contract, but `scratch` of
    /// [`Kernels::attention_full_scratch`] floats per thread) as two matmuls per head with this
    /// table's f32 leaf: each task (one head) copies Q_h [m, hd], K_h [n, hd] and V_hᵀ [hd, n]
    /// into contiguous scratch, S = Q_h·K_hᵀ·scale, a softmax per row, then out_h = S·V_h
    /// written in place into `out`'s columns of head h. The per-row form reached ~11 GFLOP/s per
    /// core on the vision windows (n dots of hd, then n axpys of hd, per query row).
    pub fn attention_full(
        &self,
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
        scratch: &mut [f32],
        out: &mut [f32],
    ) {
        if m == 0 || n == 0 || heads == 0 {
            return;
        }
        let width = heads * hd;
        let per = Kernels::attention_full_scratch(m, n, hd);
        // Hard checks: the tasks below write through raw pointers.
        ops::assert_full_extents(q, q_stride, m, k, v, kv_stride, n, width, out);
        assert!(scratch.len() >= pool.n_threads() * per, "attention_full: scratch must be [n_threads, Kernels::attention_full_scratch(m, n, hd)]");
        let mm = self.mm[wtype_index(WType::F32)].f;
        let scale = 1.0 / (hd as f32).sqrt();
        let sp = SyncPtr(scratch.as_mut_ptr());
        let op = SyncPtr(out.as_mut_ptr());
        let task = |h: usize, thread: usize| {
            // SAFETY: scratch region `thread` is used by one task at a time; bounds checked above.
            let sc = unsafe { std::slice::from_raw_parts_mut(sp.get().add(thread * per), per) };
            let (qh, rest) = sc.split_at_mut(m * hd);
            let (kh, rest) = rest.split_at_mut(n * hd);
            let (vt, s) = rest.split_at_mut(hd * n);
            for r in 0..m {
                qh[r * hd..(r + 1) * hd].copy_from_slice(&q[r * q_stride + h * hd..][..hd]);
            }
            for p in 0..n {
                kh[p * hd..(p + 1) * hd].copy_from_slice(&k[p * kv_stride + h * hd..][..hd]);
                for (c, &x) in v[p * kv_stride + h * hd..][..hd].iter().enumerate() {
                    vt[c * n + p] = x;
                }
            }
            // SAFETY: `mm` is this CPU's leaf; out[r, h, :] for r < m belongs to this task alone.
            unsafe { head_matmuls(mm, self.ew.softmax, qh, m, hd, kh, n, vt, s, scale, None, op.get().add(h * hd), width) };
        };
        pool.run(heads, &task);
    }

    /// [`ops::attention`] (same contract, but `scratch` of [`Kernels::attention_scratch`]
    /// floats per thread): for m ≥ [`ATTN_MATMUL_MIN_M`] query rows (prefill) as two matmuls
    /// per head with this table's f32 leaf, S = Q_h·K_gᵀ over the cache positions 0..start+m
    /// (K_g read in place: the cache is [kv_heads, cap, hd]), a softmax of each row over its
    /// causal prefix 0..=start+r (the rest of the row is zero), then out_h = S·V_g with V_gᵀ
    /// copied; fewer rows (the latent steps, the spatial forward) take the per-row form.
    pub fn attention(
        &self,
        pool: &ThreadPool,
        q: &[f32],
        m: usize,
        n_heads: usize,
        kv_heads: usize,
        hd: usize,
        k_cache: &[f32],
        v_cache: &[f32],
        cap: usize,
        start: usize,
        scratch: &mut [f32],
        out: &mut [f32],
    ) {
        if m < ATTN_MATMUL_MIN_M || n_heads == 0 {
            return ops::attention(self.ew.attention_row, pool, q, m, n_heads, kv_heads, hd, k_cache, v_cache, cap, start, scratch, out);
        }
        let width = n_heads * hd;
        let l = start + m; // keys of the last row
        let per = Kernels::attention_scratch(m, cap, hd);
        // Hard checks: the tasks below write through raw pointers.
        assert!(kv_heads > 0 && n_heads.is_multiple_of(kv_heads), "attention: n_heads {n_heads} not a multiple of kv_heads {kv_heads}");
        assert!(l <= cap, "attention: rows up to position {l} exceed cache capacity {cap}");
        assert!(q.len() >= m * width && out.len() >= m * width);
        assert!(k_cache.len() >= kv_heads * cap * hd && v_cache.len() >= kv_heads * cap * hd);
        assert!(scratch.len() >= pool.n_threads() * per, "attention: scratch must be [n_threads, Kernels::attention_scratch(m, cap, hd)]");
        let group = n_heads / kv_heads;
        let mm = self.mm[wtype_index(WType::F32)].f;
        let scale = 1.0 / (hd as f32).sqrt();
        let sp = SyncPtr(scratch.as_mut_ptr());
        let op = SyncPtr(out.as_mut_ptr());
        let task = |h: usize, thread: usize| {
            let g = h / group;
            // SAFETY: scratch region `thread` is used by one task at a time; bounds checked above.
            let sc = unsafe { std::slice::from_raw_parts_mut(sp.get().add(thread * per), per) };
            let (qh, rest) = sc.split_at_mut(m * hd);
            let (vt, s) = rest.split_at_mut(hd * l);
            for r in 0..m {
                qh[r * hd..(r + 1) * hd].copy_from_slice(&q[(r * n_heads + h) * hd..][..hd]);
            }
            let kg = &k_cache[g * cap * hd..(g * cap + l) * hd];
            for p in 0..l {
                for (c, &x) in v_cache[(g * cap + p) * hd..][..hd].iter().enumerate() {
                    vt[c * l + p] = x;
                }
            }
            // SAFETY: as in `attention_full`.
            unsafe { head_matmuls(mm, self.ew.softmax, qh, m, hd, kg, l, vt, s, scale, Some(start), op.get().add(h * hd), width) };
        };
        pool.run(n_heads, &task);
    }

    /// Scratch floats per pool thread [`Kernels::attention`] needs for m rows over a cache of
    /// `cap` positions: Q_h, V_gᵀ and S (or the per-row form's score row).
    pub const fn attention_scratch(m: usize, cap: usize, hd: usize) -> usize {
        if m >= ATTN_MATMUL_MIN_M {
            m * hd + hd * cap + m * cap
        } else {
            cap
        }
    }

    /// Scratch floats per pool thread [`Kernels::attention_full`] needs: Q_h, K_h, V_hᵀ and S.
    pub const fn attention_full_scratch(m: usize, n: usize, hd: usize) -> usize {
        m * hd + 2 * n * hd + m * n
    }

    /// The element-wise ops and norms of this table.
    pub fn elementwise(&self) -> &ops::Elementwise {
        &self.ew
    }

    /// The matmul variant this table uses for weights of type `w`.
    pub fn matmul_variant(&self, w: WType) -> Variant {
        self.mm[wtype_index(w)]
    }

    /// The leaf [`Kernels::matmul`] runs for weights of type `w`: the variant's int8 leaf for
    /// q8_0 with [`Activations::Int8`], its exact leaf otherwise.
    pub fn matmul_leaf(&self, w: WType) -> MatmulFn {
        let v = self.mm[wtype_index(w)];
        match (self.act, v.int8) {
            (Activations::Int8, Some(f)) => f,
            _ => v.f,
        }
    }

    /// y[m, n] = x[m, k] · Wᵀ with W = `w` [n, k]; y is fully overwritten.
    /// x: f32 [m, k] (k = w.cols), y: f32 [m, n] (n = w.rows).
    ///
    /// Work is split into column chunks of W (each thread streams its own slab of the weights,
    /// which is what matters for the memory-bound m = 1 decode), and additionally into row
    /// chunks of x when there are too few columns to keep every thread busy.
    /// Never panics: shapes are debug-asserted; if a buffer is too short in a release build,
    /// nothing is computed and y is filled with NaN so the error cannot go unnoticed.
    pub fn matmul(&self, pool: &ThreadPool, x: &[f32], m: usize, w: WMat, y: &mut [f32]) {
        let (n, k) = (w.rows, w.cols);
        let rb = w.wtype.row_bytes(k); // bytes per W row (q8_0: whole blocks)
        let ok = x.len() >= m * k && y.len() >= m * n && w.wtype.mat_bytes(n, k).is_some_and(|b| w.bytes.len() >= b);
        debug_assert!(ok, "matmul shapes: x {} (m={m} k={k}) y {} (n={n}) w {} bytes", x.len(), y.len(), w.bytes.len());
        if !ok {
            y.iter_mut().for_each(|v| *v = f32::NAN);
            return;
        }
        if m == 0 || n == 0 {
            return;
        }
        let f = self.matmul_leaf(w.wtype);
        let t = pool.n_threads().max(1);
        let n_chunks = t.min(n.div_ceil(COL_GRANULE)).max(1);
        // Rows are split only when columns alone cannot feed all threads, into chunks of at
        // least `pack_min_m` rows: then every chunk takes the same path (packed or dot-product
        // tiles) as the whole m, so the result does not depend on the thread count.
        let m_chunks = (t / n_chunks).min(m / matmul::pack_min_m(w.wtype)).max(1);
        // Balanced column boundaries rounded to the granule: chunk c is [col(c), col(c+1)).
        let col = |c: usize| if c == n_chunks { n } else { (n * c / n_chunks) / COL_GRANULE * COL_GRANULE };
        let row = |c: usize| m * c / m_chunks;
        let xp = SyncPtr(x.as_ptr() as *mut f32);
        let wp = SyncPtr(w.bytes.as_ptr() as *mut u8);
        let yp = SyncPtr(y.as_mut_ptr());
        let task = |task: usize, _thread: usize| {
            let (cc, rc) = (task % n_chunks, task / n_chunks);
            let (j0, j1, i0, i1) = (col(cc), col(cc + 1), row(rc), row(rc + 1));
            if j1 <= j0 || i1 <= i0 {
                return;
            }
            // SAFETY: lengths were checked above; task (cc, rc) writes only y[i0..i1, j0..j1],
            // and those rectangles are disjoint across tasks.
            unsafe { f(xp.get().add(i0 * k), i1 - i0, k, wp.get().add(j0 * rb), j1 - j0, yp.get().add(i0 * n + j0), n) }
        };
        pool.run(n_chunks * m_chunks, &task);
    }
}
