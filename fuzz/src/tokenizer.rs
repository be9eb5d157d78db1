//! Target `tokenizer`: the tokenizer (`ftact_model::tokenizer`) as a hostile tokenizer.json and
//! hostile instruction text reach it.
//!
//! Input layout: `TOKENIZER_JSON NUL TEXT`, or just `TEXT` when the input holds no NUL (so a
//! text with a NUL inside is written `NUL TEXT`, with an empty tokenizer.json).
//!
//! - (a) `TOKENIZER_JSON` (from_utf8_lossy) goes to `Tokenizer::from_json`: a tokenizer or a
//!   clean error, never a panic. A tokenizer that loads encodes `TEXT` with the checks of (b)
//!   that hold for any tokenizer (Ordinary and Refuse).
//! - (b) The `tiny` preset's tokenizer (parsed once per process) encodes `TEXT`
//!   (from_utf8_lossy) in all three `Specials` modes, each time with a `Scratch` sized to the
//!   text: Ordinary ids decode to NFC(text); Refuse fails exactly when the text holds an added
//!   token's text and otherwise gives the Ordinary ids; Parse gives no added-token id when the
//!   text holds none (and then the Ordinary ids), at least one when it does, and decodes to
//!   NFC(text) too (the tiny preset's added tokens are ASCII between `<` and `>`, which nothing
//!   composes or reorders with). A Scratch one byte too small is an error, not a reallocation.
//!
//! [`run_counted`] also takes the process's allocation counter: no encode into a Scratch sized
//! for the text may allocate (the libFuzzer driver counts with its global allocator; the stable
//! replay in tests/fuzz_regressions.rs calls [`run`], which does not count).

use std::sync::OnceLock;

use ftact_model::tokenizer::{Scratch, Specials, Tokenizer};
use unicode_normalization::UnicodeNormalization;

use super::Outcome;

fn tiny() -> &'static Tokenizer {
    static T: OnceLock<Tokenizer> = OnceLock::new();
    T.get_or_init(|| Tokenizer::from_json(include_str!("../../presets/tiny/tokenizer.json")).expect("the tiny preset's tokenizer.json loads"))
}

/// Splits the input: (tokenizer.json if there is a NUL, text).
fn parts(data: &[u8]) -> (Option<&[u8]>, &[u8]) {
    match data.iter().position(|&b| b == 0) {
        Some(i) => (Some(&data[..i]), &data[i + 1..]),
        None => (None, data),
    }
}

pub fn run(data: &[u8]) -> Outcome {
    run_counted(data, None)
}

/// As [`run`]; with `allocs` (the process's count of heap allocations so far), no encode may move it.
pub fn run_counted(data: &[u8], allocs: Option<&dyn Fn() -> u64>) -> Outcome {
    let (json, text) = parts(data);
    let text = String::from_utf8_lossy(text);
    encode_checks(tiny(), &text, true, allocs);
    match json {
        None => Ok(()),
        Some(j) => match Tokenizer::from_json(&String::from_utf8_lossy(j)) {
            Ok(tok) => {
                encode_checks(&tok, &text, false, allocs);
                Ok(())
            }
            Err(e) => Err(e.to_string()),
        },
    }
}

/// Encodes `text` with `specials` into a Scratch sized to it; the ids (allocation-checked).
fn encode(tok: &Tokenizer, text: &str, specials: Specials, allocs: Option<&dyn Fn() -> u64>) -> Result<Vec<u32>, String> {
    let mut s = Scratch::new(text.len());
    // every id covers at least one byte of the normalized text, at most 3x the text
    let mut ids = Vec::with_capacity(3 * text.len() + 1);
    let before = allocs.map(|f| f());
    let r = tok.encode(text, specials, &mut s, |id| ids.push(id));
    if let (Some(f), Some(b)) = (allocs, before) {
        let n = f() - b;
        assert!(n == 0 || r.is_err(), "encoding {} bytes ({specials:?}) into a Scratch sized for them allocated {n} times", text.len());
    }
    let n = r.map_err(|e| e.to_string())?;
    assert_eq!(n, ids.len(), "encode's count differs from the ids it emitted");
    Ok(ids)
}

fn decode(tok: &Tokenizer, ids: &[u32], what: &str) -> String {
    match tok.decode(ids) {
        Ok(s) => s,
        Err(e) => panic!("{what}: an emitted id is not a token: {e}"),
    }
}

fn encode_checks(tok: &Tokenizer, text: &str, tiny: bool, allocs: Option<&dyn Fn() -> u64>) {
    // the NFC normalizer is on exactly when the byte budget allows for shrinking (text_capacity)
    let nfc_on = tok.text_capacity(1) == Some(tok.longest_token() * ftact_model::tokenizer::nfc::SHRINK);
    let normalized: String = if nfc_on { text.nfc().collect() } else { text.to_string() };
    let ordinary = encode(tok, text, Specials::Ordinary, allocs).unwrap_or_else(|e| panic!("Ordinary encode of {} bytes failed: {e}", text.len()));
    assert!(text.is_empty() || !ordinary.is_empty(), "a text of {} bytes gave no ids", text.len());
    assert!(ordinary.len() <= normalized.len(), "{} ids for {} normalized bytes", ordinary.len(), normalized.len());
    let back = decode(tok, &ordinary, "Ordinary");
    assert!(back == normalized, "Ordinary ids decode to {back:?}, not the normalized text {normalized:?}");

    let holds_added = tok.added().iter().any(|t| text.contains(t.content.as_str()));
    match encode(tok, text, Specials::Refuse, allocs) {
        Ok(ids) => {
            assert!(!holds_added, "Refuse accepted a text holding an added token's text");
            assert_eq!(ids, ordinary, "Refuse and Ordinary ids differ on a text without added tokens");
        }
        Err(e) => assert!(holds_added, "Refuse refused a text without added tokens: {e}"),
    }

    if tiny {
        let parse = encode(tok, text, Specials::Parse, allocs).unwrap_or_else(|e| panic!("Parse encode of {} bytes failed: {e}", text.len()));
        let added = parse.iter().filter(|&&id| tok.added().iter().any(|t| t.id == id)).count();
        if holds_added {
            assert!(added > 0, "Parse found no added token in a text holding one");
        } else {
            assert_eq!(added, 0, "Parse emitted added-token ids for a text without any");
            assert_eq!(parse, ordinary, "Parse and Ordinary ids differ on a text without added tokens");
        }
        let back = decode(tok, &parse, "Parse");
        assert!(back == normalized, "Parse ids decode to {back:?}, not the normalized text {normalized:?}");
    }

    // a Scratch one byte too small: an error, never a reallocation or a panic
    if !text.is_empty() {
        let mut s = Scratch::new(text.len() - 1);
        assert!(tok.encode(text, Specials::Ordinary, &mut s, |_| {}).is_err(), "a Scratch too small was accepted");
    }
}
