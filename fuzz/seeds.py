#!/usr/bin/env python3
"""Writes the committed seed corpora of ftact's fuzz targets (fuzz/corpus/<target>/).

    python3 fuzz/seeds.py          # from the repository root; deterministic, stdlib only

Seeds are small valid inputs of every shape each reader accepts (plus a few near misses), so the
mutator starts from the accepted paths: the repository's own small fixtures where they exist
(trace inputs, the q8_0 golden file, presets, fixture configs, RDT torch checkpoints) and
hand-built files for the rest. Input layouts are those of fuzz/src/<target>.rs.
"""
import json
import os
import struct
import zlib
import zipfile
import io

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "fuzz", "corpus")
FIX = os.path.join(ROOT, "tests", "fixtures")


def put(target, name, data):
    d = os.path.join(OUT, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


def read(*p):
    with open(os.path.join(ROOT, *p), "rb") as f:
        return f.read()


# ---- safetensors ---------------------------------------------------------------------------

SIZES = {"F32": 4, "F16": 2, "BF16": 2, "U8": 1, "I32": 4, "I64": 8, "F64": 8, "BOOL": 1}


def safetensors(tensors, metadata=None, pad_to=8, extra=b""):
    """tensors: [(name, dtype, shape)] -> bytes, data packed in order, header padded with spaces."""
    header, off, data = {}, 0, b""
    if metadata is not None:
        header["__metadata__"] = metadata
    for i, (name, dt, shape) in enumerate(tensors):
        n = SIZES.get(dt, 1)
        for d in shape:
            n *= d
        header[name] = {"dtype": dt, "shape": shape, "data_offsets": [off, off + n]}
        data += bytes((i * 37 + j) % 251 for j in range(n))
        off += n
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((-len(h)) % pad_to)
    return struct.pack("<Q", len(h)) + h + data + extra


def st_seeds():
    for f in ["bf16_t5_cfg4_gqa2_56sq_ddimx0", "f32_hub_cfg4_gqa2_1img", "bf16_t5_cfg5_gqa4_2img_lmhead_sharded"]:
        put("safetensors", f"trace_embeds_{f}", read("tests", "fixtures", f, "trace_embeds.safetensors"))
    put("safetensors", "q8_0_golden", read("tests", "fixtures", "quant", "q8_0_golden.safetensors"))
    put("safetensors", "empty_header", safetensors([]))
    put("safetensors", "metadata", safetensors([("w", "F32", [2, 3])], {"format": "pt"}))
    put("safetensors", "all_dtypes", safetensors([(f"t_{d}", d, [3]) for d in SIZES]))
    put("safetensors", "shapes", safetensors([("scalar", "F32", []), ("zero", "F32", [0, 4]), ("r4", "F16", [1, 2, 1, 2]), ("vec", "BF16", [5])]))
    put("safetensors", "aliases", safetensors([("model.visual.a.weight", "F32", [2]), ("model.language_model.b.weight", "F32", [2, 2])]))
    put("safetensors", "q8_blocks", safetensors([("w", "U8", [2, 34])]))
    put("safetensors", "unpadded", safetensors([("w", "I64", [2]), ("i", "I32", [2])], pad_to=1))


def index_input(index, a, b):
    return index + b"\0" + struct.pack("<I", len(a)) + a + b


def index_seeds():
    s1, s2 = "model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"
    a = [("visual.patch_embed.proj.weight", "F32", [2, 2]), ("model.visual.blocks.0.norm1.weight", "BF16", [4])]
    b = [("model.embed_tokens.weight", "F32", [3, 2]), ("model.language_model.norm.weight", "F16", [2])]
    wm = {n: s1 for n, _, _ in a}
    wm.update({n: s2 for n, _, _ in b})
    idx = json.dumps({"metadata": {"total_size": 64}, "weight_map": wm}, indent=2).encode()
    put("index", "two_shards", index_input(idx, safetensors(a), safetensors(b)))
    one = json.dumps({"weight_map": {n: s1 for n, _, _ in a}}).encode()
    put("index", "one_shard_used", index_input(one, safetensors(a), b""))
    put("index", "empty_map", index_input(b'{"weight_map":{}}', b"", b""))
    # the real sharded fixture's index, with tiny shards holding the same names
    real = read("tests", "fixtures", "bf16_t5_cfg5_gqa4_2img_lmhead_sharded", "model", "model.safetensors.index.json")
    m = json.loads(real)["weight_map"]
    ta = [(n, "F32", [1]) for n, f in sorted(m.items()) if f == s1]
    tb = [(n, "BF16", [1]) for n, f in sorted(m.items()) if f == s2]
    put("index", "fixture_names", index_input(real, safetensors(ta), safetensors(tb)))


# ---- config ----------------------------------------------------------------------------------

def config_seeds():
    for p in ["tiny", "small", "3b"]:
        put("config", f"preset_{p}", read("presets", p, "config.json") + b"\0" + read("presets", p, "ftact.json"))
    for f in sorted(os.listdir(FIX)):
        m = os.path.join(FIX, f, "model")
        if os.path.isfile(os.path.join(m, "config.json")):
            put("config", f"fixture_{f}", read(m, "config.json") + b"\0" + read(m, "ftact.json"))
    ft = json.loads(read("presets", "tiny", "ftact.json"))
    ft["quant"] = {"format": "q8_0", "source_dtype": "F32", "tensors": {"model.layers.0.mlp.up_proj.weight": [128, 64], "visual.patch_embed.proj.weight": [32, 3, 2, 14, 14]}}
    put("config", "tiny_q8_0", read("presets", "tiny", "config.json") + b"\0" + json.dumps(ft).encode())
    ft = json.loads(read("presets", "tiny", "ftact.json"))
    ft["quant"] = {"format": "f16", "source_dtype": "BF16"}
    del ft["action"]
    put("config", "tiny_f16_no_action", read("presets", "tiny", "config.json") + b"\0" + json.dumps(ft).encode())


# ---- torch zip -------------------------------------------------------------------------------

def pkl_str(s):
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def pkl_int(n):
    if 0 <= n < 256:
        return b"K" + bytes([n])
    if 0 <= n < 65536:
        return b"M" + struct.pack("<H", n)
    return b"J" + struct.pack("<i", n)


def pkl_tuple(items):
    return b"(" + b"".join(items) + b"t"


def state_dict_pickle(tensors, memo=True, proto4=False):
    """tensors: [(name, storage_class, key, numel, offset, shape)] as torch.save's pickle."""
    out = b"\x80\x02" if not proto4 else b"\x80\x04\x95" + struct.pack("<Q", 0)
    out += b"ccollections\nOrderedDict\n" + (b"q\x00" if memo else b"") + b")R" + (b"q\x01" if memo else b"")
    out += b"("
    for name, cls, key, numel, off, shape in tensors:
        stride, acc = [], 1
        for d in reversed(shape):
            stride.insert(0, acc)
            acc *= d
        pid = pkl_tuple([pkl_str("storage"), b"ctorch\n" + cls.encode() + b"\n", pkl_str(key), pkl_str("cpu"), pkl_int(numel)])
        args = pkl_tuple([pid + b"Q", pkl_int(off), pkl_tuple([pkl_int(d) for d in shape]), pkl_tuple([pkl_int(s) for s in stride]), b"\x89",
                          b"ccollections\nOrderedDict\n)R"])
        if proto4:
            out += b"\x8c" + bytes([len(name)]) + name.encode() + b"\x94"
        else:
            out += pkl_str(name)
        out += b"ctorch._utils\n_rebuild_tensor_v2\n" + args + b"R"
    out += b"u"
    # a state_dict's _metadata, set by BUILD as torch writes it
    out += b"}" + pkl_str("") + b"}" + pkl_str("version") + pkl_int(1) + b"ss" + b"b."
    return out


def torch_zip(tensors, storages, prefix="archive", proto4=False):
    buf = io.BytesIO()

    def entry(name):
        # a fixed timestamp (that of the committed seeds), so the seeds are the same on every run
        i = zipfile.ZipInfo(name, date_time=(2026, 12, 17, 20, 3, 18))
        i.external_attr = 0o600 << 16
        return i

    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        z.writestr(entry(f"{prefix}/data.pkl"), state_dict_pickle(tensors, proto4=proto4))
        z.writestr(entry(f"{prefix}/byteorder"), "little")
        for key, data in storages.items():
            z.writestr(entry(f"{prefix}/data/{key}"), data)
        z.writestr(entry(f"{prefix}/version"), "3\n")
    return buf.getvalue()


def torch_seeds():
    for f in ["torch_f32", "torch_bf16_module", "bad_global", "bad_deflate", "bad_stride"]:
        put("torch_zip", f, read("tests", "fixtures", "rdt", f, "pytorch_model.bin"))
    put("torch_zip", "one_f32", torch_zip([("w", "FloatStorage", "0", 6, 0, [2, 3])], {"0": bytes(24)}))
    put("torch_zip", "shared_storage", torch_zip(
        [("a", "HalfStorage", "0", 8, 0, [4]), ("b", "HalfStorage", "0", 8, 4, [2, 2])], {"0": bytes(16)}))
    put("torch_zip", "bf16_proto4", torch_zip([("model.x.weight", "BFloat16Storage", "7", 3, 0, [3, 1])], {"7": bytes(6)}, prefix="rdt", proto4=True))
    put("torch_zip", "empty_state_dict", torch_zip([], {}))


# ---- png -------------------------------------------------------------------------------------

def chunk(t, d):
    return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)


CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
ADAM7 = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2)]


def scanlines(w, h, color, depth, pixel, x0=0, y0=0, dx=1, dy=1):
    """Filter-0 scanlines of the sub-image (x0 + i*dx, y0 + j*dy); pixel(x, y) -> sample list."""
    bpp_bits = CHANNELS[color] * depth
    raw = b""
    for y in range(y0, h, dy):
        bits, nbits, row = 0, 0, bytearray()
        xs = range(x0, w, dx)
        if len(xs) == 0:
            continue
        for x in xs:
            for s in pixel(x, y):
                bits = (bits << depth) | (s & ((1 << depth) - 1))
                nbits += depth
                while nbits >= 8:
                    nbits -= 8
                    row.append((bits >> nbits) & 0xFF)
        if nbits:
            row.append((bits << (8 - nbits)) & 0xFF)
        raw += b"\0" + bytes(row)
    return raw


def png(w, h, color, depth, interlace=0, extra=b"", palette=None):
    maxv = (1 << depth) - 1
    pixel = lambda x, y: [((x * 7 + y * 13 + c * 5) % (maxv + 1)) for c in range(CHANNELS[color])]
    if interlace:
        raw = b"".join(scanlines(w, h, color, depth, pixel, *p) for p in ADAM7)
    else:
        raw = scanlines(w, h, color, depth, pixel)
    out = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, interlace))
    if palette is not None:
        out += chunk(b"PLTE", palette)
    out += extra + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b"")
    return out


def png_seeds():
    put("png", "rgb8_56", png(56, 56, 2, 8))
    put("png", "rgba8_9x7", png(9, 7, 6, 8))
    put("png", "gray1_13x5", png(13, 5, 0, 1))
    put("png", "gray4_3x3_adam7", png(3, 3, 0, 4, interlace=1))
    put("png", "gray16_4x4", png(4, 4, 0, 16))
    put("png", "grayalpha8_5x2", png(5, 2, 4, 8))
    put("png", "rgb16_2x2_adam7", png(2, 2, 2, 16, interlace=1))
    put("png", "rgba16_1x1", png(1, 1, 6, 16))
    pal = bytes(range(48))  # 16 entries
    put("png", "palette4_trns_7x3", png(7, 3, 3, 4, palette=pal, extra=chunk(b"tRNS", bytes([0, 128, 255]))))
    put("png", "palette8_17x9_adam7", png(17, 9, 3, 8, interlace=1, palette=bytes(range(256)) * 3))
    put("png", "gray8_trns_gama", png(6, 6, 0, 8, extra=chunk(b"gAMA", struct.pack(">I", 45455)) + chunk(b"tRNS", b"\0\x07")))


# ---- abi -------------------------------------------------------------------------------------

def abi_seeds():
    # 0x05 is the "valid" choice of every decision in fuzz/src/abi.rs (right struct sizes and
    # counts, 56x56 BGR8 frames, ordinary values): an op byte followed by 0x05s is a valid call.
    # one observation takes 235 such bytes (7 state, 7 mask and 56 noise values), an output 5
    obs, ok = b"\x05" * 235, b"\x05" * 240
    # ftact_set_instruction_ids with 5 ids (token 7): plan and step are NOT_READY without one
    ids = b"\x02\x05\x05" + b"\x01\x07\x00" * 5 + b"\x05"
    put("abi", "step", ids + b"\x05" + ok)
    put("abi", "plan_then_act", ids + b"\x03" + obs + b"\x04" + ok)
    put("abi", "act_not_ready", b"\x04" + ok)
    put("abi", "plan_step_act", ids + b"\x03" + obs + b"\x05" + ok + b"\x04" + ok)
    put("abi", "open_info", b"\x00" + ok[:60] + b"\x01\x05\x05")
    put("abi", "nulls_status", b"\x07" + ok + b"\x06\xff\xff\xff\xff")
    put("abi", "rgba_frame", ids + b"\x05" + b"\x05" + b"\x05\x05\x02" + ok)
    # ftact_set_instruction (op 8): a typical text (choice 0, TEXTS[0]) or fuzzed bytes (choice 1,
    # a count, the bytes), then the length choice (0x05: the text's) and a pointer (0x05: not NULL)
    put("abi", "text_plan_act", b"\x08\x00\x00\x05\x05" + b"\x03" + obs + b"\x04" + ok)
    put("abi", "text_bytes_step", b"\x08\x01\x0b" + b"pick it up!" + b"\x05\x05" + b"\x05" + ok)
    put("abi", "text_refused", ids + b"\x03" + obs + b"\x08\x01\x03\xff\xfe\x80\x05\x05" + b"\x08\x00\x01\x05\x05" + b"\x04" + ok)


# ---- tokenizer -------------------------------------------------------------------------------

def byte_char(b):
    """GPT-2's byte-level alphabet (model/src/tokenizer/mod.rs: byte_char)."""
    printable = lambda x: ord("!") <= x <= ord("~") or 0xA1 <= x <= 0xAC or x >= 0xAE
    if printable(b):
        return chr(b)
    return chr(256 + sum(1 for x in range(b) if not printable(x)))


def minimal_tokenizer(merges, added, nfc=True, pairs=False, ignore_merges=False):
    """A byte-level BPE tokenizer.json: the 256 bytes, `merges` ("a b" strings of byte-level
    pieces, each merged piece added to the vocabulary) and `added` tokens after them."""
    vocab = {byte_char(b): b for b in range(256)}
    ms = []
    for m in merges:
        a, b = m.split(" ")
        vocab.setdefault(a + b, len(vocab))
        ms.append([a, b] if pairs else m)
    tiny = json.loads(read("presets", "tiny", "tokenizer.json"))
    toks = [{"id": len(vocab) + i, "content": c, "single_word": False, "lstrip": False, "rstrip": False, "normalized": False,
             "special": True} for i, c in enumerate(added)]
    t = {"version": "1.0", "truncation": None, "padding": None, "added_tokens": toks,
         "normalizer": {"type": "NFC"} if nfc else None, "pre_tokenizer": tiny["pre_tokenizer"],
         "post_processor": None, "decoder": tiny["decoder"],
         "model": {"type": "BPE", "dropout": None, "unk_token": None, "continuing_subword_prefix": "", "end_of_word_suffix": "",
                   "fuse_unk": False, "byte_fallback": False, "ignore_merges": ignore_merges, "vocab": vocab, "merges": ms}}
    return json.dumps(t, ensure_ascii=False, separators=(",", ":")).encode()


TEXTS = {
    "english": "pick up the red block",
    "contractions": "I'm here, don't DROP it!! they'LL 'S \u017f's",
    "numbers": "move 12.5 cm left, then 3 cm up\r\n\r\n",
    "cjk": "\u62ff\u8d77\u7ea2\u8272\u7684\u65b9\u5757",
    "not_nfc": "cafe\u0301 cre\u0300me \u1100\u1161\u11a8 a\u0328\u0301 \u212b",
    "marks_run": "x" + "\u0301\u0316\u0300\u0327" * 8 + " q\u0307\u0323",
    "emoji": "\U0001F600\u200d\U0001F467 \u0663\u0664 \u00bd",
    "whitespace": "  \n  x   \t\u3000y \u00a0z   ",
    "specials": "<|im_start|>user\npick<|im_end|>\n<|im_start|>assistant",
    "tool_call": "<tool_call>{\"a\": 1}</tool_call> <|vision_start|><|image_pad|><|vision_end|>",
    "near_specials": "<|im_start <|im_end|| <tool_call </tool_call>>",
}


def tokenizer_seeds():
    # text only (no NUL): encoded by the tiny preset's tokenizer
    for name, t in TEXTS.items():
        put("tokenizer", f"text_{name}", t.encode())
    put("tokenizer", "text_nul_inside", b"\0a\0b\0")
    # tokenizer.json NUL text: the preset's own file, and small ones of every accepted form
    text = TEXTS["english"].encode()
    put("tokenizer", "json_tiny_preset", read("presets", "tiny", "tokenizer.json") + b"\0" + text)
    merges = ["\u0120 t", "\u0120t h", "h e", "i c", "p ic", "pic k"]
    put("tokenizer", "json_minimal", minimal_tokenizer(merges, ["<|im_start|>", "<|im_end|>"]) + b"\0" + TEXTS["specials"].encode())
    put("tokenizer", "json_pairs", minimal_tokenizer(merges, ["<tool_call>"], pairs=True) + b"\0" + TEXTS["tool_call"].encode())
    put("tokenizer", "json_ignore_merges", minimal_tokenizer(merges, [], ignore_merges=True) + b"\0" + text)
    put("tokenizer", "json_no_nfc", minimal_tokenizer(merges, ["[MASK]"], nfc=False) + b"\0" + TEXTS["not_nfc"].encode())


# ---- dictionaries (libFuzzer -dict=) ---------------------------------------------------------

def dicts():
    cfg_keys = set()
    for p in ["tiny", "3b"]:
        for f in ["config.json", "ftact.json"]:
            def walk(v):
                if isinstance(v, dict):
                    for k, x in v.items():
                        cfg_keys.add(k)
                        walk(x)
                elif isinstance(v, list):
                    for x in v:
                        walk(x)
            walk(json.loads(read("presets", p, f)))
    cfg_keys |= {"text_config", "rope_parameters", "rope_type", "quant", "tensors", "source_dtype", "q8_0", "f16", "bf16",
                 "dpmsolver++", "ddim", "flow_euler", "epsilon", "sample", "velocity", "linear", "scaled_linear", "squaredcos_cap_v2",
                 "timm_var", "rms", "gelu", "silu", "relu", "identity", "sigmoid", "mrope", "default", "head_dim", "in_channels"}
    words = [f'"\\"{k}\\""' for k in sorted(cfg_keys)] + ['"\\x00"', '"1e300"', '"-1"', '"4294967296"', '"18446744073709551615"', '"1e-300"', '"[]"', '"{}"', '"null"', '"true"']
    with open(os.path.join(ROOT, "fuzz", "config.dict"), "w") as f:
        f.write("# JSON keys and values of config.json / ftact.json (generated by fuzz/seeds.py)\n" + "\n".join(words) + "\n")
    st = ['"\\"dtype\\""', '"\\"shape\\""', '"\\"data_offsets\\""', '"\\"__metadata__\\""', '"\\"weight_map\\""', '"\\"metadata\\""',
          '"\\"total_size\\""'] + [f'"\\"{d}\\""' for d in list(SIZES) + ["Q8_0", "F8_E4M3"]] + [
          '"model-00001-of-00002.safetensors"', '"model-00002-of-00002.safetensors"', '"model.visual."', '"model.language_model."', '"18446744073709551615"']
    with open(os.path.join(ROOT, "fuzz", "safetensors.dict"), "w") as f:
        f.write("# safetensors header and shard index tokens (generated by fuzz/seeds.py)\n" + "\n".join(st) + "\n")
    tz = ['"PK\\x03\\x04"', '"PK\\x01\\x02"', '"PK\\x05\\x06"', '"PK\\x06\\x06"', '"PK\\x06\\x07"', '"data.pkl"', '"byteorder"', '"little"',
          '"archive/data/"', '"ccollections\\x0aOrderedDict\\x0a"', '"ctorch._utils\\x0a_rebuild_tensor_v2\\x0a"', '"ctorch._utils\\x0a_rebuild_parameter\\x0a"',
          '"ctorch\\x0aFloatStorage\\x0a"', '"ctorch\\x0aHalfStorage\\x0a"', '"ctorch\\x0aBFloat16Storage\\x0a"', '"Xstorage"', '"\\x80\\x02"', '"\\x95"', '"\\x93"', '"\\x94"']
    with open(os.path.join(ROOT, "fuzz", "torch_zip.dict"), "w") as f:
        f.write("# zip records, torch archive names and pickle fragments (generated by fuzz/seeds.py)\n" + "\n".join(tz) + "\n")
    pn = ['"IHDR"', '"PLTE"', '"IDAT"', '"IEND"', '"tRNS"', '"gAMA"', '"acTL"', '"fcTL"', '"fdAT"', '"iCCP"', '"zTXt"', '"iTXt"', '"sBIT"', '"cICP"', '"\\x89PNG\\x0d\\x0a\\x1a\\x0a"']
    with open(os.path.join(ROOT, "fuzz", "png.dict"), "w") as f:
        f.write("# PNG signature and chunk types (generated by fuzz/seeds.py)\n" + "\n".join(pn) + "\n")

    tk = ["version", "1.0", "truncation", "padding", "added_tokens", "normalizer", "pre_tokenizer", "post_processor", "decoder", "model",
          "type", "NFC", "NFKC", "Sequence", "pretokenizers", "Split", "pattern", "Regex", "String", "behavior", "Isolated", "invert",
          "ByteLevel", "add_prefix_space", "trim_offsets", "use_regex", "BPE", "dropout", "unk_token", "continuing_subword_prefix",
          "end_of_word_suffix", "fuse_unk", "byte_fallback", "ignore_merges", "vocab", "merges", "id", "content", "single_word",
          "lstrip", "rstrip", "normalized", "special"]
    esc = lambda b: "".join(chr(c) if 0x20 <= c < 0x7f and c not in (0x22, 0x5c) else f"\\x{c:02x}" for c in b)
    words = [f'"\\"{k}\\""' for k in tk]
    words += ['"' + esc(json.dumps(json.loads(read("presets", "tiny", "tokenizer.json"))["pre_tokenizer"]["pretokenizers"][0]["pattern"]["Regex"]).encode()) + '"']
    words += ['"' + esc(x.encode()) + '"' for x in ["<|im_start|>", "<|im_end|>", "<|endoftext|>", "<|vision_start|>", "<|image_pad|>",
              "<tool_call>", "</tool_call>", "\u0120", "\u010a", "\u0120t", "'s", "'ll", "'re", "\u017f", "\r\n", "\u0301", "\u0327",
              "\u1100", "\u1161", "\u11a8", "\u212b", "\u3000", "\u00a0", "\u200d", "\U0001F600", "\u0663", "\u62ff"]]
    words += ['"null"', '"true"', '"false"', '"[]"', '"{}"', '"4294967295"', '"18446744073709551615"', '"\\x00"']
    with open(os.path.join(ROOT, "fuzz", "tokenizer.dict"), "w") as f:
        f.write("# tokenizer.json keys and values, added tokens and text the tokenizer treats specially (generated by fuzz/seeds.py)\n"
                + "\n".join(words) + "\n")


if __name__ == "__main__":
    st_seeds()
    index_seeds()
    config_seeds()
    torch_seeds()
    png_seeds()
    abi_seeds()
    tokenizer_seeds()
    dicts()
    for t in sorted(os.listdir(OUT)):
        d = os.path.join(OUT, t)
        n = sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d))
        print(f"{t}: {len(os.listdir(d))} seeds, {n} bytes")
