//! The compiled header (as C and as C++) has DESIGN §4's values, and the Rust structs have the
//! header's sizes and field offsets; the shared library exports only ftact_* symbols and has
//! the versioned SONAME.

mod common;
use common::*;
use std::mem::{offset_of, size_of};
use std::process::Command;

use ftact::*;

fn expected() -> String {
    let mut s = String::new();
    let mut v = |n: &str, x: i64| s.push_str(&format!("{n} {x}\n"));
    // DESIGN §4, literally
    #[allow(clippy::identity_op)]
    v("FTACT_ABI_VERSION", (1 << 16) | 0);
    for (n, x) in [
        ("FTACT_OK", 0),
        ("FTACT_E_INVALID_ARGUMENT", -1),
        ("FTACT_E_IO", -2),
        ("FTACT_E_MODEL_FORMAT", -3),
        ("FTACT_E_UNSUPPORTED", -4),
        ("FTACT_E_BUFFER_TOO_SMALL", -5),
        ("FTACT_E_NOT_READY", -6),
        ("FTACT_E_BACKEND", -7),
        ("FTACT_E_NUMERIC", -8),
        ("FTACT_E_BUSY", -9),
        ("FTACT_E_INTERNAL", -99),
        ("FTACT_BACKEND_CPU", 0),
        ("FTACT_BACKEND_WGPU", 1),
        ("FTACT_FLAG_MLOCK", 1),
        ("FTACT_FLAG_EXACT_ACTIVATIONS", 2),
        ("FTACT_PIXEL_RGB8", 0),
        ("FTACT_PIXEL_BGR8", 1),
        ("FTACT_PIXEL_RGBA8", 2),
        ("FTACT_PIXEL_BGRA8", 3),
    ] {
        v(n, x);
    }
    macro_rules! st {
        ($t:ident: $($f:ident),*) => {{
            s.push_str(&format!("sizeof {} {}\n", stringify!($t), size_of::<$t>()));
            $(s.push_str(&format!("offsetof {}.{} {}\n", stringify!($t), stringify!($f), offset_of!($t, $f)));)*
        }};
    }
    st!(ftact_options: struct_size, backend, flags, plan_threads, act_threads, max_frame_width, max_frame_height, max_memory_mib, reserved);
    st!(ftact_image: data, width, height, stride_bytes, format);
    st!(ftact_observation: struct_size, images, n_images, state, n_state, action_mask, n_action_mask, noise, n_noise, seed, ctrl_freq);
    st!(ftact_step_output: struct_size, waypoints, waypoints_capacity, actions, actions_capacity, plan_seq, plan_age_ms, plan_ms, act_ms);
    st!(ftact_model_info: struct_size, image_height, image_width, n_images, spatial_tokens, latent_steps, horizon, action_dim, max_instruction_tokens);
    s
}

#[test]
fn header_values_and_layouts() {
    // version 1's layout: the memory limit took the first of its nine reserved words
    assert_eq!(offset_of!(ftact_options, max_memory_mib), 28);
    assert_eq!(offset_of!(ftact_options, reserved) + 8 * 4, FTACT_OPTIONS_V1_SIZE);
    assert_eq!(size_of::<ftact_options>(), FTACT_OPTIONS_V1_SIZE);
    // the Rust constants are DESIGN's values too
    assert_eq!(
        [
            FTACT_OK,
            FTACT_E_INVALID_ARGUMENT,
            FTACT_E_IO,
            FTACT_E_MODEL_FORMAT,
            FTACT_E_UNSUPPORTED,
            FTACT_E_BUFFER_TOO_SMALL,
            FTACT_E_NOT_READY,
            FTACT_E_BACKEND,
            FTACT_E_NUMERIC,
            FTACT_E_BUSY,
            FTACT_E_INTERNAL
        ],
        [0, -1, -2, -3, -4, -5, -6, -7, -8, -9, -99]
    );
    assert_eq!([FTACT_BACKEND_CPU, FTACT_BACKEND_WGPU, FTACT_FLAG_MLOCK, FTACT_FLAG_EXACT_ACTIVATIONS, FTACT_ABI_VERSION], [0, 1, 1, 2, 0x10000]);
    assert_eq!([FTACT_PIXEL_RGB8, FTACT_PIXEL_BGR8, FTACT_PIXEL_RGBA8, FTACT_PIXEL_BGRA8], [0, 1, 2, 3]);
    let d = scratch("layout");
    let want = expected();
    let src = crate_dir().join("tests/c/layout.c");
    let c = compile(std::slice::from_ref(&src), &d.join("layout_c"), false, &[]);
    assert_eq!(run(&mut Command::new(c)), want, "C");
    let cxx = d.join("layout_cxx");
    let inc = format!("-I{}", crate_dir().join("include").display());
    run(Command::new("g++").args(["-std=c++17", "-Wall", "-Wextra", "-Werror", "-x", "c++"]).arg(&src).arg(&inc).arg("-o").arg(&cxx));
    assert_eq!(run(&mut Command::new(cxx)), want, "C++");
}

#[test]
fn only_ftact_symbols_and_a_versioned_soname() {
    let so = build_dir().join("libftact.so");
    let syms = run(Command::new("nm").args(["-D", "--defined-only"]).arg(&so));
    let names: Vec<&str> = syms.lines().filter_map(|l| l.split_whitespace().nth(2)).collect();
    assert!(names.len() >= 11, "{syms}");
    for n in &names {
        assert!(n.starts_with("ftact_"), "libftact.so exports {n}");
    }
    for f in [
        "ftact_abi_version",
        "ftact_status_string",
        "ftact_options_init",
        "ftact_open",
        "ftact_close",
        "ftact_info",
        "ftact_set_instruction_ids",
        "ftact_plan",
        "ftact_act",
        "ftact_step",
        "ftact_last_error",
    ] {
        assert!(names.contains(&f), "{f} not exported");
    }
    let dy = run(Command::new("readelf").arg("-d").arg(&so));
    assert!(dy.contains("Library soname: [libftact.so.1]"), "{dy}");
    // the installed links: libftact.so -> libftact.so.1 -> libftact.so.1.0
    let lib = prefix().join("lib");
    assert_eq!(std::fs::read_link(lib.join("libftact.so")).unwrap().to_str(), Some("libftact.so.1"));
    assert_eq!(std::fs::read_link(lib.join("libftact.so.1")).unwrap().to_str(), Some("libftact.so.1.0"));
    let pc = std::fs::read_to_string(lib.join("pkgconfig/ftact.pc")).unwrap();
    assert!(pc.contains("Libs: -L${libdir} -lftact") && pc.contains("Libs.private: -l"), "{pc}");
}
