// KV cache movement, one thread per copied float.
// kv_append: rows r < m of the new keys/values (src[k_off + r * src_stride + g * hd + d], values
//   likewise at v_off; e.g. column blocks of the fused qkv output) go to cache position start + r:
//   k_cache[(g * cap + start + r) * hd + d] (and v_cache).
// kv_append_split: kv_append with the values from a second buffer (binding 7, same stride/v_off).
// kv_extract: cache positions pos0 .. pos0 + count, flattened head-major per position
//   (k_proj's output order), to out[out_off + i * kvh * hd + g * hd + d] — the plan KV.
struct Params {
    m: u32, kvh: u32, hd: u32, cap: u32,
    start: u32, src_stride: u32, k_off: u32, v_off: u32,
}
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read_write> kcache: array<f32>;
@group(0) @binding(4) var<storage, read_write> vcache: array<f32>;

@compute @workgroup_size(256)
fn kv_append(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 256u + l;
    let row = p.kvh * p.hd;
    if (id >= p.m * row) { return; }
    let r = id / row;
    let gd = id % row;          // g * hd + d
    let g = gd / p.hd;
    let d = gd % p.hd;
    let dst = (g * p.cap + p.start + r) * p.hd + d;
    kcache[dst] = src[p.k_off + r * p.src_stride + gd];
    vcache[dst] = src[p.v_off + r * p.src_stride + gd];
}

@group(0) @binding(7) var<storage, read> vsrc: array<f32>;

@compute @workgroup_size(256)
fn kv_append_split(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>,
                   @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 256u + l;
    let row = p.kvh * p.hd;
    if (id >= p.m * row) { return; }
    let r = id / row;
    let gd = id % row;
    let g = gd / p.hd;
    let d = gd % p.hd;
    let dst = (g * p.cap + p.start + r) * p.hd + d;
    kcache[dst] = src[p.k_off + r * p.src_stride + gd];
    vcache[dst] = vsrc[p.v_off + r * p.src_stride + gd];
}

// kv_extract reuses the fields: m = count, start = pos0, k_off = out_off; binding 2 is the
// cache (read), binding 3 the output.
@group(0) @binding(5) var<storage, read> cache_in: array<f32>;
@group(0) @binding(6) var<storage, read_write> plan_out: array<f32>;

@compute @workgroup_size(256)
fn kv_extract(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 256u + l;
    let row = p.kvh * p.hd;
    if (id >= p.m * row) { return; }
    let i = id / row;
    let gd = id % row;
    let g = gd / p.hd;
    let d = gd % p.hd;
    plan_out[p.k_off + id] = cache_in[(g * p.cap + p.start + i) * p.hd + d];
}

// copy_f32 reuses the fields: m = len, start = src_off, k_off = dst_off (bindings 5 → 6).
@compute @workgroup_size(256)
fn copy_f32(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 256u + l;
    if (id >= p.m) { return; }
    plan_out[p.k_off + id] = cache_in[p.start + id];
}
