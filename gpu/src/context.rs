//! Device/context creation, uploads, writes, readback and submission ([`GpuContext`]); the op
//! constructors are added to it by `ops.rs`.
//!
//! # The GPU stack's stderr
//! ftact is a library inside a robot controller and writes nothing to stdout or stderr (DESIGN
//! §4), but the system's GPU stack does: on Linux the Vulkan loader runs Mesa's implicit layer
//! `VK_LAYER_MESA_device_select` inside `vkEnumeratePhysicalDevices` (wgpu's `request_adapter`),
//! and that layer connects to a Wayland display through libwayland-client, which prints
//! `error: XDG_RUNTIME_DIR is invalid or not set in the environment.` (twice, once per
//! enumeration call) when the variable is unset, as it is in a service or a container. Nothing
//! in wgpu removes it at the source: the layer is enabled by the loader, not by wgpu (no
//! `InstanceFlags` bit, no backend choice reaches it: it is the Vulkan backend itself), and the
//! only switches are environment variables (`NODEVICE_SELECT=1`, `VK_LOADER_LAYERS_DISABLE`)
//! that a library must not set in its host's process (setenv is not thread-safe). Validation
//! and debug messages, when a user turns them on (`WGPU_VALIDATION`, `WGPU_DEBUG`), go to the
//! `log` crate, not to stderr.
//!
//! So [`GpuContext::new`] captures file descriptor 2 while it creates the instance, the adapter
//! and the device ([`StderrCapture`]): fd 2 is pointed at a pipe that a thread drains, then
//! restored on every path (a guard restores it on drop, also when unwinding). What was captured
//! goes into the error when creation fails (`driver_output` of [`GpuError::NoAdapter`] and
//! [`GpuError::RequestDevice`]) and into [`AdapterReport::driver_messages`] on success; it is
//! never printed. The window is process-wide: for the few milliseconds of instance, adapter and
//! device creation (not the pipeline compilation after it), whatever any thread of the host
//! writes to fd 2 is captured with it (and dropped on success). Captures are serialised by a
//! process-wide mutex, so two contexts created at once never restore each other's fd 2.

use std::sync::atomic::{AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, Mutex};

use ftact_quant::WType;

use crate::block_on::block_on;
use crate::buffers::{GpuBuffer, GpuWeight, Readback};
use crate::error::GpuError;
use crate::kernels::{MATRIX_WTYPES, VECTOR_WTYPES};
use crate::op::Op;
use crate::pipelines::PipelineCache;

/// Captures what the process writes to file descriptor 2 until [`StderrCapture::finish`] (or
/// drop): see the module header. A thread drains the pipe, so however much a driver writes, its
/// write never blocks on a full pipe; at most [`StderrCapture::KEEP`] bytes are kept.
struct StderrCapture {
    /// the process's fd 2 as it was (restored by finish / drop); -1 once restored
    saved: libc::c_int,
    reader: Option<std::thread::JoinHandle<Vec<u8>>>,
    _lock: std::sync::MutexGuard<'static, ()>,
}

impl StderrCapture {
    /// Bytes of captured text kept for the error message.
    const KEEP: usize = 16 << 10;

    /// Starts capturing; None (nothing changed) where a pipe, a dup or the thread cannot be had,
    /// and the creation then simply runs uncaptured.
    fn start() -> Option<StderrCapture> {
        static LOCK: Mutex<()> = Mutex::new(());
        let lock = LOCK.lock().unwrap_or_else(|p| p.into_inner());
        let mut fds = [-1 as libc::c_int; 2];
        // SAFETY: plain fd syscalls on descriptors this function creates; fd 2 is only replaced
        // by dup2 (atomic) and restored by the guard.
        unsafe {
            // a host that closed fd 2 gets no capture (and pipe2 could otherwise hand out fd 2
            // itself as one of the pipe's ends)
            if libc::fcntl(2, libc::F_GETFD) < 0 {
                return None;
            }
            if libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) != 0 {
                return None;
            }
            let (rd, wr) = (fds[0], fds[1]);
            let close_both = || {
                libc::close(rd);
                libc::close(wr);
            };
            let saved = libc::fcntl(2, libc::F_DUPFD_CLOEXEC, 3);
            if saved < 0 {
                close_both();
                return None;
            }
            // the reader owns `rd` from here on (it closes it when it ends)
            let reader = std::thread::Builder::new().name("ftact-gpu-stderr".into()).spawn(move || {
                let mut kept = Vec::new();
                let mut buf = [0u8; 4096];
                loop {
                    let n = libc::read(rd, buf.as_mut_ptr().cast(), buf.len());
                    if n > 0 {
                        let n = usize::try_from(n).unwrap_or(0);
                        let room = Self::KEEP.saturating_sub(kept.len());
                        kept.extend_from_slice(&buf[..n.min(room)]);
                    } else if n < 0 && std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted {
                        continue;
                    } else {
                        break; // EOF: every write end is closed
                    }
                }
                libc::close(rd);
                kept
            });
            let Ok(reader) = reader else {
                close_both();
                libc::close(saved);
                return None;
            };
            if libc::dup2(wr, 2) < 0 {
                libc::close(wr); // EOF for the reader
                let _ = reader.join();
                libc::close(saved);
                return None;
            }
            libc::close(wr); // fd 2 is now the pipe's only write end
            Some(StderrCapture { saved, reader: Some(reader), _lock: lock })
        }
    }

    /// Points fd 2 back at the process's stderr (closing the pipe's write end).
    fn restore(&mut self) {
        if self.saved >= 0 {
            // SAFETY: `saved` is our duplicate of the original fd 2
            unsafe {
                while libc::dup2(self.saved, 2) < 0 && std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted {}
                libc::close(self.saved);
            }
            self.saved = -1;
        }
    }

    /// Restores fd 2 and returns what was written meanwhile (lossy UTF-8, trimmed).
    fn finish(mut self) -> String {
        self.restore();
        // EOF reaches the reader once fd 2 no longer holds the write end (a child process forked
        // by the host inside the window would keep it open: then the reader is left to finish
        // on its own rather than waited for)
        let text = match self.reader.take() {
            Some(r) if Self::wait_finished(&r) => r.join().unwrap_or_default(),
            _ => Vec::new(),
        };
        String::from_utf8_lossy(&text).trim().to_string()
    }

    /// Whether the reader ended within a second of fd 2's restore.
    fn wait_finished(r: &std::thread::JoinHandle<Vec<u8>>) -> bool {
        let t0 = std::time::Instant::now();
        while !r.is_finished() {
            if t0.elapsed() > std::time::Duration::from_secs(1) {
                return false;
            }
            std::thread::sleep(std::time::Duration::from_micros(200));
        }
        true
    }
}

impl Drop for StderrCapture {
    fn drop(&mut self) {
        self.restore();
    }
}

/// What the adapter is and offers (printed by the tests and the benchmark).
#[derive(Clone, Debug)]
pub struct AdapterReport {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    /// Features::SHADER_F16 (native f16 arithmetic; the kernels decode f16 with
    /// unpack2x16float and accumulate in f32 either way).
    pub shader_f16: bool,
    /// Features::SUBGROUP: the subgroup matvec is compiled and used.
    pub subgroup: bool,
    pub subgroup_min_size: u32,
    pub subgroup_max_size: u32,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    /// Number of compute pipelines compiled at creation.
    pub pipelines: usize,
    /// What the GPU stack wrote to stderr while the context was created (captured, never
    /// printed; see the module header). Empty on a quiet system.
    pub driver_messages: String,
}

impl std::fmt::Display for AdapterReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} ({}, {}, driver {}) SHADER_F16={} SUBGROUP={} (sizes {}..{}) max_storage_binding={} MiB max_buffer={} MiB, {} pipelines",
            self.name,
            self.backend,
            self.device_type,
            self.driver,
            self.shader_f16,
            self.subgroup,
            self.subgroup_min_size,
            self.subgroup_max_size,
            self.max_storage_buffer_binding_size >> 20,
            self.max_buffer_size >> 20,
            self.pipelines
        )
    }
}

/// The wgpu instance/adapter/device/queue plus every compute pipeline.
pub struct GpuContext {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    pub(crate) pipelines: PipelineCache,
    pub(crate) limits: wgpu::Limits,
    report: AdapterReport,
    /// First error the device reported outside an error scope (checked after each run).
    uncaptured: Arc<Mutex<Option<wgpu::Error>>>,
    /// Unique per context in the process; stamped into its buffers and ops, so that one of
    /// another context is refused (wgpu ids are per instance and would alias, or panic).
    pub(crate) id: u64,
}

impl GpuContext {
    /// Opens the best adapter of any native backend (Vulkan, Metal, DX12, GL; `WGPU_BACKEND`
    /// and the other wgpu environment variables apply), requests a device with every limit the
    /// adapter offers and the features SUBGROUP / SHADER_F16 where present, and compiles all
    /// pipelines. [`GpuError::NoAdapter`] when there is no adapter at all.
    pub fn new() -> Result<GpuContext, GpuError> {
        let capture = StderrCapture::start();
        let created = Self::create_device();
        let captured = capture.map(StderrCapture::finish).unwrap_or_default();
        let (adapter, device, queue, features, limits) = match created {
            Ok(c) => c,
            Err(GpuError::NoAdapter { backends, source, .. }) => return Err(GpuError::NoAdapter { backends, source, driver_output: captured }),
            Err(GpuError::RequestDevice { requested, source, .. }) => return Err(GpuError::RequestDevice { requested, source, driver_output: captured }),
            Err(e) => return Err(e),
        };
        let info = adapter.get_info();
        let uncaptured: Arc<Mutex<Option<wgpu::Error>>> = Arc::new(Mutex::new(None));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            let mut g = sink.lock().unwrap_or_else(|p| p.into_inner());
            if g.is_none() {
                *g = Some(e);
            }
        }));
        let subgroup = features.contains(wgpu::Features::SUBGROUP);
        let pipelines = PipelineCache::build(&device, subgroup)?;
        let report = AdapterReport {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            driver: format!("{} {}", info.driver, info.driver_info),
            shader_f16: features.contains(wgpu::Features::SHADER_F16),
            subgroup,
            subgroup_min_size: info.subgroup_min_size,
            subgroup_max_size: info.subgroup_max_size,
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            pipelines: pipelines.len(),
            driver_messages: captured,
        };
        static NEXT_ID: AtomicU64 = AtomicU64::new(1);
        Ok(GpuContext { device, queue, pipelines, limits, report, uncaptured, id: NEXT_ID.fetch_add(1, Ordering::Relaxed) })
    }

    /// Instance, adapter and device (inside the stderr capture of [`GpuContext::new`]).
    fn create_device() -> Result<(wgpu::Adapter, wgpu::Device, wgpu::Queue, wgpu::Features, wgpu::Limits), GpuError> {
        let desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        let backends = format!("{:?}", desc.backends);
        let instance = wgpu::Instance::new(desc);
        let adapter = block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| GpuError::NoAdapter { backends, source: Arc::new(e), driver_output: String::new() })?;
        let af = adapter.features();
        let wanted = wgpu::Features::SUBGROUP | wgpu::Features::SHADER_F16;
        let features = af & wanted;
        let limits = adapter.limits();
        let (device, queue) = block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ftact"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| GpuError::RequestDevice {
            requested: format!("features {features:?}, the adapter's limits"),
            source: Arc::new(e),
            driver_output: String::new(),
        })?;
        Ok((adapter, device, queue, features, limits))
    }

    pub fn report(&self) -> &AdapterReport {
        &self.report
    }

    pub fn has_subgroup(&self) -> bool {
        self.report.subgroup
    }

    fn check_size(&self, what: &str, bytes: u64) -> Result<(), GpuError> {
        let limit = self.limits.max_storage_buffer_binding_size.min(self.limits.max_buffer_size);
        if bytes > limit {
            return Err(GpuError::TooLarge { what: what.to_string(), bytes, limit });
        }
        Ok(())
    }

    fn storage(&self, label: &str, bytes: u64) -> Result<wgpu::Buffer, GpuError> {
        // +4 bytes of slack (the q8_0 decoder reads one word past a block), rounded to 16.
        let size = (bytes + 4).div_ceil(16) * 16;
        self.check_size(label, size)?;
        Ok(self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        }))
    }

    /// Writes `bytes` at byte 0 of `buf`, the last partial word zero-padded.
    fn write_bytes(&self, buf: &wgpu::Buffer, bytes: &[u8]) {
        let whole = bytes.len() / 4 * 4;
        if whole > 0 {
            self.queue.write_buffer(buf, 0, &bytes[..whole]);
        }
        if whole < bytes.len() {
            let mut tail = [0u8; 4];
            tail[..bytes.len() - whole].copy_from_slice(&bytes[whole..]);
            self.queue.write_buffer(buf, whole as u64, &tail);
        }
    }

    /// A zero-filled buffer of `len` f32 (or i32) elements (setup only).
    pub fn tensor(&self, label: &str, len: usize) -> Result<GpuBuffer, GpuError> {
        Ok(GpuBuffer { buf: self.storage(label, len as u64 * 4)?, len, ctx: self.id })
    }

    /// A buffer holding `data` (setup only).
    pub fn tensor_from(&self, label: &str, data: &[f32]) -> Result<GpuBuffer, GpuError> {
        let t = self.tensor(label, data.len())?;
        self.write(&t, data)?;
        Ok(t)
    }

    /// Uploads weights once: `bytes` are the raw little-endian bytes of a row-major
    /// [rows, cols] matrix of `wtype` (any alignment; padded to whole words on the device).
    /// [`GpuError::WeightType`] for a type no matmul kernel decodes.
    pub fn upload_weight(&self, label: &str, bytes: &[u8], wtype: WType, rows: usize, cols: usize) -> Result<GpuWeight, GpuError> {
        self.upload(label, "matrix", MATRIX_WTYPES, bytes, wtype, rows, cols)
    }

    /// Uploads a weight vector (norm weight, bias) of `len` elements; [`GpuError::WeightType`]
    /// for a type the vector kernels do not decode (q8_0: vectors are element formats).
    pub fn upload_vector(&self, label: &str, bytes: &[u8], wtype: WType, len: usize) -> Result<GpuWeight, GpuError> {
        self.upload(label, "vector", VECTOR_WTYPES, bytes, wtype, 1, len)
    }

    // the two uploads' checks in one place: label, use, the types the use supports, the data
    #[allow(clippy::too_many_arguments)]
    fn upload(
        &self,
        label: &str,
        what: &str,
        supported: &'static [WType],
        bytes: &[u8],
        wtype: WType,
        rows: usize,
        cols: usize,
    ) -> Result<GpuWeight, GpuError> {
        const OP: &str = "upload_weight";
        if !supported.contains(&wtype) {
            return Err(GpuError::WeightType { what: format!("`{label}` ({what})"), found: wtype, supported });
        }
        let expected = wtype.mat_bytes(rows, cols).ok_or_else(|| GpuError::shape(OP, format!("{label} size"), "< 2^64 bytes", format!("[{rows}, {cols}]")))?;
        if bytes.len() != expected {
            return Err(GpuError::shape(OP, format!("{label} bytes ({wtype} [{rows}, {cols}])"), expected.to_string(), bytes.len()));
        }
        let buf = self.storage(label, bytes.len() as u64)?;
        self.write_bytes(&buf, bytes);
        Ok(GpuWeight { buf, wtype, rows, cols, ctx: self.id })
    }

    /// Writes the first `data.len()` elements of `t` (a step's inputs). Queued: takes effect
    /// before the next submitted run.
    pub fn write(&self, t: &GpuBuffer, data: &[f32]) -> Result<(), GpuError> {
        self.write_words(t, bytemuck::cast_slice(data), "write")
    }

    /// [`GpuContext::write`] for i32 data (M-RoPE positions).
    pub fn write_i32(&self, t: &GpuBuffer, data: &[i32]) -> Result<(), GpuError> {
        self.write_words(t, bytemuck::cast_slice(data), "write_i32")
    }

    fn write_words(&self, t: &GpuBuffer, bytes: &[u8], op: &'static str) -> Result<(), GpuError> {
        self.check_owner(op, t)?;
        if bytes.len() / 4 > t.len {
            return Err(GpuError::shape(op, "elements", format!("<= {}", t.len), (bytes.len() / 4).to_string()));
        }
        if !bytes.is_empty() {
            self.queue.write_buffer(&t.buf, 0, bytes);
        }
        Ok(())
    }

    /// Plans the readback of `t`'s first `len` elements (setup only).
    pub fn readback(&self, t: &GpuBuffer, len: usize) -> Result<Readback, GpuError> {
        self.check_owner("readback", t)?;
        if len > t.len {
            return Err(GpuError::shape("readback", "elements", format!("<= {}", t.len), len));
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: (len.max(1) as u64 * 4).div_ceil(16) * 16,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        Ok(Readback { src: t.buf.clone(), staging, len, state: Arc::new(AtomicU8::new(Readback::PENDING)), ctx: self.id })
    }

    /// Records `ops` in order into one compute pass and submits once (no wait).
    pub fn run(&self, ops: &[&Op]) -> Result<(), GpuError> {
        self.run_and_read(ops, &mut [])
    }

    /// [`GpuContext::run`], then copies each readback's source to its staging buffer in the
    /// same submission, waits, and copies the values into the caller's slices
    /// (`out.len()` ≤ the readback's length).
    pub fn run_and_read(&self, ops: &[&Op], reads: &mut [(&Readback, &mut [f32])]) -> Result<(), GpuError> {
        self.submit(ops.iter().copied(), reads)
    }

    /// [`GpuContext::run`] over an owned op list (`&[Op]`), so a caller that keeps its planned
    /// ops in a `Vec<Op>` submits them without building a `Vec<&Op>` per run.
    pub fn run_list(&self, ops: &[Op]) -> Result<(), GpuError> {
        self.submit(ops.iter(), &mut [])
    }

    /// [`GpuContext::run_and_read`] over any sequence of ops (e.g. chained lists, a list
    /// repeated per sampler step), recorded in order into one pass, one submit; no allocation.
    pub fn run_iter_and_read<'o>(&self, ops: impl Iterator<Item = &'o Op> + Clone, reads: &mut [(&Readback, &mut [f32])]) -> Result<(), GpuError> {
        self.submit(ops, reads)
    }

    /// [`GpuContext::run_and_read`] over an owned op list (`&[Op]`).
    pub fn run_list_and_read(&self, ops: &[Op], reads: &mut [(&Readback, &mut [f32])]) -> Result<(), GpuError> {
        self.submit(ops.iter(), reads)
    }

    /// True when `op` was planned on this context.
    pub fn owns(&self, op: &Op) -> bool {
        op.ctx == self.id
    }

    /// Err unless `t` was created by this context.
    pub(crate) fn check_owner(&self, op: &'static str, t: &GpuBuffer) -> Result<(), GpuError> {
        if t.ctx != self.id {
            return Err(GpuError::shape(op, "buffer", "a buffer of this context", "a buffer of another context"));
        }
        Ok(())
    }

    fn submit<'o>(&self, ops: impl Iterator<Item = &'o Op> + Clone, reads: &mut [(&Readback, &mut [f32])]) -> Result<(), GpuError> {
        // An op planned on another context would be a device mismatch inside wgpu.
        if ops.clone().any(|op| !self.owns(op)) || reads.iter().any(|(rb, _)| rb.ctx != self.id) {
            return Err(GpuError::shape("run", "ops / readbacks", "ops and readbacks planned on this context", "one planned on another context"));
        }
        for (rb, out) in reads.iter() {
            if out.len() > rb.len {
                return Err(GpuError::shape("run_and_read", "output slice", format!("<= {}", rb.len), out.len().to_string()));
            }
        }
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("step") });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("step"), timestamp_writes: None });
            for op in ops {
                op.record(&mut pass);
            }
        }
        for (rb, out) in reads.iter() {
            if !out.is_empty() {
                enc.copy_buffer_to_buffer(&rb.src, 0, &rb.staging, 0, (out.len() as u64 * 4).div_ceil(4) * 4);
            }
        }
        self.queue.submit(Some(enc.finish()));
        if reads.is_empty() {
            return self.take_error("run");
        }
        for (rb, out) in reads.iter() {
            if out.is_empty() {
                continue;
            }
            rb.state.store(Readback::PENDING, Ordering::Release);
            let st = rb.state.clone();
            rb.staging.map_async(wgpu::MapMode::Read, ..(out.len() as u64 * 4), move |r| {
                st.store(if r.is_ok() { Readback::MAPPED } else { Readback::FAILED }, Ordering::Release)
            });
        }
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| GpuError::Device { during: "run_and_read (poll)", source: Arc::new(e) })?;
        self.take_error("run_and_read")?;
        for (rb, out) in reads.iter_mut() {
            if out.is_empty() {
                continue;
            }
            // When several threads share the device, another thread's poll may be the one
            // running our map callback; wait for it (bounded) instead of failing.
            let t0 = std::time::Instant::now();
            while rb.state.load(Ordering::Acquire) == Readback::PENDING && t0.elapsed() < std::time::Duration::from_secs(30) {
                std::thread::yield_now();
                let _ = self.device.poll(wgpu::PollType::Poll);
            }
            match rb.state.load(Ordering::Acquire) {
                Readback::MAPPED => {}
                Readback::FAILED => {
                    return Err(GpuError::Map { found: "a failed map (the map callback's error)".into(), source: Some(Arc::new(wgpu::BufferAsyncError)) })
                }
                _ => return Err(GpuError::Map { found: "it still pending 30 s after the wait".into(), source: None }),
            }
            {
                let view = rb
                    .staging
                    .get_mapped_range(..(out.len() as u64 * 4))
                    .map_err(|e| GpuError::Map { found: "a mapped buffer whose range cannot be viewed".into(), source: Some(Arc::new(e)) })?;
                out.copy_from_slice(bytemuck::cast_slice(&view[..out.len() * 4]));
            }
            rb.staging.unmap();
        }
        Ok(())
    }

    /// Waits until all submitted work has finished (benchmarks).
    pub fn wait(&self) -> Result<(), GpuError> {
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| GpuError::Device { during: "wait", source: Arc::new(e) })?;
        self.take_error("wait")
    }

    /// Convenience for tests and tools (allocates a staging buffer; not for a step).
    pub fn read(&self, t: &GpuBuffer) -> Result<Vec<f32>, GpuError> {
        let rb = self.readback(t, t.len)?;
        let mut out = vec![0.0f32; t.len];
        self.run_and_read(&[], &mut [(&rb, &mut out)])?;
        Ok(out)
    }

    fn take_error(&self, during: &'static str) -> Result<(), GpuError> {
        let mut g = self.uncaptured.lock().unwrap_or_else(|p| p.into_inner());
        match g.take() {
            Some(e) => Err(GpuError::Device { during, source: Arc::new(e) }),
            None => Ok(()),
        }
    }

    /// Runs `f` (which creates wgpu objects) inside a validation error scope.
    pub(crate) fn scoped<T>(&self, during: &'static str, f: impl FnOnce() -> T) -> Result<T, GpuError> {
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let v = f();
        match block_on(scope.pop()) {
            Some(e) => Err(GpuError::Device { during, source: Arc::new(e) }),
            None => Ok(v),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tests below look at fd 2 outside a capture: one at a time.
    static SERIAL: Mutex<()> = Mutex::new(());

    /// (device, inode) of what fd 2 refers to.
    fn fd2_identity() -> (u64, u64) {
        // SAFETY: fstat on fd 2 into a zeroed stat
        unsafe {
            let mut st: libc::stat = std::mem::zeroed();
            assert_eq!(libc::fstat(2, &mut st), 0);
            (st.st_dev, st.st_ino)
        }
    }

    fn write_fd2(bytes: &[u8]) {
        let mut done = 0;
        while done < bytes.len() {
            // SAFETY: writes from a live slice
            let n = unsafe { libc::write(2, bytes[done..].as_ptr().cast(), bytes.len() - done) };
            assert!(n > 0, "write to fd 2 failed");
            done += usize::try_from(n).unwrap();
        }
    }

    #[test]
    fn capture_takes_what_fd2_gets_and_restores_it() {
        let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
        let before = fd2_identity();
        for (i, n) in [0usize, 1, 100, 5000, 70_000, 1 << 20].into_iter().enumerate() {
            let c = StderrCapture::start().expect("pipe, dup and a thread are available here");
            assert_ne!(fd2_identity(), before, "fd 2 is not redirected");
            // more than a pipe holds (64 KiB): the reader thread keeps the writer from blocking
            let text: Vec<u8> = (0..n).map(|k| b'a' + ((k + i) % 26) as u8).collect();
            write_fd2(&text);
            let got = c.finish();
            assert_eq!(fd2_identity(), before, "fd 2 not restored after {n} bytes");
            let keep = n.min(StderrCapture::KEEP);
            assert_eq!(got.as_bytes(), &text[..keep], "{n} bytes written");
        }
    }

    #[test]
    fn a_dropped_capture_restores_fd2_also_when_unwinding() {
        let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
        let before = fd2_identity();
        let r = std::panic::catch_unwind(|| {
            let _c = StderrCapture::start().unwrap();
            write_fd2(b"lost on purpose\n");
            panic!("while capturing");
        });
        assert!(r.is_err());
        assert_eq!(fd2_identity(), before);
        drop(StderrCapture::start().unwrap());
        assert_eq!(fd2_identity(), before);
    }
}
