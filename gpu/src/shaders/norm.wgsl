// Row normalizations, one workgroup of 256 threads per row of width d (weight w [d] in the
// prepended format). x and out must be different buffers.
//   rmsnorm: out = x * (1 / sqrt(mean(x²) + eps)) * w              (HF Qwen2RMSNorm)
//   varnorm: out = x * (1 / sqrt(var(x) + eps)) * w, unbiased var, x not centred (timm ≤ 1.0.12)
struct Params { d: u32, m: u32, eps: f32, pad: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256)
fn rmsnorm(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = wid.x + wid.y * nwg.x;
    let valid = row < p.m;
    let d = p.d;
    let base = row * d;
    var ss = 0.0;
    if (valid) {
        for (var c = t; c < d; c += RWG) { let v = x[base + c]; ss = fma(v, v, ss); }
    }
    let tot = wg_sum(t, ss);
    let inv = 1.0 / sqrt(tot / f32(d) + p.eps);
    if (valid) {
        for (var c = t; c < d; c += RWG) { out[base + c] = (x[base + c] * inv) * w_get(0u, c, d); }
    }
}

@compute @workgroup_size(256)
fn varnorm(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = wid.x + wid.y * nwg.x;
    let valid = row < p.m;
    let d = p.d;
    let base = row * d;
    var s = 0.0;
    if (valid) {
        for (var c = t; c < d; c += RWG) { s += x[base + c]; }
    }
    let mean = wg_sum(t, s) / f32(d);
    var s2 = 0.0;
    if (valid) {
        for (var c = t; c < d; c += RWG) { let v = x[base + c] - mean; s2 = fma(v, v, s2); }
    }
    let tot = wg_sum(t, s2);
    let var_ = select(0.0, tot / f32(d - 1u), d > 1u);
    let r = 1.0 / sqrt(var_ + p.eps);
    if (valid) {
        for (var c = t; c < d; c += RWG) { out[base + c] = x[base + c] * r * w_get(0u, c, d); }
    }
}
