//! libFuzzer driver of the `png` target; the body is `ftact_fuzz::png_frame::run` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = ftact_fuzz::png_frame::run(data);
});
