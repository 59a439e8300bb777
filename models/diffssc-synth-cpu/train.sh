#!/usr/bin/env bash
# Reproduces the shipped synth-cpu model (configs/synth-cpu.json): segmenter 400 steps, refiner
# 1500 steps, diffusion 4000 steps; the diffusion and refiner examples are 28 m crops drawn at
# the density of a 12000 x 4 point completion (data.crop_size). `ablations` trains the
# schedule / regularisation ablation nets of the previous release (60 steps each, their own
# configs). Resumable: re-running continues every run from its last checkpoint (--resume).
# Usage: models/diffssc-synth-cpu/train.sh DATA_ROOT RUNS_ROOT [main|ablations]
#   2 queues of 1 thread each (2 cores); on a GPU machine add DEVICE=cuda WORKERS=4.
set -euo pipefail
DATA=${1:?dataset root (diffssc data synth output)}
RUNS=${2:?folder for the training runs}
WHAT=${3:-main}
CFG=$(dirname "$0")/configs
DIFFSSC=${DIFFSSC:-diffssc}
DEVICE=${DEVICE:-auto}
WORKERS=${WORKERS:-0}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
train() {  # net config [extra args]
  local net=$1 cfg=$2 out="$RUNS/$2/$1" resume=()
  shift 2
  [ -f "$out/checkpoints/latest.json" ] && resume=(--resume)
  $DIFFSSC train "$net" --config "$CFG/$cfg.json" --data "$DATA" --out "$out" --device "$DEVICE" \
    --workers "$WORKERS" "${resume[@]}" "$@"
}
if [ "$WHAT" = main ]; then
  ( train segmenter synth-cpu; train refiner synth-cpu ) &
  q1=$!
  ( train diffusion synth-cpu ) &
  q2=$!
  wait $q1 $q2
else
  ( train diffusion synth-cpu-short; train diffusion synth-cpu-linear ) &
  q1=$!
  ( train diffusion synth-cpu-sigmoid; train diffusion synth-cpu-noreg ) &
  q2=$!
  wait $q1 $q2
fi
