//! Parity of the wgpu backend (`ftact trace --backend wgpu`, issue 7) with the float64
//! reference: every fixture under tests/fixtures with a `model/` directory, traced from
//! `trace_embeds.safetensors` (full `input_ids`, image tokens given) and from
//! `trace_image.safetensors` (raw frames through the template; the vision encoder runs on the
//! GPU too, the prompt is shorter than the planned one, so the padded prefill is exercised), must
//! match `expected.safetensors` (the `.f64` copies where present) within relative L2 1e-4 for
//! each whole tensor and every row, as tests/parity.rs requires of the CPU. Converted models
//! (q8_0, f16) must stay within 2× the format's inherent error (floor 1e-4), as
//! tests/quant_accuracy.rs requires of the CPU.
//!
//! Without a GPU adapter the tests print `SKIPPED: no GPU adapter` and pass — unless
//! `FTACT_REQUIRE_GPU=1` (CI, with Mesa's llvmpipe installed), where they fail.

mod common;

use std::path::Path;

use common::*;

const TOL: f64 = 1e-4;
const COMPARED: &[&str] = &["vision_embeds", "prefill_hidden", "latents", "spatial_hidden", "waypoints", "plan_kv", "sampler_x", "actions"];
const QUANT_COMPARED: &[&str] = &["latents", "spatial_hidden", "waypoints", "plan_kv", "actions"];

fn trace_wgpu(model: &Path, inputs: &Path, out: &Path) {
    let o = std::process::Command::new(ftact_bin())
        .args([
            "trace",
            "--backend",
            "wgpu",
            "--model",
            model.to_str().unwrap(),
            "--inputs",
            inputs.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--threads",
            "2",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "wgpu trace of {} failed: {}", model.display(), String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("wgpu: vision tower, text decoder, plan, action model"), "not traced on the GPU: {s}");
}

fn compare(fx: &Path, out: &Path) -> Vec<String> {
    compare_trace(fx, out, COMPARED, TOL)
}

#[test]
fn wgpu_trace_matches_the_float64_reference() {
    if gpu_context().is_none() {
        return;
    }
    let mut all = Vec::new();
    for fx in model_fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let dir = scratch(&format!("gpu-parity-{name}"));
        for input in ["trace_embeds.safetensors", "trace_image.safetensors"] {
            let out = dir.join(format!("{input}.out"));
            trace_wgpu(&fx.join("model"), &fx.join(input), &out);
            eprintln!("{name} ({input}, wgpu):");
            all.extend(compare(&fx, &out).into_iter().map(|f| format!("{name} {input}: {f}")));
        }
    }
    assert!(all.is_empty(), "wgpu parity failures:\n{}", all.join("\n"));
}

#[test]
fn wgpu_converted_models_stay_within_twice_the_inherent_error() {
    if gpu_context().is_none() {
        return;
    }
    use ftact_offline::convert::Target;
    // the wgpu kernels keep every activation in f32: q8_0 against the weights-only reference
    let (table, failures) = check_converted("wgpu", QUANT_COMPARED, TOL, &[(Target::Q8_0, "q8_0"), (Target::F16, "f16")], trace_wgpu);
    eprintln!("{}", table.join("\n"));
    assert!(failures.is_empty(), "wgpu accuracy failures:\n{}", failures.join("\n"));
}
