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
//!
//! The layers, one file each: `abi.rs` the C types and values (what the header declares),
//! `guard.rs` the panic-catching boundary, the `ModelError` → `FTACT_E_*` map and the thread's
//! last message, `check.rs` the argument checks, this file the entry points (and the opaque
//! `ftact_engine`); `test_hooks.rs` the test-only exports (feature `test-hooks`).

#![allow(non_camel_case_types)]
#![allow(clippy::missing_safety_doc)]

use std::ffi::{c_char, CStr};
use std::path::Path;
use std::sync::Mutex;

use ftact_model::image::Frame;
use ftact_runtime::engine::{Engine, Observation};

mod abi;
mod check;
mod guard;
#[cfg(feature = "test-hooks")]
pub mod test_hooks;

pub use abi::*;
use check::{act_in, aligned, engine_options, engine_ref, in_slice, input_spans, obs_ref, out_ref, outputs, sized, utf8_error};
use guard::{guard, invalid, last_error, Fail};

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
    last_error()
}
