//! The struct_size rule of DESIGN §4 from C (tests/c/test_struct_size.c on a `tiny` model): a
//! caller built against the real header (version 1) and one built against a copy of it whose
//! structs with a struct_size end in extra fields (a future minor version, generated here from
//! include/ftact.h) both work and get the same outputs bit for bit; the library writes nothing
//! past version 1's fields into the bigger structs and reads none of the extra ones; struct
//! sizes below version 1's are refused naming the struct and both sizes; version 1 structs that
//! end at an inaccessible page work. (Smaller sizes and page-end options are also in
//! hostile.rs; the field offsets in layout.rs.)

mod common;
use common::*;
use std::process::Command;

use ftact::{ftact_model_info, ftact_observation, ftact_options, ftact_step_output};

/// The structs of the header that carry a struct_size.
const STRUCTS: [&str; 4] = ["ftact_options", "ftact_model_info", "ftact_observation", "ftact_step_output"];

/// The header `h` with `uint64_t future_field[4];` appended to each struct that has a
/// struct_size (inserted before its closing `} NAME;`).
fn future_header(h: &str) -> String {
    let mut out = String::new();
    let mut in_sized = false;
    let mut found = Vec::new();
    for line in h.lines() {
        if line.starts_with("typedef struct ") && line.trim_end().ends_with('{') {
            in_sized = false;
        }
        if line.trim() == "uint32_t struct_size;" {
            in_sized = true;
        }
        if let Some(name) = line.strip_prefix("} ").and_then(|r| r.strip_suffix(';')) {
            if in_sized {
                out.push_str("  uint64_t future_field[4];\n");
                found.push(name.to_string());
            }
            in_sized = false;
        }
        out.push_str(line);
        out.push('\n');
    }
    found.sort();
    let mut want: Vec<String> = STRUCTS.iter().map(|s| s.to_string()).collect();
    want.sort();
    assert_eq!(found, want, "the structs with a struct_size in ftact.h");
    out
}

#[test]
fn callers_of_version_1_and_of_a_future_header_get_the_same_results() {
    let d = scratch("struct-size");
    let real = std::fs::read_to_string(crate_dir().join("include/ftact.h")).unwrap();
    let fut = d.join("future-include");
    std::fs::create_dir_all(&fut).unwrap();
    std::fs::write(fut.join("ftact.h"), future_header(&real)).unwrap();

    let src = crate_dir().join("tests/c/test_struct_size.c");
    let v1 = compile(std::slice::from_ref(&src), &d.join("test_struct_size_v1"), false, &[]);
    // -I before the installed prefix's: the future copy is the ftact.h that common.h includes
    let inc = format!("-I{}", fut.display());
    let future = compile(std::slice::from_ref(&src), &d.join("test_struct_size_future"), false, &[&inc, "-DFTACT_FUTURE_HEADER"]);

    let model = tiny_model(&d.join("tiny"));
    let sizes = [
        std::mem::size_of::<ftact_options>(),
        std::mem::size_of::<ftact_model_info>(),
        std::mem::size_of::<ftact_observation>(),
        std::mem::size_of::<ftact_step_output>(),
    ];
    let go = |exe: &std::path::Path| {
        let mut c = Command::new(exe);
        c.arg(&model);
        for s in sizes {
            c.arg(s.to_string());
        }
        run(&mut c)
    };
    let (a, b) = (go(&v1), go(&future));
    assert!(a.contains("test_struct_size (v1 header): 0 failed checks"), "{a}");
    assert!(b.contains("test_struct_size (future header): 0 failed checks"), "{b}");
    // the future build really had bigger structs
    assert!(b.contains(&format!("build future: sizeof options {}", sizes[0] + 32)), "{b}");
    let results = |s: &str| s.lines().filter(|l| l.starts_with("result ")).map(str::to_string).collect::<Vec<_>>();
    let (ra, rb) = (results(&a), results(&b));
    assert_eq!(ra.len(), 3, "{a}");
    assert_eq!(ra, rb, "a future-header caller got other results than a version 1 caller");
    // every refusal was checked in both builds
    for out in [&a, &b] {
        assert_eq!(out.lines().filter(|l| l.starts_with("ok   ") && l.contains("refused")).count(), 17, "{out}");
    }
}

#[test]
fn the_future_header_differs_only_by_the_extra_fields() {
    let real = std::fs::read_to_string(crate_dir().join("include/ftact.h")).unwrap();
    let fut = future_header(&real);
    let extra: Vec<&str> = fut.lines().filter(|l| l.contains("future_field")).collect();
    assert_eq!(extra.len(), STRUCTS.len());
    let stripped: String = fut.lines().filter(|l| !l.contains("future_field")).map(|l| format!("{l}\n")).collect();
    assert_eq!(stripped.trim_end(), real.trim_end());
}
