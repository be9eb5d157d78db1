// The action sampler on the device (issue 7): the diffusers scheduler update of one step and the
// adaptor input, so that a whole act is one submission. One thread per element; dispatch
// (min(g, 65535), ceil(g / 65535)) groups of 256 for g = ceil(len / 256).
//
// sampler_step (x = the sample [len], m = the model output [len], h = the dpmsolver++ history:
// the previous step's x0 prediction [len]), coefficients c[0..6] per planned step (f32, rounded
// from the f64 values of ftact_model::sampler::Sampler, which runs these formulas in f64):
//   kind 0 dpmsolver++ first order, 1 second order (midpoint with the history), c = [1/α_s0,
//     1 − σ_s0, a, b, ½·b/r0]: x0 = eps ? ((x − m) + c1·m)·c0 : m;
//     x = c2·x − c3·x0 [− c4·(x0 − h)]; h = x0
//   kind 2 ddim (eta 0), c = [1/√ᾱ, 1 − √(1−ᾱ), √ᾱ_prev, √(1−ᾱ_prev−σ²), 1/√(1−ᾱ), √ᾱ]:
//     (x0, e) = eps ? (((x − m) + c1·m)·c0, m) : (m, (x − c5·m)·c4); clip: x0 = clamp(x0, −1, 1);
//     x = c2·x0 + c3·e
//   kind 3 flow_euler, c = [dt]: x = x + c0·m
// flags: bit 0 epsilon prediction, bit 1 clip_sample.
// x − σ·m is evaluated as (x − m) + (1 − σ)·m: near the noise end σ → 1 and x ≈ σ·m, where
// x − σ·m cancels catastrophically in f32 (2.6e-4 off the float64 reference in the near-noise
// cases of tests/sampler.rs), while x − m is then exact (Sterbenz) and (1 − σ)·m is small.
//
// adaptor_in: dst[r, :] = cat(x[r, :], mask) for r < rows (dst [rows, 2a]); the mask is read at
// mask_off (the act's cat(state, mask) input holds it).
// One section per entry point (each with its parameter block); the text before them is shared.
fn idx(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

//@section step
struct Params { len: u32, kind: u32, flags: u32, pad: u32, c: array<vec4<f32>, 2> }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read_write> x: array<f32>;
@group(0) @binding(3) var<storage, read> m: array<f32>;
@group(0) @binding(4) var<storage, read_write> h: array<f32>;

fn coef(i: u32) -> f32 { return p.c[i / 4u][i % 4u]; }

@compute @workgroup_size(256)
fn sampler_step(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i >= p.len) { return; }
    let xs = x[i];
    let mv = m[i];
    let eps = (p.flags & 1u) != 0u;
    if (p.kind <= 1u) {
        var x0 = mv;
        if (eps) { x0 = ((xs - mv) + coef(1u) * mv) * coef(0u); }
        var xt = coef(2u) * xs - coef(3u) * x0;
        if (p.kind == 1u) { xt = xt - coef(4u) * (x0 - h[i]); }
        h[i] = x0;
        x[i] = xt;
    } else if (p.kind == 2u) {
        var x0 = mv;
        var e = (xs - coef(5u) * mv) * coef(4u);
        if (eps) { x0 = ((xs - mv) + coef(1u) * mv) * coef(0u); e = mv; }
        if ((p.flags & 2u) != 0u) { x0 = clamp(x0, -1.0, 1.0); }
        x[i] = coef(2u) * x0 + coef(3u) * e;
    } else {
        x[i] = xs + coef(0u) * mv;
    }
}

//@section adaptor
struct Params { len: u32, mask_off: u32, a: u32, pad: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;
@group(0) @binding(3) var<storage, read> x: array<f32>;
@group(0) @binding(4) var<storage, read> mask: array<f32>;

// len = rows · 2a
@compute @workgroup_size(256)
fn adaptor_in(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i >= p.len) { return; }
    let w = 2u * p.a;
    let r = i / w;
    let c = i % w;
    if (c < p.a) { dst[i] = x[r * p.a + c]; } else { dst[i] = mask[p.mask_off + c - p.a]; }
}
