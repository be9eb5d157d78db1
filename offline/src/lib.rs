//! ftact's offline tools: what writes or rewrites a model directory, used by the `ftact` CLI
//! and never by a controller, so that libftact (firmware_api) does not link it.
//!
//! - [`convert`]: a Hugging Face checkpoint (safetensors) to an ftact model directory
//!   (`ftact convert`), quantized or not;
//! - [`import_rdt`]: an RDT action-model checkpoint into a model directory (`ftact import-rdt`);
//! - [`synth`]: deterministic random weights for a configuration (`ftact synth`, the tests);
//! - [`scene`]: tabletop scenes with instructions and ground truth (`ftact scene`, `ftact demo`,
//!   the training data of `tools/train/`);
//! - [`torch_zip`]: the reader of PyTorch zip checkpoints (a pickle VM that runs nothing);
//! - [`st_write`]: the streaming safetensors writer they all write through (`ftact-store`'s
//!   feature `writer`, re-exported here).
//!
//! What they read back goes through ftact-model's own loader ([`ftact_model::ModelDir`]), so a
//! directory they write is one the engine opens.

pub mod convert;
pub mod import_rdt;
pub mod scene;
pub mod synth;
pub mod torch_zip;

pub use ftact_store::st_write;
