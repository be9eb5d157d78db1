//! Safe file handling for everything ftact reads or writes on a caller's behalf.
//!
//! Inputs (model files, shards, JSON, images) are opened only when they are regular files:
//! symlinks to regular files are followed, but a FIFO, a device, a socket or a directory is
//! refused with a message naming the path and what it is. The open itself uses `O_NONBLOCK`,
//! so a FIFO swapped in between a check and the open can never block the caller; the type is
//! then taken from the opened descriptor (`fstat`), not from the path.
//!
//! Outputs are written to a sibling temporary that this process created exclusively
//! (`O_EXCL`, a name unique to the process and the call) and renamed over the destination only
//! when complete. A writer deletes only what it created: an existing `OUT.partial` of someone
//! else's is never touched, a destination that exists and is not a regular file (a symlink, a
//! directory, a device node) is refused, and a temporary is removed on every error path (and
//! on drop) so nothing half-written is left behind.

use std::ffi::OsString;
use std::fs::{File, OpenOptions};
use std::io::Read;
use std::os::unix::fs::{FileTypeExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{Result, StoreError};

/// What a non-regular file is, for refusal messages ("a FIFO", "a directory", ...).
pub fn kind_name(t: std::fs::FileType) -> &'static str {
    if t.is_dir() {
        "a directory"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_symlink() {
        "a symbolic link"
    } else {
        "not a regular file"
    }
}

/// Opens `path` for reading if (after following symlinks) it is a regular file. Never blocks:
/// FIFOs and devices are refused without being waited on.
pub fn open_regular(path: &Path) -> Result<File> {
    let f = OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK | libc::O_NOCTTY).open(path).map_err(|e| StoreError::io(path, e))?;
    let meta = f.metadata().map_err(|e| StoreError::io(path, e))?;
    if !meta.file_type().is_file() {
        return Err(StoreError::NotRegular { path: path.to_path_buf(), found: kind_name(meta.file_type()) });
    }
    Ok(f)
}

/// Reads a whole regular file of at most `max_bytes` bytes. The size is checked before
/// anything is allocated (and again while reading, in case the file grows).
pub fn read_regular(path: &Path, max_bytes: u64) -> Result<Vec<u8>> {
    let f = open_regular(path)?;
    let len = f.metadata().map_err(|e| StoreError::io(path, e))?.len();
    if len > max_bytes {
        return Err(StoreError::TooLarge { path: path.to_path_buf(), size: len, limit: max_bytes });
    }
    let cap = usize::try_from(len).map_err(|_| StoreError::file(path, format!("is {len} bytes, more than this machine can address")))?;
    let mut buf = Vec::new();
    buf.try_reserve_exact(cap).map_err(|_| StoreError::file(path, format!("cannot allocate {len} bytes to read it")))?;
    f.take(max_bytes.saturating_add(1)).read_to_end(&mut buf).map_err(|e| StoreError::io(path, e))?;
    if buf.len() as u64 > max_bytes {
        return Err(StoreError::file(path, format!("grew past the limit of {max_bytes} bytes while being read")));
    }
    Ok(buf)
}

/// [`read_regular`] for a UTF-8 text file.
pub fn read_regular_string(path: &Path, max_bytes: u64) -> Result<String> {
    let bytes = read_regular(path, max_bytes)?;
    String::from_utf8(bytes).map_err(|e| StoreError::file(path, format!("is not UTF-8 text (invalid byte at offset {})", e.utf8_error().valid_up_to())))
}

/// The largest JSON file ftact reads (config.json, ftact.json, an index): real ones are a few
/// KiB (an index of a 3B checkpoint ~60 KiB; a tokenizer.json ~7 MiB).
pub const MAX_JSON_BYTES: u64 = 64 << 20;

/// Refuses an output destination that exists and is not a regular file. A symlink is refused
/// too (writing through it would replace another file, renaming over it would replace the
/// link), as are directories, FIFOs and device nodes.
pub fn check_output_target(path: &Path) -> Result<()> {
    match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(StoreError::io(path, e)),
        Ok(m) if m.file_type().is_file() => Ok(()),
        Ok(m) => {
            Err(StoreError::file(path, format!("exists and is {}; outputs replace only regular files (refusing to replace it)", kind_name(m.file_type()))))
        }
    }
}

static SEQ: AtomicU64 = AtomicU64::new(0);

/// `NAME.partial.<pid>.<n>` beside `dest`; unique within this process, and exclusive creation
/// makes it unique against every other.
fn partial_name(dest: &Path, attempt: u32) -> Result<PathBuf> {
    let name = dest.file_name().ok_or_else(|| StoreError::file(dest, "has no file name"))?;
    let mut n = OsString::from(".");
    n.push(name);
    n.push(format!(".partial.{}.{}.{attempt}", std::process::id(), SEQ.fetch_add(1, Ordering::Relaxed)));
    Ok(dest.with_file_name(n))
}

/// A file being written for `dest`: created exclusively beside it, renamed over it by
/// [`PartialFile::commit`], removed if dropped uncommitted.
#[derive(Debug)]
pub struct PartialFile {
    dest: PathBuf,
    tmp: PathBuf,
    file: Option<File>,
}

impl PartialFile {
    pub fn create(dest: &Path) -> Result<PartialFile> {
        check_output_target(dest)?;
        for attempt in 0..16 {
            let tmp = partial_name(dest, attempt)?;
            match OpenOptions::new().write(true).create_new(true).mode(0o644).open(&tmp) {
                Ok(f) => return Ok(PartialFile { dest: dest.to_path_buf(), tmp, file: Some(f) }),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(StoreError::io(&tmp, e)),
            }
        }
        Err(StoreError::file(dest, "could not create a unique temporary beside it"))
    }
    pub fn file(&mut self) -> &mut File {
        // only `commit` takes the file, and it consumes `self`
        self.file.as_mut().expect("PartialFile used after commit")
    }
    /// The temporary's path (for messages).
    pub fn tmp_path(&self) -> &Path {
        &self.tmp
    }
    /// Flushes, re-checks the destination and renames the temporary over it.
    pub fn commit(mut self) -> Result<()> {
        let f = self.file.take().expect("PartialFile committed twice");
        f.sync_all().map_err(|e| StoreError::io(&self.tmp, e))?;
        drop(f);
        check_output_target(&self.dest)?;
        std::fs::rename(&self.tmp, &self.dest).map_err(|e| StoreError::io(&self.dest, e))?;
        self.tmp = PathBuf::new();
        Ok(())
    }
}

impl Drop for PartialFile {
    fn drop(&mut self) {
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Writes `bytes` to `dest` through a [`PartialFile`].
pub fn write_atomic(dest: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let mut p = PartialFile::create(dest)?;
    let tmp = p.tmp_path().to_path_buf();
    p.file().write_all(bytes).map_err(|e| StoreError::io(&tmp, e))?;
    p.commit()
}

/// A directory being built for `dest` (which must not exist): created exclusively beside it,
/// renamed to `dest` by [`PartialDir::commit`], removed with its contents (all of which this
/// process wrote) if dropped uncommitted.
#[derive(Debug)]
pub struct PartialDir {
    dest: PathBuf,
    tmp: PathBuf,
}

impl PartialDir {
    pub fn create(dest: &Path) -> Result<PartialDir> {
        for attempt in 0..16 {
            let tmp = partial_name(dest, attempt)?;
            match std::fs::create_dir(&tmp) {
                Ok(()) => return Ok(PartialDir { dest: dest.to_path_buf(), tmp }),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(StoreError::io(&tmp, e)),
            }
        }
        Err(StoreError::file(dest, "could not create a unique temporary directory beside it"))
    }
    pub fn path(&self) -> &Path {
        &self.tmp
    }
    /// Renames the directory to `dest`. `dest` may be absent or an empty directory (which is
    /// replaced); anything else is refused and the temporary removed.
    pub fn commit(mut self) -> Result<()> {
        match std::fs::symlink_metadata(&self.dest) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(StoreError::io(&self.dest, e)),
            Ok(m) if m.file_type().is_dir() => {
                // remove_dir fails unless it is empty: nothing of anyone's is deleted
                std::fs::remove_dir(&self.dest).map_err(|e| {
                    StoreError::io_with(&self.dest, e, |e| format!("exists and cannot be replaced ({e}); the output directory must be new or empty"))
                })?;
            }
            Ok(m) => {
                return Err(StoreError::file(&self.dest, format!("exists and is {}; the output must be a new or empty directory", kind_name(m.file_type()))))
            }
        }
        std::fs::rename(&self.tmp, &self.dest).map_err(|e| StoreError::io(&self.dest, e))?;
        self.tmp = PathBuf::new();
        Ok(())
    }
}

impl Drop for PartialDir {
    fn drop(&mut self) {
        if !self.tmp.as_os_str().is_empty() {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// True when `inner` is `outer` or lies inside it (both canonicalized where they exist), so a
/// writer can refuse an output that would contain, replace or delete its own source.
pub fn is_within(inner: &Path, outer: &Path) -> bool {
    let canon = |p: &Path| -> PathBuf {
        // the longest existing ancestor, canonicalized, with the rest appended
        let mut base = p.to_path_buf();
        let mut rest = Vec::new();
        loop {
            if let Ok(c) = base.canonicalize() {
                let mut c = c;
                for r in rest.iter().rev() {
                    c.push(r);
                }
                return c;
            }
            match (base.file_name().map(|n| n.to_os_string()), base.parent()) {
                (Some(n), Some(par)) => {
                    rest.push(n);
                    base = if par.as_os_str().is_empty() { PathBuf::from(".") } else { par.to_path_buf() };
                }
                _ => return p.to_path_buf(),
            }
        }
    };
    canon(inner).starts_with(canon(outer))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("ftact-files-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn special_files_refused_without_blocking() {
        let d = tmpdir("special");
        let fifo = d.join("fifo");
        let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0);
        for p in [fifo.as_path(), Path::new("/dev/null"), Path::new("/dev/zero"), d.as_path()] {
            let e = open_regular(p).unwrap_err().to_string();
            assert!(e.contains("only regular files"), "{}: {e}", p.display());
            assert!(read_regular(p, 10).is_err());
        }
        std::fs::write(d.join("real"), b"abc").unwrap();
        std::os::unix::fs::symlink(d.join("real"), d.join("link")).unwrap();
        assert_eq!(read_regular(&d.join("link"), 10).unwrap(), b"abc");
        let e = read_regular(&d.join("real"), 2).unwrap_err().to_string();
        assert!(e.contains("3 bytes") && e.contains("limit"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn outputs_never_replace_links_or_special_files() {
        let d = tmpdir("out");
        std::fs::write(d.join("target"), b"keep").unwrap();
        std::os::unix::fs::symlink(d.join("target"), d.join("link")).unwrap();
        for p in [d.join("link"), d.clone(), PathBuf::from("/dev/null")] {
            assert!(write_atomic(&p, b"x").is_err(), "{}", p.display());
        }
        assert_eq!(std::fs::read(d.join("target")).unwrap(), b"keep");
        assert!(std::fs::symlink_metadata(d.join("link")).unwrap().file_type().is_symlink());
        // an unrelated `.partial` of someone else's survives
        std::fs::create_dir(d.join("new.partial")).unwrap();
        write_atomic(&d.join("new"), b"data").unwrap();
        assert!(d.join("new.partial").is_dir());
        assert_eq!(std::fs::read(d.join("new")).unwrap(), b"data");
        // an uncommitted temporary is removed
        let p = PartialFile::create(&d.join("x")).unwrap();
        let tmp = p.tmp_path().to_path_buf();
        assert!(tmp.exists());
        drop(p);
        assert!(!tmp.exists() && !d.join("x").exists());
        let left: Vec<_> = std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(left.len(), 4, "{left:?}"); // target, link, new.partial, new
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn partial_dir_commits_or_vanishes() {
        let d = tmpdir("dir");
        let dest = d.join("out");
        let p = PartialDir::create(&dest).unwrap();
        std::fs::write(p.path().join("f"), b"1").unwrap();
        let tmp = p.path().to_path_buf();
        drop(p);
        assert!(!tmp.exists() && !dest.exists());
        std::fs::create_dir(&dest).unwrap();
        std::fs::write(dest.join("theirs"), b"1").unwrap();
        let p = PartialDir::create(&dest).unwrap();
        assert!(p.commit().is_err());
        assert!(dest.join("theirs").exists());
        assert!(is_within(&dest.join("theirs"), &dest));
        assert!(is_within(&dest.join("a/b/c"), &dest));
        assert!(!is_within(&d, &dest));
        std::fs::remove_dir_all(&d).unwrap();
    }
}
