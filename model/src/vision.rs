//! The Qwen2.5-VL vision tower's weights (`visual.*`, transformers `Qwen2_5_VisionTransformerPretrainedModel`):
//! patch embed, RMSNorm blocks with biased qkv/proj and biased SwiGLU, and the PatchMerger.
//! The forward pass (DESIGN §1.1) arrives with the vision issue; until then image tokens enter
//! the plan as `vision_embeds`, and opening a model still checks every vision tensor.

use ftact_kernels::{WMat, WVec};

use crate::config::VisionConfig;
use crate::error::Result;
use crate::linear::Linear;
use crate::store::Store;

pub struct PatchEmbed<'a> {
    pub proj: WMat<'a>, // [hidden, 3, temporal_patch, patch, patch] viewed as [hidden, 3*tp*p*p]
}

pub struct VisionAttn<'a> {
    pub qkv: Linear<'a>,  // [3*hidden, hidden] + bias, rows [q | k | v]
    pub proj: Linear<'a>, // [hidden, hidden] + bias
}

pub struct VisionMlp<'a> {
    pub gate_proj: Linear<'a>, // [ffn, hidden] + bias
    pub up_proj: Linear<'a>,   // [ffn, hidden] + bias
    pub down_proj: Linear<'a>, // [hidden, ffn] + bias
}

pub struct VisionBlock<'a> {
    pub norm1: WVec<'a>, // [hidden]
    pub norm2: WVec<'a>, // [hidden]
    pub attn: VisionAttn<'a>,
    pub mlp: VisionMlp<'a>,
}

pub struct MergerMlp<'a> {
    pub l0: Linear<'a>, // `mlp.0`: [4*hidden, 4*hidden] + bias
    pub l2: Linear<'a>, // `mlp.2`: [out_hidden, 4*hidden] + bias
}

pub struct PatchMerger<'a> {
    pub ln_q: WVec<'a>, // [hidden]
    pub mlp: MergerMlp<'a>,
}

/// `visual.*`
pub struct VisionModel<'a> {
    pub patch_embed: PatchEmbed<'a>,
    pub blocks: Vec<VisionBlock<'a>>,
    pub merger: PatchMerger<'a>,
}

impl<'a> VisionModel<'a> {
    pub fn load(st: &'a Store, c: &VisionConfig) -> Result<VisionModel<'a>> {
        let h = c.hidden;
        let proj = st.mat_nd("visual.patch_embed.proj.weight", &[h, c.in_chans, c.temporal_patch, c.patch, c.patch])?;
        let mut blocks = Vec::with_capacity(c.depth);
        for b in 0..c.depth {
            let p = format!("visual.blocks.{b}");
            blocks.push(VisionBlock {
                norm1: st.vec(&format!("{p}.norm1.weight"), h)?,
                norm2: st.vec(&format!("{p}.norm2.weight"), h)?,
                attn: VisionAttn {
                    qkv: Linear::load(st, &format!("{p}.attn.qkv"), 3 * h, h, true)?,
                    proj: Linear::load(st, &format!("{p}.attn.proj"), h, h, true)?,
                },
                mlp: VisionMlp {
                    gate_proj: Linear::load(st, &format!("{p}.mlp.gate_proj"), c.ffn, h, true)?,
                    up_proj: Linear::load(st, &format!("{p}.mlp.up_proj"), c.ffn, h, true)?,
                    down_proj: Linear::load(st, &format!("{p}.mlp.down_proj"), h, c.ffn, true)?,
                },
            });
        }
        let m = 4 * h;
        let merger = PatchMerger {
            ln_q: st.vec("visual.merger.ln_q.weight", h)?,
            mlp: MergerMlp {
                l0: Linear::load(st, "visual.merger.mlp.0", m, m, true)?,
                l2: Linear::load(st, "visual.merger.mlp.2", c.out_hidden, m, true)?,
            },
        };
        Ok(VisionModel { patch_embed: PatchEmbed { proj }, blocks, merger })
    }
}
