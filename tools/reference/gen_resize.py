#!/usr/bin/env python3
"""Reference for the camera-frame resize (DESIGN §1.1): Pillow's Image.resize(BICUBIC) on uint8 RGB.

Frames are generated procedurally from an integer formula (`frame()` below, reproduced exactly by
tests/preprocess.rs), so only the resized outputs are stored:

    python3 tools/reference/gen_resize.py      # -> tests/fixtures/resize/expected.safetensors
    python3 tools/reference/gen_resize.py --random 300 --out /tmp/rs   # extra random sizes (not stored);
    FTACT_RESIZE_FIXTURE=/tmp/rs/expected.safetensors cargo test --release --test preprocess

The pass order is Pillow's (13.0 runs the vertical pass first in some cases, see model/src/image.rs),
so the fixture records the Pillow version in its metadata; regenerate with the pinned one.

expected.safetensors:
  cases   I64 [n, 7]  in_w, in_h, out_w, out_h, seed, sum of the input frame's bytes,
                      sum of (byte * (i % 251 + 1)) over the flat input frame (formula check)
  out_<i> U8 [out_h, out_w, 3]  PIL.Image.fromarray(frame).resize((out_w, out_h), Image.BICUBIC)
"""
import argparse
import os

import numpy as np
import PIL
from PIL import Image
from safetensors.numpy import save_file

# (in_w, in_h, out_w, out_h, seed)
CASES = [
    (640, 480, 224, 224, 1),    # 2.9x / 2.1x downscale
    (1280, 720, 224, 224, 2),   # 5.7x / 3.2x downscale
    (100, 75, 112, 112, 3),     # upscale
    (640, 480, 84, 56, 4),      # non-square model size (w 84, h 56)
    (640, 112, 112, 112, 5),    # only the width changes
    (56, 480, 56, 112, 6),      # only the height changes
    (333, 251, 84, 84, 7),      # odd sizes
    (150, 600, 112, 56, 8),     # height shrinks much more than width: Pillow 13 runs the vertical pass first
    (75, 100, 84, 56, 10),      # upscale in x, downscale in y: vertical first too
    (1920, 1080, 56, 56, 9),    # 34x / 19x downscale: the widest kernels
]


def frame(w, h, seed):
    """u8 [h, w, 3]: smooth gradient + hard-edged blocks + per-pixel hash noise, saturating at 255.

    v = min(255, (x*200//w + y*55//h) * 3 // 4 + ((x//16 + y//12 + c) % 2) * 96 + (hash & 63))
    hash (u32, wrapping): h = (x*73856093) ^ (y*19349663) ^ (c*83492791) ^ (seed*2654435761);
                          h ^= h >> 13; h *= 0x5bd1e995; h ^= h >> 15
    """
    y, x, c = np.meshgrid(np.arange(h, dtype=np.uint32), np.arange(w, dtype=np.uint32),
                          np.arange(3, dtype=np.uint32), indexing="ij")
    with np.errstate(over="ignore"):
        hs = (x * np.uint32(73856093)) ^ (y * np.uint32(19349663)) ^ (c * np.uint32(83492791)) \
            ^ np.uint32((seed * 2654435761) & 0xFFFFFFFF)
        hs ^= hs >> np.uint32(13)
        hs *= np.uint32(0x5BD1E995)
        hs ^= hs >> np.uint32(15)
    xi, yi, ci = x.astype(np.int64), y.astype(np.int64), c.astype(np.int64)
    smooth = (xi * 200 // w + yi * 55 // h) * 3 // 4
    edge = ((xi // 16 + yi // 12 + ci) % 2) * 96
    v = np.minimum(255, smooth + edge + (hs & np.uint32(63)).astype(np.int64))
    return v.astype(np.uint8)


def random_cases(n):
    rng = np.random.RandomState(12345)
    out = []
    while len(out) < n:
        iw, ih = int(rng.randint(28, 1000)), int(rng.randint(28, 800))
        ow, oh = 28 * int(rng.randint(1, 17)), 28 * int(rng.randint(1, 17))
        if max(iw, ih) <= 200 * min(iw, ih):
            out.append((iw, ih, ow, oh, 100 + len(out)))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures", "resize"))
    ap.add_argument("--random", type=int, default=0, help="write N random size pairs instead of the stored cases")
    args = ap.parse_args()
    out_dir = args.out
    os.makedirs(out_dir, exist_ok=True)
    tensors, rows = {}, []
    cases = random_cases(args.random) if args.random else CASES
    for i, (iw, ih, ow, oh, seed) in enumerate(cases):
        f = frame(iw, ih, seed)
        flat = f.reshape(-1).astype(np.int64)
        wsum = int((flat * (np.arange(flat.size, dtype=np.int64) % 251 + 1)).sum())
        r = np.asarray(Image.fromarray(f).resize((ow, oh), Image.BICUBIC))
        assert r.shape == (oh, ow, 3) and r.dtype == np.uint8
        tensors[f"out_{i}"] = np.ascontiguousarray(r)
        rows.append([iw, ih, ow, oh, seed, int(flat.sum()), wsum])
        print(f"case {i}: {iw}x{ih} -> {ow}x{oh} (seed {seed})")
    tensors["cases"] = np.array(rows, dtype=np.int64)
    path = os.path.join(out_dir, "expected.safetensors")
    save_file(tensors, path, metadata={"pillow": PIL.__version__})
    print(f"wrote {path} ({os.path.getsize(path)} bytes, Pillow {PIL.__version__})")


if __name__ == "__main__":
    main()
