//! Target `png`: the CLI's PNG path (`ftact run --image`, `ftact demo`): `src/png_io.rs` of the
//! binary crate, included here by path so the target decodes exactly as the CLI does, then the
//! demo's waypoint overlay drawn on the decoded frame.

use std::path::PathBuf;

use super::Outcome;

#[allow(dead_code)]
#[path = "../../src/png_io.rs"]
pub mod png_io;

fn file() -> &'static PathBuf {
    // one per thread, not per process: the stable replay (tests/fuzz_regressions.rs) runs this
    // body on two test threads at once, and a file rewritten under another thread's map is a SIGBUS
    thread_local!(static F: &'static PathBuf = Box::leak(Box::new(super::scratch_dir("png").join("frame.png"))));
    F.with(|p| *p)
}

/// Waypoints as the demo draws them (f32 [K, 6]), inside, on and outside the frame, and NaN:
/// the overlay clips, it never indexes outside the image. (Huge and infinite ones are
/// tests/fuzz_regressions.rs `draw_waypoints_far_outside`.)
pub const WAYPOINTS: [f32; 18] = [0.5, 0.5, 0.0, 0.0, 1.0, 1.0, -3.0, 7.0, -0.5, 1.5, f32::NAN, 0.3, 0.999, 0.001, 0.25, 0.75, 0.5, 0.5];

pub fn run(data: &[u8]) -> Outcome {
    let path = file();
    super::put(path, data);
    let o = ftact_runtime::engine::Options::default();
    let mut img = png_io::read_rgb(path, png_io::FrameLimit { width: o.max_frame_width, height: o.max_frame_height })?;
    let want = img.width.checked_mul(img.height).and_then(|n| n.checked_mul(3));
    assert_eq!(want, Some(img.data.len()), "{}x{} frame decoded into {} bytes", img.width, img.height, img.data.len());
    png_io::draw_waypoints(&mut img, &WAYPOINTS);
    Ok(())
}
