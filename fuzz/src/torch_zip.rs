//! Target `torch_zip`: a `pytorch_model.bin` (torch.save's zip archive with a pickled
//! state_dict) read by `ftact_offline::torch_zip::TorchCheckpoint::open`, as `ftact import-rdt`
//! reads RDT checkpoints; every tensor it returns is then borrowed from the map.

use std::path::PathBuf;

use ftact_offline::torch_zip::TorchCheckpoint;

use super::Outcome;

fn file() -> &'static PathBuf {
    // one per thread, not per process: the stable replay (tests/fuzz_regressions.rs) runs this
    // body on two test threads at once, and a file rewritten under another thread's map is a SIGBUS
    thread_local!(static F: &'static PathBuf = Box::leak(Box::new(super::scratch_dir("torch_zip").join("pytorch_model.bin"))));
    F.with(|p| *p)
}

pub fn run(data: &[u8]) -> Outcome {
    let path = file();
    super::put(path, data);
    let ck = TorchCheckpoint::open(path).map_err(|e| e.to_string())?;
    for t in &ck.tensors {
        let b = ck.bytes(t);
        let elem = match t.dtype {
            "F32" => 4,
            _ => 2,
        };
        let elems = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        assert_eq!(elems.and_then(|n| n.checked_mul(elem)), Some(b.len()), "tensor `{}` {:?} {}: accepted with {} bytes", t.name, t.shape, t.dtype, b.len());
    }
    Ok(())
}
