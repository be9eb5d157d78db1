#!/usr/bin/env python3
"""Qwen2 byte-level BPE tokenizer files, converted from Qwen's published tiktoken vocabulary.

    pip download --no-deps dashscope            # dashscope-2.0.2-py3-none-any.whl (Apache-2.0)
    python3 tools/reference/gen_qwen2_tokenizer.py --wheel dashscope-2.0.2-py3-none-any.whl
    python3 tools/reference/gen_qwen2_tokenizer.py --tiktoken path/to/qwen.tiktoken   # same outputs

Input: `qwen.tiktoken` (151,643 lines "base64(token bytes) rank"; inside the wheel at
dashscope/resources/qwen.tiktoken), sha256-checked against QWEN_TIKTOKEN_SHA256.

Writes (deterministic: byte-identical on rerun):
  presets/qwen2-tokenizer/tokenizer.json.gz     the full tokenizer.json in the Hub's Qwen2 layout
                                                (gzip level 9, mtime 0, no file name), compact UTF-8 JSON,
                                                merges as [left, right] pairs
  presets/qwen2-tokenizer/tokenizer_config.json Qwen2.5-VL's tokenizer_config.json (see TOKENIZER_CONFIG)
  presets/tiny/tokenizer.json                   ranks 0..499 + 10 added tokens at 500..509 for the `tiny`
                                                preset (vocab_size 512, vision ids 500..504), pretty-printed
                                                ASCII JSON (\\uXXXX escapes), merges as "left right" strings
  presets/tiny/tokenizer_config.json            the same config with the tiny preset's added tokens

The conversion follows what HF transformers does for tiktoken vocabularies (TikTokenConverter): vocab keys are
the GPT-2 byte-to-unicode image of each token's bytes, ids = ranks; the merges are recovered from the ranks:
for every token of rank r with >= 2 bytes, every split point (left, right) with both halves in the vocabulary
is a merge; merges are ordered by r, ties by (rank(left), rank(right)). This is exactly the set of pairs
tiktoken's rank-based BPE can merge, so both give the same encodings (gen_tokenizer_corpus.py checks it).
The pre-tokenizer is Qwen2's split regex (PATTERN) followed by ByteLevel without its own regex; NFC normalizer.
"""
import argparse
import base64
import gzip
import hashlib
import io
import json
import os
import zipfile

QWEN_TIKTOKEN_SHA256 = "b2b1b8dfb5cc5f024bafc373121c6aba3f66f9a5a0269e243470a1de16a33186"
WHEEL_MEMBER = "dashscope/resources/qwen.tiktoken"
N_RANKS = 151643

PATTERN = r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"""

# (content, id, special) — Qwen2.5-VL's published added tokens.
ADDED_TOKENS = [
    ("<|endoftext|>", 151643, True),
    ("<|im_start|>", 151644, True),
    ("<|im_end|>", 151645, True),
    ("<|object_ref_start|>", 151646, True),
    ("<|object_ref_end|>", 151647, True),
    ("<|box_start|>", 151648, True),
    ("<|box_end|>", 151649, True),
    ("<|quad_start|>", 151650, True),
    ("<|quad_end|>", 151651, True),
    ("<|vision_start|>", 151652, True),
    ("<|vision_end|>", 151653, True),
    ("<|vision_pad|>", 151654, True),
    ("<|image_pad|>", 151655, True),
    ("<|video_pad|>", 151656, True),
    ("<tool_call>", 151657, False),
    ("</tool_call>", 151658, False),
    ("<|fim_prefix|>", 151659, False),
    ("<|fim_middle|>", 151660, False),
    ("<|fim_suffix|>", 151661, False),
    ("<|fim_pad|>", 151662, False),
    ("<|repo_name|>", 151663, False),
    ("<|file_sep|>", 151664, False),
]

# The `tiny` test preset: ranks 0..TINY_RANKS-1, added tokens remapped (config.json: vision_start_token_id 500,
# vision_end_token_id 501, vision_token_id 502, image_token_id 503, video_token_id 504; vocab_size 512).
# 500, not 490: HF tokenizers renumbers added tokens to follow the model vocabulary without a gap (with ranks
# 0..489 it loads <|vision_start|> as 490), so the ranks must fill every id below the first added token.
TINY_RANKS = 500
TINY_ADDED_TOKENS = [
    ("<|vision_start|>", 500, True),
    ("<|vision_end|>", 501, True),
    ("<|vision_pad|>", 502, True),
    ("<|image_pad|>", 503, True),
    ("<|video_pad|>", 504, True),
    ("<|im_start|>", 505, True),
    ("<|im_end|>", 506, True),
    ("<|endoftext|>", 507, True),
    ("<tool_call>", 508, False),
    ("</tool_call>", 509, False),
]

# Qwen2-VL / Qwen2.5-VL chat template (as in their tokenizer_config.json / chat_template.json).
CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n{% if message['content'] is string %}"
    "{{ message['content'] }}<|im_end|>\n{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}"
    "{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")


def bytes_to_unicode():
    """GPT-2's reversible byte -> printable code point map (list indexed by byte value)."""
    keep = list(range(ord("!"), ord("~") + 1)) + list(range(0xA1, 0xAC + 1)) + list(range(0xAE, 0xFF + 1))
    out, extra = [None] * 256, 0
    for b in range(256):
        if b in keep:
            out[b] = chr(b)
        else:
            out[b] = chr(256 + extra)
            extra += 1
    return out


BYTE_TO_CHAR = bytes_to_unicode()


def piece(token: bytes) -> str:
    return "".join(BYTE_TO_CHAR[b] for b in token)


def read_tiktoken_bytes(tiktoken_path=None, wheel_path=None) -> bytes:
    if (tiktoken_path is None) == (wheel_path is None):
        raise SystemExit("give exactly one of --tiktoken PATH or --wheel PATH")
    if wheel_path is not None:
        with zipfile.ZipFile(wheel_path) as z:
            data = z.read(WHEEL_MEMBER)
    else:
        with open(tiktoken_path, "rb") as f:
            data = f.read()
    digest = hashlib.sha256(data).hexdigest()
    if digest != QWEN_TIKTOKEN_SHA256:
        raise SystemExit(f"qwen.tiktoken sha256 {digest} != expected {QWEN_TIKTOKEN_SHA256}")
    return data


def parse_ranks(data: bytes) -> dict:
    ranks = {}
    for line in data.splitlines():
        if not line:
            continue
        tok, rank = line.split()
        ranks[base64.b64decode(tok)] = int(rank)
    assert len(ranks) == N_RANKS and sorted(ranks.values()) == list(range(N_RANKS)), "ranks are not 0..N-1"
    return ranks


def load_ranks(tiktoken_path=None, wheel_path=None) -> dict:
    """{token bytes: rank} from qwen.tiktoken (sha256-checked)."""
    return parse_ranks(read_tiktoken_bytes(tiktoken_path, wheel_path))


def add_source_args(ap):
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--tiktoken", metavar="PATH", help="qwen.tiktoken")
    g.add_argument("--wheel", metavar="PATH", help="dashscope-*.whl holding " + WHEEL_MEMBER)


def recover_merges(ranks: dict) -> list:
    """[(left bytes, right bytes)] in merge-priority order (see the module docstring)."""
    merges = []
    for token, r in sorted(ranks.items(), key=lambda kv: kv[1]):
        if len(token) < 2:
            continue
        local = []
        for i in range(1, len(token)):
            left, right = token[:i], token[i:]
            rl, rr = ranks.get(left), ranks.get(right)
            if rl is not None and rr is not None:
                local.append((rl, rr, left, right))
        local.sort()
        merges.extend((left, right) for _, _, left, right in local)
    return merges


def tokenizer_json(ranks: dict, added, merge_form: str) -> dict:
    """tokenizer.json as a dict (key order = the Hub's Qwen2 file). merge_form: "pair" or "string"."""
    merges = recover_merges(ranks)
    vocab = {piece(tok): r for tok, r in sorted(ranks.items(), key=lambda kv: kv[1])}
    assert len(vocab) == len(ranks)
    if merge_form == "pair":
        mlist = [[piece(a), piece(b)] for a, b in merges]
    else:
        mlist = [piece(a) + " " + piece(b) for a, b in merges]  # byte-level pieces never contain " "
    byte_level = {"type": "ByteLevel", "add_prefix_space": False, "trim_offsets": False, "use_regex": False}
    return {
        "version": "1.0",
        "truncation": None,
        "padding": None,
        "added_tokens": [
            {"id": i, "content": c, "single_word": False, "lstrip": False, "rstrip": False,
             "normalized": False, "special": sp}
            for c, i, sp in sorted(added, key=lambda t: t[1])
        ],
        "normalizer": {"type": "NFC"},
        "pre_tokenizer": {
            "type": "Sequence",
            "pretokenizers": [
                {"type": "Split", "pattern": {"Regex": PATTERN}, "behavior": "Isolated", "invert": False},
                dict(byte_level),
            ],
        },
        "post_processor": dict(byte_level),
        "decoder": dict(byte_level),
        "model": {
            "type": "BPE",
            "dropout": None,
            "unk_token": None,
            "continuing_subword_prefix": "",
            "end_of_word_suffix": "",
            "fuse_unk": False,
            "byte_fallback": False,
            "ignore_merges": False,
            "vocab": vocab,
            "merges": mlist,
        },
    }


def tokenizer_config(added) -> dict:
    """Qwen2.5-VL's tokenizer_config.json (keys sorted as transformers writes them)."""
    decoder = {
        str(i): {"content": c, "lstrip": False, "normalized": False, "rstrip": False, "single_word": False,
                 "special": sp}
        for c, i, sp in sorted(added, key=lambda t: t[1])
    }
    # additional_special_tokens: the special added tokens other than <|endoftext|> (its pad token), in id order
    # (for the full vocabulary this is the Hub file's list of 13).
    extra = [c for c, i, sp in sorted(added, key=lambda t: t[1]) if sp and c != "<|endoftext|>"]
    return {
        "add_bos_token": False,
        "add_prefix_space": False,
        "added_tokens_decoder": decoder,
        "additional_special_tokens": extra,
        "bos_token": None,
        "chat_template": CHAT_TEMPLATE,
        "clean_up_tokenization_spaces": False,
        "eos_token": "<|im_end|>",
        "errors": "replace",
        "model_max_length": 131072,
        "pad_token": "<|endoftext|>",
        "split_special_tokens": False,
        "tokenizer_class": "Qwen2Tokenizer",
        "unk_token": None,
    }


def gzip_bytes(data: bytes) -> bytes:
    buf = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buf, compresslevel=9, mtime=0) as g:
        g.write(data)
    return buf.getvalue()


def write(path: str, data: bytes):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(data)
    print(f"wrote {os.path.relpath(path, ROOT)} ({len(data)} bytes, sha256 {hashlib.sha256(data).hexdigest()[:16]})")


def tiny_ranks(ranks: dict) -> dict:
    out = {tok: r for tok, r in ranks.items() if r < TINY_RANKS}
    singles = {tok[0] for tok in out if len(tok) == 1}
    assert singles == set(range(256)), f"bytes missing from ranks 0..{TINY_RANKS - 1}: {sorted(set(range(256)) - singles)}"
    return out


def full_json_text(ranks: dict) -> str:
    return json.dumps(tokenizer_json(ranks, ADDED_TOKENS, "pair"), ensure_ascii=False, separators=(",", ":"))


def tiny_json_text(ranks: dict) -> str:
    return json.dumps(tokenizer_json(tiny_ranks(ranks), TINY_ADDED_TOKENS, "string"), ensure_ascii=True, indent=1) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_source_args(ap)
    ap.add_argument("--out", default=os.path.join(ROOT, "presets"), help="presets directory (default: the repo's)")
    args = ap.parse_args()
    ranks = load_ranks(args.tiktoken, args.wheel)

    full = full_json_text(ranks)
    tiny = tiny_json_text(ranks)
    full_obj, tiny_obj = json.loads(full), json.loads(tiny)
    print(f"full: {len(full_obj['model']['vocab'])} vocab, {len(full_obj['model']['merges'])} merges, "
          f"{len(full_obj['added_tokens'])} added tokens")
    print(f"tiny: {len(tiny_obj['model']['vocab'])} vocab, {len(tiny_obj['model']['merges'])} merges, "
          f"{len(tiny_obj['added_tokens'])} added tokens")
    try:  # optional: check both load in HF tokenizers
        import tokenizers
        for name, text, added in (("full", full, ADDED_TOKENS), ("tiny", tiny, TINY_ADDED_TOKENS)):
            t = tokenizers.Tokenizer.from_str(text)
            for c, i, _ in added:  # HF silently renumbers added tokens that leave a gap after the vocabulary
                assert t.token_to_id(c) == i and t.id_to_token(i) == c, f"{name}: HF loads {c} as {t.token_to_id(c)}"
            print(f"{name}: tokenizers {tokenizers.__version__} loads it, vocab size with added tokens "
                  f"{t.get_vocab_size(with_added_tokens=True)}")
    except ImportError:
        print("tokenizers not installed: load check skipped")

    cfg = lambda added: (json.dumps(tokenizer_config(added), ensure_ascii=False, indent=2) + "\n").encode()
    write(os.path.join(args.out, "qwen2-tokenizer", "tokenizer.json.gz"), gzip_bytes(full.encode()))
    write(os.path.join(args.out, "qwen2-tokenizer", "tokenizer_config.json"), cfg(ADDED_TOKENS))
    write(os.path.join(args.out, "tiny", "tokenizer.json"), tiny.encode())
    write(os.path.join(args.out, "tiny", "tokenizer_config.json"), cfg(TINY_ADDED_TOKENS))


if __name__ == "__main__":
    main()
