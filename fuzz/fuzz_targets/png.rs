//! libFuzzer driver of the `png` target; the body is `ftact_fuzz::png_frame::run` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if known_bug(data) {
        return;
    }
    let _ = ftact_fuzz::png_frame::run(data);
});

/// TEMPORARY, until the CLI's png_io hardening (issue 11) is merged: skips the two known PNG
/// bugs being fixed there, so the run can look for new ones: a header declaring a frame that
/// png_io allocates before any limit (a 65 KB file asks for gigabytes: libFuzzer's malloc limit
/// stops the run at once), and a PLTE chunk whose length is not a multiple of 3 (a panic inside
/// the png crate). Remove this filter once png_io refuses both itself.
fn known_bug(data: &[u8]) -> bool {
    let be = |at: usize| data.get(at..at + 4).map(|b| u32::from_be_bytes([b[0], b[1], b[2], b[3]]));
    if data.get(12..16) == Some(b"IHDR") {
        if let (Some(w), Some(h)) = (be(16), be(20)) {
            if u64::from(w) * u64::from(h) > 1 << 26 {
                return true;
            }
        }
    }
    let mut p = 8usize;
    while let (Some(len), Some(ty)) = (be(p), data.get(p + 4..p + 8)) {
        if ty == b"PLTE" && (len % 3 != 0 || len > 768) {
            return true;
        }
        p = p.saturating_add(12).saturating_add(len as usize);
    }
    false
}
