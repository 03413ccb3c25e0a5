#!/usr/bin/env bash
# The policies of `make paper` from scratch: records the scripted expert's episodes of each task (200
# dynamic at 0.1 rev/s from seed 0, 200 static from seed 1000, as models/turntable/README.md), then
# trains, exports and writes the parity fixture of each package in PACKAGES (default: the lift task's BiAP
# ablation and DP-style baseline and both policies of push and stack; add turntable to retrain the lift
# ABPolicy itself). A package's task is its name's first word (turntable = lift). Seeded; about 1 min of
# recording per task and 3 to 19 min per package on this 2-core machine (the raw-action DiT has 40 tokens
# instead of 8; the longer figure is with builds running beside it).
#
# Settings (environment): PACKAGES ("turntable-p0 turntable-raw push push-raw stack stack-raw"),
# EPISODES_ROOT (target: recordings go to target/sim-episodes-<task>), PY (train/.venv/bin/python;
# `make venv-torch` installs it).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PACKAGES="${PACKAGES:-turntable-p0 turntable-raw push push-raw stack stack-raw}"
EPISODES_ROOT="${EPISODES_ROOT:-$ROOT/target}"
PY="${PY:-$ROOT/train/.venv/bin/python}"
cd "$ROOT"
if [[ ! -x "$PY" ]] || ! "$PY" -c "import torch" 2>/dev/null; then
    echo "train-paper-policies: PyTorch is missing: run 'make venv-torch' first" >&2
    exit 1
fi
# record TASK DIR: the expert's 200 dynamic + 200 static episodes of TASK in one directory.
record() {
    local task="$1" dir="$2" tmp f n
    echo "train-paper-policies: recording the $task expert to $dir"
    tmp="$(mktemp -d)"
    target/release/abp-sim record --task "$task" --episodes 200 --out "$tmp/dynamic" --turntable-rps 0.1 --seed 0
    target/release/abp-sim record --task "$task" --episodes 200 --out "$tmp/static" --turntable-rps 0 --seed 1000
    mkdir -p "$dir"
    cp "$tmp/dynamic/meta.json" "$dir/"
    for f in "$tmp"/dynamic/episode_*.csv; do n="$(basename "$f")"; cp "$f" "$dir/${n/episode_/episode_d}"; done
    for f in "$tmp"/static/episode_*.csv; do n="$(basename "$f")"; cp "$f" "$dir/${n/episode_/episode_s}"; done
    rm -rf "$tmp"
}
for package in $PACKAGES; do
    task="${package%%-*}"
    [[ "$task" == turntable ]] && task=lift
    # The lift recordings keep the directory name models/turntable/README.md uses.
    episodes="$EPISODES_ROOT/sim-episodes-$task"
    [[ "$task" == lift ]] && episodes="$EPISODES_ROOT/sim-episodes-all"
    [[ -f "$episodes/meta.json" ]] || record "$task" "$episodes"
    config="train/configs/${package//-/_}.toml"
    run="train/runs/$package"
    [[ -f "$config" ]] || { echo "train-paper-policies: no $config" >&2; exit 1; }
    echo "train-paper-policies: training $package ($config)"
    start=$(date +%s)
    (cd train && "$PY" -m abp_train.train --config "../$config" --data "$episodes" --out "../$run")
    echo "train-paper-policies: $package trained in $(( $(date +%s) - start )) s"
    (cd train && "$PY" -m abp_train.export --checkpoint "../$run/checkpoints/last.pt" --out "../models/$package")
    # Parity requests: the lift package's for the lift policies; for another task, six observations of
    # its own recordings (train/scripts/make_parity_requests.py).
    if [[ "$task" == lift ]]; then
        cp models/turntable/parity_requests.json "models/$package/parity_requests.json"
    else
        (cd train && "$PY" scripts/make_parity_requests.py --data "$episodes" --package "../models/$package")
    fi
    (cd train && "$PY" -m abp_train.sample --checkpoint "../$run/checkpoints/last.pt" \
        --requests "../models/$package/parity_requests.json" --out "../models/$package/parity_expected.json")
done
