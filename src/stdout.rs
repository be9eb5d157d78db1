//! The CLI's outcome type and its one way to write to stdout.
//!
//! Rust's `print!` panics when stdout is a closed pipe (`ftact run --json | head -c 100` used to
//! end in `failed printing to stdout: Broken pipe` and a backtrace). Everything the CLI prints
//! goes through [`print`] instead, which turns `BrokenPipe` into [`Fail::Pipe`]: the command
//! unwinds through `?` (so temporaries are removed by their destructors) and `main` exits with
//! [`EXIT_PIPE`], printing nothing, as a C tool killed by SIGPIPE would.

use std::io::Write;

use ftact_model::ModelError;

/// Exit status of a usage error (unknown flag, missing or malformed value).
pub const EXIT_USAGE: u8 = 2;
/// Exit status of a failure (bad model, bad frame, I/O).
pub const EXIT_FAILURE: u8 = 1;
/// Exit status when stdout was closed under us: 128 + SIGPIPE, what a shell reports for a C
/// tool killed by the signal, so `set -o pipefail` scripts still see that output was cut short.
pub const EXIT_PIPE: u8 = 141;

/// Why a command did not succeed; `main` maps it to the exit status.
#[derive(Debug)]
pub enum Fail {
    /// bad command line: message on stderr, exit [`EXIT_USAGE`]
    Usage(String),
    /// the command failed: message on stderr, exit [`EXIT_FAILURE`]
    Run(String),
    /// stdout is a closed pipe: no message, exit [`EXIT_PIPE`]
    Pipe,
}

impl From<String> for Fail {
    fn from(s: String) -> Fail {
        Fail::Run(s)
    }
}

impl From<ModelError> for Fail {
    fn from(e: ModelError) -> Fail {
        Fail::Run(e.to_string())
    }
}

impl From<ftact_model::error::StoreError> for Fail {
    fn from(e: ftact_model::error::StoreError) -> Fail {
        Fail::Run(e.to_string())
    }
}

/// Writes `s` to stdout (flushed, so a closed pipe is seen here and not at exit).
pub fn print(s: &str) -> Result<(), Fail> {
    let mut out = std::io::stdout().lock();
    match out.write_all(s.as_bytes()).and_then(|()| out.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Err(Fail::Pipe),
        Err(e) => Err(Fail::Run(format!("writing to stdout: {e}"))),
    }
}

/// `println!` through [`print`]; evaluates to `Result<(), Fail>`.
#[macro_export]
macro_rules! outln {
    ($($t:tt)*) => {
        $crate::stdout::print(&format!("{}\n", format_args!($($t)*)))
    };
}
