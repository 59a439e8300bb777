#!/usr/bin/env bash
# Trains the segmenter of the shipped model on two synthetic worlds: the streets of train.sh
# (DATA, sequences 00-05) and the same six seeds in the segmenter's world (world_segmenter.json:
# the measured remission of real scans, the HDL-64E's two laser blocks, curbs, hedges, trees,
# vegetation lots, porous foliage; docs/data.md), written as sequences 20-25. Both go into one
# dataset root of links, RUNS/segmenter_data. Resumable.
# Usage: models/diffssc-synth-cpu/segmenter.sh DATA RUNS   (then export as in the model card)
set -euo pipefail
DATA=$(realpath "${1:?dataset root of train.sh}")
RUNS=$(realpath "${2:?folder for the training runs}")
HERE=$(dirname "$(realpath "$0")")
DIFFSSC=${DIFFSSC:-diffssc}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-2}
WORLD=$RUNS/segmenter_world
MIX=$RUNS/segmenter_data/sequences
mkdir -p "$MIX"
for s in 0 1 2 3 4 5; do
  [ -d "$WORLD/sequences/2$s/velodyne" ] || $DIFFSSC data synth --out "$WORLD" --sequences 1 --frames 60 --seed $s \
    --first-sequence $((20 + s)) --no-gt --world "$HERE/world_segmenter.json"
  ln -sfn "$DATA/sequences/0$s" "$MIX/0$s"
  ln -sfn "$WORLD/sequences/2$s" "$MIX/2$s"
done
out=$RUNS/synth-cpu-segmenter/segmenter resume=()
[ -f "$out/checkpoints/latest.json" ] && resume=(--resume)
$DIFFSSC train segmenter --config "$HERE/configs/synth-cpu-segmenter.json" --data "$RUNS/segmenter_data" --out "$out" "${resume[@]}"
