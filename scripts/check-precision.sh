#!/usr/bin/env bash
# scripts/check-precision.sh REFERENCE CANDIDATE: the closed-loop acceptance of a reduced-precision package
# (python -m abp_train.layout --precision int8|fp16), whose control points cannot meet the fp32 parity
# tolerance by construction. Both packages drive the simulated Piper through the same episodes of the
# dynamic turntable task in virtual time (deterministic: the same seeds, scene and modelled round trip;
# only the policy's answers differ), and the candidate is accepted when its success rate lies inside the
# Wilson 95 % interval of the reference's. Prints both results and exits 1, naming the gap, otherwise.
# An accepted candidate gets CANDIDATE/precision_check.json (both results and the settings), which
# abp-server reports at start-up; a refusal removes a stale one.
#
# Settings (environment): EPISODES (100), SEED (5000), RPS (0.1), TASK (lift), LATENCY (fixed:100),
# OUT (out/check-precision).
set -euo pipefail
export RUST_LOG="${RUST_LOG:-warn,abp_client::link::transport=error}"
if [[ $# -ne 2 ]]; then
    echo "usage: scripts/check-precision.sh REFERENCE_PACKAGE CANDIDATE_PACKAGE" >&2
    exit 2
fi
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
REFERENCE="$(cd "$1" && pwd)"
CANDIDATE="$(cd "$2" && pwd)"
EPISODES="${EPISODES:-100}"
SEED="${SEED:-5000}"
RPS="${RPS:-0.1}"
TASK="${TASK:-lift}"
LATENCY="${LATENCY:-fixed:100}"
OUT="${OUT:-$ROOT/out/check-precision}"
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-$ROOT/.cache/onnxruntime-1.31.1/libonnxruntime.so.1.31.1}"

cd "$ROOT"
# shellcheck source=lib/server.sh
source "$ROOT/scripts/lib/server.sh"
build_release check-precision
mkdir -p "$OUT"
trap stop_servers EXIT
trap 'exit 130' INT TERM
for which in reference candidate; do
    pkg="$REFERENCE"
    [[ "$which" == candidate ]] && pkg="$CANDIDATE"
    start_server "$pkg" "$OUT/$which-server.log"
    echo "check-precision: $which $pkg on $SERVER_ADDR, $EPISODES episodes"
    target/release/abp-sim eval --server "http://$SERVER_ADDR" --task "$TASK" --episodes "$EPISODES" \
        --turntable-rps "$RPS" --seed "$SEED" --virtual-time --latency "$LATENCY" \
        --report "$OUT/$which.json" >"$OUT/$which-eval.log"
    stop_servers
done
rm -f "$CANDIDATE/precision_check.json"
python3 - "$OUT/reference.json" "$OUT/candidate.json" "$CANDIDATE/precision_check.json" "$REFERENCE" \
    "$TASK" "$SEED" "$RPS" "$LATENCY" <<'PY'
import json, sys
ref, cand = (json.load(open(p))["summary"] for p in sys.argv[1:3])
record, reference, task, seed, rps, latency = sys.argv[3:9]
low, high = ref["success_ci95"]
line = lambda s: f"{s['successes']}/{s['episodes']} ({100 * s['success_rate']:.1f} %)"
print(f"check-precision: reference {line(ref)}, Wilson 95 % [{100 * low:.1f} %, {100 * high:.1f} %]; candidate {line(cand)}")
if cand["episodes"] != ref["episodes"]:
    sys.exit(f"error: the runs differ in length ({cand['episodes']} vs {ref['episodes']} episodes)")
if not low <= cand["success_rate"] <= high:
    side = "below" if cand["success_rate"] < low else "above"
    sys.exit(f"error: the candidate's success rate is {side} the reference's 95 % interval: refused")
json.dump({
    "reference": reference, "episodes": ref["episodes"], "reference_successes": ref["successes"],
    "reference_ci95": [low, high], "candidate_successes": cand["successes"], "task": task, "seed": int(seed),
    "turntable_rps": float(rps), "latency": latency, "virtual_time": True,
}, open(record, "w"), indent=2)
print(f"check-precision: accepted (inside the reference's 95 % interval); recorded in {record}")
PY
