//! `ftact convert` and `ftact inspect` as library functions (the CLI in `src/` only adds the
//! progress bar and printing): f32/f16/bf16 checkpoints → f16 or q8_0 models, streamed tensor by
//! tensor, and a per-component summary of a model directory.
//!
//! What gets converted (the rule, quant/README.md): every tensor whose name ends in `.weight` and
//! that has rank ≥ 2 — the Linear weights, the patch-embed conv (viewed as `[out, 3·2·14·14]`),
//! the token embedding (gathered per row) and an unused `lm_head` — is written in the target
//! format; everything else (norm weights, biases, `plan.spatial_tokens`,
//! `action.model.x_pos_embed`) keeps its source bytes. The float64 reference generator applies
//! the same rule (`tools/reference/gen_fixtures.py`, `quant_rule`).
//!
//! Output safety: the output directory is built as an exclusive, uniquely named temporary beside
//! `OUT` ([`ftact_model::files::PartialDir`]) and renamed to `OUT` only once the result opens; an
//! existing `OUT.partial` (or anything else) of someone else's is never touched. `OUT` must be
//! absent or an empty directory, and may be neither the source, inside it, nor contain it. On any
//! error the temporary is removed and nothing is left behind. The source's JSON files are read with
//! the strict, bounded readers ([`ftact_model::json`],
//! [`ftact_model::files::read_regular_string`]).
//!
//! The tokenizer files (DESIGN §2: `tokenizer.json`, `tokenizer_config.json`) are copied byte for
//! byte when the source has them, through the same temporary directory; tokenizer.json must load
//! first (and fit the model), so a bad one fails the conversion with the tokenizer's message
//! before any weight is converted.

use std::collections::BTreeMap;
use std::path::Path;

use ftact_quant::{WType, BLOCK_Q8_0_BYTES, QK8_0};
use serde_json::Value;

use ftact_model::config::{Config, QuantConfig};
use ftact_model::error::{ModelError, Result, StoreError};
use ftact_model::files::{self, PartialDir};
use ftact_model::store::{self, StDType};
use ftact_model::tokenizer::{Tokenizer, TOKENIZER_CONFIG_JSON, TOKENIZER_JSON};

use crate::st_write::{Decl, Writer};

/// A target format of `ftact convert --weights`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    F16,
    Q8_0,
}

impl Target {
    pub fn parse(s: &str) -> Option<Target> {
        match s {
            "f16" => Some(Target::F16),
            "q8_0" => Some(Target::Q8_0),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Target::F16 => "f16",
            Target::Q8_0 => "q8_0",
        }
    }
    pub fn wtype(self) -> WType {
        match self {
            Target::F16 => WType::F16,
            Target::Q8_0 => WType::Q8_0,
        }
    }
}

/// The conversion rule: the format tensor `name` of `shape` is written in, or None to keep
/// its source bytes.
pub fn target_of(name: &str, shape: &[usize], t: Target) -> Option<WType> {
    (name.ends_with(".weight") && shape.len() >= 2).then_some(t.wtype())
}

/// The (safetensors dtype, stored shape, bytes) of a tensor of logical `shape` in `w`.
pub fn stored_layout(shape: &[usize], w: WType) -> (&'static str, Vec<usize>, usize) {
    // saturating: a size that does not fit is refused by the writer (`st_write::header`)
    let prod = |d: &[usize]| d.iter().fold(1usize, |a, &x| a.saturating_mul(x));
    let rows = shape.first().copied().unwrap_or(1);
    let cols = prod(shape.get(1..).unwrap_or(&[]));
    match w {
        WType::Q8_0 => {
            let rb = cols.div_ceil(QK8_0).saturating_mul(BLOCK_Q8_0_BYTES);
            ("U8", vec![rows, rb], rows.saturating_mul(rb))
        }
        _ => (w.name(), shape.to_vec(), prod(shape).saturating_mul(w.size())),
    }
}

/// Bytes of a model of `c` converted to `t` from `src` weights, from the tensor manifest
/// (what a file would hold, without writing it).
pub fn manifest_bytes(c: &Config, src: WType, t: Option<Target>) -> usize {
    crate::synth::manifest(c)
        .iter()
        .map(|e| {
            let w = t.and_then(|t| target_of(&e.name, &e.shape, t)).unwrap_or(src);
            stored_layout(&e.shape, w).2
        })
        .fold(0usize, usize::saturating_add)
}

fn io(path: &Path, e: std::io::Error) -> ModelError {
    StoreError::io(path, e).into()
}

/// One output tensor: where its values come from and how they are written.
struct Plan {
    name: String,
    shape: Vec<usize>,
    /// None: copy the source bytes
    to: Option<WType>,
}

/// Converts the model in `src` to `t` in the new directory `out` (which must not exist or be
/// empty). Reads sharded or single-file f32/f16/bf16 checkpoints; writes one
/// `model.safetensors`, `config.json` (copied) and `ftact.json` with a `quant` section.
/// Everything is written to `OUT.partial/` and renamed when complete and re-opened
/// successfully, so a failure leaves nothing under `out`. `progress(done, total)` counts
/// source bytes. Returns a summary.
pub fn convert(src: &Path, out: &Path, t: Target, mut progress: impl FnMut(usize, usize)) -> Result<String> {
    let t0 = std::time::Instant::now();
    let cfg_text = files::read_regular_string(&src.join("config.json"), files::MAX_JSON_BYTES)?;
    let ft_text = files::read_regular_string(&src.join("ftact.json"), files::MAX_JSON_BYTES)?;
    let (tok, tok_files) = tokenizer_files(src)?;
    let cfg = Config::parse_with(&cfg_text, &ft_text, tok.as_ref())?;
    if let Some(t) = &tok {
        t.check_model(&cfg)?;
    }
    if let Some(q) = &cfg.ftact.quant {
        return Err(ModelError::Unsupported {
            what: format!(
                "{} is already converted (ftact.json quant.format = `{}`); re-quantizing would compound the rounding error — convert from the original f32/f16/bf16 checkpoint",
                src.display(),
                q.format
            ),
        });
    }
    check_out(src, out)?;
    let st = store::open_dir(src)?;
    let mut plans = Vec::new();
    let mut src_bytes: BTreeMap<&'static str, usize> = BTreeMap::new();
    let mut total = 0usize;
    for name in st.names_in_file_order() {
        let Some(info) = st.info(name) else { continue };
        let to = match info.dtype {
            StDType::W(w) => {
                let e = src_bytes.entry(w.name()).or_default();
                *e = e.saturating_add(info.nbytes());
                target_of(name, &info.shape, t)
            }
            _ => None,
        };
        total = total.saturating_add(info.nbytes());
        plans.push(Plan { name: info.file_name.clone(), shape: info.shape.clone(), to });
    }
    let source_dtype = src_bytes.iter().max_by_key(|(_, b)| **b).map(|(n, _)| n.to_string());

    // Removed with everything in it (all of which we wrote) unless committed.
    let pd = PartialDir::create(out)?;
    let tmp = pd.path().to_path_buf();
    let mut tensors = BTreeMap::new();
    let mut decls = Vec::with_capacity(plans.len());
    for p in &plans {
        let info = st.info(&store::canonical(&p.name)).ok_or_else(|| ModelError::MissingTensor { name: p.name.clone() })?;
        match p.to {
            Some(w) => {
                let (dt, shape, _) = stored_layout(&p.shape, w);
                if w == WType::Q8_0 {
                    tensors.insert(p.name.clone(), p.shape.clone());
                }
                decls.push(Decl { name: p.name.clone(), dtype: dt, shape, elem: if w == WType::Q8_0 { 1 } else { w.size() } });
            }
            None => {
                // copied as it is: any whole-byte dtype of the format
                let (dtype, bits) = store::known_dtype(&info.dtype_name).filter(|(_, bits)| bits % 8 == 0).ok_or_else(|| ModelError::Unsupported {
                    what: format!("tensor `{}` is {}: the converter copies only whole-byte dtypes", p.name, info.dtype_name),
                })?;
                decls.push(Decl { name: p.name.clone(), dtype, shape: p.shape.clone(), elem: usize::try_from(bits / 8).unwrap_or(1) });
            }
        }
    }
    let mut w = Writer::create(&tmp.join("model.safetensors"), decls)?;
    let mut done = 0usize;
    let mut row = Vec::new(); // f32 [cols]: one source row widened
    let mut enc = Vec::new(); // u8: that row in the target format
    for p in &plans {
        let info = st.info(&store::canonical(&p.name)).ok_or_else(|| ModelError::MissingTensor { name: p.name.clone() })?;
        let bytes = st.bytes(info);
        match (p.to, info.dtype) {
            (Some(to), StDType::W(from)) => {
                // rank >= 2 (`target_of`); the store checked rows·cols·size == bytes.len()
                let cols = p.shape.get(1..).unwrap_or(&[]).iter().fold(1usize, |a, &d| a.saturating_mul(d));
                let rb_in = from.row_bytes(cols);
                // one row's buffers, sized from the file: reserved fallibly (an error, not an abort)
                let rb_out = to.row_bytes(cols);
                let oom = |n: usize| ModelError::Input { what: format!("tensor `{}`: cannot allocate {n} bytes for one row", p.name) };
                row.try_reserve(cols.saturating_sub(row.len())).map_err(|_| oom(cols.saturating_mul(4)))?;
                enc.try_reserve(rb_out.saturating_sub(enc.len())).map_err(|_| oom(rb_out))?;
                row.resize(cols, 0.0);
                enc.resize(rb_out, 0);
                let src_rows = if rb_in == 0 { bytes.chunks_exact(1) } else { bytes.chunks_exact(rb_in) };
                for (r, src_row) in src_rows.enumerate() {
                    from.decode_into(src_row, 0, &mut row);
                    if let Some(i) = row.iter().position(|v| !v.is_finite() || (to == WType::F16 && v.abs() > 65504.0)) {
                        return Err(ModelError::Numeric {
                            what: format!(
                                "tensor `{}` row {r} column {i} is {}: {} weights must be finite{}",
                                p.name,
                                row[i],
                                t.name(),
                                if to == WType::F16 { " and within ±65504" } else { "" }
                            ),
                        });
                    }
                    to.encode_row(&row, &mut enc);
                    w.write(&enc)?;
                    done = done.saturating_add(rb_in);
                    // every 256 rows: a progress bar can move inside one big tensor cheaply
                    if r % 256 == 255 {
                        progress(done, total);
                    }
                }
            }
            _ => {
                w.write(bytes)?;
                done = done.saturating_add(bytes.len());
            }
        }
        progress(done, total);
    }
    w.finish()?;
    files::write_atomic(&tmp.join("config.json"), cfg_text.as_bytes())?;
    let mut ft: Value =
        ftact_model::json::parse_str(&ft_text).map_err(|e| ModelError::Config { file: "ftact.json", field: String::new(), what: format!("not JSON: {e}") })?;
    // activations: left out of the file (the reader's default, int8 for q8_0)
    let act = if t == Target::Q8_0 { ftact_model::config::Activations::Int8 } else { ftact_model::config::Activations::F32 };
    let q = QuantConfig { format: t.name().into(), source_dtype: source_dtype.clone(), tensors, activations: act };
    if let Some(o) = ft.as_object_mut() {
        let mut qj = serde_json::Map::new();
        qj.insert("format".into(), Value::from(q.format.clone()));
        if let Some(s) = &q.source_dtype {
            qj.insert("source_dtype".into(), Value::from(s.clone()));
        }
        if t == Target::Q8_0 {
            qj.insert("tensors".into(), serde_json::to_value(&q.tensors).unwrap_or(Value::Null));
        }
        o.insert("quant".into(), Value::Object(qj));
    }
    let text = serde_json::to_string_pretty(&ft).unwrap_or_default() + "\n";
    files::write_atomic(&tmp.join("ftact.json"), text.as_bytes())?;
    for (name, bytes) in &tok_files {
        files::write_atomic(&tmp.join(name), bytes)?;
    }
    // The result must open (its tokenizer too) and bind every weight before it gets the final name.
    let out_bytes = {
        let md = ftact_model::ModelDir::open(&tmp)?;
        md.model()?;
        md.store.mapped_bytes()
    };
    let summary = format!(
        "converted {} -> {} ({}): {} tensors, {} in {}; {:.1} MB -> {:.1} MB ({:.1}%) in {:.1} s",
        src.display(),
        out.display(),
        t.name(),
        plans.len(),
        plans.iter().filter(|p| p.to.is_some()).count(),
        t.name(),
        total as f64 / 1e6,
        out_bytes as f64 / 1e6,
        100.0 * out_bytes as f64 / total.max(1) as f64,
        t0.elapsed().as_secs_f64()
    );
    pd.commit()?;
    Ok(summary)
}

/// A file to copy into the output: its name and bytes.
type Copied = (&'static str, Vec<u8>);

/// The tokenizer files `src` has, read (bounded) for copying; tokenizer.json parsed from the
/// very bytes that are copied.
fn tokenizer_files(src: &Path) -> Result<(Option<Tokenizer>, Vec<Copied>)> {
    let (mut tok, mut out) = (None, Vec::new());
    for name in [TOKENIZER_JSON, TOKENIZER_CONFIG_JSON] {
        let path = src.join(name);
        if matches!(std::fs::symlink_metadata(&path), Err(e) if e.kind() == std::io::ErrorKind::NotFound) {
            continue;
        }
        if name == TOKENIZER_JSON {
            let text = files::read_regular_string(&path, files::MAX_JSON_BYTES)?;
            tok = Some(Tokenizer::from_json(&text)?);
            out.push((name, text.into_bytes()));
        } else {
            out.push((name, files::read_regular(&path, files::MAX_JSON_BYTES)?));
        }
    }
    Ok((tok, out))
}

/// The output rules of `convert`: OUT is not the source, not inside it and does not contain it;
/// it is absent or an empty directory (not a symlink to one); its parent exists.
fn check_out(src: &Path, out: &Path) -> Result<()> {
    let refuse = |what: String| Err(ModelError::Io { path: out.to_path_buf(), what });
    if files::is_within(out, src) {
        return refuse(format!("is the source model directory {} or inside it; the output must be a new directory elsewhere", src.display()));
    }
    if files::is_within(src, out) {
        return refuse(format!("contains the source model directory {}; the output must be a new directory elsewhere", src.display()));
    }
    match std::fs::symlink_metadata(out) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(io(out, e)),
        Ok(m) if m.file_type().is_dir() => {
            if std::fs::read_dir(out).map_err(|e| io(out, e))?.next().is_some() {
                return refuse("already exists and is not empty (the output directory must be new or empty)".into());
            }
        }
        Ok(_) => return refuse("already exists and is not a directory (the output directory must be new or empty; a symlink is not followed)".into()),
    }
    let parent = match out.parent() {
        Some(p) if p.as_os_str().is_empty() => Path::new("."),
        Some(p) => p,
        None => return refuse("has no parent directory".into()),
    };
    if !parent.is_dir() {
        return refuse(format!("its parent directory {} does not exist (create it first)", parent.display()));
    }
    Ok(())
}

/// Writes a random model of `c` straight in format `t` (no f32 intermediate: the 3b preset is
/// 19.8 GB in f32): the same tensors as `synth::write_weights` with the same distributions,
/// matrices encoded as `convert` would, plus the JSON files. For benchmarks and size tests.
pub fn synth_converted(c: &Config, cfg_json: &str, ft_json: &str, dir: &Path, seed: u64, t: Target, mut progress: impl FnMut(usize, usize)) -> Result<()> {
    use crate::synth::manifest;
    let entries = manifest(c);
    let mut tensors = BTreeMap::new();
    let decls: Vec<Decl> = entries
        .iter()
        .map(|e| {
            let w = target_of(&e.name, &e.shape, t).unwrap_or(WType::F32);
            if w == WType::Q8_0 {
                tensors.insert(e.name.clone(), e.shape.clone());
            }
            let (dt, shape, _) = stored_layout(&e.shape, w);
            Decl { name: e.name.clone(), dtype: dt, shape, elem: if w == WType::Q8_0 { 1 } else { w.size() } }
        })
        .collect();
    let total = decls.iter().fold(0usize, |a, d| a.saturating_add(d.bytes()));
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let mut w = Writer::create(&dir.join("model.safetensors"), decls)?;
    let mut rng = ftact_model::rng::Xoshiro256::seeded(seed);
    let (mut row, mut enc) = (Vec::new(), Vec::new());
    let mut done = 0usize;
    for e in &entries {
        let wt = target_of(&e.name, &e.shape, t).unwrap_or(WType::F32);
        let rows = e.shape.first().copied().unwrap_or(1);
        let cols: usize = if e.shape.len() >= 2 { e.shape[1..].iter().product() } else { 1 };
        let (rows, cols) = if e.shape.len() >= 2 { (rows, cols) } else { (1, e.shape.iter().product()) };
        let (base, std) = e.init.mean_std();
        let a = 3f64.sqrt() * std;
        row.resize(cols, 0.0f32);
        enc.resize(wt.row_bytes(cols), 0u8);
        for _ in 0..rows {
            for v in row.iter_mut() {
                *v = (base + a * (2.0 * rng.uniform() - 1.0)) as f32;
            }
            wt.encode_row(&row, &mut enc);
            w.write(&enc)?;
            done = done.saturating_add(enc.len());
        }
        progress(done, total);
    }
    w.finish()?;
    let mut ft: Value =
        ftact_model::json::parse_str(ft_json).map_err(|e| ModelError::Config { file: "ftact.json", field: String::new(), what: format!("not JSON: {e}") })?;
    if let Some(o) = ft.as_object_mut() {
        let mut qj = serde_json::Map::new();
        qj.insert("format".into(), Value::from(t.name()));
        qj.insert("source_dtype".into(), Value::from("F32"));
        if t == Target::Q8_0 {
            qj.insert("tensors".into(), serde_json::to_value(&tensors).unwrap_or(Value::Null));
        }
        o.insert("quant".into(), Value::Object(qj));
    }
    files::write_atomic(&dir.join("config.json"), cfg_json.as_bytes())?;
    Ok(files::write_atomic(&dir.join("ftact.json"), (serde_json::to_string_pretty(&ft).unwrap_or_default() + "\n").as_bytes())?)
}

/// `ftact inspect DIR`: every tensor (name, format, logical shape, bytes) and, per component
/// (vision `visual.*`, text `model.*`, plan `plan.*`, action `action.*`), the parameters and
/// bytes by format.
pub fn inspect(dir: &Path) -> Result<String> {
    let md = ftact_model::ModelDir::open(dir)?;
    let st = &md.store;
    let mut s = String::new();
    let q = md.config.ftact.quant.as_ref();
    s += &format!(
        "{}: quant {}{}\n",
        dir.display(),
        q.map_or("none (source weights)", |q| q.format.as_str()),
        q.and_then(|q| q.source_dtype.as_ref()).map_or(String::new(), |d| format!(" (from {d})"))
    );
    s += &format!("{:<64} {:>5} {:>22} {:>14}\n", "tensor", "fmt", "shape", "bytes");
    // component -> format -> (tensors, params, bytes)
    let mut comp: BTreeMap<&'static str, BTreeMap<String, (usize, usize, usize)>> = BTreeMap::new();
    let names = st.names_in_file_order();
    for name in &names {
        let Some(t) = st.info(name) else { continue };
        s += &format!("{:<64} {:>5} {:>22} {:>14}\n", name, t.dtype_name, format!("{:?}", t.shape), t.nbytes());
        let c = component(name);
        let e = comp.entry(c).or_default().entry(t.dtype_name.clone()).or_default();
        e.0 += 1;
        e.1 = e.1.saturating_add(t.elements());
        e.2 = e.2.saturating_add(t.nbytes());
    }
    s += "\ncomponent  format  tensors        params            bytes\n";
    let (mut tp, mut tb) = (0usize, 0usize);
    for (c, fm) in &comp {
        let (mut cp, mut cb) = (0usize, 0usize);
        for (f, (n, p, b)) in fm {
            s += &format!("{c:<10} {f:<6} {n:>8} {p:>13} {b:>16}\n");
            cp += p;
            cb += b;
        }
        s += &format!("{c:<10} {:<6} {:>8} {cp:>13} {cb:>16}  ({:.3} GB, {:.2} bytes/param)\n", "total", "", cb as f64 / 1e9, cb as f64 / cp.max(1) as f64);
        tp += cp;
        tb += cb;
    }
    s += &format!("all        {:<6} {:>8} {tp:>13} {tb:>16}  ({:.3} GB, {:.2} bytes/param)\n", "", names.len(), tb as f64 / 1e9, tb as f64 / tp.max(1) as f64);
    s += &match &md.tokenizer {
        Some(t) => format!(
            "\n{TOKENIZER_JSON}: {} vocabulary pieces, {} added tokens, ids 0..{} (vocab_size {}), longest token {} bytes\n",
            t.vocab_len(),
            t.added().len(),
            t.n_ids(),
            md.config.text.vocab,
            t.longest_token()
        ),
        None => format!("\nno {TOKENIZER_JSON}: instructions are given as token ids\n"),
    };
    Ok(s)
}

fn component(name: &str) -> &'static str {
    if name.starts_with("visual.") {
        "vision"
    } else if name.starts_with("model.") {
        "text"
    } else if name.starts_with("plan.") {
        "plan"
    } else if name.starts_with("action.") {
        "action"
    } else {
        "other"
    }
}
