//! Target `safetensors`: one safetensors file (8-byte header length, JSON header, data) opened
//! with `ftact_model::store::open_file`, as `ftact trace` opens its inputs and a single-file
//! model is opened; every accepted tensor is then viewed through the Store's public accessors.

use std::path::PathBuf;

use ftact_model::store::{self, StDType, Store};

use super::Outcome;

fn file() -> &'static PathBuf {
    // one per thread, not per process: the stable replay (tests/fuzz_regressions.rs) runs this
    // body on two test threads at once, and a file rewritten under another thread's map is a SIGBUS
    thread_local!(static F: &'static PathBuf = Box::leak(Box::new(super::scratch_dir("safetensors").join("model.safetensors"))));
    F.with(|p| *p)
}

pub fn run(data: &[u8]) -> Outcome {
    let path = file();
    super::put(path, data);
    let st = store::open_file(path).map_err(|e| e.to_string())?;
    exercise(&st);
    Ok(())
}

/// Every accessor on every tensor an accepted file holds: a view the Store hands out must lie
/// inside the map and have the size its header entry promises.
pub fn exercise(st: &Store) {
    let _ = st.mapped_bytes();
    let order = st.names_in_file_order();
    let names: Vec<String> = st.names().map(str::to_string).collect();
    assert_eq!(order.len(), names.len(), "names_in_file_order and names disagree");
    for name in &names {
        let Some(t) = st.info(name) else { panic!("names() lists `{name}` but info() has no entry") };
        let b = st.bytes(t);
        assert_eq!(b.len(), t.nbytes(), "tensor `{name}`: bytes() and nbytes() disagree");
        if let Some(sz) = elem_size(t.dtype) {
            let elems = t.stored_shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
            assert_eq!(elems.and_then(|n| n.checked_mul(sz)), Some(b.len()), "tensor `{name}`: accepted with a byte range that does not match its shape");
        }
        let _ = st.read_f32(name).map(|r| r.map(|(s, v)| (s.len(), v.len())));
        let _ = st.read_i64(name).map(|r| r.map(|(s, v)| (s.len(), v.len())));
        let _ = st.read_u8(name).map(|r| r.map(|(s, v)| (s.len(), v.len())));
        let shape = t.shape.clone();
        let _ = match shape.as_slice() {
            [n] => st.vec(name, *n).map(|w| w.len).map_err(|e| e.to_string()),
            [r, c] => st.mat(name, *r, *c).map(|w| w.rows).map_err(|e| e.to_string()),
            s => st.mat_nd(name, s).map(|w| w.rows).map_err(|e| e.to_string()),
        };
    }
}

fn elem_size(d: StDType) -> Option<usize> {
    match d {
        StDType::W(w) => Some(w.size()),
        StDType::U8 => Some(1),
        StDType::I32 => Some(4),
        StDType::I64 | StDType::F64 => Some(8),
        StDType::Other => None,
    }
}
