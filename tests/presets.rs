//! The presets against the tokenizers `ftact synth` writes with them: the `small` and `3b`
//! prompt templates are Qwen2's chat template around one image and the instruction, tokenized
//! by the full Qwen2 vocabulary (presets/qwen2-tokenizer) with added tokens parsed, and each
//! preset's tokenizer fits its model (ids below vocab_size, vision tokens at config.json's ids).
//! Library level: no CLI.

use std::io::Read;

use ftact_model::tokenizer::Tokenizer;
use ftact_model::Config;

/// Qwen2's chat template for one user turn: an image, then the instruction.
const QWEN2_CHAT: &str =
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n{image}{instruction}<|im_end|>\n<|im_start|>assistant\n";

fn full() -> Tokenizer {
    let f = std::fs::File::open("presets/qwen2-tokenizer/tokenizer.json.gz").unwrap();
    let mut s = String::new();
    flate2::read::GzDecoder::new(f).read_to_string(&mut s).unwrap();
    Tokenizer::from_json(&s).unwrap()
}

fn preset(name: &str) -> Config {
    let read = |f: &str| std::fs::read_to_string(format!("presets/{name}/{f}")).unwrap();
    Config::parse(&read("config.json"), &read("ftact.json")).unwrap_or_else(|e| panic!("{name}: {e}"))
}

#[test]
fn qwen2_presets_templates_are_the_chat_template_tokenized() {
    let tok = full();
    let want = tok.encode_template(QWEN2_CHAT).unwrap();
    // what presets/README.md lists, so a change of either side shows here
    assert_eq!(want, [151644, 8948, 198, 2610, 525, 264, 10950, 17847, 13, 151645, 198, 151644, 872, 198, -1, -2, 151645, 198, 151644, 77091, 198]);
    for name in ["small", "3b"] {
        let cfg = preset(name);
        assert_eq!(cfg.ftact.template, want, "{name}: prompt.template is not Qwen2's chat template by the Qwen2 tokenizer");
        tok.check_model(&cfg).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
}

#[test]
fn tiny_preset_fits_its_tokenizer() {
    let tok = Tokenizer::open(std::path::Path::new("presets/tiny/tokenizer.json")).unwrap();
    let cfg = preset("tiny");
    tok.check_model(&cfg).unwrap();
    assert!(tok.n_ids() <= cfg.text.vocab, "{} ids, vocab {}", tok.n_ids(), cfg.text.vocab);
}
