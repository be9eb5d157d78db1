//! The C/C++ test harness: installs the library built for this test run (the cdylib and
//! staticlib that cargo put beside the test binary's `deps/` folder, built with the
//! `test-hooks` feature through the crate's self dev-dependency) into a scratch prefix with
//! `install.sh`, compiles C/C++ programs with the system's gcc/g++ through pkg-config, exports
//! fixtures as raw files and runs the programs.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub fn crate_dir() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

pub fn repo_dir() -> PathBuf {
    crate_dir().parent().unwrap().to_path_buf()
}

pub fn fixture(name: &str) -> PathBuf {
    repo_dir().join("tests/fixtures").join(name)
}

/// The fixtures with an action model (all of the plan fixtures).
pub const FIXTURES: &[&str] = &[
    "f32_hub_cfg4_gqa2_1img",
    "bf16_hub_cfg5_gqa3_2img_timmvar",
    "bf16_t5_cfg4_gqa2_56sq_ddimx0",
    "bf16_t5_cfg5_gqa4_2img_lmhead_sharded",
    "f32_t5_cfg4_mha_112sq_bridge3",
];

/// A fresh scratch directory under the target dir.
pub fn scratch(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("ffi-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The libftact.so / libftact.a of this test build. The crate's self dev-dependency (with the
/// `test-hooks` feature) builds them into the test binary's own `deps/` folder; the copies in
/// target/<profile>/ are those of a plain `cargo build` (without the hooks).
pub fn build_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().to_path_buf();
    for f in ["libftact.so", "libftact.a"] {
        assert!(dir.join(f).is_file(), "{} not found beside the test binary", dir.join(f).display());
    }
    let syms = Command::new("nm").args(["-D", "--defined-only"]).arg(dir.join("libftact.so")).output();
    if let Ok(o) = syms {
        assert!(
            String::from_utf8_lossy(&o.stdout).contains("ftact_test_park_plan"),
            "{} was built without the test-hooks feature (overwritten by a plain build?): touch firmware_api/src/lib.rs",
            dir.join("libftact.so").display()
        );
    }
    dir
}

pub fn run(cmd: &mut Command) -> String {
    let shown = format!("{cmd:?}");
    let out = cmd.output().unwrap_or_else(|e| panic!("cannot run {shown}: {e}"));
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("$ {shown}\n{text}");
    assert!(out.status.success(), "{shown} failed ({}):\n{text}", out.status);
    text
}

/// The scratch prefix with the installed library, header and ftact.pc (once per test binary).
pub fn prefix() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let p = scratch("prefix");
        run(Command::new("sh").arg(crate_dir().join("install.sh")).arg(&p).arg(build_dir()));
        p
    })
}

fn have(tool: &str) -> bool {
    Command::new(tool).arg("--version").output().map(|o| o.status.success()).unwrap_or(false)
}

pub fn have_valgrind() -> bool {
    have("valgrind")
}

/// Compiler and linker flags from the installed ftact.pc (`--static`: with Libs.private).
/// Without pkg-config the same flags are spelled out from the prefix.
pub fn pkg_flags(static_link: bool) -> Vec<String> {
    let p = prefix();
    let lib = p.join("lib");
    if have("pkg-config") {
        let mut c = Command::new("pkg-config");
        c.env("PKG_CONFIG_PATH", lib.join("pkgconfig"));
        c.arg("--cflags").arg("--libs");
        if static_link {
            c.arg("--static");
        }
        c.arg("ftact");
        let out = run(&mut c);
        let mut f: Vec<String> = out.split_whitespace().map(str::to_string).collect();
        if static_link {
            // -lftact must resolve to the archive, not the shared library beside it
            for x in f.iter_mut() {
                if x == "-lftact" {
                    *x = lib.join("libftact.a").display().to_string();
                }
            }
        } else {
            f.push(format!("-Wl,-rpath,{}", lib.display()));
        }
        f
    } else {
        let mut f = vec![format!("-I{}", p.join("include").display())];
        if static_link {
            f.push(lib.join("libftact.a").display().to_string());
            f.extend("-lgcc_s -lutil -lrt -lpthread -lm -ldl -lc".split(' ').map(str::to_string));
        } else {
            f.extend([format!("-L{}", lib.display()), "-lftact".into(), format!("-Wl,-rpath,{}", lib.display())]);
        }
        f
    }
}

/// Compiles C (`.c`) or C++ sources into `out` against the installed library.
pub fn compile(srcs: &[PathBuf], out: &Path, static_link: bool, extra: &[&str]) -> PathBuf {
    let cxx = srcs.iter().any(|s| s.extension().is_some_and(|e| e == "cpp"));
    let mut c = Command::new(if cxx { "g++" } else { "gcc" });
    c.arg(if cxx { "-std=c++17" } else { "-std=c11" });
    c.args(["-O1", "-g", "-Wall", "-Wextra", "-Werror", "-D_GNU_SOURCE"]);
    c.arg(format!("-I{}", crate_dir().join("tests/c").display()));
    c.args(srcs).arg("-o").arg(out);
    c.args(extra);
    c.args(pkg_flags(static_link));
    c.args(["-lpthread", "-lm"]);
    run(&mut c);
    out.to_path_buf()
}

// ---- fixtures as raw files -----------------------------------------------------------------

/// name → (dtype, shape, raw little-endian bytes) of a safetensors file.
pub fn safetensors(path: &Path) -> std::collections::BTreeMap<String, (String, Vec<usize>, Vec<u8>)> {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let h: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
    let data = &b[8 + n..];
    let mut m = std::collections::BTreeMap::new();
    for (k, v) in h.as_object().unwrap() {
        if k == "__metadata__" {
            continue;
        }
        let dt = v["dtype"].as_str().unwrap().to_string();
        let shape = v["shape"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap() as usize).collect();
        let o = v["data_offsets"].as_array().unwrap();
        let (a, z) = (o[0].as_u64().unwrap() as usize, o[1].as_u64().unwrap() as usize);
        m.insert(k.clone(), (dt, shape, data[a..z].to_vec()));
    }
    m
}

fn f64_bytes(dt: &str, raw: &[u8]) -> Vec<u8> {
    match dt {
        "F64" => raw.to_vec(),
        "F32" => raw.chunks(4).flat_map(|c| (f32::from_le_bytes(c.try_into().unwrap()) as f64).to_le_bytes()).collect(),
        d => panic!("reference dtype {d}"),
    }
}

/// Writes the fixture's raw inputs and reference outputs for the C programs (see tests/c/common.h).
pub fn export_fixture(name: &str, dir: &Path) {
    let fx = fixture(name);
    let inp = safetensors(&fx.join("inputs.safetensors"));
    let exp = safetensors(&fx.join("expected.safetensors"));
    std::fs::create_dir_all(dir).unwrap();
    let (_, shape, px) = &inp["image"];
    let (n, h, w) = if shape.len() == 3 { (1, shape[0], shape[1]) } else { (shape[0], shape[1], shape[2]) };
    std::fs::write(dir.join("frames.u8"), px).unwrap();
    std::fs::write(dir.join("ids.i64"), &inp["instruction_ids"].2).unwrap();
    std::fs::write(dir.join("state.f32"), &inp["state"].2).unwrap();
    std::fs::write(dir.join("noise.f32"), &inp["noise"].2).unwrap();
    if let Some((_, _, m)) = inp.get("action_mask") {
        std::fs::write(dir.join("mask.f32"), m).unwrap();
    }
    let seed = i64::from_le_bytes(inp["seed"].2[..8].try_into().unwrap()) as u64;
    // does the seed draw exactly the fixture's noise? (then the C test also checks seeded noise)
    let noise: Vec<f32> = inp["noise"].2.chunks(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    let mut drawn = vec![0f32; noise.len()];
    ftact_model::rng::Xoshiro256::seeded(seed).normals(&mut drawn);
    let noise_is_seed = (drawn == noise) as i32;
    for t in ["waypoints", "actions"] {
        let (dt, _, raw) = exp.get(&format!("{t}.f64")).unwrap_or(&exp[t]);
        std::fs::write(dir.join(format!("{t}.f64")), f64_bytes(dt, raw)).unwrap();
    }
    std::fs::write(dir.join("meta.txt"), format!("{n} {h} {w} {seed} {noise_is_seed}\n")).unwrap();
}

/// A model directory whose weights file is garbage (configs intact).
pub fn corrupt_model(dir: &Path) -> PathBuf {
    let src = fixture(FIXTURES[0]).join("model");
    std::fs::create_dir_all(dir).unwrap();
    for f in ["config.json", "ftact.json"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    let mut bad = 1_000_000u64.to_le_bytes().to_vec(); // header length past the end of the file
    bad.extend_from_slice(b"{\"x\": not json");
    std::fs::write(dir.join("model.safetensors"), bad).unwrap();
    dir.to_path_buf()
}

/// A random model of the `tiny` preset (the demo model).
pub fn tiny_model(dir: &Path) -> PathBuf {
    let cfg_s = std::fs::read_to_string(repo_dir().join("presets/tiny/config.json")).unwrap();
    let ft_s = std::fs::read_to_string(repo_dir().join("presets/tiny/ftact.json")).unwrap();
    let cfg = ftact_model::Config::parse(&cfg_s, &ft_s).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    ftact_offline::synth::write_weights(&cfg, dir, 7, ftact_quant::WType::F32, |_, _| {}).unwrap();
    std::fs::write(dir.join("config.json"), cfg_s).unwrap();
    std::fs::write(dir.join("ftact.json"), ft_s).unwrap();
    dir.to_path_buf()
}

/// The `tiny` preset's tokenizer.json (a truncated Qwen2 vocabulary matching its 512 ids).
pub fn tiny_tokenizer_json() -> PathBuf {
    repo_dir().join("presets/tiny/tokenizer.json")
}

/// The `tiny` preset's tokenizer.
pub fn tiny_tokenizer() -> ftact_model::tokenizer::Tokenizer {
    ftact_model::tokenizer::Tokenizer::open(&tiny_tokenizer_json()).unwrap()
}

/// Writes `texts` for the C programs into `dir`: texts.txt, one a line, and ids.txt, the tiny
/// tokenizer's ids of each (at most 16, the tiny model's max_instruction_tokens), space-separated.
pub fn export_texts(dir: &Path, texts: &[&str]) -> PathBuf {
    let tok = tiny_tokenizer();
    let ids: Vec<String> = texts
        .iter()
        .map(|t| {
            assert!(!t.contains('\n'), "{t:?}: one text a line");
            let v = tok.encode_to_vec(t, ftact_model::tokenizer::Specials::Refuse).unwrap();
            assert!(v.len() <= 16, "{t:?}: {} tokens", v.len());
            v.iter().map(|i| i.to_string()).collect::<Vec<_>>().join(" ")
        })
        .collect();
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("texts.txt"), texts.join("\n") + "\n").unwrap();
    std::fs::write(dir.join("ids.txt"), ids.join("\n") + "\n").unwrap();
    dir.to_path_buf()
}

/// A random `tiny` model that takes instructions as text: [`tiny_model`] plus the preset's
/// tokenizer.json.
pub fn text_model(dir: &Path) -> PathBuf {
    tiny_model(dir);
    std::fs::copy(tiny_tokenizer_json(), dir.join("tokenizer.json")).unwrap();
    dir.to_path_buf()
}

/// Whether the wgpu backend has an adapter. Without one the GPU tests are skipped, saying so —
/// except under FTACT_REQUIRE_GPU=1 (CI, with Mesa's llvmpipe installed), where they fail.
pub fn gpu_available() -> bool {
    ftact_gpu::testing::context().is_some()
}

/// A version-1 observation of `imgs` and `state` (no mask, noise drawn from `seed`, the model's
/// default control frequency).
pub fn observation(imgs: &[ftact::ftact_image], state: &[f32], seed: u64) -> ftact::ftact_observation {
    ftact::ftact_observation {
        struct_size: std::mem::size_of::<ftact::ftact_observation>() as u32,
        images: imgs.as_ptr(),
        n_images: imgs.len(),
        state: state.as_ptr(),
        n_state: state.len(),
        action_mask: std::ptr::null(),
        n_action_mask: 0,
        noise: std::ptr::null(),
        n_noise: 0,
        seed,
        ctrl_freq: 0.0,
    }
}

/// A version-1 step output writing into `wp` (waypoints) and `ac` (actions), capacities their
/// lengths, every reported field zero.
pub fn step_output(wp: &mut [f32], ac: &mut [f32]) -> ftact::ftact_step_output {
    ftact::ftact_step_output {
        struct_size: std::mem::size_of::<ftact::ftact_step_output>() as u32,
        waypoints: wp.as_mut_ptr(),
        waypoints_capacity: wp.len(),
        actions: ac.as_mut_ptr(),
        actions_capacity: ac.len(),
        plan_seq: 0,
        plan_age_ms: 0.0,
        plan_ms: 0.0,
        act_ms: 0.0,
    }
}
