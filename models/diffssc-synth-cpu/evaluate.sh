#!/usr/bin/env bash
# Reproduces the README "Results" tables on the synthetic validation sequence 08 (seed 100):
# the paper's ablation rows and quality against sampler steps. Resumable (complete skips
# finished scans, calibrate skips existing gates: use a fresh OUT after the model or a gate
# changed, or stale rows are reused). Usage:
#   evaluate.sh DATA_ROOT RUNS_ROOT OUT [what: main|short|steps|all]
# Every row that generates points gets the same output steps: visibility carving, then a
# per-class support gate that `diffssc calibrate` fits for THAT row's model and stages on the
# training sequences 00 and 01 (never on 08), with the default output settings (DDIM 20,
# carving, diffusion semantics, completed scene); the A variants that change one of those
# settings (no carving, nearest-observed, generated only, other samplers / steps) use the A
# gate. OUT/gates/ keeps the gates.
#   main: input-only, B, C, A (the shipped default: observed scan + carved, gated generated
#   points), A without the gate, A without carving, A with nearest-observed classes, and A / B
#   with the generated points only (A also without the gate); short: C', D, E, F (60-step nets); steps: quality against
#   sampler steps.
set -euo pipefail
shopt -s inherit_errexit
DATA=$(realpath "${1:?dataset root}")
RUNS=$(realpath "${2:?training runs root (train.sh)}")
OUT=${3:?output folder}
WHAT=${4:-all}
DIFFSSC=${DIFFSSC:-diffssc}
THREADS=${THREADS:-2}
MODEL=$(dirname "$(realpath "$0")")
mkdir -p "$OUT/gt/sequences" "$OUT/models" "$OUT/ckpt" "$OUT/gates"
ln -sfn "$DATA/sequences/08" "$OUT/gt/sequences/08"   # score the val sequence only
VAL="$DATA/sequences/08"

score() {  # name -> name.kitti.json, name.pano.json
  for v in kitti pano; do
    $DIFFSSC evaluate --pred "$OUT/$1" --gt "$OUT/gt" --volume $v --json > "$OUT/$1.$v.json"
  done
}
run() {  # name model [complete args...]
  local name=$1 model=$2; shift 2
  $DIFFSSC complete "$VAL" --every 5 --model "$model" --out "$OUT/$name" --threads "$THREADS" --no-png "$@" > "$OUT/$name.log"
  score "$name"
}
gate() {  # name model stages -> OUT/gates/name.json, fitted on the training sequences 00 01
  local g="$OUT/gates/$1.json"
  [ -f "$g" ] || $DIFFSSC calibrate "$2" --data "$DATA" --sequences 00 01 --stages "$3" --threads "$THREADS" --out "$g" > "$OUT/gates/$1.log" || return 1
  echo "$g"
}
ablation_model() {  # config name -> exported model with that diffusion net
  local c=$1 ck="$OUT/ckpt/$1"
  mkdir -p "$ck"
  ln -sfn "$RUNS/synth-cpu/segmenter" "$ck/segmenter"
  ln -sfn "$RUNS/$c/diffusion" "$ck/diffusion"
  ln -sfn "$RUNS/synth-cpu/refiner" "$ck/refiner"
  [ -f "$OUT/models/$c/manifest.json" ] || $DIFFSSC export --checkpoints "$ck" --out "$OUT/models/$c" > /dev/null || return 1
  echo "$OUT/models/$c"
}

if [ "$WHAT" = main ] || [ "$WHAT" = all ]; then
  GA=$(gate A "$MODEL" full); GB=$(gate B "$MODEL" no-diffusion); GC=$(gate C "$MODEL" no-refine)
  run input "$MODEL" --stages input
  run B_no_diffusion "$MODEL" --stages no-diffusion --support-gate "$GB"
  run C_no_refine "$MODEL" --stages no-refine --support-gate "$GC"
  run A_full "$MODEL" --support-gate "$GA"
  run A_no_gate "$MODEL" --no-gate
  run A_no_carve "$MODEL" --no-carve --support-gate "$GA"
  run A_nearest "$MODEL" --semantics nearest-observed --support-gate "$GA"
  run A_generated "$MODEL" --generated-only --support-gate "$GA"
  run A_generated_no_gate "$MODEL" --generated-only --no-gate
  run B_generated "$MODEL" --stages no-diffusion --generated-only --support-gate "$GB"
fi
if [ "$WHAT" = short ] || [ "$WHAT" = all ]; then
  for c in short:C_short_cosine linear:D_linear sigmoid:E_sigmoid noreg:F_no_global_reg; do
    m=$(ablation_model "synth-cpu-${c%%:*}")
    g=$(gate "${c#*:}" "$m" no-refine)
    run "${c#*:}" "$m" --stages no-refine --support-gate "$g"
  done
fi
if [ "$WHAT" = steps ] || [ "$WHAT" = all ]; then
  GA=$(gate A "$MODEL" full)
  for n in 1 2 4 8 20 50; do
    run "steps_ddim_$n" "$MODEL" --sampler ddim --steps $n --support-gate "$GA"
  done
  for n in 4 8 20 50; do  # DPM-Solver++ 1 and 2 are DDIM 1 and 2 (first order without history)
    run "steps_dpmsolver++_$n" "$MODEL" --sampler dpmsolver++ --steps $n --support-gate "$GA"
  done
  for n in 4 20; do
    run "steps_ddim_${n}_generated_no_gate" "$MODEL" --sampler ddim --steps $n --generated-only --no-gate
  done
  ST="$MODEL/students/s2"  # the shipped distilled student (distill.sh), with its own gate
  if [ -f "$ST/manifest.json" ]; then
    run steps_student "$ST" --support-gate "$ST/support_gate.json"
    run steps_student_no_gate "$ST" --no-gate
    run steps_student_generated_no_gate "$ST" --generated-only --no-gate
  fi
fi
