//! The CMake package install.sh writes (lib/cmake/ftact/): examples/c/CMakeLists.txt configured
//! with `find_package(ftact CONFIG REQUIRED)` against the scratch prefix, both controllers built
//! (`controller` on ftact::ftact, `controller_static` on ftact::ftact_static) and run for a few
//! ticks on a random `tiny` model, `ldd` showing libftact.so.1 from the prefix for the one and no
//! libftact.so for the other; then version requests (SameMajorVersion: the crate's major.minor is
//! found, the next major and a newer minor are not) and a copy of the prefix (the package is
//! relocatable) through a small probe project. Without cmake the test is skipped, saying so —
//! except under CI=true, where it fails (.ci/deps installs cmake).

mod common;
use common::*;
use std::path::Path;
use std::process::Command;

fn have_cmake() -> bool {
    let ok = Command::new("cmake").arg("--version").output().map(|o| o.status.success()).unwrap_or(false);
    if !ok {
        assert!(std::env::var("CI").as_deref() != Ok("true"), "CI=true but cmake is not installed (.ci/deps installs it)");
        eprintln!("SKIPPED: cmake not installed (install with: sudo .ci/deps)");
    }
    ok
}

/// `cmake -S src -B build -DCMAKE_PREFIX_PATH=prefix` plus `defs`: whether it configured, and its output.
fn configure(src: &Path, build: &Path, prefix: &Path, defs: &[String]) -> (bool, String) {
    let mut c = Command::new("cmake");
    c.arg("-S").arg(src).arg("-B").arg(build).arg(format!("-DCMAKE_PREFIX_PATH={}", prefix.display())).args(defs);
    let shown = format!("{c:?}");
    let out = c.output().unwrap_or_else(|e| panic!("cannot run {shown}: {e}"));
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("$ {shown}\n{text}");
    (out.status.success(), text)
}

#[test]
fn cmake_package_builds_the_c_example() {
    if !have_cmake() {
        return;
    }
    let d = scratch("cmake");
    let p = prefix();
    let lib = p.join("lib");
    assert!(lib.join("cmake/ftact/ftactConfig.cmake").is_file() && lib.join("cmake/ftact/ftactConfigVersion.cmake").is_file());
    let build = d.join("build");
    let (ok, out) = configure(&repo_dir().join("examples/c"), &build, p, &[]);
    assert!(ok, "examples/c did not configure:\n{out}");
    run(Command::new("cmake").arg("--build").arg(&build).args(["--target", "controller", "controller_static"]));

    let model = tiny_model(&d.join("tiny"));
    for exe in ["controller", "controller_static"] {
        let out = run(Command::new(build.join(exe)).arg(&model).args(["3", "20", "5", "1"]));
        assert!(out.contains("3 ticks:") && out.contains(" 0 errors"), "{exe}: {out}");
    }
    let shared = run(Command::new("ldd").arg(build.join("controller")));
    let want = format!("libftact.so.1 => {}", lib.join("libftact.so.1").display());
    assert!(shared.contains(&want), "controller: no `{want}` in ldd:\n{shared}");
    let stat = run(Command::new("ldd").arg(build.join("controller_static")));
    assert!(!stat.contains("libftact"), "controller_static links libftact dynamically:\n{stat}");
}

#[test]
fn cmake_package_version_and_relocation() {
    if !have_cmake() {
        return;
    }
    let d = scratch("cmake-version");
    // a copy of the installed tree somewhere else: the package must find itself there
    let moved = d.join("moved");
    run(Command::new("cp").arg("-a").arg(prefix()).arg(&moved));
    let probe = d.join("probe");
    std::fs::create_dir_all(&probe).unwrap();
    std::fs::write(
        probe.join("CMakeLists.txt"),
        "cmake_minimum_required(VERSION 3.15...3.31)\n\
         project(ftact_probe LANGUAGES C)\n\
         find_package(ftact ${FTACT_REQUEST} CONFIG REQUIRED)\n\
         find_package(ftact ${FTACT_REQUEST} CONFIG REQUIRED)\n\
         foreach(t ftact::ftact ftact::ftact_static)\n\
         \x20 get_target_property(loc ${t} IMPORTED_LOCATION)\n\
         \x20 get_target_property(inc ${t} INTERFACE_INCLUDE_DIRECTORIES)\n\
         \x20 message(STATUS \"probe: ${t} ${ftact_VERSION} ${loc} ${inc}\")\n\
         endforeach()\n",
    )
    .unwrap();
    let v: Vec<u64> = env!("CARGO_PKG_VERSION").split('.').map(|x| x.parse().unwrap()).collect();
    let cases = [
        (String::new(), true),
        (format!("{}.{}", v[0], v[1]), true),
        (format!("{}.{}.{}", v[0], v[1], v[2]), true),
        (format!("{}.0", v[0] + 1), false),
        ("2.0".to_string(), v[0] == 2),
        (format!("{}.{}", v[0], v[1] + 1), false),
        (format!("{}.{}...<{}.0", v[0], v[1], v[0] + 1), true),
        (format!("{}.0...{}.0", v[0] + 1, v[0] + 2), false),
    ];
    for (i, (req, want)) in cases.iter().enumerate() {
        let (ok, out) = configure(&probe, &d.join(format!("b{i}")), &moved, &[format!("-DFTACT_REQUEST={req}")]);
        assert_eq!(ok, *want, "find_package(ftact {req} CONFIG REQUIRED) against {}:\n{out}", env!("CARGO_PKG_VERSION"));
        if *want {
            let m = moved.display();
            let shared = format!("probe: ftact::ftact {} {m}/lib/libftact.so.1.0 {m}/include", env!("CARGO_PKG_VERSION"));
            let stat = format!("probe: ftact::ftact_static {} {m}/lib/libftact.a {m}/include", env!("CARGO_PKG_VERSION"));
            assert!(out.contains(&shared) && out.contains(&stat), "not found in the moved prefix:\n{out}");
        } else {
            assert!(out.contains("considered but not accepted") && out.contains(&format!("version: {}", env!("CARGO_PKG_VERSION"))), "{out}");
        }
    }
}
