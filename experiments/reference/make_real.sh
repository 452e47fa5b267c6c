#!/usr/bin/env bash
# The real evaluation sets of the reference model (issue #18): the 12 AV2 sensor-log windows of
# the demo (stride 20), the real A2 scenario and the two WOMD scenes, at caps that drop nothing
# (sensor logs up to 106 agents / 237 map elements; WOMD 189 / 212; A2 38 / 83).
# Usage: bash experiments/reference/make_real.sh [ROOT]   (default runs/ref)
set -euo pipefail
ROOT=${1:-runs/ref}
SHARED=${SHARED:-../shared}
PRIORS=${PRIORS:-$SHARED/data/priors}
REAL=$SHARED/data/real
mkdir -p "$ROOT/raw" "$ROOT/shards"
python -m data_prep av2-sensor --logs "$REAL/argoverse2/sensor_logs" --out "$ROOT/raw/sensor" \
    --stride 20
python -m data_prep av2 --raw "$ROOT/raw/sensor" --out "$ROOT/shards/sensor" --priors "$PRIORS" \
    --split val --workers 2 --max-agents 128 --max-map-elements 256 --no-progress
python -m data_prep av2 --raw "$REAL/argoverse2/motion_forecasting" --out "$ROOT/shards/a2" \
    --priors "$PRIORS" --split val --workers 1 --max-agents 64 --max-map-elements 160 --no-progress
python -m data_prep waymo --raw "$REAL/womd/scenario_proto" --out "$ROOT/shards/womd" \
    --priors "$PRIORS" --split val --max-agents 192 --max-map-elements 256
echo "real evaluation shards ready under $ROOT/shards"
