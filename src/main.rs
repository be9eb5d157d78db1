//! `ftact`: the command-line tool. `trace` runs one step and writes every named intermediate
//! (DESIGN §3), `synth` writes a random model of a preset.

mod trace;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use ftact_model::Config;
use ftact_quant::WType;

const USAGE: &str = "\
ftact — on-robot inference for Fast-ThinkAct-style VLA policies

usage:
  ftact trace --model DIR --inputs IN.safetensors --out OUT.safetensors [--threads N]
  ftact synth --preset tiny|small|3b --out DIR [--seed N] [--dtype f32|bf16]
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
    if argv.is_empty() {
        eprint!("{USAGE}");
        return ExitCode::from(2);
    }
    let cmd = argv.remove(0);
    let args = Args { rest: argv };
    let r = match cmd.as_str() {
        "trace" => cmd_trace(args),
        "synth" => cmd_synth(args),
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
    a.done()?;
    let summary = trace::run(&model, &inputs, &out, threads).map_err(|e| e.to_string())?;
    print!("{summary}");
    Ok(())
}

fn cmd_synth(mut a: Args) -> Result<(), String> {
    let preset = a.need("--preset")?;
    let out = PathBuf::from(a.need("--out")?);
    let seed: u64 = match a.take("--seed")? {
        None => 0,
        Some(s) => s.parse().map_err(|_| format!("--seed: expected an unsigned integer, found `{s}`"))?,
    };
    let wtype = match a.take("--dtype")?.as_deref() {
        None | Some("f32") => WType::F32,
        Some("bf16") => WType::BF16,
        Some(o) => return Err(format!("--dtype: expected f32 or bf16, found `{o}`")),
    };
    a.done()?;
    synth(&preset, &out, seed, wtype)
}

fn synth(preset: &str, out: &Path, seed: u64, wtype: WType) -> Result<(), String> {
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
