#!/usr/bin/env bash
# Reproduces the shipped synth-cpu model and the ablation nets (README "Results"): segmenter
# 400 steps, the shipped diffusion net 1400 steps of a 1600-step lr schedule (stopped there for
# the session's CPU budget; truncated cosine, K = 50), refiner 250 steps;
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
train() {  # net config [extra args]
  local net=$1 cfg=$2 out="$RUNS/$2/$1" resume=()
  shift 2
  [ -f "$out/checkpoints/latest.json" ] && resume=(--resume)
  $DIFFSSC train "$net" --config "$CFG/$cfg.json" --data "$DATA" --out "$out" "${resume[@]}" "$@"
}
( train segmenter synth-cpu; train diffusion synth-cpu --max-steps 1400; train diffusion synth-cpu-linear ) &
q1=$!
( train refiner synth-cpu; train diffusion synth-cpu-short; train diffusion synth-cpu-sigmoid;
  train diffusion synth-cpu-noreg ) &
q2=$!
wait $q1 $q2
