//! Text → token ids for the Qwen2 family, from the checkpoint's `tokenizer.json` as the Hub
//! ships it (Hugging Face `tokenizers` format): the NFC normalizer, Qwen2's split pre-tokenizer
//! ([`split`]), the byte-level alphabet (GPT-2's `bytes_to_unicode`) and a BPE model whose merges
//! are given as `"a b"` strings or `["a", "b"]` pairs ([`bpe`]), with the added tokens
//! (`<|im_start|>`, `<|image_pad|>`, ...) matched in the raw text only where asked for.
//! Anything else a tokenizer.json may hold (another model type, normalizer, pre-tokenizer,
//! decoder, post-processor, truncation, padding, added-token flags) is refused at load by name.
//!
//! The references are Hugging Face `tokenizers` loading the same file and `tiktoken` with the
//! `qwen.tiktoken` ranks and Qwen2's pattern (tools/reference/gen_tokenizer_corpus.py;
//! tests/tokenizer.rs checks every id of the corpus). Lifetimes follow the rest of the crate:
//! [`Tokenizer`] is parsed once at open; [`Scratch`] holds every buffer an encode needs, sized for
//! a longest text at open, so encoding allocates nothing.

pub mod bpe;
mod load;
pub mod nfc;
pub mod split;

use std::path::Path;

use crate::error::{ModelError, Result};

pub use load::{TOKENIZER_CONFIG_JSON, TOKENIZER_JSON};

/// How the text of added tokens (such as `<|im_start|>`) inside a text is treated.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Specials {
    /// as ordinary text, like tiktoken's `encode_ordinary` (the default of `ftact tokenize`)
    Ordinary,
    /// as the added tokens they name (templates; `ftact tokenize --special`)
    Parse,
    /// an error (instructions)
    Refuse,
}

/// One entry of `added_tokens`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AddedToken {
    pub id: u32,
    pub content: String,
    pub special: bool,
}

/// A loaded tokenizer.
pub struct Tokenizer {
    pieces: Vec<u8>,          // u8 [total bytes] every id's bytes (vocab pieces after the byte-level map, added tokens), concatenated
    offsets: Vec<(u32, u32)>, // [n_ids] (start, len) into `pieces`; len u32::MAX: no token has this id
    byte_id: [u32; 256],      // the id of each single byte
    merges: bpe::PairMap,     // (left, right) → (rank, merged)
    whole: Option<std::collections::HashMap<Box<[u8]>, u32>>, // piece bytes → id, with `ignore_merges`
    added: Vec<AddedToken>,   // longest content first (leftmost-longest matching)
    first_bytes: [bool; 256], // first bytes of added contents
    nfc: bool,                // the NFC normalizer is on
    vocab_len: usize,         // entries of model.vocab
    longest: usize,           // bytes of the longest token
}

/// The buffers of one encode, for texts of up to `max_bytes` bytes.
pub struct Scratch {
    max_bytes: usize,
    chars: Vec<char>,     // char [2 * max_bytes] canonical decomposition of one segment
    tmp: Vec<char>,       // char [2 * max_bytes] sort buffer for long runs of combining marks
    text: String,         // u8 [3 * max_bytes] NFC of one segment
    bpe: bpe::BpeScratch, // [3 * max_bytes] symbols and heap of one piece
}

impl Scratch {
    /// Buffers for texts of up to `max_bytes` bytes.
    pub fn new(max_bytes: usize) -> Scratch {
        let c = max_bytes.saturating_mul(nfc::DECOMPOSED_CHARS_PER_BYTE);
        let t = max_bytes.saturating_mul(nfc::NFC_BYTES_PER_BYTE);
        Scratch { max_bytes, chars: Vec::with_capacity(c), tmp: Vec::with_capacity(c), text: String::with_capacity(t), bpe: bpe::BpeScratch::with_capacity(t) }
    }

    /// The bytes [`Scratch::new`] allocates for `max_bytes`, or None on overflow.
    pub fn bytes_for(max_bytes: usize) -> Option<usize> {
        let c = max_bytes.checked_mul(nfc::DECOMPOSED_CHARS_PER_BYTE)?.checked_mul(2 * 4)?;
        let t = max_bytes.checked_mul(nfc::NFC_BYTES_PER_BYTE)?;
        c.checked_add(t)?.checked_add(bpe::BpeScratch::bytes_for(t))
    }

    pub fn max_bytes(&self) -> usize {
        self.max_bytes
    }
}

/// GPT-2's byte-level alphabet: printable Latin-1 bytes stand for themselves, the other 68 bytes
/// for U+0100.. in byte order.
pub fn byte_char(b: u8) -> char {
    let printable = |b: u8| (b'!'..=b'~').contains(&b) || (0xA1..=0xAC).contains(&b) || b >= 0xAE;
    if printable(b) {
        return b as char;
    }
    let k = (0..b).filter(|&x| !printable(x)).count() as u32;
    char::from_u32(256 + k).unwrap_or('\0')
}

impl Tokenizer {
    /// Reads `path` (a tokenizer.json).
    pub fn open(path: &Path) -> Result<Tokenizer> {
        let text = crate::files::read_regular_string(path, crate::files::MAX_JSON_BYTES)?;
        Tokenizer::from_json(&text)
    }

    /// `DIR/tokenizer.json` if the model directory has one.
    pub fn open_dir(dir: &Path) -> Result<Option<Tokenizer>> {
        let path = dir.join(TOKENIZER_JSON);
        match std::fs::symlink_metadata(&path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            _ => Tokenizer::open(&path).map(Some),
        }
    }

    /// Parses the text of a tokenizer.json.
    pub fn from_json(text: &str) -> Result<Tokenizer> {
        load::parse(text)
    }

    /// Number of ids (highest id + 1).
    pub fn n_ids(&self) -> usize {
        self.offsets.len()
    }

    /// Entries of `model.vocab`.
    pub fn vocab_len(&self) -> usize {
        self.vocab_len
    }

    /// Bytes of the longest token (what bounds the bytes a given number of tokens can cover).
    pub fn longest_token(&self) -> usize {
        self.longest
    }

    /// The added tokens (longest content first).
    pub fn added(&self) -> &[AddedToken] {
        &self.added
    }

    /// The id of the added token whose content is `content`.
    pub fn added_id(&self, content: &str) -> Option<u32> {
        self.added.iter().find(|t| t.content == content).map(|t| t.id)
    }

    /// The bytes `id` decodes to, if the id exists.
    pub fn piece(&self, id: u32) -> Option<&[u8]> {
        let &(s, n) = self.offsets.get(id as usize)?;
        (n != u32::MAX).then(|| &self.pieces[s as usize..s as usize + n as usize])
    }

    /// The most bytes a text of at most `max_tokens` tokens can have: each token covers at most
    /// [`Tokenizer::longest_token`] bytes of the normalized text, and normalization shrinks
    /// text at most [`nfc::SHRINK`] times. A longer text is refused as too many tokens.
    pub fn text_capacity(&self, max_tokens: usize) -> Option<usize> {
        max_tokens.checked_mul(self.longest)?.checked_mul(if self.nfc { nfc::SHRINK } else { 1 })
    }

    /// The first added token in `text` at or after byte `from`: (byte offset, token).
    pub fn find_added(&self, text: &str, from: usize) -> Option<(usize, &AddedToken)> {
        let b = text.as_bytes();
        (from..b.len())
            .filter(|&i| self.first_bytes[b[i] as usize])
            .find_map(|i| self.added.iter().find(|t| b[i..].starts_with(t.content.as_bytes())).map(|t| (i, t)))
    }

    /// Encodes `text`, calling `emit` with each id in order; returns the number of ids.
    /// Fails only when the text is longer than the scratch holds or, with [`Specials::Refuse`],
    /// contains the text of an added token.
    pub fn encode(&self, text: &str, specials: Specials, s: &mut Scratch, mut emit: impl FnMut(u32)) -> Result<usize> {
        if text.len() > s.max_bytes {
            return Err(ModelError::input(format!("the text is {} bytes, more than the {} bytes this tokenizer's buffers hold", text.len(), s.max_bytes)));
        }
        let mut n = 0usize;
        let mut count = |id: u32| {
            n += 1;
            emit(id)
        };
        match specials {
            Specials::Ordinary => self.encode_segment(text, s, &mut count),
            Specials::Refuse => {
                if let Some((at, t)) = self.find_added(text, 0) {
                    return Err(ModelError::input(format!(
                        "the text holds `{}` at byte {at}, the text of {} token {}; such tokens are not accepted here",
                        t.content,
                        if t.special { "the special" } else { "the added" },
                        t.id
                    )));
                }
                self.encode_segment(text, s, &mut count)
            }
            Specials::Parse => {
                let mut pos = 0;
                while let Some((at, t)) = self.find_added(text, pos) {
                    self.encode_segment(&text[pos..at], s, &mut count);
                    count(t.id);
                    pos = at + t.content.len();
                }
                self.encode_segment(&text[pos..], s, &mut count);
            }
        }
        Ok(n)
    }

    /// NFC, split, merge one segment without added tokens.
    fn encode_segment(&self, seg: &str, s: &mut Scratch, emit: &mut impl FnMut(u32)) {
        if seg.is_empty() {
            return;
        }
        let Scratch { chars, tmp, text, bpe, .. } = s;
        let seg = if self.nfc && !nfc::is_nfc(seg) {
            nfc::nfc_into(seg, chars, tmp, text);
            text.as_str()
        } else {
            seg
        };
        for piece in split::pieces(seg) {
            let b = piece.as_bytes();
            if let Some(id) = self.whole.as_ref().and_then(|w| w.get(b)) {
                emit(*id);
                continue;
            }
            bpe::merge(b, &self.byte_id, &self.merges, bpe, emit);
        }
    }

    /// An instruction (`Engine::set_instruction`, `ftact_set_instruction`, trace's `instruction`):
    /// non-empty, at most [`Tokenizer::text_capacity`]`(max_tokens)` bytes (checked before the
    /// text is read), no added token's text ([`Specials::Refuse`]) and at most `max_tokens` ids,
    /// whose count the error gives exactly. `out` is cleared and receives the ids; give it room
    /// for `max_tokens` and `s` room for the capacity, and nothing is allocated.
    pub fn encode_instruction(&self, text: &str, max_tokens: usize, s: &mut Scratch, out: &mut Vec<i64>) -> Result<()> {
        if text.is_empty() {
            return Err(ModelError::input("the instruction is empty"));
        }
        let cap = self.text_capacity(max_tokens).unwrap_or(usize::MAX);
        if text.len() > cap {
            return Err(ModelError::input(format!(
                "the instruction is {} bytes, more than the {cap} bytes prompt.max_instruction_tokens = {max_tokens} tokens can cover (at most {} bytes per token, NFC shrinking text at most {}×), so it cannot fit",
                text.len(),
                self.longest,
                if self.nfc { nfc::SHRINK } else { 1 }
            )));
        }
        out.clear();
        let n = self.encode(text, Specials::Refuse, s, |id| {
            if out.len() < max_tokens {
                out.push(id as i64)
            }
        })?;
        if n > max_tokens {
            return Err(ModelError::input(format!("the instruction is {n} tokens, more than prompt.max_instruction_tokens = {max_tokens}")));
        }
        Ok(())
    }

    /// Encodes `text` into a new vector (allocates; for tools and tests).
    pub fn encode_to_vec(&self, text: &str, specials: Specials) -> Result<Vec<u32>> {
        let mut s = Scratch::new(text.len());
        let mut out = Vec::new();
        self.encode(text, specials, &mut s, |id| out.push(id))?;
        Ok(out)
    }

    /// Appends the bytes of `ids` to `out` (added tokens as their text, as the ByteLevel decoder).
    pub fn decode_bytes(&self, ids: &[u32], out: &mut Vec<u8>) -> Result<()> {
        for (i, &id) in ids.iter().enumerate() {
            let p = self.piece(id).ok_or_else(|| ModelError::input(format!("ids[{i}] = {id} is not a token of this tokenizer ({} ids)", self.n_ids())))?;
            out.extend_from_slice(p);
        }
        Ok(())
    }

    /// The text of `ids`; bytes that are not UTF-8 become U+FFFD (as Hugging Face's decoder).
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        let mut b = Vec::new();
        self.decode_bytes(ids, &mut b)?;
        Ok(String::from_utf8_lossy(&b).into_owned())
    }

    /// A prompt template written as text (`prompt.template_text`): `{image}` is an image block
    /// (-1), `{instruction}` the instruction (-2), every other character literal; the text
    /// between them is tokenized with added tokens parsed.
    pub fn encode_template(&self, template: &str) -> Result<Vec<i64>> {
        let mut out = Vec::new();
        let mut s = Scratch::new(template.len());
        let mut rest = template;
        loop {
            let next = [("{image}", -1i64), ("{instruction}", -2)].into_iter().filter_map(|(p, v)| rest.find(p).map(|i| (i, p, v))).min_by_key(|x| x.0);
            let seg = next.map_or(rest, |(i, _, _)| &rest[..i]);
            self.encode(seg, Specials::Parse, &mut s, |id| out.push(id as i64))?;
            match next {
                Some((i, p, v)) => {
                    out.push(v);
                    rest = &rest[i + p.len()..];
                }
                None => break,
            }
        }
        Ok(out)
    }

    /// Checks the ids against a model: every id below its embedding rows (`vocab_size`), and the
    /// vision tokens the template builds with at the ids config.json gives them.
    pub fn check_model(&self, cfg: &crate::config::Config) -> Result<()> {
        let vocab = cfg.text.vocab;
        if self.n_ids() > vocab {
            let id = self.n_ids() - 1;
            let what = self.piece(id as u32).map(|p| String::from_utf8_lossy(p).into_owned()).unwrap_or_default();
            return Err(ModelError::config(
                TOKENIZER_JSON,
                "(ids)",
                format!("token {id} (`{what}`) is past the model's embedding rows: config.json's vocab_size is {vocab}, so ids must be below it"),
            ));
        }
        let t = &cfg.tokens;
        for (content, field, id) in [
            ("<|image_pad|>", "image_token_id", t.image),
            ("<|video_pad|>", "video_token_id", t.video),
            ("<|vision_start|>", "vision_start_token_id", t.vision_start),
            ("<|vision_end|>", "vision_end_token_id", t.vision_end),
        ] {
            if let Some(tid) = self.added_id(content) {
                if tid as i64 != id {
                    return Err(ModelError::config(
                        TOKENIZER_JSON,
                        "added_tokens",
                        format!("`{content}` has id {tid}, but config.json's {field} is {id}; the tokenizer does not belong to this model"),
                    ));
                }
            }
        }
        Ok(())
    }
}
