//! Weight storage formats: what a weight's bytes mean, independent of any kernel.
//!
//! A weight is always viewed as raw little-endian bytes (`&[u8]`) borrowed from the memory map,
//! never as `&[f32]`/`&[u16]`: safetensors does not align tensor data, so a typed slice could be
//! misaligned. Kernels read these bytes with unaligned loads and widen to f32 in registers.
//! The scalar decoders here are the reference every SIMD path is tested against.
//! Quantized block formats (q8_0) join this crate in a later issue behind the same [`Format`] trait.

use std::fmt;

/// Element type of a stored weight.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum WType {
    F32,
    F16,
    BF16,
}

impl WType {
    /// Bytes per element.
    pub const fn size(self) -> usize {
        match self {
            WType::F32 => 4,
            WType::F16 | WType::BF16 => 2,
        }
    }

    /// The safetensors dtype string.
    pub const fn name(self) -> &'static str {
        match self {
            WType::F32 => "F32",
            WType::F16 => "F16",
            WType::BF16 => "BF16",
        }
    }

    pub fn from_safetensors(s: &str) -> Option<WType> {
        match s {
            "F32" => Some(WType::F32),
            "F16" => Some(WType::F16),
            "BF16" => Some(WType::BF16),
            _ => None,
        }
    }

    /// Scalar reference: element `i` of `bytes` widened to f32.
    #[inline]
    pub fn get(self, bytes: &[u8], i: usize) -> f32 {
        match self {
            WType::F32 => F32Format::decode(bytes, i),
            WType::F16 => F16Format::decode(bytes, i),
            WType::BF16 => BF16Format::decode(bytes, i),
        }
    }

    /// Scalar reference: elements `[start, start + out.len())` widened into `out`.
    pub fn decode_into(self, bytes: &[u8], start: usize, out: &mut [f32]) {
        match self {
            WType::F32 => F32Format::decode_into(bytes, start, out),
            WType::F16 => F16Format::decode_into(bytes, start, out),
            WType::BF16 => BF16Format::decode_into(bytes, start, out),
        }
    }
}

impl fmt::Display for WType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One storage format: how elements are laid out in bytes and how they widen to f32.
pub trait Format {
    const WTYPE: WType;
    /// Bytes per element.
    const SIZE: usize;
    fn decode(bytes: &[u8], i: usize) -> f32;
    fn encode(v: f32, out: &mut [u8]);
    fn decode_into(bytes: &[u8], start: usize, out: &mut [f32]) {
        for (j, o) in out.iter_mut().enumerate() {
            *o = Self::decode(bytes, start + j);
        }
    }
}

pub struct F32Format;
pub struct F16Format;
pub struct BF16Format;

impl Format for F32Format {
    const WTYPE: WType = WType::F32;
    const SIZE: usize = 4;
    #[inline]
    fn decode(b: &[u8], i: usize) -> f32 {
        let o = 4 * i;
        f32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
    }
    fn encode(v: f32, out: &mut [u8]) {
        out[..4].copy_from_slice(&v.to_le_bytes());
    }
}

impl Format for F16Format {
    const WTYPE: WType = WType::F16;
    const SIZE: usize = 2;
    #[inline]
    fn decode(b: &[u8], i: usize) -> f32 {
        half::f16::from_bits(u16::from_le_bytes([b[2 * i], b[2 * i + 1]])).to_f32()
    }
    fn encode(v: f32, out: &mut [u8]) {
        out[..2].copy_from_slice(&half::f16::from_f32(v).to_bits().to_le_bytes());
    }
}

impl Format for BF16Format {
    const WTYPE: WType = WType::BF16;
    const SIZE: usize = 2;
    #[inline]
    fn decode(b: &[u8], i: usize) -> f32 {
        f32::from_bits((u16::from_le_bytes([b[2 * i], b[2 * i + 1]]) as u32) << 16)
    }
    /// Round to nearest even, as torch's `.to(torch.bfloat16)`.
    fn encode(v: f32, out: &mut [u8]) {
        out[..2].copy_from_slice(&half::bf16::from_f32(v).to_bits().to_le_bytes());
    }
}

/// Encode `vals` in `w`, appending to `out` (used by synth and the tests).
pub fn encode_all(w: WType, vals: &[f32], out: &mut Vec<u8>) {
    let start = out.len();
    out.resize(start + vals.len() * w.size(), 0);
    let dst = &mut out[start..];
    for (i, &v) in vals.iter().enumerate() {
        match w {
            WType::F32 => F32Format::encode(v, &mut dst[4 * i..]),
            WType::F16 => F16Format::encode(v, &mut dst[2 * i..]),
            WType::BF16 => BF16Format::encode(v, &mut dst[2 * i..]),
        }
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
                let tol = match w { WType::F32 => 0.0, WType::F16 => v.abs() * 1e-3, WType::BF16 => v.abs() * 8e-3 };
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
}
