#!/usr/bin/env bash
# `make paper`: every closed-loop table and figure of the paper (docs/paper-results.md) in virtual time.
# Starts one release abp-server per committed policy package on loopback (models/turntable, push and
# stack = ABPolicy per task; models/turntable-p0 = the BiAP ablation; models/*-raw = the DP-style
# raw-action baseline per task),
# runs `abp-sim paper` against them (progress bar, one line per finished cell), writes out/paper/report.md,
# out/paper/results.json and out/paper/paper-figures/*.png, and fails if a cell's success rate moved
# outside the 95 % interval of the committed results (docs/paper-results.json), when the episode counts
# match. A run that passes regenerates docs/paper-results.md, docs/paper-results.json and
# docs/paper-figures/ (what is committed). The servers are stopped on every exit path.
#
# Settings (environment):
#   EPISODES (100) per table cell, FIGURE_EPISODES (100) per figure point, JOBS (2) cells at a time,
#   OUT (out/paper), CARGO (cargo);
#   TRAIN=1 first records the expert episodes and retrains and exports the packages other than
#     models/turntable (scripts/train-paper-policies.sh; 3 to 19 min each on this 2-core machine);
#   UPDATE_DOCS=0 leaves docs/ as it is;
#   COMPARE=0 skips the drift check (to accept a change that moved a cell: the new run replaces docs/).
set -euo pipefail
export RUST_LOG="${RUST_LOG:-warn,abp_client::link::transport=error}"

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
EPISODES="${EPISODES:-100}"
FIGURE_EPISODES="${FIGURE_EPISODES:-100}"
JOBS="${JOBS:-2}"
OUT="${OUT:-$ROOT/out/paper}"
export CARGO="${CARGO:-cargo}"
TRAIN="${TRAIN:-0}"
UPDATE_DOCS="${UPDATE_DOCS:-1}"
COMPARE="${COMPARE:-1}"
COMMITTED="$ROOT/docs/paper-results.json"

cd "$ROOT"
# shellcheck source=lib/server.sh
source "$ROOT/scripts/lib/server.sh"
build_release paper
if [[ "$TRAIN" == 1 ]]; then
    scripts/train-paper-policies.sh
fi
mkdir -p "$OUT"
trap stop_servers EXIT
trap 'exit 130' INT TERM
SERVERS=()
for name in turntable turntable-p0 turntable-raw push push-raw stack stack-raw; do
    model="models/$name"
    if [[ ! -f "$model/policy.json" ]]; then
        echo "paper: $model is missing: run with TRAIN=1 to train it" >&2
        exit 1
    fi
    start_server "$model" "$OUT/server_$name.log"
    echo "paper: abp-server serving $model on $SERVER_ADDR"
    SERVERS+=(--server "$name=http://$SERVER_ADDR")
done
CHECK=()
if [[ "$COMPARE" == 1 && -f "$COMMITTED" ]]; then
    CHECK=(--compare "$COMMITTED")
fi
target/release/abp-sim paper "${SERVERS[@]}" --out "$OUT" --episodes "$EPISODES" \
    --figure-episodes "$FIGURE_EPISODES" --jobs "$JOBS" "${CHECK[@]}"
# Only a full run replaces the committed report (a shorter one is not comparable cell by cell).
if [[ "$UPDATE_DOCS" == 1 && "$EPISODES" == 100 && "$FIGURE_EPISODES" == 100 ]]; then
    mkdir -p docs/paper-figures
    cp "$OUT/report.md" docs/paper-results.md
    cp "$OUT/results.json" docs/paper-results.json
    cp "$OUT"/paper-figures/*.png docs/paper-figures/
    echo "paper: docs/paper-results.md, docs/paper-results.json and docs/paper-figures/ updated"
fi
