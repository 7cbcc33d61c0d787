#!/usr/bin/env bash
# Retrains the embedded default model (models/embedded/) from nothing with the exact recipe
# models/README.md records: synthetic data, the small autoencoder (small crops, then whole
# frames), a fresh UNet (small crops), then the UNet again on whole frames with the final
# autoencoder. Every stage checkpoints; rerunning the script after an interruption resumes.
#
#   bash models/retrain.sh                 # work folder: target/retrain
#   WORK=/big/disk bash models/retrain.sh
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${WORK:-target/retrain}
UNET3_STEPS=${UNET3_STEPS:-1600}
cargo build --release -p didsee-service
didsee=target/release/didsee
resume() { [ -f "$1/latest.json" ] && echo --resume || true; }
at_step() { [ -f "$1/latest.json" ] && grep -q "\"step\":$2}" "$1/latest.json"; }
step_of() { if [ -f "$1/latest.json" ]; then grep -o '"step":[0-9]*' "$1/latest.json" | cut -d: -f2; else echo 0; fi; }
reached() { [ "$(step_of "$1")" -ge "$2" ]; }

[ -f "$WORK/train/dataset.json" ] || $didsee synth --out "$WORK/train" --count 2000 --seed 1
[ -f "$WORK/heldout/dataset.json" ] || $didsee synth --out "$WORK/heldout" --count 200 --seed 2

# 1. Autoencoder: 900 steps on 64x64 crops, then 120 on 320x192 (its mid-block attention
#    must see whole-frame token counts, or it degrades at 320x240).
at_step "$WORK/vae" 900 || at_step "$WORK/vae" 1020 || $didsee train-vae --data "$WORK/train" \
    --out "$WORK/vae" --steps 900 --batch 8 --crop 64x64 --lr 2e-3 --checkpoint-every 50 \
    $(resume "$WORK/vae")
[ -d "$WORK/vae-stage1" ] || cp -r "$WORK/vae/model" "$WORK/vae-stage1"
at_step "$WORK/vae" 1020 || $didsee train-vae --data "$WORK/train" --out "$WORK/vae" \
    --steps 1020 --batch 2 --crop 320x192 --lr 1e-3 --checkpoint-every 40 --resume

# 2. UNet, stage 1: 500 steps on 128x128 crops with the stage-1 autoencoder.
[ -d "$WORK/init" ] || $didsee init-small --vae "$WORK/vae-stage1" --out "$WORK/init" --seed 0
at_step "$WORK/unet" 500 || $didsee train --data "$WORK/train" --init "$WORK/init" \
    --out "$WORK/unet" --steps 500 --batch 4 --crop 128x128 --lr 5e-4 --checkpoint-every 100 \
    $(resume "$WORK/unet")

# 3. UNet, stage 2: its weights with the final autoencoder, 700 steps on 320x192 crops.
if [ ! -d "$WORK/init2" ]; then
  mkdir -p "$WORK/init2"
  cp -r "$WORK/unet/model/." "$WORK/init2/"
  rm -rf "$WORK/init2/vae"
  cp -r "$WORK/vae/model/vae" "$WORK/init2/vae"
fi
[ -d "$WORK/unet2/model" ] || $didsee train --data "$WORK/train" --init "$WORK/init2" \
    --out "$WORK/unet2" --steps 700 --batch 2 --crop 320x192 --lr 3e-4 --checkpoint-every 50 \
    $(resume "$WORK/unet2")

# 4. Autoencoder, stage 3: the stage-2 weights without the mid-block attention (fully
#    convolutional, and 45 ms faster), 400 steps on 128x128 crops, 600 more with the decoder's
#    inference outputs (GT depth, palette) weighted 4x, then 120 on 320x192.
reached "$WORK/vae3" 400 || $didsee train-vae --data "$WORK/train" --init "$WORK/vae/model" \
    --config models/vae-no-attention.json --out "$WORK/vae3" --steps 400 --batch 2 \
    --crop 128x128 --lr 1e-3 --checkpoint-every 50 $(resume "$WORK/vae3")
reached "$WORK/vae3" 1000 || $didsee train-vae \
    --data "$WORK/train" --out "$WORK/vae3" --steps 1000 --batch 2 --crop 128x128 --lr 1e-3 \
    --output-weight 4 --checkpoint-every 50 --resume
reached "$WORK/vae3" 1120 || $didsee train-vae --data "$WORK/train" --out "$WORK/vae3" \
    --steps 1120 --batch 2 --crop 320x192 --lr 5e-4 --output-weight 4 --checkpoint-every 40 \
    --resume

# 5. UNet, stage 3: the stage-2 UNet with the stage-3 autoencoder, object pixels weighted 4x,
#    lr 3e-4: 600 steps at the paper's semantic weight 0.1 and 100 at 0.5 (the class map
#    stayed collapsed, and depth got worse), then lr 1.5e-4 at 0.1 up to UNET3_STEPS.
if [ ! -d "$WORK/init3" ]; then
  mkdir -p "$WORK/init3"
  cp -r "$WORK/unet2/model/." "$WORK/init3/"
  rm -rf "$WORK/init3/vae"
  cp -r "$WORK/vae3/model/vae" "$WORK/init3/vae"
fi
unet3() { $didsee train --data "$WORK/train" --init "$WORK/init3" --out "$WORK/unet3" \
    --batch 2 --crop 320x192 --object-weight 4 --checkpoint-every 50 "$@"; }
reached "$WORK/unet3" 600 || unet3 --steps 600 --lr 3e-4 $(resume "$WORK/unet3")
reached "$WORK/unet3" 700 || unet3 --steps 700 --lr 3e-4 --semantic-weight 0.5 --resume
reached "$WORK/unet3" "$UNET3_STEPS" || unet3 --steps "$UNET3_STEPS" --lr 1.5e-4 --resume

rm -rf models/embedded
cp -r "$WORK/unet3/model" models/embedded
echo "models/embedded updated; rebuild (cargo build --release -p didsee-service) to embed it, then:"
echo "  $didsee eval --dataset synthetic --root $WORK/heldout --backend didsee,fill --out $WORK/eval"
