//! A streaming safetensors writer: the header is written from the declared shapes first, then
//! each tensor's bytes in order, so a multi-gigabyte model (`ftact synth --preset 3b`) never has
//! to exist in memory. Output goes to `<path>.partial` and is renamed when complete, so a failed
//! or interrupted write leaves nothing half-written under the final name.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{ModelError, Result};

pub struct Decl {
    pub name: String,
    pub dtype: &'static str,
    pub shape: Vec<usize>,
    pub elem: usize,
}

impl Decl {
    pub fn bytes(&self) -> usize {
        self.shape.iter().product::<usize>() * self.elem
    }
}

pub struct Writer {
    path: PathBuf,
    tmp: PathBuf,
    out: BufWriter<File>,
    decls: Vec<Decl>,
    next: usize,
    written: usize,
}

fn io(path: &Path, e: std::io::Error) -> ModelError {
    ModelError::Io { path: path.to_path_buf(), what: e.to_string() }
}

/// The safetensors header for `decls`, padded with spaces to a multiple of 8 bytes.
pub fn header(decls: &[Decl]) -> Vec<u8> {
    let mut map = serde_json::Map::new();
    let mut off = 0usize;
    for d in decls {
        let n = d.bytes();
        map.insert(d.name.clone(), serde_json::json!({"dtype": d.dtype, "shape": d.shape, "data_offsets": [off, off + n]}));
        off += n;
    }
    let mut h = serde_json::to_vec(&serde_json::Value::Object(map)).unwrap_or_default();
    while h.len() % 8 != 0 {
        h.push(b' ');
    }
    h
}

impl Writer {
    /// Starts a file holding exactly `decls`, in that order.
    pub fn create(path: &Path, decls: Vec<Decl>) -> Result<Writer> {
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".partial");
        let tmp = PathBuf::from(tmp);
        let f = File::create(&tmp).map_err(|e| io(&tmp, e))?;
        let mut out = BufWriter::with_capacity(1 << 20, f);
        let h = header(&decls);
        out.write_all(&(h.len() as u64).to_le_bytes()).map_err(|e| io(&tmp, e))?;
        out.write_all(&h).map_err(|e| io(&tmp, e))?;
        Ok(Writer { path: path.to_path_buf(), tmp, out, decls, next: 0, written: 0 })
    }

    /// Appends bytes of the current tensor (may be called several times per tensor).
    pub fn write(&mut self, bytes: &[u8]) -> Result<()> {
        self.out.write_all(bytes).map_err(|e| io(&self.tmp, e))?;
        self.written += bytes.len();
        while self.next < self.decls.len() && self.written >= self.decls[self.next].bytes() {
            if self.written > self.decls[self.next].bytes() {
                return Err(ModelError::Io {
                    path: self.tmp.clone(),
                    what: format!("internal: more bytes than tensor `{}` declares", self.decls[self.next].name),
                });
            }
            self.written = 0;
            self.next += 1;
        }
        Ok(())
    }

    pub fn finish(mut self) -> Result<()> {
        if self.next != self.decls.len() {
            let name = self.decls.get(self.next).map(|d| d.name.clone()).unwrap_or_default();
            let _ = std::fs::remove_file(&self.tmp);
            return Err(ModelError::Io { path: self.tmp.clone(), what: format!("internal: tensor `{name}` was not written") });
        }
        self.out.flush().map_err(|e| io(&self.tmp, e))?;
        drop(self.out);
        std::fs::rename(&self.tmp, &self.path).map_err(|e| io(&self.path, e))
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
