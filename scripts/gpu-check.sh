#!/usr/bin/env bash
# scripts/gpu-check.sh: on a machine with an NVIDIA GPU, the batch-latency table of the DiT-sized package
# (python -m abp_train.bench_model) on the CPU, CUDA and TensorRT execution providers, for each graph layout
# (per-step, hoisted, unrolled: the unrolled graph keeps the sample on the device for all K steps) in fp32
# and fp16, printed in the README's format. Without a GPU it says so in one line and exits 1.
#
# It installs the CUDA build of ONNX Runtime (the onnxruntime-gpu wheel with its CUDA and cuDNN wheels, and
# TensorRT's) into .cache/gpu-venv, so it needs PyPI. Settings (environment): BATCHES (1,4,16,64),
# SECONDS_PER_CELL (2), OUT (target/gpu-check).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L 2>/dev/null | grep -q '^GPU '; then
    echo "gpu-check: no NVIDIA GPU on this machine (nvidia-smi finds none): nothing measured" >&2
    exit 1
fi
BATCHES="${BATCHES:-1,4,16,64}"
SECONDS_PER_CELL="${SECONDS_PER_CELL:-2}"
OUT="${OUT:-$ROOT/target/gpu-check}"
PY="$ROOT/train/.venv/bin/python"
GPU_VENV="$ROOT/.cache/gpu-venv"
PKG="$ROOT/target/dit-bench"
FP16="$ROOT/target/dit-bench-fp16"
CARGO="${CARGO:-cargo}"
cd "$ROOT"
nvidia-smi -L
make -s venv-torch ort
if [[ ! -f "$GPU_VENV/.ok" ]]; then
    python3 -m venv "$GPU_VENV"
    "$GPU_VENV/bin/pip" install --quiet "onnxruntime-gpu[cuda,cudnn]==1.31.1" tensorrt-cu12
    touch "$GPU_VENV/.ok"
fi
SITE="$("$GPU_VENV/bin/python" -c 'import site; print(site.getsitepackages()[0])')"
export ORT_DYLIB_PATH="$(ls "$SITE"/onnxruntime/capi/libonnxruntime.so.* | head -n 1)"
# The CUDA, cuDNN and TensorRT libraries of the wheels, for the providers ONNX Runtime loads.
LD_LIBRARY_PATH="$(find "$SITE/nvidia" "$SITE/tensorrt_libs" -name 'lib*.so*' -printf '%h\n' 2>/dev/null | sort -u | paste -sd:)${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
export LD_LIBRARY_PATH
(cd train && { [[ -f "$PKG/velocity.onnx" ]] || "$PY" -m abp_train.bench_model --out "$PKG" --no-check; }
 [[ -f "$PKG/sample.onnx" ]] || "$PY" -m abp_train.layout --package "$PKG" --unrolled-steps 10
 [[ -f "$FP16/sample.onnx" ]] || "$PY" -m abp_train.layout --package "$PKG" --out "$FP16" --unrolled-steps 10 --precision fp16 --no-check)
"$CARGO" bench -q -p abp-server --bench batch_latency --no-run
mkdir -p "$OUT"
status=0
for device in cpu cuda tensorrt; do
    for precision in fp32 fp16; do
        [[ "$device" == cpu && "$precision" == fp16 ]] && continue
        pkg="$PKG"
        [[ "$precision" == fp16 ]] && pkg="$FP16"
        echo "gpu-check: $device $precision" >&2
        if ! ABP_BENCH_DEVICE="$device" ABP_BENCH_MODEL="$pkg" ABP_BENCH_LABEL="$device $precision" \
            ABP_BENCH_LAYOUT=per-step,hoisted,unrolled ABP_BENCH_BATCHES="$BATCHES" \
            ABP_BENCH_SECONDS="$SECONDS_PER_CELL" ABP_BENCH_MIN_RUNS=5 ABP_BENCH_JSON="$OUT/$device-$precision.json" \
            "$CARGO" bench -q -p abp-server --bench batch_latency >"$OUT/$device-$precision.log" 2>&1; then
            echo "gpu-check: $device $precision failed: $(grep -m1 -iE 'error|panicked' "$OUT/$device-$precision.log")" >&2
            status=1
        fi
    done
done
"$PY" - "$OUT" "$BATCHES" <<'PY'
import json, pathlib, sys
out, batches = pathlib.Path(sys.argv[1]), [int(b) for b in sys.argv[2].split(",")]
rows = [r for f in sorted(out.glob("*.json")) for r in json.loads(f.read_text())]
print("| device, precision, layout | " + " | ".join(f"batch {b}" for b in batches) + " | batch 16 / batch 1 |")
print("|---|" + "---:|" * (len(batches) + 1))
for name in dict.fromkeys(r["layout"] for r in rows):
    med = {r["batch"]: r["median_ms"] for r in rows if r["layout"] == name}
    ratio = f"{med[16] / med[1]:.2f}x" if 1 in med and 16 in med else "—"
    print(f"| {name} | " + " | ".join(f"{med[b]:.2f} ms" if b in med else "—" for b in batches) + f" | {ratio} |")
PY
exit "$status"
