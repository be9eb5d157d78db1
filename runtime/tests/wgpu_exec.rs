//! The wgpu executor against the CPU executor (the reference for every op's semantics): small
//! graphs op by op (every op of the IR, parameter-dependent row counts, starts and copy offsets
//! run with several parameter values in a row, so padding and `set_start` are exercised), the
//! refusals at open, the real architectures' graphs (vision, prefill with three prompt lengths
//! in a row, latents, spatial with the plan memory, plan KV, the act) on the `tiny` preset
//! synthesized in f32, bf16, f16 and q8_0, and the engine opened on either backend.
//!
//! Bounds: relative L2 ≤ 1e-4 for the whole tensor and for every row with f32, bf16 and f16
//! weights (both executors widen those weights exactly and keep f32 activations, as
//! tests/gpu_parity.rs and tests/cli.rs bound the wgpu trace / run). q8_0 runs against the CPU
//! executor on exact (f32-activation) kernels, the GPU's arithmetic, with the same bound.
//!
//! Without a GPU adapter the tests print `SKIPPED: no GPU adapter` and pass, unless
//! `FTACT_REQUIRE_GPU=1` (CI, with Mesa's llvmpipe), where they fail.
#![cfg(feature = "wgpu")]

use std::path::PathBuf;
use std::sync::Arc;

use ftact_kernels::{ops, WMat, WType, WVec};
use ftact_model::config::{BetaSchedule, NormKind, Prediction, SamplerConfig, SamplerKind};
use ftact_model::graph::{Act, BufId, Expr, Graph, HostIo, Op, Segment, StageId, Strided, Tap};
use ftact_model::plan::{PlanGraph, Stages};
use ftact_model::prompt::{self, Grid};
use ftact_model::sampler::Sampler;
use ftact_model::{Config, ModelDir, ModelError};
use ftact_runtime::exec::cpu::{CpuExec, Ctx};
use ftact_runtime::exec::wgpu::{GpuContext, WgpuExec};
use ftact_runtime::exec::Executor;

const TOL: f64 = 1e-4;

/// The shared context, or None (skipped, saying so) without an adapter unless FTACT_REQUIRE_GPU=1.
fn gpu() -> Option<Arc<GpuContext>> {
    ftact_gpu::testing::context()
}

/// Deterministic values in [-1, 1) (xorshift).
fn rand(seed: u64, n: usize) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn mat(b: &[u8], rows: usize, cols: usize) -> WMat<'_> {
    WMat { bytes: b, wtype: WType::F32, rows, cols }
}

fn vector(b: &[u8]) -> WVec<'_> {
    WVec { bytes: b, wtype: WType::F32, len: b.len() / 4 }
}

/// Relative L2 ||a − b|| / ||b|| (absolute where b is zero).
fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|&y| (y as f64).powi(2)).sum();
    if den == 0.0 {
        num.sqrt()
    } else {
        (num / den).sqrt()
    }
}

/// (whole, worst row) relative L2 of `got` vs `want`, rows of `row` values.
fn errs(got: &[f32], want: &[f32], row: usize) -> (f64, f64) {
    let worst = got.chunks(row.max(1)).zip(want.chunks(row.max(1))).map(|(a, b)| rel_l2(a, b)).fold(0.0, f64::max);
    (rel_l2(got, want), worst)
}

/// One graph compiled on both executors.
struct Pair<'a> {
    cpu: CpuExec<'a>,
    gpu: WgpuExec<'a>,
    failures: Vec<String>,
}

impl<'a> Pair<'a> {
    fn new(ctx: &Arc<GpuContext>, build: impl Fn() -> Graph<'a>) -> Pair<'a> {
        let cpu = CpuExec::new(build(), 2).unwrap_or_else(|e| panic!("cpu: {e}"));
        let gpu = WgpuExec::with_context(ctx.clone(), build()).unwrap_or_else(|e| panic!("wgpu: {e}"));
        Pair { cpu, gpu, failures: Vec::new() }
    }
    fn write(&mut self, b: BufId, v: &[f32]) {
        self.cpu.f32_mut(b)[..v.len()].copy_from_slice(v);
        self.gpu.f32_mut(b)[..v.len()].copy_from_slice(v);
    }
    fn write_i64(&mut self, b: BufId, v: &[i64]) {
        self.cpu.i64_mut(b)[..v.len()].copy_from_slice(v);
        self.gpu.i64_mut(b)[..v.len()].copy_from_slice(v);
    }
    fn run(&mut self, s: StageId, params: &[usize], reads: &[BufId]) {
        self.cpu.run(s, params, reads).unwrap_or_else(|e| panic!("cpu run: {e}"));
        self.gpu.run(s, params, reads).unwrap_or_else(|e| panic!("wgpu run: {e}"));
    }
    /// Compares `b[..n]` (rows of `row`) within `tol`.
    fn check(&mut self, label: &str, b: BufId, n: usize, row: usize, tol: f64) {
        let (g, c) = (&self.gpu.f32(b)[..n], &self.cpu.f32(b)[..n]);
        let (whole, worst) = errs(g, c, row);
        eprintln!("  {label:<36} rel L2 {whole:.2e}, worst row {worst:.2e}");
        if !(whole <= tol && worst <= tol) || g.iter().any(|x| !x.is_finite()) {
            self.failures.push(format!("{label}: rel L2 {whole:.3e}, worst row {worst:.3e} (tolerance {tol:e})"));
        }
    }
    fn finish(self) {
        assert!(self.failures.is_empty(), "wgpu vs cpu:\n{}", self.failures.join("\n"));
    }
}

#[test]
fn linear_norm_activations_over_a_parameter_dependent_row_count() {
    let Some(ctx) = gpu() else { return };
    let (k, n, rmax) = (40, 24, 12);
    let (w, bias, nw) = (bytes(&rand(1, n * k)), bytes(&rand(2, n)), bytes(&rand(3, n).iter().map(|x| 1.0 + 0.5 * x).collect::<Vec<_>>()));
    let ids = std::cell::Cell::new([BufId(0); 10]);
    let build = || {
        let mut g = Graph::new();
        let p = g.param("rows", 1, rmax);
        let rows = g.expr(p, 1, 0).unwrap();
        let x = g.input("x", rmax * k);
        let (y, n1, n2, y1) = (g.buf("y", rmax * n), g.buf("n1", rmax * n), g.buf("n2", rmax * n), g.buf("y1", n));
        let acts = [g.buf("sigmoid", rmax * n), g.buf("relu", rmax * n), g.buf("gelu_erf", rmax * n)];
        let s = g.stage("s");
        let wm = g.mat(mat(&w, n, k));
        let bv = g.vec(vector(&bias));
        g.op(s, Op::Linear { w: wm, b: Some(bv), x, y, rows });
        g.norm(s, NormKind::Rms, vector(&nw), 1e-6, y, n1, rows);
        g.norm(s, NormKind::TimmVar, vector(&nw), 1e-5, y, n2, rows);
        let len = rows.times(n);
        g.act(s, Act::Silu, n1, len);
        g.act(s, Act::GeluTanh, n2, len);
        g.op(s, Op::SiluMul { gate: n1, up: n2, len });
        g.add(s, n1, y, len);
        // one row: the matvec kernels (the planned row bound above takes the tiled one)
        g.op(s, Op::Linear { w: wm, b: None, x, y: y1, rows: Expr::c(1) });
        for (b, a) in acts.iter().zip([Act::Sigmoid, Act::Relu, Act::GeluErf]) {
            g.copy_c(s, y, 0, *b, 0, rmax * n);
            g.act(s, a, *b, len);
        }
        for b in [y, n1, n2, y1].iter().chain(&acts) {
            g.read(*b);
        }
        ids.set([x, y, n1, n2, y1, acts[0], acts[1], acts[2], BufId(0), BufId(0)]);
        g
    };
    let mut pr = Pair::new(&ctx, build);
    let [x, y, n1, n2, y1, a0, a1, a2, ..] = ids.get();
    for (i, m) in [12usize, 3, 7, 1].into_iter().enumerate() {
        pr.write(x, &rand(10 + i as u64, rmax * k));
        pr.run(StageId(0), &[m], &[y, n1, n2, y1, a0, a1, a2]);
        for (name, b) in [("linear", y), ("rms, silu·gelu_tanh(var) + y", n1), ("var norm, gelu_tanh", n2), ("sigmoid", a0), ("relu", a1), ("gelu_erf", a2)] {
            pr.check(&format!("{m} rows: {name}"), b, m * n, n, TOL);
        }
        pr.check(&format!("{m} rows: one-row linear"), y1, n, n, TOL);
    }
    pr.finish();
}

#[test]
fn rope_kv_append_attention_at_parameter_dependent_starts() {
    let Some(ctx) = gpu() else { return };
    let (h, kvh, hd, rmax) = (4, 2, 8, 6);
    let cap = rmax + 1;
    let (wq, wk) = (h * hd, kvh * hd);
    let mut inv = vec![0f64; hd / 2];
    ops::rope_inv_freq(hd, 10000.0, &mut inv);
    let ids = std::cell::Cell::new([BufId(0); 14]);
    let build = || {
        let mut g = Graph::new();
        let p = g.param("prompt length", 1, rmax);
        let len = g.expr(p, 1, 0).unwrap();
        let (q, k, v, pos) = (g.input("q", rmax * wq), g.input("k", rmax * wk), g.input("v", rmax * wk), g.input_i64("pos", 3 * rmax));
        let (q1, k1, v1, pos1) = (g.input("q1", wq), g.input("k1", wk), g.input("v1", wk), g.input_i64("pos1", 3));
        let fused = g.input("qkv", rmax * 3 * wq);
        let (kc, vc, att, att1) = (g.buf("kc", wk * cap), g.buf("vc", wk * cap), g.buf("att", rmax * wq), g.buf("att1", wq));
        let rope = g.rope(inv.clone(), 16);
        let sections = [1, 2, 1];
        let pre = g.stage("prefill");
        for (x, heads) in [(q, h), (k, kvh)] {
            g.op(pre, Op::Rope { x: Strided { buf: x, off: 0, stride: heads * hd }, rows: len, heads, head_dim: hd, pos, pos_stride: rmax, sections, rope });
        }
        // the k column block of a fused [q | k | v] buffer
        g.op(pre, Op::Rope { x: Strided { buf: fused, off: wq, stride: 3 * wq }, rows: len, heads: h, head_dim: hd, pos, pos_stride: rmax, sections, rope });
        g.op(pre, Op::KvAppend { k, v, kc, vc, rows: len, kv_heads: kvh, head_dim: hd, cap, start: Expr::c(0) });
        g.op(pre, Op::Attention { q, kc, vc, out: att, rows: len, heads: h, kv_heads: kvh, head_dim: hd, cap, start: Expr::c(0) });
        let step = g.stage("step");
        let at = g.expr(p, 1, 0).unwrap();
        for (x, heads) in [(q1, h), (k1, kvh)] {
            g.op(
                step,
                Op::Rope { x: Strided { buf: x, off: 0, stride: heads * hd }, rows: Expr::c(1), heads, head_dim: hd, pos: pos1, pos_stride: 1, sections, rope },
            );
        }
        g.op(step, Op::KvAppend { k: k1, v: v1, kc, vc, rows: Expr::c(1), kv_heads: kvh, head_dim: hd, cap, start: at });
        g.op(step, Op::Attention { q: q1, kc, vc, out: att1, rows: Expr::c(1), heads: h, kv_heads: kvh, head_dim: hd, cap, start: at });
        for b in [q, fused, att, att1] {
            g.read(b);
        }
        ids.set([q, k, v, pos, q1, k1, v1, pos1, fused, att, att1, BufId(0), BufId(0), BufId(0)]);
        g
    };
    let mut pr = Pair::new(&ctx, build);
    let [q, k, v, pos, q1, k1, v1, pos1, fused, att, att1, ..] = ids.get();
    for (i, l) in [6usize, 2, 4, 1].into_iter().enumerate() {
        let sd = 100 * (i as u64 + 1);
        let zero_pad = |b: BufId, w: usize, s: u64, pr: &mut Pair| {
            let mut x = rand(s, rmax * w);
            x[l * w..].fill(0.0);
            pr.write(b, &x);
        };
        zero_pad(q, wq, sd + 1, &mut pr);
        zero_pad(k, wk, sd + 2, &mut pr);
        zero_pad(v, wk, sd + 3, &mut pr);
        zero_pad(fused, 3 * wq, sd + 4, &mut pr);
        let mut p = vec![0i64; 3 * rmax];
        for a in 0..3 {
            for r in 0..l {
                p[a * rmax + r] = ((r * (a + 1) + i) % 13) as i64;
            }
        }
        pr.write_i64(pos, &p);
        pr.run(StageId(0), &[l], &[q, fused, att]);
        pr.check(&format!("L {l}: rope q"), q, l * wq, hd, TOL);
        pr.check(&format!("L {l}: rope on a fused column block"), fused, l * 3 * wq, 3 * wq, TOL);
        pr.check(&format!("L {l}: causal attention"), att, l * wq, wq, TOL);
        pr.write(q1, &rand(sd + 5, wq));
        pr.write(k1, &rand(sd + 6, wk));
        pr.write(v1, &rand(sd + 7, wk));
        pr.write_i64(pos1, &[l as i64, l as i64 + 1, 3]);
        pr.run(StageId(1), &[l], &[att1]);
        pr.check(&format!("L {l}: one row at start L"), att1, wq, wq, TOL);
    }
    pr.finish();
}

#[test]
fn full_and_block_diagonal_attention_on_strided_operands() {
    let Some(ctx) = gpu() else { return };
    let (h, hd) = (2, 16);
    let w = h * hd;
    let (m, n, rows) = (5, 7, 9);
    let ids = std::cell::Cell::new([BufId(0); 7]);
    let build = || {
        let mut g = Graph::new();
        let (qx, kx, vx, qkv) = (g.input("q", m * 2 * w), g.input("k", n * w), g.input("v", n * w), g.input("qkv", rows * 3 * w));
        let (o1, o2) = (g.buf("full", m * w), g.buf("segments", rows * w));
        let segs = g.segments(vec![Segment { start: 0, len: 4 }, Segment { start: 4, len: 3 }, Segment { start: 7, len: 2 }]);
        let s = g.stage("s");
        let st = |buf, off, stride| Strided { buf, off, stride };
        g.op(s, Op::AttentionFull { q: st(qx, w, 2 * w), k: st(kx, 0, w), v: st(vx, 0, w), out: o1, m, n, heads: h, head_dim: hd });
        g.op(s, Op::AttentionSegments { q: st(qkv, 0, 3 * w), k: st(qkv, w, 3 * w), v: st(qkv, 2 * w, 3 * w), out: o2, rows, heads: h, head_dim: hd, segs });
        g.read(o1);
        g.read(o2);
        ids.set([qx, kx, vx, qkv, o1, o2, BufId(0)]);
        g
    };
    let mut pr = Pair::new(&ctx, build);
    let [qx, kx, vx, qkv, o1, o2, _] = ids.get();
    for i in 0..2u64 {
        pr.write(qx, &rand(i * 10 + 1, m * 2 * w));
        pr.write(kx, &rand(i * 10 + 2, n * w));
        pr.write(vx, &rand(i * 10 + 3, n * w));
        pr.write(qkv, &rand(i * 10 + 4, rows * 3 * w).iter().map(|x| 3.0 * x).collect::<Vec<_>>());
        pr.run(StageId(0), &[], &[o1, o2]);
        pr.check(&format!("run {i}: full attention"), o1, m * w, w, TOL);
        pr.check(&format!("run {i}: segments"), o2, rows * w, w, TOL);
    }
    pr.finish();
}

#[test]
fn elementwise_ops_copies_gathers_at_parameter_dependent_offsets() {
    let Some(ctx) = gpu() else { return };
    let pe = bytes(&rand(5, 24));
    let ids = std::cell::Cell::new([BufId(0); 24]);
    let build = || {
        let mut g = Graph::new();
        let p = g.param("p", 0, 3);
        let s = g.stage("s");
        let (a, b) = (g.input("a", 40), g.input("b", 40));
        g.add(s, a, b, g.expr(p, 10, 5).unwrap());
        // a weight vector spanning several rows of y
        let c = g.input("c", 30);
        let w = g.vec(vector(&pe));
        g.op(s, Op::AddWeight { y: c, w });
        let acts: Vec<BufId> = (0..5).map(|i| g.input(format!("act{i}"), 33)).collect();
        for (&x, act) in acts.iter().zip([Act::Silu, Act::Sigmoid, Act::Relu, Act::GeluErf, Act::GeluTanh]) {
            g.act(s, act, x, Expr::c(33));
        }
        let (gate, up) = (g.input("gate", 50), g.input("up", 50));
        g.op(s, Op::SiluMul { gate, up, len: Expr::c(50) });
        let src = g.input("src", 64);
        let (d1, d2, d3) = (g.buf("copy const", 40), g.buf("copy from p", 40), g.buf("copy to p", 40));
        g.copy_c(s, src, 3, d1, 5, 10);
        g.copy(s, src, g.expr(p, 4, 1).unwrap(), d2, Expr::c(2), 12);
        g.copy(s, src, Expr::c(7), d3, g.expr(p, 3, 0).unwrap(), 12);
        let (gs, gd) = (g.input("gather src", 6 * 5), g.buf("gathered", 4 * 5));
        let idx = g.index(vec![5, 0, 3, 3]);
        g.op(s, Op::GatherRows { src: gs, dst: gd, idx, width: 5 });
        let (ax, am, ad) = (g.input("adaptor x", 4 * 3), g.input("adaptor mask", 10), g.buf("adaptor in", 4 * 6));
        g.op(s, Op::AdaptorIn { x: ax, mask: am, mask_off: 2, dst: ad, rows: 4, width: 3 });
        let mut v = vec![a, b, c, gate, up, src, d1, d2, d3, gs, gd, ax, am, ad];
        v.extend(&acts);
        for &r in [a, c, gate, d1, d2, d3, gd, ad].iter().chain(&acts) {
            g.read(r);
        }
        let mut arr = [BufId(0); 24];
        arr[..v.len()].copy_from_slice(&v);
        ids.set(arr);
        g
    };
    let mut pr = Pair::new(&ctx, build);
    let i = ids.get();
    let [a, b, c, gate, up, src, d1, d2, d3, gs, gd, ax, am, ad] = <[BufId; 14]>::try_from(&i[..14]).unwrap();
    let acts = &i[14..19];
    for (run, p) in [3usize, 0, 2].into_iter().enumerate() {
        let sd = 1000 * (run as u64 + 1);
        for (k, (&buf, n)) in [a, b, c, gate, up, src, gs, ax, am].iter().zip([40, 40, 30, 50, 50, 64, 30, 12, 10]).enumerate() {
            pr.write(buf, &rand(sd + k as u64, n).iter().map(|x| 4.0 * x).collect::<Vec<_>>());
        }
        for (k, &x) in acts.iter().enumerate() {
            pr.write(x, &rand(sd + 50 + k as u64, 33).iter().map(|x| 6.0 * x).collect::<Vec<_>>());
        }
        let mut reads = vec![a, c, gate, d1, d2, d3, gd, ad];
        reads.extend(acts);
        pr.run(StageId(0), &[p], &reads);
        pr.check(&format!("p {p}: add over 10p + 5"), a, 10 * p + 5, 5, TOL);
        pr.check(&format!("p {p}: add weight"), c, 30, 30, TOL);
        pr.check(&format!("p {p}: silu_mul"), gate, 50, 50, TOL);
        for (k, &x) in acts.iter().enumerate() {
            pr.check(&format!("p {p}: activation {k}"), x, 33, 33, TOL);
        }
        for (name, d) in [("copy", d1), ("copy from 4p + 1", d2), ("copy to 3p", d3)] {
            pr.check(&format!("p {p}: {name}"), d, 40, 40, 0.0);
        }
        pr.check(&format!("p {p}: gather rows"), gd, 20, 5, 0.0);
        pr.check(&format!("p {p}: adaptor input"), ad, 24, 6, 0.0);
    }
    // nothing written since: the activations run again on what the last run left (on the GPU:
    // the device's values, not the host mirror's, which is uploaded only when written)
    pr.run(StageId(0), &[1], acts);
    for (k, &x) in acts.iter().enumerate() {
        pr.check(&format!("no writes: activation {k} twice"), x, 33, 33, TOL);
    }
    pr.finish();
}

#[test]
fn sampler_steps_of_every_kind() {
    let Some(ctx) = gpu() else { return };
    let len = 8 * 7;
    for (kind, prediction, clip) in [
        (SamplerKind::DpmSolverPP, Prediction::Sample, false),
        (SamplerKind::DpmSolverPP, Prediction::Epsilon, false),
        (SamplerKind::Ddim, Prediction::Epsilon, true),
        (SamplerKind::Ddim, Prediction::Sample, false),
        (SamplerKind::FlowEuler, Prediction::Velocity, false),
    ] {
        let cfg = SamplerConfig { kind, steps: 5, train_timesteps: 1000, beta_schedule: BetaSchedule::SquaredCosCapV2, prediction, clip_sample: clip };
        let steps = Sampler::new(&cfg, len).unwrap().steps();
        let ids = std::cell::Cell::new([BufId(0); 3]);
        let build = || {
            let mut g = Graph::new();
            let (x, outs) = (g.input("x", len), g.input("model outputs", steps * len));
            let (out, hist, traj) = (g.buf("out", len), g.buf("hist", len), g.buf("traj", (steps + 1) * len));
            let sid = g.sampler(Sampler::new(&cfg, len).unwrap());
            let s = g.stage("act");
            for i in 0..steps {
                g.copy_c(s, outs, i * len, out, 0, len);
                g.copy_c(s, x, 0, traj, i * len, len);
                g.op(s, Op::SamplerStep { sampler: sid, step: i, x, out, hist });
            }
            g.copy_c(s, x, 0, traj, steps * len, len);
            g.read(traj);
            ids.set([x, outs, traj]);
            g
        };
        let mut pr = Pair::new(&ctx, build);
        let [x, outs, traj] = ids.get();
        for run in 0..2u64 {
            pr.write(x, &rand(run * 7 + 1, len));
            pr.write(outs, &rand(run * 7 + 2, steps * len));
            pr.run(StageId(0), &[], &[traj]);
            pr.check(&format!("{kind:?} {prediction:?} clip {clip} run {run}: trajectory"), traj, (steps + 1) * len, len, TOL);
        }
        pr.finish();
    }
}

/// What `WgpuExec::with_context` says about the graph `build` makes (Err expected).
fn refusal(ctx: &Arc<GpuContext>, build: impl Fn(&mut Graph)) -> String {
    let mut g = Graph::new();
    build(&mut g);
    match WgpuExec::with_context(ctx.clone(), g) {
        Ok(_) => panic!("the wgpu executor accepted a graph it cannot run"),
        Err(ModelError::Unsupported { what }) => what,
        Err(e) => panic!("expected Unsupported, got {e}"),
    }
}

#[test]
fn what_the_kernels_cannot_express_is_refused_at_open_naming_the_op() {
    let Some(ctx) = gpu() else { return };
    let e = refusal(&ctx, |g| {
        let p = g.param("p", 0, 4);
        let (a, b) = (g.input("a", 16), g.buf("b", 16));
        let s = g.stage("st");
        g.copy_c(s, a, 0, b, 0, 4);
        let (so, d0) = (g.expr(p, 2, 0).unwrap(), g.expr(p, 1, 1).unwrap());
        g.copy(s, a, so, b, d0, 4);
    });
    assert!(e.contains("stage `st` op 1") && e.contains("Copy") && e.contains("both depend on parameters"), "{e}");
    let e = refusal(&ctx, |g| {
        let (x, pos) = (g.input("x", 2 * 8), g.input_i64("pos", 3 * 4));
        let rope = g.rope(vec![1.0, 0.5, 0.25, 0.125], 8);
        let s = g.stage("rope");
        g.op(s, Op::Rope { x: Strided { buf: x, off: 0, stride: 8 }, rows: Expr::c(2), heads: 1, head_dim: 8, pos, pos_stride: 4, sections: [4, 0, 0], rope });
    });
    assert!(e.contains("stage `rope` op 0") && e.contains("Rope") && e.contains("pos_stride = 4"), "{e}");
    let e = refusal(&ctx, |g| {
        let (q, k, v, o) = (g.input("q", 2 * 8), g.input("k", 3 * 8), g.input("v", 3 * 16), g.buf("o", 2 * 8));
        let s = g.stage("full");
        let st = |buf, stride| Strided { buf, off: 0, stride };
        g.op(s, Op::AttentionFull { q: st(q, 8), k: st(k, 8), v: st(v, 16), out: o, m: 2, n: 3, heads: 1, head_dim: 8 });
    });
    assert!(e.contains("AttentionFull") && e.contains("one key/value row stride"), "{e}");
    let e = refusal(&ctx, |g| {
        let (qkv, o) = (g.input("qkv", 4 * 24), g.buf("o", 4 * 8));
        let segs = g.segments(vec![Segment { start: 0, len: 1 }, Segment { start: 2, len: 2 }]);
        let s = g.stage("segments");
        let st = |off| Strided { buf: qkv, off, stride: 24 };
        g.op(s, Op::AttentionSegments { q: st(0), k: st(8), v: st(16), out: o, rows: 4, heads: 1, head_dim: 8, segs });
    });
    assert!(e.contains("AttentionSegments") && e.contains("consecutive segments covering every row"), "{e}");
    let e = refusal(&ctx, |g| {
        let p = g.input_i64("positions", 3);
        g.read(p);
    });
    assert!(e.contains("`positions`") && e.contains("i64"), "{e}");

    // run-time refusals: parameters out of bounds, reading back what is not host_read
    let mut g = Graph::new();
    let p = g.param("p", 1, 2);
    let (a, b) = (g.input("a", 4), g.buf("b", 4));
    let s = g.stage("s");
    g.add(s, b, a, g.expr(p, 2, 0).unwrap());
    let mut ex = WgpuExec::with_context(ctx.clone(), g).unwrap();
    assert!(matches!(ex.run(s, &[3], &[]), Err(ModelError::Input { .. })));
    assert!(matches!(ex.run(s, &[], &[]), Err(ModelError::Input { .. })));
    match ex.run(s, &[1], &[b]) {
        Err(ModelError::Input { what }) => assert!(what.contains("`b`") && what.contains("host_read"), "{what}"),
        r => panic!("{r:?}"),
    }
    ex.run(s, &[2], &[]).unwrap();
    assert!(ex.describe().starts_with("wgpu "), "{}", ex.describe());
    assert_eq!(ex.host_bytes(), 4 * 4, "one mirror of 4 floats (the host_write input)");
}

#[test]
fn more_readbacks_than_one_submission_carries() {
    let Some(ctx) = gpu() else { return };
    let n = 150; // three chunks of readbacks
    let build = || {
        let mut g = Graph::new();
        let x = g.input("x", n + 4);
        let s = g.stage("s");
        for i in 0..n {
            let b = g.buf(format!("out {i}"), 4);
            g.copy_c(s, x, i, b, 0, 4);
            g.read(b);
        }
        g
    };
    let mut pr = Pair::new(&ctx, build);
    let outs: Vec<BufId> = (1..=n as u32).map(BufId).collect();
    for run in 0..2u64 {
        pr.write(BufId(0), &rand(run, n + 4));
        pr.run(StageId(0), &[], &outs);
        for (i, &b) in outs.iter().enumerate() {
            pr.check(&format!("run {run}: read {i}"), b, 4, 4, 0.0);
        }
    }
    pr.finish();
}

#[test]
fn an_executor_on_a_context_of_its_own() {
    if gpu().is_none() {
        return;
    }
    let build = || {
        let mut g = Graph::new();
        let (a, b) = (g.input("a", 8), g.input("b", 8));
        let s = g.stage("s");
        g.add(s, b, a, Expr::c(8));
        g.read(b);
        g
    };
    let mut ex = WgpuExec::new(build()).unwrap_or_else(|e| panic!("{e}"));
    let (a, b) = (BufId(0), BufId(1));
    ex.f32_mut(a).copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
    ex.f32_mut(b).fill(0.5);
    ex.run(StageId(0), &[], &[b]).unwrap();
    assert_eq!(ex.f32(b), &[1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.5]);
    // b was read back, not written: the next run adds to the device's values
    ex.run(StageId(0), &[], &[b]).unwrap();
    assert_eq!(ex.f32(b), &[2.5, 4.5, 6.5, 8.5, 10.5, 12.5, 14.5, 16.5]);
    // no mirror: a buffer neither written nor read by the host, or of the other element type
    assert!(ex.f32(BufId(7)).is_empty() && ex.i64_mut(a).is_empty());
    assert!(!Arc::ptr_eq(ex.context(), &gpu().unwrap()));
}

// ---- the real architectures on the tiny preset ----------------------------------------------

const TINY_CONFIG: &str = include_str!("../../presets/tiny/config.json");
const TINY_FTACT: &str = include_str!("../../presets/tiny/ftact.json");

/// The `tiny` preset with random weights of `wtype` (synthesized once per type and process).
fn tiny(wtype: WType) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("wgpu-exec-tiny-{}-{}", wtype.name(), std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let cfg = Config::parse(TINY_CONFIG, TINY_FTACT).expect("tiny preset parses");
    if wtype == WType::Q8_0 {
        // q8_0 rows are blocks: straight into the converted layout (and its ftact.json), as `ftact synth --dtype q8_0`
        ftact_offline::convert::synth_converted(&cfg, TINY_CONFIG, TINY_FTACT, &d, 7, ftact_offline::convert::Target::Q8_0, |_, _| {}).expect("synth q8_0");
    } else {
        ftact_offline::synth::write_weights(&cfg, &d, 7, wtype, |_, _| {}).expect("synth");
        std::fs::write(d.join("config.json"), TINY_CONFIG).unwrap();
        std::fs::write(d.join("ftact.json"), TINY_FTACT).unwrap();
    }
    d
}

fn taps(g: &Graph) -> Vec<Vec<Tap>> {
    g.stages.iter().map(|s| s.taps.clone()).collect()
}

/// Runs stage `s` on both, reading its taps and `extra`, and compares them.
fn run_tapped(pr: &mut Pair, taps: &[Vec<Tap>], s: StageId, params: &[usize], extra: &[(BufId, usize)], label: &str, tol: f64) {
    let t = &taps[s.0 as usize];
    let reads: Vec<BufId> = t.iter().map(|t| t.buf).chain(extra.iter().map(|e| e.0)).collect();
    pr.run(s, params, &reads);
    for tap in t {
        let shape: Vec<usize> = tap.shape.iter().map(|e| e.eval(params)).collect();
        let n: usize = shape.iter().product();
        pr.check(&format!("{label} {} {shape:?}", tap.name), tap.buf, n, *shape.last().unwrap(), tol);
    }
    for (i, &(b, n)) in extra.iter().enumerate() {
        pr.check(&format!("{label} read {i}"), b, n, n, tol);
    }
}

/// The planner's and the actor's graphs of the tiny preset in `wtype` on both executors: the
/// vision stage (or image tokens given), then three plans with prompts of different lengths in a
/// row (prefill, latents, spatial with the plan memory, plan KV), then two acts.
/// q8_0 runs against the CPU's exact-activation kernels: int8 activations are a CPU arithmetic
/// the GPU kernels do not have.
fn arch_parity(wtype: WType, vision: bool, tol: f64) {
    let cpu_exec = |g| CpuExec::with_ctx(g, Ctx::new(2).with_activations(ftact_kernels::Activations::F32)).unwrap();
    let Some(ctx) = gpu() else { return };
    let dir = tiny(wtype);
    let md = ModelDir::open(&dir).unwrap_or_else(|e| panic!("{e}"));
    let model = md.model().unwrap_or_else(|e| panic!("{e}"));
    let cfg = &md.config;
    let f = &cfg.ftact;
    let grids = vec![Grid { t: 1, h: f.image_height / cfg.vision.patch, w: f.image_width / cfg.vision.patch }; cfg.n_images()];
    let max_prompt = cfg.max_prompt_len();
    let label = format!("{}{}", wtype.name(), if vision { "" } else { " (image tokens given)" });
    eprintln!("{label}:");
    let (g, mut pg_cpu) = PlanGraph::build(&model, &grids, max_prompt, Stages { vision, plan_kv: true, prefix: vision }).unwrap();
    let ptaps = taps(&g);
    let cpu = cpu_exec(g);
    let (g, mut pg_gpu) = PlanGraph::build(&model, &grids, max_prompt, Stages { vision, plan_kv: true, prefix: vision }).unwrap();
    let gpu = WgpuExec::with_context(ctx.clone(), g).unwrap_or_else(|e| panic!("{label}: {e}"));
    let mut pr = Pair { cpu, gpu, failures: Vec::new() };
    let prompts: Vec<Vec<i64>> = [f.max_instruction_tokens, 2, 9]
        .into_iter()
        .map(|n| {
            let instr: Vec<i64> = (0..n as i64).map(|i| 30 + (i * 37) % 400).collect();
            let mut ids = Vec::new();
            prompt::build(cfg, &instr, &grids, &mut ids).unwrap();
            ids
        })
        .collect();
    // every stage checks every parameter, the vision stage too: the first prompt's values
    pg_cpu.inputs(&model, &prompts[0], &grids, &mut pr.cpu).unwrap();
    match &pg_cpu.vision {
        Some(v) => {
            let pv = rand(77, v.n * model.vision.patch_embed.proj.cols);
            pr.write(v.pixel_values, &pv);
            run_tapped(&mut pr, &ptaps, v.stage, &pg_cpu.params, &[], &label, tol);
        }
        None => {
            let t = rand(78, pr.gpu.f32_mut(pg_cpu.image_tokens).len());
            pr.write(pg_cpu.image_tokens, &t);
        }
    }
    // the engine's form (with vision) prefills the template's prefix once, in its own stage
    if let Some(pf) = &pg_cpu.prefix {
        pg_cpu.prefix_inputs(&model, &mut pr.cpu);
        pg_gpu.prefix_inputs(&model, &mut pr.gpu);
        run_tapped(&mut pr, &ptaps, pf.stage, &pg_cpu.params, &[], &label, tol);
    }
    assert_eq!(pg_cpu.prefix.is_some(), vision, "{label}: the tiny template has tokens before its image");
    let mem: Vec<(BufId, usize)> = pg_cpu.mem_k.iter().chain(&pg_cpu.mem_v).map(|&b| (b, f.plan.spatial_tokens * f.action.as_ref().unwrap().hidden)).collect();
    for prompt_ids in &prompts {
        pg_cpu.inputs(&model, prompt_ids, &grids, &mut pr.cpu).unwrap();
        pg_gpu.inputs(&model, prompt_ids, &grids, &mut pr.gpu).unwrap();
        assert_eq!(pg_cpu.params, pg_gpu.params);
        let params = pg_cpu.params.clone();
        let l = format!("{label} L {}", prompt_ids.len());
        run_tapped(&mut pr, &ptaps, pg_cpu.prefill, &params, &[], &l, tol);
        run_tapped(&mut pr, &ptaps, pg_cpu.latents_stage, &params, &[], &l, tol);
        run_tapped(&mut pr, &ptaps, pg_cpu.spatial_stage, &params, &mem, &l, tol);
        if let Some(s) = pg_cpu.plan_kv_stage {
            run_tapped(&mut pr, &ptaps, s, &params, &[], &l, tol);
        }
    }
    // the act, on the plan memory of the last plan (the CPU's, so the act is compared alone)
    let (a, am) = (f.action.as_ref().unwrap(), model.action.as_ref().unwrap());
    let k = f.plan.spatial_tokens;
    let mut pm = ftact_model::action::PlanMemory::new(a, k);
    pg_cpu.read_memory(&pr.cpu, &mut pm);
    let (g, mut ag) = am.build(a, k).unwrap();
    let ataps = taps(&g);
    let cpu = cpu_exec(g);
    let (g, _) = am.build(a, k).unwrap();
    let gpu = WgpuExec::with_context(ctx.clone(), g).unwrap_or_else(|e| panic!("{label}: {e}"));
    let mut act = Pair { cpu, gpu, failures: std::mem::take(&mut pr.failures) };
    run_tapped(&mut act, &ataps, ag.tables, &[], &[], &format!("{label} act tables"), tol);
    ag.load_memory(&mut act.cpu, &pm);
    ag.load_memory(&mut act.gpu, &pm);
    let chunk = a.horizon * a.action_dim;
    for run in 0..2u64 {
        let (state, noise) = (rand(90 + run, a.action_dim), rand(95 + run, chunk));
        let mask: Vec<f32> = (0..a.action_dim).map(|i| if i == 3 && run == 1 { 0.0 } else { 1.0 }).collect();
        let freq = a.ctrl_freq + 5.0 * run as f32;
        ag.inputs(&mut act.cpu, &state, &mask, &noise, freq);
        ag.inputs(&mut act.gpu, &state, &mask, &noise, freq);
        run_tapped(&mut act, &ataps, ag.stage, &[], &[], &format!("{label} act {run}"), tol);
    }
    act.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn tiny_f32_graphs_match_the_cpu() {
    arch_parity(WType::F32, true, TOL);
}

#[test]
fn tiny_f32_graphs_from_image_tokens_match_the_cpu() {
    arch_parity(WType::F32, false, TOL);
}

#[test]
fn tiny_bf16_and_f16_graphs_match_the_cpu() {
    arch_parity(WType::BF16, true, TOL);
    arch_parity(WType::F16, true, TOL);
}

#[test]
fn tiny_q8_0_graphs_match_the_cpu_reference_kernels() {
    arch_parity(WType::Q8_0, true, TOL);
}
