//! The backend-neutral description of the step (DESIGN §1): each architecture (`arch/`) writes
//! its forward once, as op lists ("stages") over named buffers and borrowed weight views, built
//! at open from the config and the weights; an executor (ftact-runtime: the CPU one over the
//! SIMD kernels and the thread pool, the wgpu one over the WGSL kernels) maps each op to a
//! kernel and never names a tensor or an architecture. The shape follows llama.cpp's model
//! graphs (ggml's `ggml_cgraph`), kept to what this pipeline needs: no automatic shape
//! inference, every node states its extents.
//!
//! Values that change from call to call without rebuilding (the prompt length L, the position
//! of each image's tokens in the prompt) are stage parameters ([`Param`]); an op's row count,
//! cache start or copy offset is an affine [`Expr`] `a·p + b` of at most one of them. A row
//! count that depends on a parameter may be run at its bound ([`Expr::max`]) by an executor
//! that plans fixed dispatch sizes (wgpu): the builders guarantee that the rows past the real
//! count are never read by a real row (causal attention; see `arch::text`).
//!
//! Buffers are f32 or i64, zero-initialised unless they carry constant data; `host_write`
//! buffers are written by the caller between runs (embeddings, positions, pixels, state),
//! `host_read` ones are read back after a stage (results, and traced intermediates). A stage's
//! [`Tap`]s name what a buffer holds after it ran: `ftact trace` writes exactly those, on either
//! executor.

use std::collections::HashMap;

use ftact_kernels::{WMat, WVec};

use crate::config::NormKind;
use crate::error::{ModelError, Result};
use crate::linear::Linear;
use crate::sampler::Sampler;

/// A buffer of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct BufId(pub u32);
/// A weight view of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct WeightId(pub u32);
/// A per-call parameter of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ParamId(pub u16);
/// A stage (op list) of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct StageId(pub u16);
/// A rotary frequency table of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct RopeId(pub u16);
/// A list of attention segments of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SegId(pub u16);
/// A row index table of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct IndexId(pub u16);
/// A diffusion sampler of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SamplerId(pub u16);

/// `a·param + b` (or `b` without a parameter); never negative once resolved.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Expr {
    pub param: Option<ParamId>,
    pub a: i64,
    pub b: i64,
    /// the largest value it takes for any parameter value within the parameter's bound
    pub max: usize,
}

impl Expr {
    /// A constant.
    pub const fn c(v: usize) -> Expr {
        Expr { param: None, a: 0, b: v as i64, max: v }
    }
    /// The value for the parameter values `params` (indexed by [`ParamId`]).
    #[inline]
    pub fn eval(&self, params: &[usize]) -> usize {
        match self.param {
            None => self.b as usize,
            // in range by construction: Graph::check_params bounds every parameter and
            // Graph::expr checks both ends of the range
            Some(p) => (self.a * params[p.0 as usize] as i64 + self.b) as usize,
        }
    }
    pub fn is_const(&self) -> bool {
        self.param.is_none()
    }
    /// k · self (element counts from row counts)
    pub fn times(self, k: usize) -> Expr {
        Expr { param: self.param, a: self.a * k as i64, b: self.b * k as i64, max: self.max * k }
    }
}

/// Element type of a buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    F32,
    /// positions (M-RoPE)
    I64,
}

/// Initial contents of a buffer.
#[derive(Clone, Debug, PartialEq)]
pub enum Init {
    Zero,
    F32(Vec<f32>),
    I64(Vec<i64>),
}

#[derive(Clone, Debug)]
pub struct Buffer {
    /// what it holds, for messages and GPU labels ("text.x", "vision.qkv", ...)
    pub name: String,
    pub dtype: DType,
    /// elements
    pub len: usize,
    pub init: Init,
    pub host_write: bool,
    pub host_read: bool,
}

/// A weight view: a matrix (linear layers) or a vector (norms, biases, position embeddings).
#[derive(Clone, Copy, Debug)]
pub enum Weight<'a> {
    Mat(WMat<'a>),
    Vec(WVec<'a>),
}

impl<'a> Weight<'a> {
    pub fn bytes(&self) -> &'a [u8] {
        match self {
            Weight::Mat(m) => m.bytes,
            Weight::Vec(v) => v.bytes,
        }
    }
}

/// Unary activations, in place.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    Silu,
    Sigmoid,
    Relu,
    /// exact (erf) GELU
    GeluErf,
    /// tanh-approximated GELU
    GeluTanh,
}

/// Rows of `width` floats starting at element `off` of `buf`, `stride` floats apart (a column
/// block of a fused buffer when stride > width).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Strided {
    pub buf: BufId,
    pub off: usize,
    pub stride: usize,
}

/// A contiguous run of rows that attend to each other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Segment {
    pub start: usize,
    pub len: usize,
}

/// One node. Row-major f32 activations; weight matrices are [out, in] as the checkpoints
/// store them.
#[derive(Clone, Debug)]
pub enum Op {
    /// y[rows, n] = x[rows, k] · Wᵀ (+ b); W [n, k]
    Linear { w: WeightId, b: Option<WeightId>, x: BufId, y: BufId, rows: Expr },
    /// out[rows, d] = norm(x[rows, d]) · w, d = the weight's length (RMSNorm or timm's var norm)
    Norm { kind: NormKind, w: WeightId, eps: f32, x: BufId, out: BufId, rows: Expr },
    /// M-RoPE (rotate_half) in place on `rows` rows of `heads` × `head_dim` at x.off + r·x.stride;
    /// positions i64 [3, pos_stride] (axis-major; row r of axis s at s·pos_stride + r)
    Rope { x: Strided, rows: Expr, heads: usize, head_dim: usize, pos: BufId, pos_stride: usize, sections: [usize; 3], rope: RopeId },
    /// k, v rows [rows, kv_heads·hd] → caches [kv_heads, cap, hd] at positions start..start+rows
    KvAppend { k: BufId, v: BufId, kc: BufId, vc: BufId, rows: Expr, kv_heads: usize, head_dim: usize, cap: usize, start: Expr },
    /// causal GQA over a cache: query row r (at position start + r) attends to 0..=start+r;
    /// q, out [rows, heads·hd]
    Attention { q: BufId, kc: BufId, vc: BufId, out: BufId, rows: Expr, heads: usize, kv_heads: usize, head_dim: usize, cap: usize, start: Expr },
    /// every one of m query rows attends to all n key rows; out [m, heads·hd]
    AttentionFull { q: Strided, k: Strided, v: Strided, out: BufId, m: usize, n: usize, heads: usize, head_dim: usize },
    /// rows attend within their segment only (block-diagonal); out [rows, heads·hd]
    AttentionSegments { q: Strided, k: Strided, v: Strided, out: BufId, rows: usize, heads: usize, head_dim: usize, segs: SegId },
    /// y[..len] += x[..len]
    Add { y: BufId, x: BufId, len: Expr },
    /// y[..w.len] += w
    AddWeight { y: BufId, w: WeightId },
    /// x[..len] = act(x[..len])
    Act { act: Act, x: BufId, len: Expr },
    /// gate[..len] = silu(gate) · up (SwiGLU)
    SiluMul { gate: BufId, up: BufId, len: Expr },
    /// dst[dst_off..+len] = src[src_off..+len] (distinct buffers)
    Copy { src: BufId, src_off: Expr, dst: BufId, dst_off: Expr, len: usize },
    /// dst[i, :] = src[idx[i], :], rows of `width`
    GatherRows { src: BufId, dst: BufId, idx: IndexId, width: usize },
    /// dst[r] = cat(x[r, :width], mask[mask_off..mask_off+width]) for `rows` rows
    AdaptorIn { x: BufId, mask: BufId, mask_off: usize, dst: BufId, rows: usize, width: usize },
    /// one scheduler update of sample x from the model output (step `step` of `sampler`;
    /// `hist` f32 [len] is the multistep history where the executor keeps it on the device)
    SamplerStep { sampler: SamplerId, step: usize, x: BufId, out: BufId, hist: BufId },
}

/// A named intermediate: after its stage ran, `buf[..product(shape)]` holds it.
#[derive(Clone, Debug)]
pub struct Tap {
    pub name: &'static str,
    pub buf: BufId,
    pub shape: Vec<Expr>,
}

#[derive(Clone, Debug)]
pub struct Stage {
    pub name: &'static str,
    pub ops: Vec<Op>,
    pub taps: Vec<Tap>,
}

/// A per-call parameter and its bound.
#[derive(Clone, Debug)]
pub struct Param {
    pub name: &'static str,
    pub min: usize,
    pub max: usize,
}

/// Rotary frequencies: f64 [head_dim/2], positions below `max_pos`.
#[derive(Clone, Debug)]
pub struct Rope {
    pub inv_freq: Vec<f64>,
    pub max_pos: usize,
}

/// The stages of one executor (the planner's or the actor's), their buffers and weights.
pub struct Graph<'a> {
    pub params: Vec<Param>,
    pub bufs: Vec<Buffer>,
    pub weights: Vec<Weight<'a>>,
    pub ropes: Vec<Rope>,
    pub segs: Vec<Vec<Segment>>,
    pub indices: Vec<Vec<usize>>,
    pub samplers: Vec<Sampler>,
    pub stages: Vec<Stage>,
    /// per weight, what it is (the tensor name from the store, see [`Graph::label_weights`]);
    /// empty until labelled
    pub labels: Vec<String>,
    /// weight ids by (address, length): a view used by several stages is one weight
    dedup: HashMap<(usize, usize), WeightId>,
}

impl Default for Graph<'_> {
    fn default() -> Self {
        Graph::new()
    }
}

impl<'a> Graph<'a> {
    pub fn new() -> Graph<'a> {
        Graph {
            params: Vec::new(),
            bufs: Vec::new(),
            weights: Vec::new(),
            ropes: Vec::new(),
            segs: Vec::new(),
            indices: Vec::new(),
            samplers: Vec::new(),
            stages: Vec::new(),
            labels: Vec::new(),
            dedup: HashMap::new(),
        }
    }

    pub fn param(&mut self, name: &'static str, min: usize, max: usize) -> ParamId {
        self.params.push(Param { name, min, max });
        ParamId((self.params.len() - 1) as u16)
    }

    /// `a·p + b`, checked to stay within [0, usize] over p's whole range.
    pub fn expr(&self, p: ParamId, a: i64, b: i64) -> Result<Expr> {
        let pr = &self.params[p.0 as usize];
        let at = |v: usize| (v as i64).checked_mul(a).and_then(|x| x.checked_add(b));
        match (at(pr.min), at(pr.max)) {
            (Some(lo), Some(hi)) if lo >= 0 && hi >= 0 => Ok(Expr { param: Some(p), a, b, max: lo.max(hi) as usize }),
            _ => Err(ModelError::Unsupported { what: format!("graph: {a}·{} + {b} leaves 0..=usize over {}..={}", pr.name, pr.min, pr.max) }),
        }
    }

    /// A zero-initialised f32 buffer.
    pub fn buf(&mut self, name: impl Into<String>, len: usize) -> BufId {
        self.push(Buffer { name: name.into(), dtype: DType::F32, len, init: Init::Zero, host_write: false, host_read: false })
    }
    /// An f32 buffer the caller writes between runs.
    pub fn input(&mut self, name: impl Into<String>, len: usize) -> BufId {
        self.push(Buffer { name: name.into(), dtype: DType::F32, len, init: Init::Zero, host_write: true, host_read: false })
    }
    /// An i64 buffer the caller writes between runs (positions).
    pub fn input_i64(&mut self, name: impl Into<String>, len: usize) -> BufId {
        self.push(Buffer { name: name.into(), dtype: DType::I64, len, init: Init::Zero, host_write: true, host_read: false })
    }
    /// A constant f32 buffer.
    pub fn constant(&mut self, name: impl Into<String>, data: Vec<f32>) -> BufId {
        let len = data.len();
        self.push(Buffer { name: name.into(), dtype: DType::F32, len, init: Init::F32(data), host_write: false, host_read: false })
    }
    /// A constant i64 buffer.
    pub fn constant_i64(&mut self, name: impl Into<String>, data: Vec<i64>) -> BufId {
        let len = data.len();
        self.push(Buffer { name: name.into(), dtype: DType::I64, len, init: Init::I64(data), host_write: false, host_read: false })
    }
    fn push(&mut self, b: Buffer) -> BufId {
        self.bufs.push(b);
        BufId((self.bufs.len() - 1) as u32)
    }
    /// Marks a buffer as read back by the caller.
    pub fn read(&mut self, b: BufId) -> BufId {
        self.bufs[b.0 as usize].host_read = true;
        b
    }
    /// Marks a buffer as written by the caller as well.
    pub fn writable(&mut self, b: BufId) -> BufId {
        self.bufs[b.0 as usize].host_write = true;
        b
    }
    pub fn len(&self, b: BufId) -> usize {
        self.bufs[b.0 as usize].len
    }

    fn weight(&mut self, w: Weight<'a>) -> WeightId {
        let key = (w.bytes().as_ptr() as usize, w.bytes().len());
        if let Some(&id) = self.dedup.get(&key) {
            return id;
        }
        self.weights.push(w);
        let id = WeightId((self.weights.len() - 1) as u32);
        self.dedup.insert(key, id);
        id
    }
    pub fn mat(&mut self, w: WMat<'a>) -> WeightId {
        self.weight(Weight::Mat(w))
    }
    pub fn vec(&mut self, v: WVec<'a>) -> WeightId {
        self.weight(Weight::Vec(v))
    }
    /// Names every weight by its bytes (`Store::name_of`: the tensor, and the row range of a
    /// part of one), for messages and GPU labels, so that no builder spells a name.
    pub fn label_weights(&mut self, name_of: impl Fn(&[u8]) -> Option<String>) {
        self.labels = self.weights.iter().enumerate().map(|(i, w)| name_of(w.bytes()).unwrap_or_else(|| format!("weight {i}"))).collect();
    }
    pub fn rope(&mut self, inv_freq: Vec<f64>, max_pos: usize) -> RopeId {
        self.ropes.push(Rope { inv_freq, max_pos });
        RopeId((self.ropes.len() - 1) as u16)
    }
    pub fn segments(&mut self, s: Vec<Segment>) -> SegId {
        self.segs.push(s);
        SegId((self.segs.len() - 1) as u16)
    }
    pub fn index(&mut self, idx: Vec<usize>) -> IndexId {
        self.indices.push(idx);
        IndexId((self.indices.len() - 1) as u16)
    }
    pub fn sampler(&mut self, s: Sampler) -> SamplerId {
        self.samplers.push(s);
        SamplerId((self.samplers.len() - 1) as u16)
    }
    pub fn stage(&mut self, name: &'static str) -> StageId {
        self.stages.push(Stage { name, ops: Vec::new(), taps: Vec::new() });
        StageId((self.stages.len() - 1) as u16)
    }
    pub fn stage_named(&self, name: &str) -> Option<StageId> {
        self.stages.iter().position(|s| s.name == name).map(|i| StageId(i as u16))
    }

    /// Appends an op to a stage.
    pub fn op(&mut self, s: StageId, op: Op) {
        self.stages[s.0 as usize].ops.push(op);
    }
    /// Names what `buf` holds after stage `s`.
    pub fn tap(&mut self, s: StageId, name: &'static str, buf: BufId, shape: Vec<Expr>) {
        self.read(buf);
        self.stages[s.0 as usize].taps.push(Tap { name, buf, shape });
    }

    /// y = x·Wᵀ (+ b) over `rows` rows.
    pub fn linear(&mut self, s: StageId, l: &Linear<'a>, x: BufId, y: BufId, rows: Expr) {
        let w = self.mat(l.weight);
        let b = l.bias.map(|b| self.vec(b));
        self.op(s, Op::Linear { w, b, x, y, rows });
    }
    #[allow(clippy::too_many_arguments)]
    pub fn norm(&mut self, s: StageId, kind: NormKind, w: WVec<'a>, eps: f32, x: BufId, out: BufId, rows: Expr) {
        let w = self.vec(w);
        self.op(s, Op::Norm { kind, w, eps, x, out, rows });
    }
    pub fn act(&mut self, s: StageId, act: Act, x: BufId, len: Expr) {
        self.op(s, Op::Act { act, x, len });
    }
    pub fn add(&mut self, s: StageId, y: BufId, x: BufId, len: Expr) {
        self.op(s, Op::Add { y, x, len });
    }
    pub fn copy(&mut self, s: StageId, src: BufId, src_off: Expr, dst: BufId, dst_off: Expr, len: usize) {
        self.op(s, Op::Copy { src, src_off, dst, dst_off, len });
    }
    /// A copy at constant offsets.
    pub fn copy_c(&mut self, s: StageId, src: BufId, src_off: usize, dst: BufId, dst_off: usize, len: usize) {
        self.copy(s, src, Expr::c(src_off), dst, Expr::c(dst_off), len);
    }

    /// Checks every op's extents against its buffers at the bounds of its expressions, and the
    /// rules executors rely on (distinct buffers where an op reads one and writes another, one
    /// parameter per expression). Executors call it before planning anything.
    pub fn validate(&self) -> Result<()> {
        for st in &self.stages {
            for (i, op) in st.ops.iter().enumerate() {
                self.check_op(op).map_err(|what| ModelError::Unsupported { what: format!("graph stage `{}` op {i} ({op:?}): {what}", st.name) })?;
            }
            for t in &st.taps {
                let n = t.shape.iter().try_fold(1usize, |a, e| a.checked_mul(e.max)).unwrap_or(usize::MAX);
                if n > self.len(t.buf) {
                    return Err(ModelError::Unsupported { what: format!("graph stage `{}`: tap `{}` of {n} values exceeds its buffer", st.name, t.name) });
                }
            }
        }
        Ok(())
    }

    fn check_op(&self, op: &Op) -> std::result::Result<(), String> {
        let len = |b: BufId| self.bufs.get(b.0 as usize).map(|x| x.len).ok_or(format!("buffer {} does not exist", b.0));
        let f32b = |b: BufId| -> std::result::Result<usize, String> {
            let n = len(b)?;
            if self.bufs[b.0 as usize].dtype != DType::F32 {
                return Err(format!("buffer `{}` is not f32", self.bufs[b.0 as usize].name));
            }
            Ok(n)
        };
        let need = |b: BufId, n: usize| -> std::result::Result<(), String> {
            let have = f32b(b)?;
            if have < n {
                return Err(format!("buffer `{}` holds {have} values, needs {n}", self.bufs[b.0 as usize].name));
            }
            Ok(())
        };
        let distinct = |a: BufId, b: BufId| if a == b { Err("reads and writes the same buffer".to_string()) } else { Ok(()) };
        let strided = |s: &Strided, rows: usize, width: usize| -> std::result::Result<(), String> {
            if rows == 0 {
                return Ok(());
            }
            if s.stride < width {
                return Err(format!("stride {} below the row width {width}", s.stride));
            }
            need(s.buf, s.off + (rows - 1) * s.stride + width)
        };
        // the attention kernels take one row stride for keys and values
        let one_kv_stride = |k: &Strided, v: &Strided| {
            if k.stride != v.stride {
                return Err(format!("key stride {} and value stride {} differ (one key/value row stride)", k.stride, v.stride));
            }
            Ok(())
        };
        let wmat = |w: WeightId| match self.weights.get(w.0 as usize) {
            Some(Weight::Mat(m)) => Ok(*m),
            _ => Err(format!("weight {} is not a matrix", w.0)),
        };
        let wvec = |w: WeightId| match self.weights.get(w.0 as usize) {
            Some(Weight::Vec(v)) => Ok(*v),
            _ => Err(format!("weight {} is not a vector", w.0)),
        };
        match op {
            Op::Linear { w, b, x, y, rows } => {
                let m = wmat(*w)?;
                distinct(*x, *y)?;
                need(*x, rows.max * m.cols)?;
                need(*y, rows.max * m.rows)?;
                if let Some(b) = b {
                    if wvec(*b)?.len != m.rows {
                        return Err("bias length differs from the output width".into());
                    }
                }
            }
            Op::Norm { w, x, out, rows, .. } => {
                let d = wvec(*w)?.len;
                distinct(*x, *out)?;
                need(*x, rows.max * d)?;
                need(*out, rows.max * d)?;
            }
            Op::Rope { x, rows, heads, head_dim, pos, pos_stride, sections, rope } => {
                strided(x, rows.max, heads * head_dim)?;
                if sections.iter().sum::<usize>() * 2 != *head_dim {
                    return Err(format!("sections {sections:?} do not sum to head_dim/2"));
                }
                if self.bufs.get(pos.0 as usize).map(|b| b.dtype) != Some(DType::I64) || len(*pos)? < 3 * pos_stride || *pos_stride < rows.max {
                    return Err("positions must be i64 [3, pos_stride >= rows]".into());
                }
                if self.ropes.get(rope.0 as usize).map(|r| r.inv_freq.len()) != Some(head_dim / 2) {
                    return Err("rotary table of the wrong width".into());
                }
            }
            Op::KvAppend { k, v, kc, vc, rows, kv_heads, head_dim, cap, start } => {
                let w = kv_heads * head_dim;
                need(*k, rows.max * w)?;
                need(*v, rows.max * w)?;
                need(*kc, w * cap)?;
                need(*vc, w * cap)?;
                for (a, b) in [(*k, *kc), (*k, *vc), (*v, *kc), (*v, *vc), (*kc, *vc)] {
                    distinct(a, b)?;
                }
                if start.max + rows.max > *cap {
                    return Err(format!("positions up to {} exceed the cache capacity {cap}", start.max + rows.max));
                }
            }
            Op::Attention { q, kc, vc, out, rows, heads, kv_heads, head_dim, cap, start } => {
                if *kv_heads == 0 || heads % kv_heads != 0 {
                    return Err("heads not a multiple of kv_heads".into());
                }
                need(*q, rows.max * heads * head_dim)?;
                need(*out, rows.max * heads * head_dim)?;
                need(*kc, kv_heads * head_dim * cap)?;
                need(*vc, kv_heads * head_dim * cap)?;
                for b in [*q, *kc, *vc] {
                    distinct(b, *out)?;
                }
                if start.max + rows.max > *cap {
                    return Err(format!("positions up to {} exceed the cache capacity {cap}", start.max + rows.max));
                }
            }
            Op::AttentionFull { q, k, v, out, m, n, heads, head_dim } => {
                let w = heads * head_dim;
                one_kv_stride(k, v)?;
                strided(q, *m, w)?;
                strided(k, *n, w)?;
                strided(v, *n, w)?;
                need(*out, m * w)?;
                for s in [q, k, v] {
                    distinct(s.buf, *out)?;
                }
            }
            Op::AttentionSegments { q, k, v, out, rows, heads, head_dim, segs } => {
                let w = heads * head_dim;
                one_kv_stride(k, v)?;
                for s in [q, k, v] {
                    strided(s, *rows, w)?;
                    distinct(s.buf, *out)?;
                }
                need(*out, rows * w)?;
                let sg = self.segs.get(segs.0 as usize).ok_or("no such segment list")?;
                if sg.iter().any(|s| s.start + s.len > *rows) {
                    return Err("a segment exceeds the rows".into());
                }
            }
            Op::Add { y, x, len } | Op::SiluMul { gate: y, up: x, len } => {
                distinct(*x, *y)?;
                need(*x, len.max)?;
                need(*y, len.max)?;
            }
            Op::AddWeight { y, w } => need(*y, wvec(*w)?.len)?,
            Op::Act { x, len, .. } => need(*x, len.max)?,
            Op::Copy { src, src_off, dst, dst_off, len } => {
                distinct(*src, *dst)?;
                need(*src, src_off.max + len)?;
                need(*dst, dst_off.max + len)?;
            }
            Op::GatherRows { src, dst, idx, width } => {
                distinct(*src, *dst)?;
                let ix = self.indices.get(idx.0 as usize).ok_or("no such index table")?;
                need(*dst, ix.len() * width)?;
                need(*src, ix.iter().max().map_or(0, |&m| m + 1) * width)?;
            }
            Op::AdaptorIn { x, mask, mask_off, dst, rows, width } => {
                distinct(*x, *dst)?;
                distinct(*mask, *dst)?;
                need(*x, rows * width)?;
                need(*mask, mask_off + width)?;
                need(*dst, rows * 2 * width)?;
            }
            Op::SamplerStep { sampler, step, x, out, hist } => {
                let s = self.samplers.get(sampler.0 as usize).ok_or("no such sampler")?;
                if *step >= s.steps() {
                    return Err(format!("step {step} of a {}-step sampler", s.steps()));
                }
                let n = s.len();
                need(*x, n)?;
                need(*out, n)?;
                need(*hist, n)?;
                for (a, b) in [(*x, *out), (*x, *hist), (*out, *hist)] {
                    distinct(a, b)?;
                }
            }
        }
        Ok(())
    }

    /// Checks parameter values against their bounds (every run does, before any op).
    pub fn check_params(&self, values: &[usize]) -> Result<()> {
        if values.len() != self.params.len() {
            return Err(ModelError::input(format!("graph: {} parameter values for {} parameters", values.len(), self.params.len())));
        }
        for (p, &v) in self.params.iter().zip(values) {
            if v < p.min || v > p.max {
                return Err(ModelError::input(format!("{} = {v} is outside {}..={}", p.name, p.min, p.max)));
            }
        }
        Ok(())
    }

    /// f32 elements over all buffers, and i64 elements (the arena a CPU executor allocates).
    pub fn elements(&self) -> (usize, usize) {
        let (mut f, mut i) = (0usize, 0usize);
        for b in &self.bufs {
            match b.dtype {
                DType::F32 => f = f.saturating_add(b.len),
                DType::I64 => i = i.saturating_add(b.len),
            }
        }
        (f, i)
    }
}

/// The values a stage's caller writes and reads, by buffer: what an executor offers its
/// caller between runs (the CPU one points into its arena, the wgpu one into host mirrors
/// uploaded before the next run and filled by readbacks). The host owns a host_write buffer
/// whole: after `f32_mut`, every element is the host's (the wgpu executor uploads the whole
/// mirror), so a caller that writes part of one must not rely on the device having changed
/// the rest.
pub trait HostIo {
    /// the f32 buffer `b` (host_write), to fill before the next run
    fn f32_mut(&mut self, b: BufId) -> &mut [f32];
    /// the i64 buffer `b` (host_write)
    fn i64_mut(&mut self, b: BufId) -> &mut [i64];
    /// the f32 buffer `b` (host_read) as of the last run that read it back
    fn f32(&self, b: BufId) -> &[f32];
}
