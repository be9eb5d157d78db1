//! Quantized model files: q8_0 bit-exact with gguf-py, the converter (rules, refusal to
//! re-quantize, nothing half-written), `inspect`, the 3b size budget, and clear errors for
//! corrupt files (wrong scale count, NaN/Inf scales, truncated data, unknown format), and the
//! activations switch (`quant.activations`, `--exact-activations`).

mod common;

use std::path::{Path, PathBuf};

use common::*;
use ftact_model::{store, Config, ModelDir};
use ftact_offline::convert::{self, Target};
use ftact_quant::{encode_mat, WType};

#[test]
fn q8_0_is_bit_exact_with_gguf() {
    // tests/fixtures/quant/q8_0_golden.safetensors: rows and their blocks from gguf-py's
    // Q8_0.quantize_blocks (tools/reference/gen_fixtures.py `write_q8_0_golden`).
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/quant/q8_0_golden.safetensors");
    let st = store::open_file(&p).unwrap();
    for (x, q) in [("x", "q8_0"), ("x_odd", "q8_0_odd")] {
        let (shape, v) = st.read_f32(x).unwrap().unwrap();
        let (qs, want) = st.read_u8(q).unwrap().unwrap();
        let mut got = Vec::new();
        encode_mat(WType::Q8_0, &v, shape[1], &mut got);
        assert_eq!(qs, vec![shape[0], shape[1].div_ceil(32) * 34]);
        let diff = got.iter().zip(want).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "{x}: {diff} bytes differ from gguf-py");
        eprintln!("{x} {shape:?}: {} blocks bit-exact with gguf-py", got.len() / 34);
    }
}

/// A tiny f32 model converted to `t`.
fn converted_tiny(name: &str, t: Target) -> (PathBuf, PathBuf) {
    let src = tiny_model(&format!("{name}-src"), WType::F32);
    let out = scratch(name).join("q");
    let s = convert::convert(&src, &out, t, |_, _| {}).unwrap();
    eprintln!("{s}");
    (src, out)
}

fn ft_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("ftact.json")).unwrap()).unwrap()
}

fn open_err(dir: &Path) -> String {
    match ModelDir::open(dir).and_then(|m| m.model().map(|_| ())) {
        Ok(()) => panic!("{} opened", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn convert_writes_the_documented_layout() {
    let (src, out) = converted_tiny("conv-layout", Target::Q8_0);
    let ft = ft_json(&out);
    assert_eq!(ft["quant"]["format"], "q8_0");
    assert_eq!(ft["quant"]["source_dtype"], "F32");
    let md = ModelDir::open(&out).unwrap();
    md.model().unwrap();
    let srcst = store::open_dir(&src).unwrap();
    let tensors = ft["quant"]["tensors"].as_object().unwrap();
    for name in srcst.names() {
        let s = srcst.info(name).unwrap();
        let o = md.store.info(name).unwrap();
        assert_eq!(o.shape, s.shape, "{name}");
        let quantized = name.ends_with(".weight") && s.shape.len() >= 2;
        assert_eq!(tensors.contains_key(name), quantized, "{name}");
        if quantized {
            let cols: usize = s.shape[1..].iter().product();
            assert_eq!(o.dtype_name, "Q8_0");
            assert_eq!(o.stored_shape, vec![s.shape[0], cols.div_ceil(32) * 34], "{name}");
        } else {
            // norms, biases, spatial tokens, x_pos_embed: the source bytes
            assert_eq!(o.dtype_name, "F32", "{name}");
            assert_eq!(md.store.bytes(o), srcst.bytes(s), "{name}");
        }
    }
    // f16: matrices F16, no tensor list
    let (_, out16) = converted_tiny("conv-f16", Target::F16);
    let ft = ft_json(&out16);
    assert_eq!(ft["quant"]["format"], "f16");
    assert!(ft["quant"].get("tensors").is_none());
    let md = ModelDir::open(&out16).unwrap();
    assert_eq!(md.store.info("model.layers.0.mlp.up_proj.weight").unwrap().dtype_name, "F16");
    assert_eq!(md.store.info("model.norm.weight").unwrap().dtype_name, "F32");
    md.model().unwrap();
}

#[test]
fn convert_refuses_to_requantize_and_leaves_nothing_behind() {
    let (src, out) = converted_tiny("conv-refuse", Target::Q8_0);
    for t in [Target::Q8_0, Target::F16] {
        let again = out.with_file_name(format!("again-{}", t.name()));
        let e = convert::convert(&out, &again, t, |_, _| {}).unwrap_err().to_string();
        assert!(e.contains("already converted") && e.contains("q8_0"), "{e}");
        assert!(!again.exists());
    }
    // an existing, non-empty output directory is not overwritten
    let e = convert::convert(&src, &out, Target::Q8_0, |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("already exists"), "{e}");
    // a failure half-way (a NaN weight in the source) leaves neither OUT nor OUT.partial
    let bad = scratch("conv-nan");
    for f in ["config.json", "ftact.json", "model.safetensors"] {
        std::fs::copy(src.join(f), bad.join(f)).unwrap();
    }
    let off = data_offset(&bad.join("model.safetensors"), "model.layers.1.mlp.down_proj.weight");
    patch(&bad.join("model.safetensors"), off + 4 * 5, &f32::NAN.to_le_bytes());
    let dst = bad.with_file_name("conv-nan-out");
    let e = convert::convert(&bad, &dst, Target::Q8_0, |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("model.layers.1.mlp.down_proj.weight") && e.contains("NaN"), "{e}");
    assert!(!dst.exists());
    assert!(!bad.with_file_name("conv-nan-out.partial").exists());
    // f16 refuses values f16 cannot hold
    patch(&bad.join("model.safetensors"), off + 4 * 5, &1e6f32.to_le_bytes());
    let e = convert::convert(&bad, &dst, Target::F16, |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("65504"), "{e}");
    assert!(!dst.exists());
}

#[test]
fn convert_reads_sharded_bf16_checkpoints() {
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bf16_t5_cfg5_gqa4_2img_lmhead_sharded/model");
    let out = scratch("conv-sharded").join("q");
    convert::convert(&fx, &out, Target::Q8_0, |_, _| {}).unwrap();
    let ft = ft_json(&out);
    assert_eq!(ft["quant"]["source_dtype"], "BF16");
    // transformers-5 names are kept as the checkpoint spells them
    assert!(ft["quant"]["tensors"].as_object().unwrap().keys().any(|k| k.starts_with("model.language_model.")));
    let text = convert::inspect(&out).unwrap();
    eprintln!("{text}");
    for c in ["vision", "text", "plan", "action"] {
        assert!(text.lines().any(|l| l.starts_with(c) && l.contains("total")), "{c} missing:\n{text}");
    }
    assert!(text.contains("Q8_0") && text.contains("BF16"));
}

#[test]
fn q8_0_3b_is_under_30_percent_of_f32() {
    let (_, c, f) = ("3b", include_str!("../presets/3b/config.json"), include_str!("../presets/3b/ftact.json"));
    let cfg = Config::parse(c, f).unwrap();
    let f32b = convert::manifest_bytes(&cfg, WType::F32, None);
    let q8 = convert::manifest_bytes(&cfg, WType::F32, Some(Target::Q8_0));
    let f16 = convert::manifest_bytes(&cfg, WType::F32, Some(Target::F16));
    let bf16_q8 = convert::manifest_bytes(&cfg, WType::BF16, Some(Target::Q8_0));
    eprintln!(
        "3b: f32 {:.2} GB, f16 {:.2} GB ({:.1}%), q8_0 {:.2} GB ({:.1}% of f32; {:.2} GB from a bf16 checkpoint)",
        f32b as f64 / 1e9,
        f16 as f64 / 1e9,
        100.0 * f16 as f64 / f32b as f64,
        q8 as f64 / 1e9,
        100.0 * q8 as f64 / f32b as f64,
        bf16_q8 as f64 / 1e9
    );
    assert!((q8 as f64) < 0.30 * f32b as f64);
}

/// Absolute file offset of a tensor's data.
fn data_offset(file: &Path, name: &str) -> usize {
    let b = std::fs::read(file).unwrap();
    let hl = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let h: serde_json::Value = serde_json::from_slice(&b[8..8 + hl]).unwrap();
    8 + hl + h[name]["data_offsets"][0].as_u64().unwrap() as usize
}

fn patch(file: &Path, off: usize, bytes: &[u8]) {
    let mut b = std::fs::read(file).unwrap();
    b[off..off + bytes.len()].copy_from_slice(bytes);
    std::fs::write(file, b).unwrap();
}

#[test]
fn corrupt_quantized_files_get_clear_errors() {
    let (_, good) = converted_tiny("corrupt", Target::Q8_0);
    let copy = |tag: &str| {
        let d = scratch(&format!("corrupt-{tag}"));
        for f in ["config.json", "ftact.json", "model.safetensors"] {
            std::fs::copy(good.join(f), d.join(f)).unwrap();
        }
        d
    };
    let t = "model.layers.2.mlp.gate_proj.weight";
    let edit_ft = |d: &Path, f: &dyn Fn(&mut serde_json::Value)| {
        let mut v = ft_json(d);
        f(&mut v);
        std::fs::write(d.join("ftact.json"), serde_json::to_string(&v).unwrap()).unwrap();
    };

    // wrong scale count: the listed shape needs one more block per row than the file holds
    let d = copy("scales");
    edit_ft(&d, &|v| {
        let s = v["quant"]["tensors"][t].as_array().unwrap().clone();
        v["quant"]["tensors"][t] = serde_json::json!([s[0], s[1].as_u64().unwrap() + 32]);
    });
    let e = open_err(&d);
    assert!(e.contains("wrong scale count") && e.contains(t), "{e}");

    // NaN and Inf scales: found at open, with tensor, row and block
    for (tag, bits) in [("nan", 0x7E00u16), ("inf", 0xFC00u16)] {
        let d = copy(tag);
        let f = d.join("model.safetensors");
        let rb = 64usize.div_ceil(32) * 34; // tiny gate_proj is [ffn 128, hidden 64]: 2 blocks per row
        patch(&f, data_offset(&f, t) + 3 * rb + 34, &bits.to_le_bytes()); // row 3, block 1
        let e = open_err(&d);
        assert!(e.contains("non-finite scale") && e.contains(t) && e.contains("row 3 block 1"), "{tag}: {e}");
    }

    // truncated data
    let d = copy("trunc");
    let f = d.join("model.safetensors");
    let len = std::fs::metadata(&f).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&f).unwrap().set_len(len - 100).unwrap();
    let e = open_err(&d);
    assert!(e.contains("outside the file"), "{e}");

    // an unknown format name
    let d = copy("fmt");
    edit_ft(&d, &|v| v["quant"]["format"] = "q4_0".into());
    let e = open_err(&d);
    assert!(e.contains("quant.format") && e.contains("q4_0"), "{e}");

    // a listed tensor that is not U8, a listed tensor that does not exist, an unknown field
    let d = copy("dtype");
    edit_ft(&d, &|v| v["quant"]["tensors"]["model.norm.weight"] = serde_json::json!([64, 1]));
    let e = open_err(&d);
    assert!(e.contains("model.norm.weight") && e.contains("U8"), "{e}");
    let d = copy("missing");
    edit_ft(&d, &|v| v["quant"]["tensors"]["model.layers.9.nope.weight"] = serde_json::json!([4, 64]));
    let e = open_err(&d);
    assert!(e.contains("model.layers.9.nope.weight"), "{e}");
    let d = copy("field");
    edit_ft(&d, &|v| v["quant"]["block"] = 64.into());
    let e = open_err(&d);
    assert!(e.contains("quant.block") && e.contains("unknown"), "{e}");
    // U8 blocks in a model without the quant section are refused, not misread
    let d = copy("noquant");
    edit_ft(&d, &|v| {
        v.as_object_mut().unwrap().remove("quant");
    });
    let e = open_err(&d);
    assert!(e.contains("U8") && e.contains("quant.tensors"), "{e}");
}

/// `quant.activations` (ftact.json) and `--exact-activations` choose the same arithmetic: a q8_0
/// model traced with the flag and a copy whose ftact.json says `f32` agree bit for bit, and
/// both differ from the default (int8); bad values and non-q8_0 models are refused by name.
#[test]
fn the_activations_switch_in_the_file_and_on_the_command_line() {
    let fx = &model_fixtures()[0];
    let d = scratch("activations-switch");
    let q8 = d.join("q8_0");
    convert::convert(&fx.join("model"), &q8, Target::Q8_0, |_, _| {}).unwrap();
    let f32_dir = d.join("q8_0-f32");
    std::fs::create_dir_all(&f32_dir).unwrap();
    for e in std::fs::read_dir(&q8).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, f32_dir.join(p.file_name().unwrap())).unwrap();
    }
    let set = |dir: &Path, v: serde_json::Value| {
        let mut j = ft_json(dir);
        j["quant"]["activations"] = v;
        std::fs::write(dir.join("ftact.json"), serde_json::to_string(&j).unwrap()).unwrap();
    };
    set(&f32_dir, serde_json::json!("f32"));
    let trace = |model: &Path, tag: &str, extra: &[&str]| {
        let out = d.join(format!("{tag}.safetensors"));
        let inputs = fx.join("trace_embeds.safetensors");
        let mut args = vec!["trace", "--model", model.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        let o = std::process::Command::new(ftact_bin()).args(&args).output().unwrap();
        assert!(o.status.success(), "{tag}: {}", String::from_utf8_lossy(&o.stderr));
        read_all(&out)
    };
    let int8 = trace(&q8, "int8", &[]);
    let flag = trace(&q8, "flag", &["--exact-activations"]);
    let file = trace(&f32_dir, "file", &[]);
    let both = trace(&f32_dir, "both", &["--exact-activations"]);
    for n in ["prefill_hidden", "latents", "waypoints", "actions"] {
        assert_eq!(flag[n], file[n], "{n}: --exact-activations and quant.activations = f32 differ");
        assert_eq!(flag[n], both[n], "{n}");
        assert_ne!(int8[n], flag[n], "{n}: int8 and f32 activations gave the same result");
    }
    // int8 written out is the default
    set(&f32_dir, serde_json::json!("int8"));
    assert_eq!(trace(&f32_dir, "int8-file", &[])["latents"], int8["latents"]);
    for (v, want) in [(serde_json::json!("int4"), "`int4`"), (serde_json::json!(8), "expected a string"), (serde_json::json!(null), "expected a string")] {
        set(&f32_dir, v);
        let e = open_err(&f32_dir);
        assert!(e.contains("quant.activations") && e.contains(want), "{e}");
    }
    // an f16 model has no activation choice to make
    let f16 = d.join("f16");
    convert::convert(&fx.join("model"), &f16, Target::F16, |_, _| {}).unwrap();
    set(&f16, serde_json::json!("f32"));
    let e = open_err(&f16);
    assert!(e.contains("quant.activations") && e.contains("only `q8_0` models"), "{e}");
}
