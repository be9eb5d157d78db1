//! Text instructions through the engine: `Engine::set_instruction` with the model directory's
//! tokenizer.json (the `tiny` preset's truncated Qwen2 vocabulary), `prompt.template_text`, and
//! the refusals: empty text, added-token text, too many tokens, no tokenizer.json, a tokenizer
//! whose ids pass the embedding rows or whose vision tokens sit at other ids than config.json's.
//! After every refusal the previous instruction stays in force.

mod common;

use std::path::Path;

use ftact_model::image::{Frame, PixelFormat};
use ftact_model::tokenizer::{Specials, Tokenizer};
use ftact_model::ModelError;
use ftact_runtime::engine::{Engine, Observation, Options};
use serde_json::Value;

const TINY_TOKENIZER: &str = include_str!("../presets/tiny/tokenizer.json");

fn with_tokenizer(name: &str) -> std::path::PathBuf {
    let d = common::tiny_model(name, ftact_quant::WType::F32);
    std::fs::write(d.join("tokenizer.json"), TINY_TOKENIZER).unwrap();
    d
}

/// Waypoints of one plan + act with `set` applied to a fresh engine on `d`.
fn waypoints(eng: &Engine) -> Vec<f32> {
    let img = vec![90u8; 56 * 56 * 3];
    let fr = [Frame { data: &img, width: 56, height: 56, stride: 0, format: PixelFormat::Rgb8 }];
    let state = vec![0.1f32; 7];
    let obs = Observation { images: &fr, state: &state, action_mask: None, noise: None, seed: 3, ctrl_freq: None };
    let (mut wp, mut ac) = (vec![0f32; 30], vec![0f32; 56]);
    eng.step(&obs, &mut wp, &mut ac).unwrap();
    wp
}

fn tiny_tokenizer() -> Tokenizer {
    Tokenizer::from_json(TINY_TOKENIZER).unwrap()
}

#[test]
fn text_gives_the_tokenizers_ids_and_the_same_plan_as_those_ids() {
    let d = with_tokenizer("instr-text");
    let eng = Engine::open(&d, &Options::default()).unwrap();
    let text = "pick up the red block";
    eng.set_instruction(text).unwrap();
    let want: Vec<i64> = tiny_tokenizer().encode_to_vec(text, Specials::Ordinary).unwrap().into_iter().map(i64::from).collect();
    assert_eq!(eng.instruction_ids().unwrap(), want);
    let by_text = waypoints(&eng);
    let eng2 = Engine::open(&d, &Options::default()).unwrap();
    eng2.set_instruction_ids(&want).unwrap();
    assert_eq!(waypoints(&eng2), by_text);
    // ids afterwards: the text's ids are no longer reported
    eng.set_instruction_ids(&want).unwrap();
    assert!(eng.instruction_ids().unwrap().is_empty());
}

#[test]
fn refusals_keep_the_previous_instruction() {
    let d = with_tokenizer("instr-refuse");
    let eng = Engine::open(&d, &Options::default()).unwrap();
    eng.set_instruction("stack the cups").unwrap();
    let ids = eng.instruction_ids().unwrap();
    let before = waypoints(&eng);
    let long = "red ".repeat(40);
    let huge = "x".repeat(16 * 128 * 4 + 1);
    for (text, want) in [
        ("", "the instruction is empty"),
        ("go <|im_start|> now", "`<|im_start|>` at byte 3"),
        ("<tool_call>", "the added token 508"),
        (long.as_str(), "more than prompt.max_instruction_tokens = 16"),
        (huge.as_str(), "more than the 1024 bytes prompt.max_instruction_tokens = 16 tokens can cover"),
    ] {
        let e = eng.set_instruction(text).unwrap_err();
        assert!(matches!(e, ModelError::Input { .. }), "{e}");
        assert!(e.to_string().contains(want), "{e} lacks {want:?}");
        assert_eq!(eng.instruction_ids().unwrap(), ids);
        assert_eq!(waypoints(&eng), before, "after refusing {want:?}");
    }
    // the count in the refusal is the tokenizer's exact count, not the cap
    let e = eng.set_instruction(&long).unwrap_err().to_string();
    let n = tiny_tokenizer().encode_to_vec(&long, Specials::Ordinary).unwrap().len();
    assert!(e.contains(&format!("is {n} tokens")), "{e}");
}

#[test]
fn without_tokenizer_json_text_is_unsupported_and_ids_work() {
    let d = common::tiny_model("instr-none", ftact_quant::WType::F32);
    let eng = Engine::open(&d, &Options::default()).unwrap();
    assert!(eng.tokenizer().is_none());
    let e = eng.set_instruction("pick up the red block").unwrap_err();
    assert!(matches!(e, ModelError::Unsupported { .. }), "{e}");
    assert!(e.to_string().contains("no tokenizer.json") && e.to_string().contains("set_instruction_ids"), "{e}");
    eng.set_instruction_ids(&[20, 21]).unwrap();
    waypoints(&eng);
}

fn edit_json(path: &Path, f: impl Fn(&mut Value)) {
    let mut v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

fn open_err(d: &Path) -> String {
    match Engine::open(d, &Options::default()) {
        Ok(_) => panic!("{} opened", d.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn template_text_is_tokenized_at_open() {
    let d = with_tokenizer("instr-template");
    let text = "<|im_start|>user\n{image}{instruction}<|im_end|>\n<|im_start|>assistant\n";
    edit_json(&d.join("ftact.json"), |v| {
        v["prompt"].as_object_mut().unwrap().remove("template");
        v["prompt"]["template_text"] = text.into();
    });
    let eng = Engine::open(&d, &Options::default()).unwrap();
    let t = tiny_tokenizer();
    let mut want = vec![505i64];
    want.extend(t.encode_to_vec("user\n", Specials::Ordinary).unwrap().into_iter().map(i64::from));
    want.extend([-1, -2, 506]);
    want.extend(t.encode_to_vec("\n", Specials::Ordinary).unwrap().into_iter().map(i64::from));
    want.push(505);
    want.extend(t.encode_to_vec("assistant\n", Specials::Ordinary).unwrap().into_iter().map(i64::from));
    assert_eq!(eng.config().ftact.template, want);
    assert_eq!(eng.config().ftact.template_text.as_deref(), Some(text));
    eng.set_instruction("open the drawer").unwrap();
    waypoints(&eng);

    // both forms, neither, a template text without tokenizer.json, one naming image tokens
    edit_json(&d.join("ftact.json"), |v| v["prompt"]["template"] = serde_json::json!([10, -1, -2]));
    assert!(open_err(&d).contains("both `template` and `template_text`"));
    edit_json(&d.join("ftact.json"), |v| {
        let p = v["prompt"].as_object_mut().unwrap();
        p.remove("template");
        p.remove("template_text");
    });
    assert!(open_err(&d).contains("`prompt.template`: missing"));
    edit_json(&d.join("ftact.json"), |v| v["prompt"]["template_text"] = text.into());
    std::fs::remove_file(d.join("tokenizer.json")).unwrap();
    let e = open_err(&d);
    assert!(e.contains("prompt.template_text") && e.contains("tokenizer.json, which is missing"), "{e}");
    std::fs::write(d.join("tokenizer.json"), TINY_TOKENIZER).unwrap();
    edit_json(&d.join("ftact.json"), |v| v["prompt"]["template_text"] = "{image}<|image_pad|>{instruction}".into());
    let e = open_err(&d);
    assert!(e.contains("prompt.template[1]") && e.contains("503"), "{e}");
    edit_json(&d.join("ftact.json"), |v| v["prompt"]["template_text"] = "{instruction} only".into());
    assert!(open_err(&d).contains("at least one -1"));
}

#[test]
fn a_tokenizer_that_does_not_fit_the_model_is_refused_at_open() {
    // ids past the embedding rows
    let d = with_tokenizer("instr-rows");
    edit_json(&d.join("tokenizer.json"), |v| v["added_tokens"][9]["id"] = 600.into());
    let e = open_err(&d);
    assert!(e.contains("tokenizer.json") && e.contains("token 600") && e.contains("vocab_size is 512"), "{e}");
    // vision tokens at other ids than config.json's
    let d = with_tokenizer("instr-vision");
    edit_json(&d.join("tokenizer.json"), |v| {
        for t in v["added_tokens"].as_array_mut().unwrap() {
            match t["content"].as_str().unwrap() {
                "<|image_pad|>" => t["id"] = 504.into(),
                "<|video_pad|>" => t["id"] = 503.into(),
                _ => {}
            }
        }
    });
    let e = open_err(&d);
    assert!(e.contains("`<|") && e.contains("config.json's") && e.contains("does not belong to this model"), "{e}");
    // a malformed tokenizer.json fails the open with its message
    let d = with_tokenizer("instr-bad");
    std::fs::write(d.join("tokenizer.json"), &TINY_TOKENIZER[..100]).unwrap();
    assert!(open_err(&d).contains("tokenizer.json: `(file)`: not valid JSON"));
    // a directory (or FIFO) named tokenizer.json is not read
    std::fs::remove_file(d.join("tokenizer.json")).unwrap();
    std::fs::create_dir(d.join("tokenizer.json")).unwrap();
    assert!(open_err(&d).contains("tokenizer.json"));
}
