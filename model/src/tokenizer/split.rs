//! Qwen2's pre-tokenizer: the `Split` of tokenizer.json with Qwen2's pattern and `Isolated`
//! behaviour, written out as a hand-made matcher of that one regex (leftmost-first alternation,
//! greedy quantifiers, as tiktoken's fancy-regex and Hugging Face's Oniguruma run it):
//!
//! ```text
//! (?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+
//! ```
//!
//! Every character is matched by some alternative, so the pieces tile the text. `\p{L}` and
//! `\p{N}` are the Letter and Number general-category groups (`unicode-properties`, Unicode 18);
//! `\s` is White_Space (`char::is_whitespace`), which is also what Oniguruma's Unicode `\s` is.

use unicode_properties::{GeneralCategoryGroup, UnicodeGeneralCategory};

/// The pattern this matcher implements, as tokenizer.json spells it.
pub const QWEN2_PATTERN: &str = r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";

#[inline]
fn is_letter(c: char) -> bool {
    if c.is_ascii() {
        c.is_ascii_alphabetic()
    } else {
        c.general_category_group() == GeneralCategoryGroup::Letter
    }
}

#[inline]
fn is_number(c: char) -> bool {
    if c.is_ascii() {
        c.is_ascii_digit()
    } else {
        c.general_category_group() == GeneralCategoryGroup::Number
    }
}

#[inline]
fn is_newline(c: char) -> bool {
    c == '\r' || c == '\n'
}

/// `[^\s\p{L}\p{N}]`
#[inline]
fn is_other(c: char) -> bool {
    !c.is_whitespace() && !is_letter(c) && !is_number(c)
}

/// Bytes of the longest prefix of `s` whose characters satisfy `f`.
#[inline]
fn run(s: &str, f: impl Fn(char) -> bool) -> usize {
    s.char_indices().find(|&(_, c)| !f(c)).map_or(s.len(), |(i, _)| i)
}

/// `(?i:s|t|re|ve|m|ll|d)` after the apostrophe: bytes matched, if any. Under Unicode simple case
/// folding `s` also matches U+017F (ſ); no other character folds to these letters.
fn contraction(s: &str) -> Option<usize> {
    let mut it = s.chars();
    let a = it.next()?;
    match a {
        's' | 'S' | 'ſ' | 't' | 'T' | 'm' | 'M' | 'd' | 'D' => return Some(a.len_utf8()),
        _ => {}
    }
    let b = it.next()?;
    let (a, b) = (a.to_ascii_lowercase(), b.to_ascii_lowercase());
    matches!((a, b), ('r', 'e') | ('v', 'e') | ('l', 'l')).then_some(2)
}

/// The end (a byte offset) of the piece that starts at `start` (< `s.len()`).
pub fn piece_end(s: &str, start: usize) -> usize {
    let rest = &s[start..];
    let Some(c0) = rest.chars().next() else { return s.len() };
    let l0 = c0.len_utf8();
    let c1 = rest[l0..].chars().next();
    // (?i:'s|'t|'re|'ve|'m|'ll|'d)
    if c0 == '\'' {
        if let Some(n) = contraction(&rest[1..]) {
            return start + 1 + n;
        }
    }
    // [^\r\n\p{L}\p{N}]?\p{L}+
    if is_letter(c0) {
        return start + l0 + run(&rest[l0..], is_letter);
    }
    if !is_newline(c0) && !is_number(c0) {
        if let Some(c1) = c1.filter(|&c| is_letter(c)) {
            let o = l0 + c1.len_utf8();
            return start + o + run(&rest[o..], is_letter);
        }
    }
    // \p{N}
    if is_number(c0) {
        return start + l0;
    }
    // ' ?[^\s\p{L}\p{N}]+[\r\n]*'
    let lead = if c0 == ' ' && c1.is_some_and(is_other) {
        Some(1)
    } else if is_other(c0) {
        Some(0)
    } else {
        None
    };
    if let Some(o) = lead {
        let e = o + run(&rest[o..], is_other);
        return start + e + run(&rest[e..], is_newline);
    }
    // c0 is white space: the run it starts
    let ws = run(rest, char::is_whitespace);
    // \s*[\r\n]+ : up to the run's last line break
    if let Some(i) = rest[..ws].rfind(['\r', '\n']) {
        return start + i + 1;
    }
    // \s+(?!\S) : the whole run at the end of the text, else all but its last character
    if ws == rest.len() {
        return start + ws;
    }
    let last = rest[..ws].chars().next_back().map_or(0, char::len_utf8);
    if ws > last {
        return start + ws - last;
    }
    // \s+
    start + ws
}

/// The pieces of `s`, in order.
pub fn pieces(s: &str) -> impl Iterator<Item = &str> {
    let mut pos = 0;
    std::iter::from_fn(move || {
        if pos >= s.len() {
            return None;
        }
        let e = piece_end(s, pos);
        let p = &s[pos..e];
        pos = e;
        Some(p)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn split(s: &str) -> Vec<&str> {
        pieces(s).collect()
    }

    #[test]
    fn the_alternatives() {
        assert_eq!(split("I'm here"), ["I", "'m", " here"]);
        assert_eq!(split("it'S 'sa 'LL 'ſ"), ["it", "'S", " '", "sa", " '", "LL", " '", "ſ"]);
        assert_eq!(split("don'tx"), ["don", "'t", "x"]);
        assert_eq!(split("!hello\thi"), ["!hello", "\thi"]);
        assert_eq!(split("12 345"), ["1", "2", " ", "3", "4", "5"]);
        assert_eq!(split("a !!\n\nb"), ["a", " !!\n\n", "b"]);
        assert_eq!(split("  \n  x"), ["  \n", " ", " x"]);
        assert_eq!(split("x   "), ["x", "   "]);
        assert_eq!(split("x \r\n\ty"), ["x", " \r\n", "\ty"]);
        assert_eq!(split("a  b"), ["a", " ", " b"]);
        assert_eq!(split("\n"), ["\n"]);
        assert_eq!(split("a\u{3000}b"), ["a", "\u{3000}b"]);
        assert_eq!(split("拿起红色的方块"), ["拿起红色的方块"]);
        assert_eq!(split("1.5m"), ["1", ".", "5", "m"]);
    }

    #[test]
    fn pieces_tile_any_text() {
        let s = "x\u{0301} \u{1F600}\u{200D}\u{1F467} ٣٤ \r\n\r\n '\t' ...";
        assert_eq!(split(s).concat(), s);
        assert!(split(s).iter().all(|p| !p.is_empty()));
    }
}
