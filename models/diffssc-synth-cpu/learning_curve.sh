#!/usr/bin/env bash
# Learning curve of the diffusion net: for each listed optimiser step, export the checkpoint of
# that step (with the run's segmenter and refiner) and score on the synthetic val sequence 08
# (every EVERY-th frame, default 5 = the 12 GT frames) the full pipeline without the support
# gate (A ungated) and its generated points alone (ungated); the input scan once for reference.
# Resumable (finished rows are kept). Prints one JSON line per row to OUT/curve.jsonl.
# Usage: learning_curve.sh DATA_ROOT RUNS_ROOT OUT STEP [STEP ...]
set -euo pipefail
shopt -s inherit_errexit
DATA=$(realpath "${1:?dataset root}")
RUNS=$(realpath "${2:?training runs root (train.sh)}")
OUT=${3:?output folder}
shift 3
DIFFSSC=${DIFFSSC:-diffssc}
THREADS=${THREADS:-2}
EVERY=${EVERY:-5}
mkdir -p "$OUT/gt/sequences"
ln -sfn "$DATA/sequences/08" "$OUT/gt/sequences/08"
row() {  # name model step [complete args...]
  local name=$1 model=$2 step=$3; shift 3
  if [ ! -f "$OUT/$name.pano.json" ]; then
    $DIFFSSC complete "$DATA/sequences/08" --every "$EVERY" --model "$model" --out "$OUT/$name" --threads "$THREADS" "$@" > "$OUT/$name.log"
    for v in kitti pano; do
      $DIFFSSC evaluate --pred "$OUT/$name" --gt "$OUT/gt" --volume $v --json > "$OUT/$name.$v.json"
    done
  fi
  python3 -c "import json,sys; p=json.load(open('$OUT/$name.pano.json')); print(json.dumps({'row': '$name', 'step': $step, 'iou': round(p['iou'], 2), 'miou': round(p['miou'], 2)}))" >> "$OUT/curve.jsonl"
}
: > "$OUT/curve.jsonl"
for step in "$@"; do
  ck="$OUT/ckpt/step_$step" model="$OUT/models/step_$step"
  mkdir -p "$ck/diffusion"
  ln -sfn "$RUNS/synth-cpu/segmenter" "$ck/segmenter"
  ln -sfn "$RUNS/synth-cpu/refiner" "$ck/refiner"
  src=$(printf "%s/synth-cpu/diffusion/checkpoints/step_%08d" "$RUNS" "$step")
  cp "$src/model.safetensors" "$src/config.json" "$ck/diffusion/"
  [ -f "$model/manifest.json" ] || $DIFFSSC export --checkpoints "$ck" --out "$model" > /dev/null
  [ "$step" = "$1" ] && row input "$model" 0 --stages input
  row "A_no_gate_$step" "$model" "$step" --no-gate
  row "A_generated_no_gate_$step" "$model" "$step" --generated-only --no-gate
done
cat "$OUT/curve.jsonl"
