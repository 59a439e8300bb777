#!/usr/bin/env bash
# Distils the shipped teacher (DDIM 20) into few-step students, round by round
# (docs/sampler_derivation.md Sec. 7): s4 = 20 -> 4 steps from the teacher
# (configs/synth-cpu-s4.json, 400 optimiser steps), then progressive rounds s2 = 4 -> 2 from s4
# and s1 = 2 -> 1 from s2 (configs/synth-cpu-s2.json, synth-cpu-s1.json; their distill.teacher
# is set here to the previous round's run), then s2r: s2 refined against the teacher's own DDIM
# 20 chain (configs/synth-cpu-s2-refine.json: the landing step weights and balanced channels,
# every training scan, 300 optimiser steps from s2). s2r is the shipped student (students/s2). The
# progressive rounds stop at step ROUND_STEPS (default 100, as shipped and measured; the lr
# schedule follows the configs' 150). After each round the student is exported beside the
# teacher, its support gate is fitted on the training sequences 00 01 (as the teacher's) and it
# is scored on the synthetic val sequence 08 (12 GT frames): A with its gate, A without the
# gate, the generated points alone without the gate, plus the learning curve of s4 at the listed
# optimiser steps (ungated rows). s4, s2 and s1 are written under OUT/models. ROUNDS="s2" (default
# "s2 s1") limits the progressive rounds. Resumable: each round continues from its last
# checkpoint (--resume), finished rows are kept (use a fresh OUT after a student changed, or
# stale rows are reused).
# Usage (from the repository root): models/diffssc-synth-cpu/distill.sh DATA_ROOT RUNS_ROOT OUT [S4_STEP ...]
set -euo pipefail
shopt -s inherit_errexit
DATA=$(realpath "${1:?dataset root (diffssc data synth output)}")
RUNS=$(realpath -m "${2:?folder for the training runs}")
OUT=$(realpath -m "${3:?output folder of the scores}")
shift 3
HERE=$(dirname "$0")
DIFFSSC=${DIFFSSC:-diffssc}
THREADS=${THREADS:-2}
CURVE=("$@")
mkdir -p "$RUNS" "$OUT/gt/sequences" "$OUT/models" "$OUT/gates"
ln -sfn "$DATA/sequences/08" "$OUT/gt/sequences/08"

train_round() {  # round teacher-run [train args] -> RUNS/synth-cpu-ROUND/distill (the config with its teacher set)
  local round=$1 teacher=$2 cfg="$HERE/configs/synth-cpu-$1.json" run="$RUNS/synth-cpu-$1/distill" resume=()
  shift 2
  if [ -n "$teacher" ]; then
    python3 -c "import json, os, sys; d = json.load(open(sys.argv[1])); d['base'] = os.path.realpath(os.path.join(os.path.dirname(sys.argv[1]), d['base'])); d['distill']['teacher'] = sys.argv[2]; json.dump(d, open(sys.argv[3], 'w'), indent=2)" \
      "$cfg" "$teacher" "$RUNS/synth-cpu-$round.json"
    cfg="$RUNS/synth-cpu-$round.json"
  fi
  if [ -f "$run/checkpoints/latest.json" ]; then  # --resume continues the run from its own weights: no --init
    resume=(--resume)
    if [ "${1:-}" = --init ]; then shift 2; fi
  fi
  $DIFFSSC train distill --config "$cfg" --data "$DATA" --out "$run" "${resume[@]}" "$@"
}
export_student() {  # run checkpoint-folder dest -> a student model folder beside the teacher
  local ck="$OUT/ckpt/$(basename "$3")"
  mkdir -p "$ck/diffusion"
  cp "$2"/{model.safetensors,config.json} "$ck/diffusion/"
  $DIFFSSC export --checkpoints "$ck" --base "$HERE" --out "$3" > /dev/null
}
row() {  # name model [complete args...] -> OUT/name.{kitti,pano}.json, a line of OUT/curve.jsonl
  local name=$1 model=$2; shift 2
  if [ ! -f "$OUT/$name.pano.json" ]; then
    $DIFFSSC complete "$DATA/sequences/08" --every 5 --model "$model" --out "$OUT/$name" --threads "$THREADS" --no-png "$@" > "$OUT/$name.log"
    for v in kitti pano; do
      $DIFFSSC evaluate --pred "$OUT/$name" --gt "$OUT/gt" --volume $v --json > "$OUT/$name.$v.json"
    done
  fi
  python3 -c "import json; p = json.load(open('$OUT/$name.pano.json')); k = json.load(open('$OUT/$name.kitti.json')); print(json.dumps({'row': '$name', 'pano': [round(p['iou'], 2), round(p['miou'], 2)], 'kitti': [round(k['iou'], 2), round(k['miou'], 2)]}))" >> "$OUT/curve.jsonl"
}
score() {  # name model: its own gate (fitted on 00 01), then the three rows
  local g="$2/support_gate.json"
  [ -f "$g" ] || $DIFFSSC calibrate "$2" --data "$DATA" --sequences 00 01 --stages full --threads "$THREADS" > "$OUT/gates/$1.log"
  row "$1_A" "$2" --support-gate "$g"
  row "$1_no_gate" "$2" --no-gate
  row "$1_generated_no_gate" "$2" --generated-only --no-gate
}
latest() { python3 -c "import json, sys; print(sys.argv[1] + '/checkpoints/' + json.load(open(sys.argv[1] + '/checkpoints/latest.json'))['dir'])" "$1"; }

: > "$OUT/curve.jsonl"
row teacher_ddim4_no_gate "$HERE" --steps 4 --no-gate
row teacher_ddim4_generated_no_gate "$HERE" --steps 4 --generated-only --no-gate
train_round s4 ""
for step in "${CURVE[@]}"; do  # the learning curve of round s4 (ungated)
  m="$OUT/models/s4_step_$step"
  [ -f "$m/manifest.json" ] || export_student s4 "$(printf "%s/synth-cpu-s4/distill/checkpoints/step_%08d" "$RUNS" "$step")" "$m"
  row "s4_step_${step}_no_gate" "$m" --no-gate
  row "s4_step_${step}_generated_no_gate" "$m" --generated-only --no-gate
done
[ -f "$OUT/models/s4/manifest.json" ] || export_student s4 "$(latest "$RUNS/synth-cpu-s4/distill")" "$OUT/models/s4"
score s4 "$OUT/models/s4"
prev="$RUNS/synth-cpu-s4/distill"
for round in ${ROUNDS:-s2 s1}; do
  dest="$OUT/models/$round"
  train_round $round "$prev" --max-steps "${ROUND_STEPS:-100}"  # as measured: 100 of the configs' 150 steps
  [ -f "$dest/manifest.json" ] || export_student $round "$(latest "$RUNS/synth-cpu-$round/distill")" "$dest"
  score $round "$dest"
  prev="$RUNS/synth-cpu-$round/distill"
done
# s2r: s2 refined against the teacher's DDIM 20 (its config names the teacher); --init only on its first start
train_round s2-refine "" --init "$(latest "$RUNS/synth-cpu-s2/distill")"
[ -f "$HERE/students/s2/manifest.json" ] || export_student s2r "$(latest "$RUNS/synth-cpu-s2-refine/distill")" "$HERE/students/s2"
score s2r "$HERE/students/s2"
cat "$OUT/curve.jsonl"
