//! Camera-frame preprocessing (model/src/image.rs): resize parity with Pillow's BICUBIC
//! (tests/fixtures/resize, from tools/reference/gen_resize.py), pixel formats and strides,
//! pixel_values parity with `Qwen2VLImageProcessorPil` (every fixture with an `image` input),
//! and the refusal of bad frames.

use std::path::{Path, PathBuf};

use ftact_model::image::{patchify_rgb, Frame, PixelFormat, Preprocessor};
use ftact_model::store;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// The generator's frame formula (tools/reference/gen_resize.py `frame`): u8 [h, w, 3].
fn frame(w: usize, h: usize, seed: u32) -> Vec<u8> {
    let mut v = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let mut hs =
                    (x as u32).wrapping_mul(73856093) ^ (y as u32).wrapping_mul(19349663) ^ (c as u32).wrapping_mul(83492791) ^ seed.wrapping_mul(2654435761);
                hs ^= hs >> 13;
                hs = hs.wrapping_mul(0x5bd1e995);
                hs ^= hs >> 15;
                let smooth = (x * 200 / w + y * 55 / h) * 3 / 4;
                let edge = ((x / 16 + y / 12 + c) % 2) * 96;
                v[(y * w + x) * 3 + c] = (smooth + edge + (hs & 63) as usize).min(255) as u8;
            }
        }
    }
    v
}

fn rgb_frame(data: &[u8], w: usize, h: usize) -> Frame<'_> {
    Frame { data, width: w, height: h, stride: 0, format: PixelFormat::Rgb8 }
}

struct Stats {
    exact: f64,
    within1: f64,
    max: u8,
}

fn compare(a: &[u8], b: &[u8]) -> Stats {
    assert_eq!(a.len(), b.len());
    let (mut ex, mut w1, mut mx) = (0usize, 0usize, 0u8);
    for (&x, &y) in a.iter().zip(b) {
        let d = x.abs_diff(y);
        ex += (d == 0) as usize;
        w1 += (d <= 1) as usize;
        mx = mx.max(d);
    }
    let n = a.len() as f64;
    Stats { exact: 100.0 * ex as f64 / n, within1: 100.0 * w1 as f64 / n, max: mx }
}

struct Case {
    in_w: usize,
    in_h: usize,
    out_w: usize,
    out_h: usize,
    seed: u32,
    sum: i64,
    wsum: i64,
    expected: Vec<u8>,
}

fn resize_cases() -> Vec<Case> {
    // FTACT_RESIZE_FIXTURE: another file from gen_resize.py (e.g. `--random 300`).
    let path = std::env::var_os("FTACT_RESIZE_FIXTURE").map(PathBuf::from).unwrap_or_else(|| fixtures().join("resize/expected.safetensors"));
    let st = store::open_file(&path).unwrap_or_else(|e| panic!("{e}"));
    let (shape, rows) = st.read_i64("cases").unwrap().expect("cases");
    assert_eq!(shape[1], 7);
    (0..shape[0])
        .map(|i| {
            let r = &rows[i * 7..i * 7 + 7];
            let (s, out) = st.read_u8(&format!("out_{i}")).unwrap().expect("out_i");
            assert_eq!(s, vec![r[3] as usize, r[2] as usize, 3]);
            Case {
                in_w: r[0] as usize,
                in_h: r[1] as usize,
                out_w: r[2] as usize,
                out_h: r[3] as usize,
                seed: r[4] as u32,
                sum: r[5],
                wsum: r[6],
                expected: out.to_vec(),
            }
        })
        .collect()
}

#[test]
fn resize_matches_pillow_bicubic() {
    let cases = resize_cases();
    assert!(cases.len() >= 6);
    let mut all_exact = true;
    for c in &cases {
        let f = frame(c.in_w, c.in_h, c.seed);
        // The formula is reproduced exactly (else a mismatch below would be misread as resampling).
        let sum: i64 = f.iter().map(|&v| v as i64).sum();
        let wsum: i64 = f.iter().enumerate().map(|(i, &v)| v as i64 * (i as i64 % 251 + 1)).sum();
        assert_eq!((sum, wsum), (c.sum, c.wsum), "frame formula differs from gen_resize.py");
        let mut pre = Preprocessor::new(c.in_w, c.in_h, c.out_h, c.out_w, 14, 2, 2);
        let got = pre.resize(0, &rgb_frame(&f, c.in_w, c.in_h)).unwrap_or_else(|e| panic!("{e}")).to_vec();
        let s = compare(&got, &c.expected);
        println!("resize {}x{} -> {}x{}: {:.3}% exact, {:.3}% within ±1, max diff {}", c.in_w, c.in_h, c.out_w, c.out_h, s.exact, s.within1, s.max);
        all_exact &= s.max == 0;
        assert!(s.within1 >= 99.0 && s.max <= 2, "{}x{} -> {}x{}: not within PIL tolerance", c.in_w, c.in_h, c.out_w, c.out_h);
        // The same frame again (cached coefficients) gives the same bits.
        assert_eq!(pre.resize(0, &rgb_frame(&f, c.in_w, c.in_h)).unwrap(), &got[..]);
    }
    println!("resize: bit-exact with Pillow on all {} cases: {all_exact}", cases.len());
}

#[test]
fn coefficient_cache_follows_the_input_size() {
    // One preprocessor, frames of alternating sizes to the same model size: each result must equal
    // the reference (a stale coefficient cache would not).
    let cases = resize_cases();
    let same: Vec<&Case> = cases.iter().filter(|c| (c.out_w, c.out_h) == (224, 224)).collect();
    assert!(same.len() >= 2);
    let mut pre = Preprocessor::new(1920, 1080, 224, 224, 14, 2, 2);
    let frames: Vec<Vec<u8>> = same.iter().map(|c| frame(c.in_w, c.in_h, c.seed)).collect();
    for round in 0..3 {
        for (c, f) in same.iter().zip(&frames).rev().skip(round % 2) {
            let got = pre.resize(0, &rgb_frame(f, c.in_w, c.in_h)).unwrap();
            let s = compare(got, &c.expected);
            assert!(s.within1 >= 99.0 && s.max <= 2);
        }
    }
    // 224x224 frame: used as is.
    let f = frame(224, 224, 11);
    assert_eq!(pre.resize(0, &rgb_frame(&f, 224, 224)).unwrap(), &f[..]);
}

/// The frame `rgb` u8 [h, w, 3] in `fmt` with `pad` extra bytes per row (stride 0 when pad is 0).
fn convert(rgb: &[u8], w: usize, h: usize, fmt: PixelFormat, pad: usize) -> (Vec<u8>, usize) {
    let cs = fmt.channels();
    let stride = w * cs + pad;
    let mut out = vec![0xA5u8; stride * h];
    for y in 0..h {
        for x in 0..w {
            let p = &rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
            let d = &mut out[y * stride + x * cs..y * stride + x * cs + cs];
            match fmt {
                PixelFormat::Rgb8 => d.copy_from_slice(p),
                PixelFormat::Bgr8 => d.copy_from_slice(&[p[2], p[1], p[0]]),
                PixelFormat::Rgba8 => d.copy_from_slice(&[p[0], p[1], p[2], 77]),
                PixelFormat::Bgra8 => d.copy_from_slice(&[p[2], p[1], p[0], 200]),
            }
        }
    }
    if pad == 0 {
        (out, 0)
    } else {
        // The last row need not carry its padding.
        out.truncate(stride * (h - 1) + w * cs);
        (out, stride)
    }
}

#[test]
fn pixel_formats_and_strides_agree() {
    let fmts = [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Rgba8, PixelFormat::Bgra8];
    for (i, f) in fmts.iter().enumerate() {
        assert_eq!(PixelFormat::from_u32(i as u32), Some(*f));
    }
    assert_eq!(PixelFormat::from_u32(4), None);
    assert_eq!(PixelFormat::from_u32(u32::MAX), None);
    // Resized sizes (both passes horizontal first, both vertical first, one pass each way) and the
    // model size (used as is).
    for (w, h) in [(333usize, 251usize), (150, 400), (112, 300), (300, 112), (112, 112)] {
        let rgb = frame(w, h, 21);
        let mut pre = Preprocessor::new(640, 480, 112, 112, 14, 2, 2);
        let n = pre.patches() * 1176;
        assert_eq!(pre.patches(), 64);
        let mut want = vec![0f32; n];
        pre.pixel_values(0, &rgb_frame(&rgb, w, h), &mut want).unwrap();
        let mut got = vec![0f32; n];
        for fmt in fmts {
            for pad in [0usize, 1, 13, 64] {
                let (data, stride) = convert(&rgb, w, h, fmt, pad);
                got.fill(f32::NAN);
                let fr = Frame { data: &data, width: w, height: h, stride, format: fmt };
                pre.pixel_values(3, &fr, &mut got).unwrap_or_else(|e| panic!("{fmt:?} pad {pad}: {e}"));
                assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "{w}x{h} {fmt:?} pad {pad}: pixel_values differ from RGB8");
            }
        }
    }
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn pixel_values_match_the_hf_processor() {
    let mut n_fixtures = 0;
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(fixtures()).unwrap().map(|e| e.unwrap().path()).collect();
    dirs.sort();
    for d in dirs {
        let inputs = d.join("inputs.safetensors");
        if !inputs.is_file() {
            continue;
        }
        let ist = store::open_file(&inputs).unwrap_or_else(|e| panic!("{e}"));
        let Some((shape, image)) = ist.read_u8("image").unwrap() else { continue };
        let est = store::open_file(&d.join("expected.safetensors")).unwrap_or_else(|e| panic!("{e}"));
        let (pshape, want) = est.read_f32("pixel_values").unwrap().expect("expected pixel_values");
        let cfg = json(&d.join("model/config.json"));
        let vc = &cfg["vision_config"];
        let get = |k: &str| vc[k].as_u64().unwrap_or_else(|| panic!("vision_config.{k}")) as usize;
        let (patch, temporal, merge) = (get("patch_size"), get("temporal_patch_size"), get("spatial_merge_size"));
        let ft = json(&d.join("model/ftact.json"));
        let (mh, mw) = (ft["image"]["height"].as_u64().unwrap() as usize, ft["image"]["width"].as_u64().unwrap() as usize);
        let (n, h, w) = match shape.len() {
            3 => (1, shape[0], shape[1]),
            4 => (shape[0], shape[1], shape[2]),
            _ => panic!("image shape {shape:?}"),
        };
        assert_eq!((h, w), (mh, mw), "{}: image is not at the model resolution", d.display());
        let row = 3 * temporal * patch * patch;
        let per = (h / patch) * (w / patch);
        assert_eq!(pshape, vec![n * per, row]);
        if let Some((gs, grid)) = ist.read_i64("image_grid_thw").unwrap() {
            assert_eq!(gs, vec![n, 3]);
            for i in 0..n {
                assert_eq!(&grid[i * 3..i * 3 + 3], &[1, (h / patch) as i64, (w / patch) as i64]);
            }
        }
        let mut via_patchify = vec![0f32; n * per * row];
        let mut via_frame = vec![0f32; n * per * row];
        let mut pre = Preprocessor::new(1920, 1080, h, w, patch, merge, temporal);
        assert_eq!(pre.patches(), per);
        for i in 0..n {
            let img = &image[i * h * w * 3..(i + 1) * h * w * 3];
            patchify_rgb(img, h, w, patch, merge, temporal, &mut via_patchify[i * per * row..(i + 1) * per * row]);
            pre.pixel_values(i, &rgb_frame(img, w, h), &mut via_frame[i * per * row..(i + 1) * per * row]).unwrap_or_else(|e| panic!("{e}"));
        }
        for (name, got) in [("patchify_rgb", &via_patchify), ("Preprocessor::pixel_values", &via_frame)] {
            let max = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            let bits = got.iter().zip(&want).filter(|(a, b)| a.to_bits() != b.to_bits()).count();
            println!(
                "{}: {name}: {n} image(s) {h}x{w}, max |diff| {max:e}, {bits} of {} values not bit-identical",
                d.file_name().unwrap().to_string_lossy(),
                got.len()
            );
            assert!(max <= 1e-6, "{}: {name}: max diff {max}", d.display());
        }
        n_fixtures += 1;
    }
    assert!(n_fixtures > 0, "no fixture with an `image` input");
}

fn err(pre: &mut Preprocessor, f: Frame) -> String {
    match pre.resize(5, &f) {
        Ok(_) => panic!("frame {}x{} stride {} accepted", f.width, f.height, f.stride),
        Err(e) => {
            assert!(matches!(e, ftact_model::ModelError::Input { .. }), "{e:?}");
            e.to_string()
        }
    }
}

#[test]
fn bad_frames_are_refused_with_clear_errors() {
    let mut pre = Preprocessor::new(1920, 1080, 224, 224, 14, 2, 2);
    let buf = vec![0u8; 1921 * 1080 * 4];
    let fr = |w, h, stride, format, len: usize| Frame { data: &buf[..len], width: w, height: h, stride, format };

    // Stride smaller than a row.
    let m = err(&mut pre, fr(640, 480, 100, PixelFormat::Rgb8, 640 * 480 * 3));
    assert!(m.contains("frame 5: stride 100 bytes is smaller than a row of 640 RGB8 pixels (1920 bytes)"), "{m}");
    let m = err(&mut pre, fr(640, 480, 2559, PixelFormat::Bgra8, 640 * 480 * 4));
    assert!(m.contains("stride 2559 bytes is smaller than a row of 640 BGRA8 pixels (2560 bytes)"), "{m}");

    // Short buffers (tight, strided, empty).
    let m = err(&mut pre, fr(640, 480, 0, PixelFormat::Rgb8, 640 * 480 * 3 - 1));
    assert!(m.contains("frame 5: buffer of 921599 bytes is too short") && m.contains("needs 921600 bytes"), "{m}");
    let m = err(&mut pre, fr(640, 480, 2600, PixelFormat::Rgba8, 640 * 480 * 4));
    assert!(m.contains("too short for a 640x480 RGBA8 frame with stride 2600") && m.contains(&format!("needs {}", 2600 * 479 + 2560)), "{m}");
    let m = err(&mut pre, fr(64, 64, 0, PixelFormat::Rgb8, 0));
    assert!(m.contains("buffer of 0 bytes is too short"), "{m}");

    // Zero and tiny sizes.
    let m = err(&mut pre, fr(0, 480, 0, PixelFormat::Rgb8, 1000));
    assert!(m.contains("frame 5: 0x480 is empty"), "{m}");
    let m = err(&mut pre, fr(640, 0, 0, PixelFormat::Rgb8, 1000));
    assert!(m.contains("640x0 is empty"), "{m}");
    let m = err(&mut pre, fr(27, 480, 0, PixelFormat::Rgb8, 27 * 480 * 3));
    assert!(m.contains("27x480 is too small") && m.contains("at least 28"), "{m}");
    let m = err(&mut pre, fr(640, 20, 0, PixelFormat::Rgb8, 640 * 20 * 3));
    assert!(m.contains("640x20 is too small"), "{m}");

    // Larger than the maximum frame size.
    let m = err(&mut pre, fr(1921, 1080, 0, PixelFormat::Rgb8, 1921 * 1080 * 3));
    assert!(m.contains("1921x1080 is larger than the maximum frame size 1920x1080") && m.contains("max_frame_width"), "{m}");
    let m = err(&mut pre, fr(1080, 1920, 0, PixelFormat::Rgb8, 1080 * 1920 * 3));
    assert!(m.contains("1080x1920 is larger than the maximum frame size 1920x1080"), "{m}");

    // Aspect ratio over 200 (needs a preprocessor that takes such wide frames).
    let mut wide = Preprocessor::new(6000, 100, 224, 224, 14, 2, 2);
    let big = vec![0u8; 6000 * 30 * 3];
    let m = err(&mut wide, Frame { data: &big, width: 6000, height: 29, stride: 0, format: PixelFormat::Rgb8 });
    assert!(m.contains("6000x29 has an aspect ratio of 206.9, over the maximum of 200"), "{m}");
    // Exactly 200 is fine.
    let ok = Frame { data: &big, width: 5800, height: 29, stride: 0, format: PixelFormat::Rgb8 };
    assert!(wide.resize(0, &ok).is_ok());

    // Wrong pixel_values buffer size.
    let f = frame(224, 224, 1);
    let mut small = vec![0f32; 10];
    let e = pre.pixel_values(0, &rgb_frame(&f, 224, 224), &mut small).unwrap_err().to_string();
    assert!(e.contains("pixel_values buffer holds 10 floats"), "{e}");

    // A valid frame after all the refusals still works, and the scratch is reported.
    assert!(pre.resize(0, &fr(640, 480, 0, PixelFormat::Rgb8, 640 * 480 * 3)).is_ok());
    assert!(pre.bytes() >= 224 * 224 * 3);
}

#[test]
fn resize_timing() {
    // Informational (no assertion): per-frame resize + patchify time on this machine.
    for (w, h, fmt) in [(640usize, 480usize, PixelFormat::Rgb8), (1280, 720, PixelFormat::Bgra8), (1920, 1080, PixelFormat::Rgb8)] {
        let rgb = frame(w, h, 5);
        let (data, stride) = convert(&rgb, w, h, fmt, 0);
        let fr = Frame { data: &data, width: w, height: h, stride, format: fmt };
        let mut pre = Preprocessor::new(1920, 1080, 224, 224, 14, 2, 2);
        let mut pv = vec![0f32; pre.patches() * 1176];
        pre.pixel_values(0, &fr, &mut pv).unwrap();
        let n = 20;
        let t = std::time::Instant::now();
        for _ in 0..n {
            pre.resize(0, &fr).unwrap();
        }
        let rs = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        let t = std::time::Instant::now();
        for _ in 0..n {
            pre.pixel_values(0, &fr, &mut pv).unwrap();
        }
        let pvs = t.elapsed().as_secs_f64() * 1e3 / n as f64;
        println!("{w}x{h} {fmt:?} -> 224x224: resize {rs:.3} ms, resize+pixel_values {pvs:.3} ms (scratch {} KiB)", pre.bytes() / 1024);
    }
}
