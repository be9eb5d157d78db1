//! The Qwen2.5-VL vision tower's weights (`visual.*`, transformers `Qwen2_5_VisionTransformerPretrainedModel`):
//! patch embed, RMSNorm blocks with biased qkv/proj and biased SwiGLU, and the PatchMerger.
//!
//! Forward (DESIGN §1.1): patch embed as one matmul over the 1176-wide patch vectors (the frame
//! is duplicated to both temporal slices, so this equals the matmul with the two temporal kernels
//! summed, without deriving a summed copy of the weight); tokens reordered into window order by
//! merge units; blocks `x += attn(norm1(x)); x += mlp(norm2(x))` with 2-D rotary
//! (cat(freq[row], freq[col]), rotate_half), attention inside each window or, in
//! `fullatt_block_indexes`, over each whole image, never across images; the PatchMerger; and
//! the inverse permutation. All buffers live in `VisionState`, sized for the images' grids.

use ftact_kernels::{ops, WMat, WVec};

use crate::config::VisionConfig;
use crate::error::{ModelError, Result};
use crate::linear::{Ctx, Linear};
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
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Segment {
    pub start: usize,
    pub len: usize,
}

/// The window order of a list of image grids (DESIGN §1.1): which merged cell goes to each
/// window-order slot, the attention segments (windows; whole images for the full-attention
/// blocks) and the 2-D rotary positions. Shared by the CPU forward ([`VisionState`]) and the GPU
/// plan (`wgpu_vision`), so both reorder identically.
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

/// Scratch of the vision tower for a fixed list of image grids (the engine's are the model
/// resolution × the template's image count), with the window permutation precomputed.
pub struct VisionState {
    pub grids: Vec<Grid>,
    pub n: usize,          // patches over all images
    cell_perm: Vec<usize>, // [n/4] merged cell (original order) at each window-order slot
    windows: Vec<Segment>, // window segments, in window order
    images: Vec<Segment>,  // one segment per image (full-attention blocks)
    pos: Vec<i64>,         // i64 [3, n] rotary positions (row, col, 0) in window order
    inv_freq: Vec<f64>,    // f64 [hd/2] = cat(f, f), f = 1/θ^(2j/(hd/2)), j < hd/4
    x: Vec<f32>,           // f32 [n, c] residual stream (window order)
    h: Vec<f32>,           // f32 [n, c]
    qkv: Vec<f32>,         // f32 [n, 3c]
    q: Vec<f32>,           // f32 [n, heads, hd]
    k: Vec<f32>,           // f32 [n, heads, hd]
    v: Vec<f32>,           // f32 [n, heads, hd]
    att: Vec<f32>,         // f32 [n, c]
    gate: Vec<f32>,        // f32 [n, ffn]
    up: Vec<f32>,          // f32 [n, ffn]
    m1: Vec<f32>,          // f32 [n/4, 4c]
    m2: Vec<f32>,          // f32 [n/4, 4c]
    merged: Vec<f32>,      // f32 [n/4, out] (window order)
    scores: Vec<f32>,      // f32 [threads, longest segment]
}

impl VisionState {
    /// Checks the grids (still images: t = 1, h and w multiples of the merge size) and sizes
    /// everything for them.
    pub fn new(c: &VisionConfig, grids: &[Grid], threads: usize) -> Result<VisionState> {
        let mg = c.merge;
        let WindowPlan { n, cell_perm, windows, images, pos, inv_freq } = WindowPlan::new(c, grids)?;
        let longest = windows.iter().chain(&images).map(|s| s.len).max().unwrap_or(0);
        let (ch, cells) = (c.hidden, n / (mg * mg));
        Ok(VisionState {
            grids: grids.to_vec(),
            n,
            cell_perm,
            windows,
            images,
            pos,
            inv_freq,
            x: vec![0.0; n * ch],
            h: vec![0.0; n * ch],
            qkv: vec![0.0; n * 3 * ch],
            q: vec![0.0; n * ch],
            k: vec![0.0; n * ch],
            v: vec![0.0; n * ch],
            att: vec![0.0; n * ch],
            gate: vec![0.0; n * c.ffn],
            up: vec![0.0; n * c.ffn],
            m1: vec![0.0; cells * 4 * ch],
            m2: vec![0.0; cells * 4 * ch],
            merged: vec![0.0; cells * c.out_hidden],
            scores: vec![0.0; threads.max(1) * longest],
        })
    }

    /// Image tokens produced: n / merge².
    pub fn tokens(&self) -> usize {
        self.cell_perm.len()
    }

    pub fn bytes(&self) -> usize {
        8 * (self.cell_perm.len() + self.pos.len() + self.inv_freq.len())
            + 4 * (self.x.len()
                + self.h.len()
                + self.qkv.len()
                + self.q.len()
                + self.k.len()
                + self.v.len()
                + self.att.len()
                + self.gate.len()
                + self.up.len()
                + self.m1.len()
                + self.m2.len()
                + self.merged.len()
                + self.scores.len())
    }
}

impl VisionModel<'_> {
    /// pixel_values f32 [n, 3*tp*p*p] (processor order, images concatenated) → image tokens
    /// f32 [n/4, out_hidden] written to `out`, images in order.
    pub fn forward(&self, ctx: &Ctx, c: &VisionConfig, st: &mut VisionState, pixel_values: &[f32], out: &mut [f32]) -> Result<()> {
        let n = st.n;
        let ch = c.hidden;
        let pdim = c.in_chans * c.temporal_patch * c.patch * c.patch;
        if pixel_values.len() != n * pdim {
            return Err(ModelError::input(format!("pixel_values: the image grids need {n} patches of {pdim} values, found {} values", pixel_values.len())));
        }
        let unit = c.merge * c.merge;
        let cells = n / unit;
        if out.len() != cells * c.out_hidden {
            return Err(ModelError::input(format!("vision output: expected {} values, found {}", cells * c.out_hidden, out.len())));
        }
        let (heads, hd) = (c.heads, ch / c.heads);
        // Patch embed in processor order into h, then gather into window order in x.
        ctx.kernels.matmul(&ctx.pool, pixel_values, n, self.patch_embed.proj, &mut st.h[..n * ch]);
        for (slot, &cell) in st.cell_perm.iter().enumerate() {
            let (dst, src) = (slot * unit * ch, cell * unit * ch);
            st.x[dst..dst + unit * ch].copy_from_slice(&st.h[src..src + unit * ch]);
        }
        for (b, blk) in self.blocks.iter().enumerate() {
            ops::rmsnorm(&st.x, blk.norm1, 1e-6, &mut st.h);
            blk.attn.qkv.forward(ctx, &st.h, n, &mut st.qkv);
            for r in 0..n {
                let row = &st.qkv[r * 3 * ch..(r + 1) * 3 * ch];
                st.q[r * ch..(r + 1) * ch].copy_from_slice(&row[..ch]);
                st.k[r * ch..(r + 1) * ch].copy_from_slice(&row[ch..2 * ch]);
                st.v[r * ch..(r + 1) * ch].copy_from_slice(&row[2 * ch..]);
            }
            let sections = [hd / 4, hd / 4, 0];
            ops::mrope(&mut st.q, n, heads, hd, &st.pos, sections, &st.inv_freq);
            ops::mrope(&mut st.k, n, heads, hd, &st.pos, sections, &st.inv_freq);
            let segs = if c.fullatt_blocks.contains(&b) { &st.images } else { &st.windows };
            for sg in segs {
                let r = sg.start * ch..(sg.start + sg.len) * ch;
                ops::attention_full(
                    &ctx.pool,
                    &st.q[r.clone()],
                    ch,
                    sg.len,
                    &st.k[r.clone()],
                    &st.v[r.clone()],
                    ch,
                    sg.len,
                    heads,
                    hd,
                    &mut st.scores,
                    &mut st.att[r],
                );
            }
            blk.attn.proj.forward(ctx, &st.att, n, &mut st.h);
            ops::add_into(&mut st.x, &st.h);
            ops::rmsnorm(&st.x, blk.norm2, 1e-6, &mut st.h);
            blk.mlp.gate_proj.forward(ctx, &st.h, n, &mut st.gate);
            blk.mlp.up_proj.forward(ctx, &st.h, n, &mut st.up);
            ops::silu_mul(&mut st.gate, &st.up);
            blk.mlp.down_proj.forward(ctx, &st.gate, n, &mut st.h);
            ops::add_into(&mut st.x, &st.h);
        }
        // PatchMerger: RMSNorm per patch, 4 rows of a merge unit concatenated (they are adjacent).
        ops::rmsnorm(&st.x, self.merger.ln_q, 1e-6, &mut st.m1);
        self.merger.mlp.l0.forward(ctx, &st.m1, cells, &mut st.m2);
        ops::gelu_erf(&mut st.m2);
        self.merger.mlp.l2.forward(ctx, &st.m2, cells, &mut st.merged);
        let d = c.out_hidden;
        for (slot, &cell) in st.cell_perm.iter().enumerate() {
            out[cell * d..(cell + 1) * d].copy_from_slice(&st.merged[slot * d..(slot + 1) * d]);
        }
        Ok(())
    }
}
