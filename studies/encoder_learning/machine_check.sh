#!/usr/bin/env bash
# Post hoc diagnostic of the final-code gap (docs/results/encoder_study.md): the d897ff6 study's DALI-S-χ seed 0
# trained again with the study's own one-run command, on the machine that trained the final-code study (the
# d897ff6 runs trained before a machine restart, the final-code runs after it), evaluated on the same grid and
# given the instrument. Same code and seed as the d897ff6 run, other machine: separates "other code" from
# "other machine". Run it in a checkout at d897ff6 (its OUT folder is then synced with
# `DRIVER_LOG= studies/encoder_learning/sync_study.sh CHECKOUT RUNS_DIR machine_check`).
# Usage: studies/encoder_learning/machine_check.sh [D897FF6_CHECKOUT] [RUNS_DIR]   (run 2026-12-24 02:45-03:15 UTC)
set -uo pipefail
echo 10 > /proc/self/autogroup 2>/dev/null || true
export OMP_NUM_THREADS=1
cd "${1:-.}"
OUT=docs/results/encoder_learning/machine_check RUNS="${2:-runs/machine_check}"
date -u
torchrl-dali study --variants dali-s-x --seeds 0 --steps 30000 --phases train evaluate --out $OUT --runs-dir "$RUNS" \
    --jobs 1
echo "study exit $?"
name=ball_in_cup-catch_dali-s-x_featurized_double_s0
torchrl-dali analyse encoder "$RUNS/$name" --out $OUT/encoder/$name --threads 1; echo "encoder exit $?"
date -u
