#!/usr/bin/env bash
# All of ftact's tests: the workspace on this machine, then the kernel tests cross-built for
# aarch64 (the Jetson target) and run under qemu. Under CI=true a missing cross toolchain fails.
set -euo pipefail
cd "$(dirname "$0")"
# formatting (rustfmt.toml), the fuzz workspace included
if cargo fmt --version >/dev/null 2>&1; then
  cargo fmt --all --check
  (cd fuzz && cargo fmt --all --check)
else
  echo "SKIPPED: cargo fmt --check (no rustfmt on this machine)" >&2
fi
cargo test --workspace --release
# which SIMD variants this machine ran against the scalar reference
cargo test --release -p ftact-kernels --test matmul all_variants_edge_shapes -- --nocapture 2>&1 | grep "variants run" || true
if command -v aarch64-linux-gnu-gcc >/dev/null && command -v qemu-aarch64-static >/dev/null \
   && rustup target list --installed 2>/dev/null | grep -q aarch64-unknown-linux-gnu; then
  kernels/test-aarch64.sh
elif [ "${CI:-}" = "true" ]; then
  echo "aarch64 cross toolchain missing (see README: .ci/deps)" >&2; exit 1
else
  echo "SKIPPED: aarch64 kernel tests (install with: sudo .ci/deps)" >&2
fi
