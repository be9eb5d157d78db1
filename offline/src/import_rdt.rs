//! RDT-1B checkpoint import (`ftact import-rdt --rdt DIR --into MODEL_DIR`, DESIGN §1.3, §2).
//!
//! ftact's action model keeps RDT-1B's tensor names under `action.`, so importing is a rename
//! plus checks: `model.X` -> `action.model.X`, `state_adaptor.X` -> `action.state_adaptor.X`,
//! written in their source dtype to `MODEL_DIR/action.safetensors`, with the weight index and the
//! `ftact.json` `action` section updated to match. RDT's language/image adaptors and their
//! position embeddings have no place in Fast-ThinkAct (conditioning comes from the plan KV), so
//! they are reported as unused; any other tensor is refused, because silently dropping weights
//! of an unknown RDT variant would give a model that runs and acts wrongly.
//!
//! Atomicity: every output is written to an exclusive, uniquely named temporary beside it
//! ([`ftact_model::files::PartialFile`]) and renamed only once everything has been checked and
//! written, so a refused or failed import leaves the model directory as it was; nothing it did not
//! create is ever removed (an unrelated `.partial` or `.import` file is never touched), and an
//! output name held by a symlink or a special file is refused rather than replaced.
//!
//! Inputs: the checkpoint, the shards, the index and the JSON files are opened only if they are
//! regular files (a FIFO never blocks), the JSON files are read bounded
//! ([`ftact_model::files::MAX_JSON_BYTES`]) and parsed strictly ([`ftact_model::json`]: duplicate
//! keys are refused).
//!
//! Sources (as RDT ships them): `pytorch_model.bin` (a torch zip, read by [`crate::torch_zip`]),
//! `model.safetensors`, or sharded safetensors with an index. Checkpoints saved from a wrapped
//! module (DeepSpeed/DDP) have every key prefixed `module.`; one such prefix is stripped.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use ftact_model::config::Config;
use ftact_model::error::{ModelError, Result};
use ftact_model::files::{self, PartialFile};
use ftact_model::store::{self, Store};

use crate::st_write::{Decl, Writer};
use crate::synth;
use crate::torch_zip::TorchCheckpoint;

/// The action-model shape read off the checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActionShape {
    pub hidden: usize,
    pub depth: usize,
    /// D / len(q_norm.weight): the only place the head count shows in the shapes
    pub heads: usize,
    pub horizon: usize,
    pub action_dim: usize,
}

/// What an import did (the CLI prints its `Display`).
#[derive(Clone, Debug)]
pub struct ImportReport {
    /// the checkpoint file read (or the directory, for sharded safetensors)
    pub source: PathBuf,
    /// `torch zip` or `safetensors`
    pub container: &'static str,
    /// whether a `module.` prefix was stripped from every key
    pub stripped_module_prefix: bool,
    /// the ftact names written, in file order
    pub written: Vec<String>,
    /// bytes of tensor data written
    pub bytes: u64,
    /// source dtypes seen among the written tensors
    pub dtypes: Vec<String>,
    /// RDT tensors not used (language/image adaptors and their position embeddings), RDT names
    pub unused: Vec<String>,
    pub inferred: ActionShape,
    /// `MODEL_DIR/action.safetensors`
    pub file: PathBuf,
    /// `MODEL_DIR/model.safetensors.index.json`
    pub index: PathBuf,
    /// true if ftact.json had no `action` section and one was written with RDT's defaults
    pub action_section_created: bool,
    /// `action.norm` as written
    pub norm: String,
    /// the model directory has no `plan.kv_proj.*`, so it will not open until one is supplied
    pub missing_plan_kv_proj: bool,
}

impl fmt::Display for ImportReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = &self.inferred;
        writeln!(
            f,
            "imported {} RDT tensors ({:.1} MiB, {}) from {} ({}{}) into {}",
            self.written.len(),
            self.bytes as f64 / (1u64 << 20) as f64,
            self.dtypes.join("/"),
            self.source.display(),
            self.container,
            if self.stripped_module_prefix { ", `module.` prefix stripped" } else { "" },
            self.file.display()
        )?;
        writeln!(
            f,
            "action model: hidden_size {}, depth {}, num_heads {} (head_dim {} from q_norm), horizon {}, action_dim {}",
            s.hidden,
            s.depth,
            s.heads,
            s.hidden / s.heads.max(1),
            s.horizon,
            s.action_dim
        )?;
        if self.action_section_created {
            writeln!(
                f,
                "ftact.json: `action` section written with RDT-1B's settings (norm {}, norm_eps 1e-6, ctrl_freq 25 Hz, \
                 dpmsolver++ 5 steps / 1000 train steps, squaredcos_cap_v2, prediction sample)",
                self.norm
            )?;
        } else {
            let note = if self.norm == "timm_var" { "" } else { "; RDT-1B was trained with timm_var" };
            writeln!(f, "ftact.json: existing `action` section agrees with the checkpoint; its settings are kept (norm {}{note})", self.norm)?;
        }
        writeln!(f, "weight index: {} lists {}", self.index.display(), self.file.file_name().and_then(|n| n.to_str()).unwrap_or("action.safetensors"))?;
        if !self.unused.is_empty() {
            writeln!(f, "not used ({} RDT tensors: language/image adaptors and their position embeddings):", self.unused.len())?;
            for n in &self.unused {
                writeln!(f, "  {n}")?;
            }
        }
        if self.missing_plan_kv_proj {
            writeln!(
                f,
                "warning: the model directory has no plan.kv_proj.{{k,v}}.{{weight,bias}} (they are not part of RDT): the model \
                 will not open until a Fast-ThinkAct checkpoint supplies them ([{}, kv_heads*head_dim] / [{}])",
                s.hidden, s.hidden
            )?;
        }
        Ok(())
    }
}

/// One tensor of the source checkpoint, whatever the container.
struct Src<'a> {
    /// RDT name, `module.` stripped
    name: String,
    dtype: String,
    shape: Vec<usize>,
    bytes: &'a [u8],
}

enum Opened {
    Torch(TorchCheckpoint),
    St(Store),
}

fn io(path: &Path, what: impl Into<String>) -> ModelError {
    ModelError::Io { path: path.to_path_buf(), what: what.into() }
}

/// Picks the checkpoint: a file as given, or in a directory `model.safetensors` / shards with an
/// index (RDT's own loader prefers safetensors), else `pytorch_model.bin`.
fn open_source(rdt: &Path) -> Result<(PathBuf, Opened)> {
    // Anything but a directory is a checkpoint file, and its reader refuses what is not a
    // regular file (a FIFO, a device) without blocking.
    let is_dir = std::fs::metadata(rdt).map(|m| m.is_dir()).unwrap_or(false);
    if !is_dir {
        if std::fs::symlink_metadata(rdt).is_err() {
            return Err(io(rdt, "no such RDT checkpoint file or directory"));
        }
        let is_st = rdt.extension().and_then(|e| e.to_str()) == Some("safetensors");
        if is_st {
            return Ok((rdt.to_path_buf(), Opened::St(store::open_file(rdt)?)));
        }
        // a torch zip; if it is not one, the torch reader explains (legacy format, not a zip)
        return Ok((rdt.to_path_buf(), Opened::Torch(TorchCheckpoint::open(rdt)?)));
    }
    let index = rdt.join("model.safetensors.index.json");
    let has_index = std::fs::symlink_metadata(&index).is_ok();
    let has_st = has_index
        || std::fs::read_dir(rdt)
            .map_err(|e| io(rdt, e.to_string()))?
            .filter_map(|e| e.ok())
            .any(|e| e.path().extension().and_then(|s| s.to_str()) == Some("safetensors"));
    if has_st {
        let single = rdt.join("model.safetensors");
        let src = if !has_index && std::fs::symlink_metadata(&single).is_ok() { single } else { rdt.to_path_buf() };
        return Ok((src, Opened::St(store::open_dir(rdt)?)));
    }
    let bin = rdt.join("pytorch_model.bin");
    if std::fs::symlink_metadata(&bin).is_ok() {
        return Ok((bin.clone(), Opened::Torch(TorchCheckpoint::open(&bin)?)));
    }
    Err(io(rdt, "no pytorch_model.bin, *.safetensors or model.safetensors.index.json in the RDT checkpoint directory"))
}

fn sources(o: &Opened) -> Vec<Src<'_>> {
    match o {
        Opened::Torch(t) => {
            t.tensors.iter().map(|x| Src { name: x.name.clone(), dtype: x.dtype.to_string(), shape: x.shape.clone(), bytes: t.bytes(x) }).collect()
        }
        Opened::St(s) => {
            let mut names: Vec<&str> = s.names().collect();
            names.sort_unstable();
            names
                .into_iter()
                .filter_map(|n| s.info(n).map(|i| Src { name: i.file_name.clone(), dtype: i.dtype_name.clone(), shape: i.shape.clone(), bytes: s.bytes(i) }))
                .collect()
        }
    }
}

/// RDT tensors with no counterpart in ftact (documented in DESIGN §1.3's "conditioned on the
/// plan": the plan KV replaces RDT's language and image conditions).
fn known_unused(name: &str) -> bool {
    name.starts_with("lang_adaptor.") || name.starts_with("img_adaptor.") || name == "model.lang_cond_pos_embed" || name == "model.img_cond_pos_embed"
}

fn dim(src: &HashMap<&str, &Src<'_>>, name: &str, rank: usize) -> Result<Vec<usize>> {
    let t = src.get(name).ok_or_else(|| ModelError::MissingTensor { name: name.to_string() })?;
    if t.shape.len() != rank {
        return Err(ModelError::Input { what: format!("RDT tensor `{name}` has shape {:?}; expected rank {rank}", t.shape) });
    }
    Ok(t.shape.clone())
}

fn infer_shape(src: &HashMap<&str, &Src<'_>>) -> Result<ActionShape> {
    let t = dim(src, "model.t_embedder.mlp.0.weight", 2)?;
    if t[1] != 256 {
        return Err(ModelError::Shape { name: "model.t_embedder.mlp.0.weight".into(), expected: vec![t[0], 256], found: t });
    }
    let hidden = t[0];
    let mut depth = 0;
    for n in src.keys() {
        if let Some(rest) = n.strip_prefix("model.blocks.") {
            if let Some(b) = rest.split('.').next().and_then(|b| b.parse::<usize>().ok()) {
                // a block index is a file-given size: it may not exceed what the checkpoint holds
                // (each block has a dozen tensors), so a name like `model.blocks.99999999999.x` is
                // refused before any config is sized by it
                if b >= src.len() {
                    return Err(ModelError::Input { what: format!("RDT tensor `{n}` names block {b}, but the checkpoint has only {} tensors", src.len()) });
                }
                depth = depth.max(b + 1);
            }
        }
    }
    if depth == 0 {
        return Err(ModelError::MissingTensor { name: "model.blocks.0.*".into() });
    }
    let x = dim(src, "model.x_pos_embed", 3)?;
    if x[0] != 1 || x[1] < 4 || x[2] != hidden {
        return Err(ModelError::Input { what: format!("RDT tensor `model.x_pos_embed` has shape {x:?}; expected [1, horizon+3, {hidden}] with horizon >= 1") });
    }
    let fc2 = dim(src, "model.final_layer.ffn_final.fc2.weight", 2)?;
    let q = dim(src, "model.blocks.0.attn.q_norm.weight", 1)?;
    if q[0] == 0 || hidden % q[0] != 0 {
        return Err(ModelError::Input {
            what: format!("RDT tensor `model.blocks.0.attn.q_norm.weight` has length {} (the head dim), which does not divide hidden_size {hidden}", q[0]),
        });
    }
    Ok(ActionShape { hidden, depth, heads: hidden / q[0], horizon: x[1] - 3, action_dim: fc2[0] })
}

/// The `action` section for an RDT-1B import (RDT's configs/base.yaml and DESIGN §1.3/§1.4).
fn default_action(s: &ActionShape) -> Value {
    json!({
        "hidden_size": s.hidden,
        "depth": s.depth,
        "num_heads": s.heads,
        "horizon": s.horizon,
        "action_dim": s.action_dim,
        "norm": "timm_var",
        "norm_eps": 1e-6,
        "ctrl_freq": 25.0,
        "sampler": {
            "kind": "dpmsolver++",
            "steps": 5,
            "train_timesteps": 1000,
            "beta_schedule": "squaredcos_cap_v2",
            "prediction": "sample",
            "clip_sample": false
        }
    })
}

/// The model directory's weight files: tensor name (as spelled in its file) -> file name.
fn existing_weights(into: &Path) -> Result<(BTreeMap<String, String>, Option<Value>, u64)> {
    let index = into.join(INDEX_FILE);
    if std::fs::symlink_metadata(&index).is_ok() {
        let bytes = files::read_regular(&index, files::MAX_JSON_BYTES)?;
        // the store's rules for an index (strict JSON, plain shard names, no aliases twice)
        let names: BTreeMap<String, String> = store::parse_index(&index, &bytes)?.into_iter().collect();
        let v = ftact_model::json::parse_slice(&bytes).map_err(|e| ModelError::st(&index, format!("not JSON: {e}")))?;
        return Ok((names, Some(v), 0));
    }
    let found: Vec<PathBuf> = std::fs::read_dir(into)
        .map_err(|e| io(into, e.to_string()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().and_then(|s| s.to_str()) == Some("safetensors"))
        .collect();
    let file = match found.as_slice() {
        [one] => one.clone(),
        [] => return Err(io(into, "no *.safetensors file and no model.safetensors.index.json in the model directory")),
        _ => return Err(io(into, format!("{} safetensors files but no model.safetensors.index.json to say which to use", found.len()))),
    };
    let fname = file.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
    let st = store::open_file(&file)?;
    let mut names = BTreeMap::new();
    let mut data = 0u64;
    for n in st.names() {
        if let Some(i) = st.info(n) {
            data = data.saturating_add(u64::try_from(st.bytes(i).len()).unwrap_or(u64::MAX));
            names.insert(i.file_name.clone(), fname.clone());
        }
    }
    Ok((names, None, data))
}

/// A complete temporary for `dest` holding `bytes`, not yet renamed over it.
fn staged(dest: &Path, bytes: &[u8]) -> Result<PartialFile> {
    use std::io::Write;
    let mut p = PartialFile::create(dest)?;
    let tmp = p.tmp_path().to_path_buf();
    p.file().write_all(bytes).map_err(|e| io(&tmp, e.to_string()))?;
    Ok(p)
}

const OUT_FILE: &str = "action.safetensors";
const INDEX_FILE: &str = "model.safetensors.index.json";

/// Imports an RDT-1B checkpoint (`rdt`: a file or a directory) into the model directory `into`.
pub fn import_rdt(rdt: &Path, into: &Path) -> Result<ImportReport> {
    // ---- the model directory as it is
    if !into.is_dir() {
        return Err(io(into, "not a directory (the model directory must exist)"));
    }
    let cfg_path = into.join("config.json");
    let ft_path = into.join("ftact.json");
    let config_json = files::read_regular_string(&cfg_path, files::MAX_JSON_BYTES)?;
    let ftact_json = files::read_regular_string(&ft_path, files::MAX_JSON_BYTES)?;
    // Parse first so a broken directory is reported as such, not as an import problem.
    Config::parse(&config_json, &ftact_json)?;
    let mut ft: Value = ftact_model::json::parse_str(&ftact_json).map_err(|e| ModelError::Config {
        file: "ftact.json",
        field: String::new(),
        what: format!("not JSON: {e}"),
    })?;
    let out_path = into.join(OUT_FILE);
    if std::fs::symlink_metadata(&out_path).is_ok() {
        return Err(io(&out_path, "already exists; the model directory already has imported action weights (remove it to re-import)"));
    }
    let (existing, old_index, single_data) = existing_weights(into)?;
    if let Some((name, file)) = existing.iter().find(|(n, _)| n.starts_with("action.")) {
        return Err(ModelError::Input {
            what: format!(
                "the model directory already has action tensors (e.g. `{name}` in {}); importing RDT weights would duplicate them — remove them first",
                into.join(file).display()
            ),
        });
    }

    // ---- the checkpoint
    let (source, opened) = open_source(rdt)?;
    let container = match opened {
        Opened::Torch(_) => "torch zip",
        Opened::St(_) => "safetensors",
    };
    let mut src = sources(&opened);
    let stripped = !src.is_empty() && src.iter().all(|s| s.name.starts_with("module."));
    if stripped {
        for s in &mut src {
            s.name = s.name["module.".len()..].to_string();
        }
    }
    let by_name: HashMap<&str, &Src<'_>> = src.iter().map(|s| (s.name.as_str(), s)).collect();
    if by_name.len() != src.len() {
        return Err(ModelError::Input { what: format!("{}: the checkpoint names a tensor twice", source.display()) });
    }
    let shape = infer_shape(&by_name)?;

    // ---- the action section
    let created;
    let action = match ft.get("action") {
        None => {
            created = true;
            default_action(&shape)
        }
        Some(a) => {
            created = false;
            for (field, got) in [
                ("hidden_size", shape.hidden),
                ("depth", shape.depth),
                ("num_heads", shape.heads),
                ("horizon", shape.horizon),
                ("action_dim", shape.action_dim),
            ] {
                let have = a.get(field).and_then(Value::as_u64);
                if have != Some(got as u64) {
                    return Err(ModelError::Config {
                        file: "ftact.json",
                        field: format!("action.{field}"),
                        what: format!(
                            "is {} but the RDT checkpoint has {got}; fix or remove the `action` section to import this checkpoint",
                            a.get(field).map_or("missing".to_string(), |v| v.to_string())
                        ),
                    });
                }
            }
            a.clone()
        }
    };
    let norm = action.get("norm").and_then(Value::as_str).unwrap_or("timm_var").to_string();
    if let Some(obj) = ft.as_object_mut() {
        obj.insert("action".into(), action);
    }
    let new_ftact = serde_json::to_string_pretty(&ft).map_err(|e| ModelError::Config { file: "ftact.json", field: "action".into(), what: e.to_string() })?;
    let cfg = Config::parse(&config_json, &new_ftact)?;

    // ---- match the checkpoint against what the config needs
    let required: Vec<(String, Vec<usize>)> = synth::manifest(&cfg).into_iter().filter(|e| e.name.starts_with("action.")).map(|e| (e.name, e.shape)).collect();
    let req_names: HashMap<&str, &Vec<usize>> = required.iter().map(|(n, s)| (n.as_str(), s)).collect();
    let mut unused = Vec::new();
    for s in &src {
        if known_unused(&s.name) {
            unused.push(s.name.clone());
        } else if !req_names.contains_key(format!("action.{}", s.name).as_str()) {
            return Err(ModelError::Input {
                what: format!(
                    "{}: RDT tensor `{}` is neither part of the action model nor a known unused tensor \
                     (lang_adaptor.*, img_adaptor.*, model.lang_cond_pos_embed, model.img_cond_pos_embed); refusing to drop it",
                    source.display(),
                    s.name
                ),
            });
        }
    }
    unused.sort();
    let mut plan: Vec<(&str, &Src<'_>)> = Vec::with_capacity(required.len());
    let mut dtypes: Vec<String> = Vec::new();
    for (name, want) in &required {
        let rdt_name = &name["action.".len()..];
        let s = by_name.get(rdt_name).ok_or_else(|| ModelError::MissingTensor { name: rdt_name.to_string() })?;
        if &s.shape != want {
            return Err(ModelError::Shape { name: rdt_name.to_string(), expected: want.clone(), found: s.shape.clone() });
        }
        if !matches!(s.dtype.as_str(), "F32" | "F16" | "BF16") {
            return Err(ModelError::DType { name: rdt_name.to_string(), expected: "F32, F16 or BF16".into(), found: s.dtype.clone() });
        }
        if !dtypes.contains(&s.dtype) {
            dtypes.push(s.dtype.clone());
        }
        plan.push((name.as_str(), s));
    }
    let missing_plan_kv_proj =
        ["plan.kv_proj.k.weight", "plan.kv_proj.k.bias", "plan.kv_proj.v.weight", "plan.kv_proj.v.bias"].iter().any(|n| !existing.contains_key(*n));

    // ---- write everything under temporary names (exclusive, unique; removed on any error)
    let decls: Vec<Decl> = plan
        .iter()
        .map(|(n, s)| {
            let (dtype, elem) = match s.dtype.as_str() {
                "F32" => ("F32", 4),
                "F16" => ("F16", 2),
                _ => ("BF16", 2),
            };
            Decl { name: n.to_string(), dtype, shape: s.shape.clone(), elem }
        })
        .collect();
    let bytes = decls.iter().try_fold(0u64, |a, d| d.checked_bytes().and_then(|b| a.checked_add(u64::try_from(b).ok()?)));
    let bytes = bytes.ok_or_else(|| ModelError::Input { what: format!("{}: the imported tensors' total size overflows", source.display()) })?;
    let mut w = Writer::create(&out_path, decls)?;
    for (_, s) in &plan {
        // large tensors are written in pieces so a multi-GB import never copies a whole one
        for chunk in s.bytes.chunks(8 << 20) {
            w.write(chunk)?;
        }
    }
    let data_file = w.finish_uncommitted()?;

    let index_path = into.join(INDEX_FILE);
    let index = match old_index {
        Some(mut v) => {
            if let Some(map) = v.get_mut("weight_map").and_then(Value::as_object_mut) {
                for (n, _) in &plan {
                    map.insert(n.to_string(), Value::String(OUT_FILE.into()));
                }
            }
            if let Some(t) = v.get_mut("metadata").and_then(Value::as_object_mut).and_then(|m| m.get_mut("total_size")) {
                if let Some(old) = t.as_u64() {
                    *t = json!(old.saturating_add(bytes));
                }
            }
            v
        }
        None => {
            let mut map = serde_json::Map::new();
            for (n, f) in &existing {
                map.insert(n.clone(), Value::String(f.clone()));
            }
            for (n, _) in &plan {
                map.insert(n.to_string(), Value::String(OUT_FILE.into()));
            }
            json!({"metadata": {"total_size": single_data.saturating_add(bytes)}, "weight_map": Value::Object(map)})
        }
    };
    let index_text = serde_json::to_string_pretty(&index).map_err(|e| io(&index_path, e.to_string()))? + "\n";
    let index_file = staged(&index_path, index_text.as_bytes())?;
    let ftact_file = staged(&ft_path, (new_ftact + "\n").as_bytes())?;

    // Check that the staged data file opens as a store before anything is renamed.
    {
        let check = store::open_file(data_file.tmp_path())?;
        if check.names().count() != plan.len() {
            return Err(io(data_file.tmp_path(), "internal: the written file does not hold every imported tensor"));
        }
    }

    // ---- commit: data first, the index that references it, then ftact.json. Each rename is
    // atomic; if a later one fails the earlier ones are undone (action.safetensors did not exist
    // before, so removing it removes only what this import created).
    let old_index_bytes = match std::fs::symlink_metadata(&index_path) {
        Ok(_) => Some(files::read_regular(&index_path, files::MAX_JSON_BYTES)?),
        Err(_) => None,
    };
    data_file.commit()?;
    if let Err(e) = index_file.commit() {
        let _ = std::fs::remove_file(&out_path);
        return Err(e.into());
    }
    if let Err(e) = ftact_file.commit() {
        match &old_index_bytes {
            Some(b) => {
                let _ = files::write_atomic(&index_path, b);
            }
            None => {
                let _ = std::fs::remove_file(&index_path);
            }
        }
        let _ = std::fs::remove_file(&out_path);
        return Err(e.into());
    }

    Ok(ImportReport {
        source,
        container,
        stripped_module_prefix: stripped,
        written: plan.iter().map(|(n, _)| n.to_string()).collect(),
        bytes,
        dtypes,
        unused,
        inferred: shape,
        file: out_path,
        index: index_path,
        action_section_created: created,
        norm,
        missing_plan_kv_proj,
    })
}
