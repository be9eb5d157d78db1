#!/usr/bin/env python3
"""Tokenizer speed reference: tiktoken vs HF tokenizers on the Qwen2 vocabulary (for the Rust benchmark).

    python3 tools/reference/bench_tokenizer.py --wheel dashscope-2.0.2-py3-none-any.whl [--json]

Needs `pip install tiktoken tokenizers`, presets/qwen2-tokenizer/tokenizer.json.gz (gen_qwen2_tokenizer.py)
and tests/fixtures/tokenizer/corpus.jsonl.gz (gen_tokenizer_corpus.py). Measures, on this machine:

  corpus       every corpus text once, one string per call (tiktoken encode_ordinary of the NFC text, as the
               fixture's `ids`; HF encode(text, add_special_tokens=False), added tokens emptied, NFC inside)
  instruction  INSTRUCTION (20 words) encoded REPEAT times, one call each; reported as µs per instruction
  batch        HF encode_batch over the corpus (rayon, all cores) — labelled, not single-threaded

Single-threaded: RAYON_NUM_THREADS=1 and TOKENIZERS_PARALLELISM=false are set before tokenizers is imported
(except for the `batch` row, which is run in a child process with the default thread pool). Each timing is the
best of --rounds runs. tiktoken and HF keep per-word caches, so repeated instructions measure the warm path,
as an on-robot loop would see. The tiktoken `corpus` time includes Python's unicodedata.normalize("NFC").
"""
import argparse
import gzip
import json
import os
import platform
import subprocess
import sys
import time
import unicodedata

INSTRUCTION = "pick up the red block on the left side of the table and place it into the blue bowl gently"
REPEAT = 10000
assert len(INSTRUCTION.split()) == 20

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.join(HERE, "..", "..")


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def best(fn, rounds):
    t = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return min(t)


def load_hf(path):
    import tokenizers
    with gzip.open(path, "rt", encoding="utf-8") as f:
        obj = json.load(f)
    obj["added_tokens"] = []
    return tokenizers.Tokenizer.from_str(json.dumps(obj, ensure_ascii=False))


def batch_child(full, corpus, rounds):
    """Runs in a child process with the default rayon pool: prints seconds for encode_batch over the corpus."""
    texts = [json.loads(l)["text"] for l in gzip.open(corpus, "rt", encoding="ascii")]
    hf = load_hf(full)
    hf.encode_batch(texts, add_special_tokens=False)
    print(best(lambda: hf.encode_batch(texts, add_special_tokens=False), rounds))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--tiktoken", metavar="PATH", help="qwen.tiktoken")
    g.add_argument("--wheel", metavar="PATH", help="dashscope-*.whl")
    ap.add_argument("--full", default=os.path.join(ROOT, "presets", "qwen2-tokenizer", "tokenizer.json.gz"))
    ap.add_argument("--corpus", default=os.path.join(ROOT, "tests", "fixtures", "tokenizer", "corpus.jsonl.gz"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-batch", action="store_true", help="skip the multi-threaded HF encode_batch row")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    ap.add_argument("--batch-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.batch_child:
        batch_child(args.full, args.corpus, args.rounds)
        return
    if args.tiktoken is None and args.wheel is None:
        ap.error("give --tiktoken PATH or --wheel PATH")

    env_before = dict(os.environ)
    os.environ["RAYON_NUM_THREADS"] = "1"
    os.environ["TOKENIZERS_PARALLELISM"] = "false"
    import tiktoken
    import tokenizers
    sys.path.insert(0, HERE)
    import gen_qwen2_tokenizer as q2

    ranks = q2.load_ranks(args.tiktoken, args.wheel)
    enc = tiktoken.Encoding(name="qwen2", pat_str=q2.PATTERN, mergeable_ranks=ranks, special_tokens={})
    hf = load_hf(args.full)
    texts = [json.loads(l)["text"] for l in gzip.open(args.corpus, "rt", encoding="ascii")]
    n_bytes = sum(len(t.encode()) for t in texts)
    nfc = unicodedata.normalize

    def tk_corpus():
        for t in texts:
            enc.encode_ordinary(nfc("NFC", t))

    def hf_corpus():
        for t in texts:
            hf.encode(t, add_special_tokens=False)

    def tk_instr():
        for _ in range(REPEAT):
            enc.encode_ordinary(nfc("NFC", INSTRUCTION))

    def hf_instr():
        for _ in range(REPEAT):
            hf.encode(INSTRUCTION, add_special_tokens=False)

    tk_ids = sum(len(enc.encode_ordinary(nfc("NFC", t))) for t in texts)
    hf_ids = sum(len(hf.encode(t, add_special_tokens=False).ids) for t in texts)
    instr_ids = enc.encode_ordinary(INSTRUCTION)
    assert instr_ids == hf.encode(INSTRUCTION, add_special_tokens=False).ids

    res = {
        "machine": {"python": platform.python_version(), "cpu": cpu_model(),
                    "cpus": os.cpu_count(), "tiktoken": tiktoken.__version__, "tokenizers": tokenizers.__version__},
        "corpus": {"strings": len(texts), "utf8_bytes": n_bytes, "tiktoken_ids": tk_ids, "hf_ids": hf_ids},
        "instruction": {"text": INSTRUCTION, "words": 20, "ids": len(instr_ids), "repeat": REPEAT},
        "rounds": args.rounds,
        "results": {},
    }
    for name, fn, ntok, calls in (("tiktoken.encode_ordinary corpus", tk_corpus, tk_ids, len(texts)),
                                  ("hf.encode corpus", hf_corpus, hf_ids, len(texts)),
                                  ("tiktoken.encode_ordinary instruction", tk_instr, len(instr_ids) * REPEAT, REPEAT),
                                  ("hf.encode instruction", hf_instr, len(instr_ids) * REPEAT, REPEAT)):
        fn()  # warm caches
        s = best(fn, args.rounds)
        res["results"][name] = {"seconds": s, "tokens_per_s": ntok / s, "us_per_call": s / calls * 1e6,
                                "threads": 1}
    if not args.no_batch:
        env = {k: v for k, v in env_before.items() if k not in ("RAYON_NUM_THREADS", "TOKENIZERS_PARALLELISM")}
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--batch-child", "--full", args.full,
                              "--corpus", args.corpus, "--rounds", str(args.rounds)],
                             env=env, check=True, capture_output=True, text=True).stdout
        s = float(out.strip().splitlines()[-1])
        res["results"]["hf.encode_batch corpus (multi-threaded)"] = {
            "seconds": s, "tokens_per_s": hf_ids / s, "us_per_call": s / len(texts) * 1e6, "threads": os.cpu_count()}

    if args.json:
        print(json.dumps(res))
        return
    m = res["machine"]
    print(f"Python {m['python']}, tiktoken {m['tiktoken']}, tokenizers {m['tokenizers']}, {m['cpus']} CPUs ({m['cpu']}); "
          f"best of {args.rounds}")
    print(f"corpus: {len(texts)} strings, {n_bytes} UTF-8 bytes, {tk_ids} ids; instruction: {len(instr_ids)} ids "
          f"x {REPEAT}")
    print(f"{'':42s} {'seconds':>9s} {'Mtokens/s':>10s} {'µs/call':>9s}")
    for name, r in res["results"].items():
        print(f"{name:42s} {r['seconds']:9.4f} {r['tokens_per_s'] / 1e6:10.3f} {r['us_per_call']:9.2f}")


if __name__ == "__main__":
    main()
