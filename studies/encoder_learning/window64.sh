#!/usr/bin/env bash
# docs/results/encoder_learning/window64/PLAN.md: DALI-S and DALI-S-χ with the paper's K = 64 (`--set window=64`),
# seeds 0-2, the study's training command, the instrument on each (long_runs.sh), one lane per variant; the K = 32
# baseline (the study of record's instrument output) copied beside them as k32_<run>_s<seed>; then the plan's rule.
# Resumable. Usage: studies/encoder_learning/window64.sh [RUNS_DIR]   (default /work/runs/window64)
set -uo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/encoder_learning/window64 runs=${1:-/work/runs/window64}
mkdir -p "$out/encoder"
for variant in dali-s dali-s-x; do
  name=ball_in_cup-catch_${variant}_featurized_double
  for s in 0 1 2; do
    [ -d "$out/encoder/k32_${name}_s$s" ] || cp -r "docs/results/encoder_learning/cross_study/encoder/${name}_s$s" "$out/encoder/k32_${name}_s$s"
  done
  (for s in 0 1 2; do studies/encoder_learning/long_runs.sh "$out" "$runs" "$variant" "--set window=64" "$s"; done) &
done
wait
for variant in dali-s dali-s-x; do
  name=ball_in_cup-catch_${variant}_featurized_double
  python studies/encoder_learning/decide.py "$out/encoder" "k32_$name:$name"
done | tee "$out/decision.txt"
