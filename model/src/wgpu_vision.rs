//! The Qwen2.5-VL vision tower on the GPU (issue 7) through `ftact-gpu`: op for op the CPU
//! forward [`VisionModel::forward`] (model/src/vision.rs, DESIGN §1.1), which is the reference
//! this module is tested against (tests/gpu_vision.rs).
//!
//! Forward, one submit per frame set: the patch embed as one matmul over the 1176-wide patch
//! vectors (processor order; q8_0 rows end in a zero-padded block, as the CPU format); the
//! window permutation as a row gather of merge units (u32 index table, [`WindowPlan::cell_perm`]);
//! per block `x += proj(attn(norm1(x))); x += down(silu(gate(h)) · up(h))` with RMSNorm (eps
//! 1e-6), the biased fused qkv, the 2-D rotary applied in place on the q and k column blocks of
//! the fused qkv (`mrope_strided_op`, sections [hd/4, hd/4, 0] over a cos/sin table of
//! cat(f, f) built on the CPU in f64 → f32 like `ops::mrope`), block-diagonal attention over the
//! windows — or, in `fullatt_block_indexes`, over each whole image, never across images — in
//! one dispatch per block (a per-row (start, len) segment table); the PatchMerger (ln_q RMSNorm
//! of each c-wide patch row, the 4 rows of a merge unit read as one 4c row of the same buffer,
//! Linear + GELU(erf) + Linear); and the inverse permutation as a second row gather, into the
//! output buffer.
//!
//! Plan once, run many: [`GpuVision::new`] uploads the `visual.*` weights, creates every buffer
//! for the configured image grids, the index / segment / rotary tables and every op and the
//! readback; [`GpuVision::forward`] / [`GpuVision::run`] only write the pixel values and submit
//! the planned op list (no buffer, bind group or pipeline is created, no host allocation).
//! The image tokens stay on the device in [`GpuVision::output`] (f32 [tokens, out_hidden],
//! images in order) for a GPU prefill on the same context; `forward` also reads them back.

use ftact_gpu::{AttentionFull, GpuBuffer, GpuContext, GpuError, GpuWeight, IndexTable, Op, Readback, RopeTable, SegmentTable};
use ftact_kernels::{WMat, WVec};

use crate::config::{NormKind, VisionConfig};
use crate::error::{ModelError, Result};
use crate::linear::Linear;
use crate::prompt::Grid;
use crate::vision::{Segment, VisionModel, WindowPlan};
use crate::wgpu_backend::{Builder, G};

const EPS: f32 = 1e-6; // RMSNorm eps of the blocks and of ln_q (DESIGN §1.1)

/// Uploads weights (kept alive in the builder) and plans ops into one list.
struct Plan<'c> {
    b: Builder<'c>,
    ops: Vec<Op>,
}

impl Plan<'_> {
    fn mat(&mut self, name: &str, w: WMat) -> Result<usize> {
        self.b.mat(name, w)
    }
    fn vec(&mut self, name: &str, v: WVec) -> Result<usize> {
        self.b.vec(name, v)
    }
    fn tensor(&self, label: &str, len: usize) -> Result<GpuBuffer> {
        self.b.tensor(label, len)
    }
    /// out[m, d] = RMSNorm(x) · weight `name` (uploaded here).
    fn rmsnorm(&mut self, name: &str, w: WVec, x: &GpuBuffer, out: &GpuBuffer, m: usize) -> Result<()> {
        let w = self.vec(name, w)?;
        self.b.norm(&mut self.ops, NormKind::Rms, x, w, EPS, out, m)
    }
    /// y[m, n] = x · Wᵀ (+ b), `name.weight` / `name.bias` uploaded here.
    fn linear(&mut self, name: &str, l: &Linear, x: &GpuBuffer, y: &GpuBuffer, m: usize) -> Result<()> {
        let h = self.b.lin(name, l)?;
        self.b.linear(&mut self.ops, h, x, y, m)
    }
    fn push(&mut self, op: std::result::Result<Op, GpuError>) -> Result<()> {
        self.ops.push(op.g()?);
        Ok(())
    }
}

fn segments(s: &[Segment]) -> Vec<(usize, usize)> {
    s.iter().map(|s| (s.start, s.len)).collect()
}

/// The vision tower planned on a GPU context for a fixed list of image grids.
pub struct GpuVision {
    grids: Vec<Grid>,
    n: usize,          // patches over all images
    tokens: usize,     // image tokens: n / merge²
    pdim: usize,       // 3·T·p·p values per patch (1176)
    out_hidden: usize, // width of an image token (the text decoder's hidden size)
    _weights: Vec<GpuWeight>,
    pix: GpuBuffer, // f32 [n, pdim]  pixel_values (processor order), written per frame
    out: GpuBuffer, // f32 [tokens, out_hidden]  image tokens, images in order
    // Bound by the planned ops (the bind groups hold them too); kept beside them.
    _h: GpuBuffer,      // f32 [n, c]  patch embed output (processor order), normed inputs, proj / down outputs; ln_q output read as [tokens, 4c]
    _x: GpuBuffer,      // f32 [n, c]  residual stream (window order)
    _qkv: GpuBuffer,    // f32 [n, 3c] rows [q | k | v], q and k rotated in place
    _att: GpuBuffer,    // f32 [n, c]  attention output
    _gate: GpuBuffer,   // f32 [n, ffn]
    _up: GpuBuffer,     // f32 [n, ffn]
    _m2: GpuBuffer,     // f32 [tokens, 4c]  merger hidden
    _merged: GpuBuffer, // f32 [tokens, out_hidden]  merger output (window order)
    _pos: GpuBuffer,    // i32 [3, n]  rotary positions (row, col, 0), window order
    _rope: RopeTable,   // f32 [npos, hd/2, 2]  cos/sin of p · cat(f, f)
    _windows: SegmentTable, // u32 [n, 2]  (start, len) of each row's window
    _images: SegmentTable, // u32 [n, 2]  (start, len) of each row's image
    _perm: IndexTable,  // u32 [tokens]  merged cell (image order) of each window-order slot
    _inv: IndexTable,   // u32 [tokens]  window-order slot of each merged cell
    ops: Vec<Op>,
    rb_out: Readback, // out f32 [tokens, out_hidden]
}

impl GpuVision {
    /// Uploads the `visual.*` weights of `model` to `ctx` and plans the whole forward for
    /// `grids` (still images: t = 1, h and w multiples of the merge size; checked as the CPU
    /// does). The ops belong to `ctx`: run them with the same context.
    pub fn new(ctx: &GpuContext, model: &VisionModel, c: &VisionConfig, grids: &[Grid]) -> Result<GpuVision> {
        let wp = WindowPlan::new(c, grids)?;
        let (ch, heads) = (c.hidden, c.heads);
        if heads == 0 || ch % heads != 0 || (ch / heads) % 4 != 0 {
            return Err(ModelError::Unsupported {
                what: format!(
                    "wgpu vision: hidden_size {ch} / num_heads {heads}: expected a head_dim that is a multiple of 4 (2-D rotary over hd/4 row and hd/4 column frequencies)"
                ),
            });
        }
        let hd = ch / heads;
        let unit = c.merge * c.merge;
        let n = wp.n;
        let tokens = wp.cell_perm.len();
        if n == 0 {
            return Err(ModelError::input("wgpu vision: no image grids to plan for"));
        }
        let pdim = model.patch_embed.proj.cols;
        let m_in = model.merger.mlp.l0.weight.cols;
        if m_in != unit * ch {
            return Err(ModelError::Unsupported {
                what: format!("wgpu vision: `visual.merger.mlp.0.weight` input width: expected merge² · hidden = {unit} · {ch} = {}, found {m_in}", unit * ch),
            });
        }
        let d = model.merger.mlp.l2.out_features();
        let ffn = c.ffn;
        let mut pl = Plan { b: Builder { ctx, weights: Vec::new() }, ops: Vec::new() };

        let pix = pl.tensor("vision pixel_values", n * pdim)?;
        let h = pl.tensor("vision h", n * ch)?;
        let x = pl.tensor("vision x", n * ch)?;
        let qkv = pl.tensor("vision qkv", n * 3 * ch)?;
        let att = pl.tensor("vision att", n * ch)?;
        let gate = pl.tensor("vision gate", n * ffn)?;
        let up = pl.tensor("vision up", n * ffn)?;
        let m2 = pl.tensor("vision merger hidden", tokens * m_in)?;
        let merged = pl.tensor("vision merged", tokens * d)?;
        let out = pl.tensor("vision image tokens", tokens * d)?;

        // Planning-time tables: positions, rotary cos/sin, segments, permutation.
        let pos = pl.tensor("vision pos", 3 * n)?;
        let pos_i32: Vec<i32> = wp
            .pos
            .iter()
            .map(|&p| i32::try_from(p).map_err(|_| ModelError::input(format!("wgpu vision: rotary position {p} exceeds i32"))))
            .collect::<Result<_>>()?;
        ctx.write_i32(&pos, &pos_i32).g()?;
        let npos = grids.iter().map(|g| g.h.max(g.w)).max().unwrap_or(1);
        let rope = ctx.rope_table(&wp.inv_freq, npos).g()?;
        let windows = ctx.segment_table(&segments(&wp.windows), n).g()?;
        let images = ctx.segment_table(&segments(&wp.images), n).g()?;
        let perm = ctx.index_table(&wp.cell_perm).g()?;
        let mut inv_idx = vec![usize::MAX; tokens];
        for (slot, &cell) in wp.cell_perm.iter().enumerate() {
            if cell >= tokens || inv_idx[cell] != usize::MAX {
                return Err(ModelError::input(format!("wgpu vision: window order: cell {cell} at slot {slot} is not a permutation of 0..{tokens}")));
            }
            inv_idx[cell] = slot;
        }
        let inv = ctx.index_table(&inv_idx).g()?;

        // Patch embed (processor order) into h, gathered into window order in x.
        let pe = pl.mat("visual.patch_embed.proj.weight", model.patch_embed.proj)?;
        let op = ctx.matmul_op(&pl.b.weights[pe], &pix, &h, n);
        pl.push(op)?;
        pl.push(ctx.gather_rows_op(&h, &perm, unit * ch, &x))?;

        let sections = [hd / 4, hd / 4, 0];
        for (b, blk) in model.blocks.iter().enumerate() {
            let p = format!("visual.blocks.{b}");
            pl.rmsnorm(&format!("{p}.norm1.weight"), blk.norm1, &x, &h, n)?;
            pl.linear(&format!("{p}.attn.qkv"), &blk.attn.qkv, &h, &qkv, n)?;
            pl.push(ctx.mrope_strided_op(&qkv, 0, 3 * ch, n, heads, hd, &pos, sections, &rope))?;
            pl.push(ctx.mrope_strided_op(&qkv, ch, 3 * ch, n, heads, hd, &pos, sections, &rope))?;
            let segs = if c.fullatt_blocks.contains(&b) { &images } else { &windows };
            let a = AttentionFull {
                q: &qkv,
                q_off: 0,
                q_stride: 3 * ch,
                m: n,
                k: &qkv,
                k_off: ch,
                v: &qkv,
                v_off: 2 * ch,
                kv_stride: 3 * ch,
                n,
                heads,
                head_dim: hd,
            };
            pl.push(ctx.attention_segments_op(a, segs, &att))?;
            pl.linear(&format!("{p}.attn.proj"), &blk.attn.proj, &att, &h, n)?;
            pl.push(ctx.add_op(&x, &h, n * ch))?;
            pl.rmsnorm(&format!("{p}.norm2.weight"), blk.norm2, &x, &h, n)?;
            pl.linear(&format!("{p}.mlp.gate_proj"), &blk.mlp.gate_proj, &h, &gate, n)?;
            pl.linear(&format!("{p}.mlp.up_proj"), &blk.mlp.up_proj, &h, &up, n)?;
            pl.push(ctx.silu_mul_op(&gate, &up, n * ffn))?;
            pl.linear(&format!("{p}.mlp.down_proj"), &blk.mlp.down_proj, &gate, &h, n)?;
            pl.push(ctx.add_op(&x, &h, n * ch))?;
        }
        // PatchMerger: ln_q per patch row into h; h [n, c] is h [tokens, unit·c] (the unit's
        // rows are adjacent in window order); Linear + GELU(erf) + Linear; inverse permutation.
        pl.rmsnorm("visual.merger.ln_q.weight", model.merger.ln_q, &x, &h, n)?;
        pl.linear("visual.merger.mlp.0", &model.merger.mlp.l0, &h, &m2, tokens)?;
        pl.push(ctx.act_op(ftact_gpu::Act::GeluErf, &m2, tokens * m_in))?;
        pl.linear("visual.merger.mlp.2", &model.merger.mlp.l2, &m2, &merged, tokens)?;
        pl.push(ctx.gather_rows_op(&merged, &inv, d, &out))?;

        let rb_out = ctx.readback(&out, tokens * d).g()?;
        crate::wgpu_backend::uploaded(ctx, &pl.b.weights)?;
        Ok(GpuVision {
            grids: grids.to_vec(),
            n,
            tokens,
            pdim,
            out_hidden: d,
            _weights: pl.b.weights,
            pix,
            out,
            _h: h,
            _x: x,
            _qkv: qkv,
            _att: att,
            _gate: gate,
            _up: up,
            _m2: m2,
            _merged: merged,
            _pos: pos,
            _rope: rope,
            _windows: windows,
            _images: images,
            _perm: perm,
            _inv: inv,
            ops: pl.ops,
            rb_out,
        })
    }

    /// The image grids the forward was planned for.
    pub fn grids(&self) -> &[Grid] {
        &self.grids
    }

    /// Patches over all images (rows of `pixel_values`).
    pub fn patches(&self) -> usize {
        self.n
    }

    /// Image tokens produced: patches / merge².
    pub fn tokens(&self) -> usize {
        self.tokens
    }

    /// Width of an image token (`out_hidden_size`).
    pub fn out_hidden(&self) -> usize {
        self.out_hidden
    }

    /// Planned dispatches of one forward.
    pub fn ops(&self) -> usize {
        self.ops.len()
    }

    /// The image tokens of the last run: f32 [tokens, out_hidden], images in order (the CPU
    /// forward's `out`), on the device — bind it in ops planned on the same context.
    pub fn output(&self) -> &GpuBuffer {
        &self.out
    }

    fn write_pixels(&self, ctx: &GpuContext, pixel_values: &[f32]) -> Result<()> {
        if pixel_values.len() != self.n * self.pdim {
            return Err(ModelError::input(format!(
                "pixel_values: the image grids need {} patches of {} values, found {} values",
                self.n,
                self.pdim,
                pixel_values.len()
            )));
        }
        ctx.write(&self.pix, pixel_values).g()
    }

    /// pixel_values f32 [patches, 3·T·p·p] (processor order, images concatenated) → the image
    /// tokens in [`GpuVision::output`], one submit, no wait (a later submit on `ctx` — the
    /// prefill — runs after it). `ctx` must be the context the forward was planned on.
    pub fn run(&self, ctx: &GpuContext, pixel_values: &[f32]) -> Result<()> {
        self.write_pixels(ctx, pixel_values)?;
        ctx.run_list(&self.ops).g()
    }

    /// [`GpuVision::run`], then reads the image tokens back into `out` f32
    /// [tokens, out_hidden] (images in order), as [`VisionModel::forward`] writes them.
    pub fn forward(&self, ctx: &GpuContext, pixel_values: &[f32], out: &mut [f32]) -> Result<()> {
        let need = self.tokens * self.out_hidden;
        if out.len() != need {
            return Err(ModelError::input(format!("vision output: expected {need} values, found {}", out.len())));
        }
        self.write_pixels(ctx, pixel_values)?;
        ctx.run_list_and_read(&self.ops, &mut [(&self.rb_out, out)]).g()
    }
}
