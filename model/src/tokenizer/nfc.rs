//! Unicode Normalization Form C (UAX #15) into buffers sized at open: canonical decomposition,
//! canonical ordering of combining marks, canonical composition. The character data (Unicode
//! 18: decompositions, composition pairs without the exclusions, combining classes, Hangul) is
//! `unicode-normalization`'s `char` module; the algorithm is written here so that no step
//! allocates (the crate's `nfc()` iterator keeps small inline buffers that spill to the heap on
//! long runs of combining marks).

use unicode_normalization::char::{canonical_combining_class as ccc, compose, decompose_canonical};
use unicode_normalization::{is_nfc_quick, IsNormalized};

/// Characters of a canonical decomposition per UTF-8 byte of the input, at most (U+01D5 `Ǖ`,
/// two bytes, decomposes to three characters); checked over every code point in the tests.
pub const DECOMPOSED_CHARS_PER_BYTE: usize = 2;
/// UTF-8 bytes of NFC per input byte, at most (UAX #15: NFC expands a string at most 3×;
/// U+1D160, four bytes, is three characters of four bytes each).
pub const NFC_BYTES_PER_BYTE: usize = 3;
/// Input bytes per NFC byte, at most: composition shrinks text, by 3× for a Hangul syllable
/// written as three conjoining jamo; 4 leaves room. Used to bound the raw length of a text whose
/// NFC form must fit a token budget.
pub const SHRINK: usize = 4;

/// Is `s` already in NFC (a quick check that answers "yes" for ASCII, CJK and precomposed text)?
pub fn is_nfc(s: &str) -> bool {
    s.is_ascii() || is_nfc_quick(s.chars()) == IsNormalized::Yes
}

/// Writes NFC(`s`) into `out`. `chars` and `tmp` must have room for
/// `DECOMPOSED_CHARS_PER_BYTE * s.len()` characters and `out` for `NFC_BYTES_PER_BYTE * s.len()`
/// bytes, or they grow.
pub fn nfc_into(s: &str, chars: &mut Vec<char>, tmp: &mut Vec<char>, out: &mut String) {
    chars.clear();
    for c in s.chars() {
        decompose_canonical(c, |d| chars.push(d));
    }
    reorder(chars, tmp);
    let n = compose_in_place(chars);
    out.clear();
    out.extend(chars[..n].iter());
}

/// Canonical ordering: each run of non-starters sorted by combining class, stably.
fn reorder(chars: &mut [char], tmp: &mut Vec<char>) {
    let n = chars.len();
    let mut i = 0;
    while i < n {
        if ccc(chars[i]) == 0 {
            i += 1;
            continue;
        }
        let mut j = i + 1;
        while j < n && ccc(chars[j]) != 0 {
            j += 1;
        }
        if j - i > 1 {
            sort_run(&mut chars[i..j], tmp);
        }
        i = j;
    }
}

/// Stable sort by combining class: insertion sort for the usual short runs, a counting sort
/// (linear, through `tmp`) for long ones, so hostile text of many marks stays linear.
fn sort_run(run: &mut [char], tmp: &mut Vec<char>) {
    if run.len() <= 32 {
        for i in 1..run.len() {
            let c = run[i];
            let k = ccc(c);
            let mut j = i;
            while j > 0 && ccc(run[j - 1]) > k {
                run[j] = run[j - 1];
                j -= 1;
            }
            run[j] = c;
        }
        return;
    }
    let mut count = [0usize; 257];
    for &c in run.iter() {
        count[ccc(c) as usize + 1] += 1;
    }
    for k in 1..257 {
        count[k] += count[k - 1];
    }
    tmp.clear();
    tmp.resize(run.len(), '\0');
    for &c in run.iter() {
        let k = ccc(c) as usize;
        tmp[count[k]] = c;
        count[k] += 1;
    }
    run.copy_from_slice(tmp);
}

/// Canonical composition in place; returns the new length. A character combines with the last
/// starter unless a character between them has class 0 or a class ≥ its own (blocked).
fn compose_in_place(chars: &mut [char]) -> usize {
    let mut w = 0;
    let mut starter: Option<usize> = None;
    // class of the last character written after the starter; None: adjacent to it
    let mut last: Option<u8> = None;
    for r in 0..chars.len() {
        let c = chars[r];
        let k = ccc(c);
        if let Some(s) = starter {
            let blocked = matches!(last, Some(l) if l == 0 || l >= k);
            if !blocked {
                if let Some(comp) = compose(chars[s], c) {
                    chars[s] = comp;
                    continue;
                }
            }
        }
        if k == 0 {
            starter = Some(w);
            last = None;
        } else {
            last = Some(k);
        }
        chars[w] = c;
        w += 1;
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use unicode_normalization::UnicodeNormalization;

    fn nfc(s: &str) -> String {
        let (mut a, mut b, mut o) = (Vec::new(), Vec::new(), String::new());
        nfc_into(s, &mut a, &mut b, &mut o);
        o
    }

    #[test]
    fn matches_the_crates_iterator_on_every_code_point_and_pairs() {
        // every scalar alone, and after a starter that composes with many marks
        for u in 0..=0x10FFFFu32 {
            let Some(c) = char::from_u32(u) else { continue };
            for s in [c.to_string(), format!("a{c}"), format!("{c}\u{0301}"), format!("\u{1100}{c}")] {
                assert_eq!(nfc(&s), s.nfc().collect::<String>(), "U+{u:04X} in {s:?}");
            }
        }
    }

    #[test]
    fn reorders_and_composes_long_runs() {
        let marks = ['\u{0323}', '\u{0302}', '\u{0301}', '\u{0327}', '\u{0308}', '\u{05B0}', '\u{0345}'];
        let mut s = String::from("a");
        for i in 0..200 {
            s.push(marks[(i * 7 + i / 3) % marks.len()]);
            if i % 50 == 49 {
                s.push('e');
            }
        }
        assert_eq!(nfc(&s), s.nfc().collect::<String>());
        assert_eq!(nfc("e\u{0301}"), "\u{e9}");
        assert_eq!(nfc("\u{1100}\u{1161}\u{11a8}"), "\u{ac01}");
        assert_eq!(nfc("a\u{0302}\u{0323}"), "\u{1ead}");
    }

    #[test]
    fn the_buffer_factors_hold_for_every_code_point() {
        for u in 0..=0x10FFFFu32 {
            let Some(c) = char::from_u32(u) else { continue };
            let mut n = 0;
            decompose_canonical(c, |_| n += 1);
            assert!(n <= DECOMPOSED_CHARS_PER_BYTE * c.len_utf8(), "U+{u:04X}");
            let s = c.to_string();
            assert!(nfc(&s).len() <= NFC_BYTES_PER_BYTE * s.len(), "U+{u:04X}");
            // a composite from its full decomposition: the shrink bound
            let d: String = s.nfd().collect();
            assert!(d.len() <= SHRINK * nfc(&d).len(), "U+{u:04X}");
        }
    }
}
