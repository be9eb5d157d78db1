//! Test-only exports (cargo feature `test-hooks`; not in `ftact.h`, never in a release build):
//! park the next plan after a stage until released, or make it panic there (the engine calls the
//! stage hook after "vision", "prefill", "latents" and "spatial" on the planning thread), and read
//! the ids of the instruction text in force.

use std::ffi::{c_char, CStr};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use crate::abi::{FTACT_E_BUFFER_TOO_SMALL, FTACT_E_NOT_READY};
use crate::check::engine_ref;
use crate::ftact_engine;
use crate::guard::{guard, invalid, Fail, R};

#[derive(Default)]
struct State {
    park_at: Option<&'static str>,
    panic_at: Option<&'static str>,
    parked: bool,
    release: bool,
}

#[derive(Default)]
pub struct Hooks {
    armed: AtomicBool,
    st: Mutex<State>,
    cv: Condvar,
}

const STAGES: [&str; 4] = ["vision", "prefill", "latents", "spatial"];

fn lock(m: &Mutex<State>) -> std::sync::MutexGuard<'_, State> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Hooks {
    /// The engine's stage hook.
    pub fn stage(&self, name: &'static str) {
        if !self.armed.load(Ordering::Acquire) {
            return;
        }
        let mut s = lock(&self.st);
        if s.panic_at == Some(name) {
            s.panic_at = None;
            drop(s);
            panic!("test hook: panic requested at stage {name}");
        }
        if s.park_at == Some(name) {
            s.park_at = None;
            s.parked = true;
            self.cv.notify_all();
            while !s.release {
                s = self.cv.wait(s).unwrap_or_else(|p| p.into_inner());
            }
            s.release = false;
            s.parked = false;
            self.cv.notify_all();
        }
    }
}

unsafe fn stage_name(stage: *const c_char) -> R<&'static str> {
    if stage.is_null() {
        return Err(invalid("stage is NULL"));
    }
    let s = unsafe { CStr::from_ptr(stage) }.to_bytes();
    STAGES
        .iter()
        .copied()
        .find(|n| n.as_bytes() == s)
        .ok_or_else(|| invalid(format!("unknown stage {:?} (vision, prefill, latents, spatial)", String::from_utf8_lossy(s))))
}

/// The next plan (or step) on `engine` stops after `stage` until ftact_test_release.
#[no_mangle]
pub unsafe extern "C" fn ftact_test_park_plan(engine: *mut ftact_engine, stage: *const c_char) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        let n = unsafe { stage_name(stage)? };
        let mut s = lock(&e.hooks.st);
        s.park_at = Some(n);
        s.release = false;
        e.hooks.armed.store(true, Ordering::Release);
        Ok(())
    })
}

/// Waits until a plan is parked (FTACT_OK) or `timeout_ms` passed (FTACT_E_NOT_READY).
#[no_mangle]
pub unsafe extern "C" fn ftact_test_wait_parked(engine: *mut ftact_engine, timeout_ms: u32) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        let end = Instant::now() + Duration::from_millis(timeout_ms as u64);
        let mut s = lock(&e.hooks.st);
        while !s.parked {
            let now = Instant::now();
            if now >= end {
                return Err(Fail { status: FTACT_E_NOT_READY, msg: "no plan parked in time".into() });
            }
            s = e.hooks.cv.wait_timeout(s, end - now).unwrap_or_else(|p| p.into_inner()).0;
        }
        Ok(())
    })
}

/// Lets a parked plan go on.
#[no_mangle]
pub unsafe extern "C" fn ftact_test_release(engine: *mut ftact_engine) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        let mut s = lock(&e.hooks.st);
        s.release = true;
        s.park_at = None;
        e.hooks.cv.notify_all();
        Ok(())
    })
}

/// The next plan (or step) on `engine` panics after `stage` (to test FTACT_E_INTERNAL).
#[no_mangle]
pub unsafe extern "C" fn ftact_test_panic_plan(engine: *mut ftact_engine, stage: *const c_char) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        let n = unsafe { stage_name(stage)? };
        lock(&e.hooks.st).panic_at = Some(n);
        e.hooks.armed.store(true, Ordering::Release);
        Ok(())
    })
}

/// The token ids of the last successful ftact_set_instruction (`Engine::instruction_ids`; none
/// after ftact_set_instruction_ids): `*n` is their number, the ids go to `out` (NULL with
/// `cap` 0 asks for the number only; FTACT_E_BUFFER_TOO_SMALL when `cap` is smaller). Allocates.
#[no_mangle]
pub unsafe extern "C" fn ftact_test_instruction_ids(engine: *const ftact_engine, out: *mut i64, cap: usize, n: *mut usize) -> i32 {
    guard(|| {
        let e = unsafe { engine_ref(engine)? };
        if n.is_null() {
            return Err(invalid("n is NULL"));
        }
        let ids = e.eng.instruction_ids()?;
        unsafe { n.write(ids.len()) };
        if out.is_null() && cap == 0 {
            return Ok(());
        }
        if cap < ids.len() || out.is_null() {
            return Err(Fail { status: FTACT_E_BUFFER_TOO_SMALL, msg: format!("{} instruction ids, out holds {cap}", ids.len()) });
        }
        unsafe { std::ptr::copy_nonoverlapping(ids.as_ptr(), out, ids.len()) };
        Ok(())
    })
}
