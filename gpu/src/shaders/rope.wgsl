// Multimodal RoPE (rotate_half) in place on x [m, heads, hd]; 1-D RoPE is sections [hd/2, 0, 0].
// Row r, head h starts at x[off + r * stride + h * hd] (off = 0, stride = heads * hd for a
// contiguous [m, heads, hd]; the q or k column block of a fused qkv [m, 3 * heads * hd] with
// off = 0 or heads * hd, stride = 3 * heads * hd).
// Frequency i < hd/2 belongs to section s (consecutive lengths s0, s1, s2) and rotates by
// pos[s * m + r] (pos: i32 [3, m]). The ViT's 2-D rotary is sections [hd/4, hd/4, 0] over a table
// built from cat(f, f) (row position, column position). cos/sin come from a table [npos, hd/2, 2]
// computed on the CPU exactly as ops::mrope does (angle in f64, rounded to f32), so large
// positions keep full accuracy; a position outside the table yields NaN. One thread per (r, head, i).
struct Params { m: u32, heads: u32, hd: u32, npos: u32, s0: u32, s1: u32, off: u32, stride: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read_write> x: array<f32>;
@group(0) @binding(3) var<storage, read> pos: array<i32>;
@group(0) @binding(4) var<storage, read> table: array<f32>;

@compute @workgroup_size(256)
fn mrope(@builtin(local_invocation_index) l: u32, @builtin(workgroup_id) wid: vec3<u32>,
         @builtin(num_workgroups) nwg: vec3<u32>) {
    let half = p.hd / 2u;
    let id = (wid.x + wid.y * nwg.x) * 256u + l;
    if (id >= p.m * p.heads * half) { return; }
    let i = id % half;
    let rh = id / half;          // r * heads + h
    let r = rh / p.heads;
    let h = rh % p.heads;
    var s = 2u;
    if (i < p.s0) { s = 0u; } else if (i < p.s0 + p.s1) { s = 1u; }
    let ps = pos[s * p.m + r];
    var c = bitcast<f32>(0x7fc00000u);
    var sn = c;
    if (ps >= 0 && u32(ps) < p.npos) {
        let ti = (u32(ps) * half + i) * 2u;
        c = table[ti];
        sn = table[ti + 1u];
    }
    let b = p.off + r * p.stride + h * p.hd;
    let x1 = x[b + i];
    let x2 = x[b + i + half];
    x[b + i] = x1 * c - x2 * sn;
    x[b + i + half] = x2 * c + x1 * sn;
}
