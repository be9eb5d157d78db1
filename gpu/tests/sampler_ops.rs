//! The action sampler's device ops (`sampler.wgsl`): the adaptor input cat(x, mask) is an exact
//! copy at edge shapes, each update kind applies its formula with its six coefficients in
//! place (vs the same formula in f64 here), and a refused configuration names its problem. The
//! scheduler update itself is checked against diffusers in float64 on every sampler case by the
//! root package's tests/sampler.rs (`device_sampler_matches_diffusers_step_for_step`).

mod common;

use common::{check, ctx, rand_vec};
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

/// The update of `sampler.wgsl` in f64 (x, h updated in place), with |terms| for the tolerance.
fn update(st: &SamplerStep, x: f64, m: f64, h: &mut f64) -> (f64, f64) {
    let c = st.c;
    let x0_eps = ((x - m) + c[1] * m) * c[0];
    match st.kind {
        0 | 1 => {
            let x0 = if st.eps { x0_eps } else { m };
            let mut xt = c[2] * x - c[3] * x0;
            let mut scale = (c[2] * x).abs() + (c[3] * x0).abs();
            if st.kind == 1 {
                xt -= c[4] * (x0 - *h);
                scale += (c[4] * (x0 - *h)).abs();
            }
            *h = x0;
            (xt, scale)
        }
        2 => {
            let (mut x0, e) = if st.eps { (x0_eps, m) } else { (m, (x - c[5] * m) * c[4]) };
            if st.clip {
                x0 = x0.clamp(-1.0, 1.0);
            }
            (c[2] * x0 + c[3] * e, (c[2] * x0).abs() + (c[3] * e).abs())
        }
        _ => (x + c[0] * m, x.abs() + (c[0] * m).abs()),
    }
}

#[test]
fn each_update_kind_uses_its_coefficients() {
    let Some(ctx) = ctx() else { return };
    let len = 300; // more than one workgroup
    let (x, m, h) = (rand_vec(1, len), rand_vec(2, len), rand_vec(3, len));
    let (xb, mb, hb) = (ctx.tensor("x", len).unwrap(), ctx.tensor_from("m", &m).unwrap(), ctx.tensor("h", len).unwrap());
    // six distinct coefficients, so a slot read from the wrong place changes the result
    let c = [1.7, 0.3, 0.9, 0.45, 0.21, 0.62];
    for kind in 0..4u32 {
        for (eps, clip) in [(false, false), (true, false), (false, true), (true, true)] {
            let st = SamplerStep { kind, eps, clip, c };
            let op = ctx.sampler_step_op(&xb, &mb, &hb, len, st).unwrap();
            ctx.write(&xb, &x).unwrap();
            ctx.write(&hb, &h).unwrap();
            ctx.run(&[&op]).unwrap();
            let (gx, gh) = (ctx.read(&xb).unwrap(), ctx.read(&hb).unwrap());
            let (mut want_x, mut want_h, mut scale) = (vec![0f32; len], vec![0f32; len], vec![0f32; len]);
            for i in 0..len {
                let mut hi = h[i] as f64;
                let (v, s) = update(&st, x[i] as f64, m[i] as f64, &mut hi);
                (want_x[i], want_h[i], scale[i]) = (v as f32, hi as f32, s as f32 + 1e-6);
            }
            let what = format!("kind {kind} eps {eps} clip {clip}");
            check(&what, &gx, &want_x, &scale, 1e-5);
            let hscale: Vec<f32> = want_h.iter().map(|v| v.abs() + 1e-6).collect();
            check(&format!("{what}: history"), &gh, &want_h, &hscale, 1e-5);
        }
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
