//! matmul / matvec kernels vs the scalar CPU kernel for every weight format and kernel variant
//! on edge shapes. Tolerance: relative 1e-5 of Σ|x_i·w_i| per output.
mod common;

use ftact_gpu::{GpuContext, MatmulKernel};
use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{Activations, Kernels, WMat, WType};

const MS: [usize; 5] = [1, 2, 7, 64, 130];
const KS: [usize; 5] = [32, 64, 96, 1000, 1024];
const NS: [usize; 4] = [1, 3, 33, 256];

fn kernels(ctx: &GpuContext) -> Vec<MatmulKernel> {
    let mut v = vec![MatmulKernel::Tiled, MatmulKernel::MatvecWorkgroup];
    if ctx.has_subgroup() {
        v.push(MatmulKernel::MatvecSubgroup);
    }
    v
}

fn run_format(wt: WType) {
    let Some(ctx) = common::ctx() else { return };
    let pool = ThreadPool::new(1);
    // the GPU keeps f32 activations: compare with the exact q8_0 path
    let cpu = Kernels::scalar().with_activations(Activations::F32);
    let mut ran = 0;
    for &k in &KS {
        for &n in &NS {
            let wf = common::rand_vec((k * 7919 + n) as u64, n * k);
            let mut bytes = Vec::new();
            ftact_quant::encode_mat(wt, &wf, k, &mut bytes);
            let rb = wt.row_bytes(k);
            // decoded weights, for the per-output tolerance scale
            let mut wd = vec![0.0f32; n * k];
            for r in 0..n {
                wt.decode_into(&bytes[r * rb..(r + 1) * rb], 0, &mut wd[r * k..(r + 1) * k]);
            }
            let w = ctx.upload_weight("w", &bytes, wt, n, k).unwrap();
            for &m in &MS {
                let x = common::rand_vec((m * 31 + k) as u64, m * k);
                let mut want = vec![0.0f32; m * n];
                cpu.matmul(&pool, &x, m, WMat { bytes: &bytes, wtype: wt, rows: n, cols: k }, &mut want);
                let scale: Vec<f32> = (0..m * n)
                    .map(|i| {
                        let (r, c) = (i / n, i % n);
                        x[r * k..(r + 1) * k].iter().zip(&wd[c * k..(c + 1) * k]).map(|(a, b)| (a * b).abs()).sum()
                    })
                    .collect();
                let xb = ctx.tensor_from("x", &x).unwrap();
                let yb = ctx.tensor("y", m * n).unwrap();
                let rbk = ctx.readback(&yb, m * n).unwrap();
                for kern in kernels(ctx) {
                    let op = ctx.matmul_op_with(kern, &w, &xb, &yb, m).unwrap();
                    ctx.write(&yb, &vec![f32::NAN; m * n]).unwrap();
                    let mut got = vec![0.0f32; m * n];
                    ctx.run_and_read(&[&op], &mut [(&rbk, &mut got)]).unwrap();
                    common::check(&format!("{wt} {kern:?} m={m} k={k} n={n}"), &got, &want, &scale, 1e-5);
                    ran += 1;
                }
            }
        }
    }
    println!("{wt}: {ran} matmul cases on {}", ctx.report().name);
}

#[test]
fn matmul_f32() {
    run_format(WType::F32);
}
#[test]
fn matmul_f16() {
    run_format(WType::F16);
}
#[test]
fn matmul_bf16() {
    run_format(WType::BF16);
}
#[test]
fn matmul_q8_0() {
    run_format(WType::Q8_0);
}

/// Plan once, run many: the same ops (bind groups made once) over new inputs, two matmuls in
/// one submission, only the final output read back.
#[test]
fn plan_once_run_many() {
    let Some(ctx) = common::ctx() else { return };
    let pool = ThreadPool::new(1);
    // the GPU keeps f32 activations: compare with the exact q8_0 path
    let cpu = Kernels::scalar().with_activations(Activations::F32);
    let (m, k, h, n) = (3, 96, 40, 17);
    let w1f = common::rand_vec(1, h * k);
    let w2f = common::rand_vec(2, n * h);
    let mut b1 = Vec::new();
    let mut b2 = Vec::new();
    ftact_quant::encode_mat(WType::BF16, &w1f, k, &mut b1);
    ftact_quant::encode_mat(WType::F16, &w2f, h, &mut b2);
    let w1 = ctx.upload_weight("w1", &b1, WType::BF16, h, k).unwrap();
    let w2 = ctx.upload_weight("w2", &b2, WType::F16, n, h).unwrap();
    let x = ctx.tensor("x", m * k).unwrap();
    let t = ctx.tensor("t", m * h).unwrap();
    let y = ctx.tensor("y", m * n).unwrap();
    let op1 = ctx.matmul_op(&w1, &x, &t, m).unwrap();
    let op2 = ctx.matmul_op(&w2, &t, &y, m).unwrap();
    let rb = ctx.readback(&y, m * n).unwrap();
    let mut got = vec![0.0f32; m * n];
    for step in 0..3 {
        let xs = common::rand_vec(100 + step, m * k);
        ctx.write(&x, &xs).unwrap();
        ctx.run_and_read(&[&op1, &op2], &mut [(&rb, &mut got)]).unwrap();
        let mut tv = vec![0.0f32; m * h];
        let mut want = vec![0.0f32; m * n];
        cpu.matmul(&pool, &xs, m, WMat { bytes: &b1, wtype: WType::BF16, rows: h, cols: k }, &mut tv);
        cpu.matmul(&pool, &tv, m, WMat { bytes: &b2, wtype: WType::F16, rows: n, cols: h }, &mut want);
        let scale: Vec<f32> = want.iter().map(|v| v.abs() + 1e-2).collect();
        common::check(&format!("step {step}"), &got, &want, &scale, 1e-4);
    }
}
