//! Parity of the wgpu backend (`ftact trace --backend wgpu`, issue 7) with the float64
//! reference: every fixture under tests/fixtures with a `model/` directory, traced from
//! `trace_embeds.safetensors` (full `input_ids`, image tokens given) and from
//! `trace_image.safetensors` (raw frames through the template; the vision encoder runs on the
//! CPU, the prompt is shorter than the planned one, so the padded prefill is exercised), must
//! match `expected.safetensors` (the `.f64` copies where present) within relative L2 1e-4 for
//! each whole tensor and every row, as tests/parity.rs requires of the CPU. Converted models
//! (q8_0, f16) must stay within 2× the format's inherent error (floor 1e-4), as
//! tests/quant_accuracy.rs requires of the CPU.
//!
//! Without a GPU adapter the tests print `SKIPPED: no GPU adapter` and pass — unless
//! `FTACT_REQUIRE_GPU=1` (CI, with Mesa's llvmpipe installed), where they fail.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::*;
use ftact_model::wgpu_backend::GpuError;
use ftact_model::convert::{self, Target};

const TOL: f64 = 1e-4;
const COMPARED: &[&str] = &["prefill_hidden", "latents", "spatial_hidden", "waypoints", "plan_kv", "sampler_x", "actions"];
const QUANT_COMPARED: &[&str] = &["latents", "spatial_hidden", "waypoints", "plan_kv", "actions"];

/// True when a GPU adapter is present; false (test skipped) when there is none and
/// FTACT_REQUIRE_GPU is not 1.
fn gpu_present() -> bool {
    match ftact_model::wgpu_backend::context() {
        Ok(c) => {
            eprintln!("GPU adapter: {}", c.report());
            true
        }
        Err(e @ GpuError::NoAdapter { .. }) => {
            if std::env::var("FTACT_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("FTACT_REQUIRE_GPU=1 but: {e}");
            }
            eprintln!("SKIPPED: no GPU adapter ({e})");
            false
        }
        Err(e) => panic!("GPU context creation failed: {e}"),
    }
}

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .expect("tests/fixtures")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("expected.safetensors").exists() && p.join("model").is_dir())
        .collect();
    v.sort();
    assert!(v.len() >= 5, "expected the 5 model fixtures in {}", root.display());
    v
}

fn trace_wgpu(model: &Path, inputs: &Path, out: &Path) {
    let o = std::process::Command::new(ftact_bin())
        .args(["trace", "--backend", "wgpu", "--model", model.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--threads", "2"])
        .output()
        .unwrap();
    assert!(o.status.success(), "wgpu trace of {} failed: {}", model.display(), String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("wgpu: text decoder, plan, action model"), "not traced on the GPU: {s}");
}

/// Every F64 tensor of a safetensors file (the generator's float64 copies).
/// The fixture's reference tensors as f64, by name.
fn read_f64(path: &Path) -> BTreeMap<String, Vec<f64>> {
    read_all(path).into_iter().map(|(n, (_, v))| (n, v)).collect()
}

fn compare(fx: &Path, out: &Path) -> Vec<String> {
    compare_trace(fx, out, COMPARED, TOL)
}

#[test]
fn wgpu_trace_matches_the_float64_reference() {
    if !gpu_present() {
        return;
    }
    let mut all = Vec::new();
    for fx in fixtures() {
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
    if !gpu_present() {
        return;
    }
    let mut failures = Vec::new();
    let mut table = vec![format!("{:<40} {:<5} {:<6} {:<15} {:>10} {:>10} {:>7}", "fixture", "fmt", "input", "tensor", "inherent", "wgpu", "ratio")];
    for fx in fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let exp = read_f64(&fx.join("expected.safetensors"));
        let qexp = read_f64(&fx.join("expected_quant.safetensors"));
        let dir = scratch(&format!("gpu-quant-{name}"));
        for t in [Target::Q8_0, Target::F16] {
            let model = dir.join(t.name());
            convert::convert(&fx.join("model"), &model, t, |_, _| {}).unwrap_or_else(|e| panic!("{name}: convert {}: {e}", t.name()));
            for (input, tag) in [("trace_embeds.safetensors", ""), ("trace_image.safetensors", "image/")] {
                let out = dir.join(format!("{}-{}.safetensors", t.name(), tag.trim_end_matches('/')));
                trace_wgpu(&model, &fx.join(input), &out);
                let got = read_all(&out);
                for n in QUANT_COMPARED {
                    let r = &exp[&format!("{n}.f64")];
                    let q = &qexp[&format!("{}/{tag}{n}", t.name())];
                    let g = &got[*n].1;
                    assert_eq!(g.len(), r.len(), "{name} {n}");
                    let inherent = rel_l2(q, r);
                    let err = rel_l2(g, r);
                    let bound = (2.0 * inherent).max(TOL);
                    let path = if tag.is_empty() { "embeds" } else { "image" };
                    let ratio = if inherent > 0.0 { format!("{:.2}", err / inherent) } else { "exact".into() };
                    table.push(format!("{name:<40} {:<5} {path:<6} {n:<15} {inherent:>10.2e} {err:>10.2e} {ratio:>7}", t.name()));
                    if !(err <= bound) {
                        failures.push(format!("{name} {} {path} {n}: wgpu {err:.3e} > bound {bound:.3e} (inherent {inherent:.3e})", t.name()));
                    }
                }
            }
        }
    }
    eprintln!("{}", table.join("\n"));
    assert!(failures.is_empty(), "wgpu accuracy failures:\n{}", failures.join("\n"));
}
