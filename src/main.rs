//! `ftact`: the command-line tool. `trace` runs one step and writes every named intermediate
//! (DESIGN §3), `synth` writes a random model of a preset.

mod convert;
mod demo;
mod inspect;
mod png_io;
mod trace;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use ftact_model::engine::Backend;
use ftact_model::Config;
use ftact_quant::WType;

const USAGE: &str = "\
ftact — on-robot inference for Fast-ThinkAct-style VLA policies

usage:
  ftact demo [--preset small|tiny|3b] [--model DIR] [--image FRAME.png] [--steps N] [--threads N] [--out OUT.png]
             [--backend cpu|wgpu]
  ftact run --model DIR --image FRAME.png [--image ...] --instruction-ids 1,2,3 --state 0.1,0.2,...
            [--seed N] [--overlay OUT.png] [--json] [--threads N] [--backend cpu|wgpu]
  ftact import-rdt --rdt DIR --into MODEL_DIR
  ftact convert --model IN --out OUT --weights f16|q8_0
  ftact inspect DIR
  ftact trace --model DIR --inputs IN.safetensors --out OUT.safetensors [--threads N] [--backend cpu|wgpu]
  ftact synth --preset tiny|small|3b --out DIR [--seed N] [--dtype f32|bf16|f16|q8_0]
  ftact help
";

/// Presets are compiled in so that `synth` works from any directory.
pub const PRESETS: &[(&str, &str, &str)] = &[
    ("tiny", include_str!("../presets/tiny/config.json"), include_str!("../presets/tiny/ftact.json")),
    ("small", include_str!("../presets/small/config.json"), include_str!("../presets/small/ftact.json")),
    ("3b", include_str!("../presets/3b/config.json"), include_str!("../presets/3b/ftact.json")),
];

struct Args {
    rest: Vec<String>,
}

impl Args {
    fn take(&mut self, flag: &str) -> Result<Option<String>, String> {
        match self.rest.iter().position(|a| a == flag) {
            None => Ok(None),
            Some(i) => {
                if i + 1 >= self.rest.len() {
                    return Err(format!("{flag} needs a value"));
                }
                let v = self.rest.remove(i + 1);
                self.rest.remove(i);
                Ok(Some(v))
            }
        }
    }
    fn need(&mut self, flag: &str) -> Result<String, String> {
        self.take(flag)?.ok_or_else(|| format!("{flag} is required"))
    }
    fn done(self) -> Result<(), String> {
        match self.rest.first() {
            Some(a) => Err(format!("unexpected argument `{a}`")),
            None => Ok(()),
        }
    }
}

fn main() -> ExitCode {
    let mut argv: Vec<String> = std::env::args().skip(1).collect();
    // no command: the demo, the embedded default
    let cmd = if argv.is_empty() { "demo".to_string() } else { argv.remove(0) };
    let args = Args { rest: argv };
    let r = match cmd.as_str() {
        "trace" => cmd_trace(args),
        "synth" => cmd_synth(args),
        "demo" => cmd_demo(args),
        "run" => cmd_run(args),
        "import-rdt" => cmd_import_rdt(args),
        "convert" => cmd_convert(args),
        "inspect" => cmd_inspect(args),
        "help" | "--help" | "-h" => {
            print!("{USAGE}");
            Ok(())
        }
        other => Err(format!("unknown command `{other}`\n\n{USAGE}")),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// `--backend cpu|wgpu` (default cpu).
fn backend(a: &mut Args) -> Result<Backend, String> {
    match a.take("--backend")?.as_deref() {
        None | Some("cpu") => Ok(Backend::Cpu),
        Some("wgpu") => Ok(Backend::Wgpu),
        Some(b) => Err(format!("--backend: expected `cpu` or `wgpu`, found `{b}`")),
    }
}

fn threads(a: &mut Args) -> Result<usize, String> {
    match a.take("--threads")? {
        None => Ok(0),
        Some(t) => t.parse().map_err(|_| format!("--threads: expected a number, found `{t}`")),
    }
}

fn cmd_trace(mut a: Args) -> Result<(), String> {
    let model = PathBuf::from(a.need("--model")?);
    let inputs = PathBuf::from(a.need("--inputs")?);
    let out = PathBuf::from(a.need("--out")?);
    let threads = threads(&mut a)?;
    let backend = backend(&mut a)?;
    a.done()?;
    let summary = trace::run_with(&model, &inputs, &out, threads, backend).map_err(|e| e.to_string())?;
    print!("{summary}");
    Ok(())
}

fn cmd_demo(mut a: Args) -> Result<(), String> {
    let preset = a.take("--preset")?.unwrap_or_else(|| "small".into());
    let model = a.take("--model")?.map(PathBuf::from);
    let image = a.take("--image")?.map(PathBuf::from);
    let steps = match a.take("--steps")? {
        None => 3,
        Some(s) => s.parse().map_err(|_| format!("--steps: expected a number, found `{s}`"))?,
    };
    let out = PathBuf::from(a.take("--out")?.unwrap_or_else(|| "ftact-demo.png".into()));
    let threads = threads(&mut a)?;
    let backend = backend(&mut a)?;
    a.done()?;
    demo::demo(&preset, model, image, steps, threads, backend, &out)
}

fn list<T: std::str::FromStr>(flag: &str, s: &str) -> Result<Vec<T>, String> {
    if s.trim().is_empty() {
        return Ok(Vec::new());
    }
    s.split(',').map(|x| x.trim().parse::<T>().map_err(|_| format!("{flag}: `{x}` is not a number"))).collect()
}

fn cmd_run(mut a: Args) -> Result<(), String> {
    let model = PathBuf::from(a.need("--model")?);
    let mut images = Vec::new();
    while let Some(i) = a.take("--image")? {
        images.push(PathBuf::from(i));
    }
    if images.is_empty() {
        return Err("--image is required (once per camera of the template)".into());
    }
    let instruction = list::<i64>("--instruction-ids", &a.need("--instruction-ids")?)?;
    let state = list::<f32>("--state", &a.take("--state")?.unwrap_or_default())?;
    let seed = match a.take("--seed")? {
        None => 0,
        Some(s) => s.parse().map_err(|_| format!("--seed: expected an unsigned integer, found `{s}`"))?,
    };
    let overlay = a.take("--overlay")?.map(PathBuf::from);
    let json = match a.rest.iter().position(|x| x == "--json") {
        Some(i) => {
            a.rest.remove(i);
            true
        }
        None => false,
    };
    let threads = threads(&mut a)?;
    let backend = backend(&mut a)?;
    a.done()?;
    demo::run(demo::RunArgs { model, images, instruction, state, seed, overlay, json, threads, backend })
}

fn cmd_import_rdt(mut a: Args) -> Result<(), String> {
    let rdt = PathBuf::from(a.need("--rdt")?);
    let into = PathBuf::from(a.need("--into")?);
    a.done()?;
    let report = ftact_model::import_rdt::import_rdt(&rdt, &into).map_err(|e| e.to_string())?;
    print!("{report}");
    Ok(())
}

fn cmd_convert(mut a: Args) -> Result<(), String> {
    let model = PathBuf::from(a.need("--model")?);
    let out = PathBuf::from(a.need("--out")?);
    let weights = a.need("--weights")?;
    a.done()?;
    print!("{}", convert::convert(&model, &out, &weights)?);
    Ok(())
}

fn cmd_inspect(mut a: Args) -> Result<(), String> {
    if a.rest.is_empty() {
        return Err("inspect needs a model directory".into());
    }
    let dir = PathBuf::from(a.rest.remove(0));
    a.done()?;
    print!("{}", inspect::inspect(&dir)?);
    Ok(())
}

fn cmd_synth(mut a: Args) -> Result<(), String> {
    let preset = a.need("--preset")?;
    let out = PathBuf::from(a.need("--out")?);
    let seed: u64 = match a.take("--seed")? {
        None => 0,
        Some(s) => s.parse().map_err(|_| format!("--seed: expected an unsigned integer, found `{s}`"))?,
    };
    let dtype = a.take("--dtype")?;
    a.done()?;
    match dtype.as_deref() {
        None | Some("f32") => synth(&preset, &out, seed, WType::F32),
        Some("bf16") => synth(&preset, &out, seed, WType::BF16),
        // straight into the converted format (the 3b preset in q8_0 is 5.3 GB; no 20 GB f32 file first)
        Some(t @ ("q8_0" | "f16")) => {
            let (_, c, f) = PRESETS.iter().find(|p| p.0 == preset).ok_or_else(|| format!("unknown preset `{preset}` (expected tiny, small or 3b)"))?;
            let cfg = Config::parse(c, f).map_err(|e| format!("preset `{preset}`: {e}"))?;
            let target = ftact_model::convert::Target::parse(t).ok_or_else(|| format!("--dtype `{t}`"))?;
            ftact_model::convert::synth_converted(&cfg, c, f, &out, seed, target, |_, _| {}).map_err(|e| e.to_string())
        }
        Some(o) => Err(format!("--dtype: expected f32, bf16, f16 or q8_0, found `{o}`")),
    }
}

pub(crate) fn synth(preset: &str, out: &Path, seed: u64, wtype: WType) -> Result<(), String> {
    let (_, cfg_json, ft_json) = PRESETS
        .iter()
        .find(|p| p.0 == preset)
        .ok_or_else(|| format!("unknown preset `{preset}` (expected tiny, small or 3b)"))?;
    let cfg = Config::parse(cfg_json, ft_json).map_err(|e| format!("preset `{preset}`: {e}"))?;
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last = 0usize;
    ftact_model::synth::write_weights(&cfg, out, seed, wtype, |done, total| {
        let pct = done * 100 / total.max(1);
        if tty && pct != last {
            last = pct;
            eprint!("\rsynth {preset}: {pct:3}% of {:.2} GB", total as f64 / 1e9);
        }
    })
    .map_err(|e| e.to_string())?;
    if tty {
        eprintln!();
    }
    // The JSON files last: a directory is a model only once its weights are complete.
    std::fs::write(out.join("config.json"), cfg_json).map_err(|e| format!("{}: {e}", out.display()))?;
    std::fs::write(out.join("ftact.json"), ft_json).map_err(|e| format!("{}: {e}", out.display()))?;
    Ok(())
}
