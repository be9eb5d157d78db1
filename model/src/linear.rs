//! The linear-layer abstraction the model calls. A `Linear` is a borrowed weight view (any
//! storage format the kernels know) and an optional bias; how the product is computed (format,
//! ISA, backend) lives below this line in `ftact_kernels`, never as branches in model code.

use ftact_kernels::pool::ThreadPool;
use ftact_kernels::{ops, Kernels, WMat, WVec};

use crate::error::Result;
use crate::store::Store;

/// Compute resources a forward pass runs on: the resolved kernel table and the worker pool.
pub struct Ctx {
    pub kernels: Kernels,
    pub pool: ThreadPool,
}

impl Ctx {
    pub fn new(threads: usize) -> Ctx {
        Ctx { kernels: Kernels::detect(), pool: ThreadPool::new(threads) }
    }
}

/// y = x·Wᵀ (+ b), PyTorch `nn.Linear` semantics.
#[derive(Clone, Copy, Debug)]
pub struct Linear<'a> {
    pub weight: WMat<'a>,       // [out, in]
    pub bias: Option<WVec<'a>>, // [out]
}

impl<'a> Linear<'a> {
    /// `{prefix}.weight` [out, in] and, when `bias`, `{prefix}.bias` [out].
    pub fn load(st: &'a Store, prefix: &str, out: usize, inp: usize, bias: bool) -> Result<Linear<'a>> {
        let weight = st.mat(&format!("{prefix}.weight"), out, inp)?;
        let bias = if bias { Some(st.vec(&format!("{prefix}.bias"), out)?) } else { None };
        Ok(Linear { weight, bias })
    }

    pub fn out_features(&self) -> usize {
        self.weight.rows
    }

    /// x: f32 [m, in] → y: f32 [m, out]
    pub fn forward(&self, ctx: &Ctx, x: &[f32], m: usize, y: &mut [f32]) {
        let n = self.weight.rows;
        ctx.kernels.matmul(&ctx.pool, x, m, self.weight, &mut y[..m * n]);
        if let Some(b) = self.bias {
            ops::add_bias(&mut y[..m * n], b);
        }
    }
}
