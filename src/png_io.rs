//! PNG frames for the CLI (`ftact run --image`, the demo's overlay). Decoding normalises every
//! PNG to RGB8: palettes and low-bit grey are expanded, 16-bit samples keep their high byte,
//! grey is replicated to three channels and alpha is dropped (not composited: robot cameras
//! deliver opaque frames, and a composite would invent a background colour).
//!
//! A frame file is hostile input (PNG spec: ISO/IEC 15948, W3C PNG 2nd ed.), so before the `png`
//! crate sees it:
//! - it is opened only if it is a regular file (a FIFO would block forever) and read whole with
//!   a byte bound derived from the frame limit;
//! - its chunk layout is walked here: the IHDR's width and height are refused beyond the frame
//!   limit before anything is decoded or allocated (a 65 KB file may declare 100000x100000),
//!   and IHDR, PLTE and tRNS are checked against the spec (png 0.18.1 panics on a PLTE whose
//!   length is not a multiple of 3, see `palette_lengths_are_checked` in tests/hostile_cli.rs);
//! - the decoder runs with `png::Limits` bounding its own allocations, and inside
//!   `catch_unwind` with a silenced panic hook, so a decoder bug we did not foresee becomes an
//!   error naming the file, never a panic reaching the caller or a backtrace on stderr.

use std::cell::Cell;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::sync::Once;

use ftact_model::files;

pub struct Rgb {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>, // u8 [height, width, 3]
}

/// The largest frame accepted, in pixels (the engine's `Options::max_frame_width/height`).
#[derive(Clone, Copy, Debug)]
pub struct FrameLimit {
    pub width: usize,
    pub height: usize,
}

/// Slack on top of the largest possible image data for ancillary chunks (text, ICC profiles,
/// EXIF) and deflate's worst-case overhead.
const FILE_SLACK: u64 = 16 << 20;
/// The decoder's own allocations beyond the image rows (zlib window, chunk buffers, text).
const DECODER_SLACK: usize = 8 << 20;

/// The most bytes a PNG of at most `lim` pixels can sensibly take: 16-bit RGBA rows with their
/// filter byte, deflate's stored-block overhead (5 bytes per 64 KiB) and [`FILE_SLACK`].
fn file_bound(lim: FrameLimit) -> u64 {
    let row = (lim.width as u64).saturating_mul(8).saturating_add(1);
    let raw = row.saturating_mul(lim.height as u64);
    raw.saturating_add(raw / 8192).saturating_add(FILE_SLACK)
}

/// What the header says, checked.
#[derive(Clone, Copy, Debug)]
struct Header {
    width: u32,
    height: u32,
}

const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];

/// Walks the chunks up to the first IDAT: signature, IHDR first with valid fields, PLTE and
/// tRNS lengths as the spec allows, every chunk inside the file. Lengths are file values:
/// compared and added only with checked arithmetic.
fn scan(bytes: &[u8]) -> Result<Header, String> {
    if bytes.len() < 8 || bytes[..8] != SIGNATURE {
        return Err("no PNG signature".into());
    }
    let mut pos = 8usize;
    let mut hdr: Option<(Header, u8, u8)> = None; // (dims, bit depth, colour type)
    let mut plte: Option<usize> = None; // palette entries
    loop {
        let head = bytes.get(pos..pos.checked_add(8).ok_or("chunk offset overflows")?).ok_or_else(|| {
            if hdr.is_none() {
                "truncated before the IHDR chunk".to_string()
            } else {
                format!("truncated at byte {pos}: the image data (IDAT) never starts")
            }
        })?;
        let len = u32::from_be_bytes([head[0], head[1], head[2], head[3]]);
        let kind = [head[4], head[5], head[6], head[7]];
        let name = String::from_utf8_lossy(&kind).into_owned();
        if len > 0x7fff_ffff {
            return Err(format!("chunk `{name}` at byte {pos} declares {len} bytes, more than the PNG limit 2^31-1"));
        }
        let body = pos + 8;
        let end = usize::try_from(len).ok().and_then(|l| body.checked_add(l)).and_then(|e| e.checked_add(4)).ok_or("chunk length overflows")?;
        if end > bytes.len() {
            return Err(format!("truncated: chunk `{name}` at byte {pos} declares {len} bytes but the file ends {} bytes later", bytes.len() - body));
        }
        let data = &bytes[body..body + len as usize];
        match (&kind, hdr) {
            (b"IHDR", None) => {
                if len != 13 {
                    return Err(format!("IHDR is {len} bytes, expected 13"));
                }
                let width = u32::from_be_bytes([data[0], data[1], data[2], data[3]]);
                let height = u32::from_be_bytes([data[4], data[5], data[6], data[7]]);
                let (depth, color) = (data[8], data[9]);
                if width == 0 || height == 0 || width > 0x7fff_ffff || height > 0x7fff_ffff {
                    return Err(format!("IHDR declares {width}x{height}; each side must be in 1..=2147483647"));
                }
                let depth_ok = match color {
                    0 => matches!(depth, 1 | 2 | 4 | 8 | 16),
                    3 => matches!(depth, 1 | 2 | 4 | 8),
                    2 | 4 | 6 => matches!(depth, 8 | 16),
                    _ => return Err(format!("IHDR colour type {color} is not one of 0, 2, 3, 4, 6")),
                };
                if !depth_ok {
                    return Err(format!("IHDR bit depth {depth} is not allowed with colour type {color}"));
                }
                if data[10] != 0 || data[11] != 0 || data[12] > 1 {
                    return Err(format!("IHDR compression {}, filter {}, interlace {}: expected 0, 0, 0 or 1", data[10], data[11], data[12]));
                }
                hdr = Some((Header { width, height }, depth, color));
            }
            (_, None) => return Err(format!("the first chunk is `{name}`, expected IHDR")),
            (b"IHDR", Some(_)) => return Err("a second IHDR chunk".into()),
            (b"PLTE", Some((_, depth, color))) => {
                if plte.is_some() {
                    return Err("a second PLTE chunk".into());
                }
                // PNG spec 11.2.3: 1..=256 entries of 3 bytes, no more than the bit depth indexes
                let max = if color == 3 { 1usize << depth } else { 256 };
                if len == 0 || len % 3 != 0 || len as usize / 3 > max {
                    return Err(format!("PLTE is {len} bytes; expected a multiple of 3, 3..={} bytes (1..={max} entries)", 3 * max));
                }
                if color == 0 || color == 4 {
                    return Err(format!("a PLTE chunk in a greyscale image (colour type {color})"));
                }
                plte = Some(len as usize / 3);
            }
            (b"tRNS", Some((_, _, color))) => {
                let ok = match color {
                    0 => len == 2,
                    2 => len == 6,
                    3 => plte.is_some_and(|n| len as usize <= n),
                    _ => false,
                };
                if !ok {
                    return Err(format!("tRNS of {len} bytes is not valid for colour type {color} (palette entries: {plte:?})"));
                }
            }
            (b"IDAT", Some((h, _, color))) => {
                if color == 3 && plte.is_none() {
                    return Err("a palette image (colour type 3) without a PLTE chunk before its data".into());
                }
                return Ok(h);
            }
            (b"IEND", Some(_)) => return Err("IEND before any image data (IDAT)".into()),
            _ => {}
        }
        pos = end;
    }
}

thread_local! {
    /// Set while this thread decodes: its panics are contained, so the hook stays silent.
    static DECODING: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f`, turning a panic into `Err` and printing nothing for it (other threads' panics
/// still go to the previous hook).
fn contained<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !DECODING.with(Cell::get) {
                prev(info);
            }
        }));
    });
    DECODING.with(|d| d.set(true));
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    DECODING.with(|d| d.set(false));
    r.map_err(|p| {
        let msg = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default();
        format!("the PNG decoder failed ({msg})")
    })
}

/// Reads a PNG frame of at most `lim` pixels as RGB8.
pub fn read_rgb(path: &Path, lim: FrameLimit) -> Result<Rgb, String> {
    let bytes = files::read_regular(path, file_bound(lim)).map_err(|e| e.to_string())?;
    let hdr = scan(&bytes).map_err(|e| format!("{}: not a readable PNG: {e}", path.display()))?;
    let (w, h) = (hdr.width as usize, hdr.height as usize);
    if w > lim.width || h > lim.height {
        return Err(format!("{}: the PNG is {w}x{h}, larger than the frame limit {}x{} (refused before decoding)", path.display(), lim.width, lim.height));
    }
    contained(|| decode(&bytes, w, h)).and_then(|r| r).map_err(|e| format!("{}: {e}", path.display()))
}

/// Decodes a scanned PNG of `w`x`h` (within the frame limit) to RGB8.
fn decode(bytes: &[u8], w: usize, h: usize) -> Result<Rgb, String> {
    // 16-bit RGBA rows (the largest the decoder's buffers can need) plus its own slack
    let rows = w.checked_mul(8).and_then(|r| r.checked_add(1)).and_then(|r| r.checked_mul(h)).ok_or("frame size overflows")?;
    let limits = png::Limits { bytes: rows.saturating_add(DECODER_SLACK) };
    let mut dec = png::Decoder::new_with_limits(std::io::Cursor::new(bytes), limits);
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| format!("not a readable PNG: {e}"))?;
    let (iw, ih) = (reader.info().width as usize, reader.info().height as usize);
    if (iw, ih) != (w, h) {
        return Err(format!("the decoder read {iw}x{ih}, the header says {w}x{h}"));
    }
    let size = reader.output_buffer_size().ok_or("PNG too large")?;
    let mut buf = Vec::new();
    buf.try_reserve_exact(size).map_err(|_| format!("cannot allocate {size} bytes for the frame"))?;
    buf.resize(size, 0);
    let info = reader.next_frame(&mut buf).map_err(|e| format!("PNG data: {e}"))?;
    let ch = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err("palette PNG was not expanded".into()),
    };
    if info.bit_depth != png::BitDepth::Eight {
        return Err(format!("{:?}-bit samples after expansion; expected 8-bit", info.bit_depth));
    }
    let line = w.checked_mul(ch).ok_or("row size overflows")?;
    if info.line_size < line || info.buffer_size() > buf.len() || (info.width as usize, info.height as usize) != (w, h) {
        return Err(format!("decoder rows of {} bytes for a {w}x{h} frame of {ch} channels", info.line_size));
    }
    let mut data = Vec::with_capacity(w * h * 3);
    for row in buf[..info.buffer_size()].chunks_exact(info.line_size) {
        for px in row[..line].chunks_exact(ch) {
            match ch {
                1 | 2 => data.extend_from_slice(&[px[0], px[0], px[0]]),
                _ => data.extend_from_slice(&px[..3]),
            }
        }
    }
    Ok(Rgb { width: w, height: h, data })
}

/// Writes `img` as an RGB8 PNG through an exclusive temporary renamed over `path` when
/// complete: a symlink, a directory, a FIFO or a device at `path` is refused, never replaced,
/// and nothing is left behind on error.
pub fn write_rgb(path: &Path, img: &Rgb) -> Result<(), String> {
    let (w, h) = match (u32::try_from(img.width), u32::try_from(img.height)) {
        (Ok(w), Ok(h)) => (w, h),
        _ => return Err(format!("{}: a {}x{} image is too large for PNG", path.display(), img.width, img.height)),
    };
    let mut part = files::PartialFile::create(path).map_err(|e| e.to_string())?;
    let tmp = part.tmp_path().display().to_string();
    {
        let mut bw = BufWriter::new(part.file());
        let mut enc = png::Encoder::new(&mut bw, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // fast deflate: `ftact scene` writes thousands of frames, and the default level took
        // about 130 ms for a 640×480 scene frame against 27 ms now (drawing included); the files
        // are about twice as large (0.6 MB)
        enc.set_compression(png::Compression::Fast);
        let mut wr = enc.write_header().map_err(|e| format!("{tmp}: {e}"))?;
        wr.write_image_data(&img.data).map_err(|e| format!("{tmp}: {e}"))?;
        wr.finish().map_err(|e| format!("{tmp}: {e}"))?;
        bw.flush().map_err(|e| format!("{tmp}: {e}"))?;
    }
    part.commit().map_err(|e| e.to_string())
}

/// Draws the waypoints (f32 [K, 6]: x, y single arm | x, y left | x, y right, normalised to the
/// frame, origin top-left) as numbered dots joined in order: single arm red, left green, right blue.
/// Points are clamped to a frame-sized margin around the image (a model may emit anything), so
/// drawing is bounded by the frame size.
pub fn draw_waypoints(img: &mut Rgb, waypoints: &[f32]) {
    let colors = [[230u8, 40, 40], [40, 200, 60], [50, 90, 240]];
    let r = (img.width.min(img.height) / 60).max(3) as i64;
    let (fw, fh) = (img.width as f32, img.height as f32);
    // NaN maps to the origin; ±Inf and huge values to the margin
    let at = |v: f32, side: f32| -> i64 { (if v.is_nan() { 0.0 } else { (v * side).clamp(-side, 2.0 * side) }) as i64 };
    for (arm, col) in colors.iter().enumerate() {
        let pts: Vec<(i64, i64)> = waypoints.chunks_exact(6).map(|w| (at(w[2 * arm], fw), at(w[2 * arm + 1], fh))).collect();
        for p in pts.windows(2) {
            line(img, p[0], p[1], *col);
        }
        for (i, &(x, y)) in pts.iter().enumerate() {
            // later waypoints get larger dots, so the order reads without labels
            let i = i.min(64) as i64;
            disc(img, x, y, r + i, *col);
            disc(img, x, y, (r + i) / 3, [255, 255, 255]);
        }
    }
}

/// Marks a target: a white-and-black square frame of half-side `half` (frame-width units) about
/// `centre` (normalised x, y), and the ground-truth path through `path` in white rings.
pub fn draw_target(img: &mut Rgb, centre: [f32; 2], half: f32, path: &[[f32; 2]]) {
    let (fw, fh) = (img.width as f32, img.height as f32);
    let at = |p: [f32; 2]| ((p[0].clamp(-1.0, 2.0) * fw) as i64, (p[1].clamp(-1.0, 2.0) * fh) as i64);
    let (cx, cy) = at(centre);
    let r = (half.clamp(0.0, 1.0) * fw) as i64 + 4;
    for (d, c) in [(0, [255u8, 255, 255]), (1, [0, 0, 0]), (2, [255, 255, 255])] {
        let r = r + d;
        line(img, (cx - r, cy - r), (cx + r, cy - r), c);
        line(img, (cx + r, cy - r), (cx + r, cy + r), c);
        line(img, (cx + r, cy + r), (cx - r, cy + r), c);
        line(img, (cx - r, cy + r), (cx - r, cy - r), c);
    }
    let pts: Vec<(i64, i64)> = path.iter().map(|&p| at(p)).collect();
    for p in pts.windows(2) {
        line(img, p[0], p[1], [255, 255, 255]);
    }
    let rr = (img.width.min(img.height) / 80).max(2) as i64;
    for &(x, y) in &pts {
        disc(img, x, y, rr + 1, [255, 255, 255]);
        disc(img, x, y, rr - 1, [0, 0, 0]);
    }
}

fn put(img: &mut Rgb, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as usize) < img.width && (y as usize) < img.height {
        let o = (y as usize * img.width + x as usize) * 3;
        img.data[o..o + 3].copy_from_slice(&c);
    }
}

fn disc(img: &mut Rgb, cx: i64, cy: i64, r: i64, c: [u8; 3]) {
    for y in -r..=r {
        for x in -r..=r {
            if x * x + y * y <= r * r {
                put(img, cx + x, cy + y, c);
            }
        }
    }
}

fn line(img: &mut Rgb, a: (i64, i64), b: (i64, i64), c: [u8; 3]) {
    let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).max(1);
    for i in 0..=n {
        put(img, a.0 + (b.0 - a.0) * i / n, a.1 + (b.1 - a.1) * i / n, c);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 86-byte PNG of the upstream report: 1x1, 8-bit indexed, a 4-byte PLTE.
    const PLTE4: &str = "89504e470d0a1a0a0000000d494844520000000100000001080300000028cb34bb00000004504c544500000000b4a3ae7a\
                         0000000d494441547801010200fdff0000000200017e050dd20000000049454e44ae426082";

    fn unhex(s: &str) -> Vec<u8> {
        (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
    }

    #[test]
    fn the_scan_refuses_the_upstream_palette_bug() {
        let e = scan(&unhex(PLTE4)).unwrap_err();
        assert!(e.contains("PLTE is 4 bytes") && e.contains("multiple of 3"), "{e}");
    }

    /// Without the scan, png 0.18.1 panics inside `create_rgba_palette`; the containment turns
    /// that into an error (and prints nothing). Should a png release fix the bug, the decode
    /// fails cleanly by itself and this still holds.
    #[test]
    fn a_decoder_panic_becomes_an_error() {
        let r = contained(|| decode(&unhex(PLTE4), 1, 1));
        match r {
            Err(e) => assert!(e.contains("the PNG decoder failed"), "{e}"),
            Ok(inner) => assert!(inner.is_err(), "a 4-byte palette must not decode"),
        }
        let e = contained(|| -> u8 { panic!("boom") }).unwrap_err();
        assert!(e.contains("boom"), "{e}");
        // the hook is only silent while containing: the flag is reset
        assert!(!DECODING.with(Cell::get));
    }

    #[test]
    fn file_bound_covers_the_largest_frame() {
        let b = file_bound(FrameLimit { width: 1920, height: 1080 });
        assert!((1080 * (1 + 1920 * 8)..64 << 20).contains(&b), "{b}");
        // saturating, never wrapping
        assert_eq!(file_bound(FrameLimit { width: usize::MAX, height: usize::MAX }), u64::MAX);
    }
}
