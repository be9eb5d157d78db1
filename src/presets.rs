//! The presets compiled into the binary, so that `synth` and the demo work from any directory:
//! each preset's config.json and ftact.json, and the tokenizer its directory gets. `small` and
//! `3b` share the full Qwen2 vocabulary (presets/qwen2-tokenizer, 151,665 ids), embedded gzipped
//! (2.5 MB instead of 8.0 MB) here in the CLI and not in the library, which must not carry it;
//! `tiny` has its own truncated one (512 ids).
//!
//! `demo` is not a preset of random weights but the trained demo policy (presets/demo/README.md,
//! tools/train/): its q8_0 weights are embedded gzipped (the unused vocabulary rows are zero) and
//! written once into the cache under a name of their content hash, so a newer binary with other
//! weights never runs a stale copy.

use std::io::Read;
use std::path::Path;

use ftact_model::error::{Result, StoreError};
use ftact_model::files::{self, PartialFile};
use ftact_model::tokenizer::{TOKENIZER_CONFIG_JSON, TOKENIZER_JSON};

/// How a preset's tokenizer.json is stored in the binary.
enum TokenizerJson {
    Text(&'static str),
    Gzip(&'static [u8]),
}

pub struct Preset {
    pub name: &'static str,
    pub config_json: &'static str,
    pub ftact_json: &'static str,
    tokenizer_json: TokenizerJson,
    tokenizer_config_json: &'static str,
}

const QWEN2_TOKENIZER: &[u8] = include_bytes!("../presets/qwen2-tokenizer/tokenizer.json.gz");
const QWEN2_TOKENIZER_CONFIG: &str = include_str!("../presets/qwen2-tokenizer/tokenizer_config.json");

pub const PRESETS: &[Preset] = &[
    Preset {
        name: "tiny",
        config_json: include_str!("../presets/tiny/config.json"),
        ftact_json: include_str!("../presets/tiny/ftact.json"),
        tokenizer_json: TokenizerJson::Text(include_str!("../presets/tiny/tokenizer.json")),
        tokenizer_config_json: include_str!("../presets/tiny/tokenizer_config.json"),
    },
    qwen2("small", include_str!("../presets/small/config.json"), include_str!("../presets/small/ftact.json")),
    qwen2("3b", include_str!("../presets/3b/config.json"), include_str!("../presets/3b/ftact.json")),
];

/// A preset with the full Qwen2 tokenizer.
const fn qwen2(name: &'static str, config_json: &'static str, ftact_json: &'static str) -> Preset {
    Preset { name, config_json, ftact_json, tokenizer_json: TokenizerJson::Gzip(QWEN2_TOKENIZER), tokenizer_config_json: QWEN2_TOKENIZER_CONFIG }
}

/// The trained demo policy (presets/demo): its config.json, ftact.json and gzipped q8_0
/// model.safetensors; the tokenizer is the full Qwen2 one it was trained with.
pub struct Trained {
    pub config_json: &'static str,
    pub ftact_json: &'static str,
    weights_gz: &'static [u8],
}

pub const DEMO: Trained = Trained {
    config_json: include_str!("../presets/demo/config.json"),
    ftact_json: include_str!("../presets/demo/ftact.json"),
    weights_gz: include_bytes!("../presets/demo/model.safetensors.gz"),
};

/// The largest model.safetensors the embedded gzip may inflate to (the file is 22.6 MB).
const MAX_DEMO_WEIGHTS: u64 = 64 << 20;

impl Trained {
    /// The cache directory name: `demo-` and the FNV-1a 64 hash of the embedded files.
    pub fn dir_name(&self) -> String {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for part in [self.config_json.as_bytes(), self.ftact_json.as_bytes(), self.weights_gz] {
            for &b in part {
                h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
            }
        }
        format!("demo-{h:016x}")
    }

    /// Writes the model directory `dest` (which must not exist): built beside it and renamed when
    /// complete, so a reader never sees half of it.
    pub fn write(&self, dest: &Path) -> Result<()> {
        let part = files::PartialDir::create(dest)?;
        let dir = part.path();
        let weights = dir.join("model.safetensors");
        let mut p = PartialFile::create(&weights)?;
        let io = |e: std::io::Error| StoreError::io(&weights, e);
        let n = std::io::copy(&mut flate2::read::GzDecoder::new(self.weights_gz).take(MAX_DEMO_WEIGHTS + 1), p.file()).map_err(io)?;
        if n > MAX_DEMO_WEIGHTS {
            return Err(StoreError::file(&weights, format!("the embedded weights inflate past {MAX_DEMO_WEIGHTS} bytes")).into());
        }
        p.commit()?;
        files::write_atomic(&dir.join("config.json"), self.config_json.as_bytes())?;
        // the tokenizer it was trained with: small's and 3b's
        write_tokenizer(dir, &TokenizerJson::Gzip(QWEN2_TOKENIZER), QWEN2_TOKENIZER_CONFIG)?;
        // ftact.json last: the directory is a model once it is there
        files::write_atomic(&dir.join("ftact.json"), self.ftact_json.as_bytes())?;
        Ok(part.commit()?)
    }
}

/// The names, for usage texts and refusals.
pub const NAMES: &[&str] = &["tiny", "small", "3b"];

pub fn find(name: &str) -> Option<&'static Preset> {
    PRESETS.iter().find(|p| p.name == name)
}

impl Preset {
    /// Writes the preset's tokenizer.json and tokenizer_config.json into `dir`.
    pub fn write_tokenizer(&self, dir: &Path) -> Result<()> {
        write_tokenizer(dir, &self.tokenizer_json, self.tokenizer_config_json)
    }
}

/// Writes tokenizer.json and tokenizer_config.json into `dir`, each through an exclusive temporary
/// renamed when complete (never through a symlink or over a special file).
fn write_tokenizer(dir: &Path, tokenizer_json: &TokenizerJson, tokenizer_config_json: &str) -> Result<()> {
    let dest = dir.join(TOKENIZER_JSON);
    match tokenizer_json {
        TokenizerJson::Text(t) => files::write_atomic(&dest, t.as_bytes())?,
        TokenizerJson::Gzip(gz) => {
            let mut p = PartialFile::create(&dest)?;
            let io = |e: std::io::Error| StoreError::io(&dest, e);
            // inflated as it is written (bounded as any tokenizer.json ftact reads)
            let mut json = flate2::read::GzDecoder::new(*gz).take(files::MAX_JSON_BYTES);
            std::io::copy(&mut json, p.file()).map_err(io)?;
            p.commit()?;
        }
    }
    Ok(files::write_atomic(&dir.join(TOKENIZER_CONFIG_JSON), tokenizer_config_json.as_bytes())?)
}
