#!/usr/bin/env bash
# Training of the reference model (issue #18) on the data of make_data.sh: config S (763,116
# parameters), the recipe of BENCHMARKS "A run that beats constant velocity" (v-prediction, 3 m
# diffusion units, EMA 0.998, lr 1e-3, per-step warmup + cosine), 3,600 updates of batch 8.
# Usage: bash experiments/reference/train.sh [ROOT] [WORKDIR]   (rerun to resume)
set -euo pipefail
ROOT=${1:-runs/ref}
WORKDIR=${2:-$ROOT/model}
RESUME=()
[ -d "$WORKDIR/checkpoints" ] && RESUME=(--resume)
python -m experiments.train --shards "$ROOT/shards/train-32x96" --workdir "$WORKDIR" --config S \
  --val-shards "$ROOT/shards/val-mixed-32x96" --val-batches 8 --no-progress "${RESUME[@]}" \
  --set data.max_agents=32 --set data.max_map_elements=96 \
  --set model.x0_scale=3.0 --set model.prediction=v --set train.ema_decay=0.998 \
  --set train.lr=0.001 --set train.batch_size=8 --set train.schedule_granularity=step \
  --set train.steps_per_epoch=100 --set train.epochs=36 --set train.warmup_epochs=2 \
  --set train.log_every=50 --set train.eval_every=500 --set train.checkpoint_every=250 \
  --set train.keep_checkpoints=3
