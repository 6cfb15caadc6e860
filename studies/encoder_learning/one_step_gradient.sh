#!/usr/bin/env bash
# docs/results/encoder_learning/one_step_gradient/PLAN.md: DALI-S-χ seed 0 trained and evaluated by the study's
# command on this checkout's code (the held ĉ's one-step gradient pass), its encoder instrument, then
# final_code_check.py against the study of record's three DALI-S-χ seeds (exit 1 if the tables do not hold).
# It ran at 4b4feb9 (branch one-step-gradient); main has the change reverted (the README says why).
# Resumable: rerun the same command. Usage: studies/encoder_learning/one_step_gradient.sh [RUNS_DIR]
set -euo pipefail
cd "$(dirname "$0")/../.."
source studies/encoder_learning/screen_lanes.sh  # (one torch thread, the lower CPU share)
out=docs/results/encoder_learning/one_step_gradient runs="${1:-/work/runs/one_step_gradient}"
run=ball_in_cup-catch_dali-s-x_featurized_double_s0
torchrl-dali study --variants dali-s-x --seeds 0 --steps 30000 --phases train evaluate \
    --out "$out" --runs-dir "$runs" --jobs 1
[ -f "$out/encoder/$run/encoder.json" ] ||
    torchrl-dali analyse encoder "$runs/$run" --out "$out/encoder/$run" --threads 1
python studies/encoder_learning/final_code_check.py docs/results/encoder_learning/cross_study "$out" \
    --variants dali-s-x | tee "$out/check.txt"
