//! examples/c/controller.c and examples/cpp/ (ftact::Engine) compiled with the system's gcc/g++
//! against the installed library and run for a few ticks on a random `tiny` model; the C
//! controller also under valgrind (no errors, nothing definitely lost) when valgrind is installed.
//! The shared-library runs give the model the tiny tokenizer.json (instructions as text), the
//! static one does not (the controller falls back to token ids).

mod common;
use common::*;
use std::process::Command;

#[test]
fn c_controller_runs() {
    let d = scratch("controller");
    let model = tiny_model(&d.join("tiny"));
    std::fs::copy(tiny_tokenizer_json(), model.join("tokenizer.json")).unwrap();
    let exe = compile(&[repo_dir().join("examples/c/controller.c")], &d.join("controller"), false, &[]);
    let out = run(Command::new(&exe).arg(&model).args(["12", "20", "5", "2"]));
    assert!(out.contains("12 ticks:") && out.contains(" 0 errors"), "{out}");
    assert!(out.contains("instruction: \"pick up the red block\""), "{out}");
    assert!(out.contains("plan_seq"), "{out}");
    if have_valgrind() {
        let out = run(Command::new("valgrind")
            .args(["--error-exitcode=1", "--leak-check=full", "--errors-for-leak-kinds=definite", "--quiet"])
            .arg(&exe)
            .arg(&model)
            .args(["4", "5", "2", "1"]));
        assert!(out.contains("4 ticks:"), "{out}");
    } else {
        eprintln!("valgrind not installed: the valgrind run of the controller is skipped");
    }
}

#[test]
fn c_controller_linked_statically() {
    let d = scratch("controller-static");
    let model = tiny_model(&d.join("tiny"));
    let exe = compile(&[repo_dir().join("examples/c/controller.c")], &d.join("controller"), true, &[]);
    let out = run(Command::new(&exe).arg(&model).args(["3", "20", "5", "1"]));
    assert!(out.contains("3 ticks:") && out.contains(" 0 errors"), "{out}");
    assert!(out.contains("instruction: token ids"), "{out}");
}

#[test]
fn cpp_example_runs() {
    let d = scratch("cpp");
    let model = tiny_model(&d.join("tiny"));
    std::fs::copy(tiny_tokenizer_json(), model.join("tokenizer.json")).unwrap();
    let inc = format!("-I{}", repo_dir().join("examples/cpp").display());
    let exe = compile(&[repo_dir().join("examples/cpp/example.cpp")], &d.join("example"), false, &[&inc]);
    let out = run(Command::new(&exe).arg(&model).arg("6"));
    assert!(out.contains("example: ok") && out.contains("instruction: text"), "{out}");
}
