#!/usr/bin/env python3
"""Compare an `ftact trace` output file with a fixture's expected.safetensors (developer convenience;
the real gate is the Rust test).

    python3 tools/reference/check_fixture.py tests/fixtures/<name> out.safetensors [--tol 1e-4] [--rows]

For every tensor of expected.safetensors (the `.f64` copy is used as the reference where present):
integer tensors must be equal; float tensors report the relative L2 error of the whole tensor
(||out - ref|| / ||ref||), the max abs error, and the worst per-row relative L2 (rows = all leading
axes, the last axis is the row vector; --rows prints every row). Exit status 1 when a tensor is
missing, has the wrong shape, or exceeds --tol.

Action outputs (DESIGN §3): `sampler_timesteps` [S] (the t fed to the model), `sampler_x` [S+1, H, A] (the
sample before each step and after the last, before the mask) and `actions` [H, A] (= sampler_x[S] * mask) are
compared like the rest; for `sampler_x` the relative L2 of every step's [H, A] sample is printed as well
(step 0 is the initial noise, so it shows whether `seed` drew the same noise as the fixture's `noise`).
"""

import argparse
import os
import sys

import torch
from safetensors.torch import load_file


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fixture_dir")
    ap.add_argument("out")
    ap.add_argument("--tol", type=float, default=1e-4, help="max whole-tensor rel L2 (default 1e-4)")
    ap.add_argument("--rows", action="store_true", help="print the per-row errors")
    args = ap.parse_args()

    exp = load_file(os.path.join(args.fixture_dir, "expected.safetensors"))
    out = load_file(args.out)
    bad = 0
    names = [k for k in exp if not k.endswith(".f64")]
    print(f"{'tensor':<18} {'shape':<22} {'rel L2':>10} {'max abs':>10} {'worst row':>10}")
    for name in names:
        ref = exp.get(name + ".f64", exp[name])
        if name not in out:
            print(f"{name:<18} MISSING in output")
            bad += 1
            continue
        got = out[name]
        shape = "x".join(map(str, ref.shape))
        if tuple(got.shape) != tuple(ref.shape):
            print(f"{name:<18} {shape:<22} SHAPE MISMATCH: output {tuple(got.shape)}")
            bad += 1
            continue
        if not ref.is_floating_point():
            ok = torch.equal(got.to(torch.int64), ref.to(torch.int64))
            n_diff = int((got.to(torch.int64) != ref.to(torch.int64)).sum())
            print(f"{name:<18} {shape:<22} {'exact' if ok else f'{n_diff} differ':>10}")
            bad += 0 if ok else 1
            continue
        r, g = ref.to(torch.float64), got.to(torch.float64)
        if not torch.isfinite(g).all():
            print(f"{name:<18} {shape:<22} NON-FINITE values in output")
            bad += 1
            continue
        rel = float((g - r).norm() / r.norm().clamp_min(1e-300))
        mab = float((g - r).abs().max()) if r.numel() else 0.0
        r2, g2 = r.reshape(-1, r.shape[-1]) if r.dim() > 1 else r[None], g.reshape(-1, g.shape[-1]) if g.dim() > 1 else g[None]
        rows = ((g2 - r2).norm(dim=-1) / r2.norm(dim=-1).clamp_min(1e-300))
        flag = "" if rel <= args.tol else "  <-- FAIL"
        print(f"{name:<18} {shape:<22} {rel:>10.2e} {mab:>10.2e} {float(rows.max()):>10.2e}{flag}")
        if name == "sampler_x" and r.dim() == 3:
            steps = ((g - r).flatten(1).norm(dim=1) / r.flatten(1).norm(dim=1).clamp_min(1e-300)).tolist()
            print("    per step (0 = initial noise): " + " ".join(f"{e:.1e}" for e in steps))
        if args.rows:
            for i, e in enumerate(rows.tolist()):
                print(f"    row {i:>4}: {e:.2e}")
        bad += 0 if rel <= args.tol else 1
    extra = sorted(set(out) - set(exp))
    if extra:
        print("not in expected (not checked): " + ", ".join(extra))
    print("OK" if bad == 0 else f"{bad} tensor(s) failed")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
