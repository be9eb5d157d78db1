//! `ftact`: the command-line tool. `trace` runs one step and writes every named intermediate
//! (DESIGN §3), `synth` writes a random model of a preset (with its tokenizer), `scene` draws
//! tabletop scenes with instructions and ground truth (offline/src/scene.rs), `demo` and `run`
//! step the engine as a controller would (the instruction as text or ids), `tokenize` shows what
//! a tokenizer.json makes of a text.
//!
//! Arguments are split by `lexopt`; every value is then checked here (ranges, finiteness, list
//! lengths) before anything is allocated or opened, and a refusal names the flag, the value and
//! the bound. Exit status: 0 success, 1 failure, 2 usage error, 141 stdout closed (src/stdout.rs).

mod convert;
mod demo;
mod eval;
mod inspect;
mod png_io;
mod presets;
mod stdout;
mod tokenize;
mod trace;

use std::ffi::{OsStr, OsString};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use ftact_model::tokenizer::Specials;
use ftact_model::Config;
use ftact_quant::WType;
use ftact_runtime::engine::{Backend, MAX_THREADS};

use stdout::{Fail, EXIT_FAILURE, EXIT_PIPE, EXIT_USAGE};

const EXIT_STATUS: &str = "\
exit status: 0 success; 1 failure (bad model, frame or file); 2 usage error (unknown flag, missing or
bad value); 141 stdout was closed (e.g. `ftact ... | head`), nothing more is printed.
";

const USAGE: &str = "\
ftact — on-robot inference for Fast-ThinkAct-style VLA policies

usage (no command: `ftact demo` with its defaults):
  ftact demo [--preset demo|small|tiny|3b] [--model DIR] [--image FRAME.png | --scene N] [--instruction TEXT | --instruction-ids 1,2,3]
             [--steps N] [--threads N] [--out OUT.png] [--backend cpu|wgpu] [--exact-activations]
  ftact run --model DIR --image FRAME.png [--image ...] (--instruction TEXT | --instruction-ids 1,2,3)
            [--state 0.1,0.2,...] [--seed N] [--overlay OUT.png] [--json] [--threads N] [--backend cpu|wgpu]
            [--exact-activations]
  ftact eval --model DIR [--scenes N] [--seed S] [--json] [--threads N] [--backend cpu|wgpu] [--exact-activations]
  ftact import-rdt --rdt DIR --into MODEL_DIR
  ftact convert --model IN --out OUT --weights f16|q8_0
  ftact inspect DIR
  ftact tokenize [--special] DIR TEXT
  ftact tokenize [--special] --jsonl DIR < STRINGS.jsonl
  ftact trace --model DIR --inputs IN.safetensors --out OUT.safetensors [--threads N] [--backend cpu|wgpu]
              [--exact-activations]
  ftact synth --preset tiny|small|3b --out DIR [--seed N] [--dtype f32|bf16|f16|q8_0]
  ftact scene --out DIR [--seed N] [--count N] [--width W] [--height H] [--horizon H] [--action-dim A]
  ftact help [COMMAND]          this text, or COMMAND's (also `ftact COMMAND --help`)
  ftact --version

";

const DEMO_USAGE: &str = "\
ftact demo: steps a model on a frame and draws the waypoints on it. Without --model, the trained demo
policy (q8_0, embedded in the binary; presets/demo/README.md) is written once into $FTACT_CACHE (else
$XDG_CACHE_HOME/ftact, ~/.cache/ftact); --preset small|tiny|3b synthesizes that preset there instead
(random bf16 weights: the speed of the architecture, waypoints anywhere).

usage: ftact demo [--preset demo|small|tiny|3b] [--model DIR] [--image FRAME.png | --scene N]
                  [--instruction TEXT | --instruction-ids 1,2,3] [--steps N] [--threads N]
                  [--out OUT.png] [--backend cpu|wgpu] [--exact-activations]

  --preset P     demo (default: the trained policy), or tiny, small or 3b (random weights)
  --model DIR    a model directory instead of the preset
  --image FILE   a PNG frame, at most 1920x1080 (default: a new 640x480 tabletop scene, its seed printed)
  --scene N      draw the tabletop scene of seed N, 0..=18446744073709551615 (`ftact scene` writes them)
  --instruction TEXT
                 the instruction, tokenized by the model's tokenizer.json (default: the scene's own
                 task, or \"pick up the red block\" with --image; a model without tokenizer.json gets
                 illustrative ids instead); on the scene, one that names a block of it is compared
                 with its ground truth (printed, and drawn in white with the target framed)
  --instruction-ids IDS
                 the instruction as comma-separated token ids (i64), at most 65536 of them
  --steps N      steps to run, 1..=10000 (default 3)
  --threads N    threads per pool, 0..=256 (0: planner one per core, act on the calling thread)
  --out FILE     the overlay PNG (default ftact-demo.png); replaces only a regular file
  --backend B    cpu (default) or wgpu
  --exact-activations
                 q8_0 models: f32 activations in every matmul (default: the model's
                 quant.activations, int8 unless it says f32)
  -h, --help     this text

";

const RUN_USAGE: &str = "\
ftact run: one step on a model and PNG frames; prints the waypoints and the action chunk.

usage: ftact run --model DIR --image FRAME.png [--image ...] (--instruction TEXT | --instruction-ids 1,2,3)
                 [--state 0.1,0.2,...] [--seed N] [--overlay OUT.png] [--json] [--threads N] [--backend cpu|wgpu]
                 [--exact-activations]

  --model DIR            the model directory
  --image FILE           a PNG frame, once per image block of the template, at most 1920x1080
  --instruction TEXT     the instruction, tokenized by the model's tokenizer.json (refused: empty text,
                         the text of an added token such as <|im_start|>, more than
                         prompt.max_instruction_tokens tokens; `ftact tokenize` shows the ids)
  --instruction-ids IDS  the instruction as comma-separated token ids (i64), at most 65536 of them;
                         exactly one of --instruction and --instruction-ids
  --state VALUES         comma-separated f32 values (finite), one per action dimension (default: all zeros)
  --seed N               the initial noise's seed, 0..=18446744073709551615 (default 0)
  --overlay FILE         also write the first frame with the waypoints drawn; replaces only a regular file
  --json                 print one JSON object instead of text (instruction, instruction_ids, waypoints,
                         actions, plan_seq, ms)
  --threads N            threads per pool, 0..=256 (0: planner one per core, act on the calling thread)
  --backend B            cpu (default) or wgpu
  --exact-activations    q8_0 models: f32 activations in every matmul (default: the model's
                         quant.activations, int8 unless it says f32)
  -h, --help             this text

";

const EVAL_USAGE: &str = "\
ftact eval: a model judged on generated tabletop scenes (offline/src/scene.rs): each 640x480 frame is
stepped with the scene's own instruction and the gripper's start as the state (frame x, y, height 0,
open), as `ftact demo` does, and compared with the scene's ground truth.
usage: ftact eval --model DIR [--scenes N] [--seed S] [--json] [--threads N] [--backend cpu|wgpu]
                  [--exact-activations]
  --model DIR     the model directory (with tokenizer.json)
  --scenes N      scenes, 1..=100000 (default 100)
  --seed S        the first scene's seed; scene i has seed S + i, and its noise seed too (default 0;
                  tools/train trains on seeds from 1000000 on)
  --json          print one JSON object instead of text, with the missed scenes listed (`failed`:
                  seed, kind, error in pixels, the final waypoint and where the task ends)
  --threads N     threads per pool, 0..=256 (0: planner one per core, act on the calling thread)
  --backend B     cpu (default) or wgpu
  --exact-activations
                  q8_0 models: f32 activations in every matmul (default: the model's
                  quant.activations, int8 unless it says f32)
  -h, --help      this text
reported: success (the last single-arm waypoint on the target block's footprint, placed where the
task ends: the block for pick and move, its new place for \"next to\", the pushing gripper's end for a
push), the final-waypoint error to that point (pixels of the frame, fraction of its width), the
mean |action - ground truth| over the chunk, success per task kind, and the mean step time.
";
const TRACE_USAGE: &str = "\
ftact trace: one step from a safetensors file of inputs, writing every named intermediate (DESIGN §3).
Exits 1 (after writing OUT, for debugging) when an output tensor holds NaN or Inf.

usage: ftact trace --model DIR --inputs IN.safetensors --out OUT.safetensors [--threads N] [--backend cpu|wgpu]
                   [--exact-activations]

  --model DIR     the model directory
  --inputs FILE   the inputs (image | pixel_values | vision_embeds, image_grid_thw,
                  instruction_ids | instruction | input_ids, state, action_mask, noise | seed);
                  `instruction` is text as UTF-8 bytes (U8 [n]), tokenized by the model's tokenizer.json
                  under the rules of `run --instruction`, its ids written as the output `instruction_ids`
  --out FILE      the outputs; replaces only a regular file
  --threads N     0..=256 (0: one per core)
  --backend B     cpu (default) or wgpu
  --exact-activations
                  q8_0 models: f32 activations in every matmul (default: the model's
                  quant.activations, int8 unless it says f32)
  -h, --help      this text

";

const SYNTH_USAGE: &str = "\
ftact synth: writes a model of a preset with random weights.

usage: ftact synth --preset tiny|small|3b --out DIR [--seed N] [--dtype f32|bf16|f16|q8_0]

  --preset P     tiny, small or 3b
  --out DIR      the model directory (created; an existing directory is written into, anything else refused)
  --seed N       0..=18446744073709551615 (default 0)
  --dtype T      f32 (default), bf16, f16 or q8_0
  -h, --help     this text

";

const SCENE_USAGE: &str = "\
ftact scene: draws tabletop scenes, each with an instruction and its ground truth (the frames of
`ftact demo`, the training data of tools/train/; offline/src/scene.rs says how they are made).

usage: ftact scene --out DIR [--seed N] [--count N] [--width W] [--height H] [--horizon H] [--action-dim A]

  --out DIR        a new (or empty) directory: scene-<seed>.png per scene and scenes.jsonl, one JSON
                   object per line (seed, frame, instruction, kind, target, other, waypoints [5][2],
                   gripper, blocks, actions [horizon][action_dim]); written beside it, then renamed
  --seed N         the first scene's seed; scene i has seed N + i (default 0)
  --count N        scenes, 1..=100000 (default 1)
  --width W        frame width, 1..=4096 (default 640)
  --height H       frame height, 1..=4096 (default 480)
  --horizon H      action chunk rows, 1..=1024 (default 16, the small preset's)
  --action-dim A   action chunk columns, 1..=1024 (default 14, the small preset's)
  -h, --help       this text

";

const IMPORT_USAGE: &str = "\
ftact import-rdt: imports an RDT checkpoint's action model into a model directory.

usage: ftact import-rdt --rdt DIR --into MODEL_DIR

  --rdt DIR      the RDT checkpoint directory
  --into DIR     the model directory to import into
  -h, --help     this text

";

const CONVERT_USAGE: &str = "\
ftact convert: converts a model's weights (format: quant/README.md) into a new directory.

usage: ftact convert --model IN --out OUT --weights f16|q8_0

  --model DIR    the model directory read
  --out DIR      the new model directory (must not exist, or be empty)
  --weights T    f16 or q8_0
  -h, --help     this text

";

const INSPECT_USAGE: &str = "\
ftact inspect: lists a model's tensors, formats, bytes and parameters per component.

usage: ftact inspect DIR

  -h, --help     this text

";

const TOKENIZE_USAGE: &str = "\
ftact tokenize: token ids of a text, with the tokenizer.json of a directory (no weights are read).

usage: ftact tokenize [--special] DIR TEXT
       ftact tokenize [--special] --jsonl DIR < STRINGS.jsonl

  DIR          a directory holding tokenizer.json (a model directory, or the checkpoint's)
  TEXT         the text (any UTF-8); after `--` when it starts with `-`: ftact tokenize DIR -- -text
  --special    parse the text of added tokens (<|im_start|>, <tool_call>, ...) as those tokens;
               without it, their text is ordinary text, as tiktoken's encode_ordinary
  --jsonl      batch: read one JSON string per line from stdin, write one JSON array of ids per
               line (each written before ftact waits for more input); a line that is not a JSON
               string (strict JSON) fails with its line number, after the lines before it were written
  -h, --help   this text

output: a line `ID<TAB>PIECE` per token, then `N tokens: ID,ID,...` (the list as --instruction-ids
takes it). PIECE is the token's bytes in double quotes, with Rust's string escapes (\\n, \\t, \\\", \\\\,
\\u{..} for unprintable characters and combining marks) and \\xNN for each byte that is not valid
UTF-8 on its own (a byte-level token can hold part of a character):

  $ ftact tokenize DIR 'pick up the red block'
  29245\t\"pick\"
  705\t\" up\"
  ...

";

const HELP_USAGE: &str = "\
usage: ftact help [COMMAND]

";

/// Most values in one comma-separated list (`--instruction-ids`, `--state`), checked before the
/// list is allocated; real lists are tens of values.
const MAX_LIST: usize = 65536;
/// `demo --preset`: the trained demo policy, or a preset of random weights (`presets::NAMES`).
const DEMO_PRESETS: &[&str] = &["demo", "tiny", "small", "3b"];
/// `demo --steps` bound: a demo, not a soak.
const MAX_STEPS: usize = 10_000;

/// The subcommands: name, usage text, runner.
type Runner = fn(Vec<OsString>) -> Result<(), Fail>;
const COMMANDS: &[(&str, &str, Runner)] = &[
    ("demo", DEMO_USAGE, cmd_demo),
    ("run", RUN_USAGE, cmd_run),
    ("trace", TRACE_USAGE, cmd_trace),
    ("synth", SYNTH_USAGE, cmd_synth),
    ("scene", SCENE_USAGE, cmd_scene),
    ("eval", EVAL_USAGE, cmd_eval),
    ("import-rdt", IMPORT_USAGE, cmd_import_rdt),
    ("convert", CONVERT_USAGE, cmd_convert),
    ("inspect", INSPECT_USAGE, cmd_inspect),
    ("tokenize", TOKENIZE_USAGE, cmd_tokenize),
    ("help", HELP_USAGE, cmd_help),
];

fn main() -> ExitCode {
    let mut argv: Vec<OsString> = std::env::args_os().skip(1).collect();
    let r = if argv.is_empty() {
        // no command: the demo with its defaults, the README's first step (`cargo run --release`)
        cmd_demo(Vec::new())
    } else {
        let cmd = argv.remove(0);
        match cmd.to_str() {
            Some("-h" | "--help") => stdout::print(&format!("{USAGE}{EXIT_STATUS}")),
            Some("-V" | "--version") => stdout::print(&format!("ftact {}\n", env!("CARGO_PKG_VERSION"))),
            Some(name) => match COMMANDS.iter().find(|c| c.0 == name) {
                Some(&(_, _, run)) => run(argv),
                None => Err(unknown_command(name)),
            },
            None => Err(unknown_command(&cmd.to_string_lossy())),
        }
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(Fail::Pipe) => ExitCode::from(EXIT_PIPE),
        Err(Fail::Usage(e)) => {
            eprint_quiet(&format!("error: {e}\n"));
            ExitCode::from(EXIT_USAGE)
        }
        Err(Fail::Run(e)) => {
            eprint_quiet(&format!("error: {e}\n"));
            ExitCode::from(EXIT_FAILURE)
        }
    }
}

/// stderr without `eprint!`'s panic when stderr itself is closed.
fn eprint_quiet(s: &str) {
    use std::io::Write;
    let _ = std::io::stderr().write_all(s.as_bytes());
}

fn unknown_command(name: &str) -> Fail {
    let names: Vec<&str> = COMMANDS.iter().map(|c| c.0).collect();
    Fail::Usage(format!("unknown command `{}` (commands: {}; `ftact --help` shows the usage)", shown(name), names.join(", ")))
}

/// A caller's value as quoted in a message: at most 64 characters, so a megabyte argument does
/// not become a megabyte message.
fn shown(v: &str) -> String {
    match v.char_indices().nth(64) {
        Some((i, _)) => format!("{}…", &v[..i]),
        None => v.to_string(),
    }
}

/// One subcommand's arguments after splitting: flags with values, switches, positionals.
struct Flags {
    cmd: &'static str,
    vals: Vec<(&'static str, OsString)>,
    switches: Vec<&'static str>,
    pos: Vec<OsString>,
}

fn usage_err(cmd: &str, msg: impl std::fmt::Display) -> Fail {
    Fail::Usage(format!("{msg}\n(`ftact {cmd} --help` shows the usage)"))
}

/// Splits `args` for `cmd`: `valued` flags take a value (those in `repeatable` may repeat),
/// `switches` take none, at most `max_pos` positionals. `-h`/`--help` anywhere prints the usage
/// and yields `None`, even after an error (so `ftact run --threads x --help` helps).
fn parse(
    cmd: &'static str,
    args: Vec<OsString>,
    valued: &[&'static str],
    repeatable: &[&'static str],
    switches: &[&'static str],
    max_pos: usize,
) -> Result<Option<Flags>, Fail> {
    use lexopt::Arg::{Long, Short, Value};
    let usage = COMMANDS.iter().find(|c| c.0 == cmd).map_or("", |c| c.1);
    let mut p = lexopt::Parser::from_args(args);
    let mut f = Flags { cmd, vals: Vec::new(), switches: Vec::new(), pos: Vec::new() };
    let mut err: Option<String> = None;
    let mut help = false;
    loop {
        let arg = match p.next() {
            Ok(Some(a)) => a,
            Ok(None) => break,
            Err(e) => {
                err.get_or_insert(e.to_string());
                break;
            }
        };
        match arg {
            Short('h') | Long("help") => help = true,
            Long(name) => {
                if let Some(&flag) = valued.iter().find(|&&v| v == name) {
                    match p.value() {
                        Ok(v) => {
                            if !repeatable.contains(&flag) && f.vals.iter().any(|(n, _)| *n == flag) {
                                err.get_or_insert(format!("--{flag} given more than once"));
                            }
                            f.vals.push((flag, v));
                        }
                        Err(e) => {
                            err.get_or_insert(e.to_string());
                            break;
                        }
                    }
                } else if let Some(&s) = switches.iter().find(|&&v| v == name) {
                    f.switches.push(s);
                } else if max_pos > 0 {
                    err.get_or_insert(format!("unknown flag `--{}` (a value that starts with `-` goes after `--`)", shown(name)));
                } else {
                    err.get_or_insert(format!("unknown flag `--{}`", shown(name)));
                }
            }
            Value(v) if f.pos.len() < max_pos => f.pos.push(v),
            // a positional that starts with `-` (a text, a path) is given after `--`
            other @ Short(_) if max_pos > 0 => {
                err.get_or_insert(format!("{} (a value that starts with `-` goes after `--`)", other.unexpected()));
            }
            other => {
                err.get_or_insert(other.unexpected().to_string());
            }
        }
    }
    if help {
        stdout::print(&format!("{usage}{EXIT_STATUS}"))?;
        return Ok(None);
    }
    match err {
        Some(e) => Err(usage_err(cmd, e)),
        None => Ok(Some(f)),
    }
}

impl Flags {
    fn raw(&self, flag: &str) -> Option<&OsStr> {
        self.vals.iter().find(|(n, _)| *n == flag).map(|(_, v)| v.as_os_str())
    }
    fn path(&self, flag: &str) -> Option<PathBuf> {
        self.raw(flag).map(PathBuf::from)
    }
    fn need_path(&self, flag: &str) -> Result<PathBuf, Fail> {
        self.path(flag).ok_or_else(|| usage_err(self.cmd, format!("--{flag} is required")))
    }
    /// A value that must be text (numbers, names).
    fn text(&self, flag: &str) -> Result<Option<&str>, Fail> {
        match self.raw(flag) {
            None => Ok(None),
            Some(v) => v.to_str().map(Some).ok_or_else(|| usage_err(self.cmd, format!("--{flag}: `{}` is not UTF-8 text", shown(&v.to_string_lossy())))),
        }
    }
    fn switch(&self, s: &str) -> bool {
        self.switches.contains(&s)
    }
    /// An integer flag in `lo..=hi` (or `default` when absent).
    fn int(&self, flag: &str, lo: u64, hi: u64, default: u64) -> Result<u64, Fail> {
        match self.text(flag)? {
            None => Ok(default),
            Some(raw) => int_in(raw, lo, hi).map_err(|why| usage_err(self.cmd, format!("--{flag}: `{}` {why}", shown(raw)))),
        }
    }
    /// One of `names` (or `default` when absent); `noun` names the thing in the refusal.
    fn choice<'a>(&'a self, flag: &str, noun: &str, names: &[&'a str], default: Option<&'a str>) -> Result<Option<&'a str>, Fail> {
        match self.text(flag)? {
            None => Ok(default),
            Some(v) if names.contains(&v) => Ok(Some(v)),
            Some(v) => Err(usage_err(self.cmd, format!("--{flag}: unknown {noun} `{}` (expected {})", shown(v), names.join(", ")))),
        }
    }
    fn threads(&self) -> Result<usize, Fail> {
        let t = self.int("threads", 0, MAX_THREADS as u64, 0)?;
        usize::try_from(t).map_err(|_| usage_err(self.cmd, format!("--threads: {t} does not fit this machine")))
    }
    fn backend(&self) -> Result<Backend, Fail> {
        Ok(match self.choice("backend", "backend", &["cpu", "wgpu"], Some("cpu"))? {
            Some("wgpu") => Backend::Wgpu,
            _ => Backend::Cpu,
        })
    }
}

/// Parses `raw` as an integer in `lo..=hi`; the error says why, with the range.
fn int_in(raw: &str, lo: u64, hi: u64) -> Result<u64, String> {
    use std::num::IntErrorKind;
    match raw.parse::<i128>() {
        Ok(v) if v >= i128::from(lo) && v <= i128::from(hi) => u64::try_from(v).map_err(|_| format!("is out of range {lo}..={hi}")),
        Ok(_) => Err(format!("is out of range; expected an integer in {lo}..={hi}")),
        Err(e) if matches!(e.kind(), IntErrorKind::PosOverflow | IntErrorKind::NegOverflow) => {
            Err(format!("is out of range; expected an integer in {lo}..={hi}"))
        }
        Err(_) => Err(format!("is not an integer; expected an integer in {lo}..={hi}")),
    }
}

/// A comma-separated list of at most [`MAX_LIST`] values; an empty string is an empty list.
fn list<T>(cmd: &str, flag: &str, raw: &str, what: &str, parse: impl Fn(&str) -> Option<T>) -> Result<Vec<T>, Fail> {
    if raw.trim().is_empty() {
        return Ok(Vec::new());
    }
    // counted before anything is allocated
    let n = raw.split(',').count();
    if n > MAX_LIST {
        return Err(usage_err(cmd, format!("--{flag}: {n} values, more than the bound {MAX_LIST}")));
    }
    let mut v = Vec::with_capacity(n);
    for (i, x) in raw.split(',').enumerate() {
        match parse(x.trim()) {
            Some(t) => v.push(t),
            None => return Err(usage_err(cmd, format!("--{flag}: value {i} (`{}`) is not {what}", shown(x.trim())))),
        }
    }
    Ok(v)
}

fn ids_list(cmd: &str, flag: &str, raw: &str) -> Result<Vec<i64>, Fail> {
    list(cmd, flag, raw, "an integer in -9223372036854775808..=9223372036854775807 (i64)", |x| x.parse::<i64>().ok())
}

fn f32_list(cmd: &str, flag: &str, raw: &str) -> Result<Vec<f32>, Fail> {
    // "NaN", "inf" and 1e39 (Inf in f32) parse; a state must be finite
    list(cmd, flag, raw, "a finite f32 (|x| <= 3.4028235e38, not NaN or Inf)", |x| x.parse::<f32>().ok().filter(|v| v.is_finite()))
}

/// A directory input (`--model`, `--rdt`, `inspect DIR`): it must be a directory, and every
/// file in it a regular file (or a symlink to one), so no loader can block on a FIFO or read a
/// device. `stat` never blocks, whatever the file is; the loaders open with the same rule
/// (`ftact_model::files::open_regular`), this only gives the refusal before any work starts.
pub(crate) fn check_input_dir(flag: &str, dir: &Path) -> Result<(), Fail> {
    let m = std::fs::metadata(dir).map_err(|e| Fail::Run(format!("{flag} {}: {e}", dir.display())))?;
    if !m.is_dir() {
        return Err(Fail::Run(format!("{flag} {}: is {}, not a directory", dir.display(), ftact_model::files::kind_name(m.file_type()))));
    }
    let entries = std::fs::read_dir(dir).map_err(|e| Fail::Run(format!("{flag} {}: {e}", dir.display())))?;
    for e in entries {
        let e = e.map_err(|e| Fail::Run(format!("{flag} {}: {e}", dir.display())))?;
        let p = e.path();
        // a dangling link is left to the loader (it says so if it needs the file)
        if let Ok(m) = std::fs::metadata(&p) {
            if !m.is_file() && !m.is_dir() {
                return Err(Fail::Run(format!(
                    "{}: is {}; only regular files (or symlinks to them) are read",
                    p.display(),
                    ftact_model::files::kind_name(m.file_type())
                )));
            }
        }
    }
    Ok(())
}

/// A file input (`--inputs`): a regular file (or a symlink to one), checked without blocking.
pub(crate) fn check_input_file(path: &Path) -> Result<(), Fail> {
    ftact_model::files::open_regular(path).map(drop).map_err(Fail::from)
}

/// An output file (`--out`, `--overlay`): absent or a regular file, refused before any work.
pub(crate) fn check_output_file(path: &Path) -> Result<(), Fail> {
    ftact_model::files::check_output_target(path).map_err(Fail::from)
}

fn cmd_help(args: Vec<OsString>) -> Result<(), Fail> {
    let Some(f) = parse("help", args, &[], &[], &[], 1)? else { return Ok(()) };
    match f.pos.first() {
        None => stdout::print(&format!("{USAGE}{EXIT_STATUS}")),
        Some(c) => {
            let name = c.to_string_lossy();
            match COMMANDS.iter().find(|x| x.0 == name) {
                Some(x) => stdout::print(&format!("{}{EXIT_STATUS}", x.1)),
                None => Err(unknown_command(&name)),
            }
        }
    }
}

fn cmd_trace(args: Vec<OsString>) -> Result<(), Fail> {
    let Some(f) = parse("trace", args, &["model", "inputs", "out", "threads", "backend"], &[], &["exact-activations"], 0)? else { return Ok(()) };
    let model = f.need_path("model")?;
    let inputs = f.need_path("inputs")?;
    let out = f.need_path("out")?;
    let threads = f.threads()?;
    let backend = f.backend()?;
    check_input_dir("--model", &model)?;
    check_input_file(&inputs)?;
    check_output_file(&out)?;
    let exact = f.switch("exact-activations");
    let summary = trace::run_with(&model, &inputs, &out, threads, backend, exact)?;
    stdout::print(&summary)
}

/// `--instruction TEXT` / `--instruction-ids IDS`: at most one of them.
fn instruction(f: &Flags) -> Result<Option<demo::Instruction>, Fail> {
    match (f.text("instruction")?, f.text("instruction-ids")?) {
        (Some(_), Some(_)) => Err(usage_err(f.cmd, "give --instruction or --instruction-ids, not both")),
        (Some(t), None) => Ok(Some(demo::Instruction::Text(t.to_string()))),
        (None, Some(ids)) => Ok(Some(demo::Instruction::Ids(ids_list(f.cmd, "instruction-ids", ids)?))),
        (None, None) => Ok(None),
    }
}

fn cmd_demo(args: Vec<OsString>) -> Result<(), Fail> {
    let valued = ["preset", "model", "image", "scene", "instruction", "instruction-ids", "steps", "threads", "out", "backend"];
    let Some(f) = parse("demo", args, &valued, &[], &["exact-activations"], 0)? else { return Ok(()) };
    let preset = f.choice("preset", "preset", DEMO_PRESETS, Some("demo"))?.unwrap_or("demo").to_string();
    let model = f.path("model");
    let image = f.path("image");
    let scene = match f.text("scene")? {
        Some(_) if image.is_some() => return Err(usage_err("demo", "give --image or --scene, not both")),
        Some(_) => Some(f.int("scene", 0, u64::MAX, 0)?),
        None => None,
    };
    let instruction = instruction(&f)?;
    let steps = f.int("steps", 1, MAX_STEPS as u64, 3)?;
    let steps = usize::try_from(steps).map_err(|_| usage_err("demo", format!("--steps: {steps} does not fit this machine")))?;
    let out = f.path("out").unwrap_or_else(|| PathBuf::from("ftact-demo.png"));
    let threads = f.threads()?;
    let backend = f.backend()?;
    if let Some(m) = &model {
        check_input_dir("--model", m)?;
    }
    check_output_file(&out)?;
    let exact_activations = f.switch("exact-activations");
    demo::demo(demo::DemoArgs { preset, model, image, scene, instruction, steps, threads, backend, exact_activations, out })
}

fn cmd_run(args: Vec<OsString>) -> Result<(), Fail> {
    let valued = ["model", "image", "instruction", "instruction-ids", "state", "seed", "overlay", "threads", "backend"];
    let Some(f) = parse("run", args, &valued, &["image"], &["json", "exact-activations"], 0)? else { return Ok(()) };
    let model = f.need_path("model")?;
    let images: Vec<PathBuf> = f.vals.iter().filter(|(n, _)| *n == "image").map(|(_, v)| PathBuf::from(v)).collect();
    if images.is_empty() {
        return Err(usage_err("run", "--image is required (once per image block of the template)"));
    }
    let instruction = instruction(&f)?.ok_or_else(|| usage_err("run", "--instruction or --instruction-ids is required (one of them)"))?;
    // absent: zeros (Some(empty) stays an error of the engine's, naming action_dim)
    let state = match f.text("state")? {
        None => None,
        Some(raw) => Some(f32_list("run", "state", raw)?),
    };
    let seed = f.int("seed", 0, u64::MAX, 0)?;
    let overlay = f.path("overlay");
    let json = f.switch("json");
    let threads = f.threads()?;
    let backend = f.backend()?;
    check_input_dir("--model", &model)?;
    if let Some(o) = &overlay {
        check_output_file(o)?;
    }
    let exact_activations = f.switch("exact-activations");
    demo::run(demo::RunArgs { model, images, instruction, state, seed, overlay, json, threads, backend, exact_activations })
}

fn cmd_eval(args: Vec<OsString>) -> Result<(), Fail> {
    let valued = ["model", "scenes", "seed", "threads", "backend"];
    let Some(f) = parse("eval", args, &valued, &[], &["json", "exact-activations"], 0)? else { return Ok(()) };
    let model = f.need_path("model")?;
    let scenes = f.int("scenes", 1, 100_000, 100)?;
    let seed = f.int("seed", 0, u64::MAX, 0)?;
    if seed.checked_add(scenes - 1).is_none() {
        return Err(usage_err("eval", format!("--seed {seed} with --scenes {scenes}: the last seed passes {}", u64::MAX)));
    }
    let (threads, backend) = (f.threads()?, f.backend()?);
    check_input_dir("--model", &model)?;
    let (json, exact_activations) = (f.switch("json"), f.switch("exact-activations"));
    eval::eval(eval::EvalArgs { model, scenes, seed, threads, backend, exact_activations, json })
}

fn cmd_import_rdt(args: Vec<OsString>) -> Result<(), Fail> {
    let Some(f) = parse("import-rdt", args, &["rdt", "into"], &[], &[], 0)? else { return Ok(()) };
    let rdt = f.need_path("rdt")?;
    let into = f.need_path("into")?;
    check_input_dir("--rdt", &rdt)?;
    check_input_dir("--into", &into)?;
    let report = ftact_offline::import_rdt::import_rdt(&rdt, &into)?;
    stdout::print(&report.to_string())
}

fn cmd_convert(args: Vec<OsString>) -> Result<(), Fail> {
    let Some(f) = parse("convert", args, &["model", "out", "weights"], &[], &[], 0)? else { return Ok(()) };
    let model = f.need_path("model")?;
    let out = f.need_path("out")?;
    let weights = f.choice("weights", "weight format", &["f16", "q8_0"], None)?.ok_or_else(|| usage_err("convert", "--weights is required"))?;
    check_input_dir("--model", &model)?;
    let summary = convert::convert(&model, &out, weights)?;
    stdout::print(&summary)
}

fn cmd_inspect(args: Vec<OsString>) -> Result<(), Fail> {
    let Some(f) = parse("inspect", args, &[], &[], &[], 1)? else { return Ok(()) };
    let dir = f.pos.first().map(PathBuf::from).ok_or_else(|| usage_err("inspect", "inspect needs a model directory"))?;
    check_input_dir("inspect", &dir)?;
    stdout::print(&inspect::inspect(&dir)?)
}

fn cmd_tokenize(args: Vec<OsString>) -> Result<(), Fail> {
    let Some(f) = parse("tokenize", args, &[], &[], &["special", "jsonl"], 2)? else { return Ok(()) };
    let specials = if f.switch("special") { Specials::Parse } else { Specials::Ordinary };
    let dir = f.pos.first().map(PathBuf::from).ok_or_else(|| usage_err("tokenize", "tokenize needs DIR (a directory holding tokenizer.json)"))?;
    match (f.switch("jsonl"), f.pos.get(1)) {
        (true, None) => tokenize::jsonl(&dir, specials),
        (true, Some(_)) => Err(usage_err("tokenize", "--jsonl reads the texts from stdin: give DIR only, no TEXT")),
        (false, None) => Err(usage_err("tokenize", "tokenize needs TEXT after DIR (or --jsonl to read JSON strings from stdin)")),
        (false, Some(t)) => {
            let t = t.to_str().ok_or_else(|| usage_err("tokenize", format!("TEXT `{}` is not UTF-8", shown(&t.to_string_lossy()))))?;
            tokenize::text(&dir, t, specials)
        }
    }
}

fn cmd_synth(args: Vec<OsString>) -> Result<(), Fail> {
    let Some(f) = parse("synth", args, &["preset", "out", "seed", "dtype"], &[], &[], 0)? else { return Ok(()) };
    let preset = f.choice("preset", "preset", presets::NAMES, None)?.ok_or_else(|| usage_err("synth", "--preset is required"))?;
    let out = f.need_path("out")?;
    let seed = f.int("seed", 0, u64::MAX, 0)?;
    let dtype = f.choice("dtype", "dtype", &["f32", "bf16", "f16", "q8_0"], Some("f32"))?.unwrap_or("f32");
    check_synth_out(&out)?;
    match dtype {
        "bf16" => synth(preset, &out, seed, WType::BF16).map_err(Fail::Run),
        // straight into the converted format (the 3b preset in q8_0 is 5.3 GB; no 20 GB f32 file first)
        t @ ("q8_0" | "f16") => {
            let p = presets::find(preset).ok_or_else(|| usage_err("synth", format!("unknown preset `{preset}`")))?;
            let cfg = Config::parse(p.config_json, p.ftact_json).map_err(|e| format!("preset `{preset}`: {e}"))?;
            let target = ftact_offline::convert::Target::parse(t).ok_or_else(|| usage_err("synth", format!("--dtype `{t}`")))?;
            std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
            // the tokenizer first: the directory is a model once ftact.json, written last, is there
            p.write_tokenizer(&out)?;
            ftact_offline::convert::synth_converted(&cfg, p.config_json, p.ftact_json, &out, seed, target, |_, _| {})?;
            Ok(())
        }
        _ => synth(preset, &out, seed, WType::F32).map_err(Fail::Run),
    }
}

fn cmd_scene(args: Vec<OsString>) -> Result<(), Fail> {
    let valued = ["out", "seed", "count", "width", "height", "horizon", "action-dim"];
    let Some(f) = parse("scene", args, &valued, &[], &[], 0)? else { return Ok(()) };
    let out = f.need_path("out")?;
    let seed = f.int("seed", 0, u64::MAX, 0)?;
    let count = f.int("count", 1, 100_000, 1)?;
    // scene i has seed + i: the last seed must exist
    if seed.checked_add(count - 1).is_none() {
        return Err(usage_err("scene", format!("--seed {seed} with --count {count}: the last seed passes {}", u64::MAX)));
    }
    let side = ftact_offline::scene::MAX_SIDE as u64;
    let (w, h) = (f.int("width", 1, side, 640)? as usize, f.int("height", 1, side, 480)? as usize);
    let (hz, ad) = (f.int("horizon", 1, 1024, 16)? as usize, f.int("action-dim", 1, 1024, 14)? as usize);
    // refused before anything is drawn: --out must be new or an empty directory (PartialDir)
    match std::fs::symlink_metadata(&out) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Ok(m) if m.file_type().is_dir() && std::fs::read_dir(&out).map(|mut d| d.next().is_none()).unwrap_or(false) => {}
        Ok(m) => {
            return Err(Fail::Run(format!(
                "{}: exists and is {}; --out must be a new or empty directory",
                out.display(),
                if m.is_dir() { "a directory that is not empty" } else { ftact_model::files::kind_name(m.file_type()) }
            )))
        }
        Err(e) => return Err(Fail::Run(format!("{}: {e}", out.display()))),
    }
    let part = ftact_model::files::PartialDir::create(&out).map_err(|e| Fail::Run(e.to_string()))?;
    let jsonl = part.path().join("scenes.jsonl");
    let mut lines = ftact_model::files::PartialFile::create(&jsonl).map_err(|e| Fail::Run(e.to_string()))?;
    for i in 0..count {
        let s = seed + i;
        let sc = ftact_offline::scene::Scene::generate(s);
        let task = sc.task(s).ok_or_else(|| format!("scene {s}: no block could be placed"))?;
        let name = format!("scene-{s}.png");
        let data = sc.render(w, h).ok_or_else(|| format!("scene {s}: a {w}x{h} frame"))?;
        png_io::write_rgb(&part.path().join(&name), &png_io::Rgb { width: w, height: h, data })?;
        let line = ftact_offline::scene::json_line(&sc, &task, &name, hz, ad).ok_or_else(|| format!("scene {s}: the task has no path"))?;
        use std::io::Write as _;
        writeln!(lines.file(), "{line}").map_err(|e| format!("{}: {e}", jsonl.display()))?;
    }
    lines.commit().map_err(|e| Fail::Run(e.to_string()))?;
    part.commit().map_err(|e| Fail::Run(e.to_string()))?;
    outln!("wrote {count} scene(s) ({w}x{h}, seeds {seed}..={}) and scenes.jsonl to {}", seed + count - 1, out.display())
}

/// `synth --out`: absent (created) or a directory (written into); anything else is refused,
/// so a file, a FIFO or a device given as --out is never replaced or written through.
fn check_synth_out(out: &Path) -> Result<(), String> {
    match std::fs::metadata(out) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(format!("--out {}: {e}", out.display())),
        Ok(m) if m.is_dir() => Ok(()),
        Ok(m) => Err(format!(
            "--out {}: exists and is {}; synth writes a model directory (absent or a directory)",
            out.display(),
            if m.is_file() { "a regular file" } else { ftact_model::files::kind_name(m.file_type()) }
        )),
    }
}

/// Writes a random model of `preset` into `out`: the preset's tokenizer, the weights, then
/// config.json and ftact.json (a directory is a model only once its weights are complete).
pub(crate) fn synth(preset: &str, out: &Path, seed: u64, wtype: WType) -> Result<(), String> {
    let p = presets::find(preset).ok_or_else(|| format!("unknown preset `{preset}` (expected {})", presets::NAMES.join(", ")))?;
    let cfg = Config::parse(p.config_json, p.ftact_json).map_err(|e| format!("preset `{preset}`: {e}"))?;
    check_synth_out(out)?;
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    p.write_tokenizer(out).map_err(|e| e.to_string())?;
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let mut last = 0usize;
    ftact_offline::synth::write_weights(&cfg, out, seed, wtype, |done, total| {
        let pct = done * 100 / total.max(1);
        if tty && pct != last {
            last = pct;
            eprint_quiet(&format!("\rsynth {preset}: {pct:3}% of {:.2} GB", total as f64 / 1e9));
        }
    })
    .map_err(|e| e.to_string())?;
    if tty {
        eprint_quiet("\n");
    }
    // The JSON files last. Written through an exclusive temporary, never through a symlink or
    // over a special file.
    ftact_model::files::write_atomic(&out.join("config.json"), p.config_json.as_bytes()).map_err(|e| e.to_string())?;
    ftact_model::files::write_atomic(&out.join("ftact.json"), p.ftact_json.as_bytes()).map_err(|e| e.to_string())?;
    Ok(())
}
