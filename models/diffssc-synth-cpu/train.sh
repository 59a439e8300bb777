#!/usr/bin/env bash
# Reproduces the shipped synth-cpu model and the ablation nets (README "Results"): segmenter
# 400 steps, the shipped diffusion net 1600 steps (truncated cosine, K = 50), refiner 250 steps;
# the schedule / regularisation ablations (linear, sigmoid, noreg) and their cosine reference
# (short) train 60 steps each, all truncated at the same sigma_max ~= 0.55.
# Resumable: re-running continues every run from its last checkpoint (--resume).
# Usage: models/diffssc-synth-cpu/train.sh DATA_ROOT RUNS_ROOT   (2 queues, 1 thread each)
set -euo pipefail
DATA=${1:?dataset root (diffssc data synth output)}
RUNS=${2:?folder for the training runs}
CFG=$(dirname "$0")/configs
DIFFSSC=${DIFFSSC:-diffssc}
export OMP_NUM_THREADS=1
train() {  # net config
  local out="$RUNS/$2/$1" resume=()
  [ -f "$out/checkpoints/latest.json" ] && resume=(--resume)
  $DIFFSSC train "$1" --config "$CFG/$2.json" --data "$DATA" --out "$out" "${resume[@]}"
}
( train segmenter synth-cpu; train diffusion synth-cpu; train diffusion synth-cpu-linear ) &
q1=$!
( train refiner synth-cpu; train diffusion synth-cpu-short; train diffusion synth-cpu-sigmoid;
  train diffusion synth-cpu-noreg ) &
q2=$!
wait $q1 $q2
