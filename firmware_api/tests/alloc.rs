//! tests/c/test_alloc.c: with malloc & co. interposed by the program itself, no heap call happens
//! in the whole process during plans beside acts and steps after the first; and none while
//! `ftact_set_instruction` sets 16-token texts (each followed by a step) after the first.

mod common;
use common::*;
use std::process::Command;

#[test]
fn no_heap_calls_after_the_first_step() {
    let d = scratch("alloc");
    let exe = compile(&[crate_dir().join("tests/c/test_alloc.c")], &d.join("test_alloc"), false, &[]);
    for name in [FIXTURES[0], FIXTURES[1]] {
        let out = run(Command::new(&exe).arg(fixture(name).join("model")));
        assert!(out.contains("test_alloc: 0 failed checks"), "{out}");
    }
}

/// The longest prefix of `seed` (on a character boundary) that is exactly `n` tokens, if any.
fn prefix_of_tokens(tok: &ftact_model::tokenizer::Tokenizer, seed: &str, n: usize) -> Option<String> {
    let ends = seed.char_indices().map(|(i, _)| i).chain([seed.len()]);
    let mut best = None;
    for e in ends {
        let t = &seed[..e];
        if tok.encode_to_vec(t, ftact_model::tokenizer::Specials::Refuse).map(|v| v.len()) == Ok(n) {
            best = Some(t.to_string());
        }
    }
    best
}

#[test]
fn no_heap_calls_setting_text_instructions() {
    let d = scratch("alloc-text");
    let exe = compile(&[crate_dir().join("tests/c/test_alloc.c")], &d.join("test_alloc"), false, &[]);
    let m = text_model(&d.join("tiny"));
    let tok = tiny_tokenizer();
    // 16 tokens each (the tiny model's max_instruction_tokens): ASCII; text NFC changes (combining
    // marks: the normalization buffers are used); CJK; digits and punctuation
    let seeds = [
        "pick up the red block and put it in the green bowl on the left side",
        "cafe\u{301} cre\u{300}me bru\u{302}le\u{301}e for the na\u{308}ive robot arm today",
        "拿起红色的 a b c d e f g h i j k l m n o p",
        "move 12.5 cm left, then 3 cm up; stop!",
    ];
    let texts: Vec<String> = seeds.iter().filter_map(|s| prefix_of_tokens(&tok, s, 16)).collect();
    eprintln!("16-token texts: {texts:?}");
    assert_eq!(texts.len(), seeds.len(), "a seed has no 16-token prefix: {texts:?}");
    assert!(texts.iter().any(|t| !ftact_model::tokenizer::nfc::is_nfc(t)), "no text needs normalization: {texts:?}");
    let td = export_texts(&d.join("texts"), &texts.iter().map(String::as_str).collect::<Vec<_>>());
    let out = run(Command::new(&exe).arg("--text").arg(&m).arg(&td));
    assert!(out.contains("test_alloc: 0 failed checks"), "{out}");
}
