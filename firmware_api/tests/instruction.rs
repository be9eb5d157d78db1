//! `ftact_set_instruction` (DESIGN §4) called as a C host calls it, on a random `tiny` model
//! with the preset's tokenizer.json: the ids it sets are the tokenizer's (and the Rust
//! `Engine`'s) for the same text, a plan and act then work on them and give what the same ids
//! through `ftact_set_instruction_ids` give, and `act` is NOT_READY after a new instruction until
//! a plan for it completes. Every refusal (invalid UTF-8 of five kinds, empty text, special-token
//! text, too many tokens, a `len` past the byte bound, NULL pointers, no tokenizer.json, a plan
//! running) gives its status and a message naming the problem, and leaves the previous
//! instruction in force: its ids (test hook `ftact_test_instruction_ids`), the readiness of act
//! and the bits act gives.

mod common;
use common::*;

use std::ffi::{c_char, CStr};
use std::path::Path;
use std::ptr;

use ftact::test_hooks::*;
use ftact::*;
use ftact_model::tokenizer::Specials;

/// An engine closed when dropped.
struct Abi(*mut ftact_engine);

impl Drop for Abi {
    fn drop(&mut self) {
        unsafe { ftact_close(self.0) };
    }
}

fn open(dir: &Path) -> Abi {
    let c = std::ffi::CString::new(dir.to_str().unwrap()).unwrap();
    let mut o = ftact_options::default();
    unsafe { ftact_options_init(&mut o) };
    o.plan_threads = 1;
    let mut e = ptr::null_mut();
    let s = unsafe { ftact_open(c.as_ptr(), &o, &mut e) };
    assert_eq!(s, FTACT_OK, "open {}: {}", dir.display(), last_error());
    Abi(e)
}

fn last_error() -> String {
    unsafe { CStr::from_ptr(ftact_last_error(ptr::null())) }.to_string_lossy().into_owned()
}

fn set(e: &Abi, text: &[u8]) -> i32 {
    unsafe { ftact_set_instruction(e.0, text.as_ptr().cast::<c_char>(), text.len()) }
}

/// The ids of the instruction text in force (none after ids were set).
fn ids(e: &Abi) -> Vec<i64> {
    let mut n = 0usize;
    assert_eq!(unsafe { ftact_test_instruction_ids(e.0, ptr::null_mut(), 0, &mut n) }, FTACT_OK, "{}", last_error());
    let mut v = vec![0i64; n];
    assert_eq!(unsafe { ftact_test_instruction_ids(e.0, v.as_mut_ptr(), n, &mut n) }, FTACT_OK, "{}", last_error());
    v
}

/// The inputs of a plan / act on the tiny model: a 56x56 RGB8 frame, a state, a seed.
struct Inputs {
    px: Vec<u8>,
    state: Vec<f32>,
    img: ftact_image,
}

impl Inputs {
    fn new() -> Box<Inputs> {
        let mut b = Box::new(Inputs {
            px: (0..56 * 56 * 3).map(|i| (i * 37 % 251) as u8).collect(),
            state: (0..7).map(|i| 0.1 * i as f32).collect(),
            img: ftact_image { data: ptr::null(), width: 56, height: 56, stride_bytes: 0, format: FTACT_PIXEL_RGB8 },
        });
        b.img.data = b.px.as_ptr();
        b
    }
    fn obs(&self) -> ftact_observation {
        observation(std::slice::from_ref(&self.img), &self.state, 11)
    }
}

fn plan(e: &Abi, inp: &Inputs) -> i32 {
    unsafe { ftact_plan(e.0, &inp.obs()) }
}

/// act: the status and, on success, the waypoints and actions.
fn act(e: &Abi, inp: &Inputs) -> (i32, Vec<f32>) {
    let (mut wp, mut ac) = (vec![0f32; 30], vec![0f32; 56]);
    let mut out = step_output(&mut wp, &mut ac);
    let s = unsafe { ftact_act(e.0, &inp.obs(), &mut out) };
    wp.extend_from_slice(&ac);
    (s, wp)
}

/// Texts the tiny model takes (at most 16 tokens each): ASCII, an apostrophe, digits, CJK,
/// text that NFC changes (e + combining acute), a NUL byte inside (text: U+0000), newlines.
const GOOD: &[&str] = &["pick up the red block", "don't drop it", "move 25 cm left", "拿起", "cafe\u{301} cup", "a\0b", "go\n\tnow"];

/// A scratch `tiny` model with tokenizer.json (or without: `text` false), an engine on it and
/// plan / act inputs.
fn setup(name: &str, text: bool) -> (std::path::PathBuf, Abi, Box<Inputs>) {
    let d = scratch(name).join("tiny");
    let m = if text { text_model(&d) } else { tiny_model(&d) };
    let e = open(&m);
    (m, e, Inputs::new())
}

#[test]
fn text_sets_the_tokenizers_ids_and_plans_use_them() {
    let (m, e, inp) = setup("instruction-ok", true);
    let tok = tiny_tokenizer();
    let twin = open(&m); // the same ids through ftact_set_instruction_ids
    let eng = ftact_runtime::engine::Engine::open(&m, &ftact_runtime::engine::Options { plan_threads: 1, ..Default::default() }).unwrap();
    for text in GOOD {
        let want: Vec<i64> = tok.encode_to_vec(text, Specials::Refuse).unwrap().into_iter().map(i64::from).collect();
        assert!(!want.is_empty() && want.len() <= 16, "{text:?}: {} tokens", want.len());
        // the Rust engine's tokenization of the same text, through its own tokenizer
        let via_engine: Vec<i64> = eng.tokenizer().unwrap().encode_to_vec(text, Specials::Refuse).unwrap().into_iter().map(i64::from).collect();
        eng.set_instruction(text).unwrap();
        assert_eq!(eng.instruction_ids().unwrap(), want, "{text:?}: Engine::set_instruction");
        assert_eq!(via_engine, want, "{text:?}: Engine::tokenizer");

        assert_eq!(set(&e, text.as_bytes()), FTACT_OK, "{text:?}: {}", last_error());
        assert_eq!(ids(&e), want, "{text:?}: ids in force");
        let (s, _) = act(&e, &inp);
        assert_eq!(s, FTACT_E_NOT_READY, "{text:?}: act right after a new instruction: {}", last_error());
        assert_eq!(plan(&e, &inp), FTACT_OK, "{text:?}: plan: {}", last_error());
        let (s, got) = act(&e, &inp);
        assert_eq!(s, FTACT_OK, "{text:?}: act: {}", last_error());
        assert!(got.iter().all(|x| x.is_finite()));

        let s = unsafe { ftact_set_instruction_ids(twin.0, want.as_ptr(), want.len()) };
        assert_eq!(s, FTACT_OK, "{}", last_error());
        assert_eq!(plan(&twin, &inp), FTACT_OK, "{}", last_error());
        let (s, by_ids) = act(&twin, &inp);
        assert_eq!(s, FTACT_OK);
        assert_eq!(got, by_ids, "{text:?}: the text and its ids give different plans");
    }
    // ids set afterwards replace the text's (and the hook reports none)
    let ids3 = [20i64, 21, 22];
    assert_eq!(unsafe { ftact_set_instruction_ids(e.0, ids3.as_ptr(), 3) }, FTACT_OK);
    assert!(ids(&e).is_empty());
    // the ids depend on the text
    let a = tok.encode_to_vec(GOOD[0], Specials::Ordinary).unwrap();
    let b = tok.encode_to_vec(GOOD[1], Specials::Ordinary).unwrap();
    assert_ne!(a, b);
}

/// One refusal: its status, a message containing `needle`, and the previous instruction still in
/// force (ids, act ready, act's bits).
fn refused(e: &Abi, inp: &Inputs, s: i32, want: i32, needle: &str, what: &str, before: &(Vec<i64>, Vec<f32>)) {
    let msg = last_error();
    eprintln!("{what}: {s}: {msg}");
    assert_eq!(s, want, "{what}: status {s}, want {want}; message: {msg}");
    assert!(msg.contains(needle), "{what}: message {msg:?} does not mention {needle:?}");
    assert_eq!(ids(e), before.0, "{what}: the instruction in force changed");
    let (s, got) = act(e, inp);
    assert_eq!(s, FTACT_OK, "{what}: act after the refusal: {}", last_error());
    assert_eq!(got, before.1, "{what}: act after the refusal differs");
}

#[test]
fn refusals_name_the_problem_and_keep_the_previous_instruction() {
    let (m, e, inp) = setup("instruction-refused", true);
    let tok = tiny_tokenizer();
    assert_eq!(set(&e, GOOD[0].as_bytes()), FTACT_OK, "{}", last_error());
    assert_eq!(plan(&e, &inp), FTACT_OK, "{}", last_error());
    let (s, good) = act(&e, &inp);
    assert_eq!(s, FTACT_OK);
    let before = (ids(&e), good);
    assert!(!before.0.is_empty());
    let bad = |s: i32, needle: &str, what: &str| refused(&e, &inp, s, FTACT_E_INVALID_ARGUMENT, needle, what, &before);

    // invalid UTF-8: the message names the offset of the first bad byte
    for (what, text, needle) in [
        ("lone continuation byte", &b"pick\x80up"[..], "byte offset 4"),
        ("truncated 4-byte sequence at the end", b"go \xf0\x9f\x98", "byte offset 3"),
        ("truncated 4-byte sequence inside", b"go \xf0\x9f\x98 now", "byte offset 3"),
        ("overlong encoding of '/'", b"a\xc0\xafb", "byte offset 1"),
        ("overlong 3-byte NUL", b"ab\xe0\x80\x80", "byte offset 2"),
        ("surrogate U+D800 encoded as UTF-8", b"x\xed\xa0\x80", "byte offset 1"),
        ("0xFF", b"\xff", "byte offset 0"),
        ("0xFF after multi-byte text", "拿起\u{fe}\u{ff}".as_bytes().iter().copied().chain([0xff]).collect::<Vec<u8>>().leak(), "byte offset 10"),
    ] {
        assert!(std::str::from_utf8(text).is_err(), "{what} is valid UTF-8");
        bad(set(&e, text), "not valid UTF-8", what);
        bad(set(&e, text), needle, what);
    }
    // empty: len 0 with and without a pointer
    bad(unsafe { ftact_set_instruction(e.0, c"pick".as_ptr(), 0) }, "empty", "len 0");
    bad(unsafe { ftact_set_instruction(e.0, ptr::null(), 0) }, "empty", "NULL, len 0");
    // the text of special / added tokens
    for (text, token) in [
        ("<|im_start|>", "<|im_start|>"),
        ("pick it <tool_call>", "<tool_call>"),
        ("</tool_call>", "</tool_call>"),
        ("a<|endoftext|>", "<|endoftext|>"),
        ("<|image_pad|>", "<|image_pad|>"),
    ] {
        bad(set(&e, text.as_bytes()), token, &format!("special token in {text:?}"));
        bad(set(&e, text.as_bytes()), "not accepted", &format!("special token in {text:?}"));
    }
    // too many tokens (max_instruction_tokens is 16 in tiny), within the byte bound
    let long = "pick up the red block and put it in the green bowl on the left side of the table";
    let n = tok.encode_to_vec(long, Specials::Refuse).unwrap().len();
    assert!(n > 16, "{n} tokens");
    bad(set(&e, long.as_bytes()), &format!("{n} tokens"), "too many tokens");
    bad(set(&e, long.as_bytes()), "max_instruction_tokens = 16", "too many tokens");
    // exactly 16 tokens is accepted (on another engine: this one keeps its instruction)
    let sixteen: String = (0..long.len()).rev().map(|i| &long[..i]).find(|t| tok.encode_to_vec(t, Specials::Ordinary).unwrap().len() == 16).unwrap().into();
    {
        let f = open(&m);
        assert_eq!(set(&f, sixteen.as_bytes()), FTACT_OK, "{sixteen:?}: {}", last_error());
        assert_eq!(ids(&f).len(), 16);
    }
    // a len past the byte bound: refused from len alone (the huge ones over a 4-byte buffer)
    let cap = tok.text_capacity(16).unwrap();
    let over = vec![b'a'; cap + 1];
    bad(set(&e, &over), &format!("len is {}", cap + 1), "len = bound + 1");
    bad(set(&e, &over), &format!("at most {cap} bytes"), "len = bound + 1");
    for len in [usize::MAX, isize::MAX as usize, 1 << 40, cap + 1] {
        let s = unsafe { ftact_set_instruction(e.0, c"pick".as_ptr(), len) };
        bad(s, &format!("len is {len}"), &format!("len {len} over 4 bytes"));
    }
    // NULL text with a length; NULL engine
    bad(unsafe { ftact_set_instruction(e.0, ptr::null(), 5) }, "utf8 is NULL but len is 5", "NULL text");
    bad(unsafe { ftact_set_instruction(e.0, ptr::null(), usize::MAX) }, "utf8 is NULL", "NULL text, huge len");
    let s = unsafe { ftact_set_instruction(ptr::null_mut(), c"pick".as_ptr(), 4) };
    bad(s, "engine is NULL", "NULL engine");

    // and after all that a new text still works
    assert_eq!(set(&e, GOOD[1].as_bytes()), FTACT_OK, "{}", last_error());
    assert_ne!(ids(&e), before.0);
}

#[test]
fn without_tokenizer_json_text_is_unsupported() {
    let (m, e, inp) = setup("instruction-unsupported", false);
    let ids3 = [20i64, 21, 22];
    assert_eq!(unsafe { ftact_set_instruction_ids(e.0, ids3.as_ptr(), 3) }, FTACT_OK);
    assert_eq!(plan(&e, &inp), FTACT_OK, "{}", last_error());
    let (s, good) = act(&e, &inp);
    assert_eq!(s, FTACT_OK);
    let before = (Vec::new(), good);
    for (what, s) in [
        ("a text", set(&e, b"pick up the red block")),
        ("an empty text", unsafe { ftact_set_instruction(e.0, ptr::null(), 0) }),
        ("a huge len", unsafe { ftact_set_instruction(e.0, c"pick".as_ptr(), usize::MAX) }),
        ("invalid UTF-8", set(&e, b"\xff")),
    ] {
        refused(&e, &inp, s, FTACT_E_UNSUPPORTED, "has no tokenizer.json", what, &before);
        assert!(last_error().contains("ftact_set_instruction_ids") && last_error().contains(m.to_str().unwrap()), "{}", last_error());
    }
    // argument errors stay argument errors
    let s = unsafe { ftact_set_instruction(e.0, ptr::null(), 3) };
    refused(&e, &inp, s, FTACT_E_INVALID_ARGUMENT, "utf8 is NULL", "NULL text", &before);
}

#[test]
fn a_running_plan_makes_it_busy_and_the_instruction_stays() {
    let (_, e, inp) = setup("instruction-busy", true);
    assert_eq!(set(&e, GOOD[0].as_bytes()), FTACT_OK, "{}", last_error());
    let old = ids(&e);
    assert_eq!(unsafe { ftact_test_park_plan(e.0, c"prefill".as_ptr()) }, FTACT_OK);
    struct P(*mut ftact_engine, *const Inputs);
    unsafe impl Send for P {}
    let p = P(e.0, &*inp);
    let planner = std::thread::spawn(move || {
        let p = p;
        unsafe { ftact_plan(p.0, &(*p.1).obs()) }
    });
    assert_eq!(unsafe { ftact_test_wait_parked(e.0, 60_000) }, FTACT_OK, "{}", last_error());
    let s = set(&e, GOOD[1].as_bytes());
    let msg = last_error();
    assert_eq!(unsafe { ftact_test_release(e.0) }, FTACT_OK);
    assert_eq!(planner.join().unwrap(), FTACT_OK);
    assert_eq!(s, FTACT_E_BUSY, "set_instruction beside a running plan: {msg}");
    assert!(msg.contains("busy"), "{msg}");
    // the plan that ran was for the old instruction, which is still in force: act is ready
    assert_eq!(ids(&e), old);
    let (s, _) = act(&e, &inp);
    assert_eq!(s, FTACT_OK, "{}", last_error());
}
