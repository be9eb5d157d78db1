//! A streaming safetensors writer: the header is written from the declared shapes first, then
//! each tensor's bytes in order, so a multi-gigabyte model (`ftact synth --preset 3b`) never has
//! to exist in memory. The file layout is the one [`crate::store`] reads (the reference
//! implementation's): tensors back to back from data offset 0, the JSON header padded with
//! spaces to a multiple of 8 bytes, nothing after the last tensor.
//!
//! Output goes through [`crate::files::PartialFile`]: a temporary created exclusively beside
//! the destination (a unique name, never someone else's `.partial`), renamed over it only when
//! every declared byte has been written; a destination that is a symlink, a directory or a device
//! node is refused, and a failed or abandoned write removes its temporary.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{Result, StoreError};
use crate::files::PartialFile;

pub struct Decl {
    pub name: String,
    pub dtype: &'static str,
    pub shape: Vec<usize>,
    /// bytes per element
    pub elem: usize,
}

impl Decl {
    /// Bytes of the tensor, None if the product overflows.
    pub fn checked_bytes(&self) -> Option<usize> {
        self.shape.iter().try_fold(self.elem, |a, &d| a.checked_mul(d))
    }
    /// Bytes of the tensor (saturating; [`Writer::create`] refuses declarations that overflow).
    pub fn bytes(&self) -> usize {
        self.checked_bytes().unwrap_or(usize::MAX)
    }
}

pub struct Writer {
    // declared before `partial`: flushed (on drop, too) before the temporary is removed
    out: BufWriter<File>,
    partial: PartialFile,
    tmp: PathBuf,
    decls: Vec<Decl>,
    /// the tensor being written, and the bytes of it written so far
    next: usize,
    written: usize,
}

/// The safetensors header for `decls`, padded with spaces to a multiple of 8 bytes. Refuses
/// declarations whose sizes or offsets overflow.
pub fn header(decls: &[Decl]) -> Result<Vec<u8>> {
    let mut map = serde_json::Map::new();
    let mut off = 0usize;
    for d in decls {
        let end = d.checked_bytes().and_then(|n| off.checked_add(n)).ok_or_else(|| StoreError::Declaration {
            what: format!("tensor `{}` {:?} x {} bytes: its size or end offset overflows", d.name, d.shape, d.elem),
        })?;
        if map.insert(d.name.clone(), serde_json::json!({"dtype": d.dtype, "shape": d.shape, "data_offsets": [off, end]})).is_some() {
            return Err(StoreError::Declaration { what: format!("tensor `{}` is declared twice", d.name) });
        }
        off = end;
    }
    let mut h = serde_json::to_vec(&serde_json::Value::Object(map)).map_err(|e| StoreError::Declaration { what: format!("safetensors header: {e}") })?;
    while h.len() % 8 != 0 {
        h.push(b' ');
    }
    Ok(h)
}

impl Writer {
    /// Starts a file holding exactly `decls`, in that order.
    pub fn create(path: &Path, decls: Vec<Decl>) -> Result<Writer> {
        let h = header(&decls)?;
        let mut partial = PartialFile::create(path)?;
        let tmp = partial.tmp_path().to_path_buf();
        // a second handle on the same open file: buffered writes, then `partial` syncs and renames
        let f = partial.file().try_clone().map_err(|e| StoreError::io(&tmp, e))?;
        let mut out = BufWriter::with_capacity(1 << 20, f);
        out.write_all(&(h.len() as u64).to_le_bytes()).map_err(|e| StoreError::io(&tmp, e))?;
        out.write_all(&h).map_err(|e| StoreError::io(&tmp, e))?;
        let mut w = Writer { out, partial, tmp, decls, next: 0, written: 0 };
        w.skip_complete();
        Ok(w)
    }

    /// Moves past every tensor whose bytes are all written (0-byte tensors at once).
    fn skip_complete(&mut self) {
        while self.decls.get(self.next).is_some_and(|d| self.written == d.bytes()) {
            self.written = 0;
            self.next += 1;
        }
    }

    /// Appends bytes of the current tensor (may be called several times per tensor; one call
    /// never spans two tensors).
    pub fn write(&mut self, bytes: &[u8]) -> Result<()> {
        if bytes.is_empty() {
            return Ok(()); // a 0-byte tensor is complete as soon as it is current
        }
        let Some(d) = self.decls.get(self.next) else {
            return Err(StoreError::file(&self.tmp, format!("internal: {} bytes written after the last declared tensor", bytes.len())));
        };
        if bytes.len() > d.bytes() - self.written {
            return Err(StoreError::file(&self.tmp, format!("internal: more bytes than tensor `{}` declares ({})", d.name, d.bytes())));
        }
        self.out.write_all(bytes).map_err(|e| StoreError::io(&self.tmp, e))?;
        self.written += bytes.len();
        self.skip_complete();
        Ok(())
    }

    /// Flushes the file and checks that every declared tensor was written; the result is still
    /// under its temporary name (for callers that commit several files together).
    pub fn finish_uncommitted(mut self) -> Result<PartialFile> {
        if self.next != self.decls.len() {
            let name = self.decls.get(self.next).map(|d| d.name.clone()).unwrap_or_default();
            return Err(StoreError::file(&self.tmp, format!("internal: tensor `{name}` was not written")));
        }
        self.out.flush().map_err(|e| StoreError::io(&self.tmp, e))?;
        Ok(self.partial)
    }

    /// Flushes the file and renames it to its destination.
    pub fn finish(self) -> Result<()> {
        self.finish_uncommitted()?.commit()
    }
}

/// A small in-memory tensor for trace inputs/outputs.
pub enum Data {
    F32(Vec<f32>),
    I64(Vec<i64>),
    U8(Vec<u8>),
}

/// Writes small tensors in one go (the trace output).
pub fn write_all(path: &Path, tensors: &[(String, Vec<usize>, Data)]) -> Result<()> {
    let decls = tensors
        .iter()
        .map(|(n, s, d)| {
            let (dtype, elem) = match d {
                Data::F32(_) => ("F32", 4),
                Data::I64(_) => ("I64", 8),
                Data::U8(_) => ("U8", 1),
            };
            Decl { name: n.clone(), dtype, shape: s.clone(), elem }
        })
        .collect();
    let mut w = Writer::create(path, decls)?;
    for (_, _, d) in tensors {
        match d {
            Data::F32(v) => w.write(&v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())?,
            Data::I64(v) => w.write(&v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())?,
            Data::U8(v) => w.write(v)?,
        }
    }
    w.finish()
}
