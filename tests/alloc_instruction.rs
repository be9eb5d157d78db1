//! After open, `Engine::set_instruction` allocates nothing: NFC, the split, the merges and the
//! prompt all run in buffers sized at open (a counting global allocator watches), for plain
//! English, text that needs NFC (decomposed accents, conjoining jamo), CJK, a long run of one
//! letter and the longest text that still fits, and for refusals (whose messages are built
//! only then).

mod common;

use std::sync::atomic::Ordering;

use ftact_runtime::engine::{Engine, Options};

#[path = "common/counting.rs"]
mod counting;
use counting::{ALLOCS, COUNTING};

#[global_allocator]
static GLOBAL: counting::Counting = counting::Counting;

/// The tiny model with the full Qwen2 vocabulary (151,936 embedding rows, vision ids at their
/// Qwen2.5-VL values, 32 instruction tokens) and presets/qwen2-tokenizer.
fn tiny_with_qwen2_vocabulary() -> std::path::PathBuf {
    let d = common::scratch("alloc-instr-qwen2");
    let mut cfg: serde_json::Value = serde_json::from_str(common::TINY_CONFIG).unwrap();
    for (k, v) in [
        ("vocab_size", 151936),
        ("vision_start_token_id", 151652),
        ("vision_end_token_id", 151653),
        ("vision_token_id", 151654),
        ("image_token_id", 151655),
        ("video_token_id", 151656),
    ] {
        cfg[k] = v.into();
    }
    let cfg = cfg.to_string();
    let mut ft: serde_json::Value = serde_json::from_str(common::TINY_FTACT).unwrap();
    ft["prompt"]["max_instruction_tokens"] = 32.into();
    let ft = ft.to_string();
    let parsed = ftact_model::Config::parse(&cfg, &ft).unwrap();
    ftact_offline::synth::write_weights(&parsed, &d, 7, ftact_quant::WType::F16, |_, _| {}).unwrap();
    std::fs::write(d.join("config.json"), cfg).unwrap();
    std::fs::write(d.join("ftact.json"), ft).unwrap();
    let mut json = String::new();
    let gz = std::fs::File::open("presets/qwen2-tokenizer/tokenizer.json.gz").unwrap();
    std::io::Read::read_to_string(&mut flate2::read::GzDecoder::new(gz), &mut json).unwrap();
    std::fs::write(d.join("tokenizer.json"), json).unwrap();
    d
}

#[test]
fn set_instruction_allocates_nothing_after_open() {
    let d = common::tiny_model("alloc-instr", ftact_quant::WType::F32);
    std::fs::write(d.join("tokenizer.json"), include_str!("../presets/tiny/tokenizer.json")).unwrap();
    let tiny = Engine::open(&d, &Options::default()).unwrap();
    let qwen2 = Engine::open(&tiny_with_qwen2_vocabulary(), &Options::default()).unwrap();
    // the most bytes 32 tokens can cover (128-byte tokens, 4× NFC shrink): fills every buffer
    let long = "=".repeat(32 * 128 * 4);
    let tiny_texts = ["pick up the red block", "the cafe\u{301} cup", "\u{1100}\u{1161}\u{11a8} \u{1112}\u{1161}\u{11ab}", "拿起", "Don't go!!  \t\n  42"];
    let qwen2_texts = [
        "pick up the red block on the left side of the table and place it gently into the blue bowl",
        "把红色的方块放进蓝色的碗里",
        "the cafe\u{301} cup, \u{1100}\u{1161}\u{11a8}",
        "aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa",
        "                                                                                                                                x",
    ];
    let runs = |eng: &Engine, texts: &[&str]| {
        for t in texts {
            eng.set_instruction(t).unwrap_or_else(|e| panic!("{t:?}: {e}"));
        }
    };
    runs(&tiny, &tiny_texts); // warm-up
    runs(&qwen2, &qwen2_texts);
    let _ = qwen2.set_instruction(&long);
    COUNTING.store(true, Ordering::SeqCst);
    for _ in 0..3 {
        runs(&tiny, &tiny_texts);
        runs(&qwen2, &qwen2_texts);
    }
    COUNTING.store(false, Ordering::SeqCst);
    let n = ALLOCS.swap(0, Ordering::SeqCst);
    assert_eq!(n, 0, "{n} heap allocations in 30 set_instruction calls");
    // the longest text the buffers hold is encoded (and refused as too many tokens) in them too;
    // only the refusal's message is allocated
    COUNTING.store(true, Ordering::SeqCst);
    let e = qwen2.set_instruction(&long);
    COUNTING.store(false, Ordering::SeqCst);
    let n = ALLOCS.swap(0, Ordering::SeqCst);
    assert!(e.is_err() && n <= 2, "{e:?}: {n} allocations");
}
