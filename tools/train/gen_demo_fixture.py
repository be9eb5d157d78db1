#!/usr/bin/env python3
"""Parity fixtures of the committed demo policy (presets/demo): the float64 reference of the trainer's own
model code on the committed weights, for tests/demo_policy.rs.

    python tools/train/gen_demo_fixture.py [--seeds 11,12,13]     # writes tests/fixtures/demo_policy/<seed>/

The weights are read from presets/demo/model.safetensors.gz itself (q8_0 blocks dequantized exactly: f16(d)·q,
quant/README.md), not from the trainer's f32 export, so the fixture pins down the file ftact runs. The model is
transformers' Qwen2_5_VLForConditionalGeneration in float64 with tools/reference/gen_fixtures.py's float64-exact
patches, run through gen_fixtures' `reference` (the plan of DESIGN §1: prefill, 6 latent steps, the spatial
tokens, the waypoint head, the plan K/V) and `sample_actions` (the action model with diffusers' scheduler, the
seeded initial noise of DESIGN §1.4): the functions tools/train/train.py trains (in float32).

Inputs per scene (seeds below 1,000,000: never trained on): the 640x480 frame of `ftact scene`, resized to
112x112 by PIL's bicubic (what ftact does, tests/fixtures/resize checks that step on its own), the scene's
instruction as text (so ftact's tokenizer is part of the check: input_ids must match exactly), the gripper
start as the state, and a noise seed.
"""

import argparse
import gzip
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file as np_save_file
from safetensors.torch import save_file

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
sys.path.insert(0, os.path.join(REPO, "tools", "reference"))
sys.path.insert(0, os.path.dirname(__file__))
import gen_fixtures as gf  # noqa: E402

import train as tr  # noqa: E402  (the trainer's constants and tokenizer; its gf.F64 override is undone below)

gf.F64 = torch.float64
F64 = torch.float64
# the real Qwen2 ids in place of the fixtures' small vocabulary
gf.VOCAB = tr.VOCAB
gf.VISION_START, gf.VISION_END, gf.VISION_PAD, gf.IMAGE_PAD, gf.VIDEO_PAD = (
    tr.VISION_START, tr.VISION_END, tr.VISION_PAD, tr.IMAGE_PAD, tr.VIDEO_PAD)
gf.SPECIAL = {tr.VISION_START, tr.VISION_END, tr.VISION_PAD, tr.IMAGE_PAD, tr.VIDEO_PAD}

from transformers.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration  # noqa: E402


def read_safetensors(raw):
    """{name: (dtype, shape, bytes)} of a safetensors file's bytes."""
    n = int.from_bytes(raw[:8], "little")
    head = json.loads(raw[8:8 + n])
    body = raw[8 + n:]
    out = {}
    for k, v in head.items():
        if k == "__metadata__":
            continue
        a, b = v["data_offsets"]
        out[k] = (v["dtype"], v["shape"], body[a:b])
    return out


def dequantize(dtype, shape, data, logical):
    """float64 values of one stored tensor: q8_0 blocks (U8 [rows, nb*34]) -> f16(d)*q; f32/f16/bf16 as stored."""
    if logical is not None:
        rows = logical[0]
        cols = int(np.prod(logical[1:]))
        nb = -(-cols // 32)
        blk = np.frombuffer(data, dtype=np.uint8).reshape(rows, nb, 34)
        d = blk[:, :, :2].copy().view(np.float16).astype(np.float64)  # [rows, nb, 1]
        q = blk[:, :, 2:].copy().view(np.int8).astype(np.float64)  # [rows, nb, 32]
        # the product is exact in f32 (DESIGN: a kernel computes on exactly the stored grid)
        w = (d * q).astype(np.float32).astype(np.float64).reshape(rows, nb * 32)[:, :cols]
        return torch.from_numpy(np.ascontiguousarray(w)).reshape(logical)
    if dtype == "F32":
        return torch.from_numpy(np.frombuffer(data, dtype=np.float32).astype(np.float64)).reshape(shape)
    if dtype == "F16":
        return torch.from_numpy(np.frombuffer(data, dtype=np.float16).astype(np.float64)).reshape(shape)
    if dtype == "BF16":
        u = np.frombuffer(data, dtype=np.uint16).astype(np.uint32) << 16
        return torch.from_numpy(u.view(np.float32).astype(np.float64)).reshape(shape)
    raise ValueError(dtype)


def load_demo():
    pdir = os.path.join(REPO, "presets", "demo")
    with open(os.path.join(pdir, "ftact.json")) as f:
        fj = json.load(f)
    with gzip.open(os.path.join(pdir, "model.safetensors.gz"), "rb") as f:
        tensors = read_safetensors(f.read())
    logical = fj.get("quant", {}).get("tensors", {})
    w = {k: dequantize(dt, sh, data, logical.get(k)) for k, (dt, sh, data) in tensors.items()}
    cfg = Qwen2_5_VLConfig.from_pretrained(pdir)
    for c in (cfg, cfg.text_config, cfg.vision_config):
        c._attn_implementation = "eager"
    model = Qwen2_5_VLForConditionalGeneration(cfg).to(F64)
    sd = model.state_dict()
    vlm = {k: v for k, v in w.items() if k in sd}
    extra = {k: v for k, v in w.items() if k not in sd}
    vlm["lm_head.weight"] = vlm["model.language_model.embed_tokens.weight"]  # tied
    missing = set(sd) - set(vlm)
    assert not missing, sorted(missing)[:5]
    model.load_state_dict(vlm, strict=True)
    model.eval()
    assert set(extra) == set(gf.plan_action_shapes(dict(hidden=tr.TEXT["hidden"], heads=tr.TEXT["heads"],
                                                        kv_heads=tr.TEXT["kv_heads"], K=tr.PLAN["K"],
                                                        wp_hidden=tr.PLAN["wp_hidden"], action=tr.ACTION))), \
        sorted(extra)
    # rotary inv_freq in float64 (transformers computes them in float32), as gen_fixtures.fix_inv_freq
    vis = model.model.visual.rotary_emb
    sdim = (tr.VISION["hidden_size"] // tr.VISION["num_heads"]) // 2
    vtheta = model.config.vision_config.rope_parameters["rope_theta"]
    vis.inv_freq = 1.0 / (vtheta ** (torch.arange(0, sdim, 2, dtype=F64) / sdim))
    hd = tr.TEXT["hidden"] // tr.TEXT["heads"]
    model.model.language_model.rotary_emb.inv_freq = 1.0 / (tr.TEXT["theta"] ** (torch.arange(0, hd, 2, dtype=F64) / hd))
    return model, extra, fj


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="11,12,13,14,15")
    ap.add_argument("--out", default=os.path.join(REPO, "tests", "fixtures", "demo_policy"))
    args = ap.parse_args()
    torch.set_num_threads(2)
    gf.set_precise(True)
    model, extra, fj = load_demo()
    a = fj["action"]
    fx = dict(hidden=tr.TEXT["hidden"], template=fj["prompt"]["template"], n_images=1, window=tr.VISION["window_size"],
              M=fj["plan"]["latent_steps"], K=fj["plan"]["spatial_tokens"], bridge=[],
              wp_act=fj["plan"]["waypoint_head"]["activation"], wp_out=fj["plan"]["waypoint_head"]["output"], action=a)
    tok, _ = tr.load_tokenizer()
    seeds = [int(s) for s in args.seeds.split(",")]
    if os.path.isdir(args.out):
        shutil.rmtree(args.out)
    os.makedirs(args.out)
    with tempfile.TemporaryDirectory() as tmp:
        for s in seeds:
            sd = os.path.join(tmp, str(s))
            subprocess.check_call([tr.ftact_bin(), "scene", "--out", sd, "--seed", str(s), "--horizon",
                                   str(a["horizon"]), "--action-dim", str(a["action_dim"])], stdout=subprocess.DEVNULL)
            with open(os.path.join(sd, "scenes.jsonl")) as f:
                r = json.loads(f.readline())
            img = Image.open(os.path.join(sd, r["frame"])).convert("RGB").resize((tr.IMAGE, tr.IMAGE), Image.BICUBIC)
            frame = np.ascontiguousarray(np.asarray(img), dtype=np.uint8)
            instr = tr.tokenize(tok, r["instruction"])
            state = np.zeros(a["action_dim"], dtype=np.float32)
            state[0], state[1], state[3] = r["gripper"][0], r["gripper"][1], 1.0
            seed = np.array([s * 7919 + 17], dtype=np.int64)
            noise = gf.seeded_noise(int(seed[0]), (a["horizon"], a["action_dim"]))
            with torch.no_grad():
                _, _, _, _, exp, st = gf.reference(model, extra, fx, frame[None], instr, print)
                mask = torch.ones(a["action_dim"], dtype=F64)
                ts, xs, actions, _, _ = gf.sample_actions(extra, a, exp["plan_kv"], torch.from_numpy(state).to(F64), mask,
                                                          torch.from_numpy(noise), float(a["ctrl_freq"]))
            exp.update(sampler_timesteps=ts, sampler_x=xs, actions=actions)
            d = os.path.join(args.out, str(s))
            os.makedirs(d)
            np_save_file({"image": frame, "instruction": np.frombuffer(r["instruction"].encode(), dtype=np.uint8).copy(),
                          "state": state, "seed": seed}, os.path.join(d, "trace_image.safetensors"))
            save_file(gf.expected_tensors(exp), os.path.join(d, "expected.safetensors"), metadata={
                "generator": "tools/train/gen_demo_fixture.py (float64 reference on presets/demo's weights)",
                "instruction": r["instruction"]})
            wp = exp["waypoints"][:, :2]
            truth = torch.tensor(r["waypoints"], dtype=F64)
            print(f"scene {s}: {r['instruction']!r}: L={st['L']}, waypoint error (mean, frame units) "
                  f"{float((wp - truth).norm(dim=1).mean()):.4f}; actions RMS {float(actions.pow(2).mean().sqrt()):.3f}")


if __name__ == "__main__":
    main()
