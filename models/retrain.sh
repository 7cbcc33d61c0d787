#!/usr/bin/env bash
# Retrains the embedded default model (models/embedded/) from nothing with the exact recipe
# models/README.md records:
#   A. the small autoencoder with mid-block attention: 64x64 crops, then whole frames;
#   B. a fresh UNet on 128x128 crops (with A's small-crop weights), then whole frames (A final);
#   C. the autoencoder without its mid-block attention (from A), crops then whole frames;
#   D. B's UNet with C's autoencoder on whole frames, object pixels weighted 4x;
#   E. C's autoencoder with transparent/specular RGB pixels weighted 10x, and D's UNet on it;
#   F. E's UNet fine-tuned with a per-image object RMSE term added to the loss, and the
#      checkpoint chosen on a validation set;
#   G. F's autoencoder fine-tuned for grey-level class maps, and F's UNet trained for the
#      class map with a context border: latent-space losses, then 50 pixel-space steps;
#   H. G's model with the sensor's validity in its depth image, latent then pixel space;
#   I. a class refiner for H's model, with its checkpoint and class bias chosen.
# Every stage checkpoints; rerunning the script after an interruption resumes. The last call
# of each stage always runs (with --resume): when its steps are done it only rewrites the
# stage's model/ folder, which an interruption may have left half-written.
#
#   bash models/retrain.sh                 # work folder: target/retrain
#   WORK=/big/disk bash models/retrain.sh
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${WORK:-target/retrain}
UNET3_STEPS=${UNET3_STEPS:-800}
if [ "$UNET3_STEPS" -le 700 ]; then
  echo "UNET3_STEPS=$UNET3_STEPS: must be more than 700 (stage D's first two parts)" >&2
  exit 1
fi
cargo build --release -p didsee-service
didsee=target/release/didsee
resume() { [ -f "$1/latest.json" ] && echo --resume || true; }
step_of() { if [ -f "$1/latest.json" ]; then grep -o '"step":[0-9]*' "$1/latest.json" | cut -d: -f2; else echo 0; fi; }
reached() { [ "$(step_of "$1")" -ge "$2" ]; }
# copy_once FROM TO: a copy that appears complete or not at all.
copy_once() { [ -d "$2" ] || { rm -rf "$2.partial"; cp -r "$1" "$2.partial"; mv "$2.partial" "$2"; }; }
# model_with_vae UNET_MODEL VAE_MODEL TO: UNET_MODEL's folder with VAE_MODEL's vae/.
model_with_vae() {
  [ -d "$3" ] && return 0
  rm -rf "$3.partial"
  cp -r "$1" "$3.partial"
  rm -rf "$3.partial/vae"
  cp -r "$2/vae" "$3.partial/vae"
  mv "$3.partial" "$3"
}

[ -f "$WORK/train/dataset.json" ] || $didsee synth --out "$WORK/train" --count 2000 --seed 1
[ -f "$WORK/heldout/dataset.json" ] || $didsee synth --out "$WORK/heldout" --count 200 --seed 2

# A. Autoencoder: 900 steps on 64x64 crops, then 120 on 320x192 (its mid-block attention
#    must see whole-frame token counts, or it degrades at 320x240).
[ -d "$WORK/vae-stage1" ] || $didsee train-vae --data "$WORK/train" \
    --out "$WORK/vae" --steps 900 --batch 8 --crop 64x64 --lr 2e-3 --checkpoint-every 50 \
    $(resume "$WORK/vae")
copy_once "$WORK/vae/model" "$WORK/vae-stage1"
$didsee train-vae --data "$WORK/train" --out "$WORK/vae" \
    --steps 1020 --batch 2 --crop 320x192 --lr 1e-3 --checkpoint-every 40 --resume

# B. UNet: 500 steps on 128x128 crops with A's small-crop autoencoder, then its weights with
#    A's final autoencoder, 700 steps on 320x192 crops.
[ -d "$WORK/init" ] || $didsee init-small --vae "$WORK/vae-stage1" --out "$WORK/init" --seed 0
$didsee train --data "$WORK/train" --init "$WORK/init" \
    --out "$WORK/unet" --steps 500 --batch 4 --crop 128x128 --lr 5e-4 --checkpoint-every 100 \
    $(resume "$WORK/unet")
model_with_vae "$WORK/unet/model" "$WORK/vae/model" "$WORK/init2"
$didsee train --data "$WORK/train" --init "$WORK/init2" \
    --out "$WORK/unet2" --steps 700 --batch 2 --crop 320x192 --lr 3e-4 --checkpoint-every 50 \
    $(resume "$WORK/unet2")

# C. Autoencoder without the mid-block attention, from A's final weights (cheaper per request,
#    docs/measurements.md): 400 steps on 128x128 crops, 600 more with the images the decoder
#    produces at inference (GT depth, palette) weighted 4x, then 120 on 320x192.
reached "$WORK/vae3" 400 || $didsee train-vae --data "$WORK/train" --init "$WORK/vae/model" \
    --config models/vae-no-attention.json --out "$WORK/vae3" --steps 400 --batch 2 \
    --crop 128x128 --lr 1e-3 --checkpoint-every 50 $(resume "$WORK/vae3")
reached "$WORK/vae3" 1000 || $didsee train-vae \
    --data "$WORK/train" --out "$WORK/vae3" --steps 1000 --batch 2 --crop 128x128 --lr 1e-3 \
    --output-weight 4 --checkpoint-every 50 --resume
$didsee train-vae --data "$WORK/train" --out "$WORK/vae3" \
    --steps 1120 --batch 2 --crop 320x192 --lr 5e-4 --output-weight 4 --checkpoint-every 40 \
    --resume

# D. B's final UNet with C's autoencoder on 320x192 crops, object pixels weighted 4x, lr 3e-4:
#    600 steps at the paper's semantic weight 0.1, then 100 at 0.5 (tried because the class
#    map stayed collapsed; depth got worse), then back to 0.1 at lr 1.5e-4 up to UNET3_STEPS.
#    Stage E starts from step 800: runs on to step 1400 (lr 7.5e-5 from 1050, --accumulate 2)
#    did not improve the object metrics on a validation set (synth --seed 3).
model_with_vae "$WORK/unet2/model" "$WORK/vae3/model" "$WORK/init3"
unet3() { $didsee train --data "$WORK/train" --init "$WORK/init3" --out "$WORK/unet3" \
    --batch 2 --crop 320x192 --object-weight 4 --checkpoint-every 50 "$@"; }
reached "$WORK/unet3" 600 || unet3 --steps 600 --lr 3e-4 $(resume "$WORK/unet3")
reached "$WORK/unet3" 700 || unet3 --steps 700 --lr 3e-4 --semantic-weight 0.5 --resume
unet3 --steps "$UNET3_STEPS" --lr 1.5e-4 --resume

# E. C's autoencoder fine-tuned with the transparent and specular pixels of the RGB images
#    weighted 10x (half the crops placed on such a pixel): 400 steps on 128x128 crops, 80 on
#    320x192. Then D's UNet (step UNET3_STEPS) with it: 700 steps at lr 2e-4. Stage F starts
#    from step 700; later checkpoints (lr 1e-4) were worse on validation.
reached "$WORK/vae6" 400 || $didsee train-vae --data "$WORK/train" --init "$WORK/vae3/model" \
    --out "$WORK/vae6" --steps 400 --batch 2 --crop 128x128 --lr 5e-4 --output-weight 4 \
    --rgb-object-weight 10 --object-crops 0.5 --checkpoint-every 100 $(resume "$WORK/vae6")
$didsee train-vae --data "$WORK/train" --out "$WORK/vae6" --steps 480 --batch 2 \
    --crop 320x192 --lr 2.5e-4 --output-weight 4 --rgb-object-weight 10 --checkpoint-every 40 \
    --resume
model_with_vae "$WORK/unet3/model" "$WORK/vae6/model" "$WORK/init6"
$didsee train --data "$WORK/train" --init "$WORK/init6" --out "$WORK/unet6" --steps 700 \
    --batch 2 --crop 320x192 --lr 2e-4 --object-weight 4 --checkpoint-every 100 --seed 6 \
    $(resume "$WORK/unet6")

# F. E's UNet, lr 5e-5, with --object-rmse-weight 1, 600 steps with a checkpoint every 25
#    (all kept). Each checkpoint and the start are evaluated on the validation set (synth
#    --count 100 --seed 3), and lab/examples/choose_checkpoint.rs applies the rule of
#    models/README.md. The committed weights are step 600; a retrain gives other weights
#    (candle's initialisation and VAE noise are unseeded) and may choose another step.
[ -f "$WORK/val/dataset.json" ] || $didsee synth --out "$WORK/val" --count 100 --seed 3
$didsee train --data "$WORK/train" --init "$WORK/unet6/model" --out "$WORK/unet9" \
    --steps 600 --batch 2 --crop 320x192 --lr 5e-5 --object-weight 4 \
    --object-rmse-weight 1 --checkpoint-every 25 --keep-checkpoints 1000 --seed 9 \
    $(resume "$WORK/unet9")
eval_val() {
  [ -f "$2/report.json" ] || $didsee eval --dataset synthetic --root "$WORK/val" \
      --backend didsee --model "$1" --visuals 0 --out "$2"
}
eval_val "$WORK/unet6/model" "$WORK/eval9/start"
for c in "$WORK"/unet9/checkpoint-*; do eval_val "$c" "$WORK/eval9/$(basename "$c")"; done
chosen=$(cargo run --release -q -p didsee-lab --example choose_checkpoint -- \
    "$WORK/eval9/start" "$WORK"/eval9/checkpoint-*)

# G. F's autoencoder fine-tuned with palette objects weighted 5x (grey-level palette, the
#    one `train-vae` paints), then F's UNet on it with `context_pad_px` 16: 1000 latent-space
#    steps on 320x192 crops, 1000 on 128x128 crops placed on objects, then 50 pixel-space
#    steps with the object RMSE term (the step chosen on validation frames and the OpenNI2
#    frame of tests/fixtures/openni-bookshelf).
reached "$WORK/vae10" 200 || $didsee train-vae --data "$WORK/train" --init "$WORK/unet9/$chosen" \
    --out "$WORK/vae10" --steps 200 --batch 2 --crop 128x128 --lr 5e-4 --output-weight 4 \
    --rgb-object-weight 10 --palette-object-weight 5 --object-crops 0.5 --checkpoint-every 100 \
    $(resume "$WORK/vae10")
$didsee train-vae --data "$WORK/train" --out "$WORK/vae10" --steps 240 --batch 2 \
    --crop 320x192 --lr 2.5e-4 --output-weight 4 --rgb-object-weight 10 \
    --palette-object-weight 5 --object-crops 0.5 --checkpoint-every 20 --resume
if [ ! -d "$WORK/init10" ]; then
  rm -rf "$WORK/init10.partial"
  model_with_vae "$WORK/unet9/$chosen" "$WORK/vae10/model" "$WORK/init10.partial"
  rm -f "$WORK/init10.partial/optimizer.safetensors" "$WORK/init10.partial/trainer_state.json"
  python3 - "$WORK/init10.partial/didsee.json" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
d["palette"] = [[0, 0, 0], [85, 85, 85], [170, 170, 170], [255, 255, 255]]
d["context_pad_px"] = 16
json.dump(d, open(sys.argv[1], "w"), indent=2)
PY
  mv "$WORK/init10.partial" "$WORK/init10"
fi
latent() { $didsee train --data "$WORK/train" --loss-space latent --lr 2e-4 --object-weight 2 \
    --semantic-object-weight 4 --checkpoint-every 250 --keep-checkpoints 20 "$@"; }
latent --init "$WORK/init10" --out "$WORK/unet10" --steps 1000 --batch 2 --crop 320x192 \
    --semantic-weight 1 $(resume "$WORK/unet10")
latent --init "$WORK/unet10/model" --out "$WORK/unet11" --steps 2000 --batch 4 \
    --crop 128x128 --object-crops 0.7 --semantic-weight 2 --seed 2 $(resume "$WORK/unet11")
$didsee train --data "$WORK/train" --init "$WORK/unet11/model" --out "$WORK/unet12" \
    --steps 50 --batch 2 --crop 320x192 --lr 1e-4 --object-weight 4 --semantic-weight 0.5 \
    --semantic-object-weight 4 --object-rmse-weight 1 --checkpoint-every 50 --seed 3 \
    $(resume "$WORK/unet12")

# H. G's model with the validity channel in its sensor-depth image (`depth_input`, the
#    third channel +1 where the sensor measured, -1 where the fill made the depth up): 4000
#    latent-space steps on 128x128 crops placed on objects, then 2400 pixel-space steps with
#    a checkpoint every 50. Each checkpoint is evaluated on the first 50 validation frames
#    with the default fusion; the rule (models/README.md): among the checkpoints whose fused
#    all-pixel and object RMSE are no worse than stage G's, the highest mean of the
#    transparent and specular IoU (step 1800 on this run). Check the OpenNI2 frame before
#    embedding it.
if [ ! -d "$WORK/init13" ]; then
  rm -rf "$WORK/init13.partial"
  cp -r "$WORK/unet12/model" "$WORK/init13.partial"
  rm -f "$WORK/init13.partial/optimizer.safetensors" "$WORK/init13.partial/trainer_state.json"
  python3 - "$WORK/init13.partial/didsee.json" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
d["depth_input"] = "validity_channel"
json.dump(d, open(sys.argv[1], "w"), indent=2)
PY
  mv "$WORK/init13.partial" "$WORK/init13"
fi
latent --init "$WORK/init13" --out "$WORK/unet13" --steps 4000 --batch 4 --crop 128x128 \
    --object-crops 0.7 --semantic-weight 2 --seed 11 \
    $(resume "$WORK/unet13")
$didsee train --data "$WORK/train" --init "$WORK/unet13/model" --out "$WORK/unet14" \
    --steps 2400 --batch 2 --crop 320x192 --lr 1e-4 --object-weight 4 --semantic-weight 0.5 \
    --semantic-object-weight 4 --object-rmse-weight 1 --checkpoint-every 50 \
    --keep-checkpoints 1000 --seed 3 $(resume "$WORK/unet14")
for c in "$WORK"/unet14/checkpoint-*; do
  [ -f "$WORK/eval14/$(basename "$c")/report.json" ] || $didsee eval --dataset synthetic \
      --root "$WORK/val" --limit 50 --backend didsee --model "$c" --visuals 0 \
      --out "$WORK/eval14/$(basename "$c")"
done

if [ ! -d "$WORK/model14" ]; then
  rm -rf "$WORK/model14.partial"
  cp -r "$WORK/unet14/checkpoint-0001800" "$WORK/model14.partial"
  rm -f "$WORK/model14.partial/optimizer.safetensors" "$WORK/model14.partial/trainer_state.json"
  mv "$WORK/model14.partial" "$WORK/model14"
fi

# I. A class refiner for H's model (beyond the paper: a small full-resolution network that
#    reads the class map off the decoded semantic image and the frame), trained on 2000
#    frames the UNet never saw (seed 4): 1500 steps at 1e-3, to 2500 at 3e-4, then to 7000
#    at 2e-4; the model is the mean of the checkpoints from step 2500 on (stochastic weight
#    averaging, `didsee average-checkpoints`). Means of checkpoints and a class bias on
#    transparent and specular are evaluated on the first 100 validation frames and the
#    OpenNI2 frame; the rule (models/README.md): among those no worse than the single
#    step-2500 checkpoint with bias 0.75 in any figure, with transparent IoU at least 0.545
#    and moving at most 2 % of the OpenNI2 frame's valid pixels, the lowest object RMSE (the
#    mean of steps 2500-7000 with bias 0.5 on transparent and 0.25 on specular on this run).
[ -f "$WORK/refine/dataset.json" ] || $didsee synth --out "$WORK/refine" --count 2000 --seed 4
refiner() { $didsee train-refiner --data "$WORK/refine" --init "$WORK/model14" \
    --out "$WORK/refiner15" --batch 8 --crop 128x128 --hidden-channels 24 --layers 4 \
    --coarse-layers 4 --coarse-factor 8 --checkpoint-every 250 --keep-checkpoints 40 --seed 1 "$@"; }
reached "$WORK/refiner15" 1500 || refiner --steps 1500 --lr 1e-3 $(resume "$WORK/refiner15")
reached "$WORK/refiner15" 2500 || refiner --steps 2500 --lr 3e-4 --resume
refiner --steps 7000 --lr 2e-4 --resume

rm -rf models/embedded
$didsee average-checkpoints --out models/embedded \
    $(for s in $(seq 2500 250 7000); do printf '%s/checkpoint-%07d ' "$WORK/refiner15" $s; done)
python3 - models/embedded/class_refiner/config.json <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
d["class_bias"] = [0.0, 0.0, 0.5, 0.25]
open(sys.argv[1], "w").write(json.dumps(d, indent=2) + "\n")
PY
echo "models/embedded updated; rebuild (cargo build --release -p didsee-service) to embed it, then:"
echo "  $didsee eval --dataset synthetic --root $WORK/heldout --backend didsee,didsee:model,fill --out $WORK/eval"
