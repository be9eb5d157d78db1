//! libFuzzer driver of the `abi` target; the body is `ftact_fuzz::abi::run` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = ftact_fuzz::abi::run(data);
});
