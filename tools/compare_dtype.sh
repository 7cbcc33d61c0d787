#!/usr/bin/env bash
# The depth difference --dtype bf16 makes against f32, frame by frame, through two daemons on
# the same model: tools/compare_dtype.sh FRAMES_DIR [N] [--model DIR]
#
# FRAMES_DIR is a `didsee synth` folder (e.g. `didsee synth --out heldout --count 200 --seed 2`).
# For each of the first N frames (default: all) it runs `didsee complete` against both daemons,
# with the network's own depth (`--output model`) and the fused one (the default), and prints
# the largest and the mean absolute difference of depth.npy per output over all frames, and
# how many pixels differ by more than 1 cm.
# Needs python3 with numpy; the CPU must have AVX512-BF16.
set -euo pipefail
root=$1; shift
n=
if [ $# -gt 0 ] && [[ $1 != --* ]]; then n=$1; shift; fi
bin=${DIDSEE_BIN:-target/release/didsee}
work=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$work"' EXIT
declare -A pid
for dtype in f32 bf16; do
  "$bin" serve --service "didsee/compare-$dtype" --dtype "$dtype" "$@" > "$work/$dtype.log" 2>&1 &
  pid[$dtype]=$!
done
frames=$(ls "$root" | sed -n 's/_rgb\.png$//p' | sort)
for dtype in f32 bf16; do  # both daemons load the model
  until "$bin" status --service "didsee/compare-$dtype" > /dev/null 2>&1; do
    if ! kill -0 "${pid[$dtype]}" 2>/dev/null; then
      echo "the --dtype $dtype daemon stopped:" >&2; cat "$work/$dtype.log" >&2; exit 1
    fi
    sleep 0.5
  done
done
if [ -n "$n" ]; then frames=$(echo "$frames" | head -n "$n"); fi
scale=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['depth_scale_m'])" "$root/dataset.json")
for f in $frames; do
  for dtype in f32 bf16; do
    for output in model fused; do
      "$bin" complete --service "didsee/compare-$dtype" --timeout 300 --output "$output" \
        --rgb "$root/${f}_rgb.png" --depth "$root/${f}_depth_raw.png" --depth-scale "$scale" \
        --out "$work/$f/$dtype-$output" > /dev/null
    done
  done
done
python3 - "$work" $frames <<'PY'
import sys
import numpy as np
work, frames = sys.argv[1], sys.argv[2:]
for output in ("model", "fused"):
    worst, total, count, moved = 0.0, 0.0, 0, 0
    for f in frames:
        a = np.load(f"{work}/{f}/f32-{output}/depth.npy")
        b = np.load(f"{work}/{f}/bf16-{output}/depth.npy")
        d = np.abs(a.astype(np.float64) - b)
        d = d[np.isfinite(d)]
        worst, total, count = max(worst, d.max()), total + d.sum(), count + d.size
        moved += int((d > 0.01).sum())
    print(f"--output {output}: {len(frames)} frames, largest |bf16 - f32| {worst * 1e3:.3f} mm, "
          f"mean {total / count * 1e3:.4f} mm, {moved} of {count} pixels apart by more than 1 cm")
PY
