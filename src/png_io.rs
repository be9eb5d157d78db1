//! PNG frames for the CLI (`ftact run --image`, the demo's overlay). Decoding normalises every
//! PNG to RGB8: palettes and low-bit grey are expanded, 16-bit samples keep their high byte,
//! grey is replicated to three channels and alpha is dropped (not composited: robot cameras
//! deliver opaque frames, and a composite would invent a background colour).

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

pub struct Rgb {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>, // u8 [height, width, 3]
}

pub fn read_rgb(path: &Path) -> Result<Rgb, String> {
    let f = File::open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut dec = png::Decoder::new(std::io::BufReader::new(f));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| format!("{}: not a readable PNG: {e}", path.display()))?;
    let size = reader.output_buffer_size().ok_or_else(|| format!("{}: PNG too large", path.display()))?;
    let mut buf = vec![0u8; size];
    let info = reader.next_frame(&mut buf).map_err(|e| format!("{}: PNG data: {e}", path.display()))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let ch = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => return Err(format!("{}: palette PNG was not expanded", path.display())),
    };
    if info.bit_depth != png::BitDepth::Eight {
        return Err(format!("{}: {:?}-bit samples after expansion; expected 8-bit", path.display(), info.bit_depth));
    }
    let mut data = Vec::with_capacity(w * h * 3);
    for row in buf[..info.buffer_size()].chunks_exact(info.line_size) {
        for px in row[..w * ch].chunks_exact(ch) {
            match ch {
                1 | 2 => data.extend_from_slice(&[px[0], px[0], px[0]]),
                _ => data.extend_from_slice(&px[..3]),
            }
        }
    }
    Ok(Rgb { width: w, height: h, data })
}

pub fn write_rgb(path: &Path, img: &Rgb) -> Result<(), String> {
    let tmp = path.with_extension("png.partial");
    let f = File::create(&tmp).map_err(|e| format!("{}: {e}", tmp.display()))?;
    let mut enc = png::Encoder::new(BufWriter::new(f), img.width as u32, img.height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut w = enc.write_header().map_err(|e| format!("{}: {e}", tmp.display()))?;
    w.write_image_data(&img.data).map_err(|e| format!("{}: {e}", tmp.display()))?;
    w.finish().map_err(|e| format!("{}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
}

/// Draws the waypoints (f32 [K, 6]: x, y single arm | x, y left | x, y right, normalised to the
/// frame, origin top-left) as numbered dots joined in order: single arm red, left green, right blue.
pub fn draw_waypoints(img: &mut Rgb, waypoints: &[f32]) {
    let colors = [[230u8, 40, 40], [40, 200, 60], [50, 90, 240]];
    let r = (img.width.min(img.height) / 60).max(3) as i64;
    for (arm, col) in colors.iter().enumerate() {
        let pts: Vec<(i64, i64)> = waypoints
            .chunks_exact(6)
            .map(|w| ((w[2 * arm] * img.width as f32) as i64, (w[2 * arm + 1] * img.height as f32) as i64))
            .collect();
        for p in pts.windows(2) {
            line(img, p[0], p[1], *col);
        }
        for (i, &(x, y)) in pts.iter().enumerate() {
            // later waypoints get larger dots, so the order reads without labels
            disc(img, x, y, r + i as i64, *col);
            disc(img, x, y, (r + i as i64) / 3, [255, 255, 255]);
        }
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
