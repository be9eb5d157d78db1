//! Persistent worker thread pool (fork-join over a task index range).
//!
//! Workers are spawned once in [`ThreadPool::new`]; [`ThreadPool::run`] publishes a borrowed
//! closure, every thread (the caller included, as thread 0) pulls task indices from one atomic
//! counter, and `run` returns only after every worker has left the job — which is what makes
//! lending a non-`'static` closure to the workers sound. `run` allocates nothing: the job is a
//! fat pointer in a pre-existing slot, the hand-off is an atomic generation counter (workers spin
//! briefly, then sleep on a condvar), completion is an atomic countdown.
//! The design follows the usual OpenMP-style "parallel for with dynamic schedule".

use std::any::Any;
use std::cell::UnsafeCell;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;

/// How many times a waiting thread polls before it blocks. A matmul call in decode lasts tens
/// of microseconds, so sleeping between consecutive calls would cost more than the call; the
/// bound keeps idle pools from burning a core for long.
const SPIN: u32 = 4000;

type Job = *const (dyn Fn(usize, usize) + Sync + 'static);

struct Slot {
    f: Option<Job>,
    n_tasks: usize,
}

struct Shared {
    /// Bumped (under `state`) for each job; workers compare it with the last one they ran.
    gen: AtomicU64,
    shutdown: AtomicBool,
    /// Sleeping side of the hand-off: workers wait here when spinning found nothing.
    state: Mutex<()>,
    wake: Condvar,
    /// The current job. Written only by `run` while no worker is inside a job (all have
    /// decremented `pending`), read by workers after they observed the new `gen` (Acquire).
    slot: UnsafeCell<Slot>,
    next: AtomicUsize,
    /// Workers that have not yet finished the current job.
    pending: AtomicUsize,
    done_lock: Mutex<()>,
    done: Condvar,
    panicked: AtomicBool,
    /// First panic payload of the current job, re-raised on the caller of `run`.
    payload: Mutex<Option<Box<dyn Any + Send>>>,
}

// SAFETY: `slot` is the only non-Sync field; its accesses are ordered by `gen` (publish,
// Release/Acquire) and `pending` (retire, AcqRel), see the field comment.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A poisoned lock only means a thread panicked while holding it; the guarded data is `()`
    // or an Option we overwrite, so continuing is fine.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Shared {
    /// Pull tasks until none are left (or one panicked), as thread `thread`.
    fn work(&self, thread: usize) {
        // SAFETY: see `slot`; the job pointer stays valid until `run` has seen pending == 0.
        let (f, n_tasks) = unsafe {
            let s = &*self.slot.get();
            (s.f, s.n_tasks)
        };
        let Some(f) = f else { return };
        // SAFETY: `run` keeps the closure alive until this job is retired.
        let f = unsafe { &*f };
        loop {
            let t = self.next.fetch_add(1, Ordering::Relaxed);
            if t >= n_tasks || self.panicked.load(Ordering::Relaxed) {
                break;
            }
            if let Err(p) = catch_unwind(AssertUnwindSafe(|| f(t, thread))) {
                self.panicked.store(true, Ordering::Relaxed);
                let mut slot = lock(&self.payload);
                if slot.is_none() {
                    *slot = Some(p);
                }
            }
        }
    }
}

/// Persistent worker threads created once; `run` allocates nothing. `n_threads == 1` runs
/// inline on the caller.
pub struct ThreadPool {
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    n_threads: usize,
    /// Serializes concurrent `run` calls from different threads (the slot holds one job).
    /// Calling `run` from inside a task of the same pool would deadlock: don't.
    run_lock: Mutex<()>,
}

impl ThreadPool {
    /// `n_threads == 0` => `std::thread::available_parallelism()`.
    pub fn new(n_threads: usize) -> ThreadPool {
        let n_threads = if n_threads == 0 { std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1) } else { n_threads };
        let shared = Arc::new(Shared {
            gen: AtomicU64::new(0),
            shutdown: AtomicBool::new(false),
            state: Mutex::new(()),
            wake: Condvar::new(),
            slot: UnsafeCell::new(Slot { f: None, n_tasks: 0 }),
            next: AtomicUsize::new(0),
            pending: AtomicUsize::new(0),
            done_lock: Mutex::new(()),
            done: Condvar::new(),
            panicked: AtomicBool::new(false),
            payload: Mutex::new(None),
        });
        let mut workers = Vec::with_capacity(n_threads.saturating_sub(1));
        for id in 1..n_threads {
            let sh = Arc::clone(&shared);
            let spawned = std::thread::Builder::new().name(format!("ftact-pool-{id}")).spawn(move || worker(&sh, id));
            match spawned {
                Ok(h) => workers.push(h),
                // Could not spawn (resource limits): run with the threads we have; thread
                // indices stay dense because ids are assigned in order.
                Err(_) => break,
            }
        }
        let n_threads = workers.len() + 1;
        ThreadPool { shared, workers, n_threads, run_lock: Mutex::new(()) }
    }

    pub fn n_threads(&self) -> usize {
        self.n_threads
    }

    /// Calls `f(task, thread)` for every task in `0..n_tasks`, spread over the threads (the
    /// caller participates as thread 0); returns when all are done. `thread < n_threads()`.
    /// If a task panics, remaining tasks may be skipped, and the first panic is re-raised here
    /// after every thread has stopped using `f`.
    pub fn run(&self, n_tasks: usize, f: &(dyn Fn(usize, usize) + Sync)) {
        if n_tasks == 0 {
            return;
        }
        if self.workers.is_empty() || n_tasks == 1 {
            for t in 0..n_tasks {
                f(t, 0);
            }
            return;
        }
        let _serial = lock(&self.run_lock);
        let sh = &*self.shared;
        // SAFETY: the lifetime is erased only for the duration of this call: we do not return
        // (nor unwind: panics are caught) before `pending` is back to 0, after which no worker
        // touches the pointer again.
        let job: Job = unsafe { std::mem::transmute::<&(dyn Fn(usize, usize) + Sync), &'static (dyn Fn(usize, usize) + Sync)>(f) };
        // SAFETY: no worker is inside a job (previous run waited for pending == 0).
        unsafe {
            *sh.slot.get() = Slot { f: Some(job), n_tasks };
        }
        sh.next.store(0, Ordering::Relaxed);
        sh.panicked.store(false, Ordering::Relaxed);
        sh.pending.store(self.workers.len(), Ordering::Relaxed);
        {
            let _g = lock(&sh.state);
            // Release: publishes slot/next/pending to workers that Acquire the new gen.
            sh.gen.fetch_add(1, Ordering::Release);
        }
        sh.wake.notify_all();

        sh.work(0);

        // Wait for every worker to retire the job.
        let mut spins = 0;
        while sh.pending.load(Ordering::Acquire) != 0 && spins < SPIN {
            std::hint::spin_loop();
            spins += 1;
        }
        if sh.pending.load(Ordering::Acquire) != 0 {
            let mut g = lock(&sh.done_lock);
            while sh.pending.load(Ordering::Acquire) != 0 {
                g = sh.done.wait(g).unwrap_or_else(|e| e.into_inner());
            }
        }
        // SAFETY: all workers are out of the job; drop the dangling-to-be pointer.
        unsafe {
            (*sh.slot.get()).f = None;
        }
        if sh.panicked.load(Ordering::Relaxed) {
            if let Some(p) = lock(&sh.payload).take() {
                drop(_serial);
                resume_unwind(p);
            }
        }
    }
}

fn worker(sh: &Shared, id: usize) {
    let mut seen = 0u64;
    loop {
        let mut spins = 0;
        loop {
            if sh.shutdown.load(Ordering::Acquire) {
                return;
            }
            if sh.gen.load(Ordering::Acquire) != seen {
                break;
            }
            if spins < SPIN {
                spins += 1;
                std::hint::spin_loop();
                continue;
            }
            let mut g = lock(&sh.state);
            // `gen` only changes while `state` is held, so checking it here cannot miss a wake.
            while sh.gen.load(Ordering::Acquire) == seen && !sh.shutdown.load(Ordering::Acquire) {
                g = sh.wake.wait(g).unwrap_or_else(|e| e.into_inner());
            }
        }
        seen = sh.gen.load(Ordering::Acquire);
        sh.work(id);
        if sh.pending.fetch_sub(1, Ordering::AcqRel) == 1 {
            // Taking the lock orders this notify after the caller's check-then-wait.
            let _g = lock(&sh.done_lock);
            sh.done.notify_all();
        }
    }
}

impl Drop for ThreadPool {
    fn drop(&mut self) {
        {
            let _g = lock(&self.shared.state);
            self.shared.shutdown.store(true, Ordering::Release);
        }
        self.shared.wake.notify_all();
        for h in self.workers.drain(..) {
            let _ = h.join();
        }
    }
}
