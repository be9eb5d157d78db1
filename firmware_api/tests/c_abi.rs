//! The C test program tests/c/test_abi.c, built against the installed header and library:
//! every fixture through ftact_step from raw frames against the float64 reference (and the
//! pixel formats, padded strides, seeded noise), the misuse cases on the first fixture (among
//! them text instructions without tokenizer.json), instructions as text on a `tiny` model with
//! the preset's tokenizer.json (`test_abi --text`), and the
//! same program linked statically (pkg-config --static, Libs.private), and the reference checks
//! again with `FTACT_BACKEND_WGPU` (on Mesa's llvmpipe in CI; skipped, saying so, where there is
//! no adapter unless FTACT_REQUIRE_GPU=1).

mod common;
use common::*;
use std::process::Command;

#[test]
fn c_program_matches_the_reference_and_refuses_misuse() {
    let d = scratch("abi");
    let exe = compile(&[crate_dir().join("tests/c/test_abi.c")], &d.join("test_abi"), false, &[]);
    let corrupt = corrupt_model(&d.join("corrupt"));
    let missing = d.join("no-such-model");
    for (i, name) in FIXTURES.iter().enumerate() {
        let ex = d.join(format!("fx-{name}"));
        export_fixture(name, &ex);
        let mut c = Command::new(&exe);
        c.arg(fixture(name).join("model")).arg(&ex);
        if i == 0 {
            c.arg(&corrupt).arg(&missing);
        }
        let out = run(&mut c);
        assert!(out.contains("test_abi (cpu backend): 0 failed checks"), "{out}");
    }
}

#[test]
fn c_program_sets_instructions_as_text() {
    let d = scratch("abi-text");
    let exe = compile(&[crate_dir().join("tests/c/test_abi.c")], &d.join("test_abi"), false, &[]);
    let m = text_model(&d.join("tiny"));
    // ASCII, digits and an apostrophe, CJK, text NFC changes (e + combining acute), a tab
    let texts = ["pick up the red block", "don't move 25 cm", "拿起", "cafe\u{301} cup", "go\tnow"];
    let td = export_texts(&d.join("texts"), &texts);
    let out = run(Command::new(&exe).arg("--text").arg(&m).arg(&td));
    assert!(out.contains(&format!("test_abi --text: {} texts, 0 failed checks", texts.len())), "{out}");
}

#[test]
fn c_program_linked_statically() {
    let d = scratch("abi-static");
    let exe = compile(&[crate_dir().join("tests/c/test_abi.c")], &d.join("test_abi_static"), true, &[]);
    // no libftact.so among the needed libraries
    let dyns = run(Command::new("readelf").arg("-d").arg(&exe));
    assert!(!dyns.contains("libftact"), "the static build needs libftact.so:\n{dyns}");
    let ex = d.join("fx");
    export_fixture(FIXTURES[1], &ex);
    let out = run(Command::new(&exe).arg(fixture(FIXTURES[1]).join("model")).arg(&ex));
    assert!(out.contains("test_abi (cpu backend): 0 failed checks"), "{out}");
}

#[test]
fn c_program_on_the_wgpu_backend() {
    if !gpu_available() {
        return;
    }
    let d = scratch("abi-wgpu");
    let exe = compile(&[crate_dir().join("tests/c/test_abi.c")], &d.join("test_abi"), false, &[]);
    for name in FIXTURES {
        let ex = d.join(format!("fx-{name}"));
        export_fixture(name, &ex);
        let out = run(Command::new(&exe).arg(fixture(name).join("model")).arg(&ex).env("FTACT_TEST_BACKEND", "wgpu"));
        assert!(out.contains("test_abi (wgpu backend): 0 failed checks"), "{name}:\n{out}");
        eprintln!("{name} (wgpu): {}", out.lines().find(|l| l.contains("rel L2")).unwrap_or(""));
    }
}
