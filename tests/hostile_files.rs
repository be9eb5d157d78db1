//! Hostile model files (issue 11): safetensors files whose tensors do not tile the data section,
//! stale header lengths, duplicate JSON keys, oversized names/ranks/counts, special files given
//! as model files, shards or indexes (each open guarded by a deadline so a hang fails the test
//! instead of blocking it), torch zip archives with out-of-range fields, pickles nested past the
//! bound, and writers that must never delete, replace or leave behind anything they did not
//! create. Every refusal is checked for naming the file, the value and the rule.

mod common;

use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::time::Duration;

use common::*;
use ftact_model::store::{self, MAX_HEADER_VALUES, MAX_NAME_BYTES, MAX_RANK, MAX_TENSORS};
use ftact_offline::convert::{self, Target};
use ftact_offline::st_write::{self, Data};
use ftact_offline::torch_zip::{self, TorchCheckpoint, MAX_PICKLE_DEPTH, MAX_PICKLE_MEMO, MAX_PICKLE_OBJECTS, MAX_PICKLE_STACK};
use ftact_quant::WType;

// ---------------------------------------------------------------------------------------------
// helpers
// ---------------------------------------------------------------------------------------------

/// Runs `f` on a thread and waits for it with a deadline: an open that blocks (a FIFO) fails
/// the test instead of hanging it. The deadline only detects a hang; nothing is timed.
fn within<T: Send + 'static>(what: &str, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    match rx.recv_timeout(Duration::from_secs(30)) {
        Ok(v) => v,
        Err(RecvTimeoutError::Timeout) => panic!("{what}: blocked (no answer within 30 s)"),
        Err(RecvTimeoutError::Disconnected) => panic!("{what}: panicked"),
    }
}

/// A safetensors file from a raw JSON header (not re-serialized, so duplicates survive), `pad`
/// spaces after it, a length field off by `delta`, and `data`.
fn raw_file(header: &str, pad: usize, delta: i64, data: &[u8]) -> Vec<u8> {
    let mut h = header.as_bytes().to_vec();
    h.extend(std::iter::repeat_n(b' ', pad));
    let len = (h.len() as i64 + delta) as u64;
    let mut f = len.to_le_bytes().to_vec();
    f.extend_from_slice(&h);
    f.extend_from_slice(data);
    f
}

/// `"name":{"dtype":..,"shape":[..],"data_offsets":[b,e]}`
fn entry(name: &str, dtype: &str, shape: &[u64], b: u64, e: u64) -> String {
    let s: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    format!(r#""{name}":{{"dtype":"{dtype}","shape":[{}],"data_offsets":[{b},{e}]}}"#, s.join(","))
}

fn obj(entries: &[String]) -> String {
    format!("{{{}}}", entries.join(","))
}

/// Writes `bytes` to `dir/model.safetensors` and returns the open error (it must fail), after
/// checking that it names the file.
fn st_err(dir: &Path, bytes: &[u8]) -> String {
    let p = dir.join("model.safetensors");
    std::fs::write(&p, bytes).unwrap();
    match store::open_file(&p) {
        Ok(_) => panic!("opened: {}", String::from_utf8_lossy(&bytes[8..bytes.len().min(400)])),
        Err(e) => {
            let e = e.to_string();
            assert!(e.contains(&p.display().to_string()), "the error does not name the file: {e}");
            e
        }
    }
}

fn st_ok(dir: &Path, bytes: &[u8]) -> store::Store {
    let p = dir.join("model.safetensors");
    std::fs::write(&p, bytes).unwrap();
    store::open_file(&p).unwrap_or_else(|e| panic!("{e}"))
}

fn has(e: &str, needles: &[&str]) {
    for n in needles {
        assert!(e.contains(n), "error does not mention `{n}`: {e}");
    }
}

/// Names and contents of every file under `d` (recursively), for before/after comparisons.
fn listing(d: &Path) -> Vec<(PathBuf, Option<Vec<u8>>)> {
    let mut out = Vec::new();
    let mut stack = vec![d.to_path_buf()];
    while let Some(p) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&p) else { continue };
        for e in rd {
            let path = e.unwrap().path();
            let m = std::fs::symlink_metadata(&path).unwrap();
            if m.is_dir() {
                stack.push(path.clone());
                out.push((path, None));
            } else if m.is_file() {
                out.push((path.clone(), Some(std::fs::read(&path).unwrap())));
            } else {
                out.push((path, None));
            }
        }
    }
    out.sort();
    out
}

fn mkfifo(p: &Path) {
    let ok = std::process::Command::new("mkfifo").arg(p).status().unwrap().success();
    assert!(ok, "mkfifo {}", p.display());
}

/// Puts a special file of kind `k` at `p`: a FIFO, a symlink to /dev/null or /dev/zero, a
/// directory, or a Unix socket (kept alive by the returned listener).
fn special(p: &Path, k: &str) -> Option<std::os::unix::net::UnixListener> {
    match k {
        "fifo" => mkfifo(p),
        "null" => std::os::unix::fs::symlink("/dev/null", p).unwrap(),
        "zero" => std::os::unix::fs::symlink("/dev/zero", p).unwrap(),
        "dir" => std::fs::create_dir(p).unwrap(),
        "socket" => return Some(std::os::unix::net::UnixListener::bind(p).unwrap()),
        _ => unreachable!(),
    }
    None
}
const SPECIAL: [&str; 5] = ["fifo", "null", "zero", "dir", "socket"];

/// The refusal of a special file: it names the path and says what is wrong (a socket cannot
/// even be opened: the OS error is the message).
fn special_refusal(e: &str, p: &Path, k: &str) {
    assert!(e.contains(&p.display().to_string()), "{k}: the error does not name {}: {e}", p.display());
    let why = match k {
        "fifo" => "a FIFO",
        "null" | "zero" => "a character device",
        "dir" => "a directory",
        _ => "",
    };
    assert!(e.contains(why), "{k}: {e}");
}

// ---------------------------------------------------------------------------------------------
// safetensors: tiling
// ---------------------------------------------------------------------------------------------

/// a F32 [2] | b U8 [4] | c F16 [2]: 16 data bytes, tiled exactly.
fn three(a: [u64; 2], b: [u64; 2], c: [u64; 2], cshape: u64) -> String {
    obj(&[entry("a", "F32", &[2], a[0], a[1]), entry("b", "U8", &[4], b[0], b[1]), entry("c", "F16", &[cshape], c[0], c[1])])
}

#[test]
fn exact_tiling_opens_and_every_break_of_it_is_refused() {
    let d = scratch("hf-tiling");
    let data: Vec<u8> = (1..=64u8).collect(); // no spaces: a stale length is never hidden
    let s = st_ok(&d, &raw_file(&three([0, 8], [8, 12], [12, 16], 2), 0, 0, &data[..16]));
    assert_eq!(st_bytes(&s, "b"), &data[8..12]);
    // gaps at the start: the first tensor must begin at 0
    for g in 1..=8u64 {
        let h = three([g, g + 8], [g + 8, g + 12], [g + 12, g + 16], 2);
        let e = st_err(&d, &raw_file(&h, 0, 0, &data[..16 + g as usize]));
        has(&e, &["gap", &format!("[0, {g})"), "`a`", "must begin at data offset 0"]);
    }
    // gaps in the middle: between `a` and `b`, and between `b` and `c`
    for g in 1..=8u64 {
        let h = three([0, 8], [8 + g, 12 + g], [12 + g, 16 + g], 2);
        let e = st_err(&d, &raw_file(&h, 0, 0, &data[..16 + g as usize]));
        has(&e, &["gap", &format!("[8, {})", 8 + g), "`a`", "`b`", "no gaps"]);
        let h = three([0, 8], [8, 12], [12 + g, 16 + g], 2);
        let e = st_err(&d, &raw_file(&h, 0, 0, &data[..16 + g as usize]));
        has(&e, &["gap", &format!("[12, {})", 12 + g), "`b`", "`c`"]);
    }
    // trailing bytes (a gap at the end), 1..=16, also with a header padded as writers pad it
    for k in 1..=16usize {
        for pad in [0, 5] {
            let e = st_err(&d, &raw_file(&three([0, 8], [8, 12], [12, 16], 2), pad, 0, &data[..16 + k]));
            has(
                &e,
                &[
                    &format!("{k} trailing bytes"),
                    "`c` ends at data offset 16",
                    &format!("the data section is {} bytes", 16 + k),
                    "end exactly at the end of the file",
                ],
            );
        }
    }
    // overlaps: `b` starts inside `a`, `c` inside `b`, a tensor repeated at the same offsets
    for o in 1..=4u64 {
        let h = three([0, 8], [8 - o, 12 - o], [12 - o, 16 - o], 2);
        let e = st_err(&d, &raw_file(&h, 0, 0, &data[..16 - o as usize]));
        has(&e, &["`a` [0, 8]", &format!("`b` [{}, {}]", 8 - o, 12 - o), "overlap"]);
        let h = obj(&[entry("a", "F32", &[2], 0, 8), entry("b", "U8", &[4], 8, 12), entry("c", "U8", &[4], 12 - o, 16 - o)]);
        let e = st_err(&d, &raw_file(&h, 0, 0, &data[..16]));
        has(&e, &["`b`", "`c`", "overlap"]);
    }
    let h = obj(&[entry("a", "F32", &[2], 0, 8), entry("a2", "F32", &[2], 0, 8)]);
    has(&st_err(&d, &raw_file(&h, 0, 0, &data[..8])), &["`a` [0, 8]", "`a2` [0, 8]", "overlap"]);
    // offsets beyond the file, end < start, huge offsets
    for k in [1u64, 2, 7, 1000, 1 << 40] {
        let h = obj(&[entry("a", "F32", &[2], 0, 8), entry("b", "U8", &[8 + k], 8, 16 + k)]);
        has(&st_err(&d, &raw_file(&h, 0, 0, &data[..16])), &["`b`", &format!("data_offsets [8, {}] point outside the file", 16 + k), "16 bytes"]);
    }
    for (b, e) in [(8u64, 4u64), (1, 0), (u64::MAX, 0), (u64::MAX, u64::MAX - 1)] {
        let h = obj(&[entry("a", "U8", &[0], b, e)]);
        has(&st_err(&d, &raw_file(&h, 0, 0, &data[..8])), &["`a`", &format!("[{b}, {e}] end before they begin")]);
    }
    for (b, e) in [(0u64, u64::MAX), (u64::MAX - 8, u64::MAX), (u64::MAX, u64::MAX), (1 << 63, (1 << 63) + 8), (8, u64::MAX - 7)] {
        let h = obj(&[entry("a", "F32", &[2], 0, 8), entry("z", "U8", &[e - b], b, e)]);
        has(&st_err(&d, &raw_file(&h, 0, 0, &data[..8])), &["`z`", &format!("[{b}, {e}] point outside the file")]);
    }
    // shape products that overflow (usize and u64), and ones that fit but disagree
    for shape in [vec![u64::MAX, 2], vec![1 << 32, 1 << 32], vec![1 << 62, 4], vec![3, 1 << 62, 1 << 2], vec![u64::MAX]] {
        let h = obj(&[entry("a", "F32", &shape, 0, 8)]);
        has(&st_err(&d, &raw_file(&h, 0, 0, &data[..8])), &["`a`", "more than fits in memory"]);
    }
    for (shape, need) in [(vec![3u64], 12), (vec![1], 4), (vec![2, 2], 16), (vec![0], 0)] {
        let h = obj(&[entry("a", "F32", &shape, 0, 8)]);
        has(&st_err(&d, &raw_file(&h, 0, 0, &data[..8])), &["`a`", &format!("hold 8 bytes but shape {shape:?} x F32 needs {need}")]);
    }
    // no tensor at all: the data section must be empty
    let _ = st_ok(&d, &raw_file("{}", 6, 0, &[]));
    has(&st_err(&d, &raw_file("{}", 6, 0, &data[..3])), &["3 trailing bytes", "no tensor"]);
}

fn st_bytes<'a>(s: &'a store::Store, name: &str) -> &'a [u8] {
    s.bytes(s.info(name).unwrap())
}

#[test]
fn empty_tensors_may_sit_anywhere_in_the_tiling() {
    let d = scratch("hf-empty");
    let data: Vec<u8> = (1..=16u8).collect();
    for at in [0u64, 8, 12, 16] {
        for shape in [vec![0u64], vec![2, 0], vec![0, 7, 3]] {
            let h = obj(&[three_entries(), vec![entry("e", "F32", &shape, at, at)]].concat());
            let s = st_ok(&d, &raw_file(&h, 3, 0, &data));
            assert!(st_bytes(&s, "e").is_empty());
            assert_eq!(st_bytes(&s, "c"), &data[12..16]);
        }
    }
    // an empty tensor inside another one is an overlap
    let h = obj(&[three_entries(), vec![entry("e", "U8", &[0], 4, 4)]].concat());
    has(&st_err(&d, &raw_file(&h, 0, 0, &data)), &["`a` [0, 8]", "`e` [4, 4]", "overlap"]);
    // only empty tensors, no data
    let h = obj(&[entry("x", "U8", &[0], 0, 0), entry("y", "I64", &[4, 0], 0, 0)]);
    assert_eq!(st_ok(&d, &raw_file(&h, 0, 0, &[])).names().count(), 2);
}

fn three_entries() -> Vec<String> {
    vec![entry("a", "F32", &[2], 0, 8), entry("b", "U8", &[4], 8, 12), entry("c", "F16", &[2], 12, 16)]
}

#[test]
fn a_stale_header_length_is_refused_in_both_directions() {
    let d = scratch("hf-stale");
    let data: Vec<u8> = (1..=16u8).collect();
    // as the format's writers lay it out: the header padded with spaces to a multiple of 8
    st_write::write_all(&d.join("w.safetensors"), &[("a".into(), vec![2], Data::F32(vec![1.0, 2.0])), ("b".into(), vec![8], Data::U8(data[..8].to_vec()))])
        .unwrap();
    let good = std::fs::read(d.join("w.safetensors")).unwrap();
    let hlen = u64::from_le_bytes(good[..8].try_into().unwrap());
    assert_eq!(hlen % 8, 0);
    let _ = st_ok(&d, &good);
    for delta in (-8i64..=8).filter(|&x| x != 0) {
        let mut f = good.clone();
        let stale = (hlen as i64 + delta) as u64;
        f[..8].copy_from_slice(&stale.to_le_bytes());
        let e = st_err(&d, &f);
        has(&e, &[&format!("header length {stale}")]);
    }
    // the same with hand-made headers and every padding width
    for pad in 0..8usize {
        for delta in (-8i64..=8).filter(|&x| x != 0) {
            let e = st_err(&d, &raw_file(&obj(&three_entries()), pad, delta, &data));
            let stale = obj(&three_entries()).len() as i64 + pad as i64 + delta;
            has(&e, &[&format!("header length {stale}")]);
        }
    }
    // padding that is not spaces, and text before the JSON
    for tail in ["\n", "\t", "\r", "\0", " \n", "x", "  }"] {
        let h = format!("{}{tail}", obj(&three_entries()));
        let e = st_err(&d, &raw_file(&h, 0, 0, &data));
        has(&e, &["header length", "space"]);
    }
    for head in [" ", "\n", "[", "\u{feff}"] {
        let h = format!("{head}{}", obj(&three_entries()));
        has(&st_err(&d, &raw_file(&h, 0, 0, &data)), &["does not begin with `{`"]);
    }
    has(&st_err(&d, &raw_file("", 0, 0, &data)), &["header length is 0"]);
    // a header length past the file or over the bound
    for len in [u64::MAX, u64::MAX / 2, 1 << 40, 200_000_000] {
        let mut f = raw_file(&obj(&three_entries()), 0, 0, &data);
        f[..8].copy_from_slice(&len.to_le_bytes());
        has(&st_err(&d, &f), &[&format!("header length {len}"), "larger than"]);
    }
}

#[test]
fn duplicate_keys_and_metadata_rules() {
    let d = scratch("hf-dup");
    let data = [7u8; 16];
    let a = entry("a", "F32", &[2], 0, 8);
    let b = entry("b", "F32", &[2], 8, 16);
    let b_again = entry("b", "U8", &[8], 8, 16);
    for (h, key) in [
        (obj(&[a.clone(), b.clone(), b.clone()]), "b"),
        (obj(&[a.clone(), b.clone(), b_again.clone()]), "b"),
        (obj(&[b_again.clone(), a.clone(), b.clone()]), "b"),
        (format!(r#"{{"a":{{"dtype":"F32","dtype":"F32","shape":[2],"data_offsets":[0,8]}},{b}}}"#), "dtype"),
        (format!(r#"{{"a":{{"dtype":"F32","shape":[2],"data_offsets":[0,8],"shape":[2]}},{b}}}"#), "shape"),
        (format!(r#"{{"__metadata__":{{"format":"pt"}},{a},"__metadata__":{{"format":"pt"}},{b}}}"#), "__metadata__"),
        (format!(r#"{{"__metadata__":{{"format":"pt","x":"1","format":"np"}},{a},{b}}}"#), "format"),
        (format!(r#"{{"__metadata__":{{"k":"v"}},{a},{b},"x":{{"y":{{"z":1,"z":2}}}}}}"#), "z"),
    ] {
        let e = st_err(&d, &raw_file(&h, 0, 0, &data));
        has(&e, &[&format!("duplicate key `{key}`"), "header"]);
    }
    // `__metadata__` is string -> string
    for m in [r#"{"format":1}"#, r#"{"a":{"b":"c"}}"#, r#"["pt"]"#, r#""pt""#, r#"{"x":null}"#] {
        let h = format!(r#"{{"__metadata__":{m},{a},{b}}}"#);
        has(&st_err(&d, &raw_file(&h, 0, 0, &data)), &["__metadata__", "string"]);
    }
    let h = format!(r#"{{"__metadata__":{{"format":"pt","note":""}},{a},{b}}}"#);
    assert_eq!(st_ok(&d, &raw_file(&h, 0, 0, &data)).names().count(), 2);
}

#[test]
fn names_ranks_dtypes_and_counts_are_bounded() {
    let d = scratch("hf-bounds");
    let long = "n".repeat(MAX_NAME_BYTES + 1);
    has(
        &st_err(&d, &raw_file(&obj(&[entry(&long, "U8", &[1], 0, 1)]), 0, 0, &[1])),
        &[&format!("{} bytes", MAX_NAME_BYTES + 1), &format!("{MAX_NAME_BYTES}-byte limit")],
    );
    let ok_name = "n".repeat(MAX_NAME_BYTES);
    let _ = st_ok(&d, &raw_file(&obj(&[entry(&ok_name, "U8", &[1], 0, 1)]), 0, 0, &[1]));
    let rank = vec![1u64; MAX_RANK + 1];
    has(
        &st_err(&d, &raw_file(&obj(&[entry("r", "U8", &rank, 0, 1)]), 0, 0, &[1])),
        &["`r`", &format!("{} dimensions", MAX_RANK + 1), &format!("limit is {MAX_RANK}")],
    );
    let _ = st_ok(&d, &raw_file(&obj(&[entry("r", "U8", &vec![1u64; MAX_RANK], 0, 1)]), 0, 0, &[1]));
    for dt in ["F128", "f32", "", "Q8_0", "U8 "] {
        has(&st_err(&d, &raw_file(&obj(&[entry("t", dt, &[1], 0, 1)]), 0, 0, &[1])), &["`t`", &format!("dtype `{dt}` is not a safetensors dtype"), "BF16"]);
    }
    // every dtype of the format, with its size; sub-byte floats fill whole bytes
    for (dt, n, bytes) in [("BOOL", 3, 3), ("I8", 2, 2), ("F8_E4M3", 5, 5), ("U16", 2, 4), ("U32", 1, 4), ("U64", 2, 16), ("F4", 4, 2), ("F6_E2M3", 4, 3)] {
        let s = st_ok(&d, &raw_file(&obj(&[entry("t", dt, &[n], 0, bytes)]), 0, 0, &vec![9u8; bytes as usize]));
        assert_eq!(s.info("t").unwrap().dtype_name, dt);
    }
    has(&st_err(&d, &raw_file(&obj(&[entry("t", "F4", &[3], 0, 2)]), 0, 0, &[0, 0])), &["`t`", "12 bits, not a whole number of bytes"]);
    // more tensors than the bound (all empty, so the header is the only cost)
    let many: Vec<String> = (0..=MAX_TENSORS).map(|i| format!(r#""{i}":{{"dtype":"U8","shape":[0],"data_offsets":[0,0]}}"#)).collect();
    has(&st_err(&d, &raw_file(&obj(&many), 0, 0, &[])), &[&format!("{} tensors", MAX_TENSORS + 1), &format!("limit is {MAX_TENSORS}")]);
    // headers that would parse into too many values are refused before they are parsed: a long
    // shape, a long metadata list, many small objects; strings do not count by their length
    let zeros = vec!["0"; MAX_HEADER_VALUES].join(",");
    for h in [
        format!(r#"{{"a":{{"dtype":"U8","shape":[{zeros}],"data_offsets":[0,0]}}}}"#),
        format!(r#"{{"__metadata__":{{"k":[{zeros}]}}}}"#),
        format!(r#"{{"x":[{}]}}"#, vec!["{}"; MAX_HEADER_VALUES].join(",")),
    ] {
        has(&st_err(&d, &raw_file(&h, 0, 0, &[])), &["JSON values", &format!("the limit is {MAX_HEADER_VALUES}"), "before parsing"]);
    }
    let long = "v".repeat(4 * MAX_HEADER_VALUES);
    let h = format!(r#"{{"__metadata__":{{"note":"{long}"}}}}"#);
    assert_eq!(st_ok(&d, &raw_file(&h, 0, 0, &[])).names().count(), 0);
}

#[test]
fn committed_fixtures_follow_the_strict_layout() {
    // every safetensors file in the tree (written by the Python reference and by ftact) opens
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut n = 0;
    for (p, _) in listing(&root) {
        if p.extension().and_then(|e| e.to_str()) == Some("safetensors") {
            store::open_file(&p).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 10, "{n} fixture files");
}

// ---------------------------------------------------------------------------------------------
// safetensors: index
// ---------------------------------------------------------------------------------------------

/// A directory with two shards (`a` in s1, `b` in s2) and `index` as its index.
fn sharded(name: &str, index: &str) -> PathBuf {
    let d = scratch(name);
    std::fs::write(d.join("s1.safetensors"), raw_file(&obj(&[entry("a", "U8", &[4], 0, 4)]), 4, 0, &[1, 2, 3, 4])).unwrap();
    std::fs::write(d.join("s2.safetensors"), raw_file(&obj(&[entry("model.b", "U8", &[4], 0, 4)]), 4, 0, &[5, 6, 7, 8])).unwrap();
    std::fs::write(d.join("model.safetensors.index.json"), index).unwrap();
    d
}

#[test]
fn index_duplicates_and_names_are_refused() {
    let good = r#"{"metadata":{"total_size":8},"weight_map":{"a":"s1.safetensors","model.b":"s2.safetensors"}}"#;
    let s = store::open_dir(&sharded("hf-idx-ok", good)).unwrap();
    assert_eq!(s.names().count(), 2);
    for (index, needles) in [
        (r#"{"weight_map":{"a":"s1.safetensors","a":"s1.safetensors","model.b":"s2.safetensors"}}"#, &["duplicate key `a`"][..]),
        (r#"{"weight_map":{"a":"s1.safetensors","model.b":"s2.safetensors","a":"s2.safetensors"}}"#, &["duplicate key `a`"][..]),
        (r#"{"weight_map":{"a":"s1.safetensors"},"weight_map":{"a":"s1.safetensors","model.b":"s2.safetensors"}}"#, &["duplicate key `weight_map`"][..]),
        (r#"{"metadata":{},"metadata":{},"weight_map":{"a":"s1.safetensors","model.b":"s2.safetensors"}}"#, &["duplicate key `metadata`"][..]),
        (r#"{"metadata":{"total_size":8,"total_size":9},"weight_map":{"a":"s1.safetensors","model.b":"s2.safetensors"}}"#, &["duplicate key `total_size`"][..]),
        (r#"{"metadata":{"x":[{"y":1,"y":1}]},"weight_map":{"a":"s1.safetensors","model.b":"s2.safetensors"}}"#, &["duplicate key `y`"][..]),
        (
            r#"{"weight_map":{"a":"s1.safetensors","model.b":"s2.safetensors","model.language_model.b":"s2.safetensors"}}"#,
            &["one tensor twice", "`model.b`", "`model.language_model.b`"][..],
        ),
        (r#"{"weight_map":{"a":"../s1.safetensors","model.b":"s2.safetensors"}}"#, &["`../s1.safetensors` is not a file in the directory"][..]),
        (r#"{"weight_map":{"a":"","model.b":"s2.safetensors"}}"#, &["`` is not a file"][..]),
        (r#"{"weight_map":{"a":"..","model.b":"s2.safetensors"}}"#, &["`..` is not a file"][..]),
        (r#"{"weight_map":{"a":7,"model.b":"s2.safetensors"}}"#, &["weight_map[`a`] is a number"][..]),
        (r#"{"weight_map":[]}"#, &["no `weight_map` object"][..]),
        (r#"[]"#, &["not a JSON object"][..]),
        (r#"{"weight_map":{"a":"s1.safetensors"}} x"#, &["not JSON"][..]),
    ] {
        let d = sharded("hf-idx", index);
        let e = match store::open_dir(&d) {
            Ok(_) => panic!("opened with {index}"),
            Err(e) => e.to_string(),
        };
        has(&e, &["model.safetensors.index.json"]);
        has(&e, needles);
    }
    // an index that would parse into too many values is refused before it is parsed
    let d = sharded("hf-idx-values", good);
    let many = vec!["1"; 4 * MAX_TENSORS + 5000].join(",");
    std::fs::write(d.join("model.safetensors.index.json"), format!(r#"{{"metadata":{{"x":[{many}]}},"weight_map":{{}}}}"#)).unwrap();
    has(&store::open_dir(&d).err().unwrap().to_string(), &["model.safetensors.index.json", "JSON values", "before parsing"]);
    // the index is read bounded
    let d = sharded("hf-idx-big", good);
    let f = std::fs::File::create(d.join("model.safetensors.index.json")).unwrap();
    f.set_len(ftact_model::files::MAX_JSON_BYTES + 1).unwrap();
    has(&store::open_dir(&d).err().unwrap().to_string(), &[&format!("{} bytes", ftact_model::files::MAX_JSON_BYTES + 1), "limit"]);
}

// ---------------------------------------------------------------------------------------------
// special files
// ---------------------------------------------------------------------------------------------

#[test]
fn special_files_as_model_file_shard_and_index_never_block() {
    let good = r#"{"weight_map":{"a":"s1.safetensors","model.b":"s2.safetensors"}}"#;
    for k in SPECIAL {
        // the single weight file
        let d = scratch(&format!("hf-sp-single-{k}"));
        let p = d.join("model.safetensors");
        let _l = special(&p, k);
        let (dd, pp) = (d.clone(), p.clone());
        let e = within(&format!("{k} as model.safetensors"), move || store::open_dir(&dd).err().map(|e| e.to_string())).expect("opened");
        special_refusal(&e, &pp, k);
        let e = within(&format!("{k} via open_file"), move || store::open_file(&p).err().map(|e| e.to_string())).expect("opened");
        assert!(!e.is_empty());
        // a shard
        let d = sharded(&format!("hf-sp-shard-{k}"), good);
        let p = d.join("s2.safetensors");
        std::fs::remove_file(&p).unwrap();
        let _l2 = special(&p, k);
        let e = within(&format!("{k} as a shard"), move || store::open_dir(&d).err().map(|e| e.to_string())).expect("opened");
        special_refusal(&e, &p, k);
        // the index
        let d = sharded(&format!("hf-sp-index-{k}"), good);
        let p = d.join("model.safetensors.index.json");
        std::fs::remove_file(&p).unwrap();
        let _l3 = special(&p, k);
        let e = within(&format!("{k} as the index"), move || store::open_dir(&d).err().map(|e| e.to_string())).expect("opened");
        special_refusal(&e, &p, k);
        // a whole model directory (config.json a FIFO too)
        let d = tiny_model(&format!("hf-sp-model-{k}"), WType::F32);
        std::fs::remove_file(d.join("model.safetensors")).unwrap();
        let p = d.join("model.safetensors");
        let _l4 = special(&p, k);
        let e = within(&format!("{k} in ModelDir::open"), move || ftact_model::ModelDir::open(&d).err().map(|e| e.to_string())).expect("opened");
        assert!(e.contains("model.safetensors"), "{e}");
    }
}

#[test]
fn special_files_as_torch_checkpoints_never_block() {
    for k in SPECIAL {
        let d = scratch(&format!("hf-sp-torch-{k}"));
        let p = d.join("pytorch_model.bin");
        let _l = special(&p, k);
        let pp = p.clone();
        let e = within(&format!("{k} as pytorch_model.bin"), move || TorchCheckpoint::open(&pp).err().map(|e| e.to_string())).expect("opened");
        special_refusal(&e, &p, k);
    }
}

// ---------------------------------------------------------------------------------------------
// torch zip / pickle
// ---------------------------------------------------------------------------------------------

fn x(s: &str) -> Vec<u8> {
    let mut v = vec![b'X'];
    v.extend_from_slice(&(s.len() as u32).to_le_bytes());
    v.extend_from_slice(s.as_bytes());
    v
}

/// `OrderedDict({"w": FloatStorage tensor of 2 elements})`, as torch.save pickles a state_dict.
fn state_dict_pickle() -> Vec<u8> {
    let mut p = b"\x80\x02ccollections\nOrderedDict\n)R(".to_vec();
    p.extend(x("w"));
    p.extend_from_slice(b"ctorch._utils\n_rebuild_tensor_v2\n((");
    p.extend(x("storage"));
    p.extend_from_slice(b"ctorch\nFloatStorage\n");
    p.extend(x("0"));
    p.extend(x("cpu"));
    p.extend_from_slice(b"K\x02tQK\x00K\x02\x85K\x01\x85\x89ccollections\nOrderedDict\n)RtRu.");
    p
}

fn checkpoint(pkl: &[u8]) -> Vec<u8> {
    stored_zip(&[("archive/data.pkl", pkl), ("archive/byteorder", b"little"), ("archive/data/0", &[0, 0, 128, 63, 0, 0, 0, 64])])
}

fn torch_err(bytes: &[u8]) -> String {
    match torch_zip::read_archive(Path::new("ckpt.bin"), bytes) {
        Ok(t) => panic!("read {} tensors", t.len()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn a_valid_checkpoint_reads() {
    let d = scratch("hf-torch-ok");
    let p = d.join("pytorch_model.bin");
    std::fs::write(&p, checkpoint(&state_dict_pickle())).unwrap();
    let c = TorchCheckpoint::open(&p).unwrap();
    assert_eq!(c.tensors.len(), 1);
    assert_eq!((c.tensors[0].name.as_str(), c.tensors[0].dtype, c.tensors[0].shape.clone()), ("w", "F32", vec![2]));
    assert_eq!(c.bytes(&c.tensors[0]), &[0, 0, 128, 63, 0, 0, 0, 64]);
}

#[test]
fn deep_pickle_nesting_is_an_error_not_a_stack_overflow() {
    let bound = format!("deeper than {MAX_PICKLE_DEPTH} levels");
    for kind in ["list", "tuple", "marktuple", "dict", "mixed"] {
        // at the bound: a value (not a state_dict, which the archive reader then says)
        for depth in [MAX_PICKLE_DEPTH - 1, MAX_PICKLE_DEPTH - 1 + usize::from(kind == "mixed" || kind == "dict")] {
            let r = torch_zip::check_pickle(&nested_pickle(kind, depth));
            assert!(r.is_ok(), "{kind} {depth}: {r:?}");
        }
        for depth in [MAX_PICKLE_DEPTH + 2, MAX_PICKLE_DEPTH + 10, 5_000, 200_000] {
            let e = torch_zip::check_pickle(&nested_pickle(kind, depth)).unwrap_err();
            has(&e, &[&bound, "opcode", "at byte"]);
            // and through a whole checkpoint file (the value is dropped after the error)
            let e = torch_err(&checkpoint(&nested_pickle(kind, depth)));
            has(&e, &["ckpt.bin", "archive/data.pkl", &bound]);
        }
    }
    // 200,000 nested lists in a pytorch_model.bin, through import-rdt's reader
    let d = scratch("hf-deep");
    let p = d.join("pytorch_model.bin");
    std::fs::write(&p, checkpoint(&nested_pickle("list", 200_000))).unwrap();
    has(&TorchCheckpoint::open(&p).err().unwrap().to_string(), &[&p.display().to_string(), &bound]);
}

#[test]
fn pickle_stack_memo_and_work_are_bounded() {
    // a stack of MAX_PICKLE_STACK + 1 values
    let mut p = b"\x80\x02".to_vec();
    p.extend(std::iter::repeat_n(b'N', MAX_PICKLE_STACK + 1));
    p.push(b'.');
    has(&torch_zip::check_pickle(&p).unwrap_err(), &[&format!("stack deeper than {MAX_PICKLE_STACK} entries")]);
    let mut p = b"\x80\x02".to_vec();
    p.extend(std::iter::repeat_n(b'(', MAX_PICKLE_STACK + 1));
    has(&torch_zip::check_pickle(&p).unwrap_err(), &[&format!("more than {MAX_PICKLE_STACK} MARKs")]);
    // one value memoized in MAX_PICKLE_MEMO + 1 slots
    let mut p = b"\x80\x02N".to_vec();
    for i in 0..=MAX_PICKLE_MEMO as u32 {
        p.push(b'r');
        p.extend_from_slice(&i.to_le_bytes());
    }
    p.push(b'.');
    has(&torch_zip::check_pickle(&p).unwrap_err(), &[&format!("more than {MAX_PICKLE_MEMO} memo slots")]);
    // copy-on-write abuse: memoize the list after every append, so each append copies it
    // (quadratic work if unbounded)
    let mut p = b"\x80\x02]".to_vec();
    for _ in 0..20_000 {
        p.extend_from_slice(b"q\x00K\x01a");
    }
    p.push(b'.');
    has(&torch_zip::check_pickle(&p).unwrap_err(), &[&format!("more than {MAX_PICKLE_OBJECTS} objects")]);
    // malformed programs: errors, not panics
    for code in [
        &b""[..],
        b"\x80",
        b"X\xff\xff\xff\xff",
        b"\x8a\x09\x00",
        b"h\x05.",
        b"a.",
        b"s.",
        b"t.",
        b"(.",
        b"]N\x93.",
        b"\x95\x01",
        b"cos\nsystem\n.",
        b"\x80\x06.",
    ] {
        assert!(torch_zip::check_pickle(code).is_err(), "{code:?}");
    }
}

#[test]
fn zip_fields_out_of_range_are_refused() {
    let good = checkpoint(&state_dict_pickle());
    assert_eq!(torch_zip::read_archive(Path::new("ok"), &good).unwrap().len(), 1);
    let eocd = good.len() - 22;
    let cd = u32::from_le_bytes(good[eocd + 16..eocd + 20].try_into().unwrap()) as usize;
    let n = good.len() as u64;
    let put32 = |f: &mut Vec<u8>, at: usize, v: u32| f[at..at + 4].copy_from_slice(&v.to_le_bytes());
    let put16 = |f: &mut Vec<u8>, at: usize, v: u16| f[at..at + 2].copy_from_slice(&v.to_le_bytes());
    for v in [n as u32, n as u32 + 1, u32::MAX - 1, 1 << 31] {
        // central directory offset and size
        let mut f = good.clone();
        put32(&mut f, eocd + 16, v);
        has(&torch_err(&f), &["central directory", "outside the", "-byte file"]);
        let mut f = good.clone();
        put32(&mut f, eocd + 12, v);
        has(&torch_err(&f), &["central directory", "outside"]);
        // the first entry's local header offset and sizes
        let mut f = good.clone();
        put32(&mut f, cd + 42, v);
        has(&torch_err(&f), &["archive/data.pkl", "local header"]);
        let mut f = good.clone();
        put32(&mut f, cd + 20, v);
        put32(&mut f, cd + 24, v);
        has(&torch_err(&f), &["archive/data.pkl", "lies outside the"]);
    }
    // entry counts the directory cannot hold, ZIP64 markers without the ZIP64 records
    for c in [5u16, 100, 0xFFFE] {
        let mut f = good.clone();
        put16(&mut f, eocd + 10, c);
        has(&torch_err(&f), &[&format!("claims {c} entries")]);
    }
    let mut f = good.clone();
    put16(&mut f, eocd + 10, 0xFFFF);
    has(&torch_err(&f), &["ZIP64"]);
    // name and extra lengths past the directory
    for l in [200u16, 0xFFFF] {
        let mut f = good.clone();
        put16(&mut f, cd + 28, l);
        has(&torch_err(&f), &["outside the directory"]);
        let mut f = good.clone();
        put16(&mut f, cd + 30, l);
        has(&torch_err(&f), &["extra field outside the directory"]);
    }
    // every byte of the directory and the end record set to 0x00, 0xFF or 0x7F: never a panic
    for at in cd..good.len() {
        for b in [0u8, 0xFF, 0x7F] {
            let mut f = good.clone();
            f[at] = b;
            let _ = torch_zip::read_archive(Path::new("mut"), &f);
        }
    }
    // truncations at every length
    for len in 0..good.len() {
        assert!(torch_zip::read_archive(Path::new("cut"), &good[..len]).is_err());
    }
}

// ---------------------------------------------------------------------------------------------
// q8_0 tensors listed in ftact.json
// ---------------------------------------------------------------------------------------------

#[test]
fn quant_shapes_from_ftact_json_use_checked_products() {
    let src = tiny_model("hf-q-src", WType::F32);
    let out = scratch("hf-q").join("q");
    convert::convert(&src, &out, Target::Q8_0, |_, _| {}).unwrap();
    let ft_path = out.join("ftact.json");
    let ft: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&ft_path).unwrap()).unwrap();
    let name = "model.layers.0.mlp.up_proj.weight";
    for shape in [
        serde_json::json!([1u64 << 40, 1u64 << 40]),
        serde_json::json!([u64::MAX, 1]),
        serde_json::json!([2, u64::MAX]),
        serde_json::json!([1u64 << 62, 1u64 << 62, 4]),
        serde_json::json!([3, 1u64 << 63]),
        serde_json::json!([7, 9]),
    ] {
        let mut f = ft.clone();
        f["quant"]["tensors"][name] = shape.clone();
        std::fs::write(&ft_path, serde_json::to_string(&f).unwrap()).unwrap();
        let e = ftact_model::ModelDir::open(&out).err().unwrap_or_else(|| panic!("opened with {shape}")).to_string();
        assert!(e.contains(name) || e.contains("quant.tensors"), "{shape}: {e}");
    }
}

// ---------------------------------------------------------------------------------------------
// outputs
// ---------------------------------------------------------------------------------------------

#[test]
fn convert_never_deletes_what_it_did_not_create() {
    let src = tiny_model("hf-conv-src", WType::F32);
    let base = scratch("hf-conv");
    // an unrelated OUT.partial directory (with a file in it) survives a successful convert and a failed one
    let out = base.join("m8");
    std::fs::create_dir(base.join("m8.partial")).unwrap();
    std::fs::write(base.join("m8.partial/precious"), b"keep").unwrap();
    convert::convert(&src, &out, Target::Q8_0, |_, _| {}).unwrap();
    assert_eq!(std::fs::read(base.join("m8.partial/precious")).unwrap(), b"keep");
    let before = listing(&base);
    let e = convert::convert(&src, &out, Target::F16, |_, _| {}).unwrap_err().to_string();
    has(&e, &["m8", "already exists"]);
    assert_eq!(listing(&base), before);
    // a source named X.partial converted to X: the source survives
    let xp = base.join("x.partial");
    std::fs::create_dir(&xp).unwrap();
    for f in ["config.json", "ftact.json", "model.safetensors"] {
        std::fs::copy(src.join(f), xp.join(f)).unwrap();
    }
    let src_files = listing(&xp);
    convert::convert(&xp, &base.join("x"), Target::F16, |_, _| {}).unwrap();
    assert_eq!(listing(&xp), src_files);
    ftact_model::ModelDir::open(&base.join("x")).unwrap();
    // output = source, inside it, containing it (even through a symlink), a symlink, a file
    std::os::unix::fs::symlink(&src, base.join("src-link")).unwrap();
    let empty = base.join("empty");
    std::fs::create_dir(&empty).unwrap();
    std::os::unix::fs::symlink(&empty, base.join("empty-link")).unwrap();
    std::fs::write(base.join("a-file"), b"mine").unwrap();
    let parent = src.parent().unwrap().to_path_buf();
    for (o, needles) in [
        (src.clone(), &["is the source model directory", "or inside it"][..]),
        (src.join("sub"), &["inside it"][..]),
        (base.join("src-link").join("q"), &["inside it"][..]),
        (base.join("src-link"), &["is the source"][..]),
        (parent.clone(), &["contains the source"][..]),
        (base.join("empty-link"), &["not a directory", "symlink is not followed"][..]),
        (base.join("a-file"), &["already exists"][..]),
        (base.join("no/such/parent"), &["parent directory", "does not exist"][..]),
    ] {
        let before = listing(&base);
        let src_before = listing(&src);
        let e = convert::convert(&src, &o, Target::Q8_0, |_, _| {}).unwrap_err().to_string();
        has(&e, needles);
        assert_eq!(listing(&base), before, "{}", o.display());
        assert_eq!(listing(&src), src_before, "{}", o.display());
    }
    assert!(std::fs::symlink_metadata(base.join("empty-link")).unwrap().file_type().is_symlink());
    // an empty output directory is filled; a failed convert (NaN weight) leaves the parent as it was
    convert::convert(&src, &empty, Target::Q8_0, |_, _| {}).unwrap();
    let bad = base.join("bad-src");
    std::fs::create_dir(&bad).unwrap();
    for f in ["config.json", "ftact.json"] {
        std::fs::copy(src.join(f), bad.join(f)).unwrap();
    }
    let mut b = std::fs::read(src.join("model.safetensors")).unwrap();
    let last = "model.layers.1.mlp.down_proj.weight";
    let hl = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    let h: serde_json::Value = serde_json::from_slice(&b[8..8 + hl]).unwrap();
    let off = 8 + hl + h[last]["data_offsets"][0].as_u64().unwrap() as usize + 4 * 3;
    b[off..off + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(bad.join("model.safetensors"), &b).unwrap();
    let before = listing(&base);
    let e = convert::convert(&bad, &base.join("bad-out"), Target::Q8_0, |_, _| {}).unwrap_err().to_string();
    has(&e, &[last, "NaN"]);
    assert_eq!(listing(&base), before, "a failed convert left something behind");
}

#[test]
fn writers_never_replace_links_or_special_files() {
    let d = scratch("hf-writers");
    std::fs::write(d.join("target"), b"theirs").unwrap();
    std::os::unix::fs::symlink(d.join("target"), d.join("link")).unwrap();
    std::os::unix::fs::symlink("/dev/null", d.join("null-link")).unwrap();
    mkfifo(&d.join("fifo"));
    std::fs::create_dir(d.join("dir")).unwrap();
    let t = || vec![("x".to_string(), vec![2], Data::F32(vec![1.0, 2.0]))];
    for name in ["link", "null-link", "fifo", "dir"] {
        let p = d.join(name);
        let before = listing(&d);
        let pp = p.clone();
        let e = within(&format!("write_all to {name}"), move || st_write::write_all(&pp, &t()).err().map(|e| e.to_string())).expect("written");
        has(&e, &[&p.display().to_string(), "refusing to replace it"]);
        assert_eq!(listing(&d), before, "{name}");
        // synth's writer too
        let cfg = ftact_model::Config::parse(TINY_CONFIG, TINY_FTACT).unwrap();
        let pp = p.clone();
        let r = within(&format!("synth to {name}"), move || {
            ftact_offline::synth::write_filtered(&cfg, &pp, 1, WType::F32, |n| n.starts_with("plan."), |_, _| {}).is_err()
        });
        assert!(r, "{name}");
        assert_eq!(listing(&d), before, "{name}");
    }
    assert_eq!(std::fs::read(d.join("target")).unwrap(), b"theirs");
    // an unrelated `NAME.partial` survives a write of NAME; a regular file is replaced
    std::fs::write(d.join("out.safetensors.partial"), b"theirs").unwrap();
    std::fs::write(d.join("out.safetensors"), b"old").unwrap();
    st_write::write_all(&d.join("out.safetensors"), &t()).unwrap();
    assert_eq!(std::fs::read(d.join("out.safetensors.partial")).unwrap(), b"theirs");
    assert_eq!(store::open_file(&d.join("out.safetensors")).unwrap().read_f32("x").unwrap().unwrap().1, vec![1.0, 2.0]);
    // a writer abandoned half-way leaves nothing
    let before = listing(&d);
    let mut w = st_write::Writer::create(&d.join("half.safetensors"), vec![st_write::Decl { name: "a".into(), dtype: "U8", shape: vec![4], elem: 1 }]).unwrap();
    w.write(&[1, 2]).unwrap();
    assert!(w.finish().is_err());
    assert_eq!(listing(&d), before);
    // declarations whose sizes overflow are refused before anything is created
    for shape in [vec![usize::MAX, 2], vec![1 << 40, 1 << 40]] {
        let r = st_write::Writer::create(&d.join("big.safetensors"), vec![st_write::Decl { name: "a".into(), dtype: "F32", shape, elem: 4 }]);
        has(&r.err().unwrap().to_string(), &["`a`", "overflows"]);
        assert_eq!(listing(&d), before);
    }
}
