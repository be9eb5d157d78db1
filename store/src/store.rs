//! Memory-mapped safetensors weights with zero-copy tensor views.
//!
//! Follows the safetensors format (8-byte little-endian header length, a JSON header of
//! `name -> {dtype, shape, data_offsets}` relative to the end of the header, then the data) and
//! Hugging Face's sharded layout (`model.safetensors.index.json` with a `weight_map`). The header
//! is parsed and validated here rather than by the `safetensors` crate so that every refusal can
//! name the file, the tensor and the offending offsets.
//!
//! The layout rules are those of the reference implementation (huggingface/safetensors,
//! `Metadata::validate` and `SafeTensors::read_metadata`), stated here because this reader
//! enforces every one of them:
//! - the header length is at most [`MAX_HEADER`] bytes and ends inside the file; the header
//!   region begins with `{`, holds one JSON object, and after that object only spaces (0x20),
//!   which is how the format's writers pad the header to a multiple of 8 bytes. Anything else
//!   there — a newline, a data byte — means the length field is stale and is refused (a length
//!   stale by a few bytes would otherwise shift every tensor).
//! - JSON is strict ([`crate::json`]): a name repeated in the header, in `__metadata__` or in an
//!   index's `weight_map` is refused, not resolved to the last value.
//! - `__metadata__`, if present, maps strings to strings.
//! - each tensor's dtype is one the format defines, its rank is at most [`MAX_RANK`], and its
//!   `data_offsets` `[begin, end]` hold exactly `product(shape) × dtype size` bytes (checked
//!   arithmetic: a product that overflows is refused, never wrapped).
//! - sorted by offsets, the tensors tile the data section exactly: the first begins at 0, each
//!   begins where the previous ends (no gap, no overlap), and the last ends at the end of the
//!   file. Empty (0-byte) tensors may sit anywhere in the tiling. **No alignment padding is
//!   allowed in the data section**: the reference reader refuses holes and trailing bytes
//!   (`MetadataIncompleteBuffer`, `InvalidOffset`), its writer aligns the data by padding the
//!   header with spaces instead, and a file this reader accepts is one every other reader
//!   accepts and reads the same way.
//! - at most [`MAX_TENSORS`] tensors per file and per store, names at most [`MAX_NAME_BYTES`]
//!   bytes, at most [`MAX_SHARDS`] shards in an index; a header or an index whose text would
//!   parse into more than [`MAX_HEADER_VALUES`] JSON values (resp. 4 per tensor) is refused
//!   before it is parsed, so parsing costs memory in proportion to what a real header needs.
//!
//! Every file (single file, shard, index) is opened with [`crate::files::open_regular`]: a FIFO,
//! a device or a directory given as a model file is refused without blocking; the index is read
//! bounded by [`crate::files::MAX_JSON_BYTES`].
//!
//! Names are canonicalised to the Hub spelling: transformers-5 checkpoints write
//! `model.visual.*` and `model.language_model.*` where the Hub has `visual.*` and `model.*`.
//! These two prefixes are the only aliases.
//!
//! Quantized models (quant/README.md): a q8_0 matrix is a `U8 [rows, ceil(cols/32)·34]` tensor
//! listed with its logical shape in ftact.json `quant.tensors`. [`Store::apply_quant`] checks
//! each one (dtype, block count, finite scales) and from then on it is served by [`Store::mat`]
//! as a `WMat` of `WType::Q8_0` pointing into the map: no copy, no repacking. The list comes
//! from the caller (the model reads it from ftact.json) as a plain map of names to shapes.
//!
//! [`Store::name_of`] goes the other way, from a view's bytes back to the tensor's name (for
//! labels and messages), by a binary search over the tensors' address ranges sorted at open.
//!
//! Every refusal is a [`StoreError`] naming the file or the tensor; a header or index that is
//! not JSON keeps the parser's error as its `source()`, a failed open or map the OS error.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ftact_kernels::{WMat, WType, WVec};
use memmap2::Mmap;
use serde_json::Value;

use crate::error::{Result, Shared, StoreError};
use crate::files;

/// Element types a safetensors file may hold. Weights must be F32/F16/BF16 (or Q8_0: U8 bytes
/// listed in the quant section); the integer types appear in trace inputs; `Other` is any other
/// dtype the format defines (BOOL, I8, U16, F8_E4M3, ...), which the model never uses but a
/// converter copies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StDType {
    W(WType),
    U8,
    I32,
    I64,
    F64,
    Other,
}

impl StDType {
    fn parse(s: &str) -> StDType {
        match s {
            "U8" => StDType::U8,
            "I32" => StDType::I32,
            "I64" => StDType::I64,
            "F64" => StDType::F64,
            _ => WType::from_safetensors(s).map(StDType::W).unwrap_or(StDType::Other),
        }
    }
}

/// Every dtype the safetensors format defines, with its size in bits (the sub-byte float
/// formats pack elements; a tensor of them must still fill whole bytes).
const DTYPES: &[(&str, u64)] = &[
    ("BOOL", 8),
    ("U8", 8),
    ("I8", 8),
    ("F8_E5M2", 8),
    ("F8_E4M3", 8),
    ("F8_E8M0", 8),
    ("I16", 16),
    ("U16", 16),
    ("F16", 16),
    ("BF16", 16),
    ("I32", 32),
    ("U32", 32),
    ("F32", 32),
    ("F64", 64),
    ("I64", 64),
    ("U64", 64),
    ("F4", 4),
    ("F6_E2M3", 6),
    ("F6_E3M2", 6),
];

/// The `'static` spelling and the size in bits of a dtype the format defines, or None.
pub fn known_dtype(s: &str) -> Option<(&'static str, u64)> {
    DTYPES.iter().find(|(n, _)| *n == s).copied()
}

/// Where one tensor lives.
#[derive(Clone, Debug)]
pub struct TensorInfo {
    pub dtype: StDType,
    /// the header's dtype string, or `Q8_0` once [`Store::apply_quant`] has accepted the tensor
    pub dtype_name: String,
    /// the logical shape (for q8_0 tensors: the one in `quant.tensors`)
    pub shape: Vec<usize>,
    /// the shape in the file header (q8_0: `[rows, blocks·34]` of U8)
    pub stored_shape: Vec<usize>,
    /// the name as the file spells it
    pub file_name: String,
    file: usize,
    /// absolute byte range in the file
    start: usize,
    end: usize,
}

/// One mapped file and its parsed header.
struct MappedFile {
    path: PathBuf,
    map: Mmap,
}

/// All weight files of a model directory, mapped, and the index of their tensors.
pub struct Store {
    files: Vec<MappedFile>,
    /// by canonical name (the key shared with `spans`)
    tensors: HashMap<Arc<str>, TensorInfo>,
    /// every tensor's data as an address range in the maps, sorted by (start, end) when the
    /// store is opened: what [`Store::name_of`] searches
    spans: Vec<Span>,
}

/// The mapped bytes of one tensor, as addresses.
struct Span {
    start: usize,
    end: usize,
    name: Arc<str>,
}

/// The largest header accepted, the reference implementation's `MAX_HEADER_SIZE`: real headers
/// are well under 1 MiB; the bound keeps a corrupt length from making us parse gigabytes of
/// weights as JSON.
pub const MAX_HEADER: u64 = 100_000_000;
/// Tensors per file and per store: the 3B model has ~1,000; 65,536 is generous for any
/// checkpoint ftact runs (and bounds the tensor table before it is built).
pub const MAX_TENSORS: usize = 1 << 16;
/// JSON values a header may hold, counted on the bytes before the header is parsed: a parsed
/// value costs ~32 bytes whatever its text, so a 100 MB header of `[0,0,0,...]` would otherwise
/// cost gigabytes before any other bound is seen. A tensor entry is ~12 values (rank 4), so this
/// allows 32 per tensor at the tensor bound.
pub const MAX_HEADER_VALUES: usize = 32 * MAX_TENSORS;
/// Bytes of a tensor name (real ones are under 100).
pub const MAX_NAME_BYTES: usize = 4096;
/// Dimensions of a tensor (PyTorch itself stops at 64).
pub const MAX_RANK: usize = 64;
/// Shards an index may name (the largest public checkpoints have a few hundred).
pub const MAX_SHARDS: usize = 4096;

/// One tensor of a parsed header.
#[derive(Clone, Debug, PartialEq)]
pub struct HeaderTensor {
    pub name: String,
    pub dtype: StDType,
    pub dtype_name: String,
    pub shape: Vec<usize>,
    /// absolute byte range in the file
    pub start: usize,
    pub end: usize,
}

/// A validated safetensors header: the tensors in offset order, the `__metadata__` pairs and
/// where the data section begins.
#[derive(Clone, Debug, PartialEq)]
pub struct Header {
    pub data_start: usize,
    pub tensors: Vec<HeaderTensor>,
    pub metadata: Vec<(String, String)>,
}

fn json_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

/// An upper bound on the number of values parsing `json` would create: every value but the
/// first follows a `,` `:` `[` or `{` outside a string, and every string starts with `"`. One
/// pass over the bytes, no allocation.
fn json_values(json: &[u8]) -> usize {
    let (mut n, mut in_str, mut esc) = (1usize, false, false);
    for &b in json {
        if in_str {
            if esc {
                esc = false;
            } else if b == b'\\' {
                esc = true;
            } else if b == b'"' {
                in_str = false;
            }
        } else if matches!(b, b',' | b':' | b'[' | b'{') {
            n += 1;
        } else if b == b'"' {
            in_str = true;
            n += 1;
        }
    }
    n
}

/// Parses and validates the header of the safetensors file whose whole contents are `file`
/// (`path` is for messages only) against every rule of the module header. This is the only
/// header reader: [`open_file`] and [`open_dir`] call it on the mapped file; it is public so the
/// fuzz targets can call it on bytes.
pub fn parse_header(path: &Path, file: &[u8]) -> Result<Header> {
    let st = |what: String| StoreError::st(path, what);
    let len = file.len();
    let Some(len8) = file.first_chunk::<8>() else {
        return Err(st(format!("file is {len} bytes, shorter than the 8-byte header length")));
    };
    let hlen = u64::from_le_bytes(*len8);
    let after = len - 8; // len >= 8 here
    let hlen_us = match usize::try_from(hlen) {
        Ok(h) if h <= after => h,
        _ => return Err(st(format!("header length {hlen} is larger than the {after} bytes after it"))),
    };
    if hlen > MAX_HEADER {
        return Err(st(format!("header length {hlen} exceeds the {MAX_HEADER}-byte limit")));
    }
    let data_start = 8 + hlen_us; // <= len
    let h = &file[8..data_start];
    let hint = format!("(header length {hlen}: the JSON object and its space padding must fill exactly that many bytes after the length field)");
    match h.first() {
        Some(b'{') => {}
        Some(&b) => return Err(st(format!("header does not begin with `{{` (byte 0x{b:02x} at file offset 8) {hint}"))),
        None => return Err(st(format!("header length is 0; a header is at least `{{}}` {hint}"))),
    }
    // The writers' padding: spaces after the object, up to the declared length.
    let json_end = h.iter().rposition(|&b| b != b' ').map_or(0, |p| p + 1);
    let values = json_values(&h[..json_end]);
    if values > MAX_HEADER_VALUES {
        return Err(st(format!("header holds about {values} JSON values; the limit is {MAX_HEADER_VALUES} (refused before parsing it)")));
    }
    let header = crate::json::parse_slice_raw(&h[..json_end]).map_err(|e| not_json(path, format!("header is not valid JSON: {e} {hint}"), e))?;
    if h[json_end - 1] != b'}' {
        // the JSON parser accepts trailing JSON whitespace; the format's padding is spaces only
        return Err(st(format!(
            "byte 0x{:02x} at file offset {} follows the JSON header; only spaces (0x20) may pad the header {hint}",
            h[json_end - 1],
            8 + json_end - 1
        )));
    }
    let obj = header.as_object().ok_or_else(|| st("header is not a JSON object".into()))?;
    let data_len = len - data_start;
    let n_tensors = obj.len() - usize::from(obj.contains_key("__metadata__"));
    if n_tensors > MAX_TENSORS {
        return Err(st(format!("header lists {n_tensors} tensors; the limit is {MAX_TENSORS}")));
    }
    let mut tensors: Vec<HeaderTensor> = Vec::with_capacity(n_tensors);
    let mut metadata = Vec::new();
    for (name, entry) in obj {
        if name == "__metadata__" {
            let m = entry.as_object().ok_or_else(|| st(format!("`__metadata__` is {}; the format defines it as an object of strings", json_kind(entry))))?;
            for (k, v) in m {
                let v = v.as_str().ok_or_else(|| st(format!("`__metadata__` entry `{k}` is {}; the format allows only string values", json_kind(v))))?;
                metadata.push((k.clone(), v.to_string()));
            }
            continue;
        }
        if name.len() > MAX_NAME_BYTES {
            return Err(st(format!(
                "a tensor name of {} bytes (starting `{}`) is longer than the {MAX_NAME_BYTES}-byte limit",
                name.len(),
                name.chars().take(64).collect::<String>()
            )));
        }
        tensors.push(tensor_entry(path, name, entry, data_start, data_len)?);
    }
    // The tiling: in offset order, no gap, no overlap, no trailing bytes.
    tensors.sort_unstable_by(|a, b| (a.start, a.end, &a.name).cmp(&(b.start, b.end, &b.name)));
    let mut at = data_start;
    let mut prev: Option<&HeaderTensor> = None;
    for t in &tensors {
        let (b, e) = (t.start - data_start, t.end - data_start);
        if t.start > at {
            let before = match prev {
                Some(p) => format!("between `{}` (ends at data offset {}) and `{}` [{b}, {e}]", p.name, p.end - data_start, t.name),
                None => format!("before the first tensor `{}` [{b}, {e}] (the first tensor must begin at data offset 0)", t.name),
            };
            return Err(st(format!(
                "gap: data bytes [{}, {b}) {before} belong to no tensor; the tensors must tile the data section exactly (no gaps, no padding)",
                at - data_start
            )));
        }
        if t.start < at {
            // `prev` is set: `at` only moves past data_start after a tensor
            let (pn, pb, pe) = prev.map_or((String::new(), 0, 0), |p| (p.name.clone(), p.start - data_start, p.end - data_start));
            return Err(st(format!("tensors `{pn}` [{pb}, {pe}] and `{}` [{b}, {e}] overlap; each tensor must begin where the previous one ends", t.name)));
        }
        at = t.end;
        prev = Some(t);
    }
    if at != len {
        let k = len - at;
        let last = match prev {
            Some(p) => format!("the last tensor `{}` ends at data offset {}", p.name, p.end - data_start),
            None => "the header lists no tensor".to_string(),
        };
        let spaces = file[data_start..].iter().take(k).filter(|&&b| b == b' ').count();
        let stale =
            if spaces == k { format!(" — the data section begins with {k} spaces: is the header length {hlen} {k} bytes too small?") } else { String::new() };
        return Err(st(format!(
            "{k} trailing bytes: {last} but the data section is {data_len} bytes (file offsets {data_start}..{len}); the tensors must end exactly at the end of the file{stale}"
        )));
    }
    Ok(Header { data_start, tensors, metadata })
}

/// One `name -> {dtype, shape, data_offsets}` entry, checked on its own (the tiling is checked
/// by the caller).
fn tensor_entry(path: &Path, name: &str, entry: &Value, data_start: usize, data_len: usize) -> Result<HeaderTensor> {
    let bad = |what: String| StoreError::st(path, format!("tensor `{name}`: {what}"));
    let dtype_name = entry.get("dtype").and_then(Value::as_str).ok_or_else(|| bad("no `dtype` string".into()))?;
    let Some((dtype_static, bits)) = known_dtype(dtype_name) else {
        let known: Vec<&str> = DTYPES.iter().map(|(n, _)| *n).collect();
        return Err(bad(format!("dtype `{dtype_name}` is not a safetensors dtype (known: {})", known.join(", "))));
    };
    let shape_v = entry.get("shape").and_then(Value::as_array).ok_or_else(|| bad("no `shape` list".into()))?;
    if shape_v.len() > MAX_RANK {
        return Err(bad(format!("shape has {} dimensions; the limit is {MAX_RANK}", shape_v.len())));
    }
    let shape: Vec<usize> = shape_v
        .iter()
        .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
        .collect::<Option<Vec<usize>>>()
        .ok_or_else(|| bad("shape is not a list of non-negative integers".into()))?;
    let offs = entry.get("data_offsets").and_then(Value::as_array).filter(|a| a.len() == 2).ok_or_else(|| bad("no `data_offsets` pair".into()))?;
    let (b, e) = match (offs[0].as_u64(), offs[1].as_u64()) {
        (Some(b), Some(e)) => (b, e),
        _ => return Err(bad("data_offsets are not non-negative integers".into())),
    };
    if b > e {
        return Err(bad(format!("data_offsets [{b}, {e}] end before they begin")));
    }
    let (bu, eu) = match (usize::try_from(b), usize::try_from(e)) {
        (Ok(bu), Ok(eu)) if eu <= data_len => (bu, eu),
        _ => {
            return Err(bad(format!(
                "data_offsets [{b}, {e}] point outside the file (its data section is {data_len} bytes, file offsets {data_start}..{})",
                data_start.saturating_add(data_len)
            )))
        }
    };
    // elements × bits, checked; sub-byte dtypes must fill whole bytes
    let want_bits = shape.iter().try_fold(1u64, |acc, &d| u64::try_from(d).ok().and_then(|d| acc.checked_mul(d))).and_then(|n| n.checked_mul(bits));
    let have = eu - bu;
    match want_bits {
        Some(wb) if wb % 8 == 0 && u64::try_from(have).is_ok_and(|h| h == wb / 8) => {}
        Some(wb) if wb % 8 != 0 => return Err(bad(format!("shape {shape:?} x {dtype_name} is {wb} bits, not a whole number of bytes"))),
        Some(wb) => return Err(bad(format!("data_offsets [{b}, {e}] hold {have} bytes but shape {shape:?} x {dtype_name} needs {}", wb / 8))),
        None => {
            return Err(bad(format!(
                "data_offsets [{b}, {e}] hold {have} bytes but shape {shape:?} x {dtype_name} needs more than fits in memory (the size overflows 64 bits)"
            )))
        }
    }
    Ok(HeaderTensor {
        name: name.to_string(),
        dtype: StDType::parse(dtype_static),
        dtype_name: dtype_static.to_string(),
        shape,
        start: data_start + bu,
        end: data_start + eu,
    })
}

/// Parses a `model.safetensors.index.json` (`path` is for messages): its `weight_map` as
/// (tensor name, shard file name) pairs, sorted by name. Refuses duplicate keys at any depth,
/// shard names that are not plain file names in the directory, two names of one tensor (the
/// documented aliases), more than [`MAX_TENSORS`] tensors or [`MAX_SHARDS`] shards. Public for
/// the fuzz targets.
pub fn parse_index(path: &Path, bytes: &[u8]) -> Result<Vec<(String, String)>> {
    let st = |what: String| StoreError::st(path, what);
    // 4 counted per entry (key, `:`, file name, `,`) and some metadata
    let limit = 4 * MAX_TENSORS + 4096;
    let values = json_values(bytes);
    if values > limit {
        return Err(st(format!("holds about {values} JSON values; the limit for an index is {limit} (refused before parsing it)")));
    }
    let v: Value = crate::json::parse_slice_raw(bytes).map_err(|e| not_json(path, format!("not JSON: {e}"), e))?;
    let top = v.as_object().ok_or_else(|| st(format!("is {}, not a JSON object", json_kind(&v))))?;
    let map = top.get("weight_map").and_then(Value::as_object).ok_or_else(|| st("no `weight_map` object".into()))?;
    if map.len() > MAX_TENSORS {
        return Err(st(format!("weight_map lists {} tensors; the limit is {MAX_TENSORS}", map.len())));
    }
    let mut out = Vec::with_capacity(map.len());
    let mut shards: std::collections::HashSet<&str> = std::collections::HashSet::new();
    let mut canon: HashMap<String, &str> = HashMap::with_capacity(map.len());
    for (name, f) in map {
        let f = f.as_str().ok_or_else(|| st(format!("weight_map[`{name}`] is {}, not a file name", json_kind(f))))?;
        if f.is_empty() || f == "." || f == ".." || f.contains('/') || f.contains('\\') || f.contains('\0') {
            return Err(st(format!("weight_map[`{name}`] = `{f}` is not a file in the directory")));
        }
        if name.len() > MAX_NAME_BYTES {
            return Err(st(format!("weight_map names a tensor of {} bytes; the limit is {MAX_NAME_BYTES}", name.len())));
        }
        if let Some(other) = canon.insert(canonical(name), name) {
            return Err(st(format!("weight_map names one tensor twice: `{other}` and `{name}` (both `{}`)", canonical(name))));
        }
        if shards.insert(f) && shards.len() > MAX_SHARDS {
            return Err(st(format!("weight_map names more than {MAX_SHARDS} shard files")));
        }
        out.push((name.clone(), f.to_string()));
    }
    out.sort_unstable();
    Ok(out)
}

/// Maps every `*.safetensors` of a model directory: the shards named by
/// `model.safetensors.index.json` if it exists, else the single `*.safetensors` file.
pub fn open_dir(dir: &Path) -> Result<Store> {
    let index = dir.join("model.safetensors.index.json");
    let mut store = Store::empty();
    // anything by that name (a dangling link, a FIFO) is the index, and its reader says what is wrong
    if std::fs::symlink_metadata(&index).is_ok() {
        let bytes = files::read_regular(&index, files::MAX_JSON_BYTES)?;
        let map = parse_index(&index, &bytes)?;
        let mut shard_names: Vec<&str> = map.iter().map(|(_, f)| f.as_str()).collect();
        shard_names.sort_unstable();
        shard_names.dedup();
        for f in &shard_names {
            store.add_file(&dir.join(f))?;
        }
        // Every tensor the index names must be in the shard it names.
        for (name, f) in &map {
            match store.tensors.get(canonical(name).as_str()) {
                Some(t) if store.files[t.file].path.file_name().and_then(|s| s.to_str()) == Some(f.as_str()) => {}
                Some(t) => {
                    return Err(StoreError::st(&index, format!("tensor `{name}` is listed in `{f}` but found in {}", store.files[t.file].path.display())))
                }
                None => return Err(StoreError::st(&index, format!("tensor `{name}` is listed in `{f}` but that file does not contain it"))),
            }
        }
    } else {
        let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| StoreError::io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().and_then(|s| s.to_str()) == Some("safetensors"))
            .collect();
        found.sort();
        match found.len() {
            0 => return Err(StoreError::file(dir, "no *.safetensors file and no model.safetensors.index.json")),
            1 => store.add_file(&found[0])?,
            _ => return Err(StoreError::file(dir, format!("{} safetensors files but no model.safetensors.index.json to say which to use", found.len()))),
        }
    }
    store.index_spans();
    Ok(store)
}

/// Maps one safetensors file (trace inputs, a single weight file).
pub fn open_file(path: &Path) -> Result<Store> {
    let mut store = Store::empty();
    store.add_file(path)?;
    store.index_spans();
    Ok(store)
}

/// A [`StoreError::SafeTensors`] caused by the JSON parser's error `e`.
fn not_json(path: &Path, what: String, e: serde_json::Error) -> StoreError {
    StoreError::SafeTensors { path: path.to_path_buf(), what, source: Some(Shared(Arc::new(e))) }
}

/// An empty vector with room for `n` values, or an error naming the tensor (never an abort:
/// `n` comes from a file).
fn alloc_vec<T>(name: &str, n: usize) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n).map_err(|_| StoreError::Alloc { name: name.to_string(), values: n })?;
    Ok(v)
}

/// Hub spelling of a tensor name (the documented aliases of DESIGN §2).
pub fn canonical(name: &str) -> String {
    if let Some(rest) = name.strip_prefix("model.visual.") {
        format!("visual.{rest}")
    } else if let Some(rest) = name.strip_prefix("model.language_model.") {
        format!("model.{rest}")
    } else {
        name.to_string()
    }
}

impl TensorInfo {
    /// Bytes the tensor occupies in its file.
    pub fn nbytes(&self) -> usize {
        self.end - self.start
    }
    /// Elements of the logical shape (parameters; checked when the file was opened).
    pub fn elements(&self) -> usize {
        self.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).unwrap_or(usize::MAX)
    }
}

impl Store {
    fn empty() -> Store {
        Store { files: Vec::new(), tensors: HashMap::new(), spans: Vec::new() }
    }

    /// Builds [`Store::spans`] once every file is mapped (the maps do not move: an `Mmap` owns
    /// its mapping wherever the struct goes).
    fn index_spans(&mut self) {
        let mut spans = Vec::with_capacity(self.tensors.len());
        for (name, t) in &self.tensors {
            let base = self.files[t.file].map.as_ptr() as usize;
            spans.push(Span { start: base + t.start, end: base + t.end, name: Arc::clone(name) });
        }
        spans.sort_unstable_by_key(|s| (s.start, s.end));
        self.spans = spans;
    }

    /// The canonical name of the tensor whose mapped data holds all of `bytes` (a weight view's
    /// bytes, [`Store::bytes`], or part of them), with ` [bytes A..B]` appended when `bytes` is
    /// a proper sub-range (A, B: offsets into the tensor's data). None for bytes that are not
    /// inside one tensor's data (another buffer, a header, a range across two tensors) and for
    /// an empty slice (it would be inside every tensor that begins or ends there). For labels
    /// and messages: a binary search, no allocation but the returned name.
    pub fn name_of(&self, bytes: &[u8]) -> Option<String> {
        if bytes.is_empty() {
            return None;
        }
        let a = bytes.as_ptr() as usize;
        let b = a.checked_add(bytes.len())?;
        // the last span beginning at or before `a`: among spans that begin at one address the
        // empty ones sort first, so this is the one with data there
        let s = &self.spans[self.spans.partition_point(|s| s.start <= a).checked_sub(1)?];
        if b > s.end {
            return None;
        }
        Some(if (a, b) == (s.start, s.end) { s.name.to_string() } else { format!("{} [bytes {}..{}]", s.name, a - s.start, b - s.start) })
    }

    fn add_file(&mut self, path: &Path) -> Result<()> {
        let file = files::open_regular(path)?;
        let len = file.metadata().map_err(|e| StoreError::io(path, e))?.len();
        if len < 8 {
            return Err(StoreError::st(path, format!("file is {len} bytes, shorter than the 8-byte header length")));
        }
        // SAFETY: the file is mapped read-only; like every mmap-based loader we rely on the model
        // files not being truncated while the engine runs (documented in the README).
        let map = unsafe { Mmap::map(&file) }.map_err(|e| StoreError::io(path, e))?;
        let header = parse_header(path, &map)?;
        let total = self.tensors.len().saturating_add(header.tensors.len());
        if total > MAX_TENSORS {
            return Err(StoreError::st(path, format!("brings the model to {total} tensors; the limit is {MAX_TENSORS}")));
        }
        let file_idx = self.files.len();
        for t in header.tensors {
            let canon = canonical(&t.name);
            if let Some(prev) = self.tensors.get(canon.as_str()) {
                let other = self.files.get(prev.file).map_or_else(|| "this file".to_string(), |f| f.path.display().to_string());
                return Err(StoreError::st(
                    path,
                    format!("tensor `{}`: the same tensor as `{}` (canonical name `{canon}`) in {other}", t.name, prev.file_name),
                ));
            }
            self.tensors.insert(
                Arc::from(canon),
                TensorInfo {
                    dtype: t.dtype,
                    dtype_name: t.dtype_name,
                    stored_shape: t.shape.clone(),
                    shape: t.shape,
                    file_name: t.name,
                    file: file_idx,
                    start: t.start,
                    end: t.end,
                },
            );
        }
        self.files.push(MappedFile { path: path.to_path_buf(), map });
        Ok(())
    }

    pub fn info(&self, name: &str) -> Option<&TensorInfo> {
        self.tensors.get(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|k| &**k)
    }

    /// The raw bytes of a tensor, borrowed from the map.
    pub fn bytes(&self, t: &TensorInfo) -> &[u8] {
        &self.files[t.file].map[t.start..t.end]
    }

    /// Lock every mapped page in RAM (for robots that must not page-fault in a control step).
    pub fn mlock(&self) -> Result<()> {
        for f in &self.files {
            f.map.lock().map_err(|e| StoreError::io_with(&f.path, e, |e| format!("mlock failed: {e}")))?;
        }
        Ok(())
    }

    /// Total mapped bytes.
    pub fn mapped_bytes(&self) -> usize {
        self.files.iter().map(|f| f.map.len()).sum()
    }

    fn get(&self, name: &str) -> Result<&TensorInfo> {
        self.tensors.get(name).ok_or_else(|| StoreError::MissingTensor { name: name.to_string() })
    }

    fn weight(&self, name: &str, shape: &[usize]) -> Result<(&TensorInfo, WType)> {
        let t = self.get(name)?;
        // dtype first: an unlisted U8 block tensor has its stored (block) shape, and "not a
        // weight dtype" is the error that says what is wrong
        let w = match t.dtype {
            StDType::W(w) => w,
            StDType::U8 => {
                return Err(StoreError::DType {
                    name: name.to_string(),
                    expected: "F32, F16, BF16, or Q8_0 (U8 blocks listed in ftact.json `quant.tensors`)".into(),
                    found: "U8 not listed in `quant.tensors`".into(),
                })
            }
            _ => return Err(StoreError::DType { name: name.to_string(), expected: "F32, F16 or BF16".into(), found: t.dtype_name.clone() }),
        };
        if t.shape != shape {
            return Err(StoreError::Shape { name: name.to_string(), expected: shape.to_vec(), found: t.shape.clone() });
        }
        Ok((t, w))
    }

    /// Tensor names in file order (file, then offset): the order the converter streams them.
    pub fn names_in_file_order(&self) -> Vec<&str> {
        let mut v: Vec<(&str, usize, usize)> = self.tensors.iter().map(|(n, t)| (&**n, t.file, t.start)).collect();
        v.sort_unstable_by_key(|&(_, f, s)| (f, s));
        v.into_iter().map(|(n, _, _)| n).collect()
    }

    /// Accepts the q8_0 tensors listed in ftact.json `quant.tensors`: each must exist as
    /// `U8 [rows, ceil(cols/32)·34]` (one f16 scale per 32 weights, whole blocks per row) and
    /// every scale must be finite. Afterwards `mat`/`mat_nd` serve them as `WType::Q8_0`.
    ///
    /// The scale scan reads one u16 per 34 bytes, i.e. it touches every page of the q8_0
    /// data once. That is deliberate (quant/README.md): it turns a NaN scale into an error at
    /// open instead of a NaN action, and it pre-faults the file-backed pages so the first
    /// control step does not pay the page faults. It runs on all cores.
    ///
    /// `tensors` is ftact.json's `quant.tensors`: name (either spelling) → logical shape.
    pub fn apply_quant(&mut self, tensors: &BTreeMap<String, Vec<usize>>) -> Result<()> {
        use ftact_quant::{q8_0, BLOCK_Q8_0_BYTES, QK8_0};
        let mut checks: Vec<(String, usize, usize, usize)> = Vec::with_capacity(tensors.len()); // name, file, start, cols
        for (name, shape) in tensors {
            let canon = canonical(name);
            let path = |t: &TensorInfo| self.files[t.file].path.clone();
            let t =
                self.tensors.get(canon.as_str()).ok_or_else(|| StoreError::MissingTensor { name: format!("{name} (listed in ftact.json `quant.tensors`)") })?;
            if t.dtype != StDType::U8 {
                return Err(StoreError::DType {
                    name: name.clone(),
                    expected: "U8 (q8_0 blocks, as listed in ftact.json `quant.tensors`)".into(),
                    found: t.dtype_name.clone(),
                });
            }
            // the logical shape comes from ftact.json: every product is checked (a wrapped one
            // could match a small stored shape)
            let bad_shape = |what: String| StoreError::st(&path(t), format!("q8_0 tensor `{name}` {shape:?} (ftact.json `quant.tensors`): {what}"));
            let Some((&rows, rest)) = shape.split_first() else { return Err(bad_shape("has no dimensions".into())) };
            let cols = rest.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or_else(|| bad_shape("its column count overflows".into()))?;
            let blocks = cols.div_ceil(QK8_0);
            let row_bytes = blocks.checked_mul(BLOCK_Q8_0_BYTES).ok_or_else(|| bad_shape("its row size overflows".into()))?;
            rows.checked_mul(row_bytes).ok_or_else(|| bad_shape("its byte size overflows".into()))?;
            let want = [rows, row_bytes];
            if t.stored_shape != want {
                let per_row = t.stored_shape.get(1).map_or(0, |w| *w) as f64 / BLOCK_Q8_0_BYTES as f64;
                return Err(StoreError::st(
                    &path(t),
                    format!(
                        "q8_0 tensor `{name}` {shape:?}: wrong scale count: stored as U8 {:?} ({per_row} blocks of 34 bytes per row, {} rows), \
                         but {rows} rows of {cols} weights need U8 {want:?} ({blocks} blocks per row: one f16 scale per 32 weights)",
                        t.stored_shape,
                        t.stored_shape.first().map_or(0, |r| *r),
                    ),
                ));
            }
            checks.push((canon, t.file, t.start, cols));
        }
        // Scan the scales on all cores, tensors dealt round-robin (big and small ones alternate).
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(checks.len()).max(1);
        let files = &self.files;
        let infos = &self.tensors;
        let bad: Option<(String, q8_0::BadScale)> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads)
                .map(|t| {
                    let checks = &checks;
                    s.spawn(move || {
                        for (name, file, start, cols) in checks.iter().skip(t).step_by(threads) {
                            let info = &infos[name.as_str()];
                            let bytes = &files[*file].map[*start..info.end];
                            if let Err(e) = q8_0::check_scales(bytes, *cols) {
                                return Some((name.clone(), e));
                            }
                        }
                        None
                    })
                })
                .collect();
            hs.into_iter().filter_map(|h| h.join().unwrap_or(None)).next()
        });
        if let Some((name, e)) = bad {
            let t = &self.tensors[name.as_str()];
            return Err(StoreError::st(
                &self.files[t.file].path,
                format!("q8_0 tensor `{name}`: row {} block {} has a non-finite scale ({}); the file is corrupt", e.row, e.block, e.value),
            ));
        }
        for (name, shape) in tensors {
            if let Some(t) = self.tensors.get_mut(canonical(name).as_str()) {
                t.dtype = StDType::W(WType::Q8_0);
                t.dtype_name = "Q8_0".into();
                t.shape = shape.clone();
            }
        }
        Ok(())
    }

    /// A weight matrix `[rows, cols]` (PyTorch Linear layout: [out, in]).
    pub fn mat(&self, name: &str, rows: usize, cols: usize) -> Result<WMat<'_>> {
        let (t, w) = self.weight(name, &[rows, cols])?;
        Ok(WMat { bytes: self.bytes(t), wtype: w, rows, cols })
    }

    /// A weight tensor of any rank viewed as a matrix `[shape[0], prod(rest)]`.
    pub fn mat_nd(&self, name: &str, shape: &[usize]) -> Result<WMat<'_>> {
        let (t, w) = self.weight(name, shape)?;
        let rows = shape.first().copied().unwrap_or(1);
        let cols = shape.iter().skip(1).product();
        Ok(WMat { bytes: self.bytes(t), wtype: w, rows, cols })
    }

    /// A weight vector `[len]`.
    pub fn vec(&self, name: &str, len: usize) -> Result<WVec<'_>> {
        let (t, w) = self.weight(name, &[len])?;
        Ok(WVec { bytes: self.bytes(t), wtype: w, len })
    }

    /// An input tensor read into f32 (trace inputs are small; weights never go through this).
    pub fn read_f32(&self, name: &str) -> Result<Option<(Vec<usize>, Vec<f32>)>> {
        let Some(t) = self.tensors.get(name) else { return Ok(None) };
        let b = self.bytes(t);
        let v = match t.dtype {
            StDType::W(WType::F32) => {
                let mut v = alloc_vec::<f32>(name, b.len() / 4)?; // f32 [elements]
                v.resize(b.len() / 4, 0.0);
                WType::F32.decode_into(b, 0, &mut v);
                v
            }
            _ => return Err(StoreError::DType { name: name.into(), expected: "F32".into(), found: t.dtype_name.clone() }),
        };
        Ok(Some((t.shape.clone(), v)))
    }

    /// An integer input tensor (I64 or I32) read into i64.
    pub fn read_i64(&self, name: &str) -> Result<Option<(Vec<usize>, Vec<i64>)>> {
        let Some(t) = self.tensors.get(name) else { return Ok(None) };
        let b = self.bytes(t);
        let v = match t.dtype {
            StDType::I64 => {
                let mut v = alloc_vec::<i64>(name, b.len() / 8)?; // i64 [elements]
                v.extend(b.chunks_exact(8).map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])));
                v
            }
            StDType::I32 => {
                let mut v = alloc_vec::<i64>(name, b.len() / 4)?; // i64 [elements]
                v.extend(b.chunks_exact(4).map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]]))));
                v
            }
            _ => return Err(StoreError::DType { name: name.into(), expected: "I64 or I32".into(), found: t.dtype_name.clone() }),
        };
        Ok(Some((t.shape.clone(), v)))
    }

    /// A U8 input tensor.
    pub fn read_u8(&self, name: &str) -> Result<Option<(Vec<usize>, &[u8])>> {
        let Some(t) = self.tensors.get(name) else { return Ok(None) };
        match t.dtype {
            StDType::U8 => Ok(Some((t.shape.clone(), self.bytes(t)))),
            _ => Err(StoreError::DType { name: name.into(), expected: "U8".into(), found: t.dtype_name.clone() }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A safetensors file of `(name, dtype, shape, bytes)` tensors, back to back, in that order.
    fn file_bytes(tensors: &[(&str, &str, &[usize], usize)]) -> Vec<u8> {
        let mut header = serde_json::Map::new();
        let mut off = 0;
        for &(name, dtype, shape, len) in tensors {
            header.insert(name.into(), serde_json::json!({"dtype": dtype, "shape": shape, "data_offsets": [off, off + len]}));
            off += len;
        }
        let mut h = serde_json::to_vec(&Value::Object(header)).unwrap();
        while !h.len().is_multiple_of(8) {
            h.push(b' ');
        }
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(&h);
        out.extend((0..off).map(|i| i as u8));
        out
    }

    fn write(tag: &str, bytes: &[u8]) -> PathBuf {
        let p = std::env::temp_dir().join(format!("ftact-store-{tag}-{}.safetensors", std::process::id()));
        std::fs::write(&p, bytes).unwrap();
        p
    }

    #[test]
    fn name_of_finds_the_tensor_of_a_view_and_of_a_sub_range() {
        let p = write(
            "name-of",
            &file_bytes(&[
                ("model.language_model.embed_tokens.weight", "F32", &[2, 4], 32),
                ("empty", "F32", &[0], 0),
                ("b", "F32", &[4], 16),
                ("c", "U8", &[3], 3),
            ]),
        );
        let st = open_file(&p).unwrap();
        let other = open_file(&p).unwrap();
        std::fs::remove_file(&p).unwrap();
        let emb = st.mat("model.embed_tokens.weight", 2, 4).unwrap().bytes;
        // canonical (Hub) spelling, whole view
        assert_eq!(st.name_of(emb).as_deref(), Some("model.embed_tokens.weight"));
        assert_eq!(st.name_of(&emb[4..12]).as_deref(), Some("model.embed_tokens.weight [bytes 4..12]"));
        assert_eq!(st.name_of(&emb[31..]).as_deref(), Some("model.embed_tokens.weight [bytes 31..32]"));
        let b = st.vec("b", 4).unwrap().bytes;
        assert_eq!(st.name_of(b).as_deref(), Some("b"), "b begins where the empty tensor is");
        assert_eq!(st.name_of(&b[..4]).as_deref(), Some("b [bytes 0..4]"));
        let c = st.read_u8("c").unwrap().unwrap().1;
        assert_eq!(st.name_of(c).as_deref(), Some("c"), "the last tensor, up to the end of the map");
        // a range across two tensors, an empty slice, the header, another store's map, the heap
        let all = &st.files[0].map[..];
        let data_start = all.len() - 51;
        assert_eq!(st.name_of(&all[data_start + 30..data_start + 34]), None);
        assert_eq!(st.name_of(&emb[..0]), None);
        assert_eq!(st.name_of(&all[..8]), None);
        assert_eq!(st.name_of(&all[data_start..]), None);
        assert_eq!(st.name_of(other.vec("b", 4).unwrap().bytes), None);
        assert_eq!(st.name_of(&[1u8, 2, 3]), None);
        assert_eq!(other.name_of(other.vec("b", 4).unwrap().bytes).as_deref(), Some("b"));
    }

    #[test]
    fn name_of_across_shards() {
        let d = std::env::temp_dir().join(format!("ftact-store-shards-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("a.safetensors"), file_bytes(&[("x", "U8", &[8], 8), ("y", "U8", &[8], 8)])).unwrap();
        std::fs::write(d.join("b.safetensors"), file_bytes(&[("z", "U8", &[8], 8)])).unwrap();
        let index = r#"{"metadata": {}, "weight_map": {"x": "a.safetensors", "y": "a.safetensors", "z": "b.safetensors"}}"#;
        std::fs::write(d.join("model.safetensors.index.json"), index).unwrap();
        let st = open_dir(&d).unwrap();
        std::fs::remove_dir_all(&d).unwrap();
        for n in ["x", "y", "z"] {
            let bytes = st.read_u8(n).unwrap().unwrap().1;
            assert_eq!(st.name_of(bytes).as_deref(), Some(n));
            assert_eq!(st.name_of(&bytes[1..2]), Some(format!("{n} [bytes 1..2]")));
        }
    }

    #[test]
    fn errors_name_the_file_and_keep_their_cause() {
        use std::error::Error;
        let missing = std::env::temp_dir().join(format!("ftact-store-missing-{}", std::process::id()));
        let e = open_file(&missing).err().unwrap();
        assert!(matches!(&e, StoreError::Io { path, .. } if *path == missing), "{e:?}");
        assert!(e.source().and_then(|s| s.downcast_ref::<std::io::Error>()).is_some_and(|s| s.kind() == std::io::ErrorKind::NotFound));
        let mut bad = file_bytes(&[("a", "U8", &[1], 1)]);
        bad[8] = b'[';
        let p = write("bad-json", &bad);
        let e = open_file(&p).err().unwrap();
        std::fs::remove_file(&p).unwrap();
        assert!(e.to_string().contains("malformed safetensors: header does not begin with `{`"), "{e}");
        let p = write("not-json", &{
            let mut b = file_bytes(&[("a", "U8", &[1], 1)]);
            b[9] = b'!';
            b
        });
        let e = open_file(&p).err().unwrap();
        std::fs::remove_file(&p).unwrap();
        assert!(e.to_string().contains("header is not valid JSON"), "{e}");
        assert!(e.source().is_some_and(|s| s.is::<serde_json::Error>()), "{e:?}");
    }
}
