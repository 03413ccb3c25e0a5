#!/usr/bin/env bash
# `make check-mujoco-demo`: the guard of `make demo WORLD=mujoco`'s policy (models/mujoco-lift-vision).
# abp-server serves the package on loopback and abp-sim eval runs it in the MuJoCo world through the
# client's session on ten fixed seeds the training never used (5000..5009), dynamic turntable, async +
# CCR, in virtual time (10 ms round trip): deterministic, so the success count is pinned exactly. It
# fails when the count differs from EXPECTED (a retrained package updates it with its README). A make
# target, not a test: the ten episodes take over a minute of CPU, more than a debug test may.
#
# Settings (environment): EXPECTED (the pinned successes), MODEL, OUT (out/), CARGO (cargo).
set -euo pipefail
export RUST_LOG="${RUST_LOG:-warn,abp_client::link::transport=error}"
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
MODEL="${MODEL:-$ROOT/models/mujoco-lift-vision}"
OUT="${OUT:-$ROOT/out}"
EXPECTED="${EXPECTED:-9}"
export CARGO="${CARGO:-cargo}"
cd "$ROOT"
# shellcheck source=lib/server.sh
source "$ROOT/scripts/lib/server.sh"
build_release check-mujoco-demo
mkdir -p "$OUT"
trap stop_servers EXIT
trap 'exit 130' INT TERM
start_server "$MODEL" "$OUT/check_mujoco_demo_server.log"
REPORT="$OUT/check_mujoco_demo.json"
target/release/abp-sim eval --server "http://$SERVER_ADDR" --model "$MODEL" --world mujoco \
    --virtual-time --episodes 10 --seed 5000 --mode async --merge ccr --report "$REPORT"
GOT="$(grep -c '"end": "success"' "$REPORT" || true)"
if [[ "$GOT" != "$EXPECTED" ]]; then
    echo "check-mujoco-demo: $GOT of 10 episodes succeeded, the package's pinned figure is $EXPECTED" >&2
    exit 1
fi
echo "check-mujoco-demo: $GOT of 10 episodes succeeded, as pinned"
