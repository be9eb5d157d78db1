//! The library writes nothing to stdout or stderr (DESIGN §4), also on FTACT_BACKEND_WGPU where
//! the GPU stack itself prints (Mesa's device-select layer: `XDG_RUNTIME_DIR` errors through
//! libwayland when the variable is unset; gpu/src/context.rs captures them). A child process
//! (this test binary, running `quiet_child`) opens a `tiny` engine through the C ABI with
//! XDG_RUNTIME_DIR removed, steps, fails a few calls on purpose and closes; its stderr must be
//! empty and its stdout only what the test harness and the child print themselves.

mod common;
use common::*;
use std::ffi::CString;
use std::process::Command;

use ftact::test_hooks::ftact_test_panic_plan;
use ftact::*;

fn child(model: &std::path::Path, backend: &str) -> (String, String) {
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "quiet_child", "--nocapture", "--test-threads=1"])
        .env("FTACT_QUIET_MODEL", model)
        .env("FTACT_QUIET_BACKEND", backend)
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("WAYLAND_DISPLAY")
        .output()
        .unwrap();
    let (so, se) = (String::from_utf8_lossy(&out.stdout).to_string(), String::from_utf8_lossy(&out.stderr).to_string());
    assert!(out.status.success(), "child ({backend}) failed ({}):\n{so}\n{se}", out.status);
    assert!(so.contains(&format!("quiet child ({backend}): stepped")), "the child did not run:\n{so}");
    (so, se)
}

#[test]
fn the_library_is_silent_on_the_cpu_backend() {
    let d = scratch("quiet-cpu");
    let m = tiny_model(&d.join("tiny"));
    let (_, se) = child(&m, "cpu");
    assert!(se.is_empty(), "the CPU engine wrote to stderr:\n{se}");
}

#[test]
fn the_library_is_silent_on_the_wgpu_backend() {
    if !gpu_available() {
        return;
    }
    let d = scratch("quiet-wgpu");
    let m = tiny_model(&d.join("tiny"));
    let (so, se) = child(&m, "wgpu");
    assert!(se.is_empty(), "the wgpu engine wrote to stderr:\n{se}");
    println!("{so}");
}

/// The child of the tests above (does nothing in a normal run): only stdout is written here.
#[test]
fn quiet_child() {
    let Some(model) = std::env::var_os("FTACT_QUIET_MODEL") else { return };
    let backend = std::env::var("FTACT_QUIET_BACKEND").unwrap();
    let dir = CString::new(model.into_encoded_bytes()).unwrap();
    unsafe {
        let mut o = std::mem::zeroed::<ftact_options>();
        ftact_options_init(&mut o);
        o.backend = if backend == "wgpu" { FTACT_BACKEND_WGPU } else { FTACT_BACKEND_CPU };
        o.plan_threads = 1;
        let mut e: *mut ftact_engine = std::ptr::null_mut();
        let st = ftact_open(dir.as_ptr(), &o, &mut e);
        assert_eq!(st, FTACT_OK, "{:?}", std::ffi::CStr::from_ptr(ftact_last_error(std::ptr::null())));
        let mut info = std::mem::zeroed::<ftact_model_info>();
        info.struct_size = std::mem::size_of::<ftact_model_info>() as u32;
        assert_eq!(ftact_info(e, &mut info), FTACT_OK);
        let (w, h) = (info.image_width, info.image_height);
        let px: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
        let img = ftact_image { data: px.as_ptr(), width: w, height: h, stride_bytes: 0, format: FTACT_PIXEL_RGB8 };
        let imgs = vec![img; info.n_images as usize];
        let state = vec![0.1f32; info.action_dim as usize];
        let obs = observation(&imgs, &state, 3);
        let mut wp = vec![0f32; info.spatial_tokens as usize * 6];
        let mut ac = vec![0f32; (info.horizon * info.action_dim) as usize];
        let mut out = step_output(&mut wp, &mut ac);
        let ids = [20i64, 21, 22];
        assert_eq!(ftact_set_instruction_ids(e, ids.as_ptr(), ids.len()), FTACT_OK);
        for _ in 0..2 {
            assert_eq!(ftact_step(e, &obs, &mut out), FTACT_OK);
            assert_eq!(ftact_act(e, &obs, &mut out), FTACT_OK);
        }
        // failures are explained through ftact_last_error, never printed
        let bad = ftact_observation { n_state: 1, ..obs };
        assert_eq!(ftact_act(e, &bad, &mut out), FTACT_E_INVALID_ARGUMENT);
        assert_eq!(ftact_test_panic_plan(e, c"vision".as_ptr()), FTACT_OK);
        assert_eq!(ftact_plan(e, &obs), FTACT_E_INTERNAL);
        let missing = CString::new("/nonexistent/ftact-model").unwrap();
        let mut e2: *mut ftact_engine = std::ptr::null_mut();
        assert_eq!(ftact_open(missing.as_ptr(), &o, &mut e2), FTACT_E_IO);
        ftact_close(e);
        println!("quiet child ({backend}): stepped, plan_seq {}", out.plan_seq);
    }
}
