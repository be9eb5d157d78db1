#!/usr/bin/env python3
"""Tiny RDT-1B-named checkpoints for `ftact import-rdt` tests (tests/import_rdt.rs).

    python3 tools/reference/gen_rdt_ckpt.py        # -> tests/fixtures/rdt/

The modules below mirror thu-ml/RoboticsDiffusionTransformer (models/rdt/model.py, blocks.py,
models/rdt_runner.py, configs/base.yaml) closely enough that `state_dict()` yields RDT's exact
tensor names *and order*, and a real `_metadata` attribute (so the pickle has the BUILD opcode a
real checkpoint has): timm's `Attention` (qkv, q_norm, k_norm, proj), `Mlp` (fc1, act, fc2) and
`RmsNorm` (a `.weight` parameter) are re-declared here because timm is not needed to get names.
Adaptors are RDT's `mlpNx_gelu` Sequentials (lang/img: mlp2x_gelu -> .0/.2; state: mlp3x_gelu ->
.0/.2/.4). Shapes: D=16, depth 2, heads 4 (head_dim 4), horizon 6, action_dim 5 — small enough
that all fixtures stay well under 1 MB.

Writes (deterministic for a given torch version):
  torch_f32/pytorch_model.bin       torch.save of a real state_dict (F32)
  torch_bf16_module/pytorch_model.bin  BF16, every key prefixed `module.` (a wrapped checkpoint)
  st_f16/model.safetensors          safetensors container (F16)
  expected.safetensors              `<case>/<ftact name>` -> the tensor each import must write
  bad_global/pytorch_model.bin      a torch-layout zip whose data.pkl calls os.system
  bad_deflate/pytorch_model.bin     a real torch.save archive re-zipped with ZIP_DEFLATED
  bad_stride/pytorch_model.bin      a transposed (non-contiguous) tensor
  bad_missing/model.safetensors     one required tensor left out
  bad_extra/model.safetensors       one tensor neither used nor known-unused
  bad_shape/model.safetensors       state_adaptor.0.weight of the wrong width
"""
import argparse
import io
import os
import zipfile
from collections import OrderedDict

import torch
import torch.nn as nn
from safetensors.torch import save_file

D, DEPTH, HEADS, HORIZON, A = 16, 2, 4, 6, 5
LANG_DIM, IMG_DIM, LANG_LEN, IMG_LEN = 8, 12, 4, 5


class RmsNorm(nn.Module):
    def __init__(self, n):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n))


class Attention(nn.Module):  # timm.models.vision_transformer.Attention, qkv_bias, qk_norm
    def __init__(self, dim, heads):
        super().__init__()
        self.qkv = nn.Linear(dim, 3 * dim)
        self.q_norm = RmsNorm(dim // heads)
        self.k_norm = RmsNorm(dim // heads)
        self.proj = nn.Linear(dim, dim)


class CrossAttention(nn.Module):  # models/rdt/blocks.py
    def __init__(self, dim, heads):
        super().__init__()
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.q_norm = RmsNorm(dim // heads)
        self.k_norm = RmsNorm(dim // heads)
        self.proj = nn.Linear(dim, dim)


class Mlp(nn.Module):  # timm Mlp: fc1, act, drop1, norm (Identity), fc2
    def __init__(self, i, h, o):
        super().__init__()
        self.fc1 = nn.Linear(i, h)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(h, o)


class RDTBlock(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.norm1 = RmsNorm(d)
        self.attn = Attention(d, heads)
        self.cross_attn = CrossAttention(d, heads)
        self.norm2 = RmsNorm(d)
        self.ffn = Mlp(d, d, d)
        self.norm3 = RmsNorm(d)


class FinalLayer(nn.Module):
    def __init__(self, d, out):
        super().__init__()
        self.norm_final = RmsNorm(d)
        self.ffn_final = Mlp(d, d, out)


class TimestepEmbedder(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(256, d), nn.SiLU(), nn.Linear(d, d))


class RDT(nn.Module):
    def __init__(self):
        super().__init__()
        self.t_embedder = TimestepEmbedder(D)
        self.freq_embedder = TimestepEmbedder(D)
        self.x_pos_embed = nn.Parameter(torch.zeros(1, HORIZON + 3, D))
        self.lang_cond_pos_embed = nn.Parameter(torch.zeros(1, LANG_LEN, D))
        self.img_cond_pos_embed = nn.Parameter(torch.zeros(1, IMG_LEN, D))
        self.blocks = nn.ModuleList([RDTBlock(D, HEADS) for _ in range(DEPTH)])
        self.final_layer = FinalLayer(D, A)


def adaptor(depth, i, o):  # RDTRunner.build_condition_adapter('mlp{depth}x_gelu')
    mods = [nn.Linear(i, o)]
    for _ in range(1, depth):
        mods += [nn.GELU(approximate="tanh"), nn.Linear(o, o)]
    return nn.Sequential(*mods)


class RDTRunner(nn.Module):
    def __init__(self):
        super().__init__()
        self.model = RDT()
        self.lang_adaptor = adaptor(2, LANG_DIM, D)
        self.img_adaptor = adaptor(2, IMG_DIM, D)
        self.state_adaptor = adaptor(3, 2 * A, D)


def runner_state_dict(seed, dtype):
    torch.manual_seed(seed)
    r = RDTRunner()
    with torch.no_grad():
        for p in r.parameters():
            p.copy_(torch.randn(p.shape) * 0.5)
    return r.to(dtype).state_dict()


def ftact_name(rdt_name):
    return "action." + rdt_name


UNUSED_PREFIXES = ("lang_adaptor.", "img_adaptor.")
UNUSED_NAMES = ("model.lang_cond_pos_embed", "model.img_cond_pos_embed")


def used(name):
    return not (name.startswith(UNUSED_PREFIXES) or name in UNUSED_NAMES)


def torch_bytes(obj):
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def zput(z, name, data, method):
    # a fixed timestamp keeps the archives byte-identical on rerun
    info = zipfile.ZipInfo(name, date_time=(2024, 1, 1, 0, 0, 0))
    info.compress_type = method
    z.writestr(info, data)


def write(path, data):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(data)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures", "rdt"))
    out = os.path.abspath(ap.parse_args().out)
    os.makedirs(out, exist_ok=True)
    expected = {}

    # 1. torch zip, F32, a real state_dict (with _metadata).
    sd = runner_state_dict(1, torch.float32)
    # Two tensors as views into one larger storage at non-zero offsets (as a state_dict of split
    # or tied parameters pickles them), so the reader's storage_offset handling is exercised.
    hd = D // HEADS
    shared = torch.randn(2 * hd + 3)
    sd["model.blocks.0.attn.q_norm.weight"] = shared[2:2 + hd]
    sd["model.blocks.0.attn.k_norm.weight"] = shared[2 + hd:2 + 2 * hd]
    write(f"{out}/torch_f32/pytorch_model.bin", torch_bytes(sd))
    for k, v in sd.items():
        if used(k):
            expected[f"torch_f32/{ftact_name(k)}"] = v.clone()

    # 2. torch zip, BF16, wrapped: keys prefixed `module.`.
    sd = runner_state_dict(2, torch.bfloat16)
    wrapped = OrderedDict(("module." + k, v) for k, v in sd.items())
    write(f"{out}/torch_bf16_module/pytorch_model.bin", torch_bytes(wrapped))
    for k, v in sd.items():
        if used(k):
            expected[f"torch_bf16_module/{ftact_name(k)}"] = v.clone()

    # 3. safetensors, F16.
    sd = runner_state_dict(3, torch.float16)
    os.makedirs(f"{out}/st_f16", exist_ok=True)
    save_file({k: v.contiguous() for k, v in sd.items()}, f"{out}/st_f16/model.safetensors")
    for k, v in sd.items():
        if used(k):
            expected[f"st_f16/{ftact_name(k)}"] = v.clone()

    save_file({k: v.contiguous() for k, v in expected.items()}, f"{out}/expected.safetensors")

    # Adversarial cases. A torch-layout archive whose pickle would run os.system("echo pwned").
    evil = b"\x80\x02cos\nsystem\nq\x00X\x0b\x00\x00\x00echo pwnedq\x01\x85q\x02Rq\x03."
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        zput(z, "archive/data.pkl", evil, zipfile.ZIP_STORED)
        zput(z, "archive/version", b"3\n", zipfile.ZIP_STORED)
    write(f"{out}/bad_global/pytorch_model.bin", buf.getvalue())

    # A real torch.save archive with its entries deflated.
    torch.manual_seed(6)
    small = OrderedDict([("model.x_pos_embed", torch.randn(1, HORIZON + 3, D))])
    src = zipfile.ZipFile(io.BytesIO(torch_bytes(small)))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for info in src.infolist():
            zput(z, info.filename, src.read(info.filename), zipfile.ZIP_DEFLATED)
    write(f"{out}/bad_deflate/pytorch_model.bin", buf.getvalue())

    # A transposed view: torch.save keeps the storage and the (1, 3) strides.
    torch.manual_seed(4)
    nc = OrderedDict([("model.t_embedder.mlp.0.weight", torch.randn(256, D).t())])
    assert not nc["model.t_embedder.mlp.0.weight"].is_contiguous()
    write(f"{out}/bad_stride/pytorch_model.bin", torch_bytes(nc))

    base = {k: v.contiguous() for k, v in runner_state_dict(5, torch.float16).items()}
    missing = dict(base)
    del missing["model.blocks.1.cross_attn.k_norm.weight"]
    os.makedirs(f"{out}/bad_missing", exist_ok=True)
    save_file(missing, f"{out}/bad_missing/model.safetensors")

    extra = dict(base)
    extra["model.blocks.0.attn.rel_pos_bias"] = torch.zeros(HEADS, dtype=torch.float16)
    os.makedirs(f"{out}/bad_extra", exist_ok=True)
    save_file(extra, f"{out}/bad_extra/model.safetensors")

    shape = dict(base)
    shape["state_adaptor.0.weight"] = torch.zeros(D, 2 * A + 2, dtype=torch.float16)
    os.makedirs(f"{out}/bad_shape", exist_ok=True)
    save_file(shape, f"{out}/bad_shape/model.safetensors")

    total = sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(out) for f in fs)
    print(f"wrote {out} ({total} bytes)")


if __name__ == "__main__":
    main()
