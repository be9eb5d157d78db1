//! `ftact trace` (DESIGN §3): one step from a safetensors file of inputs, writing every named
//! intermediate. The parity tests compare its output with the float64 reference.
//!
//! The step itself is `ftact_runtime::trace`: the planner's and the actor's graphs run on the
//! chosen executor (`--backend cpu|wgpu`) and every intermediate is read from the buffer its
//! graph names (a tap), so both backends write the same tensors by one path.
//!
//! The inputs file is hostile input: every tensor's shape is checked against the model (grid
//! entries with checked arithmetic against the template's image capacity, `input_ids` against
//! the prompt capacity `Config::max_prompt_len`, `instruction_ids` against
//! `max_instruction_tokens`, raw frames against the engine's default frame limit, state, mask
//! and noise exactly) before the tensor is read or anything is sized from it. A written output
//! that holds NaN or Inf makes the trace fail (after the file is written, for debugging),
//! naming the tensor and the first bad index.

use std::path::Path;

use ftact_model::image::{Frame, PixelFormat, Preprocessor};
use ftact_model::prompt::{self, Grid};
use ftact_model::tokenizer::{Scratch, TOKENIZER_JSON};
use ftact_model::{store, Config, ModelDir, ModelError, Result};
use ftact_offline::st_write::{self, Data};
use ftact_runtime::engine::Options;
use ftact_runtime::trace::{self as rt, ActInputs, Images};

fn bad(what: String) -> ModelError {
    ModelError::Input { what }
}

/// The shape of input `name` (None when absent), refused when its element count overflows or
/// exceeds `max`: checked on the header, before the tensor is read.
fn shape_within(inp: &store::Store, name: &str, max: usize, why: &str) -> Result<Option<Vec<usize>>> {
    let Some(t) = inp.info(name) else { return Ok(None) };
    match t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)) {
        Some(n) if n <= max => Ok(Some(t.shape.clone())),
        Some(n) => Err(bad(format!("`{name}`: shape {:?} has {n} elements, more than the bound {max} ({why})", t.shape))),
        None => Err(bad(format!("`{name}`: shape {:?} overflows the element count", t.shape))),
    }
}

/// `image_grid_thw` I64 [n, 3], n in 1..=n_images; the rows are then checked by
/// [`prompt::check_grids`] (still images, merge-block multiples, tokens within the model's
/// image capacity, so the prompt fits `Config::max_prompt_len`).
fn grids(inp: &store::Store, cfg: &Config) -> Result<Vec<Grid>> {
    let n_img = cfg.n_images();
    let shape = shape_within(inp, "image_grid_thw", n_img.saturating_mul(3), &format!("3 per image of the template's {n_img}"))?
        .ok_or_else(|| bad("`image_grid_thw` is required with `vision_embeds` or `pixel_values`".into()))?;
    if shape.len() != 2 || shape[1] != 3 || shape[0] == 0 {
        return Err(bad(format!("`image_grid_thw`: expected shape [n, 3] with n in 1..={n_img}, found {shape:?}")));
    }
    let (_, v) = inp.read_i64("image_grid_thw")?.ok_or_else(|| bad("`image_grid_thw` vanished".into()))?;
    let mut g = Vec::with_capacity(shape[0]);
    for (i, r) in v.chunks_exact(3).enumerate() {
        let dims: Vec<usize> = r.iter().filter_map(|&x| usize::try_from(x).ok()).collect();
        let &[t, h, w] = dims.as_slice() else {
            return Err(bad(format!("`image_grid_thw`[{i}] = {r:?}: t, h and w must be non-negative")));
        };
        g.push(Grid { t, h, w });
    }
    prompt::check_grids(cfg, &g)?;
    Ok(g)
}

/// The ids of input `instruction` (UTF-8 bytes, U8 [n]) by the model directory's tokenizer.json,
/// under `Engine::set_instruction`'s rules: the text must be UTF-8, not empty, hold no added
/// token's text (`Specials::Refuse`) and give at most `prompt.max_instruction_tokens` ids. The
/// byte count is bounded by what that many tokens can cover before the tensor is read.
fn instruction_text(md: &ModelDir, inp: &store::Store) -> Result<Vec<i64>> {
    let tok = md.tokenizer.as_ref().ok_or_else(|| {
        bad(format!("`instruction`: {} has no {TOKENIZER_JSON}, so the text cannot be turned into token ids; give `instruction_ids`", md.dir.display()))
    })?;
    let max = md.config.ftact.max_instruction_tokens;
    let cap = tok.text_capacity(max).unwrap_or(usize::MAX);
    let why = format!("the most bytes prompt.max_instruction_tokens = {max} tokens of at most {} bytes can cover", tok.longest_token());
    let shape = shape_within(inp, "instruction", cap, &why)?.unwrap_or_default();
    if shape.len() != 1 {
        return Err(bad(format!("`instruction`: expected U8 [n] (UTF-8 bytes), found shape {shape:?}")));
    }
    let (_, bytes) = inp.read_u8("instruction")?.unwrap_or_default();
    let text = std::str::from_utf8(bytes).map_err(|e| bad(format!("`instruction` is not UTF-8 (invalid byte at offset {})", e.valid_up_to())))?;
    let mut ids = Vec::with_capacity(max);
    tok.encode_instruction(text, max, &mut Scratch::new(text.len()), &mut ids).map_err(|e| match e {
        ModelError::Input { what } => bad(format!("`instruction`: {what}")),
        e => e,
    })?;
    Ok(ids)
}

/// Where the step runs (`--backend`): the engine's choice, one enum.
pub use ftact_runtime::engine::Backend;

/// Runs the trace on the CPU and returns a human-readable summary (tensors written, the waypoints).
#[allow(dead_code)]
pub fn run(model_dir: &Path, inputs: &Path, out: &Path, threads: usize) -> Result<String> {
    run_with(model_dir, inputs, out, threads, Backend::Cpu, false)
}

/// [`run`] on the chosen backend, the q8_0 matmuls with f32 activations if `exact_activations`.
pub fn run_with(model_dir: &Path, inputs: &Path, out: &Path, threads: usize, backend: Backend, exact_activations: bool) -> Result<String> {
    let md = ModelDir::open(model_dir)?;
    let model = md.model()?;
    let cfg = &md.config;
    // the store opens regular files only (never blocks on a FIFO) and maps it
    let inp = store::open_file(inputs)?;
    let d = cfg.text.hidden;
    let cap = cfg.image_capacity();

    let sources: Vec<&str> = ["image", "pixel_values", "vision_embeds"].into_iter().filter(|n| inp.info(n).is_some()).collect();
    if sources.len() != 1 {
        return Err(bad(format!(
            "exactly one image source must be given (`image`, `pixel_values` + `image_grid_thw`, or `vision_embeds` + `image_grid_thw`), found {sources:?}"
        )));
    }
    let mut outs: Vec<(String, Vec<usize>, Data)> = Vec::new();
    let (grids, images) = match sources[0] {
        "vision_embeds" => {
            let grids = grids(&inp, cfg)?;
            shape_within(&inp, "vision_embeds", cap.saturating_mul(d), &format!("{cap} image tokens x hidden {d}"))?;
            let (vshape, v) = inp.read_f32("vision_embeds")?.unwrap_or_default();
            if vshape.len() != 2 || vshape[1] != d {
                return Err(bad(format!("`vision_embeds`: expected shape [n_img_tokens, {d}], found {vshape:?}")));
            }
            let need: usize = grids.iter().map(|g| g.tokens(cfg.vision.merge)).sum();
            if vshape[0] != need {
                return Err(bad(format!(
                    "the prompt's <|image_pad|> tokens need {need} image token rows of width {d}, found {} values ({} rows)",
                    v.len(),
                    vshape[0]
                )));
            }
            (grids, Images::Tokens(v))
        }
        "pixel_values" => {
            let grids = grids(&inp, cfg)?;
            let vc = &cfg.vision;
            let pdim = vc.in_chans * vc.temporal_patch * vc.patch * vc.patch;
            // patches = image tokens x merge², each a row of pdim values
            let max = cap.saturating_mul(vc.merge * vc.merge).saturating_mul(pdim);
            shape_within(&inp, "pixel_values", max, &format!("{cap} image tokens x {} patches x {pdim}", vc.merge * vc.merge))?;
            let (pshape, pv) = inp.read_f32("pixel_values")?.unwrap_or_default();
            let patches: usize = grids.iter().map(|g| g.t * g.h * g.w).sum();
            if pshape != [patches, pdim] {
                return Err(bad(format!("`pixel_values`: expected shape [{patches}, {pdim}] (the grids' patches), found {pshape:?}")));
            }
            if pshape.len() != 2 || pshape[1] != pdim {
                return Err(bad(format!("`pixel_values`: expected shape [patches, {pdim}], found {pshape:?}")));
            }
            outs.push(("pixel_values".into(), pshape, Data::F32(pv.clone())));
            (grids, Images::Pixels(pv))
        }
        _ => {
            // raw frames: U8 [H, W, 3] or [n, H, W, 3], resized to the model resolution; at
            // most one per image of the template, each within the engine's default frame limit
            let lim = Options::default();
            let n_img = cfg.n_images();
            let (n, fh, fw) = match inp.info("image").map(|t| t.shape.as_slice()) {
                Some(&[h, w, 3]) => (1, h, w),
                Some(&[n, h, w, 3]) => (n, h, w),
                s => return Err(bad(format!("`image`: expected U8 [H, W, 3] or [n, H, W, 3] (RGB), found {s:?}"))),
            };
            if n == 0 || n > n_img || fh == 0 || fw == 0 || fh > lim.max_frame_height || fw > lim.max_frame_width {
                return Err(bad(format!(
                    "`image`: {n} frame(s) of {fw}x{fh}; expected 1..={n_img} frames (the template's images) of 1x1..={}x{}",
                    lim.max_frame_width, lim.max_frame_height
                )));
            }
            let (shape, px) = inp.read_u8("image")?.unwrap_or_default();
            let frame_bytes = fh * fw * 3;
            if px.len() != n * frame_bytes {
                return Err(bad(format!("`image`: {} bytes for shape {shape:?}", px.len())));
            }
            let vc = &cfg.vision;
            let (oh, ow) = (cfg.ftact.image_height, cfg.ftact.image_width);
            // frames are resized to the model resolution, so a grid given alongside must say so
            if inp.info("image_grid_thw").is_some() {
                let g = grids(&inp, cfg)?;
                let want = Grid { t: 1, h: oh / vc.patch, w: ow / vc.patch };
                if g.len() != n || g.iter().any(|x| *x != want) {
                    return Err(bad(format!(
                        "`image_grid_thw` {g:?} disagrees with `image`: {n} frame(s) resized to the model resolution {oh}x{ow} give {n} x {want:?}"
                    )));
                }
            }
            let mut pre = Preprocessor::new(fw.max(1920), fh.max(1080), oh, ow, vc.patch, vc.merge, vc.temporal_patch);
            let per = pre.patches() * pre.row_len();
            let mut pv = vec![0f32; n * per];
            for i in 0..n {
                let f = Frame { data: &px[i * frame_bytes..(i + 1) * frame_bytes], width: fw, height: fh, stride: 0, format: PixelFormat::Rgb8 };
                pre.pixel_values(i, &f, &mut pv[i * per..(i + 1) * per])?;
            }
            let grids = vec![Grid { t: 1, h: oh / vc.patch, w: ow / vc.patch }; n];
            outs.push(("pixel_values".into(), vec![n * pre.patches(), pre.row_len()], Data::F32(pv.clone())));
            (grids, Images::Pixels(pv))
        }
    };
    let mut ids = Vec::new();
    // the prompt fits the KV cache the model is planned for (an engine's capacity)
    let max_prompt = cfg.max_prompt_len();
    let max_instr = cfg.ftact.max_instruction_tokens;
    if let Some(shape) = shape_within(&inp, "input_ids", max_prompt, "the model's prompt capacity max_prompt_len")? {
        if shape.len() != 1 {
            return Err(bad(format!("`input_ids`: expected shape [L], found {shape:?}")));
        }
        ids = inp.read_i64("input_ids")?.map(|(_, v)| v).unwrap_or_default();
        if inp.info("instruction").is_some() {
            return Err(bad("`instruction` builds the prompt from the template, `input_ids` replaces it: give one of them".into()));
        }
    } else if inp.info("instruction").is_some() {
        if inp.info("instruction_ids").is_some() {
            return Err(bad("give `instruction` (text) or `instruction_ids`, not both".into()));
        }
        let instr = instruction_text(&md, &inp)?;
        prompt::build(cfg, &instr, &grids, &mut ids)?;
        outs.push(("instruction_ids".into(), vec![instr.len()], Data::I64(instr)));
    } else {
        let shape = shape_within(&inp, "instruction_ids", max_instr, "prompt.max_instruction_tokens")?
            .ok_or_else(|| bad("`input_ids`, `instruction_ids` or `instruction` is required".into()))?;
        if shape.len() != 1 {
            return Err(bad(format!("`instruction_ids`: expected shape [n], found {shape:?}")));
        }
        let (_, instr) = inp.read_i64("instruction_ids")?.unwrap_or_default();
        prompt::build(cfg, &instr, &grids, &mut ids)?;
    }
    if ids.len() > max_prompt {
        return Err(bad(format!("the prompt is {} tokens, more than the model's prompt capacity {max_prompt}", ids.len())));
    }
    // the act's inputs are checked before anything runs
    let act = match (&cfg.ftact.action, &model.action, &model.plan.kv_proj) {
        (Some(a), Some(_), Some(_)) => {
            let (state, mask, noise) = act_inputs(&inp, a.horizon, a.action_dim)?;
            Some(ActInputs { state, mask, noise })
        }
        _ => None,
    };
    let tokens_in = match &images {
        Images::Tokens(v) => Some(v.clone()),
        Images::Pixels(_) => None,
    };
    let acts = Options { exact_activations, ..Options::default() }.activations(cfg);
    let t = rt::run(&model, backend, threads, acts, &grids, &ids, images, act)?;
    let l = ids.len();
    outs.push(("input_ids".into(), vec![l], Data::I64(ids)));
    outs.push(("position_ids".into(), vec![3, l], Data::I64(t.positions.clone())));
    let take = |name: &str| t.get(name).map(|(n, s, v)| (n.clone(), s.clone(), Data::F32(v.clone())));
    match (tokens_in, take("vision_embeds")) {
        (Some(v), _) => outs.push(("vision_embeds".into(), vec![v.len() / d, d], Data::F32(v))),
        (None, Some(v)) => outs.push(v),
        (None, None) => return Err(bad("trace: the vision tower produced no image tokens".into())),
    }
    for name in ["prefill_hidden", "latents", "spatial_hidden", "waypoints", "plan_kv"] {
        outs.extend(take(name));
    }
    if let (Some(a), Some(actions)) = (&cfg.ftact.action, &t.actions) {
        let ts: Vec<f32> = t.timesteps.iter().map(|&x| x as f32).collect();
        outs.push(("sampler_timesteps".into(), vec![ts.len()], Data::F32(ts)));
        outs.extend(take("sampler_x"));
        outs.push(("actions".into(), vec![a.horizon, a.action_dim], Data::F32(actions.clone())));
    }
    let wp = t.get("waypoints").map(|w| w.2.clone()).unwrap_or_default();
    let note = match backend {
        Backend::Cpu => String::new(),
        Backend::Wgpu => {
            format!(" on {} (wgpu: vision tower, text decoder, plan, action model and its sampler; CPU: preprocessing, embedding gather)", t.describe)
        }
    };
    finish(out, &outs, &wp, &note)
}

fn finish(out: &Path, outs: &[(String, Vec<usize>, Data)], waypoints: &[f32], note: &str) -> Result<String> {
    st_write::write_all(out, outs)?;
    // written first (a user debugging wants the file), then refused
    for (n, shape, data) in outs {
        if let Data::F32(v) = data {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                let count = v.iter().filter(|x| !x.is_finite()).count();
                return Err(ModelError::Numeric {
                    what: format!(
                        "output `{n}` {shape:?} is {} at flat index {i} ({count} of its {} values are not finite); {} was written for debugging",
                        v[i],
                        v.len(),
                        out.display()
                    ),
                });
            }
        }
    }
    let mut s = format!("wrote {} ({} tensors){note}:\n", out.display(), outs.len());
    for (n, shape, _) in outs {
        s += &format!("  {n:16} {shape:?}\n");
    }
    s += "waypoints (x, y single arm | x, y left | x, y right):\n";
    for w in waypoints.chunks_exact(6) {
        s += &format!("  {:7.4} {:7.4} | {:7.4} {:7.4} | {:7.4} {:7.4}\n", w[0], w[1], w[2], w[3], w[4], w[5]);
    }
    Ok(s)
}

/// `state`, `action_mask` (ones when absent) and the initial noise (`noise` or `seed`), checked.
fn act_inputs(inp: &store::Store, h: usize, ad: usize) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
    let want = |name: &str, shape: &[usize]| -> Result<Option<Vec<f32>>> {
        // the shape before the data: a huge tensor is refused unread
        if let Some(t) = inp.info(name) {
            if t.shape != shape {
                return Err(bad(format!("`{name}`: expected shape {shape:?}, found {:?}", t.shape)));
            }
        }
        match inp.read_f32(name)? {
            None => Ok(None),
            Some((s, v)) if s == shape => Ok(Some(v)),
            Some((s, _)) => Err(bad(format!("`{name}`: expected shape {shape:?}, found {s:?}"))),
        }
    };
    let state = want("state", &[ad])?.ok_or_else(|| bad(format!("`state` F32 [{ad}] is required with an action model")))?;
    let mask = want("action_mask", &[ad])?.unwrap_or_else(|| vec![1.0; ad]);
    if let Some(t) = inp.info("seed") {
        if t.shape != [1] {
            return Err(bad(format!("`seed`: expected shape [1], found {:?}", t.shape)));
        }
    }
    let noise = match (want("noise", &[h, ad])?, inp.read_i64("seed")?) {
        (Some(_), Some(_)) => return Err(bad("give `noise` or `seed`, not both".into())),
        (Some(n), None) => n,
        (None, Some((s, v))) if s == [1] => {
            let mut n = vec![0f32; h * ad];
            // an I64 seed's bits are the u64 seed (Python writes seeds >= 2^63 as negatives)
            ftact_model::rng::Xoshiro256::seeded(v[0].cast_unsigned()).normals(&mut n);
            n
        }
        (None, Some((s, _))) => return Err(bad(format!("`seed`: expected shape [1], found {s:?}"))),
        (None, None) => return Err(bad(format!("`noise` F32 [{h}, {ad}] or `seed` I64 [1] is required with an action model"))),
    };
    for (name, v) in [("state", &state), ("action_mask", &mask), ("noise", &noise)] {
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(bad(format!("`{name}`[{i}] is {} (must be finite)", v[i])));
        }
    }
    Ok((state, mask, noise))
}
