//! ftact's model: the parsed configuration, zero-copy weights and the forward passes of the
//! Fast-ThinkAct pipeline (DESIGN.md) written once as graphs (`graph`, `arch/`): the
//! Qwen2.5-VL vision tower and text decoder, the plan (latent reasoning, spatial tokens,
//! waypoints, plan memory) and the RDT-style action model with its samplers; preprocessing
//! (`image`), prompts (`prompt`) and the tokenizer. What runs the graphs (the CPU and wgpu
//! executors) and the engine are ftact-runtime's.
//!
//! The files underneath (safetensors maps, strict JSON, bounded regular-file reads) are the
//! `ftact-store` crate, re-exported here as [`files`], [`json`] and [`store`]; its errors arrive
//! as [`ModelError::Store`].
//!
//! Lifetimes: a [`ModelDir`] owns the parsed [`Config`] and the memory-mapped [`store::Store`];
//! a [`Model`] borrows views into it (nothing is copied); a graph borrows the same views, and
//! the executor that compiles it owns all scratch, allocated once.
//!
//! What a controller does not need lives outside this crate, so that libftact (firmware_api)
//! does not link it: the tools that write or rewrite a model directory (convert, import-rdt,
//! synth, the torch unpickler) are the `ftact-offline` crate (`offline/`), and the safetensors
//! writer is `ftact-store`'s `writer` feature, which only ftact-offline turns on.

pub mod arch;
pub mod budget;
pub mod config;
pub mod error;
pub mod graph;
pub mod image;
pub mod linear;
pub mod prompt;
pub mod rng;
pub mod sampler;
pub mod tokenizer;

pub use arch::{action, plan, text, vision};

/// The file-format layer (`ftact-store`), under the names the model's files and the tools use.
pub use ftact_store::{files, json, store};

use std::path::{Path, PathBuf};

pub use config::Config;
pub use error::{ModelError, Result};

use action::ActionModel;
use plan::PlanWeights;
use store::Store;
use text::TextModel;
use vision::VisionModel;

/// A model directory, opened: configs parsed, weight files mapped and indexed.
pub struct ModelDir {
    pub dir: PathBuf,
    pub config: Config,
    pub store: Store,
    /// `tokenizer.json`, when the directory has one (text instructions, `prompt.template_text`)
    pub tokenizer: Option<tokenizer::Tokenizer>,
}

/// A JSON file of the model directory: a regular file, bounded in size, UTF-8.
fn read_json(path: &Path) -> Result<String> {
    Ok(files::read_regular_string(path, files::MAX_JSON_BYTES)?)
}

impl ModelDir {
    pub fn open(dir: &Path) -> Result<ModelDir> {
        let (config, tokenizer) = ModelDir::read_config(dir)?;
        ModelDir::with_config(dir, config, tokenizer)
    }

    /// config.json + ftact.json of a model directory, parsed and bounded, and its tokenizer.json
    /// if it has one, checked against the model (no weight is read).
    pub fn read_config(dir: &Path) -> Result<(Config, Option<tokenizer::Tokenizer>)> {
        if !dir.is_dir() {
            return Err(ModelError::Io { path: dir.to_path_buf(), what: "not a directory (the model directory must exist)".into() });
        }
        let tok = tokenizer::Tokenizer::open_dir(dir)?;
        let config = Config::parse_with(&read_json(&dir.join("config.json"))?, &read_json(&dir.join("ftact.json"))?, tok.as_ref())?;
        if let Some(t) = &tok {
            t.check_model(&config)?;
        }
        Ok((config, tok))
    }

    /// Maps the weights of `dir` for a configuration read by [`ModelDir::read_config`].
    pub fn with_config(dir: &Path, config: Config, tokenizer: Option<tokenizer::Tokenizer>) -> Result<ModelDir> {
        let mut store = store::open_dir(dir)?;
        // A converted model (`ftact convert`): q8_0 matrices are U8 blocks listed in the quant
        // section; they are checked here and then served zero-copy like any other weight.
        if let Some(q) = &config.ftact.quant {
            store.apply_quant(&q.tensors)?;
        }
        Ok(ModelDir { dir: dir.to_path_buf(), config, store, tokenizer })
    }

    /// Views every weight the model uses; checks names, shapes and dtypes.
    pub fn model(&self) -> Result<Model<'_>> {
        let c = &self.config;
        Ok(Model {
            cfg: c,
            store: &self.store,
            vision: VisionModel::load(&self.store, &c.vision)?,
            text: TextModel::load(&self.store, &c.text)?,
            plan: PlanWeights::load(&self.store, c)?,
            action: match &c.ftact.action {
                Some(a) => Some(ActionModel::load(&self.store, a)?),
                None => None,
            },
        })
    }
}

/// Borrowed views of every weight, nested as the tensor names are.
pub struct Model<'a> {
    pub cfg: &'a Config,
    /// the store the views point into (labels for a graph's weights: [`store::Store::name_of`])
    pub store: &'a Store,
    pub vision: VisionModel<'a>,
    pub text: TextModel<'a>,
    pub plan: PlanWeights<'a>,
    pub action: Option<ActionModel<'a>>,
}
