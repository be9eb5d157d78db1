//! The linear-layer weights the architectures hold: a borrowed weight view (any storage format
//! the kernels know) and an optional bias. How the product is computed (format, ISA, backend)
//! is the executors' business (graph.rs `Op::Linear`), never a branch in model code.

use ftact_kernels::{WMat, WVec};

use crate::error::Result;
use crate::store::Store;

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
}
