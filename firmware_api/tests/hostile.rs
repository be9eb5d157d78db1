//! A C host that survives (issue 11): tests/c/test_hostile.c, built against the installed header
//! and library, calls `ftact_open` on hostile model directories prepared here (missing files,
//! bad JSON, duplicate keys at several depths, sizes past every bound, wrapping products,
//! special files, truncated and inconsistent safetensors), `ftact_open` with hostile option
//! structs, hostile calls on an open engine, and hostile instruction texts through
//! `ftact_set_instruction` (invalid UTF-8 of every kind, lengths past the bound over a buffer at
//! the end of a page, NULL, special tokens, too many tokens, no tokenizer.json). For each: a negative status (the one listed),
//! `ftact_last_error(NULL)` naming the problem, the out-parameter untouched, and the process
//! still alive. Each directory runs first in a forked child, so that a case that still crashes
//! or hangs is reported by name (`NAME: crashed with signal N`) and the rest still run; the cases
//! that passed then run again one after another in one process.

mod common;
use common::*;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{json, Value};

const IO: i32 = ftact::FTACT_E_IO;
const FORMAT: i32 = ftact::FTACT_E_MODEL_FORMAT;

/// One hostile directory: its name, the status it must get, a text its message must contain.
struct Case {
    name: String,
    want: i32,
    needle: String,
    dir: PathBuf,
}

struct Cases {
    root: PathBuf,
    base: PathBuf,
    list: Vec<Case>,
}

impl Cases {
    /// A copy of the base model (weights linked, not copied) for the next case.
    fn dir(&mut self) -> PathBuf {
        let d = self.root.join(format!("case-{}", self.list.len()));
        std::fs::create_dir_all(&d).unwrap();
        for f in ["config.json", "ftact.json"] {
            std::fs::copy(self.base.join(f), d.join(f)).unwrap();
        }
        std::os::unix::fs::symlink(self.base.join("model.safetensors"), d.join("model.safetensors")).unwrap();
        d
    }

    fn push(&mut self, name: impl Into<String>, want: i32, needle: impl Into<String>, dir: PathBuf) {
        let name: String = name.into();
        assert!(!name.contains('\t') && !name.contains('\n'));
        self.list.push(Case { name, want, needle: needle.into(), dir });
    }

    /// A case whose `file` (config.json / ftact.json) is the base's with `path` set to `v`.
    fn set(&mut self, file: &str, path: &str, v: Value, want: i32, needle: &str) {
        let name = format!("{file} {path} = {}", short(&v));
        let d = self.dir();
        let mut j: Value = serde_json::from_str(&std::fs::read_to_string(d.join(file)).unwrap()).unwrap();
        let mut cur = &mut j;
        let parts: Vec<&str> = path.split('.').collect();
        for p in &parts[..parts.len() - 1] {
            cur = cur.get_mut(*p).unwrap_or_else(|| panic!("{file} has no {path}"));
        }
        let last = parts[parts.len() - 1];
        assert!(cur.get(last).is_some(), "{file} has no {path}");
        cur[last] = v;
        std::fs::write(d.join(file), serde_json::to_string_pretty(&j).unwrap()).unwrap();
        self.push(name, want, needle, d);
    }

    /// A case whose `file` holds `text`.
    fn text(&mut self, name: &str, file: &str, text: &[u8], want: i32, needle: &str) {
        let d = self.dir();
        let _ = std::fs::remove_file(d.join(file));
        std::fs::write(d.join(file), text).unwrap();
        self.push(name, want, needle, d);
    }

    fn write(&self, path: &Path) {
        let mut s = String::new();
        for c in &self.list {
            writeln!(s, "{}\t{}\t{}\t{}", c.name, c.want, c.needle, c.dir.display()).unwrap();
        }
        std::fs::write(path, s).unwrap();
    }
}

fn short(v: &Value) -> String {
    let s = v.to_string();
    if s.len() > 60 {
        format!("{}...", &s[..60])
    } else {
        s
    }
}

/// The base model's file with the first `"key": value` after `anchor` repeated (a duplicate key,
/// the second with another value).
fn duplicate(text: &str, anchor: &str, key: &str, other: &str) -> String {
    let at = text.find(anchor).unwrap_or_else(|| panic!("no {anchor}")) + anchor.len();
    let k = format!("\"{key}\":");
    let i = at + text[at..].find(&k).unwrap_or_else(|| panic!("no {key} after {anchor}"));
    format!("{}\"{key}\": {other},\n{}", &text[..i], &text[i..])
}

/// A safetensors file: the 8-byte header length (the header's length plus `len_delta`), the
/// JSON header `header` and `data` as the data section.
fn safetensors_bytes(header: &str, len_delta: i64, data: &[u8]) -> Vec<u8> {
    let n = (header.len() as i64 + len_delta) as u64;
    let mut b = n.to_le_bytes().to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend_from_slice(data);
    b
}

fn mkfifo(p: &Path) {
    let c = std::ffi::CString::new(p.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: a valid C path
    assert_eq!(unsafe { libc_mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo {}", p.display());
}

extern "C" {
    #[link_name = "mkfifo"]
    fn libc_mkfifo(path: *const std::ffi::c_char, mode: u32) -> i32;
}

fn build_cases(root: &Path) -> Cases {
    let base = tiny_model(&root.join("base"));
    let mut cs = Cases { root: root.to_path_buf(), base: base.clone(), list: Vec::new() };

    // ---- missing files and directories
    let gone = root.join("no-such-model");
    cs.push("missing directory", IO, gone.display().to_string(), gone);
    let file_not_dir = base.join("config.json");
    cs.push("a file given as the directory", IO, "not a directory", file_not_dir);
    for f in ["config.json", "ftact.json", "model.safetensors"] {
        let d = cs.dir();
        std::fs::remove_file(d.join(f)).unwrap();
        cs.push(format!("missing {f}"), IO, if f == "model.safetensors" { "safetensors" } else { f }, d);
    }
    let d = cs.dir();
    for f in ["config.json", "ftact.json", "model.safetensors"] {
        std::fs::remove_file(d.join(f)).unwrap();
    }
    cs.push("empty directory", IO, "config.json", d);

    // ---- bad JSON, in both files
    for f in ["config.json", "ftact.json"] {
        for (what, t, want) in [
            ("empty", &b""[..], FORMAT),
            ("truncated object", b"{\"format\": ", FORMAT),
            ("not JSON", b"not json at all", FORMAT),
            ("an array", b"[1, 2, 3]", FORMAT),
            ("not UTF-8", b"\x00\xff\xfe\x01{}", IO),
            ("trailing garbage", b"{} }", FORMAT),
        ] {
            cs.text(&format!("{f}: {what}"), f, t, want, f);
        }
        let deep = format!("{}{}", "[".repeat(100_000), "]".repeat(100_000));
        cs.text(&format!("{f}: 100000 nested arrays"), f, deep.as_bytes(), FORMAT, f);
        let deep = format!("{}1{}", "{\"a\":".repeat(50_000), "}".repeat(50_000));
        cs.text(&format!("{f}: 50000 nested objects"), f, deep.as_bytes(), FORMAT, f);
    }

    // ---- duplicate keys at several depths
    let cfg = std::fs::read_to_string(base.join("config.json")).unwrap();
    let ft = std::fs::read_to_string(base.join("ftact.json")).unwrap();
    for (anchor, key, other) in
        [("{", "hidden_size", "128"), ("\"vision_config\"", "depth", "3"), ("\"rope_scaling\"", "mrope_section", "[4, 2, 2]"), ("{", "vocab_size", "512")]
    {
        let t = duplicate(&cfg, anchor, key, other);
        cs.text(&format!("config.json: duplicate {key} (in {anchor})"), "config.json", t.as_bytes(), FORMAT, key);
    }
    for (anchor, key, other) in [
        ("{", "format", "\"ftact/1\""),
        ("\"plan\"", "latent_steps", "7"),
        ("\"sampler\"", "steps", "5"),
        ("\"image\"", "height", "56"),
        ("\"waypoint_head\"", "activation", "\"relu\""),
    ] {
        let t = duplicate(&ft, anchor, key, other);
        cs.text(&format!("ftact.json: duplicate {key} (in {anchor})"), "ftact.json", t.as_bytes(), FORMAT, key);
    }

    // ---- sizes past every bound, and wrapping products (issue 11's list first)
    let big = |e: u32| json!(1u64 << e);
    cs.set("ftact.json", "plan.latent_steps", json!(1_000_000_000u64), FORMAT, "latent_steps");
    cs.set("ftact.json", "prompt.max_instruction_tokens", json!(1_000_000_000_000u64), FORMAT, "max_instruction_tokens");
    cs.set("ftact.json", "image.height", json!(28_000_000u64), FORMAT, "image.height");
    cs.set("config.json", "num_hidden_layers", json!(1_000_000_000_000u64), FORMAT, "num_hidden_layers");
    cs.set("config.json", "vision_config.depth", json!(1_000_000_000_000u64), FORMAT, "depth");
    cs.set("ftact.json", "plan.latent_steps", json!(1u64 << 63), FORMAT, "latent_steps");
    cs.set("ftact.json", "plan.latent_steps", json!(65535), FORMAT, "latent_steps");
    cs.set("ftact.json", "action.sampler.steps", json!(2_000_000), FORMAT, "steps");
    cs.set("ftact.json", "plan.bridge_token_ids", json!(vec![20; 100_000]), FORMAT, "bridge_token_ids");
    let mut tpl = vec![10i64; 200_000];
    tpl[100] = -1;
    tpl[101] = -2;
    cs.set("ftact.json", "prompt.template", json!(tpl), FORMAT, "template");
    for f in ["patch_size", "spatial_patch_size", "spatial_merge_size"] {
        cs.set("config.json", &format!("vision_config.{f}"), big(32), FORMAT, f);
    }
    cs.set("config.json", "rope_scaling.mrope_section", json!([u64::MAX, 9, 0]), FORMAT, "mrope_section");
    cs.set("config.json", "rope_scaling.mrope_section", json!([1u64 << 63, 1u64 << 63, 8]), FORMAT, "mrope_section");
    cs.set("config.json", "rms_norm_eps", json!(1e300), FORMAT, "rms_norm_eps");
    cs.set("ftact.json", "action.norm_eps", json!(1e-300), FORMAT, "norm_eps");
    // the class: every size field of both files at several huge values
    let sizes_ft = [
        "image.height",
        "image.width",
        "prompt.max_instruction_tokens",
        "plan.latent_steps",
        "plan.spatial_tokens",
        "plan.waypoint_head.hidden",
        "action.hidden_size",
        "action.depth",
        "action.num_heads",
        "action.horizon",
        "action.action_dim",
        "action.sampler.steps",
        "action.sampler.train_timesteps",
    ];
    let sizes_cfg = [
        "hidden_size",
        "intermediate_size",
        "num_attention_heads",
        "num_hidden_layers",
        "num_key_value_heads",
        "vocab_size",
        "vision_config.depth",
        "vision_config.hidden_size",
        "vision_config.intermediate_size",
        "vision_config.num_heads",
        "vision_config.out_hidden_size",
        "vision_config.window_size",
        "vision_config.temporal_patch_size",
    ];
    for v in [big(32), json!(28u64 << 32), big(62), big(63), json!(u64::MAX)] {
        for f in sizes_ft {
            let leaf = f.rsplit('.').next().unwrap();
            cs.set("ftact.json", f, v.clone(), FORMAT, leaf);
        }
        for f in sizes_cfg {
            let leaf = f.rsplit('.').next().unwrap();
            cs.set("config.json", f, v.clone(), FORMAT, leaf);
        }
    }
    // numbers of the wrong kind for a size
    for v in [json!(-1), json!(1e9), json!(2.5), json!("56"), json!(null), json!(1e300)] {
        cs.set("ftact.json", "plan.latent_steps", v.clone(), FORMAT, "latent_steps");
        cs.set("config.json", "num_hidden_layers", v, FORMAT, "num_hidden_layers");
    }

    // ---- special files where regular files are read (never blocks, never reads a device)
    for f in ["model.safetensors", "config.json", "ftact.json"] {
        let d = cs.dir();
        std::fs::remove_file(d.join(f)).unwrap();
        mkfifo(&d.join(f));
        cs.push(format!("a FIFO as {f}"), IO, "regular", d);
        let d = cs.dir();
        std::fs::remove_file(d.join(f)).unwrap();
        std::fs::create_dir(d.join(f)).unwrap();
        cs.push(format!("a directory as {f}"), IO, f, d);
        for dev in ["/dev/zero", "/dev/null"] {
            let d = cs.dir();
            std::fs::remove_file(d.join(f)).unwrap();
            std::os::unix::fs::symlink(dev, d.join(f)).unwrap();
            cs.push(format!("a symlink to {dev} as {f}"), IO, "regular", d);
        }
        let d = cs.dir();
        std::fs::remove_file(d.join(f)).unwrap();
        std::os::unix::fs::symlink(root.join("nowhere"), d.join(f)).unwrap();
        cs.push(format!("a dangling symlink as {f}"), IO, f, d);
    }

    // ---- truncated and inconsistent safetensors
    let st = std::fs::read(base.join("model.safetensors")).unwrap();
    let hlen = u64::from_le_bytes(st[..8].try_into().unwrap()) as usize;
    for (what, cut) in [
        ("0 bytes", 0),
        ("4 bytes", 4),
        ("8 bytes", 8),
        ("half the header", 8 + hlen / 2),
        ("the header only", 8 + hlen),
        ("half the data", 8 + hlen + (st.len() - 8 - hlen) / 2),
        ("one byte short", st.len() - 1),
    ] {
        cs.text(&format!("safetensors truncated to {what}"), "model.safetensors", &st[..cut], FORMAT, "safetensors");
    }
    for (what, n) in
        [("2^64-1", u64::MAX), ("2^63", 1u64 << 63), ("the file length", st.len() as u64), ("hlen + 4 (stale)", hlen as u64 + 4), ("hlen - 4", hlen as u64 - 4)]
    {
        let mut b = st.clone();
        b[..8].copy_from_slice(&n.to_le_bytes());
        cs.text(&format!("safetensors header length {what}"), "model.safetensors", &b, FORMAT, "safetensors");
    }
    let t = r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#;
    cs.text("safetensors duplicate tensor name", "model.safetensors", &safetensors_bytes(t, 0, &[0; 8]), FORMAT, "duplicate");
    for (what, h, needle) in [
        ("shape product wraps", r#"{"a":{"dtype":"F32","shape":[4294967296,4294967296,16],"data_offsets":[0,0]}}"#, "`a`"),
        ("offsets past the data", r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,18446744073709551615]}}"#, "`a`"),
        ("offsets reversed", r#"{"a":{"dtype":"F32","shape":[0],"data_offsets":[8,0]}}"#, "`a`"),
        ("unknown dtype", r#"{"a":{"dtype":"F99","shape":[2],"data_offsets":[0,8]}}"#, "F99"),
        ("negative shape", r#"{"a":{"dtype":"F32","shape":[-2],"data_offsets":[0,8]}}"#, "shape"),
    ] {
        cs.text(&format!("safetensors {what}"), "model.safetensors", &safetensors_bytes(h, 0, &[0; 8]), FORMAT, needle);
    }
    cs
}

#[test]
fn a_c_host_survives_hostile_model_directories() {
    let d = scratch("hostile-dirs");
    let cs = build_cases(&d);
    let file = d.join("cases.txt");
    cs.write(&file);
    let exe = compile(&[crate_dir().join("tests/c/test_hostile.c")], &d.join("test_hostile"), false, &[]);
    let out = Command::new(&exe).arg("dirs").arg(&file).output().unwrap();
    let so = String::from_utf8_lossy(&out.stdout);
    let se = String::from_utf8_lossy(&out.stderr);
    println!("{so}");
    let failed: Vec<&str> = so.lines().filter(|l| l.starts_with("FAIL")).collect();
    assert!(
        out.status.success() && failed.is_empty() && so.contains(&format!("test_hostile dirs: {} cases, 0 failed", cs.list.len())),
        "{} of {} hostile directories failed ({}):\n{}\nstderr:\n{se}",
        failed.len(),
        cs.list.len(),
        out.status,
        failed.join("\n")
    );
}

#[test]
fn a_c_host_survives_hostile_options() {
    let d = scratch("hostile-options");
    let m = tiny_model(&d.join("tiny"));
    let exe = compile(&[crate_dir().join("tests/c/test_hostile.c")], &d.join("test_hostile"), false, &[]);
    let out = run(Command::new(&exe).arg("options").arg(&m));
    assert!(out.contains(", 0 failed") && !out.contains("FAIL"), "{out}");
}

#[test]
fn a_c_host_survives_hostile_calls_on_an_open_engine() {
    let d = scratch("hostile-calls");
    let m = tiny_model(&d.join("tiny"));
    let exe = compile(&[crate_dir().join("tests/c/test_hostile.c")], &d.join("test_hostile"), false, &[]);
    let out = run(Command::new(&exe).arg("calls").arg(&m));
    assert!(out.contains(", 0 failed") && !out.contains("FAIL"), "{out}");
}

#[test]
fn a_c_host_survives_hostile_instruction_texts() {
    let d = scratch("hostile-text");
    let m = text_model(&d.join("tiny"));
    let plain = tiny_model(&d.join("tiny-ids-only"));
    let bound = tiny_tokenizer().text_capacity(16).unwrap();
    let exe = compile(&[crate_dir().join("tests/c/test_hostile.c")], &d.join("test_hostile"), false, &[]);
    let out = run(Command::new(&exe).arg("text").arg(&m).arg(&plain).arg(bound.to_string()));
    assert!(out.contains("test_hostile text: ") && out.contains(", 0 failed") && !out.contains("FAIL"), "{out}");
}
