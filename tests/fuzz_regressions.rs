//! Fuzz finds as regression tests, on stable: every committed reproducer under
//! `fuzz/regressions/<target>/` and every seed under `fuzz/corpus/<target>/` is replayed through
//! the fuzz target's own body (`fuzz/src/<target>.rs`, included by path: the same function
//! libFuzzer calls), which must return Ok or a clean error — a panic is a failure naming the
//! file and the panic's message. (An abort or a stack overflow ends the test binary; that is a
//! failure too, with the file name printed just before.)
//!
//! A find that is not fixed yet on this branch gets its own `#[ignore = "fix pending: ..."]`
//! test below and is listed in PENDING so the directory replay skips it; when the fix lands,
//! remove both.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

#[allow(dead_code)]
#[path = "../fuzz/src/lib.rs"]
mod ftact_fuzz;

/// Reproducers whose fix is pending (target/file), replayed only by their ignored tests.
const PENDING: &[&str] = &[];

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn init() {
    ftact_fuzz::set_scratch_base(&PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("fuzz-regressions-{}", std::process::id())));
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut v: Vec<PathBuf> = rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file()).collect();
    v.sort();
    v
}

/// Runs `body` on one file; Err(description) if it panicked.
fn replay_one(body: fn(&[u8]) -> ftact_fuzz::Outcome, path: &Path) -> Result<(), String> {
    let data = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    eprintln!("replaying {} ({} bytes)", path.display(), data.len());
    match catch_unwind(AssertUnwindSafe(|| body(&data))) {
        Ok(_) => Ok(()),
        Err(p) => {
            let msg = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default();
            Err(format!("{}: panicked: {msg}", path.display()))
        }
    }
}

/// Replays the target's reproducers and seeds (minus PENDING); fails listing every file that
/// panicked. Returns how many files were replayed.
fn replay(target: &str, body: fn(&[u8]) -> ftact_fuzz::Outcome) -> usize {
    init();
    let fuzz = repo().join("fuzz");
    let mut all = files(&fuzz.join("regressions").join(target));
    let seeds = files(&fuzz.join("corpus").join(target));
    assert!(!seeds.is_empty(), "no seeds under fuzz/corpus/{target}/ (run python3 fuzz/seeds.py)");
    all.extend(seeds);
    let pending = |p: &Path| PENDING.iter().any(|q| p.ends_with(q));
    let bad: Vec<String> = all.iter().filter(|p| !pending(p)).filter_map(|p| replay_one(body, p).err()).collect();
    assert!(bad.is_empty(), "{} of {} inputs of target `{target}` panicked:\n{}", bad.len(), all.len(), bad.join("\n"));
    all.len()
}

#[test]
fn safetensors() {
    replay("safetensors", ftact_fuzz::safetensors::run);
}

#[test]
fn index() {
    replay("index", ftact_fuzz::index::run);
}

#[test]
fn config() {
    replay("config", ftact_fuzz::config::run);
}

#[test]
fn torch_zip() {
    replay("torch_zip", ftact_fuzz::torch_zip::run);
}

#[test]
fn png() {
    replay("png", ftact_fuzz::png_frame::run);
}

#[test]
fn abi() {
    replay("abi", ftact_fuzz::abi::run);
}

#[test]
fn tokenizer() {
    replay("tokenizer", ftact_fuzz::tokenizer::run);
}

/// The seeds are accepted inputs, not just survivable ones: a body that rejects every valid
/// seed (a broken harness) would make the fuzzing worthless without any test failing.
#[test]
fn valid_seeds_are_accepted() {
    init();
    let c = repo().join("fuzz/corpus");
    let ok = |target: &str, body: fn(&[u8]) -> ftact_fuzz::Outcome, name: &str| {
        let p = c.join(target).join(name);
        let data = std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        if let Err(e) = body(&data) {
            panic!("seed {} is refused: {e}", p.display());
        }
    };
    ok("safetensors", ftact_fuzz::safetensors::run, "all_dtypes");
    ok("safetensors", ftact_fuzz::safetensors::run, "q8_0_golden");
    ok("index", ftact_fuzz::index::run, "two_shards");
    ok("index", ftact_fuzz::index::run, "fixture_names");
    ok("config", ftact_fuzz::config::run, "preset_tiny");
    ok("config", ftact_fuzz::config::run, "preset_3b");
    ok("torch_zip", ftact_fuzz::torch_zip::run, "torch_f32");
    ok("torch_zip", ftact_fuzz::torch_zip::run, "one_f32");
    ok("torch_zip", ftact_fuzz::torch_zip::run, "bf16_proto4");
    ok("png", ftact_fuzz::png_frame::run, "rgb8_56");
    ok("png", ftact_fuzz::png_frame::run, "palette8_17x9_adam7");
    ok("png", ftact_fuzz::png_frame::run, "gray4_3x3_adam7");
    for s in ["json_tiny_preset", "json_minimal", "json_pairs", "json_ignore_merges", "json_no_nfc", "text_not_nfc"] {
        ok("tokenizer", ftact_fuzz::tokenizer::run, s);
    }
    // the abi seeds' trailing calls may run out of bytes (and be refused): their first calls succeed
    let calls = |name: &str| {
        let v = ftact_fuzz::abi::calls(&std::fs::read(c.join("abi").join(name)).unwrap());
        v.into_iter().map(|(c, s, m)| (c, s, if m.is_empty() { m } else { format!("({m})") })).collect::<Vec<_>>()
    };
    let ok = |c: &'static str| (c, ftact::FTACT_OK, String::new());
    assert_eq!(calls("step")[..2], [ok("ftact_set_instruction_ids"), ok("ftact_step")], "seed abi/step");
    assert_eq!(calls("plan_then_act")[..3], [ok("ftact_set_instruction_ids"), ok("ftact_plan"), ok("ftact_act")], "seed abi/plan_then_act");
    assert_eq!(calls("text_plan_act")[..3], [ok("ftact_set_instruction"), ok("ftact_plan"), ok("ftact_act")], "seed abi/text_plan_act");
    let (c0, s0, _) = calls("act_not_ready").swap_remove(0);
    assert_eq!((c0, s0), ("ftact_act", ftact::FTACT_E_NOT_READY), "seed abi/act_not_ready");
}

/// Find (fuzz `png`, 96 bytes, a known issue-11 case): an IHDR of 4 x 4294967153 16-bit grey
/// makes png_io allocate the whole output buffer (17 GB) before any size limit; libFuzzer stops
/// at `malloc(17179868612)`. png_io now refuses it from the header, before decoding.
#[test]
fn png_oom_huge_ihdr() {
    init();
    let f = repo().join("fuzz/regressions/png/oom-ihdr-4x4294967153-gray16.png");
    if let Err(e) = replay_one(ftact_fuzz::png_frame::run, &f) {
        panic!("{e}");
    }
}

/// Find (while writing the `png` target; fixed in src/png_io.rs by clamping): the demo overlay,
/// `draw_waypoints`, with waypoints far outside the frame or infinite — which a waypoint head
/// with `"output": "identity"` can produce — casts them saturating to i64, and `line` then steps
/// through the whole i64 range (a hang), while `b.0 - a.0` and `cx + x` overflow for ±1e30 (a
/// panic with overflow checks on). Clamping the coordinates to a margin around the frame before
/// drawing fixes both.
#[test]
fn draw_waypoints_far_outside() {
    use ftact_fuzz::png_frame::png_io::{draw_waypoints, Rgb};
    let far = [1e30f32, -1e30, f32::INFINITY, f32::NEG_INFINITY, 1e10, -1e10, f32::MAX, f32::MIN];
    for (i, &a) in far.iter().enumerate() {
        for &b in &far[i..] {
            let mut img = Rgb { width: 56, height: 40, data: vec![0u8; 56 * 40 * 3] };
            let wp = [0.5, 0.5, a, b, b, a, a, 0.5, 0.5, b, 0.1, 0.9];
            let r = catch_unwind(AssertUnwindSafe(|| draw_waypoints(&mut img, &wp)));
            assert!(r.is_ok(), "draw_waypoints panicked on waypoints {wp:?}");
            assert_eq!(img.data.len(), 56 * 40 * 3);
        }
    }
}
