#!/usr/bin/env bash
# Data of the reference model (issue #18): SUMO traffic on three networks for training (two
# synthetic, grid and random, and the Braunschweig city extract), held-out scenes of new seeds on
# those and on two networks never trained on (the Berlin city extract, and `spider`: seed 1, 60
# scenes, the split every earlier SUMO number in BENCHMARKS.md is on).
# Usage: bash experiments/reference/make_data.sh [ROOT]   (default runs/ref; reruns resume)
set -euo pipefail
ROOT=${1:-runs/ref}
PRIORS=${PRIORS:-../shared/data/priors}
WORKERS=${WORKERS:-2}
BIG="--max-agents 64 --max-map-elements 160"
mkdir -p "$ROOT/raw" "$ROOT/shards"
gen() {  # name network seed scenes
  [ -f "$ROOT/raw/$1.done" ] && return 0
  python -m data_prep sumo --out "$ROOT/raw/$1" --network "$2" --seed "$3" --scenes "$4" \
      --workers "$WORKERS" --no-progress
  touch "$ROOT/raw/$1.done"
}
prep() {  # name split
  python -m data_prep av2 --raw "$ROOT/raw/$1" --out "$ROOT/shards/$1" --priors "$PRIORS" \
      --split "$2" --workers "$WORKERS" $BIG --shard-size 128 --no-progress
}
# training: 1,000 scenes
gen train-grid grid 10 400
gen train-random random 11 400
gen train-braunschweig braunschweig 12 200
# held out: new seeds of the training networks, and two unseen networks (berlin, spider)
gen val-mixed-grid grid 20 15
gen val-mixed-random random 21 15
gen val-mixed-braunschweig braunschweig 22 15
gen val-mixed-berlin berlin 23 15
gen val-spider spider 1 60
# one folder per split (scenario ids name their network): links to the generated scenes
link() {  # target sources...
  local t="$ROOT/raw/$1"; shift; mkdir -p "$t"
  for s in "$@"; do for d in "$ROOT/raw/$s"/*/; do ln -sfn "$(realpath "$d")" "$t/$(basename "$d")"; done; done
}
link train train-grid train-random train-braunschweig
link val-mixed val-mixed-grid val-mixed-random val-mixed-braunschweig val-mixed-berlin
# training-size copies (32 agents / 96 map elements, the caps the reference model trains at;
# the nearest agents and elements are kept, the manifest counts what was dropped)
SMALL="--max-agents 32 --max-map-elements 96"
prep_small() {  # name split
  python -m data_prep av2 --raw "$ROOT/raw/$1" --out "$ROOT/shards/$1-32x96" --priors "$PRIORS" \
      --split "$2" --workers "$WORKERS" $SMALL --shard-size 128 --no-progress
}
prep_small train train
prep_small val-mixed val
prep_small val-spider val
echo "training-size shards ready under $ROOT/shards"
# evaluation shards (64 agents / 160 map elements: nothing dropped on most scenes)
prep val-mixed val
prep val-spider val
echo "reference data (64 x 160) ready under $ROOT"
