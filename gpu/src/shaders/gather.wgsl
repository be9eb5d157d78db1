// Row gather by an index table, one thread per copied float (the ViT's window permutation and
// its inverse, DESIGN §1.1):
//   gather_rows: dst[i * width + j] = src[idx[i] * width + j]   for i < rows, j < width
// idx: u32 [rows] (built on the CPU at planning time, every entry checked < src rows there);
// src f32 [src rows, width], dst f32 [rows, width], distinct buffers.
struct Params { rows: u32, width: u32, pad0: u32, pad1: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read> idx: array<u32>;
@group(0) @binding(4) var<storage, read_write> dst: array<f32>;

@compute @workgroup_size(256)
fn gather_rows(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>,
               @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 256u + l;
    if (id >= p.rows * p.width) { return; }
    let i = id / p.width;
    let j = id % p.width;
    dst[id] = src[idx[i] * p.width + j];
}
