//! Issue 13's layering rules, checked on the source tree (README "One forward per
//! architecture"): tensor names are spelled only by the weight structs (model/src/arch/ and
//! model/src/linear.rs), and no executor (runtime/src/exec/) names an architecture or a stage.

use std::path::{Path, PathBuf};

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The string literals of a line (the text between pairs of unescaped double quotes).
fn literals(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut inside, mut esc) = (Vec::new(), String::new(), false, false);
    for c in line.chars() {
        match (inside, esc, c) {
            (true, false, '\\') => esc = true,
            (true, false, '"') => {
                out.push(std::mem::take(&mut cur));
                inside = false;
            }
            (true, _, c) => {
                cur.push(c);
                esc = false;
            }
            (false, _, '"') => inside = true,
            _ => {}
        }
    }
    out
}

#[test]
fn only_the_weight_structs_spell_tensor_names() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    for d in ["model/src", "runtime/src", "gpu/src", "firmware_api/src", "src"] {
        rust_files(&root.join(d), &mut files);
    }
    const NAME_PARTS: &[&str] = &[".weight", ".bias", "_proj", "layernorm", "embed_tokens", "blocks.", "layers.", "{p}."];
    let mut found = Vec::new();
    let mut scanned = 0;
    for f in &files {
        let rel = f.strip_prefix(root).unwrap().to_string_lossy().to_string();
        if rel.starts_with("model/src/arch/") || rel == "model/src/linear.rs" {
            continue;
        }
        scanned += 1;
        for (i, line) in std::fs::read_to_string(f).unwrap().lines().enumerate() {
            for lit in literals(line) {
                if NAME_PARTS.iter().any(|p| lit.contains(p)) {
                    found.push(format!("{rel}:{}: {lit:?}", i + 1));
                }
            }
        }
    }
    assert!(scanned > 30, "only {scanned} files scanned");
    // the check itself finds names where they are spelled
    let arch = std::fs::read_to_string(root.join("model/src/arch/text.rs")).unwrap();
    assert!(arch.lines().flat_map(literals).any(|l| NAME_PARTS.iter().any(|p| l.contains(p))), "the scan misses the weight structs' names");
    assert!(found.is_empty(), "tensor names outside the weight structs:\n{}", found.join("\n"));
}

#[test]
fn executors_name_no_architecture() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    rust_files(&root.join("runtime/src/exec"), &mut files);
    assert!(files.len() >= 2, "{files:?}");
    const WORDS: &[&str] = &["qwen", "rdt", "vision", "visual", "decoder", "prefill", "latent", "spatial", "waypoint", "action"];
    let mut found = Vec::new();
    for f in &files {
        for (i, line) in std::fs::read_to_string(f).unwrap().lines().enumerate() {
            let l = line.to_lowercase();
            for w in WORDS {
                if l.contains(w) {
                    found.push(format!("{}:{}: `{w}` in {line:?}", f.display(), i + 1));
                }
            }
        }
    }
    assert!(found.is_empty(), "an executor names an architecture or a stage:\n{}", found.join("\n"));
}
