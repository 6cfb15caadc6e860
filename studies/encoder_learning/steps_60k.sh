#!/usr/bin/env bash
# Exploratory (docs/results/encoder_learning/steps_60k/PLAN.md): DALI-S seeds 0 and 1 at 60,000 env steps with the
# study's command, then the instrument and swap_by_data.py on both. Run 2026-12-24 03:59-04:48 UTC from the main
# checkout (torchrl_dali/ as at f631341) with OUT=/work/runs/steps_60k_out RUNS=/work/runs/steps_60k, then synced
# with `DRIVER_LOG= studies/encoder_learning/sync_study.sh <a checkout whose encoder_learning/steps_60k is OUT>
# RUNS steps_60k`.
# Usage: studies/encoder_learning/steps_60k.sh [OUT] [RUNS_DIR]
set -uo pipefail
cd "$(dirname "$0")/../.."
echo 10 > /proc/self/autogroup 2>/dev/null || true
export OMP_NUM_THREADS=1
out="${1:-runs/steps_60k_out}" runs="${2:-runs/steps_60k}"
date -u
torchrl-dali study --variants dali-s --seeds 0 1 --steps 60000 --phases train evaluate --out "$out" --runs-dir "$runs" \
    --jobs 2
echo "study exit $?"
for s in 0 1; do
  name=ball_in_cup-catch_dali-s_featurized_double_s$s
  torchrl-dali analyse encoder "$runs/$name" --out "$out/encoder/$name" --threads 1 &
done
wait
python studies/encoder_learning/swap_by_data.py "$runs"/ball_in_cup-catch_dali-s_featurized_double_s{0,1} > "$out/swap_by_data.md"
echo "all done $(date -u)"
