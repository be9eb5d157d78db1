//! The Qwen2.5-VL vision tower (`visual.*`, transformers `Qwen2_5_VisionTransformerPretrainedModel`):
//! its weights (patch embed, RMSNorm blocks with biased qkv/proj and biased SwiGLU, the
//! PatchMerger) and its forward as graph ops.
//!
//! Forward (DESIGN §1.1): patch embed as one matmul over the 1176-wide patch vectors (the frame
//! is duplicated to both temporal slices, so this equals the matmul with the two temporal kernels
//! summed, without deriving a summed copy of the weight); tokens reordered into window order by
//! merge units (a row gather); blocks `x += attn(norm1(x)); x += mlp(norm2(x))` with the 2-D
//! rotary (cat(freq[row], freq[col]), rotate_half) applied in place on the q and k column
//! blocks of the fused qkv, attention inside each window or, in `fullatt_block_indexes`, over
//! each whole image, never across images (block-diagonal segments); the PatchMerger (ln_q per
//! patch row; the 4 rows of a merge unit are adjacent, so [n, c] is read as [n/4, 4c]); and
//! the inverse permutation, into the image tokens in image order. Every buffer is sized for
//! the images' grids when the graph is built.

use ftact_kernels::{ops, WMat, WVec};

use crate::config::{NormKind, VisionConfig};
use crate::error::{ModelError, Result};
use crate::graph::{Act, BufId, Expr, Graph, Op, StageId, Strided};
use crate::linear::Linear;
use crate::prompt::Grid;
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
            mlp: MergerMlp { l0: Linear::load(st, "visual.merger.mlp.0", m, m, true)?, l2: Linear::load(st, "visual.merger.mlp.2", c.out_hidden, m, true)? },
        };
        Ok(VisionModel { patch_embed: PatchEmbed { proj }, blocks, merger })
    }
}

/// A contiguous run of patch rows (in window order) that attend to each other.
pub use crate::graph::Segment;

/// The window order of a list of image grids (DESIGN §1.1): which merged cell goes to each
/// window-order slot, the attention segments (windows; whole images for the full-attention
/// blocks) and the 2-D rotary positions.
#[derive(Clone, Debug, PartialEq)]
pub struct WindowPlan {
    pub n: usize,              // patches over all images
    pub cell_perm: Vec<usize>, // [n/4] merged cell (original order) at each window-order slot
    pub windows: Vec<Segment>, // window segments (patch rows), in window order
    pub images: Vec<Segment>,  // one segment (patch rows) per image (full-attention blocks)
    pub pos: Vec<i64>,         // i64 [3, n] rotary positions (row, col, 0) in window order
    pub inv_freq: Vec<f64>,    // f64 [hd/2] = cat(f, f), f = 1/θ^(2j/(hd/2)), j < hd/4
}

impl WindowPlan {
    /// Checks the grids (still images: t = 1, h and w multiples of the merge size) and builds
    /// the window order for them.
    pub fn new(c: &VisionConfig, grids: &[Grid]) -> Result<WindowPlan> {
        let mg = c.merge;
        let w = c.window / (c.merge * c.patch); // merged cells per window side
        let mut cell_perm = Vec::new();
        let mut windows = Vec::new();
        let mut images = Vec::new();
        let mut pos_hw: Vec<(i64, i64)> = Vec::new();
        let mut cell_base = 0usize;
        for (i, g) in grids.iter().enumerate() {
            if g.t != 1 || g.h == 0 || g.w == 0 || g.h % mg != 0 || g.w % mg != 0 {
                return Err(ModelError::input(format!(
                    "image {i}: grid (t, h, w) = ({}, {}, {}) is not a still image (t = 1) with h, w positive multiples of spatial_merge_size {mg}",
                    g.t, g.h, g.w
                )));
            }
            let (gh, gw) = (g.h / mg, g.w / mg);
            images.push(Segment { start: cell_base * mg * mg, len: gh * gw * mg * mg });
            // pad = w − n mod w (a whole extra window when divisible): padded cells and the
            // empty windows they make hold no tokens, so they are simply not emitted.
            let nwh = (gh + (w - gh % w)) / w;
            let nww = (gw + (w - gw % w)) / w;
            for wy in 0..nwh {
                for wx in 0..nww {
                    let start = cell_perm.len() * mg * mg;
                    for r in wy * w..((wy + 1) * w).min(gh) {
                        for cc in wx * w..((wx + 1) * w).min(gw) {
                            cell_perm.push(cell_base + r * gw + cc);
                            for ir in 0..mg {
                                for ic in 0..mg {
                                    pos_hw.push(((r * mg + ir) as i64, (cc * mg + ic) as i64));
                                }
                            }
                        }
                    }
                    let len = cell_perm.len() * mg * mg - start;
                    if len > 0 {
                        windows.push(Segment { start, len });
                    }
                }
            }
            cell_base += gh * gw;
        }
        let n = cell_perm.len() * mg * mg;
        let mut pos = vec![0i64; 3 * n];
        for (j, &(r, cc)) in pos_hw.iter().enumerate() {
            pos[j] = r;
            pos[n + j] = cc;
        }
        let hd = c.hidden / c.heads;
        let mut f = vec![0f64; hd / 4];
        ops::rope_inv_freq(hd / 2, c.rope_theta, &mut f);
        let inv_freq = [f.as_slice(), f.as_slice()].concat();
        Ok(WindowPlan { n, cell_perm, windows, images, pos, inv_freq })
    }
}

const EPS: f32 = 1e-6; // RMSNorm eps of the blocks and of ln_q (DESIGN §1.1)

/// The vision tower's graph buffers the caller touches.
pub struct VisionIo {
    pub stage: StageId,
    pub grids: Vec<Grid>,
    pub pixel_values: BufId, // f32 [n, 3·T·p·p] processor order, images concatenated (host-written)
    pub tokens: BufId,       // f32 [n/4, out_hidden] image tokens, images in order
    pub n: usize,            // patches over all images
    pub n_tokens: usize,     // n / merge²
}

impl<'a> VisionModel<'a> {
    /// The vision stage for `grids` (still images: t = 1, h and w multiples of the merge size;
    /// checked) into graph `g`.
    pub fn build(&self, g: &mut Graph<'a>, c: &VisionConfig, grids: &[Grid]) -> Result<VisionIo> {
        let wp = WindowPlan::new(c, grids)?;
        let (ch, heads) = (c.hidden, c.heads);
        if heads == 0 || ch % heads != 0 || (ch / heads) % 4 != 0 {
            return Err(ModelError::Unsupported {
                what: format!("vision: hidden_size {ch} / num_heads {heads}: expected a head_dim that is a multiple of 4 (2-D rotary over hd/4 row and hd/4 column frequencies)"),
            });
        }
        let (hd, unit, n) = (ch / heads, c.merge * c.merge, wp.n);
        let cells = wp.cell_perm.len();
        if n == 0 {
            return Err(ModelError::input("vision: no image grids"));
        }
        let pdim = self.patch_embed.proj.cols;
        let m_in = self.merger.mlp.l0.weight.cols;
        if m_in != unit * ch {
            return Err(ModelError::Unsupported {
                what: format!("vision: the merger's first layer takes {m_in} values, expected merge² · hidden = {unit} · {ch} = {}", unit * ch),
            });
        }
        let d = self.merger.mlp.l2.out_features();
        let s = g.stage("vision");
        let pix = g.input("vision.pixel_values", n * pdim);
        let h = g.buf("vision.h", n * ch); // patch embed output, normed inputs, proj / down outputs; ln_q output read as [cells, 4c]
        let x = g.buf("vision.x", n * ch); // residual stream (window order)
        let qkv = g.buf("vision.qkv", n * 3 * ch); // rows [q | k | v], q and k rotated in place
        let att = g.buf("vision.att", n * ch);
        let gate = g.buf("vision.gate", n * c.ffn);
        let up = g.buf("vision.up", n * c.ffn);
        let m2 = g.buf("vision.merger_hidden", cells * m_in);
        let merged = g.buf("vision.merged", cells * d); // window order
        let out = g.buf("vision.tokens", cells * d); // image order
        let pos = g.constant_i64("vision.pos", wp.pos.clone()); // i64 [3, n] (row, col, 0)
        let npos = grids.iter().map(|g| g.h.max(g.w)).max().unwrap_or(1);
        let rope = g.rope(wp.inv_freq.clone(), npos);
        let windows = g.segments(wp.windows.clone());
        let images = g.segments(wp.images.clone());
        let mut inv = vec![usize::MAX; cells];
        for (slot, &cell) in wp.cell_perm.iter().enumerate() {
            if cell >= cells || inv[cell] != usize::MAX {
                return Err(ModelError::input(format!("vision: window order: cell {cell} at slot {slot} is not a permutation of 0..{cells}")));
            }
            inv[cell] = slot;
        }
        let perm = g.index(wp.cell_perm.clone());
        let inv = g.index(inv);
        let rows = Expr::c(n);

        let pe = g.mat(self.patch_embed.proj);
        g.op(s, Op::Linear { w: pe, b: None, x: pix, y: h, rows });
        g.op(s, Op::GatherRows { src: h, dst: x, idx: perm, width: unit * ch });
        let sections = [hd / 4, hd / 4, 0];
        let col = |off: usize| Strided { buf: qkv, off, stride: 3 * ch };
        for (b, blk) in self.blocks.iter().enumerate() {
            g.norm(s, NormKind::Rms, blk.norm1, EPS, x, h, rows);
            g.linear(s, &blk.attn.qkv, h, qkv, rows);
            for off in [0, ch] {
                g.op(s, Op::Rope { x: col(off), rows, heads, head_dim: hd, pos, pos_stride: n, sections, rope });
            }
            let segs = if c.fullatt_blocks.contains(&b) { images } else { windows };
            g.op(s, Op::AttentionSegments { q: col(0), k: col(ch), v: col(2 * ch), out: att, rows: n, heads, head_dim: hd, segs });
            g.linear(s, &blk.attn.proj, att, h, rows);
            g.add(s, x, h, Expr::c(n * ch));
            g.norm(s, NormKind::Rms, blk.norm2, EPS, x, h, rows);
            g.linear(s, &blk.mlp.gate_proj, h, gate, rows);
            g.linear(s, &blk.mlp.up_proj, h, up, rows);
            g.op(s, Op::SiluMul { gate, up, len: Expr::c(n * c.ffn) });
            g.linear(s, &blk.mlp.down_proj, gate, h, rows);
            g.add(s, x, h, Expr::c(n * ch));
        }
        g.norm(s, NormKind::Rms, self.merger.ln_q, EPS, x, h, rows);
        g.linear(s, &self.merger.mlp.l0, h, m2, Expr::c(cells));
        g.act(s, Act::GeluErf, m2, Expr::c(cells * m_in));
        g.linear(s, &self.merger.mlp.l2, m2, merged, Expr::c(cells));
        g.op(s, Op::GatherRows { src: merged, dst: out, idx: inv, width: d });
        g.tap(s, "vision_embeds", out, vec![Expr::c(cells), Expr::c(d)]);
        Ok(VisionIo { stage: s, grids: grids.to_vec(), pixel_values: pix, tokens: out, n, n_tokens: cells })
    }
}
