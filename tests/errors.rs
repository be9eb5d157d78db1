//! Bad input gets a clear error that names what is wrong, never a panic: one test per class of
//! the plan-path issue (files, safetensors headers, tensors, ftact.json, config.json, prompts).

mod common;

use std::path::Path;

use common::*;
use ftact_model::prompt::{self, Grid};
use ftact_model::{Config, ModelDir};
use ftact_quant::WType;

/// An edit of a JSON file, for tables of refused cases.
type Edit = Box<dyn Fn(&mut serde_json::Value)>;

/// Opens and loads every weight view; the error message or "ok".
fn open_msg(d: &Path) -> String {
    match ModelDir::open(d) {
        Err(e) => e.to_string(),
        Ok(md) => match md.model() {
            Err(e) => e.to_string(),
            Ok(_) => "ok".into(),
        },
    }
}

fn expect_err(d: &Path, needles: &[&str]) {
    let msg = open_msg(d);
    assert_ne!(msg, "ok", "expected an error mentioning {needles:?}");
    for n in needles {
        assert!(msg.contains(n), "error `{msg}` does not mention `{n}`");
    }
}

#[test]
fn a_valid_tiny_model_opens() {
    for w in [WType::F32, WType::BF16, WType::F16] {
        let d = tiny_model("valid", w);
        assert_eq!(open_msg(&d), "ok");
    }
}

#[test]
fn missing_directory_and_files() {
    expect_err(Path::new("/nonexistent/ftact-model"), &["/nonexistent/ftact-model", "not a directory"]);
    let d = tiny_model("nocfg", WType::F32);
    std::fs::remove_file(d.join("config.json")).unwrap();
    expect_err(&d, &["config.json"]);
    let d = tiny_model("noft", WType::F32);
    std::fs::remove_file(d.join("ftact.json")).unwrap();
    expect_err(&d, &["ftact.json"]);
    let d = tiny_model("nost", WType::F32);
    std::fs::remove_file(d.join("model.safetensors")).unwrap();
    expect_err(&d, &["no *.safetensors"]);
}

#[test]
fn truncated_files() {
    let d = tiny_model("trunc", WType::F32);
    let p = d.join("model.safetensors");
    std::fs::write(&p, [1u8, 2, 3]).unwrap();
    expect_err(&d, &["model.safetensors", "shorter than the 8-byte header length"]);
    // a full header but data cut short
    let d = tiny_model("trunc2", WType::F32);
    let p = d.join("model.safetensors");
    let b = std::fs::read(&p).unwrap();
    std::fs::write(&p, &b[..b.len() - 100]).unwrap();
    expect_err(&d, &["model.safetensors", "point outside the file"]);
}

#[test]
fn header_length_larger_than_file() {
    let d = tiny_model("hlen", WType::F32);
    let p = d.join("model.safetensors");
    let mut b = std::fs::read(&p).unwrap();
    let big = (b.len() as u64) * 2;
    b[..8].copy_from_slice(&big.to_le_bytes());
    std::fs::write(&p, &b).unwrap();
    expect_err(&d, &["model.safetensors", "header length", "larger than"]);
    // overflowing length
    b[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(&p, &b).unwrap();
    expect_err(&d, &["header length 18446744073709551615"]);
}

#[test]
fn malformed_headers() {
    let d = tiny_model("badjson", WType::F32);
    let p = d.join("model.safetensors");
    let mut f = 4u64.to_le_bytes().to_vec();
    f.extend_from_slice(b"{]]x");
    std::fs::write(&p, f).unwrap();
    expect_err(&d, &["model.safetensors", "not valid JSON"]);

    raw_safetensors(&p, &[("a", "F32", vec![2], [0, 8])], &[0u8; 4]);
    expect_err(&d, &["`a`", "data_offsets [0, 8] point outside the file"]);

    raw_safetensors(&p, &[("a", "F32", vec![2], [0, 8]), ("b", "F32", vec![2], [4, 12])], &[0u8; 12]);
    expect_err(&d, &["`a`", "`b`", "overlap"]);

    raw_safetensors(&p, &[("a", "F32", vec![3], [0, 8])], &[0u8; 8]);
    expect_err(&d, &["`a`", "hold 8 bytes but shape [3] x F32 needs 12"]);

    raw_safetensors(&p, &[("a", "F32", vec![usize::MAX, 4], [0, 8])], &[0u8; 8]);
    expect_err(&d, &["`a`", "more than fits in memory"]);

    raw_safetensors(&p, &[("a", "F32", vec![2], [8, 0])], &[0u8; 8]);
    expect_err(&d, &["`a`", "end before they begin"]);
}

/// Rewrites the model's weights from the manifest, with `edit` applied to the entries.
fn rewrite(d: &Path, edit: impl Fn(&mut Vec<(String, String, Vec<usize>)>)) {
    let cfg = Config::parse(&std::fs::read_to_string(d.join("config.json")).unwrap(), &std::fs::read_to_string(d.join("ftact.json")).unwrap()).unwrap();
    let mut e: Vec<(String, String, Vec<usize>)> = ftact_offline::synth::manifest(&cfg).into_iter().map(|e| (e.name, "F32".to_string(), e.shape)).collect();
    edit(&mut e);
    let mut entries = Vec::new();
    let mut off = 0;
    for (n, dt, s) in &e {
        let sz = if dt == "I32" || dt == "F32" { 4 } else { 2 };
        let b = s.iter().product::<usize>() * sz;
        entries.push((n.as_str(), dt.as_str(), s.clone(), [off, off + b]));
        off += b;
    }
    raw_safetensors(&d.join("model.safetensors"), &entries, &vec![0u8; off]);
}

#[test]
fn missing_tensor_is_named() {
    let d = tiny_model("missing", WType::F32);
    rewrite(&d, |e| e.retain(|t| t.0 != "model.layers.2.mlp.up_proj.weight"));
    expect_err(&d, &["missing tensor `model.layers.2.mlp.up_proj.weight`"]);
    rewrite(&d, |e| e.retain(|t| t.0 != "action.model.blocks.1.cross_attn.kv.bias"));
    expect_err(&d, &["missing tensor `action.model.blocks.1.cross_attn.kv.bias`"]);
}

#[test]
fn wrong_shape_and_dtype_are_named() {
    let d = tiny_model("shape", WType::F32);
    rewrite(&d, |e| {
        for t in e.iter_mut() {
            if t.0 == "model.layers.1.self_attn.k_proj.weight" {
                t.2 = vec![64, 64];
            }
        }
    });
    expect_err(&d, &["model.layers.1.self_attn.k_proj.weight", "expected shape [32, 64], found [64, 64]"]);
    rewrite(&d, |e| {
        for t in e.iter_mut() {
            if t.0 == "plan.spatial_tokens" {
                t.1 = "I32".into();
            }
        }
    });
    expect_err(&d, &["plan.spatial_tokens", "expected dtype F32, F16 or BF16, found I32"]);
}

#[test]
fn transformers5_names_are_accepted_and_duplicates_refused() {
    let d = tiny_model("t5names", WType::F32);
    rewrite(&d, |e| {
        for t in e.iter_mut() {
            if let Some(r) = t.0.strip_prefix("visual.") {
                t.0 = format!("model.visual.{r}");
            } else if let Some(r) = t.0.strip_prefix("model.") {
                t.0 = format!("model.language_model.{r}");
            }
        }
        e.push(("lm_head.weight".into(), "F32".into(), vec![512, 64]));
    });
    assert_eq!(open_msg(&d), "ok");
    rewrite(&d, |e| e.push(("model.language_model.norm.weight".into(), "F32".into(), vec![64])));
    expect_err(&d, &["`model.language_model.norm.weight`", "`model.norm.weight`", "canonical name `model.norm.weight`"]);
}

#[test]
fn shard_index_errors() {
    let d = tiny_model("shards", WType::F32);
    std::fs::write(d.join("model.safetensors.index.json"), r#"{"weight_map": {"model.norm.weight": "model-00002-of-00002.safetensors"}}"#).unwrap();
    expect_err(&d, &["model-00002-of-00002.safetensors"]);
    std::fs::write(
        d.join("model.safetensors.index.json"),
        r#"{"weight_map": {"model.norm.weight": "model.safetensors", "extra.weight": "model.safetensors"}}"#,
    )
    .unwrap();
    expect_err(&d, &["model.safetensors.index.json", "`extra.weight`", "does not contain it"]);
    std::fs::write(d.join("model.safetensors.index.json"), r#"{"weight_map": {"model.norm.weight": "../x.safetensors"}}"#).unwrap();
    expect_err(&d, &["not a file in the directory"]);
    std::fs::write(d.join("model.safetensors.index.json"), "{").unwrap();
    expect_err(&d, &["model.safetensors.index.json", "not JSON"]);
}

fn with_ftact(name: &str, edit: impl Fn(&mut serde_json::Value)) -> std::path::PathBuf {
    let d = tiny_model(name, WType::F32);
    let mut v: serde_json::Value = serde_json::from_str(TINY_FTACT).unwrap();
    edit(&mut v);
    std::fs::write(d.join("ftact.json"), serde_json::to_string(&v).unwrap()).unwrap();
    d
}

#[test]
fn ftact_json_fields_are_checked() {
    use serde_json::json;
    let cases: Vec<(Edit, Vec<&str>)> = vec![
        (Box::new(|v| v["format"] = json!("ftact/2")), vec!["ftact.json", "`format`", "ftact/2"]),
        (Box::new(|v| v["colour"] = json!(1)), vec!["`colour`", "unknown field"]),
        (Box::new(|v| v["plan"]["waypoint_head"]["depth"] = json!(2)), vec!["`plan.waypoint_head.depth`", "unknown field"]),
        (Box::new(|v| v["image"]["height"] = json!(50)), vec!["`image.height`", "multiple of 28"]),
        (Box::new(|v| v["image"]["width"] = json!("56")), vec!["`image.width`", "expected an integer"]),
        (
            Box::new(|v| {
                v["plan"].as_object_mut().unwrap().remove("latent_steps");
            }),
            vec!["`plan.latent_steps`", "missing"],
        ),
        (Box::new(|v| v["plan"]["spatial_tokens"] = json!(0)), vec!["`plan.spatial_tokens`", "0 is out of range: expected an integer in [1, 256]"]),
        (Box::new(|v| v["plan"]["waypoint_head"]["activation"] = json!("tanh")), vec!["`plan.waypoint_head.activation`", "tanh"]),
        (Box::new(|v| v["plan"]["waypoint_head"]["output"] = json!("softmax")), vec!["`plan.waypoint_head.output`"]),
        (Box::new(|v| v["plan"]["bridge_token_ids"] = json!([1, 9999])), vec!["`plan.bridge_token_ids[1]`", "9999"]),
        (Box::new(|v| v["prompt"]["max_instruction_tokens"] = json!(0)), vec!["`prompt.max_instruction_tokens`"]),
        (Box::new(|v| v["action"]["depth"] = json!(9)), vec!["`action.depth`", "more than the VLM's 4 layers"]),
        (Box::new(|v| v["action"]["norm"] = json!("layer")), vec!["`action.norm`", "layer"]),
        (Box::new(|v| v["action"]["norm_eps"] = json!(-1.0)), vec!["`action.norm_eps`"]),
        (Box::new(|v| v["action"]["sampler"]["kind"] = json!("euler")), vec!["`action.sampler.kind`", "euler"]),
        (Box::new(|v| v["action"]["sampler"]["steps"] = json!(0)), vec!["`action.sampler.steps`"]),
        (Box::new(|v| v["action"]["sampler"]["prediction"] = json!("v_prediction")), vec!["`action.sampler.prediction`"]),
        (Box::new(|v| v["action"]["sampler"]["prediction"] = json!("velocity")), vec!["`action.sampler.prediction`", "does not go with"]),
        (Box::new(|v| v["action"]["sampler"]["clip_sample"] = json!(true)), vec!["`action.sampler.clip_sample`", "ddim"]),
        (Box::new(|v| v["action"]["sampler"]["beta_schedule"] = json!("cosine")), vec!["`action.sampler.beta_schedule`"]),
        (Box::new(|v| v["action"]["ctrl_freq"] = json!(0)), vec!["`action.ctrl_freq`"]),
        (Box::new(|v| v["action"]["kv_layers"] = json!(2)), vec!["`action.kv_layers`", "unknown field"]),
        (Box::new(|v| v["quant"] = json!({"format": "q4_k"})), vec!["`quant.format`", "q4_k"]),
    ];
    for (i, (edit, needles)) in cases.into_iter().enumerate() {
        let d = with_ftact(&format!("ft{i}"), edit);
        expect_err(&d, &needles);
    }
    let d = tiny_model("ftjson", WType::F32);
    std::fs::write(d.join("ftact.json"), "{\"format\": ").unwrap();
    expect_err(&d, &["ftact.json", "not valid JSON"]);
}

#[test]
fn template_rules() {
    use serde_json::json;
    let cases: Vec<(serde_json::Value, Vec<&str>)> = vec![
        (json!([10, -1, 11]), vec!["`prompt.template`", "exactly one -2"]),
        (json!([10, -1, -2, -2]), vec!["`prompt.template`", "exactly one -2", "found 2"]),
        (json!([10, -2, 11]), vec!["`prompt.template`", "at least one -1"]),
        (json!([10, -1, -2, 503]), vec!["`prompt.template[3]`", "image/video/vision_start/vision_end"]),
        (json!([500, -1, -2]), vec!["`prompt.template[0]`", "image/video"]),
        (json!([10, -1, -2, 512]), vec!["`prompt.template[3]`", "not below vocab_size 512"]),
        (json!([10, -3, -1, -2]), vec!["`prompt.template[1]`", "-3"]),
        (json!([10, "x", -1, -2]), vec!["`prompt.template[1]`", "expected an integer"]),
    ];
    for (i, (t, needles)) in cases.into_iter().enumerate() {
        let d = with_ftact(&format!("tpl{i}"), |v| v["prompt"]["template"] = t.clone());
        expect_err(&d, &needles);
    }
}

fn with_config(name: &str, edit: impl Fn(&mut serde_json::Value)) -> std::path::PathBuf {
    let d = tiny_model(name, WType::F32);
    let mut v: serde_json::Value = serde_json::from_str(TINY_CONFIG).unwrap();
    edit(&mut v);
    std::fs::write(d.join("config.json"), serde_json::to_string(&v).unwrap()).unwrap();
    d
}

#[test]
fn config_json_rules() {
    use serde_json::json;
    // 5.x style: text keys under text_config, rope under rope_parameters: accepted
    let d = with_config("cfg5", |v| {
        let o = v.as_object_mut().unwrap();
        let mut t = serde_json::Map::new();
        for k in ["hidden_size", "num_hidden_layers", "num_attention_heads", "num_key_value_heads", "intermediate_size", "vocab_size", "rms_norm_eps"] {
            t.insert(k.into(), o.remove(k).unwrap());
        }
        o.remove("rope_scaling");
        let theta = o.remove("rope_theta").unwrap();
        t.insert("rope_parameters".into(), json!({"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": theta}));
        o.insert("text_config".into(), serde_json::Value::Object(t));
    });
    assert_eq!(open_msg(&d), "ok");
    let cases: Vec<(Edit, Vec<&str>)> = vec![
        (Box::new(|v| v["text_config"] = json!({"hidden_size": 128})), vec!["config.json", "`hidden_size`", "given twice with different values"]),
        (Box::new(|v| v["text_config"] = json!({"hidden_size": 64, "rope_theta": 1000000})), vec!["ok"]),
        (
            Box::new(|v| {
                v.as_object_mut().unwrap().remove("num_key_value_heads");
            }),
            vec!["`num_key_value_heads`", "missing"],
        ),
        (Box::new(|v| v["num_key_value_heads"] = json!(3)), vec!["`num_key_value_heads`", "does not divide"]),
        (
            Box::new(|v| v["rope_scaling"] = json!({"type": "mrope", "mrope_section": [2, 3, 4]})),
            vec!["`rope_scaling.mrope_section`", "summing to head_dim/2 = 8"],
        ),
        (Box::new(|v| v["rope_scaling"] = json!({"type": "yarn", "mrope_section": [2, 3, 3]})), vec!["`rope_scaling.type`", "yarn"]),
        (
            Box::new(|v| {
                v.as_object_mut().unwrap().remove("rope_scaling");
            }),
            vec!["rope_scaling", "missing"],
        ),
        (Box::new(|v| v["rope_parameters"] = json!({"mrope_section": [2, 3, 3], "rope_theta": 5.0})), vec!["`rope_theta`", "given twice"]),
        (Box::new(|v| v["hidden_act"] = json!("gelu")), vec!["`hidden_act`", "gelu"]),
        (
            Box::new(|v| v["vision_config"]["out_hidden_size"] = json!(32)),
            vec!["`vision_config.out_hidden_size`", "expected the text hidden_size 64, found 32"],
        ),
        (Box::new(|v| v["vision_config"]["fullatt_block_indexes"] = json!([5])), vec!["`vision_config.fullatt_block_indexes[0]`"]),
        (Box::new(|v| v["image_token_id"] = json!(9999)), vec!["`image_token_id`", "9999"]),
        (
            Box::new(|v| {
                v.as_object_mut().unwrap().remove("vision_config");
            }),
            vec!["`vision_config`", "missing"],
        ),
    ];
    for (i, (edit, needles)) in cases.into_iter().enumerate() {
        let d = with_config(&format!("cfg{i}"), edit);
        if needles == ["ok"] {
            assert_eq!(open_msg(&d), "ok");
        } else {
            expect_err(&d, &needles);
        }
    }
    let d = tiny_model("cfgjson", WType::F32);
    std::fs::write(d.join("config.json"), "[").unwrap();
    expect_err(&d, &["config.json", "not valid JSON"]);
}

fn tiny_cfg() -> Config {
    Config::parse(TINY_CONFIG, TINY_FTACT).unwrap()
}

#[test]
fn instruction_rules() {
    let c = tiny_cfg();
    let g = [Grid { t: 1, h: 4, w: 4 }];
    let mut ids = Vec::new();
    let long: Vec<i64> = (0..17).map(|i| 20 + i).collect();
    let e = prompt::build(&c, &long, &g, &mut ids).unwrap_err().to_string();
    assert!(e.contains("17 tokens") && e.contains("max_instruction_tokens = 16"), "{e}");
    let e = prompt::build(&c, &[20, 503], &g, &mut ids).unwrap_err().to_string();
    assert!(e.contains("instruction_ids[1] = 503") && e.contains("image/video"), "{e}");
    let e = prompt::build(&c, &[20, 600], &g, &mut ids).unwrap_err().to_string();
    assert!(e.contains("instruction_ids[1] = 600") && e.contains("vocab_size 512"), "{e}");
    let e = prompt::build(&c, &[20], &[g[0], g[0]], &mut ids).unwrap_err().to_string();
    assert!(e.contains("1 image blocks but 2 images"), "{e}");
    prompt::build(&c, &[20, 21], &g, &mut ids).unwrap();
    // tiny: 56×56 frame → 2×2 merged tokens: [10 11 12 <vs> pad×4 <ve> 20 21 13 14]
    assert_eq!(ids, vec![10, 11, 12, 500, 503, 503, 503, 503, 501, 20, 21, 13, 14]);
}

#[test]
fn image_pad_count_must_match() {
    let c = tiny_cfg();
    let g = [Grid { t: 1, h: 4, w: 4 }];
    let cap = c.max_prompt_len();
    let ok = [10, 500, 503, 503, 503, 503, 501, 20];
    prompt::check_input_ids(&c, &ok, &g, cap).unwrap();
    let e = prompt::check_input_ids(&c, &[10, 500, 503, 503, 503, 501, 20], &g, cap).unwrap_err().to_string();
    assert!(e.contains("3 <|image_pad|> tokens") && e.contains("4 image tokens"), "{e}");
    let e = prompt::check_input_ids(&c, &[10, 503, 503, 503, 503, 501], &g, cap).unwrap_err().to_string();
    assert!(e.contains("must follow <|vision_start|>"), "{e}");
    let e = prompt::check_input_ids(&c, &[10, 500, 503, 503, 503, 503], &g, cap).unwrap_err().to_string();
    assert!(e.contains("no <|vision_end|>"), "{e}");
    let e = prompt::check_input_ids(&c, &[10, 20], &g, cap).unwrap_err().to_string();
    assert!(e.contains("0 image blocks but 1 images"), "{e}");
    let e = prompt::check_input_ids(&c, &[10, 504, 20], &g, cap).unwrap_err().to_string();
    assert!(e.contains("video token"), "{e}");
    let long = vec![10i64; cap + 1];
    let e = prompt::check_input_ids(&c, &long, &g, cap).unwrap_err().to_string();
    assert!(e.contains(&format!("{} tokens", cap + 1)), "{e}");
}

#[test]
fn trace_cli_reports_bad_inputs() {
    let d = tiny_model("trace-bad", WType::F32);
    let io = scratch("trace-bad-io");
    let inp = io.join("in.safetensors");
    // vision_embeds with one row too few for the grid's 4 tokens
    let mut data = vec![0u8; 3 * 64 * 4];
    data.extend_from_slice(&[1i64, 4, 4].iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>());
    data.extend_from_slice(&[20i64].iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>());
    raw_safetensors(
        &inp,
        &[("vision_embeds", "F32", vec![3, 64], [0, 768]), ("image_grid_thw", "I64", vec![1, 3], [768, 792]), ("instruction_ids", "I64", vec![1], [792, 800])],
        &data,
    );
    let out = std::process::Command::new(ftact_bin())
        .args(["trace", "--model", d.to_str().unwrap(), "--inputs", inp.to_str().unwrap(), "--out", io.join("o.safetensors").to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("need 4 image token rows") && err.contains("3 rows"), "{err}");
    assert!(!io.join("o.safetensors").exists() && !io.join("o.safetensors.partial").exists(), "nothing half-written");
}
