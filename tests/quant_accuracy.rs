//! Accuracy of converted models against what the format itself costs. Every fixture model is
//! converted to q8_0 and to f16 (`ftact_model::convert::convert`, what `ftact convert` runs) and
//! traced through the `ftact` binary from `trace_embeds.safetensors` (image tokens given) and
//! from `trace_image.safetensors` (raw frames: the converted vision tower runs too).
//!
//! The reference generator wrote, beside the float64 reference of the original weights
//! (`expected.safetensors`), the float64 reference of the weights quantized and dequantized on the
//! format's grid (`expected_quant.safetensors`: `{fmt}/{name}` for the embeds inputs,
//! `{fmt}/image/{name}` for frames). inherent = relL2(quantized reference, reference);
//! ftact = relL2(ftact on the converted model, reference). Required, per fixture, format, input
//! path and tensor (latents, waypoints, actions): ftact ≤ 2 · inherent, with a floor of 1e-4 —
//! the f32 parity tolerance — which only binds where the format is (nearly) lossless: f16 of a
//! bf16 checkpoint is exact, and no f32 engine gets below its own rounding.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::*;
use ftact_model::convert::{self, Target};
use ftact_model::store::{self, StDType};

const NAMES: &[&str] = &["latents", "waypoints", "actions"];
/// ftact's f32 parity tolerance (tests/parity.rs), the floor of the bound.
const FLOOR: f64 = 1e-4;

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(&root).unwrap().filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.join("expected_quant.safetensors").exists()).collect();
    v.sort();
    assert!(v.len() >= 5, "expected the 5 fixtures with expected_quant.safetensors in {}", root.display());
    v
}

/// Every F64 tensor of a safetensors file (the generator's float64 copies).
fn read_f64(path: &Path) -> BTreeMap<String, Vec<f64>> {
    let st = store::open_file(path).unwrap_or_else(|e| panic!("{e}"));
    let mut out = BTreeMap::new();
    let names: Vec<String> = st.names().map(str::to_string).collect();
    for n in names {
        let t = st.info(&n).unwrap();
        if t.dtype == StDType::F64 {
            let v = st.bytes(t).chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
            out.insert(n, v);
        }
    }
    out
}

fn trace(model: &Path, inputs: &Path, out: &Path) {
    let o = std::process::Command::new(ftact_bin())
        .args(["trace", "--model", model.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--threads", "2"])
        .output()
        .unwrap();
    assert!(o.status.success(), "trace of {} failed: {}", model.display(), String::from_utf8_lossy(&o.stderr));
}

#[test]
fn converted_models_stay_within_twice_the_inherent_error() {
    let mut failures = Vec::new();
    let mut table = vec![format!("{:<40} {:<5} {:<6} {:<10} {:>10} {:>10} {:>10} {:>7}", "fixture", "fmt", "input", "tensor", "inherent", "ftact", "vs q-ref", "ratio")];
    for fx in fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let exp = read_f64(&fx.join("expected.safetensors"));
        let qexp = read_f64(&fx.join("expected_quant.safetensors"));
        let dir = scratch(&format!("quant-acc-{name}"));
        for t in [Target::Q8_0, Target::F16] {
            let model = dir.join(t.name());
            let summary = convert::convert(&fx.join("model"), &model, t, |_, _| {}).unwrap_or_else(|e| panic!("{name}: convert {}: {e}", t.name()));
            eprintln!("{summary}");
            for (input, tag) in [("trace_embeds.safetensors", ""), ("trace_image.safetensors", "image/")] {
                let out = dir.join(format!("{}-{}.safetensors", t.name(), tag.trim_end_matches('/')));
                trace(&model, &fx.join(input), &out);
                let got = read_all(&out);
                for n in NAMES {
                    let r = &exp[&format!("{n}.f64")];
                    let q = &qexp[&format!("{}/{tag}{n}", t.name())];
                    let g = &got[*n].1;
                    assert_eq!(g.len(), r.len(), "{name} {n}");
                    let inherent = rel_l2(q, r);
                    let err = rel_l2(g, r);
                    let vs_q = rel_l2(g, q);
                    let bound = (2.0 * inherent).max(FLOOR);
                    let path = if tag.is_empty() { "embeds" } else { "image" };
                    let ratio = if inherent > 0.0 { format!("{:.2}", err / inherent) } else { "exact".into() };
                    table.push(format!("{name:<40} {:<5} {path:<6} {n:<10} {inherent:>10.2e} {err:>10.2e} {vs_q:>10.2e} {ratio:>7}", t.name()));
                    if !(err <= bound) {
                        failures.push(format!("{name} {} {path} {n}: ftact {err:.3e} > bound {bound:.3e} (inherent {inherent:.3e})", t.name()));
                    }
                }
            }
        }
    }
    eprintln!("{}", table.join("\n"));
    assert!(failures.is_empty(), "accuracy failures:\n{}", failures.join("\n"));
}

#[test]
fn the_bound_catches_a_wrong_answer() {
    // The bound must be able to fail: doubling the format's error on one tensor exceeds it
    // unless the error is under the floor (it is not for q8_0).
    let fx = &fixtures()[0];
    let exp = read_f64(&fx.join("expected.safetensors"));
    let qexp = read_f64(&fx.join("expected_quant.safetensors"));
    let r = &exp["latents.f64"];
    let q = &qexp["q8_0/latents"];
    let inherent = rel_l2(q, r);
    assert!(inherent > FLOOR, "q8_0 costs more than f32 rounding: {inherent}");
    let wrong: Vec<f64> = q.iter().zip(r).map(|(q, r)| r + 2.5 * (q - r)).collect();
    assert!(rel_l2(&wrong, r) > 2.0 * inherent);
}
