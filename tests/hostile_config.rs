//! Hostile model configurations (issue 11): every size is bounded before anything is sized from
//! it, arithmetic on file values cannot wrap, f32 narrowing stays finite and normal, duplicate
//! keys are refused at every depth, and the engine's memory budget is checked before the first
//! allocation. Each listed case from the issue has its own assertion; each class is swept over
//! every field it applies to.

mod common;

use std::path::Path;

use common::*;
use ftact_model::budget;
use ftact_model::config::bounds;
use ftact_model::prompt::{self, Grid};
use ftact_model::{Config, ModelDir};
use ftact_quant::WType;
use ftact_runtime::engine::{Engine, Options};
use serde_json::{json, Value};

fn base() -> (Value, Value) {
    (serde_json::from_str(TINY_CONFIG).unwrap(), serde_json::from_str(TINY_FTACT).unwrap())
}

fn parse(cfg: &Value, ft: &Value) -> Result<Config, String> {
    Config::parse(&cfg.to_string(), &ft.to_string()).map_err(|e| e.to_string())
}

/// Sets a JSON-pointer path (creating nothing: the path must exist).
fn set(v: &mut Value, ptr: &str, x: Value) {
    *v.pointer_mut(ptr).unwrap_or_else(|| panic!("no {ptr}")) = x;
}

fn leaf(ptr: &str) -> &str {
    ptr.rsplit('/').find(|s| s.parse::<usize>().is_err()).unwrap()
}

/// Parses with one value replaced; it must be refused with a message that names the field.
fn refused(file: &str, ptr: &str, x: Value, needles: &[&str]) -> String {
    let (mut cfg, mut ft) = base();
    set(if file == "config.json" { &mut cfg } else { &mut ft }, ptr, x.clone());
    let e = match parse(&cfg, &ft) {
        Ok(_) => panic!("{file} {ptr} = {x}: accepted"),
        Err(e) => e,
    };
    assert!(e.contains(file), "{ptr} = {x}: `{e}` does not name {file}");
    assert!(e.contains(leaf(ptr)), "{ptr} = {x}: `{e}` does not name the field");
    for n in needles {
        assert!(e.contains(n), "{ptr} = {x}: `{e}` does not mention `{n}`");
    }
    e
}

/// The integer fields ftact reads, with the bound each is checked against.
const CONFIG_INTS: &[(&str, usize)] = &[
    ("/hidden_size", bounds::HIDDEN),
    ("/num_hidden_layers", bounds::LAYERS),
    ("/num_attention_heads", bounds::HEADS),
    ("/num_key_value_heads", bounds::HEADS),
    ("/intermediate_size", bounds::FFN),
    ("/vocab_size", bounds::VOCAB),
    ("/vision_config/depth", bounds::LAYERS),
    ("/vision_config/hidden_size", bounds::HIDDEN),
    ("/vision_config/intermediate_size", bounds::FFN),
    ("/vision_config/num_heads", bounds::HEADS),
    ("/vision_config/out_hidden_size", bounds::HIDDEN),
    ("/vision_config/patch_size", bounds::PATCH),
    ("/vision_config/spatial_merge_size", bounds::MERGE),
    ("/vision_config/window_size", bounds::WINDOW),
    ("/vision_config/temporal_patch_size", bounds::TEMPORAL_PATCH),
];
const FTACT_INTS: &[(&str, usize)] = &[
    ("/image/height", bounds::IMAGE_SIDE),
    ("/image/width", bounds::IMAGE_SIDE),
    ("/prompt/max_instruction_tokens", bounds::INSTRUCTION_TOKENS),
    ("/plan/latent_steps", bounds::LATENT_STEPS),
    ("/plan/spatial_tokens", bounds::SPATIAL_TOKENS),
    ("/plan/waypoint_head/hidden", bounds::WAYPOINT_HIDDEN),
    ("/action/hidden_size", bounds::HIDDEN),
    ("/action/depth", bounds::LAYERS),
    ("/action/num_heads", bounds::HEADS),
    ("/action/horizon", bounds::HORIZON),
    ("/action/action_dim", bounds::ACTION_DIM),
    ("/action/sampler/steps", bounds::SAMPLER_STEPS),
    ("/action/sampler/train_timesteps", bounds::TRAIN_TIMESTEPS),
];
/// Integers read but checked against something else than a size bound (ids, indices, sections).
const CONFIG_OTHER_INTS: &[&str] = &[
    "/image_token_id",
    "/video_token_id",
    "/vision_start_token_id",
    "/vision_end_token_id",
    "/vision_config/spatial_patch_size",
    "/vision_config/in_chans",
    "/vision_config/fullatt_block_indexes/0",
    "/rope_scaling/mrope_section/0",
    "/rope_scaling/mrope_section/1",
    "/rope_scaling/mrope_section/2",
];

fn huge_values() -> Vec<Value> {
    vec![
        json!(1u64 << 32),
        json!(1u64 << 62),
        json!(1u64 << 63),
        json!(u64::MAX),
        json!(1e12),
        json!(28e6),
        json!(1e300),
        json!(-1),
        json!(1.5),
        json!("7"),
        json!(null),
    ]
}

#[test]
fn the_issue_cases_are_refused_with_field_value_and_bound() {
    // size fields: each names the field, the value and the bound
    refused("ftact.json", "/plan/latent_steps", json!(1e9), &["1000000000", "256"]);
    refused("ftact.json", "/prompt/max_instruction_tokens", json!(1e12), &["1000000000000", "8192"]);
    refused("ftact.json", "/image/height", json!(28e6), &["28000000", "8192"]);
    refused("config.json", "/num_hidden_layers", json!(1e12), &["1000000000000", "1024"]);
    refused("config.json", "/vision_config/depth", json!(1e12), &["1000000000000", "1024"]);
    refused("ftact.json", "/plan/latent_steps", json!(1u64 << 62), &["4611686018427387904"]);
    refused("ftact.json", "/plan/latent_steps", json!(1u64 << 63), &["9223372036854775808"]);
    refused("ftact.json", "/plan/latent_steps", json!(65535), &["65535", "256"]);
    refused("ftact.json", "/action/sampler/steps", json!(2_000_000), &["2000000", "1024"]);
    // wrapping products and sums
    for f in ["/vision_config/patch_size", "/vision_config/spatial_merge_size"] {
        refused("config.json", f, json!(1u64 << 32), &["4294967296"]);
    }
    refused("config.json", "/vision_config/spatial_patch_size", json!(1u64 << 32), &["4294967296"]);
    refused("config.json", "/rope_scaling/mrope_section", json!([u64::MAX, 9, 0]), &["18446744073709551615", "summing to head_dim/2 = 8"]);
    // f32 narrowing
    refused("config.json", "/rms_norm_eps", json!(1e300), &["1e300"]);
    refused("ftact.json", "/action/norm_eps", json!(1e-300), &["1e-300", "normal f32"]);
    // long lists: a 200k-token template, 100k bridge tokens
    refused("ftact.json", "/prompt/template", json!([vec![10i64; 200_000], vec![-1, -2]].concat()), &["200002", "8192"]);
    refused("ftact.json", "/plan/bridge_token_ids", json!(vec![10i64; 100_000]), &["100000", "1024"]);
}

#[test]
fn every_size_field_is_bounded() {
    for (file, fields) in [("config.json", CONFIG_INTS), ("ftact.json", FTACT_INTS)] {
        for &(ptr, bound) in fields {
            // just past the bound: named with the bound
            refused(file, ptr, json!(bound + 1), &[&(bound + 1).to_string(), &bound.to_string()]);
            for x in huge_values() {
                refused(file, ptr, x, &[]);
            }
        }
    }
    for &ptr in CONFIG_OTHER_INTS {
        for x in huge_values() {
            refused("config.json", ptr, x, &[]);
        }
    }
    for ptr in ["/prompt/template/0"] {
        for x in [json!(1u64 << 32), json!(i64::MAX), json!(u64::MAX), json!(-3), json!(1e300)] {
            refused("ftact.json", ptr, x, &[]);
        }
    }
    for x in [json!(1u64 << 32), json!(i64::MAX), json!(u64::MAX), json!(-1), json!(1e300), json!(512)] {
        refused("ftact.json", "/plan/bridge_token_ids", json!([x]), &["bridge_token_ids"]);
    }
}

#[test]
fn floats_stay_finite_and_normal_in_f32() {
    let bad = [json!(1e300), json!(1e39), json!(1e-300), json!(1e-45), json!(0.0), json!(-1e-6), json!(2.0), json!("1e-6")];
    for x in &bad {
        refused("config.json", "/rms_norm_eps", x.clone(), &[]);
        refused("ftact.json", "/action/norm_eps", x.clone(), &[]);
    }
    for x in [json!(1e300), json!(1e39), json!(1e-300), json!(0.0), json!(-25.0), json!(2e6)] {
        refused("ftact.json", "/action/ctrl_freq", x, &[]);
    }
    for x in [json!(1e300), json!(1e13), json!(0.0), json!(-1.0), json!(1e-300), json!(0.5)] {
        refused("config.json", "/rope_theta", x, &[]);
    }
    for x in [json!(1e300), json!(-1.0)] {
        refused("config.json", "/vision_config/tokens_per_second", x, &[]);
    }
    // in range: accepted, narrowed exactly as f32
    let (mut cfg, ft) = base();
    set(&mut cfg, "/rms_norm_eps", json!(1e-30));
    assert_eq!(parse(&cfg, &ft).unwrap().text.rms_eps, 1e-30f32);
}

/// Every object of `v` (by JSON pointer), depth first.
fn objects(v: &Value, at: String, out: &mut Vec<String>) {
    match v {
        Value::Object(m) => {
            out.push(at.clone());
            for (k, x) in m {
                objects(x, format!("{at}/{k}"), out);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                objects(x, format!("{at}/{i}"), out);
            }
        }
        _ => {}
    }
}

/// `v` serialized with the first key of the object at `ptr` written twice (same or other value).
fn with_duplicate(v: &Value, ptr: &str, here: &str, same: bool) -> String {
    match v {
        Value::Object(m) => {
            let mut parts: Vec<String> = m.iter().map(|(k, x)| format!("{}:{}", json!(k), with_duplicate(x, ptr, &format!("{here}/{k}"), same))).collect();
            if here == ptr {
                if let Some((k, x)) = m.iter().next() {
                    let again = if same { x.to_string() } else { json!(null).to_string() };
                    parts.push(format!("{}:{again}", json!(k)));
                }
            }
            format!("{{{}}}", parts.join(","))
        }
        Value::Array(a) => {
            format!("[{}]", a.iter().enumerate().map(|(i, x)| with_duplicate(x, ptr, &format!("{here}/{i}"), same)).collect::<Vec<_>>().join(","))
        }
        x => x.to_string(),
    }
}

#[test]
fn duplicate_keys_are_refused_in_every_object_of_both_files() {
    let (cfg, ft) = base();
    let mut n = 0;
    for (file, v) in [("config.json", &cfg), ("ftact.json", &ft)] {
        let mut objs = Vec::new();
        objects(v, String::new(), &mut objs);
        assert!(objs.len() >= 3, "{file}: {objs:?}");
        for ptr in objs {
            for same in [true, false] {
                let text = with_duplicate(v, &ptr, "", same);
                let (c, f) = if file == "config.json" { (text, ft.to_string()) } else { (cfg.to_string(), text) };
                let e = Config::parse(&c, &f).expect_err(&format!("{file} object `{ptr}` with a repeated key was accepted")).to_string();
                assert!(e.contains(file) && e.contains("duplicate key"), "{file} {ptr}: {e}");
                n += 1;
            }
        }
    }
    assert!(n >= 16, "{n}");
}

#[test]
fn duplicates_in_a_model_directory_fail_open_without_a_panic() {
    let d = tiny_model("dup-dir", WType::F32);
    let good = std::fs::read_to_string(d.join("ftact.json")).unwrap();
    std::fs::write(d.join("ftact.json"), good.replacen("\"format\": \"ftact/1\",", "\"format\": \"ftact/1\", \"format\": \"ftact/1\",", 1)).unwrap();
    let e = Engine::open(&d, &Options::default()).err().expect("duplicate accepted").to_string();
    assert!(e.contains("ftact.json") && e.contains("duplicate key `format`"), "{e}");
}

#[test]
fn image_grids_from_a_caller_are_bounded_before_the_prompt_is_built() {
    let cfg = Config::parse(TINY_CONFIG, TINY_FTACT).unwrap();
    let mut out = Vec::new();
    let cases = [
        (Grid { t: 1, h: 1 << 20, w: 1 << 20 }, "1048576"),
        (Grid { t: 1, h: usize::MAX, w: 2 }, "18446744073709551615"),
        (Grid { t: usize::MAX, h: 4, w: 4 }, "t must be 1"),
        (Grid { t: 2, h: 4, w: 4 }, "t must be 1"),
        (Grid { t: 1, h: 0, w: 4 }, "h = 0"),
        (Grid { t: 1, h: 4, w: 1 }, "w = 1"),
        (Grid { t: 1, h: 586, w: 4 }, "h = 586"),
    ];
    for (g, needle) in cases {
        let e = prompt::build(&cfg, &[1, 2], &[g], &mut out).unwrap_err().to_string();
        assert!(e.contains("image_grid_thw") && e.contains(needle), "{g:?}: {e}");
        assert!(out.capacity() < 1 << 20, "{g:?}: allocated {}", out.capacity());
        let e = prompt::check_input_ids(&cfg, &[1, 2], &[g], 100).unwrap_err().to_string();
        assert!(e.contains("image_grid_thw"), "{g:?}: {e}");
    }
    // more grids than image blocks, sides that are not merge-block multiples, and a grid whose
    // tokens exceed what the KV cache holds for images (the tiny model: 1 image of 4 tokens)
    let g = Grid { t: 1, h: 584, w: 584 };
    let e = prompt::check_grids(&cfg, &[Grid { t: 1, h: 4, w: 4 }; 2]).unwrap_err().to_string();
    assert!(e.contains("2 images") && e.contains("1 image block"), "{e}");
    let e = prompt::check_grids(&cfg, &[Grid { t: 1, h: 5, w: 4 }]).unwrap_err().to_string();
    assert!(e.contains("h = 5") && e.contains("multiple of spatial_merge_size 2"), "{e}");
    for g in [g, Grid { t: 1, h: 4, w: 6 }] {
        let e = prompt::check_grids(&cfg, &[g]).unwrap_err().to_string();
        assert!(e.contains("image capacity 4"), "{g:?}: {e}");
    }
    prompt::check_grids(&cfg, &[Grid { t: 1, h: 4, w: 4 }]).unwrap();
    prompt::check_grids(&cfg, &[]).unwrap();
}

/// A configuration with every size near its bound parses (the bounds are consistent with each
/// other), and its budget is computed without overflow and refused by any real machine.
#[test]
fn the_budget_refuses_what_the_machine_cannot_hold_before_allocating() {
    let (mut cfg, mut ft) = base();
    for (p, x) in
        [("/hidden_size", 32768), ("/intermediate_size", 262144), ("/num_hidden_layers", 1024), ("/num_attention_heads", 256), ("/num_key_value_heads", 256)]
    {
        set(&mut cfg, p, json!(x));
    }
    set(&mut cfg, "/vision_config/out_hidden_size", json!(32768));
    set(&mut cfg, "/rope_scaling/mrope_section", json!([16, 24, 24]));
    set(&mut ft, "/prompt/max_instruction_tokens", json!(8192));
    set(&mut ft, "/plan/latent_steps", json!(256));
    let c = parse(&cfg, &ft).unwrap();
    let b = budget::engine_scratch(&c, 256, 256, 16384, 16384, 0).unwrap();
    assert!(b.total > 1 << 40, "{b:?}");
    let e = b.check(ftact_runtime::engine::default_memory_limit()).unwrap_err().to_string();
    assert!(e.contains("memory limit") && e.contains("text KV cache") && e.contains(&b.total.to_string()), "{e}");

    // the same through Engine::open on a directory with no weights at all: the budget check
    // comes before the weights are even mapped, so the refusal is about memory
    let d = scratch("budget-dir");
    std::fs::write(d.join("config.json"), cfg.to_string()).unwrap();
    std::fs::write(d.join("ftact.json"), ft.to_string()).unwrap();
    let e = Engine::open(&d, &Options::default()).err().expect("opened").to_string();
    assert!(e.contains("memory limit"), "{e}");
}

#[test]
fn the_memory_limit_option_is_honoured() {
    let d = tiny_model("budget-limit", WType::F32);
    let eng = Engine::open(&d, &Options { plan_threads: 2, act_threads: 1, ..Options::default() }).unwrap();
    let used = eng.scratch_bytes() as u64;
    drop(eng);
    for limit in [1u64, 1000, used / 2] {
        let e =
            Engine::open(&d, &Options { plan_threads: 2, act_threads: 1, max_memory_bytes: limit, ..Options::default() }).err().expect("opened").to_string();
        assert!(e.contains(&format!("limit of {limit} bytes")), "{e}");
    }
    Engine::open(&d, &Options { plan_threads: 2, act_threads: 1, max_memory_bytes: 4 * used, ..Options::default() }).unwrap();
}

#[test]
fn the_budget_bounds_what_the_engine_allocates() {
    let mut dirs = vec![tiny_model("budget-tiny", WType::F32)];
    dirs.extend(model_fixtures().into_iter().map(|f| f.join("model")));
    for d in dirs {
        for (pt, at, fw, fh) in [(1, 1, 1920, 1080), (3, 2, 640, 480), (2, 1, 4000, 3000)] {
            let opts = Options { plan_threads: pt, act_threads: at, max_frame_width: fw, max_frame_height: fh, ..Options::default() };
            let eng = Engine::open(&d, &opts).unwrap();
            let b = budget::engine_scratch(
                eng.config(),
                pt,
                at,
                fw,
                fh,
                eng.tokenizer().map_or(0, |t| t.text_capacity(eng.config().ftact.max_instruction_tokens).unwrap()),
            )
            .unwrap();
            let used = eng.scratch_bytes() as u64;
            assert!(used <= b.total, "{}: engine holds {used} bytes, the bound is {} ({:?})", d.display(), b.total, b.parts);
            // close: the bound is for refusing models, not a guess
            assert!(b.total <= used + used / 4 + (1 << 20), "{}: bound {} for {used} bytes used ({:?})", d.display(), b.total, b.parts);
        }
    }
    // presets without weights: parse, and the 3b needs a few GiB
    for (name, c, f) in [
        ("small", include_str!("../presets/small/config.json"), include_str!("../presets/small/ftact.json")),
        ("3b", include_str!("../presets/3b/config.json"), include_str!("../presets/3b/ftact.json")),
    ] {
        let cfg = Config::parse(c, f).unwrap();
        let b = budget::engine_scratch(&cfg, 2, 1, 1920, 1080, 0).unwrap();
        assert!(b.total > 1 << 20 && b.total < 8 << 30, "{name}: {b:?}");
    }
}

#[test]
fn options_are_bounded_before_anything_is_allocated() {
    let d = Path::new("/nonexistent-ftact-model");
    for (o, needle) in [
        (Options { plan_threads: usize::MAX, ..Options::default() }, "plan_threads"),
        (Options { plan_threads: u32::MAX as usize, ..Options::default() }, "plan_threads"),
        (Options { act_threads: 257, ..Options::default() }, "act_threads"),
        (Options { max_frame_width: u32::MAX as usize, ..Options::default() }, "max_frame_width"),
        (Options { max_frame_height: 16385, ..Options::default() }, "max_frame_height"),
        (Options { max_frame_width: 0, ..Options::default() }, "max_frame_width"),
    ] {
        let e = Engine::open(d, &o).err().expect("opened").to_string();
        assert!(e.contains(needle), "{o:?}: {e}");
    }
    let e = Engine::open(d, &Options { plan_threads: 300, ..Options::default() }).err().unwrap().to_string();
    assert!(e.contains("300") && e.contains("256"), "{e}");
}

#[test]
fn a_bad_model_directory_is_a_clear_error_not_a_crash() {
    // hostile JSON files through ModelDir::open: special files and oversize files
    let d = tiny_model("json-files", WType::F32);
    let cfg = d.join("config.json");
    std::fs::remove_file(&cfg).unwrap();
    std::os::unix::fs::symlink("/dev/zero", &cfg).unwrap();
    let e = ModelDir::open(&d).err().unwrap().to_string();
    assert!(e.contains("config.json") && e.contains("character device"), "{e}");
    std::fs::remove_file(&cfg).unwrap();
    std::fs::create_dir(&cfg).unwrap();
    let e = ModelDir::open(&d).err().unwrap().to_string();
    assert!(e.contains("config.json") && e.contains("directory"), "{e}");
}
