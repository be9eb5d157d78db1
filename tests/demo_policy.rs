//! The committed demo policy (presets/demo, trained by tools/train/): `ftact demo` writes it from
//! the binary into a fresh cache and runs it; on committed inputs its plan and actions match the
//! float64 reference of the trainer's own model code on the committed weights
//! (tools/train/gen_demo_fixture.py: transformers' Qwen2.5-VL + gen_fixtures' action model and
//! diffusers' scheduler) within relative L2 1e-4 per tensor and per row, token ids and positions
//! exactly; and `ftact eval` on scenes it was never trained on finds it doing its job.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

const TOL: f64 = 1e-4;
const COMPARED: &[&str] = &["vision_embeds", "prefill_hidden", "latents", "spatial_hidden", "waypoints", "plan_kv", "sampler_x", "actions"];

/// `ftact demo` on scene `seed` with a fresh cache: (the model directory it wrote, stdout).
fn demo_model(name: &str, seed: &str) -> (PathBuf, String) {
    let cache = scratch(name);
    let out = cache.join("demo.png");
    let o =
        Command::new(ftact_bin()).args(["demo", "--scene", seed, "--steps", "1", "--out", out.to_str().unwrap()]).env("FTACT_CACHE", &cache).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    let dirs: Vec<PathBuf> = std::fs::read_dir(&cache).unwrap().filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
    assert_eq!(dirs.len(), 1, "one model directory in the cache: {dirs:?}");
    assert!(dirs[0].file_name().unwrap().to_str().unwrap().starts_with("demo-"), "{dirs:?}");
    (dirs[0].clone(), stdout)
}

fn fixtures() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/demo_policy");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root).expect("tests/fixtures/demo_policy").filter_map(|e| e.ok().map(|e| e.path())).collect();
    v.sort();
    assert!(v.len() >= 3, "expected the demo policy fixtures in {}", root.display());
    v
}

#[test]
fn demo_writes_the_trained_policy_and_runs_it() {
    let (dir, stdout) = demo_model("demo-policy-cache", "11");
    for needle in
        ["writing the trained demo policy", "scene 11 (`--scene 11` draws it again)", "ground truth for ", "waypoint error: mean ", "final waypoint: "]
    {
        assert!(stdout.contains(needle), "demo output lacks `{needle}`:\n{stdout}");
    }
    assert!(!stdout.contains("random"), "{stdout}");
    for f in ["config.json", "ftact.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json"] {
        assert!(dir.join(f).is_file(), "{f} missing from {}", dir.display());
    }
    // the second run reuses the written model
    let cache = dir.parent().unwrap();
    let o = Command::new(ftact_bin())
        .args(["demo", "--scene", "12", "--steps", "1", "--out", cache.join("d.png").to_str().unwrap()])
        .env("FTACT_CACHE", cache)
        .output()
        .unwrap();
    assert!(o.status.success() && !String::from_utf8_lossy(&o.stdout).contains("writing the trained"));
}

#[test]
fn committed_policy_matches_the_float64_reference() {
    let (model, _) = demo_model("demo-policy-parity", "0");
    let mut failures = Vec::new();
    for fx in fixtures() {
        let out = scratch("demo-policy-trace").join("out.safetensors");
        let o = Command::new(ftact_bin())
            .args([
                "trace",
                "--model",
                model.to_str().unwrap(),
                "--inputs",
                fx.join("trace_image.safetensors").to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--exact-activations",
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "trace failed: {}", String::from_utf8_lossy(&o.stderr));
        eprintln!("{}:", fx.display());
        failures.extend(compare_trace(&fx, &out, COMPARED, TOL).into_iter().map(|f| format!("{}: {f}", fx.display())));
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The eval report of `args` as JSON.
fn eval(model: &Path, args: &[&str]) -> serde_json::Value {
    let o = Command::new(ftact_bin()).args(["eval", "--model", model.to_str().unwrap(), "--json"]).args(args).output().unwrap();
    assert!(o.status.success(), "eval: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn eval_finds_the_policy_doing_its_job() {
    let (model, _) = demo_model("demo-policy-eval", "0");
    // 40 scenes never trained on (training used seeds from 1,000,000 on), int8 activations (the
    // model's default); the README's table has 500 of them, in every format
    let j = eval(&model, &["--scenes", "40", "--seed", "500"]);
    let success = j["success"].as_f64().unwrap();
    let median = j["final_error_frac_width"]["median"].as_f64().unwrap();
    eprintln!("{j}");
    // (the committed model: 95.0% and 1.16% here; 96.4% and 0.94% on the README's 500)
    assert!(success >= 0.8, "success {success} on 40 scenes");
    assert!(median <= 0.03, "median final-waypoint error {median} of the width");
    assert!(j["action_mae"].as_f64().unwrap() < 0.2, "{j}");
    assert_eq!(j["scenes"], 40);
    // the missed scenes are listed, each once, by seed, so that `ftact demo --scene S` shows them
    let failed = j["failed"].as_array().unwrap();
    assert_eq!(failed.len() as f64, ((1.0 - success) * 40.0).round(), "{j}");
    let mut seeds: Vec<u64> = failed.iter().map(|f| f["seed"].as_u64().unwrap()).collect();
    seeds.sort_unstable();
    seeds.dedup();
    assert_eq!(seeds.len(), failed.len(), "{j}");
    assert!(seeds.iter().all(|s| (500..540).contains(s)), "{j}");
    for f in failed {
        assert!(f["error_px"].as_f64().unwrap() >= 0.0 && f["kind"].is_string(), "{j}");
        let (p, t) = (f["final_waypoint"].as_array().unwrap(), f["task_end"].as_array().unwrap());
        assert!(p.len() == 2 && t.len() == 2, "{j}");
        // the error is the distance of the two points in pixels of the report's frame
        let (w, h) = (j["frame"][0].as_f64().unwrap(), j["frame"][1].as_f64().unwrap());
        let (dx, dy) = ((p[0].as_f64().unwrap() - t[0].as_f64().unwrap()) * w, (p[1].as_f64().unwrap() - t[1].as_f64().unwrap()) * h);
        assert!(((dx * dx + dy * dy).sqrt() - f["error_px"].as_f64().unwrap()).abs() < 1e-3, "{j}");
    }
}

#[test]
fn eval_refuses_what_it_cannot_judge() {
    // no tokenizer.json: the scenes' instructions are text
    let m = tiny_model("eval-no-tokenizer", ftact_quant::WType::F32);
    let o = Command::new(ftact_bin()).args(["eval", "--model", m.to_str().unwrap(), "--scenes", "2"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && e.contains("tokenizer.json"), "{e}");
    // the tiny preset's truncated vocabulary: an instruction that does not fit is named with its scene
    let d = scratch("eval-tiny-vocab");
    let o = Command::new(ftact_bin()).args(["synth", "--preset", "tiny", "--out", d.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success());
    let o = Command::new(ftact_bin()).args(["eval", "--model", d.to_str().unwrap(), "--scenes", "5"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        o.status.code() == Some(1) && e.contains("scene 0: instruction \"move the gripper to the green cube\"") && e.contains("max_instruction_tokens = 16"),
        "{e}"
    );
    assert!(o.stdout.is_empty());
}
