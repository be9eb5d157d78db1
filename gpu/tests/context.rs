//! GPU context checks: adapter discovery (fail under FTACT_REQUIRE_GPU=1, skip otherwise), limits, and
//! the refusals of bad uploads and shapes.

mod common;

use ftact_gpu::{GpuError, WType};

#[test]
fn context_opens_and_reports() {
    let Some(ctx) = common::ctx() else { return };
    let r = ctx.report();
    assert!(!r.name.is_empty());
    assert!(r.pipelines >= 30, "{r}");
    println!("adapter: {r}");
}

#[test]
fn shape_errors_are_reported() {
    let Some(ctx) = common::ctx() else { return };
    // wrong byte count
    let e = ctx.upload_weight("w", &[0u8; 10], WType::F32, 2, 2).unwrap_err();
    assert!(matches!(&e, GpuError::Shape { expected, found, .. } if expected == "16" && found == "10"), "{e}");
    // q8_0: ceil(k / 32) blocks of 34 bytes per row
    assert!(ctx.upload_weight("w", &[0u8; 34], WType::Q8_0, 1, 16).is_ok());
    assert!(ctx.upload_weight("w", &[0u8; 34], WType::Q8_0, 1, 33).is_err());
    let w = ctx.upload_weight("w", &[0u8; 4 * 6], WType::F32, 2, 3).unwrap();
    let x = ctx.tensor("x", 5).unwrap();
    let y = ctx.tensor("y", 4).unwrap();
    // x needs m * k = 6
    let e = ctx.matmul_op(&w, &x, &y, 2).unwrap_err();
    assert!(e.to_string().contains("x [m, k]"), "{e}");
}

#[test]
fn weight_types_without_a_kernel_are_refused_at_upload() {
    let Some(ctx) = common::ctx() else { return };
    // vectors (norm weights, biases) are element formats: q8_0 has no vector kernel
    let e = ctx.upload_vector("ln.bias", &[0u8; 34], WType::Q8_0, 32).unwrap_err();
    match &e {
        GpuError::WeightType { what, found, supported } => {
            assert!(what.contains("ln.bias") && what.contains("vector"), "{e}");
            assert_eq!((*found, *supported), (WType::Q8_0, &[WType::F32, WType::F16, WType::BF16][..]));
        }
        _ => panic!("not a WeightType error: {e}"),
    }
    assert_eq!(e.to_string(), "GPU weight `ln.bias` (vector): weight type Q8_0 has no GPU kernel (supported: F32, F16, BF16)");
    assert!(std::error::Error::source(&e).is_none());
    // every type has a matrix kernel; a one-row q8_0 matrix is still not a norm weight
    for t in [WType::F32, WType::F16, WType::BF16, WType::Q8_0] {
        assert!(ctx.upload_weight("w", &vec![0u8; t.mat_bytes(2, 32).unwrap()], t, 2, 32).is_ok(), "{t}");
    }
    let q = ctx.upload_weight("q", &[0u8; 34], WType::Q8_0, 1, 32).unwrap();
    let (x, out) = (ctx.tensor("x", 32).unwrap(), ctx.tensor("out", 32).unwrap());
    let e = ctx.rmsnorm_op(&x, &q, 1e-6, &out, 1).unwrap_err();
    assert!(e.to_string().contains("F32/F16/BF16 vector") && e.to_string().contains("Q8_0 [1, 32]"), "{e}");
}

/// The context's creation writes nothing to stderr, even where the GPU stack would (Mesa's
/// device-select layer prints `XDG_RUNTIME_DIR` errors through libwayland when the variable is
/// unset): a child process (this test binary, running `quiet_child`) creates a context and
/// runs an op with XDG_RUNTIME_DIR removed, and its stderr must be empty.
#[test]
fn context_creation_is_silent_on_stderr() {
    if common::ctx().is_none() {
        return;
    }
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "quiet_child", "--nocapture", "--test-threads=1"])
        .env("FTACT_QUIET_CHILD", "1")
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("WAYLAND_DISPLAY")
        .output()
        .unwrap();
    let (so, se) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("child stdout:\n{so}");
    assert!(out.status.success(), "child failed ({}):\n{so}\n{se}", out.status);
    assert!(so.contains("quiet child: context created"), "the child did not run:\n{so}");
    assert!(se.is_empty(), "creating a GPU context wrote to stderr:\n{se}");
}

/// The child of `context_creation_is_silent_on_stderr` (does nothing in a normal run).
#[test]
fn quiet_child() {
    if std::env::var_os("FTACT_QUIET_CHILD").is_none() {
        return;
    }
    let ctx = ftact_gpu::GpuContext::new().expect("the parent found an adapter");
    let x = ctx.tensor_from("x", &[1.0, 2.0, 3.0]).unwrap();
    assert_eq!(ctx.read(&x).unwrap(), vec![1.0, 2.0, 3.0]);
    // stdout only: the parent checks that stderr stays empty
    println!("quiet child: context created; the GPU stack wrote (captured): {:?}", ctx.report().driver_messages);
    drop(ctx);
}
