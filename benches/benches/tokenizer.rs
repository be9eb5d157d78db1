//! The Qwen2 tokenizer: encode throughput (tokens/s, one core) over the 7,996-string parity
//! corpus (tests/fixtures/tokenizer) and on a 20-word robot instruction, and the time of
//! `Engine::set_instruction` on it (tokenize + validate + build the prompt), next to tiktoken and
//! Hugging Face tokenizers measured in the same run by tools/reference/bench_tokenizer.py.
//!
//! `cargo bench -p ftact-benches --bench tokenizer`; the references need Python with `tiktoken`
//! and `tokenizers` and the qwen.tiktoken ranks: `FTACT_QWEN_WHEEL=dashscope-2.0.2-py3-none-any.whl`
//! (`pip download --no-deps dashscope`); without it only ftact's figures are printed.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

use ftact_benches::median;
use ftact_model::tokenizer::{Scratch, Specials, Tokenizer};
use ftact_runtime::engine::{Engine, Options};

const INSTRUCTION: &str = "pick up the red block on the left side of the table and place it into the blue bowl gently";

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn gunzip(p: &Path) -> String {
    let mut s = String::new();
    flate2::read::GzDecoder::new(std::fs::File::open(p).expect("gz")).read_to_string(&mut s).expect("gunzip");
    s
}

/// Seconds per call of `f`, median of `rounds` rounds of `n` calls.
fn time(rounds: usize, n: usize, mut f: impl FnMut()) -> f64 {
    median(
        (0..rounds)
            .map(|_| {
                let t0 = Instant::now();
                for _ in 0..n {
                    f();
                }
                t0.elapsed().as_secs_f64() / n as f64
            })
            .collect(),
    )
}

/// The tiny model with the Qwen2 vocabulary (151,936 rows), so that the engine takes its text.
fn model_dir(tok_json: &str) -> PathBuf {
    let d = root().join("target/bench-models/tokenizer-tiny-qwen2");
    if d.join("tokenizer.json").exists() {
        return d;
    }
    std::fs::create_dir_all(&d).expect("bench dir");
    let mut cfg: serde_json::Value = serde_json::from_str(include_str!("../../presets/tiny/config.json")).expect("tiny");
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
    let mut ft: serde_json::Value = serde_json::from_str(include_str!("../../presets/tiny/ftact.json")).expect("tiny");
    ft["prompt"]["max_instruction_tokens"] = 64.into();
    let (cfg, ft) = (cfg.to_string(), ft.to_string());
    let parsed = ftact_model::Config::parse(&cfg, &ft).expect("config");
    ftact_offline::synth::write_weights(&parsed, &d, 1, ftact_quant::WType::F16, |_, _| {}).expect("synth");
    std::fs::write(d.join("config.json"), cfg).expect("write");
    std::fs::write(d.join("ftact.json"), ft).expect("write");
    std::fs::write(d.join("tokenizer.json"), tok_json).expect("write");
    d
}

fn main() {
    let root = root();
    let t0 = Instant::now();
    let json = gunzip(&root.join("presets/qwen2-tokenizer/tokenizer.json.gz"));
    let tok = Tokenizer::from_json(&json).expect("tokenizer");
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let corpus = gunzip(&root.join("tests/fixtures/tokenizer/corpus.jsonl.gz"));
    let texts: Vec<String> =
        corpus.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).expect("line")["text"].as_str().expect("text").to_string()).collect();
    let longest = texts.iter().map(String::len).max().unwrap_or(0);
    let mut s = Scratch::new(longest);
    let mut n_ids = 0usize;
    let corpus_s = time(5, 1, || {
        n_ids = 0;
        for t in &texts {
            n_ids += tok.encode(t, Specials::Ordinary, &mut s, |_| {}).expect("encode");
        }
    });
    let mut n_instr = 0;
    let instr_s = time(5, 10_000, || n_instr = tok.encode(INSTRUCTION, Specials::Ordinary, &mut s, |_| {}).expect("encode"));
    let eng = Engine::open(&model_dir(&json), &Options { plan_threads: 1, ..Options::default() }).expect("engine");
    let set_s = time(5, 10_000, || eng.set_instruction(INSTRUCTION).expect("set_instruction"));

    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| c.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_default();
    println!("tokenizer ({cpu}; one core): load {load_ms:.0} ms ({} vocabulary pieces, {} ids)", tok.vocab_len(), tok.n_ids());
    println!("{:<44} {:>12} {:>12}", "", "Mtokens/s", "µs/call");
    println!(
        "{:<44} {:>12.2} {:>12.2}",
        format!("ftact encode, corpus ({} strings, {n_ids} ids)", texts.len()),
        n_ids as f64 / corpus_s / 1e6,
        corpus_s / texts.len() as f64 * 1e6
    );
    println!("{:<44} {:>12.2} {:>12.2}", format!("ftact encode, 20-word instruction ({n_instr} ids)"), n_instr as f64 / instr_s / 1e6, instr_s * 1e6);
    println!("{:<44} {:>12} {:>12.2}", "ftact Engine::set_instruction, same text", "", set_s * 1e6);

    let Ok(wheel) = std::env::var("FTACT_QWEN_WHEEL") else {
        println!("(references: set FTACT_QWEN_WHEEL to the dashscope wheel to time tiktoken and HF tokenizers in this run)");
        return;
    };
    let out =
        std::process::Command::new("python3").arg(root.join("tools/reference/bench_tokenizer.py")).args(["--wheel", &wheel, "--json", "--no-batch"]).output();
    let out = match out {
        Ok(o) if o.status.success() => o.stdout,
        Ok(o) => return println!("(references failed: {})", String::from_utf8_lossy(&o.stderr).trim()),
        Err(e) => return println!("(references: python3: {e})"),
    };
    let r: serde_json::Value = serde_json::from_slice(&out).expect("reference JSON");
    let res = &r["results"];
    let us = |k: &str| res[k]["us_per_call"].as_f64().unwrap_or(f64::NAN);
    let tps = |k: &str| res[k]["tokens_per_s"].as_f64().unwrap_or(f64::NAN);
    let ours_corpus = n_ids as f64 / corpus_s;
    let ours_instr = instr_s * 1e6;
    for (name, k, per_corpus) in [
        ("tiktoken encode_ordinary, corpus", "tiktoken.encode_ordinary corpus", true),
        ("HF tokenizers encode, corpus", "hf.encode corpus", true),
        ("tiktoken encode_ordinary, instruction", "tiktoken.encode_ordinary instruction", false),
        ("HF tokenizers encode, instruction", "hf.encode instruction", false),
    ] {
        let ratio = if per_corpus { ours_corpus / tps(k) } else { us(k) / ours_instr };
        println!("{:<44} {:>12.2} {:>12.2}   ftact is {ratio:.1}× as fast", name, tps(k) / 1e6, us(k));
    }
    println!(
        "(references from Python {}, tiktoken {}, tokenizers {}; Python call overhead included in theirs)",
        r["machine"]["python"], r["machine"]["tiktoken"], r["machine"]["tokenizers"]
    );
}
