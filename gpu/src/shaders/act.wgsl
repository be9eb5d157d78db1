// Elementwise ops, one thread per element; dispatch (min(g, 65535), ceil(g / 65535)) groups of
// 256 for g = ceil(len / 256). All in place on x (binding 2):
//   silu, sigmoid, relu, gelu_erf, gelu_tanh: x = f(x)
//   silu_mul: x = silu(x) * y            (SwiGLU: x = gate, y = up)
//   add:      x += y                     (residual)
//   add_bias: x[i] += b[i % n]           (section `bias`: b = the weight vector at binding 1,
//                                         any float format, its decoder prepended)
struct Params { len: u32, n: u32, pad0: u32, pad1: u32 }   // n: add_bias only
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read_write> x: array<f32>;
@group(0) @binding(3) var<storage, read> y: array<f32>;

fn idx(wid: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * 256u + lid;
}

// erfc in f32 with fractional error < 1.2e-7 over the whole line (Numerical Recipes erfcc,
// Chebyshev fit), so the negative tail of GELU keeps its relative accuracy.
fn erfc_f(v: f32) -> f32 {
    let z = abs(v);
    let t = 1.0 / (1.0 + 0.5 * z);
    let r = t * exp(-z * z - 1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 +
        t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 +
        t * (-0.82215223 + t * 0.17087277)))))))));
    return select(2.0 - r, r, v >= 0.0);
}

// tanh without overflow for large |a|.
fn tanh_f(a: f32) -> f32 {
    let e = exp(-2.0 * abs(a));
    let t = (1.0 - e) / (1.0 + e);
    return select(-t, t, a >= 0.0);
}

fn silu_f(v: f32) -> f32 { return v / (1.0 + exp(-v)); }

@compute @workgroup_size(256)
fn silu(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i < p.len) { x[i] = silu_f(x[i]); }
}

@compute @workgroup_size(256)
fn sigmoid(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i < p.len) { x[i] = 1.0 / (1.0 + exp(-x[i])); }
}

@compute @workgroup_size(256)
fn relu(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    // select keeps NaN (as torch), max() might not
    if (i < p.len) { let v = x[i]; x[i] = select(v, 0.0, v < 0.0); }
}

@compute @workgroup_size(256)
fn gelu_erf(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i < p.len) { let v = x[i]; x[i] = 0.5 * v * erfc_f(-v * 0.70710678118654752); }
}

@compute @workgroup_size(256)
fn gelu_tanh(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i < p.len) {
        let v = x[i];
        x[i] = 0.5 * v * (1.0 + tanh_f(0.79788456080286536 * (v + 0.044715 * v * v * v)));
    }
}

@compute @workgroup_size(256)
fn silu_mul(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i < p.len) { x[i] = silu_f(x[i]) * y[i]; }
}

@compute @workgroup_size(256)
fn add(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i < p.len) { x[i] += y[i]; }
}

//@section bias
// add_bias only: the weight vector (any float format) at binding 1.
@compute @workgroup_size(256)
fn add_bias(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = idx(wid, nwg, l);
    if (i < p.len) { x[i] += w_get(0u, i % p.n, p.n); }
}
