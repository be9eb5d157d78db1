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
    for needle in [
        "synthesizing the `tiny` model",
        // a new scene each run; its own task is the instruction, compared with its ground truth
        "draws it again): ",
        "\"\ninstruction ids: [",
        "ground truth for ",
        "waypoint error: mean ",
        "waypoints",
        "action chunk [8 x 7]",
        "vision",
        "prefill",
        "latents",
        "spatial",
        "action",
    ] {
        assert!(stdout.contains(needle), "demo output lacks `{needle}`:\n{stdout}");
    }
    let img = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).unwrap())).read_info().unwrap();
    assert_eq!((img.info().width, img.info().height), (640, 480));
    // second run uses the cached model
    let o = Command::new(ftact_bin())
        .args(["demo", "--preset", "tiny", "--steps", "1", "--out", out.to_str().unwrap()])
        .env("FTACT_CACHE", &cache)
        .output()
        .unwrap();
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
        let flat = |j: &serde_json::Value| -> Vec<f64> {
            j[key].as_array().unwrap().iter().flat_map(|r| r.as_array().unwrap().iter().map(|v| v.as_f64().unwrap())).collect()
        };
        let (g, c) = (flat(&jg), flat(&jc));
        assert_eq!(g.len(), c.len(), "{key}");
        let num: f64 = g.iter().zip(&c).map(|(a, b)| (a - b) * (a - b)).sum();
        let den: f64 = c.iter().map(|b| b * b).sum();
        let rel = (num / den.max(1e-30)).sqrt();
        assert!(rel <= 1e-4, "{key}: wgpu vs cpu relative L2 {rel:.2e}");
        eprintln!("{key}: wgpu vs cpu relative L2 {rel:.2e}");
    }
}

/// `ftact synth --preset tiny` into a fresh directory (with the preset's tokenizer.json), and a
/// copy of it without tokenizer.json.
fn tiny_with_and_without_tokenizer(name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let d = scratch(name);
    let with = d.join("tiny");
    let o = Command::new(ftact_bin()).args(["synth", "--preset", "tiny", "--out", with.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(with.join("tokenizer.json").is_file());
    let without = d.join("no-tokenizer");
    std::fs::create_dir(&without).unwrap();
    for f in ["config.json", "ftact.json", "model.safetensors"] {
        std::fs::copy(with.join(f), without.join(f)).unwrap();
    }
    (with, without)
}

fn tiny_ids(text: &str) -> Vec<i64> {
    let t = ftact_model::tokenizer::Tokenizer::open(Path::new("presets/tiny/tokenizer.json")).unwrap();
    t.encode_to_vec(text, ftact_model::tokenizer::Specials::Ordinary).unwrap().into_iter().map(i64::from).collect()
}

fn ids_arg(ids: &[i64]) -> String {
    ids.iter().map(i64::to_string).collect::<Vec<_>>().join(",")
}

#[test]
fn run_and_demo_take_instruction_text() {
    let (model, bare) = tiny_with_and_without_tokenizer("instr-model");
    let dir = scratch("instr-run");
    let frame = dir.join("frame.png");
    let rgb: Vec<u8> = (0..64 * 48 * 3).map(|i| (i * 11 % 253) as u8).collect();
    write_png(&frame, 64, 48, png::ColorType::Rgb, png::BitDepth::Eight, &rgb);
    let run = |model: &Path, extra: &[&str]| {
        Command::new(ftact_bin())
            .args(["run", "--model", model.to_str().unwrap(), "--image", frame.to_str().unwrap(), "--state", "0.1,0.2,0.3,0.4,0.5,0.6,0.7", "--seed", "3"])
            .args(extra)
            .output()
            .unwrap()
    };
    let text = "pick up the red block";
    let ids = tiny_ids(text);
    let o = run(&model, &["--instruction", text, "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(j["instruction"], text);
    assert_eq!(j["instruction_ids"], serde_json::json!(ids));
    // the same step as the ids themselves
    let o = run(&model, &["--instruction-ids", &ids_arg(&ids), "--json"]);
    let k: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((&j["waypoints"], &j["actions"]), (&k["waypoints"], &k["actions"]));
    assert_eq!((k["instruction"].clone(), k["instruction_ids"].clone()), (serde_json::Value::Null, serde_json::json!(ids)));
    let o = run(&model, &["--instruction", text]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.starts_with(&format!("instruction: \"{text}\"\ninstruction ids: {ids:?}\nwaypoints:")), "{out}");

    // the engine's rules, exit 1; the flags' rules, exit 2
    let refused: &[(&str, &str)] = &[
        ("", "the instruction is empty"),
        ("pick <|im_start|> up", "<|im_start|>"),
        ("<|image_pad|>", "<|image_pad|>"),
        (&"zq".repeat(40), "more than prompt.max_instruction_tokens = 16"),
    ];
    for (t, needle) in refused {
        let o = run(&model, &["--instruction", t]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code() == Some(1) && e.contains(needle), "{t:?}: {e}");
    }
    for (extra, needle) in [(&["--instruction", "a", "--instruction-ids", "20"][..], "not both"), (&[][..], "--instruction or --instruction-ids is required")] {
        let o = run(&model, extra);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code() == Some(2) && e.contains(needle), "{extra:?}: {e}");
    }
    use std::os::unix::ffi::OsStrExt;
    let o = run(&model, &["--instruction"]);
    assert_eq!(o.status.code(), Some(2));
    let o = Command::new(ftact_bin())
        .args(["run", "--model", model.to_str().unwrap(), "--image", frame.to_str().unwrap(), "--instruction"])
        .arg(std::ffi::OsStr::from_bytes(b"pick \xff"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(2) && e.contains("--instruction") && e.contains("not UTF-8"), "{e}");
    // without tokenizer.json: ids still work, text is refused saying what is missing
    assert!(run(&bare, &["--instruction-ids", &ids_arg(&ids)]).status.success());
    let o = run(&bare, &["--instruction", text]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && e.contains("has no tokenizer.json") && e.contains("--instruction-ids"), "{e}");

    let demo = |model: &Path, extra: &[&str]| {
        Command::new(ftact_bin())
            .args(["demo", "--model", model.to_str().unwrap(), "--steps", "1", "--out", dir.join("demo.png").to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap()
    };
    // the demo's default instruction is text when the model has a tokenizer (on a frame of the
    // user's, the fixed default; on the built-in scene, the scene's task)
    let o = demo(&model, &["--image", frame.to_str().unwrap()]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains(&format!("instruction: \"{text}\"\ninstruction ids: {ids:?}\n")), "{out}");
    let o = demo(&model, &["--instruction", "stack the blocks"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains(&format!("instruction: \"stack the blocks\"\ninstruction ids: {:?}\n", tiny_ids("stack the blocks"))), "{out}");
    let o = demo(&model, &["--instruction-ids", "20,21"]);
    assert!(o.status.success() && String::from_utf8_lossy(&o.stdout).contains("instruction ids: [20, 21]\n"));
    // and illustrative ids without one; text is refused
    let o = demo(&bare, &[]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && out.contains("has no tokenizer.json: illustrative instruction ids") && out.contains("instruction ids: ["), "{out}");
    let o = demo(&bare, &["--instruction", text]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && e.contains("has no tokenizer.json"), "{e}");
}

#[test]
fn trace_tokenizes_the_instruction_input() {
    use ftact_offline::st_write::{self, Data};
    let (model, bare) = tiny_with_and_without_tokenizer("instr-trace-model");
    let dir = scratch("instr-trace");
    let (inp, out) = (dir.join("in.safetensors"), dir.join("out.safetensors"));
    let write = |instr: Vec<(&str, Vec<usize>, Data)>| {
        let mut t: Vec<(String, Vec<usize>, Data)> = vec![
            ("vision_embeds".into(), vec![4, 64], Data::F32((0..256).map(|i| (i as f32 * 0.37).sin()).collect())),
            ("image_grid_thw".into(), vec![1, 3], Data::I64(vec![1, 4, 4])),
            ("state".into(), vec![7], Data::F32(vec![0.1; 7])),
            ("seed".into(), vec![1], Data::I64(vec![5])),
        ];
        t.extend(instr.into_iter().map(|(n, s, d)| (n.to_string(), s, d)));
        st_write::write_all(&inp, &t).unwrap();
    };
    let trace = |model: &Path, out: &Path| {
        Command::new(ftact_bin())
            .args(["trace", "--model", model.to_str().unwrap(), "--inputs", inp.to_str().unwrap(), "--out", out.to_str().unwrap()])
            .output()
            .unwrap()
    };
    let text = "pick up the red block";
    let ids = tiny_ids(text);
    write(vec![("instruction", vec![text.len()], Data::U8(text.as_bytes().to_vec()))]);
    let o = trace(&model, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got = read_all(&out);
    let (shape, v) = &got["instruction_ids"];
    assert_eq!((shape.clone(), v.iter().map(|&x| x as i64).collect::<Vec<_>>()), (vec![ids.len()], ids.clone()));
    // the same step as the ids given as `instruction_ids`
    write(vec![("instruction_ids", vec![ids.len()], Data::I64(ids.clone()))]);
    let out2 = dir.join("out-ids.safetensors");
    assert!(trace(&model, &out2).status.success());
    let mut want = read_all(&out2);
    assert!(!want.contains_key("instruction_ids"), "written only when tokenized");
    want.insert("instruction_ids".into(), got["instruction_ids"].clone());
    assert_eq!(got, want);

    // refusals: the engine's text rules, the input rules; nothing written
    let _ = std::fs::remove_file(&out);
    let u8s = |b: &[u8]| vec![("instruction", vec![b.len()], Data::U8(b.to_vec()))];
    let long = "zq".repeat(40);
    type Inputs<'a> = Vec<(&'a str, Vec<usize>, Data)>;
    let cases: Vec<(Inputs, &str)> = vec![
        (u8s(b""), "the instruction is empty"),
        (u8s(b"pick \xff up"), "not UTF-8 (invalid byte at offset 5)"),
        (u8s(b"a <|im_start|>"), "<|im_start|>"),
        (u8s(long.as_bytes()), "more than prompt.max_instruction_tokens = 16"),
        (u8s(&vec![b'a'; 1 << 16]), "bound"),
        (vec![("instruction", vec![1, 4], Data::U8(b"pick".to_vec()))], "expected U8 [n]"),
        (vec![("instruction", vec![4], Data::F32(vec![0.0; 4]))], "U8"),
        (vec![("instruction", vec![4], Data::U8(b"pick".to_vec())), ("instruction_ids", vec![1], Data::I64(vec![20]))], "not both"),
        (vec![("instruction", vec![4], Data::U8(b"pick".to_vec())), ("input_ids", vec![3], Data::I64(vec![20, 21, 22]))], "give one of them"),
    ];
    for (instr, needle) in cases {
        let what = format!("{:?}", instr.iter().map(|(n, s, _)| (n, s)).collect::<Vec<_>>());
        write(instr);
        let o = trace(&model, &out);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code() == Some(1) && e.contains(needle) && e.contains("instruction"), "{what}: {e}");
        assert!(!out.exists(), "{what}: nothing written");
    }
    write(u8s(text.as_bytes()));
    let o = trace(&bare, &out);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && e.contains("has no tokenizer.json") && e.contains("`instruction_ids`"), "{e}");
}

#[test]
fn convert_copies_the_tokenizer_files_after_checking_them() {
    let (model, bare) = tiny_with_and_without_tokenizer("convert-tok-model");
    let dir = scratch("convert-tok");
    let convert = |src: &Path, out: &Path| {
        Command::new(ftact_bin()).args(["convert", "--model", src.to_str().unwrap(), "--out", out.to_str().unwrap(), "--weights", "q8_0"]).output().unwrap()
    };
    let out = dir.join("q8");
    let o = convert(&model, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["tokenizer.json", "tokenizer_config.json"] {
        assert_eq!(std::fs::read(out.join(f)).unwrap(), std::fs::read(model.join(f)).unwrap(), "{f}");
    }
    // without them, none are written
    let out = dir.join("q8-bare");
    assert!(convert(&bare, &out).status.success());
    assert!(!out.join("tokenizer.json").exists() && !out.join("tokenizer_config.json").exists());
    // a template given as text needs the tokenizer: it converts (the result is re-opened with it)
    let text_model = dir.join("template-text");
    std::fs::create_dir(&text_model).unwrap();
    for f in ["config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json"] {
        std::fs::copy(model.join(f), text_model.join(f)).unwrap();
    }
    let mut ft: serde_json::Value = serde_json::from_str(TINY_FTACT).unwrap();
    let p = ft["prompt"].as_object_mut().unwrap();
    p.remove("template");
    p.insert("template_text".into(), "<|im_start|>user\n{image}{instruction}<|im_end|>\n".into());
    std::fs::write(text_model.join("ftact.json"), ft.to_string()).unwrap();
    let out = dir.join("q8-text");
    let o = convert(&text_model, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(out.join("tokenizer.json")).unwrap(), std::fs::read(model.join("tokenizer.json")).unwrap());
    // a tokenizer.json that does not load fails the conversion with the tokenizer's message,
    // leaving nothing behind
    let broken = dir.join("broken");
    std::fs::create_dir(&broken).unwrap();
    for f in ["config.json", "ftact.json", "model.safetensors"] {
        std::fs::copy(model.join(f), broken.join(f)).unwrap();
    }
    let mut j: serde_json::Value = serde_json::from_slice(&std::fs::read(model.join("tokenizer.json")).unwrap()).unwrap();
    j["pre_tokenizer"] = serde_json::Value::Null;
    std::fs::write(broken.join("tokenizer.json"), j.to_string()).unwrap();
    let out = dir.join("q8-broken");
    let o = convert(&broken, &out);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && e.contains("tokenizer.json") && e.contains("pre_tokenizer"), "{e}");
    assert!(!out.exists());
    assert!(std::fs::read_dir(&dir).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().contains(".partial")));
}

/// `ftact scene` writes what the generator draws (the same bytes as `Scene::render`) and one JSON
/// line per scene; `demo --scene N` compares the scene's own task with its ground truth; both
/// refuse bad values before writing anything, and an output that is not new or empty.
#[test]
fn scene_writes_frames_and_ground_truth() {
    use ftact_offline::scene::Scene;
    let dir = scratch("scene-cli");
    let out = dir.join("scenes");
    let o = Command::new(ftact_bin())
        .args(["scene", "--out", out.to_str().unwrap(), "--seed", "40", "--count", "3", "--width", "96", "--height", "72"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines = std::fs::read_to_string(out.join("scenes.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 3);
    for (i, line) in lines.lines().enumerate() {
        let seed = 40 + i as u64;
        let j: serde_json::Value = serde_json::from_str(line).unwrap();
        let sc = Scene::generate(seed);
        let task = sc.task(seed).unwrap();
        assert_eq!((j["seed"].as_u64(), j["instruction"].as_str()), (Some(seed), Some(task.instruction.as_str())));
        assert_eq!(j["actions"].as_array().unwrap().len(), 16);
        assert_eq!(j["actions"][0].as_array().unwrap().len(), 14);
        let f = std::fs::File::open(out.join(format!("scene-{seed}.png"))).unwrap();
        let mut r = png::Decoder::new(std::io::BufReader::new(f)).read_info().unwrap();
        let mut buf = vec![0u8; r.output_buffer_size().unwrap()];
        let info = r.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (96, 72));
        assert!(buf[..info.buffer_size()] == sc.render(96, 72).unwrap()[..], "scene {seed}: the PNG is not the generator's frame");
    }
    // an output that is there and not empty is refused, and left as it was
    let o = Command::new(ftact_bin()).args(["scene", "--out", out.to_str().unwrap()]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && e.contains("new or empty directory"), "{e}");
    assert_eq!(std::fs::read_to_string(out.join("scenes.jsonl")).unwrap(), lines);
    let file = dir.join("a-file");
    std::fs::write(&file, b"mine").unwrap();
    let o = Command::new(ftact_bin()).args(["scene", "--out", file.to_str().unwrap()]).output().unwrap();
    assert!(o.status.code() == Some(1) && std::fs::read(&file).unwrap() == b"mine");
    // values out of range: usage errors naming the flag, nothing written
    let fresh = dir.join("fresh");
    for (extra, needle) in [
        (&["--count", "0"][..], "--count"),
        (&["--count", "100001"][..], "--count"),
        (&["--width", "4097"][..], "--width"),
        (&["--height", "0"][..], "--height"),
        (&["--horizon", "0"][..], "--horizon"),
        (&["--action-dim", "1025"][..], "--action-dim"),
        (&["--seed", "18446744073709551615", "--count", "2"][..], "the last seed"),
    ] {
        let o = Command::new(ftact_bin()).args(["scene", "--out", fresh.to_str().unwrap()]).args(extra).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.code() == Some(2) && e.contains(needle), "{extra:?}: {e}");
        assert!(!fresh.exists());
    }
    // the demo on a given scene: the scene's task, its ground truth and the error
    let cache = scratch("scene-demo-cache");
    let png_out = cache.join("demo.png");
    let demo = |extra: &[&str]| {
        Command::new(ftact_bin())
            .args(["demo", "--preset", "tiny", "--steps", "1", "--out", png_out.to_str().unwrap()])
            .args(extra)
            .env("FTACT_CACHE", &cache)
            .output()
            .unwrap()
    };
    let o = demo(&["--scene", "11"]);
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{s}{}", String::from_utf8_lossy(&o.stderr));
    let sc = Scene::generate(11);
    assert!(s.contains("scene 11 (`--scene 11` draws it again)") && s.contains("ground truth for") && s.contains("waypoint error: mean"), "{s}");
    // an instruction that names a block of the scene is compared; one that names none is not
    let named = format!("pick up the {} block", sc.color_name(0));
    let o = demo(&["--scene", "11", "--instruction", &named]);
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && s.contains(&format!("ground truth for Pick on the {} block", sc.color_name(0))), "{s}");
    let o = demo(&["--scene", "11", "--instruction", "wave"]);
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success() && s.contains("names no block of this scene") && !s.contains("ground truth for"), "{s}");
    let o = demo(&["--scene", "11", "--image", png_out.to_str().unwrap()]);
    assert!(o.status.code() == Some(2) && String::from_utf8_lossy(&o.stderr).contains("--image or --scene"));
    let o = demo(&["--scene", "x"]);
    assert!(o.status.code() == Some(2) && String::from_utf8_lossy(&o.stderr).contains("--scene"));
}

/// `run` without `--state` steps with a zero state: the same output as giving the zeros.
#[test]
fn run_without_state_uses_zeros() {
    let model = tiny_model("run-nostate", ftact_quant::WType::F32);
    let dir = scratch("run-nostate-frame");
    let frame = dir.join("frame.png");
    let rgb: Vec<u8> = (0..64 * 48 * 3).map(|i| (i * 7 % 251) as u8).collect();
    write_png(&frame, 64, 48, png::ColorType::Rgb, png::BitDepth::Eight, &rgb);
    let run = |extra: &[&str]| {
        let o = Command::new(ftact_bin())
            .args(["run", "--model", model.to_str().unwrap(), "--image", frame.to_str().unwrap(), "--instruction-ids", "20,21", "--json"])
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{extra:?}: {}", String::from_utf8_lossy(&o.stderr));
        let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (j["waypoints"].clone(), j["actions"].clone())
    };
    let zeros = ["0"; 7].join(",");
    assert_eq!(run(&[]), run(&["--state", &zeros]));
    assert_ne!(run(&[]).1, run(&["--state", "1,1,1,1,1,1,1"]).1);
    // the help says so
    let o = Command::new(ftact_bin()).args(["run", "--help"]).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("(default: all zeros)"));
}
