// Weight decoders, one section per storage format, named as ftact_quant::WType::name().
// Exactly one section is prepended to a shader that reads weights; every format binds the raw
// little-endian bytes of a row-major [rows, k] matrix (or a [len] vector, r = 0) as u32 words
// at binding 1 and defines
//   w_get(r, c, k)  -> f32        element (r, c), any c < k
//   w_get4(r, c, k) -> vec4<f32>  elements (r, c..c+3); needs c % 4 == 0 and k % 4 == 0
// Values are widened to f32 (exact for every format); all arithmetic on them is f32.
// f16 uses unpack2x16float on u32 words, so no `enable f16;` (SHADER_F16) is needed.

//@section F32
@group(0) @binding(1) var<storage, read> w: array<u32>;
fn w_get(r: u32, c: u32, k: u32) -> f32 {
    return bitcast<f32>(w[r * k + c]);
}
fn w_get4(r: u32, c: u32, k: u32) -> vec4<f32> {
    let i = r * k + c;
    return bitcast<vec4<f32>>(vec4<u32>(w[i], w[i + 1u], w[i + 2u], w[i + 3u]));
}

//@section F16
@group(0) @binding(1) var<storage, read> w: array<u32>;
fn w_get(r: u32, c: u32, k: u32) -> f32 {
    let i = r * k + c;
    // element 2j is the low half of word j (little-endian)
    return unpack2x16float(w[i >> 1u])[i & 1u];
}
fn w_get4(r: u32, c: u32, k: u32) -> vec4<f32> {
    let j = (r * k + c) >> 1u;
    return vec4<f32>(unpack2x16float(w[j]), unpack2x16float(w[j + 1u]));
}

//@section BF16
@group(0) @binding(1) var<storage, read> w: array<u32>;
fn bf16_lo(word: u32) -> f32 { return bitcast<f32>(word << 16u); }
fn bf16_hi(word: u32) -> f32 { return bitcast<f32>(word & 0xffff0000u); }
fn w_get(r: u32, c: u32, k: u32) -> f32 {
    let i = r * k + c;
    let word = w[i >> 1u];
    return select(bf16_lo(word), bf16_hi(word), (i & 1u) == 1u);
}
fn w_get4(r: u32, c: u32, k: u32) -> vec4<f32> {
    let j = (r * k + c) >> 1u;
    let a = w[j];
    let b = w[j + 1u];
    return vec4<f32>(bf16_lo(a), bf16_hi(a), bf16_lo(b), bf16_hi(b));
}

//@section Q8_0
// Row r holds ceil(k / 32) blocks of 34 bytes: { f16 scale, 32 x i8 }, the last one
// zero-padded (ftact_quant::Q8_0Format); value = scale * q.
// 34 is not a multiple of 4, so blocks are read through u32 words at byte offsets; the scale
// always sits at an even byte offset, so it never straddles a word.
@group(0) @binding(1) var<storage, read> w: array<u32>;
fn q8_block(r: u32, c: u32, k: u32) -> u32 {
    return (r * ((k + 31u) >> 5u) + (c >> 5u)) * 34u;
}
fn q8_scale(o: u32) -> f32 {
    return unpack2x16float(w[o >> 2u] >> ((o & 2u) * 8u)).x;
}
fn w_get(r: u32, c: u32, k: u32) -> f32 {
    let o = q8_block(r, c, k);
    let q = o + 2u + (c & 31u);
    let byte = (w[q >> 2u] >> ((q & 3u) * 8u)) & 0xffu;
    return q8_scale(o) * f32(bitcast<i32>(byte << 24u) >> 24u);
}
fn w_get4(r: u32, c: u32, k: u32) -> vec4<f32> {
    let o = q8_block(r, c, k);
    let q = o + 2u + (c & 31u);
    let sh = (q & 3u) * 8u;
    let w0 = w[q >> 2u];
    let w1 = w[(q >> 2u) + 1u];
    let p = select((w0 >> sh) | (w1 << (32u - sh)), w0, sh == 0u);
    let v = vec4<i32>(bitcast<i32>(p << 24u), bitcast<i32>(p << 16u), bitcast<i32>(p << 8u), bitcast<i32>(p)) >> vec4<u32>(24u);
    return q8_scale(o) * vec4<f32>(v);
}
