#!/usr/bin/env python3
"""Trains the small demo policy of issue 15 end to end on ftact's own scenes and exports it as an ftact
model directory.

    python tools/train/train.py --out DIR [--scenes 4000] [--minutes 50] [--seed 0] [--threads 2]

The model is the exact architecture ftact runs (DESIGN §1): Hugging Face transformers'
Qwen2_5_VLForConditionalGeneration (a small Qwen2.5-VL ViT and Qwen2.5 decoder with the real 151,936-row
Qwen2 vocabulary, tied embeddings), 6 latent steps fed back as input embeddings, 5 spatial tokens and the
waypoint head, the plan K/V of the spatial tokens in the first N decoder layers, and an RDT-style action model
(tools/reference/gen_fixtures.py's `action_model`, the one the float64 fixtures check ftact against) trained
with the DDPM loss of its sampler's schedule (prediction `sample`). Loss: L1 of the waypoints (all three arm
column pairs are trained to the single-arm path, so the overlay's three paths agree) + the diffusion MSE.

Data: `ftact scene` (offline/src/scene.rs, the generator the demo draws from) writes the frames and their
ground truth; frames are resized to the model resolution with PIL's bicubic (what ftact does, DESIGN §1.1)
and patchified by transformers' Qwen2VLImageProcessorPil. Instructions are tokenized with the Qwen2
tokenizer.json the presets carry (HF tokenizers; ftact's own tokenizer gives the same ids, README "Text
instructions"). Only the embedding rows of tokens the data uses are trained; every other row is exported as
zeros (so the committed file compresses), which is said in the model's README.

Export: model.safetensors (transformers-5 names, f32), config.json (save_pretrained), ftact.json,
tokenizer.json + tokenizer_config.json; `ftact convert --weights q8_0|f16` makes a quantized copy. After
export, `ftact run` on the directory must give this process's waypoints (check_with_ftact). README.md here
has the runs so far: the waypoints do not yet learn where the named block is.
Every step runs on the CPU, one sample at a time (prompts differ in length), with gradient accumulation.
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
# The small preset's chat template around the image block (-1) and the instruction (-2)
TEMPLATE = [151644, 8948, 198, 2610, 525, 264, 10950, 17847, 13, 151645, 198, 151644, 872, 198, -1, -2, 151645,
            198, 151644, 77091, 198]
MAX_INSTR = 32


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


def load_scenes(data_dir, count, seed):
    """Runs `ftact scene` (once per data directory) and returns its records with the frames resized."""
    if not os.path.exists(os.path.join(data_dir, "scenes.jsonl")):
        subprocess.check_call([ftact_bin(), "scene", "--out", data_dir, "--seed", str(seed), "--count", str(count),
                               "--horizon", str(ACTION["horizon"]), "--action-dim", str(ACTION["action_dim"])])
    with open(os.path.join(data_dir, "scenes.jsonl")) as f:
        recs = [json.loads(line) for line in f]
    proc = Qwen2VLImageProcessorPil(do_resize=False)
    for r in recs:
        img = Image.open(os.path.join(data_dir, r["frame"])).convert("RGB").resize((IMAGE, IMAGE), Image.BICUBIC)
        out = proc(images=[np.asarray(img)], return_tensors="np")
        r["pixel_values"] = torch.from_numpy(out["pixel_values"].astype(np.float32))
        r["grid"] = torch.from_numpy(out["image_grid_thw"].astype(np.int64))
    return recs


class Policy(torch.nn.Module):
    """The trainable policy: the VLM, a small embedding table for the ids the data uses, the plan and the action
    parameters under their ftact names."""

    def __init__(self, used_ids, g):
        super().__init__()
        self.vlm = Qwen2_5_VLForConditionalGeneration(make_config()).float()
        self.used = {int(t): i for i, t in enumerate(used_ids)}
        d = TEXT["hidden"]
        self.emb = torch.nn.Embedding(len(used_ids), d)
        torch.nn.init.normal_(self.emb.weight, std=0.5)
        shapes = gf.plan_action_shapes(dict(hidden=d, heads=TEXT["heads"], kv_heads=TEXT["kv_heads"], K=PLAN["K"],
                                             wp_hidden=PLAN["wp_hidden"], action=ACTION))
        self.extra = torch.nn.ParameterDict()
        for name, shape in shapes.items():
            w = gf.draw_param(name, shape, g).float()
            if name.endswith(("q_norm.weight", "k_norm.weight")) or "norm" in name.split(".")[-2]:
                w = torch.ones(shape)  # norms start at identity for training
            self.extra[name.replace(".", "__")] = torch.nn.Parameter(w)
        # Training only, not exported: the image tokens' own frame position, read off them. Qwen2.5-VL has no
        # absolute position embedding (rotary only), so a from-scratch model would have to infer where a token
        # sits from attention patterns before it could say where a block is; this direct target makes the
        # vision tower carry it in the tokens' values, which the decoder can then copy.
        self.aux_pos = torch.nn.Linear(d, 2)

    def W(self):
        return {k.replace("__", "."): v for k, v in self.extra.items()}

    def embed(self, ids):
        return self.emb(torch.tensor([self.used[int(t)] for t in ids], dtype=torch.long))

    def plan(self, r, ids):
        """The plan of DESIGN §1 for one record: waypoints [K, 6], plan K/V [N, 2, kv_heads, K, hd] and the
        image tokens [n_tok, d] (for the auxiliary position target)."""
        vm = self.vlm.model
        lm = vm.language_model
        ve = vm.visual(r["pixel_values"], grid_thw=r["grid"]).pooler_output
        input_ids = torch.tensor(ids, dtype=torch.long)
        emb = self.embed(ids)
        img = input_ids == IMAGE_PAD
        emb = torch.where(img[:, None], torch.zeros_like(emb), emb)
        emb = emb.index_put((img.nonzero()[:, 0],), ve)
        mm = img.int()
        pos, _ = vm.get_rope_index(input_ids[None], mm_token_type_ids=mm[None], image_grid_thw=r["grid"])
        P = int(pos.max())
        cache = DynamicCache(config=lm.config)
        out = lm(inputs_embeds=emb[None], position_ids=pos, cache=cache, use_cache=True)
        z = out.last_hidden_state[0, -1]
        for m in range(PLAN["M"]):
            p = torch.full((3, 1, 1), P + 1 + m, dtype=torch.long)
            z = lm(inputs_embeds=z[None, None], position_ids=p, cache=cache, use_cache=True).last_hidden_state[0, 0]
        K = PLAN["K"]
        W = self.W()
        p = (P + 1 + PLAN["M"] + torch.arange(K)).view(1, 1, -1).expand(3, 1, -1)
        spatial = lm(inputs_embeds=W["plan.spatial_tokens"][None], position_ids=p, cache=cache,
                     use_cache=True).last_hidden_state[0]
        h = gf.act_fn(PLAN["wp_act"])(F.linear(spatial, W["plan.waypoint_head.fc1.weight"],
                                               W["plan.waypoint_head.fc1.bias"]))
        wp = torch.sigmoid(F.linear(h, W["plan.waypoint_head.fc2.weight"], W["plan.waypoint_head.fc2.bias"]))
        kv = [torch.stack([cache.layers[l].keys[0, :, -K:], cache.layers[l].values[0, :, -K:]])
              for l in range(ACTION["depth"])]
        return wp, torch.stack(kv), ve

    def aux_loss(self, r, ve):
        """L1 of the image tokens' (ve) predicted frame positions (merged-token centres, raster order)."""
        gh, gw = int(r["grid"][0, 1]) // 2, int(r["grid"][0, 2]) // 2
        ys, xs = torch.meshgrid((torch.arange(gh) + 0.5) / gh, (torch.arange(gw) + 0.5) / gw, indexing="ij")
        want = torch.stack([xs.reshape(-1), ys.reshape(-1)], 1)
        return (self.aux_pos(ve) - want).abs().mean()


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
    ap.add_argument("--data", help="scene directory (default: OUT.scenes; made by `ftact scene` if absent)")
    ap.add_argument("--scenes", type=int, default=4000)
    ap.add_argument("--eval-scenes", type=int, default=200)
    ap.add_argument("--minutes", type=float, default=50.0, help="training wall-clock budget")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--accum", type=int, default=8, help="samples per optimizer step")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--log", help="write the loss curve here (JSON lines)")
    ap.add_argument("--check", type=int, default=20, help="held-out scenes run through ftact on the export")
    args = ap.parse_args()
    if os.path.exists(args.out):
        raise SystemExit(f"{args.out} exists; give a new directory")
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    g = torch.Generator().manual_seed(args.seed)
    tok, tok_raw = load_tokenizer()
    data = args.data or args.out.rstrip("/") + ".scenes"
    recs = load_scenes(data, args.scenes + args.eval_scenes, 1_000_000 * (args.seed + 1))
    train, held = recs[:args.scenes], recs[args.scenes:]
    for r in recs:
        r["ids"] = prompt_ids(tokenize(tok, r["instruction"]), int(r["grid"][0].prod()) // 4)
    used = sorted({t for r in recs for t in r["ids"]})  # IMAGE_PAD's row is replaced, and exported as 0
    print(f"{len(train)} training scenes, {len(held)} held out; {len(used)} distinct token ids", flush=True)
    model = Policy(used, g)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.01)
    sched = gf.make_scheduler(ACTION["sampler"], f64=False)
    ac = sched.alphas_cumprod.float()
    mask = torch.ones(ACTION["action_dim"])
    t0, step, i = time.time(), 0, 0
    budget = args.minutes * 60.0
    log = open(args.log, "w") if args.log else None
    order = torch.randperm(len(train), generator=g)
    run_wp, run_act, run_pos = None, None, None
    while time.time() - t0 < budget:
        opt.zero_grad(set_to_none=True)
        lw, la, lp = 0.0, 0.0, 0.0
        for _ in range(args.accum):
            r = train[int(order[i % len(train)])]
            i += 1
            wp, kv, ve = model.plan(r, r["ids"])
            truth = torch.tensor(r["waypoints"], dtype=torch.float32)
            l_wp = (wp - truth.repeat(1, 3)).abs().mean()
            x0 = torch.tensor(r["actions"], dtype=torch.float32)
            t = int(torch.randint(0, ACTION["sampler"]["train_timesteps"], (), generator=g))
            eps = torch.randn(x0.shape, generator=g)
            xt = ac[t].sqrt() * x0 + (1 - ac[t]).sqrt() * eps
            pred = gf.action_model(model.W(), ACTION, kv, state_of(r, g), mask, xt, float(t), ACTION["ctrl_freq"])
            l_act = F.mse_loss(pred, x0)
            l_pos = model.aux_loss(r, ve)
            ((l_wp + l_act + l_pos) / args.accum).backward()
            lw += float(l_wp.detach()) / args.accum
            la += float(l_act.detach()) / args.accum
            lp += float(l_pos.detach()) / args.accum
        frac = min(1.0, (time.time() - t0) / budget)
        for pg in opt.param_groups:
            pg["lr"] = args.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        step += 1
        run_wp = lw if run_wp is None else 0.95 * run_wp + 0.05 * lw
        run_act = la if run_act is None else 0.95 * run_act + 0.05 * la
        run_pos = lp if run_pos is None else 0.95 * run_pos + 0.05 * lp
        if step % 20 == 0:
            el = time.time() - t0
            print(f"step {step} samples {i} {el / 60:.1f} min: waypoint L1 {run_wp:.4f} action MSE {run_act:.4f} "
                  f"image-token position L1 {run_pos:.4f}", flush=True)
            if log:
                log.write(json.dumps(dict(step=step, samples=i, minutes=el / 60, waypoint_l1=run_wp,
                                          action_mse=run_act, position_l1=run_pos)) + "\n")
                log.flush()
    # held-out waypoint error (mean distance of the single-arm waypoints to the ground truth, frame units)
    with torch.no_grad():
        errs = []
        for r in held:
            wp, _, _ = model.plan(r, r["ids"])
            truth = torch.tensor(r["waypoints"], dtype=torch.float32)
            errs.append(float((wp[:, :2] - truth).norm(dim=1).mean()))
    print(f"held-out waypoint error: mean {np.mean(errs):.4f}, median {np.median(errs):.4f} over {len(errs)} scenes",
          flush=True)
    export(model, used, tok_raw, args.out)
    print(f"wrote {args.out}", flush=True)
    check_with_ftact(model, held[:args.check], data, args.out)


def check_with_ftact(model, recs, data, out):
    """The exported directory in ftact (`ftact run --json`, no --state: zeros) against this process's model on
    the same frames: the waypoints agree to f32 rounding, and ftact's waypoint error is the one above."""
    worst, errs = 0.0, []
    for r in recs:
        o = subprocess.run([ftact_bin(), "run", "--model", out, "--image", os.path.join(data, r["frame"]),
                            "--instruction", r["instruction"], "--json"], check=True, capture_output=True)
        j = json.loads(o.stdout)
        got = torch.tensor(j["waypoints"], dtype=torch.float32).reshape(-1, 6)
        with torch.no_grad():
            want, _, _ = model.plan(r, r["ids"])
        worst = max(worst, float((got - want).abs().max()))
        truth = torch.tensor(r["waypoints"], dtype=torch.float32)
        errs.append(float((got[:, :2] - truth).norm(dim=1).mean()))
    print(f"ftact on the export, {len(recs)} held-out scenes: max |waypoint - PyTorch's| {worst:.2e}; "
          f"waypoint error mean {np.mean(errs):.4f}", flush=True)
    if worst > 1e-3:
        raise SystemExit(f"the export does not run as trained: ftact's waypoints differ by {worst:.2e}")


def export(model, used, tok_raw, out):
    """The model directory: transformers-5 names, f32, the unused embedding rows zero."""
    os.makedirs(out)
    tensors = {}
    for name, t in model.vlm.state_dict().items():  # (aux_pos is not part of the model)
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
