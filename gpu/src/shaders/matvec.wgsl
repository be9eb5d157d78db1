// Matrix-vector kernel for one (up to MT = 8) tokens: y[m, n] = x[m, k] · Wᵀ.
// One workgroup of 64 threads per output column j (W row j) and group of 8 tokens; threads
// stride over k (4 elements at a time when ALIGNED), each W element is read once and used for
// all tokens of the group, partial sums are reduced across the workgroup — with subgroupAdd
// (section `subgroup`, only compiled where the adapter has SUBGROUP) or a workgroup-memory
// tree (section `workgroup`). Dispatch: (min(n, 65535), ceil(n / 65535), ceil(m / 8)).
struct Params { m: u32, n: u32, k: u32, pad: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

override ALIGNED: bool = false;

const WG: u32 = 64u;
const MT: u32 = 8u;
var<workgroup> red: array<f32, 512>; // [MT][WG]

fn partial_sums(t: u32, j: u32, r0: u32, mt: u32, valid: bool) -> array<f32, 8> {
    let k = p.k;
    var acc: array<f32, 8>;
    if (!valid) { return acc; }
    if (ALIGNED) {
        for (var c = t * 4u; c < k; c += WG * 4u) {
            let wv = w_get4(j, c, k);
            for (var r = 0u; r < MT; r++) {
                if (r < mt) {
                    let b = (r0 + r) * k + c;
                    acc[r] += dot(wv, vec4<f32>(x[b], x[b + 1u], x[b + 2u], x[b + 3u]));
                }
            }
        }
    } else {
        for (var c = t; c < k; c += WG) {
            let wv = w_get(j, c, k);
            for (var r = 0u; r < MT; r++) {
                if (r < mt) { acc[r] = fma(wv, x[(r0 + r) * k + c], acc[r]); }
            }
        }
    }
    return acc;
}

//@section workgroup
@compute @workgroup_size(64)
fn matvec_wg(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = wid.x + wid.y * nwg.x;
    let r0 = wid.z * MT;
    let valid = j < p.n && r0 < p.m;
    let mt = select(0u, min(MT, p.m - r0), r0 < p.m);
    let acc = partial_sums(t, j, r0, mt, valid);
    for (var r = 0u; r < MT; r++) { red[r * WG + t] = acc[r]; }
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (t < s) {
            for (var r = 0u; r < MT; r++) { red[r * WG + t] += red[r * WG + t + s]; }
        }
        workgroupBarrier();
    }
    if (t == 0u && valid) {
        for (var r = 0u; r < mt; r++) { y[(r0 + r) * p.n + j] = red[r * WG]; }
    }
}

//@section subgroup
@compute @workgroup_size(64)
fn matvec_sg(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>, @builtin(subgroup_invocation_id) sl: u32,
             @builtin(subgroup_id) sid: u32, @builtin(num_subgroups) ns: u32) {
    let j = wid.x + wid.y * nwg.x;
    let r0 = wid.z * MT;
    let valid = j < p.n && r0 < p.m;
    let mt = select(0u, min(MT, p.m - r0), r0 < p.m);
    let acc = partial_sums(t, j, r0, mt, valid);
    for (var r = 0u; r < MT; r++) {
        let s = subgroupAdd(acc[r]);
        if (sl == 0u) { red[r * WG + sid] = s; }
    }
    workgroupBarrier();
    if (t == 0u && valid) {
        for (var r = 0u; r < mt; r++) {
            var s = 0.0;
            for (var i = 0u; i < ns; i++) { s += red[r * WG + i]; }
            y[(r0 + r) * p.n + j] = s;
        }
    }
}
