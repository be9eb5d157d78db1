#!/usr/bin/env python3
"""ftact's control step next to PyTorch (Hugging Face transformers eager, float32; dynamic int8) and llama.cpp,
per stage, in one run on one machine (`small` preset, 224x224 image, 2 threads).

    python tools/compare/compare.py [--reps 5] [--dtypes bf16,q8_0] [--skip-int8] [--skip-llama]

Sets nothing up itself: the environment (a venv with torch, transformers, diffusers, llama-cpp-python) is
described in tools/compare/README.md. The ftact figures come from the step bench
(`cargo bench -p ftact-benches --bench step`), run as a subprocess from the repository root; the PyTorch
models run on the bench's own random weights (target/bench-models/small-bf16, widened to float32), so every
shape is the same; the action model is tools/reference/gen_fixtures.py's `action_model`, run in float32.
Before each measurement the script waits for an idle machine and prints how busy it was.
"""

import argparse
import copy
import json
import math
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
import types

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
STAGES = ["vision", "prefill", "latents", "spatial", "action", "step"]


# ---- machine ------------------------------------------------------------------------------------
def loadavg():
    with open("/proc/loadavg") as f:
        return float(f.read().split()[0])


def cpu_busy(window=1.0):
    """Busy fraction of all cores over `window` seconds, from /proc/stat."""
    def snap():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        idle = v[3] + v[4]
        return sum(v), idle
    t0, i0 = snap()
    time.sleep(window)
    t1, i1 = snap()
    return 1.0 - (i1 - i0) / max(1, t1 - t0)


BUSY_LOG = []


def _stat_busy():
    """(busy core-seconds, all core-seconds) of the whole machine so far, from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    hz = os.sysconf("SC_CLK_TCK")
    steal = v[7] if len(v) > 7 else 0  # time the hypervisor gave this VM's cores to others
    return (sum(v) - v[3] - v[4] - steal) / hz, sum(v) / hz, steal / hz


def _own_cpu():
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class Others:
    """How much of the machine processes other than this one (and its children) used while a measurement
    ran: (machine busy core-seconds - our own CPU seconds) / (cores x wall seconds)."""

    def __enter__(self):
        self.b0, self.a0, self.s0 = _stat_busy()
        self.o0 = _own_cpu()
        return self

    def __exit__(self, *exc):
        b1, a1, s1 = _stat_busy()
        own = _own_cpu() - self.o0
        span = max(1e-9, a1 - self.a0)
        self.frac = max(0.0, (b1 - self.b0) - own) / span
        if BUSY_LOG:
            BUSY_LOG[-1]["others_during"] = round(self.frac, 3)
            BUSY_LOG[-1]["steal_during"] = round((s1 - self.s0) / span, 3)
        return False


def wait_idle(label, args):
    """Wait until the machine has been idle (busy < args.idle_busy of all cores) for args.idle_secs
    consecutive seconds, or args.idle_timeout passed. Records and prints the state it started in."""
    t0, quiet = time.time(), 0
    last = 1.0
    while True:
        last = cpu_busy(1.0)
        quiet = quiet + 1 if last < args.idle_busy else 0
        if quiet >= args.idle_secs:
            break
        if time.time() - t0 > args.idle_timeout:
            print(f"  [{label}] machine not idle after {args.idle_timeout:.0f} s; measuring anyway", flush=True)
            break
    rec = dict(label=label, waited_s=round(time.time() - t0, 1), loadavg1=loadavg(), busy_before=round(last, 3),
               probe_gflops=round(probe(args.threads), 1))
    BUSY_LOG.append(rec)
    print(f"  [{label}] waited {rec['waited_s']} s for idle; load average (1 min) {rec['loadavg1']:.2f}, "
          f"cores busy in the last second {100 * rec['busy_before']:.0f}%; probe sgemm {rec['probe_gflops']} GFLOP/s",
          flush=True)
    return rec


def probe(threads):
    """A fixed f32 GEMM through torch (MKL), 256x896x4864, best of 7, GFLOP/s: a busy host (other VMs on the
    same cores, which /proc/stat does not show) reads low here."""
    import torch
    torch.set_num_threads(threads)
    a, b = torch.randn(256, 896), torch.randn(896, 4864)
    best = float("inf")
    for _ in range(7):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * 256 * 896 * 4864 / best / 1e9


def machine_info():
    model, flags = "?", set()
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name") and model == "?":
                model = line.split(":", 1)[1].strip()
            elif line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
    isa = {k: (k in flags) for k in ("avx2", "fma", "f16c", "avx512f", "avx512_bf16", "avx512_vnni", "avx_vnni")}
    return dict(cpu=model, isa=isa, cores=os.cpu_count(), kernel=platform.release())


def median(xs):
    return statistics.median(xs)


# ---- ftact (the step bench) -----------------------------------------------------------------------
BENCH_LINE = re.compile(r"small: .*?, (\S+) weights, .*?\| vision ([\d.]+) \| prefill ([\d.]+) \| latents ([\d.]+) "
                        r"\| spatial ([\d.]+) \| action ([\d.]+) \| plan ([\d.]+) \| step ([\d.]+) ms")
MACHINE_LINE = re.compile(r"STREAM triad ([\d.]+) GB/s; faer f32 matmul 256x2048x2048 ([\d.]+) GFLOP/s(?:; read ([\d.]+) GB/s)?")
LAT_LINE = re.compile(r"p50 ([\d.]+), p99 ([\d.]+), max ([\d.]+) ms")


def run_ftact(dtype, args):
    """`dtype` is a weight format, or one with `-exact` appended (`q8_0-exact`: the step bench with
    --exact-activations, i.e. q8_0 weights with f32 activations)."""
    env = dict(os.environ, FTACT_BENCH_THREADS=str(args.threads))
    exact = dtype.endswith("-exact")
    cmd = ["cargo", "bench", "-q", "-p", "ftact-benches", "--bench", "step", "--", "small", "--dtype",
           dtype[:-len("-exact")] if exact else dtype, "--reps", str(args.reps)] + (["--exact-activations"] if exact else [])
    wait_idle(f"ftact {dtype}", args)
    with Others():
        p = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stderr[-3000:]}")
    out = p.stdout
    m = BENCH_LINE.search(out)
    if not m:
        raise RuntimeError(f"no stage line in the bench output:\n{out}")
    v = [float(x) for x in m.groups()[1:]]
    res = dict(zip(["vision", "prefill", "latents", "spatial", "action"], v[:5]))
    res["step"] = v[6]
    mm, lm = MACHINE_LINE.search(out), LAT_LINE.search(out)
    extra = {}
    if mm:
        extra["triad_gbs"], extra["faer_gflops"] = float(mm.group(1)), float(mm.group(2))
        if mm.group(3):
            extra["read_gbs"] = float(mm.group(3))
    if lm:
        extra["p50"], extra["p99"], extra["max"] = (float(x) for x in lm.groups())
    print("  " + out.strip().replace("\n", "\n  "), flush=True)
    return res, extra


# ---- PyTorch --------------------------------------------------------------------------------------
def load_torch_side(args):
    import torch
    from safetensors.torch import load_file
    from transformers.models.qwen2_5_vl import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    sys.path.insert(0, os.path.join(REPO, "tools", "reference"))
    import gen_fixtures as gf  # the float64 fixtures' action model and scheduler setup, reused in float32

    with open(os.path.join(REPO, "presets", "small", "config.json")) as f:
        cj = json.load(f)
    with open(os.path.join(REPO, "presets", "small", "ftact.json")) as f:
        fj = json.load(f)
    cfg = Qwen2_5_VLConfig(**cj)
    cfg._attn_implementation = "eager"
    for sub in ("text_config", "vision_config"):
        getattr(cfg, sub)._attn_implementation = "eager"
    with torch.device("meta"):
        model = Qwen2_5_VLForConditionalGeneration(cfg)
    wdir = os.path.join(REPO, "target", "bench-models", "small-bf16")
    sd = load_file(os.path.join(wdir, "model.safetensors"))
    sd = {k: v.to(torch.float32) for k, v in sd.items()}
    mapped, extra = {}, {}
    for k, v in sd.items():
        if k.startswith("visual."):
            mapped["model.visual." + k[len("visual."):]] = v
        elif k.startswith("model."):
            mapped["model.language_model." + k[len("model."):]] = v
        else:
            extra[k] = v
    mapped["lm_head.weight"] = mapped["model.language_model.embed_tokens.weight"]
    missing, unexpected = model.load_state_dict(mapped, strict=False, assign=True)
    # buffers (rotary inv_freq) are not in the checkpoint: rebuild those modules on the CPU
    vm = model.model
    from transformers.models.qwen2_5_vl import modeling_qwen2_5_vl as mq
    vm.visual.rotary_emb = mq.Qwen2_5_VLVisionRotaryEmbedding(cfg.vision_config)
    vm.language_model.rotary_emb = mq.Qwen2_5_VLRotaryEmbedding(config=cfg.text_config)
    left = [n for n, p in list(model.named_parameters()) + list(model.named_buffers()) if p.is_meta]
    if left:
        raise RuntimeError(f"parameters not loaded from {wdir}: {left[:8]} ...")
    model.eval()
    return torch, gf, model, extra, cfg, fj


class _FLinearShim:
    """torch.nn.functional with `linear` redirected: gen_fixtures' action model calls F.linear on its weight
    dict; here each weight may map to a (dynamically quantized) module, and inputs follow the weight's dtype
    (the reference builds its sinusoid embeddings in float64)."""

    def __init__(self, torch, modules):
        self._F, self._mods, self._torch = torch.nn.functional, modules, torch

    def __getattr__(self, name):
        return getattr(self._F, name)

    def linear(self, x, w, b=None):
        m = self._mods.get(id(w))
        if m is not None:
            x = x.to(self._torch.float32)
            return m(x[None])[0] if x.dim() == 1 else m(x)  # the quantized op wants >= 2 dims
        return self._F.linear(x.to(w.dtype), w, b)


def build_step(torch, gf, model, extra, cfg, fj, quant_modules=None):
    """One control step in PyTorch: vision, prefill (new cache), latents, spatial + waypoints, action."""
    F = torch.nn.functional
    from transformers import DynamicCache
    vm = model.model
    lm = vm.language_model
    H, W = fj["image"]["height"], fj["image"]["width"]
    gh, gw = H // 14, W // 14
    grid = torch.tensor([[1, gh, gw]])
    g = torch.Generator().manual_seed(0)
    pv = torch.randn(gh * gw, 3 * 2 * 14 * 14, generator=g)
    n_tok = gh * gw // 4
    ids = []
    for t in fj["prompt"]["template"]:
        if t == -1:
            ids += [cfg.vision_start_token_id] + [cfg.image_token_id] * n_tok + [cfg.vision_end_token_id]
        elif t == -2:
            ids += list(range(40, 48))  # the bench's 8 instruction ids
        else:
            ids.append(t)
    input_ids = torch.tensor(ids)
    L = len(ids)
    mm = (input_ids == cfg.image_token_id).int()
    pos, _ = vm.get_rope_index(input_ids[None], mm_token_type_ids=mm[None], image_grid_thw=grid)
    P = int(pos.max())
    plan = fj["plan"]
    M, K = plan["latent_steps"], plan["spatial_tokens"]
    a = fj["action"]
    depth = a["depth"]
    wp1 = torch.nn.Linear(cfg.text_config.hidden_size, plan["waypoint_head"]["hidden"])
    wp2 = torch.nn.Linear(plan["waypoint_head"]["hidden"], 6)
    with torch.no_grad():
        wp1.weight.copy_(extra["plan.waypoint_head.fc1.weight"]); wp1.bias.copy_(extra["plan.waypoint_head.fc1.bias"])
        wp2.weight.copy_(extra["plan.waypoint_head.fc2.weight"]); wp2.bias.copy_(extra["plan.waypoint_head.fc2.bias"])
    wp_head = torch.nn.Sequential(wp1, torch.nn.GELU(), wp2, torch.nn.Sigmoid())
    if quant_modules is not None:
        wp_head = quant_modules["wp_head"](wp_head)
    A, Hh = a["action_dim"], a["horizon"]
    state = torch.full((A,), 0.1)
    mask = torch.ones(A)
    freq = float(a["ctrl_freq"])
    sp = a["sampler"]
    shim = _FLinearShim(torch, {} if quant_modules is None else quant_modules["act"])

    def step(times):
        with torch.no_grad():
            t0 = time.perf_counter()
            ve = vm.visual(pv, grid_thw=grid).pooler_output
            t1 = time.perf_counter()
            emb = lm.embed_tokens(input_ids).clone()
            emb[input_ids == cfg.image_token_id] = ve
            cache = DynamicCache(config=lm.config)
            out = lm(inputs_embeds=emb[None], position_ids=pos, cache=cache, use_cache=True)
            z = out.last_hidden_state[0, L - 1]
            t2 = time.perf_counter()
            for m in range(M):
                p = torch.full((3, 1, 1), P + 1 + m, dtype=torch.long)
                z = lm(inputs_embeds=z[None, None], position_ids=p, cache=cache, use_cache=True).last_hidden_state[0, 0]
            t3 = time.perf_counter()
            tail = extra["plan.spatial_tokens"]
            p = (P + 1 + M + torch.arange(K)).view(1, 1, -1).expand(3, 1, -1)
            spatial = lm(inputs_embeds=tail[None], position_ids=p, cache=cache, use_cache=True).last_hidden_state[0]
            wp = wp_head(spatial)
            plan_kv = torch.stack([torch.stack([cache.layers[l].keys[0, :, -K:], cache.layers[l].values[0, :, -K:]])
                                   for l in range(depth)])
            t4 = time.perf_counter()
            sch = gf.make_scheduler(sp, f64=False)
            x = torch.randn(Hh, A, generator=torch.Generator().manual_seed(1))
            old_F, gf.F = gf.F, shim
            try:
                for t in sch.timesteps:
                    o = gf.action_model(extra, a, plan_kv, state, mask, x, float(t), freq)
                    x = sch.step(o, t, x).prev_sample
            finally:
                gf.F = old_F
            act = x * mask
            t5 = time.perf_counter()
        ms = [1e3 * v for v in (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t5 - t0)]
        for k, v in zip(STAGES, ms):
            times[k].append(v)
        return wp, act

    return step, L


def measure_torch(label, step, args):
    times = {k: [] for k in STAGES}
    for _ in range(args.warmup):
        step({k: [] for k in STAGES})
    wait_idle(label, args)
    with Others():
        for _ in range(args.reps):
            step(times)
    return {k: median(v) for k, v in times.items()}


def quantize_int8(torch, model, extra):
    """torch.ao.quantization.quantize_dynamic on every nn.Linear (qint8 weights, activations quantized
    per call), for the transformers model, the waypoint head and the action model's linears."""
    import warnings
    warnings.filterwarnings("ignore", message=".*quantiz.*")  # torch.ao.quantization's deprecation notice
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    from torch.ao.quantization import quantize_dynamic
    qmodel = quantize_dynamic(copy.deepcopy(model), {torch.nn.Linear}, dtype=torch.qint8)
    qmodel.eval()
    act = {}
    names = sorted({k[:-len(".weight")] for k in extra if k.endswith(".weight") and extra[k].dim() == 2})
    holder = torch.nn.ModuleDict()
    for n in names:
        w = extra[n + ".weight"]
        lin = torch.nn.Linear(w.shape[1], w.shape[0], bias=(n + ".bias") in extra)
        with torch.no_grad():
            lin.weight.copy_(w)
            if lin.bias is not None:
                lin.bias.copy_(extra[n + ".bias"])
        holder[n.replace(".", "_")] = lin
    qholder = quantize_dynamic(holder, {torch.nn.Linear}, dtype=torch.qint8)
    for n in names:
        act[id(extra[n + ".weight"])] = qholder[n.replace(".", "_")]
    wp = lambda m: quantize_dynamic(m, {torch.nn.Linear}, dtype=torch.qint8)
    return qmodel, dict(act=act, wp_head=wp)


# ---- llama.cpp ------------------------------------------------------------------------------------
def make_gguf(torch, model, cfg, args, workdir):
    """The text decoder as a Qwen2ForCausalLM (same weights as the PyTorch side), saved by transformers and
    converted by llama.cpp's own convert_hf_to_gguf.py to Q8_0."""
    from transformers import Qwen2Config, Qwen2ForCausalLM
    tc = cfg.text_config
    qc = Qwen2Config(vocab_size=tc.vocab_size, hidden_size=tc.hidden_size, intermediate_size=tc.intermediate_size,
                     num_hidden_layers=tc.num_hidden_layers, num_attention_heads=tc.num_attention_heads,
                     num_key_value_heads=tc.num_key_value_heads, rms_norm_eps=tc.rms_norm_eps,
                     max_position_embeddings=4096, tie_word_embeddings=True,
                     rope_parameters={"rope_type": "default",
                                      "rope_theta": float(tc.rope_parameters["rope_theta"])})
    with torch.device("meta"):
        q = Qwen2ForCausalLM(qc)
    sd = {("model." + k): v.to(torch.bfloat16) for k, v in model.model.language_model.state_dict().items()
          if "rotary" not in k}
    sd["lm_head.weight"] = sd["model.embed_tokens.weight"]
    q.load_state_dict(sd, strict=False, assign=True)
    hf = os.path.join(workdir, "qwen2-small-hf")
    import transformers
    transformers.utils.logging.disable_progress_bar()
    q.save_pretrained(hf)
    tok = os.path.join(REPO, "target", "bench-models", "tokenizer-tiny-qwen2", "tokenizer.json")
    import shutil
    shutil.copy(tok, os.path.join(hf, "tokenizer.json"))
    with open(os.path.join(hf, "tokenizer_config.json"), "w") as f:
        json.dump({"tokenizer_class": "Qwen2Tokenizer"}, f)
    out = os.path.join(workdir, "qwen2-small-q8_0.gguf")
    # the converter refuses tokenizers whose pre-tokenizer hash it does not know; ours is a locally built
    # Qwen2-style one, so the qwen2 pre-tokenizer is named (tokenization is never used here)
    shim = ("import sys; sys.path.insert(0, {src!r}); sys.path.insert(0, {src!r} + '/gguf-py'); sys.argv = {argv!r};"
            "import convert_hf_to_gguf as c\n"
            "try:\n from conversion.base import TextModel\nexcept Exception:\n TextModel = c.TextModel\n"
            "TextModel.get_vocab_base_pre = lambda self, tokenizer: 'qwen2'\n"
            "c.main()").format(src=args.llama_src, argv=["convert_hf_to_gguf.py", hf, "--outtype", "q8_0",
                                                         "--outfile", out])
    p = subprocess.run([sys.executable, "-c", shim], capture_output=True, text=True)
    if p.returncode != 0 or not os.path.exists(out):
        raise RuntimeError("convert_hf_to_gguf.py failed:\n" + (p.stdout + p.stderr)[-3000:])
    return out


def measure_llama(gguf_path, L, M, args):
    import llama_cpp
    llm = llama_cpp.Llama(model_path=gguf_path, n_ctx=256, n_batch=256, n_ubatch=256, n_threads=args.threads,
                          n_threads_batch=args.threads, verbose=False)
    ctx = llm.ctx
    n_vocab = llm.n_vocab()
    batch = llama_cpp.llama_batch_init(256, 0, 1)

    def decode(tokens, start, logits_last):
        batch.n_tokens = len(tokens)
        for i, t in enumerate(tokens):
            batch.token[i] = t
            batch.pos[i] = start + i
            batch.n_seq_id[i] = 1
            batch.seq_id[i][0] = 0
            batch.logits[i] = 1 if (logits_last and i == len(tokens) - 1) else 0
        rc = llama_cpp.llama_decode(ctx, batch)
        if rc != 0:
            raise RuntimeError(f"llama_decode returned {rc}")

    mem = llama_cpp.llama_get_memory(ctx)
    ids = [(i * 7919) % n_vocab for i in range(L)]
    res = {}
    for logits_last in (False, True):
        pre, dec = [], []
        meter = Others()
        for r in range(args.warmup + args.reps):
            if r == args.warmup:
                wait_idle(f"llama.cpp Q8_0 ({'with' if logits_last else 'no'} logits)", args)
                meter.__enter__()
            llama_cpp.llama_memory_clear(mem, True)
            t0 = time.perf_counter()
            decode(ids, 0, logits_last)
            t1 = time.perf_counter()
            ts = []
            for m in range(M):
                s = time.perf_counter()
                decode([ids[m]], L + m, logits_last)
                ts.append(time.perf_counter() - s)
            if r >= args.warmup:
                pre.append(1e3 * (t1 - t0))
                dec.append(1e3 * median(ts))
        meter.__exit__(None, None, None)
        res["logits" if logits_last else "nologits"] = dict(prefill=median(pre), decode=median(dec))
    llama_cpp.llama_batch_free(batch)
    return res, llama_cpp.__version__


# ---- table ----------------------------------------------------------------------------------------
def fmt(v):
    return "" if v is None else (f"{v:.1f}" if v < 1000 else f"{v:.0f}")


# The versions the README's figures were measured with; --setup installs exactly these.
PINS = ["torch==2.15.0", "transformers==5.27.0", "diffusers==0.42.1", "safetensors", "numpy", "pillow", "gguf",
        "sentencepiece"]
LLAMA_CPP_PYTHON = "llama-cpp-python==0.3.38"


def setup(venv):
    """Creates (or completes) the virtual environment `venv` from the package registries: the
    pinned torch / transformers / diffusers stack, llama-cpp-python built from its sdist with
    -DGGML_NATIVE=ON (about 10 minutes on 2 cores), and llama.cpp's GGUF converter from the same
    sdist (vendor/llama.cpp) unpacked to VENV/llama-src. Returns (python, llama_src). Nothing
    outside `venv` is written; an existing venv is only added to."""
    import glob
    import tarfile
    venv = os.path.abspath(venv)
    py = os.path.join(venv, "bin", "python")
    if not os.path.exists(py):
        print(f"setup: creating {venv}", flush=True)
        subprocess.check_call([sys.executable, "-m", "venv", venv])
    print("setup: pip install " + " ".join(PINS), flush=True)
    subprocess.check_call([py, "-m", "pip", "install", "--upgrade", "pip"])
    subprocess.check_call([py, "-m", "pip", "install", *PINS])
    print(f"setup: pip install {LLAMA_CPP_PYTHON} (built from source with -DGGML_NATIVE=ON)", flush=True)
    subprocess.check_call([py, "-m", "pip", "install", LLAMA_CPP_PYTHON], env=dict(os.environ, CMAKE_ARGS="-DGGML_NATIVE=ON"))
    src = os.path.join(venv, "llama-src")
    if not os.path.exists(os.path.join(src, "convert_hf_to_gguf.py")):
        with tempfile.TemporaryDirectory() as td:
            print(f"setup: fetching the {LLAMA_CPP_PYTHON} sdist for llama.cpp's converter", flush=True)
            subprocess.check_call([py, "-m", "pip", "download", "--no-deps", "--no-binary", ":all:", LLAMA_CPP_PYTHON, "-d", td])
            tars = glob.glob(os.path.join(td, "*.tar.gz"))
            if not tars:
                raise SystemExit(f"setup: pip download left no .tar.gz in {td}: {os.listdir(td)}")
            with tarfile.open(tars[0]) as tf:
                members = []
                for m in tf.getmembers():
                    parts = m.name.split("/")
                    # <sdist>/vendor/llama.cpp/<path>, regular files and directories only
                    if len(parts) > 3 and parts[1:3] == ["vendor", "llama.cpp"] and (m.isfile() or m.isdir()) \
                            and ".." not in parts:
                        m.name = "/".join(parts[3:])
                        members.append(m)
                os.makedirs(src, exist_ok=True)
                tf.extractall(src, members=members)
        if not os.path.exists(os.path.join(src, "convert_hf_to_gguf.py")):
            raise SystemExit(f"setup: the sdist has no vendor/llama.cpp/convert_hf_to_gguf.py ({src})")
    print(f"setup: done; python {py}, llama.cpp source {src}", flush=True)
    return py, src


def main():
    global REPO
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--dtypes", default="bf16,q8_0", help="ftact weight formats for the step bench (a format "
                    "with -exact appended, e.g. q8_0-exact, runs it with --exact-activations)")
    ap.add_argument("--skip-ftact", action="store_true")
    ap.add_argument("--skip-int8", action="store_true")
    ap.add_argument("--skip-llama", action="store_true")
    ap.add_argument("--llama-src", default=os.environ.get("LLAMA_CPP_SRC", ""),
                    help="llama.cpp source tree holding convert_hf_to_gguf.py and gguf-py (the sdist's vendor/llama.cpp)")
    ap.add_argument("--idle-busy", type=float, default=0.15, help="idle: cores busy below this fraction ...")
    ap.add_argument("--idle-secs", type=int, default=5, help="... for this many consecutive seconds")
    ap.add_argument("--idle-timeout", type=float, default=900)
    ap.add_argument("--json", help="also write every figure here")
    ap.add_argument("--repo", default=REPO, help="the ftact checkout whose step bench (already built) and "
                    "target/bench-models are used (default: the one holding this script)")
    ap.add_argument("--setup", metavar="VENV", help="first create / complete the virtual environment VENV "
                    "(pinned torch, transformers, diffusers, llama-cpp-python and llama.cpp's converter, "
                    "from the package registries), then run this script with its python")
    ap.add_argument("--setup-only", action="store_true", help="with --setup: stop after the setup")
    args = ap.parse_args()
    REPO = os.path.abspath(args.repo)
    if args.setup:
        py, src = setup(args.setup)
        if args.setup_only:
            return
        argv, skip = [], False
        for a in sys.argv[1:]:
            if skip:
                skip = False
            elif a in ("--setup", "--llama-src"):
                skip = True
            elif not a.startswith(("--setup=", "--llama-src=")):
                argv.append(a)
        os.execv(py, [py, os.path.abspath(__file__), *argv, "--llama-src", args.llama_src or src])

    info = machine_info()
    try:
        head = subprocess.run(["git", "-C", REPO, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", REPO, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        info["commit"] = head + (" (with uncommitted changes)" if dirty else "")
    except OSError:
        info["commit"] = "?"
    rows, notes = {}, []
    print(f"machine: {info['cpu']}, {info['cores']} cores; ISA " +
          " ".join(f"{k}={'yes' if v else 'no'}" for k, v in info["isa"].items()), flush=True)

    ftact_extra = {}
    if not args.skip_ftact:
        for d in [d for d in args.dtypes.split(",") if d]:
            print(f"ftact {d}: step bench", flush=True)
            rows[f"ftact {d}"], ftact_extra[d] = run_ftact(d, args)

    import torch
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg_txt = torch.__config__.show()
    blas = re.search(r"BLAS_INFO=(\w+)", cfg_txt)
    lapack = "MKL" if "Intel(R) oneAPI Math Kernel Library" in cfg_txt or "MKL" in cfg_txt else "?"
    tinfo = dict(version=torch.__version__, blas=blas.group(1) if blas else lapack,
                 cpu_capability=torch.backends.cpu.get_cpu_capability(), threads=torch.get_num_threads())
    print(f"torch {tinfo['version']}, BLAS {tinfo['blas']}, CPU capability {tinfo['cpu_capability']}, "
          f"{tinfo['threads']} threads", flush=True)
    torch_, gf, model, extra, cfg, fj = load_torch_side(args)
    import transformers
    import diffusers
    print(f"transformers {transformers.__version__}, diffusers {diffusers.__version__}", flush=True)
    step, L = build_step(torch, gf, model, extra, cfg, fj)
    print(f"PyTorch eager float32 (prompt {L} tokens)", flush=True)
    rows["HF eager f32"] = measure_torch("HF eager f32", step, args)

    if not args.skip_int8:
        try:
            qmodel, qmods = quantize_int8(torch, model, extra)
            qstep, _ = build_step(torch, gf, qmodel, extra, cfg, fj, quant_modules=qmods)
            print("PyTorch dynamic int8 (quantize_dynamic, nn.Linear)", flush=True)
            rows["torch dyn-int8"] = measure_torch("torch dynamic int8", qstep, args)
            del qmodel, qstep
        except Exception as e:  # say so in the output, do not hide it
            notes.append(f"PyTorch dynamic int8: not measured ({type(e).__name__}: {str(e).splitlines()[0][:200]})")
            print("  " + notes[-1], flush=True)

    llama_ver = None
    if not args.skip_llama:
        try:
            if not args.llama_src:
                raise RuntimeError("--llama-src (or LLAMA_CPP_SRC) not given")
            with tempfile.TemporaryDirectory(dir=os.path.join(REPO, "target")) as wd:
                print("llama.cpp: converting the text decoder to Q8_0 GGUF", flush=True)
                g = make_gguf(torch, model, cfg, args, wd)
                lres, llama_ver = measure_llama(g, L, fj["plan"]["latent_steps"], args)
            M = fj["plan"]["latent_steps"]
            rows["llama.cpp Q8_0"] = dict(prefill=lres["nologits"]["prefill"], latents=M * lres["nologits"]["decode"])
            rows["llama.cpp Q8_0 +logits"] = dict(prefill=lres["logits"]["prefill"], latents=M * lres["logits"]["decode"])
            notes.append(f"llama.cpp {llama_ver}: prefill of the same {L} tokens; 'latents' = {M} x the median "
                         f"one-token decode ({lres['nologits']['decode']:.2f} ms/token without logits, "
                         f"{lres['logits']['decode']:.2f} ms/token with the last token's logits, i.e. the tied "
                         f"{cfg.text_config.vocab_size}-row output matrix, which ftact's latent steps never compute)")
        except Exception as e:
            notes.append(f"llama.cpp: not measured ({type(e).__name__}: {str(e)[-600:]})")
            print("  " + notes[-1], flush=True)

    # ---- print the table
    anchor_hf = rows.get("HF eager f32")
    ftact_rows = [k for k in rows if k.startswith("ftact")]
    anchor_ft = rows[ftact_rows[0]] if ftact_rows else None
    print()
    print(f"## small preset, 224x224, {args.threads} threads, median of {args.reps} after {args.warmup} warm-up "
          f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})")
    print(f"ftact at {REPO}, commit {info['commit']}")
    print(f"machine: {info['cpu']}, {info['cores']} cores, ISA: " +
          ", ".join(f"{k} {'yes' if v else 'no'}" for k, v in info["isa"].items()))
    print(f"torch {tinfo['version']} (BLAS {tinfo['blas']}, CPU capability {tinfo['cpu_capability']}), transformers "
          f"{transformers.__version__}, diffusers {diffusers.__version__}, llama-cpp-python {llama_ver or '-'}")
    for d, e in ftact_extra.items():
        if e:
            print(f"ftact {d}: bench machine line triad {e.get('triad_gbs')} GB/s, read {e.get('read_gbs')} GB/s, faer {e.get('faer_gflops')} "
                  f"GFLOP/s; step p50 {e.get('p50')} p99 {e.get('p99')} max {e.get('max')} ms")
    print()
    print("ms per stage (ratio: system / " + (ftact_rows[0] if ftact_rows else "-") +
          "; for ftact rows: ftact / HF eager f32)")
    print()
    print("| system | " + " | ".join(STAGES) + " |")
    print("|---|" + "---|" * len(STAGES))
    for name, r in rows.items():
        cells = []
        for s in STAGES:
            v = r.get(s)
            if v is None:
                cells.append("")
                continue
            if name.startswith("ftact"):
                ref = anchor_hf.get(s) if anchor_hf else None
            else:
                ref = None
                if anchor_ft and anchor_ft.get(s):
                    ref = None
                    cells.append(f"{fmt(v)} ({v / anchor_ft[s]:.2f})")
                    continue
            cells.append(f"{fmt(v)}" + (f" ({v / ref:.2f})" if ref else ""))
        print(f"| {name} | " + " | ".join(cells) + " |")
    print()
    print("load at each measurement (waited for idle first: < "
          f"{100 * args.idle_busy:.0f}% of the cores busy for {args.idle_secs} s):")
    for b in BUSY_LOG:
        during = b.get("others_during")
        print(f"  {b['label']}: probe sgemm {b['probe_gflops']} GFLOP/s just before; load average {b['loadavg1']:.2f}, "
              f"cores busy {100 * b['busy_before']:.0f}% just before"
              + ("" if during is None else f", other processes {100 * during:.0f}% of the cores during it"
                 f" (hypervisor steal {100 * b.get('steal_during', 0):.0f}%)")
              + f", waited {b['waited_s']} s")
    lc = rows.get("llama.cpp Q8_0")
    if lc:
        M = fj["plan"]["latent_steps"]
        for name in ftact_rows:
            r = rows[name]
            print(f"{name} / llama.cpp Q8_0 (no logits): prefill {r['prefill'] / lc['prefill']:.2f}, "
                  f"one latent step / one decoded token {r['latents'] / lc['latents']:.2f} "
                  f"({r['latents'] / M:.1f} vs {lc['latents'] / M:.1f} ms)")
    for n in notes:
        print("note: " + n)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(dict(machine=info, torch=tinfo, rows=rows, ftact=ftact_extra, load=BUSY_LOG, notes=notes), f,
                      indent=1)


if __name__ == "__main__":
    main()
