//! tests/c/test_alloc.c: with malloc & co. interposed by the program itself, no heap call happens
//! in the whole process during plans beside acts and steps after the first.

mod common;
use common::*;
use std::process::Command;

#[test]
fn no_heap_calls_after_the_first_step() {
    let d = scratch("alloc");
    let exe = compile(
        &[crate_dir().join("tests/c/test_alloc.c")],
        &d.join("test_alloc"),
        false,
        &[],
    );
    for name in [FIXTURES[0], FIXTURES[1]] {
        let out = run(Command::new(&exe).arg(fixture(name).join("model")));
        assert!(out.contains("test_alloc: 0 failed checks"), "{out}");
    }
}
