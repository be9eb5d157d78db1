//! Weight storage formats: what a weight's bytes mean, independent of any kernel.
//!
//! A weight is always viewed as raw little-endian bytes (`&[u8]`) borrowed from the memory map,
//! never as `&[f32]`/`&[u16]`/`&[BlockQ8_0]`: safetensors does not align tensor data, so a typed
//! slice could be misaligned. Kernels read these bytes with unaligned loads and widen to f32 in
//! registers. The scalar decoders here are the reference every SIMD path is tested against.
//!
//! Formats are described by one trait, [`Format`], at the granularity of a *row* (the `k` input
//! weights of one output feature): element formats (f32, f16, bf16) are `k · size` bytes per row;
//! the block format q8_0 ([`Q8_0Format`]) is `ceil(k / 32)` blocks of 34 bytes per row, the last
//! block zero-padded. The bytes in the model file are exactly what the kernels read (README.md).

use std::fmt;

/// Element type of a stored weight.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum WType {
    F32,
    F16,
    BF16,
    /// llama.cpp's Q8_0: per row, blocks of 32 weights = one f16 scale + 32 int8 (see [`BlockQ8_0`]).
    Q8_0,
}

/// Weights per q8_0 block.
pub const QK8_0: usize = 32;

/// One q8_0 block exactly as llama.cpp's `block_q8_0` (and as it lies in the file): the f16
/// scale `d` (little-endian bits) then 32 signed weights; weight i is `f16(d) · qs[i]`.
/// The struct documents the layout; code reads the bytes with unaligned loads (see module doc).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BlockQ8_0 {
    /// f16 bits of the scale
    pub d: u16,
    pub qs: [i8; QK8_0],
}

/// Bytes of one q8_0 block; the on-disk layout depends on it.
pub const BLOCK_Q8_0_BYTES: usize = 34;
const _: () = assert!(std::mem::size_of::<BlockQ8_0>() == BLOCK_Q8_0_BYTES);

impl WType {
    /// Bytes per element for the element formats; 0 for the block format q8_0, whose size is
    /// only defined per row ([`WType::row_bytes`]). Code that may see q8_0 uses `row_bytes`.
    pub const fn size(self) -> usize {
        match self {
            WType::F32 => 4,
            WType::F16 | WType::BF16 => 2,
            WType::Q8_0 => 0,
        }
    }

    /// Bytes of one row of `cols` weights (q8_0: `ceil(cols/32) · 34`).
    pub const fn row_bytes(self, cols: usize) -> usize {
        match self {
            WType::Q8_0 => cols.div_ceil(QK8_0) * BLOCK_Q8_0_BYTES,
            _ => cols * self.size(),
        }
    }

    /// Bytes of a `[rows, cols]` matrix, or None on overflow.
    pub fn mat_bytes(self, rows: usize, cols: usize) -> Option<usize> {
        match self {
            WType::Q8_0 => cols.div_ceil(QK8_0).checked_mul(BLOCK_Q8_0_BYTES)?.checked_mul(rows),
            _ => cols.checked_mul(self.size())?.checked_mul(rows),
        }
    }

    /// The safetensors dtype string (q8_0: the format name; its tensors are stored as `U8`).
    pub const fn name(self) -> &'static str {
        match self {
            WType::F32 => "F32",
            WType::F16 => "F16",
            WType::BF16 => "BF16",
            WType::Q8_0 => "Q8_0",
        }
    }

    /// The element types safetensors can name (q8_0 is `U8` plus ftact.json's `quant` section).
    pub fn from_safetensors(s: &str) -> Option<WType> {
        match s {
            "F32" => Some(WType::F32),
            "F16" => Some(WType::F16),
            "BF16" => Some(WType::BF16),
            _ => None,
        }
    }

    /// Scalar reference: element `i` of the row starting at `bytes[0]`, widened to f32.
    /// For element formats `i` may run past one row (a matrix is one long row).
    #[inline]
    pub fn get(self, bytes: &[u8], i: usize) -> f32 {
        match self {
            WType::F32 => F32Format::decode(bytes, i),
            WType::F16 => F16Format::decode(bytes, i),
            WType::BF16 => BF16Format::decode(bytes, i),
            WType::Q8_0 => Q8_0Format::decode(bytes, i),
        }
    }

    /// Scalar reference: elements `[start, start + out.len())` of the row at `bytes[0]`, widened.
    pub fn decode_into(self, bytes: &[u8], start: usize, out: &mut [f32]) {
        match self {
            WType::F32 => F32Format::decode_into(bytes, start, out),
            WType::F16 => F16Format::decode_into(bytes, start, out),
            WType::BF16 => BF16Format::decode_into(bytes, start, out),
            WType::Q8_0 => Q8_0Format::decode_into(bytes, start, out),
        }
    }

    /// Encodes one row `vals` into `out` (exactly `row_bytes(vals.len())` bytes).
    pub fn encode_row(self, vals: &[f32], out: &mut [u8]) {
        match self {
            WType::F32 => F32Format::encode_row(vals, out),
            WType::F16 => F16Format::encode_row(vals, out),
            WType::BF16 => BF16Format::encode_row(vals, out),
            WType::Q8_0 => Q8_0Format::encode_row(vals, out),
        }
    }
}

impl fmt::Display for WType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One storage format: how a row of weights is laid out in bytes and how it widens to f32.
pub trait Format {
    const WTYPE: WType;
    /// Bytes of a row of `cols` weights.
    fn row_bytes(cols: usize) -> usize;
    /// Element `i` of the row at `row[0]`.
    fn decode(row: &[u8], i: usize) -> f32;
    /// Elements `[start, start + out.len())` of the row at `row[0]`.
    fn decode_into(row: &[u8], start: usize, out: &mut [f32]) {
        for (j, o) in out.iter_mut().enumerate() {
            *o = Self::decode(row, start + j);
        }
    }
    /// Encodes `vals` as one row into `out[..row_bytes(vals.len())]`.
    fn encode_row(vals: &[f32], out: &mut [u8]);
}

pub struct F32Format;
pub struct F16Format;
pub struct BF16Format;
/// llama.cpp Q8_0, see [`BlockQ8_0`] and [`q8_0`].
pub struct Q8_0Format;

impl Format for F32Format {
    const WTYPE: WType = WType::F32;
    fn row_bytes(cols: usize) -> usize {
        4 * cols
    }
    #[inline]
    fn decode(b: &[u8], i: usize) -> f32 {
        let o = 4 * i;
        f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
    }
    fn encode_row(vals: &[f32], out: &mut [u8]) {
        for (v, o) in vals.iter().zip(out.chunks_exact_mut(4)) {
            o.copy_from_slice(&v.to_le_bytes());
        }
    }
}

impl Format for F16Format {
    const WTYPE: WType = WType::F16;
    fn row_bytes(cols: usize) -> usize {
        2 * cols
    }
    #[inline]
    fn decode(b: &[u8], i: usize) -> f32 {
        half::f16::from_bits(u16::from_le_bytes([b[2 * i], b[2 * i + 1]])).to_f32()
    }
    /// Round to nearest even (as numpy / torch `.astype(float16)`); |v| > 65504 becomes ±inf,
    /// which the converter refuses before encoding.
    fn encode_row(vals: &[f32], out: &mut [u8]) {
        for (v, o) in vals.iter().zip(out.chunks_exact_mut(2)) {
            o.copy_from_slice(&half::f16::from_f32(*v).to_bits().to_le_bytes());
        }
    }
}

impl Format for BF16Format {
    const WTYPE: WType = WType::BF16;
    fn row_bytes(cols: usize) -> usize {
        2 * cols
    }
    #[inline]
    fn decode(b: &[u8], i: usize) -> f32 {
        f32::from_bits((u16::from_le_bytes([b[2 * i], b[2 * i + 1]]) as u32) << 16)
    }
    /// Round to nearest even, as torch's `.to(torch.bfloat16)`.
    fn encode_row(vals: &[f32], out: &mut [u8]) {
        for (v, o) in vals.iter().zip(out.chunks_exact_mut(2)) {
            o.copy_from_slice(&half::bf16::from_f32(*v).to_bits().to_le_bytes());
        }
    }
}

impl Format for Q8_0Format {
    const WTYPE: WType = WType::Q8_0;
    fn row_bytes(cols: usize) -> usize {
        cols.div_ceil(QK8_0) * BLOCK_Q8_0_BYTES
    }
    #[inline]
    fn decode(row: &[u8], i: usize) -> f32 {
        let b = &row[(i / QK8_0) * BLOCK_Q8_0_BYTES..];
        q8_0::scale(b) * (b[2 + i % QK8_0] as i8) as f32
    }
    fn encode_row(vals: &[f32], out: &mut [u8]) {
        q8_0::quantize_row(vals, out)
    }
}

/// The q8_0 reference: quantization bit-exact with gguf-py's `Q8_0.quantize_blocks` (itself
/// llama.cpp's `quantize_row_q8_0_ref`), dequantization as `dequantize_blocks`.
pub mod q8_0 {
    use super::{BLOCK_Q8_0_BYTES, QK8_0};

    /// f32 value of the scale of the block at `b[0]`.
    #[inline]
    pub fn scale(b: &[u8]) -> f32 {
        half::f16::from_bits(u16::from_le_bytes([b[0], b[1]])).to_f32()
    }

    /// Quantizes one block of ≤ 32 values (missing values are zeros) into `out[..34]`.
    ///
    /// gguf-py, all in float32: `d = max|x| / 127; id = d == 0 ? 0 : 1/d; q = roundf(x · id)`
    /// with round-half-away-from-zero (`np_roundf`), then `d` stored as f16 (round to nearest
    /// even). Note q uses the f32 `d`, not the f16-rounded one — as llama.cpp does.
    pub fn quantize_block(x: &[f32], out: &mut [u8]) {
        debug_assert!(x.len() <= QK8_0 && out.len() >= BLOCK_Q8_0_BYTES);
        let amax = x.iter().fold(0.0f32, |a, v| a.max(v.abs()));
        let d = amax / 127.0;
        let id = if d == 0.0 { 0.0 } else { 1.0 / d };
        out[..2].copy_from_slice(&half::f16::from_f32(d).to_bits().to_le_bytes());
        for j in 0..QK8_0 {
            let v = x.get(j).copied().unwrap_or(0.0) * id;
            // f32::round is half away from zero, as np_roundf; |v| <= 127 (+ rounding) fits i8.
            out[2 + j] = (v.round() as i8) as u8;
        }
    }

    /// Quantizes a row of any length into `ceil(len/32)` blocks (the last one zero-padded:
    /// padding does not change max|x|, so every real weight gets the value it would get in
    /// llama.cpp if the row were padded with zero columns).
    pub fn quantize_row(x: &[f32], out: &mut [u8]) {
        for (c, o) in x.chunks(QK8_0).zip(out.chunks_exact_mut(BLOCK_Q8_0_BYTES)) {
            quantize_block(c, o);
        }
    }

    /// Dequantizes the first `out.len()` weights of the row at `row[0]`.
    pub fn dequantize_row(row: &[u8], out: &mut [f32]) {
        for (bi, o) in out.chunks_mut(QK8_0).enumerate() {
            let b = &row[bi * BLOCK_Q8_0_BYTES..];
            let d = scale(b);
            for (j, v) in o.iter_mut().enumerate() {
                *v = d * (b[2 + j] as i8) as f32;
            }
        }
    }

    /// A block whose scale is not finite, found by [`check_scales`].
    #[derive(Clone, Copy, Debug, PartialEq)]
    pub struct BadScale {
        pub row: usize,
        pub block: usize,
        pub value: f32,
    }

    /// Checks that every scale of a `[rows, cols]` q8_0 matrix is finite (a NaN/Inf scale
    /// would silently poison every output it touches). `bytes.len()` must be the matrix size.
    /// Reads one u16 per 34 bytes; the first bad block is reported.
    pub fn check_scales(bytes: &[u8], cols: usize) -> Result<(), BadScale> {
        let nb = cols.div_ceil(QK8_0).max(1);
        for (i, b) in bytes.chunks_exact(BLOCK_Q8_0_BYTES).enumerate() {
            // f16 exponent all ones = Inf or NaN
            if u16::from_le_bytes([b[0], b[1]]) & 0x7C00 == 0x7C00 {
                return Err(BadScale { row: i / nb, block: i % nb, value: scale(b) });
            }
        }
        Ok(())
    }
}

/// Encode `vals` in `w`, appending to `out` (used by synth and the tests). For q8_0 `vals`
/// is one row (zero-padded to whole blocks).
pub fn encode_all(w: WType, vals: &[f32], out: &mut Vec<u8>) {
    let start = out.len();
    out.resize(start + w.row_bytes(vals.len()), 0);
    w.encode_row(vals, &mut out[start..]);
}

/// Encode a row-major `[rows, cols]` matrix, appending to `out` (q8_0: each row padded).
pub fn encode_mat(w: WType, vals: &[f32], cols: usize, out: &mut Vec<u8>) {
    if cols == 0 {
        return;
    }
    let rb = w.row_bytes(cols);
    let start = out.len();
    out.resize(start + rb * (vals.len() / cols), 0);
    for (r, row) in vals.chunks_exact(cols).enumerate() {
        w.encode_row(row, &mut out[start + r * rb..start + (r + 1) * rb]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_each_format() {
        let vals = [0.0f32, 1.0, -2.5, 3.140625, 65504.0, -1e-3];
        for w in [WType::F32, WType::F16, WType::BF16] {
            let mut bytes = vec![0u8; 1];
            encode_all(w, &vals, &mut bytes);
            // decode from an odd offset: formats must not assume alignment
            let b = &bytes[1..];
            for (i, &v) in vals.iter().enumerate() {
                let d = w.get(b, i);
                let tol = match w {
                    WType::F32 => 0.0,
                    WType::F16 => v.abs() * 1e-3,
                    _ => v.abs() * 8e-3,
                };
                assert!((d - v).abs() <= tol, "{w}: {v} decoded as {d}");
            }
        }
    }

    #[test]
    fn bf16_is_upper_half_of_f32() {
        let v = f32::from_bits(0x4049_0000);
        let mut b = Vec::new();
        encode_all(WType::BF16, &[v], &mut b);
        assert_eq!(b, vec![0x49, 0x40]);
        assert_eq!(WType::BF16.get(&b, 0), v);
    }

    #[test]
    fn q8_0_layout_and_roundtrip() {
        assert_eq!(WType::Q8_0.row_bytes(32), 34);
        assert_eq!(WType::Q8_0.row_bytes(33), 68);
        assert_eq!(WType::Q8_0.row_bytes(3420), 107 * 34);
        assert_eq!(WType::Q8_0.mat_bytes(2, 1176), Some(2 * 37 * 34));
        // one block: max 127 → d = 1 exactly, q = the values (ties round away from zero)
        let mut v: Vec<f32> = (0..32).map(|i| i as f32 - 16.0).collect();
        v[0] = 127.0;
        v[1] = -2.5; // x·id = -2.5 → -3
        v[2] = 2.5;
        let mut b = vec![0u8; 1];
        encode_all(WType::Q8_0, &v, &mut b);
        let b = &b[1..];
        assert_eq!(b.len(), 34);
        assert_eq!(u16::from_le_bytes([b[0], b[1]]), half::f16::from_f32(1.0).to_bits());
        assert_eq!(b[2] as i8, 127);
        assert_eq!(b[3] as i8, -3);
        assert_eq!(b[4] as i8, 3);
        for (i, &x) in v.iter().enumerate().take(32).skip(3) {
            assert_eq!(WType::Q8_0.get(b, i), x);
        }
        // an all-zero block: d = 0, q = 0
        let mut z = Vec::new();
        encode_all(WType::Q8_0, &[0.0; 5], &mut z);
        assert_eq!(z, vec![0u8; 34]);
        // padded row: 40 values → 2 blocks; decoded values within d/2 of the input
        let r: Vec<f32> = (0..40).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.013).collect();
        let mut q = Vec::new();
        encode_all(WType::Q8_0, &r, &mut q);
        assert_eq!(q.len(), 68);
        let mut back = vec![0f32; 40];
        q8_0::dequantize_row(&q, &mut back);
        let mut back2 = vec![0f32; 40];
        WType::Q8_0.decode_into(&q, 0, &mut back2);
        assert_eq!(back, back2);
        for (b0, blk) in r.chunks(32).enumerate() {
            let amax = blk.iter().fold(0f32, |a, x| a.max(x.abs()));
            for (j, x) in blk.iter().enumerate() {
                assert!((back[b0 * 32 + j] - x).abs() <= amax / 127.0 * 0.5 + 1e-3 * amax, "{j}");
            }
        }
        // padding bytes of the last block are zero weights
        assert!(q[34 + 2 + 8..].iter().all(|&x| x == 0));
    }

    #[test]
    fn q8_0_bad_scales_are_found() {
        let mut q = Vec::new();
        encode_mat(WType::Q8_0, &[0.5f32; 3 * 40], 40, &mut q);
        assert_eq!(q8_0::check_scales(&q, 40), Ok(()));
        // row 1, block 1 gets a NaN scale
        let o = (2 + 1) * 34;
        q[o..o + 2].copy_from_slice(&0x7E00u16.to_le_bytes());
        let e = q8_0::check_scales(&q, 40).unwrap_err();
        assert_eq!((e.row, e.block), (1, 1));
        assert!(e.value.is_nan());
        q[o..o + 2].copy_from_slice(&0x7C00u16.to_le_bytes());
        assert!(q8_0::check_scales(&q, 40).unwrap_err().value.is_infinite());
    }
}
