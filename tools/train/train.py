#!/usr/bin/env python3
"""Trains the small demo policy of issue 15 end to end on ftact's own scenes and exports it as an ftact
model directory.

    python tools/train/train.py --out DIR [--data DIR,DIR] [--scenes 30000] [--minutes 42] [--seed 0]

The model is the exact architecture ftact runs (DESIGN §1): Hugging Face transformers'
Qwen2_5_VLForConditionalGeneration (a small Qwen2.5-VL ViT and Qwen2.5 decoder with the real 151,936-row
Qwen2 vocabulary, tied embeddings), 6 latent steps fed back as input embeddings, 5 spatial tokens and the
waypoint head, the plan K/V of the spatial tokens in the first N decoder layers, and an RDT-style action model
(tools/reference/gen_fixtures.py's `action_model`, the one the float64 fixtures check ftact against) trained
with the DDPM loss of its sampler's schedule (prediction `sample`). Loss: L1 of the waypoints (all three arm
column pairs are trained to the single-arm path, so the overlay's three paths agree) + the diffusion MSE +
training-only read-outs that are not exported (Policy.aux, Policy.match, look_loss: what the image tokens
show and where and how large the blocks are, which image token holds the named block, and where the spatial
tokens look).

Data: `ftact scene` (offline/src/scene.rs, the generator the demo draws from) writes the frames and their
ground truth; frames are resized to the model resolution with PIL's bicubic (what ftact does, DESIGN §1.1)
and patchified by transformers' Qwen2VLImageProcessorPil. Instructions are tokenized with the Qwen2
tokenizer.json the presets carry (HF tokenizers; ftact's own tokenizer gives the same ids, README "Text
instructions"). Only the embedding rows of tokens the data uses are trained; every other row is exported as
zeros (so the committed file compresses), which is said in the model's README.

Export: model.safetensors (transformers-5 names, f32), config.json (save_pretrained), ftact.json,
tokenizer.json + tokenizer_config.json; `ftact convert --weights q8_0|f16` makes a quantized copy. After
export, `ftact run` on the directory must give this process's waypoints (check_with_ftact).
Every step runs on the CPU: a batch of scenes whose prompts have one length (no padding), forward and backward
through the whole plan and one action-model evaluation per scene. README.md here has the command and the runs.
"""

import argparse
import gzip
import json
import math
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from safetensors.torch import save_file

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
sys.path.insert(0, os.path.join(REPO, "tools", "reference"))
import gen_fixtures as gf  # noqa: E402  (the reference action model and its schedule)

gf.F64 = torch.float32  # the reference runs in float64; training runs its functions in float32

from tokenizers import Tokenizer  # noqa: E402
from transformers import DynamicCache  # noqa: E402
from transformers.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration  # noqa: E402
from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import Qwen2_5_VisionPatchEmbed  # noqa: E402
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil  # noqa: E402

# The real Qwen2 ids (../shared/reference/README.md)
VOCAB = 151936
BOS, EOS, IM_START, IM_END = 151643, 151645, 151644, 151645
VISION_START, VISION_END, VISION_PAD, IMAGE_PAD, VIDEO_PAD = 151652, 151653, 151654, 151655, 151656

# The small policy. Image 112x112: 8x8 patches, 16 image tokens (one window of 4x4 merged tokens).
IMAGE = 112
VISION = dict(depth=4, hidden_size=96, intermediate_size=192, num_heads=3, patch_size=14, spatial_merge_size=2,
              temporal_patch_size=2, window_size=112, fullatt_block_indexes=[3], tokens_per_second=2)
TEXT = dict(hidden=128, layers=4, heads=4, kv_heads=2, inter=256, theta=1e6, mrope=[4, 6, 6], rms_eps=1e-6)
PLAN = dict(M=6, K=5, wp_hidden=128, wp_act="gelu", wp_out="sigmoid")
ACTION = dict(hidden_size=96, depth=4, num_heads=4, horizon=16, action_dim=4, norm="rms", norm_eps=1e-6,
              ctrl_freq=25.0,
              sampler=dict(kind="dpmsolver++", steps=5, train_timesteps=1000, beta_schedule="squaredcos_cap_v2",
                           prediction="sample", clip_sample=False))
# The small preset's chat template ("You are a helpful assistant." system turn, then the user turn), with the
# instruction (-2) before the image block (-1): the image tokens then attend to the instruction, so each can tell
# in place whether it shows the named block (with the image first, only the tokens after the image could make that
# match, and the runs that tried it did not learn it; tools/train/README.md), and the prefix up to the image
# depends only on the instruction, which ftact prefills once per instruction (DESIGN §1.2).
TEMPLATE = [151644, 8948, 198, 2610, 525, 264, 10950, 17847, 13, 151645, 198, 151644, 872, 198, -2, -1, 151645,
            198, 151644, 77091, 198]
MAX_INSTR = 32
EMB_STD = 0.02  # the initial std of the embedding rows and the spatial tokens, as transformers' embed_tokens
MATCH_LAYER = 2  # the decoder layer after which the image tokens are asked whether they hold the named block
LOOK_LAYER = 2  # the decoder layer whose attention from the spatial tokens is pointed at the objects (look_loss)


def _patch_embed(self, hidden_states):
    """Qwen2_5_VisionPatchEmbed.forward as the matmul it is (a Conv3d whose kernel is its stride and covers the
    whole patch, no bias): the same function of the same weights, but the Conv3d's backward on the CPU took 7% of
    a training step and this takes a fraction of that."""
    w = self.proj.weight  # [embed_dim, C, T, P, P]
    return F.linear(hidden_states.reshape(-1, w[0].numel()).to(w.dtype), w.reshape(w.shape[0], -1))


Qwen2_5_VisionPatchEmbed.forward = _patch_embed


def ftact_bin():
    """The ftact CLI of this checkout, built if missing."""
    exe = os.path.join(REPO, "target", "release", "ftact")
    if not os.path.exists(exe):
        subprocess.check_call(["cargo", "build", "--release", "--bin", "ftact"], cwd=REPO)
    return exe


def make_config():
    t = TEXT
    text = dict(vocab_size=VOCAB, hidden_size=t["hidden"], intermediate_size=t["inter"],
                num_hidden_layers=t["layers"], num_attention_heads=t["heads"], num_key_value_heads=t["kv_heads"],
                hidden_act="silu", rms_norm_eps=t["rms_eps"], max_position_embeddings=4096,
                rope_parameters={"rope_type": "default", "rope_theta": t["theta"], "mrope_section": t["mrope"]},
                bos_token_id=BOS, eos_token_id=EOS, use_sliding_window=False, sliding_window=None,
                max_window_layers=t["layers"], attention_dropout=0.0)
    vision = dict(VISION, hidden_act="silu", in_channels=3, out_hidden_size=t["hidden"])
    cfg = Qwen2_5_VLConfig(text_config=text, vision_config=vision, image_token_id=IMAGE_PAD,
                           video_token_id=VIDEO_PAD, vision_start_token_id=VISION_START,
                           vision_end_token_id=VISION_END, vision_token_id=VISION_PAD, tie_word_embeddings=True)
    for c in (cfg, cfg.text_config, cfg.vision_config):
        c._attn_implementation = "eager"
    return cfg


def load_tokenizer():
    with gzip.open(os.path.join(REPO, "presets", "qwen2-tokenizer", "tokenizer.json.gz"), "rb") as f:
        raw = f.read()
    return Tokenizer.from_str(raw.decode("utf-8")), raw


def load_scenes(data_dirs, count, seed):
    """Runs `ftact scene` (once, when the one data directory is absent) and returns the records of every
    directory, in order, with their frames resized to the model's input (uint8 [IMAGE, IMAGE, 3])."""
    if len(data_dirs) == 1 and not os.path.exists(os.path.join(data_dirs[0], "scenes.jsonl")):
        subprocess.check_call([ftact_bin(), "scene", "--out", data_dirs[0], "--seed", str(seed), "--count",
                               str(count), "--horizon", str(ACTION["horizon"]), "--action-dim",
                               str(ACTION["action_dim"])])
    recs = []
    for d in data_dirs:
        with open(os.path.join(d, "scenes.jsonl")) as f:
            rs = [json.loads(line) for line in f]
        # the resized frames, kept beside the scenes (decoding and resizing 30,000 PNGs takes minutes)
        cache = os.path.join(d, f"resized-{IMAGE}.npy")
        if os.path.exists(cache):
            imgs = np.load(cache)
        else:
            imgs = np.stack([np.asarray(Image.open(os.path.join(d, r["frame"])).convert("RGB").resize(
                (IMAGE, IMAGE), Image.BICUBIC)) for r in rs])
            np.save(cache + ".part.npy", imgs)
            os.rename(cache + ".part.npy", cache)
        assert imgs.shape == (len(rs), IMAGE, IMAGE, 3), (cache, imgs.shape)
        for r, img in zip(rs, imgs):
            r["image"] = img
            r["path"] = os.path.join(d, r["frame"])
        recs += rs
    return recs


PROC = Qwen2VLImageProcessorPil(do_resize=False)


def pixels(rs):
    """transformers' processor on a batch of resized frames: pixel_values [B·n_patch, 1176] and grid [B, 3]."""
    out = PROC(images=[r["image"] for r in rs], return_tensors="np")
    return torch.from_numpy(out["pixel_values"].astype(np.float32)), torch.from_numpy(
        out["image_grid_thw"].astype(np.int64))


class Policy(torch.nn.Module):
    """The trainable policy: the VLM, a small embedding table for the ids the data uses, the plan and the action
    parameters under their ftact names."""

    def __init__(self, used_ids, g):
        super().__init__()
        self.vlm = Qwen2_5_VLForConditionalGeneration(make_config()).float()
        self.used = {int(t): i for i, t in enumerate(used_ids)}
        d = TEXT["hidden"]
        self.emb = torch.nn.Embedding(len(used_ids), d)
        torch.nn.init.normal_(self.emb.weight, std=EMB_STD)
        shapes = gf.plan_action_shapes(dict(hidden=d, heads=TEXT["heads"], kv_heads=TEXT["kv_heads"], K=PLAN["K"],
                                             wp_hidden=PLAN["wp_hidden"], action=ACTION))
        self.extra = torch.nn.ParameterDict()
        for name, shape in shapes.items():
            w = gf.draw_param(name, shape, g).float()
            if name.endswith(("q_norm.weight", "k_norm.weight")) or "norm" in name.split(".")[-2]:
                w = torch.ones(shape)  # norms start at identity for training
            if name == "plan.spatial_tokens":
                w = w * EMB_STD
            self.extra[name.replace(".", "__")] = torch.nn.Parameter(w)
        # Training only, not exported: a read-out of each merged image token (a 4 x 4 grid at 112 x 112) of its own
        # frame position, which of the 8 colours' blocks and the gripper have their centre in it, and where in it
        # (offsets in token units). Qwen2.5-VL has no absolute position embedding (rotary only), and the waypoint
        # loss alone says only where the path goes, summed over the scene; runs with it alone (and with the
        # position read-out alone) stayed at the average path (tools/train/README.md). These dense targets make
        # the vision tower produce tokens that say what is where, which the decoder then only has to look up.
        self.aux = torch.nn.Linear(d, 2 + 9 + 18 + 8)
        # And, training only too, a read-out of the image tokens in the decoder after MATCH_LAYER layers (they come
        # after the instruction): does this token hold the block the instruction names, and the second block of
        # "next to"? That is the match the spatial tokens then attend to.
        self.match = torch.nn.Linear(d, 2)

    def W(self):
        return {k.replace("__", "."): v for k, v in self.extra.items()}

    def plan(self, rs):
        """The plan of DESIGN §1 for a batch of records whose prompts have one length (so one set of positions
        serves them all and nothing is padded): waypoints [B, K, 6], plan K/V [B, N, 2, kv_heads, K, hd] and the
        image tokens [B, n_tok, d] and their decoder states after MATCH_LAYER layers [B, n_tok, d] (for the
        training-only read-outs)."""
        vm = self.vlm.model
        lm = vm.language_model
        B = len(rs)
        pv, grid = pixels(rs)
        ve = vm.visual(pv, grid_thw=grid).pooler_output
        input_ids = torch.tensor([r["ids"] for r in rs], dtype=torch.long)  # [B, L]
        emb = self.emb(torch.tensor([[self.used[int(t)] for t in r["ids"]] for r in rs], dtype=torch.long))
        img = input_ids == IMAGE_PAD
        emb = torch.where(img[..., None], torch.zeros_like(emb), emb)
        b_idx, t_idx = img.nonzero(as_tuple=True)
        emb = emb.index_put((b_idx, t_idx), ve)
        pos, _ = vm.get_rope_index(input_ids, mm_token_type_ids=img.int(), image_grid_thw=grid)
        P = int(pos.max())
        cache = DynamicCache(config=lm.config)
        out = lm(inputs_embeds=emb, position_ids=pos, cache=cache, use_cache=True, output_hidden_states=True)
        mid = out.hidden_states[MATCH_LAYER][img].reshape(B, -1, out.hidden_states[0].shape[-1])
        z = out.last_hidden_state[:, -1:]
        for m in range(PLAN["M"]):
            p = torch.full((3, B, 1), P + 1 + m, dtype=torch.long)
            z = lm(inputs_embeds=z, position_ids=p, cache=cache, use_cache=True).last_hidden_state
        K = PLAN["K"]
        W = self.W()
        p = (P + 1 + PLAN["M"] + torch.arange(K)).view(1, 1, -1).expand(3, B, -1)
        so = lm(inputs_embeds=W["plan.spatial_tokens"][None].expand(B, -1, -1), position_ids=p, cache=cache,
                use_cache=True, output_attentions=True)
        spatial = so.last_hidden_state
        # the spatial tokens' attention over the image tokens in LOOK_LAYER: [B, heads, K, n_tok]
        self_att = so.attentions[LOOK_LAYER][..., img[0].nonzero()[:, 0]]
        h = gf.act_fn(PLAN["wp_act"])(F.linear(spatial, W["plan.waypoint_head.fc1.weight"],
                                               W["plan.waypoint_head.fc1.bias"]))
        wp = torch.sigmoid(F.linear(h, W["plan.waypoint_head.fc2.weight"], W["plan.waypoint_head.fc2.bias"]))
        kv = torch.stack([torch.stack([cache.layers[l].keys[:, :, -K:], cache.layers[l].values[:, :, -K:]], 1)
                          for l in range(ACTION["depth"])], 1)
        return wp, kv, ve.reshape(B, -1, ve.shape[-1]), (mid, self_att)

    def aux_loss(self, ve, rs, size_weight=1.0):
        """The image tokens' (ve [B, n_tok, d]) read-out against the scene: their own position (L1), which objects
        have their centre in them (BCE over 8 colours + the gripper), where (L1 of the offsets, where present) and
        how large the blocks are (L1 of the side, 0.07..0.13 of the table mapped to 0..1, where present): a push
        ends and "next to" places by the blocks' sizes, so the image tokens must say them."""
        out = self.aux(ve)
        gh = gw = IMAGE // 28
        ys, xs = torch.meshgrid((torch.arange(gh) + 0.5) / gh, (torch.arange(gw) + 0.5) / gw, indexing="ij")
        want = torch.stack([xs.reshape(-1), ys.reshape(-1)], 1)
        l_pos = (out[..., :2] - want).abs().mean()
        pres = torch.stack([r["aux_present"] for r in rs])  # [B, n_tok, 9]
        off = torch.stack([r["aux_offset"] for r in rs])  # [B, n_tok, 9, 2]
        l_pres = F.binary_cross_entropy_with_logits(out[..., 2:11], pres)
        pred_off = torch.sigmoid(out[..., 11:29]).reshape(off.shape)
        l_off = ((pred_off - off).abs().sum(-1) * pres).sum() / pres.sum().clamp_min(1.0)
        size = torch.stack([r["aux_size"] for r in rs])  # [B, n_tok, 8]
        pred_size = torch.sigmoid(out[..., 29:37])
        l_size = ((pred_size - size).abs() * pres[..., :8]).sum() / pres[..., :8].sum().clamp_min(1.0)
        return l_pos + l_pres + l_off + size_weight * l_size


def look_loss(att, rs):
    """Training only: the spatial tokens' attention in LOOK_LAYER (att [B, heads, K, n_tok], over the image tokens)
    is asked to put its mass, head 0 on the token of the named block, head 1 on the gripper's, head 2 on the second
    block's ("next to"; the named block's otherwise): -log of the mass there. Without it the spatial tokens did
    not learn to look anywhere in particular (tools/train/README.md)."""
    want = torch.zeros(att.shape[0], 3, att.shape[-1])
    for i, r in enumerate(rs):
        p = r["aux_present"]
        want[i, 0] = p[:, COLOR_NAMES.index(r["target"])]
        want[i, 1] = p[:, 8]
        want[i, 2] = p[:, COLOR_NAMES.index(r["other"] if r["other"] is not None else r["target"])]
    mass = (att[:, :3] * want[:, :, None, :]).sum(-1)  # [B, 3, K]
    return -torch.log(mass + 1e-4).mean()


def match_loss(model, mid, rs):
    """BCE of the decoder's image tokens' (mid [B, n_tok, d], after MATCH_LAYER layers) match read-out against the tokens holding the named
    block's centre and the other block's ("next to"; none otherwise)."""
    want = torch.zeros(len(rs), (IMAGE // 28) ** 2, 2)
    for i, r in enumerate(rs):
        want[i, :, 0] = r["aux_present"][:, COLOR_NAMES.index(r["target"])]
        if r["other"] is not None:
            want[i, :, 1] = r["aux_present"][:, COLOR_NAMES.index(r["other"])]
    return F.binary_cross_entropy_with_logits(model.match(mid), want)


KINDS = ["pick", "move_to", "push_left", "push_right", "next_to"]  # scenes.jsonl's "kind"
COLOR_NAMES = ["red", "green", "blue", "yellow", "orange", "purple", "white", "black"]  # offline/src/scene.rs COLORS


def aux_targets(r):
    """Per merged image token: presence [n_tok, 9] of each colour's block centre and the gripper's (index 8), the
    offsets [n_tok, 9, 2] of those centres inside the token (0..1), and the sizes [n_tok, 8] of those blocks (the
    side, offline/src/scene.rs's 0.07..0.13 of the table, mapped to 0..1)."""
    g = IMAGE // 28
    pres = torch.zeros(g * g, 9)
    off = torch.zeros(g * g, 9, 2)
    size = torch.zeros(g * g, 8)
    if any("size" not in b for b in r["blocks"]):
        raise SystemExit(f"scene {r['seed']}: the blocks have no size; write the scenes with this checkout's "
                         "`ftact scene`")
    objs = [(COLOR_NAMES.index(b["color"]), b["xy"], b["size"]) for b in r["blocks"]] + [(8, r["gripper"], None)]
    for k, (x, y), side in objs:
        cx, cy = min(max(x, 0.0), 0.999999) * g, min(max(y, 0.0), 0.999999) * g
        t = int(cy) * g + int(cx)
        pres[t, k] = 1.0
        off[t, k] = torch.tensor([cx - int(cx), cy - int(cy)])
        if side is not None:
            size[t, k] = (side - 0.07) / 0.06
    return pres, off, size


def tokenize(tok, text):
    ids = tok.encode(text, add_special_tokens=False).ids
    assert 1 <= len(ids) <= MAX_INSTR, (text, ids)
    return ids


def prompt_ids(instr_ids, n_tok):
    ids = []
    for t in TEMPLATE:
        if t == -1:
            ids += [VISION_START] + [IMAGE_PAD] * n_tok + [VISION_END]
        elif t == -2:
            ids += list(instr_ids)
        else:
            ids.append(t)
    return ids


def state_of(r, g):
    """The robot state the action model is conditioned on: the gripper's frame position, height 0 and the gripper
    open (as the scene starts), or zeros (what `ftact run` passes without --state) for a quarter of the samples."""
    if torch.rand((), generator=g) < 0.25:
        return torch.zeros(ACTION["action_dim"])
    s = torch.zeros(ACTION["action_dim"])
    s[0], s[1], s[3] = r["gripper"][0], r["gripper"][1], 1.0
    return s


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="the model directory to write (must not exist)")
    ap.add_argument("--data", help="scene directories, comma-separated, read in order (default: OUT.scenes, made "
                    "by `ftact scene` if absent)")
    ap.add_argument("--scenes", type=int, default=4000)
    ap.add_argument("--eval-scenes", type=int, default=200)
    ap.add_argument("--minutes", type=float, default=50.0, help="training wall-clock budget")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=32, help="samples per optimizer step (one prompt length)")
    ap.add_argument("--aux", type=float, default=1.0, help="weight of the image tokens' read-out loss")
    ap.add_argument("--size-weight", type=float, default=1.0, help="weight of the blocks' size in the image tokens' "
                    "read-out (0: the read-out of the first stage of the committed model, trained before it had one)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--warmup", type=int, default=50, help="steps of linear learning-rate warm-up")
    ap.add_argument("--kv-grad", type=float, default=0.1, help="scale of the action loss's gradient into the VLM")
    ap.add_argument("--log", help="write the loss curve here (JSON lines)")
    ap.add_argument("--init", help="start from this exported f32 directory (a second stage; the training-only "
                    "read-outs start afresh)")
    ap.add_argument("--check", type=int, default=20, help="held-out scenes run through ftact on the export")
    ap.add_argument("--final-weight", type=float, default=1.0, help="weight of the last waypoint in the waypoint "
                    "loss (the others 1, normalised to a mean of 1): where the task ends is what eval judges")
    ap.add_argument("--head-warmup", type=int, default=0, help="steps at the start in which the training-only "
                    "read-outs learn from detached features (with --init they start afresh, and their first "
                    "gradients would otherwise push the trained image tokens around)")
    ap.add_argument("--kind-weight", default="", help="how often a task kind is drawn relative to its share of the "
                    "data, e.g. next_to=2,push_left=1.5 (others 1)")
    ap.add_argument("--weights-from", type=float, default=0.0, help="the minute of training from which "
                    "--final-weight and --kind-weight apply (before it: 1 and the data's own shares); one run "
                    "can then find the blocks on the plain mix first and weight the hard kinds after, without "
                    "a second stage's restart")
    ap.add_argument("--ema", type=float, default=0.0, help="export an exponential moving average of the weights "
                    "with this decay (e.g. 0.998; 0: the last weights), warmed up as min(decay, (1+t)/(10+t))")
    ap.add_argument("--raw-out", help="with --ema, also write the last (not averaged) weights here")
    args = ap.parse_args()
    for d in filter(None, [args.out, args.raw_out]):
        if os.path.exists(d):
            raise SystemExit(f"{d} exists; give a new directory")
    if not 0.0 <= args.ema < 1.0:
        raise SystemExit(f"--ema {args.ema}: expected a decay in [0, 1)")
    if args.raw_out and not args.ema:
        raise SystemExit("--raw-out is for --ema runs")
    if args.raw_out and os.path.abspath(args.raw_out) == os.path.abspath(args.out):
        raise SystemExit(f"--raw-out {args.raw_out} is --out; give another directory")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    g = torch.Generator().manual_seed(args.seed)
    tok, tok_raw = load_tokenizer()
    data = (args.data or args.out.rstrip("/") + ".scenes").split(",")
    recs = load_scenes(data, args.scenes + args.eval_scenes, 1_000_000 * (args.seed + 1))
    if len(recs) < args.scenes + args.eval_scenes:
        raise SystemExit(f"{len(recs)} scenes in {data}, fewer than --scenes + --eval-scenes")
    train, held = recs[:args.scenes], recs[args.scenes:args.scenes + args.eval_scenes]
    for r in recs:
        r["ids"] = prompt_ids(tokenize(tok, r["instruction"]), (IMAGE // 28) ** 2)
        r["aux_present"], r["aux_offset"], r["aux_size"] = aux_targets(r)
    used = sorted({t for r in recs for t in r["ids"]})  # IMAGE_PAD's row is replaced, and exported as 0
    print(f"{len(train)} training scenes, {len(held)} held out; {len(used)} distinct token ids", flush=True)
    model = Policy(used, g)
    if args.init:
        load_export(model, used, args.init)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.01)
    sched = gf.make_scheduler(ACTION["sampler"], f64=False)
    ac = sched.alphas_cumprod.float()
    mask = torch.ones(ACTION["action_dim"])
    # Batches of one prompt length: instructions of a task kind tokenize to a few lengths, so each length has
    # hundreds of scenes; a batch is drawn from one length with probability proportional to its count.
    # --kind-weight draws some kinds more often: a scene's weight is its kind's, a length's the sum of its scenes'.
    kind_w = {}
    for kv_ in filter(None, args.kind_weight.split(",")):
        k, _, v = kv_.partition("=")
        if k not in KINDS or not v:
            raise SystemExit(f"--kind-weight {kv_!r}: expected KIND=W with KIND one of {', '.join(KINDS)}")
        kind_w[k] = float(v)
    buckets = {}
    for j, r in enumerate(train):
        buckets.setdefault(len(r["ids"]), []).append(j)
    lengths = sorted(buckets)
    def mix(kw, final):
        """(per length: f32 [scenes] draw weights; f32 [lengths] a length's weight; f32 [1, K, 1] waypoint weights)"""
        sw = {n: torch.tensor([kw.get(train[j]["kind"], 1.0) for j in buckets[n]]) for n in lengths}
        lw = torch.tensor([float(sw[n].sum()) for n in lengths], dtype=torch.float)
        ww = torch.ones(PLAN["K"])
        ww[-1] = final
        return sw, lw, (ww / ww.mean()).view(1, -1, 1)
    plain, weighted = mix({}, 1.0), mix(kind_w, args.final_weight)
    print("prompt lengths: " + ", ".join(f"{n}: {len(buckets[n])}" for n in lengths), flush=True)
    ema = [p.detach().clone() for p in params] if args.ema else None
    live = [p.detach() for p in params]  # views of the parameters' storage: they follow every opt.step()
    act = torch.func.vmap(lambda kv, st, x, t: gf.action_model(model.W(), ACTION, kv, st, mask, x, t,
                                                             ACTION["ctrl_freq"]))
    t0, step, i = time.time(), 0, 0
    budget = args.minutes * 60.0
    log = open(args.log, "w") if args.log else None
    run_wp, run_act, run_pos = None, None, None
    while time.time() - t0 < budget:
        opt.zero_grad(set_to_none=True)
        scene_w, weights, wp_w = weighted if time.time() - t0 >= args.weights_from * 60.0 else plain
        n = lengths[int(torch.multinomial(weights, 1, generator=g))]
        pool = buckets[n]
        pick = torch.multinomial(scene_w[n], args.batch, replacement=True, generator=g)
        rs = [train[pool[int(k)]] for k in pick]
        i += len(rs)
        wp, kv, ve, (mid, att) = model.plan(rs)
        truth = torch.tensor([r["waypoints"] for r in rs], dtype=torch.float32)  # [B, K, 2]
        l_wp = ((wp - truth.repeat(1, 1, 3)).abs() * wp_w).mean()
        x0 = torch.tensor([r["actions"] for r in rs], dtype=torch.float32)  # [B, H, A]
        t = torch.randint(0, ACTION["sampler"]["train_timesteps"], (len(rs),), generator=g)
        eps = torch.randn(x0.shape, generator=g)
        a_t = ac[t].view(-1, 1, 1)
        xt = a_t.sqrt() * x0 + (1 - a_t).sqrt() * eps
        states = torch.stack([state_of(r, g) for r in rs])
        # the action loss reaches the VLM through the plan K/V scaled by --kv-grad: its gradient (random t, random
        # noise) is large and noisy, and at full weight it swamped the waypoint loss's in the decoder
        kv_a = kv * args.kv_grad + kv.detach() * (1.0 - args.kv_grad)
        pred = act(kv_a, states, xt, t.float())
        l_act = F.mse_loss(pred, x0)
        if step < args.head_warmup:
            ve, mid = ve.detach(), mid.detach()
        l_pos = model.aux_loss(ve, rs, args.size_weight) + match_loss(model, mid, rs) + 0.2 * look_loss(att, rs)
        (l_wp + l_act + args.aux * l_pos).backward()
        lw, la, lp = float(l_wp.detach()), float(l_act.detach()), float(l_pos.detach())
        frac = min(1.0, (time.time() - t0) / budget)
        warm = min(1.0, step / max(args.warmup, 1))
        for pg in opt.param_groups:
            pg["lr"] = args.lr * warm * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if ema is not None:
            with torch.no_grad():
                torch._foreach_lerp_(ema, live, 1.0 - min(args.ema, (1 + step) / (10 + step)))
        step += 1
        run_wp = lw if run_wp is None else 0.95 * run_wp + 0.05 * lw
        run_act = la if run_act is None else 0.95 * run_act + 0.05 * la
        run_pos = lp if run_pos is None else 0.95 * run_pos + 0.05 * lp
        if step % 20 == 0:
            el = time.time() - t0
            print(f"step {step} samples {i} {el / 60:.1f} min: waypoint L1 {run_wp:.4f} action MSE {run_act:.4f} "
                  f"image-token read-out {run_pos:.4f}", flush=True)
            if log:
                log.write(json.dumps(dict(step=step, samples=i, minutes=el / 60, waypoint_l1=run_wp,
                                          action_mse=run_act, readout=run_pos)) + "\n")
                log.flush()
    if ema is not None:
        if args.raw_out:
            export(model, used, tok_raw, args.raw_out)
            print(f"wrote {args.raw_out} (the last weights)", flush=True)
        with torch.no_grad():
            for p, e in zip(params, ema):
                p.copy_(e)
        print(f"the weights are now their moving average (decay {args.ema})", flush=True)
    # held-out waypoint error (mean distance of the single-arm waypoints to the ground truth, frame units)
    with torch.no_grad():
        errs = []
        for r in held:
            wp = model.plan([r])[0][0]
            truth = torch.tensor(r["waypoints"], dtype=torch.float32)
            errs.append(float((wp[:, :2] - truth).norm(dim=1).mean()))
    print(f"held-out waypoint error: mean {np.mean(errs):.4f}, median {np.median(errs):.4f} over {len(errs)} scenes",
          flush=True)
    export(model, used, tok_raw, args.out)
    print(f"wrote {args.out}", flush=True)
    check_with_ftact(model, held[:args.check], args.out)


def check_with_ftact(model, recs, out):
    """The exported directory in ftact (`ftact run --json`, no --state: zeros) against this process's model on
    the same frames: the waypoints agree to f32 rounding, and ftact's waypoint error is the one above."""
    worst, errs = 0.0, []
    for r in recs:
        o = subprocess.run([ftact_bin(), "run", "--model", out, "--image", r["path"],
                            "--instruction", r["instruction"], "--json"], check=True, capture_output=True)
        j = json.loads(o.stdout)
        got = torch.tensor(j["waypoints"], dtype=torch.float32).reshape(-1, 6)
        with torch.no_grad():
            want = model.plan([r])[0][0]
        worst = max(worst, float((got - want).abs().max()))
        truth = torch.tensor(r["waypoints"], dtype=torch.float32)
        errs.append(float((got[:, :2] - truth).norm(dim=1).mean()))
    print(f"ftact on the export, {len(recs)} held-out scenes: max |waypoint - PyTorch's| {worst:.2e}; "
          f"waypoint error mean {np.mean(errs):.4f}", flush=True)
    if worst > 1e-3:
        raise SystemExit(f"the export does not run as trained: ftact's waypoints differ by {worst:.2e}")


def load_export(model, used, d):
    """The weights of an exported directory (export below) into `model`: the VLM, the used embedding rows, the
    plan and action parameters."""
    from safetensors.torch import load_file
    t = load_file(os.path.join(d, "model.safetensors"))
    sd = model.vlm.state_dict()
    vlm = {k: v for k, v in t.items() if k in sd}
    vlm["lm_head.weight"] = vlm["model.language_model.embed_tokens.weight"]
    model.vlm.load_state_dict(vlm, strict=True)
    with torch.no_grad():
        model.emb.weight.copy_(vlm["model.language_model.embed_tokens.weight"][torch.tensor(used, dtype=torch.long)])
        for name, p in model.W().items():
            p.copy_(t[name])
    print(f"started from {d}", flush=True)


def export(model, used, tok_raw, out):
    """The model directory: transformers-5 names, f32, the unused embedding rows zero."""
    os.makedirs(out)
    tensors = {}
    for name, t in model.vlm.state_dict().items():  # (aux is not part of the model)
        if name == "lm_head.weight":
            continue
        tensors[name] = t.detach().float().contiguous()
    full = torch.zeros(VOCAB, TEXT["hidden"])
    full[torch.tensor(used, dtype=torch.long)] = model.emb.weight.detach().float()
    full[IMAGE_PAD] = 0.0
    tensors["model.language_model.embed_tokens.weight"] = full
    for name, t in model.W().items():
        tensors[name] = t.detach().float().contiguous()
    save_file(dict(sorted(tensors.items())), os.path.join(out, "model.safetensors"), metadata={"format": "pt"})
    cfg = Qwen2_5_VLConfig.from_dict(model.vlm.config.to_dict())
    cfg.architectures = ["Qwen2_5_VLForConditionalGeneration"]
    cfg.save_pretrained(out)
    fj = {
        "format": "ftact/1",
        "image": {"height": IMAGE, "width": IMAGE},
        "prompt": {"template": TEMPLATE, "max_instruction_tokens": MAX_INSTR},
        "plan": {"latent_steps": PLAN["M"], "spatial_tokens": PLAN["K"], "bridge_token_ids": [],
                 "waypoint_head": {"hidden": PLAN["wp_hidden"], "activation": PLAN["wp_act"],
                                   "output": PLAN["wp_out"]}},
        "action": ACTION,
    }
    with open(os.path.join(out, "ftact.json"), "w") as f:
        json.dump(fj, f, indent=2)
        f.write("\n")
    with open(os.path.join(out, "tokenizer.json"), "wb") as f:
        f.write(tok_raw)
    shutil.copy(os.path.join(REPO, "presets", "qwen2-tokenizer", "tokenizer_config.json"), out)


if __name__ == "__main__":
    main()
