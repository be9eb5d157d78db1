#!/usr/bin/env python3
"""Float64 reference for ftact's few-step samplers (DESIGN §1.4) and its seeded generator.

    python3 tools/reference/gen_samplers.py      # -> tests/fixtures/samplers/{expected.safetensors,cases.json}
    CARGO_TARGET_DIR=... cargo test --release --test sampler

Samplers: each case builds the diffusers 0.42 scheduler DESIGN §1.4 names, with its defaults,
and runs it on torch.float64 tensors of shape [1, LEN] from a fixed initial sample x_0 (the
generator below, seed X0_SEED, f32 values) with a model that both sides compute from (x, t):

    model(x, t)_j = f32(mix · x_j + scale · tanh(0.7 · x_j + 0.001 · t · cos(j)) + bias · sin(j))

(j = 0..LEN-1; computed in f64, rounded to f32 as a model's outputs are, then fed to the scheduler
as float64) where t is the timestep fed to the model (scheduler.timesteps[i] as a float). Because
the output depends on x, an error anywhere on the sample path changes every later step.
tests/sampler.rs computes the same function from ftact's f32 sample and compares every
intermediate sample. mix = 1 with tiny scale/bias makes an epsilon model that nearly predicts
the noise at t = 999, so x0 = (x − σ·ε)/α stays O(1) even where α ≈ 5e-5 (squaredcos_cap_v2);
with mix = 0 such an ε model drives x to ~1e4 and the second-order term becomes invisible.

Generator: an independent numpy implementation of DESIGN §1.4 (SplitMix64 -> xoshiro256** in
numpy uint64 arithmetic; u = (next() >> 11) · 2^-53; Box–Muller from u1 = 1 − u then u2, f64, then
f32; z0 then z1; an odd count drops the last z1). The transcendental functions come from Python's
math module (the C library's log/cos/sin, as Rust's f64 methods use on Linux).

expected.safetensors (all F64 unless noted):
  <case>.sampler_x          [S+1, LEN]  row 0 = x_0, row i+1 = diffusers' prev_sample after step i
  <case>.sampler_timesteps  [S]         scheduler.timesteps (int64 for dpm/ddim, float32 for flow) as f64
  rng.seed<k>.n<count>      F32 [count] normals for the seed SEEDS[k] (seed values in cases.json)
cases.json: the case parameters (kind, steps, train_timesteps, beta_schedule, prediction,
  clip_sample, scale), LEN, X0_SEED, the seeds and counts, the diffusers/torch versions and, for
  ddim cases, how many predicted-x0 elements the clip changed at each step (`clipped`).
"""
import argparse
import json
import math
import os

import diffusers
import numpy as np
import torch
from diffusers import DDIMScheduler, DPMSolverMultistepScheduler, FlowMatchEulerDiscreteScheduler
from safetensors.numpy import save_file

LEN = 96          # H·A of the test sample (e.g. 8 × 12)
X0_SEED = 20240611
RNG_SEEDS = [0, 1, 42, 2**64 - 1]
RNG_COUNTS = [1, 7, 64 * 128]

M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


# ---------------------------------------------------------------- generator (DESIGN §1.4)
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


class SplitMix64:
    def __init__(self, seed):
        self.s = np.uint64(seed)

    def next(self):
        self.s = self.s + np.uint64(0x9E3779B97F4A7C15)
        z = self.s
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


class Xoshiro256ss:
    def __init__(self, seed):
        sm = SplitMix64(seed)
        self.s = [sm.next() for _ in range(4)]

    def next(self):
        s = self.s
        result = _rotl(s[1] * np.uint64(5), 7) * np.uint64(9)
        t = s[1] << np.uint64(17)
        s[2] ^= s[0]
        s[3] ^= s[1]
        s[1] ^= s[2]
        s[0] ^= s[3]
        s[2] ^= t
        s[3] = _rotl(s[3], 45)
        return result

    def uniform(self):
        return float(int(self.next() >> np.uint64(11))) * 2.0**-53


def normals(seed, count):
    """f32 [count] standard normals by DESIGN §1.4's recipe."""
    g = Xoshiro256ss(seed)
    out = np.zeros(count, dtype=np.float32)
    i = 0
    while i < count:
        u1 = 1.0 - g.uniform()
        u2 = g.uniform()
        r = math.sqrt(-2.0 * math.log(u1))
        a = 2.0 * math.pi * u2
        out[i] = np.float32(r * math.cos(a))
        if i + 1 < count:
            out[i + 1] = np.float32(r * math.sin(a))
        i += 2
    return out


# ---------------------------------------------------------------- samplers
def model_fn(x, t, c):
    """x: f64 [1, LEN]; t: python float -> f64 [1, LEN] holding f32 values."""
    j = torch.arange(x.shape[-1], dtype=torch.float64)
    m = c["mix"] * x + c["scale"] * torch.tanh(0.7 * x + 0.001 * t * torch.cos(j)) + c["bias"] * torch.sin(j)
    return m.to(torch.float32).to(torch.float64)


def make_scheduler(c):
    if c["kind"] == "dpmsolver++":
        return DPMSolverMultistepScheduler(
            num_train_timesteps=c["train_timesteps"], beta_schedule=c["beta_schedule"], prediction_type=c["prediction"]
        )
    if c["kind"] == "ddim":
        return DDIMScheduler(
            num_train_timesteps=c["train_timesteps"],
            beta_schedule=c["beta_schedule"],
            prediction_type=c["prediction"],
            clip_sample=c["clip_sample"],
            set_alpha_to_one=True,
            steps_offset=0,
        )
    if c["kind"] == "flow_euler":
        return FlowMatchEulerDiscreteScheduler(num_train_timesteps=c["train_timesteps"], shift=1.0)
    raise ValueError(c["kind"])


def run_case(c, x0):
    sch = make_scheduler(c)
    sch.set_timesteps(c["steps"])
    ts = sch.timesteps
    assert len(ts) == c["steps"], (c, ts)
    x = torch.from_numpy(x0.astype(np.float64)).reshape(1, -1)
    xs = [x.clone()]
    clipped = []
    for t in ts:
        tf = float(t)
        m = model_fn(x, tf, c)
        if c["kind"] == "ddim":
            a = sch.alphas_cumprod[int(t)].double()
            x0u = m if c["prediction"] == "sample" else (x - (1 - a) ** 0.5 * m) / a**0.5
            clipped.append(int((x0u.abs() > 1.0).sum()) if c["clip_sample"] else 0)
            x = sch.step(m, int(t), x, eta=0.0).prev_sample
        else:
            x = sch.step(m, t, x).prev_sample
        assert x.dtype == torch.float64
        xs.append(x.clone())
    out = {
        f"{c['name']}.sampler_x": torch.cat(xs, 0).numpy().astype(np.float64),
        f"{c['name']}.sampler_timesteps": ts.numpy().astype(np.float64),
    }
    return out, clipped


def cases():
    cs = []
    for pred in ["sample", "epsilon"]:
        for bs in ["squaredcos_cap_v2", "linear", "scaled_linear"]:
            for n in [1, 2, 4, 5, 10]:
                cs.append(dict(kind="dpmsolver++", steps=n, train_timesteps=1000, beta_schedule=bs, prediction=pred,
                               clip_sample=False, scale=1.0))
    cs.append(dict(kind="dpmsolver++", steps=8, train_timesteps=100, beta_schedule="squaredcos_cap_v2",
                   prediction="sample", clip_sample=False, scale=1.0))
    cs.append(dict(kind="dpmsolver++", steps=3, train_timesteps=7, beta_schedule="linear",
                   prediction="epsilon", clip_sample=False, scale=1.0))
    # ddim: DiT-Policy (100 train / 8 steps), with clipping that fires, and 1000 / 5
    for (T, n) in [(100, 8), (1000, 5)]:
        cs.append(dict(kind="ddim", steps=n, train_timesteps=T, beta_schedule="squaredcos_cap_v2",
                       prediction="epsilon", clip_sample=True, scale=3.0))
        cs.append(dict(kind="ddim", steps=n, train_timesteps=T, beta_schedule="squaredcos_cap_v2",
                       prediction="sample", clip_sample=False, scale=1.0))
        cs.append(dict(kind="ddim", steps=n, train_timesteps=T, beta_schedule="squaredcos_cap_v2",
                       prediction="sample", clip_sample=True, scale=1.6))
        cs.append(dict(kind="ddim", steps=n, train_timesteps=T, beta_schedule="squaredcos_cap_v2",
                       prediction="epsilon", clip_sample=False, scale=1.0))
    cs.append(dict(kind="ddim", steps=5, train_timesteps=1000, beta_schedule="linear",
                   prediction="epsilon", clip_sample=True, scale=2.0))
    cs.append(dict(kind="ddim", steps=4, train_timesteps=1000, beta_schedule="scaled_linear",
                   prediction="sample", clip_sample=False, scale=1.0))
    cs.append(dict(kind="ddim", steps=1, train_timesteps=100, beta_schedule="squaredcos_cap_v2",
                   prediction="epsilon", clip_sample=True, scale=3.0))
    cs.append(dict(kind="ddim", steps=7, train_timesteps=100, beta_schedule="linear",
                   prediction="sample", clip_sample=False, scale=1.0))
    for n in [1, 3, 10]:
        cs.append(dict(kind="flow_euler", steps=n, train_timesteps=1000, beta_schedule="linear",
                       prediction="velocity", clip_sample=False, scale=1.0))
    cs.append(dict(kind="flow_euler", steps=4, train_timesteps=100, beta_schedule="linear",
                   prediction="velocity", clip_sample=False, scale=1.0))
    # epsilon models that nearly predict the noise (see the module doc)
    for n in [4, 5, 10]:
        cs.append(dict(kind="dpmsolver++", steps=n, train_timesteps=1000, beta_schedule="squaredcos_cap_v2",
                       prediction="epsilon", clip_sample=False, scale=2e-4, mix=1.0, bias=5e-5, tag="nearnoise"))
    cs.append(dict(kind="ddim", steps=8, train_timesteps=100, beta_schedule="squaredcos_cap_v2",
                   prediction="epsilon", clip_sample=True, scale=2e-2, mix=1.0, bias=5e-3, tag="nearnoise"))
    for c in cs:
        c.setdefault("mix", 0.0)
        c.setdefault("bias", 0.1)
        tag = {"dpmsolver++": "dpm", "ddim": "ddim", "flow_euler": "flow"}[c["kind"]]
        bs = {"squaredcos_cap_v2": "cos", "linear": "lin", "scaled_linear": "slin"}[c["beta_schedule"]]
        c["name"] = f"{tag}_{c['prediction']}_{bs}_T{c['train_timesteps']}_S{c['steps']}" + ("_clip" if c["clip_sample"] else "") + (
            "_" + c.pop("tag") if "tag" in c else "")
    return cs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "../../tests/fixtures/samplers"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    torch.set_num_threads(1)
    tensors = {}
    x0 = normals(X0_SEED, LEN)
    cs = cases()
    for c in cs:
        out, clipped = run_case(c, x0)
        tensors.update(out)
        if c["kind"] == "ddim":
            c["clipped"] = clipped
            if c["clip_sample"]:
                assert sum(clipped) > 0, f"{c['name']}: clipping never fired"
    # exact timestep checks the brief names (RDT and DiT-Policy schedules)
    assert list(tensors["dpm_sample_cos_T1000_S5.sampler_timesteps"]) == [999, 799, 599, 400, 200]
    assert list(tensors["ddim_epsilon_cos_T100_S8_clip.sampler_timesteps"]) == [84, 72, 60, 48, 36, 24, 12, 0]
    for k, s in enumerate(RNG_SEEDS):
        for n in RNG_COUNTS:
            tensors[f"rng.seed{k}.n{n}"] = normals(s, n)
    meta = {
        "len": LEN,
        "x0_seed": X0_SEED,
        "rng_seeds": RNG_SEEDS,
        "rng_counts": RNG_COUNTS,
        "diffusers": diffusers.__version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "cases": cs,
    }
    save_file(tensors, os.path.join(args.out, "expected.safetensors"))
    with open(os.path.join(args.out, "cases.json"), "w") as f:
        json.dump(meta, f, indent=1)
        f.write("\n")
    for c in cs:
        if c.get("clipped"):
            print(c["name"], "clipped per step:", c["clipped"])
    print(f"{len(cs)} sampler cases, {len(RNG_SEEDS) * len(RNG_COUNTS)} generator arrays -> {args.out}")


if __name__ == "__main__":
    with np.errstate(over="ignore"):  # uint64 arithmetic wraps, as the generator requires
        main()
