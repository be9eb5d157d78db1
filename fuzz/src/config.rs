//! Target `config`: a model directory's `config.json` (Hugging Face's Qwen2.5-VL config) and
//! `ftact.json` parsed together with `ftact_model::Config::parse`, as every open does; an
//! accepted configuration's derived sizes (tokens per image, prompt and KV lengths) and its
//! weight manifest are computed too, since the engine sizes its scratch from them.
//!
//! Input layout: config.json, a NUL byte, ftact.json (JSON text never holds a raw NUL). Bytes
//! that are not UTF-8 are replaced (U+FFFD), so the mutator's byte flips still reach the parser.

use ftact_model::Config;

use super::Outcome;

pub fn run(data: &[u8]) -> Outcome {
    let (cfg, ft) = super::split_at_byte(data, 0);
    let (cfg, ft) = (String::from_utf8_lossy(cfg), String::from_utf8_lossy(ft));
    let c = Config::parse(&cfg, &ft).map_err(|e| e.to_string())?;
    let _ = (c.tokens_per_image(), c.n_images(), c.max_prompt_len(), c.plan_tokens(), c.max_seq());
    let _ = ftact_offline::synth::manifest(&c).len();
    Ok(())
}
