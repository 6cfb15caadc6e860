#!/usr/bin/env bash
# docs/results/encoder_learning/held_60k/PLAN.md: Dreamer-DR and DALI-S-χ, seed 0, 60,000 env steps, with the study's
# command (the held-ĉ default): trained two at a time, evaluated on the 84 x 10 grid, the instrument and the
# counterfactual on DALI-S-χ. Resumable: rerun it.
# Usage: [DRY_RUN=1] studies/encoder_learning/held_60k.sh [OUT] [RUNS_DIR]
set -uo pipefail
cd "$(dirname "$0")/../.."
echo 10 > /proc/self/autogroup 2>/dev/null || true
export OMP_NUM_THREADS=1
out="${1:-docs/results/encoder_learning/held_60k}" runs="${2:-/work/runs/held_60k}"
date -u
torchrl-dali study --variants dali-s-x dreamer-dr --seeds 0 --steps 60000 --phases train evaluate report --encoder \
    --cf-variants dali-s-x --out "$out" --runs-dir "$runs" --jobs 2 ${DRY_RUN:+--dry-run}
echo "study exit $? at $(date -u)"
