//! Reading tokenizer.json (the Hugging Face `tokenizers` serialization, version "1.0") into a
//! [`Tokenizer`]. What Qwen2 checkpoints use is accepted; every other component or flag is
//! refused by name, since approximating it would silently give other ids than the checkpoint
//! was trained with. Sizes are bounded before anything is allocated from them.

use std::collections::{HashMap, HashSet};

use serde_json::{Map, Value};

use super::bpe::{key, PairMap};
use super::split::QWEN2_PATTERN;
use super::{byte_char, AddedToken, Tokenizer};
use crate::config::bounds;
use crate::error::{ModelError, Result};

pub const TOKENIZER_JSON: &str = "tokenizer.json";
/// Copied beside tokenizer.json (synth, convert) as the Hub ships it; ftact does not read it.
pub const TOKENIZER_CONFIG_JSON: &str = "tokenizer_config.json";

/// Most merges (Qwen2's recovered from tiktoken ranks: ~151k+; the bound is 16× the vocabulary bound's share).
const MAX_MERGES: usize = 1 << 24;
/// Most added tokens.
const MAX_ADDED: usize = 1 << 16;
/// Longest token, in bytes (Qwen2: 128).
const MAX_TOKEN_BYTES: usize = 1024;

fn err(field: impl Into<String>, what: impl Into<String>) -> ModelError {
    ModelError::config(TOKENIZER_JSON, field, what)
}

fn obj<'a>(v: &'a Value, field: &str) -> Result<&'a Map<String, Value>> {
    v.as_object().ok_or_else(|| err(field, format!("expected an object, found {}", kind(v))))
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn only_keys(m: &Map<String, Value>, field: &str, allowed: &[&str]) -> Result<()> {
    match m.keys().find(|k| !allowed.contains(&k.as_str())) {
        Some(k) => {
            Err(err(if field.is_empty() { k.clone() } else { format!("{field}.{k}") }, format!("unknown field (this tokenizer reads {})", allowed.join(", "))))
        }
        None => Ok(()),
    }
}

fn type_of<'a>(m: &'a Map<String, Value>, field: &str) -> Result<&'a str> {
    m.get("type").and_then(Value::as_str).ok_or_else(|| err(format!("{field}.type"), "missing or not a string"))
}

/// A boolean field that must have the value `want` (absent counts as `want`).
fn flag(m: &Map<String, Value>, field: &str, name: &str, want: bool) -> Result<()> {
    match m.get(name) {
        None => Ok(()),
        Some(Value::Bool(b)) if *b == want => Ok(()),
        Some(v) => Err(err(format!("{field}.{name}"), format!("{v} is not implemented (only {want})"))),
    }
}

/// A field that must be null (or absent).
fn null(m: &Map<String, Value>, field: &str, name: &str) -> Result<()> {
    match m.get(name) {
        None | Some(Value::Null) => Ok(()),
        Some(v) => Err(err(if field.is_empty() { name.to_string() } else { format!("{field}.{name}") }, format!("{v} is not implemented (only null)"))),
    }
}

fn byte_level(v: &Value, field: &str) -> Result<()> {
    let m = obj(v, field)?;
    only_keys(m, field, &["type", "add_prefix_space", "trim_offsets", "use_regex"])?;
    if type_of(m, field)? != "ByteLevel" {
        return Err(err(format!("{field}.type"), format!("`{}` is not implemented here (expected ByteLevel)", type_of(m, field)?)));
    }
    flag(m, field, "add_prefix_space", false)?;
    flag(m, field, "use_regex", false)?;
    match m.get("trim_offsets") {
        None | Some(Value::Bool(_)) => Ok(()), // offsets only; ftact reports none
        Some(v) => Err(err(format!("{field}.trim_offsets"), format!("expected a boolean, found {}", kind(v)))),
    }
}

fn normalizer(v: Option<&Value>) -> Result<bool> {
    match v {
        None | Some(Value::Null) => Ok(false),
        Some(v) => {
            let m = obj(v, "normalizer")?;
            only_keys(m, "normalizer", &["type"])?;
            match type_of(m, "normalizer")? {
                "NFC" => Ok(true),
                t => Err(err("normalizer.type", format!("`{t}` is not implemented (only NFC, as Qwen2)"))),
            }
        }
    }
}

fn pre_tokenizer(v: Option<&Value>) -> Result<()> {
    let v = v.ok_or_else(|| err("pre_tokenizer", "missing (Qwen2's is a Sequence of Split and ByteLevel)"))?;
    let m = obj(v, "pre_tokenizer")?;
    only_keys(m, "pre_tokenizer", &["type", "pretokenizers"])?;
    let t = type_of(m, "pre_tokenizer")?;
    if t != "Sequence" {
        return Err(err("pre_tokenizer.type", format!("`{t}` is not implemented (only Qwen2's Sequence of Split and ByteLevel)")));
    }
    let seq = m.get("pretokenizers").and_then(Value::as_array).ok_or_else(|| err("pre_tokenizer.pretokenizers", "missing or not an array"))?;
    if seq.len() != 2 {
        return Err(err("pre_tokenizer.pretokenizers", format!("expected 2 entries (Split, ByteLevel), found {}", seq.len())));
    }
    let f = "pre_tokenizer.pretokenizers[0]";
    let s = obj(&seq[0], f)?;
    only_keys(s, f, &["type", "pattern", "behavior", "invert"])?;
    if type_of(s, f)? != "Split" {
        return Err(err(format!("{f}.type"), format!("`{}` is not implemented (expected Split)", type_of(s, f)?)));
    }
    let pat = s.get("pattern").and_then(Value::as_object).and_then(|p| p.get("Regex")).and_then(Value::as_str);
    match pat {
        Some(p) if p == QWEN2_PATTERN => {}
        Some(p) => return Err(err(format!("{f}.pattern.Regex"), format!("{p:?} is not implemented (only Qwen2's pattern {QWEN2_PATTERN:?})"))),
        None => return Err(err(format!("{f}.pattern"), "expected {\"Regex\": pattern}")),
    }
    match s.get("behavior").and_then(Value::as_str) {
        Some("Isolated") => {}
        b => return Err(err(format!("{f}.behavior"), format!("{b:?} is not implemented (only Isolated)"))),
    }
    flag(s, f, "invert", false)?;
    byte_level(&seq[1], "pre_tokenizer.pretokenizers[1]")
}

/// A vocabulary piece: byte-level characters back to bytes.
fn piece_bytes(piece: &str, inv: &Inverse, out: &mut Vec<u8>) -> Option<()> {
    for c in piece.chars() {
        out.push(inv.byte(c)?);
    }
    Some(())
}

/// The byte-level alphabet backwards: its 256 characters are all below U+0144.
struct Inverse([Option<u8>; 0x144]);

impl Inverse {
    fn new() -> Inverse {
        let mut t = [None; 0x144];
        for b in 0..=255u8 {
            t[byte_char(b) as usize] = Some(b);
        }
        Inverse(t)
    }
    fn byte(&self, c: char) -> Option<u8> {
        self.0.get(c as usize).copied().flatten()
    }
}

/// Piece text → id, with the pair map's multiplicative hash (a local file at open; SipHash cost
/// a fifth of the load).
type Ids<'a> = HashMap<&'a str, u32, std::hash::BuildHasherDefault<super::bpe::PairHasher>>;

pub(super) fn parse(text: &str) -> Result<Tokenizer> {
    let v = crate::json::parse_str(text).map_err(|e| err("(file)", format!("not valid JSON: {e}")))?;
    let top = obj(&v, "(file)")?;
    only_keys(top, "", &["version", "truncation", "padding", "added_tokens", "normalizer", "pre_tokenizer", "post_processor", "decoder", "model"])?;
    match top.get("version") {
        None => {}
        Some(Value::String(s)) if s == "1.0" => {}
        Some(v) => return Err(err("version", format!("{v} is not implemented (only \"1.0\")"))),
    }
    null(top, "", "truncation")?;
    null(top, "", "padding")?;
    let nfc = normalizer(top.get("normalizer"))?;
    pre_tokenizer(top.get("pre_tokenizer"))?;
    for f in ["post_processor", "decoder"] {
        match top.get(f) {
            None | Some(Value::Null) => {}
            Some(v) => byte_level(v, f)?,
        }
    }

    // model
    let mv = top.get("model").ok_or_else(|| err("model", "missing"))?;
    let m = obj(mv, "model")?;
    only_keys(
        m,
        "model",
        &["type", "dropout", "unk_token", "continuing_subword_prefix", "end_of_word_suffix", "fuse_unk", "byte_fallback", "ignore_merges", "vocab", "merges"],
    )?;
    match m.get("type").and_then(Value::as_str) {
        Some("BPE") => {}
        Some(t) => return Err(err("model.type", format!("`{t}` is not implemented (only BPE)"))),
        None => return Err(err("model.type", "missing or not a string")),
    }
    null(m, "model", "dropout")?;
    flag(m, "model", "byte_fallback", false)?;
    for f in ["continuing_subword_prefix", "end_of_word_suffix"] {
        match m.get(f) {
            None | Some(Value::Null) => {}
            Some(Value::String(s)) if s.is_empty() => {}
            Some(v) => return Err(err(format!("model.{f}"), format!("{v} is not implemented (only \"\" or null)"))),
        }
    }
    match m.get("fuse_unk") {
        None | Some(Value::Bool(_)) => {} // no unknown tokens: every byte is in the vocabulary
        Some(v) => return Err(err("model.fuse_unk", format!("expected a boolean, found {}", kind(v)))),
    }
    let ignore_merges = match m.get("ignore_merges") {
        None => false,
        Some(Value::Bool(b)) => *b,
        Some(v) => return Err(err("model.ignore_merges", format!("expected a boolean, found {}", kind(v)))),
    };
    let vocab = m.get("vocab").ok_or_else(|| err("model.vocab", "missing"))?;
    let vocab = obj(vocab, "model.vocab")?;
    if vocab.len() > bounds::VOCAB {
        return Err(err("model.vocab", format!("{} entries, more than the bound {}", vocab.len(), bounds::VOCAB)));
    }

    let inv = Inverse::new();
    let mut ids: Ids = HashMap::with_capacity_and_hasher(vocab.len(), Default::default());
    let mut by_id: Vec<(u32, &str)> = Vec::with_capacity(vocab.len());
    for (piece, idv) in vocab {
        let id = idv
            .as_u64()
            .filter(|&i| (i as usize) < bounds::VOCAB)
            .ok_or_else(|| err(format!("model.vocab[{piece:?}]"), format!("{idv} is not an id in [0, {})", bounds::VOCAB)))? as u32;
        if piece.is_empty() {
            return Err(err("model.vocab", "an empty piece (every token has at least one byte)"));
        }
        ids.insert(piece.as_str(), id);
        by_id.push((id, piece.as_str()));
    }
    by_id.sort_unstable();
    if let Some(w) = by_id.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(err("model.vocab", format!("id {} is given to both {:?} and {:?}", w[0].0, w[0].1, w[1].1)));
    }

    // added tokens
    let mut added = Vec::new();
    if let Some(av) = top.get("added_tokens") {
        let arr = av.as_array().ok_or_else(|| err("added_tokens", format!("expected an array, found {}", kind(av))))?;
        if arr.len() > MAX_ADDED {
            return Err(err("added_tokens", format!("{} entries, more than the bound {MAX_ADDED}", arr.len())));
        }
        for (i, t) in arr.iter().enumerate() {
            let f = format!("added_tokens[{i}]");
            let o = obj(t, &f)?;
            only_keys(o, &f, &["id", "content", "single_word", "lstrip", "rstrip", "normalized", "special"])?;
            let id = o
                .get("id")
                .and_then(Value::as_u64)
                .filter(|&i| (i as usize) < bounds::VOCAB)
                .ok_or_else(|| err(format!("{f}.id"), format!("missing or not an id in [0, {})", bounds::VOCAB)))? as u32;
            let content = o.get("content").and_then(Value::as_str).ok_or_else(|| err(format!("{f}.content"), "missing or not a string"))?;
            if content.is_empty() || content.len() > MAX_TOKEN_BYTES {
                return Err(err(format!("{f}.content"), format!("must have 1 to {MAX_TOKEN_BYTES} bytes")));
            }
            for name in ["single_word", "lstrip", "rstrip", "normalized"] {
                flag(o, &f, name, false)?;
            }
            let special = match o.get("special") {
                None => false,
                Some(Value::Bool(b)) => *b,
                Some(v) => return Err(err(format!("{f}.special"), format!("expected a boolean, found {}", kind(v)))),
            };
            if let Some(&vid) = ids.get(content) {
                if vid != id {
                    return Err(err(format!("{f}.id"), format!("`{content}` has id {id} here but {vid} in model.vocab")));
                }
            }
            added.push(AddedToken { id, content: content.to_string(), special });
        }
    }
    {
        let mut seen: HashMap<u32, &str> = HashMap::new();
        let mut texts: HashSet<&str> = HashSet::new();
        for t in &added {
            if let Some(prev) = seen.insert(t.id, &t.content) {
                return Err(err("added_tokens", format!("id {} is given to both `{prev}` and `{}`", t.id, t.content)));
            }
            if !texts.insert(&t.content) {
                return Err(err("added_tokens", format!("`{}` is listed twice", t.content)));
            }
            if let Ok(i) = by_id.binary_search_by_key(&t.id, |x| x.0) {
                let p = by_id[i].1;
                if p != t.content {
                    return Err(err("added_tokens", format!("id {} is `{}` here but {p:?} in model.vocab", t.id, t.content)));
                }
            }
        }
    }

    // the id table: vocabulary pieces through the byte-level map, added tokens as the ByteLevel
    // decoder gives them (the byte-level map when every character is in the alphabet, else UTF-8)
    let n_ids = by_id.iter().map(|x| x.0).chain(added.iter().map(|t| t.id)).max().map_or(0, |m| m as usize + 1);
    let mut offsets = vec![(0u32, u32::MAX); n_ids];
    let mut pieces: Vec<u8> = Vec::with_capacity(text.len() / 4);
    let mut longest = 1;
    for &(id, p) in &by_id {
        let start = pieces.len();
        if piece_bytes(p, &inv, &mut pieces).is_none() {
            let c = p.chars().find(|&c| inv.byte(c).is_none()).unwrap_or('\0');
            return Err(err(
                format!("model.vocab[{p:?}]"),
                format!("U+{:04X} is outside the byte-level alphabet (ByteLevel maps bytes to 256 characters)", c as u32),
            ));
        }
        let n = pieces.len() - start;
        if n > MAX_TOKEN_BYTES {
            return Err(err(format!("model.vocab[{p:?}]"), format!("{n} bytes, more than the bound {MAX_TOKEN_BYTES}")));
        }
        longest = longest.max(n);
        offsets[id as usize] = (start as u32, n as u32);
    }
    for t in &added {
        if offsets[t.id as usize].1 != u32::MAX {
            continue; // also in the vocabulary, at the same id (checked above)
        }
        let start = pieces.len();
        if piece_bytes(&t.content, &inv, &mut pieces).is_none() {
            pieces.truncate(start);
            pieces.extend_from_slice(t.content.as_bytes());
        }
        let n = pieces.len() - start;
        longest = longest.max(n);
        offsets[t.id as usize] = (start as u32, n as u32);
    }
    if pieces.len() > u32::MAX as usize {
        return Err(err("model.vocab", "the pieces exceed 4 GiB"));
    }
    let mut byte_id = [0u32; 256];
    for b in 0..=255u8 {
        let c = byte_char(b).to_string();
        byte_id[b as usize] = *ids
            .get(c.as_str())
            .ok_or_else(|| err("model.vocab", format!("byte 0x{b:02X} (piece {c:?}) is missing; a byte-level BPE vocabulary holds all 256 bytes")))?;
    }

    // merges
    let mv = m.get("merges").ok_or_else(|| err("model.merges", "missing (a BPE model needs its merges)"))?;
    let arr = mv.as_array().ok_or_else(|| err("model.merges", format!("expected an array, found {}", kind(mv))))?;
    if arr.len() > MAX_MERGES {
        return Err(err("model.merges", format!("{} entries, more than the bound {MAX_MERGES}", arr.len())));
    }
    let mut merges = PairMap::with_capacity_and_hasher(arr.len(), Default::default());
    let mut joined = String::new();
    for (rank, e) in arr.iter().enumerate() {
        let (a, b) = match e {
            Value::String(s) => {
                let mut it = s.split(' ');
                match (it.next(), it.next(), it.next()) {
                    (Some(a), Some(b), None) => (a, b),
                    _ => return Err(err(format!("model.merges[{rank}]"), format!("{s:?} is not two pieces separated by one space"))),
                }
            }
            Value::Array(p) => match p.as_slice() {
                [Value::String(a), Value::String(b)] => (a.as_str(), b.as_str()),
                _ => return Err(err(format!("model.merges[{rank}]"), "expected a pair of strings")),
            },
            v => return Err(err(format!("model.merges[{rank}]"), format!("expected \"a b\" or [\"a\", \"b\"], found {}", kind(v)))),
        };
        let id_of = |p: &str| ids.get(p).copied().ok_or_else(|| err(format!("model.merges[{rank}]"), format!("{p:?} is not in model.vocab")));
        let (ia, ib) = (id_of(a)?, id_of(b)?);
        joined.clear();
        joined.push_str(a);
        joined.push_str(b);
        let im = ids
            .get(joined.as_str())
            .copied()
            .ok_or_else(|| err(format!("model.merges[{rank}]"), format!("the merged piece {joined:?} is not in model.vocab")))?;
        if merges.insert(key(ia, ib), ((rank as u64) << 32) | im as u64).is_some() {
            return Err(err(format!("model.merges[{rank}]"), format!("({a:?}, {b:?}) is listed twice")));
        }
    }

    let whole = ignore_merges.then(|| {
        by_id
            .iter()
            .map(|&(id, _)| {
                let (s, n) = offsets[id as usize];
                (pieces[s as usize..(s + n) as usize].to_vec().into_boxed_slice(), id)
            })
            .collect()
    });
    added.sort_by(|x, y| y.content.len().cmp(&x.content.len()).then(x.id.cmp(&y.id)));
    let mut first_bytes = [false; 256];
    for t in &added {
        first_bytes[t.content.as_bytes()[0] as usize] = true;
    }
    Ok(Tokenizer { pieces, offsets, byte_id, merges, whole, added, first_bytes, nfc, vocab_len: by_id.len(), longest })
}
