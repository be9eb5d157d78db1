//! `ftact inspect DIR`: tensors, formats, bytes and parameters per component; the text comes
//! from `ftact_offline::convert::inspect`.

use std::path::Path;

/// The listing of the model in `dir`.
pub fn inspect(dir: &Path) -> Result<String, String> {
    ftact_offline::convert::inspect(dir).map_err(|e| e.to_string())
}
