//! Minimal reader of PyTorch zip checkpoints (`torch.save`, the format since torch 1.6): a ZIP
//! archive with `<prefix>/data.pkl` (a pickled `state_dict`), `<prefix>/data/<key>` (one raw
//! storage per key) and a few small metadata entries (`version`, `byteorder`, ...).
//!
//! Two parts, both written against the specs rather than any loader:
//! - ZIP (PKWARE APPNOTE 6.3): the end-of-central-directory record (and its ZIP64 form, which
//!   `torch.save` writes for archives over 4 GiB), the central directory, and each entry's local
//!   header (whose extra field differs from the central one: torch pads it so that storages start
//!   64-byte aligned). Only STORED entries are read — torch never compresses, and reading a
//!   deflated entry would need an inflater we do not ship; one is refused with a clear error.
//! - Pickle: a small VM that knows only the opcodes a torch `state_dict` uses (protocol 2, plus the
//!   protocol-4 FRAME/MEMOIZE/STACK_GLOBAL/SHORT_BINUNICODE that other writers emit) and only the
//!   globals needed to rebuild tensors. Pickle is a program: `GLOBAL os system` + `REDUCE` would
//!   run a shell command in Python. Here every global outside a short allowlist is an error that
//!   names it, and REDUCE only ever "calls" the allowlisted constructors, which we interpret
//!   ourselves — nothing is ever executed.
//!
//! The result is the ordered list of tensors (name, dtype, shape, byte range in the mapped file);
//! bytes stay in the memory map.
//!
//! Hostile input: the checkpoint is opened only if it is a regular file
//! ([`ftact_model::files::open_regular`]: a FIFO or device never blocks the open). Every ZIP size
//! and offset is checked arithmetic, bounded by the file length before it is used, and the entry
//! count by [`MAX_ZIP_ENTRIES`] and by what the central directory can hold. The pickle VM bounds
//! its stack and marks ([`MAX_PICKLE_STACK`]), its memo ([`MAX_PICKLE_MEMO`]), the objects it
//! creates or copies ([`MAX_PICKLE_OBJECTS`]) and the nesting depth of any value
//! ([`MAX_PICKLE_DEPTH`]); a container's depth is recorded when it is built, so a value deeper than
//! the bound is refused before it exists, and dropping any value recurses at most that deep (a
//! pickle nesting 200,000 lists is an error, not a stack overflow).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use memmap2::Mmap;

use ftact_model::error::{ModelError, Result};

/// One tensor of a checkpoint: a contiguous byte range of the mapped archive.
#[derive(Clone, Debug, PartialEq)]
pub struct TorchTensor {
    pub name: String,
    /// safetensors spelling: `F32`, `F16` or `BF16`
    pub dtype: &'static str,
    pub shape: Vec<usize>,
    /// absolute byte range in the file
    pub start: usize,
    pub end: usize,
}

/// A mapped torch zip checkpoint and its tensors, in pickle (state_dict) order.
pub struct TorchCheckpoint {
    pub path: PathBuf,
    map: Mmap,
    pub tensors: Vec<TorchTensor>,
}

impl TorchCheckpoint {
    /// Maps `path`, reads the archive directory and unpickles `data.pkl`.
    pub fn open(path: &Path) -> Result<TorchCheckpoint> {
        let file = ftact_model::files::open_regular(path)?;
        // SAFETY: mapped read-only; as for model files we rely on the checkpoint not being
        // truncated while it is read.
        let map = unsafe { Mmap::map(&file) }.map_err(|e| io(path, e.to_string()))?;
        let tensors = read_archive(path, &map)?;
        Ok(TorchCheckpoint { path: path.to_path_buf(), map, tensors })
    }

    /// The raw (little-endian) bytes of a tensor.
    pub fn bytes(&self, t: &TorchTensor) -> &[u8] {
        &self.map[t.start..t.end]
    }
}

fn io(path: &Path, what: impl Into<String>) -> ModelError {
    ModelError::Io { path: path.to_path_buf(), what: what.into() }
}

/// True if the bytes start like a ZIP archive (a local file header).
pub fn looks_like_zip(head: &[u8]) -> bool {
    head.starts_with(b"PK\x03\x04")
}

// ---------------------------------------------------------------------------------------------
// ZIP
// ---------------------------------------------------------------------------------------------

/// One STORED entry: where its data lies in the file.
#[derive(Clone, Copy, Debug)]
struct Entry {
    start: usize,
    len: usize,
}

/// `b[at..at + n]`, None if any of it lies outside `b` (or the end overflows).
fn slice_at(b: &[u8], at: usize, n: usize) -> Option<&[u8]> {
    b.get(at..at.checked_add(n)?)
}
fn u16_at(b: &[u8], at: usize) -> Option<u16> {
    slice_at(b, at, 2).map(|s| u16::from_le_bytes([s[0], s[1]]))
}
fn u32_at(b: &[u8], at: usize) -> Option<u32> {
    slice_at(b, at, 4).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
}
fn u64_at(b: &[u8], at: usize) -> Option<u64> {
    slice_at(b, at, 8).map(|s| u64::from_le_bytes([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]]))
}

const EOCD_SIG: u32 = 0x0605_4b50;
const EOCD64_LOC_SIG: u32 = 0x0706_4b50;
const EOCD64_SIG: u32 = 0x0606_4b50;
const CDIR_SIG: u32 = 0x0201_4b50;
const LOCAL_SIG: u32 = 0x0403_4b50;
/// Fixed part of a central directory entry (APPNOTE 4.3.12).
const CDIR_FIXED: usize = 46;
/// Fixed part of a local file header (APPNOTE 4.3.7).
const LOCAL_FIXED: usize = 30;

/// Entries of a checkpoint archive: one per storage plus a few metadata files (RDT-1B has ~500;
/// a 70B model a few thousand).
pub const MAX_ZIP_ENTRIES: u64 = 1 << 20;

/// Reads the central directory: entry name -> data range. Refuses compressed, encrypted and
/// multi-disk archives, and any range outside the file.
fn zip_entries(path: &Path, b: &[u8]) -> Result<HashMap<String, Entry>> {
    let bad = |what: String| io(path, format!("not a readable torch zip archive: {what}"));
    let flen = b.len();
    if !looks_like_zip(b) {
        return Err(io(
            path,
            "not a zip archive (torch.save's zip format, torch >= 1.6, is required; the legacy format of \
             `_use_new_zipfile_serialization=False` is not supported — re-save it with a current torch)",
        ));
    }
    // The EOCD record is 22 bytes plus a comment of at most 65535 bytes, at the very end.
    let min = flen.saturating_sub(22 + 65535);
    let mut eocd = None;
    let mut at = flen.saturating_sub(22);
    loop {
        if u32_at(b, at) == Some(EOCD_SIG) && u16_at(b, at + 20).map(|c| at + 22 + usize::from(c)) == Some(flen) {
            eocd = Some(at);
            break;
        }
        if at == min || at == 0 {
            break;
        }
        at -= 1;
    }
    let eocd = eocd.ok_or_else(|| bad("no end-of-central-directory record (truncated file?)".into()))?;
    // eocd + 22 <= flen: every fixed field is inside the file
    let field16 = |o: usize| u16_at(b, eocd + o).unwrap_or(0);
    let field32 = |o: usize| u32_at(b, eocd + o).unwrap_or(0);
    if field16(4) != 0 || field16(6) != 0 {
        return Err(bad("multi-disk archives are not supported".into()));
    }
    let mut n_entries = u64::from(field16(10));
    let mut cd_size = u64::from(field32(12));
    let mut cd_off = u64::from(field32(16));
    // ZIP64: any saturated field means the real values are in the ZIP64 EOCD record, found
    // through the locator just before the EOCD.
    if n_entries == 0xFFFF || cd_size == 0xFFFF_FFFF || cd_off == 0xFFFF_FFFF {
        let loc = eocd.checked_sub(20).ok_or_else(|| bad("ZIP64 fields but no ZIP64 locator".into()))?;
        if u32_at(b, loc) != Some(EOCD64_LOC_SIG) {
            return Err(bad("ZIP64 fields but no ZIP64 end-of-central-directory locator".into()));
        }
        let rec64 = u64_at(b, loc + 8).ok_or_else(|| bad("bad ZIP64 locator".into()))?;
        let rec = usize::try_from(rec64)
            .ok()
            .filter(|&r| r < loc)
            .ok_or_else(|| bad(format!("the ZIP64 locator points at offset {rec64}, not before the locator at {loc} in the {flen}-byte file")))?;
        if u32_at(b, rec) != Some(EOCD64_SIG) {
            return Err(bad(format!("no ZIP64 end-of-central-directory record at offset {rec}")));
        }
        n_entries = u64_at(b, rec + 32).ok_or_else(|| bad("truncated ZIP64 record".into()))?;
        cd_size = u64_at(b, rec + 40).ok_or_else(|| bad("truncated ZIP64 record".into()))?;
        cd_off = u64_at(b, rec + 48).ok_or_else(|| bad("truncated ZIP64 record".into()))?;
    }
    let (cd_start, cd_end) = match (usize::try_from(cd_off), usize::try_from(cd_size)) {
        (Ok(o), Ok(s)) if o.checked_add(s).is_some_and(|e| e <= flen) => (o, o + s),
        _ => return Err(bad(format!("central directory [{cd_off}, +{cd_size}) lies outside the {flen}-byte file"))),
    };
    // each entry takes at least 46 bytes of the directory
    let fits = u64::try_from((cd_end - cd_start) / CDIR_FIXED).unwrap_or(u64::MAX);
    if n_entries > fits || n_entries > MAX_ZIP_ENTRIES {
        return Err(bad(format!("the directory claims {n_entries} entries; its {cd_size} bytes hold at most {fits}, and the limit is {MAX_ZIP_ENTRIES}")));
    }
    let mut p = cd_start;
    let mut out = HashMap::new();
    for i in 0..n_entries {
        let fixed = slice_at(b, p, CDIR_FIXED).filter(|_| p + CDIR_FIXED <= cd_end);
        let Some(fixed) = fixed.filter(|f| u32_at(f, 0) == Some(CDIR_SIG)) else {
            return Err(bad(format!("central directory entry {i} at offset {p} is malformed")));
        };
        let f16 = |o: usize| u16_at(fixed, o).unwrap_or(0);
        let f32_ = |o: usize| u32_at(fixed, o).unwrap_or(0);
        let flags = f16(8);
        let method = f16(10);
        let mut csize = u64::from(f32_(20));
        let mut usize_ = u64::from(f32_(24));
        let (nlen, xlen, clen) = (usize::from(f16(28)), usize::from(f16(30)), usize::from(f16(32)));
        let mut local = u64::from(f32_(42));
        let name_at = p + CDIR_FIXED;
        let in_dir = |at: usize, n: usize| slice_at(b, at, n).filter(|_| at + n <= cd_end);
        let name_b = in_dir(name_at, nlen).ok_or_else(|| bad(format!("entry {i}: name [{name_at}, +{nlen}) outside the directory")))?;
        let name = String::from_utf8_lossy(name_b).into_owned();
        let extra = in_dir(name_at + nlen, xlen).ok_or_else(|| bad(format!("entry `{name}`: extra field outside the directory")))?;
        // ZIP64 extended information (header 0x0001): 8-byte values, present only for the
        // fields saturated in the fixed header, in this order.
        let mut x = 0;
        while let (Some(id), Some(sz)) = (u16_at(extra, x), u16_at(extra, x + 2)) {
            let sz = usize::from(sz);
            let body =
                slice_at(extra, x + 4, sz).ok_or_else(|| bad(format!("entry `{name}`: extra field 0x{id:04x} of {sz} bytes runs past the extra data")))?;
            if id == 0x0001 {
                let mut q = 0;
                for v in [&mut usize_, &mut csize, &mut local] {
                    if *v == 0xFFFF_FFFF {
                        *v = u64_at(body, q).ok_or_else(|| bad(format!("entry `{name}`: ZIP64 extra field of {sz} bytes lacks a saturated field")))?;
                        q += 8;
                    }
                }
            }
            x += 4 + sz;
        }
        if flags & 1 != 0 {
            return Err(bad(format!("entry `{name}` is encrypted")));
        }
        if method != 0 {
            let what = if method == 8 { "deflate-compressed".to_string() } else { format!("compressed (method {method})") };
            return Err(io(
                path,
                format!(
                    "zip entry `{name}` is {what}; only STORED (uncompressed) entries are supported, as torch.save writes them \
                     — re-save the checkpoint with torch.save instead of re-zipping it"
                ),
            ));
        }
        if csize != usize_ {
            return Err(bad(format!("STORED entry `{name}` has compressed size {csize} != size {usize_}")));
        }
        // The data follows the local header, whose name/extra lengths are its own.
        let lh = usize::try_from(local)
            .ok()
            .filter(|&l| l < flen)
            .ok_or_else(|| bad(format!("entry `{name}`: local header offset {local} is outside the {flen}-byte file")))?;
        let lfixed = slice_at(b, lh, LOCAL_FIXED)
            .filter(|l| u32_at(l, 0) == Some(LOCAL_SIG))
            .ok_or_else(|| bad(format!("entry `{name}`: no local header at offset {lh}")))?;
        let lnlen = usize::from(u16_at(lfixed, 26).unwrap_or(0));
        let lxlen = usize::from(u16_at(lfixed, 28).unwrap_or(0));
        let start = lh + LOCAL_FIXED + lnlen + lxlen; // lh < flen, the rest < 2^17: no overflow
        let len = usize::try_from(usize_)
            .ok()
            .filter(|&n| slice_at(b, start, n).is_some())
            .ok_or_else(|| bad(format!("entry `{name}`: data [{start}, +{usize_}) lies outside the {flen}-byte file")))?;
        if out.insert(name.clone(), Entry { start, len }).is_some() {
            return Err(bad(format!("entry `{name}` appears twice")));
        }
        p = name_at + nlen + xlen + clen; // checked above for name and extra; the comment need not be read
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Pickle
// ---------------------------------------------------------------------------------------------

/// The globals a state_dict pickle may name. Anything else is refused by name.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    /// a typed storage class: its safetensors dtype and element size
    Storage(&'static str, usize),
}

fn allow_global(module: &str, name: &str) -> std::result::Result<Global, String> {
    Ok(match (module, name) {
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
        ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
        ("torch", "FloatStorage") => Global::Storage("F32", 4),
        ("torch", "HalfStorage") => Global::Storage("F16", 2),
        ("torch", "BFloat16Storage") => Global::Storage("BF16", 2),
        ("torch", s) if s.ends_with("Storage") => {
            return Err(format!("storage type `torch.{s}` is not supported (weights must be F32, F16 or BF16: FloatStorage, HalfStorage, BFloat16Storage)"))
        }
        _ => {
            return Err(format!(
                "global `{module}.{name}` is not allowed: only collections.OrderedDict, torch._utils._rebuild_tensor_v2, \
                 torch._utils._rebuild_parameter and the F32/F16/BF16 storage types may appear in a weight checkpoint"
            ))
        }
    })
}

#[derive(Clone, Debug)]
struct Storage {
    dtype: &'static str,
    elem: usize,
    key: String,
    numel: u64,
}

#[derive(Clone, Debug)]
enum Val {
    None,
    /// requires_grad and the like: the value is never needed
    Bool,
    Int(i64),
    Str(Rc<str>),
    Tuple(Rc<Seq>),
    List(Rc<Seq>),
    Dict(Rc<Pairs>),
    Global(Global),
    Storage(Rc<Storage>),
    Tensor(Rc<(Storage, usize, Vec<usize>)>), // storage, element offset, shape
}

/// A tuple's or list's items and its nesting depth (1 + the deepest item; recorded as it is
/// built so that no value deeper than [`MAX_PICKLE_DEPTH`] ever exists).
#[derive(Clone, Debug, Default)]
struct Seq {
    depth: usize,
    items: Vec<Val>,
}

/// A dict's items (in insertion order) and its nesting depth.
#[derive(Clone, Debug, Default)]
struct Pairs {
    depth: usize,
    items: Vec<(Val, Val)>,
}

impl Val {
    fn kind(&self) -> &'static str {
        match self {
            Val::None => "None",
            Val::Bool => "bool",
            Val::Int(_) => "int",
            Val::Str(_) => "str",
            Val::Tuple(_) => "tuple",
            Val::List(_) => "list",
            Val::Dict(_) => "dict",
            Val::Global(_) => "class",
            Val::Storage(_) => "storage",
            Val::Tensor(_) => "tensor",
        }
    }
    /// Containers: their recorded depth; everything else is a leaf (0).
    fn depth(&self) -> usize {
        match self {
            Val::Tuple(s) | Val::List(s) => s.depth,
            Val::Dict(d) => d.depth,
            _ => 0,
        }
    }
    fn tuple(items: Vec<Val>) -> std::result::Result<Val, String> {
        let depth = nested(items.iter().map(Val::depth).max().unwrap_or(0))?;
        Ok(Val::Tuple(Rc::new(Seq { depth, items })))
    }
}

/// The depth of a container holding an item `child` deep, refused past the bound.
fn nested(child: usize) -> std::result::Result<usize, String> {
    let d = child + 1; // child <= MAX_PICKLE_DEPTH
    if d > MAX_PICKLE_DEPTH {
        return Err(format!("values nest deeper than {MAX_PICKLE_DEPTH} levels (a state_dict needs fewer than 10)"));
    }
    Ok(d)
}

/// Real state_dict pickles are a few hundred KiB; the bound keeps a corrupt entry from making
/// the VM chew on gigabytes.
const MAX_PICKLE: usize = 256 << 20;
/// Nesting depth of any pickled value (a state_dict is ~4 deep: dict, tensor arguments, storage
/// tuple; `_metadata` is a dict of dicts). Also bounds the recursion of dropping a value.
pub const MAX_PICKLE_DEPTH: usize = 100;
/// Entries on the VM's stack, and MARKs (a state_dict's SETITEMS batches hold 2 × 1000).
pub const MAX_PICKLE_STACK: usize = 1 << 20;
/// Memo slots (torch memoizes every object: ~10 per tensor).
pub const MAX_PICKLE_MEMO: usize = 1 << 20;
/// Objects the VM creates, memoizes or copies in all (each push, each PUT, and each item of a
/// container copied because the memo shares it): ~20 per tensor in a state_dict, so this is
/// 200,000 tensors' worth, and at 32 bytes a value the VM's memory stays under ~150 MB.
pub const MAX_PICKLE_OBJECTS: u64 = 1 << 22;

struct Vm<'a> {
    code: &'a [u8],
    pc: usize,
    stack: Vec<Val>,
    marks: Vec<usize>,
    memo: HashMap<u32, Val>,
    objects: u64,
}

impl<'a> Vm<'a> {
    fn new(code: &'a [u8]) -> Vm<'a> {
        Vm { code, pc: 0, stack: Vec::new(), marks: Vec::new(), memo: HashMap::new(), objects: 0 }
    }
    fn charge(&mut self, n: usize) -> std::result::Result<(), String> {
        self.objects = self.objects.saturating_add(u64::try_from(n).unwrap_or(u64::MAX));
        if self.objects > MAX_PICKLE_OBJECTS {
            return Err(format!("the pickle creates more than {MAX_PICKLE_OBJECTS} objects"));
        }
        Ok(())
    }
    fn push(&mut self, v: Val) -> std::result::Result<(), String> {
        if self.stack.len() >= MAX_PICKLE_STACK {
            return Err(format!("stack deeper than {MAX_PICKLE_STACK} entries"));
        }
        self.charge(1)?;
        self.stack.push(v);
        Ok(())
    }
    fn take(&mut self, n: usize) -> std::result::Result<&'a [u8], String> {
        let s = self
            .pc
            .checked_add(n)
            .and_then(|end| self.code.get(self.pc..end))
            .ok_or_else(|| format!("truncated at byte {} (needs {n} more bytes)", self.pc))?;
        self.pc += n;
        Ok(s)
    }
    fn u8(&mut self) -> std::result::Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> std::result::Result<u32, String> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn pop(&mut self) -> std::result::Result<Val, String> {
        if self.marks.last().is_some_and(|&m| m >= self.stack.len()) {
            return Err("stack underflow (popped past a MARK)".into());
        }
        self.stack.pop().ok_or_else(|| "stack underflow".into())
    }
    fn pop_mark(&mut self) -> std::result::Result<Vec<Val>, String> {
        let m = self.marks.pop().ok_or("no MARK on the stack")?;
        if m > self.stack.len() {
            return Err("MARK beyond the stack".into());
        }
        Ok(self.stack.split_off(m))
    }
    /// The list on top of the stack, unshared (a copy if the memo holds it too, charged per item).
    fn top_list(&mut self, op: &str) -> std::result::Result<&mut Seq, String> {
        let n = match self.stack.last() {
            Some(Val::List(l)) => {
                if Rc::strong_count(l) > 1 {
                    l.items.len()
                } else {
                    0
                }
            }
            Some(other) => return Err(format!("{op} on a {}", other.kind())),
            None => return Err("stack underflow".into()),
        };
        self.charge(n)?;
        match self.stack.last_mut() {
            Some(Val::List(l)) => Ok(Rc::make_mut(l)),
            _ => Err("stack underflow".into()),
        }
    }
    /// The dict on top of the stack, unshared.
    fn top_dict(&mut self, op: &str) -> std::result::Result<&mut Pairs, String> {
        let n = match self.stack.last() {
            Some(Val::Dict(d)) => {
                if Rc::strong_count(d) > 1 {
                    d.items.len()
                } else {
                    0
                }
            }
            Some(other) => return Err(format!("{op} on a {}", other.kind())),
            None => return Err("stack underflow".into()),
        };
        self.charge(n)?;
        match self.stack.last_mut() {
            Some(Val::Dict(d)) => Ok(Rc::make_mut(d)),
            _ => Err("stack underflow".into()),
        }
    }
    fn string(&mut self, n: usize) -> std::result::Result<Val, String> {
        let s = self.take(n)?;
        let s = std::str::from_utf8(s).map_err(|_| "string is not UTF-8".to_string())?;
        Ok(Val::Str(Rc::from(s)))
    }
    fn line(&mut self) -> std::result::Result<&'a str, String> {
        let rest = self.code.get(self.pc..).unwrap_or(&[]);
        let n = rest.iter().position(|&c| c == b'\n').ok_or("GLOBAL without a newline")?;
        let s = std::str::from_utf8(&rest[..n]).map_err(|_| "GLOBAL name is not UTF-8".to_string())?;
        self.pc += n + 1;
        Ok(s)
    }

    fn run(&mut self) -> std::result::Result<Val, String> {
        loop {
            let at = self.pc;
            let op = self.u8()?;
            match self.step(op) {
                Ok(Some(v)) => return Ok(v),
                Ok(None) => {}
                Err(e) => return Err(format!("{e} (opcode 0x{op:02x} at byte {at})")),
            }
        }
    }

    /// Runs one opcode; `Some` at STOP.
    fn step(&mut self, op: u8) -> std::result::Result<Option<Val>, String> {
        match op {
            0x80 => {
                // PROTO
                let v = self.u8()?;
                if v > 5 {
                    return Err(format!("pickle protocol {v} is unknown"));
                }
            }
            0x95 => {
                // FRAME: a length hint only
                self.take(8)?;
            }
            b'}' => self.push(Val::Dict(Rc::new(Pairs { depth: 1, items: Vec::new() })))?,
            b']' => self.push(Val::List(Rc::new(Seq { depth: 1, items: Vec::new() })))?,
            b')' => self.push(Val::Tuple(Rc::new(Seq { depth: 1, items: Vec::new() })))?,
            b'(' => {
                if self.marks.len() >= MAX_PICKLE_STACK {
                    return Err(format!("more than {MAX_PICKLE_STACK} MARKs"));
                }
                self.marks.push(self.stack.len());
            }
            b't' => {
                let items = self.pop_mark()?;
                let t = Val::tuple(items)?;
                self.push(t)?;
            }
            0x85..=0x87 => {
                let n = usize::from(op - 0x84);
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.pop()?);
                }
                items.reverse();
                let t = Val::tuple(items)?;
                self.push(t)?;
            }
            b'X' => {
                let n = usize::try_from(self.u32()?).map_err(|_| "string length does not fit in memory".to_string())?;
                let v = self.string(n)?;
                self.push(v)?;
            }
            0x8c => {
                let n = usize::from(self.u8()?);
                let v = self.string(n)?;
                self.push(v)?;
            }
            b'J' => {
                let s = self.take(4)?;
                self.push(Val::Int(i64::from(i32::from_le_bytes([s[0], s[1], s[2], s[3]]))))?;
            }
            b'K' => {
                let v = self.u8()?;
                self.push(Val::Int(i64::from(v)))?;
            }
            b'M' => {
                let s = self.take(2)?;
                self.push(Val::Int(i64::from(u16::from_le_bytes([s[0], s[1]]))))?;
            }
            0x8a => {
                // LONG1: n little-endian two's-complement bytes; sizes beyond i64 are refused
                let n = usize::from(self.u8()?);
                let s = self.take(n)?;
                if n > 8 {
                    return Err(format!("integer of {n} bytes is too large"));
                }
                let mut v: i64 = if s.last().is_some_and(|&b| b & 0x80 != 0) { -1 } else { 0 };
                for &byte in s.iter().rev() {
                    v = (v << 8) | i64::from(byte);
                }
                self.push(Val::Int(v))?;
            }
            0x88 | 0x89 => self.push(Val::Bool)?,
            b'N' => self.push(Val::None)?,
            b'q' | b'r' | 0x94 => {
                let idx = match op {
                    b'q' => u32::from(self.u8()?),
                    b'r' => self.u32()?,
                    _ => u32::try_from(self.memo.len()).map_err(|_| "memo too large".to_string())?,
                };
                let v = self.stack.last().cloned().ok_or("PUT on an empty stack")?;
                if self.memo.len() >= MAX_PICKLE_MEMO && !self.memo.contains_key(&idx) {
                    return Err(format!("more than {MAX_PICKLE_MEMO} memo slots"));
                }
                // Values are shared through Rc, so memoising is O(1) whatever they hold.
                self.charge(1)?;
                self.memo.insert(idx, v);
            }
            b'h' | b'j' => {
                let idx = if op == b'h' { u32::from(self.u8()?) } else { self.u32()? };
                let v = self.memo.get(&idx).cloned().ok_or_else(|| format!("GET of unknown memo slot {idx}"))?;
                self.push(v)?;
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                let child = k.depth().max(v.depth());
                let d = self.top_dict("SETITEM")?;
                d.depth = d.depth.max(nested(child)?);
                d.items.push((k, v));
            }
            b'u' => {
                let items = self.pop_mark()?;
                if items.len() % 2 != 0 {
                    return Err("SETITEMS with an odd number of items".into());
                }
                let child = items.iter().map(Val::depth).max().unwrap_or(0);
                let d = self.top_dict("SETITEMS")?;
                d.depth = d.depth.max(nested(child)?);
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.items.push((k, v));
                }
            }
            b'a' => {
                let v = self.pop()?;
                let child = v.depth();
                let l = self.top_list("APPEND")?;
                l.depth = l.depth.max(nested(child)?);
                l.items.push(v);
            }
            b'e' => {
                let items = self.pop_mark()?;
                let child = items.iter().map(Val::depth).max().unwrap_or(0);
                let l = self.top_list("APPENDS")?;
                l.depth = l.depth.max(nested(child)?);
                l.items.extend(items);
            }
            b'c' => {
                let module = self.line()?;
                let name = self.line()?;
                let g = allow_global(module, name)?;
                self.push(Val::Global(g))?;
            }
            0x93 => {
                // STACK_GLOBAL (protocol 4)
                let name = self.pop()?;
                let module = self.pop()?;
                match (&module, &name) {
                    (Val::Str(m), Val::Str(n)) => {
                        let g = allow_global(m, n)?;
                        self.push(Val::Global(g))?;
                    }
                    _ => return Err("STACK_GLOBAL without two strings".into()),
                }
            }
            b'Q' => {
                let pid = self.pop()?;
                let s = persistent_storage(&pid)?;
                self.push(Val::Storage(Rc::new(s)))?;
            }
            b'R' => {
                let args = self.pop()?;
                let f = self.pop()?;
                let args = match args {
                    Val::Tuple(t) => t,
                    other => return Err(format!("REDUCE with {} arguments instead of a tuple", other.kind())),
                };
                let v = match f {
                    Val::Global(Global::OrderedDict) if args.items.is_empty() => Val::Dict(Rc::new(Pairs { depth: 1, items: Vec::new() })),
                    Val::Global(Global::RebuildTensorV2) => rebuild_tensor(&args.items)?,
                    Val::Global(Global::RebuildParameter) => match args.items.first() {
                        Some(t @ Val::Tensor(_)) => t.clone(),
                        _ => return Err("_rebuild_parameter without a tensor".into()),
                    },
                    Val::Global(g) => return Err(format!("{g:?} cannot be called with these arguments")),
                    other => return Err(format!("REDUCE calls a {}, not an allowed global", other.kind())),
                };
                self.push(v)?;
            }
            b'b' => {
                // BUILD: a state_dict's `_metadata` (module versions) set on the OrderedDict;
                // it carries no weights, so it is checked for shape and dropped.
                let state = self.pop()?;
                match (self.stack.last(), &state) {
                    (Some(Val::Dict(_)), Val::Dict(_) | Val::None) => {}
                    (Some(t), _) => return Err(format!("BUILD of a {} with a {} state", t.kind(), state.kind())),
                    (None, _) => return Err("BUILD on an empty stack".into()),
                }
            }
            b'.' => return self.pop().map(Some),
            _ => return Err(format!("opcode 0x{op:02x} is not supported in a weight checkpoint")),
        }
        Ok(None)
    }
}

/// `('storage', storage_type, key, location, numel)`
fn persistent_storage(pid: &Val) -> std::result::Result<Storage, String> {
    let Val::Tuple(t) = pid else { return Err(format!("persistent id is a {}, not a tuple", pid.kind())) };
    match t.items.as_slice() {
        [Val::Str(tag), Val::Global(Global::Storage(dtype, elem)), Val::Str(key), Val::Str(_loc), Val::Int(numel)] if &**tag == "storage" => {
            let numel = u64::try_from(*numel).map_err(|_| format!("storage `{key}` has {numel} elements"))?;
            Ok(Storage { dtype, elem: *elem, key: key.to_string(), numel })
        }
        [Val::Str(tag), ..] if &**tag == "storage" => Err("persistent id `storage` with an unexpected layout".into()),
        _ => Err("persistent id is not a ('storage', type, key, location, numel) tuple".into()),
    }
}

fn ints(v: &Val, what: &str) -> std::result::Result<Vec<i64>, String> {
    match v {
        Val::Tuple(t) if t.items.len() > MAX_TENSOR_RANK => Err(format!("{what} has {} dimensions; the limit is {MAX_TENSOR_RANK}", t.items.len())),
        Val::Tuple(t) => t.items.iter().map(|x| if let Val::Int(i) = x { Ok(*i) } else { Err(format!("{what} holds a {}", x.kind())) }).collect(),
        other => Err(format!("{what} is a {}, not a tuple", other.kind())),
    }
}

/// Dimensions of a tensor: the safetensors reader's bound (what import-rdt writes must load).
const MAX_TENSOR_RANK: usize = ftact_model::store::MAX_RANK;

/// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata])`
fn rebuild_tensor(args: &[Val]) -> std::result::Result<Val, String> {
    if args.len() < 6 || args.len() > 7 {
        return Err(format!("_rebuild_tensor_v2 with {} arguments (expected 6 or 7)", args.len()));
    }
    let Val::Storage(st) = &args[0] else { return Err(format!("_rebuild_tensor_v2 of a {}, not a storage", args[0].kind())) };
    let Val::Int(off) = args[1] else { return Err("storage offset is not an int".into()) };
    let size = ints(&args[2], "size")?;
    let stride = ints(&args[3], "stride")?;
    if off < 0 || size.iter().any(|&s| s < 0) || size.len() != stride.len() {
        return Err(format!("bad view: offset {off}, size {size:?}, stride {stride:?}"));
    }
    // Only row-major contiguous views map to a byte range; dims of size 1 may carry any stride
    // (torch does not normalise them).
    let mut want = 1i64;
    for (&n, &s) in size.iter().zip(&stride).rev() {
        if n != 1 && s != want {
            return Err(format!("tensor of size {size:?} has strides {stride:?}, not contiguous (expected row-major strides); save `.contiguous()` tensors"));
        }
        want = want.saturating_mul(n);
    }
    let shape: Vec<usize> =
        size.iter().map(|&n| usize::try_from(n)).collect::<std::result::Result<_, _>>().map_err(|_| format!("size {size:?} does not fit in memory"))?;
    let numel: u64 = size
        .iter()
        .try_fold(1u64, |a, &n| u64::try_from(n).ok().and_then(|n| a.checked_mul(n)))
        .ok_or_else(|| format!("tensor of size {size:?} has more elements than fit in 64 bits"))?;
    let off_u = u64::try_from(off).map_err(|_| format!("storage offset {off}"))?;
    if off_u.checked_add(numel).is_none_or(|e| e > st.numel) {
        return Err(format!("view [offset {off}, {numel} elements] exceeds its storage of {} elements", st.numel));
    }
    let off_us = usize::try_from(off).map_err(|_| format!("storage offset {off} does not fit in memory"))?;
    Ok(Val::Tensor(Rc::new(((**st).clone(), off_us, shape))))
}

/// Runs a pickle (a `data.pkl`) through the VM with every bound of the module header; the
/// result's kind, or the error. Public for the fuzz targets (the VM's input is bytes alone).
pub fn check_pickle(code: &[u8]) -> std::result::Result<&'static str, String> {
    if code.len() > MAX_PICKLE {
        return Err(format!("the pickle is {} bytes, over the {MAX_PICKLE}-byte limit", code.len()));
    }
    Vm::new(code).run().map(|v| v.kind())
}

/// Reads a torch zip checkpoint whose whole contents are `b` (`path` is for messages): the
/// archive directory, then the unpickled state_dict, each tensor checked against its storage.
/// [`TorchCheckpoint::open`] calls it on the mapped file; public for the fuzz targets.
pub fn read_archive(path: &Path, b: &[u8]) -> Result<Vec<TorchTensor>> {
    let entries = zip_entries(path, b)?;
    let pkls: Vec<&String> = entries.keys().filter(|n| n.ends_with("/data.pkl") || n.as_str() == "data.pkl").collect();
    let pkl_name = match pkls.as_slice() {
        [one] => (*one).clone(),
        [] => return Err(io(path, "zip archive has no `data.pkl`: not a torch.save checkpoint")),
        _ => return Err(io(path, format!("zip archive has {} `data.pkl` entries; expected one", pkls.len()))),
    };
    let prefix = &pkl_name[..pkl_name.len() - "data.pkl".len()];
    // entry ranges were checked against the file by `zip_entries`
    let data = |e: &Entry| b.get(e.start..e.start + e.len).unwrap_or(&[]);
    // torch >= 2.1 records the byte order of the storages; the data is read as little-endian.
    if let Some(e) = entries.get(&format!("{prefix}byteorder")) {
        let order = data(e);
        if order != b"little" {
            let shown = if order.len() <= 16 { String::from_utf8_lossy(order).into_owned() } else { format!("{} bytes", order.len()) };
            return Err(io(path, format!("storages are `{shown}`-endian; only little-endian checkpoints are supported")));
        }
    }
    let pe = entries.get(&pkl_name).copied().unwrap_or(Entry { start: 0, len: 0 });
    if pe.len > MAX_PICKLE {
        return Err(io(path, format!("`{pkl_name}` is {} bytes, over the {MAX_PICKLE}-byte limit for a state_dict pickle", pe.len)));
    }
    let mut vm = Vm::new(data(&pe));
    let top = vm.run().map_err(|e| io(path, format!("`{pkl_name}`: {e}")))?;
    drop(vm);
    let Val::Dict(items) = top else {
        return Err(io(path, format!("`{pkl_name}` holds a {}, not a state_dict (a dict of tensors)", top.kind())));
    };
    let mut out = Vec::with_capacity(items.items.len());
    let mut seen = std::collections::HashSet::new();
    for (k, v) in items.items.iter() {
        let Val::Str(name) = k else { return Err(io(path, format!("state_dict key is a {}, not a string", k.kind()))) };
        let Val::Tensor(t) = v else {
            return Err(io(path, format!("state_dict entry `{name}` is a {}, not a tensor", v.kind())));
        };
        let (st, off, shape) = &**t;
        let key = format!("{prefix}data/{}", st.key);
        let e = entries.get(&key).ok_or_else(|| io(path, format!("tensor `{name}`: its storage `{key}` is not in the archive")))?;
        let elem = u64::try_from(st.elem).unwrap_or(u64::MAX);
        let need = st.numel.checked_mul(elem);
        if need.is_none_or(|n| u64::try_from(e.len).is_ok_and(|l| l < n)) {
            let need = need.map_or_else(|| "more than 2^64".to_string(), |n| n.to_string());
            return Err(io(path, format!("tensor `{name}`: storage `{key}` is {} bytes, its {} elements need {need}", e.len, st.numel)));
        }
        // view within storage (rebuild_tensor) and storage within its entry: these cannot overflow,
        // but are computed checked all the same
        let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let range = n.and_then(|n| {
            let start = e.start.checked_add(off.checked_mul(st.elem)?)?;
            let end = start.checked_add(n.checked_mul(st.elem)?)?;
            (end <= e.start + e.len).then_some((start, end))
        });
        let Some((start, end)) = range else {
            return Err(io(path, format!("tensor `{name}`: view of {shape:?} at element {off} lies outside its storage `{key}` ({} bytes)", e.len)));
        };
        if !seen.insert(name.to_string()) {
            return Err(io(path, format!("state_dict has `{name}` twice")));
        }
        out.push(TorchTensor { name: name.to_string(), dtype: st.dtype, shape: shape.clone(), start, end });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(code: &[u8]) -> std::result::Result<Val, String> {
        Vm::new(code).run()
    }

    #[test]
    fn refuses_os_system() {
        let e = run(b"\x80\x02cos\nsystem\nX\x02\x00\x00\x00ls\x85R.").unwrap_err();
        assert!(e.contains("os.system"), "{e}");
    }

    #[test]
    fn refuses_builtins_eval_and_double_storage() {
        assert!(run(b"\x80\x02cbuiltins\neval\n.").unwrap_err().contains("builtins.eval"));
        assert!(run(b"\x80\x02ctorch\nDoubleStorage\n.").unwrap_err().contains("DoubleStorage"));
    }

    /// A one-entry archive in the ZIP64 layout torch.save uses past 4 GiB: saturated sizes and
    /// offset in the central directory with the real values in the 0x0001 extra field, and a
    /// ZIP64 end record found through its locator.
    #[test]
    fn reads_zip64_layout() {
        let name = b"archive/data.pkl";
        let pkl = b"\x80\x02ccollections\nOrderedDict\n)R.";
        let mut z = Vec::new();
        z.extend_from_slice(&LOCAL_SIG.to_le_bytes());
        z.extend_from_slice(&[0u8; 22]); // version, flags, method 0, time, date, crc, sizes (unused)
        z.extend_from_slice(&(name.len() as u16).to_le_bytes());
        z.extend_from_slice(&0u16.to_le_bytes());
        z.extend_from_slice(name);
        z.extend_from_slice(pkl);
        let cd = z.len();
        z.extend_from_slice(&CDIR_SIG.to_le_bytes());
        z.extend_from_slice(&[45, 0, 45, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // versions, flags, method, time, date, crc
        z.extend_from_slice(&u32::MAX.to_le_bytes()); // compressed size -> extra
        z.extend_from_slice(&u32::MAX.to_le_bytes()); // size -> extra
        z.extend_from_slice(&(name.len() as u16).to_le_bytes());
        z.extend_from_slice(&28u16.to_le_bytes()); // extra length
        z.extend_from_slice(&[0u8; 10]); // comment len, disk, internal and external attrs
        z.extend_from_slice(&u32::MAX.to_le_bytes()); // local header offset -> extra
        z.extend_from_slice(name);
        z.extend_from_slice(&1u16.to_le_bytes());
        z.extend_from_slice(&24u16.to_le_bytes());
        for v in [pkl.len() as u64, pkl.len() as u64, 0u64] {
            z.extend_from_slice(&v.to_le_bytes());
        }
        let cd_size = (z.len() - cd) as u64;
        let rec = z.len() as u64;
        z.extend_from_slice(&EOCD64_SIG.to_le_bytes());
        z.extend_from_slice(&44u64.to_le_bytes());
        z.extend_from_slice(&[45, 0, 45, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
        for v in [1u64, 1, cd_size, cd as u64] {
            z.extend_from_slice(&v.to_le_bytes());
        }
        z.extend_from_slice(&EOCD64_LOC_SIG.to_le_bytes());
        z.extend_from_slice(&0u32.to_le_bytes());
        z.extend_from_slice(&rec.to_le_bytes());
        z.extend_from_slice(&1u32.to_le_bytes());
        z.extend_from_slice(&EOCD_SIG.to_le_bytes());
        z.extend_from_slice(&[0, 0, 0, 0, 0xff, 0xff, 0xff, 0xff]);
        z.extend_from_slice(&[0xff; 8]);
        z.extend_from_slice(&0u16.to_le_bytes());
        let p = Path::new("zip64-test");
        let e = zip_entries(p, &z).unwrap();
        let d = e["archive/data.pkl"];
        assert_eq!(&z[d.start..d.start + d.len], pkl);
        assert!(read_archive(p, &z).unwrap().is_empty());
    }

    #[test]
    fn long1_and_ints() {
        // as Python's pickle.dumps(32768, 2) and pickle.dumps(-32768, 2) write them
        match run(b"\x8a\x03\x00\x80\x00.").unwrap() {
            Val::Int(v) => assert_eq!(v, 32768),
            v => panic!("{v:?}"),
        }
        match run(b"\x8a\x02\x00\x80.").unwrap() {
            Val::Int(v) => assert_eq!(v, -32768),
            v => panic!("{v:?}"),
        }
        match run(b"\x8a\x01\xff.").unwrap() {
            Val::Int(v) => assert_eq!(v, -1),
            v => panic!("{v:?}"),
        }
    }
}
