//! libFuzzer driver of the `torch_zip` target; the body is `ftact_fuzz::torch_zip::run` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = ftact_fuzz::torch_zip::run(data);
});
