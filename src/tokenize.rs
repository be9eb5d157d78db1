//! `ftact tokenize DIR TEXT` and `ftact tokenize --jsonl DIR`: text to token ids with the
//! tokenizer.json in DIR (no weights read), the same `ftact_model::tokenizer` the engine uses.
//! By default the text of added tokens (`<|im_start|>`, `<tool_call>`, ...) is ordinary text,
//! as tiktoken's `encode_ordinary`; `--special` parses it as those tokens.
//!
//! Human output is one `ID<TAB>PIECE` line per token and a count line ([`show_piece`] gives the
//! display of a piece). `--jsonl` is for batch checks: one JSON string per stdin line (strict
//! JSON, `ftact_model::json`), one JSON array of ids per stdout line, in order, written before
//! the command waits for more input (so it can serve a program line by line); a bad line fails
//! the command with its line number after the lines before it were written.

use std::fmt::Write as _;
use std::io::{BufRead, Read};
use std::path::Path;

use ftact_model::tokenizer::{Scratch, Specials, Tokenizer, TOKENIZER_JSON};

use crate::stdout::{self, Fail};

/// Longest `--jsonl` input line, in bytes (the JSON text, escapes included); a longer line is an
/// error, never buffered whole.
pub const MAX_LINE: usize = 1 << 20;

/// Output collected up to this many bytes before it is written.
const FLUSH_BYTES: usize = 64 << 10;

/// The tokenizer of `dir`, or a refusal saying what is missing.
pub fn open(dir: &Path) -> Result<Tokenizer, Fail> {
    match std::fs::metadata(dir) {
        Err(e) => return Err(Fail::Run(format!("{}: {e}", dir.display()))),
        Ok(m) if !m.is_dir() => {
            return Err(Fail::Run(format!(
                "{}: is {}, not a directory (give the directory that holds {TOKENIZER_JSON})",
                dir.display(),
                if m.is_file() { "a regular file" } else { ftact_model::files::kind_name(m.file_type()) }
            )))
        }
        Ok(_) => {}
    }
    Tokenizer::open_dir(dir)?
        .ok_or_else(|| Fail::Run(format!("{} has no {TOKENIZER_JSON}; tokenize reads the checkpoint's {TOKENIZER_JSON} as the Hub ships it", dir.display())))
}

/// A token's bytes for a human: in double quotes, each valid UTF-8 run as Rust's `{:?}` shows a
/// string (`\n`, `\t`, `\"`, `\\`, `\u{..}` for unprintable characters and combining marks) and
/// each byte outside a valid UTF-8 sequence as `\xNN` (a byte-level piece can hold part of a
/// character). Lossless: the bytes can be read back from the display.
pub fn show_piece(bytes: &[u8]) -> String {
    let mut s = String::from("\"");
    for chunk in bytes.utf8_chunks() {
        let q = format!("{:?}", chunk.valid());
        s += &q[1..q.len() - 1];
        for b in chunk.invalid() {
            let _ = write!(s, "\\x{b:02x}");
        }
    }
    s.push('"');
    s
}

/// `ftact tokenize DIR TEXT`: one `ID<TAB>PIECE` line per token, then `N tokens: ID,ID,...`.
pub fn text(dir: &Path, text: &str, specials: Specials) -> Result<(), Fail> {
    let tok = open(dir)?;
    let ids = tok.encode_to_vec(text, specials)?;
    let mut out = String::new();
    for &id in &ids {
        let _ = writeln!(out, "{id}\t{}", show_piece(tok.piece(id).unwrap_or_default()));
        if out.len() >= FLUSH_BYTES {
            stdout::print(&std::mem::take(&mut out))?;
        }
    }
    let list: Vec<String> = ids.iter().map(u32::to_string).collect();
    let _ = writeln!(out, "{} token{}{}{}", ids.len(), if ids.len() == 1 { "" } else { "s" }, if ids.is_empty() { "" } else { ": " }, list.join(","));
    stdout::print(&out)
}

/// `ftact tokenize --jsonl DIR`: stdin's JSON strings, one per line, to JSON arrays of ids.
pub fn jsonl(dir: &Path, specials: Specials) -> Result<(), Fail> {
    let tok = open(dir)?;
    // our own buffer, so that what is buffered can be seen without blocking
    let mut input = std::io::BufReader::with_capacity(FLUSH_BYTES, std::io::stdin());
    let mut line = Vec::new();
    let mut out = String::new();
    let mut s = Scratch::new(0);
    for n in 1usize.. {
        line.clear();
        if !input.buffer().contains(&b'\n') {
            // the next read may wait for the writer: what is done goes out first, so a program
            // that writes a line and reads its answer is answered
            stdout::print(&std::mem::take(&mut out))?;
        }
        let got = match (&mut input).take(MAX_LINE as u64 + 1).read_until(b'\n', &mut line) {
            Ok(g) => g,
            Err(e) => {
                stdout::print(&out)?;
                return Err(Fail::Run(format!("reading stdin line {n}: {e}")));
            }
        };
        if got == 0 {
            break;
        }
        let r = line_ids(&tok, &line, n, specials, &mut s, &mut out);
        if r.is_err() || out.len() >= FLUSH_BYTES {
            // the lines before a bad one are written, then the refusal
            stdout::print(&std::mem::take(&mut out))?;
        }
        r?;
    }
    stdout::print(&out)
}

/// One `--jsonl` line (with its newline, if any) to `[id,...]\n` appended to `out`.
fn line_ids(tok: &Tokenizer, line: &[u8], n: usize, specials: Specials, s: &mut Scratch, out: &mut String) -> Result<(), Fail> {
    let bad = |what: String| Fail::Run(format!("stdin line {n}: {what}"));
    let body = line.strip_suffix(b"\n").unwrap_or(line);
    if body.len() > MAX_LINE {
        return Err(bad(format!("longer than {MAX_LINE} bytes, the bound for one line")));
    }
    if body.iter().all(u8::is_ascii_whitespace) {
        return Err(bad("empty; expected a JSON string".into()));
    }
    // serde_json counts lines and columns within this line; only the column means anything here
    let v =
        ftact_model::json::parse_slice(body).map_err(|e| bad(format!("not a JSON string: {}", e.to_string().replace(" at line 1 column ", " at column "))))?;
    let text = v.as_str().ok_or_else(|| bad(format!("expected a JSON string, found `{}`", crate::shown(&v.to_string()))))?;
    if text.len() > s.max_bytes() {
        *s = Scratch::new(text.len().next_power_of_two());
    }
    out.push('[');
    let mut first = true;
    tok.encode(text, specials, s, |id| {
        if !first {
            out.push(',');
        }
        first = false;
        let _ = write!(out, "{id}");
    })
    .map_err(|e| bad(e.to_string()))?;
    out.push_str("]\n");
    Ok(())
}
