//! `import_rdt`: RDT-1B checkpoints (torch zip and safetensors, generated with RDT's module
//! structure by tools/reference/gen_rdt_ckpt.py into tests/fixtures/rdt/) import into a tiny
//! model directory that then opens, with every tensor's bytes equal to the checkpoint's; every
//! refused checkpoint or directory gets an error naming the problem and leaves the directory
//! byte-for-byte unchanged.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::*;
use ftact_model::{store, Config, ModelDir};
use ftact_offline::import_rdt::{import_rdt, ActionShape};
use ftact_offline::synth;
use serde_json::{json, Value};

const FIXTURES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/rdt");
/// The shapes gen_rdt_ckpt.py writes.
const SHAPE: ActionShape = ActionShape { hidden: 16, depth: 2, heads: 4, horizon: 6, action_dim: 5 };

fn fixture(case: &str) -> PathBuf {
    Path::new(FIXTURES).join(case)
}

/// An `action` section that agrees with the fixtures' shapes but differs from RDT's defaults
/// everywhere else, so the test sees whether the importer keeps it.
fn agreeing_action() -> Value {
    json!({
        "hidden_size": 16, "depth": 2, "num_heads": 4, "horizon": 6, "action_dim": 5,
        "norm": "rms", "norm_eps": 1e-5, "ctrl_freq": 10.0,
        "sampler": {"kind": "ddim", "steps": 8, "train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
                    "prediction": "epsilon", "clip_sample": true}
    })
}

fn ftact_json(action: Option<Value>) -> String {
    let mut v: Value = serde_json::from_str(TINY_FTACT).unwrap();
    let o = v.as_object_mut().unwrap();
    o.remove("action");
    if let Some(a) = action {
        o.insert("action".into(), a);
    }
    serde_json::to_string_pretty(&v).unwrap()
}

#[derive(Clone, Copy, PartialEq)]
enum Layout {
    /// one model.safetensors, no index
    Single,
    /// two shards and model.safetensors.index.json
    Sharded,
}

/// The tiny VLM with the plan (incl. plan.kv_proj sized for D=16) but no action tensors;
/// `section` decides what ftact.json says about the action model.
fn model_dir(name: &str, section: Option<Value>, layout: Layout, kv_proj: bool) -> PathBuf {
    let d = scratch(name);
    let cfg = Config::parse(TINY_CONFIG, &ftact_json(Some(agreeing_action()))).unwrap();
    let keep = move |n: &str| !n.starts_with("action.") && (kv_proj || !n.starts_with("plan.kv_proj."));
    match layout {
        Layout::Single => synth::write_filtered(&cfg, &d.join("model.safetensors"), 7, ftact_quant::WType::F32, keep, |_, _| {}).unwrap(),
        Layout::Sharded => {
            let (a, b) = ("model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors");
            synth::write_filtered(&cfg, &d.join(a), 7, ftact_quant::WType::F32, move |n| keep(n) && n.starts_with("visual."), |_, _| {}).unwrap();
            synth::write_filtered(&cfg, &d.join(b), 8, ftact_quant::WType::F32, move |n| keep(n) && !n.starts_with("visual."), |_, _| {}).unwrap();
            let mut map = serde_json::Map::new();
            for f in [a, b] {
                let st = store::open_file(&d.join(f)).unwrap();
                for n in st.names() {
                    map.insert(n.to_string(), json!(f));
                }
            }
            let idx = json!({"metadata": {"total_size": 12345}, "weight_map": map});
            std::fs::write(d.join("model.safetensors.index.json"), serde_json::to_string_pretty(&idx).unwrap()).unwrap();
        }
    }
    std::fs::write(d.join("config.json"), TINY_CONFIG).unwrap();
    std::fs::write(d.join("ftact.json"), ftact_json(section)).unwrap();
    d
}

/// Every file of a directory and its bytes.
fn snapshot(d: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(d)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap())
        })
        .collect()
}

/// The action.* names and shapes a model of the fixtures' shape must have.
fn required() -> Vec<(String, Vec<usize>)> {
    let cfg = Config::parse(TINY_CONFIG, &ftact_json(Some(agreeing_action()))).unwrap();
    synth::manifest(&cfg).into_iter().filter(|e| e.name.starts_with("action.")).map(|e| (e.name, e.shape)).collect()
}

fn check_imported(case: &str, dir: &Path, want_dtype: &str) {
    let md = ModelDir::open(dir).unwrap_or_else(|e| panic!("{case}: imported model does not open: {e}"));
    md.model().unwrap_or_else(|e| panic!("{case}: imported model does not load: {e}"));
    let expected = store::open_file(&Path::new(FIXTURES).join("expected.safetensors")).unwrap();
    let req = required();
    assert!(!req.is_empty());
    for (name, shape) in &req {
        let got = md.store.info(name).unwrap_or_else(|| panic!("{case}: `{name}` not imported"));
        let want = expected.info(&format!("{case}/{name}")).unwrap_or_else(|| panic!("{case}: no expected `{name}`"));
        assert_eq!(&got.shape, shape, "{case}: {name}");
        assert_eq!(got.shape, want.shape, "{case}: {name}");
        assert_eq!(got.dtype_name, want_dtype, "{case}: {name} dtype");
        assert_eq!(want.dtype_name, want_dtype, "{case}: expected {name} dtype");
        assert!(md.store.bytes(got) == expected.bytes(want), "{case}: `{name}` bytes differ from the checkpoint");
    }
    // The VLM tensors are still there and unchanged in name.
    assert!(md.store.info("model.norm.weight").is_some());
}

fn action_section(dir: &Path) -> Value {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("ftact.json")).unwrap()).unwrap();
    v["action"].clone()
}

#[test]
fn valid_checkpoints_import_and_open() {
    for (case, dtype, container) in [("torch_f32", "F32", "torch zip"), ("torch_bf16_module", "BF16", "torch zip"), ("st_f16", "F16", "safetensors")] {
        for (layout, section) in [(Layout::Single, None), (Layout::Single, Some(agreeing_action())), (Layout::Sharded, None)] {
            let d = model_dir(&format!("rdt-{case}"), section.clone(), layout, true);
            let r = import_rdt(&fixture(case), &d).unwrap_or_else(|e| panic!("{case}: {e}"));
            assert_eq!(r.inferred, SHAPE, "{case}");
            assert_eq!(r.container, container);
            assert_eq!(r.stripped_module_prefix, case == "torch_bf16_module");
            assert_eq!(r.written.len(), required().len(), "{case}");
            assert_eq!(r.dtypes, vec![dtype.to_string()]);
            assert!(!r.missing_plan_kv_proj);
            let mut unused = r.unused.clone();
            unused.sort();
            assert_eq!(
                unused,
                [
                    "img_adaptor.0.bias",
                    "img_adaptor.0.weight",
                    "img_adaptor.2.bias",
                    "img_adaptor.2.weight",
                    "lang_adaptor.0.bias",
                    "lang_adaptor.0.weight",
                    "lang_adaptor.2.bias",
                    "lang_adaptor.2.weight",
                    "model.img_cond_pos_embed",
                    "model.lang_cond_pos_embed"
                ],
                "{case}"
            );
            let text = r.to_string();
            assert!(text.contains("lang_adaptor.0.weight") && text.contains("model.img_cond_pos_embed"), "{text}");
            check_imported(case, &d, dtype);

            let a = action_section(&d);
            match &section {
                None => {
                    assert!(r.action_section_created);
                    assert_eq!(a["norm"], "timm_var");
                    assert_eq!(a["norm_eps"], 1e-6);
                    assert_eq!(a["ctrl_freq"], 25.0);
                    assert_eq!(
                        a["sampler"],
                        json!({"kind": "dpmsolver++", "steps": 5, "train_timesteps": 1000,
                        "beta_schedule": "squaredcos_cap_v2", "prediction": "sample", "clip_sample": false})
                    );
                    assert_eq!(
                        (a["hidden_size"].as_u64(), a["depth"].as_u64(), a["num_heads"].as_u64(), a["horizon"].as_u64(), a["action_dim"].as_u64()),
                        (Some(16), Some(2), Some(4), Some(6), Some(5))
                    );
                }
                Some(s) => {
                    assert!(!r.action_section_created);
                    assert_eq!(&a, s, "an agreeing action section is kept as it is");
                }
            }
            // Nothing but the three outputs is left behind.
            let names: Vec<String> = snapshot(&d).into_keys().collect();
            let want: Vec<&str> = match layout {
                Layout::Single => vec!["action.safetensors", "config.json", "ftact.json", "model.safetensors", "model.safetensors.index.json"],
                Layout::Sharded => vec![
                    "action.safetensors",
                    "config.json",
                    "ftact.json",
                    "model-00001-of-00002.safetensors",
                    "model-00002-of-00002.safetensors",
                    "model.safetensors.index.json",
                ],
            };
            assert_eq!(names, want);
            if layout == Layout::Sharded {
                let idx: Value = serde_json::from_str(&std::fs::read_to_string(d.join("model.safetensors.index.json")).unwrap()).unwrap();
                assert_eq!(idx["weight_map"]["visual.merger.ln_q.weight"], "model-00001-of-00002.safetensors");
                assert_eq!(idx["weight_map"]["action.model.x_pos_embed"], "action.safetensors");
                assert_eq!(idx["metadata"]["total_size"].as_u64().unwrap(), 12345 + r.bytes);
            }
        }
    }
}

#[test]
fn a_checkpoint_file_can_be_named_directly() {
    let d = model_dir("rdt-file", None, Layout::Single, true);
    let r = import_rdt(&fixture("torch_f32").join("pytorch_model.bin"), &d).unwrap();
    assert_eq!(r.source, fixture("torch_f32").join("pytorch_model.bin"));
    check_imported("torch_f32", &d, "F32");
    let d = model_dir("rdt-file-st", None, Layout::Single, true);
    import_rdt(&fixture("st_f16").join("model.safetensors"), &d).unwrap();
    check_imported("st_f16", &d, "F16");
}

fn refused(name: &str, rdt: &Path, dir: &Path, needles: &[&str]) {
    let before = snapshot(dir);
    let e = match import_rdt(rdt, dir) {
        Ok(r) => panic!("{name}: imported but should have been refused:\n{r}"),
        Err(e) => e.to_string(),
    };
    eprintln!("{name}: {e}");
    for n in needles {
        assert!(e.contains(n), "{name}: error does not mention `{n}`: {e}");
    }
    assert!(snapshot(dir) == before, "{name}: the model directory changed on a refused import ({e})");
}

#[test]
fn adversarial_checkpoints_are_refused_and_change_nothing() {
    for (case, needles) in [
        ("bad_global", &["os.system", "not allowed"][..]),
        ("bad_deflate", &["deflate", "STORED"][..]),
        ("bad_stride", &["not contiguous", "[16, 256]"][..]),
        ("bad_missing", &["missing tensor", "model.blocks.1.cross_attn.k_norm.weight"][..]),
        ("bad_extra", &["model.blocks.0.attn.rel_pos_bias", "neither"][..]),
        ("bad_shape", &["state_adaptor.0.weight", "[16, 10]", "[16, 12]"][..]),
    ] {
        for section in [None, Some(agreeing_action())] {
            let d = model_dir(&format!("rdt-{case}"), section, Layout::Single, true);
            refused(case, &fixture(case), &d, needles);
        }
    }
}

#[test]
fn a_disagreeing_action_section_is_refused() {
    let mut a = agreeing_action();
    a["horizon"] = json!(7);
    let d = model_dir("rdt-disagree", Some(a), Layout::Single, true);
    refused("disagree", &fixture("torch_f32"), &d, &["action.horizon", "7", "6"]);
    let mut a = agreeing_action();
    a["num_heads"] = json!(2);
    let d = model_dir("rdt-disagree-heads", Some(a), Layout::Single, true);
    refused("disagree heads", &fixture("st_f16"), &d, &["action.num_heads"]);
}

#[test]
fn existing_action_tensors_are_refused() {
    // A full tiny model of the fixtures' shape: its model.safetensors already holds action.*.
    let d = scratch("rdt-has-action");
    let cfg = Config::parse(TINY_CONFIG, &ftact_json(Some(agreeing_action()))).unwrap();
    synth::write_weights(&cfg, &d, 7, ftact_quant::WType::F32, |_, _| {}).unwrap();
    std::fs::write(d.join("config.json"), TINY_CONFIG).unwrap();
    std::fs::write(d.join("ftact.json"), ftact_json(Some(agreeing_action()))).unwrap();
    refused("has action", &fixture("torch_f32"), &d, &["already has action tensors", "model.safetensors"]);

    // A second import into a directory that already took one.
    let d = model_dir("rdt-twice", None, Layout::Single, true);
    import_rdt(&fixture("torch_f32"), &d).unwrap();
    refused("twice", &fixture("st_f16"), &d, &["action.safetensors", "already"]);
}

#[test]
fn missing_plan_kv_proj_is_reported_but_imported() {
    let d = model_dir("rdt-no-kvproj", None, Layout::Single, false);
    let r = import_rdt(&fixture("torch_bf16_module"), &d).unwrap();
    assert!(r.missing_plan_kv_proj);
    let text = r.to_string();
    eprintln!("{text}");
    assert!(text.contains("plan.kv_proj") && text.contains("will not open"), "{text}");
    let md = ModelDir::open(&d).unwrap();
    let e = md.model().err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("plan.kv_proj"), "{e}");
    // The action tensors themselves are in place.
    let st = store::open_file(&d.join("action.safetensors")).unwrap();
    assert_eq!(st.names().count(), required().len());
}

#[test]
fn a_missing_checkpoint_is_an_io_error() {
    let d = model_dir("rdt-nockpt", None, Layout::Single, true);
    let empty = scratch("rdt-empty");
    refused("empty dir", &empty, &d, &["pytorch_model.bin"]);
    refused("no such path", &empty.join("nope"), &d, &["no such"]);
}

#[test]
fn cli_import_then_trace_gives_actions() {
    let d = model_dir("rdt-cli", None, Layout::Single, true);
    let o = std::process::Command::new(ftact_bin())
        .args(["import-rdt", "--rdt", fixture("torch_bf16_module").to_str().unwrap(), "--into", d.to_str().unwrap()])
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "import-rdt failed: {}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("imported") && out.contains("lang_adaptor.0.weight"), "{out}");
    // A refused import through the CLI fails with the reason on stderr.
    let o = std::process::Command::new(ftact_bin())
        .args(["import-rdt", "--rdt", fixture("bad_global").to_str().unwrap(), "--into", scratch("rdt-cli-bad").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!o.status.success());

    // One step on the imported model: the action model runs on RDT's weights.
    let io = scratch("rdt-cli-io");
    let mut rng = ftact_model::rng::Xoshiro256::seeded(3);
    let mut v = vec![0f32; 4 * 64];
    rng.normals(&mut v);
    ftact_offline::st_write::write_all(
        &io.join("in.safetensors"),
        &[
            ("vision_embeds".into(), vec![4, 64], ftact_offline::st_write::Data::F32(v)),
            ("image_grid_thw".into(), vec![1, 3], ftact_offline::st_write::Data::I64(vec![1, 4, 4])),
            ("instruction_ids".into(), vec![3], ftact_offline::st_write::Data::I64(vec![20, 21, 22])),
            ("state".into(), vec![5], ftact_offline::st_write::Data::F32(vec![0.1, -0.2, 0.3, 0.0, 0.5])),
            ("seed".into(), vec![1], ftact_offline::st_write::Data::I64(vec![7])),
        ],
    )
    .unwrap();
    let o = std::process::Command::new(ftact_bin())
        .args([
            "trace",
            "--model",
            d.to_str().unwrap(),
            "--inputs",
            io.join("in.safetensors").to_str().unwrap(),
            "--out",
            io.join("out.safetensors").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "trace failed: {}", String::from_utf8_lossy(&o.stderr));
    let r = read_all(&io.join("out.safetensors"));
    let (shape, actions) = &r["actions"];
    assert_eq!(shape, &vec![6, 5]);
    assert!(actions.iter().all(|x| x.is_finite()) && actions.iter().any(|&x| x != 0.0));
}

/// Reads a real checkpoint named by `FTACT_RDT_CKPT` (e.g. RDT-1B's 2.5 GB pytorch_model.bin, or a
/// more-than-4-GiB one that torch writes as ZIP64) and imports it into a scratch copy of a model directory
/// named by `FTACT_RDT_INTO` if set: `FTACT_RDT_CKPT=... cargo test --test import_rdt -- --ignored`.
#[test]
#[ignore]
fn reads_a_real_checkpoint() {
    let Ok(p) = std::env::var("FTACT_RDT_CKPT") else { return };
    let p = PathBuf::from(p);
    if p.extension().and_then(|e| e.to_str()) != Some("safetensors") && p.is_file() {
        let c = ftact_offline::torch_zip::TorchCheckpoint::open(&p).unwrap_or_else(|e| panic!("{e}"));
        let total: usize = c.tensors.iter().map(|t| t.end - t.start).sum();
        eprintln!("{}: {} tensors, {total} bytes", p.display(), c.tensors.len());
        for t in c.tensors.iter().take(5) {
            eprintln!("  {} {} {:?}", t.name, t.dtype, t.shape);
        }
    }
    if let Ok(into) = std::env::var("FTACT_RDT_INTO") {
        let d = scratch("rdt-real");
        for e in std::fs::read_dir(&into).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
        }
        let r = import_rdt(&p, &d).unwrap_or_else(|e| panic!("{e}"));
        eprintln!("{r}");
    }
}

// ---------------------------------------------------------------------------------------------
// hostile checkpoints and model directories (issue 11)
// ---------------------------------------------------------------------------------------------

/// Runs `f` on a thread with a deadline: an open that blocks (a FIFO) fails the test instead of
/// hanging it (nothing is timed).
fn within<T: Send + 'static>(what: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(std::time::Duration::from_secs(30)).unwrap_or_else(|e| panic!("{what}: blocked or panicked ({e:?})"))
}

/// A FIFO, a symlink to /dev/null or /dev/zero, a directory or a socket at `p`.
fn special(p: &Path, k: &str) -> Option<std::os::unix::net::UnixListener> {
    match k {
        "fifo" => assert!(std::process::Command::new("mkfifo").arg(p).status().unwrap().success()),
        "null" => std::os::unix::fs::symlink("/dev/null", p).unwrap(),
        "zero" => std::os::unix::fs::symlink("/dev/zero", p).unwrap(),
        "dir" => std::fs::create_dir(p).unwrap(),
        _ => return Some(std::os::unix::net::UnixListener::bind(p).unwrap()),
    }
    None
}

fn import_err(what: &str, rdt: &Path, d: &Path) -> String {
    let (r, dd) = (rdt.to_path_buf(), d.to_path_buf());
    match within(what, move || import_rdt(&r, &dd).map(|_| ()).map_err(|e| e.to_string())) {
        Ok(()) => panic!("{what}: imported"),
        Err(e) => e,
    }
}

#[test]
fn special_files_as_checkpoints_never_block_and_change_nothing() {
    for k in ["fifo", "null", "zero", "dir", "socket"] {
        let d = model_dir(&format!("rdt-sp-{k}"), None, Layout::Single, true);
        let before = snapshot(&d);
        // pytorch_model.bin in a checkpoint directory, and named directly
        let rdt = scratch(&format!("rdt-sp-src-{k}"));
        let bin = rdt.join("pytorch_model.bin");
        let _l = special(&bin, k);
        for (what, src) in [("directory", rdt.clone()), ("file", bin.clone())] {
            let e = import_err(&format!("{k} as pytorch_model.bin ({what})"), &src, &d);
            assert!(e.contains(&bin.display().to_string()), "{k}: {e}");
            assert!(snapshot(&d) == before, "{k}: the model directory changed");
        }
        // a safetensors checkpoint and its index
        for name in ["model.safetensors", "model.safetensors.index.json"] {
            let rdt = scratch(&format!("rdt-sp-st-{k}"));
            let p = rdt.join(name);
            let _l = special(&p, k);
            let e = import_err(&format!("{k} as {name}"), &rdt, &d);
            assert!(e.contains(&p.display().to_string()), "{k} {name}: {e}");
            assert!(snapshot(&d) == before);
        }
    }
}

#[test]
fn deeply_nested_pickles_are_refused_and_change_nothing() {
    let bound = format!("deeper than {} levels", ftact_offline::torch_zip::MAX_PICKLE_DEPTH);
    for (kind, depth) in [("list", 200_000usize), ("list", 101), ("tuple", 200_000), ("dict", 5_000)] {
        let p = nested_pickle(kind, depth);
        let rdt = scratch("rdt-deep");
        std::fs::write(rdt.join("pytorch_model.bin"), stored_zip(&[("archive/data.pkl", &p), ("archive/byteorder", b"little")])).unwrap();
        let d = model_dir("rdt-deep-into", None, Layout::Single, true);
        refused(&format!("{kind} x {depth}"), &rdt, &d, &["pytorch_model.bin", "archive/data.pkl", &bound]);
    }
}

#[test]
fn unrelated_temporaries_survive_and_links_are_not_replaced() {
    // files named as the importer's temporaries once were: never touched, on success or failure
    let names = [
        ".action.safetensors.import",
        ".model.safetensors.index.json.import",
        ".ftact.json.import",
        ".action.safetensors.import.partial",
        "action.safetensors.partial",
    ];
    for case in ["bad_global", "torch_f32"] {
        let d = model_dir(&format!("rdt-tmp-{case}"), None, Layout::Single, true);
        for n in names {
            std::fs::write(d.join(n), format!("theirs: {n}")).unwrap();
        }
        let r = import_rdt(&fixture(case), &d);
        assert_eq!(r.is_ok(), case == "torch_f32", "{case}: {:?}", r.err());
        for n in names {
            assert_eq!(std::fs::read_to_string(d.join(n)).unwrap(), format!("theirs: {n}"), "{case}: {n}");
        }
        let left: Vec<String> = snapshot(&d).into_keys().filter(|n| n.contains(".partial.")).collect();
        assert!(left.is_empty(), "{case}: temporaries left: {left:?}");
    }
    // ftact.json or the index as symlinks: refused (replacing them would replace the link),
    // the link and its target unchanged
    for (layout, name) in [(Layout::Single, "ftact.json"), (Layout::Sharded, "model.safetensors.index.json")] {
        let d = model_dir(&format!("rdt-link-{name}"), None, layout, true);
        let elsewhere = scratch("rdt-link-target").join(name);
        std::fs::rename(d.join(name), &elsewhere).unwrap();
        std::os::unix::fs::symlink(&elsewhere, d.join(name)).unwrap();
        let target = std::fs::read(&elsewhere).unwrap();
        refused(&format!("{name} symlink"), &fixture("torch_f32"), &d, &[name, "symbolic link", "refusing to replace it"]);
        assert!(std::fs::symlink_metadata(d.join(name)).unwrap().file_type().is_symlink());
        assert_eq!(std::fs::read(&elsewhere).unwrap(), target);
    }
    // a dangling symlink named action.safetensors counts as existing
    let d = model_dir("rdt-link-out", None, Layout::Single, true);
    std::os::unix::fs::symlink("/nonexistent/x", d.join("action.safetensors")).unwrap();
    let e = import_rdt(&fixture("torch_f32"), &d).unwrap_err().to_string();
    assert!(e.contains("action.safetensors") && e.contains("already exists"), "{e}");
    assert!(std::fs::symlink_metadata(d.join("action.safetensors")).unwrap().file_type().is_symlink());
}

#[test]
fn duplicate_keys_in_the_model_directory_are_refused() {
    // the index's weight_map, a top-level key, and ftact.json
    let d = model_dir("rdt-dup-index", None, Layout::Sharded, true);
    let idx = std::fs::read_to_string(d.join("model.safetensors.index.json")).unwrap();
    let line = idx.lines().find(|l| l.contains("\"model.norm.weight\"")).unwrap().trim().trim_end_matches(',').to_string();
    std::fs::write(d.join("model.safetensors.index.json"), idx.replacen(&line, &format!("{line},\n    {line}"), 1)).unwrap();
    refused("dup weight_map", &fixture("torch_f32"), &d, &["model.safetensors.index.json", "duplicate key `model.norm.weight`"]);
    let d = model_dir("rdt-dup-top", None, Layout::Sharded, true);
    let idx = std::fs::read_to_string(d.join("model.safetensors.index.json")).unwrap();
    std::fs::write(d.join("model.safetensors.index.json"), idx.replacen('{', "{\"metadata\": {}, \"metadata\": {},", 1)).unwrap();
    refused("dup metadata", &fixture("torch_f32"), &d, &["duplicate key `metadata`"]);
    let d = model_dir("rdt-dup-ft", None, Layout::Single, true);
    let ft = std::fs::read_to_string(d.join("ftact.json")).unwrap();
    std::fs::write(d.join("ftact.json"), ft.replacen('{', "{\"format\": \"ftact/1\",", 1)).unwrap();
    refused("dup ftact.json", &fixture("torch_f32"), &d, &["ftact.json", "duplicate key `format`"]);
}
