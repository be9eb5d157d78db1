// KV cache movement, one thread per copied float; one section per parameter layout.
// kv_append: rows r < m of the new keys/values (src[k_off + r * src_stride + g * hd + d], values
//   likewise at v_off; e.g. column blocks of the fused qkv output) go to cache position start + r:
//   k_cache[(g * cap + start + r) * hd + d] (and v_cache).
// kv_append_split: kv_append with the values from a second buffer (binding 5, same stride/v_off).
// kv_extract: cache positions pos0 .. pos0 + count, flattened head-major per position
//   (k_proj's output order), to out[out_off + i * kvh * hd + g * hd + d] — the plan KV.
// copy_f32: dst[dst_off + i] = src[src_off + i] for i < len.

//@section append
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

@group(0) @binding(5) var<storage, read> vsrc: array<f32>;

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

//@section extract
struct Params { count: u32, kvh: u32, hd: u32, cap: u32, pos0: u32, out_off: u32, pad0: u32, pad1: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> cache: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

@compute @workgroup_size(256)
fn kv_extract(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 256u + l;
    let row = p.kvh * p.hd;
    if (id >= p.count * row) { return; }
    let i = id / row;
    let gd = id % row;
    let g = gd / p.hd;
    let d = gd % p.hd;
    out[p.out_off + id] = cache[(g * p.cap + p.pos0 + i) * p.hd + d];
}

//@section copy
struct Params { len: u32, src_off: u32, dst_off: u32, pad: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256)
fn copy_f32(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>,
            @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 256u + l;
    if (id >= p.len) { return; }
    dst[p.dst_off + id] = src[p.src_off + id];
}
