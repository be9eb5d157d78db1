//! Accuracy of converted models against what the format itself costs. Every fixture model is
//! converted to q8_0 and to f16 (`ftact_offline::convert::convert`, what `ftact convert` runs) and
//! traced through the `ftact` binary from `trace_embeds.safetensors` (image tokens given) and
//! from `trace_image.safetensors` (raw frames: the converted vision tower runs too).
//!
//! The reference generator wrote, beside the float64 reference of the original weights
//! (`expected.safetensors`), the float64 reference of the weights quantized and dequantized on the
//! format's grid (`expected_quant.safetensors`: `{fmt}/{name}` for the embeds inputs,
//! `{fmt}/image/{name}` for frames), and for q8_0 with int8 activations (`q8_0_i8/...`: also
//! the input of every q8_0 matmul quantized per 32-block as the kernels do, DESIGN §2
//! `quant.activations`). Both activation modes are checked: the default (int8) against
//! `q8_0_i8`, `--exact-activations` against `q8_0`. inherent = relL2(quantized reference, reference);
//! ftact = relL2(ftact on the converted model, reference). Required, per fixture, format, input
//! path and tensor (latents, waypoints, actions): ftact ≤ 2 · inherent, with a floor of 1e-4 —
//! the f32 parity tolerance — which only binds where the format is (nearly) lossless: f16 of a
//! bf16 checkpoint is exact, and no f32 engine gets below its own rounding.

mod common;

use std::path::Path;

use common::*;
use ftact_offline::convert::Target;

const NAMES: &[&str] = &["latents", "waypoints", "actions"];
/// ftact's f32 parity tolerance (tests/parity.rs), the floor of the bound.
const FLOOR: f64 = 1e-4;

fn trace_with(model: &Path, inputs: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec!["trace", "--model", model.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--threads", "2"];
    args.extend_from_slice(extra);
    let o = std::process::Command::new(ftact_bin()).args(&args).output().unwrap();
    assert!(o.status.success(), "trace of {} failed: {}", model.display(), String::from_utf8_lossy(&o.stderr));
}

/// The default arithmetic: q8_0 with int8 activations (held to the reference that quantizes
/// every q8_0 matmul's input the same way), f16 with f32 activations.
#[test]
fn converted_models_stay_within_twice_the_inherent_error() {
    let targets = [(Target::Q8_0, "q8_0_i8"), (Target::F16, "f16")];
    let (table, failures) = check_converted("ftact", NAMES, FLOOR, &targets, |m, i, o| trace_with(m, i, o, &[]));
    eprintln!("{}", table.join("\n"));
    assert!(failures.is_empty(), "accuracy failures:\n{}", failures.join("\n"));
}

/// `--exact-activations`: q8_0 with f32 activations, held to the weights-only reference.
#[test]
fn exact_activations_stay_within_twice_the_weight_format_error() {
    let targets = [(Target::Q8_0, "q8_0")];
    let (table, failures) = check_converted("exact", NAMES, FLOOR, &targets, |m, i, o| trace_with(m, i, o, &["--exact-activations"]));
    eprintln!("{}", table.join("\n"));
    assert!(failures.is_empty(), "accuracy failures (exact activations):\n{}", failures.join("\n"));
}

#[test]
fn the_bound_catches_a_wrong_answer() {
    // The bound must be able to fail: doubling the format's error on one tensor exceeds it
    // unless the error is under the floor (it is not for q8_0).
    let fx = &model_fixtures()[0];
    let exp = read_f64(&fx.join("expected.safetensors"));
    let qexp = read_f64(&fx.join("expected_quant.safetensors"));
    let r = &exp["latents.f64"];
    let q = &qexp["q8_0/latents"];
    let inherent = rel_l2(q, r);
    assert!(inherent > FLOOR, "q8_0 costs more than f32 rounding: {inherent}");
    let wrong: Vec<f64> = q.iter().zip(r).map(|(q, r)| r + 2.5 * (q - r)).collect();
    assert!(rel_l2(&wrong, r) > 2.0 * inherent);
}
