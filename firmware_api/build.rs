//! Versioned SONAME for the shared library (libftact.so.1: the ABI major version).
//! Only `ftact_*` functions are exported: rustc's own version script for a cdylib keeps exactly
//! the `#[no_mangle] pub extern "C"` items, which are all named ftact_* (tests/symbols.rs checks).
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let os = std::env::var("CARGO_CFG_TARGET_OS").unwrap_or_default();
    if os == "linux" || os == "android" || os.ends_with("bsd") {
        println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libftact.so.1");
    }
}
