//! ftact's C ABI (DESIGN §4): `libftact.so` / `libftact.a` and the header `include/ftact.h`
//! (generated from this file by the pinned cbindgen, see `cbindgen.toml`; `tests/header.rs`
//! fails when the committed header is stale).
//!
//! This layer checks everything only C can get wrong — NULL pointers, struct sizes, lengths given
//! as (pointer, count), pixel formats, the number of frames and instruction ids, the length and
//! UTF-8 of an instruction text, misaligned or overlapping buffers — and only then builds Rust
//! slices and calls [`Engine`], which checks the
//! rest (frame sizes, strides, finiteness, capacities, readiness, overlap of calls) and writes
//! outputs only on success. Every entry point runs inside `catch_unwind`: a panic is
//! `FTACT_E_INTERNAL` with the panic's message in `ftact_last_error`, and nothing is printed.
//!
//! Caller-given sizes are bounded before anything is built from them: `ftact_options` is read
//! only up to its `struct_size` (byte by byte; version 1's 64 bytes stay accepted, later fields
//! take their defaults), its counts are mapped without truncating casts and refused past
//! `MAX_THREADS` / `MAX_FRAME_SIDE` as `options->FIELD`; `n_state`, `n_action_mask`,
//! `n_noise`, `n_images` and the number of instruction ids are compared with the model's sizes,
//! the length of an instruction text with the most bytes `max_instruction_tokens` tokens can
//! cover, and a frame with the max frame size, before any slice is made over the caller's memory
//! (with checked arithmetic for stride x height). A stride itself is believed: the ABI carries
//! no buffer length.
//!
//! Nothing on the success path of `ftact_plan`, `ftact_act`, `ftact_step` or
//! `ftact_set_instruction` allocates: frames are gathered into a per-engine vector reserved at
//! open (the plan side is single-entrant), act passes no frames at all, an instruction text is
//! validated in place (`std::str::from_utf8`) and tokenized into buffers the engine sized at
//! open, and the error message (which allocates) is built only on failure.

#![allow(non_camel_case_types)]
#![allow(clippy::missing_safety_doc)]

use std::cell::{Cell, RefCell};
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::{Mutex, MutexGuard, Once, TryLockError};

use ftact_model::image::{Frame, PixelFormat};
use ftact_model::ModelError;
use ftact_runtime::engine::{Backend, Engine, Observation, Options, MAX_FRAME_SIDE, MAX_THREADS};

#[cfg(feature = "test-hooks")]
pub mod test_hooks;

// ---------------------------------------------------------------------------------------------
// Values. The header spells these as DESIGN §4 does (anonymous enums and the FTACT_ABI_VERSION
// macro, written verbatim by cbindgen.toml's `after_includes`); these Rust copies are excluded
// from the generated part and checked against the compiled header by tests/layout.rs.

/// major << 16 | minor. The major version changes only with an incompatible change (and with it
/// the SONAME, libftact.so.<major>); the minor version counts additions (a new function, a field
/// appended to a struct). 1.0 is DESIGN §4's list, which names `ftact_set_instruction` (so adding
/// it, before any release, completes 1.0 rather than making 1.1); the next addition is 1.1.
pub const FTACT_ABI_VERSION: u32 = 1 << 16;

pub const FTACT_OK: i32 = 0;
pub const FTACT_E_INVALID_ARGUMENT: i32 = -1;
pub const FTACT_E_IO: i32 = -2;
pub const FTACT_E_MODEL_FORMAT: i32 = -3;
pub const FTACT_E_UNSUPPORTED: i32 = -4;
pub const FTACT_E_BUFFER_TOO_SMALL: i32 = -5;
pub const FTACT_E_NOT_READY: i32 = -6;
pub const FTACT_E_BACKEND: i32 = -7;
pub const FTACT_E_NUMERIC: i32 = -8;
pub const FTACT_E_BUSY: i32 = -9;
pub const FTACT_E_INTERNAL: i32 = -99;

pub const FTACT_BACKEND_CPU: u32 = 0;
pub const FTACT_BACKEND_WGPU: u32 = 1;

pub const FTACT_FLAG_MLOCK: u32 = 1 << 0;

pub const FTACT_PIXEL_RGB8: u32 = 0;
pub const FTACT_PIXEL_BGR8: u32 = 1;
pub const FTACT_PIXEL_RGBA8: u32 = 2;
pub const FTACT_PIXEL_BGRA8: u32 = 3;

// ---------------------------------------------------------------------------------------------
// Structs (version 1 layouts; later versions only append fields).

/// Open options; initialise with ftact_options_init.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ftact_options {
    pub struct_size: u32,
    /// FTACT_BACKEND_*
    pub backend: u32,
    /// FTACT_FLAG_*
    pub flags: u32,
    /// 0: one per core
    pub plan_threads: u32,
    /// 0: act runs on the calling thread
    pub act_threads: u32,
    /// largest input frame; 0: 1920 x 1080
    pub max_frame_width: u32,
    pub max_frame_height: u32,
    /// scratch (activations, KV cache, frame and sampler buffers) the engine may allocate at
    /// open, in MiB; 0: half of physical memory. Version 1's first reserved word: a controller
    /// built against the version 1 header zeroes it (`ftact_options_init`) and gets the default.
    pub max_memory_mib: u32,
    pub reserved: [u32; 8],
}

/// sizeof(ftact_options) of version 1: the smallest `struct_size` accepted; fields past a
/// caller's `struct_size` take defaults. The size is unchanged since version 1 (the memory
/// limit took a reserved word) so that `ftact_options_init`, which cannot know the caller's
/// size, never writes past a struct compiled against an older header.
pub const FTACT_OPTIONS_V1_SIZE: usize = 64;

/// One camera frame.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ftact_image {
    pub data: *const u8,
    pub width: u32,
    pub height: u32,
    /// 0: tightly packed
    pub stride_bytes: u32,
    /// FTACT_PIXEL_*
    pub format: u32,
}

/// What one plan / act / step reads.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ftact_observation {
    pub struct_size: u32,
    /// read by plan
    pub images: *const ftact_image,
    pub n_images: usize,
    /// read by act: action_dim floats
    pub state: *const f32,
    pub n_state: usize,
    /// NULL/0: all ones
    pub action_mask: *const f32,
    pub n_action_mask: usize,
    /// NULL/0: drawn from seed
    pub noise: *const f32,
    pub n_noise: usize,
    pub seed: u64,
    /// 0: the model's default
    pub ctrl_freq: f32,
}

/// What act / step write.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct ftact_step_output {
    pub struct_size: u32,
    /// floats; needs spatial_tokens*6
    pub waypoints: *mut f32,
    pub waypoints_capacity: usize,
    /// floats; needs horizon*action_dim
    pub actions: *mut f32,
    pub actions_capacity: usize,
    /// which plan the actions used (1, 2, ...)
    pub plan_seq: u64,
    pub plan_age_ms: f32,
    pub plan_ms: f32,
    pub act_ms: f32,
}

/// The model's sizes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ftact_model_info {
    pub struct_size: u32,
    pub image_height: u32,
    pub image_width: u32,
    pub n_images: u32,
    pub spatial_tokens: u32,
    pub latent_steps: u32,
    pub horizon: u32,
    pub action_dim: u32,
    pub max_instruction_tokens: u32,
}

/// An open model (opaque).
pub struct ftact_engine {
    eng: Engine,
    info: ftact_model_info,
    /// the open option max_frame_width, max_frame_height
    max_frame: (usize, usize),
    /// the output sizes: spatial_tokens * 6, horizon * action_dim; action_dim
    k6: usize,
    ha: usize,
    ad: usize,
    /// max_instruction_tokens
    max_ids: usize,
    /// With a tokenizer.json: the most bytes an instruction text of max_instruction_tokens
    /// tokens can have (`Tokenizer::text_capacity`, what the engine's text buffers hold); a
    /// longer `len` is refused before the text is read. None: no tokenizer.json.
    text_bytes: Option<usize>,
    /// The model directory as given to ftact_open (for the message of a missing tokenizer.json).
    dir: Box<str>,
    /// Frames of the running plan / step, borrowed from the caller for the length of one call
    /// only (cleared before the lock is released, also on unwind); capacity n_images from open.
    frames: Mutex<Vec<Frame<'static>>>,
    #[cfg(feature = "test-hooks")]
    hooks: std::sync::Arc<test_hooks::Hooks>,
}

// ---------------------------------------------------------------------------------------------
// Errors, the thread-local message and the panic guard.

struct Fail {
    status: i32,
    msg: String,
}

type R<T> = std::result::Result<T, Fail>;

fn invalid(msg: impl Into<String>) -> Fail {
    Fail { status: FTACT_E_INVALID_ARGUMENT, msg: msg.into() }
}

fn status_of(e: &ModelError) -> i32 {
    match e {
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
        ModelError::Backend { .. } => FTACT_E_BACKEND,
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
fn guard(f: impl FnOnce() -> R<()>) -> i32 {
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

// ---------------------------------------------------------------------------------------------
// Argument checks that only C can get wrong.

/// The caller's options, reading only the bytes this library knows (version 1's 64, all of
/// them within any accepted `struct_size`), byte by byte: a controller built against the
/// version 1 header may pass a 4-aligned struct.
unsafe fn read_options(p: *const ftact_options) -> R<ftact_options> {
    let mut o = ftact_options { struct_size: size_of_u32::<ftact_options>(), ..Default::default() };
    if p.is_null() {
        return Ok(o);
    }
    // SAFETY: the caller passes at least the leading struct_size field; read unaligned.
    let size = unsafe { std::ptr::read_unaligned(p.cast::<u32>()) };
    check_size("ftact_options", size, FTACT_OPTIONS_V1_SIZE)?;
    // SAFETY: the caller's struct has at least version 1's 64 bytes (checked just above), which
    // is all of `o`; plain integers, every bit pattern is valid.
    unsafe { std::ptr::copy_nonoverlapping(p.cast::<u8>(), (&raw mut o).cast::<u8>(), FTACT_OPTIONS_V1_SIZE) };
    Ok(o)
}

/// `options->field` as a count of at most `max`: no truncating cast, and refused (naming the
/// field, the value and the bound) before the engine allocates anything sized by it.
fn bounded(field: &str, v: u32, max: usize) -> R<usize> {
    usize::try_from(v).ok().filter(|&n| n <= max).ok_or_else(|| invalid(format!("options->{field} is {v}, more than the bound {max}")))
}

/// The engine's options from the caller's (NULL: defaults), every field checked.
unsafe fn engine_options(options: *const ftact_options) -> R<Options> {
    let opt = unsafe { read_options(options)? };
    let backend = match opt.backend {
        FTACT_BACKEND_CPU => Backend::Cpu,
        FTACT_BACKEND_WGPU => Backend::Wgpu,
        b => return Err(invalid(format!("options->backend {b} is not a FTACT_BACKEND_* value (CPU 0, WGPU 1)"))),
    };
    if opt.flags & !FTACT_FLAG_MLOCK != 0 {
        return Err(invalid(format!("options->flags {:#x} has bits this library does not know (FTACT_FLAG_MLOCK = 1)", opt.flags)));
    }
    let frame = |field: &str, v: u32, default: usize| -> R<usize> {
        if v == 0 {
            Ok(default)
        } else {
            bounded(field, v, MAX_FRAME_SIDE)
        }
    };
    let o = Options {
        plan_threads: bounded("plan_threads", opt.plan_threads, MAX_THREADS)?,
        act_threads: bounded("act_threads", opt.act_threads, MAX_THREADS)?,
        max_frame_width: frame("max_frame_width", opt.max_frame_width, 1920)?,
        max_frame_height: frame("max_frame_height", opt.max_frame_height, 1080)?,
        mlock: opt.flags & FTACT_FLAG_MLOCK != 0,
        backend,
        max_memory_bytes: u64::from(opt.max_memory_mib) << 20,
    };
    // the engine's own check too (the same bounds; the C names above are what a C caller reads)
    o.check()?;
    Ok(o)
}

/// Version 1's size of a growable struct: the end of its last version-1 field, rounded up to
/// version 1's alignment (what `sizeof` gave a v1 caller). Frozen: a field appended later does
/// not raise the floor, so callers built against a 1.0 header keep working.
const fn v1_size(end_of_last_v1_field: usize, v1_align: usize) -> usize {
    end_of_last_v1_field.div_ceil(v1_align) * v1_align
}
/// pointers, size_t and u64 fields: the largest of their alignments
const WORD: usize = if std::mem::align_of::<u64>() > std::mem::align_of::<usize>() { std::mem::align_of::<u64>() } else { std::mem::align_of::<usize>() };
const OBSERVATION_V1_SIZE: usize = v1_size(std::mem::offset_of!(ftact_observation, ctrl_freq) + 4, WORD);
const STEP_OUTPUT_V1_SIZE: usize = v1_size(std::mem::offset_of!(ftact_step_output, act_ms) + 4, WORD);
const MODEL_INFO_V1_SIZE: usize = v1_size(std::mem::offset_of!(ftact_model_info, max_instruction_tokens) + 4, 4);
// Today every struct is exactly version 1, which is what lets `obs_ref`, `out_ref` and
// `ftact_info` make a reference to the whole struct once struct_size >= version 1's. Whoever
// appends a field makes these fail: read only the caller's struct_size bytes into a defaulted
// copy then (as `read_options` does) and write a new output field only when it lies within
// struct_size.
const _: () = assert!(OBSERVATION_V1_SIZE == std::mem::size_of::<ftact_observation>());
const _: () = assert!(STEP_OUTPUT_V1_SIZE == std::mem::size_of::<ftact_step_output>());
const _: () = assert!(MODEL_INFO_V1_SIZE == std::mem::size_of::<ftact_model_info>());
const _: () = assert!(FTACT_OPTIONS_V1_SIZE == std::mem::size_of::<ftact_options>());

fn size_of_u32<T>() -> u32 {
    u32::try_from(std::mem::size_of::<T>()).unwrap_or(u32::MAX)
}

unsafe fn engine_ref<'a>(e: *const ftact_engine) -> R<&'a ftact_engine> {
    if e.is_null() {
        return Err(invalid("engine is NULL"));
    }
    Ok(unsafe { &*e })
}

/// A struct pointer is aligned for its type (a reference to it is made only then).
fn aligned<T>(what: &str, p: *const T) -> R<()> {
    if !(p as usize).is_multiple_of(std::mem::align_of::<T>()) {
        return Err(invalid(format!("{what} is not aligned to {} bytes", std::mem::align_of::<T>())));
    }
    Ok(())
}

/// The struct at `p` (non-NULL, aligned, starting with its u32 struct_size) is at least
/// version 1's `need` bytes. Only struct_size is read, through the raw pointer: a reference to
/// the whole struct is made only after this, so a shorter struct is never claimed whole.
unsafe fn sized<T>(what: &str, p: *const T, need: usize) -> R<()> {
    // SAFETY: the caller passes at least the leading struct_size field, aligned (checked).
    check_size(what, unsafe { p.cast::<u32>().read() }, need)
}

fn check_size(what: &str, found: u32, need: usize) -> R<()> {
    if usize::try_from(found).unwrap_or(usize::MAX) < need {
        return Err(invalid(format!("{what}.struct_size is {found}, smaller than version 1's {need} (set it to sizeof({what}))")));
    }
    Ok(())
}

/// A read-only C array as a slice; None for n == 0.
unsafe fn in_slice<'a, T>(what: &str, p: *const T, n: usize) -> R<Option<&'a [T]>> {
    if n == 0 {
        return Ok(None);
    }
    if p.is_null() {
        return Err(invalid(format!("{what} is NULL but its count is {n}")));
    }
    if n > isize::MAX as usize / std::mem::size_of::<T>() {
        return Err(invalid(format!("{what}: count {n} is too large")));
    }
    if !(p as usize).is_multiple_of(std::mem::align_of::<T>()) {
        return Err(invalid(format!("{what} is not aligned to {} bytes", std::mem::align_of::<T>())));
    }
    Ok(Some(unsafe { std::slice::from_raw_parts(p, n) }))
}

/// Byte range of a C array.
fn span<T>(p: *const T, n: usize) -> (usize, usize) {
    let a = p as usize;
    (a, a.saturating_add(n.saturating_mul(std::mem::size_of::<T>())))
}

fn overlap(a: (usize, usize), b: (usize, usize)) -> bool {
    a.0 < a.1 && b.0 < b.1 && a.0 < b.1 && b.0 < a.1
}

/// The act inputs of an observation.
struct ActIn<'a> {
    state: &'a [f32],
    mask: Option<&'a [f32]>,
    noise: Option<&'a [f32]>,
    seed: u64,
    ctrl_freq: Option<f32>,
}

impl<'a> ActIn<'a> {
    /// The engine's observation of these act inputs and `images` (empty for an act).
    fn observation<'f>(&self, images: &'f [Frame<'f>]) -> Observation<'f>
    where
        'a: 'f,
    {
        Observation { images, state: self.state, action_mask: self.mask, noise: self.noise, seed: self.seed, ctrl_freq: self.ctrl_freq }
    }
}

unsafe fn obs_ref<'a>(o: *const ftact_observation) -> R<&'a ftact_observation> {
    if o.is_null() {
        return Err(invalid("obs is NULL"));
    }
    aligned("obs", o)?;
    unsafe { sized("ftact_observation", o, OBSERVATION_V1_SIZE)? };
    Ok(unsafe { &*o })
}

/// The act inputs of an observation. Their counts are checked against the model's sizes before
/// any slice is built (so no slice ever claims more than the model reads); a model without an
/// action model reads none of them.
unsafe fn act_in<'a>(e: &ftact_engine, o: &ftact_observation) -> R<ActIn<'a>> {
    let ctrl_freq = if o.ctrl_freq == 0.0 { None } else { Some(o.ctrl_freq) };
    if e.ha == 0 {
        return Ok(ActIn { state: &[], mask: None, noise: None, seed: o.seed, ctrl_freq });
    }
    let (ad, ha) = (e.ad, e.ha);
    if o.n_state != ad {
        return Err(invalid(format!("obs->n_state is {}: state has {} values, the model's action_dim is {ad}", o.n_state, o.n_state)));
    }
    if o.n_action_mask != 0 && o.n_action_mask != ad {
        return Err(invalid(format!(
            "obs->n_action_mask is {}: action_mask has {} values, the model's action_dim is {ad} (0: all ones)",
            o.n_action_mask, o.n_action_mask
        )));
    }
    if o.n_noise != 0 && o.n_noise != ha {
        return Err(invalid(format!(
            "obs->n_noise is {}: noise has {} values, needs horizon x action_dim = {ha} (0: drawn from the seed)",
            o.n_noise, o.n_noise
        )));
    }
    Ok(ActIn {
        state: unsafe { in_slice("obs->state", o.state, o.n_state)? }.unwrap_or(&[]),
        mask: unsafe { in_slice("obs->action_mask", o.action_mask, o.n_action_mask)? },
        noise: unsafe { in_slice("obs->noise", o.noise, o.n_noise)? },
        seed: o.seed,
        ctrl_freq,
    })
}

/// One C frame as an engine frame. Only what the engine cannot see is checked here (format,
/// NULL data, a byte length that overflows); sizes, stride and the max frame size are the
/// engine's checks, made before it reads a byte. A frame whose stride is smaller than a row,
/// that is empty, or that is larger than the max frame size (`max`: width, height) is passed
/// with no data so that the engine reports it: no slice is ever built over more bytes than a
/// frame the engine would accept.
unsafe fn frame<'a>(i: usize, im: &ftact_image, max: (usize, usize)) -> R<Frame<'a>> {
    let format = PixelFormat::from_u32(im.format)
        .ok_or_else(|| invalid(format!("frame {i}: unknown pixel format {} (FTACT_PIXEL_RGB8 0, BGR8 1, RGBA8 2, BGRA8 3)", im.format)))?;
    let too_large = || invalid(format!("frame {i}: {}x{} with stride {} is too large", im.width, im.height, im.stride_bytes));
    let usz = |v: u32| usize::try_from(v).map_err(|_| too_large());
    let (w, h, given_stride) = (usz(im.width)?, usz(im.height)?, usz(im.stride_bytes)?);
    let row = w.checked_mul(format.channels()).ok_or_else(too_large)?;
    let stride = if given_stride == 0 { row } else { given_stride };
    let len = if w == 0 || h == 0 || stride < row || w > max.0 || h > max.1 {
        0
    } else {
        stride.checked_mul(h - 1).and_then(|s| s.checked_add(row)).filter(|&n| n <= isize::MAX.unsigned_abs()).ok_or_else(too_large)?
    };
    let data: &[u8] = if len == 0 {
        &[]
    } else if im.data.is_null() {
        return Err(invalid(format!("frame {i}: data is NULL")));
    } else {
        unsafe { std::slice::from_raw_parts(im.data, len) }
    };
    Ok(Frame { data, width: w, height: h, stride: given_stride, format })
}

/// The engine's frame vector, filled from the observation; cleared when dropped.
struct Frames<'e>(MutexGuard<'e, Vec<Frame<'static>>>);

impl Drop for Frames<'_> {
    fn drop(&mut self) {
        self.0.clear();
    }
}

impl ftact_engine {
    unsafe fn frames(&self, o: &ftact_observation) -> R<Frames<'_>> {
        let n = usize::try_from(self.info.n_images).unwrap_or(usize::MAX);
        if o.n_images != n {
            return Err(invalid(format!("obs->n_images is {}, the model's template takes {n} images", o.n_images)));
        }
        let imgs = unsafe { in_slice("obs->images", o.images, o.n_images)? }.unwrap_or(&[]);
        let g = match self.frames.try_lock() {
            Ok(g) => g,
            Err(TryLockError::Poisoned(p)) => p.into_inner(),
            Err(TryLockError::WouldBlock) => return Err(Fail { status: FTACT_E_BUSY, msg: "busy: another plan or step is running on this engine".into() }),
        };
        let mut f = Frames(g);
        f.0.clear();
        for (i, im) in imgs.iter().enumerate() {
            let fr = unsafe { frame(i, im, self.max_frame)? };
            // SAFETY: the frames borrow the caller's buffers for this call only: `Frames` clears
            // the vector before the lock is released (also when unwinding), and the slice handed
            // to the engine is borrowed from the guard, so no frame outlives the call.
            f.0.push(unsafe { std::mem::transmute::<Frame<'_>, Frame<'static>>(fr) });
        }
        Ok(f)
    }
}

/// Output arrays of a step output; checked for NULL, alignment and overlap with each other and
/// with the inputs. Each slice is at most as long as needed (`need`), never longer than the
/// caller's capacity, so a too-small capacity still reaches the engine's size check.
unsafe fn outputs<'a>(e: &ftact_engine, out: &ftact_step_output, inputs: &[(usize, usize)]) -> R<(&'a mut [f32], &'a mut [f32])> {
    let (k6, ha) = (e.k6, e.ha);
    let one = |what: &str, p: *mut f32, cap: usize, need: usize| -> R<&'a mut [f32]> {
        if cap == 0 || need == 0 {
            return Ok(&mut []);
        }
        if p.is_null() {
            return Err(invalid(format!("out->{what} is NULL but out->{what}_capacity is {cap}")));
        }
        if !(p as usize).is_multiple_of(std::mem::align_of::<f32>()) {
            return Err(invalid(format!("out->{what} is not aligned to 4 bytes")));
        }
        let n = cap.min(need);
        let s = span(p, n);
        if inputs.iter().any(|&i| overlap(i, s)) {
            return Err(invalid(format!("out->{what} overlaps an input array")));
        }
        Ok(unsafe { std::slice::from_raw_parts_mut(p, n) })
    };
    let wp = one("waypoints", out.waypoints, out.waypoints_capacity, k6)?;
    let ac = one("actions", out.actions, out.actions_capacity, ha)?;
    if overlap(span(wp.as_ptr(), wp.len()), span(ac.as_ptr(), ac.len())) {
        return Err(invalid("out->waypoints and out->actions overlap"));
    }
    Ok((wp, ac))
}

unsafe fn out_ref<'a>(out: *mut ftact_step_output) -> R<&'a mut ftact_step_output> {
    if out.is_null() {
        return Err(invalid("out is NULL"));
    }
    aligned("out", out)?;
    unsafe { sized("ftact_step_output", out, STEP_OUTPUT_V1_SIZE)? };
    Ok(unsafe { &mut *out })
}

fn input_spans(a: &ActIn) -> [(usize, usize); 3] {
    let s = |x: Option<&[f32]>| x.map_or((0, 0), |v| span(v.as_ptr(), v.len()));
    [s(Some(a.state)), s(a.mask), s(a.noise)]
}

// ---------------------------------------------------------------------------------------------
// Entry points.

/// FTACT_ABI_VERSION of the library (major << 16 | minor).
#[no_mangle]
pub extern "C" fn ftact_abi_version() -> u32 {
    FTACT_ABI_VERSION
}

/// A static description of a status; never NULL, "unknown status" for unknown values.
#[no_mangle]
pub extern "C" fn ftact_status_string(status: i32) -> *const c_char {
    let s: &'static CStr = match status {
        FTACT_OK => c"ok",
        FTACT_E_INVALID_ARGUMENT => c"invalid argument",
        FTACT_E_IO => c"i/o error",
        FTACT_E_MODEL_FORMAT => c"malformed model",
        FTACT_E_UNSUPPORTED => c"unsupported",
        FTACT_E_BUFFER_TOO_SMALL => c"buffer too small",
        FTACT_E_NOT_READY => c"not ready",
        FTACT_E_BACKEND => c"backend not available",
        FTACT_E_NUMERIC => c"non-finite result",
        FTACT_E_BUSY => c"busy",
        FTACT_E_INTERNAL => c"internal error",
        _ => c"unknown status",
    };
    s.as_ptr()
}

/// Sets struct_size and the defaults: CPU backend, flags 0, all counts 0. NULL is ignored.
#[no_mangle]
pub unsafe extern "C" fn ftact_options_init(options: *mut ftact_options) {
    if !options.is_null() {
        // SAFETY: the caller passes a writable ftact_options (version 1 at least).
        unsafe { options.write_unaligned(ftact_options { struct_size: size_of_u32::<ftact_options>(), ..Default::default() }) };
    }
}

/// Opens a model directory. `options` NULL: defaults. `*out` is written only on success.
#[no_mangle]
pub unsafe extern "C" fn ftact_open(model_dir: *const c_char, options: *const ftact_options, out: *mut *mut ftact_engine) -> i32 {
    guard(|| {
        if out.is_null() {
            return Err(invalid("out is NULL"));
        }
        if model_dir.is_null() {
            return Err(invalid("model_dir is NULL"));
        }
        let o = unsafe { engine_options(options)? };
        let dir = unsafe { CStr::from_ptr(model_dir) }.to_str().map_err(|e| invalid(format!("model_dir is not valid UTF-8 ({e})")))?;
        #[allow(unused_mut)]
        let mut eng = Engine::open(Path::new(dir), &o)?;
        #[cfg(feature = "test-hooks")]
        let hooks = {
            let h = std::sync::Arc::new(test_hooks::Hooks::default());
            let hh = h.clone();
            eng.set_stage_hook(Some(Box::new(move |s| hh.stage(s))));
            h
        };
        let c = eng.config();
        let f = &c.ftact;
        // every size the C caller sees must fit its uint32_t field (the configuration's bounds
        // keep them far below; a model past them is refused rather than described wrongly)
        let u = |field: &str, v: usize| {
            u32::try_from(v).map_err(|_| Fail {
                status: FTACT_E_MODEL_FORMAT,
                msg: format!("the model's {field} {v} does not fit ftact_model_info's uint32_t (at most {})", u32::MAX),
            })
        };
        let (horizon, action_dim) = f.action.as_ref().map_or((0, 0), |a| (a.horizon, a.action_dim));
        let info = ftact_model_info {
            struct_size: size_of_u32::<ftact_model_info>(),
            image_height: u("image.height", f.image_height)?,
            image_width: u("image.width", f.image_width)?,
            n_images: u("number of images", c.n_images())?,
            spatial_tokens: u("plan.spatial_tokens", f.plan.spatial_tokens)?,
            latent_steps: u("plan.latent_steps", f.plan.latent_steps)?,
            horizon: u("action.horizon", horizon)?,
            action_dim: u("action.action_dim", action_dim)?,
            max_instruction_tokens: u("prompt.max_instruction_tokens", f.max_instruction_tokens)?,
        };
        let outputs_too_large = || Fail { status: FTACT_E_MODEL_FORMAT, msg: "the model's output sizes overflow".into() };
        let k6 = f.plan.spatial_tokens.checked_mul(6).ok_or_else(outputs_too_large)?;
        let ha = horizon.checked_mul(action_dim).ok_or_else(outputs_too_large)?;
        let frames = Mutex::new(Vec::with_capacity(c.n_images()));
        let max_ids = f.max_instruction_tokens;
        // the engine sized its text buffers for this at open (an overflow failed the open)
        let text_bytes = eng.tokenizer().map(|t| t.text_capacity(max_ids).unwrap_or(0).min(isize::MAX.unsigned_abs()));
        let e = Box::new(ftact_engine {
            eng,
            info,
            max_frame: (o.max_frame_width, o.max_frame_height),
            k6,
            ha,
            ad: action_dim,
            max_ids,
            text_bytes,
            dir: dir.into(),
            frames,
            #[cfg(feature = "test-hooks")]
            hooks,
        });
        unsafe { out.write(Box::into_raw(e)) };
        Ok(())
    })
}

/// Closes an engine; NULL is fine. No call may be running on it.
#[no_mangle]
pub unsafe extern "C" fn ftact_close(engine: *mut ftact_engine) {
    if engine.is_null() {
        return;
    }
    guard(|| {
        drop(unsafe { Box::from_raw(engine) });
        Ok(())
    });
}

/// The model's sizes; `*out` is written only on success.
#[no_mangle]
pub unsafe extern "C" fn ftact_info(engine: *const ftact_engine, out: *mut ftact_model_info) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        if out.is_null() {
            return Err(invalid("out is NULL"));
        }
        aligned("out", out)?;
        unsafe { sized("ftact_model_info", out, MODEL_INFO_V1_SIZE)? };
        let o = unsafe { &mut *out };
        *o = ftact_model_info { struct_size: o.struct_size, ..e.info };
        Ok(())
    })
}

/// Sets the instruction (token ids). `act` is NOT_READY until a plan for it has completed.
#[no_mangle]
pub unsafe extern "C" fn ftact_set_instruction_ids(engine: *mut ftact_engine, ids: *const i64, n: usize) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        let max = e.max_ids;
        if n > max {
            return Err(invalid(format!("too many instruction ids: {n}, the model takes at most {max} (max_instruction_tokens)")));
        }
        let ids = unsafe { in_slice("ids", ids, n)? }.unwrap_or(&[]);
        e.eng.set_instruction_ids(ids)?;
        Ok(())
    })
}

/// Sets the instruction as text, tokenized with the model directory's tokenizer.json: `len`
/// bytes of UTF-8 at `utf8`, not NUL-terminated (pass strlen(text), not sizeof: a NUL byte is
/// text, U+0000, a C0 control character tokenized like any other). The caller guarantees `len`
/// readable bytes at `utf8`; `utf8` may be NULL only with `len` 0. `len` is checked before
/// anything is read: one past the most bytes max_instruction_tokens tokens can cover is refused
/// from its value alone. FTACT_E_INVALID_ARGUMENT: NULL engine, NULL utf8 with len > 0, a len
/// past that bound, invalid UTF-8 (the message names the byte offset), an empty instruction,
/// text holding the text of a special or added token (`<|im_start|>`, `<tool_call>`, ...), more
/// than max_instruction_tokens tokens. FTACT_E_UNSUPPORTED: the model directory has no
/// tokenizer.json (give ids with ftact_set_instruction_ids). FTACT_E_BUSY: a plan or step is
/// running on the engine. On failure the previous instruction stays in force; on success, as
/// with ftact_set_instruction_ids, `act` is NOT_READY until a plan for the new instruction has
/// completed. Allocates nothing on success.
#[no_mangle]
pub unsafe extern "C" fn ftact_set_instruction(engine: *mut ftact_engine, utf8: *const c_char, len: usize) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        if utf8.is_null() && len > 0 {
            return Err(invalid(format!("utf8 is NULL but len is {len}")));
        }
        let Some(max) = e.text_bytes else {
            return Err(Fail {
                status: FTACT_E_UNSUPPORTED,
                msg: format!(
                    "the model directory {} has no tokenizer.json, so instructions must be given as token ids \
                     (ftact_set_instruction_ids); add the checkpoint's tokenizer.json to it to use text",
                    e.dir
                ),
            });
        };
        if len > max {
            return Err(invalid(format!(
                "len is {len}: an instruction of at most max_instruction_tokens = {} tokens has at most {max} bytes \
                 (the text was not read)",
                e.max_ids
            )));
        }
        // SAFETY: non-NULL (checked above when len > 0) and, as documented, len readable bytes;
        // len <= max <= isize::MAX
        let bytes: &[u8] = if len == 0 { &[] } else { unsafe { std::slice::from_raw_parts(utf8.cast::<u8>(), len) } };
        let text = std::str::from_utf8(bytes).map_err(|err| invalid(utf8_error(bytes, err)))?;
        e.eng.set_instruction(text)?;
        Ok(())
    })
}

/// The message for text that is not UTF-8: the byte offset and the bytes at fault.
fn utf8_error(b: &[u8], err: std::str::Utf8Error) -> String {
    let at = err.valid_up_to();
    let n = err.error_len().unwrap_or(b.len() - at);
    let hex: Vec<String> = b[at..at + n].iter().map(|x| format!("{x:02x}")).collect();
    let hex = hex.join(" ");
    match err.error_len() {
        Some(_) => format!("the instruction is not valid UTF-8: the bytes [{hex}] at byte offset {at} are not a UTF-8 sequence"),
        None => format!("the instruction is not valid UTF-8: it ends inside a sequence, the bytes [{hex}] at byte offset {at}"),
    }
}

/// Vision + VLM + plan on the observation's frames; publishes the plan for act.
#[no_mangle]
pub unsafe extern "C" fn ftact_plan(engine: *mut ftact_engine, obs: *const ftact_observation) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        let o = unsafe { obs_ref(obs)? };
        let f = unsafe { e.frames(o)? };
        let obs = Observation { images: &f.0, state: &[], action_mask: None, noise: None, seed: o.seed, ctrl_freq: None };
        e.eng.plan(&obs)?;
        Ok(())
    })
}

fn write_info(out: &mut ftact_step_output, i: &ftact_runtime::engine::ActInfo) {
    out.plan_seq = i.plan_seq;
    out.plan_age_ms = i.plan_age_ms;
    out.plan_ms = i.plan_ms;
    out.act_ms = i.act_ms;
}

/// Samples an action chunk on the newest completed plan (wait-free hand-off; allocates nothing).
#[no_mangle]
pub unsafe extern "C" fn ftact_act(engine: *mut ftact_engine, obs: *const ftact_observation, out: *mut ftact_step_output) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        let o = unsafe { obs_ref(obs)? };
        let out = unsafe { out_ref(out)? };
        let a = unsafe { act_in(e, o)? };
        let (wp, ac) = unsafe { outputs(e, out, &input_spans(&a))? };
        let info = e.eng.act(&a.observation(&[]), wp, ac)?;
        write_info(out, &info);
        Ok(())
    })
}

/// Plan, then act on that plan; every argument is checked first, and on failure the published
/// plan is unchanged.
#[no_mangle]
pub unsafe extern "C" fn ftact_step(engine: *mut ftact_engine, obs: *const ftact_observation, out: *mut ftact_step_output) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        let o = unsafe { obs_ref(obs)? };
        let out = unsafe { out_ref(out)? };
        let a = unsafe { act_in(e, o)? };
        let (wp, ac) = unsafe { outputs(e, out, &input_spans(&a))? };
        let f = unsafe { e.frames(o)? };
        let info = e.eng.step(&a.observation(&f.0), wp, ac)?;
        drop(f);
        write_info(out, &info);
        Ok(())
    })
}

/// The calling thread's last failure message (UTF-8, owned by the library, valid until this
/// thread's next ftact call; "" if none; never NULL). `engine` may be NULL.
#[no_mangle]
pub extern "C" fn ftact_last_error(engine: *const ftact_engine) -> *const c_char {
    let _ = engine;
    catch_unwind(|| LAST.try_with(|l| l.borrow().as_ref().map(|c| c.as_ptr())).ok().flatten()).ok().flatten().unwrap_or(c"".as_ptr())
}
