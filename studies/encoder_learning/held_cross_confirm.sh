#!/usr/bin/env bash
# docs/results/encoder_learning/held_cross_confirm/PLAN.md: DALI-S-χ with the held-ĉ L_cross at every step, seeds
# 3-5, the study's training command, the instrument on each (long_runs.sh); the baseline (the study's DALI-S-χ seeds
# 0-2 with the defaults) copied beside them as default_s0..2; then the plan's rule (decide.py --unpaired).
# Usage: studies/encoder_learning/held_cross_confirm.sh [RUNS_DIR]   (default /work/runs/held_cross_confirm)
set -uo pipefail
cd "$(dirname "$0")/../.."
out=docs/results/encoder_learning/held_cross_confirm
mkdir -p "$out/encoder"
for s in 0 1 2; do
  [ -d "$out/encoder/default_s$s" ] || cp -r "docs/results/encoder_learning/held_study/encoder/ball_in_cup-catch_dali-s-x_featurized_double_s$s" "$out/encoder/default_s$s"
done
studies/encoder_learning/long_runs.sh "$out" "${1:-/work/runs/held_cross_confirm}" dali-s-x \
  "--set agent.cross_targets=all --set agent.cross_context=held" 3 4 5
python studies/encoder_learning/decide.py "$out/encoder" default:ball_in_cup-catch_dali-s-x_featurized_double \
  --unpaired | tee "$out/decision.txt"
