//! GPU context checks: adapter discovery (fail under FTACT_REQUIRE_GPU=1, skip otherwise), limits, and
//! the refusals of bad uploads and shapes.

mod common;

use ftact_gpu::{GpuError, WFormat};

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
    let e = ctx
        .upload_weight("w", &[0u8; 10], WFormat::F32, 2, 2)
        .unwrap_err();
    assert!(
        matches!(&e, GpuError::Shape { expected, found, .. } if expected == "16" && found == "10"),
        "{e}"
    );
    // q8_0: ceil(k / 32) blocks of 34 bytes per row
    assert!(ctx
        .upload_weight("w", &[0u8; 34], WFormat::Q8_0, 1, 16)
        .is_ok());
    assert!(ctx
        .upload_weight("w", &[0u8; 34], WFormat::Q8_0, 1, 33)
        .is_err());
    let w = ctx
        .upload_weight("w", &[0u8; 4 * 6], WFormat::F32, 2, 3)
        .unwrap();
    let x = ctx.tensor("x", 5).unwrap();
    let y = ctx.tensor("y", 4).unwrap();
    // x needs m * k = 6
    let e = ctx.matmul_op(&w, &x, &y, 2).unwrap_err();
    assert!(e.to_string().contains("x [m, k]"), "{e}");
}
