#!/usr/bin/env bash
# The paper's ablation (its table on TransCG) on this project's synthetic data, one command:
#   1. baseline: standard diffusion training (--objective diffusion), original schedule,
#      no semantic enhancer; 10 trailing DDIM steps at inference;
#   2. + zero terminal SNR (--schedule zero-snr); 10 steps;
#   3. + single-step training (the paper's objective: t = T-1, x0 = -v, pixel-space L1); 1 step;
#   4. + semantic enhancer (task switcher, cross-task attention): DidSee; 1 step.
# Every row starts from the same initial weights (a fresh small UNet of `didsee init-small`
# around the embedded model's autoencoder), trains on the same synthetic set with the same
# optimiser steps, batch, crop and learning rate, once per seed, and is evaluated on the
# held-out seed 2 (the network's own depth, `didsee:model`, as the paper evaluates it).
# Training checkpoints and evaluations are kept: rerunning after an interruption resumes.
# The table (mean and spread over seeds) goes to WORK/ablation.md and, with README=1, into
# models/README.md between its ablation markers.
#
#   bash models/ablation.sh                          # work folder: target/ablation
#   STEPS=1200 SEEDS="1 2 3" bash models/ablation.sh
#   STEPS=2 TRAIN_COUNT=8 HELDOUT_COUNT=4 SIZE=64x64 CROP=64x64 bash models/ablation.sh  # smoke run
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${WORK:-target/ablation}
STEPS=${STEPS:-600}
SEEDS=${SEEDS:-"1 2"}
BATCH=${BATCH:-2}
CROP=${CROP:-320x192}
SIZE=${SIZE:-320x240}
LR=${LR:-3e-4}
TRAIN_COUNT=${TRAIN_COUNT:-2000}
HELDOUT_COUNT=${HELDOUT_COUNT:-200}
DIFFUSION_STEPS=${DIFFUSION_STEPS:-10}
PROFILE=${PROFILE:-release}
if [ "$PROFILE" = release ]; then
  cargo build --release -p didsee-service
  didsee=target/release/didsee
else
  cargo build -p didsee-service
  didsee=target/debug/didsee
fi
W=${SIZE%x*}
H=${SIZE#*x}
mkdir -p "$WORK"
resume() { [ -f "$1/latest.json" ] && echo --resume || true; }

# Data: the training set (seed 1) and the held-out set (seed 2), never trained on.
[ -f "$WORK/train/done" ] || {
  rm -rf "$WORK/train"
  "$didsee" synth --out "$WORK/train" --count "$TRAIN_COUNT" --seed 1 --width "$W" --height "$H"
  touch "$WORK/train/done"
}
[ -f "$WORK/heldout/done" ] || {
  rm -rf "$WORK/heldout"
  "$didsee" synth --out "$WORK/heldout" --count "$HELDOUT_COUNT" --seed 2 --width "$W" --height "$H"
  touch "$WORK/heldout/done"
}
# The one starting point of every row.
[ -d "$WORK/init" ] || {
  rm -rf "$WORK/init.partial"
  "$didsee" init-small --vae models/embedded --out "$WORK/init.partial"
  mv "$WORK/init.partial" "$WORK/init"
}

# row name | train flags | inference steps
rows=(
  "1-diffusion|--objective diffusion --no-semantic --schedule original|$DIFFUSION_STEPS"
  "2-zero-snr|--objective diffusion --no-semantic --schedule zero-snr|$DIFFUSION_STEPS"
  "3-single-step|--no-semantic --schedule zero-snr|1"
  "4-didsee|--schedule zero-snr|1"
)
for row in "${rows[@]}"; do
  IFS='|' read -r name flags steps <<<"$row"
  for seed in $SEEDS; do
    run="$WORK/$name-seed$seed"
    # shellcheck disable=SC2086 # flags are word lists
    "$didsee" train --data "$WORK/train" --init "$WORK/init" --out "$run" $flags \
      --steps "$STEPS" --batch "$BATCH" --crop "$CROP" --lr "$LR" --seed "$seed" \
      $(resume "$run")
    [ -f "$run/eval/report.json" ] || {
      rm -rf "$run/eval.partial"
      "$didsee" eval --dataset synthetic --root "$WORK/heldout" --backend didsee:model \
        --model "$run/model" --steps "$steps" --visuals 0 --out "$run/eval.partial"
      mv "$run/eval.partial" "$run/eval"
    }
  done
done
python3 models/ablation_table.py "$WORK" $([ "${README:-0}" = 1 ] && echo --readme models/README.md) \
  | tee "$WORK/ablation.md"
