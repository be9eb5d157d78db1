//! The CLI's user paths: `ftact demo` from nothing (its model is synthesized into a fresh cache),
//! `ftact run` on PNG frames of every colour type (converted to RGB8 as documented in
//! src/png_io.rs), clear refusals of files that are not PNGs, and `--backend wgpu` agreeing with
//! the CPU (llvmpipe in CI; skipped, saying so, without an adapter unless FTACT_REQUIRE_GPU=1).

mod common;

use std::path::Path;
use std::process::Command;

use common::*;

fn write_png(path: &Path, w: u32, h: u32, color: png::ColorType, depth: png::BitDepth, data: &[u8]) {
    let f = std::fs::File::create(path).unwrap();
    let mut e = png::Encoder::new(std::io::BufWriter::new(f), w, h);
    e.set_color(color);
    e.set_depth(depth);
    let mut wr = e.write_header().unwrap();
    wr.write_image_data(data).unwrap();
}

#[test]
fn demo_runs_from_nothing() {
    let cache = scratch("demo-cache");
    let out = cache.join("demo.png");
    let o = Command::new(ftact_bin())
        .args(["demo", "--preset", "tiny", "--steps", "2", "--out", out.to_str().unwrap()])
        .env("FTACT_CACHE", &cache)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}\n{}", stdout, String::from_utf8_lossy(&o.stderr));
    for needle in ["synthesizing the `tiny` model", "waypoints", "action chunk [8 x 7]", "vision", "prefill", "latents", "spatial", "action"] {
        assert!(stdout.contains(needle), "demo output lacks `{needle}`:\n{stdout}");
    }
    let img = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).unwrap())).read_info().unwrap();
    assert_eq!((img.info().width, img.info().height), (640, 480));
    // second run uses the cached model
    let o = Command::new(ftact_bin()).args(["demo", "--preset", "tiny", "--steps", "1", "--out", out.to_str().unwrap()]).env("FTACT_CACHE", &cache).output().unwrap();
    assert!(o.status.success());
    assert!(!String::from_utf8_lossy(&o.stdout).contains("synthesizing"));
}

#[test]
fn run_converts_png_colour_types() {
    let model = tiny_model("run-model", ftact_quant::WType::F32);
    let dir = scratch("run-png");
    let (w, h) = (90u32, 70u32);
    let n = (w * h) as usize;
    let rgb: Vec<u8> = (0..n * 3).map(|i| (i * 7 % 256) as u8).collect();
    let rgba: Vec<u8> = (0..n).flat_map(|p| [rgb[3 * p], rgb[3 * p + 1], rgb[3 * p + 2], 17]).collect();
    let gray: Vec<u8> = (0..n).map(|p| rgb[3 * p]).collect();
    let rgb16: Vec<u8> = rgb.iter().flat_map(|&v| [v, 0x80]).collect();
    let cases: Vec<(&str, png::ColorType, png::BitDepth, &[u8])> = vec![
        ("rgb.png", png::ColorType::Rgb, png::BitDepth::Eight, &rgb),
        ("rgba.png", png::ColorType::Rgba, png::BitDepth::Eight, &rgba),
        ("rgb16.png", png::ColorType::Rgb, png::BitDepth::Sixteen, &rgb16),
        ("gray.png", png::ColorType::Grayscale, png::BitDepth::Eight, &gray),
    ];
    let mut outs = Vec::new();
    for (name, c, d, data) in &cases {
        let p = dir.join(name);
        write_png(&p, w, h, *c, *d, data);
        let overlay = dir.join(format!("ov-{name}"));
        let o = Command::new(ftact_bin())
            .args(["run", "--model", model.to_str().unwrap(), "--image", p.to_str().unwrap(), "--instruction-ids", "20,21,22"])
            .args(["--state", "0.1,0.2,0.3,0.4,0.5,0.6,0.7", "--seed", "4", "--json", "--overlay", overlay.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(o.status.success(), "{name}: {}", String::from_utf8_lossy(&o.stderr));
        let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(j["waypoints"].as_array().unwrap().len(), 5);
        assert_eq!(j["actions"].as_array().unwrap().len(), 8);
        assert!(overlay.exists());
        outs.push((j["waypoints"].clone(), j["actions"].clone()));
    }
    // RGBA drops alpha and 16-bit keeps the high byte: the same frame as RGB8
    assert_eq!(outs[0], outs[1], "rgba");
    assert_eq!(outs[0], outs[2], "rgb16");
    assert_ne!(outs[0], outs[3], "gray is a different image");

    let bad = dir.join("bad.png");
    std::fs::write(&bad, b"not a png at all").unwrap();
    let o = Command::new(ftact_bin())
        .args(["run", "--model", model.to_str().unwrap(), "--image", bad.to_str().unwrap(), "--instruction-ids", "20", "--state", "0,0,0,0,0,0,0"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("bad.png") && e.contains("not a readable PNG"), "{e}");
    let o = Command::new(ftact_bin())
        .args(["run", "--model", model.to_str().unwrap(), "--image", dir.join("rgb.png").to_str().unwrap(), "--instruction-ids", "20", "--state", "0,0"])
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("state has 2 values") && e.contains("action_dim is 7"), "{e}");
}

#[test]
fn run_on_the_wgpu_backend_agrees_with_the_cpu() {
    let model = tiny_model("run-model-wgpu", ftact_quant::WType::F32);
    let dir = scratch("run-wgpu");
    let (w, h) = (64u32, 48u32);
    let rgb: Vec<u8> = (0..(w * h * 3) as usize).map(|i| (i * 13 % 251) as u8).collect();
    let p = dir.join("frame.png");
    write_png(&p, w, h, png::ColorType::Rgb, png::BitDepth::Eight, &rgb);
    let run = |backend: &str| {
        Command::new(ftact_bin())
            .args(["run", "--model", model.to_str().unwrap(), "--image", p.to_str().unwrap(), "--instruction-ids", "20,21,22"])
            .args(["--state", "0.1,0.2,0.3,0.4,0.5,0.6,0.7", "--seed", "9", "--json", "--backend", backend])
            .output()
            .unwrap()
    };
    let o = run("nope");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--backend") && e.contains("`nope`"), "{e}");
    let gpu = run("wgpu");
    if !gpu.status.success() {
        let e = String::from_utf8_lossy(&gpu.stderr);
        assert!(e.contains("FTACT_BACKEND_WGPU"), "a failing wgpu open must name the backend: {e}");
        assert!(std::env::var("FTACT_REQUIRE_GPU").as_deref() != Ok("1"), "FTACT_REQUIRE_GPU=1 but: {e}");
        eprintln!("SKIPPED: no GPU adapter ({e})");
        return;
    }
    let cpu = run("cpu");
    assert!(cpu.status.success(), "{}", String::from_utf8_lossy(&cpu.stderr));
    let (jg, jc): (serde_json::Value, serde_json::Value) = (serde_json::from_slice(&gpu.stdout).unwrap(), serde_json::from_slice(&cpu.stdout).unwrap());
    for key in ["waypoints", "actions"] {
        let flat = |j: &serde_json::Value| -> Vec<f64> { j[key].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap())).collect() };
        let (g, c) = (flat(&jg), flat(&jc));
        assert_eq!(g.len(), c.len(), "{key}");
        let num: f64 = g.iter().zip(&c).map(|(a, b)| (a - b) * (a - b)).sum();
        let den: f64 = c.iter().map(|b| b * b).sum();
        let rel = (num / den.max(1e-30)).sqrt();
        assert!(rel <= 1e-4, "{key}: wgpu vs cpu relative L2 {rel:.2e}");
        eprintln!("{key}: wgpu vs cpu relative L2 {rel:.2e}");
    }
}
