// Tiled many-token matmul: y[m, n] = x[m, k] · Wᵀ, W [n, k] in the prepended weight format.
// Workgroup 16 x 16 threads computes a 64 x 64 tile of y; each thread a 4 x 4 block
// (rows ty + 16 i, columns tx + 16 j). K is staged through workgroup memory 16 at a time,
// W decoded to f32 on the way in. f32 accumulation.
struct Params { m: u32, n: u32, k: u32, pad: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

// k % 4 == 0: W is read four elements at a time (pipeline-overridable; part of the cache key).
override ALIGNED: bool = false;

const TM: u32 = 64u;
const TN: u32 = 64u;
const TK: u32 = 16u;
var<workgroup> xs: array<f32, 1024>; // [TK][TM]
var<workgroup> ws: array<f32, 1024>; // [TK][TN]

@compute @workgroup_size(16, 16, 1)
fn matmul(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(local_invocation_index) li: u32,
          @builtin(workgroup_id) wid: vec3<u32>) {
    let col0 = wid.x * TN;
    let row0 = wid.y * TM;
    let k = p.k;
    let lr = li >> 2u;        // 0..63: tile row loaded by this thread
    let lc = (li & 3u) * 4u;  // 0, 4, 8, 12: first of its 4 k columns
    var acc: array<vec4<f32>, 4>;
    for (var k0 = 0u; k0 < k; k0 += TK) {
        let xr = row0 + lr;
        for (var q = 0u; q < 4u; q++) {
            let c = k0 + lc + q;
            var v = 0.0;
            if (xr < p.m && c < k) { v = x[xr * k + c]; }
            xs[(lc + q) * TM + lr] = v;
        }
        let wr = col0 + lr;
        var wv = vec4<f32>(0.0);
        let c = k0 + lc;
        if (wr < p.n) {
            if (ALIGNED) {
                if (c < k) { wv = w_get4(wr, c, k); }
            } else {
                for (var q = 0u; q < 4u; q++) {
                    if (c + q < k) { wv[q] = w_get(wr, c + q, k); }
                }
            }
        }
        for (var q = 0u; q < 4u; q++) { ws[(lc + q) * TN + lr] = wv[q]; }
        workgroupBarrier();
        for (var kk = 0u; kk < TK; kk++) {
            let a = vec4<f32>(xs[kk * TM + lid.y], xs[kk * TM + lid.y + 16u], xs[kk * TM + lid.y + 32u], xs[kk * TM + lid.y + 48u]);
            let b = vec4<f32>(ws[kk * TN + lid.x], ws[kk * TN + lid.x + 16u], ws[kk * TN + lid.x + 32u], ws[kk * TN + lid.x + 48u]);
            acc[0] = fma(vec4<f32>(a[0]), b, acc[0]);
            acc[1] = fma(vec4<f32>(a[1]), b, acc[1]);
            acc[2] = fma(vec4<f32>(a[2]), b, acc[2]);
            acc[3] = fma(vec4<f32>(a[3]), b, acc[3]);
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let r = row0 + lid.y + 16u * i;
        for (var j = 0u; j < 4u; j++) {
            let c = col0 + lid.x + 16u * j;
            if (r < p.m && c < p.n) { y[r * p.n + c] = acc[i][j]; }
        }
    }
}
