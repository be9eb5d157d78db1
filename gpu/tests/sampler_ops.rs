//! The action sampler's device ops (`sampler.wgsl`): the adaptor input cat(x, mask) is an exact
//! copy at edge shapes, and a refused configuration names its problem. The scheduler update
//! itself is checked against diffusers in float64 on every sampler case by the root package's
//! tests/sampler.rs (`device_sampler_matches_diffusers_step_for_step`).

mod common;

use common::{ctx, rand_vec};
use ftact_gpu::SamplerStep;

#[test]
fn adaptor_input_is_cat_of_sample_and_mask() {
    let Some(ctx) = ctx() else { return };
    for &(rows, a) in &[(1usize, 1usize), (3, 7), (64, 14), (65, 3), (300, 1)] {
        let x = rand_vec((rows * a) as u64, rows * a);
        let off = rows % 3; // the mask inside a longer buffer, as in the act's cat(state, mask)
        let mut mask = rand_vec(a as u64 + 99, off + a);
        let (xb, mb) = (ctx.tensor_from("x", &x).unwrap(), ctx.tensor_from("mask", &mask).unwrap());
        let db = ctx.tensor("dst", rows * 2 * a + 3).unwrap();
        ctx.write(&db, &vec![f32::NAN; rows * 2 * a + 3]).unwrap();
        let op = ctx.adaptor_in_op(&xb, &mb, off, &db, rows, a).unwrap();
        mask.drain(..off);
        ctx.run(&[&op]).unwrap();
        let got = ctx.read(&db).unwrap();
        for r in 0..rows {
            for c in 0..2 * a {
                let want = if c < a { x[r * a + c] } else { mask[c - a] };
                assert_eq!(got[r * 2 * a + c].to_bits(), want.to_bits(), "rows {rows} a {a}: [{r}, {c}]");
            }
        }
        assert!(got[rows * 2 * a..].iter().all(|v| v.is_nan()), "rows {rows} a {a}: wrote past the end");
    }
}

#[test]
fn bad_sampler_steps_are_refused() {
    let Some(ctx) = ctx() else { return };
    let (x, out, hist) = (ctx.tensor("x", 8).unwrap(), ctx.tensor("out", 8).unwrap(), ctx.tensor("hist", 8).unwrap());
    let ok = SamplerStep { kind: 0, eps: true, clip: false, c: [1.0, 0.0, 1.0, 0.5, 0.0, 0.0] };
    assert!(ctx.sampler_step_op(&x, &out, &hist, 8, ok).is_ok());
    let e = ctx.sampler_step_op(&x, &out, &hist, 8, SamplerStep { kind: 4, ..ok }).unwrap_err().to_string();
    assert!(e.contains("kind"), "{e}");
    let e = ctx.sampler_step_op(&x, &out, &hist, 8, SamplerStep { c: [f64::NAN; 6], ..ok }).unwrap_err().to_string();
    assert!(e.contains("finite"), "{e}");
    let e = ctx.sampler_step_op(&x, &out, &hist, 9, ok).unwrap_err().to_string();
    assert!(e.contains("x"), "{e}");
    let e = ctx.sampler_step_op(&x, &x, &hist, 8, ok).unwrap_err().to_string();
    assert!(e.contains("x and out"), "{e}");
    let e = ctx.adaptor_in_op(&x, &out, 0, &hist, 2, 4).unwrap_err().to_string();
    assert!(e.contains("dst"), "{e}");
    let e = ctx.adaptor_in_op(&x, &out, 5, &hist, 1, 4).unwrap_err().to_string();
    assert!(e.contains("mask"), "{e}");
}
