#!/usr/bin/env python3
"""Float64 reference fixtures for ftact (vision -> prefill -> latents -> spatial -> waypoints -> plan KV -> action
model x sampler steps -> actions).

Regenerate everything (deterministic, fixed seeds):

    python3 tools/reference/gen_fixtures.py            # writes tests/fixtures/<name>/

Requires torch, transformers==5.27.0, diffusers==0.42.x (schedulers only), pillow, safetensors, numpy.
See tools/reference/README.md for what is written and what was found in transformers 5.27 / diffusers 0.42.
"""

import argparse
import contextlib
import copy
import json
import math
import os
import shutil
import sys

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.numpy import save_file as np_save_file
from safetensors.torch import load_file, save_file

import transformers
from transformers import DynamicCache
from transformers.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from transformers.models.qwen2_5_vl import modeling_qwen2_5_vl as mq
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

F64 = torch.float64
REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))

# Special ids remapped inside the small vocab.
VOCAB = 320
VISION_START, VISION_END, VISION_PAD, IMAGE_PAD, VIDEO_PAD = 300, 301, 302, 303, 304
BOS, EOS = 310, 311
SPECIAL = {VISION_START, VISION_END, VISION_PAD, IMAGE_PAD, VIDEO_PAD}

# ----------------------------------------------------------------------------------------------
# Fixture set
# ----------------------------------------------------------------------------------------------
FIXTURES = [
    dict(
        name="f32_hub_cfg4_gqa2_1img",
        seed=1001, dtype="f32", names="hub", cfg="4x", shards=1, lm_head=False,
        hidden=64, layers=3, heads=4, kv_heads=2, inter=96, theta=1e6, mrope=[2, 3, 3], rms_eps=1e-6,
        window=56, image=(56, 84), n_images=1,
        template=[1, 2, -1, 3, -2, 4], instr_len=7, max_instr=16,
        M=6, K=5, bridge=[], wp_hidden=32, wp_act="gelu", wp_out="sigmoid",
        action=dict(hidden_size=32, depth=2, num_heads=4, horizon=6, action_dim=5, norm="rms", norm_eps=1e-6,
                    ctrl_freq=10.0,
                    sampler=dict(kind="dpmsolver++", steps=5, train_timesteps=1000,
                                 beta_schedule="squaredcos_cap_v2", prediction="sample", clip_sample=False)),
    ),
    dict(
        name="bf16_t5_cfg5_gqa4_2img_lmhead_sharded",
        seed=2002, dtype="bf16", names="t5", cfg="5x", shards=2, lm_head=True,
        hidden=64, layers=2, heads=4, kv_heads=1, inter=128, theta=100.0, mrope=[2, 3, 3], rms_eps=1e-5,
        window=112, image=(56, 56), n_images=2,
        template=[5, -1, 6, -1, 7, -2, 8, 9], instr_len=3, max_instr=8,
        M=6, K=5, bridge=[250, 251], wp_hidden=24, wp_act="silu", wp_out="identity",
        action=dict(hidden_size=32, depth=1, num_heads=4, horizon=6, action_dim=5, norm="rms", norm_eps=1e-6,
                    ctrl_freq=25.0,
                    sampler=dict(kind="ddim", steps=8, train_timesteps=100,
                                 beta_schedule="squaredcos_cap_v2", prediction="epsilon", clip_sample=True)),
        action_mask=[1.0, 1.0, 0.0, 1.0, 1.0], act_gains={"x_pos_embed": 0.5},
    ),
    dict(
        name="f32_t5_cfg4_mha_112sq_bridge3",
        seed=3003, dtype="f32", names="t5", cfg="4x", shards=1, lm_head=False,
        hidden=64, layers=3, heads=4, kv_heads=4, inter=96, theta=10000.0, mrope=[4, 2, 2], rms_eps=1e-6,
        window=112, image=(112, 112), n_images=1,
        template=[-1, -2], instr_len=12, max_instr=12,
        M=3, K=4, bridge=[252, 253, 254], wp_hidden=16, wp_act="relu", wp_out="sigmoid",
        action=dict(hidden_size=32, depth=2, num_heads=4, horizon=4, action_dim=3, norm="rms", norm_eps=1e-6,
                    ctrl_freq=15.0,
                    sampler=dict(kind="flow_euler", steps=4, train_timesteps=1000,
                                 beta_schedule="linear", prediction="velocity", clip_sample=False)),
    ),
    dict(
        name="bf16_hub_cfg5_gqa3_2img_timmvar",
        seed=4004, dtype="bf16", names="hub", cfg="5x", shards=1, lm_head=False,
        hidden=96, layers=3, heads=6, kv_heads=2, inter=160, theta=500000.0, mrope=[2, 3, 3], rms_eps=1e-6,
        window=56, image=(84, 56), n_images=2,
        template=[10, 11, -1, -1, -2, 12], instr_len=16, max_instr=16,
        M=6, K=5, bridge=[255], wp_hidden=32, wp_act="gelu", wp_out="identity",
        action=dict(hidden_size=32, depth=2, num_heads=4, horizon=6, action_dim=5, norm="timm_var", norm_eps=1e-6,
                    ctrl_freq=10.0,
                    sampler=dict(kind="dpmsolver++", steps=6, train_timesteps=100,
                                 beta_schedule="linear", prediction="epsilon", clip_sample=False)),
        action_mask=[1.0, 0.0, 1.0, 1.0, 0.0],
    ),
    dict(
        name="bf16_t5_cfg4_gqa2_56sq_ddimx0",
        seed=5005, dtype="bf16", names="t5", cfg="4x", shards=1, lm_head=False,
        hidden=48, layers=3, heads=4, kv_heads=2, inter=64, theta=1e6, mrope=[2, 2, 2], rms_eps=1e-6,
        window=112, image=(56, 56), n_images=1,
        template=[13, -1, -2, 14], instr_len=5, max_instr=8,
        M=4, K=3, bridge=[], wp_hidden=16, wp_act="gelu", wp_out="sigmoid",
        action=dict(hidden_size=24, depth=2, num_heads=3, horizon=7, action_dim=3, norm="timm_var", norm_eps=1e-5,
                    ctrl_freq=30.0,
                    sampler=dict(kind="ddim", steps=10, train_timesteps=1000,
                                 beta_schedule="scaled_linear", prediction="sample", clip_sample=False)),
        action_mask=[1.0, 0.0, 1.0],
    ),
]

VISION = dict(depth=2, hidden_size=32, intermediate_size=48, num_heads=2, patch_size=14, spatial_merge_size=2,
              temporal_patch_size=2, fullatt_block_indexes=[1], tokens_per_second=2)

QK_GAIN = 1.8  # q/k projections scaled up so attention logits have std ~3 (far from uniform)
ACT_GAINS = {"q_norm.weight": 1.8, "k_norm.weight": 1.8, "state_adaptor.4.weight": 3.0,
             "cross_attn.kv.weight": 2.0}  # action model, see action_gain


# ----------------------------------------------------------------------------------------------
# Float64-exact replacements for the places where transformers 5.27 forces float32 internally.
# (RMSNorm upcasts to float32, eager softmax uses dtype=float32, both rotary embeddings compute
# inv_freq/cos/sin in float32, the vision rotary application casts q/k to float32.)  Semantics are
# unchanged; `check_patch_semantics` compares against the unpatched code.
# ----------------------------------------------------------------------------------------------
def _rms_forward(self, hidden_states):
    variance = hidden_states.pow(2).mean(-1, keepdim=True)
    return self.weight * (hidden_states * torch.rsqrt(variance + self.variance_epsilon))


def _eager_attention_forward(module, query, key, value, attention_mask, scaling, dropout=0.0, **kwargs):
    key_states = mq.repeat_kv(key, module.num_key_value_groups)
    value_states = mq.repeat_kv(value, module.num_key_value_groups)
    attn_weights = torch.matmul(query, key_states.transpose(2, 3)) * scaling
    if attention_mask is not None:
        attn_weights = attn_weights + attention_mask
    attn_weights = torch.softmax(attn_weights, dim=-1)
    attn_output = torch.matmul(attn_weights, value_states).transpose(1, 2).contiguous()
    return attn_output, attn_weights


def _apply_rotary_pos_emb_vision(q, k, cos, sin):
    cos, sin = cos.unsqueeze(-2), sin.unsqueeze(-2)
    return (q * cos) + (mq.rotate_half(q) * sin), (k * cos) + (mq.rotate_half(k) * sin)


def _vision_rotary_forward(self, x, position_ids):
    freqs = position_ids[..., None].to(F64) * self.inv_freq.to(F64)
    return self.recomposition_frequencies(freqs.cos()), self.recomposition_frequencies(freqs.sin())


def _text_rotary_forward(self, x, position_ids):
    position_ids = position_ids.expand(3, -1, -1)
    freqs = position_ids[..., None].to(F64) * self.inv_freq.to(F64)
    cos = self.recomposition_frequencies(freqs.cos())
    sin = self.recomposition_frequencies(freqs.sin())
    return cos.to(x.dtype), sin.to(x.dtype)


_PATCHES = [
    (mq.Qwen2_5_VLRMSNorm, "forward", _rms_forward),
    (mq, "eager_attention_forward", _eager_attention_forward),
    (mq, "apply_rotary_pos_emb_vision", _apply_rotary_pos_emb_vision),
    (mq.Qwen2_5_VLVisionRotaryEmbedding, "forward", _vision_rotary_forward),
    (mq.Qwen2_5_VLRotaryEmbedding, "forward", _text_rotary_forward),
]
_ORIG = [(obj, attr, getattr(obj, attr)) for obj, attr, _ in _PATCHES]


def set_precise(on):
    for (obj, attr, new), (_, _, old) in zip(_PATCHES, _ORIG):
        setattr(obj, attr, new if on else old)


@contextlib.contextmanager
def unpatched():
    set_precise(False)
    try:
        yield
    finally:
        set_precise(True)


def fix_inv_freq(model, fx):
    """Recompute both rotary inv_freq buffers in float64 (transformers computes them in float32)."""
    vis = model.model.visual.rotary_emb
    vdim = VISION["hidden_size"] // VISION["num_heads"]
    sdim = vdim // 2
    vtheta = model.config.vision_config.rope_parameters["rope_theta"]
    vis.inv_freq = 1.0 / (vtheta ** (torch.arange(0, sdim, 2, dtype=F64) / sdim))
    txt = model.model.language_model.rotary_emb
    hd = fx["hidden"] // fx["heads"]
    txt.inv_freq = 1.0 / (fx["theta"] ** (torch.arange(0, hd, 2, dtype=F64) / hd))


# ----------------------------------------------------------------------------------------------
# Model construction and random weights
# ----------------------------------------------------------------------------------------------
def make_config(fx):
    text = dict(vocab_size=VOCAB, hidden_size=fx["hidden"], intermediate_size=fx["inter"],
                num_hidden_layers=fx["layers"], num_attention_heads=fx["heads"], num_key_value_heads=fx["kv_heads"],
                hidden_act="silu", rms_norm_eps=fx["rms_eps"], max_position_embeddings=4096,
                rope_parameters={"rope_type": "default", "rope_theta": float(fx["theta"]),
                                 "mrope_section": list(fx["mrope"])},
                bos_token_id=BOS, eos_token_id=EOS, use_sliding_window=False, sliding_window=None,
                max_window_layers=fx["layers"], attention_dropout=0.0)
    vision = dict(VISION, hidden_act="silu", in_channels=3, out_hidden_size=fx["hidden"], window_size=fx["window"])
    cfg = Qwen2_5_VLConfig(text_config=text, vision_config=vision, image_token_id=IMAGE_PAD,
                           video_token_id=VIDEO_PAD, vision_start_token_id=VISION_START,
                           vision_end_token_id=VISION_END, vision_token_id=VISION_PAD,
                           tie_word_embeddings=not fx["lm_head"])
    cfg._attn_implementation = "eager"
    cfg.text_config._attn_implementation = "eager"
    cfg.vision_config._attn_implementation = "eager"
    return cfg


def round_dtype(t, dtype):
    if dtype == "bf16":
        return t.to(torch.bfloat16).to(F64)
    return t.to(torch.float32).to(F64)


def draw_param(name, shape, g):
    shape = tuple(shape)
    n = torch.randn(shape, generator=g, dtype=F64)
    leaf = name.split(".")[-2] if name.endswith((".weight", ".bias")) else name
    if name.endswith(".bias"):
        return 0.1 * n
    if "norm" in leaf or leaf == "ln_q":  # every RMSNorm / LayerNorm-like weight
        return 1.0 + 0.2 * n
    if name.endswith("embed_tokens.weight") or name.endswith("spatial_tokens") or name.endswith("x_pos_embed"):
        return n
    fan_in = int(np.prod(shape[1:]))
    w = n / math.sqrt(fan_in)
    if leaf in ("q_proj", "k_proj"):
        w = w * QK_GAIN
    if name.endswith("attn.qkv.weight") and name.startswith("model.visual"):
        d = shape[1]
        w[: 2 * d] *= QK_GAIN  # rows [q | k | v]
    return w


def action_gain(name, fx):
    """Extra scale on top of draw_param for the action model (applied before rounding to the stored dtype):
    q/k norm weights x1.8 so attention logits have std ~3 (normed q, k have unit RMS, so logits would otherwise
    be ~N(0,1) and attention nearly uniform); the state adaptor's output layer x3 and cross_attn.kv x2 so the
    state and noisy-action tokens are not swamped by x_pos_embed (N(0,1)) and the actions depend on the state;
    per-fixture extras in `act_gains` (suffix -> factor)."""
    if not name.startswith("action."):
        return 1.0
    g = 1.0
    for suffix, f in list(ACT_GAINS.items()) + list(fx.get("act_gains", {}).items()):
        if name.endswith(suffix):
            g *= f
    return g


def plan_action_shapes(fx):
    d, hd = fx["hidden"], fx["hidden"] // fx["heads"]
    kvd = fx["kv_heads"] * hd
    a = fx["action"]
    D, H, A, nh = a["hidden_size"], a["horizon"], a["action_dim"], a["num_heads"]
    s = {
        "plan.spatial_tokens": [fx["K"], d],
        "plan.waypoint_head.fc1.weight": [fx["wp_hidden"], d], "plan.waypoint_head.fc1.bias": [fx["wp_hidden"]],
        "plan.waypoint_head.fc2.weight": [6, fx["wp_hidden"]], "plan.waypoint_head.fc2.bias": [6],
        "plan.kv_proj.k.weight": [D, kvd], "plan.kv_proj.k.bias": [D],
        "plan.kv_proj.v.weight": [D, kvd], "plan.kv_proj.v.bias": [D],
    }
    p = "action.model."
    for emb in ("t_embedder", "freq_embedder"):
        s[f"{p}{emb}.mlp.0.weight"] = [D, 256]; s[f"{p}{emb}.mlp.0.bias"] = [D]
        s[f"{p}{emb}.mlp.2.weight"] = [D, D]; s[f"{p}{emb}.mlp.2.bias"] = [D]
    s[f"{p}x_pos_embed"] = [1, H + 3, D]
    for b in range(a["depth"]):
        q = f"{p}blocks.{b}."
        for nm in ("norm1", "norm2", "norm3"):
            s[q + nm + ".weight"] = [D]
        s[q + "attn.qkv.weight"] = [3 * D, D]; s[q + "attn.qkv.bias"] = [3 * D]
        s[q + "attn.proj.weight"] = [D, D]; s[q + "attn.proj.bias"] = [D]
        s[q + "attn.q_norm.weight"] = [D // nh]; s[q + "attn.k_norm.weight"] = [D // nh]
        s[q + "cross_attn.q.weight"] = [D, D]; s[q + "cross_attn.q.bias"] = [D]
        s[q + "cross_attn.kv.weight"] = [2 * D, D]; s[q + "cross_attn.kv.bias"] = [2 * D]
        s[q + "cross_attn.proj.weight"] = [D, D]; s[q + "cross_attn.proj.bias"] = [D]
        s[q + "cross_attn.q_norm.weight"] = [D // nh]; s[q + "cross_attn.k_norm.weight"] = [D // nh]
        s[q + "ffn.fc1.weight"] = [D, D]; s[q + "ffn.fc1.bias"] = [D]
        s[q + "ffn.fc2.weight"] = [D, D]; s[q + "ffn.fc2.bias"] = [D]
    f = f"{p}final_layer."
    s[f + "norm_final.weight"] = [D]
    s[f + "ffn_final.fc1.weight"] = [D, D]; s[f + "ffn_final.fc1.bias"] = [D]
    s[f + "ffn_final.fc2.weight"] = [A, D]; s[f + "ffn_final.fc2.bias"] = [A]
    s["action.state_adaptor.0.weight"] = [D, 2 * A]; s["action.state_adaptor.0.bias"] = [D]
    s["action.state_adaptor.2.weight"] = [D, D]; s["action.state_adaptor.2.bias"] = [D]
    s["action.state_adaptor.4.weight"] = [D, D]; s["action.state_adaptor.4.bias"] = [D]
    return s


def build_model(fx, g):
    torch.manual_seed(fx["seed"])  # only affects transformers' own init, which is overwritten below
    cfg = make_config(fx)
    model = Qwen2_5_VLForConditionalGeneration(cfg).to(F64).eval()
    sd = model.state_dict()
    with torch.no_grad():
        for name in sorted(sd.keys()):
            if name == "lm_head.weight":
                continue
            p = model.get_parameter(name)
            p.copy_(round_dtype(draw_param(name, p.shape, g), fx["dtype"]))
        if fx["lm_head"]:
            model.lm_head.weight = torch.nn.Parameter(round_dtype(torch.randn(model.lm_head.weight.shape, generator=g,
                                                                              dtype=F64) / 8.0, fx["dtype"]))
    extra = {}
    for name, shape in plan_action_shapes(fx).items():
        extra[name] = round_dtype(draw_param(name, shape, g) * action_gain(name, fx), fx["dtype"])
    fix_inv_freq(model, fx)
    return model, extra


# ----------------------------------------------------------------------------------------------
# Writers
# ----------------------------------------------------------------------------------------------
def storage_dtype(fx):
    return torch.bfloat16 if fx["dtype"] == "bf16" else torch.float32


def checkpoint_tensors(model, extra, fx):
    out = {}
    for name, t in model.state_dict().items():
        if name == "lm_head.weight" and not fx["lm_head"]:
            continue
        if fx["names"] == "hub":
            if name.startswith("model.visual."):
                name = "visual." + name[len("model.visual."):]
            elif name.startswith("model.language_model."):
                name = "model." + name[len("model.language_model."):]
        out[name] = t
    out.update(extra)
    sdt = storage_dtype(fx)
    return {k: v.detach().to(sdt).contiguous() for k, v in sorted(out.items())}


def write_weights(mdir, tensors, shards):
    if shards == 1:
        save_file(tensors, os.path.join(mdir, "model.safetensors"), metadata={"format": "pt"})
        return
    names = list(tensors.keys())
    per = math.ceil(len(names) / shards)
    weight_map, total = {}, 0
    for i in range(shards):
        fname = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        part = {k: tensors[k] for k in names[i * per:(i + 1) * per]}
        save_file(part, os.path.join(mdir, fname), metadata={"format": "pt"})
        for k, v in part.items():
            weight_map[k] = fname
            total += v.numel() * v.element_size()
    with open(os.path.join(mdir, "model.safetensors.index.json"), "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f, indent=2)
        f.write("\n")


def config_4x(fx):
    """Flat 4.x Hub layout, as /work/shared/reference/Qwen2.5-VL-3B-Instruct.config.json."""
    return {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"],
        "attention_dropout": 0.0,
        "bos_token_id": BOS,
        "eos_token_id": EOS,
        "vision_start_token_id": VISION_START,
        "vision_end_token_id": VISION_END,
        "vision_token_id": VISION_PAD,
        "image_token_id": IMAGE_PAD,
        "video_token_id": VIDEO_PAD,
        "hidden_act": "silu",
        "hidden_size": fx["hidden"],
        "initializer_range": 0.02,
        "intermediate_size": fx["inter"],
        "max_position_embeddings": 4096,
        "max_window_layers": fx["layers"],
        "model_type": "qwen2_5_vl",
        "num_attention_heads": fx["heads"],
        "num_hidden_layers": fx["layers"],
        "num_key_value_heads": fx["kv_heads"],
        "rms_norm_eps": fx["rms_eps"],
        "rope_theta": float(fx["theta"]),
        "sliding_window": 32768,
        "tie_word_embeddings": not fx["lm_head"],
        "torch_dtype": "bfloat16" if fx["dtype"] == "bf16" else "float32",
        "transformers_version": "4.49.0",
        "use_cache": True,
        "use_sliding_window": False,
        "vision_config": {
            "depth": VISION["depth"],
            "hidden_act": "silu",
            "hidden_size": VISION["hidden_size"],
            "intermediate_size": VISION["intermediate_size"],
            "num_heads": VISION["num_heads"],
            "in_chans": 3,
            "out_hidden_size": fx["hidden"],
            "patch_size": VISION["patch_size"],
            "spatial_merge_size": VISION["spatial_merge_size"],
            "spatial_patch_size": VISION["patch_size"],
            "window_size": fx["window"],
            "fullatt_block_indexes": list(VISION["fullatt_block_indexes"]),
            "tokens_per_second": VISION["tokens_per_second"],
            "temporal_patch_size": VISION["temporal_patch_size"],
        },
        "rope_scaling": {"type": "mrope", "mrope_section": list(fx["mrope"])},
        "vocab_size": VOCAB,
    }


def write_config(mdir, model, fx):
    if fx["cfg"] == "4x":
        with open(os.path.join(mdir, "config.json"), "w") as f:
            json.dump(config_4x(fx), f, indent=2)
            f.write("\n")
    else:
        cfg = Qwen2_5_VLConfig.from_dict(model.config.to_dict())
        cfg.architectures = ["Qwen2_5_VLForConditionalGeneration"]
        cfg.dtype = storage_dtype(fx)
        cfg.text_config.dtype = storage_dtype(fx)
        cfg.save_pretrained(mdir)  # writes config.json exactly as save_pretrained does


def ftact_json(fx):
    return {
        "format": "ftact/1",
        "image": {"height": fx["image"][0], "width": fx["image"][1]},
        "prompt": {"template": list(fx["template"]), "max_instruction_tokens": fx["max_instr"]},
        "plan": {"latent_steps": fx["M"], "spatial_tokens": fx["K"], "bridge_token_ids": list(fx["bridge"]),
                 "waypoint_head": {"hidden": fx["wp_hidden"], "activation": fx["wp_act"], "output": fx["wp_out"]}},
        "action": fx["action"],
    }


# ----------------------------------------------------------------------------------------------
# Reference computation
# ----------------------------------------------------------------------------------------------
def preprocess(frames):
    """Qwen2VLImageProcessorPil on frames already at the model resolution (must not resize)."""
    h, w = frames[0].shape[:2]
    proc = Qwen2VLImageProcessorPil(min_pixels=28 * 28, max_pixels=h * w * 4)
    out = proc(images=list(frames), return_tensors="np")
    out_nr = Qwen2VLImageProcessorPil(do_resize=False)(images=list(frames), return_tensors="np")
    pv, grid = out["pixel_values"], out["image_grid_thw"]
    assert np.array_equal(pv, out_nr["pixel_values"]) and np.array_equal(grid, out_nr["image_grid_thw"])
    # Independent formula of DESIGN §1.1: LUT f32(v/255) (v/255 correctly rounded), then (x-mean)/std in f32.
    mean = np.array([0.48145466, 0.4578275, 0.40821073], dtype=np.float32)
    std = np.array([0.26862954, 0.26130258, 0.27577711], dtype=np.float32)
    lut = (np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)
    rows = []
    for fr in frames:
        x = (lut[fr] - mean) / std  # H, W, C in f32
        x = x.transpose(2, 0, 1)[None].repeat(2, axis=0)  # T=2, C, H, W
        gh, gw = h // 14, w // 14
        x = x.reshape(1, 2, 3, gh // 2, 2, 14, gw // 2, 2, 14).transpose(0, 3, 6, 4, 7, 2, 1, 5, 8)
        rows.append(x.reshape(gh * gw, 3 * 2 * 14 * 14))
    manual = np.concatenate(rows, 0)
    assert manual.dtype == np.float32 and np.array_equal(manual, pv), np.abs(manual - pv).max()
    # The naive f32 product u8 * f32(1/255) is NOT what transformers does (1 ulp off for 126 of 256 values):
    naive = sum(int(((np.arange(256, dtype=np.float32) * np.float32(1 / 255)) != lut).sum()) for _ in [0])
    return pv.astype(np.float32), grid.astype(np.int64), naive


def build_input_ids(template, instr, n_tok, n_images):
    ids, seen = [], 0
    for t in template:
        if t == -1:
            ids += [VISION_START] + [IMAGE_PAD] * n_tok + [VISION_END]
            seen += 1
        elif t == -2:
            ids += list(instr)
        else:
            assert 0 <= t < VOCAB and t not in SPECIAL
            ids.append(t)
    assert seen == n_images
    return ids


def causal_4d(L, dtype=F64):
    m = torch.full((L, L), torch.finfo(dtype).min, dtype=dtype).triu(1)
    return m[None, None]


def rel(a, b):
    a, b = a.to(F64), b.to(F64)
    return float((a - b).norm() / b.norm().clamp_min(1e-300))


def act_fn(name):
    return {"gelu": lambda x: F.gelu(x, approximate="none"), "silu": F.silu, "relu": F.relu}[name]


@torch.no_grad()
def reference(model, extra, fx, frames, instr, log, ve_override=None, checks=True):
    vm = model.model
    lm = vm.language_model
    d = fx["hidden"]

    pv, grid, naive_mismatch = preprocess(frames)
    log(f"  processor: pixel_values {pv.shape} grid {grid.tolist()} == DESIGN formula (LUT f32(v/255)); "
        f"naive f32 u8*(1/255) would differ in {naive_mismatch}/256 values")
    widx, cuw = mq.get_vision_window_index(torch.from_numpy(grid), spatial_merge_size=2,
                                           window_size=fx["window"], patch_size=14)
    log(f"  vision windows (window_size {fx['window']} -> {fx['window'] // 28} merged/side): cu_window_seqlens "
        f"{cuw.tolist()} (patches), window order of merged tokens {widx.tolist()}")
    vis = vm.visual(torch.from_numpy(pv).to(F64), grid_thw=torch.from_numpy(grid))
    vision_embeds64 = vis.pooler_output
    ve_in = vision_embeds64.to(torch.float32).to(F64)  # what the Rust side will read back from inputs
    if ve_override is not None:  # quantized references fed the unquantized model's image tokens (trace_embeds)
        ve_in = ve_override

    n_tok = int(grid[0].prod()) // 4
    ids = build_input_ids(fx["template"], instr, n_tok, fx["n_images"])
    input_ids = torch.tensor(ids, dtype=torch.long)
    L = len(ids)
    mm = (input_ids == IMAGE_PAD).int()
    pos, deltas = vm.get_rope_index(input_ids[None], mm_token_type_ids=mm[None], image_grid_thw=torch.from_numpy(grid))
    assert pos.shape == (3, 1, L)
    P = int(pos.max())

    emb = lm.embed_tokens(input_ids)
    emb = emb.clone()
    emb[input_ids == IMAGE_PAD] = ve_in
    assert int((input_ids == IMAGE_PAD).sum()) == ve_in.shape[0]

    cache = DynamicCache(config=lm.config)
    out = lm(inputs_embeds=emb[None], position_ids=pos, cache=cache, use_cache=True, output_hidden_states=True)
    prefill = out.last_hidden_state[0]
    rms = [float(h.pow(2).mean().sqrt()) for h in out.hidden_states]
    log(f"  prefill L={L} P={P} (rope delta {int(deltas)}), hidden RMS per layer: "
        + " ".join(f"{r:.2f}" for r in rms) + f", final(post-norm) {float(prefill.pow(2).mean().sqrt()):.2f}")

    latents = [prefill[L - 1]]
    z = prefill[L - 1]
    for m in range(fx["M"]):
        p = torch.full((3, 1, 1), P + 1 + m, dtype=torch.long)
        o = lm(inputs_embeds=z[None, None], position_ids=p, cache=cache, use_cache=True)
        z = o.last_hidden_state[0, 0]
        if m + 1 < fx["M"]:
            latents.append(z)
    z_last = z
    latents = torch.stack(latents)

    nb, K = len(fx["bridge"]), fx["K"]
    tail = torch.cat([lm.embed_tokens(torch.tensor(fx["bridge"], dtype=torch.long)).reshape(nb, d),
                      extra["plan.spatial_tokens"]], 0)
    p = (P + 1 + fx["M"] + torch.arange(nb + K)).view(1, 1, -1).expand(3, 1, -1)
    o = lm(inputs_embeds=tail[None], position_ids=p, cache=cache, use_cache=True)
    spatial = o.last_hidden_state[0, nb:]

    h = act_fn(fx["wp_act"])(F.linear(spatial, extra["plan.waypoint_head.fc1.weight"],
                                      extra["plan.waypoint_head.fc1.bias"]))
    wp = F.linear(h, extra["plan.waypoint_head.fc2.weight"], extra["plan.waypoint_head.fc2.bias"])
    if fx["wp_out"] == "sigmoid":
        wp = torch.sigmoid(wp)

    N = fx["action"]["depth"]
    T = L + fx["M"] + nb + K
    kv = []
    for l in range(N):
        layer = cache.layers[l]
        assert layer.keys.shape[2] == T
        kv.append(torch.stack([layer.keys[0, :, -K:], layer.values[0, :, -K:]]))
    plan_kv = torch.stack(kv)

    # ---- checks -------------------------------------------------------------------------------
    # checks=False only for the int8-activation reference (quant_references): rounding activations to a grid is
    # discontinuous, so an f32-level difference (the unpatched code) can move a value to the next grid point and
    # the f32-level tolerances below would not hold. Its weights are the q8_0 reference's, which runs them.
    ent = []
    if checks:
        # (a) the whole chain in ONE forward without cache, explicit 4-D causal mask, 3-row positions
        full_emb = torch.cat([emb, latents, tail], 0)
        full_pos = torch.cat([pos[:, 0], (P + 1 + torch.arange(fx["M"] + nb + K)).view(1, -1).expand(3, -1)], 1)
        o_full = lm(inputs_embeds=full_emb[None], position_ids=full_pos[:, None], attention_mask=causal_4d(T),
                    output_attentions=True)
        hf = o_full.last_hidden_state[0]
        e_chain = max(rel(hf[:L], prefill), rel(hf[L:L + fx["M"] - 1], latents[1:]),
                      rel(hf[L + fx["M"] - 1], z_last), rel(hf[T - K:], spatial))
        # (b) prefill, no cache, 3-row positions, no mask -> create_causal_mask gives a plain causal mask
        o_b = lm(inputs_embeds=emb[None], position_ids=pos, use_cache=False)
        # (c) prefill with cache and a 4-row [arange, t, h, w] tensor
        o_c = lm(inputs_embeds=emb[None], position_ids=torch.cat([torch.arange(L).view(1, 1, L), pos], 0),
                 cache=DynamicCache(config=lm.config), use_cache=True)
        # (d) the trap: no cache, 4-row tensor whose first row is the (non-contiguous) t positions
        o_d = lm(inputs_embeds=emb[None], position_ids=torch.cat([pos[:1], pos], 0), use_cache=False)
        # (d') same 4-row tensor but with the default use_cache (=True from config): transformers creates a
        # DynamicCache itself, and with a cache the packed-sequence detection is skipped -> plain causal again
        o_d2 = lm(inputs_embeds=emb[None], position_ids=torch.cat([pos[:1], pos], 0))
        e_b, e_c, e_d = rel(o_b.last_hidden_state[0], prefill), rel(o_c.last_hidden_state[0], prefill), \
            rel(o_d.last_hidden_state[0], prefill)
        e_d2 = rel(o_d2.last_hidden_state[0], prefill)
        log(f"  mask checks (rel L2 vs cached prefill): full-chain explicit 4-D causal {e_chain:.1e}; "
            f"3-row use_cache=False {e_b:.1e}; 4-row [arange,t,h,w]+cache {e_c:.1e}; "
            f"4-row row0=t use_cache=False (packed-sequence mask!) {e_d:.1e}; same with auto-cache {e_d2:.1e}")
        assert e_chain < 1e-12 and e_b < 1e-12 and e_c < 1e-12 and e_d2 < 1e-12 and e_d > 1e-3
        # (e) attention entropy (fraction of the uniform entropy over visible keys), per layer
        for a in o_full.attentions:
            a = a[0]  # heads, T, T
            H_ = -(a * torch.log(a.clamp_min(1e-300))).sum(-1)
            Hu = torch.log(torch.arange(1, T + 1, dtype=F64))
            ent.append(float(H_[:, 1:].sum() / (Hu[1:].sum() * a.shape[0])))
        log("  text attention entropy / uniform per layer: " + " ".join(f"{e:.2f}" for e in ent))
        # (f) patched (float64-exact) vs unpatched transformers code: same semantics, f32-level differences only
        with unpatched():
            vis_u = vm.visual(torch.from_numpy(pv).to(F64), grid_thw=torch.from_numpy(grid)).pooler_output
            pre_u = lm(inputs_embeds=emb[None], position_ids=pos, cache=DynamicCache(config=lm.config),
                       use_cache=True).last_hidden_state[0]
        e_vu, e_pu = rel(vis_u, vision_embeds64), rel(pre_u, prefill)
        log(f"  unpatched (transformers' f32 internals) vs float64: vision {e_vu:.1e}, prefill {e_pu:.1e}")
        assert e_vu < 1e-4 and e_pu < 1e-4

    expected = {
        "input_ids": input_ids,
        "position_ids": pos[:, 0].clone(),
        "pixel_values": torch.from_numpy(pv).to(F64),
        "vision_embeds": vision_embeds64,
        "prefill_hidden": prefill,
        "latents": latents,
        "spatial_hidden": spatial,
        "waypoints": wp,
        "plan_kv": plan_kv,
    }
    stats = dict(L=L, P=P, T=T, n_tok=n_tok, ent=ent)
    return pv, grid, vision_embeds64, input_ids, expected, stats


# ----------------------------------------------------------------------------------------------
# Seeded initial noise (DESIGN §1.4): SplitMix64(seed) -> xoshiro256** state -> Box-Muller pairs.
# Two implementations (numpy uint64 and Python ints) are asserted equal on every fixture.
# ----------------------------------------------------------------------------------------------
_M64 = (1 << 64) - 1


def _noise_python(seed, n):
    x = seed & _M64

    def splitmix():
        nonlocal x
        x = (x + 0x9E3779B97F4A7C15) & _M64
        z = x
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
        return z ^ (z >> 31)

    s = [splitmix() for _ in range(4)]
    rotl = lambda v, k: ((v << k) | (v >> (64 - k))) & _M64

    def nxt():
        r = (rotl((s[1] * 5) & _M64, 7) * 9) & _M64
        t = (s[1] << 17) & _M64
        s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t; s[3] = rotl(s[3], 45)
        return r

    out = []
    while len(out) < n:
        u1 = 1.0 - (nxt() >> 11) * 2.0 ** -53
        u2 = (nxt() >> 11) * 2.0 ** -53
        r = math.sqrt(-2.0 * math.log(u1))
        out += [r * math.cos(2.0 * math.pi * u2), r * math.sin(2.0 * math.pi * u2)]
    return np.array(out[:n], dtype=np.float64).astype(np.float32)


def seeded_noise(seed, shape):
    """DESIGN §1.4 generator in numpy (uint64 wrap-around arithmetic), row-major [H, A] f32."""
    n = int(np.prod(shape))
    U = np.uint64
    with np.errstate(over="ignore"):
        x = U(seed & _M64)

        def splitmix():
            nonlocal x
            x = x + U(0x9E3779B97F4A7C15)
            z = x
            z = (z ^ (z >> U(30))) * U(0xBF58476D1CE4E5B9)
            z = (z ^ (z >> U(27))) * U(0x94D049BB133111EB)
            return z ^ (z >> U(31))

        s = [splitmix() for _ in range(4)]
        rotl = lambda v, k: (v << U(k)) | (v >> U(64 - k))

        def nxt():
            r = rotl(s[1] * U(5), 7) * U(9)
            t = s[1] << U(17)
            s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t; s[3] = rotl(s[3], 45)
            return r

        draws = np.array([nxt() for _ in range(2 * ((n + 1) // 2))], dtype=np.uint64)
    u = (draws >> U(11)).astype(np.float64) * 2.0 ** -53
    u1, u2 = 1.0 - u[0::2], u[1::2]
    r = np.sqrt(-2.0 * np.log(u1))
    z = np.stack([r * np.cos(2.0 * np.pi * u2), r * np.sin(2.0 * np.pi * u2)], 1).reshape(-1)[:n]
    out = z.astype(np.float32).reshape(shape)
    assert np.array_equal(out.reshape(-1), _noise_python(seed, n)), "numpy and Python generators disagree"
    return out


def check_generator_vectors():
    """Published test vectors: SplitMix64(0) first output; xoshiro256** from state {1,2,3,4}."""
    x = 0x9E3779B97F4A7C15
    z = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    assert z ^ (z >> 31) == 0xE220A8397B1DCDAF
    s = [1, 2, 3, 4]
    rotl = lambda v, k: ((v << k) | (v >> (64 - k))) & _M64
    got = []
    for _ in range(4):
        got.append((rotl((s[1] * 5) & _M64, 7) * 9) & _M64)
        t = (s[1] << 17) & _M64
        s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t; s[3] = rotl(s[3], 45)
    assert got == [11520, 0, 1509978240, 1215971899390074240], got


# ----------------------------------------------------------------------------------------------
# diffusers 0.42 schedulers in float64.  The stock classes keep betas/alphas_cumprod/sigmas in float32
# and upcast `sample` to float32 inside DPMSolverMultistep/FlowMatchEuler `step`.  `f64_scheduler_classes`
# loads the three scheduler modules from diffusers' own source with every `torch.float32`/`np.float32`
# replaced by float64 (nothing else changed); the stock classes are run too and must agree at f32 level.
# ----------------------------------------------------------------------------------------------
_F64_SCHED = {}


def scheduler_classes(f64):
    import diffusers
    from diffusers.schedulers import scheduling_ddim, scheduling_dpmsolver_multistep, \
        scheduling_flow_match_euler_discrete
    mods = {"dpmsolver++": (scheduling_dpmsolver_multistep, "DPMSolverMultistepScheduler"),
            "ddim": (scheduling_ddim, "DDIMScheduler"),
            "flow_euler": (scheduling_flow_match_euler_discrete, "FlowMatchEulerDiscreteScheduler")}
    if not f64:
        return {k: getattr(m, c) for k, (m, c) in mods.items()}
    if not _F64_SCHED:
        import inspect
        import types
        for kind, (mod, cls) in mods.items():
            src = inspect.getsource(mod)
            n = src.count("torch.float32") + src.count("np.float32")
            src = src.replace("torch.float32", "torch.float64").replace("np.float32", "np.float64")
            m = types.ModuleType(mod.__name__ + "_f64")
            m.__package__ = mod.__package__
            m.__file__ = mod.__file__
            exec(compile(src, mod.__file__ + " [float32->float64]", "exec"), m.__dict__)
            _F64_SCHED[kind] = getattr(m, cls)
            _F64_SCHED[kind]._f64_replacements = n
        assert diffusers.__version__.startswith("0.42"), diffusers.__version__
    return _F64_SCHED


def make_scheduler(sp, f64=True):
    cls = scheduler_classes(f64)[sp["kind"]]
    T = sp["train_timesteps"]
    if sp["kind"] == "dpmsolver++":
        sch = cls(num_train_timesteps=T, beta_schedule=sp["beta_schedule"], prediction_type=sp["prediction"])
        c = sch.config  # the DESIGN §1.4 defaults
        assert (c.solver_order, c.algorithm_type, c.solver_type, c.lower_order_final, c.final_sigmas_type,
                c.timestep_spacing, c.thresholding, c.use_karras_sigmas) == \
            (2, "dpmsolver++", "midpoint", True, "zero", "linspace", False, False)
    elif sp["kind"] == "ddim":
        sch = cls(num_train_timesteps=T, beta_schedule=sp["beta_schedule"], prediction_type=sp["prediction"],
                  clip_sample=sp["clip_sample"], set_alpha_to_one=True, steps_offset=0)
        assert sch.config.timestep_spacing == "leading" and sch.config.clip_sample_range == 1.0
    elif sp["kind"] == "flow_euler":
        assert sp["prediction"] == "velocity" and not sp["clip_sample"]
        sch = cls(num_train_timesteps=T, shift=1.0)
    else:
        raise ValueError(sp["kind"])
    sch.set_timesteps(sp["steps"])
    return sch


# ----------------------------------------------------------------------------------------------
# Action model (DESIGN §1.3), by hand in float64.
# ----------------------------------------------------------------------------------------------
def act_norm(x, w, kind, eps):
    if kind == "rms":
        v = x.pow(2).mean(-1, keepdim=True)
    elif kind == "timm_var":
        v = x.var(-1, keepdim=True, unbiased=True)  # timm <= 1.0.12 RmsNorm without apex: not centred
    else:
        raise ValueError(kind)
    return x * torch.rsqrt(v + eps) * w


def sinusoid256(t):
    f = torch.exp(-math.log(10000.0) * torch.arange(128, dtype=F64) / 128)
    a = torch.as_tensor(t, dtype=F64) * f
    return torch.cat([torch.cos(a), torch.sin(a)])


def _heads(x, nh):  # [T, D] -> [nh, T, D/nh], heads of consecutive rows
    return x.reshape(x.shape[0], nh, -1).transpose(0, 1)


def _attend(q, k, v, stats=None):
    att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), -1)
    if stats is not None:
        ent = -(att * torch.log(att.clamp_min(1e-300))).sum(-1)
        stats.append(float(ent.mean() / math.log(k.shape[-2])))
    o = att @ v  # nh, T, hd
    return o.transpose(0, 1).reshape(o.shape[1], -1)


def action_model(W, a, plan_kv, state, mask, x, t, freq, stats=None):
    """One model evaluation: x [H, A] noisy sample, t the scheduler's timestep value -> output [H, A]."""
    D, nh, H = a["hidden_size"], a["num_heads"], a["horizon"]
    nk, eps = a["norm"], a["norm_eps"]
    gelu = lambda z: F.gelu(z, approximate="tanh")
    lin = lambda z, n: F.linear(z, W[n + ".weight"], W[n + ".bias"])
    nrm = lambda z, n: act_norm(z, W[n + ".weight"], nk, eps)

    def adaptor(z):
        z = gelu(lin(z, "action.state_adaptor.0"))
        z = gelu(lin(z, "action.state_adaptor.2"))
        return lin(z, "action.state_adaptor.4")

    def emb(name, v):
        return lin(F.silu(lin(sinusoid256(v), f"action.model.{name}.mlp.0")), f"action.model.{name}.mlp.2")

    s = adaptor(torch.cat([state, mask]))
    ai = adaptor(torch.cat([x, mask[None].expand(H, -1)], 1))
    h = torch.cat([emb("t_embedder", t)[None], emb("freq_embedder", freq)[None], s[None], ai], 0)
    h = h + W["action.model.x_pos_embed"][0]
    K = plan_kv.shape[3]
    for b in range(a["depth"]):
        p = f"action.model.blocks.{b}."
        q, k, v = lin(nrm(h, p + "norm1"), p + "attn.qkv").split(D, -1)
        q, k = nrm(_heads(q, nh), p + "attn.q_norm"), nrm(_heads(k, nh), p + "attn.k_norm")
        h = h + lin(_attend(q, k, _heads(v, nh), None if stats is None else stats.setdefault("self", [])),
                    p + "attn.proj")
        pk = lin(plan_kv[b, 0].transpose(0, 1).reshape(K, -1), "plan.kv_proj.k")  # [K, kv_heads*hd] head-major
        pv = lin(plan_kv[b, 1].transpose(0, 1).reshape(K, -1), "plan.kv_proj.v")
        sk, sv = lin(s, p + "cross_attn.kv").split(D)
        mk, mv = torch.cat([pk, sk[None]], 0), torch.cat([pv, sv[None]], 0)
        q = nrm(_heads(lin(nrm(h, p + "norm2"), p + "cross_attn.q"), nh), p + "cross_attn.q_norm")
        mk = nrm(_heads(mk, nh), p + "cross_attn.k_norm")
        h = h + lin(_attend(q, mk, _heads(mv, nh), None if stats is None else stats.setdefault("cross", [])),
                    p + "cross_attn.proj")
        h = h + lin(gelu(lin(nrm(h, p + "norm3"), p + "ffn.fc1")), p + "ffn.fc2")
    f = "action.model.final_layer."
    y = act_norm(h[-H:], W[f + "norm_final.weight"], nk, eps)
    return lin(gelu(lin(y, f + "ffn_final.fc1")), f + "ffn_final.fc2")


def action_model_rdt_layout(W, a, plan_kv, state, mask, x, t, freq):
    """Second, independent transcription of the same model in RDT/timm's batched layout (qkv.reshape(B, N, 3,
    heads, hd).permute(2, 0, 3, 1, 4), kv.reshape(B, L, 2, heads, hd), F.scaled_dot_product_attention, the final
    layer on all tokens then the last H), used only to cross-check `action_model`'s head/row layouts."""
    D, nh, H = a["hidden_size"], a["num_heads"], a["horizon"]
    hd = D // nh
    nrm = lambda z, n: act_norm(z, W[n + ".weight"], a["norm"], a["norm_eps"])
    L = lambda n: (lambda z: F.linear(z, W[n + ".weight"], W[n + ".bias"]))
    mlp = lambda z, n1, n2: L(n2)(F.gelu(L(n1)(z), approximate="tanh"))
    sa = lambda z: L("action.state_adaptor.4")(F.gelu(L("action.state_adaptor.2")(
        F.gelu(L("action.state_adaptor.0")(z), approximate="tanh")), approximate="tanh"))
    half = 128
    fr = torch.exp(-math.log(10000) * torch.arange(0, half, dtype=F64) / half)
    temb = lambda v, n: L(n + ".mlp.2")(F.silu(L(n + ".mlp.0")(torch.cat([torch.cos(v * fr), torch.sin(v * fr)])[None])))
    state_c = sa(torch.cat([state, mask])[None, None])  # B=1, 1, D
    traj = sa(torch.cat([x, mask.expand(H, -1)], -1)[None])  # 1, H, D
    z = torch.cat([temb(torch.tensor(t, dtype=F64), "action.model.t_embedder")[:, None],
                   temb(torch.tensor(freq, dtype=F64), "action.model.freq_embedder")[:, None], state_c, traj], 1)
    z = z + W["action.model.x_pos_embed"]
    B, N, C = z.shape
    for b in range(a["depth"]):
        p = f"action.model.blocks.{b}."
        qkv = L(p + "attn.qkv")(nrm(z, p + "norm1")).reshape(B, N, 3, nh, hd).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        q, k = nrm(q, p + "attn.q_norm"), nrm(k, p + "attn.k_norm")
        o = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, C)
        z = z + L(p + "attn.proj")(o)
        kvd = plan_kv.shape[2] * plan_kv.shape[4]
        ck = L("plan.kv_proj.k")(plan_kv[b, 0].permute(1, 0, 2).reshape(1, -1, kvd))
        cv = L("plan.kv_proj.v")(plan_kv[b, 1].permute(1, 0, 2).reshape(1, -1, kvd))
        skv = L(p + "cross_attn.kv")(state_c).reshape(B, 1, 2, nh, hd).permute(2, 0, 3, 1, 4)
        Kc = torch.cat([ck.reshape(B, -1, nh, hd).transpose(1, 2), skv[0]], 2)
        Vc = torch.cat([cv.reshape(B, -1, nh, hd).transpose(1, 2), skv[1]], 2)
        q = L(p + "cross_attn.q")(nrm(z, p + "norm2")).reshape(B, N, nh, hd).permute(0, 2, 1, 3)
        q, Kc = nrm(q, p + "cross_attn.q_norm"), nrm(Kc, p + "cross_attn.k_norm")
        o = F.scaled_dot_product_attention(q, Kc, Vc).permute(0, 2, 1, 3).reshape(B, N, C)
        z = z + L(p + "cross_attn.proj")(o)
        z = z + mlp(nrm(z, p + "norm3"), p + "ffn.fc1", p + "ffn.fc2")
    f = "action.model.final_layer."
    out = mlp(nrm(z, f + "norm_final"), f + "ffn_final.fc1", f + "ffn_final.fc2")
    return out[0, -H:]


def sample_actions(W, a, plan_kv, state, mask, noise, freq, f64_sched=True, stats=None):
    """The sampler loop with diffusers' scheduler.step; returns timesteps [S], samples [S+1, H, A] (before the
    final mask multiply), actions [H, A] and per-step DDIM clip counts."""
    sp = a["sampler"]
    sch = make_scheduler(sp, f64_sched)
    orders = []
    if sp["kind"] == "dpmsolver++":  # record which update diffusers runs at each step
        for o, fn in ((1, "dpm_solver_first_order_update"), (2, "multistep_dpm_solver_second_order_update"),
                      (3, "multistep_dpm_solver_third_order_update")):
            setattr(sch, fn, (lambda f, o: lambda *args, **kw: (orders.append(o), f(*args, **kw))[1])(
                getattr(sch, fn), o))
    x = noise.to(F64)
    xs, ts, clipped = [x], [], []
    for t in sch.timesteps:
        tv = float(t)
        out = action_model(W, a, plan_kv, state, mask, x, tv, freq, stats)
        kw = {}
        if sp["kind"] == "ddim":
            kw = dict(eta=0.0)
            ac = sch.alphas_cumprod[int(t)].to(F64)
            x0 = (x - (1 - ac).sqrt() * out) / ac.sqrt() if sp["prediction"] == "epsilon" else out
            clipped.append(int((x0.abs() > 1.0).sum()))
        r = sch.step(out, t, x, **kw)
        if sp["kind"] == "ddim":  # our unclipped x0 is the scheduler's, clipped by it
            ref = x0.clamp(-1, 1) if sp["clip_sample"] else x0
            assert rel(r.pred_original_sample, ref) < (1e-12 if f64_sched else 1e-5)
        x = r.prev_sample
        assert x.dtype == F64
        xs.append(x)
        ts.append(tv)
    sch.orders = orders
    return torch.tensor(ts, dtype=F64), torch.stack(xs), x * mask, clipped, sch


@torch.no_grad()
def action_reference(extra, fx, plan_kv, state, mask, noise, log):
    a, sp = fx["action"], fx["action"]["sampler"]
    freq = float(a["ctrl_freq"])
    st = {}
    ts, xs, actions, clipped, sch = sample_actions(extra, a, plan_kv, state, mask, noise, freq, stats=st)
    S = sp["steps"]
    e_layout = max(rel(action_model_rdt_layout(extra, a, plan_kv, state, mask, xs[i], float(ts[i]), freq),
                       action_model(extra, a, plan_kv, state, mask, xs[i], float(ts[i]), freq)) for i in range(S))
    assert e_layout < 1e-12, e_layout
    assert ts.shape == (S,) and xs.shape == (S + 1, a["horizon"], a["action_dim"])
    # Timesteps as DESIGN §1.4 states them (independent formulas).
    T = sp["train_timesteps"]
    if sp["kind"] == "dpmsolver++":
        want = np.linspace(0, T - 1, S + 1).round()[::-1][:-1]
        assert sch.sigmas[-1] == 0 and sch.sigmas.dtype == F64
    elif sp["kind"] == "ddim":
        want = (np.arange(S) * (T // S))[::-1]
    else:
        want = np.linspace(1.0, 1.0 / T, S) * T  # t = sigma * T, sigma = linspace(1, 1/T, S) then 0
        assert torch.equal(sch.timesteps, sch.sigmas[:-1] * T) and float(sch.sigmas[-1]) == 0.0
        assert np.allclose(sch.sigmas[:-1].numpy(), np.linspace(1.0, 1.0 / T, S), rtol=0, atol=1e-15)
    assert np.allclose(ts.numpy(), want, rtol=1e-15, atol=1e-12), (ts, want)
    # Stock (float32-internal) diffusers classes: same timesteps (flow: f32-rounded), f32-level agreement.
    ts32, xs32, act32, _, _ = sample_actions(extra, a, plan_kv, state, mask, noise, freq, f64_sched=False)
    e_stock = rel(act32, actions)
    assert rel(ts32, ts) < 1e-6 and e_stock < 1e-5, (e_stock,)
    if sp["kind"] == "dpmsolver++":  # first order, then second order, first order at the last (final sigma 0)
        assert sch.orders == [1] + [2] * (S - 2) + [1] and S >= 4, sch.orders
    if sp["kind"] == "ddim" and sp["clip_sample"]:
        assert sum(clipped) > 0, "DDIM clipping never fired"
    # Sensitivities.
    _, _, a_zero_kv, _, _ = sample_actions(extra, a, torch.zeros_like(plan_kv), state, mask, noise, freq)
    g2 = np.random.RandomState(fx["seed"] + 99)
    state2 = torch.from_numpy(g2.uniform(-1, 1, size=state.shape)).to(F64)
    _, _, a_state2, _, _ = sample_actions(extra, a, plan_kv, state2, mask, noise, freq)
    _, _, a_freq2, _, _ = sample_actions(extra, a, plan_kv, state, mask, noise, freq * 2.0)
    a_norm = dict(a, norm={"rms": "timm_var", "timm_var": "rms"}[a["norm"]])
    _, _, a_norm2, _, _ = sample_actions(extra, a_norm, plan_kv, state, mask, noise, freq)
    sens = dict(plan_kv=rel(a_zero_kv, actions), state=rel(a_state2, actions), ctrl_freq=rel(a_freq2, actions),
                norm=rel(a_norm2, actions))
    ent = {k: sum(v) / len(v) for k, v in st.items()}
    log(f"  action: {sp['kind']} {sp['prediction']} {sp['beta_schedule'] if sp['kind'] != 'flow_euler' else ''} "
        f"S={S} T={T} norm={a['norm']} timesteps {[round(v, 4) for v in ts.tolist()]}"
        + (f", solver order per step {sch.orders}" if sch.orders else ""))
    log(f"    |x| RMS per step: " + " ".join(f"{float(v.pow(2).mean().sqrt()):.3g}" for v in xs)
        + f"; actions RMS {float(actions.pow(2).mean().sqrt()):.3g} max|.| {float(actions.abs().max()):.3g}"
        + f"; mask {mask.tolist()}")
    log(f"    sensitivity (rel L2 change of actions): plan_kv zeroed {sens['plan_kv']:.3f}, other state "
        f"{sens['state']:.3f}, ctrl_freq x2 {sens['ctrl_freq']:.3f}, other norm {sens['norm']:.3f}; attention entropy/uniform: self "
        f"{ent['self']:.2f} cross {ent['cross']:.2f}; stock f32 diffusers vs f64 {e_stock:.1e}; RDT-layout transcription {e_layout:.0e}")
    if sp["kind"] == "ddim":
        log(f"    DDIM predicted x0 elements outside [-1,1] per step (clip_sample={sp['clip_sample']}): {clipped}")
    assert sens["plan_kv"] > 0.2 and sens["state"] > 0.05 and sens["norm"] > 0.01, sens
    return dict(sampler_timesteps=ts, sampler_x=xs, actions=actions), \
        dict(sens=sens, ent=ent, clipped=clipped, e_stock=e_stock)


# ----------------------------------------------------------------------------------------------
# Quantized references (quant/README.md): the weights `ftact convert` converts are quantized and
# dequantized on the format's grid, then the same float64 reference runs on them. The difference
# to the unquantized reference is what the format itself costs; ftact's quantized outputs are held
# to 2x that (tests/quant_accuracy.rs).
# `q8_0_i8` is the q8_0 reference with ftact's default int8 activations as well (DESIGN §2
# `quant.activations` = int8): ftact's q8_0 kernels multiply the weights by block-quantized input
# rows, so the input of every product with a q8_0 weight (every linear, and the patch embedding,
# which ftact runs as a [hidden, 1176] matmul) is put on that grid first (`int8_activations`).
# ----------------------------------------------------------------------------------------------
QUANT_FORMATS = ("f16", "q8_0")
QUANT_I8 = "q8_0_i8"  # key prefix of the q8_0-weights + int8-activations reference
QUANT_NAMES = ("prefill_hidden", "latents", "spatial_hidden", "waypoints", "plan_kv", "actions")


def quant_rule(name, shape):
    """The converter's rule (offline/src/convert.rs `target_of`): `.weight` tensors of rank >= 2."""
    return name.endswith(".weight") and len(shape) >= 2


def np_roundf(n):
    """gguf-py's np_roundf: round half away from zero."""
    a = np.abs(n)
    floored = np.floor(a)
    b = floored + np.floor(2 * (a - floored))
    return np.sign(n) * b


def q8_0_quantize_rows(x32):
    """[rows, cols] float32 -> (uint8 [rows, ceil(cols/32)*34] blocks, float32 dequantized [rows, cols]).
    Rows are zero-padded to whole blocks; per block exactly gguf-py's Q8_0.quantize_blocks (float32)."""
    rows, cols = x32.shape
    nb = -(-cols // 32)
    pad = np.zeros((rows, nb * 32), dtype=np.float32)
    pad[:, :cols] = x32
    blocks = pad.reshape(-1, 32)
    d = np.abs(blocks).max(axis=1, keepdims=True) / 127
    with np.errstate(divide="ignore"):
        idd = np.where(d == 0, 0, 1 / d)
    qs = np_roundf(blocks * idd)
    d16 = d.astype(np.float16)
    raw = np.concatenate([d16.view(np.uint8), qs.astype(np.int8).view(np.uint8)], axis=1).reshape(rows, nb * 34)
    deq = (d16.astype(np.float32) * qs.astype(np.int8).astype(np.float32)).reshape(rows, nb * 32)[:, :cols]
    return raw, deq


def check_q8_0_against_gguf(raw, x32):
    """Bit-exactness with llama.cpp's Q8_0 as gguf-py computes it (when gguf is installed)."""
    try:
        from gguf import GGMLQuantizationType
        from gguf.quants import quantize as gguf_quantize
    except ImportError:
        return False
    rows, cols = x32.shape
    pad = np.zeros((rows, raw.shape[1] // 34 * 32), dtype=np.float32)
    pad[:, :cols] = x32
    ref = np.asarray(gguf_quantize(pad, GGMLQuantizationType.Q8_0)).reshape(rows, -1)
    assert np.array_equal(ref, raw), "q8_0 blocks differ from gguf-py"
    return True


def roundtrip(t, fmt):
    """float64 tensor (stored-dtype values) -> float64 tensor of the values `fmt` stores."""
    x32 = t.detach().to(torch.float32).numpy()  # exact: the values are f32/bf16 already
    if fmt == "f16":
        assert np.abs(x32).max() <= 65504
        return torch.from_numpy(x32.astype(np.float16).astype(np.float64)).reshape(t.shape)
    raw, deq = q8_0_quantize_rows(x32.reshape(t.shape[0], -1))
    check_q8_0_against_gguf(raw, x32.reshape(t.shape[0], -1))
    return torch.from_numpy(deq.astype(np.float64)).reshape(t.shape)


def quantized_copy(model, extra, fmt):
    """-> (model copy, extra copy, {name: tensor} of the tensors put on the `fmt` grid)."""
    qm = copy.deepcopy(model)
    qt = {}
    with torch.no_grad():
        for name, p in qm.named_parameters():
            if name != "lm_head.weight" and quant_rule(name, tuple(p.shape)):
                p.copy_(roundtrip(p, fmt))
                qt[name] = p
    qe = {k: (roundtrip(v, fmt) if quant_rule(k, tuple(v.shape)) else v) for k, v in extra.items()}
    qt.update({k: v for k, v in qe.items() if quant_rule(k, tuple(v.shape))})
    return qm, qe, qt


def act_quant_blocks(x):
    """ftact's int8 activation quantizer (kernels/src/matmul/mod.rs `quantize_x_block`) in float64. x [..., k] ->
    (q [..., nb, 32], d [..., nb, 1]) per block of 32 along k (nb = ceil(k/32); a partial last block is padded with
    zeros, which change neither amax nor the real values): d = amax/127, q = rint(x/d) with ties to even like
    ftact's `round_ties_even` (the weights' Q8_0 rounds half away from zero instead), clamped to [-127, 127] (a
    no-op up to rounding at the amax element); d == 0 (an all-zero block) -> q = 0."""
    k = x.shape[-1]
    nb = -(-k // 32)
    b = F.pad(x, (0, nb * 32 - k)).reshape(*x.shape[:-1], nb, 32)
    d = b.abs().amax(-1, keepdim=True) / 127
    q = torch.round(b / torch.where(d > 0, d, torch.ones_like(d))).clamp(-127, 127)  # torch.round: half to even
    return q, d


def quantize_act_rows(x):
    """x [..., k] -> x_hat = q * d [..., k]: what ftact's int8-activation q8_0 kernels multiply instead of x."""
    q, d = act_quant_blocks(x)
    return (q * d).reshape(*x.shape[:-1], -1)[..., : x.shape[-1]]


def np_quantize_x_f32(x32):
    """Independent transcription of `quantize_x_block` in numpy float32 (the check's reference): rows [r, k] f32 ->
    (q [r, nb, 32], d [r, nb, 1] f32) with d = amax/127 in f32, id = 1/d in f32, q = rint(f32(x * id))."""
    r, k = x32.shape
    nb = -(-k // 32)
    pad = np.zeros((r, nb * 32), np.float32)
    pad[:, :k] = x32
    b = pad.reshape(r, nb, 32)
    d = np.abs(b).max(-1, keepdims=True) / np.float32(127)
    idd = np.where(d != 0, np.float32(1) / np.where(d != 0, d, np.float32(1)), np.float32(0))
    prod = b * idd
    assert d.dtype == idd.dtype == prod.dtype == np.float32
    return np.rint(prod), d


def check_act_quantizer(log):
    """act_quant_blocks / quantize_act_rows against np_quantize_x_f32 on random rows (scales 1e-30..3e4, a zero
    block, heavy tails) of widths 1176 (the patch rows: 36 blocks + 24), 256, 40, 10 and a row of exact ties. f32
    and f64 may round differently only where x/d is within f32 rounding of a tie (|frac - 1/2| < 1e-4 here, 127 *
    a few f32 ulps); exact ties go to even in both."""
    g = np.random.RandomState(909)
    near_ties = 0
    for k in (1176, 256, 40, 10):
        x = g.standard_normal((8, k)) * np.array([1, 1e-3, 3e4, 1e-30, 1, 1, 7, 0.1])[:, None]
        x[4, :32] = 0  # an all-zero block (or all-zero row when k < 32)
        x[5] = x[5] ** 3  # heavy tails: most values on few grid points
        x = x.astype(np.float32)
        q64, d64 = act_quant_blocks(torch.from_numpy(x).to(F64))
        q64, d64 = q64.numpy(), d64.numpy()
        q32, d32 = np_quantize_x_f32(x)
        nb = q32.shape[1]
        t = np.zeros((8, nb * 32))
        t[:, :k] = x
        t = np.abs(t.reshape(8, nb, 32)) / np.where(d64 > 0, d64, 1)
        tie = np.abs(t - np.floor(t) - 0.5) < 1e-4
        diff = q64 != q32
        assert not (diff & ~tie).any() and (np.abs(q64 - q32) <= 1).all() and np.abs(q64).max() <= 127
        assert (np.abs(q64).max(-1) == np.where(d64[..., 0] > 0, 127, 0)).all()  # the amax element -> +-127
        near_ties += int(tie.sum())
        xh = quantize_act_rows(torch.from_numpy(x).to(F64)).numpy()
        xh32 = (q32 * d32).reshape(8, -1)[:, :k].astype(np.float64)
        same = np.repeat(~diff.any(-1), 32, axis=-1).reshape(8, -1)[:, :k]  # blocks where q agrees
        assert np.all(np.abs(xh - xh32)[same] <= 1e-6 * np.abs(xh)[same])  # d: f64 vs f32 rounding only
        assert np.isfinite(xh).all() and not xh[4, :32].any()
        # a 1-D input (the action model's sinusoid / state rows) is one row; the padding is zeros
        assert np.array_equal(quantize_act_rows(torch.from_numpy(x[0]).to(F64)).numpy(), xh[0])
        if k % 32:
            padded = np.zeros((8, nb * 32), np.float32)
            padded[:, :k] = x
            assert np.array_equal(quantize_act_rows(torch.from_numpy(padded).to(F64)).numpy()[:, :k], xh)
    # exact ties: amax 127 -> d = 1, id = 1 exactly in f32 and f64; half to even, not half away from zero
    ties = np.array([127, 0.5, 1.5, 2.5, -2.5, -0.5, 126.5, -126.5, 3.5], np.float32)
    want = np.array([127, 0, 2, 2, -2, 0, 126, -126, 4])
    q64, _ = act_quant_blocks(torch.from_numpy(ties).to(F64))
    q32, _ = np_quantize_x_f32(ties[None])
    assert np.array_equal(q64.numpy()[0, :9], want) and np.array_equal(q32[0, 0, :9], want)
    log(f"int8 activation quantizer: float64 == independent float32 transcription except at {near_ties} near-ties "
        f"(|frac - 1/2| < 1e-4, where f32 may round the other way); exact ties to even")


@contextlib.contextmanager
def int8_activations(qt):
    """While active: the input x [..., k] of every F.linear whose weight is one of `qt` (quantized_copy's q8_0 tensors,
    told apart by storage, not by shape) is replaced by quantize_act_rows(x), and so are the patch embedding's input
    rows (pixel_values [N, 1176], c t h w: the Conv3d is the [hidden, 1176] q8_0 matmul in ftact). nn.Linear calls
    torch.nn.functional.linear at call time, as the waypoint head and the action model do here, so patching that
    attribute reaches all of them. Yields the counts: `linear` {weight data_ptr: calls}, `patch_embed` calls,
    `other` F.linear calls on weights not in qt. Attention's products, gathers and norms have no q8_0 weight."""
    ptrs = {t.data_ptr() for t in qt.values()}
    n = dict(linear={}, patch_embed=0, other=0)
    linear, pe_forward = F.linear, mq.Qwen2_5_VisionPatchEmbed.forward

    def q_linear(x, w, b=None):
        if w.data_ptr() not in ptrs:
            n["other"] += 1
            return linear(x, w, b)
        assert x.dtype == F64
        n["linear"][w.data_ptr()] = n["linear"].get(w.data_ptr(), 0) + 1
        return linear(quantize_act_rows(x), w, b)

    def q_patch_embed(self, x):
        k = self.in_channels * self.temporal_patch_size * self.patch_size ** 2
        assert self.proj.weight.data_ptr() in ptrs and x.dtype == F64 and x.shape[-1] == k == 1176, x.shape
        n["patch_embed"] += 1
        return pe_forward(self, quantize_act_rows(x))

    F.linear, mq.Qwen2_5_VisionPatchEmbed.forward = q_linear, q_patch_embed
    try:
        yield n
    finally:
        F.linear, mq.Qwen2_5_VisionPatchEmbed.forward = linear, pe_forward


def i8_reference(qm, qe, qt, fx, frames, instr, ve, state, mask, noise):
    """The q8_0 reference's main path (reference without its checks, the sampler loop) under int8_activations, with
    the hooks' counts checked against independent ones: forward pre-hooks on every nn.Linear module, and the action
    model's linears counted from its structure (per evaluation 3 + 3 state adaptor, 2 + 2 embedders, 9 per block
    (qkv, proj, kv_proj k/v, cross q/kv/proj, fc1/fc2), 2 final; plus the waypoint head's 2)."""
    a = fx["action"]
    mods = [m for m in qm.modules() if isinstance(m, torch.nn.Linear)]
    runs = {id(m): 0 for m in mods}
    hooks = [m.register_forward_pre_hook(lambda m, args: runs.__setitem__(id(m), runs[id(m)] + 1)) for m in mods]
    try:
        with int8_activations(qt) as n:
            _, _, _, _, e, _ = reference(qm, qe, fx, frames, instr, lambda s: None, ve_override=ve, checks=False)
            _, _, e["actions"], _, _ = sample_actions(qe, a, e["plan_kv"], state, mask, noise, float(a["ctrl_freq"]))
    finally:
        for h in hooks:
            h.remove()
    model_ptrs = {p.data_ptr() for p in qm.parameters()}
    n_model = sum(c for p, c in n["linear"].items() if p in model_ptrs)
    n_extra = sum(c for p, c in n["linear"].items() if p not in model_ptrs)
    assert n_model == sum(runs.values()) > 0, (n_model, sum(runs.values()))
    assert n_extra == 2 + a["sampler"]["steps"] * (12 + 9 * a["depth"]), n_extra
    assert n["patch_embed"] == 1 and n["other"] == 0, n  # one vision forward; every linear here has a q8_0 weight
    # every quantized matrix but the two that are not linears (the embedding gather, the patch Conv3d) was used
    not_lin = ("embed_tokens.weight", "patch_embed.proj.weight")
    lin_ptrs = {t.data_ptr() for k, t in qt.items() if not k.endswith(not_lin)}
    assert set(n["linear"]) == lin_ptrs, len(lin_ptrs ^ set(n["linear"]))
    return e, dict(linear=n_model + n_extra, weights=len(lin_ptrs))


def quant_references(model, extra, fx, frames, instr, ve_in, state, mask, noise, expected, log):
    """`{fmt}/{name}` (trace_embeds inputs: image tokens of the unquantized model) and
    `{fmt}/image/{name}` (trace_image inputs: the quantized vision tower too), float64, for fmt in QUANT_FORMATS and
    QUANT_I8 (the q8_0 weights with int8 activations, see int8_activations)."""
    out = {}
    quiet = lambda s: None
    for fmt in QUANT_FORMATS + (QUANT_I8,):
        if fmt != QUANT_I8:  # QUANT_I8 runs on the q8_0 copy (the loop's previous one)
            qm, qe, qt = quantized_copy(model, extra, fmt)
        figs, vs_q8, calls = [], [], None
        for tag, ve in (("", ve_in), ("image/", None)):
            if fmt == QUANT_I8:
                e, calls = i8_reference(qm, qe, qt, fx, frames, instr, ve, state, mask, noise)
                d = {k: rel(e[k], out[f"q8_0/{tag}{k}"]) for k in QUANT_NAMES}
                assert min(d.values()) > 1e-5, d  # the activation quantization did act on every output
                vs_q8.append(" ".join(f"{k} {d[k]:.1e}" for k in ("latents", "waypoints", "actions")))
            else:
                _, _, _, _, e, _ = reference(qm, qe, fx, frames, instr, quiet, ve_override=ve)
                a, _ = action_reference(qe, fx, e["plan_kv"], state, mask, noise, quiet)
                e.update(a)
            for k in QUANT_NAMES:
                out[f"{fmt}/{tag}{k}"] = e[k].to(F64).contiguous()
            figs.append(" ".join(f"{k} {rel(e[k], expected[k]):.1e}" for k in ("latents", "waypoints", "actions")))
        what = (f"q8_0 weights + int8 activations, {calls['linear']} linear inputs of {calls['weights']} weights + "
                f"the patch embedding quantized per run" if fmt == QUANT_I8 else f"{len(qt)} tensors on the {fmt} grid")
        log(f"  {fmt} reference ({what}), inherent rel L2 vs unquantized: embeds: {figs[0]}; image: {figs[1]}"
            + (f"; vs q8_0: embeds: {vs_q8[0]}; image: {vs_q8[1]}" if vs_q8 else ""))
    return out


def write_q8_0_golden(root, log):
    """tests/fixtures/quant/q8_0_golden.safetensors: f32 rows and their Q8_0 blocks from gguf-py itself
    (ties at .5, all-zero and tiny blocks, a padded row), for quant's bit-exactness test."""
    try:
        from gguf import GGMLQuantizationType
        from gguf.quants import quantize as gguf_quantize
    except ImportError:
        log("gguf not installed: q8_0 golden file not rewritten")
        return
    g = np.random.RandomState(808)
    rows = [g.standard_normal(256).astype(np.float32) * s for s in (1.0, 1e-3, 3e4)]
    ties = (np.arange(32, dtype=np.float32) - 15.5)  # max 16.5 -> d = 16.5/127, many x*id near .5
    rows.append(np.concatenate([ties, np.zeros(32, np.float32), np.full(32, 1e-30, np.float32), g.uniform(-1, 1, 160).astype(np.float32)]))
    x = np.stack(rows)  # [4, 256]
    q = np.asarray(gguf_quantize(x, GGMLQuantizationType.Q8_0)).reshape(x.shape[0], -1)
    raw, _ = q8_0_quantize_rows(x)
    assert np.array_equal(raw, q)
    odd = g.standard_normal((3, 40)).astype(np.float32)  # 40 wide: padded to 64 with zero weights
    oraw, _ = q8_0_quantize_rows(odd)
    pad = np.zeros((3, 64), np.float32)
    pad[:, :40] = odd
    assert np.array_equal(oraw, np.asarray(gguf_quantize(pad, GGMLQuantizationType.Q8_0)).reshape(3, -1))
    d = os.path.join(root, "quant")
    os.makedirs(d, exist_ok=True)
    np_save_file({"x": x, "q8_0": q, "x_odd": odd, "q8_0_odd": oraw}, os.path.join(d, "q8_0_golden.safetensors"))
    log(f"q8_0 golden: {x.shape} + {odd.shape} rows, gguf-py bit-exact")


# ----------------------------------------------------------------------------------------------
def verify_loadable(mdir, model, fx):
    """The checkpoint loads into transformers 5.27 (both name styles) with the same values."""
    import logging as _lg
    transformers.logging.set_verbosity_error()
    m2 = Qwen2_5_VLForConditionalGeneration.from_pretrained(mdir, dtype=F64, attn_implementation="eager")
    sd1, sd2 = model.state_dict(), m2.state_dict()
    keys = [k for k in sd1 if k != "lm_head.weight"]
    bad = [k for k in keys if not torch.equal(sd1[k], sd2[k])]
    assert not bad, bad[:5]
    c = m2.config.text_config
    assert (c.hidden_size, c.num_hidden_layers, c.num_attention_heads, c.num_key_value_heads) == \
        (fx["hidden"], fx["layers"], fx["heads"], fx["kv_heads"])
    assert c.rope_parameters["rope_theta"] == fx["theta"] and list(c.rope_parameters["mrope_section"]) == fx["mrope"]
    assert m2.config.vision_config.window_size == fx["window"]


def expected_tensors(expected):
    """expected.safetensors' tensors: ids as I64, every float tensor as F32 and, but for pixel_values (exact f32
    values), also as F64 under NAME.f64 (what the Rust comparisons read first)."""
    exp = {}
    for k, v in expected.items():
        if v.dtype in (torch.long, torch.int64):
            exp[k] = v.to(torch.int64).contiguous()
        else:
            exp[k] = v.to(torch.float32).contiguous()
            if k != "pixel_values":
                exp[k + ".f64"] = v.to(F64).contiguous()
    return exp


def gen_one(fx, root, log):
    g = torch.Generator().manual_seed(fx["seed"])
    model, extra = build_model(fx, g)
    rng = np.random.RandomState(fx["seed"])
    H, W = fx["image"]
    frames = rng.randint(0, 256, size=(fx["n_images"], H, W, 3)).astype(np.uint8)
    instr = []
    while len(instr) < fx["instr_len"]:
        t = int(rng.randint(0, 300))
        if t not in SPECIAL:
            instr.append(t)
    a = fx["action"]
    state = rng.uniform(-1, 1, size=(a["action_dim"],)).astype(np.float32)
    seed = np.array([fx["seed"] * 7919 + 17], dtype=np.int64)
    noise = seeded_noise(int(seed[0]), (a["horizon"], a["action_dim"]))  # so `noise` and `seed` agree
    mask = np.array(fx.get("action_mask", [1.0] * a["action_dim"]), dtype=np.float32)
    assert mask.shape == (a["action_dim"],) and a["depth"] < fx["layers"]

    pv, grid, ve64, input_ids, expected, st = reference(model, extra, fx, frames, instr, log)
    act_exp, act_st = action_reference(extra, fx, expected["plan_kv"], torch.from_numpy(state).to(F64),
                                       torch.from_numpy(mask).to(F64), torch.from_numpy(noise), log)
    expected.update(act_exp)
    qexp = quant_references(model, extra, fx, frames, instr, ve64.to(torch.float32).to(F64),
                            torch.from_numpy(state).to(F64), torch.from_numpy(mask).to(F64), torch.from_numpy(noise),
                            expected, log)

    fdir = os.path.join(root, fx["name"])
    if os.path.isdir(fdir):
        shutil.rmtree(fdir)
    mdir = os.path.join(fdir, "model")
    os.makedirs(mdir)
    write_config(mdir, model, fx)
    with open(os.path.join(mdir, "ftact.json"), "w") as f:
        json.dump(ftact_json(fx), f, indent=2)
        f.write("\n")
    write_weights(mdir, checkpoint_tensors(model, extra, fx), fx["shards"])
    verify_loadable(mdir, model, fx)

    image = frames[0] if fx["n_images"] == 1 else frames
    ve32 = ve64.to(torch.float32).numpy()
    ii = np.array(instr, dtype=np.int64)
    am = {"action_mask": mask} if "action_mask" in fx else {}  # absent: ones (DESIGN §3)
    common = {"instruction_ids": ii, "state": state, "seed": seed, "noise": noise, **am}
    np_save_file({"image": np.ascontiguousarray(image), "pixel_values": pv, "image_grid_thw": grid,
                  "vision_embeds": ve32, **common}, os.path.join(fdir, "inputs.safetensors"))
    # Ready-to-use trace inputs with exactly one image source (DESIGN §3); the same expected `actions` for both
    # (trace_image's seed draws exactly trace_embeds' noise).
    np_save_file({"image": np.ascontiguousarray(image), "instruction_ids": ii, "state": state, "seed": seed, **am},
                 os.path.join(fdir, "trace_image.safetensors"))
    np_save_file({"vision_embeds": ve32, "image_grid_thw": grid, "input_ids": input_ids.numpy(), "state": state,
                  "noise": noise, **am}, os.path.join(fdir, "trace_embeds.safetensors"))

    exp = expected_tensors(expected)
    save_file(exp, os.path.join(fdir, "expected.safetensors"), metadata={"generator": (
        f"tools/reference/gen_fixtures.py (transformers {transformers.__version__}, torch {torch.__version__})")})
    save_file(qexp, os.path.join(fdir, "expected_quant.safetensors"), metadata={"generator": (
        "tools/reference/gen_fixtures.py quant_references: float64 reference with the converted weights on the "
        "f16 / q8_0 grid ({fmt}/NAME: trace_embeds inputs, {fmt}/image/NAME: trace_image inputs); q8_0_i8: the q8_0 "
        "weights with int8 activations (the input of every q8_0 linear and of the patch embedding quantized per "
        "32-block of a row, zero-padded: d = amax/127, q = rint(x/d) half to even, x -> q*d)")})
    size = sum(os.path.getsize(os.path.join(dp, f)) for dp, _, fs in os.walk(fdir) for f in fs)
    mags = " ".join(f"{k}={float(v.pow(2).mean().sqrt()):.3g}" for k, v in expected.items()
                    if v.dtype == F64 and k != "pixel_values")
    log(f"  => L={st['L']} P={st['P']} cache T={st['T']} img_tokens={st['n_tok']}x{fx['n_images']} "
        f"RMS: {mags}; wp range [{float(expected['waypoints'].min()):.3f}, {float(expected['waypoints'].max()):.3f}]"
        f"; {size / 1024:.0f} KiB")
    return size, act_st


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(REPO, "tests", "fixtures"))
    ap.add_argument("--only", nargs="*", help="fixture names to (re)generate")
    args = ap.parse_args()
    if transformers.__version__ != "5.27.0":
        print(f"warning: transformers {transformers.__version__}, fixtures are defined against 5.27.0",
              file=sys.stderr)
    torch.set_grad_enabled(False)
    set_precise(True)
    os.makedirs(args.out, exist_ok=True)
    check_generator_vectors()
    check_act_quantizer(print)
    write_q8_0_golden(args.out, print)
    total, summary = 0, []
    for fx in FIXTURES:
        if args.only and fx["name"] not in args.only:
            continue
        print(f"[{fx['name']}]")
        size, st = gen_one(fx, args.out, lambda s: print(s, flush=True))
        total += size
        a, sp = fx["action"], fx["action"]["sampler"]
        summary.append(f"  {fx['name']:<40} {sp['kind']:<11} S={sp['steps']:<2} T={sp['train_timesteps']:<4} "
                       f"{sp['prediction']:<8} {sp['beta_schedule'] if sp['kind'] != 'flow_euler' else '-':<17} "
                       f"clip={str(sp['clip_sample'])[0]} {a['norm']:<8} N={a['depth']}/{fx['layers']} "
                       f"sens kv {st['sens']['plan_kv']:.2f} state {st['sens']['state']:.2f}"
                       + (f" x0 outside [-1,1] per step {st['clipped']}" if sp['kind'] == 'ddim' else ""))
    print("\n".join(summary))
    print(f"total {total / 1024:.0f} KiB")


if __name__ == "__main__":
    main()
