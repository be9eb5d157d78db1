//! libFuzzer driver of the `config` target; the body is `ftact_fuzz::config::run` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = ftact_fuzz::config::run(data);
});
