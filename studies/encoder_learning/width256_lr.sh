#!/usr/bin/env bash
# docs/results/encoder_learning/width256_lr/PLAN.md: DALI-S at width 256 with lr_context 2.5e-4 (64 / 256 of 1e-3),
# seed 0 (long_runs.sh), against the width-256 screen's DALI-S (lr1e-3_*) and the study of record's (w64_*); then
# both rules (decide.py) into width256_lr/decision.txt. Resumable.
# Usage: studies/encoder_learning/width256_lr.sh [RUNS_DIR]   (default /work/runs/width256_lr)
set -uo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/encoder_learning/width256_lr runs=${1:-/work/runs/width256_lr}
name=ball_in_cup-catch_dali-s_featurized_double
mkdir -p "$out/encoder"
[ -d "$out/encoder/lr1e-3_${name}_s0" ] || cp -r "docs/results/encoder_learning/width256/encoder/${name}_s0" "$out/encoder/lr1e-3_${name}_s0"
[ -d "$out/encoder/w64_${name}_s0" ] || cp -r "docs/results/encoder_learning/cross_study/encoder/${name}_s0" "$out/encoder/w64_${name}_s0"
studies/encoder_learning/long_runs.sh "$out" "$runs" dali-s "--set agent.encoder_hidden=256 --set agent.lr_context=2.5e-4" 0
python studies/encoder_learning/decide.py "$out/encoder" "lr1e-3_$name:$name" "w64_$name:$name" | tee "$out/decision.txt"
