#!/usr/bin/env bash
# The GPU path on a CUDA machine in one command: the embedded model's depth on the GPU against
# the CPU path (which the parity tests check against diffusers; fails above 1e-4 of the range),
# then per-stage timings of the embedded model and the SD2-size architecture (median of 5
# after a warm-up). It needs only the binary, no Rust: build it where Rust and nvcc are
# (docs/gpu.md) and copy the repository with it.
#
#   bash tools/gpu_bench.sh [DIDSEE_BINARY]   # default target/cuda/release/didsee
set -euo pipefail
cd "$(dirname "$0")/.."
didsee=${1:-target/cuda/release/didsee}
if [ ! -x "$didsee" ]; then
  echo "$didsee: no such binary; build it with" >&2
  echo "  CUDA_COMPUTE_CAP=80 cargo build --release -p didsee-service --features cuda --target-dir target/cuda" >&2
  exit 1
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
for size in "320 240" "640 480"; do
  set -- $size
  echo "== embedded model, $1x$2, against the CPU"
  "$didsee" bench model --device cuda --compare-cpu --width "$1" --height "$2" --batch 1 --repeats 5
  echo "== embedded model, $1x$2, with the class map"
  "$didsee" bench model --device cuda --semantic --width "$1" --height "$2" --batch 1 --batch 4 --repeats 5
done
for size in "320 240" "640 480"; do
  set -- $size
  echo "== SD2-size, random weights, $1x$2"
  "$didsee" bench model --device cuda --random-sd2 --width "$1" --height "$2" --batch 1 --repeats 5
done
