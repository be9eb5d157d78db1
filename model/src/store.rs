//! Memory-mapped safetensors weights with zero-copy tensor views.
//!
//! Follows the safetensors format (8-byte little-endian header length, a JSON header of
//! `name -> {dtype, shape, data_offsets}` relative to the end of the header, then the data) and
//! Hugging Face's sharded layout (`model.safetensors.index.json` with a `weight_map`). The header
//! is parsed and validated here rather than by the `safetensors` crate so that every refusal can
//! name the file, the tensor and the offending offsets.
//!
//! Names are canonicalised to the Hub spelling: transformers-5 checkpoints write
//! `model.visual.*` and `model.language_model.*` where the Hub has `visual.*` and `model.*`.
//! These two prefixes are the only aliases.
//!
//! Quantized models (quant/README.md): a q8_0 matrix is a `U8 [rows, ceil(cols/32)·34]` tensor
//! listed with its logical shape in ftact.json `quant.tensors`. [`Store::apply_quant`] checks
//! each one (dtype, block count, finite scales) and from then on it is served by [`Store::mat`]
//! as a `WMat` of `WType::Q8_0` pointing into the map: no copy, no repacking.

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use ftact_kernels::{WMat, WVec, WType};
use memmap2::Mmap;
use serde_json::Value;

use crate::error::{ModelError, Result};

/// Element types a safetensors file may hold. Weights must be F32/F16/BF16 (or Q8_0: U8 bytes
/// listed in the quant section); the integer types appear in trace inputs.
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
    fn size(self) -> Option<usize> {
        match self {
            StDType::W(w) => Some(w.size()),
            StDType::U8 => Some(1),
            StDType::I32 => Some(4),
            StDType::I64 | StDType::F64 => Some(8),
            StDType::Other => None,
        }
    }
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
    tensors: HashMap<String, TensorInfo>,
}

/// The largest header we accept: real headers are well under 1 MiB; this bound keeps a corrupt
/// length from making us parse gigabytes of weights as JSON.
const MAX_HEADER: u64 = 100 << 20;

/// Maps every `*.safetensors` of a model directory: the shards named by
/// `model.safetensors.index.json` if it exists, else the single `*.safetensors` file.
pub fn open_dir(dir: &Path) -> Result<Store> {
    let index = dir.join("model.safetensors.index.json");
    let mut store = Store { files: Vec::new(), tensors: HashMap::new() };
    if index.exists() {
        let text = std::fs::read_to_string(&index).map_err(|e| io(&index, e))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| ModelError::st(&index, format!("not JSON: {e}")))?;
        let map = v
            .get("weight_map")
            .and_then(Value::as_object)
            .ok_or_else(|| ModelError::st(&index, "no `weight_map` object"))?;
        let mut shard_names: Vec<&str> = Vec::new();
        for (name, f) in map {
            let f = f.as_str().ok_or_else(|| ModelError::st(&index, format!("weight_map[`{name}`] is not a file name")))?;
            if f.contains('/') || f.contains('\\') || f == ".." {
                return Err(ModelError::st(&index, format!("weight_map[`{name}`] = `{f}` is not a file in the directory")));
            }
            if !shard_names.contains(&f) {
                shard_names.push(f);
            }
        }
        shard_names.sort_unstable();
        for f in &shard_names {
            store.add_file(&dir.join(f))?;
        }
        // Every tensor the index names must be in the shard it names.
        for (name, f) in map {
            let f = f.as_str().unwrap_or_default();
            let canon = canonical(name);
            match store.tensors.get(&canon) {
                Some(t) if store.files[t.file].path.file_name().and_then(|s| s.to_str()) == Some(f) => {}
                Some(t) => {
                    return Err(ModelError::st(
                        &index,
                        format!("tensor `{name}` is listed in `{f}` but found in {}", store.files[t.file].path.display()),
                    ))
                }
                None => return Err(ModelError::st(&index, format!("tensor `{name}` is listed in `{f}` but that file does not contain it"))),
            }
        }
    } else {
        let mut found: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| io(dir, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().and_then(|s| s.to_str()) == Some("safetensors"))
            .collect();
        found.sort();
        match found.len() {
            0 => {
                return Err(ModelError::Io {
                    path: dir.to_path_buf(),
                    what: "no *.safetensors file and no model.safetensors.index.json".into(),
                })
            }
            1 => store.add_file(&found[0])?,
            _ => {
                return Err(ModelError::Io {
                    path: dir.to_path_buf(),
                    what: format!("{} safetensors files but no model.safetensors.index.json to say which to use", found.len()),
                })
            }
        }
    }
    Ok(store)
}

/// Maps one safetensors file (trace inputs, a single weight file).
pub fn open_file(path: &Path) -> Result<Store> {
    let mut store = Store { files: Vec::new(), tensors: HashMap::new() };
    store.add_file(path)?;
    Ok(store)
}

fn io(path: &Path, e: std::io::Error) -> ModelError {
    ModelError::Io { path: path.to_path_buf(), what: e.to_string() }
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
    /// Elements of the logical shape (parameters).
    pub fn elements(&self) -> usize {
        self.shape.iter().product()
    }
}

impl Store {
    fn add_file(&mut self, path: &Path) -> Result<()> {
        let file = File::open(path).map_err(|e| io(path, e))?;
        let len = file.metadata().map_err(|e| io(path, e))?.len();
        if len < 8 {
            return Err(ModelError::st(path, format!("file is {len} bytes, shorter than the 8-byte header length")));
        }
        // SAFETY: the file is mapped read-only; like every mmap-based loader we rely on the model
        // files not being truncated while the engine runs (documented in the README).
        let map = unsafe { Mmap::map(&file) }.map_err(|e| io(path, e))?;
        let hlen = u64::from_le_bytes([map[0], map[1], map[2], map[3], map[4], map[5], map[6], map[7]]);
        if hlen > len - 8 {
            return Err(ModelError::st(path, format!("header length {hlen} is larger than the {} bytes after it", len - 8)));
        }
        if hlen > MAX_HEADER {
            return Err(ModelError::st(path, format!("header length {hlen} exceeds the {MAX_HEADER}-byte limit")));
        }
        let data_start = 8 + hlen as usize;
        let header: Value = serde_json::from_slice(&map[8..data_start])
            .map_err(|e| ModelError::st(path, format!("header is not valid JSON: {e}")))?;
        let obj = header.as_object().ok_or_else(|| ModelError::st(path, "header is not a JSON object"))?;
        let data_len = map.len() - data_start;
        let file_idx = self.files.len();
        let mut ranges: Vec<(usize, usize, String)> = Vec::with_capacity(obj.len());
        for (name, entry) in obj {
            if name == "__metadata__" {
                continue;
            }
            let bad = |what: String| ModelError::st(path, format!("tensor `{name}`: {what}"));
            let dtype_name = entry
                .get("dtype")
                .and_then(Value::as_str)
                .ok_or_else(|| bad("no `dtype` string".into()))?;
            let dtype = StDType::parse(dtype_name);
            let shape: Vec<usize> = entry
                .get("shape")
                .and_then(Value::as_array)
                .ok_or_else(|| bad("no `shape` list".into()))?
                .iter()
                .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
                .collect::<Option<Vec<usize>>>()
                .ok_or_else(|| bad("shape is not a list of non-negative integers".into()))?;
            let offs = entry
                .get("data_offsets")
                .and_then(Value::as_array)
                .filter(|a| a.len() == 2)
                .ok_or_else(|| bad("no `data_offsets` pair".into()))?;
            let (b, e) = match (offs[0].as_u64(), offs[1].as_u64()) {
                (Some(b), Some(e)) => (b, e),
                _ => return Err(bad("data_offsets are not non-negative integers".into())),
            };
            if b > e {
                return Err(bad(format!("data_offsets [{b}, {e}] end before they begin")));
            }
            if e > data_len as u64 {
                return Err(bad(format!(
                    "data_offsets [{b}, {e}] point outside the file ({data_len} data bytes after the header; file offset {} > {})",
                    data_start as u64 + e,
                    map.len()
                )));
            }
            let (b, e) = (b as usize, e as usize);
            let elems = shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d));
            if let Some(sz) = dtype.size() {
                let want = elems.and_then(|n| n.checked_mul(sz));
                if want != Some(e - b) {
                    return Err(bad(format!(
                        "data_offsets [{b}, {e}] hold {} bytes but shape {shape:?} x {dtype_name} needs {}",
                        e - b,
                        want.map(|w| w.to_string()).unwrap_or_else(|| "more than fits in memory".into())
                    )));
                }
            }
            ranges.push((b, e, name.clone()));
            let canon = canonical(name);
            if let Some(prev) = self.tensors.get(&canon) {
                let other = self.files.get(prev.file).map_or_else(|| "this file".to_string(), |f| f.path.display().to_string());
                return Err(bad(format!("the same tensor as `{}` (canonical name `{canon}`) in {other}", prev.file_name)));
            }
            self.tensors.insert(
                canon,
                TensorInfo { dtype, dtype_name: dtype_name.to_string(), stored_shape: shape.clone(), shape, file_name: name.clone(), file: file_idx, start: data_start + b, end: data_start + e },
            );
        }
        ranges.sort_unstable();
        for w in ranges.windows(2) {
            if w[1].0 < w[0].1 {
                return Err(ModelError::st(
                    path,
                    format!("tensors `{}` [{}, {}] and `{}` [{}, {}] overlap", w[0].2, w[0].0, w[0].1, w[1].2, w[1].0, w[1].1),
                ));
            }
        }
        self.files.push(MappedFile { path: path.to_path_buf(), map });
        Ok(())
    }

    pub fn info(&self, name: &str) -> Option<&TensorInfo> {
        self.tensors.get(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    /// The raw bytes of a tensor, borrowed from the map.
    pub fn bytes(&self, t: &TensorInfo) -> &[u8] {
        &self.files[t.file].map[t.start..t.end]
    }

    /// Lock every mapped page in RAM (for robots that must not page-fault in a control step).
    pub fn mlock(&self) -> Result<()> {
        for f in &self.files {
            f.map.lock().map_err(|e| ModelError::Io { path: f.path.clone(), what: format!("mlock failed: {e}") })?;
        }
        Ok(())
    }

    /// Total mapped bytes.
    pub fn mapped_bytes(&self) -> usize {
        self.files.iter().map(|f| f.map.len()).sum()
    }

    fn get(&self, name: &str) -> Result<&TensorInfo> {
        self.tensors.get(name).ok_or_else(|| ModelError::MissingTensor { name: name.to_string() })
    }

    fn weight(&self, name: &str, shape: &[usize]) -> Result<(&TensorInfo, WType)> {
        let t = self.get(name)?;
        // dtype first: an unlisted U8 block tensor has its stored (block) shape, and "not a
        // weight dtype" is the error that says what is wrong
        let w = match t.dtype {
            StDType::W(w) => w,
            StDType::U8 => {
                return Err(ModelError::DType {
                    name: name.to_string(),
                    expected: "F32, F16, BF16, or Q8_0 (U8 blocks listed in ftact.json `quant.tensors`)".into(),
                    found: "U8 not listed in `quant.tensors`".into(),
                })
            }
            _ => return Err(ModelError::DType { name: name.to_string(), expected: "F32, F16 or BF16".into(), found: t.dtype_name.clone() }),
        };
        if t.shape != shape {
            return Err(ModelError::Shape { name: name.to_string(), expected: shape.to_vec(), found: t.shape.clone() });
        }
        Ok((t, w))
    }

    /// Tensor names in file order (file, then offset): the order the converter streams them.
    pub fn names_in_file_order(&self) -> Vec<&str> {
        let mut v: Vec<(&str, usize, usize)> = self.tensors.iter().map(|(n, t)| (n.as_str(), t.file, t.start)).collect();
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
    pub fn apply_quant(&mut self, q: &crate::config::QuantConfig) -> Result<()> {
        use ftact_quant::{q8_0, BLOCK_Q8_0_BYTES, QK8_0};
        let mut checks: Vec<(String, usize, usize, usize)> = Vec::with_capacity(q.tensors.len()); // name, file, start, cols
        for (name, shape) in &q.tensors {
            let canon = canonical(name);
            let path = |t: &TensorInfo| self.files[t.file].path.clone();
            let t = self.tensors.get(&canon).ok_or_else(|| ModelError::MissingTensor { name: format!("{name} (listed in ftact.json `quant.tensors`)") })?;
            if t.dtype != StDType::U8 {
                return Err(ModelError::DType {
                    name: name.clone(),
                    expected: "U8 (q8_0 blocks, as listed in ftact.json `quant.tensors`)".into(),
                    found: t.dtype_name.clone(),
                });
            }
            let rows = shape[0];
            let cols: usize = shape[1..].iter().product();
            let blocks = cols.div_ceil(QK8_0);
            let want = [rows, blocks * BLOCK_Q8_0_BYTES];
            if t.stored_shape != want {
                let per_row = t.stored_shape.get(1).map_or(0, |w| *w) as f64 / BLOCK_Q8_0_BYTES as f64;
                return Err(ModelError::st(
                    &path(t),
                    format!(
                        "q8_0 tensor `{name}` {shape:?}: wrong scale count: stored as U8 {:?} ({per_row} blocks of 34 bytes per row, {} rows),                          but {rows} rows of {cols} weights need U8 {want:?} ({blocks} blocks per row: one f16 scale per 32 weights)",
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
        let tensors = &self.tensors;
        let bad: Option<(String, q8_0::BadScale)> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads)
                .map(|t| {
                    let checks = &checks;
                    s.spawn(move || {
                        for (name, file, start, cols) in checks.iter().skip(t).step_by(threads) {
                            let info = &tensors[name];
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
            let t = &self.tensors[&name];
            return Err(ModelError::st(
                &self.files[t.file].path,
                format!("q8_0 tensor `{name}`: row {} block {} has a non-finite scale ({}); the file is corrupt", e.row, e.block, e.value),
            ));
        }
        for (name, shape) in &q.tensors {
            if let Some(t) = self.tensors.get_mut(&canonical(name)) {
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
                let mut v = vec![0f32; b.len() / 4];
                WType::F32.decode_into(b, 0, &mut v);
                v
            }
            _ => return Err(ModelError::DType { name: name.into(), expected: "F32".into(), found: t.dtype_name.clone() }),
        };
        Ok(Some((t.shape.clone(), v)))
    }

    /// An integer input tensor (I64 or I32) read into i64.
    pub fn read_i64(&self, name: &str) -> Result<Option<(Vec<usize>, Vec<i64>)>> {
        let Some(t) = self.tensors.get(name) else { return Ok(None) };
        let b = self.bytes(t);
        let v = match t.dtype {
            StDType::I64 => b.chunks_exact(8).map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])).collect(),
            StDType::I32 => b.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64).collect(),
            _ => return Err(ModelError::DType { name: name.into(), expected: "I64 or I32".into(), found: t.dtype_name.clone() }),
        };
        Ok(Some((t.shape.clone(), v)))
    }

    /// A U8 input tensor.
    pub fn read_u8(&self, name: &str) -> Result<Option<(Vec<usize>, &[u8])>> {
        let Some(t) = self.tensors.get(name) else { return Ok(None) };
        match t.dtype {
            StDType::U8 => Ok(Some((t.shape.clone(), self.bytes(t)))),
            _ => Err(ModelError::DType { name: name.into(), expected: "U8".into(), found: t.dtype_name.clone() }),
        }
    }
}
