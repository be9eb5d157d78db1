//! Random models of a given config (`ftact synth`): every tensor DESIGN §2 lists, under Hub
//! names, with a scale that keeps activations O(1). For demos, benchmarks and tests of loading;
//! parity is shown on the reference generator's models, not these.
//!
//! Files are written by [`crate::st_write::Writer`]: through an exclusive temporary renamed
//! when complete, never over a symlink or a special file, nothing left behind on an error.

use std::path::Path;

use ftact_quant::{encode_all, WType};

use ftact_model::config::Config;
use ftact_model::error::{ModelError, Result};
use ftact_model::rng::Xoshiro256;

use crate::st_write::{Decl, Writer};

#[derive(Clone, Copy, Debug)]
pub enum Init {
    /// 1 + 0.1·u (norm weights)
    Norm,
    /// std 0.02
    Small,
    /// std 1/sqrt(fan_in) (matrices)
    Fan(usize),
    /// std 1 (embeddings, learned tokens)
    Unit,
}

impl Init {
    /// (mean, standard deviation) of the values; they are drawn uniform with that variance,
    /// base + sqrt(3)·std·(2u − 1).
    pub fn mean_std(self) -> (f64, f64) {
        match self {
            Init::Norm => (1.0, 0.1),
            Init::Small => (0.0, 0.02),
            Init::Fan(f) => (0.0, 1.0 / (f as f64).sqrt()),
            Init::Unit => (0.0, 1.0),
        }
    }
}

pub struct Entry {
    pub name: String,
    pub shape: Vec<usize>,
    pub init: Init,
}

/// Every tensor a model of `c` has, in a stable order.
pub fn manifest(c: &Config) -> Vec<Entry> {
    let mut v = Vec::new();
    let mut put = |name: String, shape: Vec<usize>, init: Init| v.push(Entry { name, shape, init });
    let lin = |put: &mut dyn FnMut(String, Vec<usize>, Init), p: &str, o: usize, i: usize, bias: bool| {
        put(format!("{p}.weight"), vec![o, i], Init::Fan(i));
        if bias {
            put(format!("{p}.bias"), vec![o], Init::Small);
        }
    };
    let vc = &c.vision;
    let h = vc.hidden;
    put(
        "visual.patch_embed.proj.weight".into(),
        vec![h, vc.in_chans, vc.temporal_patch, vc.patch, vc.patch],
        Init::Fan(vc.in_chans * vc.temporal_patch * vc.patch * vc.patch),
    );
    for b in 0..vc.depth {
        let p = format!("visual.blocks.{b}");
        put(format!("{p}.norm1.weight"), vec![h], Init::Norm);
        put(format!("{p}.norm2.weight"), vec![h], Init::Norm);
        lin(&mut put, &format!("{p}.attn.qkv"), 3 * h, h, true);
        lin(&mut put, &format!("{p}.attn.proj"), h, h, true);
        lin(&mut put, &format!("{p}.mlp.gate_proj"), vc.ffn, h, true);
        lin(&mut put, &format!("{p}.mlp.up_proj"), vc.ffn, h, true);
        lin(&mut put, &format!("{p}.mlp.down_proj"), h, vc.ffn, true);
    }
    put("visual.merger.ln_q.weight".into(), vec![h], Init::Norm);
    lin(&mut put, "visual.merger.mlp.0", 4 * h, 4 * h, true);
    lin(&mut put, "visual.merger.mlp.2", vc.out_hidden, 4 * h, true);

    let t = &c.text;
    let d = t.hidden;
    let (q, kv) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
    put("model.embed_tokens.weight".into(), vec![t.vocab, d], Init::Unit);
    for l in 0..t.layers {
        let p = format!("model.layers.{l}");
        lin(&mut put, &format!("{p}.self_attn.q_proj"), q, d, true);
        lin(&mut put, &format!("{p}.self_attn.k_proj"), kv, d, true);
        lin(&mut put, &format!("{p}.self_attn.v_proj"), kv, d, true);
        lin(&mut put, &format!("{p}.self_attn.o_proj"), d, q, false);
        lin(&mut put, &format!("{p}.mlp.gate_proj"), t.ffn, d, false);
        lin(&mut put, &format!("{p}.mlp.up_proj"), t.ffn, d, false);
        lin(&mut put, &format!("{p}.mlp.down_proj"), d, t.ffn, false);
        put(format!("{p}.input_layernorm.weight"), vec![d], Init::Norm);
        put(format!("{p}.post_attention_layernorm.weight"), vec![d], Init::Norm);
    }
    put("model.norm.weight".into(), vec![d], Init::Norm);

    let pc = &c.ftact.plan;
    put("plan.spatial_tokens".into(), vec![pc.spatial_tokens, d], Init::Unit);
    lin(&mut put, "plan.waypoint_head.fc1", pc.waypoint_hidden, d, true);
    lin(&mut put, "plan.waypoint_head.fc2", 6, pc.waypoint_hidden, true);
    if let Some(a) = &c.ftact.action {
        let dd = a.hidden;
        let hd = dd / a.heads;
        lin(&mut put, "plan.kv_proj.k", dd, kv, true);
        lin(&mut put, "plan.kv_proj.v", dd, kv, true);
        for e in ["t_embedder", "freq_embedder"] {
            lin(&mut put, &format!("action.model.{e}.mlp.0"), dd, 256, true);
            lin(&mut put, &format!("action.model.{e}.mlp.2"), dd, dd, true);
        }
        put("action.model.x_pos_embed".into(), vec![1, a.horizon + 3, dd], Init::Small);
        for b in 0..a.depth {
            let p = format!("action.model.blocks.{b}");
            for n in ["norm1", "norm2", "norm3"] {
                put(format!("{p}.{n}.weight"), vec![dd], Init::Norm);
            }
            lin(&mut put, &format!("{p}.attn.qkv"), 3 * dd, dd, true);
            lin(&mut put, &format!("{p}.attn.proj"), dd, dd, true);
            put(format!("{p}.attn.q_norm.weight"), vec![hd], Init::Norm);
            put(format!("{p}.attn.k_norm.weight"), vec![hd], Init::Norm);
            lin(&mut put, &format!("{p}.cross_attn.q"), dd, dd, true);
            lin(&mut put, &format!("{p}.cross_attn.kv"), 2 * dd, dd, true);
            lin(&mut put, &format!("{p}.cross_attn.proj"), dd, dd, true);
            put(format!("{p}.cross_attn.q_norm.weight"), vec![hd], Init::Norm);
            put(format!("{p}.cross_attn.k_norm.weight"), vec![hd], Init::Norm);
            lin(&mut put, &format!("{p}.ffn.fc1"), dd, dd, true);
            lin(&mut put, &format!("{p}.ffn.fc2"), dd, dd, true);
        }
        put("action.model.final_layer.norm_final.weight".into(), vec![dd], Init::Norm);
        lin(&mut put, "action.model.final_layer.ffn_final.fc1", dd, dd, true);
        lin(&mut put, "action.model.final_layer.ffn_final.fc2", a.action_dim, dd, true);
        lin(&mut put, "action.state_adaptor.0", dd, 2 * a.action_dim, true);
        lin(&mut put, "action.state_adaptor.2", dd, dd, true);
        lin(&mut put, "action.state_adaptor.4", dd, dd, true);
    }
    v
}

/// Elements of each entry (saturating: the writer has already refused any that overflow).
fn decls_elems(entries: &[Entry]) -> Vec<usize> {
    entries.iter().map(|e| e.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).unwrap_or(usize::MAX)).collect()
}

/// Writes `model.safetensors` for `c` into `dir` (the JSON files are the caller's).
pub fn write_weights(c: &Config, dir: &Path, seed: u64, wtype: WType, progress: impl FnMut(usize, usize)) -> Result<()> {
    write_filtered(c, &dir.join("model.safetensors"), seed, wtype, |_| true, progress)
}

/// Writes the tensors of `c` whose names pass `keep` to one safetensors file (benchmarks write
/// only the part they time, e.g. `visual.*`).
pub fn write_filtered(c: &Config, path: &Path, seed: u64, wtype: WType, keep: impl Fn(&str) -> bool, mut progress: impl FnMut(usize, usize)) -> Result<()> {
    // element formats only: q8_0 is a block format whose files carry a quant section
    if !matches!(wtype, WType::F32 | WType::F16 | WType::BF16) {
        return Err(ModelError::input(format!(
            "synth writes F32, F16 or BF16 elements, not {} (a {} model comes from convert::synth_converted, `ftact synth --dtype {}`)",
            wtype.name(),
            wtype.name(),
            wtype.name().to_lowercase()
        )));
    }
    let entries: Vec<Entry> = manifest(c).into_iter().filter(|e| keep(&e.name)).collect();
    let decls: Vec<Decl> = entries.iter().map(|e| Decl { name: e.name.clone(), dtype: wtype.name(), shape: e.shape.clone(), elem: wtype.size() }).collect();
    let total = decls.iter().fold(0usize, |a, d| a.saturating_add(d.bytes()));
    let mut w = Writer::create(path, decls)?;
    let mut rng = Xoshiro256::seeded(seed);
    const CHUNK: usize = 1 << 16;
    let mut vals = vec![0f32; CHUNK];
    let mut bytes = Vec::with_capacity(CHUNK * 4);
    let mut done = 0usize;
    for (e, d) in entries.iter().zip(&decls_elems(&entries)) {
        let n = *d; // elements, checked by `Writer::create` (which refuses sizes that overflow)
        let (base, std) = e.init.mean_std();
        // uniform with the same variance: sqrt(3)·std·(2u − 1)
        let a = 3f64.sqrt() * std;
        let mut left = n;
        while left > 0 {
            let k = left.min(CHUNK);
            for v in &mut vals[..k] {
                *v = (base + a * (2.0 * rng.uniform() - 1.0)) as f32;
            }
            bytes.clear();
            encode_all(wtype, &vals[..k], &mut bytes);
            w.write(&bytes)?;
            left -= k;
            done = done.saturating_add(bytes.len());
        }
        progress(done, total);
    }
    Ok(w.finish()?)
}
