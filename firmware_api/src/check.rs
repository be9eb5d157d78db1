//! Argument checks: what only C can get wrong, checked before any Rust slice or reference is
//! made over the caller's memory. NULL pointers, alignment, `struct_size` against version 1's
//! frozen sizes, counts against the model's sizes and the caller's lengths (checked arithmetic),
//! overlapping buffers, the options' fields against their bounds, pixel formats, and the UTF-8
//! of an instruction text. Each refusal is a [`Fail`] of `FTACT_E_INVALID_ARGUMENT` naming the
//! argument (`obs->n_state`, `options->plan_threads`, ...), the value and the rule.

use std::sync::{MutexGuard, TryLockError};

use ftact_model::image::{Frame, PixelFormat};
use ftact_runtime::engine::{Backend, Observation, Options, MAX_FRAME_SIDE, MAX_THREADS};

use crate::abi::{
    ftact_image, ftact_observation, ftact_options, ftact_step_output, size_of_u32, FTACT_BACKEND_CPU, FTACT_BACKEND_WGPU, FTACT_E_BUSY,
    FTACT_FLAG_EXACT_ACTIVATIONS, FTACT_FLAG_MLOCK, FTACT_OPTIONS_V1_SIZE, OBSERVATION_V1_SIZE, STEP_OUTPUT_V1_SIZE,
};
use crate::ftact_engine;
use crate::guard::{invalid, Fail, R};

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
pub(crate) unsafe fn engine_options(options: *const ftact_options) -> R<Options> {
    let opt = unsafe { read_options(options)? };
    let backend = match opt.backend {
        FTACT_BACKEND_CPU => Backend::Cpu,
        FTACT_BACKEND_WGPU => Backend::Wgpu,
        b => return Err(invalid(format!("options->backend {b} is not a FTACT_BACKEND_* value (CPU 0, WGPU 1)"))),
    };
    if opt.flags & !(FTACT_FLAG_MLOCK | FTACT_FLAG_EXACT_ACTIVATIONS) != 0 {
        return Err(invalid(format!(
            "options->flags {:#x} has bits this library does not know (FTACT_FLAG_MLOCK = 1, FTACT_FLAG_EXACT_ACTIVATIONS = 2)",
            opt.flags
        )));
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
        exact_activations: opt.flags & FTACT_FLAG_EXACT_ACTIVATIONS != 0,
        backend,
        max_memory_bytes: u64::from(opt.max_memory_mib) << 20,
    };
    // the engine's own check too (the same bounds; the C names above are what a C caller reads)
    o.check()?;
    Ok(o)
}

pub(crate) unsafe fn engine_ref<'a>(e: *const ftact_engine) -> R<&'a ftact_engine> {
    if e.is_null() {
        return Err(invalid("engine is NULL"));
    }
    Ok(unsafe { &*e })
}

/// A struct pointer is aligned for its type (a reference to it is made only then).
pub(crate) fn aligned<T>(what: &str, p: *const T) -> R<()> {
    if !(p as usize).is_multiple_of(std::mem::align_of::<T>()) {
        return Err(invalid(format!("{what} is not aligned to {} bytes", std::mem::align_of::<T>())));
    }
    Ok(())
}

/// The struct at `p` (non-NULL, aligned, starting with its u32 struct_size) is at least
/// version 1's `need` bytes. Only struct_size is read, through the raw pointer: a reference to
/// the whole struct is made only after this, so a shorter struct is never claimed whole.
pub(crate) unsafe fn sized<T>(what: &str, p: *const T, need: usize) -> R<()> {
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
pub(crate) unsafe fn in_slice<'a, T>(what: &str, p: *const T, n: usize) -> R<Option<&'a [T]>> {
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
pub(crate) struct ActIn<'a> {
    state: &'a [f32],
    mask: Option<&'a [f32]>,
    noise: Option<&'a [f32]>,
    seed: u64,
    ctrl_freq: Option<f32>,
}

impl<'a> ActIn<'a> {
    /// The engine's observation of these act inputs and `images` (empty for an act).
    pub(crate) fn observation<'f>(&self, images: &'f [Frame<'f>]) -> Observation<'f>
    where
        'a: 'f,
    {
        Observation { images, state: self.state, action_mask: self.mask, noise: self.noise, seed: self.seed, ctrl_freq: self.ctrl_freq }
    }
}

pub(crate) unsafe fn obs_ref<'a>(o: *const ftact_observation) -> R<&'a ftact_observation> {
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
pub(crate) unsafe fn act_in<'a>(e: &ftact_engine, o: &ftact_observation) -> R<ActIn<'a>> {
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
pub(crate) struct Frames<'e>(pub(crate) MutexGuard<'e, Vec<Frame<'static>>>);

impl Drop for Frames<'_> {
    fn drop(&mut self) {
        self.0.clear();
    }
}

impl ftact_engine {
    /// The observation's frames, checked, in the engine's frame vector (held until dropped).
    pub(crate) unsafe fn frames(&self, o: &ftact_observation) -> R<Frames<'_>> {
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
pub(crate) unsafe fn outputs<'a>(e: &ftact_engine, out: &ftact_step_output, inputs: &[(usize, usize)]) -> R<(&'a mut [f32], &'a mut [f32])> {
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

pub(crate) unsafe fn out_ref<'a>(out: *mut ftact_step_output) -> R<&'a mut ftact_step_output> {
    if out.is_null() {
        return Err(invalid("out is NULL"));
    }
    aligned("out", out)?;
    unsafe { sized("ftact_step_output", out, STEP_OUTPUT_V1_SIZE)? };
    Ok(unsafe { &mut *out })
}

pub(crate) fn input_spans(a: &ActIn) -> [(usize, usize); 3] {
    let s = |x: Option<&[f32]>| x.map_or((0, 0), |v| span(v.as_ptr(), v.len()));
    [s(Some(a.state)), s(a.mask), s(a.noise)]
}

/// The message for text that is not UTF-8: the byte offset and the bytes at fault.
pub(crate) fn utf8_error(b: &[u8], err: std::str::Utf8Error) -> String {
    let at = err.valid_up_to();
    let n = err.error_len().unwrap_or(b.len() - at);
    let hex: Vec<String> = b[at..at + n].iter().map(|x| format!("{x:02x}")).collect();
    let hex = hex.join(" ");
    match err.error_len() {
        Some(_) => format!("the instruction is not valid UTF-8: the bytes [{hex}] at byte offset {at} are not a UTF-8 sequence"),
        None => format!("the instruction is not valid UTF-8: it ends inside a sequence, the bytes [{hex}] at byte offset {at}"),
    }
}
