#!/usr/bin/env bash
# The held-ĉ screen (docs/results/encoder_learning/held_context/PLAN.md): DALI-S and DALI-S-χ, agent.fd_context
# window vs held, seeds 0-2, 6,000 env steps, two lanes that take the next unclaimed run; after each run the
# instrument. Resumable: rerun it; a run with its instrument output is skipped, a cut one resumes (--auto-resume).
# Usage: studies/encoder_learning/held_context.sh [RUNS_DIR]   (default /work/runs/held_context)
set -uo pipefail
cd "$(dirname "$0")/../.."
source studies/encoder_learning/screen_lanes.sh  # (one torch thread, the lower CPU share)
declare -A ARGS=(
  [s-window]="--variant dali-s" [s-held]="--variant dali-s --set agent.fd_context=held"
  [x-window]="--variant dali-s-x" [x-held]="--variant dali-s-x --set agent.fd_context=held"
)
jobs=()
for seed in 0 1 2; do
  for name in x-window x-held s-window s-held; do jobs+=("${name}_s$seed"); done
done
date -u
screen_lanes "${1:-/work/runs/held_context}" docs/results/encoder_learning/held_context "${jobs[@]}"
echo "all done $(date -u)"
