#!/usr/bin/env bash
# Distils the shipped teacher (DDIM 20) into the 4-step student students/s4
# (configs/synth-cpu-s4.json: one round 20 -> 4, docs/sampler_derivation.md Sec. 7), exports it
# beside the teacher, fits its support gate on the training sequences 00 01 and scores its
# learning curve on the synthetic val sequence 08 (12 GT frames): for each listed optimiser
# step, the student of that step without the gate (A ungated) and its generated points alone.
# Resumable: training continues from its last checkpoint (--resume), finished rows are kept (use a
# fresh OUT after the student changed, or stale rows are reused).
# Usage (from the repository root): models/diffssc-synth-cpu/distill.sh DATA_ROOT RUNS_ROOT OUT [STEP ...]
#   the last STEP (default: the config's max_steps) is exported to models/diffssc-synth-cpu/students/s4.
set -euo pipefail
shopt -s inherit_errexit
DATA=$(realpath "${1:?dataset root (diffssc data synth output)}")
RUNS=${2:?folder for the training run}
OUT=${3:?output folder of the scores}
shift 3
HERE=$(dirname "$0")
CFG=$HERE/configs/synth-cpu-s4.json
DIFFSSC=${DIFFSSC:-diffssc}
THREADS=${THREADS:-2}
STEPS=("$@")
[ ${#STEPS[@]} -gt 0 ] || STEPS=("$(python3 -c "import json; print(json.load(open('$CFG'))['training']['distill']['max_steps'])")")
RUN="$RUNS/synth-cpu-s4/distill"
resume=()
[ -f "$RUN/checkpoints/latest.json" ] && resume=(--resume)
$DIFFSSC train distill --config "$CFG" --data "$DATA" --out "$RUN" "${resume[@]}"

mkdir -p "$OUT/gt/sequences" "$OUT/models" "$OUT/gates"
ln -sfn "$DATA/sequences/08" "$OUT/gt/sequences/08"
row() {  # name model step [complete args...] -> OUT/name.{kitti,pano}.json, a line of OUT/curve.jsonl
  local name=$1 model=$2 step=$3; shift 3
  if [ ! -f "$OUT/$name.pano.json" ]; then
    $DIFFSSC complete "$DATA/sequences/08" --every 5 --model "$model" --out "$OUT/$name" --threads "$THREADS" "$@" > "$OUT/$name.log"
    for v in kitti pano; do
      $DIFFSSC evaluate --pred "$OUT/$name" --gt "$OUT/gt" --volume $v --json > "$OUT/$name.$v.json"
    done
  fi
  python3 -c "import json; p=json.load(open('$OUT/$name.pano.json')); print(json.dumps({'row': '$name', 'step': $step, 'iou': round(p['iou'], 2), 'miou': round(p['miou'], 2)}))" >> "$OUT/curve.jsonl"
}
student() {  # step folder -> a student model folder of that step, beside the teacher
  local step=$1 dest=$2 ck="$OUT/ckpt/step_$1"
  mkdir -p "$ck/diffusion"
  cp "$(printf "%s/checkpoints/step_%08d" "$RUN" "$step")"/{model.safetensors,config.json} "$ck/diffusion/"
  $DIFFSSC export --checkpoints "$ck" --base "$HERE" --out "$dest" > /dev/null
}
: > "$OUT/curve.jsonl"
row teacher_ddim4_no_gate "$HERE" 0 --steps 4 --no-gate
row teacher_ddim4_generated_no_gate "$HERE" 0 --steps 4 --generated-only --no-gate
last=${STEPS[-1]}
for step in "${STEPS[@]}"; do
  model="$HERE/students/step_$step"
  [ "$step" = "$last" ] && model="$HERE/students/s4"
  student "$step" "$model"
  row "s4_no_gate_$step" "$model" "$step" --no-gate
  row "s4_generated_no_gate_$step" "$model" "$step" --generated-only --no-gate
  [ "$step" = "$last" ] || rm -rf "$model"
done
# the shipped student's own gate (fitted on the training sequences, as the teacher's), then row A
G="$HERE/students/s4/support_gate.json"
[ -f "$G" ] || $DIFFSSC calibrate "$HERE/students/s4" --data "$DATA" --sequences 00 01 --stages full --threads "$THREADS" > "$OUT/gates/s4.log"
row s4_A "$HERE/students/s4" "$last"
cat "$OUT/curve.jsonl"
