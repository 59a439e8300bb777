#!/usr/bin/env bash
# Trains the segmenter of the shipped model on two synthetic worlds: the streets of train.sh
# (DATA, sequences 00-05) and the same six seeds in the segmenter's world (world_segmenter.json:
# the measured remission of real scans, the HDL-64E's two laser blocks, curbs, hedges, trees,
# vegetation lots, porous foliage; docs/data.md), written as sequences 20-25. Both go into one
# dataset root of links, RUNS/segmenter_data. Three stages, each resumable, 1 thread:
#   1. configs/synth-cpu-segmenter.json: 3000 steps from scratch with the light augmentations
#      (yaw rotation, flips, scale 0.05, remission jitter 0.03 and gain 0.1), about 33 min;
#   2. configs/synth-cpu-segmenter-tilt.json: 1200 steps from stage 1 (lr 1e-3) with roll / pitch
#      tilt 2 deg and a global shift of sigma 0.1 m added, about 13 min;
#   3. configs/synth-cpu-segmenter-plain.json: 400 steps from stage 2 (lr 2e-4) on the scans as
#      they are, no augmentation, about 4 min: the augmented stages leave the classes of the
#      unaugmented geometry (ego height, level ground) a little worse; this stage wins them back.
# The shipped segmenter (1.3) is stage 3: RUNS/synth-cpu-segmenter-plain/segmenter.
# Usage: models/diffssc-synth-cpu/segmenter.sh DATA RUNS   (then export as in the model card)
set -euo pipefail
DATA=$(realpath "${1:?dataset root of train.sh}")
RUNS=$(realpath "${2:?folder for the training runs}")
HERE=$(dirname "$(realpath "$0")")
DIFFSSC=${DIFFSSC:-diffssc}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}  # the shipped runs: 1 thread (float-level differences across counts)
WORLD=$RUNS/segmenter_world
MIX=$RUNS/segmenter_data/sequences
mkdir -p "$MIX"
for s in 0 1 2 3 4 5; do
  [ -d "$WORLD/sequences/2$s/velodyne" ] || $DIFFSSC data synth --out "$WORLD" --sequences 1 --frames 60 --seed $s \
    --first-sequence $((20 + s)) --no-gt --world "$HERE/world_segmenter.json"
  ln -sfn "$DATA/sequences/0$s" "$MIX/0$s"
  ln -sfn "$WORLD/sequences/2$s" "$MIX/2$s"
done
stage() {  # name [previous-stage]: one resumable training run of configs/NAME.json on the two worlds,
  # into RUNS/NAME, started from the previous stage's segmenter (--init) unless it resumes
  local name=$1 out=$RUNS/$1/segmenter start=()
  if [ -f "$out/checkpoints/latest.json" ]; then start=(--resume)
  elif [ -n "${2:-}" ]; then start=(--init "$RUNS/$2/segmenter"); fi
  $DIFFSSC train segmenter --config "$HERE/configs/$name.json" --data "$RUNS/segmenter_data" --out "$out" "${start[@]}"
}
stage synth-cpu-segmenter
stage synth-cpu-segmenter-tilt synth-cpu-segmenter
stage synth-cpu-segmenter-plain synth-cpu-segmenter-tilt
