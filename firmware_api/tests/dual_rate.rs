//! tests/c/test_dual_rate.c (pthreads, through the C ABI): plans beside acts give one of the two
//! plans' results bit for bit with plan_seq never decreasing, and acts keep completing while a
//! plan is parked at each stage by the test hook (`ftact_test_park_plan`, feature test-hooks).

mod common;
use common::*;
use std::process::Command;

#[test]
fn plan_beside_act_through_the_c_abi() {
    let d = scratch("dual");
    let exe = compile(
        &[crate_dir().join("tests/c/test_dual_rate.c")],
        &d.join("test_dual_rate"),
        false,
        &[],
    );
    for name in [FIXTURES[0], FIXTURES[1]] {
        let ex = d.join(format!("fx-{name}"));
        export_fixture(name, &ex);
        let out = run(Command::new(&exe).arg(fixture(name).join("model")).arg(&ex));
        assert!(out.contains("test_dual_rate: 0 failed checks"), "{out}");
    }
}
