//! Loading behaviour beyond the error classes: unaligned tensor data is read correctly, `synth`
//! writes a model that opens and traces, and the LM head is never needed.

mod common;

use std::path::Path;

use common::*;
use ftact_model::store;
use ftact_offline::st_write::{self, Data};

fn trace(model: &Path, inputs: &Path, out: &Path) {
    let o = std::process::Command::new(ftact_bin())
        .args(["trace", "--model", model.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--threads", "2"])
        .output()
        .unwrap();
    assert!(o.status.success(), "trace failed: {}", String::from_utf8_lossy(&o.stderr));
}

/// Rewrites a model's single safetensors file with a 1-byte tensor first, so every weight
/// starts at an odd offset (no 2- or 4-byte alignment at all).
fn misalign(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for f in ["config.json", "ftact.json"] {
        std::fs::copy(src.join(f), dst.join(f)).unwrap();
    }
    let st = store::open_file(&src.join("model.safetensors")).unwrap();
    let mut names: Vec<String> = st.names().map(str::to_string).collect();
    names.sort();
    let mut entries = vec![("aaa.pad".to_string(), "U8".to_string(), vec![1usize], [0usize, 1usize])];
    let mut data = vec![0x5au8];
    for n in &names {
        let t = st.info(n).unwrap();
        let b = st.bytes(t);
        entries.push((n.clone(), t.dtype_name.clone(), t.shape.clone(), [data.len(), data.len() + b.len()]));
        data.extend_from_slice(b);
    }
    let e: Vec<(&str, &str, Vec<usize>, [usize; 2])> = entries.iter().map(|(n, d, s, o)| (n.as_str(), d.as_str(), s.clone(), *o)).collect();
    raw_safetensors(&dst.join("model.safetensors"), &e, &data);
}

fn random_inputs(path: &Path, d: usize, n_tok: usize, grid: [i64; 3]) {
    let mut rng = ftact_model::rng::Xoshiro256::seeded(3);
    let mut v = vec![0f32; n_tok * d];
    rng.normals(&mut v);
    st_write::write_all(
        path,
        &[
            ("vision_embeds".into(), vec![n_tok, d], Data::F32(v)),
            ("image_grid_thw".into(), vec![1, 3], Data::I64(grid.to_vec())),
            ("instruction_ids".into(), vec![3], Data::I64(vec![20, 21, 22])),
            ("state".into(), vec![7], Data::F32(vec![0.1, -0.2, 0.3, 0.0, 0.5, -0.6, 0.7])),
            ("seed".into(), vec![1], Data::I64(vec![11])),
        ],
    )
    .unwrap();
}

#[test]
fn unaligned_weights_give_identical_results() {
    for w in [ftact_quant::WType::F32, ftact_quant::WType::BF16, ftact_quant::WType::F16] {
        let a = tiny_model("align-a", w);
        let b = scratch("align-b");
        misalign(&a, &b);
        let st = store::open_file(&b.join("model.safetensors")).unwrap();
        let off = st.bytes(st.info("model.norm.weight").unwrap()).as_ptr() as usize;
        drop(st);
        let io = scratch("align-io");
        random_inputs(&io.join("in.safetensors"), 64, 4, [1, 4, 4]);
        trace(&a, &io.join("in.safetensors"), &io.join("a.safetensors"));
        trace(&b, &io.join("in.safetensors"), &io.join("b.safetensors"));
        let (ra, rb) = (read_all(&io.join("a.safetensors")), read_all(&io.join("b.safetensors")));
        assert_eq!(ra.keys().collect::<Vec<_>>(), rb.keys().collect::<Vec<_>>());
        for (k, v) in &ra {
            assert_eq!(v, &rb[k], "{w}: {k} differs between aligned and unaligned weights (weight address {off:#x})");
        }
        assert!(ra["waypoints"].1.iter().all(|x| x.is_finite()));
    }
}

#[test]
fn synth_cli_writes_a_model_that_traces() {
    let d = scratch("synth-cli");
    let o = std::process::Command::new(ftact_bin())
        .args(["synth", "--preset", "tiny", "--out", d.to_str().unwrap(), "--seed", "5", "--dtype", "bf16"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let io = scratch("synth-io");
    random_inputs(&io.join("in.safetensors"), 64, 4, [1, 4, 4]);
    trace(&d, &io.join("in.safetensors"), &io.join("o.safetensors"));
    let r = read_all(&io.join("o.safetensors"));
    assert_eq!(r["plan_kv"].0, vec![2, 2, 2, 5, 16]);
    assert_eq!(r["prefill_hidden"].0, vec![14, 64]); // 3 + (2 + 4 image) + 3 instruction + 2
                                                     // same seed: same bytes
    let d2 = scratch("synth-cli2");
    let o = std::process::Command::new(ftact_bin())
        .args(["synth", "--preset", "tiny", "--out", d2.to_str().unwrap(), "--seed", "5", "--dtype", "bf16"])
        .output()
        .unwrap();
    assert!(o.status.success());
    assert_eq!(std::fs::read(d.join("model.safetensors")).unwrap(), std::fs::read(d2.join("model.safetensors")).unwrap());
    let o = std::process::Command::new(ftact_bin()).args(["synth", "--preset", "huge", "--out", d2.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("unknown preset `huge`"));
}

#[test]
fn every_preset_parses_and_sizes_its_cache() {
    for (name, cfg, ft) in [
        ("tiny", TINY_CONFIG, TINY_FTACT),
        ("small", include_str!("../presets/small/config.json"), include_str!("../presets/small/ftact.json")),
        ("3b", include_str!("../presets/3b/config.json"), include_str!("../presets/3b/ftact.json")),
    ] {
        let c = ftact_model::Config::parse(cfg, ft).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(c.max_seq() > c.max_prompt_len());
        if name == "3b" {
            assert_eq!((c.text.hidden, c.text.layers, c.text.heads, c.text.kv_heads, c.text.ffn), (2048, 36, 16, 2, 11008));
            assert_eq!(c.text.mrope_section, [16, 24, 24]);
            assert_eq!(c.tokens_per_image(), 64);
            let a = c.ftact.action.as_ref().unwrap();
            assert_eq!((a.hidden, a.depth, a.heads, a.horizon, a.action_dim), (2048, 28, 32, 64, 128));
            // parameter count of the 3b preset: ~4.95 B (Qwen2.5-VL-3B without LM head + RDT-1B)
            let params: usize = ftact_offline::synth::manifest(&c).iter().map(|e| e.shape.iter().product::<usize>()).sum();
            assert!((4.5e9..5.2e9).contains(&(params as f64)), "{params}");
        }
    }
}
