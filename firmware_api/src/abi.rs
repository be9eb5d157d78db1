//! The C ABI's types and values (DESIGN §4), as `include/ftact.h` declares them: the status,
//! backend, flag and pixel-format constants, the `#[repr(C)]` structs, and the frozen version-1
//! sizes that `struct_size` is checked against. Nothing here runs: the checks are `check.rs`,
//! the boundary `guard.rs`, the entry points `lib.rs`.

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
/// q8_0 models: f32 activations in every matmul (`quant.activations = f32`).
pub const FTACT_FLAG_EXACT_ACTIVATIONS: u32 = 1 << 1;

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

/// Version 1's size of a growable struct: the end of its last version-1 field, rounded up to
/// version 1's alignment (what `sizeof` gave a v1 caller). Frozen: a field appended later does
/// not raise the floor, so callers built against a 1.0 header keep working.
const fn v1_size(end_of_last_v1_field: usize, v1_align: usize) -> usize {
    end_of_last_v1_field.div_ceil(v1_align) * v1_align
}
/// pointers, size_t and u64 fields: the largest of their alignments
const WORD: usize = if std::mem::align_of::<u64>() > std::mem::align_of::<usize>() { std::mem::align_of::<u64>() } else { std::mem::align_of::<usize>() };
pub(crate) const OBSERVATION_V1_SIZE: usize = v1_size(std::mem::offset_of!(ftact_observation, ctrl_freq) + 4, WORD);
pub(crate) const STEP_OUTPUT_V1_SIZE: usize = v1_size(std::mem::offset_of!(ftact_step_output, act_ms) + 4, WORD);
pub(crate) const MODEL_INFO_V1_SIZE: usize = v1_size(std::mem::offset_of!(ftact_model_info, max_instruction_tokens) + 4, 4);
// Today every struct is exactly version 1, which is what lets `obs_ref`, `out_ref` and
// `ftact_info` make a reference to the whole struct once struct_size >= version 1's. Whoever
// appends a field makes these fail: read only the caller's struct_size bytes into a defaulted
// copy then (as `read_options` does) and write a new output field only when it lies within
// struct_size.
const _: () = assert!(OBSERVATION_V1_SIZE == std::mem::size_of::<ftact_observation>());
const _: () = assert!(STEP_OUTPUT_V1_SIZE == std::mem::size_of::<ftact_step_output>());
const _: () = assert!(MODEL_INFO_V1_SIZE == std::mem::size_of::<ftact_model_info>());
const _: () = assert!(FTACT_OPTIONS_V1_SIZE == std::mem::size_of::<ftact_options>());

pub(crate) fn size_of_u32<T>() -> u32 {
    u32::try_from(std::mem::size_of::<T>()).unwrap_or(u32::MAX)
}
