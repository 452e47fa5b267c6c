#!/usr/bin/env bash
# Scores of the reference model (issue #18) for its model card: every evaluation set (the held-out
# spider split also at the 32 / 96 caps every earlier SUMO number in BENCHMARKS.md used) with the
# model, constant velocity and logged replay; 32 samples x 10 DDIM steps, WOSAC 2024, seed 0.
# Usage: bash experiments/reference/evaluate.sh MODEL [ROOT] [OUT]
#   MODEL: a shipped model name (sumo-ref-s), an export or a run directory.
set -euo pipefail
MODEL=$1
ROOT=${2:-runs/ref}
OUT=${3:-$ROOT/eval}
for set in val-spider-32x96 val-spider val-mixed sensor a2 womd; do
  python -m experiments.eval --checkpoint "$MODEL" --shards "$ROOT/shards/$set" --samples 32 \
      --ddim-steps 10 --wosac-config 2024 --baselines cv,replay --batch-size 4 --seed 0 \
      --plots 2 --no-progress --out "$OUT/$set" > /dev/null
  echo "evaluated $set -> $OUT/$set"
done
