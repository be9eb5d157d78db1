//! tests/c/test_dual_rate.c (pthreads, through the C ABI): plans beside acts give one of the two
//! plans' results bit for bit with plan_seq never decreasing, and acts keep completing while a
//! plan is parked at each stage by the test hook (`ftact_test_park_plan`, feature test-hooks);
//! on the CPU and on the wgpu backend (llvmpipe in CI; skipped, saying so, without an adapter
//! unless FTACT_REQUIRE_GPU=1).

mod common;
use common::*;
use std::process::Command;

#[test]
fn plan_beside_act_through_the_c_abi() {
    dual_rate("dual", None);
}

#[test]
fn plan_beside_act_on_the_wgpu_backend() {
    if !gpu_available() {
        return;
    }
    dual_rate("dual-wgpu", Some("wgpu"));
}

fn dual_rate(dir: &str, backend: Option<&str>) {
    let d = scratch(dir);
    let exe = compile(&[crate_dir().join("tests/c/test_dual_rate.c")], &d.join("test_dual_rate"), false, &[]);
    for name in [FIXTURES[0], FIXTURES[1]] {
        let ex = d.join(format!("fx-{name}"));
        export_fixture(name, &ex);
        let mut c = Command::new(&exe);
        c.arg(fixture(name).join("model")).arg(&ex);
        if let Some(b) = backend {
            c.env("FTACT_TEST_BACKEND", b);
        }
        let out = run(&mut c);
        assert!(out.contains("test_dual_rate: 0 failed checks"), "{out}");
    }
}
