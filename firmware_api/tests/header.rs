//! The committed header is what the pinned cbindgen makes of src/lib.rs and cbindgen.toml.
//! `FTACT_UPDATE_HEADER=1 cargo test -p firmware_api --test header` rewrites it.

use std::path::Path;

#[test]
fn committed_header_is_fresh() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let mut fresh = Vec::new();
    cbindgen::Builder::new().with_config(cfg).with_src(crate_dir.join("src/lib.rs")).generate().expect("cbindgen").write(&mut fresh);
    let fresh = String::from_utf8(fresh).unwrap();
    let path = crate_dir.join("include/ftact.h");
    if std::env::var_os("FTACT_UPDATE_HEADER").is_some() {
        std::fs::write(&path, &fresh).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == fresh,
        "firmware_api/include/ftact.h is stale: run `FTACT_UPDATE_HEADER=1 cargo test -p firmware_api --test header` \
         and commit it\n--- fresh ---\n{fresh}"
    );
    for name in ["ftact_test_park_plan", "ftact_test_release", "ftact_test_instruction_ids"] {
        assert!(!fresh.contains(name), "test hook {name} leaked into the public header");
    }
}
