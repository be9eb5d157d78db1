//! The CPU-only library: firmware_api built without its `wgpu` feature
//! (`cargo build --release -p firmware_api --no-default-features`, here with `--features
//! test-hooks` so that tests/c/test_abi.c links; the hooks add no dependency) into a target dir
//! of its own under CARGO_TARGET_TMPDIR, so the main build's libftact.so is left alone.
//!
//! wgpu opens its GPU stacks with dlopen (`libvulkan.so.1`, `libEGL.so`), so `ldd` lists no
//! Vulkan loader for either build; what tells them apart is the loader's name and wgpu-hal's
//! code in the binary. The default library has them (checked, so the scan is shown to work); the
//! CPU-only one must have neither, and must pass the C tests on the CPU backend and refuse
//! FTACT_BACKEND_WGPU with FTACT_E_BACKEND and a message that says why.

mod common;
use common::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Instant;

/// What a build with the GPU stack has and the CPU-only one must not.
const GPU_NEEDLES: &[&str] = &["libvulkan.so", "vkGetInstanceProcAddr", "libEGL.so", "wgpu_hal"];

/// The folder with the CPU-only libftact.so / libftact.a (built once per test binary).
fn cpu_only_build() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let target = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("cpu-only-target");
        let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
        let t0 = Instant::now();
        run(Command::new(cargo)
            .current_dir(repo_dir())
            .env_remove("CARGO_TARGET_DIR")
            .args(["build", "--release", "--offline", "-p", "firmware_api", "--no-default-features", "--features", "test-hooks", "--target-dir"])
            .arg(&target));
        eprintln!("CPU-only build: {:.1} s", t0.elapsed().as_secs_f64());
        target.join("release")
    })
}

/// The needles found in a file's bytes.
fn gpu_strings(path: &Path) -> Vec<&'static str> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    GPU_NEEDLES.iter().copied().filter(|n| bytes.windows(n.len()).any(|w| w == n.as_bytes())).collect()
}

#[test]
fn the_cpu_only_library_has_no_gpu_stack() {
    let cpu = cpu_only_build().join("libftact.so");
    let needed = run(Command::new("readelf").arg("-d").arg(&cpu));
    let needed: Vec<&str> = needed.lines().filter(|l| l.contains("(NEEDED)")).collect();
    assert!(!needed.is_empty(), "no NEEDED entries read from {}", cpu.display());
    for l in &needed {
        assert!(!["vulkan", "EGL", "libGL", "wgpu"].iter().any(|n| l.contains(n)), "{} needs a GPU library:\n{}", cpu.display(), needed.join("\n"));
    }
    let ldd = run(Command::new("ldd").arg(&cpu));
    assert!(!ldd.contains("vulkan"), "ldd {}:\n{ldd}", cpu.display());
    let found = gpu_strings(&cpu);
    assert!(found.is_empty(), "{} has {found:?}: the GPU stack is linked in", cpu.display());
    // The default library (this test build's, with wgpu) for contrast: dlopen, so no NEEDED
    // entry either, but the loader's name and wgpu-hal are there.
    let gpu = build_dir().join("libftact.so");
    let found = gpu_strings(&gpu);
    assert!(found.contains(&"libvulkan.so") && found.contains(&"wgpu_hal"), "{} (default features) has only {found:?}", gpu.display());
    let sizes = [&cpu, &gpu].map(|p| std::fs::metadata(p).unwrap().len() / 1024);
    eprintln!("NEEDED of the CPU-only library:\n{}\nlibftact.so: CPU-only {} KiB, default {} KiB", needed.join("\n"), sizes[0], sizes[1]);
}

/// Compiles C sources against the CPU-only library (installed into its own prefix).
fn compile_cpu_only(d: &Path, srcs: &[PathBuf], out: &Path) -> PathBuf {
    let p = d.join("prefix");
    if !p.join("lib/libftact.so").exists() {
        run(Command::new("sh").arg(crate_dir().join("install.sh")).arg(&p).arg(cpu_only_build()));
    }
    let lib = p.join("lib");
    let mut c = Command::new("gcc");
    c.args(["-std=c11", "-O1", "-g", "-Wall", "-Wextra", "-Werror", "-D_GNU_SOURCE"]);
    c.arg(format!("-I{}", crate_dir().join("tests/c").display())).arg(format!("-I{}", p.join("include").display()));
    c.args(srcs).arg("-o").arg(out);
    c.arg(format!("-L{}", lib.display())).arg("-lftact").arg(format!("-Wl,-rpath,{}", lib.display()));
    c.args(["-lpthread", "-lm"]);
    run(&mut c);
    out.to_path_buf()
}

const NO_WGPU_C: &str = r#"#include <stdio.h>
#include <string.h>
#include "ftact.h"
int main(int argc, char **argv) {
    if (argc != 2) return 2;
    ftact_options op;
    ftact_options_init(&op);
    op.backend = FTACT_BACKEND_WGPU;
    ftact_engine *e = NULL;
    int32_t st = ftact_open(argv[1], &op, &e);
    printf("FTACT_BACKEND_WGPU: status %d (%s): %s\n", st, ftact_status_string(st), ftact_last_error(NULL));
    if (e != NULL) ftact_close(e);
    op.backend = FTACT_BACKEND_CPU;
    int32_t cpu = ftact_open(argv[1], &op, &e);
    printf("FTACT_BACKEND_CPU: status %d (%s)\n", cpu, ftact_status_string(cpu));
    if (cpu == FTACT_OK) ftact_close(e);
    return st == FTACT_E_BACKEND && cpu == FTACT_OK ? 0 : 1;
}
"#;

#[test]
fn c_programs_pass_on_the_cpu_only_library() {
    let d = scratch("cpu-only");
    let exe = compile_cpu_only(&d, &[crate_dir().join("tests/c/test_abi.c")], &d.join("test_abi"));
    // the reference checks and the misuse cases (FTACT_BACKEND_WGPU among them: FTACT_E_BACKEND)
    let ex = d.join("fx");
    export_fixture(FIXTURES[0], &ex);
    let out = run(Command::new(&exe).arg(fixture(FIXTURES[0]).join("model")).arg(&ex).arg(corrupt_model(&d.join("corrupt"))).arg(d.join("no-such-model")));
    assert!(out.contains("test_abi (cpu backend): 0 failed checks"), "{out}");
    // text instructions on the tiny model
    let m = text_model(&d.join("tiny"));
    let td = export_texts(&d.join("texts"), &["pick up the red block", "拿起"]);
    let out = run(Command::new(&exe).arg("--text").arg(&m).arg(&td));
    assert!(out.contains("test_abi --text: 2 texts, 0 failed checks"), "{out}");
    // FTACT_BACKEND_WGPU is refused, saying that this build has no wgpu backend
    std::fs::write(d.join("no_wgpu.c"), NO_WGPU_C).unwrap();
    let exe = compile_cpu_only(&d, &[d.join("no_wgpu.c")], &d.join("no_wgpu"));
    let out = run(Command::new(&exe).arg(&m));
    assert!(out.contains("status -7 (backend not available)") && out.contains("without the `wgpu` feature"), "{out}");
}
