#!/usr/bin/env bash
# Cross-compile ftact-kernels for aarch64 and run its tests under qemu-user (the runner and
# linker come from .cargo/config.toml). Needs gcc-aarch64-linux-gnu, qemu-user-static and
# `rustup target add aarch64-unknown-linux-gnu`. NEON variants must show up in the
# "matmul variants run:" line.
set -euo pipefail
cd "$(dirname "$0")/.."
exec cargo test --target aarch64-unknown-linux-gnu -p ftact-kernels -- --nocapture "$@"
