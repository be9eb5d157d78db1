// Numerically stable softmax of each row of x [rows, n] in place; one workgroup per row.
struct Params { n: u32, rows: u32, pad0: u32, pad1: u32 }
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(2) var<storage, read_write> x: array<f32>;

@compute @workgroup_size(256)
fn softmax(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wid: vec3<u32>,
           @builtin(num_workgroups) nwg: vec3<u32>) {
    let row = wid.x + wid.y * nwg.x;
    let valid = row < p.rows;
    let n = p.n;
    let base = row * n;
    var mx = -3.4028235e38;
    if (valid) { for (var c = t; c < n; c += RWG) { mx = max(mx, x[base + c]); } }
    mx = wg_max(t, mx);
    var s = 0.0;
    if (valid) {
        for (var c = t; c < n; c += RWG) { let e = exp(x[base + c] - mx); x[base + c] = e; s += e; }
    }
    let inv = 1.0 / wg_sum(t, s);
    if (valid) { for (var c = t; c < n; c += RWG) { x[base + c] *= inv; } }
}
