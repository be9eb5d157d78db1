//! The `ftact` binary against hostile command lines, files and pipes (issue 11): every refusal
//! exits with the documented status (2 usage, 1 failure, 141 closed stdout) and a message
//! naming the flag or file, the value and the bound; nothing panics, nothing blocks, and no
//! output replaces a symlink or a special file. Children run under a deadline and are killed
//! past it, so a regression that blocks fails the test instead of hanging the suite.

mod common;

use std::io::Read;
use std::os::unix::fs::FileTypeExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::*;
use ftact_offline::st_write::{self, Data};

/// Longest any child may take; a blocked open would otherwise hang the suite.
const DEADLINE: Duration = Duration::from_secs(120);

struct Out {
    code: i32,
    stdout: String,
    stderr: String,
}

/// Runs `ftact args...` with stdin closed and stdout (unless given) and stderr captured,
/// killing it past [`DEADLINE`].
fn ftact_with(args: &[&str], stdout: Option<Stdio>) -> Out {
    let mut cmd = Command::new(ftact_bin());
    cmd.args(args).stdin(Stdio::null()).stderr(Stdio::piped());
    cmd.stdout(stdout.unwrap_or_else(Stdio::piped));
    let mut child = cmd.spawn().expect("spawn ftact");
    let mut so = child.stdout.take();
    let mut se = child.stderr.take().unwrap();
    // drained on threads so a chatty child cannot block on a full pipe
    let t_out = std::thread::spawn(move || {
        let mut s = Vec::new();
        if let Some(o) = so.as_mut() {
            let _ = o.read_to_end(&mut s);
        }
        s
    });
    let t_err = std::thread::spawn(move || {
        let mut s = Vec::new();
        let _ = se.read_to_end(&mut s);
        s
    });
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if t0.elapsed() > DEADLINE {
            let _ = child.kill();
            let _ = child.wait();
            panic!("`ftact {}` did not finish within {DEADLINE:?} (blocked?)", args.join(" "));
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    let stdout = String::from_utf8_lossy(&t_out.join().unwrap()).into_owned();
    let stderr = String::from_utf8_lossy(&t_err.join().unwrap()).into_owned();
    assert!(!stderr.contains("panicked") && !stderr.contains("RUST_BACKTRACE"), "`ftact {}` panicked:\n{stderr}", args.join(" "));
    Out { code: status.code().unwrap_or(-1), stdout, stderr }
}

fn ftact(args: &[&str]) -> Out {
    ftact_with(args, None)
}

/// Asserts the exit status and that stderr names every needle.
#[track_caller]
fn expect(o: &Out, code: i32, needles: &[&str], what: &str) {
    assert_eq!(o.code, code, "{what}: exit status\nstdout: {}\nstderr: {}", o.stdout, o.stderr);
    for n in needles {
        assert!(o.stderr.contains(n), "{what}: stderr lacks `{n}`:\n{}", o.stderr);
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// One tiny model for the whole file (written once, read by every test).
fn model() -> &'static Path {
    static M: OnceLock<PathBuf> = OnceLock::new();
    M.get_or_init(|| tiny_model("hostile-cli-model", ftact_quant::WType::F32))
}

fn mkfifo(p: &Path) {
    let st = Command::new("mkfifo").arg(p).status().expect("mkfifo");
    assert!(st.success());
}

// ---- a tiny PNG encoder (stored deflate blocks, crc32, adler32), so hostile files can be built

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

fn zlib_stored(data: &[u8]) -> Vec<u8> {
    let mut z = vec![0x78, 0x01];
    let blocks: Vec<&[u8]> = if data.is_empty() { vec![&[][..]] } else { data.chunks(65535).collect() };
    for (i, b) in blocks.iter().enumerate() {
        z.push(u8::from(i + 1 == blocks.len()));
        let n = b.len() as u16;
        z.extend_from_slice(&n.to_le_bytes());
        z.extend_from_slice(&(!n).to_le_bytes());
        z.extend_from_slice(b);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in data {
        a = (a + u32::from(x)) % 65521;
        b = (b + a) % 65521;
    }
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());
    z
}

fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let start = out.len();
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let c = crc32(&out[start..]);
    out.extend_from_slice(&c.to_be_bytes());
}

/// A PNG: IHDR (w, h, depth, colour), optional PLTE and tRNS, one IDAT of `raw` (the filtered
/// rows, each starting with its filter byte) and IEND.
fn png(w: u32, h: u32, depth: u8, color: u8, plte: Option<&[u8]>, trns: Option<&[u8]>, raw: &[u8]) -> Vec<u8> {
    let mut f = vec![0x89, b'P', b'N', b'G', 0x0d, 0x0a, 0x1a, 0x0a];
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[depth, color, 0, 0, 0]);
    chunk(&mut f, b"IHDR", &ihdr);
    if let Some(p) = plte {
        chunk(&mut f, b"PLTE", p);
    }
    if let Some(t) = trns {
        chunk(&mut f, b"tRNS", t);
    }
    chunk(&mut f, b"IDAT", &zlib_stored(raw));
    chunk(&mut f, b"IEND", &[]);
    f
}

/// A valid RGB8 frame of w x h (filter 0 rows of a gradient).
fn rgb_png(w: u32, h: u32) -> Vec<u8> {
    let mut raw = Vec::with_capacity((h * (1 + 3 * w)) as usize);
    for y in 0..h {
        raw.push(0);
        for x in 0..w {
            raw.extend_from_slice(&[(x * 7) as u8, (y * 5) as u8, ((x + y) * 3) as u8]);
        }
    }
    png(w, h, 8, 2, None, None, &raw)
}

/// `ftact run` on one frame (text output).
fn run_on(image: &Path) -> Out {
    ftact(&["run", "--model", s(model()), "--image", s(image), "--instruction-ids", "20,21", "--state", "0,0,0,0,0,0,0"])
}

// ---- usage: --help, --version, no command, exit codes

const COMMANDS: &[&str] = &["demo", "run", "trace", "synth", "import-rdt", "convert", "inspect", "tokenize", "scene", "eval", "help"];

#[test]
fn help_for_every_subcommand() {
    for cmd in COMMANDS {
        for h in ["--help", "-h"] {
            let o = ftact(&[cmd, h]);
            expect(&o, 0, &[], &format!("{cmd} {h}"));
            assert!(o.stdout.contains(&format!("usage: ftact {cmd}")), "{cmd} {h}: {}", o.stdout);
            assert!(o.stdout.contains("exit status: 0 success; 1 failure") && o.stdout.contains("2 usage error") && o.stdout.contains("141"), "{cmd} {h}");
            assert!(o.stderr.is_empty(), "{cmd} {h}: {}", o.stderr);
        }
        // `ftact help CMD` is the same text
        let o = ftact(&["help", cmd]);
        assert_eq!(o.code, 0);
        assert_eq!(o.stdout, ftact(&[cmd, "--help"]).stdout, "help {cmd}");
        // --help wins over bad values and unknown flags given with it
        let o = ftact(&[cmd, "--threads", "x", "--help"]);
        assert_eq!((o.code, o.stdout.contains(&format!("usage: ftact {cmd}"))), (0, true), "{cmd} --threads x --help: {}", o.stderr);
    }
    for top in [&["--help"][..], &["-h"], &["help"]] {
        let o = ftact(top);
        expect(&o, 0, &[], &format!("{top:?}"));
        for cmd in COMMANDS {
            assert!(o.stdout.contains(&format!("ftact {cmd}")), "{top:?} lacks {cmd}");
        }
    }
    for v in ["--version", "-V"] {
        let o = ftact(&[v]);
        assert_eq!((o.code, o.stdout.as_str()), (0, concat!("ftact ", env!("CARGO_PKG_VERSION"), "\n")), "{v}");
    }
    // no command: still the demo (the README's `cargo run --release`): the trained demo policy,
    // written from the binary into a fresh cache, run in a scratch directory that receives
    // ftact-demo.png
    let cache = scratch("hostile-nocmd-cache");
    let cwd = scratch("hostile-nocmd-cwd");
    let o = Command::new(ftact_bin()).current_dir(&cwd).env("FTACT_CACHE", &cache).stdin(Stdio::null()).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "no command: {}", String::from_utf8_lossy(&o.stderr));
    assert!(
        stdout.contains("waypoints") && stdout.contains("3 step(s)") && stdout.contains("writing the trained demo policy") && !stdout.contains("synthesizing"),
        "{stdout}"
    );
    assert!(cwd.join("ftact-demo.png").is_file());
    expect(&ftact(&["help", "nope"]), 2, &["unknown command `nope`"], "help nope");
    expect(&ftact(&["nope"]), 2, &["unknown command `nope`", "demo, run"], "nope");
}

#[test]
fn usage_errors_exit_2_and_name_the_flag() {
    let m = s(model());
    let cases: Vec<(Vec<&str>, Vec<&str>)> = vec![
        (vec!["run", "--bogus"], vec!["unknown flag `--bogus`", "ftact run --help"]),
        (vec!["demo", "--bogus", "1"], vec!["unknown flag `--bogus`"]),
        (vec!["trace", "--model"], vec!["--model", "missing"]),
        (vec!["run", "--model", m, "--model", m], vec!["--model given more than once"]),
        (vec!["run", "--model", m, "--instruction-ids", "1"], vec!["--image is required"]),
        (vec!["run", "--image", "x.png", "--instruction-ids", "1"], vec!["--model is required"]),
        (vec!["run", "--model", m, "--image", "x.png"], vec!["--instruction-ids is required"]),
        (vec!["run", "--json=1"], vec!["--json"]),
        (vec!["trace", "--model", m, "--inputs", "i", "--out", "o", "stray"], vec!["stray"]),
        (vec!["inspect"], vec!["inspect needs a model directory"]),
        (vec!["inspect", m, m], vec!["unexpected argument"]),
        (vec!["synth", "--out", "x"], vec!["--preset is required"]),
        (vec!["synth", "--preset", "huge", "--out", "x"], vec!["unknown preset `huge`", "tiny, small, 3b"]),
        (vec!["synth", "--preset", "tiny", "--out", "x", "--dtype", "f64"], vec!["--dtype", "`f64`", "f32, bf16, f16, q8_0"]),
        (vec!["demo", "--preset", "4b"], vec!["--preset", "`4b`"]),
        (vec!["run", "--model", m, "--image", "x.png", "--instruction-ids", "1", "--backend", "cuda"], vec!["--backend", "`cuda`", "cpu, wgpu"]),
        (vec!["convert", "--model", m, "--out", "x", "--weights", "q4"], vec!["--weights", "`q4`", "f16, q8_0"]),
        (vec!["convert", "--model", m, "--out", "x"], vec!["--weights is required"]),
        (vec!["import-rdt", "--rdt", "x"], vec!["--into is required"]),
        (vec!["run", "--model", m, "--image", "x.png", "--instruction", "a", "--instruction-ids", "1"], vec!["--instruction or --instruction-ids, not both"]),
        (vec!["demo", "--instruction", "a", "--instruction-ids", "1"], vec!["not both"]),
        (vec!["tokenize"], vec!["tokenize needs DIR"]),
        (vec!["tokenize", m, "-x"], vec!["after `--`"]),
        (vec!["eval", "--scenes", "3"], vec!["--model is required"]),
        (vec!["eval", "--model", m, "--seed", "18446744073709551615", "--scenes", "2"], vec!["--seed 18446744073709551615 with --scenes 2", "passes"]),
        (vec!["eval", "--model", m, "--json=1"], vec!["--json"]),
    ];
    for (args, needles) in &cases {
        expect(&ftact(args), 2, needles, &args.join(" "));
    }
    // a megabyte value is quoted shortened, not echoed whole
    let long = "9".repeat(100_000);
    let o = ftact(&["demo", "--steps", &long]);
    expect(&o, 2, &["--steps", "1..=10000"], "long value");
    assert!(o.stderr.len() < 1000, "{} bytes of message", o.stderr.len());
}

#[test]
fn bad_numbers_for_every_numeric_flag() {
    let m = s(model());
    let common_bad = [
        "-1",
        "NaN",
        "nan",
        "inf",
        "",
        " ",
        "1.5",
        "1e3",
        "0x10",
        "abc",
        "1 2",
        "18446744073709551616",
        "-18446744073709551616",
        "340282366920938463463374607431768211456",
    ];
    // (base command line, flag, range text, extra bad values)
    let flags: Vec<(Vec<&str>, &str, &str, Vec<&str>)> = vec![
        (vec!["demo", "--model", m], "--steps", "1..=10000", vec!["0", "10001", "18446744073709551615"]),
        (vec!["demo", "--model", m], "--threads", "0..=256", vec!["257", "18446744073709551615", "4294967296"]),
        (vec!["run", "--model", m, "--image", "x.png", "--instruction-ids", "1"], "--threads", "0..=256", vec!["257", "18446744073709551615"]),
        (vec!["run", "--model", m, "--image", "x.png", "--instruction-ids", "1"], "--seed", "0..=18446744073709551615", vec![]),
        (vec!["trace", "--model", m, "--inputs", "i", "--out", "o"], "--threads", "0..=256", vec!["257", "18446744073709551615"]),
        (vec!["synth", "--preset", "tiny", "--out", "x"], "--seed", "0..=18446744073709551615", vec![]),
        (vec!["eval", "--model", m], "--scenes", "1..=100000", vec!["0", "100001", "18446744073709551615"]),
        (vec!["eval", "--model", m], "--seed", "0..=18446744073709551615", vec![]),
        (vec!["eval", "--model", m], "--threads", "0..=256", vec!["257"]),
    ];
    for (base, flag, range, extra) in &flags {
        for v in common_bad.iter().chain(extra) {
            let mut args = base.clone();
            args.extend_from_slice(&[flag, v]);
            let o = ftact(&args);
            expect(&o, 2, &[flag, &format!("`{v}`"), range], &args.join(" "));
            // also as --flag=value
            let eq = format!("{flag}={v}");
            let mut args = base.clone();
            args.push(&eq);
            expect(&ftact(&args), 2, &[flag, range], &eq);
        }
    }
    // the bounds themselves are accepted (the run then fails on the missing frame, exit 1)
    for (flag, v) in [("--threads", "256"), ("--threads", "0"), ("--seed", "18446744073709551615"), ("--seed", "0")] {
        let o = ftact(&["run", "--model", m, "--image", "/nonexistent.png", "--instruction-ids", "1", flag, v]);
        expect(&o, 1, &["/nonexistent.png"], &format!("{flag} {v}"));
    }
}

#[test]
fn bad_lists_are_refused_before_allocating() {
    let m = s(model());
    let run = |flag: &str, v: &str| {
        let mut args = vec!["run", "--model", m, "--image", "x.png", "--instruction-ids", "1", "--state", "0"];
        let i = args.iter().position(|a| *a == flag).unwrap();
        args[i + 1] = v;
        ftact(&args)
    };
    for v in ["nan", "NaN", "inf", "-inf", "infinity", "1e39", "-3.5e38", "1,,2", "abc", "1;2", "0x1", "1,2,nan"] {
        let o = run("--state", v);
        expect(&o, 2, &["--state", "value", "finite f32"], &format!("--state {v}"));
    }
    for v in ["9223372036854775808", "-9223372036854775809", "1.5", "x", "1,,2", "1e3", "18446744073709551615"] {
        let o = run("--instruction-ids", v);
        expect(&o, 2, &["--instruction-ids", "value", "i64"], &format!("--instruction-ids {v}"));
    }
    // the list length is counted before anything is allocated: 65537 (empty) values
    for flag in ["--state", "--instruction-ids"] {
        let commas = ",".repeat(65536);
        expect(&run(flag, &commas), 2, &[flag, "65537 values", "bound 65536"], flag);
        // 65536 values pass the count and fail on the first element
        let commas = ",".repeat(65535);
        expect(&run(flag, &commas), 2, &[flag, "value 0"], flag);
    }
    // extreme but valid values pass the parser (the engine refuses them, exit 1)
    let o = run("--instruction-ids", "-9223372036854775808,9223372036854775807");
    expect(&o, 1, &[], "i64 extremes");
}

// ---- special files: never block, never read, named in the refusal

/// A FIFO, a character device and a directory, each refused for every file-taking flag.
#[test]
fn special_files_for_every_file_flag() {
    let d = scratch("hostile-special");
    let fifo = d.join("fifo.png");
    mkfifo(&fifo);
    let dir = d.join("a-dir.png");
    std::fs::create_dir(&dir).unwrap();
    let m = s(model());
    let specials: Vec<(PathBuf, &str)> = vec![
        (fifo.clone(), "a FIFO"),
        (PathBuf::from("/dev/zero"), "a character device"),
        (PathBuf::from("/dev/null"), "a character device"),
        (dir.clone(), "a directory"),
    ];
    let out = d.join("o.safetensors");
    let (demo_png, conv, conv2) = (d.join("demo.png"), d.join("conv"), d.join("conv2"));
    for (p, kind) in &specials {
        let p = s(p);
        let cases: Vec<Vec<&str>> = vec![
            vec!["run", "--model", m, "--image", p, "--instruction-ids", "20", "--state", "0,0,0,0,0,0,0"],
            vec!["demo", "--model", m, "--image", p, "--out", s(&demo_png)],
            vec!["trace", "--model", m, "--inputs", p, "--out", s(&out)],
        ];
        for args in &cases {
            expect(&ftact(args), 1, &[p, kind], &args.join(" "));
        }
        if *kind != "a directory" {
            // a special file where a model directory is expected
            let cases: Vec<Vec<&str>> = vec![
                vec!["run", "--model", p, "--image", "x.png", "--instruction-ids", "20"],
                vec!["demo", "--model", p],
                vec!["trace", "--model", p, "--inputs", "i", "--out", s(&out)],
                vec!["inspect", p],
                vec!["tokenize", p, "text"],
                vec!["convert", "--model", p, "--out", s(&conv), "--weights", "f16"],
                vec!["import-rdt", "--rdt", p, "--into", m],
                vec!["import-rdt", "--rdt", m, "--into", p],
            ];
            for args in &cases {
                expect(&ftact(args), 1, &[p, kind, "not a directory"], &args.join(" "));
            }
        }
    }
    assert!(!out.exists() && !d.join("demo.png").exists() && !d.join("conv").exists());
    // special files inside a model directory: config.json, ftact.json, a weight file or a
    // tokenizer file
    for name in ["config.json", "ftact.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json"] {
        let md = scratch("hostile-special-model");
        for f in ["config.json", "ftact.json", "model.safetensors"] {
            if f != name {
                std::fs::copy(model().join(f), md.join(f)).unwrap();
            }
        }
        mkfifo(&md.join(name));
        let frame = md.join("..").join("frame-special.png");
        std::fs::write(&frame, rgb_png(8, 8)).unwrap();
        let fifo_path = md.join(name);
        let fp = s(&fifo_path);
        let mut cases: Vec<Vec<&str>> = vec![
            vec!["run", "--model", s(&md), "--image", s(&frame), "--instruction-ids", "20", "--state", "0,0,0,0,0,0,0"],
            vec!["inspect", s(&md)],
            vec!["trace", "--model", s(&md), "--inputs", "i", "--out", s(&out)],
            vec!["convert", "--model", s(&md), "--out", s(&conv2), "--weights", "f16"],
        ];
        if name == "tokenizer.json" {
            cases.push(vec!["tokenize", s(&md), "text"]);
        }
        for args in &cases {
            expect(&ftact(args), 1, &[fp, "a FIFO", "only regular files"], &args.join(" "));
        }
    }
}

/// Outputs (`demo --out`, `run --overlay`, `trace --out`, `synth --out`) never replace a
/// symlink, a directory, a FIFO or a device node.
#[test]
fn outputs_never_replace_links_or_special_files() {
    let d = scratch("hostile-out");
    let target = d.join("precious.png");
    std::fs::write(&target, b"keep me").unwrap();
    let link = d.join("link.png");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    let dangling = d.join("dangling.png");
    std::os::unix::fs::symlink(d.join("nowhere"), &dangling).unwrap();
    let fifo = d.join("fifo.png");
    mkfifo(&fifo);
    let dir = d.join("dir.png");
    std::fs::create_dir(&dir).unwrap();
    let frame = d.join("frame.png");
    std::fs::write(&frame, rgb_png(32, 28)).unwrap();
    let inputs = d.join("in.safetensors");
    trace_inputs(&inputs, &[1, 4, 4], None);
    let m = s(model());
    let dests: Vec<(&Path, &str)> = vec![
        (&link, "a symbolic link"),
        (&dangling, "a symbolic link"),
        (&fifo, "a FIFO"),
        (&dir, "a directory"),
        (Path::new("/dev/null"), "a character device"),
    ];
    for (p, kind) in &dests {
        let ps = s(p);
        let cases: Vec<Vec<&str>> = vec![
            vec!["demo", "--model", m, "--image", s(&frame), "--steps", "1", "--out", ps],
            vec!["run", "--model", m, "--image", s(&frame), "--instruction-ids", "20", "--state", "0,0,0,0,0,0,0", "--overlay", ps],
            vec!["trace", "--model", m, "--inputs", s(&inputs), "--out", ps],
        ];
        for args in &cases {
            expect(&ftact(args), 1, &[ps, kind, "refusing to replace it"], &args.join(" "));
        }
    }
    assert_eq!(std::fs::read(&target).unwrap(), b"keep me");
    assert_eq!(std::fs::read_link(&link).unwrap(), target);
    assert_eq!(std::fs::read_link(&dangling).unwrap(), d.join("nowhere"));
    assert!(!d.join("nowhere").exists());
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo());
    assert!(dir.is_dir() && std::fs::read_dir(&dir).unwrap().next().is_none());
    assert!(std::fs::metadata("/dev/null").unwrap().file_type().is_char_device());
    // nothing half-written beside them
    let mut names: Vec<String> = std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["dangling.png", "dir.png", "fifo.png", "frame.png", "in.safetensors", "link.png", "precious.png"]);
    // a regular file is replaced, through a temporary
    let o = ftact(&["run", "--model", m, "--image", s(&frame), "--instruction-ids", "20", "--state", "0,0,0,0,0,0,0", "--overlay", s(&target)]);
    expect(&o, 0, &[], "overlay over a regular file");
    assert_eq!(&std::fs::read(&target).unwrap()[..8], b"\x89PNG\r\n\x1a\n");

    // synth --out: absent or a directory; anything else refused and untouched
    let file = d.join("file");
    std::fs::write(&file, b"mine").unwrap();
    let flink = d.join("flink");
    std::os::unix::fs::symlink(&file, &flink).unwrap();
    for (p, kind) in [(&file, "a regular file"), (&flink, "a regular file"), (&fifo, "a FIFO"), (&PathBuf::from("/dev/null"), "a character device")] {
        let o = ftact(&["synth", "--preset", "tiny", "--out", s(p)]);
        expect(&o, 1, &[s(p), kind, "synth writes a model directory"], &format!("synth --out {}", p.display()));
    }
    assert_eq!(std::fs::read(&file).unwrap(), b"mine");
    assert!(std::fs::symlink_metadata(&flink).unwrap().file_type().is_symlink());
    // a config.json symlink inside the output directory is not written through
    let sd = d.join("synth");
    std::fs::create_dir(&sd).unwrap();
    std::os::unix::fs::symlink(&file, sd.join("config.json")).unwrap();
    let o = ftact(&["synth", "--preset", "tiny", "--out", s(&sd)]);
    expect(&o, 1, &["config.json", "a symbolic link"], "synth over a config.json link");
    assert_eq!(std::fs::read(&file).unwrap(), b"mine");
    assert!(std::fs::symlink_metadata(sd.join("config.json")).unwrap().file_type().is_symlink());
}

// ---- a closed stdout ends every printing command quietly

/// Runs `args` with stdout a pipe whose read end is already closed: every write fails with
/// EPIPE, deterministically.
fn closed_stdout(args: &[&str]) -> Out {
    let (r, w) = std::io::pipe().unwrap();
    drop(r);
    ftact_with(args, Some(Stdio::from(w)))
}

#[test]
fn broken_pipe_for_every_printing_subcommand() {
    let d = scratch("hostile-pipe");
    let m = s(model());
    let frame = d.join("frame.png");
    std::fs::write(&frame, rgb_png(40, 30)).unwrap();
    let inputs = d.join("in.safetensors");
    trace_inputs(&inputs, &[1, 4, 4], None);
    let overlay = d.join("overlay.png");
    let run = ["run", "--model", m, "--image", s(&frame), "--instruction-ids", "20,21", "--state", "0,0,0,0,0,0,0"];
    let mut cases: Vec<Vec<String>> = vec![
        vec!["--help".into()],
        vec!["help".into()],
        vec!["--version".into()],
        run.iter().map(|x| x.to_string()).collect(),
        run.iter().map(|x| x.to_string()).chain(["--json".to_string(), "--overlay".into(), s(&overlay).into()]).collect(),
        ["demo", "--model", m, "--steps", "1", "--out", s(&d.join("demo.png"))].iter().map(|x| x.to_string()).collect(),
        ["trace", "--model", m, "--inputs", s(&inputs), "--out", s(&d.join("t.safetensors"))].iter().map(|x| x.to_string()).collect(),
        vec!["inspect".into(), m.into()],
        vec!["tokenize".into(), "presets/tiny".into(), "pick up the red block".into()],
        ["convert", "--model", m, "--out", s(&d.join("conv")), "--weights", "q8_0"].iter().map(|x| x.to_string()).collect(),
    ];
    // import-rdt prints its report: a model directory without action tensors, as tests/import_rdt.rs makes it
    let into = rdt_target();
    let rdt = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/rdt/torch_f32");
    cases.push(["import-rdt", "--rdt", s(&rdt), "--into", s(&into)].iter().map(|x| x.to_string()).collect());
    for c in COMMANDS {
        cases.push(vec![c.to_string(), "--help".into()]);
    }
    for args in &cases {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = closed_stdout(&a);
        assert_eq!(o.code, 141, "{}: exit status (stderr: {})", a.join(" "), o.stderr);
        assert!(o.stderr.is_empty(), "{}: a closed stdout must end quietly, stderr: {}", a.join(" "), o.stderr);
    }
    // outputs written before the first print are complete
    assert!(overlay.exists() && d.join("t.safetensors").exists() && into.join("action.safetensors").exists());
    // nothing half-written
    assert!(std::fs::read_dir(&d).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().contains(".partial")));
}

/// The tiny model with an action section of the RDT fixtures' shape but no action tensors.
fn rdt_target() -> PathBuf {
    let d = scratch("hostile-rdt-into");
    let mut ft: serde_json::Value = serde_json::from_str(TINY_FTACT).unwrap();
    ft["action"] = serde_json::json!({
        "hidden_size": 16, "depth": 2, "num_heads": 4, "horizon": 6, "action_dim": 5,
        "norm": "rms", "norm_eps": 1e-5, "ctrl_freq": 10.0,
        "sampler": {"kind": "ddim", "steps": 8, "train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2", "prediction": "epsilon", "clip_sample": true}
    });
    let ft = serde_json::to_string(&ft).unwrap();
    let cfg = ftact_model::Config::parse(TINY_CONFIG, &ft).unwrap();
    ftact_offline::synth::write_filtered(&cfg, &d.join("model.safetensors"), 7, ftact_quant::WType::F32, |n: &str| !n.starts_with("action."), |_, _| {})
        .unwrap();
    std::fs::write(d.join("config.json"), TINY_CONFIG).unwrap();
    std::fs::write(d.join("ftact.json"), ft).unwrap();
    d
}

/// A closed stderr does not turn a refusal into a panic (exit 101): the status stays 2 or 1.
#[test]
fn closed_stderr_keeps_the_exit_status() {
    for (args, code) in [(vec!["run", "--threads", "x"], 2), (vec!["nope"], 2), (vec!["inspect", "/nonexistent-model-dir"], 1)] {
        let (r, w) = std::io::pipe().unwrap();
        drop(r);
        let mut child = Command::new(ftact_bin()).args(&args).stdin(Stdio::null()).stdout(Stdio::null()).stderr(Stdio::from(w)).spawn().unwrap();
        let t0 = Instant::now();
        let st = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break st;
            }
            assert!(t0.elapsed() < DEADLINE, "{args:?} blocked");
            std::thread::sleep(Duration::from_millis(10));
        };
        assert_eq!(st.code(), Some(code), "{args:?}");
    }
}

// ---- PNG bombs

#[test]
fn png_dimensions_are_refused_before_decoding() {
    let d = scratch("hostile-png-dims");
    // the bomb: 100000 x 100000 declared by a small file (the data is a few rows)
    let bomb = d.join("bomb.png");
    std::fs::write(&bomb, png(100_000, 100_000, 8, 2, None, None, &vec![0u8; 65_000])).unwrap();
    expect(&run_on(&bomb), 1, &["bomb.png", "100000x100000", "frame limit 1920x1080", "before decoding"], "100000x100000");
    // around the limit (declared only: refused before the data is looked at)
    for (w, h) in [(1921, 1080), (1920, 1081), (1921, 1081), (1, 1081), (1921, 1), (4096, 4096), (20000, 20000), (65535, 1), (0x7fff_ffff, 1), (1, 0x7fff_ffff)]
    {
        let p = d.join(format!("dims-{w}x{h}.png"));
        std::fs::write(&p, png(w, h, 8, 2, None, None, &[0u8; 64])).unwrap();
        expect(&run_on(&p), 1, &[&format!("{w}x{h}"), "frame limit 1920x1080"], &format!("{w}x{h}"));
    }
    // sides the PNG format itself forbids
    for (w, h) in [(0, 10), (10, 0), (0, 0), (0x8000_0000, 1), (1, 0x8000_0000), (u32::MAX, u32::MAX)] {
        let p = d.join(format!("bad-{w}x{h}.png"));
        std::fs::write(&p, png(w, h, 8, 2, None, None, &[0u8; 64])).unwrap();
        expect(&run_on(&p), 1, &["not a readable PNG", "IHDR declares", "1..=2147483647"], &format!("{w}x{h}"));
    }
    // the frame limit itself and small frames decode and run
    // (the engine's smallest frame is 28x28)
    for (w, h) in [(1920, 1080), (28, 28), (29, 30), (1919, 28), (28, 1080)] {
        let p = d.join(format!("ok-{w}x{h}.png"));
        std::fs::write(&p, rgb_png(w, h)).unwrap();
        expect(&run_on(&p), 0, &[], &format!("{w}x{h}"));
    }
    // a file larger than any frame of the limit can be is refused unread
    let big = d.join("big.png");
    let f = std::fs::File::create(&big).unwrap();
    f.set_len(64 << 20).unwrap();
    expect(&run_on(&big), 1, &["big.png", "limit for this file"], "64 MiB file");
}

#[test]
fn palette_lengths_are_checked() {
    let d = scratch("hostile-plte");
    // a 28x28 8-bit palette image (the engine's smallest frame): rows of index 0
    let raw = vec![0u8; 28 * 29];
    for len in 0..=10usize {
        let plte: Vec<u8> = (0..len as u8).collect();
        let p = d.join(format!("plte-{len}.png"));
        std::fs::write(&p, png(28, 28, 8, 3, Some(&plte), None, &raw)).unwrap();
        let o = run_on(&p);
        if len > 0 && len % 3 == 0 {
            expect(&o, 0, &[], &format!("PLTE of {len} bytes"));
        } else {
            // png 0.18.1 panics on these (4, 5, 7, 8, 10 bytes) when expanding the palette
            expect(&o, 1, &[&format!("plte-{len}.png"), &format!("PLTE is {len} bytes"), "multiple of 3"], &format!("PLTE of {len} bytes"));
        }
    }
    for (depth, len, ok) in
        [(8u8, 768usize, true), (8, 771, false), (8, 769, false), (1, 6, true), (1, 9, false), (2, 12, true), (2, 15, false), (4, 48, true), (4, 51, false)]
    {
        let plte = vec![7u8; len];
        let row_bytes = (28 * depth as usize).div_ceil(8);
        let raw = vec![0u8; 28 * (1 + row_bytes)];
        let p = d.join(format!("plte-d{depth}-{len}.png"));
        std::fs::write(&p, png(28, 28, depth, 3, Some(&plte), None, &raw)).unwrap();
        let o = run_on(&p);
        expect(&o, if ok { 0 } else { 1 }, if ok { &[] } else { &["PLTE is", "entries"] }, &format!("depth {depth}, PLTE {len}"));
    }
    // no PLTE in a palette image; a PLTE in a greyscale one; tRNS longer than the palette
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("noplte", png(28, 28, 8, 3, None, None, &raw), "without a PLTE"),
        ("grayplte", png(28, 28, 8, 0, Some(&[1, 2, 3]), None, &raw), "greyscale"),
        ("trns", png(28, 28, 8, 3, Some(&[1, 2, 3, 4, 5, 6]), Some(&[9, 9, 9]), &raw), "tRNS of 3 bytes"),
        ("trns-rgb", rgb_png_with_trns(&[1, 2, 3]), "tRNS of 3 bytes"),
    ];
    for (name, bytes, needle) in cases {
        let p = d.join(format!("{name}.png"));
        std::fs::write(&p, bytes).unwrap();
        expect(&run_on(&p), 1, &[needle], name);
    }
}

fn rgb_png_with_trns(trns: &[u8]) -> Vec<u8> {
    let raw: Vec<u8> = (0..2).flat_map(|_| [0u8, 1, 2, 3, 4, 5, 6]).collect();
    png(2, 2, 8, 2, None, Some(trns), &raw)
}

#[test]
fn truncated_and_corrupt_pngs_fail_cleanly() {
    let d = scratch("hostile-trunc");
    let good = rgb_png(32, 28);
    let p = d.join("t.png");
    // every prefix length through the headers, then a stride through the data, up to the
    // IDAT's CRC (a file that ends after its image data, without IEND, still decodes)
    let mut cuts: Vec<usize> = (0..60).collect();
    cuts.extend((60..good.len() - 12).step_by(37));
    cuts.extend(good.len() - 16..good.len() - 12);
    for cut in cuts {
        std::fs::write(&p, &good[..cut]).unwrap();
        let o = run_on(&p);
        expect(&o, 1, &["t.png"], &format!("truncated at {cut} of {}", good.len()));
    }
    // single bytes flipped everywhere: success or a clean failure, never a panic
    for at in (8..good.len()).step_by(11) {
        let mut b = good.clone();
        b[at] ^= 0x5a;
        std::fs::write(&p, &b).unwrap();
        let o = run_on(&p);
        assert!(o.code == 0 || o.code == 1, "flip at {at}: {}", o.stderr);
    }
    // structural breakage
    let mut no_ihdr = good[..8].to_vec();
    chunk(&mut no_ihdr, b"IDAT", &[0; 4]);
    let mut huge_len = good[..8].to_vec();
    huge_len.extend_from_slice(&0xffff_fff0u32.to_be_bytes());
    huge_len.extend_from_slice(b"IHDR");
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("empty", vec![], "no PNG signature"),
        ("text", b"not a png at all".to_vec(), "no PNG signature"),
        ("sig-only", good[..8].to_vec(), "truncated before the IHDR"),
        ("no-ihdr", no_ihdr, "expected IHDR"),
        ("huge-len", huge_len, "more than the PNG limit"),
        ("depth", png(4, 4, 3, 2, None, None, &[0; 60]), "bit depth 3"),
        ("color", png(4, 4, 8, 5, None, None, &[0; 60]), "colour type 5"),
        ("short-data", png(32, 28, 8, 2, None, None, &[0; 50]), "PNG data"),
    ];
    for (name, bytes, needle) in cases {
        let p = d.join(format!("{name}.png"));
        std::fs::write(&p, bytes).unwrap();
        expect(&run_on(&p), 1, &[&format!("{name}.png"), needle], name);
    }
}

// ---- trace inputs bounded by the model

/// Trace inputs for the tiny model: vision_embeds for `grid`, instruction ids, state and seed;
/// `nan` puts a NaN into vision_embeds.
fn trace_inputs(path: &Path, grid: &[i64], nan: Option<usize>) {
    let mut v = vec![0.01f32; 4 * 64];
    if let Some(i) = nan {
        v[i] = f32::NAN;
    }
    st_write::write_all(
        path,
        &[
            ("vision_embeds".into(), vec![4, 64], Data::F32(v)),
            ("image_grid_thw".into(), vec![grid.len() / 3, 3], Data::I64(grid.to_vec())),
            ("instruction_ids".into(), vec![3], Data::I64(vec![20, 21, 22])),
            ("state".into(), vec![7], Data::F32(vec![0.1; 7])),
            ("seed".into(), vec![1], Data::I64(vec![7])),
        ],
    )
    .unwrap();
}

/// (name, shape, data) entries of an inputs file.
type Tensors = Vec<(String, Vec<usize>, Data)>;

fn tiny_cfg() -> ftact_model::Config {
    ftact_model::Config::parse(TINY_CONFIG, TINY_FTACT).unwrap()
}

#[test]
fn trace_inputs_are_bounded_by_the_model() {
    let d = scratch("hostile-trace");
    let m = s(model());
    let cfg = tiny_cfg();
    let out = d.join("o.safetensors");
    let inp = d.join("in.safetensors");
    let trace = || ftact(&["trace", "--model", m, "--inputs", s(&inp), "--out", s(&out)]);
    // the case: a 2^38-token prompt from [1, 2^20, 2^20]; then many more grids
    // (the rules are prompt::check_grids', the engine's own; the messages name the row and value)
    let cap = cfg.n_images() * cfg.tokens_per_image();
    let capacity = format!("image capacity {cap}");
    let cases: Vec<([i64; 3], String)> = vec![
        ([1, 1 << 20, 1 << 20], "h = 1048576".into()),
        ([1, 1 << 31, 1 << 31], "h = 2147483648".into()),
        ([1, 2, i64::MAX - 1], "w = 9223372036854775806".into()),
        ([1 << 62, 2, 2], "t must be 1".into()),
        ([i64::MAX, i64::MAX - 1, i64::MAX - 1], "t must be 1".into()),
        ([2, 4, 4], "t must be 1".into()),
        ([1000, 2, 2], "t must be 1".into()),
        ([0, 4, 4], "t must be 1".into()),
        ([1, 4, 6], capacity.clone()),
        ([1, 6, 6], capacity),
        ([1, 0, 4], "h = 0".into()),
        ([1, 4, 0], "w = 0".into()),
        ([-1, 4, 4], "must be non-negative".into()),
        ([1, -4, 4], "must be non-negative".into()),
        ([i64::MIN, 4, 4], "must be non-negative".into()),
        ([1, 3, 4], "h = 3 must be a multiple of spatial_merge_size 2".into()),
        ([1, 4, 5], "w = 5 must be a multiple of spatial_merge_size 2".into()),
        ([1, 1, 1], "h = 1 must be a multiple of spatial_merge_size 2".into()),
    ];
    for (g, needle) in &cases {
        trace_inputs(&inp, g, None);
        expect(&trace(), 1, &["image_grid_thw", needle], &format!("grid {g:?}"));
    }
    // more grid rows than the template has images
    trace_inputs(&inp, &[1, 4, 4, 1, 4, 4], None);
    expect(&trace(), 1, &["image_grid_thw", "bound 3"], "two grids");
    assert!(!out.exists(), "nothing written for refused inputs");

    // lengths: input_ids, instruction_ids, state, noise, seed, image
    let max_prompt = cfg.max_prompt_len();
    let max_instr = cfg.ftact.max_instruction_tokens;
    let base = |extra: Tensors, drop: &[&str]| {
        let mut t: Tensors = vec![
            ("vision_embeds".into(), vec![4, 64], Data::F32(vec![0.01; 256])),
            ("image_grid_thw".into(), vec![1, 3], Data::I64(vec![1, 4, 4])),
            ("instruction_ids".into(), vec![3], Data::I64(vec![20, 21, 22])),
            ("state".into(), vec![7], Data::F32(vec![0.1; 7])),
            ("seed".into(), vec![1], Data::I64(vec![7])),
        ];
        t.retain(|(n, _, _)| !drop.contains(&n.as_str()) && !extra.iter().any(|(e, _, _)| e == n));
        t.extend(extra);
        st_write::write_all(&inp, &t).unwrap();
    };
    // (tensors replaced or added, tensors dropped, message needles)
    let cases: Vec<(Tensors, Vec<&str>, Vec<String>)> = vec![
        (
            vec![("input_ids".into(), vec![max_prompt + 1], Data::I64(vec![20; max_prompt + 1]))],
            vec![],
            vec!["input_ids".into(), format!("bound {max_prompt}"), "max_prompt_len".into()],
        ),
        (vec![("input_ids".into(), vec![1 << 20], Data::I64(vec![20; 1 << 20]))], vec![], vec!["input_ids".into(), format!("bound {max_prompt}")]),
        (
            vec![("instruction_ids".into(), vec![max_instr + 1], Data::I64(vec![20; max_instr + 1]))],
            vec![],
            vec!["instruction_ids".into(), format!("bound {max_instr}"), "max_instruction_tokens".into()],
        ),
        (vec![("state".into(), vec![8], Data::F32(vec![0.0; 8]))], vec![], vec!["`state`".into(), "expected shape [7]".into()]),
        (vec![("state".into(), vec![1 << 16], Data::F32(vec![0.0; 1 << 16]))], vec![], vec!["`state`".into(), "expected shape [7]".into()]),
        (vec![("action_mask".into(), vec![6], Data::F32(vec![1.0; 6]))], vec![], vec!["`action_mask`".into(), "expected shape [7]".into()]),
        (vec![("noise".into(), vec![8, 6], Data::F32(vec![0.0; 48]))], vec!["seed"], vec!["`noise`".into(), "expected shape [8, 7]".into()]),
        (vec![("seed".into(), vec![2], Data::I64(vec![1, 2]))], vec![], vec!["`seed`".into(), "expected shape [1]".into()]),
        (vec![("state".into(), vec![7], Data::F32(vec![f32::NAN; 7]))], vec![], vec!["`state`[0] is NaN".into()]),
        (
            vec![("vision_embeds".into(), vec![1 << 12, 64], Data::F32(vec![0.0; 64 << 12]))],
            vec![],
            vec!["vision_embeds".into(), format!("bound {}", cap * 64)],
        ),
        (
            vec![("image".into(), vec![1, 1921, 3], Data::U8(vec![0; 1921 * 3]))],
            vec!["vision_embeds", "image_grid_thw"],
            vec!["`image`".into(), "1921x1".into(), "1920x1080".into()],
        ),
        (
            vec![("image".into(), vec![1082, 1, 3], Data::U8(vec![0; 1082 * 3]))],
            vec!["vision_embeds", "image_grid_thw"],
            vec!["`image`".into(), "1x1082".into()],
        ),
        (
            vec![("image".into(), vec![2, 4, 4, 3], Data::U8(vec![0; 96]))],
            vec!["vision_embeds", "image_grid_thw"],
            vec!["`image`".into(), "2 frame(s)".into(), "1..=1 frames".into()],
        ),
        (vec![("image".into(), vec![0, 4, 4, 3], Data::U8(vec![]))], vec!["vision_embeds", "image_grid_thw"], vec!["`image`".into(), "0 frame(s)".into()]),
    ];
    for (extra, drop, needles) in cases {
        let what = format!("{:?}", extra.iter().map(|e| (&e.0, &e.1)).collect::<Vec<_>>());
        base(extra, &drop);
        let n: Vec<&str> = needles.iter().map(String::as_str).collect();
        expect(&trace(), 1, &n, &what);
        assert!(!out.exists(), "{what}: nothing written");
    }
    // the inputs file must be a regular file (checked in special_files_for_every_file_flag);
    // a valid input runs
    trace_inputs(&inp, &[1, 4, 4], None);
    expect(&trace(), 0, &[], "valid trace");
}

#[test]
fn trace_fails_on_non_finite_outputs_but_writes_them() {
    let d = scratch("hostile-trace-nan");
    let inp = d.join("in.safetensors");
    let out = d.join("o.safetensors");
    for at in [0usize, 65, 255] {
        trace_inputs(&inp, &[1, 4, 4], Some(at));
        let o = ftact(&["trace", "--model", s(model()), "--inputs", s(&inp), "--out", s(&out)]);
        // the first output holding it is the echoed vision_embeds (or a later one, if the
        // pre-plan tensors were ever dropped): named with the index, the file kept
        expect(&o, 1, &["non-finite result", "output `", "NaN at flat index", "written for debugging"], &format!("NaN at {at}"));
        if o.stderr.contains("`vision_embeds`") {
            assert!(o.stderr.contains(&format!("flat index {at}")), "{}", o.stderr);
        }
        assert!(out.exists(), "the outputs are kept for debugging");
        let _ = std::fs::remove_file(&out);
    }
}
