#!/usr/bin/env bash
# `make paper`: every closed-loop table and figure of the paper (docs/paper-results.md) in virtual time.
# Starts one release abp-server per committed policy package on loopback (models/turntable, push and
# stack = ABPolicy per task; models/turntable-p0 = the BiAP ablation; models/*-raw = the DP-style
# raw-action baseline per task),
# runs `abp-sim paper` against them (progress bar, one line per finished cell), writes out/paper/report.md,
# out/paper/results.json and out/paper/paper-figures/*.png, and fails if a cell's success rate moved
# outside the 95 % interval of the committed results (docs/paper-results.json), when the episode counts
# match. A run that passes regenerates docs/paper-results.md, docs/paper-results.json and
# docs/paper-figures/ (what is committed), keeping the sections marked as written by hand
# (scripts/lib/keep_sections.py). The servers are stopped on every exit path.
#
# WORLD=mujoco runs the same experiments where physics is real (the MuJoCo world), with its pixel
# policies (models/mujoco-lift-vision and its raw-action baseline models/mujoco-lift-vision-raw): Table 1
# and Table 3 on the lift task, Table 4's BiAP row and Figure 3, then `abp-sim anchor` (CCR anchored to
# the measured joints against the commanded ones) on models/mujoco-lift-vision; into out/paper-mujoco and,
# when it passes, docs/paper-results-mujoco.md, docs/paper-results-mujoco.json, docs/paper-figures-mujoco/.
#
# Settings (environment):
#   WORLD (kinematic) or mujoco;
#   EPISODES (100) per table cell, FIGURE_EPISODES (100) per figure point, JOBS (2) cells at a time,
#   OUT (out/paper, out/paper-mujoco), CARGO (cargo);
#   TRAIN=1 first records the expert episodes and retrains and exports the packages other than
#     models/turntable (scripts/train-paper-policies.sh; 3 to 19 min each on this 2-core machine;
#     the kinematic world's only);
#   UPDATE_DOCS=0 leaves docs/ as it is;
#   COMPARE=0 skips the drift check (to accept a change that moved a cell: the new run replaces docs/).
set -euo pipefail
export RUST_LOG="${RUST_LOG:-warn,abp_client::link::transport=error}"

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
WORLD="${WORLD:-kinematic}"
EPISODES="${EPISODES:-100}"
FIGURE_EPISODES="${FIGURE_EPISODES:-100}"
JOBS="${JOBS:-2}"
export CARGO="${CARGO:-cargo}"
TRAIN="${TRAIN:-0}"
UPDATE_DOCS="${UPDATE_DOCS:-1}"
COMPARE="${COMPARE:-1}"
case "$WORLD" in
    kinematic)
        PACKAGES=(turntable turntable-p0 turntable-raw push push-raw stack stack-raw)
        WORLD_ARGS=()
        DOC="docs/paper-results"
        FIGURES="paper-figures"
        OUT="${OUT:-$ROOT/out/paper}"
        ;;
    mujoco)
        # Pixel policies of the lift task only: no push, stack or P = 0 package is trained for this world.
        PACKAGES=(mujoco-lift-vision mujoco-lift-vision-raw)
        WORLD_ARGS=(--world mujoco --tasks lift --policies abpolicy,raw-action --only table1,table4)
        DOC="docs/paper-results-mujoco"
        FIGURES="paper-figures-mujoco"
        OUT="${OUT:-$ROOT/out/paper-mujoco}"
        if [[ "$TRAIN" == 1 ]]; then
            echo "paper: TRAIN=1 retrains the kinematic world's packages; the MuJoCo world's READMEs say how theirs were made" >&2
            exit 2
        fi
        ;;
    *)
        echo "paper: WORLD must be kinematic or mujoco, not '$WORLD'" >&2
        exit 2
        ;;
esac
COMMITTED="$ROOT/$DOC.json"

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
declare -A SERVER_OF=()
for name in "${PACKAGES[@]}"; do
    model="models/$name"
    if [[ ! -f "$model/policy.json" ]]; then
        if [[ "$WORLD" == kinematic ]]; then
            echo "paper: $model is missing: run with TRAIN=1 to train it" >&2
        else
            echo "paper: $model is missing: train it with train/configs/${name//-/_}.toml on the world's recordings (models/mujoco-lift-vision/README.md, Reproduce)" >&2
        fi
        exit 1
    fi
    start_server "$model" "$OUT/server_$name.log"
    echo "paper: abp-server serving $model on $SERVER_ADDR"
    SERVERS+=(--server "$name=http://$SERVER_ADDR")
    SERVER_OF[$name]="http://$SERVER_ADDR"
done
CHECK=()
if [[ "$COMPARE" == 1 && -f "$COMMITTED" ]]; then
    CHECK=(--compare "$COMMITTED")
fi
target/release/abp-sim paper "${SERVERS[@]}" "${WORLD_ARGS[@]}" --out "$OUT" --episodes "$EPISODES" \
    --figure-episodes "$FIGURE_EPISODES" --jobs "$JOBS" "${CHECK[@]}"
REPORT="$OUT/report.md"
if [[ "$WORLD" == mujoco ]]; then
    # The experiment only a lagging arm can show, on this world's ABPolicy: Table 4's round trip, so a
    # chunk runs several ticks and the executed history it continues is several ticks long.
    target/release/abp-sim anchor --server "${SERVER_OF[mujoco-lift-vision]}" --worlds mujoco \
        --round-trip-ms 150 --episodes "$EPISODES" --out "$OUT/anchor"
    REPORT="$OUT/report-with-anchor.md"
    {
        cat "$OUT/report.md"
        echo
        cat "$OUT/anchor/anchor.md"
    } >"$REPORT"
fi
# Only a full run replaces the committed report (a shorter one is not comparable cell by cell).
if [[ "$UPDATE_DOCS" == 1 && "$EPISODES" == 100 && "$FIGURE_EPISODES" == 100 ]]; then
    mkdir -p "docs/$FIGURES"
    # Sections written by hand (marked "kept", e.g. a LeRobot ACT's table) survive the new report.
    python3 scripts/lib/keep_sections.py "$DOC.md" "$REPORT" >"$OUT/doc.md"
    mv "$OUT/doc.md" "$DOC.md"
    cp "$OUT/results.json" "$DOC.json"
    cp "$OUT/$FIGURES"/*.png "docs/$FIGURES/"
    echo "paper: $DOC.md, $DOC.json and docs/$FIGURES/ updated"
fi
