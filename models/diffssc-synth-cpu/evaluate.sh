#!/usr/bin/env bash
# Reproduces the README "Results" tables on the synthetic validation sequence 08 (seed 100):
# the paper's ablation rows and quality against sampler steps. Resumable (complete skips
# finished scans). Usage: evaluate.sh DATA_ROOT RUNS_ROOT OUT [what: main|short|steps|all]
#   main: input-only, B, C, A with the shipped model (the default output: completed scene =
#   observed scan + generated points after visibility carving), A without carving, and A / B
#   with the generated points only; short: C', D, E, F (60-step nets); steps: quality against
#   sampler steps.
set -euo pipefail
DATA=$(realpath "${1:?dataset root}")
RUNS=$(realpath "${2:?training runs root (train.sh)}")
OUT=${3:?output folder}
WHAT=${4:-all}
DIFFSSC=${DIFFSSC:-diffssc}
THREADS=${THREADS:-2}
MODEL=$(dirname "$(realpath "$0")")
mkdir -p "$OUT/gt/sequences" "$OUT/models" "$OUT/ckpt"
ln -sfn "$DATA/sequences/08" "$OUT/gt/sequences/08"   # score the val sequence only
VAL="$DATA/sequences/08"

score() {  # name -> name.kitti.json, name.pano.json
  for v in kitti pano; do
    $DIFFSSC evaluate --pred "$OUT/$1" --gt "$OUT/gt" --volume $v --json > "$OUT/$1.$v.json"
  done
}
run() {  # name model [complete args...]
  local name=$1 model=$2; shift 2
  $DIFFSSC complete "$VAL" --every 5 --model "$model" --out "$OUT/$name" --threads "$THREADS" "$@" > "$OUT/$name.log"
  score "$name"
}
ablation_model() {  # config name -> exported model with that diffusion net
  local c=$1 ck="$OUT/ckpt/$1"
  mkdir -p "$ck"
  ln -sfn "$RUNS/synth-cpu/segmenter" "$ck/segmenter"
  ln -sfn "$RUNS/$c/diffusion" "$ck/diffusion"
  ln -sfn "$RUNS/synth-cpu/refiner" "$ck/refiner"
  [ -f "$OUT/models/$c/manifest.json" ] || $DIFFSSC export --checkpoints "$ck" --out "$OUT/models/$c" > /dev/null
  echo "$OUT/models/$c"
}

if [ "$WHAT" = main ] || [ "$WHAT" = all ]; then
  run input "$MODEL" --stages input
  run B_no_diffusion "$MODEL" --stages no-diffusion
  run C_no_refine "$MODEL" --stages no-refine
  run A_full "$MODEL"
  run A_nearest "$MODEL" --semantics nearest-observed
  run A_no_carve "$MODEL" --no-carve
  run A_generated "$MODEL" --generated-only
  run B_generated "$MODEL" --stages no-diffusion --generated-only
fi
if [ "$WHAT" = short ] || [ "$WHAT" = all ]; then
  run C_short_cosine "$(ablation_model synth-cpu-short)" --stages no-refine
  run D_linear "$(ablation_model synth-cpu-linear)" --stages no-refine
  run E_sigmoid "$(ablation_model synth-cpu-sigmoid)" --stages no-refine
  run F_no_global_reg "$(ablation_model synth-cpu-noreg)" --stages no-refine
fi
if [ "$WHAT" = steps ] || [ "$WHAT" = all ]; then
  for s in ddim dpmsolver++; do
    for n in 5 10 20 50; do
      run "steps_${s}_$n" "$MODEL" --sampler $s --steps $n
    done
  done
fi
