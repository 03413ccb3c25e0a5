#!/usr/bin/env bash
# LeRobot data in, served policy out (issue 30 item 3): the whole experiment, one stage at a time.
#
#   record   abp-sim record: expert lifts on the dynamic turntable, camera `front` at $SIDE x $SIDE
#   dataset  python -m abp_train.lerobot_dataset: those episodes as a LeRobot v3.0 dataset (LeRobot's API, AV1 video)
#   train    lerobot-train (LeRobot's own entry point): a small ACT, random init, on the CPU, offline
#   import   python -m abp_train.import_lerobot twice: act-raw, degree 1 with N = the chunk's 32 steps (each
#            control point is a raw action: executed raw) and act-fit, cubic N = 8 (fitted; refitted by CCR)
#   eval     the real abp-server on each package, abp-sim eval in virtual time (15 ms round trip, seeds
#            from 5000 as Table 1): raw vs fitted + CCR, async and sync; one JSON report per cell
#   table    the reports as the markdown table of docs/paper-results.md ("Beyond the paper: a LeRobot ACT")
#
#   STAGES="eval" EVAL_EPISODES=20 scripts/lerobot-act.sh
#
# Needs: the release abp-server and abp-sim in $BIN (default target/release), ORT_DYLIB_PATH, LeRobot's
# venv (make venv-lerobot; $LR, default train/.venv-lerobot). Everything under $OUT (default target/lerobot-act).
set -euo pipefail
cd "$(dirname "$0")/.."

OUT="${OUT:-target/lerobot-act}"
BIN="${BIN:-target/release}"
LR="${LR:-train/.venv-lerobot}"
STAGES="${STAGES:-record dataset train import eval table}"
EPISODES="${EPISODES:-150}"
SIDE="${SIDE:-48}"
TRAIN_STEPS="${TRAIN_STEPS:-1000}"
CHECKPOINT="${CHECKPOINT:-last}"
EVAL_EPISODES="${EVAL_EPISODES:-100}"
EVAL_SEED="${EVAL_SEED:-5000}"
CELLS="${CELLS:-raw:async raw:sync ccr:async ccr:sync}"
export HF_HUB_OFFLINE=1
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
LR="$(cd "$LR" && pwd)"

has() { [[ " $STAGES " == *" $1 "* ]]; }

if has record; then
    "$BIN/abp-sim" record --episodes "$EPISODES" --out "$OUT/recordings" --turntable-rps 0.1 --seed 0 \
        --cameras front --camera-size "$SIDE" --overwrite
fi

if has dataset; then
    rm -rf "$OUT/dataset"
    (cd train && "$LR/bin/python" -m abp_train.lerobot_dataset --recordings "$OUT/recordings" --out "$OUT/dataset")
fi

if has train; then
    rm -rf "$OUT/run"
    # torchcodec's library does not load in LeRobot's venv here, so the videos are decoded with PyAV.
    "$LR/bin/lerobot-train" --dataset.repo_id=abp/sim-lift --dataset.root="$OUT/dataset" --dataset.video_backend=pyav \
        --policy.type=act --policy.device=cpu --policy.push_to_hub=false --policy.pretrained_backbone_weights=null \
        --policy.chunk_size=32 --policy.n_action_steps=32 --policy.use_vae=false --policy.dim_model=128 \
        --policy.n_heads=4 --policy.dim_feedforward=512 --policy.n_encoder_layers=2 --policy.n_decoder_layers=1 \
        --policy.optimizer_lr=1e-4 --policy.optimizer_lr_backbone=1e-4 \
        --output_dir="$OUT/run" --steps="$TRAIN_STEPS" --batch_size=8 --num_workers=1 --save_freq=250 \
        --log_freq=50 --eval_freq=0 --wandb.enable=false --seed=0
fi

if has import; then
    ckpt="$OUT/run/checkpoints/$CHECKPOINT/pretrained_model"
    names=j1,j2,j3,j4,j5,j6,gripper
    # The fit bounds are given in rad: the default (a share of the narrowest range) is j4's near-zero range.
    for cfg in raw:1:32 fit:3:8; do
        IFS=: read -r tag deg n <<<"$cfg"
        rm -rf "$OUT/act-$tag"
        (cd train && "$LR/bin/python" -m abp_train.import_lerobot --checkpoint "$ckpt" --out "$OUT/act-$tag" \
            --name "lerobot-act-$tag" --degree "$deg" --control-points "$n" --action-names "$names" \
            --fit-max-rms 0.05 --fit-max-abs 0.25)
    done
fi

if has eval; then
    # shellcheck source=scripts/lib/server.sh
    source scripts/lib/server.sh
    trap stop_servers EXIT
    for cell in $CELLS; do
        merge="${cell%%:*}" mode="${cell##*:}"
        if [[ "$merge" == raw ]]; then pkg="$OUT/act-raw"; else pkg="$OUT/act-fit"; fi
        start_server "$pkg" "$OUT/server-$merge-$mode.log"
        "$BIN/abp-sim" eval --server "http://$SERVER_ADDR" --model "$pkg" --mode "$mode" --merge "$merge" \
            --virtual-time --latency fixed:15 --episodes "$EVAL_EPISODES" --seed "$EVAL_SEED" \
            --report "$OUT/eval-$merge-$mode.json" | tee "$OUT/eval-$merge-$mode.txt"
        stop_servers
    done
fi

if has table; then
    python3 - "$OUT" $CELLS <<'PY'
import json, sys
from pathlib import Path

out, cells = Path(sys.argv[1]), sys.argv[2:]
print("| execution | package | success | collision / timeout / fault | completion time mean | limited ticks"
      " | boundary jump mean, executed / planned (rad/tick²) |")
print("|---|---|---|---|---|---|---|")
for cell in cells:
    merge, mode = cell.split(":")
    s = json.loads((out / f"eval-{merge}-{mode}.json").read_text())["summary"]
    lo, hi = s["success_ci95"]
    t = s["completion_time_mean_s"]
    lim = s["limited"]
    label = f"{mode}, {'raw (--merge raw)' if merge == 'raw' else 'fitted + CCR'}"
    pkg = "act-raw (degree 1, N 32)" if merge == "raw" else "act-fit (cubic, N 8)"
    print(f"| {label} | {pkg} | {s['successes']}/{s['episodes']} ({100 * lo:.0f}–{100 * hi:.0f} %)"
          f" | {s['collisions']} / {s['timeouts']} / {s['errors']} | {'–' if t is None else f'{t:.2f} s'}"
          f" | {100 * lim['limited_ticks'] / max(lim['ticks'], 1):.1f} %"
          f" | {s['boundary_jump_mean']:.2e} / {s['planned_boundary_jump_mean']:.2e} |")
PY
fi
