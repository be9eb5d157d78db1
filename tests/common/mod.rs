//! Helpers shared by the integration tests: scratch directories, small models, raw safetensors.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use ftact_model::store;
use ftact_model::Config;
use ftact_quant::WType;

pub const TINY_CONFIG: &str = include_str!("../../presets/tiny/config.json");
pub const TINY_FTACT: &str = include_str!("../../presets/tiny/ftact.json");

/// A fresh, empty directory under the target dir (removed by the next run of the same test).
pub fn scratch(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let base = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let d = base.join(format!("{name}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed)));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// Writes a random `tiny` model (optionally with edited JSON) into a fresh directory.
pub fn tiny_model(name: &str, wtype: WType) -> PathBuf {
    let d = scratch(name);
    let cfg = Config::parse(TINY_CONFIG, TINY_FTACT).expect("tiny preset parses");
    ftact_offline::synth::write_weights(&cfg, &d, 7, wtype, |_, _| {}).expect("synth");
    std::fs::write(d.join("config.json"), TINY_CONFIG).unwrap();
    std::fs::write(d.join("ftact.json"), TINY_FTACT).unwrap();
    d
}

/// A raw safetensors file from (name, dtype, shape, data_offsets) entries and a data blob.
pub fn raw_safetensors(path: &Path, entries: &[(&str, &str, Vec<usize>, [usize; 2])], data: &[u8]) {
    let mut m = serde_json::Map::new();
    for (n, dt, s, o) in entries {
        m.insert(n.to_string(), serde_json::json!({"dtype": dt, "shape": s, "data_offsets": o}));
    }
    let h = serde_json::to_vec(&serde_json::Value::Object(m)).unwrap();
    let mut f = (h.len() as u64).to_le_bytes().to_vec();
    f.extend_from_slice(&h);
    f.extend_from_slice(data);
    std::fs::write(path, f).unwrap();
}

/// Reads every tensor of a safetensors file as f64 (F64, F32 and I64 tensors).
pub fn read_all(path: &Path) -> std::collections::BTreeMap<String, (Vec<usize>, Vec<f64>)> {
    let st = store::open_file(path).unwrap_or_else(|e| panic!("{e}"));
    let mut out = std::collections::BTreeMap::new();
    let names: Vec<String> = st.names().map(str::to_string).collect();
    for n in names {
        let t = st.info(&n).unwrap();
        if t.dtype == store::StDType::F64 {
            let v = st.bytes(t).chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
            out.insert(n, (t.shape.clone(), v));
        } else if let Ok(Some((s, v))) = st.read_f32(&n) {
            out.insert(n, (s, v.into_iter().map(f64::from).collect()));
        } else if let Ok(Some((s, v))) = st.read_i64(&n) {
            out.insert(n, (s, v.into_iter().map(|x| x as f64).collect()));
        }
    }
    out
}

/// Relative L2 error ||a − b|| / ||b||.
pub fn rel_l2(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    if den == 0.0 {
        num.sqrt()
    } else {
        (num / den).sqrt()
    }
}

pub fn ftact_bin() -> &'static str {
    env!("CARGO_BIN_EXE_ftact")
}

/// Compares a trace output with a fixture's float64 reference: token ids, positions and sampler
/// timesteps exactly; each of `compared` within relative L2 `tol` for the whole tensor and for
/// every row (the last dimension), preferring the reference's `.f64` copies. Returns the failures.
pub fn compare_trace(fx: &Path, out: &Path, compared: &[&str], tol: f64) -> Vec<String> {
    let exp = read_all(&fx.join("expected.safetensors"));
    let got = read_all(out);
    let mut failures = Vec::new();
    for name in ["input_ids", "position_ids", "sampler_timesteps"] {
        let (es, ev) = &exp[name];
        let (gs, gv) = got.get(name).unwrap_or_else(|| panic!("{name} missing from trace output"));
        assert_eq!(es, gs, "{name} shape");
        if ev != gv {
            failures.push(format!("{name}: differs from the reference"));
        }
    }
    for name in compared {
        let (es, ev) = exp.get(&format!("{name}.f64")).unwrap_or(&exp[*name]);
        let (gs, gv) = got.get(*name).unwrap_or_else(|| panic!("{name} missing from trace output"));
        assert_eq!(es, gs, "{name} shape");
        let whole = rel_l2(gv, ev);
        let row = *es.last().unwrap();
        let worst = gv.chunks(row).zip(ev.chunks(row)).map(|(a, b)| rel_l2(a, b)).fold(0.0, f64::max);
        eprintln!("  {name:15} {es:?}: rel L2 {whole:.2e}, worst row {worst:.2e}");
        if !(whole <= tol && worst <= tol) {
            failures.push(format!("{name}: rel L2 {whole:.3e}, worst row {worst:.3e} (tolerance {tol:e})"));
        }
    }
    failures
}

/// The model fixtures (a `model/` directory and `expected.safetensors`), sorted.
pub fn model_fixtures() -> Vec<PathBuf> {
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

/// Every tensor of a safetensors file as f64, by name.
pub fn read_f64(path: &Path) -> std::collections::BTreeMap<String, Vec<f64>> {
    read_all(path).into_iter().map(|(n, (_, v))| (n, v)).collect()
}

/// Converts every model fixture to q8_0 and f16, traces each from both trace inputs with
/// `trace(model, inputs, out)`, and bounds the error vs the float64 reference of each of `names`
/// by max(2 × the format's inherent error, `floor`) (the inherent error: the reference computed
/// with the weights quantized and dequantized, `expected_quant.safetensors`). Returns a table of
/// the figures and the failures.
/// `targets`: the formats to convert to, each with the key prefix of its float64 reference in
/// `expected_quant.safetensors` (`f16`, `q8_0`: weights on the grid; `q8_0_i8`: the int8
/// activations too).
pub fn check_converted(
    label: &str,
    names: &[&str],
    floor: f64,
    targets: &[(ftact_offline::convert::Target, &str)],
    trace: impl Fn(&Path, &Path, &Path),
) -> (Vec<String>, Vec<String>) {
    use ftact_offline::convert;
    let mut failures = Vec::new();
    let mut table =
        vec![format!("{:<40} {:<7} {:<6} {:<15} {:>10} {:>10} {:>10} {:>7}", "fixture", "ref", "input", "tensor", "inherent", label, "vs q-ref", "ratio")];
    for fx in model_fixtures() {
        let name = fx.file_name().unwrap().to_string_lossy().to_string();
        let exp = read_f64(&fx.join("expected.safetensors"));
        let qexp = read_f64(&fx.join("expected_quant.safetensors"));
        let dir = scratch(&format!("{label}-quant-{name}"));
        for &(t, key) in targets {
            let model = dir.join(t.name());
            convert::convert(&fx.join("model"), &model, t, |_, _| {}).unwrap_or_else(|e| panic!("{name}: convert {}: {e}", t.name()));
            for (input, tag) in [("trace_embeds.safetensors", ""), ("trace_image.safetensors", "image/")] {
                let out = dir.join(format!("{}-{}.safetensors", t.name(), tag.trim_end_matches('/')));
                trace(&model, &fx.join(input), &out);
                let got = read_all(&out);
                for n in names {
                    let r = &exp[&format!("{n}.f64")];
                    let q = qexp.get(&format!("{key}/{tag}{n}")).unwrap_or_else(|| panic!("{name}: no {key}/{tag}{n} in expected_quant"));
                    let g = &got[*n].1;
                    assert_eq!(g.len(), r.len(), "{name} {n}");
                    let inherent = rel_l2(q, r);
                    let err = rel_l2(g, r);
                    let vs_q = rel_l2(g, q);
                    let bound = (2.0 * inherent).max(floor);
                    let path = if tag.is_empty() { "embeds" } else { "image" };
                    let ratio = if inherent > 0.0 { format!("{:.2}", err / inherent) } else { "exact".into() };
                    table.push(format!("{name:<40} {key:<7} {path:<6} {n:<15} {inherent:>10.2e} {err:>10.2e} {vs_q:>10.2e} {ratio:>7}"));
                    if err.is_nan() || err > bound {
                        failures.push(format!("{name} {key} {path} {n}: {label} {err:.3e} > bound {bound:.3e} (inherent {inherent:.3e})"));
                    }
                }
            }
        }
    }
    (table, failures)
}

/// The GPU context, or None (test skipped, saying so) when there is no adapter and
/// FTACT_REQUIRE_GPU is not 1 (CI sets it, with Mesa's llvmpipe installed: there the GPU tests
/// fail instead). Any other context error fails.
pub fn gpu_context() -> Option<std::sync::Arc<ftact_gpu::GpuContext>> {
    ftact_gpu::testing::context()
}

/// A STORED zip archive of `entries` (name, bytes), as torch.save lays it out (no ZIP64).
pub fn stored_zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut z = Vec::new();
    let mut central = Vec::new();
    for (name, data) in entries {
        let off = z.len() as u32;
        z.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        z.extend_from_slice(&[20, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // version, flags, method, time, date, crc
        z.extend_from_slice(&(data.len() as u32).to_le_bytes());
        z.extend_from_slice(&(data.len() as u32).to_le_bytes());
        z.extend_from_slice(&(name.len() as u16).to_le_bytes());
        z.extend_from_slice(&0u16.to_le_bytes());
        z.extend_from_slice(name.as_bytes());
        z.extend_from_slice(data);
        central.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        central.extend_from_slice(&[20, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        central.extend_from_slice(&(data.len() as u32).to_le_bytes());
        central.extend_from_slice(&(data.len() as u32).to_le_bytes());
        central.extend_from_slice(&(name.len() as u16).to_le_bytes());
        central.extend_from_slice(&[0u8; 12]); // extra len, comment len, disk, internal, external attrs
        central.extend_from_slice(&off.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
    }
    let cd = z.len() as u32;
    z.extend_from_slice(&central);
    z.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    z.extend_from_slice(&[0, 0, 0, 0]);
    z.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    z.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    z.extend_from_slice(&(central.len() as u32).to_le_bytes());
    z.extend_from_slice(&cd.to_le_bytes());
    z.extend_from_slice(&0u16.to_le_bytes());
    z
}

/// Nested values: `depth` lists, tuples, dicts or a mix of them, as a pickle.
pub fn nested_pickle(kind: &str, depth: usize) -> Vec<u8> {
    let mut p = b"\x80\x02".to_vec();
    match kind {
        "list" => {
            p.extend(std::iter::repeat_n(b']', depth));
            p.extend(std::iter::repeat_n(b'a', depth - 1));
        }
        "tuple" => {
            p.push(b')');
            p.extend(std::iter::repeat_n(0x85u8, depth - 1)); // TUPLE1 around the one below
        }
        "marktuple" => {
            p.extend(std::iter::repeat_n(b'(', depth));
            p.extend(std::iter::repeat_n(b't', depth));
        }
        "dict" => {
            for _ in 0..depth {
                p.extend_from_slice(b"}K\x01");
            }
            p.push(b'N');
            p.extend(std::iter::repeat_n(b's', depth));
        }
        "mixed" => {
            // list > dict > tuple > list > ...: each level is one opening and one closing op
            let mut close = Vec::new();
            for i in 0..depth {
                match i % 3 {
                    0 => {
                        p.push(b']');
                        close.push(&b"a"[..]);
                    }
                    1 => {
                        p.extend_from_slice(b"}K\x07");
                        close.push(&b"s"[..]);
                    }
                    _ => {
                        p.push(b'(');
                        close.push(&b"t"[..]);
                    }
                }
            }
            p.push(b'N');
            for c in close.iter().rev() {
                p.extend_from_slice(c);
            }
        }
        _ => unreachable!(),
    }
    p.push(b'.');
    p
}
