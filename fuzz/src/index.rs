//! Target `index`: a sharded model directory as Hugging Face writes it —
//! `model.safetensors.index.json` (`weight_map`: tensor name -> shard file) and two shards —
//! opened with `ftact_model::store::open_dir`, then every tensor viewed as in the
//! `safetensors` target.
//!
//! Input layout: the index JSON, a NUL byte, a u32 little-endian length L, L bytes of
//! `model-00001-of-00002.safetensors`, and the rest is `model-00002-of-00002.safetensors`
//! (a short or missing part is an empty file; L is clamped to what is there).

use std::path::PathBuf;

use ftact_model::store;

use super::Outcome;

pub const SHARDS: [&str; 2] = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"];
pub const INDEX: &str = "model.safetensors.index.json";

fn dir() -> &'static PathBuf {
    // one per thread, not per process: the stable replay (tests/fuzz_regressions.rs) runs this
    // body on two test threads at once, and a file rewritten under another thread's map is a SIGBUS
    thread_local!(static D: &'static PathBuf = Box::leak(Box::new(super::scratch_dir("index"))));
    D.with(|p| *p)
}

/// The three files of one input (the seed builder writes inputs with [`join`]).
pub fn split(data: &[u8]) -> (&[u8], &[u8], &[u8]) {
    let (index, rest) = super::split_at_byte(data, 0);
    let (len, rest) = match rest {
        [a, b, c, d, rest @ ..] => (u32::from_le_bytes([*a, *b, *c, *d]) as usize, rest),
        _ => (0, rest),
    };
    let len = len.min(rest.len());
    (index, &rest[..len], &rest[len..])
}

/// The inverse of [`split`].
pub fn join(index: &[u8], a: &[u8], b: &[u8]) -> Vec<u8> {
    let mut v = Vec::with_capacity(index.len() + 5 + a.len() + b.len());
    v.extend_from_slice(index);
    v.push(0);
    v.extend_from_slice(&u32::try_from(a.len()).unwrap_or(u32::MAX).to_le_bytes());
    v.extend_from_slice(a);
    v.extend_from_slice(b);
    v
}

pub fn run(data: &[u8]) -> Outcome {
    let d = dir();
    let (index, a, b) = split(data);
    super::put(&d.join(INDEX), index);
    super::put(&d.join(SHARDS[0]), a);
    super::put(&d.join(SHARDS[1]), b);
    let st = store::open_dir(d).map_err(|e| e.to_string())?;
    super::safetensors::exercise(&st);
    Ok(())
}
