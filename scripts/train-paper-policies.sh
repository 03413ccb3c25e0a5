#!/usr/bin/env bash
# The policies of `make paper` from scratch: records the scripted expert's episodes (200 dynamic at
# 0.1 rev/s from seed 0, 200 static from seed 1000, as models/turntable/README.md), then trains, exports
# and writes the parity fixture of each package in PACKAGES (default: the BiAP ablation and the DP-style
# baseline; add turntable to retrain ABPolicy itself). Seeded; about 3 min per recording set and 3 to 12 min
# per package on a free 2-core machine (the raw-action DiT has 40 tokens instead of 8).
#
# Settings (environment): PACKAGES ("turntable-p0 turntable-raw"), EPISODES_DIR (target/sim-episodes-all),
# PY (train/.venv/bin/python; `make venv-torch` installs it).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PACKAGES="${PACKAGES:-turntable-p0 turntable-raw}"
EPISODES_DIR="${EPISODES_DIR:-$ROOT/target/sim-episodes-all}"
PY="${PY:-$ROOT/train/.venv/bin/python}"
cd "$ROOT"
if [[ ! -x "$PY" ]] || ! "$PY" -c "import torch" 2>/dev/null; then
    echo "train-paper-policies: PyTorch is missing: run 'make venv-torch' first" >&2
    exit 1
fi
if [[ ! -f "$EPISODES_DIR/meta.json" ]]; then
    echo "train-paper-policies: recording the expert episodes to $EPISODES_DIR"
    tmp="$(mktemp -d)"
    trap 'rm -rf "$tmp"' EXIT
    target/release/abp-sim record --episodes 200 --out "$tmp/dynamic" --turntable-rps 0.1 --seed 0
    target/release/abp-sim record --episodes 200 --out "$tmp/static" --turntable-rps 0 --seed 1000
    mkdir -p "$EPISODES_DIR"
    cp "$tmp/dynamic/meta.json" "$EPISODES_DIR/"
    for f in "$tmp"/dynamic/episode_*.csv; do n="$(basename "$f")"; cp "$f" "$EPISODES_DIR/${n/episode_/episode_d}"; done
    for f in "$tmp"/static/episode_*.csv; do n="$(basename "$f")"; cp "$f" "$EPISODES_DIR/${n/episode_/episode_s}"; done
fi
for package in $PACKAGES; do
    config="train/configs/${package//-/_}.toml"
    run="train/runs/$package"
    [[ -f "$config" ]] || { echo "train-paper-policies: no $config" >&2; exit 1; }
    echo "train-paper-policies: training $package ($config)"
    start=$(date +%s)
    (cd train && "$PY" -m abp_train.train --config "../$config" --data "$EPISODES_DIR" --out "../$run")
    echo "train-paper-policies: $package trained in $(( $(date +%s) - start )) s"
    (cd train && "$PY" -m abp_train.export --checkpoint "../$run/checkpoints/last.pt" --out "../models/$package")
    cp models/turntable/parity_requests.json "models/$package/parity_requests.json"
    (cd train && "$PY" -m abp_train.sample --checkpoint "../$run/checkpoints/last.pt" \
        --requests "../models/$package/parity_requests.json" --out "../models/$package/parity_expected.json")
done
