#!/usr/bin/env bash
# Shards of the future-degree ablation (issue #18, experiments/configs/ablation_ref_degrees.json):
# every set of make_data.sh / make_real.sh prepared again with --fut-degree D, into <set>-degD.
# Needs the raw scenes of those two scripts (runs/ref/raw/...). A set already there is kept.
# Usage: bash experiments/reference/make_degree_data.sh [ROOT] [DEGREES]   (default runs/ref "5 7")
set -euo pipefail
ROOT=${1:-runs/ref}
DEGREES=${2:-5 7}
SHARED=${SHARED:-../shared}
PRIORS=${PRIORS:-$SHARED/data/priors}
REAL=$SHARED/data/real
WORKERS=${WORKERS:-2}
av2() {  # out raw split agents map [extra...]
  local out=$1 raw=$2 split=$3 agents=$4 map=$5; shift 5
  [ -f "$out/manifest.json" ] && return 0
  python -m data_prep av2 --raw "$raw" --out "$out" --priors "$PRIORS" --split "$split" \
      --workers "$WORKERS" --max-agents "$agents" --max-map-elements "$map" --no-progress "$@"
}
for D in $DEGREES; do
  F="--fut-degree $D"
  av2 "$ROOT/shards/train-32x96-deg$D" "$ROOT/raw/train" train 32 96 --shard-size 128 $F
  av2 "$ROOT/shards/val-spider-deg$D" "$ROOT/raw/val-spider" val 64 160 --shard-size 128 $F
  av2 "$ROOT/shards/val-mixed-deg$D" "$ROOT/raw/val-mixed" val 64 160 --shard-size 128 $F
  av2 "$ROOT/shards/sensor-deg$D" "$ROOT/raw/sensor" val 128 256 $F
  av2 "$ROOT/shards/a2-deg$D" "$REAL/argoverse2/motion_forecasting" val 64 160 $F
  if [ ! -f "$ROOT/shards/womd-deg$D/manifest.json" ]; then
    python -m data_prep waymo --raw "$REAL/womd/scenario_proto" --out "$ROOT/shards/womd-deg$D" \
        --priors "$PRIORS" --split val --max-agents 192 --max-map-elements 256 $F
  fi
done
echo "degree shards ready under $ROOT/shards"
