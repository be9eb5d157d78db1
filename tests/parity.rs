//! Parity of the plan path with the float64 Hugging Face reference (tools/reference/): every
//! fixture under tests/fixtures, traced through the `ftact` binary both from a full `input_ids`
//! prompt and from `instruction_ids` through the template, must match `expected.safetensors`
//! within relative L2 1e-4, for each whole tensor and for every row. Token ids and M-RoPE
//! positions must match exactly.

mod common;

use std::path::Path;

use common::*;
use ftact_model::store;
use ftact_offline::st_write::{self, Data};

const TOL: f64 = 1e-4;
const COMPARED: &[&str] = &["prefill_hidden", "latents", "spatial_hidden", "waypoints", "plan_kv", "sampler_x", "actions"];

/// Trace inputs of the template path: one image source (`vision_embeds` or `pixel_values`) with
/// its grid, the instruction ids, the robot state and mask, and `noise_source` (`seed` or `noise`).
fn template_inputs(fx: &Path, source: &str, noise_source: &str, out: &Path) {
    let st = store::open_file(&fx.join("inputs.safetensors")).unwrap();
    let (vs, v) = st.read_f32(source).unwrap().unwrap();
    let (gs, g) = st.read_i64("image_grid_thw").unwrap().unwrap();
    let (is, i) = st.read_i64("instruction_ids").unwrap().unwrap();
    let mut t = vec![(source.to_string(), vs, Data::F32(v)), ("image_grid_thw".into(), gs, Data::I64(g)), ("instruction_ids".into(), is, Data::I64(i))];
    for name in ["state", "action_mask", "noise"] {
        if name == "noise" && noise_source != "noise" {
            continue;
        }
        if let Some((s, v)) = st.read_f32(name).unwrap() {
            t.push((name.into(), s, Data::F32(v)));
        }
    }
    if noise_source == "seed" {
        let (s, v) = st.read_i64("seed").unwrap().unwrap();
        t.push(("seed".into(), s, Data::I64(v)));
    }
    st_write::write_all(out, &t).unwrap();
}

fn trace(model: &Path, inputs: &Path, out: &Path, threads: &str) {
    let o = std::process::Command::new(ftact_bin())
        .args(["trace", "--model", model.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--threads", threads])
        .output()
        .unwrap();
    assert!(o.status.success(), "trace failed: {}", String::from_utf8_lossy(&o.stderr));
}

fn compare(fx: &Path, out: &Path) -> Vec<String> {
    compare_names(fx, out, COMPARED)
}

fn compare_names(fx: &Path, out: &Path, compared: &[&str]) -> Vec<String> {
    compare_trace(fx, out, compared, TOL)
}

#[test]
fn plan_path_matches_the_float64_reference() {
    let mut all = Vec::new();
    for fx in model_fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let dir = scratch(&format!("parity-{name}"));
        // full prompt given as input_ids, one thread
        let out = dir.join("embeds.safetensors");
        trace(&fx.join("model"), &fx.join("trace_embeds.safetensors"), &out, "1");
        eprintln!("{name} (input_ids, 1 thread):");
        all.extend(compare(&fx, &out).into_iter().map(|f| format!("{name} input_ids: {f}")));
        // template + instruction ids, 3 threads
        let inp = dir.join("tpl_in.safetensors");
        template_inputs(&fx, "vision_embeds", "seed", &inp);
        let out = dir.join("tpl.safetensors");
        trace(&fx.join("model"), &inp, &out, "3");
        eprintln!("{name} (template, 3 threads):");
        all.extend(compare(&fx, &out).into_iter().map(|f| format!("{name} template: {f}")));
    }
    assert!(all.is_empty(), "parity failures:\n{}", all.join("\n"));
}

#[test]
fn raw_frames_match_the_float64_reference() {
    // `trace_image.safetensors`: the raw frame(s) at the model resolution and instruction ids
    let mut all = Vec::new();
    for fx in model_fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let dir = scratch(&format!("frames-{name}"));
        let out = dir.join("img.safetensors");
        trace(&fx.join("model"), &fx.join("trace_image.safetensors"), &out, "2");
        eprintln!("{name} (raw frames, 2 threads):");
        let exp = read_all(&fx.join("expected.safetensors"));
        let got = read_all(&out);
        let (pe, pg) = (&exp["pixel_values"].1, &got["pixel_values"].1);
        assert_eq!(pe.len(), pg.len());
        let max = pe.iter().zip(pg).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        eprintln!("  pixel_values max abs diff {max:.1e}");
        if max > 1e-6 {
            all.push(format!("{name}: pixel_values max abs diff {max:e} > 1e-6"));
        }
        let mut names = vec!["vision_embeds"];
        names.extend_from_slice(COMPARED);
        all.extend(compare_names(&fx, &out, &names).into_iter().map(|f| format!("{name} frames: {f}")));
    }
    assert!(all.is_empty(), "parity failures:\n{}", all.join("\n"));
}

#[test]
fn vision_encoder_matches_the_float64_reference() {
    let mut all = Vec::new();
    for fx in model_fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let dir = scratch(&format!("vision-{name}"));
        let inp = dir.join("pv_in.safetensors");
        template_inputs(&fx, "pixel_values", "noise", &inp);
        let out = dir.join("pv.safetensors");
        trace(&fx.join("model"), &inp, &out, "2");
        eprintln!("{name} (pixel_values, 2 threads):");
        let mut names = vec!["vision_embeds"];
        names.extend_from_slice(COMPARED);
        all.extend(compare_names(&fx, &out, &names).into_iter().map(|f| format!("{name} pixel_values: {f}")));
    }
    assert!(all.is_empty(), "parity failures:\n{}", all.join("\n"));
}

#[test]
fn the_comparison_catches_a_wrong_answer() {
    // Guard against a comparison that cannot fail: perturb one latent row of a real trace.
    let fx = &model_fixtures()[0];
    let dir = scratch("parity-neg");
    let out = dir.join("o.safetensors");
    trace(&fx.join("model"), &fx.join("trace_embeds.safetensors"), &out, "1");
    let st = store::open_file(&out).unwrap();
    let mut tensors = Vec::new();
    for n in ["input_ids", "position_ids"] {
        let (s, v) = st.read_i64(n).unwrap().unwrap();
        tensors.push((n.to_string(), s, Data::I64(v)));
    }
    let (s, v) = st.read_f32("sampler_timesteps").unwrap().unwrap();
    tensors.push(("sampler_timesteps".into(), s, Data::F32(v)));
    for n in COMPARED {
        let (s, mut v) = st.read_f32(n).unwrap().unwrap();
        if *n == "latents" {
            let d = s[1];
            for x in &mut v[2 * d..3 * d] {
                *x *= 1.001;
            }
        }
        tensors.push((n.to_string(), s, Data::F32(v)));
    }
    drop(st);
    let bad = dir.join("bad.safetensors");
    st_write::write_all(&bad, &tensors).unwrap();
    let f = compare(fx, &bad);
    assert_eq!(f.len(), 1, "{f:?}");
    assert!(f[0].starts_with("latents"), "{f:?}");
}
