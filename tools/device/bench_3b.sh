#!/usr/bin/env bash
# The issue-7 device figures in one short run: the `3b` preset in q8_0 and f16 on the wgpu backend
# next to the CPU, per stage, on whatever GPU the machine has (the adapter's name is printed).
#
#   tools/device/bench_3b.sh [OUT_DIR]        (default target/device-bench; PRESET=tiny|small to try
#                                              the script on a small preset first)
#
# Synthesizes the two models straight in their formats (5.3 GB q8_0, 9.9 GB f16; no 20 GB f32
# file), then runs `cargo bench --bench gpu_step -- MODEL_DIR` on each: the engine's step per
# stage (vision, prefill, latents, spatial, act, step) on Backend::Cpu next to Backend::Wgpu. Needs a Vulkan
# (or Metal / DX12) driver; on a CPU-only machine the wgpu rows run on llvmpipe if it is installed.
# Budget on a 16-core machine: build ~3 min, synthesis ~2 min, the two benches ~2-4 min.
set -euo pipefail
cd "$(dirname "$0")/../.."
out=${1:-target/device-bench}
preset=${PRESET:-3b}
mkdir -p "$out"
cargo build -q --release -p ftact --bin ftact
cargo bench -q -p ftact-benches --bench gpu_step --no-run
for fmt in q8_0 f16; do
    dir="$out/$preset-$fmt"
    [ -f "$dir/ftact.json" ] || ./target/release/ftact synth --preset "$preset" --dtype "$fmt" --out "$dir"
done
for fmt in q8_0 f16; do
    echo "=== $preset $fmt ==="
    # a model directory alone: the engine table (synthetic frame per camera, the template's prompt)
    FTACT_BENCH_THREADS=${FTACT_BENCH_THREADS:-$(nproc)} cargo bench -q -p ftact-benches --bench gpu_step -- "$out/$preset-$fmt" 2>&1 | grep -v XDG_RUNTIME
done
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv 2>/dev/null || true
