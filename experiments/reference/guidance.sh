#!/usr/bin/env bash
# Guidance measurements of issue #17 with the reference model: collision + off-road guidance
# weight sweeps in both modes on 24 held-out spider scenes (32 / 96 caps), and guided vs
# unguided on the real sets; 32 samples x 10 DDIM steps, WOSAC 2024, seed 0.
# Usage: bash experiments/reference/guidance.sh MODEL [ROOT] [OUT] [WEIGHT]
set -euo pipefail
MODEL=$1
ROOT=${2:-runs/ref}
OUT=${3:-$ROOT/guidance}
WEIGHT=${4:-1}
HERE=$(dirname "$0")
for mode in x0 full; do
  python -m experiments.sweep --checkpoint "$MODEL" --shards "$ROOT/shards/val-spider-32x96" \
      --subset "$HERE/spider24.txt" --samples 32 --ddim-steps 10 --batch-size 4 --seed 0 \
      --guide collision,offroad --guide-weights 0,0.1,1,10 --guide-mode "$mode" \
      --quiet --out "$OUT/sweep-$mode" > /dev/null
  echo "swept $mode -> $OUT/sweep-$mode"
done
for set in sensor a2 womd; do
  for mode in x0 full; do
    python -m experiments.eval --checkpoint "$MODEL" --shards "$ROOT/shards/$set" --samples 32 \
        --ddim-steps 10 --wosac-config 2024 --baselines cv --batch-size 4 --seed 0 --plots 1 \
        --guide "collision=$WEIGHT,offroad=$WEIGHT" --guide-mode "$mode" --no-progress \
        --out "$OUT/$set-$mode" > /dev/null
    echo "evaluated $set ($mode) -> $OUT/$set-$mode"
  done
done
