#!/usr/bin/env bash
# Builds ftact's fuzz targets and runs each for SECONDS on a scratch copy of its committed seed
# corpus (fuzz/corpus/<target>/ is never grown by a run), then prints per target the executions,
# libFuzzer's coverage (cov: edges, ft: features) and the corpus size reached. Exits non-zero if
# any target crashed, ran out of memory or timed out, printing the reproducer's path.
#
#   fuzz/run.sh SECONDS [TARGET...]       # CI: fuzz/run.sh 20 ; longer: fuzz/run.sh 600
#
# Targets: safetensors index config torch_zip png abi tokenizer (default: all). Needs a nightly toolchain
# and cargo-fuzz (`cargo install cargo-fuzz --locked`). Bounds: a target's process may use
# 2 GiB RSS and single mallocs up to 2 GiB, and one input may take 10 s; beyond any of them it
# is a find. Environment: FUZZ_JOBS=N runs N processes per target (libFuzzer -jobs/-workers,
# default 1); FUZZ_KEEP=1 keeps the scratch directory (corpus grown, logs) for inspection.
#
# A find: minimize it (cargo +nightly fuzz tmin TARGET PATH), commit it under
# fuzz/regressions/<target>/ and `cargo test --release --test fuzz_regressions` replays it on
# stable through the same body (fuzz/src/<target>.rs).
set -euo pipefail
cd "$(dirname "$0")"
FUZZ_DIR=$(pwd)

ALL=(safetensors index config torch_zip png abi tokenizer)
if [ $# -lt 1 ] || ! [[ "$1" =~ ^[0-9]+$ ]]; then
  sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 2
fi
SECS=$1
shift
TARGETS=("$@")
[ ${#TARGETS[@]} -gt 0 ] || TARGETS=("${ALL[@]}")
for t in "${TARGETS[@]}"; do
  [[ " ${ALL[*]} " == *" $t "* ]] || { echo "unknown target '$t' (targets: ${ALL[*]})" >&2; exit 2; }
done
JOBS=${FUZZ_JOBS:-1}

# Extra libFuzzer flags per target: dictionaries and input sizes.
flags() {
  case $1 in
    safetensors|index) echo "-dict=$FUZZ_DIR/safetensors.dict -max_len=65536" ;;
    config) echo "-dict=$FUZZ_DIR/config.dict -max_len=16384" ;;
    torch_zip) echo "-dict=$FUZZ_DIR/torch_zip.dict -max_len=131072" ;;
    png) echo "-dict=$FUZZ_DIR/png.dict -max_len=65536" ;;
    abi) echo "-max_len=4096" ;;
    tokenizer) echo "-dict=$FUZZ_DIR/tokenizer.dict -max_len=32768" ;;
  esac
}

t0=$(date +%s)
# cargo-fuzz's defaults: optimized, with debug assertions and overflow checks, AddressSanitizer.
cargo +nightly fuzz build --release --debug-assertions
echo "fuzz targets built in $(( $(date +%s) - t0 )) s"
BIN="$FUZZ_DIR/target/x86_64-unknown-linux-gnu/release"

mkdir -p "$FUZZ_DIR/scratch"
SCRATCH=$(mktemp -d "$FUZZ_DIR/scratch/run.XXXXXX")
# The bodies' scratch files (one small file or directory per process) go to tmpfs when there is one.
TMPBASE=/tmp
[ -d /dev/shm ] && [ -w /dev/shm ] && TMPBASE=/dev/shm
FILES=$(mktemp -d "$TMPBASE/ftact-fuzz.XXXXXX")
cleanup() {
  rm -rf -- "$FILES"
  if [ "${FUZZ_KEEP:-0}" = 1 ]; then echo "scratch kept: $SCRATCH"; else rm -rf -- "$SCRATCH"; fi
}
trap cleanup EXIT

failed=()
summary=()
for t in "${TARGETS[@]}"; do
  corpus="$SCRATCH/corpus/$t"
  art="$SCRATCH/artifacts/$t"
  log="$SCRATCH/$t.log"
  mkdir -p "$corpus" "$art"
  [ -d "corpus/$t" ] && cp -- corpus/"$t"/* "$corpus"/ 2>/dev/null || true
  echo "== $t: ${SECS}s, $(ls "$corpus" | wc -l) seeds"
  par=()
  [ "$JOBS" -gt 1 ] && par=(-jobs="$JOBS" -workers="$JOBS")
  set +e
  # shellcheck disable=SC2046
  (cd "$SCRATCH" && TMPDIR="$FILES" exec "$BIN/$t" "$corpus" -max_total_time="$SECS" -print_final_stats=1 \
    -rss_limit_mb=2048 -malloc_limit_mb=2048 -timeout=10 -artifact_prefix="$art/" \
    $(flags "$t") "${par[@]}") >"$log" 2>&1
  rc=$?
  set -e
  [ "$JOBS" -gt 1 ] && cat "$SCRATCH"/fuzz-*.log >>"$log" 2>/dev/null && rm -f -- "$SCRATCH"/fuzz-*.log
  execs=$(grep -h '^stat::number_of_executed_units' "$log" | awk '{s += $2} END {print s + 0}')
  last=$(grep -h -E '^#[0-9]+' "$log" | grep 'cov:' | tail -1 || true)
  cov=$(sed -n 's/.* cov: \([0-9]*\).*/\1/p' <<<"$last")
  ft=$(sed -n 's/.* ft: \([0-9]*\).*/\1/p' <<<"$last")
  size=$(ls "$corpus" | wc -l)
  bytes=$(du -sb "$corpus" | cut -f1)
  rss=$(grep -h '^stat::peak_rss_mb' "$log" | awk '{if ($2 > m) m = $2} END {print m + 0}')
  line="$t: $execs execs, cov $cov, ft $ft, corpus $size files ($bytes bytes), peak RSS ${rss} MB"
  crashes=$(ls "$art" 2>/dev/null || true)
  if [ $rc -ne 0 ] || [ -n "$crashes" ]; then
    echo "FAIL $line (libFuzzer exit $rc)"
    grep -h -E 'panicked at|ERROR: (libFuzzer|AddressSanitizer)|SUMMARY|out-of-memory|malloc\(' "$log" | head -8 || true
    for c in $crashes; do echo "  reproducer: $art/$c"; done
    echo "  log: $log"
    FUZZ_KEEP=1
    failed+=("$t")
  else
    echo "ok   $line"
  fi
  summary+=("$line")
done

echo "== fuzz summary (${SECS}s per target, total $(( $(date +%s) - t0 )) s)"
printf '  %s\n' "${summary[@]}"
# the plain closing line test harnesses read: targets without and with a find
echo "fuzz: $(( ${#TARGETS[@]} - ${#failed[@]} )) passed, ${#failed[@]} failed"
if [ ${#failed[@]} -gt 0 ]; then
  echo "fuzz finds in: ${failed[*]} (reproducers above; minimize with: cargo +nightly fuzz tmin TARGET FILE)" >&2
  exit 1
fi
