//! Bodies of ftact's fuzz targets: each takes the fuzzer's bytes, feeds them to one public entry
//! point the way a hostile file or C caller would, and returns `Ok` or the clean error the
//! library gave. A panic, abort, out-of-memory or hang inside is a find.
//!
//! The same functions serve two drivers: the libFuzzer binaries in `fuzz_targets/` (nightly,
//! `cargo +nightly fuzz`, see run.sh) and `tests/fuzz_regressions.rs` in the main workspace,
//! which includes this file by path and replays every committed reproducer under
//! `fuzz/regressions/<target>/` on stable. So nothing here may depend on libFuzzer.
//!
//! Files go to a per-process scratch directory under `std::env::temp_dir()` (run.sh points
//! TMPDIR at a directory of its own on /dev/shm when it exists, so a file write costs a memcpy,
//! and removes it afterwards), or under the directory given to [`set_scratch_base`] first.
//!
//! Submodules name their siblings through `super::`, never `crate::`: included by path, this
//! file is a module of the test crate, not a crate root.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

static BASE: OnceLock<PathBuf> = OnceLock::new();

/// Where the scratch directories go (a test passes its CARGO_TARGET_TMPDIR); only the first
/// call counts, and only before the first body has run.
pub fn set_scratch_base(dir: &Path) {
    let _ = BASE.set(dir.to_path_buf());
}

pub mod abi;
pub mod config;
pub mod index;
pub mod png_frame;
pub mod safetensors;
pub mod tokenizer;
pub mod torch_zip;

/// A fresh directory of this process for `target`'s files, created exclusively (an existing
/// entry of the same name is never reused or removed: the next suffix is tried).
pub fn scratch_dir(target: &str) -> PathBuf {
    let base = BASE.get_or_init(std::env::temp_dir);
    if let Err(e) = std::fs::create_dir_all(base) {
        panic!("cannot create the fuzz scratch base {}: {e}", base.display());
    }
    for i in 0u32.. {
        let d = base.join(format!("ftact-fuzz-{target}-{}-{i}", std::process::id()));
        match std::fs::create_dir(&d) {
            Ok(()) => return d,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => panic!("cannot create the fuzz scratch directory {}: {e}", d.display()),
        }
    }
    unreachable!("u32 suffixes exhausted")
}

/// Writes a scratch file (the harness's own file: failing to write it is not a find).
pub fn put(path: &Path, bytes: &[u8]) {
    if let Err(e) = std::fs::write(path, bytes) {
        panic!("fuzz harness: cannot write {}: {e}", path.display());
    }
}

/// Splits at the first `sep`: (before, after); all of `data` and nothing when there is none.
pub fn split_at_byte(data: &[u8], sep: u8) -> (&[u8], &[u8]) {
    match data.iter().position(|&b| b == sep) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, &[]),
    }
}

/// A result as the bodies return it: the library's error, rendered (rendering is exercised too).
pub type Outcome = Result<(), String>;
