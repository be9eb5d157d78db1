//! libFuzzer driver of the `safetensors` target; the body is `ftact_fuzz::safetensors::run` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = ftact_fuzz::safetensors::run(data);
});
