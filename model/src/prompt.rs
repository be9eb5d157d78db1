//! The prompt (DESIGN §1.2) and its M-RoPE positions, as transformers' `get_rope_index` for still
//! images: text tokens count up on all three axes; an image block's tokens share the temporal
//! index and take their merged-grid row/column as the h/w indices, offset by the position where
//! the block starts; text after a block resumes at max + 1.

use crate::config::Config;
use crate::error::{ModelError, Result};

/// One image's grid in patches (t, h, w), as `image_grid_thw`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Grid {
    pub t: usize,
    pub h: usize,
    pub w: usize,
}

impl Grid {
    /// Image tokens after the 2×2 merge (for grids already checked by [`check_grids`]).
    pub fn tokens(&self, merge: usize) -> usize {
        self.t * (self.h / merge) * (self.w / merge)
    }
    /// [`Grid::tokens`] with checked arithmetic, for grids a caller gave.
    pub fn checked_tokens(&self, merge: usize) -> Option<usize> {
        self.t.checked_mul(self.h / merge.max(1))?.checked_mul(self.w / merge.max(1))
    }
}

/// Checks caller-given grids (`image_grid_thw`) before anything is sized from them: at most one
/// per image block of the template, still images (t = 1), h and w multiples of
/// spatial_merge_size between one merge block and the largest image side
/// (`config::bounds::IMAGE_SIDE`) in patches, and all image tokens together (checked
/// arithmetic) within [`Config::image_capacity`], so the prompt fits the KV cache.
pub fn check_grids(cfg: &Config, grids: &[Grid]) -> Result<()> {
    use crate::config::bounds;
    let n_img = cfg.n_images();
    if grids.len() > n_img {
        return Err(ModelError::input(format!("image_grid_thw has {} images; the template has {n_img} image block(s)", grids.len())));
    }
    let (merge, side, cap) = (cfg.vision.merge, bounds::IMAGE_SIDE / cfg.vision.patch.max(1), cfg.image_capacity());
    let mut total = 0usize;
    for (i, g) in grids.iter().enumerate() {
        // built only for a refusal: the engine checks its grids on every plan, allocating nothing
        let at = || format!("image_grid_thw[{i}] = [{}, {}, {}]", g.t, g.h, g.w);
        if g.t != 1 {
            return Err(ModelError::input(format!("{}: t must be 1 (still images)", at())));
        }
        for (axis, v) in [("h", g.h), ("w", g.w)] {
            if v < merge || v > side || v % merge != 0 {
                return Err(ModelError::input(format!(
                    "{}: {axis} = {v} must be a multiple of spatial_merge_size {merge} in [{merge}, {side}] patches (an image side of at most {} pixels)",
                    at(),
                    bounds::IMAGE_SIDE
                )));
            }
        }
        total = g.checked_tokens(merge).and_then(|n| total.checked_add(n)).unwrap_or(usize::MAX);
        if total > cap {
            return Err(ModelError::input(format!(
                "{}: the images' tokens exceed the model's image capacity {cap} ({n_img} image(s) x {} tokens at {}x{})",
                at(),
                cfg.tokens_per_image(),
                cfg.ftact.image_height,
                cfg.ftact.image_width
            )));
        }
    }
    Ok(())
}

/// Checks instruction ids (DESIGN §1.2): count, range, no vision/video ids.
pub fn check_instruction(cfg: &Config, ids: &[i64]) -> Result<()> {
    let max = cfg.ftact.max_instruction_tokens;
    if ids.len() > max {
        return Err(ModelError::input(format!("instruction has {} tokens, more than prompt.max_instruction_tokens = {max}", ids.len())));
    }
    for (i, &id) in ids.iter().enumerate() {
        check_text_id(cfg, id).map_err(|why| ModelError::input(format!("instruction_ids[{i}] = {id}: {why}")))?;
    }
    Ok(())
}

fn check_text_id(cfg: &Config, id: i64) -> std::result::Result<(), String> {
    let t = &cfg.tokens;
    if id < 0 || usize::try_from(id).map_or(true, |i| i >= cfg.text.vocab) {
        return Err(format!("not a token id in [0, vocab_size {})", cfg.text.vocab));
    }
    if id == t.image || id == t.video || id == t.vision_start || id == t.vision_end {
        return Err("an image/video/vision_start/vision_end id, which only image blocks may produce".into());
    }
    Ok(())
}

/// Expands the template: the instruction at -2, `vision_start, image_pad × tokens, vision_end`
/// at each -1. `out` is cleared first (its capacity is reused).
pub fn build(cfg: &Config, instruction: &[i64], grids: &[Grid], out: &mut Vec<i64>) -> Result<()> {
    check_instruction(cfg, instruction)?;
    let n_img = cfg.n_images();
    if grids.len() != n_img {
        return Err(ModelError::input(format!("the template has {n_img} image blocks but {} images were given", grids.len())));
    }
    check_grids(cfg, grids)?;
    let merge = cfg.vision.merge;
    out.clear();
    let mut img = 0;
    for &t in &cfg.ftact.template {
        match t {
            -2 => out.extend_from_slice(instruction),
            -1 => {
                out.push(cfg.tokens.vision_start);
                for _ in 0..grids[img].tokens(merge) {
                    out.push(cfg.tokens.image);
                }
                out.push(cfg.tokens.vision_end);
                img += 1;
            }
            id => out.push(id),
        }
    }
    Ok(())
}

/// Checks a full prompt given as `input_ids` against the images: ids in range, no video ids, each
/// run of `image_pad` inside `vision_start … vision_end` and as long as its image's tokens.
pub fn check_input_ids(cfg: &Config, ids: &[i64], grids: &[Grid], cap: usize) -> Result<()> {
    if ids.is_empty() {
        return Err(ModelError::input("input_ids is empty"));
    }
    check_grids(cfg, grids)?;
    if ids.len() > cap {
        return Err(ModelError::input(format!(
            "input_ids has {} tokens, more than the longest prompt this model holds ({cap}: template, max_instruction_tokens and image blocks)",
            ids.len()
        )));
    }
    let t = &cfg.tokens;
    let merge = cfg.vision.merge;
    let mut run = 0usize; // image_pad tokens in the current run
    let mut img = 0usize;
    for (i, &id) in ids.iter().enumerate() {
        if id < 0 || usize::try_from(id).map_or(true, |i| i >= cfg.text.vocab) {
            return Err(ModelError::input(format!("input_ids[{i}] = {id} is not in [0, vocab_size {})", cfg.text.vocab)));
        }
        if id == t.video {
            return Err(ModelError::input(format!("input_ids[{i}] is the video token {id}; only still images are supported")));
        }
        if id == t.image {
            if run == 0 && (i == 0 || ids[i - 1] != t.vision_start) {
                return Err(ModelError::input(format!("input_ids[{i}]: an <|image_pad|> run must follow <|vision_start|>")));
            }
            run += 1;
            continue;
        }
        if run > 0 {
            let want = grids.get(img).map(|g| g.tokens(merge));
            match want {
                None => return Err(ModelError::input(format!("input_ids has more <|image_pad|> runs than the {} images given", grids.len()))),
                Some(w) if w != run => {
                    return Err(ModelError::input(format!(
                        "image {img}: input_ids has {run} <|image_pad|> tokens but its grid {:?} gives {w} image tokens",
                        grids[img]
                    )))
                }
                _ => {}
            }
            if id != t.vision_end {
                return Err(ModelError::input(format!("input_ids[{i}]: an <|image_pad|> run must end with <|vision_end|>")));
            }
            img += 1;
            run = 0;
        }
    }
    if run > 0 {
        return Err(ModelError::input("input_ids ends inside an image block (no <|vision_end|>)"));
    }
    if img != grids.len() {
        return Err(ModelError::input(format!("input_ids has {img} image blocks but {} images were given", grids.len())));
    }
    Ok(())
}

/// M-RoPE positions of a checked prompt: `pos` is i64 [3, L] (axis-major). Returns P, the
/// largest position over all three axes.
pub fn rope_index(cfg: &Config, ids: &[i64], grids: &[Grid], pos: &mut [i64]) -> i64 {
    let l = ids.len();
    debug_assert!(pos.len() == 3 * l);
    let merge = cfg.vision.merge;
    let image = cfg.tokens.image;
    let mut next: i64 = 0; // st_idx: one past the largest position so far
    let mut i = 0;
    let mut img = 0;
    while i < l {
        if ids[i] == image {
            let g = grids[img];
            let (gh, gw) = (g.h / merge, g.w / merge);
            let base = next;
            let mut k = 0;
            let mut maxp = base;
            for tt in 0..g.t {
                // still images: the temporal index is 0 for every grid (second_per_grid_t = 0)
                let _ = tt;
                for r in 0..gh {
                    for c in 0..gw {
                        let p = i + k;
                        pos[p] = base;
                        pos[l + p] = base + r as i64;
                        pos[2 * l + p] = base + c as i64;
                        maxp = maxp.max(base + r as i64).max(base + c as i64);
                        k += 1;
                    }
                }
            }
            next = maxp + 1;
            i += k;
            img += 1;
        } else {
            for a in 0..3 {
                pos[a * l + i] = next;
            }
            next += 1;
            i += 1;
        }
    }
    next - 1
}
