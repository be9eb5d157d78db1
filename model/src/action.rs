//! The RDT-1B-style action model's weights (`action.*`, DESIGN §1.3; names as
//! thu-ml/RoboticsDiffusionTransformer so RDT weights import by renaming). Opening a model with
//! an `action` section checks every tensor here; the forward pass and the samplers arrive with
//! the action issue.

use ftact_kernels::{WMat, WVec};

use crate::config::ActionConfig;
use crate::error::Result;
use crate::linear::Linear;
use crate::store::Store;

/// `mlp.0` → SiLU → `mlp.2` over a 256-wide sinusoid.
pub struct Embedder<'a> {
    pub mlp0: Linear<'a>, // [D, 256] + bias
    pub mlp2: Linear<'a>, // [D, D] + bias
}

pub struct SelfAttn<'a> {
    pub qkv: Linear<'a>,   // [3D, D] + bias, rows [q | k | v]
    pub proj: Linear<'a>,  // [D, D] + bias
    pub q_norm: WVec<'a>,  // [D/heads]
    pub k_norm: WVec<'a>,  // [D/heads]
}

pub struct CrossAttn<'a> {
    pub q: Linear<'a>,    // [D, D] + bias
    pub kv: Linear<'a>,   // [2D, D] + bias, rows [k | v] (the state token's key and value)
    pub proj: Linear<'a>, // [D, D] + bias
    pub q_norm: WVec<'a>, // [D/heads]
    pub k_norm: WVec<'a>, // [D/heads]
}

pub struct Ffn<'a> {
    pub fc1: Linear<'a>, // [D, D] + bias
    pub fc2: Linear<'a>, // [D, D] + bias
}

pub struct Block<'a> {
    pub norm1: WVec<'a>, // [D]
    pub attn: SelfAttn<'a>,
    pub norm2: WVec<'a>, // [D]
    pub cross_attn: CrossAttn<'a>,
    pub norm3: WVec<'a>, // [D]
    pub ffn: Ffn<'a>,
}

pub struct FinalLayer<'a> {
    pub norm_final: WVec<'a>, // [D]
    pub fc1: Linear<'a>,      // `ffn_final.fc1`: [D, D] + bias
    pub fc2: Linear<'a>,      // `ffn_final.fc2`: [A, D] + bias
}

/// `action.model.*`
pub struct Rdt<'a> {
    pub t_embedder: Embedder<'a>,
    pub freq_embedder: Embedder<'a>,
    pub x_pos_embed: WMat<'a>, // [1, H+3, D] viewed as [H+3, D]... stored [1, H+3, D]
    pub blocks: Vec<Block<'a>>,
    pub final_layer: FinalLayer<'a>,
}

/// `action.*`
pub struct ActionModel<'a> {
    pub model: Rdt<'a>,
    pub state_adaptor: [Linear<'a>; 3], // `.0` [D, 2A], `.2` [D, D], `.4` [D, D], all + bias
}

impl<'a> ActionModel<'a> {
    pub fn load(st: &'a Store, c: &ActionConfig) -> Result<ActionModel<'a>> {
        let (d, a, hd) = (c.hidden, c.action_dim, c.hidden / c.heads);
        let emb = |p: &str| -> Result<Embedder<'a>> {
            Ok(Embedder { mlp0: Linear::load(st, &format!("{p}.mlp.0"), d, 256, true)?, mlp2: Linear::load(st, &format!("{p}.mlp.2"), d, d, true)? })
        };
        let pos = st.mat_nd("action.model.x_pos_embed", &[1, c.horizon + 3, d])?;
        let x_pos_embed = WMat { bytes: pos.bytes, wtype: pos.wtype, rows: c.horizon + 3, cols: d };
        let mut blocks = Vec::with_capacity(c.depth);
        for b in 0..c.depth {
            let p = format!("action.model.blocks.{b}");
            let l = |s: &str, o: usize, i: usize| Linear::load(st, &format!("{p}.{s}"), o, i, true);
            let v = |s: &str, n: usize| st.vec(&format!("{p}.{s}.weight"), n);
            blocks.push(Block {
                norm1: v("norm1", d)?,
                attn: SelfAttn { qkv: l("attn.qkv", 3 * d, d)?, proj: l("attn.proj", d, d)?, q_norm: v("attn.q_norm", hd)?, k_norm: v("attn.k_norm", hd)? },
                norm2: v("norm2", d)?,
                cross_attn: CrossAttn {
                    q: l("cross_attn.q", d, d)?,
                    kv: l("cross_attn.kv", 2 * d, d)?,
                    proj: l("cross_attn.proj", d, d)?,
                    q_norm: v("cross_attn.q_norm", hd)?,
                    k_norm: v("cross_attn.k_norm", hd)?,
                },
                norm3: v("norm3", d)?,
                ffn: Ffn { fc1: l("ffn.fc1", d, d)?, fc2: l("ffn.fc2", d, d)? },
            });
        }
        let final_layer = FinalLayer {
            norm_final: st.vec("action.model.final_layer.norm_final.weight", d)?,
            fc1: Linear::load(st, "action.model.final_layer.ffn_final.fc1", d, d, true)?,
            fc2: Linear::load(st, "action.model.final_layer.ffn_final.fc2", a, d, true)?,
        };
        Ok(ActionModel {
            model: Rdt { t_embedder: emb("action.model.t_embedder")?, freq_embedder: emb("action.model.freq_embedder")?, x_pos_embed, blocks, final_layer },
            state_adaptor: [
                Linear::load(st, "action.state_adaptor.0", d, 2 * a, true)?,
                Linear::load(st, "action.state_adaptor.2", d, d, true)?,
                Linear::load(st, "action.state_adaptor.4", d, d, true)?,
            ],
        })
    }
}
