//! Target `abi`: the C ABI (firmware_api, DESIGN §4) called as a C controller calls it, with
//! the argument structs (`ftact_options`, `ftact_observation`, `ftact_image`,
//! `ftact_step_output`) built from the fuzzer's bytes: struct sizes, counts, capacities, widths,
//! heights, strides, pixel formats, flags, thread counts and values are fuzzed, while every
//! pointer stays valid for what its count describes (a C host that lies about its buffers is
//! outside the contract). Counts the library must refuse before touching memory (over
//! `isize::MAX / size`) are passed with a small buffer.
//!
//! `ftact_set_instruction` gets fuzzed bytes (or a typical text) with a length that is mostly
//! right and sometimes past the byte bound (then only a small buffer is behind it: it must be
//! refused unread), and a NULL pointer sometimes; its status must be what an oracle built from
//! `std::str::from_utf8` and the preset's tokenizer says, and act must show the previous
//! instruction still in force after a failure (same status, same bits) and NOT_READY after a
//! success.
//!
//! Each input runs on a fresh engine of the `tiny` preset with its tokenizer.json (synthesized
//! once per process), so a reproducer does not depend on the inputs before it. Beyond "no crash", each call must keep
//! the ABI's promises: a known status, never FTACT_E_INTERNAL (a caught panic is still a bug),
//! a message in `ftact_last_error` on failure, outputs untouched on failure and finite on
//! success.

use std::ffi::{CStr, CString};
use std::path::PathBuf;
use std::ptr;
use std::sync::OnceLock;

use ftact::*;

use super::Outcome;

/// The tiny model directory, as a C string (synthesized once per process).
fn model_dir() -> &'static CString {
    static D: OnceLock<CString> = OnceLock::new();
    D.get_or_init(|| {
        let d: PathBuf = super::scratch_dir("abi").join("tiny");
        let cfg_s = include_str!("../../presets/tiny/config.json");
        let ft_s = include_str!("../../presets/tiny/ftact.json");
        let cfg = ftact_model::Config::parse(cfg_s, ft_s).expect("the tiny preset parses");
        std::fs::create_dir_all(&d).expect("scratch model directory");
        ftact_offline::synth::write_weights(&cfg, &d, 7, ftact_quant::WType::F32, |_, _| {}).expect("synthesize the tiny preset");
        super::put(&d.join("config.json"), cfg_s.as_bytes());
        super::put(&d.join("ftact.json"), ft_s.as_bytes());
        super::put(&d.join("tokenizer.json"), TOKENIZER_JSON.as_bytes());
        CString::new(d.to_str().expect("UTF-8 scratch path")).expect("no NUL in the scratch path")
    })
}

const TOKENIZER_JSON: &str = include_str!("../../presets/tiny/tokenizer.json");

/// The model's tokenizer, for the oracle of ftact_set_instruction.
fn tokenizer() -> &'static ftact_model::tokenizer::Tokenizer {
    static T: OnceLock<ftact_model::tokenizer::Tokenizer> = OnceLock::new();
    T.get_or_init(|| ftact_model::tokenizer::Tokenizer::from_json(TOKENIZER_JSON).expect("the tiny preset's tokenizer.json loads"))
}

/// Typical instruction texts (accepted, special-token text, too long, NFC-changed, CJK, NUL).
const TEXTS: [&str; 8] = [
    "pick up the red block",
    "<|im_start|>user",
    "put it in <tool_call>",
    "pick up the red block and put it in the green bowl on the left side of the table",
    "cafe\u{301} cup",
    "\u{62ff}\u{8d77}",
    "a\0b",
    "",
];

/// The status ftact_set_instruction must give for (`p`, `len`) over `buf` (which holds at
/// least MAX_BUF bytes when `p` is not NULL), given the model's max_instruction_tokens.
fn instruction_oracle(null: bool, len: usize, buf: &[u8], max_tokens: usize) -> i32 {
    let tok = tokenizer();
    if null && len > 0 {
        return FTACT_E_INVALID_ARGUMENT;
    }
    if len > tok.text_capacity(max_tokens).expect("a byte bound") {
        return FTACT_E_INVALID_ARGUMENT;
    }
    let bytes = if null { &[][..] } else { &buf[..len] };
    match std::str::from_utf8(bytes) {
        Ok(t) if !t.is_empty() => match tok.encode_to_vec(t, ftact_model::tokenizer::Specials::Refuse) {
            Ok(ids) if ids.len() <= max_tokens => FTACT_OK,
            _ => FTACT_E_INVALID_ARGUMENT,
        },
        _ => FTACT_E_INVALID_ARGUMENT,
    }
}

/// act with a valid observation and a fixed seed: its status and outputs (the readiness and
/// the plan in force, as a controller sees them).
fn probe_act(e: *mut ftact_engine, info: &ftact_model_info) -> (i32, Vec<f32>) {
    let state = vec![0.25f32; info.action_dim as usize];
    let obs = ftact_observation {
        struct_size: std::mem::size_of::<ftact_observation>() as u32,
        images: ptr::null(),
        n_images: 0,
        state: state.as_ptr(),
        n_state: state.len(),
        action_mask: ptr::null(),
        n_action_mask: 0,
        noise: ptr::null(),
        n_noise: 0,
        seed: 99,
        ctrl_freq: 0.0,
    };
    let (k6, ha) = (info.spatial_tokens as usize * 6, info.horizon as usize * info.action_dim as usize);
    let mut v = vec![SENTINEL; k6 + ha];
    let (wp, ac) = v.split_at_mut(k6);
    let mut out = ftact_step_output {
        struct_size: std::mem::size_of::<ftact_step_output>() as u32,
        waypoints: wp.as_mut_ptr(),
        waypoints_capacity: k6,
        actions: ac.as_mut_ptr(),
        actions_capacity: ha,
        plan_seq: 0,
        plan_age_ms: 0.0,
        plan_ms: 0.0,
        act_ms: 0.0,
    };
    // SAFETY: a valid engine, observation and output arrays
    let s = checked("ftact_act", unsafe { ftact_act(e, &obs, &mut out) });
    (s, v)
}

/// A zeroed read-only pixel source every frame points into (64 MiB of lazily mapped zero
/// pages): a frame is passed only if its rows fit in it, so the engine may read all it is told.
const PIXELS: usize = 64 << 20;
fn pixels() -> &'static [u8] {
    static P: OnceLock<Vec<u8>> = OnceLock::new();
    P.get_or_init(|| vec![0u8; PIXELS])
}

/// The fuzzer's bytes as a stream of small decisions; zeros once exhausted.
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn u8(&mut self) -> u8 {
        match self.0.split_first() {
            Some((&b, rest)) => {
                self.0 = rest;
                b
            }
            None => 0,
        }
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes([self.u8(), self.u8(), self.u8(), self.u8()])
    }
    fn u64(&mut self) -> u64 {
        u64::from(self.u32()) | (u64::from(self.u32()) << 32)
    }
    fn f32(&mut self) -> f32 {
        match self.u8() % 8 {
            0 => f32::from_bits(self.u32()),
            1 => [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, f32::MIN_POSITIVE, -0.0, 1e30, -1e30][self.u8() as usize % 8],
            // mostly ordinary values, so the calls get past the finiteness checks
            _ => (self.u16() as f32 - 32768.0) / 16384.0,
        }
    }
    /// True with probability 1/n on uniform bytes.
    fn one_in(&mut self, n: u8) -> bool {
        self.u8().is_multiple_of(n)
    }
    fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

/// A struct_size: mostly right, sometimes short, long or arbitrary.
fn struct_size(r: &mut Bytes, right: usize) -> u32 {
    let right = right as u32;
    match r.u8() % 8 {
        0 => r.u32(),
        1 => right.saturating_sub(1 + u32::from(r.u8() % 16)),
        2 => right + u32::from(r.u8()),
        3 => 0,
        _ => right,
    }
}

/// A count for an array whose right length is `right`: mostly right, often small, sometimes
/// one the library must refuse outright (bigger than any array of 4-byte elements can be).
fn count(r: &mut Bytes, right: usize) -> usize {
    match r.u8() % 8 {
        0 => usize::from(r.u8()),
        1 => right.saturating_sub(1),
        2 => right + 1,
        3 => [usize::MAX, isize::MAX as usize, (isize::MAX as usize) / 4 + 1, 1 << 62][r.u8() as usize % 4],
        4 => 0,
        _ => right,
    }
}

/// Counts over this have a buffer of this size behind them: only a count the library refuses
/// by its size alone exceeds it (see [`count`]).
const MAX_BUF: usize = 4096;

/// A float array of `n` elements as the C host would pass it: (pointer, count). The buffer
/// holds min(n, MAX_BUF) fuzzed values; a NULL pointer is passed sometimes.
struct FArray {
    buf: Vec<f32>,
    ptr: *const f32,
    n: usize,
}

fn farray(r: &mut Bytes, right: usize) -> FArray {
    let n = count(r, right);
    let mut buf: Vec<f32> = (0..n.min(MAX_BUF)).map(|_| r.f32()).collect();
    buf.reserve_exact(1); // a non-dangling pointer even for n == 0
    let ptr = if r.one_in(16) { ptr::null() } else { buf.as_ptr() };
    FArray { buf, ptr, n }
}

/// A frame's sizes from the fuzzer; its data points into [`pixels`] when its rows fit there
/// (else the stride is dropped to 0, tightly packed, or the data is NULL for an empty frame).
fn image(r: &mut Bytes) -> ftact_image {
    let side = |r: &mut Bytes| match r.u8() % 6 {
        0 => u32::from(r.u8()),
        1 => u32::from(r.u16()),
        2 => r.u32(),
        3 => 0,
        _ => 56,
    };
    let width = side(r);
    let height = side(r);
    let format = match r.u8() % 8 {
        0 => r.u32(),
        f => u32::from(f % 4),
    };
    let ch: u64 = if format == FTACT_PIXEL_RGBA8 || format == FTACT_PIXEL_BGRA8 { 4 } else { 3 };
    let row = u64::from(width) * ch;
    let mut stride_bytes = match r.u8() % 6 {
        0 => r.u32(),
        1 => u32::try_from(row).unwrap_or(u32::MAX).saturating_add(u32::from(r.u8())),
        2 => u32::try_from(row).unwrap_or(u32::MAX).saturating_sub(1),
        _ => 0,
    };
    let len = |stride: u64| stride.checked_mul(u64::from(height.saturating_sub(1))).and_then(|s| s.checked_add(row));
    let stride = if stride_bytes == 0 { row } else { u64::from(stride_bytes) };
    if len(stride).is_none_or(|l| l > PIXELS as u64) {
        stride_bytes = 0;
    }
    let fits = len(row).is_some_and(|l| l <= PIXELS as u64);
    let data = if r.one_in(16) || !fits { ptr::null() } else { pixels().as_ptr() };
    ftact_image { data, width, height, stride_bytes, format }
}

/// An observation and the buffers it points into (kept alive by the struct).
struct Obs {
    obs: ftact_observation,
    _images: Vec<ftact_image>,
    state: FArray,
    _mask: FArray,
    _noise: FArray,
}

fn observation(r: &mut Bytes, info: &ftact_model_info) -> Obs {
    let n_images = count(r, info.n_images as usize);
    let images: Vec<ftact_image> = (0..n_images.min(4)).map(|_| image(r)).collect();
    let a = info.action_dim as usize;
    let state = farray(r, a);
    let mask = farray(r, a);
    let noise = farray(r, info.horizon as usize * a);
    let images_ptr = if r.one_in(16) || images.is_empty() { ptr::null() } else { images.as_ptr() };
    let mask_n = if r.one_in(2) { 0 } else { mask.n };
    let noise_n = if r.one_in(2) { 0 } else { noise.n };
    let ctrl_freq = match r.u8() % 4 {
        0 => r.f32(),
        1 => 25.0,
        _ => 0.0,
    };
    let obs = ftact_observation {
        struct_size: struct_size(r, std::mem::size_of::<ftact_observation>()),
        images: images_ptr,
        n_images,
        state: state.ptr,
        n_state: state.n,
        action_mask: mask.ptr,
        n_action_mask: mask_n,
        noise: noise.ptr,
        n_noise: noise_n,
        seed: r.u64(),
        ctrl_freq,
    };
    Obs { obs, _images: images, state, _mask: mask, _noise: noise }
}

/// Output arrays prefilled with a sentinel, to see that a failed call leaves them alone.
const SENTINEL: f32 = -12345.5;

struct Out {
    out: ftact_step_output,
    wp: Vec<f32>,
    ac: Vec<f32>,
}

fn output(r: &mut Bytes, info: &ftact_model_info, obs: &Obs) -> Out {
    let k6 = info.spatial_tokens as usize * 6;
    let ha = info.horizon as usize * info.action_dim as usize;
    let wp_cap = count(r, k6);
    let ac_cap = count(r, ha);
    // the library slices min(capacity, need): MAX_BUF elements are always enough, also when
    // one output points at the other's buffer
    let mut wp = vec![SENTINEL; MAX_BUF];
    let mut ac = vec![SENTINEL; MAX_BUF];
    let pick = |r: &mut Bytes, own: *mut f32, other: *mut f32| match r.u8() % 16 {
        0 => ptr::null_mut(),
        1 => own.cast::<u8>().wrapping_add(1).cast::<f32>(), // misaligned: refused before use
        2 => other,                                          // overlaps the other output
        3 => obs.state.ptr.cast_mut(),                       // overlaps an input
        _ => own,
    };
    let (wpp, acp) = (wp.as_mut_ptr(), ac.as_mut_ptr());
    let waypoints = pick(r, wpp, acp);
    let actions = pick(r, acp, wpp);
    // an overlap with the state buffer is only safe to pass where the state buffer is as large
    let fits = |p: *mut f32, cap: usize, need: usize| p != obs.state.ptr.cast_mut() || cap.min(need) <= obs.state.buf.len();
    let waypoints = if fits(waypoints, wp_cap, k6) { waypoints } else { wpp };
    let actions = if fits(actions, ac_cap, ha) { actions } else { acp };
    let out = ftact_step_output {
        struct_size: struct_size(r, std::mem::size_of::<ftact_step_output>()),
        waypoints,
        waypoints_capacity: wp_cap,
        actions,
        actions_capacity: ac_cap,
        plan_seq: 0,
        plan_age_ms: 0.0,
        plan_ms: 0.0,
        act_ms: 0.0,
    };
    Out { out, wp, ac }
}

const STATUSES: [i32; 11] = [
    FTACT_OK,
    FTACT_E_INVALID_ARGUMENT,
    FTACT_E_IO,
    FTACT_E_MODEL_FORMAT,
    FTACT_E_UNSUPPORTED,
    FTACT_E_BUFFER_TOO_SMALL,
    FTACT_E_NOT_READY,
    FTACT_E_BACKEND,
    FTACT_E_NUMERIC,
    FTACT_E_BUSY,
    FTACT_E_INTERNAL,
];

fn last_error() -> String {
    // SAFETY: never NULL, NUL-terminated, valid until this thread's next call (DESIGN §4)
    unsafe { CStr::from_ptr(ftact_last_error(ptr::null())) }.to_string_lossy().into_owned()
}

/// The promises every call keeps; returns the status for the caller's own checks.
fn checked(call: &str, status: i32) -> i32 {
    assert!(STATUSES.contains(&status), "{call} returned {status}, not a FTACT_* status");
    if status == FTACT_E_INTERNAL {
        panic!("{call} returned FTACT_E_INTERNAL: {}", last_error());
    }
    if status != FTACT_OK {
        let msg = last_error();
        assert!(!msg.is_empty(), "{call} failed with {status} but ftact_last_error is empty");
    }
    status
}

fn options(r: &mut Bytes) -> ftact_options {
    let mut o = ftact_options::default();
    // SAFETY: a valid, writable ftact_options
    unsafe { ftact_options_init(&mut o) };
    o.struct_size = struct_size(r, std::mem::size_of::<ftact_options>());
    // FTACT_BACKEND_WGPU needs a GPU stack and costs seconds per open: fuzzed as CPU
    o.backend = match r.u8() % 8 {
        0 => r.u32().max(2),
        _ => FTACT_BACKEND_CPU,
    };
    o.flags = match r.u8() % 8 {
        0 => r.u32() & !FTACT_FLAG_MLOCK,
        1 => r.u32(),
        2 => FTACT_FLAG_EXACT_ACTIVATIONS,
        _ => 0,
    };
    let threads = |r: &mut Bytes| match r.u8() % 8 {
        0 => r.u32(),
        1 => u32::from(r.u16()),
        2 => u32::from(r.u8()),
        _ => 1,
    };
    o.plan_threads = threads(r);
    o.act_threads = threads(r);
    let side = |r: &mut Bytes| match r.u8() % 6 {
        0 => r.u32(),
        1 => u32::from(r.u16()),
        2 => u32::from(r.u8()),
        _ => 0,
    };
    o.max_frame_width = side(r);
    o.max_frame_height = side(r);
    if r.one_in(8) {
        o.reserved[r.u8() as usize % o.reserved.len()] = r.u32();
    }
    o
}

/// An engine handle closed when dropped (also when a check panics).
struct Engine(*mut ftact_engine);

impl Drop for Engine {
    fn drop(&mut self) {
        // SAFETY: opened by ftact_open, closed once, no call running
        unsafe { ftact_close(self.0) };
    }
}

fn open(opts: Option<&ftact_options>) -> (i32, Option<Engine>) {
    let mut e: *mut ftact_engine = ptr::null_mut();
    let o = opts.map_or(ptr::null(), |o| o as *const ftact_options);
    // SAFETY: a valid C string, options NULL or valid, a writable out pointer
    let s = checked("ftact_open", unsafe { ftact_open(model_dir().as_ptr(), o, &mut e) });
    if s == FTACT_OK {
        assert!(!e.is_null(), "ftact_open succeeded without an engine");
        (s, Some(Engine(e)))
    } else {
        assert!(e.is_null(), "ftact_open failed ({s}) but wrote *out");
        (s, None)
    }
}

pub fn run(data: &[u8]) -> Outcome {
    let refused: Vec<String> = calls(data).into_iter().filter(|c| c.1 != FTACT_OK).map(|(c, s, m)| format!("{c}: {s} ({m})")).collect();
    if refused.is_empty() {
        Ok(())
    } else {
        Err(format!("refused: {}", refused.join(", ")))
    }
}

/// The calls one input makes, with their statuses and ftact_last_error (the engine's own open
/// and info excluded).
pub fn calls(data: &[u8]) -> Vec<(&'static str, i32, String)> {
    let mut r = Bytes(data);
    // The engine every call of this input uses: the defaults, one plan thread (a fresh engine
    // per input keeps reproducers independent of the inputs before them).
    let mut o = ftact_options::default();
    // SAFETY: a valid, writable ftact_options
    unsafe { ftact_options_init(&mut o) };
    o.plan_threads = 1;
    let (_, eng) = open(Some(&o));
    let eng = eng.expect("the tiny model opens with the default options");
    let e = eng.0;
    let mut info = ftact_model_info { struct_size: std::mem::size_of::<ftact_model_info>() as u32, ..Default::default() };
    // SAFETY: a valid engine and a writable info struct
    assert_eq!(checked("ftact_info", unsafe { ftact_info(e, &mut info) }), FTACT_OK, "ftact_info of a valid engine");
    let mut done = Vec::new();
    for _ in 0..8 {
        if r.is_empty() {
            break;
        }
        let (name, s) = match r.u8() % 9 {
            0 => {
                let opts = options(&mut r);
                let (s, eng2) = open(if r.one_in(16) { None } else { Some(&opts) });
                if let Some(e2) = &eng2 {
                    let mut i2 = ftact_model_info { struct_size: std::mem::size_of::<ftact_model_info>() as u32, ..Default::default() };
                    // SAFETY: as above
                    assert_eq!(checked("ftact_info", unsafe { ftact_info(e2.0, &mut i2) }), FTACT_OK);
                    assert_eq!(i2, info, "ftact_info differs between two opens of one model");
                }
                ("ftact_open", s)
            }
            1 => {
                let mut i2 = ftact_model_info { struct_size: struct_size(&mut r, std::mem::size_of::<ftact_model_info>()), ..Default::default() };
                let before = i2;
                // SAFETY: a valid engine and a writable info struct (or NULL)
                let out = if r.one_in(8) { ptr::null_mut() } else { &mut i2 as *mut ftact_model_info };
                let s = checked("ftact_info", unsafe { ftact_info(e, out) });
                if s != FTACT_OK {
                    assert_eq!(i2, before, "a failed ftact_info wrote its output");
                }
                ("ftact_info", s)
            }
            2 => {
                let typical = usize::from(r.u8() % 24);
                let n = count(&mut r, typical);
                let mut ids: Vec<i64> = (0..n.min(MAX_BUF))
                    .map(|_| match r.u8() % 4 {
                        0 => r.u64() as i64,
                        _ => i64::from(r.u16() % 600),
                    })
                    .collect();
                ids.reserve_exact(1);
                let p = if r.one_in(16) { ptr::null() } else { ids.as_ptr() };
                // counts over MAX_BUF are refused before the pointer is read (they exceed
                // max_instruction_tokens, and the size bound)
                // SAFETY: p is NULL or valid for min(n, MAX_BUF) ids
                ("ftact_set_instruction_ids", checked("ftact_set_instruction_ids", unsafe { ftact_set_instruction_ids(e, p, n) }))
            }
            3 => {
                let obs = observation(&mut r, &info);
                // SAFETY: every pointer in obs is valid for what it describes
                ("ftact_plan", checked("ftact_plan", unsafe { ftact_plan(e, &obs.obs) }))
            }
            op @ (4 | 5) => {
                let obs = observation(&mut r, &info);
                let mut out = output(&mut r, &info, &obs);
                let call = if op == 4 { "ftact_act" } else { "ftact_step" };
                // SAFETY: as above; the output arrays are valid for min(capacity, need)
                let s = checked(call, unsafe {
                    if op == 4 {
                        ftact_act(e, &obs.obs, &mut out.out)
                    } else {
                        ftact_step(e, &obs.obs, &mut out.out)
                    }
                });
                let (k6, ha) = (info.spatial_tokens as usize * 6, info.horizon as usize * info.action_dim as usize);
                let own = out.out.waypoints == out.wp.as_mut_ptr() && out.out.actions == out.ac.as_mut_ptr();
                if own {
                    if s == FTACT_OK {
                        for (what, v, need) in [("waypoints", &out.wp, k6), ("actions", &out.ac, ha)] {
                            if let Some(bad) = v.iter().take(need).find(|x| !x.is_finite() || **x == SENTINEL) {
                                panic!("{call} succeeded but left {what} with {bad}");
                            }
                        }
                    } else {
                        assert!(out.wp.iter().chain(&out.ac).all(|&x| x == SENTINEL), "{call} failed ({s}: {}) but wrote an output", last_error());
                    }
                }
                (call, s)
            }
            6 => {
                let s = r.u32() as i32;
                // SAFETY: a static string, never NULL
                let t = unsafe { CStr::from_ptr(ftact_status_string(s)) };
                assert!(!t.to_bytes().is_empty(), "ftact_status_string({s}) is empty");
                ("ftact_status_string", FTACT_OK)
            }
            8 => {
                // the text: a typical one or fuzzed bytes, then zeros up to MAX_BUF (so any len
                // up to MAX_BUF may be read; the byte bound, 1024 for the preset, is below it)
                let mut buf: Vec<u8> = match r.u8() % 4 {
                    0 => TEXTS[r.u8() as usize % TEXTS.len()].as_bytes().to_vec(),
                    _ => {
                        let n = usize::from(r.u8() % 64);
                        (0..n).map(|_| r.u8()).collect()
                    }
                };
                let text_len = buf.len();
                buf.resize(MAX_BUF, 0);
                let len = match r.u8() % 8 {
                    0 => match r.u8() % 5 {
                        0 => usize::MAX,
                        1 => isize::MAX as usize,
                        2 => 1 << 40,
                        3 => MAX_BUF + 1,
                        _ => usize::from(r.u16()),
                    },
                    1 => usize::from(r.u8()),
                    _ => text_len,
                };
                let null = r.one_in(16);
                let p = if null { ptr::null() } else { buf.as_ptr().cast::<std::ffi::c_char>() };
                let before = probe_act(e, &info);
                let want = instruction_oracle(null, len, &buf, info.max_instruction_tokens as usize);
                // SAFETY: p is NULL or valid for MAX_BUF bytes; a larger len is past the byte
                // bound, which the library must refuse before reading
                let s = checked("ftact_set_instruction", unsafe { ftact_set_instruction(e, p, len) });
                assert_eq!(s, want, "ftact_set_instruction(len {len}, NULL {null}) gave {s} ({}), the oracle {want}", last_error());
                let msg = if s == FTACT_OK { String::new() } else { last_error() };
                let after = probe_act(e, &info);
                if s == FTACT_OK {
                    assert_eq!(after.0, FTACT_E_NOT_READY, "act right after a new instruction");
                } else {
                    assert!(after == before, "a refused ftact_set_instruction ({msg}) changed what act gives");
                }
                done.push(("ftact_set_instruction", s, msg));
                continue;
            }
            _ => {
                // NULL engine and NULL struct pointers everywhere
                let obs = observation(&mut r, &info);
                let mut out = output(&mut r, &info, &obs);
                // SAFETY: NULL is a documented argument error for each of these
                let s = unsafe {
                    [
                        checked("ftact_plan(NULL engine)", ftact_plan(ptr::null_mut(), &obs.obs)),
                        checked("ftact_act(NULL obs)", ftact_act(e, ptr::null(), &mut out.out)),
                        checked("ftact_step(NULL out)", ftact_step(e, &obs.obs, ptr::null_mut())),
                        checked("ftact_info(NULL)", ftact_info(ptr::null(), ptr::null_mut())),
                    ]
                };
                assert_eq!(s, [FTACT_E_INVALID_ARGUMENT; 4], "a NULL engine, obs, out or info is an invalid argument");
                ("NULL arguments", FTACT_E_INVALID_ARGUMENT)
            }
        };
        done.push((name, s, if s == FTACT_OK { String::new() } else { last_error() }));
    }
    drop(eng);
    done
}
