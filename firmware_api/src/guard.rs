//! The boundary every entry point runs inside: a failure is a status and a message, a panic is
//! `FTACT_E_INTERNAL`, and neither reaches C as an unwind or as output.
//!
//! [`guard`] runs an entry point's body under `catch_unwind` with a panic hook that stays silent
//! inside ftact calls (DESIGN §4: the library writes nothing to stdout or stderr) and keeps the
//! panic's message; a [`Fail`] (status, message) becomes the return value and the calling
//! thread's last message, which [`last_error`] hands to `ftact_last_error`. [`status_of`] maps
//! each [`ModelError`] to its `FTACT_E_*` code.

use std::cell::{Cell, RefCell};
use std::ffi::{c_char, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Once;

use ftact_model::error::StoreError;
use ftact_model::ModelError;

use crate::abi::{
    FTACT_E_BACKEND, FTACT_E_BUFFER_TOO_SMALL, FTACT_E_BUSY, FTACT_E_INTERNAL, FTACT_E_INVALID_ARGUMENT, FTACT_E_IO, FTACT_E_MODEL_FORMAT, FTACT_E_NOT_READY,
    FTACT_E_NUMERIC, FTACT_E_UNSUPPORTED, FTACT_OK,
};

/// A refused or failed call: its `FTACT_E_*` status and the message `ftact_last_error` returns.
pub(crate) struct Fail {
    pub(crate) status: i32,
    pub(crate) msg: String,
}

/// What an entry point's body and every check return.
pub(crate) type R<T> = std::result::Result<T, Fail>;

/// A [`Fail`] of `FTACT_E_INVALID_ARGUMENT`.
pub(crate) fn invalid(msg: impl Into<String>) -> Fail {
    Fail { status: FTACT_E_INVALID_ARGUMENT, msg: msg.into() }
}

/// The status of a model error. What the file-format layer refuses comes as
/// [`ModelError::Store`]: an unreadable file is `FTACT_E_IO`, a malformed one (or a tensor
/// missing, of the wrong shape or dtype) `FTACT_E_MODEL_FORMAT`, as for the model's own variants.
fn status_of(e: &ModelError) -> i32 {
    match e {
        ModelError::Store(e) => match e {
            StoreError::Io { .. } | StoreError::NotRegular { .. } | StoreError::TooLarge { .. } | StoreError::File { .. } => FTACT_E_IO,
            StoreError::SafeTensors { .. }
            | StoreError::Json { .. }
            | StoreError::MissingTensor { .. }
            | StoreError::Shape { .. }
            | StoreError::DType { .. } => FTACT_E_MODEL_FORMAT,
            StoreError::Alloc { .. } | StoreError::Declaration { .. } => FTACT_E_INVALID_ARGUMENT,
        },
        ModelError::Io { .. } => FTACT_E_IO,
        ModelError::SafeTensors { .. } | ModelError::MissingTensor { .. } | ModelError::Shape { .. } | ModelError::DType { .. } | ModelError::Config { .. } => {
            FTACT_E_MODEL_FORMAT
        }
        ModelError::Input { .. } => FTACT_E_INVALID_ARGUMENT,
        ModelError::BufferTooSmall { .. } => FTACT_E_BUFFER_TOO_SMALL,
        ModelError::NotReady { .. } => FTACT_E_NOT_READY,
        ModelError::Busy { .. } => FTACT_E_BUSY,
        ModelError::Numeric { .. } => FTACT_E_NUMERIC,
        ModelError::Unsupported { .. } => FTACT_E_UNSUPPORTED,
        ModelError::Backend { .. } | ModelError::Device { .. } => FTACT_E_BACKEND,
    }
}

impl From<ModelError> for Fail {
    fn from(e: ModelError) -> Fail {
        Fail { status: status_of(&e), msg: e.to_string() }
    }
}

thread_local! {
    /// The calling thread's last failure message (None: no failure yet).
    static LAST: RefCell<Option<CString>> = const { RefCell::new(None) };
    /// Set while this thread is inside an ftact call: the panic hook stays silent then.
    static IN_CALL: Cell<bool> = const { Cell::new(false) };
    /// What the panic hook saw (message and location) for the call that is unwinding.
    static PANIC: RefCell<Option<String>> = const { RefCell::new(None) };
}

fn set_error(msg: &str) {
    let c = CString::new(msg.replace('\0', "\\0")).unwrap_or_default();
    let _ = LAST.try_with(|l| *l.borrow_mut() = Some(c));
}

static HOOK: Once = Once::new();

/// A panic inside an ftact call prints nothing (DESIGN §4: the library writes nothing to stdout
/// or stderr); its message goes to ftact_last_error. Panics elsewhere in the process (a Rust
/// host linking the rlib) still reach the previous hook.
fn install_panic_hook() {
    HOOK.call_once(|| {
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if IN_CALL.try_with(|c| c.get()).unwrap_or(false) {
                let _ = PANIC.try_with(|p| *p.borrow_mut() = Some(info.to_string()));
            } else {
                prev(info);
            }
        }));
    });
}

/// Runs one entry point: no panic escapes, a failure sets the thread's message.
pub(crate) fn guard(f: impl FnOnce() -> R<()>) -> i32 {
    install_panic_hook();
    let outer = IN_CALL.with(|c| c.replace(true));
    let r = catch_unwind(AssertUnwindSafe(f));
    IN_CALL.with(|c| c.set(outer));
    match r {
        Ok(Ok(())) => FTACT_OK,
        Ok(Err(e)) => {
            set_error(&e.msg);
            e.status
        }
        Err(payload) => {
            let seen = PANIC.try_with(|p| p.borrow_mut().take()).ok().flatten();
            let what = seen.unwrap_or_else(|| {
                payload
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| payload.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "a panic with no message".into())
            });
            // Dropping a panic payload may itself panic; keep it from unwinding into C.
            let _ = catch_unwind(AssertUnwindSafe(move || drop(payload)));
            set_error(&format!(
                "internal error (caught panic: {what}); the engine's state is rebuilt by the next call, \
                 which either succeeds or reports what is wrong"
            ));
            FTACT_E_INTERNAL
        }
    }
}

/// The calling thread's last failure message as ftact_last_error returns it ("" if none).
pub(crate) fn last_error() -> *const c_char {
    catch_unwind(|| LAST.try_with(|l| l.borrow().as_ref().map(|c| c.as_ptr())).ok().flatten()).ok().flatten().unwrap_or(c"".as_ptr())
}
