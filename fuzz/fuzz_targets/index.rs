//! libFuzzer driver of the `index` target; the body is `ftact_fuzz::index::run` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = ftact_fuzz::index::run(data);
});
