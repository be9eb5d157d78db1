//! The ops the vision tower needs (model/src/arch/vision.rs, run by runtime/src/exec/wgpu.rs) vs the CPU kernels
//! (`ftact_kernels::ops`) on edge shapes: the row gather of the window permutation (exact),
//! the 2-D rotary in place on the q / k column blocks of a fused qkv (`mrope_strided_op` vs
//! `ops::mrope` with sections [hd/4, hd/4, 0] and inv_freq = cat(f, f)), and block-diagonal
//! attention over several windows and images in one dispatch (`attention_segments_op` vs
//! `ops::attention_full` per segment), odd widths and segments longer than one 128-row chunk
//! included. Tolerance: relative 1e-5 of the sum of |terms| of each output.
mod common;

use common::{check, rand_vec};
use ftact_gpu::{AttentionFull, GpuError};
use ftact_kernels::ops;
use ftact_kernels::pool::ThreadPool;

const REL: f32 = 1e-5;

#[test]
fn gather_rows_permutations_and_repeats() {
    let Some(ctx) = common::ctx() else { return };
    for &(src_rows, width) in &[(1usize, 1usize), (5, 7), (24, 33), (40, 144), (64, 1176)] {
        let src = rand_vec((src_rows * width) as u64, src_rows * width);
        let sb = ctx.tensor_from("src", &src).unwrap();
        // a permutation (reversed with a stride), then one with repeats and fewer rows
        let perm: Vec<usize> = (0..src_rows).map(|i| (i * 7 + 3) % src_rows).collect();
        let perm: Vec<usize> = if src_rows % 7 == 0 { (0..src_rows).rev().collect() } else { perm };
        let rep: Vec<usize> = (0..src_rows.div_ceil(2)).map(|i| (i * 3) % src_rows).collect();
        for idx in [perm, rep] {
            let t = ctx.index_table(&idx).unwrap();
            assert_eq!(t.rows, idx.len());
            let db = ctx.tensor("dst", idx.len() * width + 5).unwrap();
            ctx.write(&db, &vec![f32::NAN; idx.len() * width + 5]).unwrap();
            let op = ctx.gather_rows_op(&sb, &t, width, &db).unwrap();
            ctx.run(&[&op]).unwrap();
            let got = ctx.read(&db).unwrap();
            let want: Vec<f32> = idx.iter().flat_map(|&i| src[i * width..(i + 1) * width].iter().copied()).collect();
            assert_eq!(got[..want.len()], want[..], "gather src_rows={src_rows} width={width} idx={idx:?}");
            assert!(got[want.len()..].iter().all(|v| v.is_nan()), "gather wrote past its rows");
        }
    }
    // a permutation and its inverse restore the source (the ViT's window order and back)
    let (rows, width) = (13usize, 36usize);
    let src = rand_vec(99, rows * width);
    let perm: Vec<usize> = (0..rows).map(|i| (i * 5 + 2) % rows).collect();
    let mut inv = vec![0usize; rows];
    for (slot, &p) in perm.iter().enumerate() {
        inv[p] = slot;
    }
    let (sb, mid, back) = (ctx.tensor_from("src", &src).unwrap(), ctx.tensor("mid", rows * width).unwrap(), ctx.tensor("back", rows * width).unwrap());
    let (tp, ti) = (ctx.index_table(&perm).unwrap(), ctx.index_table(&inv).unwrap());
    let a = ctx.gather_rows_op(&sb, &tp, width, &mid).unwrap();
    let b = ctx.gather_rows_op(&mid, &ti, width, &back).unwrap();
    ctx.run(&[&a, &b]).unwrap();
    assert_eq!(ctx.read(&back).unwrap(), src, "inverse gather");
    // refusals at planning time: an index past the source, a too small destination, aliasing
    let small = ctx.tensor("small", 4 * width).unwrap();
    let e = ctx.gather_rows_op(&small, &tp, width, &mid).unwrap_err();
    assert!(matches!(&e, GpuError::Shape { op: "gather_rows", .. }) && e.to_string().contains("src"), "{e}");
    let e = ctx.gather_rows_op(&sb, &tp, width, &small).unwrap_err();
    assert!(e.to_string().contains("dst"), "{e}");
    assert!(ctx.gather_rows_op(&sb, &tp, width, &sb).is_err(), "src and dst must differ");
    assert!(ctx.index_table(&[]).is_err());
}

#[test]
fn rope_2d_in_place_on_fused_qkv() {
    let Some(ctx) = common::ctx() else { return };
    // (m, heads, hd): hd/4 row + hd/4 column frequencies; hd 80 is the 3b ViT's, 12 and 20 odd-ish
    for &(m, heads, hd) in &[(37usize, 3usize, 20usize), (16, 2, 16), (64, 16, 80), (5, 5, 12)] {
        let c = heads * hd;
        let mut f = vec![0f64; hd / 4];
        ops::rope_inv_freq(hd / 2, 10000.0, &mut f);
        let inv: Vec<f64> = [f.as_slice(), f.as_slice()].concat();
        // positions (row, col, 0) of patches of a grid up to 40 x 40
        let pos: Vec<i64> = (0..3 * m).map(|i| if i < 2 * m { ((i * 13 + 5) % 40) as i64 } else { 0 }).collect();
        let table = ctx.rope_table(&inv, 40).unwrap();
        let qkv = rand_vec((m * c) as u64, m * 3 * c);
        let xb = ctx.tensor_from("qkv", &qkv).unwrap();
        let pb = ctx.tensor("pos", 3 * m).unwrap();
        ctx.write_i32(&pb, &pos.iter().map(|&p| p as i32).collect::<Vec<_>>()).unwrap();
        let sections = [hd / 4, hd / 4, 0];
        let oq = ctx.mrope_strided_op(&xb, 0, 3 * c, m, heads, hd, &pb, sections, &table).unwrap();
        let ok = ctx.mrope_strided_op(&xb, c, 3 * c, m, heads, hd, &pb, sections, &table).unwrap();
        ctx.run(&[&oq, &ok]).unwrap();
        let got = ctx.read(&xb).unwrap();
        // CPU: split, rotate q and k, reassemble
        let mut want = qkv.clone();
        for part in 0..2 {
            let mut x: Vec<f32> = (0..m).flat_map(|r| qkv[r * 3 * c + part * c..][..c].iter().copied()).collect();
            ops::mrope(&mut x, m, heads, hd, &pos, sections, &inv);
            for r in 0..m {
                want[r * 3 * c + part * c..][..c].copy_from_slice(&x[r * c..(r + 1) * c]);
            }
        }
        let half = hd / 2;
        let scale: Vec<f32> = (0..qkv.len())
            .map(|i| {
                let (b, j) = (i / hd * hd, i % hd % half);
                qkv[b + j].abs() + qkv[b + j + half].abs()
            })
            .collect();
        check(&format!("rope 2-D m={m} heads={heads} hd={hd}"), &got, &want, &scale, REL);
        for r in 0..m {
            assert_eq!(got[r * 3 * c + 2 * c..][..c], qkv[r * 3 * c + 2 * c..][..c], "v block untouched");
        }
    }
    let (xb, pb) = (ctx.tensor("x", 10 * 48).unwrap(), ctx.tensor("pos", 30).unwrap());
    let t = ctx.rope_table(&[1.0; 8], 4).unwrap();
    assert!(ctx.mrope_strided_op(&xb, 0, 8, 10, 3, 16, &pb, [4, 4, 0], &t).is_err(), "stride < heads * hd");
    assert!(ctx.mrope_strided_op(&xb, 16, 48, 10, 3, 16, &pb, [4, 4, 0], &t).is_err(), "past the buffer");
}

/// Σ_p softmax_p · |v_p[d]| in f64: the sum of |terms| of each attention output.
fn attn_scale(q: &[f32], keys: &[&[f32]], vals: &[&[f32]], d: usize) -> f32 {
    let hd = q.len();
    let s: Vec<f64> = keys.iter().map(|k| q.iter().zip(k.iter()).map(|(a, b)| (*a as f64) * (*b as f64)).sum::<f64>() / (hd as f64).sqrt()).collect();
    let mx = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = s.iter().map(|v| (v - mx).exp()).collect();
    let z: f64 = e.iter().sum();
    e.iter().zip(vals).map(|(p, v)| p / z * (v[d] as f64).abs()).sum::<f64>() as f32
}

#[test]
fn attention_segments_windows_and_images() {
    let Some(ctx) = common::ctx() else { return };
    let pool = ThreadPool::new(1);
    // (heads, hd, segment lengths): ViT-like windows (64-row windows of a 16x16 grid, padded
    // windows of 4/8/16 rows), whole images, single-row segments, segments of > 128 rows
    let cases: &[(usize, usize, &[usize])] =
        &[(2, 16, &[16, 8, 16, 8, 4, 4]), (3, 20, &[1, 40, 7, 1, 130]), (16, 80, &[64, 64, 64, 64]), (5, 12, &[300, 3, 200]), (1, 256, &[129, 2])];
    for &(heads, hd, lens) in cases {
        let c = heads * hd;
        let n: usize = lens.iter().sum();
        let mut segs = Vec::new();
        let mut s0 = 0;
        for &l in lens {
            segs.push((s0, l));
            s0 += l;
        }
        let table = ctx.segment_table(&segs, n).unwrap();
        assert_eq!((table.rows, table.segments, table.longest), (n, lens.len(), *lens.iter().max().unwrap()));
        let qkv: Vec<f32> = rand_vec((n * c) as u64 + 1, n * 3 * c).iter().map(|v| v * 2.0).collect();
        let qb = ctx.tensor_from("qkv", &qkv).unwrap();
        let ob = ctx.tensor("out", n * c).unwrap();
        ctx.write(&ob, &vec![f32::NAN; n * c]).unwrap();
        let a = AttentionFull { q: &qb, q_off: 0, q_stride: 3 * c, m: n, k: &qb, k_off: c, v: &qb, v_off: 2 * c, kv_stride: 3 * c, n, heads, head_dim: hd };
        let op = ctx.attention_segments_op(a, &table, &ob).unwrap();
        ctx.run(&[&op]).unwrap();
        let got = ctx.read(&ob).unwrap();
        let mut want = vec![0f32; n * c];
        let mut scale = vec![0f32; n * c];
        let mut scores = vec![0f32; pool.n_threads() * n];
        for &(s, l) in &segs {
            let q = &qkv[s * 3 * c..];
            ops::attention_full(&pool, q, 3 * c, l, &q[c..], &q[2 * c..], 3 * c, l, heads, hd, &mut scores, &mut want[s * c..(s + l) * c]);
            for r in s..s + l {
                for h in 0..heads {
                    let keys: Vec<&[f32]> = (s..s + l).map(|p| &qkv[p * 3 * c + c + h * hd..][..hd]).collect();
                    let vals: Vec<&[f32]> = (s..s + l).map(|p| &qkv[p * 3 * c + 2 * c + h * hd..][..hd]).collect();
                    let qr = &qkv[r * 3 * c + h * hd..][..hd];
                    for d in 0..hd {
                        scale[r * c + h * hd + d] = attn_scale(qr, &keys, &vals, d);
                    }
                }
            }
        }
        check(&format!("attention_segments heads={heads} hd={hd} segments={lens:?}"), &got, &want, &scale, REL);
    }
    // refusals: tables that do not partition the rows, a table of the wrong row count
    assert!(ctx.segment_table(&[(0, 3), (4, 2)], 6).is_err(), "gap");
    assert!(ctx.segment_table(&[(0, 3), (3, 2)], 6).is_err(), "rows not covered");
    assert!(ctx.segment_table(&[(0, 3), (3, 0), (3, 3)], 6).is_err(), "empty segment");
    assert!(ctx.segment_table(&[(0, 7)], 6).is_err(), "past the rows");
    let t = ctx.segment_table(&[(0, 2), (2, 2)], 4).unwrap();
    let (qb, ob) = (ctx.tensor("qkv", 5 * 3 * 16).unwrap(), ctx.tensor("out", 5 * 16).unwrap());
    let a = AttentionFull { q: &qb, q_off: 0, q_stride: 48, m: 5, k: &qb, k_off: 16, v: &qb, v_off: 32, kv_stride: 48, n: 5, heads: 1, head_dim: 16 };
    let e = ctx.attention_segments_op(a, &t, &ob).unwrap_err();
    assert!(e.to_string().contains("segment table"), "{e}");
}

#[test]
fn buffers_ops_and_readbacks_of_another_context_are_refused() {
    // wgpu ids are per instance: without the context stamp a buffer of one context would
    // alias one of another (or panic inside wgpu) — the ViT's per-frame forward gets a
    // context argument, so this is checked, not assumed.
    let Some(ctx) = common::ctx() else { return };
    let other = ftact_gpu::GpuContext::new().unwrap();
    let (a, b) = (ctx.tensor("a", 8).unwrap(), ctx.tensor("b", 8).unwrap());
    let op = ctx.copy_op(&a, 0, &b, 0, 8).unwrap();
    let rb = ctx.readback(&b, 8).unwrap();
    assert!(ctx.owns(&op) && !other.owns(&op));
    // planning with another context's buffers or weights
    let e = other.copy_op(&a, 0, &b, 0, 8).unwrap_err();
    assert!(e.to_string().contains("another context"), "{e}");
    let w = ctx.upload_weight("w", &[0u8; 4 * 8], ftact_gpu::WType::F32, 1, 8).unwrap();
    let (x, y) = (other.tensor("x", 8).unwrap(), other.tensor("y", 1).unwrap());
    assert!(other.matmul_op(&w, &x, &y, 1).unwrap_err().to_string().contains("another context"));
    let e = other.write(&a, &[1.0; 8]).unwrap_err();
    assert!(e.to_string().contains("another context"), "{e}");
    assert!(other.write_i32(&a, &[1; 8]).is_err());
    assert!(other.readback(&a, 8).is_err());
    let e = other.run(&[&op]).unwrap_err();
    assert!(e.to_string().contains("another context"), "{e}");
    let mut host = [0f32; 8];
    assert!(other.run_and_read(&[], &mut [(&rb, &mut host[..])]).is_err());
    // and the owner still runs them
    ctx.write(&a, &[2.0; 8]).unwrap();
    ctx.run_list_and_read(std::slice::from_ref(&op), &mut [(&rb, &mut host[..])]).unwrap();
    assert_eq!(host, [2.0; 8]);
}
