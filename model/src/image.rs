//! Camera-frame preprocessing (DESIGN §1.1): raw frames (RGB8, BGR8, RGBA8, BGRA8, any stride) →
//! RGB8 at the model resolution → `pixel_values` f32 [patches, 3·T·p·p].
//!
//! References:
//! - Resize: Pillow's `Image.resize((w, h), Image.BICUBIC)` on a uint8 RGB image, reproduced bit for
//!   bit (`libImaging/Resample.c`: `precompute_coeffs` with the a = −0.5 cubic of support 2 widened
//!   by the downscale factor, `normalize_coeffs_8bpc` to 22-bit fixed point, two separable passes
//!   through a uint8 intermediate; a dimension that does not change is not resampled, a frame
//!   already at the model size is used as is).
//!   Pass order: Pillow ≤ 12 always runs the horizontal pass first (over only the rows the
//!   vertical pass reads). Pillow 13.0 runs the vertical pass first (over all columns) when
//!   `in_h > out_h && in_h − out_h > 2·(in_w − out_w)`; this rule was read from the 13.0.0 wheel's
//!   `ImagingResampleInner` and checked on 398 random size pairs. The two orders round the
//!   intermediate differently (a few units on some pixels), so we follow 13.0 ([`PILLOW_13_ORDER`]).
//! - Normalize/patchify: transformers' `Qwen2VLImageProcessorPil`: `f32(v as f64 / 255)` (numpy
//!   rescales the u8 array in float64 and casts to f32; a 256-entry table), then `(x − mean) / std`
//!   in f32 with the CLIP mean/std cast to f32, the frame repeated to `temporal_patch_size`, and the
//!   patches flattened in the merge-block order of
//!   `reshape(gt, T, C, gh/m, m, p, gw/m, m, p).transpose(0, 3, 6, 4, 7, 2, 1, 5, 8)`.
//!
//! Memory: a [`Preprocessor`] sizes all its scratch at [`Preprocessor::new`] from the largest frame
//! it accepts and the model resolution; per-frame work allocates nothing. Resampling coefficients
//! are cached by input size, so a stream of same-size frames recomputes none.

use crate::error::{ModelError, Result};

/// Frames smaller than this on either side are refused (the processor's 28-pixel minimum).
pub const MIN_SIDE: usize = 28;
/// Frames with max(w, h) / min(w, h) above this are refused (as the HF processor does).
pub const MAX_ASPECT: usize = 200;

/// CLIP image mean and std (`OPENAI_CLIP_MEAN` / `OPENAI_CLIP_STD`), written as HF writes them and
/// rounded to f32 as numpy does (`np.array(mean, dtype=image.dtype)`).
#[allow(clippy::excessive_precision)]
pub const CLIP_MEAN: [f32; 3] = [0.48145466, 0.4578275, 0.40821073];
#[allow(clippy::excessive_precision)]
pub const CLIP_STD: [f32; 3] = [0.26862954, 0.26130258, 0.27577711];

/// Pass order of Pillow 13.0 (see the header); `false` gives Pillow ≤ 12's horizontal-first.
pub const PILLOW_13_ORDER: bool = true;

/// Pillow's fixed-point precision for 8-bit resampling: 32 − 8 − 2.
const PRECISION_BITS: u32 = 22;
/// Pillow's bicubic support (before widening by the downscale factor).
const BICUBIC_SUPPORT: f64 = 2.0;

/// Pixel layout of a frame; the values are the C ABI's `FTACT_PIXEL_*`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Rgba8,
    Bgra8,
}

impl PixelFormat {
    /// `FTACT_PIXEL_RGB8` = 0, `BGR8` = 1, `RGBA8` = 2, `BGRA8` = 3; anything else is `None`.
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(PixelFormat::Rgb8),
            1 => Some(PixelFormat::Bgr8),
            2 => Some(PixelFormat::Rgba8),
            3 => Some(PixelFormat::Bgra8),
            _ => None,
        }
    }

    /// Bytes per pixel.
    pub fn channels(self) -> usize {
        match self {
            PixelFormat::Rgb8 | PixelFormat::Bgr8 => 3,
            PixelFormat::Rgba8 | PixelFormat::Bgra8 => 4,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            PixelFormat::Rgb8 => "RGB8",
            PixelFormat::Bgr8 => "BGR8",
            PixelFormat::Rgba8 => "RGBA8",
            PixelFormat::Bgra8 => "BGRA8",
        }
    }
}

/// One camera frame as the caller hands it over (borrowed, never copied whole).
#[derive(Clone, Copy, Debug)]
pub struct Frame<'a> {
    /// u8, `height` rows of `stride` bytes (the last row may be just `width * channels` long).
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    /// Bytes per row; 0 = tightly packed (`width * channels`).
    pub stride: usize,
    pub format: PixelFormat,
}

/// Resampling coefficients of one axis for one input size, Pillow's `precompute_coeffs` +
/// `normalize_coeffs_8bpc`. Buffers are sized at `new()` for the widest kernel.
struct Axis {
    /// Output size along this axis (fixed: the model resolution).
    out: usize,
    /// Input size the coefficients below are for; 0 = none computed yet.
    cached_in: usize,
    /// Kernel slots per output sample for `cached_in` (Pillow's `ksize`).
    ksize: usize,
    /// Largest `ksize` the buffers hold (that of the largest accepted input).
    ksize_cap: usize,
    /// (first input index, number of taps) per output sample: [out].
    bounds: Vec<(usize, usize)>,
    /// i32 fixed-point weights (×2²²), [out, ksize] with row stride `ksize` (capacity out × ksize_cap).
    kk: Vec<i32>,
    /// f64 weights of one output sample before normalization: [ksize_cap].
    w: Vec<f64>,
}

/// Pillow's `bicubic_filter` (a = −0.5), same operation order.
#[inline]
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = if x < 0.0 { -x } else { x };
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// (scale, filterscale, support, ksize) of Pillow's `precompute_coeffs` for `inp` → `out`.
fn kernel_geometry(inp: usize, out: usize) -> (f64, f64, f64, usize) {
    // Pillow: (double)(in1 - in0) / outSize with the float box (0, in): exact for these sizes.
    let scale = inp as f32 as f64 / out as f64;
    let filterscale = if scale < 1.0 { 1.0 } else { scale };
    let support = BICUBIC_SUPPORT * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    (scale, filterscale, support, ksize)
}

impl Axis {
    fn new(max_in: usize, out: usize) -> Axis {
        let (_, _, _, ksize_cap) = kernel_geometry(max_in.max(1), out.max(1));
        Axis { out, cached_in: 0, ksize: 0, ksize_cap, bounds: vec![(0, 0); out], kk: vec![0; out * ksize_cap], w: vec![0.0; ksize_cap] }
    }

    fn bytes(&self) -> usize {
        self.bounds.capacity() * std::mem::size_of::<(usize, usize)>()
            + self.kk.capacity() * std::mem::size_of::<i32>()
            + self.w.capacity() * std::mem::size_of::<f64>()
    }

    /// Computes the coefficients for input size `inp` unless they are cached.
    fn prepare(&mut self, inp: usize) -> Result<()> {
        if self.cached_in == inp {
            return Ok(());
        }
        let (scale, filterscale, support, ksize) = kernel_geometry(inp, self.out);
        if ksize > self.ksize_cap {
            return Err(ModelError::input(format!(
                "internal: a resampling kernel of {ksize} taps for {inp} -> {} exceeds the {} sized at open",
                self.out, self.ksize_cap
            )));
        }
        let ss = 1.0 / filterscale;
        let one = (1u32 << PRECISION_BITS) as f64;
        for xx in 0..self.out {
            let center = 0.0 + (xx as f64 + 0.5) * scale;
            // C's (int) truncates toward zero.
            let xmin = ((center - support + 0.5) as i64).max(0);
            let xmax = ((center + support + 0.5) as i64).min(inp as i64) - xmin;
            let n = xmax.max(0) as usize;
            let xmin = xmin as usize;
            let mut ww = 0.0f64;
            for x in 0..n {
                let w = bicubic((((x + xmin) as f64 - center) + 0.5) * ss);
                self.w[x] = w;
                ww += w;
            }
            let k = &mut self.kk[xx * ksize..(xx + 1) * ksize];
            for (x, kx) in k.iter_mut().enumerate() {
                let mut v = if x < n { self.w[x] } else { 0.0 };
                if x < n && ww != 0.0 {
                    v /= ww;
                }
                // normalize_coeffs_8bpc: round half away from zero, C's (int) truncation.
                *kx = if v < 0.0 { (-0.5 + v * one) as i32 } else { (0.5 + v * one) as i32 };
            }
            self.bounds[xx] = (xmin, n);
        }
        self.ksize = ksize;
        self.cached_in = inp;
        Ok(())
    }

    /// (first, end) input rows read by all output samples: Pillow's ybox_first / ybox_last.
    fn span(&self) -> (usize, usize) {
        let first = self.bounds.first().map_or(0, |b| b.0);
        let last = self.bounds.last().map_or(0, |b| b.0 + b.1);
        (first, last.max(first))
    }
}

/// Pillow's `clip8`: the fixed-point sum shifted back and clamped to [0, 255].
#[inline(always)]
fn clip8(ss: i32) -> u8 {
    (ss >> PRECISION_BITS).clamp(0, 255) as u8
}

const HALF: i32 = 1 << (PRECISION_BITS - 1);

/// Source pixel offsets of R, G, B within one pixel.
#[inline(always)]
const fn order<const BGR: bool>() -> [usize; 3] {
    if BGR {
        [2, 1, 0]
    } else {
        [0, 1, 2]
    }
}

/// Horizontal pass: rows `row0..row0+rows` of `src` (u8, CS bytes per pixel, `stride` bytes per
/// row) → `dst` u8 [rows, out_w, 3] RGB.
fn hpass<const CS: usize, const BGR: bool>(src: &[u8], stride: usize, row0: usize, rows: usize, ax: &Axis, dst: &mut [u8]) {
    let o = order::<BGR>();
    let out_w = ax.out;
    let ks = ax.ksize;
    for yy in 0..rows {
        let line = &src[(row0 + yy) * stride..];
        let drow = &mut dst[yy * out_w * 3..(yy + 1) * out_w * 3];
        for xx in 0..out_w {
            let (xmin, n) = ax.bounds[xx];
            let k = &ax.kk[xx * ks..xx * ks + n];
            let px = &line[xmin * CS..(xmin + n) * CS];
            let (mut s0, mut s1, mut s2) = (HALF, HALF, HALF);
            for (p, &kx) in px.chunks_exact(CS).zip(k) {
                s0 = s0.wrapping_add(p[o[0]] as i32 * kx);
                s1 = s1.wrapping_add(p[o[1]] as i32 * kx);
                s2 = s2.wrapping_add(p[o[2]] as i32 * kx);
            }
            drow[xx * 3] = clip8(s0);
            drow[xx * 3 + 1] = clip8(s1);
            drow[xx * 3 + 2] = clip8(s2);
        }
    }
}

/// Vertical pass: `src` (u8, CS bytes per pixel, `stride` bytes per row, `width` pixels used per
/// row, row indices relative to `bounds`) → `dst` u8 [out_h, width, 3] RGB. `acc` is i32 scratch
/// [width * 3] (row-wise accumulation; integer sums, so the same bits as Pillow's column order).
fn vpass<const CS: usize, const BGR: bool>(src: &[u8], stride: usize, width: usize, ax: &Axis, acc: &mut [i32], dst: &mut [u8]) {
    let o = order::<BGR>();
    let ks = ax.ksize;
    let acc = &mut acc[..width * 3];
    for yy in 0..ax.out {
        let (ymin, n) = ax.bounds[yy];
        acc.fill(HALF);
        for y in 0..n {
            let ky = ax.kk[yy * ks + y];
            let line = &src[(ymin + y) * stride..(ymin + y) * stride + width * CS];
            for (a, p) in acc.chunks_exact_mut(3).zip(line.chunks_exact(CS)) {
                a[0] = a[0].wrapping_add(p[o[0]] as i32 * ky);
                a[1] = a[1].wrapping_add(p[o[1]] as i32 * ky);
                a[2] = a[2].wrapping_add(p[o[2]] as i32 * ky);
            }
        }
        for (d, &a) in dst[yy * width * 3..(yy + 1) * width * 3].iter_mut().zip(acc.iter()) {
            *d = clip8(a);
        }
    }
}

/// Copies `rows` × `width` pixels of `src` into `dst` u8 [rows, width, 3] RGB.
fn to_rgb<const CS: usize, const BGR: bool>(src: &[u8], stride: usize, width: usize, rows: usize, dst: &mut [u8]) {
    let o = order::<BGR>();
    for y in 0..rows {
        let line = &src[y * stride..y * stride + width * CS];
        for (d, p) in dst[y * width * 3..(y + 1) * width * 3].chunks_exact_mut(3).zip(line.chunks_exact(CS)) {
            d[0] = p[o[0]];
            d[1] = p[o[1]];
            d[2] = p[o[2]];
        }
    }
}

/// Resizes/converts frames to RGB8 at the model resolution and patchifies them. All scratch is
/// sized once for frames up to `max_w` × `max_h` and the model resolution `out_h` × `out_w`.
pub struct Preprocessor {
    /// Largest accepted frame (at least the model resolution).
    max_w: usize,
    max_h: usize,
    out_h: usize,
    out_w: usize,
    patch: usize,
    merge: usize,
    temporal: usize,
    /// Horizontal coefficients: input width → out_w.
    hax: Axis,
    /// Vertical coefficients: input height → out_h.
    vax: Axis,
    /// u8 intermediate between the passes: horizontal first [rows ≤ max_h, out_w, 3] (only the rows
    /// the vertical pass reads) or vertical first [out_h, in_w ≤ max_w, 3].
    tmp: Vec<u8>,
    /// i32 [max_w * 3]: one output row's fixed-point sums in the vertical pass.
    acc: Vec<i32>,
    /// u8 [out_h, out_w, 3]: the RGB8 frame at the model resolution.
    rgb: Vec<u8>,
}

impl Preprocessor {
    /// `max_w` × `max_h`: the largest input frame accepted (raised to the model size if smaller);
    /// `out_h` × `out_w`: the model resolution (multiples of `patch * merge`); `patch`, `merge`,
    /// `temporal`: the vision config's patch_size, spatial_merge_size, temporal_patch_size.
    pub fn new(max_w: usize, max_h: usize, out_h: usize, out_w: usize, patch: usize, merge: usize, temporal: usize) -> Preprocessor {
        let max_w = max_w.max(out_w);
        let max_h = max_h.max(out_h);
        Preprocessor {
            max_w,
            max_h,
            out_h,
            out_w,
            patch,
            merge,
            temporal,
            hax: Axis::new(max_w, out_w),
            vax: Axis::new(max_h, out_h),
            tmp: vec![0; (max_h * out_w).max(out_h * max_w) * 3],
            // The vertical pass spans the input width when it runs first.
            acc: vec![0; max_w * 3],
            rgb: vec![0; out_h * out_w * 3],
        }
    }

    /// Model resolution (height, width).
    pub fn out_size(&self) -> (usize, usize) {
        (self.out_h, self.out_w)
    }

    /// Largest accepted frame (width, height).
    pub fn max_frame(&self) -> (usize, usize) {
        (self.max_w, self.max_h)
    }

    /// Number of patches per image: (out_h / patch) · (out_w / patch).
    pub fn patches(&self) -> usize {
        (self.out_h / self.patch.max(1)) * (self.out_w / self.patch.max(1))
    }

    /// Floats per patch row: 3 · temporal · patch² (1176 for Qwen2.5-VL).
    pub fn row_len(&self) -> usize {
        3 * self.temporal * self.patch * self.patch
    }

    /// The scratch bytes held.
    pub fn bytes(&self) -> usize {
        self.hax.bytes() + self.vax.bytes() + self.tmp.capacity() + self.acc.capacity() * 4 + self.rgb.capacity()
    }

    /// Checks a frame; returns its row stride in bytes.
    pub fn validate(&self, idx: usize, f: &Frame) -> Result<usize> {
        let (w, h) = (f.width, f.height);
        let cs = f.format.channels();
        let fmt = f.format.name();
        if w == 0 || h == 0 {
            return Err(ModelError::input(format!("frame {idx}: {w}x{h} is empty (width and height must be at least {MIN_SIDE} pixels)")));
        }
        if w < MIN_SIDE || h < MIN_SIDE {
            return Err(ModelError::input(format!("frame {idx}: {w}x{h} is too small (width and height must be at least {MIN_SIDE} pixels)")));
        }
        // the size bound first: after it, products of w and h cannot wrap
        if w > self.max_w || h > self.max_h {
            return Err(ModelError::input(format!(
                "frame {idx}: {w}x{h} is larger than the maximum frame size {}x{} (raise it with the \
                 max_frame_width / max_frame_height open options)",
                self.max_w, self.max_h
            )));
        }
        let (lo, hi) = (w.min(h), w.max(h));
        if hi > MAX_ASPECT * lo {
            return Err(ModelError::input(format!(
                "frame {idx}: {w}x{h} has an aspect ratio of {:.1}, over the maximum of {MAX_ASPECT}",
                hi as f64 / lo as f64
            )));
        }
        let row = w * cs;
        let stride = if f.stride == 0 { row } else { f.stride };
        if stride < row {
            return Err(ModelError::input(format!("frame {idx}: stride {stride} bytes is smaller than a row of {w} {fmt} pixels ({row} bytes)")));
        }
        let need = stride.checked_mul(h - 1).and_then(|s| s.checked_add(row));
        match need {
            Some(need) if f.data.len() >= need => Ok(stride),
            Some(need) => Err(ModelError::input(format!(
                "frame {idx}: buffer of {} bytes is too short for a {w}x{h} {fmt} frame with stride {stride} \
                 (needs {need} bytes)",
                f.data.len()
            ))),
            None => Err(ModelError::input(format!("frame {idx}: stride {stride} x {h} rows overflows"))),
        }
    }

    /// Validates the frame, converts it to RGB and resizes it to out_h × out_w exactly as Pillow's
    /// `Image.resize((out_w, out_h), Image.BICUBIC)` on the uint8 RGB image (a frame already of that
    /// size is used as is). Returns the RGB8 image, u8 [out_h, out_w, 3].
    pub fn resize(&mut self, idx: usize, frame: &Frame) -> Result<&[u8]> {
        let stride = self.validate(idx, frame)?;
        match frame.format {
            PixelFormat::Rgb8 => self.resize_as::<3, false>(frame, stride)?,
            PixelFormat::Bgr8 => self.resize_as::<3, true>(frame, stride)?,
            PixelFormat::Rgba8 => self.resize_as::<4, false>(frame, stride)?,
            PixelFormat::Bgra8 => self.resize_as::<4, true>(frame, stride)?,
        }
        Ok(&self.rgb)
    }

    fn resize_as<const CS: usize, const BGR: bool>(&mut self, f: &Frame, stride: usize) -> Result<()> {
        let (w, h) = (f.width, f.height);
        let (ow, oh) = (self.out_w, self.out_h);
        let need_h = w != ow;
        let need_v = h != oh;
        if !need_h && !need_v {
            to_rgb::<CS, BGR>(f.data, stride, w, h, &mut self.rgb);
            return Ok(());
        }
        self.vax.prepare(h)?;
        if need_h {
            self.hax.prepare(w)?;
        }
        // Pillow 13.0's choice (C ints): the height shrinks, by more than twice what the width shrinks.
        let vertical_first = PILLOW_13_ORDER && h > oh && (h - oh) as isize > 2 * (w as isize - ow as isize);
        match (need_h, need_v) {
            (true, true) if vertical_first => {
                // [oh, w, 3] intermediate over all input columns, then the horizontal pass.
                let tmp = &mut self.tmp[..oh * w * 3];
                vpass::<CS, BGR>(f.data, stride, w, &self.vax, &mut self.acc, tmp);
                hpass::<3, false>(&self.tmp[..oh * w * 3], w * 3, 0, oh, &self.hax, &mut self.rgb);
            }
            (true, true) => {
                let (first, last) = self.vax.span();
                let rows = last - first;
                hpass::<CS, BGR>(f.data, stride, first, rows, &self.hax, &mut self.tmp[..rows * ow * 3]);
                // Vertical bounds are relative to `first` (Pillow shifts them by ybox_first).
                let src = &self.tmp[..rows * ow * 3];
                vpass_shifted(src, ow, &self.vax, first, &mut self.acc, &mut self.rgb);
            }
            (true, false) => hpass::<CS, BGR>(f.data, stride, 0, h, &self.hax, &mut self.rgb),
            (false, true) => vpass::<CS, BGR>(f.data, stride, w, &self.vax, &mut self.acc, &mut self.rgb),
            (false, false) => {}
        }
        Ok(())
    }

    /// resize + ×1/255 + CLIP normalize + temporal duplication + patch flattening in merge-block
    /// order, into `out`: f32 [patches, 3·T·p·p].
    pub fn pixel_values(&mut self, idx: usize, frame: &Frame, out: &mut [f32]) -> Result<()> {
        let need = self.patches() * self.row_len();
        if out.len() != need {
            return Err(ModelError::input(format!(
                "frame {idx}: pixel_values buffer holds {} floats, {} patches x {} need {need}",
                out.len(),
                self.patches(),
                self.row_len()
            )));
        }
        self.resize(idx, frame)?;
        patchify_rgb(&self.rgb, self.out_h, self.out_w, self.patch, self.merge, self.temporal, out);
        Ok(())
    }
}

/// The vertical pass over the tight RGB intermediate whose row 0 is input row `first`.
fn vpass_shifted(src: &[u8], width: usize, ax: &Axis, first: usize, acc: &mut [i32], dst: &mut [u8]) {
    let ks = ax.ksize;
    let acc = &mut acc[..width * 3];
    let stride = width * 3;
    for yy in 0..ax.out {
        let (ymin, n) = ax.bounds[yy];
        let ymin = ymin - first;
        acc.fill(HALF);
        for y in 0..n {
            let ky = ax.kk[yy * ks + y];
            let line = &src[(ymin + y) * stride..(ymin + y + 1) * stride];
            for (a, &p) in acc.iter_mut().zip(line) {
                *a = a.wrapping_add(p as i32 * ky);
            }
        }
        for (d, &a) in dst[yy * stride..(yy + 1) * stride].iter_mut().zip(acc.iter()) {
            *d = clip8(a);
        }
    }
}

/// f32 [3][256]: `(f32(v / 255) − mean[c]) / std[c]` in f32, exactly as the HF processor.
fn norm_table() -> [[f32; 256]; 3] {
    let mut t = [[0f32; 256]; 3];
    for (c, tc) in t.iter_mut().enumerate() {
        for (v, e) in tc.iter_mut().enumerate() {
            let x = (v as f64 / 255.0) as f32;
            *e = (x - CLIP_MEAN[c]) / CLIP_STD[c];
        }
    }
    t
}

/// Normalization + patchify of an RGB u8 [h, w, 3] image at the model size into `out`:
/// f32 [(h/patch)·(w/patch), 3·temporal·patch²], rows in merge-block order, each row laid out
/// (channel, t, py, px). `h` and `w` must be multiples of `patch * merge` and `out` exactly that
/// long (a caller's contract: the engine sizes both from the config).
pub fn patchify_rgb(rgb: &[u8], h: usize, w: usize, patch: usize, merge: usize, temporal: usize, out: &mut [f32]) {
    let (gh, gw) = (h / patch, w / patch);
    let pp = patch * patch;
    let row = 3 * temporal * pp;
    assert!(
        patch > 0 && merge > 0 && gh % merge == 0 && gw % merge == 0 && gh * patch == h && gw * patch == w,
        "patchify_rgb: {h}x{w} is not a multiple of patch {patch} x merge {merge}"
    );
    assert!(rgb.len() >= h * w * 3 && out.len() == gh * gw * row, "patchify_rgb: buffer sizes");
    let tab = norm_table();
    let mut p = 0;
    for bi in 0..gh / merge {
        for bj in 0..gw / merge {
            for i2 in 0..merge {
                for j2 in 0..merge {
                    let (pr, pc) = (bi * merge + i2, bj * merge + j2);
                    let o = &mut out[p * row..(p + 1) * row];
                    for (c, tc) in tab.iter().enumerate() {
                        // t = 0 slice, then duplicated to t = 1..temporal.
                        let base = c * temporal * pp;
                        for py in 0..patch {
                            let src = &rgb[((pr * patch + py) * w + pc * patch) * 3..];
                            let dst = &mut o[base + py * patch..base + (py + 1) * patch];
                            for (px, d) in dst.iter_mut().enumerate() {
                                *d = tc[src[px * 3 + c] as usize];
                            }
                        }
                        for t in 1..temporal {
                            o.copy_within(base..base + pp, base + t * pp);
                        }
                    }
                    p += 1;
                }
            }
        }
    }
}
