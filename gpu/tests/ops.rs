//! Every non-matmul op vs the CPU kernel (`ftact_kernels::ops`) on edge shapes.
//! Tolerance: relative 1e-5 of the sum of |terms| of each output.
mod common;

use common::{check, rand_vec};
use ftact_gpu::{Act, AttentionFull, AttentionShape};
use ftact_kernels::ops;
use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{WType, WVec};

const REL: f32 = 1e-5;

#[test]
fn norms_odd_widths_all_formats() {
    let Some(ctx) = common::ctx() else { return };
    for f in [WType::F32, WType::F16, WType::BF16] {
        for &(m, d) in &[(1usize, 1usize), (3, 7), (5, 257), (2, 1001), (4, 3584)] {
            let x: Vec<f32> = rand_vec((m * d) as u64, m * d).iter().map(|v| v * 3.0 + 0.5).collect();
            let wv: Vec<f32> = rand_vec(d as u64 + 9, d);
            let mut wb = Vec::new();
            ftact_quant::encode_all(f, &wv, &mut wb);
            let w = ctx.upload_vector("norm w", &wb, f, d).unwrap();
            let xb = ctx.tensor_from("x", &x).unwrap();
            let ob = ctx.tensor("out", m * d).unwrap();
            for (name, eps) in [("rmsnorm", 1e-6f32), ("varnorm", 1e-5)] {
                let op = if name == "rmsnorm" { ctx.rmsnorm_op(&xb, &w, eps, &ob, m) } else { ctx.varnorm_op(&xb, &w, eps, &ob, m) }.unwrap();
                ctx.write(&ob, &vec![f32::NAN; m * d]).unwrap();
                ctx.run(&[&op]).unwrap();
                let got = ctx.read(&ob).unwrap();
                let mut want = vec![0.0f32; m * d];
                let wvec = WVec { bytes: &wb, wtype: f, len: d };
                if name == "rmsnorm" {
                    ops::rmsnorm(&x, wvec, eps, &mut want)
                } else {
                    ops::varnorm(&x, wvec, eps, &mut want)
                }
                let scale: Vec<f32> = want.iter().map(|v| v.abs()).collect();
                check(&format!("{name} {f} m={m} d={d}"), &got, &want, &scale, REL);
            }
        }
    }
}

#[test]
fn activations_bias_residual() {
    let Some(ctx) = common::ctx() else { return };
    for &len in &[1usize, 255, 257, 70_001] {
        // wide range so the tails (exp overflow, erfc tail) are exercised
        let x: Vec<f32> = rand_vec(len as u64, len).iter().map(|v| v * 12.0).collect();
        let xb = ctx.tensor("x", len).unwrap();
        for act in Act::ALL {
            let op = ctx.act_op(act, &xb, len).unwrap();
            ctx.write(&xb, &x).unwrap();
            ctx.run(&[&op]).unwrap();
            let got = ctx.read(&xb).unwrap();
            let mut want = x.clone();
            match act {
                Act::Silu => ops::silu(&mut want),
                Act::Sigmoid => ops::sigmoid(&mut want),
                Act::Relu => ops::relu(&mut want),
                Act::GeluErf => ops::gelu_erf(&mut want),
                Act::GeluTanh => ops::gelu_tanh(&mut want),
            }
            // sigmoid's output is not proportional to x: its terms are 1 and exp(-x)
            let scale: Vec<f32> = x.iter().zip(&want).map(|(a, b)| if act == Act::Sigmoid { b.abs() } else { a.abs() + b.abs() }).collect();
            check(&format!("{act:?} len={len}"), &got, &want, &scale, REL);
        }
        let up = rand_vec(len as u64 + 1, len);
        let ub = ctx.tensor_from("up", &up).unwrap();
        let op = ctx.silu_mul_op(&xb, &ub, len).unwrap();
        ctx.write(&xb, &x).unwrap();
        ctx.run(&[&op]).unwrap();
        let mut want = x.clone();
        ops::silu_mul(&mut want, &up);
        let scale: Vec<f32> = x.iter().zip(&up).map(|(a, b)| (a * b).abs()).collect();
        check(&format!("silu_mul len={len}"), &ctx.read(&xb).unwrap(), &want, &scale, REL);
        let op = ctx.add_op(&xb, &ub, len).unwrap();
        ctx.write(&xb, &x).unwrap();
        ctx.run(&[&op]).unwrap();
        let want: Vec<f32> = x.iter().zip(&up).map(|(a, b)| a + b).collect();
        let scale: Vec<f32> = x.iter().zip(&up).map(|(a, b)| a.abs() + b.abs()).collect();
        check(&format!("add len={len}"), &ctx.read(&xb).unwrap(), &want, &scale, REL);
    }
    for f in [WType::F32, WType::F16, WType::BF16] {
        for &(m, n) in &[(1usize, 1usize), (3, 33), (130, 257)] {
            let y = rand_vec((m + n) as u64, m * n);
            let bv = rand_vec(n as u64 * 3, n);
            let mut bb = Vec::new();
            ftact_quant::encode_all(f, &bv, &mut bb);
            let b = ctx.upload_vector("b", &bb, f, n).unwrap();
            let yb = ctx.tensor_from("y", &y).unwrap();
            let op = ctx.add_bias_op(&yb, &b, m).unwrap();
            ctx.run(&[&op]).unwrap();
            let mut want = y.clone();
            ops::add_bias(&mut want, WVec { bytes: &bb, wtype: f, len: n });
            let scale: Vec<f32> = y.iter().zip(&want).map(|(a, b)| a.abs() + (b - a).abs()).collect();
            check(&format!("add_bias {f} m={m} n={n}"), &ctx.read(&yb).unwrap(), &want, &scale, REL);
        }
    }
}

#[test]
fn softmax_long_rows() {
    let Some(ctx) = common::ctx() else { return };
    for &(rows, n) in &[(1usize, 1usize), (3, 5), (2, 4096), (7, 1023)] {
        let x: Vec<f32> = rand_vec((rows * n) as u64, rows * n).iter().map(|v| v * 20.0).collect();
        let xb = ctx.tensor_from("x", &x).unwrap();
        let op = ctx.softmax_op(&xb, rows, n).unwrap();
        ctx.run(&[&op]).unwrap();
        let mut want = x.clone();
        for r in want.chunks_exact_mut(n) {
            ops::softmax(r);
        }
        let scale: Vec<f32> = want.iter().map(|v| v.abs()).collect();
        check(&format!("softmax rows={rows} n={n}"), &ctx.read(&xb).unwrap(), &want, &scale, REL);
    }
}

#[test]
fn mrope_sections_large_positions() {
    let Some(ctx) = common::ctx() else { return };
    for &(m, heads, hd, sections) in &[(5usize, 3usize, 128usize, [16usize, 24, 24]), (1, 2, 64, [32, 0, 0]), (9, 4, 80, [10, 15, 15])] {
        let mut inv = vec![0.0f64; hd / 2];
        ops::rope_inv_freq(hd, 1_000_000.0, &mut inv);
        let npos = 5000;
        let table = ctx.rope_table(&inv, npos).unwrap();
        let x = rand_vec((m * heads * hd) as u64, m * heads * hd);
        // three axes with different, large positions (> 1000)
        let pos: Vec<i64> = (0..3 * m).map(|i| (1003 + 397 * i % 3900) as i64).collect();
        let xb = ctx.tensor_from("x", &x).unwrap();
        let pb = ctx.tensor("pos", 3 * m).unwrap();
        ctx.write_i32(&pb, &pos.iter().map(|&p| p as i32).collect::<Vec<_>>()).unwrap();
        let op = ctx.mrope_op(&xb, m, heads, hd, &pb, sections, &table).unwrap();
        ctx.run(&[&op]).unwrap();
        let mut want = x.clone();
        ops::mrope(&mut want, m, heads, hd, &pos, sections, &inv);
        let half = hd / 2;
        let scale: Vec<f32> = (0..x.len())
            .map(|i| {
                let (b, j) = (i / hd * hd, i % hd % half);
                x[b + j].abs() + x[b + j + half].abs()
            })
            .collect();
        check(&format!("mrope m={m} heads={heads} hd={hd} {sections:?}"), &ctx.read(&xb).unwrap(), &want, &scale, REL);
    }
}

/// Σ_p softmax_p · |v_p[d]| in f64: the sum of |terms| of each attention output.
fn attn_scale(q: &[f32], keys: &[Vec<f32>], vals: &[Vec<f32>], d: usize) -> f32 {
    let hd = q.len();
    let s: Vec<f64> = keys.iter().map(|k| q.iter().zip(k).map(|(a, b)| (*a as f64) * (*b as f64)).sum::<f64>() / (hd as f64).sqrt()).collect();
    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = s.iter().map(|v| (v - mx).exp()).collect();
    let z: f64 = e.iter().sum();
    (e.iter().zip(vals).map(|(p, v)| p / z * (v[d] as f64).abs()).sum::<f64>()) as f32
}

#[test]
fn attention_causal_gqa() {
    let Some(ctx) = common::ctx() else { return };
    let pool = ThreadPool::new(1);
    // (n_heads, kv_heads): GQA ratios 1, 2, 7
    for &(nh, kvh, hd) in &[(4usize, 4usize, 64usize), (4, 2, 128), (14, 2, 64)] {
        for &(m, start) in &[(1usize, 0usize), (1, 300), (9, 0), (7, 131), (33, 250)] {
            let cap = start + m + 5;
            let q = rand_vec((nh * m + start) as u64, m * nh * hd);
            let kc = rand_vec(11 + cap as u64, kvh * cap * hd);
            let vc = rand_vec(12 + cap as u64, kvh * cap * hd);
            let (qb, kb, vb) = (ctx.tensor_from("q", &q).unwrap(), ctx.tensor_from("k", &kc).unwrap(), ctx.tensor_from("v", &vc).unwrap());
            let ob = ctx.tensor("out", m * nh * hd).unwrap();
            let shape = AttentionShape { m, n_heads: nh, kv_heads: kvh, head_dim: hd, cap };
            // planned at start 0, moved to the step's start (as a decode loop does)
            let op = ctx.attention_op(&qb, &kb, &vb, &ob, shape, 0).unwrap();
            op.set_start(start).unwrap();
            assert!(op.set_start(cap - m + 1).is_err());
            ctx.run(&[&op]).unwrap();
            let got = ctx.read(&ob).unwrap();
            let mut want = vec![0.0f32; m * nh * hd];
            let mut scores = vec![0.0f32; pool.n_threads() * cap];
            ops::attention(ops::attention_row, &pool, &q, m, nh, kvh, hd, &kc, &vc, cap, start, &mut scores, &mut want);
            let mut scale = vec![0.0f32; want.len()];
            for r in 0..m {
                for h in 0..nh {
                    let g = h / (nh / kvh);
                    let len = start + r + 1;
                    let keys: Vec<Vec<f32>> = (0..len).map(|p| kc[(g * cap + p) * hd..][..hd].to_vec()).collect();
                    let vals: Vec<Vec<f32>> = (0..len).map(|p| vc[(g * cap + p) * hd..][..hd].to_vec()).collect();
                    let qr = &q[(r * nh + h) * hd..][..hd];
                    for d in 0..hd {
                        scale[(r * nh + h) * hd + d] = attn_scale(qr, &keys, &vals, d);
                    }
                }
            }
            check(&format!("attention nh={nh} kvh={kvh} hd={hd} m={m} start={start}"), &got, &want, &scale, REL);
        }
    }
}

#[test]
fn attention_full_strided() {
    let Some(ctx) = common::ctx() else { return };
    let pool = ThreadPool::new(1);
    // (heads, hd, m, n, fused self-attention?)
    for &(heads, hd, m, n, fused) in &[(4usize, 80usize, 37usize, 37usize, true), (16, 64, 20, 6, false), (2, 32, 3, 300, false), (1, 256, 1, 129, true)] {
        let width = heads * hd;
        let (qbuf, q_off, q_stride, kvbuf, k_off, v_off, kv_stride);
        if fused {
            // one [n, 3 * width] qkv buffer with rows [q | k | v]
            let qkv = rand_vec((heads * n) as u64, n * 3 * width);
            qbuf = qkv.clone();
            kvbuf = qkv;
            (q_off, q_stride, k_off, v_off, kv_stride) = (0, 3 * width, width, 2 * width, 3 * width);
        } else {
            // queries [m, width + 8] (padded rows), keys/values fused [n, 2 * width]
            qbuf = rand_vec(5 + m as u64, m * (width + 8));
            kvbuf = rand_vec(6 + n as u64, n * 2 * width);
            (q_off, q_stride, k_off, v_off, kv_stride) = (0, width + 8, 0, width, 2 * width);
        }
        let qb = ctx.tensor_from("q", &qbuf).unwrap();
        let kvb = ctx.tensor_from("kv", &kvbuf).unwrap();
        let ob = ctx.tensor("out", m * width).unwrap();
        let op = ctx
            .attention_full_op(AttentionFull { q: &qb, q_off, q_stride, m, k: &kvb, k_off, v: &kvb, v_off, kv_stride, n, heads, head_dim: hd }, &ob)
            .unwrap();
        ctx.run(&[&op]).unwrap();
        let got = ctx.read(&ob).unwrap();
        let mut want = vec![0.0f32; m * width];
        let mut scores = vec![0.0f32; pool.n_threads() * n];
        ops::attention_full(&pool, &qbuf[q_off..], q_stride, m, &kvbuf[k_off..], &kvbuf[v_off..], kv_stride, n, heads, hd, &mut scores, &mut want);
        let mut scale = vec![0.0f32; want.len()];
        for r in 0..m {
            for h in 0..heads {
                let keys: Vec<Vec<f32>> = (0..n).map(|p| kvbuf[k_off + p * kv_stride + h * hd..][..hd].to_vec()).collect();
                let vals: Vec<Vec<f32>> = (0..n).map(|p| kvbuf[v_off + p * kv_stride + h * hd..][..hd].to_vec()).collect();
                let qr = &qbuf[q_off + r * q_stride + h * hd..][..hd];
                for d in 0..hd {
                    scale[r * width + h * hd + d] = attn_scale(qr, &keys, &vals, d);
                }
            }
        }
        check(&format!("attention_full heads={heads} hd={hd} m={m} n={n} fused={fused}"), &got, &want, &scale, REL);
    }
}

#[test]
fn kv_append_and_plan_extraction() {
    let Some(ctx) = common::ctx() else { return };
    let (nh, kvh, hd, cap) = (6usize, 2usize, 16usize, 40usize);
    let width = (nh + 2 * kvh) * hd; // fused qkv row [q | k | v]
    let kc0 = rand_vec(1, kvh * cap * hd);
    let vc0 = rand_vec(2, kvh * cap * hd);
    let kb = ctx.tensor_from("k", &kc0).unwrap();
    let vb = ctx.tensor_from("v", &vc0).unwrap();
    let (mut kc, mut vc) = (kc0.clone(), vc0.clone());
    let srcb = ctx.tensor("qkv", 7 * width).unwrap();
    // one planned op, reused at growing positions (prefill 7 rows, then decode-like steps use m=1)
    let op7 = ctx.kv_append_op(&srcb, nh * hd, (nh + kvh) * hd, width, 7, &kb, &vb, kvh, hd, cap, 0).unwrap();
    let op1 = ctx.kv_append_op(&srcb, nh * hd, (nh + kvh) * hd, width, 1, &kb, &vb, kvh, hd, cap, 0).unwrap();
    let mut pos = 0;
    for (step, m) in [7usize, 1, 1, 7, 1].into_iter().enumerate() {
        let src = rand_vec(100 + step as u64, m * width);
        ctx.write(&srcb, &src).unwrap();
        let op = if m == 7 { &op7 } else { &op1 };
        op.set_start(pos).unwrap();
        ctx.run(&[op]).unwrap();
        for r in 0..m {
            for g in 0..kvh {
                for d in 0..hd {
                    kc[(g * cap + pos + r) * hd + d] = src[r * width + nh * hd + g * hd + d];
                    vc[(g * cap + pos + r) * hd + d] = src[r * width + (nh + kvh) * hd + g * hd + d];
                }
            }
        }
        pos += m;
    }
    assert_eq!(ctx.read(&kb).unwrap()[..kc.len()], kc[..], "k cache after appends");
    assert_eq!(ctx.read(&vb).unwrap()[..vc.len()], vc[..], "v cache after appends");
    assert!(op7.set_start(cap - 6).is_err(), "append past capacity must be refused");
    // plan KV: K = 5 spatial positions starting at 12, K then V stacked in one buffer
    let (p0, kk) = (12usize, 5usize);
    let out = ctx.tensor("plan kv", 2 * kk * kvh * hd + 3).unwrap();
    let ek = ctx.kv_extract_op(&kb, kvh, hd, cap, p0, kk, &out, 0).unwrap();
    let ev = ctx.kv_extract_op(&vb, kvh, hd, cap, p0, kk, &out, kk * kvh * hd).unwrap();
    ctx.run(&[&ek, &ev]).unwrap();
    let got = ctx.read(&out).unwrap();
    let mut want = Vec::new();
    for cache in [&kc, &vc] {
        for i in 0..kk {
            for g in 0..kvh {
                want.extend_from_slice(&cache[(g * cap + p0 + i) * hd..][..hd]);
            }
        }
    }
    assert_eq!(got[..want.len()], want[..], "plan KV extraction");
}

#[test]
fn kv_append_split_copy_and_moving_extraction() {
    // The ops the text decoder and the plan need (model/src/arch, run by runtime/src/exec/wgpu.rs): keys and values from separate
    // projections, a contiguous copy whose source offset moves per step, and plan-KV
    // extraction at a position set per step. All exact.
    let Some(ctx) = common::ctx() else { return };
    let (kvh, hd, cap, m) = (3usize, 8usize, 30usize, 4usize);
    let row = kvh * hd;
    let kb = ctx.tensor("k cache", kvh * cap * hd).unwrap();
    let vb = ctx.tensor("v cache", kvh * cap * hd).unwrap();
    let ks = rand_vec(11, m * row);
    let vs = rand_vec(12, m * row);
    let ksb = ctx.tensor_from("k src", &ks).unwrap();
    let vsb = ctx.tensor_from("v src", &vs).unwrap();
    let app = ctx.kv_append_split_op(&ksb, &vsb, 0, 0, row, m, &kb, &vb, kvh, hd, cap, 0).unwrap();
    let out = ctx.tensor("plan", 2 * m * row).unwrap();
    let ext = ctx.kv_extract_op(&kb, kvh, hd, cap, 0, m, &out, 0).unwrap();
    let extv = ctx.kv_extract_op(&vb, kvh, hd, cap, 0, m, &out, m * row).unwrap();
    for start in [0usize, 5, cap - m] {
        app.set_start(start).unwrap();
        ext.set_start(start).unwrap();
        extv.set_start(start).unwrap();
        ctx.run(&[&app, &ext, &extv]).unwrap();
        let got = ctx.read(&out).unwrap();
        // extraction flattens head-major per position: exactly the sources
        assert_eq!(got[..m * row], ks[..], "keys at start {start}");
        assert_eq!(got[m * row..2 * m * row], vs[..], "values at start {start}");
        let kc = ctx.read(&kb).unwrap();
        for r in 0..m {
            for g in 0..kvh {
                for d in 0..hd {
                    assert_eq!(kc[(g * cap + start + r) * hd + d], ks[r * row + g * hd + d]);
                }
            }
        }
    }
    assert!(ext.set_start(cap - m + 1).is_err(), "extraction past the cache");
    assert!(app.set_start(cap - m + 1).is_err(), "append past the cache");

    let src = rand_vec(13, 100);
    let sb = ctx.tensor_from("src", &src).unwrap();
    let dst0 = rand_vec(14, 50);
    let db = ctx.tensor_from("dst", &dst0).unwrap();
    let cp = ctx.copy_op(&sb, 3, &db, 7, 20).unwrap();
    for off in [3usize, 0, 80] {
        cp.set_start(off).unwrap();
        ctx.run(&[&cp]).unwrap();
        let got = ctx.read(&db).unwrap();
        let mut want = dst0.clone();
        want[7..27].copy_from_slice(&src[off..off + 20]);
        assert_eq!(got[..50], want[..], "copy from {off}");
    }
    assert!(cp.set_start(81).is_err(), "copy past the source");
    assert!(ctx.copy_op(&sb, 0, &db, 40, 20).is_err(), "copy past the destination");
}
