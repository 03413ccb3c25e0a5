#!/usr/bin/env bash
# `make bench-sampling`: the cost of one chunk of the DiT-sized package (hidden 512, 6 blocks, 256 condition
# tokens, K = 10, random weights: python -m abp_train.bench_model) in abp-server's per-step, hoisted and
# unrolled layouts, fp32 and int8, against PyTorch eager on the same weights and threads. Rounds alternate
# the contenders so that load on the machine hits them alike; the table is the median over rounds, with
# each contender's speed-up over PyTorch eager.
#
# Settings (environment): ROUNDS (3), BATCHES (1,16), THREADS ("1 2"), OUT (target/bench-sampling).
# The packages are built once under target/ (about 2 minutes and 700 MB; never committed).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
ROUNDS="${ROUNDS:-3}"
BATCHES="${BATCHES:-1,16}"
THREADS="${THREADS:-1 2}"
OUT="${OUT:-$ROOT/target/bench-sampling}"
PY="$ROOT/train/.venv/bin/python"
PKG="$ROOT/target/dit-bench"
INT8="$ROOT/target/dit-bench-int8"
CARGO="${CARGO:-cargo}"
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-$ROOT/.cache/onnxruntime-1.31.1/libonnxruntime.so.1.31.1}"

cd "$ROOT/train"
[ -f "$PKG/velocity.onnx" ] || "$PY" -m abp_train.bench_model --out "$PKG" --no-check
[ -f "$PKG/sample.onnx" ] || "$PY" -m abp_train.layout --package "$PKG" --unrolled-steps 10
[ -f "$INT8/sample.onnx" ] || "$PY" -m abp_train.layout --package "$PKG" --out "$INT8" --unrolled-steps 10 --precision int8
cd "$ROOT"
"$CARGO" bench -q -p abp-server --bench batch_latency --no-run
rm -rf "$OUT" && mkdir -p "$OUT"
bench() { # THREADS PACKAGE LABEL LAYOUTS JSON
  ABP_BENCH_THREADS="$1" ABP_BENCH_MODEL="$2" ABP_BENCH_LABEL="$3" ABP_BENCH_LAYOUT="$4" ABP_BENCH_JSON="$5" \
    ABP_BENCH_BATCHES="$BATCHES" ABP_BENCH_SECONDS=1 ABP_BENCH_MIN_RUNS=5 \
    "$CARGO" bench -q -p abp-server --bench batch_latency >/dev/null
}
for round in $(seq "$ROUNDS"); do
  for threads in $THREADS; do
    echo "bench-sampling: round $round/$ROUNDS, $threads thread(s)"
    bench "$threads" "$PKG" "fp32" "per-step,hoisted,unrolled" "$OUT/r$round-t$threads-fp32.json"
    bench "$threads" "$INT8" "int8" "unrolled" "$OUT/r$round-t$threads-int8.json"
    (cd train && "$PY" -m abp_train.bench_sampling eager --out "$OUT/r$round-t$threads-eager.json" \
      --threads "$threads" --batches "$BATCHES")
  done
done
cd train && "$PY" -m abp_train.bench_sampling report "$OUT"/*.json | tee "$OUT/table.md"
