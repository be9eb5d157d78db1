//! `ftact tokenize` and the tokenizer files `ftact synth` writes: the full Qwen2 vocabulary
//! (presets/qwen2-tokenizer, inflated here into a scratch directory) and the `tiny` preset's;
//! added tokens' text as ordinary text by default and parsed with `--special`; the piece
//! display; `--jsonl` against the library's ids, with its refusals naming the line; a directory
//! without tokenizer.json; and the usage rules (TEXT after `--`, exit status 2).

mod common;

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use common::*;
use ftact_model::tokenizer::{Specials, Tokenizer};

struct Out {
    code: i32,
    stdout: String,
    stderr: String,
}

/// `ftact args...` with `stdin` as its input.
fn ftact_in(args: &[&str], stdin: &[u8]) -> Out {
    let mut child = Command::new(ftact_bin()).args(args).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut w = child.stdin.take().unwrap();
    let input = stdin.to_vec();
    // written on a thread, so a child that stops reading cannot block the test
    let t = std::thread::spawn(move || {
        let _ = w.write_all(&input);
    });
    let o = child.wait_with_output().unwrap();
    t.join().unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!stderr.contains("panicked"), "`ftact {}` panicked: {stderr}", args.join(" "));
    Out { code: o.status.code().unwrap_or(-1), stdout: String::from_utf8_lossy(&o.stdout).into_owned(), stderr }
}

fn ftact(args: &[&str]) -> Out {
    ftact_in(args, b"")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn qwen2_json() -> &'static str {
    static J: OnceLock<String> = OnceLock::new();
    J.get_or_init(|| {
        let f = std::fs::File::open("presets/qwen2-tokenizer/tokenizer.json.gz").unwrap();
        let mut j = String::new();
        flate2::read::GzDecoder::new(f).read_to_string(&mut j).unwrap();
        j
    })
}

/// A directory holding the full Qwen2 tokenizer.json (and nothing else), and that tokenizer.
fn qwen2() -> &'static (PathBuf, Tokenizer) {
    static Q: OnceLock<(PathBuf, Tokenizer)> = OnceLock::new();
    Q.get_or_init(|| {
        let d = scratch("tokenize-qwen2");
        std::fs::write(d.join("tokenizer.json"), qwen2_json()).unwrap();
        (d, Tokenizer::from_json(qwen2_json()).unwrap())
    })
}

#[test]
fn synth_writes_each_presets_tokenizer() {
    let d = scratch("tokenize-synth");
    let tiny = d.join("tiny");
    let o = ftact(&["synth", "--preset", "tiny", "--out", s(&tiny)]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    for f in ["tokenizer.json", "tokenizer_config.json"] {
        assert_eq!(std::fs::read(tiny.join(f)).unwrap(), std::fs::read(Path::new("presets/tiny").join(f)).unwrap(), "tiny {f}");
    }
    // `small` (and `3b`, the same embedded file) get the full vocabulary, inflated; q8_0 is the
    // quickest small model to write (~0.6 GB, seconds), and its weights are removed after
    let small = d.join("small");
    let o = ftact(&["synth", "--preset", "small", "--dtype", "q8_0", "--out", s(&small)]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    assert!(std::fs::read(small.join("tokenizer.json")).unwrap() == qwen2_json().as_bytes(), "small tokenizer.json is not presets/qwen2-tokenizer's");
    assert_eq!(std::fs::read(small.join("tokenizer_config.json")).unwrap(), std::fs::read("presets/qwen2-tokenizer/tokenizer_config.json").unwrap());
    // the directory opens with it (ids fit vocab_size, vision ids agree) and tokenizes
    ftact_model::ModelDir::read_config(&small).unwrap();
    let o = ftact(&["tokenize", s(&small), "pick up the red block"]);
    assert_eq!((o.code, o.stdout.lines().last()), (0, Some("5 tokens: 29245,705,279,2518,2504")), "{}", o.stderr);
    assert!(std::fs::read_dir(&small).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().contains(".partial")));
    // inspect names the tokenizer, or its absence
    let o = ftact(&["inspect", s(&small)]);
    assert!(
        o.stdout.contains("tokenizer.json: 151643 vocabulary pieces, 22 added tokens, ids 0..151665 (vocab_size 151936), longest token 128 bytes"),
        "{}",
        o.stdout
    );
    std::fs::remove_file(tiny.join("tokenizer.json")).unwrap();
    let o = ftact(&["inspect", s(&tiny)]);
    assert!(o.stdout.contains("no tokenizer.json: instructions are given as token ids"), "{}", o.stdout);
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn added_tokens_are_ordinary_text_unless_special() {
    let (dir, tok) = qwen2();
    let dir = s(dir);
    for text in ["<|im_start|>user\nhi<|im_end|>", "call <tool_call>{}</tool_call>", "<|image_pad|>"] {
        let o = ftact(&["tokenize", dir, text]);
        assert_eq!(o.code, 0, "{}", o.stderr);
        let ordinary = tok.encode_to_vec(text, Specials::Ordinary).unwrap();
        let shown: Vec<u32> = o.stdout.lines().filter_map(|l| l.split('\t').next()?.parse().ok()).collect();
        assert_eq!(shown, ordinary, "{text:?}");
        // no added token's id appears: their text is split as any other text
        assert!(shown.iter().all(|&id| id < 151643), "{text:?}: {shown:?}");
        let o = ftact(&["tokenize", "--special", dir, text]);
        let parsed = tok.encode_to_vec(text, Specials::Parse).unwrap();
        let shown: Vec<u32> = o.stdout.lines().filter_map(|l| l.split('\t').next()?.parse().ok()).collect();
        assert_eq!(shown, parsed, "{text:?} --special");
        assert_ne!(parsed, ordinary);
    }
    // special (`<|im_start|>`) and not-special (`<tool_call>`) added tokens alike
    let o = ftact(&["tokenize", "--special", dir, "<|im_start|>user"]);
    assert_eq!(o.stdout, "151644\t\"<|im_start|>\"\n872\t\"user\"\n2 tokens: 151644,872\n");
    let o = ftact(&["tokenize", dir, "--special", "<tool_call>"]);
    assert_eq!(o.stdout, "151657\t\"<tool_call>\"\n1 token: 151657\n");
    let o = ftact(&["tokenize", dir, "<tool_call>"]);
    assert!(!o.stdout.contains("151657") && o.stdout.starts_with("27\t\"<\"\n"), "{}", o.stdout);
}

#[test]
fn pieces_are_shown_quoted_with_escapes() {
    let (dir, _) = qwen2();
    let o = ftact(&["tokenize", s(dir), "a\tb\n\"q\" \\ 🤖 e\u{301}"]);
    assert_eq!(o.code, 0, "{}", o.stderr);
    let lines: Vec<&str> = o.stdout.lines().collect();
    // control characters, quotes and backslashes escaped; the robot's 4 bytes split over
    // byte-level tokens, each byte that is not UTF-8 on its own as \xNN; NFC applied (é)
    for want in ["2233\t\"\\tb\"", "198\t\"\\n\"", "\"\\\"\"", "\" \\\\\"", "11162\t\" \\xf0\\x9f\"", "97\t\"\\xa4\"", "244\t\"\\x96\"", "\" é\""] {
        assert!(lines.iter().any(|l| l.ends_with(want) || *l == want), "no line ends with {want}:\n{}", o.stdout);
    }
    // every line but the count is ID<TAB>"..."
    let (count, tokens) = lines.split_last().unwrap();
    for l in tokens {
        let (id, piece) = l.split_once('\t').unwrap();
        assert!(id.parse::<u32>().is_ok() && piece.starts_with('"') && piece.ends_with('"') && piece.len() >= 2, "{l}");
    }
    assert!(count.starts_with(&format!("{} tokens: ", tokens.len())), "{count}");
    // an empty text has no tokens
    assert_eq!(ftact(&["tokenize", s(dir), ""]).stdout, "0 tokens\n");
}

#[test]
fn jsonl_gives_the_librarys_ids_line_by_line() {
    let (dir, tok) = qwen2();
    let texts = [
        "pick up the red block",
        "",
        "naïve café — 東京タワー",
        "tab\tnew\nline \"q\" \\ /",
        "<|im_start|>user",
        "🤖🦾 x²",
        "   leading and trailing   ",
        "e\u{301}",
    ];
    let mut input = String::new();
    for t in texts {
        input += &serde_json::to_string(t).unwrap();
        input += "\n";
    }
    // \u escapes (a surrogate pair among them), CRLF and a last line without a newline
    input += "\"\\u00e9t\\u00e9 \\ud83e\\udd16\"\r\n  \"spaces around\"  \n\"no newline\"";
    let all: Vec<String> = texts.iter().map(|t| t.to_string()).chain(["été 🤖".into(), "spaces around".into(), "no newline".into()]).collect();
    for (flag, sp) in [(None, Specials::Ordinary), (Some("--special"), Specials::Parse)] {
        let mut args = vec!["tokenize", "--jsonl", s(dir)];
        args.extend(flag);
        let o = ftact_in(&args, input.as_bytes());
        assert_eq!(o.code, 0, "{}", o.stderr);
        let lines: Vec<&str> = o.stdout.lines().collect();
        assert_eq!(lines.len(), all.len(), "{}", o.stdout);
        for (t, l) in all.iter().zip(&lines) {
            let got: Vec<u32> = serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}"));
            assert_eq!(got, tok.encode_to_vec(t, sp).unwrap(), "{t:?} {flag:?}");
            // and back: the ids decode to the text (NFC)
            let nfc = if t == "e\u{301}" { "é".to_string() } else { t.clone() };
            assert_eq!(tok.decode(&got).unwrap(), nfc, "{t:?}");
        }
        assert_eq!(lines[1], "[]");
    }
    // a program that writes a line and waits for its answer gets it (not at end of input)
    let mut child = Command::new(ftact_bin()).args(["tokenize", "--jsonl", s(dir)]).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().unwrap();
    let (mut w, r) = (child.stdin.take().unwrap(), child.stdout.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        use std::io::BufRead;
        for l in std::io::BufReader::new(r).lines() {
            let _ = tx.send(l.unwrap());
        }
    });
    for t in ["hello", "pick up"] {
        writeln!(w, "{}", serde_json::to_string(t).unwrap()).unwrap();
        w.flush().unwrap();
        let got = rx.recv_timeout(std::time::Duration::from_secs(60));
        if got.is_err() {
            let _ = child.kill();
        }
        let ids: Vec<u32> = serde_json::from_str(&got.expect("no answer before more input")).unwrap();
        assert_eq!(ids, tok.encode_to_vec(t, Specials::Ordinary).unwrap());
    }
    drop(w);
    assert!(child.wait().unwrap().success());
    // no input, no output
    let o = ftact_in(&["tokenize", "--jsonl", s(dir)], b"");
    assert_eq!((o.code, o.stdout.as_str()), (0, ""));
}

#[test]
fn a_bad_jsonl_line_is_named_after_the_lines_before_it() {
    // the tiny preset's tokenizer: quick to load, and the rules are the command's
    let dir = Path::new("presets/tiny");
    let tok = Tokenizer::open(&dir.join("tokenizer.json")).unwrap();
    let first = format!("{:?}\n", tok.encode_to_vec("first", Specials::Ordinary).unwrap()).replace(' ', "");
    let bad: &[(&[u8], &str)] = &[
        (b"[1, 2]", "expected a JSON string, found `[1,2]`"),
        (b"{\"text\": \"a\"}", "expected a JSON string"),
        (b"42", "expected a JSON string, found `42`"),
        (b"null", "expected a JSON string"),
        (b"'single quotes'", "not a JSON string"),
        (b"\"unterminated", "not a JSON string"),
        (b"\"a\" \"b\"", "not a JSON string"),
        (b"\"lone \\ud800 surrogate\"", "not a JSON string"),
        (b"\"bad \\x escape\"", "not a JSON string"),
        (b"\"raw\ttab\"", "not a JSON string"),
        (b"\"\xff\xfe not UTF-8\"", "not a JSON string"),
        (b"", "empty"),
        (b"   ", "empty"),
    ];
    for (line, needle) in bad {
        let mut input = b"\"first\"\n".to_vec();
        input.extend_from_slice(line);
        input.extend_from_slice(b"\n\"third\"\n");
        let o = ftact_in(&["tokenize", "--jsonl", s(dir)], &input);
        let what = String::from_utf8_lossy(line);
        assert_eq!(o.code, 1, "{what}: {}", o.stderr);
        assert!(o.stderr.contains("stdin line 2: ") && o.stderr.contains(needle), "{what}: {}", o.stderr);
        // the line before was written, nothing after
        assert_eq!(o.stdout, first, "{what}");
    }
    // a line past the bound is refused without being buffered whole
    let mut input = b"\"".to_vec();
    input.resize((1 << 20) + 10, b'a');
    input.extend_from_slice(b"\"\n");
    let o = ftact_in(&["tokenize", "--jsonl", s(dir)], &input);
    assert!(o.code == 1 && o.stderr.contains("stdin line 1: longer than 1048576 bytes"), "{}", o.stderr);
}

#[test]
fn a_directory_without_tokenizer_json_says_so() {
    let d = scratch("tokenize-missing");
    let o = ftact(&["tokenize", s(&d), "hello"]);
    assert!(o.code == 1 && o.stderr.contains("has no tokenizer.json") && o.stderr.contains(s(&d)), "{}", o.stderr);
    let o = ftact_in(&["tokenize", "--jsonl", s(&d)], b"\"hello\"\n");
    assert!(o.code == 1 && o.stderr.contains("has no tokenizer.json"), "{}", o.stderr);
    let o = ftact(&["tokenize", s(&d.join("nope")), "hello"]);
    assert!(o.code == 1 && o.stderr.contains("nope"), "{}", o.stderr);
    std::fs::write(d.join("tokenizer.json"), "{\"version\": \"1.0\"}").unwrap();
    let o = ftact(&["tokenize", s(&d.join("tokenizer.json")), "hello"]);
    assert!(o.code == 1 && o.stderr.contains("not a directory"), "{}", o.stderr);
    // a tokenizer.json that does not load: the tokenizer's message
    let o = ftact(&["tokenize", s(&d), "hello"]);
    assert!(o.code == 1 && o.stderr.contains("tokenizer.json"), "{}", o.stderr);
}

#[test]
fn usage_text_after_double_dash_and_exit_status_2() {
    let tiny = "presets/tiny";
    let usage: &[(&[&str], &str)] = &[
        (&["tokenize"], "tokenize needs DIR"),
        (&["tokenize", tiny], "tokenize needs TEXT"),
        (&["tokenize", "--jsonl", tiny, "text"], "--jsonl reads the texts from stdin"),
        (&["tokenize", tiny, "a", "b"], "unexpected argument"),
        (&["tokenize", tiny, "-x"], "after `--`"),
        (&["tokenize", tiny, "--upper"], "unknown flag `--upper`"),
        (&["tokenize", "--special=yes", tiny, "a"], "--special"),
    ];
    for (args, needle) in usage {
        let o = ftact(args);
        assert!(o.code == 2 && o.stderr.contains(needle) && o.stderr.contains("ftact tokenize --help"), "{args:?}: {}", o.stderr);
    }
    // after `--` anything is TEXT, flags included
    let tok = Tokenizer::open(Path::new("presets/tiny/tokenizer.json")).unwrap();
    for text in ["-x", "--special", "--", "-"] {
        let o = ftact(&["tokenize", tiny, "--", text]);
        let ids: Vec<String> = tok.encode_to_vec(text, Specials::Ordinary).unwrap().iter().map(u32::to_string).collect();
        let count = format!("{} token{}: {}", ids.len(), if ids.len() == 1 { "" } else { "s" }, ids.join(","));
        assert_eq!((o.code, o.stdout.lines().last().unwrap().to_string()), (0, count), "{text}: {}", o.stderr);
    }
    // TEXT must be UTF-8
    use std::os::unix::ffi::OsStrExt;
    let o = Command::new(ftact_bin()).args(["tokenize", tiny]).arg(std::ffi::OsStr::from_bytes(b"a\xffb")).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("not UTF-8"));
    // the help documents the output
    let o = ftact(&["tokenize", "--help"]);
    assert!(o.code == 0 && o.stdout.contains("usage: ftact tokenize") && o.stdout.contains("ID<TAB>PIECE") && o.stdout.contains("\\xNN"), "{}", o.stdout);
}

#[test]
fn a_closed_stdout_ends_tokenize_quietly() {
    let d = scratch("tokenize-pipe");
    let input = d.join("in.jsonl");
    std::fs::write(&input, "\"pick up the red block\"\n".repeat(10_000)).unwrap();
    for args in [&["tokenize", "--jsonl", "presets/tiny"][..], &["tokenize", "presets/tiny", "pick up the red block"]] {
        let (r, w) = std::io::pipe().unwrap();
        drop(r);
        let o =
            Command::new(ftact_bin()).args(args).stdin(std::fs::File::open(&input).unwrap()).stdout(Stdio::from(w)).stderr(Stdio::piped()).output().unwrap();
        assert_eq!(o.status.code(), Some(141), "{args:?}");
        assert!(o.stderr.is_empty(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    }
}
