//! Few-step diffusion samplers of DESIGN §1.4, matching diffusers 0.42's schedulers step for step
//! (with their defaults): `dpmsolver++` (`DPMSolverMultistepScheduler`), `ddim` (`DDIMScheduler`,
//! eta 0) and `flow_euler` (`FlowMatchEulerDiscreteScheduler`, shift 1).
//!
//! What diffusers does, and so what this does:
//! - Noise tables are f32, as diffusers builds them: betas in f32 (`linear`: linspace(1e-4, 0.02);
//!   `scaled_linear`: linspace(√1e-4, √0.02) squared in f32; `squaredcos_cap_v2`:
//!   `betas_for_alpha_bar` in f64, capped at 0.999, rounded), alphas = 1 − β in f32, and
//!   alphas_cumprod = torch.cumprod, which accumulates in f64 and rounds each entry to f32.
//!   torch's CPU linspace and sqrt kernels are not correctly rounded: some of their entries differ
//!   from the correctly rounded value used here by 1 ulp (f32), a ~1e-7 relative effect.
//! - `dpmsolver++` (order 2, midpoint, lower_order_final, final_sigmas_type "zero", "linspace"
//!   spacing): timesteps = round_half_even(linspace(0, T−1, S+1))[::-1][:-1]; σ_k =
//!   sqrt((1 − ᾱ_t)/ᾱ_t) in f32 at those timesteps, then σ_S = 0. α = 1/sqrt(σ²+1), σ_t = σ·α,
//!   λ = ln α − ln σ_t. Step 0 (no history) and the last step (final sigma zero forces it for every
//!   S) are first order; the steps between are second order (the "< 15 steps" rule only matters for
//!   order 3). The last step goes to σ = 0: α = 1, h = ∞ and the result is the x0 prediction itself.
//! - `ddim` ("leading" spacing, steps_offset 0, set_alpha_to_one): timesteps = (S−1−k)·(T div S);
//!   prev = t − T div S, ᾱ_prev = 1 when prev < 0. With clip_sample only the predicted x0 is clipped
//!   to [−1, 1]; the ε used for the direction is the model's ε (`epsilon`) or the one computed from
//!   the unclipped x0 (`sample`): diffusers' default use_clipped_model_output=False.
//! - `flow_euler`: σ_k = f32(linspace(T, f64(f32(1/T))·T, S)_k / T), then 0 (DESIGN's
//!   linspace(1, 1/T, S) up to f32 rounding), timestep = f32(σ_k · T), x ← x + (σ_{k+1} − σ_k)·v.
//!
//! Coefficients are computed once in [`Sampler::new`]. diffusers keeps them as 0-d f32 tensors;
//! where they come from IEEE-exact f32 operations (+ − × ÷ sqrt) this reproduces diffusers' f32
//! values exactly: the dpmsolver++ ε → x0 conversion's α_s, σ_s, all four DDIM coefficients and
//! the flow dt. That matters for the conversion x0 = (x − σ_s·ε)/α_s, which cancels at high noise
//! (α ≈ 5e-5 at t = 999 of squaredcos_cap_v2): f64 values there put the next sample 5e-4 away
//! from diffusers. The coefficients that go through log/exp (λ, h, e^{−h} − 1, r0, σ_t/σ_s) are
//! f64 from the f32 sigmas — their f32 versions would depend on the libm. The per-element update
//! runs in f64 and rounds to f32 (x and model outputs are f32 buffers; diffusers itself casts the
//! sample to f32 inside dpmsolver++ and flow-match steps). The multistep history (the previous
//! x0 prediction) is kept in f64. Measured against diffusers in float64: ≤ 3.2e-7 relative L2 per
//! intermediate sample (tests/sampler.rs).
//!
//! Thread count: a sampler runs on one thread; its results do not depend on anything else.

use crate::config::{BetaSchedule, Prediction, SamplerConfig, SamplerKind};
use crate::error::{ModelError, Result};

const FT: &str = "ftact.json";

/// The largest train_timesteps accepted: T must be exact in f32 (flow timesteps are f32(σ·T)).
const MAX_TRAIN_TIMESTEPS: usize = 1 << 24;

/// Coefficients of one dpmsolver++ step.
#[derive(Clone, Copy, Debug)]
struct DpmStep {
    /// Second order (midpoint) if the previous step's x0 prediction is in the history.
    order2: bool,
    /// α_s0, σ_s0 of the current sigma (epsilon → x0 conversion), f32 values as diffusers'.
    alpha_s0: f64,
    sigma_s0: f64,
    /// σ_t / σ_s0.
    a: f64,
    /// α_t · (e^{−h} − 1).
    b: f64,
    /// 1 / r0 with r0 = h_0 / h (second order only).
    inv_r0: f64,
}

/// Coefficients of one DDIM step: diffusers' f32 values, held as f64.
#[derive(Clone, Copy, Debug)]
struct DdimStep {
    sqrt_a: f64,
    sqrt_b: f64,
    sqrt_a_prev: f64,
    /// sqrt(1 − ᾱ_prev − std²), std = eta·… = 0.
    sqrt_dir: f64,
}

enum Plan {
    /// [S]
    Dpm(Vec<DpmStep>),
    /// [S]
    Ddim(Vec<DdimStep>),
    /// dt_k = σ_{k+1} − σ_k (an f32 difference, held as f64) [S]
    Flow(Vec<f64>),
}

/// A sampler for one SamplerConfig and sample size; every table and history buffer is allocated in
/// new(); nothing allocates afterwards.
pub struct Sampler {
    prediction: Prediction,
    clip: bool,
    len: usize,
    /// f64 [S]: the timestep value fed to the model at each step.
    timesteps: Vec<f64>,
    plan: Plan,
    /// f64 [len]: the x0 prediction of the last step taken (dpmsolver++ only; empty otherwise).
    hist: Vec<f64>,
    /// The index of the last step taken since reset (its x0 prediction is in `hist`).
    last: Option<usize>,
}

/// numpy.linspace(start, stop, num) (endpoint=True), element for element.
fn np_linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    let delta = stop - start;
    let div = num.saturating_sub(1);
    let mut y: Vec<f64> = (0..num).map(|i| i as f64).collect();
    if div > 0 {
        let step = delta / div as f64;
        if step == 0.0 {
            for v in &mut y {
                *v = *v / div as f64 * delta;
            }
        } else {
            for v in &mut y {
                *v *= step;
            }
        }
    } else {
        for v in &mut y {
            *v *= delta;
        }
    }
    for v in &mut y {
        *v += start;
    }
    if num > 1 {
        y[num - 1] = stop;
    }
    y
}

/// diffusers' f32 betas for a schedule.
fn betas(schedule: BetaSchedule, t: usize) -> Vec<f32> {
    match schedule {
        BetaSchedule::Linear => np_linspace(1e-4f32 as f64, 0.02f32 as f64, t).into_iter().map(|b| b as f32).collect(),
        BetaSchedule::ScaledLinear => {
            let (a, b) = ((1e-4f64).sqrt() as f32, (0.02f64).sqrt() as f32);
            np_linspace(a as f64, b as f64, t)
                .into_iter()
                .map(|v| {
                    let v = v as f32;
                    v * v
                })
                .collect()
        }
        BetaSchedule::SquaredCosCapV2 => {
            let alpha_bar = |x: f64| ((x + 0.008) / 1.008 * std::f64::consts::PI / 2.0).cos().powi(2);
            (0..t)
                .map(|i| {
                    let t1 = i as f64 / t as f64;
                    let t2 = (i + 1) as f64 / t as f64;
                    (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(0.999) as f32
                })
                .collect()
        }
    }
}

/// diffusers' alphas_cumprod (f32 [T]): alphas = 1 − β in f32, cumprod accumulated in f64.
fn alphas_cumprod(schedule: BetaSchedule, t: usize) -> Vec<f32> {
    let mut acc = 1.0f64;
    betas(schedule, t)
        .into_iter()
        .map(|b| {
            acc *= (1.0f32 - b) as f64;
            acc as f32
        })
        .collect()
}

/// (α_t, σ_t) of a dpmsolver sigma, f64.
fn alpha_sigma(sigma: f64) -> (f64, f64) {
    let alpha = 1.0 / (sigma * sigma + 1.0).sqrt();
    (alpha, sigma * alpha)
}

/// (α_t, σ_t) as diffusers computes them from its f32 sigma, every operation rounded to f32:
/// `1 / ((σ² + 1) ** 0.5)`, `σ · α`. Used for the epsilon → x0 conversion x0 = (x − σ_t·ε)/α_t,
/// which cancels at high noise: at t = 999 of squaredcos_cap_v2 (α ≈ 5e-5) a 1-ulp change of
/// σ_t moves x0 by ~1e-3, so the conversion takes diffusers' own f32 values (measured: f64 values
/// put the next sample 5e-4 away from diffusers for an ε model that nearly predicts the noise).
fn alpha_sigma_f32(sigma: f32) -> (f64, f64) {
    let alpha = 1.0f32 / (sigma * sigma + 1.0f32).sqrt();
    (alpha as f64, (sigma * alpha) as f64)
}

fn lambda(sigma: f64) -> f64 {
    let (a, s) = alpha_sigma(sigma);
    a.ln() - s.ln()
}

fn steps_err(what: String) -> ModelError {
    ModelError::config(FT, "action.sampler.steps", what)
}

impl Sampler {
    pub fn new(cfg: &SamplerConfig, len: usize /* H*A */) -> Result<Sampler> {
        let s = cfg.steps;
        let t = cfg.train_timesteps;
        if s == 0 {
            return Err(steps_err("0 steps: a sampler needs at least one step".into()));
        }
        if t == 0 {
            return Err(ModelError::config(FT, "action.sampler.train_timesteps", "must be at least 1"));
        }
        if t > MAX_TRAIN_TIMESTEPS {
            return Err(ModelError::config(FT, "action.sampler.train_timesteps", format!("{t} is more than the supported {MAX_TRAIN_TIMESTEPS}")));
        }
        if len == 0 {
            return Err(ModelError::input("the sample to denoise is empty (H·A = 0)"));
        }
        let pred_ok = match cfg.kind {
            SamplerKind::FlowEuler => cfg.prediction == Prediction::Velocity,
            _ => cfg.prediction != Prediction::Velocity,
        };
        if !pred_ok {
            return Err(ModelError::config(
                FT,
                "action.sampler.prediction",
                format!("{:?} does not go with sampler {:?} (dpmsolver++/ddim take sample or epsilon, flow_euler takes velocity)", cfg.prediction, cfg.kind),
            ));
        }
        if cfg.clip_sample && cfg.kind != SamplerKind::Ddim {
            return Err(ModelError::config(FT, "action.sampler.clip_sample", "true only with the ddim sampler"));
        }
        let bad_schedule = |what: String| ModelError::config(FT, "action.sampler.beta_schedule", what);
        let (timesteps, plan, hist_len) = match cfg.kind {
            SamplerKind::DpmSolverPP => {
                if s > t {
                    return Err(steps_err(format!("{s} steps is more than train_timesteps {t}")));
                }
                let grid = np_linspace(0.0, (t - 1) as f64, s + 1);
                let ts: Vec<i64> = (0..s).map(|k| grid[s - k].round_ties_even() as i64).collect();
                if ts.windows(2).any(|w| w[1] >= w[0]) {
                    return Err(steps_err(format!(
                        "{s} steps over train_timesteps {t} repeat a timestep with dpmsolver++'s linspace spacing ({ts:?}); use at most {} steps",
                        t.saturating_sub(1).max(1)
                    )));
                }
                let ac = alphas_cumprod(cfg.beta_schedule, t);
                // sigmas f32 [S+1], as diffusers: sqrt((1 − ᾱ)/ᾱ) in f32, then 0.
                let mut sig = Vec::with_capacity(s + 1);
                for &ti in &ts {
                    let a = ac[ti as usize];
                    let v = ((1.0f32 - a) / a).sqrt();
                    if !(v.is_finite() && v > 0.0) {
                        return Err(bad_schedule(format!("alphas_cumprod[{ti}] = {a} gives an unusable sigma {v} (train_timesteps {t})")));
                    }
                    sig.push(v as f64);
                }
                sig.push(0.0);
                let mut plan = Vec::with_capacity(s);
                for i in 0..s {
                    let (alpha_s0, sigma_s0) = alpha_sigma_f32(sig[i] as f32);
                    let (alpha_t, sigma_t) = alpha_sigma(sig[i + 1]);
                    // h = λ_t − λ_s0; at the final σ = 0, λ_t = +∞ and e^{−h} = 0.
                    let h = lambda(sig[i + 1]) - lambda(sig[i]);
                    let order2 = i >= 1 && i + 1 < s;
                    let inv_r0 = if order2 {
                        let h0 = lambda(sig[i]) - lambda(sig[i - 1]);
                        1.0 / (h0 / h)
                    } else {
                        0.0
                    };
                    let st = DpmStep { order2, alpha_s0, sigma_s0, a: sigma_t / sigma_s0, b: alpha_t * ((-h).exp() - 1.0), inv_r0 };
                    if ![st.alpha_s0, st.sigma_s0, st.a, st.b, st.inv_r0].iter().all(|v| v.is_finite()) {
                        return Err(bad_schedule(format!("step {i} has non-finite coefficients {st:?} (train_timesteps {t}, {s} steps)")));
                    }
                    plan.push(st);
                }
                (ts.iter().map(|&v| v as f64).collect::<Vec<f64>>(), Plan::Dpm(plan), len)
            }
            SamplerKind::Ddim => {
                if s > t {
                    return Err(steps_err(format!("{s} steps is more than train_timesteps {t}")));
                }
                let ratio = t / s;
                let ac = alphas_cumprod(cfg.beta_schedule, t);
                let ts: Vec<usize> = (0..s).map(|k| (s - 1 - k) * ratio).collect();
                let mut plan = Vec::with_capacity(s);
                for &ti in &ts {
                    let a = ac[ti];
                    if !(a > 0.0 && a < 1.0) {
                        return Err(bad_schedule(format!("alphas_cumprod[{ti}] = {a} is not in (0, 1) (train_timesteps {t})")));
                    }
                    // diffusers' 0-d f32 scalars, each an IEEE-exact f32 operation: ᾱ_t ** 0.5,
                    // (1 − ᾱ_t) ** 0.5, ᾱ_prev ** 0.5, (1 − ᾱ_prev − std²) ** 0.5 with std = 0.
                    let a = ac[ti];
                    let a_prev = if ti >= ratio { ac[ti - ratio] } else { 1.0f32 };
                    let st = DdimStep {
                        sqrt_a: a.sqrt() as f64,
                        sqrt_b: (1.0f32 - a).sqrt() as f64,
                        sqrt_a_prev: a_prev.sqrt() as f64,
                        sqrt_dir: (1.0f32 - a_prev - 0.0f32).sqrt() as f64,
                    };
                    plan.push(st);
                }
                (ts.iter().map(|&v| v as f64).collect(), Plan::Ddim(plan), 0)
            }
            SamplerKind::FlowEuler => {
                let tf = t as f64;
                let sigma_min = 1.0f32 / t as f32; // sigmas[-1] of the init table, f32
                let grid = np_linspace(tf, sigma_min as f64 * tf, s);
                let mut sig: Vec<f32> = grid.iter().map(|&v| (v / tf) as f32).collect();
                let ts = sig.iter().map(|&v| (v * t as f32) as f64).collect();
                sig.push(0.0);
                // dt = σ_next − σ, an f32 subtraction in diffusers
                (ts, Plan::Flow(sig.windows(2).map(|w| (w[1] - w[0]) as f64).collect()), 0)
            }
        };
        Ok(Sampler { prediction: cfg.prediction, clip: cfg.clip_sample, len, timesteps, plan, hist: vec![0.0; hist_len], last: None })
    }

    /// Elements of a sample (H·A).
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn steps(&self) -> usize {
        self.timesteps.len()
    }

    /// The timestep value fed to the model at step i (dpmsolver++/ddim: the integer timestep as
    /// f64; flow_euler: σ_i · num_train_timesteps, computed in f32 as diffusers does).
    pub fn timestep(&self, i: usize) -> f64 {
        self.timesteps[i]
    }

    pub fn timesteps(&self) -> &[f64] {
        &self.timesteps
    }

    /// Starts a new sampling run (clears multistep history).
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Step i: `model_out` (f32 [len]) is the model's prediction for the current sample `x`
    /// (f32 [len]) at timestep(i), its meaning set by the prediction type; updates x in place to
    /// the next sample, as the diffusers scheduler's step() with its defaults (DESIGN §1.4).
    /// Run steps 0..steps() in order after new() or reset(); a dpmsolver++ step whose previous
    /// step was not the last one taken runs first order (it has no history).
    ///
    /// Panics if `i ≥ steps()` or a buffer is not `len` long (caller bugs, not input errors).
    pub fn step(&mut self, i: usize, model_out: &[f32], x: &mut [f32]) {
        assert!(i < self.timesteps.len(), "sampler step {i} of {}", self.timesteps.len());
        assert!(model_out.len() == self.len && x.len() == self.len, "sampler buffers {} / {}, expected {}", model_out.len(), x.len(), self.len);
        let eps = self.prediction == Prediction::Epsilon;
        match &self.plan {
            Plan::Dpm(plan) => {
                let c = plan[i];
                let second = c.order2 && i > 0 && self.last == Some(i - 1);
                let half_b = 0.5 * c.b;
                for ((xv, &m), h) in x.iter_mut().zip(model_out).zip(self.hist.iter_mut()) {
                    let xs = *xv as f64;
                    let m = m as f64;
                    let x0 = if eps { (xs - c.sigma_s0 * m) / c.alpha_s0 } else { m };
                    let xt = if second {
                        let d1 = c.inv_r0 * (x0 - *h);
                        c.a * xs - c.b * x0 - half_b * d1
                    } else {
                        c.a * xs - c.b * x0
                    };
                    *h = x0;
                    *xv = xt as f32;
                }
            }
            Plan::Ddim(plan) => {
                let c = plan[i];
                for (xv, &m) in x.iter_mut().zip(model_out) {
                    let xs = *xv as f64;
                    let m = m as f64;
                    let (x0, e) = if eps { ((xs - c.sqrt_b * m) / c.sqrt_a, m) } else { (m, (xs - c.sqrt_a * m) / c.sqrt_b) };
                    let x0 = if self.clip { x0.clamp(-1.0, 1.0) } else { x0 };
                    *xv = (c.sqrt_a_prev * x0 + c.sqrt_dir * e) as f32;
                }
            }
            Plan::Flow(dt) => {
                let d = dt[i];
                for (xv, &v) in x.iter_mut().zip(model_out) {
                    *xv = (*xv as f64 + d * v as f64) as f32;
                }
            }
        }
        self.last = Some(i);
    }

    /// Step i of a whole run (steps 0..steps() in order, as the engine runs them) as the
    /// device kernel takes it (`shaders/sampler.wgsl`): (kind, epsilon prediction, clip, six
    /// coefficients) — kind 0/1 dpmsolver++ first / second order [1/α_s0, 1 − σ_s0, a, b, ½·b/r0],
    /// 2 DDIM [1/√ᾱ, 1 − √(1−ᾱ), √ᾱ_prev, √(1−ᾱ_prev−σ²), 1/√(1−ᾱ), √ᾱ], 3 flow [dt]; from the
    /// values [`Sampler::step`] uses, in f64 (1 − σ for the cancellation-free x − σ·m).
    pub fn device_step(&self, i: usize) -> (u32, bool, bool, [f64; 6]) {
        let eps = self.prediction == Prediction::Epsilon;
        match &self.plan {
            Plan::Dpm(p) => {
                let c = p[i];
                let kind = if c.order2 && i > 0 { 1 } else { 0 };
                (kind, eps, false, [1.0 / c.alpha_s0, 1.0 - c.sigma_s0, c.a, c.b, 0.5 * c.b * c.inv_r0, 0.0])
            }
            Plan::Ddim(p) => {
                let c = p[i];
                (2, eps, self.clip, [1.0 / c.sqrt_a, 1.0 - c.sqrt_b, c.sqrt_a_prev, c.sqrt_dir, 1.0 / c.sqrt_b, c.sqrt_a])
            }
            Plan::Flow(d) => (3, false, false, [d[i], 0.0, 0.0, 0.0, 0.0, 0.0]),
        }
    }

    /// Heap bytes held (tables and history).
    pub fn bytes(&self) -> usize {
        let plan = match &self.plan {
            Plan::Dpm(p) => p.capacity() * std::mem::size_of::<DpmStep>(),
            Plan::Ddim(p) => p.capacity() * std::mem::size_of::<DdimStep>(),
            Plan::Flow(p) => p.capacity() * 8,
        };
        self.timesteps.capacity() * 8 + plan + self.hist.capacity() * 8
    }
}
