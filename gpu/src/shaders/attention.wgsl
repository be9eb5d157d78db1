// Attention, one workgroup of 128 threads per (head h, query row r):
//   out[r, h, :] = softmax(q[r, h] · K_hᵀ · scale) · V_h, over positions 0..len
// causal = 1: KV cache mode, len = start + r + 1 (query row r sits at position start + r);
// causal = 0: all n_kv rows (ViT windows, the action model's self/cross attention).
// Element addressing (floats): q[q_off + r * q_stride + h * hd + d],
// k[k_off + (h / group) * kv_head_stride + p * kv_row_stride + d] (v likewise with v_off),
// out[r * out_stride + h * hd + d]. The KV cache [kv_heads, cap, hd] is kv_head_stride = cap * hd,
// kv_row_stride = hd; a fused [n, 3 * heads * hd] qkv buffer is kv_head_stride = hd,
// kv_row_stride = 3 * heads * hd. Positions are processed 128 at a time with an online softmax
// (running max / sum, the accumulator rescaled per chunk); f32 throughout; hd <= 256.
// attention_seg (block-diagonal, non-causal; the ViT's windows and per-image full attention):
// query row r attends to the key rows seg[2r] .. seg[2r] + seg[2r + 1] (binding 6, u32 [m, 2],
// the segment of rows that contains r), i.e. k_off and v_off are shifted by seg[2r] rows; one
// dispatch covers every window of every image.
struct Params {
    m: u32, n_heads: u32, group: u32, hd: u32,
    causal: u32, start: u32, n_kv: u32, q_off: u32,
    q_stride: u32, k_off: u32, v_off: u32, kv_head_stride: u32,
    kv_row_stride: u32, out_stride: u32, scale: f32, pad: u32,
}
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read> q: array<f32>;
@group(0) @binding(3) var<storage, read> kc: array<f32>;
@group(0) @binding(4) var<storage, read> vc: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

const AWG: u32 = 128u;
var<workgroup> qs: array<f32, 256>;
var<workgroup> ps: array<f32, 128>;
var<workgroup> ared: array<f32, 128>;

fn a_max(t: u32, v: f32) -> f32 {
    ared[t] = v;
    workgroupBarrier();
    for (var s = AWG / 2u; s > 0u; s >>= 1u) {
        if (t < s) { ared[t] = max(ared[t], ared[t + s]); }
        workgroupBarrier();
    }
    let r = ared[0];
    workgroupBarrier();
    return r;
}

fn a_sum(t: u32, v: f32) -> f32 {
    ared[t] = v;
    workgroupBarrier();
    for (var s = AWG / 2u; s > 0u; s >>= 1u) {
        if (t < s) { ared[t] += ared[t + s]; }
        workgroupBarrier();
    }
    let r = ared[0];
    workgroupBarrier();
    return r;
}

// One (head h, query row r) of either entry: `len` key rows from element offsets kb / vb
// (already including the head's and the segment's base). `len` must be uniform over the
// workgroup (the chunk loop holds barriers).
fn attend(t: u32, valid: bool, h: u32, r: u32, len: u32, kb: u32, vb: u32) {
    let hd = p.hd;
    let qb = p.q_off + r * p.q_stride + h * hd;
    for (var d = t; d < hd; d += AWG) { qs[d] = select(0.0, q[qb + d], valid); }
    workgroupBarrier();
    var mx = -3.4028235e38;
    var l = 0.0;
    var o0 = 0.0;
    var o1 = 0.0;
    for (var c0 = 0u; c0 < len; c0 += AWG) {
        let pp = c0 + t;
        var sc = -3.4028235e38;
        if (valid && pp < len) {
            let kr = kb + pp * p.kv_row_stride;
            var s = 0.0;
            for (var d = 0u; d < hd; d++) { s = fma(qs[d], kc[kr + d], s); }
            sc = s * p.scale;
        }
        let nm = max(mx, a_max(t, sc));
        let e = select(0.0, exp(sc - nm), valid && pp < len);
        ps[t] = e;
        let alpha = exp(mx - nm);
        l = l * alpha + a_sum(t, e);   // a_sum's barriers also publish ps
        mx = nm;
        o0 *= alpha;
        o1 *= alpha;
        let cn = min(AWG, len - c0);
        if (valid) {
            for (var j = 0u; j < cn; j++) {
                let vr = vb + (c0 + j) * p.kv_row_stride;
                let pw = ps[j];
                if (t < hd) { o0 = fma(pw, vc[vr + t], o0); }
                if (t + AWG < hd) { o1 = fma(pw, vc[vr + t + AWG], o1); }
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        let ob = r * p.out_stride + h * hd;
        let inv = 1.0 / l;
        if (t < hd) { out[ob + t] = o0 * inv; }
        if (t + AWG < hd) { out[ob + t + AWG] = o1 * inv; }
    }
}

@compute @workgroup_size(128)
fn attention(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
             @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = wid.x + wid.y * nwg.x;
    let valid = id < p.n_heads * p.m;
    let h = id / max(p.m, 1u);
    let r = id % max(p.m, 1u);
    let len = select(p.n_kv, p.start + r + 1u, p.causal != 0u);
    let kb = p.k_off + (h / p.group) * p.kv_head_stride;
    let vb = p.v_off + (h / p.group) * p.kv_head_stride;
    attend(t, valid, h, r, len, kb, vb);
}

@group(0) @binding(6) var<storage, read> seg: array<u32>;
var<workgroup> wseg: vec2<u32>;

@compute @workgroup_size(128)
fn attention_seg(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
                 @builtin(num_workgroups) nwg: vec3<u32>) {
    let id = wid.x + wid.y * nwg.x;
    let valid = id < p.n_heads * p.m;
    let h = id / max(p.m, 1u);
    let r = id % max(p.m, 1u);
    if (t == 0u) { wseg = vec2<u32>(seg[2u * r], seg[2u * r + 1u]); }
    let sg = workgroupUniformLoad(&wseg);   // (start, len), uniform over the workgroup
    let kb = p.k_off + (h / p.group) * p.kv_head_stride + sg.x * p.kv_row_stride;
    let vb = p.v_off + (h / p.group) * p.kv_head_stride + sg.x * p.kv_row_stride;
    attend(t, valid, h, r, sg.y, kb, vb);
}
