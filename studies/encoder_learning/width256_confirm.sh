#!/usr/bin/env bash
# docs/results/encoder_learning/width256/PLAN.md, "Confirmation": DALI-S-χ at the paper's encoder width 256, seeds 1
# and 2 (two at a time, long_runs.sh), beside the screen's seed 0; the study of record's seeds 1 and 2 copied as
# w64_*; then the rule over seeds 0-2 (decide.py) into width256/confirmation.txt. Resumable.
# Usage: studies/encoder_learning/width256_confirm.sh [RUNS_DIR]   (default /work/runs/width256)
set -uo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/encoder_learning/width256 runs=${1:-/work/runs/width256}
name=ball_in_cup-catch_dali-s-x_featurized_double
for s in 1 2; do
  [ -d "$out/encoder/w64_${name}_s$s" ] || cp -r "docs/results/encoder_learning/cross_study/encoder/${name}_s$s" "$out/encoder/w64_${name}_s$s"
done
studies/encoder_learning/long_runs.sh "$out" "$runs" dali-s-x "--set agent.encoder_hidden=256" 1 2
python studies/encoder_learning/decide.py "$out/encoder" "w64_$name:$name" | tee "$out/confirmation.txt"
